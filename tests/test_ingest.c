/* test_ingest.c - the UDP ingest protocol: golden bytes of every message
 * type both ways, round trips, every truncation, every single-byte
 * corruption, hostile values, fragmentation with loss, duplication and
 * reordering, session changes and the sequence tracker. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/ingest.h"

/* ---- golden messages, assembled by hand from docs/protocol.md ---- */

/* Description: layout 7; "Col" with LASI, RASI; "B" with X. */
static const uint8_t golden_desc[] = {
    0x07, 0x00, 0x00, 0x00,             /* layout id 7 */
    0x02, 0x00,                         /* 2 subjects */
    0x03, 'C',  'o',  'l',  0x02, 0x00, /* "Col", 2 markers */
    0x04, 'L',  'A',  'S',  'I',        /* "LASI" */
    0x04, 'R',  'A',  'S',  'I',        /* "RASI" */
    0x01, 'B',  0x01, 0x00,             /* "B", 1 marker */
    0x01, 'X',                          /* "X" */
};

/* Frame: layout 7, frame 1234, 100 Hz, 01:02:03:04 subframe 2 at 25 fps,
 * capture 0x0102030405060708 ns, one stage "cam" 1500 us, Col: (1,-2,0.5)
 * and an occluded marker, B: (1000,0,250), one unlabelled (-1.5,2.5,3). */
static const uint8_t golden_frame[] =
    {
        0x07, 0x00, 0x00, 0x00,                         /* layout id 7 */
        0xd2, 0x04, 0x00, 0x00,                         /* frame 1234 */
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x59, 0x40, /* rate 100.0 */
        0x01, 0x02, 0x03, 0x04,                         /* 01:02:03:04 */
        0x02, 0x00,                                     /* subframe 2 */
        0x02, 0x00,                                     /* standard 25, reserved */
        0x08, 0x07, 0x06, 0x05, 0x04, 0x03, 0x02, 0x01, /* capture ns */
        0x01,                                           /* 1 stage */
        0x03, 'c',  'a',  'm',  0xdc, 0x05, 0x00, 0x00, /* "cam" 1500 us */
        0x02, 0x00,                                     /* 2 subjects */
        0x02, 0x00,                                     /* Col: 2 markers */
        0x00, 0x00, 0x80, 0x3f, 0x00, 0x00, 0x00, 0xc0, 0x00, 0x00, 0x00, 0x3f,
        0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
        0x00, 0x01, 0x01, 0x00, /* B: 1 marker */
        0x00, 0x00, 0x7a, 0x44, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x7a, 0x43,
        0x00, 0x01, 0x00, /* 1 unlabelled */
        0x00, 0x00, 0xc0, 0xbf, 0x00, 0x00, 0x20, 0x40, 0x00, 0x00, 0x40, 0x40,
};

/* The frame above as one datagram: session 0x1122334455667788, seq 5. */
static const uint8_t golden_frame_hdr[32] = {
    'B',  'C',  'A',  'P',  0x01, 0x02, 0x20, 0x00, 0x88, 0x77, 0x66, 0x55, 0x44, 0x33, 0x22, 0x11,
    0x05, 0x00, 0x00, 0x00, 0x00, 0x00, 0x01, 0x00, 0x64, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
};

/* Subscribe: lease 5000 ms, "units=mm&axes=yup-left". */
static const uint8_t golden_sub[] = {
    0x88, 0x13, 0x00, 0x00, 0x16, 0x00, 'u', 'n', 'i', 't', 's', '=', 'm', 'm',
    '&',  'a',  'x',  'e',  's',  '=',  'y', 'u', 'p', '-', 'l', 'e', 'f', 't',
};

/* Heartbeat from session 0xabcdef, seq 0x01020304: a bare header. */
static const uint8_t golden_heartbeat[32] = {
    'B',  'C',  'A',  'P',  0x01, 0x04, 0x20, 0x00, 0xef, 0xcd, 0xab, 0x00, 0x00, 0x00, 0x00, 0x00,
    0x04, 0x03, 0x02, 0x01, 0x00, 0x00, 0x01, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x00,
};

/* ---- fixtures ---- */

typedef struct layout_store {
    proto_ingest_subject_desc subj[8];
    proto_ingest_name mk[64];
    proto_ingest_layout l;
} layout_store;

static void layout_store_init(layout_store *s)
{
    memset(s, 0, sizeof *s);
    proto_ingest_layout_init(&s->l, s->subj, 8, s->mk, 64);
}

static void golden_layout(layout_store *s)
{
    layout_store_init(s);
    s->l.layout_id = 7;
    s->l.nsubjects = 2;
    s->l.nmarkers = 3;
    strcpy(s->subj[0].name, "Col");
    s->subj[0].nmarkers = 2;
    s->subj[0].first_marker = 0;
    strcpy(s->subj[1].name, "B");
    s->subj[1].nmarkers = 1;
    s->subj[1].first_marker = 2;
    strcpy(s->mk[0], "LASI");
    strcpy(s->mk[1], "RASI");
    strcpy(s->mk[2], "X");
}

#define FMAX_S 8
#define FMAX_M 400
#define FMAX_U 32
typedef struct frame_store {
    proto_ingest_subject_frame subj[FMAX_S];
    proto_ingest_marker mk[FMAX_M];
    proto_ingest_point un[FMAX_U];
    proto_ingest_frame f;
} frame_store;

static void frame_store_init(frame_store *s)
{
    memset(s, 0, sizeof *s);
    proto_ingest_frame_init(&s->f, s->subj, FMAX_S, s->mk, FMAX_M, s->un, FMAX_U);
}

static void golden_frame_struct(frame_store *s)
{
    frame_store_init(s);
    proto_ingest_frame *f = &s->f;
    f->layout_id = 7;
    f->frame_number = 1234;
    f->rate = 100.0;
    f->tc = (proto_ingest_timecode){1, 2, 3, 4, 2, PROTO_TC_25};
    f->capture_ns = 0x0102030405060708ull;
    f->nstages = 1;
    strcpy(f->stages[0].name, "cam");
    f->stages[0].us = 1500;
    f->nsubjects = 2;
    s->subj[0] = (proto_ingest_subject_frame){2, 0};
    s->subj[1] = (proto_ingest_subject_frame){1, 2};
    f->nmarkers = 3;
    s->mk[0] = (proto_ingest_marker){1.0f, -2.0f, 0.5f, 0};
    s->mk[1] = (proto_ingest_marker){0, 0, 0, PROTO_MARKER_OCCLUDED};
    s->mk[2] = (proto_ingest_marker){1000.0f, 0.0f, 250.0f, 0};
    f->nunlabelled = 1;
    s->un[0] = (proto_ingest_point){-1.5f, 2.5f, 3.0f};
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
    for (size_t s = 0; s < a->nsubjects; s++)
        for (size_t m = 0; m < a->subjects[s].nmarkers; m++) {
            const proto_ingest_marker *x = &a->markers[a->subjects[s].first_marker + m];
            const proto_ingest_marker *y = &b->markers[b->subjects[s].first_marker + m];
            if (x->flags != y->flags)
                return false;
            if (!(x->flags & PROTO_MARKER_OCCLUDED) &&
                (x->x != y->x || x->y != y->y || x->z != y->z))
                return false;
        }
    for (size_t i = 0; i < a->nunlabelled; i++)
        if (a->unlabelled[i].x != b->unlabelled[i].x || a->unlabelled[i].y != b->unlabelled[i].y ||
            a->unlabelled[i].z != b->unlabelled[i].z)
            return false;
    return true;
}

static void put_f32(uint8_t *p, float v)
{
    uint32_t u;
    memcpy(&u, &v, 4);
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(u >> (8 * i));
}

/* ---- golden bytes ---- */

static void test_header_golden_bytes_both_ways(void **state)
{
    proto_ingest_hdr h = {.version = 1,
                          .type = PROTO_INGEST_T_FRAME,
                          .session = 0x1122334455667788ull,
                          .seq = 5,
                          .frag_index = 0,
                          .frag_count = 1,
                          .total_len = 100};
    uint8_t out[32];
    proto_ingest_hdr_encode(&h, out);
    assert_memory_equal(out, golden_frame_hdr, 32);

    uint8_t dg[132];
    memcpy(dg, golden_frame_hdr, 32);
    memcpy(dg + 32, golden_frame, 100);
    proto_ingest_hdr d;
    assert_int_equal(proto_ingest_hdr_decode(dg, sizeof dg, &d, NULL), 0);
    assert_int_equal(d.version, 1);
    assert_int_equal(d.type, PROTO_INGEST_T_FRAME);
    assert_int_equal(d.hdr_len, 32);
    assert_true(d.session == 0x1122334455667788ull);
    assert_int_equal(d.seq, 5);
    assert_int_equal(d.frag_index, 0);
    assert_int_equal(d.frag_count, 1);
    assert_int_equal(d.total_len, 100);
    assert_int_equal(d.frag_offset, 0);
    assert_ptr_equal(d.payload, dg + 32);
    assert_int_equal(d.payload_len, 100);
}

static void test_desc_golden_bytes_both_ways(void **state)
{
    layout_store s;
    golden_layout(&s);
    uint8_t buf[256];
    assert_int_equal(proto_ingest_desc_encode(&s.l, NULL, 0, NULL), (int)sizeof golden_desc);
    assert_int_equal(proto_ingest_desc_encode(&s.l, buf, sizeof buf, NULL),
                     (int)sizeof golden_desc);
    assert_memory_equal(buf, golden_desc, sizeof golden_desc);
    assert_int_equal(proto_ingest_desc_encode(&s.l, buf, sizeof golden_desc - 1, NULL),
                     PROTO_ETRUNC);

    layout_store d;
    layout_store_init(&d);
    assert_int_equal(proto_ingest_desc_decode(golden_desc, sizeof golden_desc, &d.l, NULL), 0);
    assert_int_equal(d.l.layout_id, 7);
    assert_int_equal(d.l.nsubjects, 2);
    assert_int_equal(d.l.nmarkers, 3);
    assert_string_equal(d.subj[0].name, "Col");
    assert_int_equal(d.subj[0].nmarkers, 2);
    assert_int_equal(d.subj[0].first_marker, 0);
    assert_string_equal(d.subj[1].name, "B");
    assert_int_equal(d.subj[1].nmarkers, 1);
    assert_int_equal(d.subj[1].first_marker, 2);
    assert_string_equal(d.mk[0], "LASI");
    assert_string_equal(d.mk[1], "RASI");
    assert_string_equal(d.mk[2], "X");
    assert_int_equal(proto_ingest_layout_subject(&d.l, "B"), 1);
    assert_int_equal(proto_ingest_layout_subject(&d.l, "b"), -1);
}

static void test_frame_golden_bytes_both_ways(void **state)
{
    frame_store s;
    golden_frame_struct(&s);
    s.mk[1].x = 55.0f; /* an occluded marker's coordinates never reach the wire */
    uint8_t buf[256];
    assert_int_equal(sizeof golden_frame, 100);
    assert_int_equal(proto_ingest_frame_encode(&s.f, NULL, 0, NULL), 100);
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, NULL), 100);
    assert_memory_equal(buf, golden_frame, 100);
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, 99, NULL), PROTO_ETRUNC);

    frame_store d;
    frame_store_init(&d);
    assert_int_equal(proto_ingest_frame_decode(golden_frame, 100, &d.f, NULL), 0);
    assert_int_equal(d.f.layout_id, 7);
    assert_int_equal(d.f.frame_number, 1234);
    assert_true(d.f.rate == 100.0);
    assert_int_equal(d.f.tc.hours, 1);
    assert_int_equal(d.f.tc.minutes, 2);
    assert_int_equal(d.f.tc.seconds, 3);
    assert_int_equal(d.f.tc.frames, 4);
    assert_int_equal(d.f.tc.subframe, 2);
    assert_int_equal(d.f.tc.standard, PROTO_TC_25);
    assert_true(d.f.capture_ns == 0x0102030405060708ull);
    assert_int_equal(d.f.nstages, 1);
    assert_string_equal(d.f.stages[0].name, "cam");
    assert_int_equal(d.f.stages[0].us, 1500);
    assert_int_equal(d.f.nsubjects, 2);
    assert_int_equal(d.subj[0].nmarkers, 2);
    assert_int_equal(d.subj[1].nmarkers, 1);
    assert_int_equal(d.subj[1].first_marker, 2);
    assert_true(d.mk[0].x == 1.0f && d.mk[0].y == -2.0f && d.mk[0].z == 0.5f && d.mk[0].flags == 0);
    assert_true(d.mk[1].x == 0 && d.mk[1].y == 0 && d.mk[1].z == 0);
    assert_int_equal(d.mk[1].flags, PROTO_MARKER_OCCLUDED);
    assert_true(d.mk[2].x == 1000.0f && d.mk[2].z == 250.0f);
    assert_int_equal(d.f.nunlabelled, 1);
    assert_true(d.un[0].x == -1.5f && d.un[0].y == 2.5f && d.un[0].z == 3.0f);

    layout_store l;
    golden_layout(&l);
    assert_int_equal(proto_ingest_frame_matches(&d.f, &l.l, NULL), 0);
    proto_error err;
    l.subj[1].nmarkers = 2;
    assert_int_equal(proto_ingest_frame_matches(&d.f, &l.l, &err), PROTO_EFORMAT);
    assert_string_equal(err.msg, "subject B: frame has 1 markers, the description 2");
    l.l.layout_id = 8;
    assert_int_equal(proto_ingest_frame_matches(&d.f, &l.l, &err), PROTO_EFORMAT);
    assert_string_equal(err.msg, "frame follows layout 7, the description is layout 8");
}

static void test_frame_datagram_golden_via_fragmenter(void **state)
{
    uint8_t bufs[2][1200];
    size_t lens[2];
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_FRAME, 0x1122334455667788ull, 5,
                                                golden_frame, 100, 0, &bufs[0][0], 1200, lens, 2),
                     1);
    assert_int_equal(lens[0], 132);
    assert_memory_equal(bufs[0], golden_frame_hdr, 32);
    assert_memory_equal(bufs[0] + 32, golden_frame, 100);
}

static void test_subscribe_and_control_golden_bytes(void **state)
{
    proto_ingest_subscribe s = {.lease_ms = 5000};
    strcpy(s.query, "units=mm&axes=yup-left");
    s.query_len = strlen(s.query);
    uint8_t buf[64];
    assert_int_equal(proto_ingest_subscribe_encode(&s, buf, sizeof buf), (int)sizeof golden_sub);
    assert_memory_equal(buf, golden_sub, sizeof golden_sub);
    assert_int_equal(proto_ingest_subscribe_encode(&s, buf, 10), PROTO_ETRUNC);

    proto_ingest_subscribe d;
    memset(&d, 0x5a, sizeof d);
    assert_int_equal(proto_ingest_subscribe_decode(golden_sub, sizeof golden_sub, &d, NULL), 0);
    assert_int_equal(d.lease_ms, 5000);
    assert_int_equal(d.query_len, 22);
    assert_string_equal(d.query, "units=mm&axes=yup-left");

    uint8_t dg[1200];
    size_t len;
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_HEARTBEAT, 0xabcdef, 0x01020304,
                                                NULL, 0, 0, dg, sizeof dg, &len, 1),
                     1);
    assert_int_equal(len, 32);
    assert_memory_equal(dg, golden_heartbeat, 32);
    proto_ingest_hdr h;
    assert_int_equal(proto_ingest_hdr_decode(golden_heartbeat, 32, &h, NULL), 0);
    assert_int_equal(h.type, PROTO_INGEST_T_HEARTBEAT);
    assert_int_equal(h.payload_len, 0);

    /* Unsubscribe differs from the heartbeat in its type byte only. */
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_UNSUBSCRIBE, 0xabcdef, 0x01020304,
                                                NULL, 0, 0, dg, sizeof dg, &len, 1),
                     1);
    assert_int_equal(dg[5], 5);
    dg[5] = 4;
    assert_memory_equal(dg, golden_heartbeat, 32);

    /* Subscribe datagram: header + payload. */
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_SUBSCRIBE, 9, 0, golden_sub,
                                                sizeof golden_sub, 0, dg, sizeof dg, &len, 1),
                     1);
    assert_int_equal(len, 32 + sizeof golden_sub);
    assert_int_equal(dg[5], 3);
    assert_memory_equal(dg + 32, golden_sub, sizeof golden_sub);
}

static void test_query_iterator_splits_pairs(void **state)
{
    const char *q = "subjects=A,B&&bones=femur_l&flag&decimate=2&=x";
    size_t pos = 0;
    proto_query_kv kv;
    const char *want[][2] = {
        {"subjects", "A,B"}, {"bones", "femur_l"}, {"flag", ""}, {"decimate", "2"}, {"", "x"}};
    for (size_t i = 0; i < 5; i++) {
        assert_int_equal(proto_query_next(q, strlen(q), &pos, &kv), 1);
        assert_int_equal(kv.key_len, strlen(want[i][0]));
        assert_memory_equal(kv.key, want[i][0], kv.key_len);
        assert_int_equal(kv.val_len, strlen(want[i][1]));
        assert_memory_equal(kv.val, want[i][1], kv.val_len);
    }
    assert_int_equal(proto_query_next(q, strlen(q), &pos, &kv), 0);
    pos = 0;
    assert_int_equal(proto_query_next("", 0, &pos, &kv), 0);
}

/* ---- truncation ---- */

static void test_every_truncation_fails_with_its_offset(void **state)
{
    proto_error err;
    layout_store l, l0;
    frame_store f, f0;
    for (size_t n = 0; n < sizeof golden_desc; n++) {
        layout_store_init(&l);
        memset(l.subj, 0x5a, sizeof l.subj);
        l0 = l;
        memset(&err, 0, sizeof err);
        assert_int_equal(proto_ingest_desc_decode(golden_desc, n, &l.l, &err), PROTO_ETRUNC);
        assert_int_equal(err.offset, (long)n);
        assert_true(err.msg[0] != '\0');
        assert_memory_equal(&l, &l0, sizeof l);
    }
    for (size_t n = 0; n < sizeof golden_frame; n++) {
        frame_store_init(&f);
        memset(f.mk, 0x5a, sizeof f.mk);
        f0 = f;
        memset(&err, 0, sizeof err);
        assert_int_equal(proto_ingest_frame_decode(golden_frame, n, &f.f, &err), PROTO_ETRUNC);
        assert_int_equal(err.offset, (long)n);
        assert_true(err.msg[0] != '\0');
        /* The struct holds pointers into itself only through f.f; compare
         * the arrays and the scalar fields. */
        assert_memory_equal(f.mk, f0.mk, sizeof f.mk);
        assert_memory_equal(f.subj, f0.subj, sizeof f.subj);
        assert_int_equal(f.f.nsubjects, 0);
        assert_int_equal(f.f.layout_id, 0);
    }
    for (size_t n = 0; n < sizeof golden_sub; n++) {
        proto_ingest_subscribe s, s0;
        memset(&s, 0x5a, sizeof s);
        s0 = s;
        assert_int_equal(proto_ingest_subscribe_decode(golden_sub, n, &s, &err), PROTO_ETRUNC);
        assert_int_equal(err.offset, (long)n);
        assert_memory_equal(&s, &s0, sizeof s);
    }
    uint8_t dg[132];
    memcpy(dg, golden_frame_hdr, 32);
    memcpy(dg + 32, golden_frame, 100);
    for (size_t n = 0; n < sizeof dg; n++) {
        proto_ingest_hdr h, h0;
        memset(&h, 0x5a, sizeof h);
        h0 = h;
        assert_int_equal(proto_ingest_hdr_decode(dg, n, &h, &err), PROTO_ETRUNC);
        assert_int_equal(err.offset, (long)n);
        assert_memory_equal(&h, &h0, sizeof h);
    }
    for (size_t n = 0; n < 32; n++) {
        proto_ingest_hdr h;
        assert_int_equal(proto_ingest_hdr_decode(golden_heartbeat, n, &h, &err), PROTO_ETRUNC);
        assert_int_equal(err.offset, (long)n);
    }
}

/* ---- corruption ---- */

static void check_error(int rc, const proto_error *err, size_t len)
{
    assert_true(rc == PROTO_ETRUNC || rc == PROTO_EFORMAT || rc == PROTO_EUNSUP);
    assert_true(err->msg[0] != '\0');
    assert_true(err->offset >= 0 && err->offset <= (long)len);
}

static void test_every_single_byte_corruption_fails_cleanly_or_decodes_valid(void **state)
{
    uint8_t buf[sizeof golden_frame];
    size_t ok_frames = 0, ok_descs = 0, bad = 0;
    for (size_t i = 0; i < sizeof golden_frame; i++)
        for (int v = 0; v < 256; v++) {
            if (v == golden_frame[i])
                continue;
            memcpy(buf, golden_frame, sizeof buf);
            buf[i] = (uint8_t)v;
            frame_store f, g;
            frame_store_init(&f);
            proto_error err = {0};
            int rc = proto_ingest_frame_decode(buf, sizeof buf, &f.f, &err);
            if (rc) {
                check_error(rc, &err, sizeof buf);
                bad++;
                continue;
            }
            /* Valid values: the encoder accepts them and they survive. */
            uint8_t re[256];
            int n = proto_ingest_frame_encode(&f.f, re, sizeof re, NULL);
            assert_int_equal(n, (int)sizeof buf);
            frame_store_init(&g);
            assert_int_equal(proto_ingest_frame_decode(re, (size_t)n, &g.f, NULL), 0);
            assert_true(frames_equal(&f.f, &g.f));
            ok_frames++;
        }
    uint8_t dbuf[sizeof golden_desc];
    for (size_t i = 0; i < sizeof golden_desc; i++)
        for (int v = 0; v < 256; v++) {
            if (v == golden_desc[i])
                continue;
            memcpy(dbuf, golden_desc, sizeof dbuf);
            dbuf[i] = (uint8_t)v;
            layout_store l;
            layout_store_init(&l);
            proto_error err = {0};
            int rc = proto_ingest_desc_decode(dbuf, sizeof dbuf, &l.l, &err);
            if (rc) {
                check_error(rc, &err, sizeof dbuf);
                bad++;
                continue;
            }
            uint8_t re[256];
            int n = proto_ingest_desc_encode(&l.l, re, sizeof re, NULL);
            assert_int_equal(n, (int)sizeof dbuf);
            assert_memory_equal(re, dbuf, sizeof dbuf);
            ok_descs++;
        }
    /* Datagram header corruptions through the reassembler. */
    uint8_t dg[132];
    for (size_t i = 0; i < 32; i++)
        for (int v = 0; v < 256; v++) {
            memcpy(dg, golden_frame_hdr, 32);
            memcpy(dg + 32, golden_frame, 100);
            dg[i] = (uint8_t)v;
            proto_ingest_hdr h;
            proto_error err = {0};
            int rc = proto_ingest_hdr_decode(dg, sizeof dg, &h, &err);
            if (rc) {
                check_error(rc, &err, sizeof dg);
                continue;
            }
            assert_true(h.payload_len <= h.total_len && h.frag_index < h.frag_count);
            assert_true(h.frag_offset + h.payload_len <= h.total_len);
        }
    /* Corruptions of the first 100 bytes that still decode are real: e.g. a
     * changed frame number or coordinate mantissa. */
    assert_true(ok_frames > 1000);
    assert_true(ok_descs > 100);
    assert_true(bad > 1000);
}

/* ---- hostile values ---- */

static int frame_with(size_t at, const void *bytes, size_t n, proto_error *err)
{
    uint8_t buf[sizeof golden_frame];
    memcpy(buf, golden_frame, sizeof buf);
    memcpy(buf + at, bytes, n);
    frame_store f;
    frame_store_init(&f);
    memset(err, 0, sizeof *err);
    return proto_ingest_frame_decode(buf, sizeof buf, &f.f, err);
}

static void expect_frame(size_t at, const void *bytes, size_t n, int rc, long off, const char *msg)
{
    proto_error err;
    assert_int_equal(frame_with(at, bytes, n, &err), rc);
    assert_int_equal(err.offset, off);
    if (msg)
        assert_string_equal(err.msg, msg);
}

static void test_frame_rejects_hostile_values(void **state)
{
    uint8_t f4[4];
    /* Marker 0 of Col starts at 45: x, y, z, flags at 45, 49, 53, 57. */
    put_f32(f4, NAN);
    expect_frame(45, f4, 4, PROTO_EFORMAT, 45, "subject 0 marker 0: coordinate x is not finite");
    put_f32(f4, INFINITY);
    expect_frame(49, f4, 4, PROTO_EFORMAT, 49, "subject 0 marker 0: coordinate y is not finite");
    put_f32(f4, -INFINITY);
    expect_frame(53, f4, 4, PROTO_EFORMAT, 53, NULL);
    put_f32(f4, 1.0e6f);
    expect_frame(53, f4, 4, 0, 0, NULL);
    put_f32(f4, 1.001e6f);
    expect_frame(53, f4, 4, PROTO_EFORMAT, 53, "subject 0 marker 0: coordinate z is over 1e6 mm");
    /* The occluded marker's coordinates (58..69) are ignored, even NaN. */
    put_f32(f4, NAN);
    expect_frame(58, f4, 4, 0, 0, NULL);
    /* Unlabelled at 88. */
    put_f32(f4, -2e6f);
    expect_frame(88, f4, 4, PROTO_EFORMAT, 88, "unlabelled marker: coordinate x is over 1e6 mm");
    /* Flags. */
    uint8_t b = 0x02;
    expect_frame(57, &b, 1, PROTO_EFORMAT, 57, "subject 0 marker 0: reserved flag bits 0x02");
    /* Rate at 8. */
    double r;
    uint8_t r8[8];
    const double rates[] = {0.0, -100.0, 10000.5, NAN, INFINITY};
    for (size_t i = 0; i < sizeof rates / sizeof rates[0]; i++) {
        r = rates[i];
        memcpy(r8, &r, 8);
        expect_frame(8, r8, 8, PROTO_EFORMAT, 8, "frame rate is not in (0, 10000] Hz");
    }
    /* Timecode at 16: h m s f, subframe 20, standard 22, reserved 23. */
    uint8_t tc[8];
    const struct {
        uint8_t b[8];
        int rc;
    } tcs[] = {
        {{24, 0, 0, 0, 0, 0, 2, 0}, PROTO_EFORMAT},
        {{23, 59, 59, 24, 0, 0, 2, 0}, 0},
        {{0, 60, 0, 0, 0, 0, 2, 0}, PROTO_EFORMAT},
        {{0, 0, 60, 0, 0, 0, 2, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 25, 0, 0, 2, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 3, 4, 0, 2, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 3, 3, 0, 2, 0}, 0},
        {{0, 0, 0, 0, 0, 0, 8, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 0, 0, 0, 2, 1}, PROTO_EFORMAT},
        {{0, 0, 0, 0, 0, 0, 0, 0}, 0},
        {{0, 0, 0, 1, 0, 0, 0, 0}, PROTO_EFORMAT},
        {{0, 1, 0, 0, 0, 0, 3, 0}, PROTO_EFORMAT},
        {{0, 1, 0, 1, 0, 0, 3, 0}, PROTO_EFORMAT},
        {{0, 1, 0, 2, 0, 0, 3, 0}, 0},
        {{0, 10, 0, 0, 0, 0, 3, 0}, 0},
        {{0, 1, 1, 0, 0, 0, 3, 0}, 0},
        {{0, 0, 0, 29, 0, 0, 3, 0}, 0},
        {{0, 0, 0, 30, 0, 0, 3, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 59, 1, 0, 7, 0}, 0},
        {{0, 0, 0, 59, 2, 0, 7, 0}, PROTO_EFORMAT},
        {{0, 0, 0, 23, 4, 0, 1, 0}, 0},
        {{0, 0, 0, 23, 5, 0, 1, 0}, PROTO_EFORMAT},
    };
    for (size_t i = 0; i < sizeof tcs / sizeof tcs[0]; i++) {
        memcpy(tc, tcs[i].b, 8);
        proto_error err;
        int rc = frame_with(16, tc, 8, &err);
        if (rc != tcs[i].rc)
            fail_msg("timecode case %zu: rc %d (%s)", i, rc, err.msg);
        if (rc)
            assert_true(err.offset >= 16 && err.offset <= 23);
    }
    /* Counts: stage count at 32, subject count at 41, unlabelled at 86. */
    b = 17;
    expect_frame(32, &b, 1, PROTO_EFORMAT, 32, "17 latency stages (limit 16)");
    uint8_t c2[2] = {0x01, 0x01};
    expect_frame(41, c2, 2, PROTO_EFORMAT, 41, "257 subjects (limit 256)");
    c2[0] = 9, c2[1] = 0;
    expect_frame(41, c2, 2, PROTO_EUNSUP, 41, "9 subjects, more than the 8 this receiver holds");
    c2[0] = 0xff, c2[1] = 0xff;
    expect_frame(43, c2, 2, PROTO_EFORMAT, 43, "subject 0 has 65535 markers (limit 1024)");
    c2[0] = 0x01, c2[1] = 0x10;
    expect_frame(86, c2, 2, PROTO_EFORMAT, 86, "4097 unlabelled markers (limit 4096)");
    c2[0] = 33, c2[1] = 0;
    expect_frame(86, c2, 2, PROTO_EUNSUP, 86, NULL);
    c2[0] = 2, c2[1] = 0;
    expect_frame(86, c2, 2, PROTO_ETRUNC, 100, "message ends inside the unlabelled markers");
    /* Stage name: length 0, 64, invalid UTF-8, NUL, control. */
    b = 0;
    expect_frame(33, &b, 1, PROTO_EFORMAT, 33, "a latency stage name length 0 is not in 1..63");
    b = 64;
    expect_frame(33, &b, 1, PROTO_EFORMAT, 33, "a latency stage name length 64 is not in 1..63");
    const uint8_t bad_names[][3] = {{0xc0, 0x80, 'x'}, {0xed, 0xa0, 0x80}, {'a', 0, 'b'},
                                    {'a', 0x1f, 'b'},  {0x80, 'a', 'b'},   {0xe2, 0x82, 'x'}};
    for (size_t i = 0; i < sizeof bad_names / sizeof bad_names[0]; i++)
        expect_frame(34, bad_names[i], 3, PROTO_EFORMAT, 34,
                     "a latency stage name is not UTF-8 text without control characters");
    const uint8_t good_name[3] = {0xe2, 0x82, 0xac}; /* U+20AC */
    expect_frame(34, good_name, 3, 0, 0, NULL);

    /* Trailing bytes. */
    uint8_t longer[sizeof golden_frame + 1];
    memcpy(longer, golden_frame, sizeof golden_frame);
    longer[100] = 0;
    frame_store f;
    frame_store_init(&f);
    proto_error err;
    assert_int_equal(proto_ingest_frame_decode(longer, sizeof longer, &f.f, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 100);
    assert_string_equal(err.msg, "1 trailing bytes after the message");
}

static void test_desc_rejects_hostile_values(void **state)
{
    layout_store l;
    proto_error err;
    uint8_t buf[64];
    const struct {
        size_t at;
        uint8_t b[4];
        size_t n;
        int rc;
        long off;
    } cases[] = {
        {4, {0x01, 0x01}, 2, PROTO_EFORMAT, 4},           /* 257 subjects */
        {4, {0x09, 0x00}, 2, PROTO_EUNSUP, 4},            /* over capacity 8 */
        {6, {0x00}, 1, PROTO_EFORMAT, 6},                 /* empty subject name */
        {6, {0x40}, 1, PROTO_EFORMAT, 6},                 /* 64-byte name */
        {7, {0xff}, 1, PROTO_EFORMAT, 7},                 /* invalid UTF-8 */
        {10, {0x01, 0x04}, 2, PROTO_EFORMAT, 10},         /* 1025 markers */
        {10, {0x41, 0x00}, 2, PROTO_EUNSUP, 10},          /* 65 markers, capacity 64 */
        {18, {'L', 'A', 'S', 'I'}, 4, PROTO_EFORMAT, 18}, /* duplicate marker */
        {23, {'C'}, 1, PROTO_EFORMAT, 22},                /* "C" is not "Col": fine, see below */
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        memcpy(buf, golden_desc, sizeof golden_desc);
        memcpy(buf + cases[i].at, cases[i].b, cases[i].n);
        layout_store_init(&l);
        memset(&err, 0, sizeof err);
        int rc = proto_ingest_desc_decode(buf, sizeof golden_desc, &l.l, &err);
        if (i == 8) {
            assert_int_equal(rc, 0);
            continue;
        }
        if (rc != cases[i].rc || err.offset != cases[i].off)
            fail_msg("desc case %zu: rc %d offset %ld (%s)", i, rc, err.offset, err.msg);
    }
    /* Duplicate subject: rename "B" to a one-byte copy of a 1-char name. */
    static const uint8_t dup[] = {0, 0, 0, 0, 2, 0, 1, 'A', 0, 0, 1, 'A', 0, 0};
    layout_store_init(&l);
    assert_int_equal(proto_ingest_desc_decode(dup, sizeof dup, &l.l, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 11);
    assert_string_equal(err.msg, "subject 1 repeats the name of subject 0");
    /* Capacity in total markers over subjects. */
    proto_ingest_subject_desc sd[2];
    proto_ingest_name mk[2];
    proto_ingest_layout small;
    proto_ingest_layout_init(&small, sd, 2, mk, 2);
    assert_int_equal(proto_ingest_desc_decode(golden_desc, sizeof golden_desc, &small, &err),
                     PROTO_EUNSUP);
    assert_int_equal(err.offset, 24);
    assert_int_equal(small.nsubjects, 0);
    /* An empty description is valid. */
    static const uint8_t empty[] = {1, 0, 0, 0, 0, 0};
    assert_int_equal(proto_ingest_desc_decode(empty, sizeof empty, &l.l, NULL), 0);
    assert_int_equal(l.l.nsubjects, 0);
    assert_int_equal(l.l.layout_id, 1);
}

static void test_encoders_refuse_what_decoders_reject(void **state)
{
    frame_store s;
    uint8_t buf[256];
    proto_error err;
    golden_frame_struct(&s);
    s.mk[0].y = NAN;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    s.un[0].z = 2e6f;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    s.f.rate = 0;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    s.f.tc.frames = 25;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    s.mk[2].flags = 0x80;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    s.subj[1].first_marker = 3;
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_frame_struct(&s);
    strcpy(s.f.stages[0].name, "");
    assert_int_equal(proto_ingest_frame_encode(&s.f, buf, sizeof buf, &err), PROTO_EINVAL);

    layout_store l;
    golden_layout(&l);
    memset(l.subj[0].name, 'a', sizeof l.subj[0].name); /* no NUL within 64 */
    assert_int_equal(proto_ingest_desc_encode(&l.l, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_layout(&l);
    strcpy(l.mk[1], "LASI");
    assert_int_equal(proto_ingest_desc_encode(&l.l, buf, sizeof buf, &err), PROTO_EINVAL);
    assert_string_equal(err.msg, "subject 0: marker 1 repeats marker 0");
    golden_layout(&l);
    strcpy(l.subj[1].name, "Col");
    assert_int_equal(proto_ingest_desc_encode(&l.l, buf, sizeof buf, &err), PROTO_EINVAL);
    golden_layout(&l);
    strcpy(l.mk[2], "\xc3\x28");
    assert_int_equal(proto_ingest_desc_encode(&l.l, buf, sizeof buf, &err), PROTO_EINVAL);

    proto_ingest_subscribe sub = {0};
    sub.query_len = 3;
    memcpy(sub.query, "a\nb", 4);
    assert_int_equal(proto_ingest_subscribe_encode(&sub, buf, sizeof buf), PROTO_EINVAL);
    sub.query_len = PROTO_INGEST_QUERY_MAX + 1;
    assert_int_equal(proto_ingest_subscribe_encode(&sub, buf, sizeof buf), PROTO_EINVAL);
}

static void test_subscribe_rejects_hostile_values(void **state)
{
    proto_error err;
    proto_ingest_subscribe s;
    uint8_t buf[32];
    memcpy(buf, golden_sub, sizeof golden_sub);
    buf[4] = 0x01, buf[5] = 0x04; /* 1025 */
    assert_int_equal(proto_ingest_subscribe_decode(buf, sizeof golden_sub, &s, &err),
                     PROTO_EFORMAT);
    assert_int_equal(err.offset, 4);
    memcpy(buf, golden_sub, sizeof golden_sub);
    buf[10] = 0;
    assert_int_equal(proto_ingest_subscribe_decode(buf, sizeof golden_sub, &s, &err),
                     PROTO_EFORMAT);
    assert_int_equal(err.offset, 6);
    memcpy(buf, golden_sub, sizeof golden_sub);
    buf[5] = 0;
    buf[4] = 0x15; /* one byte short: trailing byte */
    assert_int_equal(proto_ingest_subscribe_decode(buf, sizeof golden_sub, &s, &err),
                     PROTO_EFORMAT);
    assert_int_equal(err.offset, 27);
}

/* The optional flags after the query: an old subscriber's message (no
 * flags) decodes with flags 0 and is encoded byte for byte as before; the
 * filtered bit round-trips as 4 little-endian bytes; unknown bits, and a
 * tail of other than 4 bytes, are refused where they are. */
static void test_subscribe_flags_are_optional_and_strict(void **state)
{
    proto_error err;
    proto_ingest_subscribe s = {.lease_ms = 5000};
    strcpy(s.query, "units=mm&axes=yup-left");
    s.query_len = strlen(s.query);
    s.flags = PROTO_INGEST_SUB_F_FILTERED;
    uint8_t buf[64];
    int n = proto_ingest_subscribe_encode(&s, buf, sizeof buf);
    assert_int_equal(n, (int)sizeof golden_sub + 4);
    assert_memory_equal(buf, golden_sub, sizeof golden_sub);
    static const uint8_t flags_le[4] = {0x01, 0x00, 0x00, 0x00};
    assert_memory_equal(buf + sizeof golden_sub, flags_le, 4);
    assert_int_equal(proto_ingest_subscribe_encode(&s, buf, sizeof golden_sub + 3), PROTO_ETRUNC);
    proto_ingest_subscribe d;
    memset(&d, 0x5a, sizeof d);
    assert_int_equal(proto_ingest_subscribe_decode(buf, (size_t)n, &d, &err), 0);
    assert_int_equal(d.flags, PROTO_INGEST_SUB_F_FILTERED);
    assert_int_equal(d.lease_ms, 5000);
    assert_string_equal(d.query, "units=mm&axes=yup-left");
    /* the old message: flags 0 */
    memset(&d, 0x5a, sizeof d);
    assert_int_equal(proto_ingest_subscribe_decode(golden_sub, sizeof golden_sub, &d, &err), 0);
    assert_int_equal(d.flags, 0);
    /* 1..3 bytes of a tail: trailing garbage at the end of the query */
    for (size_t k = 1; k < 4; k++) {
        proto_ingest_subscribe d0;
        memset(&d, 0x5a, sizeof d);
        d0 = d;
        assert_int_equal(proto_ingest_subscribe_decode(buf, sizeof golden_sub + k, &d, &err),
                         PROTO_EFORMAT);
        assert_int_equal(err.offset, (long)sizeof golden_sub);
        assert_memory_equal(&d, &d0, sizeof d);
    }
    /* 5 bytes: not a flags field either, trailing bytes after the query */
    buf[n] = 0;
    assert_int_equal(proto_ingest_subscribe_decode(buf, (size_t)n + 1, &d, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, (long)sizeof golden_sub);
    /* an unknown bit: unsupported, named at the flags */
    buf[sizeof golden_sub + 1] = 0x80;
    memset(&d, 0x5a, sizeof d);
    proto_ingest_subscribe d1 = d;
    assert_int_equal(proto_ingest_subscribe_decode(buf, (size_t)n, &d, &err), PROTO_EUNSUP);
    assert_int_equal(err.offset, (long)sizeof golden_sub);
    assert_memory_equal(&d, &d1, sizeof d);
    s.flags = 0x2;
    assert_int_equal(proto_ingest_subscribe_encode(&s, buf, sizeof buf), PROTO_EINVAL);
}

static void test_text_validation_follows_utf8(void **state)
{
    const struct {
        const char *s;
        bool ok;
    } cases[] = {
        {"LASI", true},
        {"Jos\xc3\xa9", true},
        {"\xe6\x97\xa5\xe6\x9c\xac", true},
        {"\xf0\x9f\x98\x80", true},
        {"\xc0\xaf", false},
        {"\xe0\x80\xaf", false},
        {"\xf0\x80\x80\xaf", false},
        {"\xed\xb0\x80", false},
        {"\xf4\x90\x80\x80", false},
        {"\xf8\x88\x80\x80\x80", false},
        {"\xc2", false},
        {"a\x7f", false},
        {"\xc2\x85", false},
        {"\xc2\xa0", true},
        {"tab\there", false},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++)
        if (proto_ingest_text_valid((const uint8_t *)cases[i].s, strlen(cases[i].s)) != cases[i].ok)
            fail_msg("text case %zu", i);
}

static uint8_t *mkdg(uint8_t *dg, uint8_t type, uint64_t session, uint32_t seq, uint16_t idx,
                     uint16_t count, uint32_t total, uint32_t off)
{
    proto_ingest_hdr h = {.version = 1,
                          .type = type,
                          .session = session,
                          .seq = seq,
                          .frag_index = idx,
                          .frag_count = count,
                          .total_len = total,
                          .frag_offset = off};
    proto_ingest_hdr_encode(&h, dg);
    return dg;
}

static void expect_hdr(const uint8_t *dg, size_t len, int rc, long off)
{
    proto_ingest_hdr h;
    proto_error err = {0};
    int got = proto_ingest_hdr_decode(dg, len, &h, &err);
    if (got != rc || (rc && err.offset != off))
        fail_msg("hdr: rc %d offset %ld (%s), want %d at %ld", got, err.offset, err.msg, rc, off);
}

static void test_header_rejects_hostile_values(void **state)
{
    uint8_t dg[1300];
    memset(dg, 0xab, sizeof dg);
    mkdg(dg, 2, 1, 0, 0, 1, 100, 0);
    expect_hdr(dg, 132, 0, 0);
    dg[0] = 'b';
    expect_hdr(dg, 132, PROTO_EFORMAT, 0);
    expect_hdr(dg, 3, PROTO_ETRUNC, 3);
    dg[0] = 'B';
    dg[4] = 2;
    expect_hdr(dg, 132, PROTO_EUNSUP, 4);
    dg[4] = 1;
    dg[5] = 8;
    expect_hdr(dg, 132, PROTO_EUNSUP, 5);
    dg[5] = 0;
    expect_hdr(dg, 132, PROTO_EFORMAT, 5);
    mkdg(dg, 2, 1, 0, 0, 1, 100, 0);
    dg[6] = 31;
    expect_hdr(dg, 132, PROTO_EFORMAT, 6);
    dg[6] = 200;
    expect_hdr(dg, 132, PROTO_ETRUNC, 132);
    /* A newer sender's 40-byte header: the 8 extra bytes are skipped. */
    dg[6] = 40;
    proto_ingest_hdr h;
    assert_int_equal(proto_ingest_hdr_decode(dg, 140, &h, NULL), 0);
    assert_ptr_equal(h.payload, dg + 40);
    assert_int_equal(h.payload_len, 100);
    mkdg(dg, 2, 0, 0, 0, 1, 100, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 8);
    mkdg(dg, 2, 1, 0, 1, 1, 100, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 20);
    mkdg(dg, 2, 1, 0, 0, 0, 100, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 22);
    mkdg(dg, 2, 1, 0, 0, 65, 100, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 22);
    mkdg(dg, 2, 1, 0, 3, 3, 100, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 20);
    mkdg(dg, 2, 1, 0, 0, 1, PROTO_INGEST_MSG_MAX + 1, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 24);
    mkdg(dg, 2, 1, 0, 0, 1, 100, 4);
    expect_hdr(dg, 132, PROTO_EFORMAT, 28);
    mkdg(dg, 2, 1, 0, 0, 1, 99, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 131); /* trailing byte */
    mkdg(dg, 2, 1, 0, 0, 1, 1169, 0);
    expect_hdr(dg, 1201, PROTO_EFORMAT, 1200);
    mkdg(dg, 3, 1, 0, 0, 2, 200, 0);
    expect_hdr(dg, 132, PROTO_EFORMAT, 22); /* control message in fragments */
    /* Fragment geometry: 3 fragments of S = 100, total 250. */
    mkdg(dg, 2, 1, 0, 0, 3, 250, 0);
    expect_hdr(dg, 132, 0, 0);
    mkdg(dg, 2, 1, 0, 1, 3, 250, 100);
    expect_hdr(dg, 132, 0, 0);
    mkdg(dg, 2, 1, 0, 1, 3, 250, 99);
    expect_hdr(dg, 132, PROTO_EFORMAT, 28);
    mkdg(dg, 2, 1, 0, 0, 3, 300, 0);
    expect_hdr(dg, 132, 0, 0);
    mkdg(dg, 2, 1, 0, 0, 3, 301, 0); /* would need 4 fragments of 100 */
    expect_hdr(dg, 132, PROTO_EFORMAT, 24);
    mkdg(dg, 2, 1, 0, 0, 3, 200, 0); /* would need only 2 */
    expect_hdr(dg, 132, PROTO_EFORMAT, 24);
    mkdg(dg, 2, 1, 0, 2, 3, 250, 200);
    expect_hdr(dg, 32 + 50, 0, 0);
    expect_hdr(dg, 32 + 49, PROTO_ETRUNC, 81);
    expect_hdr(dg, 32 + 51, PROTO_EFORMAT, 82); /* offset + len > total */
    /* Found by fuzz_ingest: a last fragment starting past the message
     * length reported a negative offset. */
    mkdg(dg, 2, 1, 0, 1, 2, 583, 1178);
    expect_hdr(dg, 32 + 79, PROTO_EFORMAT, 28);
    mkdg(dg, 2, 1, 0, 2, 3, 251, 201);
    expect_hdr(dg, 32 + 50, PROTO_EFORMAT, 28); /* 201 is not 2*S */
    mkdg(dg, 2, 1, 0, 2, 3, 130, 20);           /* S = 10, last holds 110 > S */
    expect_hdr(dg, 32 + 110, PROTO_EFORMAT, 28);
    mkdg(dg, 2, 1, 0, 1, 2, 100, 100);
    expect_hdr(dg, 32, PROTO_ETRUNC, 32); /* empty last fragment */
}

/* ---- fragmentation and reassembly ---- */

typedef struct big {
    frame_store fs;
    uint8_t msg[PROTO_INGEST_MSG_MAX];
    size_t len;
    uint8_t dg[PROTO_INGEST_FRAGS_MAX][1200];
    size_t dlen[PROTO_INGEST_FRAGS_MAX];
    int n;
} big;

/* A deterministic frame of nm markers in 3 subjects, fragmented at mtu. */
static void make_big(big *b, size_t nm, uint32_t seed, uint64_t session, uint32_t seq, size_t mtu)
{
    frame_store_init(&b->fs);
    proto_ingest_frame *f = &b->fs.f;
    f->layout_id = 3;
    f->frame_number = seed;
    f->rate = 250;
    f->tc = (proto_ingest_timecode){10, 20, 30, 12, 9, PROTO_TC_25};
    f->capture_ns = 1700000000000000000ull + seed;
    f->nsubjects = 3;
    size_t per = nm / 3;
    for (size_t s = 0; s < 3; s++) {
        b->fs.subj[s].first_marker = s * per;
        b->fs.subj[s].nmarkers = s == 2 ? nm - 2 * per : per;
    }
    f->nmarkers = nm;
    uint32_t x = seed * 2654435761u + 1;
    for (size_t i = 0; i < nm; i++) {
        x = x * 1664525u + 1013904223u;
        b->fs.mk[i] = (proto_ingest_marker){(float)(x % 4000) - 2000.0f, (float)(x >> 20),
                                            (float)(x % 977) * 0.25f, (uint8_t)(x % 7 == 0)};
        if (b->fs.mk[i].flags)
            b->fs.mk[i].x = b->fs.mk[i].y = b->fs.mk[i].z = 0;
    }
    int n = proto_ingest_frame_encode(f, b->msg, sizeof b->msg, NULL);
    assert_true(n > 0);
    b->len = (size_t)n;
    b->n = proto_ingest_fragment_into(PROTO_INGEST_T_FRAME, session, seq, b->msg, b->len, mtu,
                                      &b->dg[0][0], 1200, b->dlen, PROTO_INGEST_FRAGS_MAX);
    assert_true(b->n >= 1);
}

static proto_reasm *new_reasm(size_t slots, size_t max_age)
{
    proto_reasm_config cfg = {slots, PROTO_INGEST_MSG_MAX, (uint32_t)max_age};
    proto_reasm *r = NULL;
    assert_int_equal(proto_reasm_new(&cfg, &r), 0);
    return r;
}

static void check_invariant(const proto_reasm *r)
{
    const proto_reasm_stats *s = proto_reasm_stats_get(r);
    assert_int_equal(s->datagrams, s->fragments + s->duplicates + s->late + s->malformed +
                                       s->too_big + s->stale_session);
}

static int push(proto_reasm *r, const big *b, int i, proto_ingest_msg *m)
{
    proto_error err;
    int rc = proto_reasm_push(r, b->dg[i], b->dlen[i], m, &err);
    if (rc < 0)
        fail_msg("push fragment %d: %s at %ld", i, err.msg, err.offset);
    return rc;
}

static void test_fragmenter_cuts_equal_pieces(void **state)
{
    static big b;
    make_big(&b, 300, 1, 77, 0, 0);
    assert_int_equal(b.len, 43 + 300 * 13);
    assert_int_equal(b.n, 4); /* 3943 bytes: 3 x 1168 + 439 */
    assert_int_equal(proto_ingest_fragment_count(b.len, 0), 4);
    for (int i = 0; i < 3; i++)
        assert_int_equal(b.dlen[i], 1200);
    assert_int_equal(b.dlen[3], 32 + b.len - 3 * 1168);
    for (int i = 0; i < 4; i++) {
        proto_ingest_hdr h;
        assert_int_equal(proto_ingest_hdr_decode(b.dg[i], b.dlen[i], &h, NULL), 0);
        assert_int_equal(h.frag_index, i);
        assert_int_equal(h.frag_count, 4);
        assert_int_equal(h.frag_offset, i * 1168);
        assert_int_equal(h.total_len, b.len);
        assert_memory_equal(h.payload, b.msg + i * 1168, h.payload_len);
    }
    /* Small mtu; too many fragments; too few buffers; bad mtu. */
    assert_int_equal(proto_ingest_fragment_count(b.len, 200), 24);
    assert_int_equal(proto_ingest_fragment_count(PROTO_INGEST_MSG_MAX, 0), 64);
    assert_int_equal(proto_ingest_fragment_count(PROTO_INGEST_MSG_MAX + 1, 0), PROTO_EINVAL);
    assert_int_equal(proto_ingest_fragment_count(100 * 64 + 1, 132), PROTO_EINVAL);
    assert_int_equal(proto_ingest_fragment_count(10, 32), PROTO_EINVAL);
    assert_int_equal(proto_ingest_fragment_count(10, 1201), PROTO_EINVAL);
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_FRAME, 1, 0, b.msg, b.len, 0,
                                                &b.dg[0][0], 1200, b.dlen, 3),
                     PROTO_ETRUNC);
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_FRAME, 0, 0, b.msg, b.len, 0,
                                                &b.dg[0][0], 1200, b.dlen, 8),
                     PROTO_EINVAL);
    assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_SUBSCRIBE, 1, 0, b.msg, 1169, 0,
                                                &b.dg[0][0], 1200, b.dlen, 8),
                     PROTO_EINVAL);
}

typedef struct collect {
    int calls, stop_at;
    size_t bytes;
    proto_reasm *r;
    int completed;
} collect;

static int collect_cb(const uint8_t *dg, size_t len, void *arg)
{
    collect *c = arg;
    c->calls++;
    c->bytes += len;
    assert_true(len <= 200);
    proto_ingest_msg m;
    int rc = proto_reasm_push(c->r, dg, len, &m, NULL);
    assert_true(rc >= 0);
    c->completed += rc;
    return c->calls == c->stop_at ? 42 : 0;
}

static void test_fragmenter_callback_delivers_and_stops(void **state)
{
    static big b;
    make_big(&b, 60, 2, 5, 9, 0);
    collect c = {0, 0, 0, new_reasm(2, 8), 0};
    int n = proto_ingest_fragment(PROTO_INGEST_T_FRAME, 5, 9, b.msg, b.len, 200, collect_cb, &c);
    assert_int_equal(n, (int)((b.len + 167) / 168));
    assert_int_equal(c.calls, n);
    assert_int_equal(c.bytes, b.len + 32 * (size_t)n);
    assert_int_equal(c.completed, 1);
    c.calls = 0;
    c.stop_at = 2;
    assert_int_equal(
        proto_ingest_fragment(PROTO_INGEST_T_FRAME, 5, 10, b.msg, b.len, 200, collect_cb, &c), 42);
    assert_int_equal(c.calls, 2);
    proto_reasm_free(c.r);
}

static void test_reasm_completes_every_permutation_of_four_fragments(void **state)
{
    static big b;
    make_big(&b, 300, 3, 99, 0, 0);
    assert_int_equal(b.n, 4);
    int perm[4] = {0, 1, 2, 3};
    proto_reasm *r = new_reasm(4, 16);
    uint32_t seq = 0;
    int count = 0;
    /* Heap's algorithm over the 24 orders. */
    int c[4] = {0};
    for (int i = 0;;) {
        /* Re-stamp the sequence number so each order is a new message. */
        for (int k = 0; k < 4; k++) {
            b.dg[k][16] = (uint8_t)seq;
            b.dg[k][17] = (uint8_t)(seq >> 8);
        }
        proto_ingest_msg m;
        for (int k = 0; k < 4; k++) {
            int rc = push(r, &b, perm[k], &m);
            assert_int_equal(rc, k == 3 ? 1 : 0);
        }
        assert_int_equal(m.len, b.len);
        assert_int_equal(m.seq, seq);
        assert_int_equal(m.frag_count, 4);
        assert_int_equal(m.type, PROTO_INGEST_T_FRAME);
        assert_memory_equal(m.payload, b.msg, b.len);
        frame_store d;
        frame_store_init(&d);
        assert_int_equal(proto_ingest_frame_decode(m.payload, m.len, &d.f, NULL), 0);
        assert_true(frames_equal(&d.f, &b.fs.f));
        count++;
        seq++;
        while (i < 4 && c[i] >= i) {
            c[i] = 0;
            i++;
        }
        if (i >= 4)
            break;
        int j = i % 2 ? c[i] : 0;
        int t = perm[j];
        perm[j] = perm[i];
        perm[i] = t;
        c[i]++;
        i = 1;
    }
    assert_int_equal(count, 24);
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    assert_int_equal(st->messages, 24);
    assert_int_equal(st->fragmented, 24);
    assert_int_equal(st->fragments, 96);
    assert_int_equal(st->dropped, 0);
    assert_int_equal(st->duplicates, 0);
    assert_int_equal(proto_reasm_pending(r), 0);
    check_invariant(r);
    proto_reasm_free(r);
}

static void test_reasm_ignores_duplicates(void **state)
{
    static big b;
    make_big(&b, 200, 4, 99, 0, 0);
    assert_int_equal(b.n, 3);
    proto_reasm *r = new_reasm(4, 16);
    proto_ingest_msg m;
    int got = 0;
    const int order[] = {0, 0, 2, 0, 2, 1, 1, 2, 0};
    for (size_t k = 0; k < sizeof order / sizeof order[0]; k++)
        got += push(r, &b, order[k], &m);
    assert_int_equal(got, 1);
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    assert_int_equal(st->messages, 1);
    assert_int_equal(st->fragments, 3);
    assert_int_equal(st->duplicates, 6);
    /* A duplicated unfragmented datagram is delivered once. */
    uint8_t dg[132];
    mkdg(dg, 2, 99, 1, 0, 1, 100, 0);
    memcpy(dg + 32, golden_frame, 100);
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, NULL), 1);
    assert_ptr_equal(m.payload, dg + 32);
    assert_int_equal(m.len, 100);
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, NULL), 0);
    assert_int_equal(st->duplicates, 7);
    assert_int_equal(st->messages, 2);
    check_invariant(r);
    proto_reasm_free(r);
}

static void test_reasm_counts_loss_and_late_fragments(void **state)
{
    static big a, b;
    proto_reasm *r = new_reasm(4, 3);
    proto_ingest_msg m;
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    make_big(&a, 200, 5, 7, 10, 0); /* seq 10 loses fragment 1 */
    assert_int_equal(push(r, &a, 0, &m), 0);
    assert_int_equal(push(r, &a, 2, &m), 0);
    assert_int_equal(proto_reasm_pending(r), 1);
    /* Messages 11 and 12 complete; 10 is still waiting (age 2 < 3). */
    for (uint32_t s = 11; s <= 12; s++) {
        make_big(&b, 200, s, 7, s, 0);
        for (int i = 0; i < b.n; i++)
            push(r, &b, i, &m);
    }
    assert_int_equal(st->messages, 2);
    assert_int_equal(proto_reasm_pending(r), 1);
    /* Message 13 starts: 10 is now 3 behind and is dropped. */
    make_big(&b, 200, 13, 7, 13, 0);
    assert_int_equal(push(r, &b, 0, &m), 0);
    assert_int_equal(st->dropped, 1);
    assert_int_equal(proto_reasm_pending(r), 1);
    /* The lost fragment turns up: late, ignored, no new slot. */
    assert_int_equal(push(r, &a, 1, &m), 0);
    assert_int_equal(st->late, 1);
    assert_int_equal(proto_reasm_pending(r), 1);
    /* A fragment of completed message 12 is a duplicate. */
    make_big(&b, 200, 12, 7, 12, 0);
    assert_int_equal(push(r, &b, 1, &m), 0);
    assert_int_equal(st->duplicates, 1);
    /* A fragment 100 messages old is late. */
    make_big(&b, 200, 1, 7, 13 - 100, 0);
    assert_int_equal(push(r, &b, 0, &m), 0);
    assert_int_equal(st->late, 2);
    check_invariant(r);
    proto_reasm_free(r);
}

static void test_reasm_evicts_the_oldest_when_slots_run_out(void **state)
{
    static big m1, m2, m3;
    proto_reasm *r = new_reasm(2, 64);
    proto_ingest_msg m;
    make_big(&m1, 200, 1, 7, 1, 0);
    make_big(&m2, 200, 2, 7, 2, 0);
    make_big(&m3, 200, 3, 7, 3, 0);
    push(r, &m2, 0, &m);
    push(r, &m1, 0, &m);
    push(r, &m3, 0, &m); /* evicts 1, the oldest, not 2 */
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    assert_int_equal(st->dropped, 1);
    assert_int_equal(push(r, &m1, 1, &m), 0);
    assert_int_equal(st->late, 1);
    assert_int_equal(push(r, &m2, 1, &m), 0);
    assert_int_equal(push(r, &m2, 2, &m), 1);
    assert_int_equal(m.seq, 2);
    assert_int_equal(push(r, &m3, 2, &m), 0);
    assert_int_equal(push(r, &m3, 1, &m), 1);
    assert_int_equal(m.seq, 3);
    assert_memory_equal(m.payload, m3.msg, m3.len);
    check_invariant(r);
    proto_reasm_free(r);
}

static void test_reasm_rejects_inconsistent_and_oversized_fragments(void **state)
{
    proto_reasm_config cfg = {2, 1000, 8};
    uint8_t mem[4096] __attribute__((aligned(16)));
    proto_reasm *r;
    assert_true(proto_reasm_size(&cfg) <= sizeof mem);
    assert_int_equal(proto_reasm_init(mem, sizeof mem, &cfg, &r), 0);
    assert_int_equal(proto_reasm_init(mem, 10, &cfg, &r), PROTO_EINVAL);
    proto_reasm_config bad = {0, 1000, 8};
    assert_int_equal(proto_reasm_size(&bad), 0);
    bad = (proto_reasm_config){2, 1000, 65};
    assert_int_equal(proto_reasm_size(&bad), 0);

    uint8_t dg[1200];
    memset(dg, 0x11, sizeof dg);
    proto_ingest_msg m;
    proto_error err;
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    mkdg(dg, 2, 5, 0, 0, 3, 250, 0);
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, &err), 0);
    mkdg(dg, 2, 5, 0, 1, 3, 260, 100); /* another total */
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 24);
    mkdg(dg, 1, 5, 0, 1, 3, 250, 100); /* another type */
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 5);
    mkdg(dg, 2, 5, 0, 1, 4, 350, 100); /* another count */
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 22);
    mkdg(dg, 2, 5, 0, 2, 3, 250, 180); /* last fragment: S = 90, not 100 */
    assert_int_equal(proto_reasm_push(r, dg, 32 + 70, &m, &err), PROTO_EFORMAT);
    assert_int_equal(err.offset, 24);
    mkdg(dg, 2, 5, 1, 0, 2, 1001, 0); /* over max_msg */
    assert_int_equal(proto_reasm_push(r, dg, 32 + 1000, &m, &err), PROTO_EUNSUP);
    assert_int_equal(err.offset, 24);
    assert_int_equal(proto_reasm_push(r, dg, 20, &m, &err), PROTO_ETRUNC);
    assert_int_equal(st->malformed, 5);
    assert_int_equal(st->too_big, 1);
    /* The first message still completes. */
    mkdg(dg, 2, 5, 0, 2, 3, 250, 200);
    assert_int_equal(proto_reasm_push(r, dg, 82, &m, &err), 0);
    mkdg(dg, 2, 5, 0, 1, 3, 250, 100);
    assert_int_equal(proto_reasm_push(r, dg, 132, &m, &err), 1);
    assert_int_equal(m.len, 250);
    check_invariant(r);
    proto_reasm_free(r); /* caller memory: a no-op */
}

static void test_reasm_resets_on_a_new_session(void **state)
{
    static big a, b;
    proto_reasm *r = new_reasm(4, 8);
    proto_ingest_msg m;
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    make_big(&a, 200, 1, 0xaaaa, 500, 0);
    make_big(&b, 200, 2, 0xbbbb, 0, 0);
    push(r, &a, 0, &m);
    assert_int_equal(st->sessions, 1);
    /* The sender restarts: its sequence starts again at 0. */
    assert_int_equal(push(r, &b, 0, &m), 0);
    assert_int_equal(st->sessions, 2);
    assert_int_equal(st->dropped, 1);
    /* A late datagram of the old session does not switch back. */
    assert_int_equal(push(r, &a, 1, &m), 0);
    assert_int_equal(st->stale_session, 1);
    assert_int_equal(push(r, &b, 1, &m), 0);
    assert_int_equal(push(r, &b, 2, &m), 1);
    assert_true(m.session == 0xbbbb);
    assert_int_equal(m.seq, 0);
    assert_int_equal(push(r, &a, 0, &m), 0);
    assert_int_equal(st->stale_session, 2);
    /* reset forgets everything, the replaced session too. */
    assert_int_equal(push(r, &b, 0, &m), 0); /* seq 0 again: a duplicate */
    assert_int_equal(st->duplicates, 1);
    proto_reasm_reset(r);
    assert_int_equal(st->dropped, 1);
    assert_int_equal(proto_reasm_pending(r), 0);
    assert_int_equal(push(r, &a, 1, &m), 0);
    assert_int_equal(st->sessions, 3);
    assert_int_equal(proto_reasm_pending(r), 1);
    check_invariant(r);
    proto_reasm_free(r);
}

static void test_reasm_handles_sequence_wrap(void **state)
{
    static big b;
    proto_reasm *r = new_reasm(2, 4);
    proto_ingest_msg m;
    for (uint32_t s = 0xfffffffeu, k = 0; k < 4; s++, k++) {
        make_big(&b, 200, k, 3, s, 0);
        push(r, &b, 2, &m);
        push(r, &b, 0, &m);
        assert_int_equal(push(r, &b, 1, &m), 1);
        assert_int_equal(m.seq, s);
    }
    const proto_reasm_stats *st = proto_reasm_stats_get(r);
    assert_int_equal(st->messages, 4);
    assert_int_equal(st->dropped + st->late + st->duplicates, 0);
    proto_reasm_free(r);
}

static void test_seqtrack_counts_gaps_reorders_duplicates(void **state)
{
    proto_seqtrack t;
    proto_seqtrack_init(&t);
    assert_int_equal(proto_seqtrack_push(&t, 1, 10), PROTO_SEQ_FIRST);
    assert_int_equal(proto_seqtrack_push(&t, 1, 11), PROTO_SEQ_NEXT);
    assert_int_equal(proto_seqtrack_push(&t, 1, 14), PROTO_SEQ_GAP);
    assert_int_equal(t.lost, 2);
    assert_int_equal(proto_seqtrack_push(&t, 1, 12), PROTO_SEQ_REORDERED);
    assert_int_equal(t.lost, 1);
    assert_int_equal(proto_seqtrack_push(&t, 1, 12), PROTO_SEQ_DUPLICATE);
    assert_int_equal(proto_seqtrack_push(&t, 1, 14), PROTO_SEQ_DUPLICATE);
    assert_int_equal(proto_seqtrack_push(&t, 1, 15), PROTO_SEQ_NEXT);
    assert_int_equal(proto_seqtrack_push(&t, 1, 15 - 64), PROTO_SEQ_LATE);
    assert_int_equal(proto_seqtrack_push(&t, 1, 15 - 63), PROTO_SEQ_REORDERED);
    assert_int_equal(t.lost, 0);
    /* A restart near the top of the range, then the wrap. */
    assert_int_equal(proto_seqtrack_push(&t, 2, 0xfffffffeu), PROTO_SEQ_RESTART);
    assert_int_equal(proto_seqtrack_push(&t, 2, 0xffffffffu), PROTO_SEQ_NEXT);
    assert_int_equal(proto_seqtrack_push(&t, 2, 0), PROTO_SEQ_NEXT);
    assert_int_equal(proto_seqtrack_push(&t, 2, 3), PROTO_SEQ_GAP);
    assert_int_equal(proto_seqtrack_push(&t, 2, 0xffffffffu), PROTO_SEQ_DUPLICATE);
    assert_int_equal(t.lost, 2);
    assert_int_equal(proto_seqtrack_push(&t, 3, 0), PROTO_SEQ_RESTART);
    assert_int_equal(proto_seqtrack_push(&t, 3, 1), PROTO_SEQ_NEXT);
    assert_int_equal(t.restarts, 2);
    assert_int_equal(t.received, 16);
    assert_int_equal(t.in_order, 5);
    assert_int_equal(t.reordered, 2);
    assert_int_equal(t.duplicates, 3);
    assert_int_equal(t.late, 1);
    assert_int_equal(t.lost, 2);
}

static void test_random_frames_round_trip_through_fragments(void **state)
{
    static big b;
    proto_reasm *r = new_reasm(3, 8);
    for (uint32_t s = 0; s < 200; s++) {
        size_t nm = 3 + (s * 37) % 390;
        size_t mtu = 40 + (s * 131) % 1161;
        if (proto_ingest_fragment_count(43 + nm * 13, mtu) < 0)
            mtu = 1200;
        make_big(&b, nm, s, 1234, s, mtu);
        proto_ingest_msg m;
        int got = 0;
        for (int i = b.n - 1; i >= 0; i--) /* reversed order */
            got += push(r, &b, i, &m);
        assert_int_equal(got, 1);
        frame_store d;
        frame_store_init(&d);
        assert_int_equal(proto_ingest_frame_decode(m.payload, m.len, &d.f, NULL), 0);
        assert_true(frames_equal(&d.f, &b.fs.f));
    }
    assert_int_equal(proto_reasm_stats_get(r)->messages, 200);
    proto_reasm_free(r);
}

static void test_heap_helpers_hold_their_capacity(void **state)
{
    proto_ingest_layout *l = proto_ingest_layout_new(2, 3);
    assert_non_null(l);
    assert_int_equal(proto_ingest_desc_decode(golden_desc, sizeof golden_desc, l, NULL), 0);
    assert_string_equal(l->markers[2], "X");
    proto_ingest_layout_free(l);
    proto_ingest_frame *f = proto_ingest_frame_new(2, 3, 1);
    assert_non_null(f);
    assert_int_equal(proto_ingest_frame_decode(golden_frame, sizeof golden_frame, f, NULL), 0);
    assert_true(f->unlabelled[0].z == 3.0f);
    proto_ingest_frame_free(f);
    f = proto_ingest_frame_new(2, 2, 1);
    assert_int_equal(proto_ingest_frame_decode(golden_frame, sizeof golden_frame, f, NULL),
                     PROTO_EUNSUP);
    proto_ingest_frame_free(f);
    proto_ingest_layout_free(NULL);
    proto_ingest_frame_free(NULL);
    proto_reasm_free(NULL);
    assert_string_equal(proto_ingest_type_name(2), "frame");
    assert_string_equal(proto_ingest_type_name(9), "unknown");
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_header_golden_bytes_both_ways),
        cmocka_unit_test(test_desc_golden_bytes_both_ways),
        cmocka_unit_test(test_frame_golden_bytes_both_ways),
        cmocka_unit_test(test_frame_datagram_golden_via_fragmenter),
        cmocka_unit_test(test_subscribe_and_control_golden_bytes),
        cmocka_unit_test(test_query_iterator_splits_pairs),
        cmocka_unit_test(test_every_truncation_fails_with_its_offset),
        cmocka_unit_test(test_every_single_byte_corruption_fails_cleanly_or_decodes_valid),
        cmocka_unit_test(test_frame_rejects_hostile_values),
        cmocka_unit_test(test_desc_rejects_hostile_values),
        cmocka_unit_test(test_encoders_refuse_what_decoders_reject),
        cmocka_unit_test(test_subscribe_rejects_hostile_values),
        cmocka_unit_test(test_subscribe_flags_are_optional_and_strict),
        cmocka_unit_test(test_text_validation_follows_utf8),
        cmocka_unit_test(test_header_rejects_hostile_values),
        cmocka_unit_test(test_fragmenter_cuts_equal_pieces),
        cmocka_unit_test(test_fragmenter_callback_delivers_and_stops),
        cmocka_unit_test(test_reasm_completes_every_permutation_of_four_fragments),
        cmocka_unit_test(test_reasm_ignores_duplicates),
        cmocka_unit_test(test_reasm_counts_loss_and_late_fragments),
        cmocka_unit_test(test_reasm_evicts_the_oldest_when_slots_run_out),
        cmocka_unit_test(test_reasm_rejects_inconsistent_and_oversized_fragments),
        cmocka_unit_test(test_reasm_resets_on_a_new_session),
        cmocka_unit_test(test_reasm_handles_sequence_wrap),
        cmocka_unit_test(test_seqtrack_counts_gaps_reorders_duplicates),
        cmocka_unit_test(test_random_frames_round_trip_through_fragments),
        cmocka_unit_test(test_heap_helpers_hold_their_capacity),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
