/* ingest_reasm.c - fragmenter, reassembler and sequence tracker of the
 * ingest protocol (protocol/ingest.h).
 *
 * DESIGN: the reassembler holds a fixed number of slots, each with a
 * max_msg-byte buffer, a 64-bit map of the fragments it has, and the
 * message geometry (type, count, total, fragment size S) set by its first
 * fragment; every later fragment must agree. Relative to the highest
 * sequence number seen it keeps two 64-bit windows, one of messages
 * completed and one of messages dropped, so that a straggler of a message
 * already handled is counted and ignored instead of opening a slot that
 * could only be evicted. All sequence arithmetic is modulo 2^32. */
#include <stdalign.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/ingest.h"

#define WINDOW 64u

/* ---- fragmenter ---- */

static int frag_plan(uint8_t type, uint64_t session, size_t len, size_t mtu, size_t *seg)
{
    if (mtu == 0)
        mtu = PROTO_INGEST_DGRAM_MAX;
    if (mtu <= PROTO_INGEST_HDR_LEN || mtu > PROTO_INGEST_DGRAM_MAX)
        return PROTO_EINVAL;
    if (session == 0 || type == 0 || type > PROTO_INGEST_T_FRAME_OUT || len > PROTO_INGEST_MSG_MAX)
        return PROTO_EINVAL;
    size_t s = mtu - PROTO_INGEST_HDR_LEN;
    size_t n = len == 0 ? 1 : (len + s - 1) / s;
    if (n > PROTO_INGEST_FRAGS_MAX)
        return PROTO_EINVAL;
    if (n > 1 && type >= PROTO_INGEST_T_SUBSCRIBE && type <= PROTO_INGEST_T_UNSUBSCRIBE)
        return PROTO_EINVAL;
    *seg = s;
    return (int)n;
}

int proto_ingest_fragment_count(size_t len, size_t mtu)
{
    size_t s;
    return frag_plan(PROTO_INGEST_T_FRAME, 1, len, mtu, &s);
}

/* Writes datagram i of the plan into out; returns its length. */
static size_t frag_build(uint8_t type, uint64_t session, uint32_t seq, const uint8_t *msg,
                         size_t len, size_t seg, int n, int i, uint8_t *out)
{
    size_t off = (size_t)i * seg;
    size_t pl = i == n - 1 ? len - off : seg;
    proto_ingest_hdr h = {
        .version = PROTO_INGEST_VERSION,
        .type = type,
        .hdr_len = PROTO_INGEST_HDR_LEN,
        .session = session,
        .seq = seq,
        .frag_index = (uint16_t)i,
        .frag_count = (uint16_t)n,
        .total_len = (uint32_t)len,
        .frag_offset = (uint32_t)off,
    };
    proto_ingest_hdr_encode(&h, out);
    if (pl)
        memcpy(out + PROTO_INGEST_HDR_LEN, msg + off, pl);
    return PROTO_INGEST_HDR_LEN + pl;
}

int proto_ingest_fragment(uint8_t type, uint64_t session, uint32_t seq, const uint8_t *msg,
                          size_t len, size_t mtu, proto_ingest_emit_cb cb, void *arg)
{
    size_t seg;
    int n = frag_plan(type, session, len, mtu, &seg);
    if (n < 0 || !cb || (!msg && len))
        return n < 0 ? n : PROTO_EINVAL;
    uint8_t dg[PROTO_INGEST_DGRAM_MAX];
    for (int i = 0; i < n; i++) {
        size_t dl = frag_build(type, session, seq, msg, len, seg, n, i, dg);
        int rc = cb(dg, dl, arg);
        if (rc)
            return rc;
    }
    return n;
}

int proto_ingest_fragment_into(uint8_t type, uint64_t session, uint32_t seq, const uint8_t *msg,
                               size_t len, size_t mtu, uint8_t *bufs, size_t stride, size_t *lens,
                               size_t nbufs)
{
    size_t seg;
    int n = frag_plan(type, session, len, mtu, &seg);
    if (n < 0)
        return n;
    if (!bufs || !lens || (!msg && len) || stride < seg + PROTO_INGEST_HDR_LEN)
        return PROTO_EINVAL;
    if ((size_t)n > nbufs)
        return PROTO_ETRUNC;
    for (int i = 0; i < n; i++)
        lens[i] = frag_build(type, session, seq, msg, len, seg, n, i, bufs + (size_t)i * stride);
    return n;
}

/* ---- reassembler ---- */

typedef struct slot {
    bool used;
    uint8_t type;
    uint16_t count, got;
    uint32_t seq, total, seg;
    uint64_t have; /* bit i: fragment i stored */
    uint8_t *buf;  /* max_msg bytes */
} slot;

struct proto_reasm {
    proto_reasm_config cfg;
    proto_reasm_stats st;
    bool has_session, has_prev, has_hi;
    uint64_t session, prev_session;
    uint32_t hi;      /* highest sequence number accepted */
    uint64_t done;    /* bit k: hi - k completed */
    uint64_t dropped; /* bit k: hi - k evicted incomplete */
    bool heap;
    slot *slots;
};

static bool cfg_ok(const proto_reasm_config *c)
{
    return c && c->slots >= 1 && c->slots <= 64 && c->max_msg <= PROTO_INGEST_MSG_MAX &&
           c->max_age >= 1 && c->max_age <= WINDOW;
}

static size_t align_up(size_t n)
{
    return (n + alignof(max_align_t) - 1) & ~(alignof(max_align_t) - 1);
}

size_t proto_reasm_size(const proto_reasm_config *cfg)
{
    if (!cfg_ok(cfg))
        return 0;
    return align_up(sizeof(proto_reasm)) + align_up(cfg->slots * sizeof(slot)) +
           cfg->slots * cfg->max_msg;
}

static int set_err(proto_error *err, int code, long off, const char *msg)
{
    if (err) {
        err->offset = off;
        err->line = 0;
        snprintf(err->msg, sizeof err->msg, "%s", msg);
    }
    return code;
}

int proto_reasm_init(void *mem, size_t size, const proto_reasm_config *cfg, proto_reasm **out)
{
    size_t need = proto_reasm_size(cfg);
    if (!mem || !out || need == 0 || size < need || ((uintptr_t)mem % alignof(max_align_t)))
        return PROTO_EINVAL;
    uint8_t *m = mem;
    proto_reasm *r = (proto_reasm *)m;
    memset(r, 0, sizeof *r);
    r->cfg = *cfg;
    r->slots = (slot *)(m + align_up(sizeof(proto_reasm)));
    uint8_t *bufs = m + align_up(sizeof(proto_reasm)) + align_up(cfg->slots * sizeof(slot));
    for (size_t i = 0; i < cfg->slots; i++) {
        memset(&r->slots[i], 0, sizeof(slot));
        r->slots[i].buf = bufs + i * cfg->max_msg;
    }
    *out = r;
    return 0;
}

int proto_reasm_new(const proto_reasm_config *cfg, proto_reasm **out)
{
    size_t need = proto_reasm_size(cfg);
    if (need == 0 || !out)
        return PROTO_EINVAL;
    void *m = malloc(need);
    if (!m)
        return PROTO_ENOMEM;
    proto_reasm *r;
    int rc = proto_reasm_init(m, need, cfg, &r);
    assert(rc == 0);
    (void)rc;
    r->heap = true;
    *out = r;
    return 0;
}

void proto_reasm_free(proto_reasm *r)
{
    if (r && r->heap)
        free(r);
}

const proto_reasm_stats *proto_reasm_stats_get(const proto_reasm *r) { return &r->st; }

size_t proto_reasm_pending(const proto_reasm *r)
{
    size_t n = 0;
    for (size_t i = 0; i < r->cfg.slots; i++)
        n += r->slots[i].used;
    return n;
}

static void mark(uint64_t *win, uint32_t hi, uint32_t seq)
{
    uint32_t k = hi - seq;
    if (k < WINDOW)
        *win |= (uint64_t)1 << k;
}

static void evict(proto_reasm *r, slot *s)
{
    assert(s->used);
    s->used = false;
    r->st.dropped++;
    mark(&r->dropped, r->hi, s->seq);
}

static void drop_all(proto_reasm *r)
{
    for (size_t i = 0; i < r->cfg.slots; i++)
        if (r->slots[i].used)
            evict(r, &r->slots[i]);
}

void proto_reasm_reset(proto_reasm *r)
{
    drop_all(r);
    r->has_session = r->has_prev = r->has_hi = false;
    r->done = r->dropped = 0;
}

/* Moves the windows so that hi == seq (seq newer than hi), evicting slots
 * that fall max_age or more behind. */
static void advance(proto_reasm *r, uint32_t seq)
{
    uint32_t d = seq - r->hi;
    r->done = d >= WINDOW ? 0 : r->done << d;
    r->dropped = d >= WINDOW ? 0 : r->dropped << d;
    r->hi = seq;
    for (size_t i = 0; i < r->cfg.slots; i++) {
        slot *s = &r->slots[i];
        if (s->used && (uint32_t)(r->hi - s->seq) >= r->cfg.max_age)
            evict(r, s);
    }
}

int proto_reasm_push(proto_reasm *r, const uint8_t *dgram, size_t len, proto_ingest_msg *msg,
                     proto_error *err)
{
    r->st.datagrams++;
    proto_ingest_hdr h;
    int rc = proto_ingest_hdr_decode(dgram, len, &h, err);
    if (rc) {
        r->st.malformed++;
        return rc;
    }
    if (h.total_len > r->cfg.max_msg) {
        r->st.too_big++;
        return set_err(err, PROTO_EUNSUP, 24, "message is longer than this receiver's limit");
    }

    /* Session: the first one is adopted; a new one resets; the one just
     * replaced is ignored (its datagrams can only be late). */
    if (!r->has_session) {
        r->has_session = true;
        r->session = h.session;
        r->st.sessions++;
    } else if (h.session != r->session) {
        if (r->has_prev && h.session == r->prev_session) {
            r->st.stale_session++;
            return 0;
        }
        drop_all(r);
        r->has_prev = true;
        r->prev_session = r->session;
        r->session = h.session;
        r->has_hi = false;
        r->done = r->dropped = 0;
        r->st.sessions++;
    }

    if (!r->has_hi) {
        r->has_hi = true;
        r->hi = h.seq;
        r->done = r->dropped = 0;
    }
    int32_t d = (int32_t)(h.seq - r->hi);
    slot *s = NULL;
    for (size_t i = 0; i < r->cfg.slots; i++)
        if (r->slots[i].used && r->slots[i].seq == h.seq) {
            s = &r->slots[i];
            break;
        }
    if (d <= 0 && !s) {
        uint32_t k = (uint32_t) - (int64_t)d;
        if (k < WINDOW && (r->done >> k & 1)) {
            r->st.duplicates++;
            return 0;
        }
        /* A fragmented message this old could only wait to be evicted; an
         * unfragmented one is still delivered (the tracker calls it
         * reordered). */
        if (k >= WINDOW || (r->dropped >> k & 1) || (h.frag_count > 1 && k >= r->cfg.max_age)) {
            r->st.late++;
            return 0;
        }
    }

    size_t seg = h.frag_count == 1                 ? h.payload_len
                 : h.frag_index < h.frag_count - 1 ? h.payload_len
                                                   : h.frag_offset / (uint32_t)(h.frag_count - 1);
    if (s) {
        if (s->type != h.type || s->count != h.frag_count || s->total != h.total_len ||
            s->seg != seg) {
            r->st.malformed++;
            long off = s->type != h.type ? 5 : s->count != h.frag_count ? 22 : 24;
            return set_err(err, PROTO_EFORMAT, off,
                           "fragment disagrees with the earlier "
                           "fragments of its message");
        }
        if (s->have >> h.frag_index & 1) {
            r->st.duplicates++;
            return 0;
        }
    }
    if (d > 0)
        advance(r, h.seq);

    if (h.frag_count == 1) {
        assert(!s);
        r->st.fragments++;
        r->st.messages++;
        mark(&r->done, r->hi, h.seq);
        msg->type = h.type;
        msg->session = h.session;
        msg->seq = h.seq;
        msg->frag_count = 1;
        msg->payload = h.payload;
        msg->len = h.payload_len;
        return 1;
    }

    if (!s) {
        for (size_t i = 0; i < r->cfg.slots && !s; i++)
            if (!r->slots[i].used)
                s = &r->slots[i];
        if (!s) {
            /* Full: the oldest incomplete message gives way. */
            slot *old = &r->slots[0];
            for (size_t i = 1; i < r->cfg.slots; i++)
                if ((uint32_t)(r->hi - r->slots[i].seq) > (uint32_t)(r->hi - old->seq))
                    old = &r->slots[i];
            evict(r, old);
            s = old;
        }
        s->used = true;
        s->type = h.type;
        s->seq = h.seq;
        s->count = h.frag_count;
        s->total = h.total_len;
        s->seg = (uint32_t)seg;
        s->got = 0;
        s->have = 0;
    }
    memcpy(s->buf + h.frag_offset, h.payload, h.payload_len);
    s->have |= (uint64_t)1 << h.frag_index;
    s->got++;
    r->st.fragments++;
    if (s->got < s->count)
        return 0;
    s->used = false;
    r->st.messages++;
    r->st.fragmented++;
    mark(&r->done, r->hi, s->seq);
    msg->type = s->type;
    msg->session = r->session;
    msg->seq = s->seq;
    msg->frag_count = s->count;
    msg->payload = s->buf;
    msg->len = s->total;
    return 1;
}

/* ---- sequence tracker ---- */

void proto_seqtrack_init(proto_seqtrack *t) { memset(t, 0, sizeof *t); }

proto_seq_event proto_seqtrack_push(proto_seqtrack *t, uint64_t session, uint32_t seq)
{
    t->received++;
    if (!t->started || session != t->session) {
        proto_seq_event ev = t->started ? PROTO_SEQ_RESTART : PROTO_SEQ_FIRST;
        if (t->started)
            t->restarts++;
        t->started = true;
        t->session = session;
        t->highest = seq;
        t->seen = 1;
        return ev;
    }
    int32_t d = (int32_t)(seq - t->highest);
    if (d > 0) {
        uint32_t u = (uint32_t)d;
        t->seen = u >= WINDOW ? 1 : t->seen << u | 1;
        t->highest = seq;
        if (u == 1) {
            t->in_order++;
            return PROTO_SEQ_NEXT;
        }
        t->lost += u - 1;
        return PROTO_SEQ_GAP;
    }
    uint32_t k = (uint32_t) - (int64_t)d;
    if (k >= WINDOW) {
        t->late++;
        return PROTO_SEQ_LATE;
    }
    if (t->seen >> k & 1) {
        t->duplicates++;
        return PROTO_SEQ_DUPLICATE;
    }
    t->seen |= (uint64_t)1 << k;
    t->reordered++;
    if (t->lost)
        t->lost--;
    return PROTO_SEQ_REORDERED;
}
