/* test_encode.c - buffer pool and per-frame cache (one encoding per format
 * key, refcounts back to the pool), axes conversions on known rotations,
 * the binary frame: golden bytes, round trip, every truncation. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "protocol/stream.h"
#include "server/encode.h"
#include "server/subopts.h"
#include "solver/solve.h"

#include "tests/alloc_count.h"

#define S2 0.70710678118654752440

static void assert_near(double a, double b, double tol)
{
    if (fabs(a - b) > tol)
        fail_msg("%.12g != %.12g (tol %g)", a, b, tol);
}

/* ---- axes ---- */

static void rotate(const double q[4], const double v[3], double out[3])
{
    /* v' = q v q*, expanded */
    double x = q[0], y = q[1], z = q[2], w = q[3];
    double R[9] = {1 - 2 * (y * y + z * z), 2 * (x * y - z * w),     2 * (x * z + y * w),
                   2 * (x * y + z * w),     1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                   2 * (x * z - y * w),     2 * (y * z + x * w),     1 - 2 * (x * x + y * y)};
    for (int i = 0; i < 3; i++)
        out[i] = R[3 * i] * v[0] + R[3 * i + 1] * v[1] + R[3 * i + 2] * v[2];
}

static void test_axes_of_identity_and_quarter_turn_about_up(void **state)
{
    double id[4] = {0, 0, 0, 1}, rz[4] = {0, 0, S2, S2}, o[4];
    proto_axes_quat(PROTO_AXES_ZUP, rz, o);
    for (int i = 0; i < 4; i++)
        assert_near(o[i], rz[i], 1e-15);
    proto_axes_quat(PROTO_AXES_YUP, id, o);
    double want_id_yup[4] = {-S2, 0, 0, S2};
    for (int i = 0; i < 4; i++)
        assert_near(o[i], want_id_yup[i], 1e-15);
    proto_axes_quat(PROTO_AXES_YUP, rz, o);
    double want_rz_yup[4] = {-0.5, 0.5, 0.5, 0.5};
    for (int i = 0; i < 4; i++)
        assert_near(o[i], want_rz_yup[i], 1e-15);
    proto_axes_quat(PROTO_AXES_YUP_LEFT, id, o);
    double want_id_left[4] = {S2, 0, 0, S2};
    for (int i = 0; i < 4; i++)
        assert_near(o[i], want_id_left[i], 1e-15);
    proto_axes_quat(PROTO_AXES_YUP_LEFT, rz, o);
    double want_rz_left[4] = {0.5, -0.5, 0.5, 0.5};
    for (int i = 0; i < 4; i++)
        assert_near(o[i], want_rz_left[i], 1e-15);
    double p[3] = {1, 2, 3}, po[3];
    proto_axes_point(PROTO_AXES_YUP, p, po);
    assert_near(po[0], 1, 0), assert_near(po[1], 3, 0), assert_near(po[2], -2, 0);
    proto_axes_point(PROTO_AXES_YUP_LEFT, p, po);
    assert_near(po[0], 1, 0), assert_near(po[1], 3, 0), assert_near(po[2], 2, 0);
    proto_axes_local(PROTO_AXES_YUP_LEFT, p, po);
    assert_near(po[0], 1, 0), assert_near(po[1], 2, 0), assert_near(po[2], -3, 0);
}

/* For any rotation, the converted quaternion maps converted bone-local
 * vectors to the converted world vectors, and w >= 0. */
static void test_axes_commute_with_rotation(void **state)
{
    const double qs[][4] = {{0, 0, 0, 1},         {1, 0, 0, 0},          {0, S2, 0, S2},
                            {0.5, 0.5, 0.5, 0.5}, {0.1, -0.7, 0.2, 0.3}, {-0.4, 0.1, 0.9, -0.2}};
    const double vs[][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}, {0.3, -400, 25}};
    for (int a = 0; a < 3; a++) {
        for (size_t i = 0; i < sizeof qs / sizeof qs[0]; i++) {
            double q[4], n = 0;
            for (int k = 0; k < 4; k++)
                n += qs[i][k] * qs[i][k];
            for (int k = 0; k < 4; k++)
                q[k] = qs[i][k] / sqrt(n);
            double qc[4];
            proto_axes_quat((proto_axes)a, q, qc);
            assert_true(qc[3] >= 0);
            for (size_t j = 0; j < sizeof vs / sizeof vs[0]; j++) {
                double w[3], wc[3], lc[3], got[3];
                rotate(q, vs[j], w);
                proto_axes_point((proto_axes)a, w, wc);
                proto_axes_local((proto_axes)a, vs[j], lc);
                rotate(qc, lc, got);
                for (int k = 0; k < 3; k++)
                    assert_near(got[k], wc[k], 1e-9);
            }
        }
    }
}

/* ---- a fake published frame ---- */

typedef struct fake {
    solver_subject *subj[2];
    srv_subject_view views[2];
    srv_skeleton sk;
    solver_pose poses[2][2];
    double gaps[2][2];
    srv_pub_subject ps[2];
    srv_pub pub;
} fake;

static void fake_init(fake *f)
{
    memset(f, 0, sizeof *f);
    for (int s = 0; s < 2; s++) {
        solver_subject *m = solver_subject_new(2, 0);
        snprintf(m->name, sizeof m->name, "S%d", s);
        m->nbones = 2;
        snprintf(m->bones[0].name, sizeof m->bones[0].name, "pelvis");
        snprintf(m->bones[1].name, sizeof m->bones[1].name, "femur_l");
        m->bones[0].parent = -1;
        m->bones[1].parent = 0;
        for (int b = 0; b < 2; b++) {
            m->bones[b].rest_q[3] = 1;
            m->bones[b].distal[1] = -100;
            m->bones[b].rest_p[2] = 900 - 100 * b;
        }
        solver_error err;
        assert_int_equal(solver_subject_finish(m, &err), 0);
        f->subj[s] = m;
        f->views[s] = (srv_subject_view){m->name, m, 1, (size_t)s};
        for (int b = 0; b < 2; b++) {
            solver_pose *p = &f->poses[s][b];
            p->p[0] = 1 + b, p->p[1] = 2, p->p[2] = 3;
            p->q[3] = 1;
            p->state = b ? SOLVER_PREDICTED : SOLVER_TRACKED;
            p->err_mm = 0.5;
            p->markers = 3;
            f->gaps[s][b] = b ? 1.5 : NAN;
        }
        f->ps[s] = (srv_pub_subject){&f->views[s], f->poses[s], f->gaps[s], true};
    }
    f->sk = (srv_skeleton){1, 2, f->views};
    f->pub.session_id = 7;
    f->pub.seq = 1;
    f->pub.frame = 42;
    f->pub.rate = 250;
    snprintf(f->pub.timecode, sizeof f->pub.timecode, "00:00:00:41");
    f->pub.nsubjects = 2;
    f->pub.subjects = f->ps;
}

static void fake_fini(fake *f)
{
    solver_subject_free(f->subj[0]);
    solver_subject_free(f->subj[1]);
}

static void fmt_of(srv_fmt *fm, const char *q, const srv_skeleton *sk)
{
    srv_subopts o;
    char err[256];
    assert_int_equal(srv_subopts_parse(q, strlen(q), &o, err, sizeof err), 0);
    assert_int_equal(srv_fmt_init(fm, &o), 0);
    srv_fmt_skeleton(fm, sk);
}

static srv_fmt fa, fb, fc, fd;

static void test_cache_shares_one_buffer_per_format_key(void **state)
{
    fake f;
    fake_init(&f);
    srv_enc *e;
    srv_enc_config cfg = {8, 4096, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    fmt_of(&fa, "decimate=2", &f.sk);
    fmt_of(&fb, "units=m&decimate=5", &f.sk); /* same key as fa */
    fmt_of(&fc, "format=binary", &f.sk);
    fmt_of(&fd, "subjects=S1&bones=femur_l", &f.sk);
    srv_buf *a = srv_enc_frame(e, &f.pub, &fa);
    srv_buf *b = srv_enc_frame(e, &f.pub, &fb);
    srv_buf *c = srv_enc_frame(e, &f.pub, &fc);
    srv_buf *d = srv_enc_frame(e, &f.pub, &fd);
    assert_non_null(a);
    assert_ptr_equal(a, b);
    assert_ptr_not_equal(a, c);
    assert_ptr_not_equal(a, d);
    assert_int_equal(a->refs, 3); /* cache + two holders */
    assert_int_equal(srv_enc_stats_get(e)->encodes, 3);
    assert_int_equal(srv_enc_stats_get(e)->hits, 1);
    assert_int_equal(srv_enc_free_count(e), 5);
    assert_true(c->binary);
    assert_false(a->binary);
    /* the subset: one subject, one bone, named with its skeleton position */
    assert_non_null(
        strstr((char *)d->data, "\"subjects\":[{\"name\":\"S1\",\"bones\":[{\"name\":\"femur_l\""));
    assert_null(strstr((char *)d->data, "pelvis"));
    assert_non_null(strstr((char *)d->data, "\"joint_gaps_mm\":{\"femur_l\":1.500}"));
    assert_int_equal(a->data[a->len - 1], '}');
    /* a different frame clears the cache first */
    f.pub.seq = 2;
    f.pub.publish_ns = 99;
    srv_buf *a2 = srv_enc_frame(e, &f.pub, &fa);
    assert_ptr_not_equal(a2, a);
    assert_int_equal(a->refs, 2);
    srv_buf_release(a);
    srv_buf_release(b);
    srv_buf_release(c);
    srv_buf_release(d);
    srv_buf_release(a2);
    srv_enc_cache_clear(e);
    assert_int_equal(srv_enc_free_count(e), 8);
    srv_enc_release(e);
    fake_fini(&f);
}

static void test_pool_exhaustion_is_counted_and_recovers(void **state)
{
    fake f;
    fake_init(&f);
    srv_enc *e;
    srv_enc_config cfg = {2, 4096, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    fmt_of(&fa, "", &f.sk);
    fmt_of(&fc, "format=binary", &f.sk);
    fmt_of(&fd, "units=mm", &f.sk);
    srv_buf *a = srv_enc_frame(e, &f.pub, &fa);
    srv_buf *c = srv_enc_frame(e, &f.pub, &fc);
    assert_null(srv_enc_frame(e, &f.pub, &fd));
    assert_int_equal(srv_enc_stats_get(e)->pool_empty, 1);
    srv_buf_release(a);
    srv_buf_release(c);
    srv_enc_cache_clear(e);
    srv_buf *d = srv_enc_frame(e, &f.pub, &fd);
    assert_non_null(d);
    /* the pool outlives its creator while a buffer is out */
    srv_enc_release(e);
    assert_int_equal(d->refs, 1);
    srv_buf_release(d);
    /* too big for the buffer size */
    srv_enc_config small = {2, 300, 0};
    assert_int_equal(srv_enc_new(&small, &e), 0);
    assert_non_null((d = srv_enc_frame(e, &f.pub, &fc))); /* binary fits */
    srv_buf_release(d);
    assert_null(srv_enc_frame(e, &f.pub, &fa));
    assert_int_equal(srv_enc_stats_get(e)->too_big, 1);
    srv_enc_release(e);
    fake_fini(&f);
}

static void test_frame_size_bounds_the_largest_frame_of_the_skeleton(void **state)
{
    fake f;
    fake_init(&f);
    /* the worst case the bound covers: escaped long names, every value at
     * the float32 limit, the longest state, every live field at its widest */
    snprintf(f.subj[1]->bones[1].name, sizeof f.subj[1]->bones[1].name, "%s",
             "\"\\\x01\x02\x03\x04\x05\x06\x07\x08\x09\x0a\x0b\x0c\x0d\x0e\x0f\x10\x11\x12\x13\x14"
             "\x15\x16\x17\x18\x19\x1a\x1b\x1c\x1d\x1e\x1f\x01\x02\x03\x04\x05\x06\x07\x08\x09\x0a"
             "\x0b\x0c\x0d");
    for (int s = 0; s < 2; s++)
        for (int b = 0; b < 2; b++) {
            solver_pose *p = &f.poses[s][b];
            p->p[0] = p->p[1] = p->p[2] = -3.4e38;
            p->q[0] = p->q[1] = p->q[2] = p->q[3] = -1;
            p->err_mm = 3.4e38;
            p->markers = -2000000000;
            p->state = SOLVER_PREDICTED;
            f.gaps[s][b] = -3.4e38;
        }
    f.pub.seq = 4000000000u;
    f.pub.frame = 4000000000u;
    f.pub.rate = -1.23456e-300;
    f.pub.capture_ns = f.pub.recv_ns = f.pub.solved_ns = f.pub.publish_ns = UINT64_MAX;
    snprintf(f.pub.timecode, sizeof f.pub.timecode, "99:99:99;99.999");
    size_t bound = srv_enc_frame_size(&f.sk);
    srv_enc *e;
    srv_enc_config cfg = {8, bound, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    const char *qs[] = {"units=mm&axes=yup-left", "units=m&axes=yup", "format=binary&units=mm"};
    for (size_t i = 0; i < 3; i++) {
        fmt_of(&fa, qs[i], &f.sk);
        srv_buf *b = srv_enc_frame(e, &f.pub, &fa);
        assert_non_null(b);
        assert_true(b->len < bound);
        srv_buf_release(b);
    }
    assert_int_equal(srv_enc_stats_get(e)->too_big, 0);
    srv_enc_release(e);
    /* the bound grows with the skeleton */
    srv_skeleton one = {1, 1, f.views};
    assert_true(srv_enc_frame_size(&one) < bound);
    assert_true(srv_enc_frame_size(NULL) >= 512);
    fake_fini(&f);
}

static void test_resize_swaps_the_slab_and_frees_the_old_one_when_its_buffers_return(void **state)
{
    srv_enc *e;
    srv_enc_config cfg = {4, 256, 8192};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    assert_int_equal(srv_enc_buf_size(e), 256);
    srv_buf *old = srv_enc_buf_get(e);
    assert_non_null(old);
    memset(old->data, 0xab, old->cap);
    assert_int_equal(srv_enc_resize(e, 5000), 0);
    assert_int_equal(srv_enc_buf_size(e), 5000);
    /* the new slab's buffers are all free; the one out keeps its memory */
    assert_int_equal(srv_enc_free_count(e), 4);
    assert_int_equal(srv_enc_stats_get(e)->in_use, 1);
    srv_buf *b[4];
    for (int i = 0; i < 4; i++) {
        b[i] = srv_enc_buf_get(e);
        assert_non_null(b[i]);
        assert_int_equal(b[i]->cap, 5000);
        memset(b[i]->data, i, b[i]->cap);
    }
    assert_null(srv_enc_buf_get(e));
    assert_int_equal(srv_enc_stats_get(e)->in_use, 5);
    assert_int_equal(old->cap, 256);
    assert_int_equal(old->data[255], 0xab);
    /* an old buffer coming back does not join the new free list */
    srv_buf_release(old);
    assert_int_equal(srv_enc_free_count(e), 0);
    assert_int_equal(srv_enc_stats_get(e)->in_use, 4);
    for (int i = 0; i < 4; i++)
        srv_buf_release(b[i]);
    assert_int_equal(srv_enc_free_count(e), 4);
    /* clamped to max_size and to 64; the same size changes nothing */
    assert_int_equal(srv_enc_resize(e, 1 << 20), 0);
    assert_int_equal(srv_enc_buf_size(e), 8192);
    assert_int_equal(srv_enc_resize(e, 8192), 0);
    assert_int_equal(srv_enc_resize(e, 1), 0);
    assert_int_equal(srv_enc_buf_size(e), 64);
    /* a retired slab with buffers out outlives the pool's creator */
    srv_buf *last = srv_enc_buf_get(e);
    assert_int_equal(srv_enc_resize(e, 128), 0);
    srv_enc_release(e);
    assert_int_equal(last->cap, 64);
    srv_buf_release(last);
}

/* ---- binary frames ---- */

static const uint8_t golden[] = {
    'B',  'C', 'F',  '1',  88,  0,    0x08 | 0x02, 0,    /* magic, hdr_len, flags live|yup, 0 */
    0x07, 0,   0,    0,    0,   0,    0,           0,    /* session 7 */
    42,   0,   0,    0,    0,   0,    0,           0,    /* frame 42 */
    0,    0,   0,    0,    0,   0x40, 0x6f,        0x40, /* rate 250.0 */
    0x10, 0,   0,    0,    0,   0,    0,           0,    /* capture_ns 16 */
    0x11, 0,   0,    0,    0,   0,    0,           0,    /* recv_ns 17 */
    0x12, 0,   0,    0,    0,   0,    0,           0,    /* solved_ns 18 */
    0x13, 0,   0,    0,    0,   0,    0,           0,    /* publish_ns 19 */
    5,    0,   0,    0,    3,   0,    0,           0,    /* seq 5, skeleton 3 */
    '0',  '0', ':',  '0',  '0', ':',  '0',         '1',  ':', '0', '2',  0, /* timecode */
    1,    0,   0,    0, /* 1 subject, reserved */
    4,    0,   1,    0, /* subject 4, 1 bone */
    9,    0,   1,    3, /* bone 9, predicted, 3 markers */
    0,    0,   0x80, 0x3f, 0,   0,    0,           0x40, 0,   0,   0x40, 0x40, /* p 1, 2, 3 */
    0,    0,   0,    0,    0,   0,    0,           0,    0,   0,   0,    0,
    0,    0,   0x80, 0x3f, /* q 0, 0, 0, 1 */
    0,    0,   0,    0x3f, /* err 0.5 */
    0,    0,   0xc0, 0x3f, /* gap 1.5 */
};

static void test_binary_golden_bytes_and_round_trip(void **state)
{
    proto_bone_frame bone = {"femur_l", {1, 2, 3}, {0, 0, 0, 1}, "predicted", 0.5, 3};
    const char *gn[1] = {"femur_l"};
    double gaps[1] = {1.5};
    proto_subject_frame s = {"Pat", 1, &bone, 1, gn, gaps};
    proto_frame fr = {42, 250.0, "00:00:01:02", 1, &s};
    proto_live live = {7, 5, 3, PROTO_AXES_YUP, 16, 17, 18, 19};
    uint16_t si[1] = {4}, bi[1] = {9};
    proto_frame_extra x = {&live, si, bi};
    uint8_t buf[256];
    assert_int_equal(proto_frame_bin_size(&fr), sizeof golden);
    int n = proto_frame_bin_encode(&fr, &x, PROTO_UNITS_MM, buf, sizeof buf);
    assert_int_equal(n, (int)sizeof golden);
    assert_memory_equal(buf, golden, sizeof golden);
    assert_int_equal(proto_frame_bin_encode(&fr, &x, PROTO_UNITS_MM, buf, sizeof golden - 1),
                     PROTO_ETRUNC);

    proto_bin_subject subj[2];
    proto_bin_bone bones[2];
    proto_bin_frame d = {.max_subjects = 2, .subjects = subj, .max_bones = 2, .bones = bones};
    assert_int_equal(proto_frame_bin_decode(golden, sizeof golden, &d, NULL), 0);
    assert_int_equal(d.session, 7);
    assert_int_equal(d.frame, 42);
    assert_near(d.rate, 250, 0);
    assert_int_equal(d.seq, 5);
    assert_int_equal(d.skeleton, 3);
    assert_int_equal(d.capture_ns, 16);
    assert_int_equal(d.publish_ns, 19);
    assert_int_equal(d.axes, PROTO_AXES_YUP);
    assert_int_equal(d.units, PROTO_UNITS_MM);
    assert_string_equal(d.timecode, "00:00:01:02");
    assert_int_equal(d.nsubjects, 1);
    assert_int_equal(subj[0].index, 4);
    assert_int_equal(subj[0].nbones, 1);
    assert_int_equal(bones[0].index, 9);
    assert_int_equal(bones[0].state, 1);
    assert_int_equal(bones[0].markers, 3);
    assert_near(bones[0].p[2], 3, 0);
    assert_near(bones[0].q[3], 1, 0);
    assert_near(bones[0].gap_mm, 1.5, 0);

    /* metres, no gap, no live: flags 0x01, NaN gap, zeros */
    proto_subject_frame s2 = {"Pat", 1, &bone, 0, NULL, NULL};
    proto_frame fr2 = {1, 100, "", 1, &s2};
    n = proto_frame_bin_encode(&fr2, NULL, PROTO_UNITS_M, buf, sizeof buf);
    assert_int_equal(buf[6], 0x01);
    assert_int_equal(proto_frame_bin_decode(buf, (size_t)n, &d, NULL), 0);
    assert_true(isnan(bones[0].gap_mm));
    assert_near(bones[0].p[0], 0.001f, 0);
    assert_int_equal(d.session, 0);
    assert_int_equal(subj[0].index, 0);
}

static void test_binary_decode_rejects_truncation_and_corruption(void **state)
{
    proto_bin_subject subj[2];
    proto_bin_bone bones[2];
    proto_bin_frame d = {.max_subjects = 2, .subjects = subj, .max_bones = 2, .bones = bones};
    proto_error err;
    for (size_t n = 0; n < sizeof golden; n++) {
        d.nsubjects = 9;
        assert_int_equal(proto_frame_bin_decode(golden, n, &d, &err), PROTO_ETRUNC);
        assert_int_equal(d.nsubjects, 0);
    }
    uint8_t b[sizeof golden + 1];
    memcpy(b, golden, sizeof golden);
    b[sizeof golden] = 0;
    assert_int_equal(proto_frame_bin_decode(b, sizeof golden + 1, &d, &err), PROTO_EFORMAT);
    assert_string_equal(err.msg, "trailing bytes after the last subject");
    struct {
        size_t off;
        uint8_t v;
        int code;
        const char *msg;
    } bad[] = {
        {0, 'X', PROTO_EFORMAT, "bad magic (want \"BCF1\")"},
        {3, '2', PROTO_EUNSUP, "unsupported binary frame version"},
        {4, 80, PROTO_EFORMAT, "header length below 88"},
        {6, 0x20, PROTO_EFORMAT, "unknown flag bits"},
        {6, 0x06, PROTO_EFORMAT, "unknown axes"},
        {7, 1, PROTO_EFORMAT, "reserved byte not 0"},
        {83, 'x', PROTO_EFORMAT, "timecode not NUL-terminated"},
        {72, 0x01, PROTO_EFORMAT, "timecode not printable ASCII"},
        {84, 3, PROTO_EUNSUP, "more subjects than the caller's capacity"},
        {94, 3, PROTO_EFORMAT, "bone state not 0..2"},
        {99, 0x7f, PROTO_EFORMAT, "non-finite bone value"},
        {31, 0x7f, PROTO_EFORMAT, "rate not finite and >= 0"},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        memcpy(b, golden, sizeof golden);
        b[bad[i].off] = bad[i].v;
        if (bad[i].off == 99)
            b[98] = 0x80; /* 0x7f80 0000: +Inf */
        if (bad[i].off == 31)
            b[30] = 0xf0, b[29] = 0, b[28] = 0, b[27] = 0, b[26] = 0, b[25] = 0, b[24] = 0;
        assert_int_equal(proto_frame_bin_decode(b, sizeof golden, &d, &err), bad[i].code);
        assert_string_equal(err.msg, bad[i].msg);
        assert_int_equal(d.nbones, 0);
    }
    proto_bin_frame small = {.max_subjects = 1, .subjects = subj, .max_bones = 0, .bones = bones};
    assert_int_equal(proto_frame_bin_decode(golden, sizeof golden, &small, &err), PROTO_EUNSUP);
}

static void test_json_live_fields_and_solve_output_unchanged(void **state)
{
    proto_bone_frame bone = {"pelvis", {1, 2, 3}, {0, 0, 0, 1}, "tracked", 0.5, 3};
    proto_subject_frame s = {"Pat", 1, &bone, 0, NULL, NULL};
    proto_frame fr = {42, 250.0, "00:00:01:02", 1, &s};
    char a[1024], b[1024];
    proto_frame_extra none = {NULL, NULL, NULL};
    assert_int_equal(proto_frame_json(&fr, PROTO_UNITS_MM, a, sizeof a),
                     proto_frame_json_ex(&fr, &none, PROTO_UNITS_MM, b, sizeof b));
    assert_string_equal(a, b);
    proto_live live = {0x1234, 5, 3, PROTO_AXES_YUP_LEFT, 16, 17, 18, 19};
    proto_frame_extra x = {&live, NULL, NULL};
    proto_frame_json_ex(&fr, &x, PROTO_UNITS_M, b, sizeof b);
    assert_string_equal(
        b, "{\"type\":\"frame\",\"frame\":42,\"rate\":250,\"timecode\":\"00:00:01:02\","
           "\"units\":\"m\",\"axes\":\"yup-left\",\"session\":\"0000000000001234\","
           "\"seq\":5,\"skeleton\":3,\"capture_ns\":16,\"recv_ns\":17,\"solved_ns\":18,"
           "\"publish_ns\":19,\"subjects\":[{\"name\":\"Pat\",\"bones\":[{\"name\":"
           "\"pelvis\",\"p\":[0.001000,0.002000,0.003000],\"q\":[0.0000000,0.0000000,"
           "0.0000000,1.0000000],\"state\":\"tracked\",\"err_mm\":0.500,\"markers\":3}]}]}\n");
}

static void test_skeleton_message_converts_rest_pose(void **state)
{
    proto_skel_bone bones[2] = {
        {"pelvis", -1, {0, 100, 900}, {0, 0, 0, 1}, {0, -50, 10}, 51, "Hips"},
        {"femur_l", 0, {0, 100, 800}, {0, 0, S2, S2}, {0, -400, 0}, 400, NULL},
    };
    proto_skel_subject s = {"Pat", 2, 2, bones};
    proto_skeleton sk = {3, 1, &s};
    char buf[2048];
    int n = proto_skeleton_json(&sk, PROTO_UNITS_M, PROTO_AXES_YUP_LEFT, buf, sizeof buf);
    assert_true(n > 0);
    assert_string_equal(
        buf,
        "{\"type\":\"skeleton\",\"skeleton\":3,\"units\":\"m\",\"axes\":\"yup-left\",\"subjects\":["
        "{\"name\":\"Pat\",\"index\":0,\"generation\":2,\"bones\":["
        "{\"index\":0,\"name\":\"pelvis\",\"parent\":-1,\"parent_name\":null,"
        "\"p\":[0.000000,0.900000,0.100000],\"q\":[0.7071068,0.0000000,0.0000000,0.7071068],"
        "\"distal\":[0.000000,-0.050000,-0.010000],\"length\":0.051000,\"unity\":\"Hips\"},"
        "{\"index\":1,\"name\":\"femur_l\",\"parent\":0,\"parent_name\":\"pelvis\","
        "\"p\":[0.000000,0.800000,0.100000],\"q\":[0.5000000,-0.5000000,0.5000000,0.5000000],"
        "\"distal\":[0.000000,-0.400000,-0.000000],\"length\":0.400000,\"unity\":null}],"
        "\"names\":{\"unity\":{\"pelvis\":\"Hips\"}}}]}\n");
    for (int size = 1; size <= n; size++)
        assert_int_equal(
            proto_skeleton_json(&sk, PROTO_UNITS_M, PROTO_AXES_YUP_LEFT, buf, (size_t)size),
            PROTO_ETRUNC);
}

/* ---- the filtered stream ---- */

static uint64_t lcg_state = 12345;
static double noise(void)
{
    double s = 0; /* a sum of uniforms: about Gaussian, sd 1 */
    for (int i = 0; i < 12; i++) {
        lcg_state = lcg_state * 6364136223846793005ull + 1442695040888963407ull;
        s += (double)(lcg_state >> 11) / 9007199254740992.0;
    }
    return s - 6.0;
}

/* Frame i of the fake: bone 0 of each subject at rest at x = 100 mm with
 * 0.5 mm noise, bone 1 predicted at a fixed place. */
static void fake_frame(fake *f, uint32_t i)
{
    f->pub.seq = i + 1;
    f->pub.frame = 1000 + i;
    f->pub.publish_ns = 1000000ull * (i + 1);
    for (int s = 0; s < 2; s++) {
        f->poses[s][0].p[0] = 100.0 + 0.5 * noise();
        f->poses[s][0].state = SOLVER_TRACKED;
    }
}

/* Decodes a binary frame message; returns its flags byte. */
static int bin_bone0_x(const srv_buf *b, double *x, uint8_t *state1)
{
    uint8_t tmp[512];
    assert_true(b->len <= sizeof tmp);
    memcpy(tmp, b->data, b->len);
    int flags = tmp[6];
    proto_bin_subject subj[2];
    proto_bin_bone bones[4];
    proto_bin_frame d = {.max_subjects = 2, .subjects = subj, .max_bones = 4, .bones = bones};
    assert_int_equal(proto_frame_bin_decode(tmp, b->len, &d, NULL), 0);
    assert_int_equal(d.flags, flags);
    assert_int_equal(d.nbones, 4);
    *x = bones[0].p[0];
    *state1 = bones[1].state;
    return flags;
}

/* One encoding per format for the filtered stream too, marked in JSON and
 * binary, state flags kept, the same frame numbers as the raw stream, and
 * the jitter of a bone at rest reduced several times. */
static void test_filtered_stream_is_encoded_once_marked_and_smoother(void **state)
{
    fake f;
    fake_init(&f);
    srv_enc *e;
    srv_enc_config cfg = {16, 4096, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    srv_fmt raw, filt, filt2, rawbin, filtbin;
    fmt_of(&raw, "units=mm", &f.sk);
    fmt_of(&filt, "units=mm&filter=oneeuro", &f.sk);
    fmt_of(&filt2, "filter=oneeuro&units=mm&decimate=2", &f.sk);
    fmt_of(&rawbin, "format=binary&units=mm", &f.sk);
    fmt_of(&filtbin, "format=binary&units=mm&filter=oneeuro", &f.sk);
    double sr = 0, sf = 0;
    int n = 0;
    for (uint32_t i = 0; i < 600; i++) {
        fake_frame(&f, i);
        srv_enc_filter_frame(e, &f.pub);
        srv_buf *a = srv_enc_frame(e, &f.pub, &raw);
        srv_buf *b = srv_enc_frame(e, &f.pub, &filt);
        srv_buf *b2 = srv_enc_frame(e, &f.pub, &filt2);
        srv_buf *c = srv_enc_frame(e, &f.pub, &rawbin);
        srv_buf *d = srv_enc_frame(e, &f.pub, &filtbin);
        assert_true(a && b && b2 && c && d);
        assert_ptr_equal(b, b2); /* same key: shared */
        assert_ptr_not_equal(a, b);
        const char *ja = (const char *)a->data, *jb = (const char *)b->data;
        assert_null(strstr(ja, "\"filter\""));
        const char *mark = strstr(jb, ",\"filter\":\"oneeuro\",\"subjects\":[");
        assert_non_null(mark);
        assert_true((size_t)(mark - jb) < 300);
        assert_int_equal(jb[b->len - 1], '}');
        char num[32];
        snprintf(num, sizeof num, "\"frame\":%u,", 1000 + i);
        assert_non_null(strstr(ja, num));
        assert_non_null(strstr(jb, num));
        /* states pass through: bone 1 is predicted in both */
        assert_non_null(strstr(jb, "\"name\":\"femur_l\""));
        assert_non_null(strstr(jb, "\"state\":\"predicted\""));
        double xr, xf;
        uint8_t st_r, st_f;
        assert_int_equal(bin_bone0_x(c, &xr, &st_r) & SRV_BIN_F_FILTERED, 0);
        assert_int_equal(bin_bone0_x(d, &xf, &st_f) & SRV_BIN_F_FILTERED, SRV_BIN_F_FILTERED);
        assert_int_equal(st_r, 1);
        assert_int_equal(st_f, 1);
        assert_int_equal(c->len, d->len);
        if (i >= 250) {
            sr += (xr - 100) * (xr - 100);
            sf += (xf - 100) * (xf - 100);
            n++;
        }
        srv_buf_release(a);
        srv_buf_release(b);
        srv_buf_release(b2);
        srv_buf_release(c);
        srv_buf_release(d);
    }
    const srv_enc_stats *st = srv_enc_stats_get(e);
    assert_int_equal(st->encodes, 600 * 4);
    assert_int_equal(st->hits, 600);
    assert_int_equal(st->filtered, 600); /* once per frame, not per subscriber */
    assert_int_equal(st->filter_resets, 2);
    sr = sqrt(sr / n);
    sf = sqrt(sf / n);
    print_message("encoder: bone at rest, raw %.3f mm, filtered %.4f mm RMS\n", sr, sf);
    assert_true(sr > 0.4 && sr < 0.6);
    assert_true(sf < sr / 5);
    srv_enc_cache_clear(e);
    assert_int_equal(srv_enc_free_count(e), 16);
    srv_enc_release(e);
    fake_fini(&f);
}

/* A lost bone is passed through and not smoothed across: after a jump
 * while lost, the first tracked frame is the raw pose exactly. A reloaded
 * subject (new generation) restarts too. */
static void test_filter_restarts_after_a_loss_and_a_reload(void **state)
{
    fake f;
    fake_init(&f);
    srv_enc *e;
    srv_enc_config cfg = {8, 4096, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    srv_fmt fm;
    fmt_of(&fm, "format=binary&units=mm&filter=oneeuro", &f.sk);
    double x;
    uint8_t s1;
    for (uint32_t i = 0; i < 50; i++) {
        fake_frame(&f, i);
        f.poses[0][0].p[0] = 100;
        srv_buf *b = srv_enc_frame(e, &f.pub, &fm);
        bin_bone0_x(b, &x, &s1);
        srv_buf_release(b);
    }
    assert_near(x, 100, 1e-4);
    /* lost, and moved 80 mm meanwhile */
    for (uint32_t i = 50; i < 55; i++) {
        fake_frame(&f, i);
        f.poses[0][0].p[0] = 180;
        f.poses[0][0].state = SOLVER_LOST;
        srv_buf *b = srv_enc_frame(e, &f.pub, &fm);
        bin_bone0_x(b, &x, &s1);
        assert_near(x, 180, 1e-4); /* passed through */
        srv_buf_release(b);
    }
    fake_frame(&f, 55);
    f.poses[0][0].p[0] = 180.25;
    srv_buf *b = srv_enc_frame(e, &f.pub, &fm);
    bin_bone0_x(b, &x, &s1);
    assert_near(x, 180.25, 1e-4); /* re-acquired: starts at the sample */
    srv_buf_release(b);
    fake_frame(&f, 56);
    f.poses[0][0].p[0] = 190;
    b = srv_enc_frame(e, &f.pub, &fm);
    bin_bone0_x(b, &x, &s1);
    assert_true(x > 180.25 && x < 185); /* and filters from there */
    srv_buf_release(b);
    uint64_t resets = srv_enc_stats_get(e)->filter_resets;
    f.views[0].generation = 2; /* subject 0 reloaded */
    fake_frame(&f, 57);
    f.poses[0][0].p[0] = 300;
    b = srv_enc_frame(e, &f.pub, &fm);
    bin_bone0_x(b, &x, &s1);
    assert_near(x, 300, 1e-4);
    srv_buf_release(b);
    assert_int_equal(srv_enc_stats_get(e)->filter_resets, resets + 1);
    srv_enc_cache_clear(e);
    srv_enc_release(e);
    fake_frame(&f, 0);
    fake_fini(&f);
}

/* The filter runs on every frame while a decimated filtered subscriber is
 * served (srv_enc_filter_frame from the outputs), not only on the frames it
 * receives; it stops decimate + 1 frames after the last request; no
 * allocation in the steady state; nothing runs without a filtered
 * subscriber. */
static void test_filter_runs_through_decimation_stops_and_never_allocates(void **state)
{
    fake f;
    fake_init(&f);
    srv_enc *e;
    srv_enc_config cfg = {8, 4096, 0};
    assert_int_equal(srv_enc_new(&cfg, &e), 0);
    srv_fmt raw, fm;
    fmt_of(&raw, "units=mm", &f.sk);
    fmt_of(&fm, "units=mm&filter=oneeuro&decimate=4", &f.sk);
    uint32_t i = 0;
    for (; i < 40; i++) { /* raw subscribers only: the filter never runs */
        fake_frame(&f, i);
        srv_enc_filter_frame(e, &f.pub);
        srv_buf_release(srv_enc_frame(e, &f.pub, &raw));
    }
    assert_int_equal(srv_enc_stats_get(e)->filtered, 0);
    assert_false(srv_enc_filter_active(e));
    long total = 0;
    for (; i < 440; i++) {
        fake_frame(&f, i);
#ifdef COUNT_ALLOCS
        nallocs = 0;
        count_allocs = i >= 48; /* after the first frames grew the storage */
#endif
        srv_enc_filter_frame(e, &f.pub);
        if (i % 4 == 0)
            srv_buf_release(srv_enc_frame(e, &f.pub, &fm));
        srv_buf_release(srv_enc_frame(e, &f.pub, &raw));
#ifdef COUNT_ALLOCS
        count_allocs = 0;
        total += nallocs;
#endif
    }
    assert_int_equal(total, 0);
    assert_true(srv_enc_filter_active(e));
    assert_int_equal(srv_enc_stats_get(e)->filtered, 400); /* every frame */
    for (; i < 460; i++) {                                 /* the subscriber left */
        fake_frame(&f, i);
        srv_enc_filter_frame(e, &f.pub);
    }
    /* its last request (frame 436) expected frames up to 440 */
    assert_int_equal(srv_enc_stats_get(e)->filtered, 401);
    assert_false(srv_enc_filter_active(e));
    /* params: invalid ones are ignored, valid ones taken */
    solver_oneeuro_params p;
    solver_oneeuro_params_default(&p);
    p.beta = 0.5;
    srv_enc_filter_params(e, &p);
    assert_near(srv_enc_filter_params_get(e)->beta, 0.5, 0);
    p.min_cutoff_hz = -1;
    srv_enc_filter_params(e, &p);
    assert_near(srv_enc_filter_params_get(e)->min_cutoff_hz, 1.0, 0);
    srv_enc_cache_clear(e);
    srv_enc_release(e);
    fake_fini(&f);
#ifdef COUNT_ALLOCS
    count_allocs = 1;
    void *volatile m = malloc(16); /* the counter works */
    count_allocs = 0;
    free(m);
    assert_int_equal(nallocs, 1);
#endif
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_axes_of_identity_and_quarter_turn_about_up),
        cmocka_unit_test(test_axes_commute_with_rotation),
        cmocka_unit_test(test_cache_shares_one_buffer_per_format_key),
        cmocka_unit_test(test_pool_exhaustion_is_counted_and_recovers),
        cmocka_unit_test(test_frame_size_bounds_the_largest_frame_of_the_skeleton),
        cmocka_unit_test(test_resize_swaps_the_slab_and_frees_the_old_one_when_its_buffers_return),
        cmocka_unit_test(test_binary_golden_bytes_and_round_trip),
        cmocka_unit_test(test_binary_decode_rejects_truncation_and_corruption),
        cmocka_unit_test(test_json_live_fields_and_solve_output_unchanged),
        cmocka_unit_test(test_skeleton_message_converts_rest_pose),
        cmocka_unit_test(test_filtered_stream_is_encoded_once_marked_and_smoother),
        cmocka_unit_test(test_filter_restarts_after_a_loss_and_a_reload),
        cmocka_unit_test(test_filter_runs_through_decimation_stops_and_never_allocates),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
