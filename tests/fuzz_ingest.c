/* fuzz_ingest.c - libFuzzer entry for the ingest protocol (`make fuzz`):
 * datagram header, reassembly and the message decoders, with round trips.
 * Run: build/fuzz/fuzz_ingest tests/corpus/ingest -max_len=8192
 *
 * Input: byte 0 selects the mode. Odd: the rest is one message payload fed
 * to every message decoder. Even: the rest is a list of datagrams, each a
 * u16 little-endian length and that many bytes, pushed through one
 * reassembler; every completed message is decoded by its type. Whatever
 * decodes must re-encode to the same bytes (frames: to the same length and
 * the same values), and every error must carry an offset and a message. */
#include <stdalign.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "protocol/ingest.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define L_SUBJ PROTO_INGEST_SUBJECTS_MAX
#define L_MARK 4096
#define F_MARK 8192

static proto_ingest_subject_desc lsubj[L_SUBJ];
static proto_ingest_name lmark[L_MARK];
static proto_ingest_subject_frame fsubj[L_SUBJ], gsubj[L_SUBJ];
static proto_ingest_marker fmark[F_MARK], gmark[F_MARK];
static proto_ingest_point fun[PROTO_INGEST_UNLABELLED_MAX], gun[PROTO_INGEST_UNLABELLED_MAX];
static uint8_t re[PROTO_INGEST_MSG_MAX];
static alignas(max_align_t) uint8_t reasm_mem[4 * PROTO_INGEST_MSG_MAX + 4096];

static void check_err(int rc, const proto_error *err, size_t len)
{
    if (rc != PROTO_ETRUNC && rc != PROTO_EFORMAT && rc != PROTO_EUNSUP)
        __builtin_trap();
    if (err->msg[0] == '\0' || err->offset < 0 || err->offset > (long)len)
        __builtin_trap();
}

static bool tc_equal(const proto_ingest_timecode *a, const proto_ingest_timecode *b)
{
    return a->hours == b->hours && a->minutes == b->minutes && a->seconds == b->seconds &&
           a->frames == b->frames && a->subframe == b->subframe && a->standard == b->standard;
}

static bool frames_equal(const proto_ingest_frame *a, const proto_ingest_frame *b)
{
    if (a->layout_id != b->layout_id || a->frame_number != b->frame_number || a->rate != b->rate ||
        !tc_equal(&a->tc, &b->tc) || a->capture_ns != b->capture_ns || a->nstages != b->nstages ||
        a->nsubjects != b->nsubjects || a->nmarkers != b->nmarkers ||
        a->nunlabelled != b->nunlabelled)
        return false;
    for (size_t i = 0; i < a->nstages; i++)
        if (strcmp(a->stages[i].name, b->stages[i].name) || a->stages[i].us != b->stages[i].us)
            return false;
    for (size_t s = 0; s < a->nsubjects; s++)
        if (a->subjects[s].nmarkers != b->subjects[s].nmarkers)
            return false;
    /* Bit for bit (memcmp per float: -0 stays -0). */
    for (size_t i = 0; i < a->nmarkers; i++) {
        const proto_ingest_marker *x = &a->markers[i], *y = &b->markers[i];
        if (x->flags != y->flags || memcmp(&x->x, &y->x, 4) || memcmp(&x->y, &y->y, 4) ||
            memcmp(&x->z, &y->z, 4))
            return false;
    }
    for (size_t i = 0; i < a->nunlabelled; i++)
        if (memcmp(&a->unlabelled[i], &b->unlabelled[i], sizeof(proto_ingest_point)))
            return false;
    return true;
}

static void decode_all(int type, const uint8_t *p, size_t len)
{
    proto_error err;
    int rc;
    if (type == 0 || type == PROTO_INGEST_T_DESC) {
        proto_ingest_layout l;
        proto_ingest_layout_init(&l, lsubj, L_SUBJ, lmark, L_MARK);
        memset(&err, 0, sizeof err);
        rc = proto_ingest_desc_decode(p, len, &l, &err);
        if (rc == 0) {
            int n = proto_ingest_desc_encode(&l, re, sizeof re, NULL);
            if (n != (int)len || memcmp(re, p, len) != 0)
                __builtin_trap();
        } else {
            check_err(rc, &err, len);
        }
    }
    if (type == 0 || type == PROTO_INGEST_T_FRAME) {
        proto_ingest_frame f, g;
        proto_ingest_frame_init(&f, fsubj, L_SUBJ, fmark, F_MARK, fun, PROTO_INGEST_UNLABELLED_MAX);
        memset(&err, 0, sizeof err);
        rc = proto_ingest_frame_decode(p, len, &f, &err);
        if (rc == 0) {
            int n = proto_ingest_frame_encode(&f, re, sizeof re, NULL);
            if (n != (int)len)
                __builtin_trap();
            proto_ingest_frame_init(&g, gsubj, L_SUBJ, gmark, F_MARK, gun,
                                    PROTO_INGEST_UNLABELLED_MAX);
            if (proto_ingest_frame_decode(re, (size_t)n, &g, NULL) != 0 || !frames_equal(&f, &g))
                __builtin_trap();
        } else {
            check_err(rc, &err, len);
        }
    }
    if (type == 0 || type == PROTO_INGEST_T_SUBSCRIBE) {
        static proto_ingest_subscribe s;
        memset(&err, 0, sizeof err);
        rc = proto_ingest_subscribe_decode(p, len, &s, &err);
        if (rc == 0) {
            int n = proto_ingest_subscribe_encode(&s, re, sizeof re);
            if (n != (int)len || memcmp(re, p, len) != 0 || strlen(s.query) != s.query_len)
                __builtin_trap();
            size_t pos = 0;
            proto_query_kv kv;
            while (proto_query_next(s.query, s.query_len, &pos, &kv))
                if (kv.key + kv.key_len > s.query + s.query_len ||
                    kv.val + kv.val_len > s.query + s.query_len)
                    __builtin_trap();
        } else {
            check_err(rc, &err, len);
        }
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    if (size == 0)
        return 0;
    if (data[0] & 1) {
        decode_all(0, data + 1, size - 1);
        return 0;
    }
    static proto_reasm *r;
    if (!r) {
        proto_reasm_config cfg = {4, PROTO_INGEST_MSG_MAX, 8};
        if (proto_reasm_size(&cfg) > sizeof reasm_mem ||
            proto_reasm_init(reasm_mem, sizeof reasm_mem, &cfg, &r) != 0)
            __builtin_trap();
    }
    proto_reasm_reset(r);
    proto_seqtrack t;
    proto_seqtrack_init(&t);
    size_t off = 1;
    while (size - off >= 2) {
        size_t n = (size_t)data[off] | (size_t)data[off + 1] << 8;
        off += 2;
        if (n > size - off)
            n = size - off;
        proto_ingest_msg m;
        proto_error err;
        memset(&err, 0, sizeof err);
        int rc = proto_reasm_push(r, data + off, n, &m, &err);
        if (rc == 1) {
            if (m.len > PROTO_INGEST_MSG_MAX)
                __builtin_trap();
            proto_seqtrack_push(&t, m.session, m.seq);
            decode_all(m.type, m.payload, m.len);
        } else if (rc < 0) {
            check_err(rc, &err, n);
        } else if (rc != 0) {
            __builtin_trap();
        }
        off += n;
    }
    const proto_reasm_stats *s = proto_reasm_stats_get(r);
    if (s->datagrams !=
        s->fragments + s->duplicates + s->late + s->malformed + s->too_big + s->stale_session)
        __builtin_trap();
    return 0;
}
