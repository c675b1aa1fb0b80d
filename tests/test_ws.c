/* test_ws.c - the WebSocket output on a loopback port: RFC 6455 handshake,
 * skeleton then frames in order, binary frames, slow subscriber drops,
 * bad client frames (unmasked, oversized, reserved bits, bad opcodes),
 * ping/pong and the close handshake, all on a uv loop in the test with a
 * fake frame source calling ops->frame. */
#define _GNU_SOURCE /* sendmmsg, struct mmsghdr */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <jansson.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>
#include <uv.h>

#include "protocol/ingest.h"
#include "protocol/stream.h"
#include "server/http.h"
#include "server/log.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "tests/testutil.h"

#include <sys/syscall.h>

/* UDP sends to this port (network order; 0: none) fail with EAGAIN, so the
 * UDP output's socket looks full for that subscriber: libuv's sendmsg is
 * this one (the queued path, sendmmsg, is a raw syscall in libuv and still
 * sends, but its callback waits for the loop). */
static uint16_t blocked_port;
ssize_t sendmsg(int fd, const struct msghdr *m, int flags)
{
    const struct sockaddr_in *to = m ? m->msg_name : NULL;
    if (blocked_port && to && to->sin_family == AF_INET && to->sin_port == blocked_port) {
        errno = EAGAIN;
        return -1;
    }
    return syscall(SYS_sendmsg, fd, m, flags);
}
/* The UDP output's fan-out hands a frame's datagrams for all subscribers to
 * one sendmmsg(): the same socket-full rule, message by message, stopping at
 * the first refused one as the kernel does. */
int sendmmsg(int fd, struct mmsghdr *v, unsigned int n, int flags)
{
    unsigned int i = 0;
    for (; i < n; i++) {
        const struct sockaddr_in *to = v[i].msg_hdr.msg_name;
        if (blocked_port && to && to->sin_family == AF_INET && to->sin_port == blocked_port)
            break;
        long r = syscall(SYS_sendmsg, fd, &v[i].msg_hdr, flags);
        if (r < 0)
            break;
        v[i].msg_len = (unsigned int)r;
    }
    if (i == 0 && n > 0) {
        if (blocked_port)
            errno = EAGAIN;
        return -1;
    }
    return (int)i;
}

/* ---- fixture: a subject, a skeleton, a server ---- */

typedef struct fx {
    uv_loop_t loop;
    solver_subject *subj;
    srv_subject_view view;
    srv_skeleton sk;
    srv_output *out;
    srv_http *http;
    int port;
    bool closed;
    uint32_t seq;
    solver_pose poses[3];
    double gaps[3];
} fx;

static json_t *fake_health(void *arg) { return json_pack("{s:s}", "status", "ok"); }

static int fake_metrics(void *arg, srv_text *out)
{
    return srv_text_printf(out, "bonecap_frames_received_total 0\n");
}

static solver_subject *make_subject(void)
{
    solver_subject *s = solver_subject_new(3, 0);
    assert_non_null(s);
    snprintf(s->name, sizeof s->name, "Pat");
    static const char *names[3] = {"pelvis", "femur_l", "tibia_l"};
    static const char *unity[3] = {"Hips", "LeftUpperLeg", "LeftLowerLeg"};
    s->nbones = 3;
    for (int i = 0; i < 3; i++) {
        solver_bone *b = &s->bones[i];
        snprintf(b->name, sizeof b->name, "%s", names[i]);
        snprintf(b->unity, sizeof b->unity, "%s", unity[i]);
        b->parent = i - 1;
        b->rest_p[0] = 100.0 * i, b->rest_p[1] = 0, b->rest_p[2] = 1000.0 - 400.0 * i;
        b->rest_q[0] = b->rest_q[1] = b->rest_q[2] = 0, b->rest_q[3] = 1;
        b->distal[0] = 0, b->distal[1] = -400.0, b->distal[2] = 0;
    }
    solver_error err;
    assert_int_equal(solver_subject_finish(s, &err), 0);
    return s;
}

static void fx_open(fx *f, size_t queue_depth)
{
    memset(f, 0, sizeof *f);
    srv_log_set_level(SRV_LOG_ERROR);
    assert_int_equal(uv_loop_init(&f->loop), 0);
    f->subj = make_subject();
    f->view = (srv_subject_view){f->subj->name, f->subj, 1, 0};
    f->sk = (srv_skeleton){1, 1, &f->view};
    srv_http_config hc;
    srv_http_config_init(&hc, NULL);
    hc.queue_depth = queue_depth;
    hc.max_conns = 16;
    hc.max_ws = 8;
    hc.request_timeout_ms = 300;
    srv_http_hooks hooks = {fake_health, fake_metrics, f};
    f->port = tu_ws_open(&f->loop, &hc, &hooks, &f->out, &f->http);
    f->out->ops->skeleton(f->out, &f->sk);
}

static void fx_close(fx *f)
{
    tu_ws_close(&f->loop, f->out);
    solver_subject_free(f->subj);
}

/* Publishes one frame through ops->frame, the way the daemon does. */
static void fx_publish(fx *f)
{
    f->seq++;
    for (int i = 0; i < 3; i++) {
        solver_pose *p = &f->poses[i];
        memset(p, 0, sizeof *p);
        p->p[0] = 10.0 * f->seq, p->p[1] = 20.0 * i, p->p[2] = 900.0;
        p->q[3] = 1;
        p->state = SOLVER_TRACKED;
        p->markers = 3;
        p->err_mm = 0.5;
        f->gaps[i] = i ? 0.25 * i : NAN;
    }
    srv_pub_subject ps = {&f->view, f->poses, f->gaps, true};
    srv_pub pub;
    memset(&pub, 0, sizeof pub);
    pub.session_id = 0xabcdef0123456789ull;
    pub.seq = f->seq;
    pub.frame = 100 + f->seq;
    pub.rate = 250;
    snprintf(pub.timecode, sizeof pub.timecode, "00:00:01:%02u", f->seq % 100);
    pub.capture_ns = 1000000000ull * f->seq;
    pub.recv_ns = pub.capture_ns + 1000;
    pub.solved_ns = pub.recv_ns + 2000;
    pub.publish_ns = pub.solved_ns + 500;
    pub.nsubjects = 1;
    pub.subjects = &ps;
    pub.cache = NULL;
    f->out->ops->frame(f->out, &pub);
}

static void pump(fx *f, int ms)
{
    uint64_t end = uv_hrtime() + (uint64_t)ms * 1000000u;
    do {
        uv_run(&f->loop, UV_RUN_NOWAIT);
        usleep(200);
    } while (uv_hrtime() < end);
}

/* ---- raw client ---- */

typedef struct rx {
    uint8_t *buf;
    size_t len, cap;
    bool eof;
} rx;

static void rx_fill(fx *f, int fd, rx *r, int ms)
{
    uint64_t end = uv_hrtime() + (uint64_t)ms * 1000000u;
    do {
        uv_run(&f->loop, UV_RUN_NOWAIT);
        if (r->len == r->cap) {
            r->cap = r->cap ? r->cap * 2 : 65536;
            r->buf = realloc(r->buf, r->cap);
        }
        ssize_t n = recv(fd, r->buf + r->len, r->cap - r->len, 0);
        if (n > 0) {
            r->len += (size_t)n;
            continue;
        }
        if (n == 0) {
            r->eof = true;
            return;
        }
        usleep(100);
    } while (uv_hrtime() < end);
}

static void rx_consume(rx *r, size_t n)
{
    memmove(r->buf, r->buf + n, r->len - n);
    r->len -= n;
}

/* Parses one server frame at the start of r: returns 1 and fills it, 0 when
 * incomplete. Server frames must be unmasked and final. */
static int ws_frame(rx *r, int *opcode, uint8_t **payload, size_t *plen, size_t *total)
{
    if (r->len < 2)
        return 0;
    uint8_t b0 = r->buf[0], b1 = r->buf[1];
    assert_int_equal(b0 & 0x80, 0x80);
    assert_int_equal(b1 & 0x80, 0);
    size_t off = 2;
    uint64_t n = b1 & 0x7f;
    if (n == 126) {
        if (r->len < 4)
            return 0;
        n = (uint64_t)r->buf[2] << 8 | r->buf[3];
        off = 4;
    } else if (n == 127) {
        if (r->len < 10)
            return 0;
        n = 0;
        for (int i = 0; i < 8; i++)
            n = n << 8 | r->buf[2 + i];
        off = 10;
    }
    if (r->len < off + n)
        return 0;
    *opcode = b0 & 0x0f;
    *payload = r->buf + off;
    *plen = (size_t)n;
    *total = off + (size_t)n;
    return 1;
}

/* Reads the next whole message (waiting up to ms). Returns the opcode, -1
 * on timeout/eof. The payload is copied NUL-terminated into out. */
static int ws_next(fx *f, int fd, rx *r, char **out, size_t *outlen, int ms)
{
    uint64_t end = uv_hrtime() + (uint64_t)ms * 1000000u;
    for (;;) {
        int op;
        uint8_t *p;
        size_t n, total;
        if (ws_frame(r, &op, &p, &n, &total)) {
            *out = malloc(n + 1);
            memcpy(*out, p, n);
            (*out)[n] = 0;
            *outlen = n;
            rx_consume(r, total);
            return op;
        }
        if (r->eof || uv_hrtime() > end)
            return -1;
        rx_fill(f, fd, r, 2);
    }
}

static const char *sample_key = "dGhlIHNhbXBsZSBub25jZQ==";

/* Sends the upgrade for target; returns the status line's code and leaves
 * whatever follows the response head in r. */
static int ws_handshake(fx *f, int fd, rx *r, const char *target)
{
    char req[1024];
    int n = snprintf(req, sizeof req,
                     "GET %s HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                     "Connection: keep-alive, Upgrade\r\nSec-WebSocket-Key: %s\r\n"
                     "Sec-WebSocket-Version: 13\r\n\r\n",
                     target, sample_key);
    assert_int_equal(tu_send_all(fd, req, (size_t)n), 0);
    uint64_t end = uv_hrtime() + 2000000000ull;
    char *head_end = NULL;
    while (!head_end && uv_hrtime() < end && !r->eof) {
        rx_fill(f, fd, r, 5);
        if (r->len) {
            r->buf = realloc(r->buf, r->cap + 1);
            r->buf[r->len] = 0;
            head_end = strstr((char *)r->buf, "\r\n\r\n");
        }
    }
    assert_non_null(head_end);
    int code = atoi((char *)r->buf + 9);
    if (code == 101)
        assert_non_null(
            strstr((char *)r->buf, "Sec-WebSocket-Accept: s3pPLMBiTxaQ9kYGzzhZRbK+xOo=\r\n"));
    rx_consume(r, (size_t)(head_end + 4 - (char *)r->buf));
    return code;
}

/* A masked client frame. */
static size_t client_frame(uint8_t *out, int fin, int opcode, const uint8_t *data, size_t n,
                           bool mask)
{
    size_t off = 0;
    out[off++] = (uint8_t)((fin ? 0x80 : 0) | opcode);
    uint8_t m = mask ? 0x80 : 0;
    if (n < 126) {
        out[off++] = (uint8_t)(m | n);
    } else if (n < 65536) {
        out[off++] = m | 126;
        out[off++] = (uint8_t)(n >> 8);
        out[off++] = (uint8_t)n;
    } else {
        out[off++] = m | 127;
        for (int i = 7; i >= 0; i--)
            out[off++] = (uint8_t)((uint64_t)n >> (8 * i));
    }
    static const uint8_t key[4] = {0x12, 0x34, 0x56, 0x78};
    if (mask) {
        memcpy(out + off, key, 4);
        off += 4;
    }
    for (size_t i = 0; i < n; i++)
        out[off + i] = mask ? data[i] ^ key[i % 4] : data[i];
    return off + n;
}

/* ---- tests ---- */

static void test_accept_key_matches_rfc6455_sample(void **state)
{
    char out[29];
    srv_ws_accept_key(sample_key, strlen(sample_key), out);
    assert_string_equal(out, "s3pPLMBiTxaQ9kYGzzhZRbK+xOo=");
}

static long json_int(json_t *o, const char *k)
{
    return (long)json_integer_value(json_object_get(o, k));
}

static void test_skeleton_then_every_frame_in_order(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream?units=mm"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    json_error_t e;
    json_t *j = json_loads(msg, 0, &e);
    assert_non_null(j);
    assert_string_equal(json_string_value(json_object_get(j, "type")), "skeleton");
    json_t *s0 = json_array_get(json_object_get(j, "subjects"), 0);
    assert_string_equal(json_string_value(json_object_get(s0, "name")), "Pat");
    json_t *b1 = json_array_get(json_object_get(s0, "bones"), 1);
    assert_string_equal(json_string_value(json_object_get(b1, "unity")), "LeftUpperLeg");
    assert_int_equal(json_int(b1, "parent"), 0);
    assert_true(fabs(json_real_value(json_object_get(b1, "length")) - 400.0) < 1e-9);
    assert_string_equal(json_string_value(json_object_get(
                            json_object_get(json_object_get(s0, "names"), "unity"), "tibia_l")),
                        "LeftLowerLeg");
    json_decref(j);
    free(msg);
    for (int i = 0; i < 50; i++)
        fx_publish(&f);
    for (int i = 1; i <= 50; i++) {
        assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
        j = json_loads(msg, 0, &e);
        assert_non_null(j);
        assert_string_equal(json_string_value(json_object_get(j, "type")), "frame");
        assert_int_equal(json_int(j, "seq"), i);
        assert_int_equal(json_int(j, "frame"), 100 + i);
        assert_string_equal(json_string_value(json_object_get(j, "session")), "abcdef0123456789");
        assert_int_equal(json_int(j, "recv_ns"), (long)(1000000000ull * (uint64_t)i + 1000));
        assert_string_equal(json_string_value(json_object_get(j, "units")), "mm");
        json_t *p = json_object_get(
            json_array_get(
                json_object_get(json_array_get(json_object_get(j, "subjects"), 0), "bones"), 0),
            "p");
        assert_true(fabs(json_real_value(json_array_get(p, 0)) - 10.0 * i) < 1e-9);
        json_decref(j);
        free(msg);
    }
    /* the health hook lists the subscriber with nothing dropped */
    json_t *subs = json_array();
    f.out->ops->health(f.out, subs);
    assert_int_equal(json_array_size(subs), 1);
    assert_int_equal(json_int(json_array_get(subs, 0), "dropped"), 0);
    assert_int_equal(json_int(json_array_get(subs, 0), "sent"), 52); /* 101 + skeleton + 50 */
    json_decref(subs);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

static void test_binary_frames_decode_and_subset(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(
        ws_handshake(&f, fd, &r, "/stream?format=binary&bones=femur_l,tibia_l&axes=yup"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1); /* skeleton: text */
    free(msg);
    fx_publish(&f);
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 2);
    proto_bin_subject subj[2];
    proto_bin_bone bones[8];
    proto_bin_frame bf = {.max_subjects = 2, .subjects = subj, .max_bones = 8, .bones = bones};
    assert_int_equal(proto_frame_bin_decode((uint8_t *)msg, len, &bf, NULL), 0);
    assert_int_equal(len, PROTO_BIN_HDR_LEN + PROTO_BIN_SUBJ_LEN + 2 * PROTO_BIN_BONE_LEN);
    assert_int_equal(bf.seq, 1);
    assert_int_equal(bf.axes, PROTO_AXES_YUP);
    assert_int_equal(bf.units, PROTO_UNITS_M);
    assert_int_equal(bf.nbones, 2);
    assert_int_equal(bones[0].index, 1);
    assert_int_equal(bones[1].index, 2);
    /* femur_l at (10, 20, 900) mm z-up -> (0.010, 0.900, -0.020) m y-up */
    assert_true(fabsf(bones[0].p[0] - 0.010f) < 1e-6f);
    assert_true(fabsf(bones[0].p[1] - 0.900f) < 1e-6f);
    assert_true(fabsf(bones[0].p[2] + 0.020f) < 1e-6f);
    assert_true(fabsf(bones[0].gap_mm - 0.25f) < 1e-6f);
    free(msg);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

static void test_slow_subscriber_drops_while_others_get_every_frame(void **state)
{
    fx f;
    fx_open(&f, 8);
    int fast = tu_tcp_connect(f.port, 0);
    int slow = tu_tcp_connect(f.port, 4096);
    rx rf = {0}, rs = {0};
    assert_int_equal(ws_handshake(&f, fast, &rf, "/stream"), 101);
    assert_int_equal(ws_handshake(&f, slow, &rs, "/stream"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fast, &rf, &msg, &len, 2000), 1);
    free(msg);
    /* publish until the slow one's socket is full and it has dropped a few
     * hundred frames (loopback buffers take a few MB first) */
    int N = 0, next = 1, after = -1;
    for (int i = 0; i < 200000 && after != 0; i++, N++) {
        fx_publish(&f);
        if (after > 0)
            after--;
        if (after < 0 && i % 256 == 0) {
            json_t *subs = json_array();
            f.out->ops->health(f.out, subs);
            for (size_t k = 0; k < json_array_size(subs); k++)
                if (json_int(json_array_get(subs, k), "dropped") > 0)
                    after = 300;
            json_decref(subs);
        }
        /* the fast client reads what has arrived; the slow one never reads */
        rx_fill(&f, fast, &rf, 0);
        int op;
        uint8_t *p;
        size_t n, total;
        while (ws_frame(&rf, &op, &p, &n, &total)) {
            char *s = strstr((char *)p, "\"seq\":");
            assert_non_null(s);
            assert_int_equal(atoi(s + 6), next);
            next++;
            rx_consume(&rf, total);
        }
    }
    assert_int_equal(after, 0);
    while (next <= N) {
        assert_int_equal(ws_next(&f, fast, &rf, &msg, &len, 2000), 1);
        char *s = strstr(msg, "\"seq\":");
        assert_int_equal(atoi(s + 6), next);
        next++;
        free(msg);
    }
    json_t *subs = json_array();
    f.out->ops->health(f.out, subs);
    assert_int_equal(json_array_size(subs), 2);
    long drops_total = 0, zero = 0;
    for (size_t i = 0; i < 2; i++) {
        long d = json_int(json_array_get(subs, i), "dropped");
        drops_total += d;
        zero += d == 0;
    }
    assert_int_equal(zero, 1);
    assert_true(drops_total > 0);
    json_decref(subs);
    srv_text t;
    srv_text_init(&t);
    f.out->ops->metrics(f.out, &t);
    assert_non_null(strstr(t.buf, "bonecap_ws_subscriber_dropped_total{id="));
    char want[64];
    snprintf(want, sizeof want, "bonecap_ws_dropped_total %ld\n", drops_total);
    assert_non_null(strstr(t.buf, want));
    srv_text_fini(&t);
    /* every buffer still referenced is held by the slow queue, bounded */
    assert_true(srv_enc_nbufs(srv_ws_output_enc(f.out)) -
                    srv_enc_free_count(srv_ws_output_enc(f.out)) <=
                8 + 4);
    close(fast);
    close(slow);
    free(rf.buf);
    free(rs.buf);
    fx_close(&f);
}

/* Sends one bad frame and expects a close frame with status, then EOF. */
static void expect_close_after(fx *f, const uint8_t *frame, size_t n, int status)
{
    int fd = tu_tcp_connect(f->port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(f, fd, &r, "/stream"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(f, fd, &r, &msg, &len, 2000), 1); /* skeleton */
    free(msg);
    assert_int_equal(tu_send_all(fd, frame, n), 0);
    int op = ws_next(f, fd, &r, &msg, &len, 2000);
    assert_int_equal(op, 8);
    assert_int_equal(len, 2);
    assert_int_equal(((uint8_t)msg[0] << 8) | (uint8_t)msg[1], status);
    free(msg);
    rx_fill(f, fd, &r, 200);
    assert_true(r.eof);
    close(fd);
    free(r.buf);
}

static void test_bad_client_frames_close_and_count(void **state)
{
    fx f;
    fx_open(&f, 16);
    uint8_t fr[70000], big[66000];
    memset(big, 'x', sizeof big);
    const uint8_t hi[2] = {'h', 'i'};
    expect_close_after(&f, fr, client_frame(fr, 1, 1, hi, 2, false), 1002); /* unmasked */
    size_t n = client_frame(fr, 1, 1, hi, 2, true);
    fr[0] |= 0x40; /* RSV1 without an extension */
    expect_close_after(&f, fr, n, 1002);
    expect_close_after(&f, fr, client_frame(fr, 1, 3, hi, 2, true), 1002); /* opcode 3 */
    expect_close_after(&f, fr, client_frame(fr, 0, 9, hi, 2, true), 1002); /* fragmented ping */
    expect_close_after(&f, fr, client_frame(fr, 1, 0, hi, 2, true), 1002); /* stray continuation */
    expect_close_after(&f, fr, client_frame(fr, 1, 2, big, sizeof big, true), 1009); /* too big */
    pump(&f, 20);
    const srv_http_stats *s = srv_http_stats_get(f.http);
    assert_int_equal(s->ws_closed, 6);
    assert_int_equal(s->ws_proto_errors, 6);
    /* the server still serves a well-behaved subscriber */
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    free(msg);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

/* A subscriber that stops reading and then sends a bad frame: the close
 * frame cannot be written behind the stuck queue, so the connection is cut
 * after close_timeout_ms (2000 by default) instead of holding its slot. */
static void test_closing_subscriber_that_never_reads_is_cut(void **state)
{
    fx f;
    fx_open(&f, 8);
    int slow = tu_tcp_connect(f.port, 4096);
    rx rs = {0};
    assert_int_equal(ws_handshake(&f, slow, &rs, "/stream"), 101);
    bool dropped = false;
    for (int i = 0; i < 200000 && !dropped; i++) {
        fx_publish(&f);
        if (i % 256 == 0) {
            uv_run(&f.loop, UV_RUN_NOWAIT);
            json_t *subs = json_array();
            f.out->ops->health(f.out, subs);
            dropped =
                json_array_size(subs) == 1 && json_int(json_array_get(subs, 0), "dropped") > 0;
            json_decref(subs);
        }
    }
    assert_true(dropped);
    uint8_t fr[64];
    const uint8_t hi[2] = {'h', 'i'};
    assert_int_equal(tu_send_all(slow, fr, client_frame(fr, 1, 1, hi, 2, false)), 0); /* unmasked */
    pump(&f, 2600);
    assert_int_equal(srv_http_subscribers(f.http), 0);
    assert_int_equal(srv_http_stats_get(f.http)->ws_proto_errors, 1);
    close(slow);
    free(rs.buf);
    fx_close(&f);
}

static void test_ping_pong_and_close_handshake(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    free(msg);
    uint8_t fr[256];
    const uint8_t ping[5] = {'h', 'e', 'l', 'l', 'o'};
    /* a ping split across two writes, and a text message the server ignores */
    size_t n = client_frame(fr, 1, 9, ping, 5, true);
    assert_int_equal(tu_send_all(fd, fr, 3), 0);
    pump(&f, 5);
    assert_int_equal(tu_send_all(fd, fr + 3, n - 3), 0);
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 10);
    assert_int_equal(len, 5);
    assert_memory_equal(msg, "hello", 5);
    free(msg);
    assert_int_equal(tu_send_all(fd, fr, client_frame(fr, 1, 1, ping, 5, true)), 0);
    const uint8_t bye[2] = {0x03, 0xe8};
    assert_int_equal(tu_send_all(fd, fr, client_frame(fr, 1, 8, bye, 2, true)), 0);
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 8);
    assert_int_equal(len, 2);
    assert_memory_equal(msg, bye, 2);
    free(msg);
    rx_fill(&f, fd, &r, 200);
    assert_true(r.eof);
    assert_int_equal(srv_http_subscribers(f.http), 0);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

static void test_bad_options_get_400_naming_the_option(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream?decimate=0"), 400);
    rx_fill(&f, fd, &r, 200);
    r.buf = realloc(r.buf, r.len + 1);
    r.buf[r.len] = 0;
    assert_string_equal((char *)r.buf, "bad option: decimate: '0' is not an integer 1..1000\n");
    close(fd);
    free(r.buf);
    fx_close(&f);
}

static void test_decimation_and_skeleton_change(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream?decimate=3"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    free(msg);
    for (int i = 0; i < 9; i++)
        fx_publish(&f);
    f.sk.generation = 2;
    f.out->ops->skeleton(f.out, &f.sk);
    fx_publish(&f);
    int want[] = {1, 4, 7};
    for (int i = 0; i < 3; i++) {
        assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
        char *s = strstr(msg, "\"seq\":");
        assert_int_equal(atoi(s + 6), want[i]);
        assert_non_null(strstr(msg, "\"skeleton\":1,"));
        free(msg);
    }
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    assert_non_null(strstr(msg, "{\"type\":\"skeleton\",\"skeleton\":2,"));
    free(msg);
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
    assert_non_null(strstr(msg, "\"seq\":10,\"skeleton\":2,"));
    free(msg);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

/* ---- UDP subscribers ---- */

static int udp_sock(int *port)
{
    int fd = tu_bind(SOCK_DGRAM, port);
    fcntl(fd, F_SETFL, O_NONBLOCK);
    return fd;
}

static void udp_control(int fd, int port, uint8_t type, uint64_t session, uint32_t seq,
                        const char *query)
{
    uint8_t msg[1200], dg[1200];
    size_t mlen = 0, dlen;
    if (type == PROTO_INGEST_T_SUBSCRIBE) {
        proto_ingest_subscribe s = {0};
        s.lease_ms = 0;
        s.query_len = strlen(query);
        memcpy(s.query, query, s.query_len + 1);
        mlen = (size_t)proto_ingest_subscribe_encode(&s, msg, sizeof msg);
    }
    assert_int_equal(
        proto_ingest_fragment_into(type, session, seq, msg, mlen, 0, dg, sizeof dg, &dlen, 1), 1);
    struct sockaddr_in a = {0};
    a.sin_family = AF_INET;
    a.sin_port = htons((uint16_t)port);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    assert_int_equal(sendto(fd, dg, dlen, 0, (struct sockaddr *)&a, sizeof a), (ssize_t)dlen);
}

/* Collects complete messages for ms; returns how many frame-out messages,
 * and the last skeleton/frame seen. */
typedef struct udp_rx {
    proto_reasm *r;
    int skeletons, frames, bad;
    char skel_units[8]; /* "units" of the last skeleton */
    long last_seq;
    size_t max_dgram;
} udp_rx;

static void udp_collect(fx *f, int fd, udp_rx *u, int ms)
{
    uint64_t end = uv_hrtime() + (uint64_t)ms * 1000000u;
    uint8_t dg[2048];
    do {
        uv_run(&f->loop, UV_RUN_NOWAIT);
        ssize_t n;
        while ((n = recv(fd, dg, sizeof dg, 0)) > 0) {
            if ((size_t)n > u->max_dgram)
                u->max_dgram = (size_t)n;
            proto_ingest_msg m;
            int r = proto_reasm_push(u->r, dg, (size_t)n, &m, NULL);
            if (r < 0)
                u->bad++;
            if (r != 1)
                continue;
            if (m.type == PROTO_INGEST_T_SKELETON_OUT) {
                u->skeletons++;
                assert_memory_equal(m.payload, "{\"type\":\"skeleton\"", 18);
                char head[256];
                size_t hl = m.len < sizeof head - 1 ? m.len : sizeof head - 1;
                memcpy(head, m.payload, hl);
                head[hl] = 0;
                const char *un = strstr(head, "\"units\":\"");
                assert_non_null(un);
                snprintf(u->skel_units, sizeof u->skel_units, "%.*s", (int)strcspn(un + 9, "\""),
                         un + 9);
            } else if (m.type == PROTO_INGEST_T_FRAME_OUT) {
                u->frames++;
                if (m.len >= 4 && memcmp(m.payload, "BCF1", 4) == 0) {
                    proto_bin_subject bs[4];
                    proto_bin_bone bb[16];
                    proto_bin_frame bf = {
                        .max_subjects = 4, .subjects = bs, .max_bones = 16, .bones = bb};
                    assert_int_equal(proto_frame_bin_decode(m.payload, m.len, &bf, NULL), 0);
                    assert_true((long)bf.seq > u->last_seq);
                    u->last_seq = bf.seq;
                    continue;
                }
                char tmp[8192];
                size_t l = m.len < sizeof tmp - 1 ? m.len : sizeof tmp - 1;
                memcpy(tmp, m.payload, l);
                tmp[l] = 0;
                char *s = strstr(tmp, "\"seq\":");
                assert_non_null(s);
                long seq = atol(s + 6);
                assert_true(seq > u->last_seq);
                u->last_seq = seq;
            }
        }
        usleep(200);
    } while (uv_hrtime() < end);
}

static void test_udp_static_target_subscribe_heartbeat_and_lease_expiry(void **state)
{
    fx f;
    fx_open(&f, 16);
    int tport, sport;
    int target = udp_sock(&tport);
    int dyn = udp_sock(&sport);
    srv_udp_out_config uc;
    srv_udp_out_config_init(&uc, NULL);
    uc.addr.port = 0;
    uc.lease_s = 0.3;
    uc.sweep_ms = 20;
    uc.ntargets = 1;
    snprintf(uc.targets[0].addr.host, sizeof uc.targets[0].addr.host, "127.0.0.1");
    uc.targets[0].addr.port = (uint16_t)tport;
    snprintf(uc.targets[0].options, sizeof uc.targets[0].options, "units=mm");
    srv_output *uo;
    assert_int_equal(srv_udp_output_open(&f.loop, &uc, &uo), 0);
    int uport = srv_udp_output_port(uo);
    uo->ops->skeleton(uo, &f.sk);
    proto_reasm_config rc = {8, PROTO_INGEST_MSG_MAX, 16};
    udp_rx ut = {0}, ud = {0};
    assert_int_equal(proto_reasm_new(&rc, &ut.r), 0);
    assert_int_equal(proto_reasm_new(&rc, &ud.r), 0);

    /* bad datagrams are counted, never answered */
    struct sockaddr_in a = {0};
    a.sin_family = AF_INET;
    a.sin_port = htons((uint16_t)uport);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    sendto(dyn, "garbage", 7, 0, (struct sockaddr *)&a, sizeof a);
    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 5, 1, "axes=up");
    udp_control(dyn, uport, PROTO_INGEST_T_HEARTBEAT, 5, 2, NULL);
    pump(&f, 20);
    assert_int_equal(srv_udp_output_stats(uo)->malformed, 1);
    assert_int_equal(srv_udp_output_stats(uo)->bad_options, 1);
    assert_int_equal(srv_udp_output_stats(uo)->unknown, 1);

    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 5, 3, "format=binary");
    pump(&f, 20);
    assert_int_equal(srv_udp_output_stats(uo)->subscribes, 1);
    /* frames for 0.5 s with heartbeats every 100 ms: the lease holds */
    for (int i = 0; i < 25; i++) {
        uo->ops->frame(uo, &(srv_pub){.seq = 1 + (uint32_t)i}); /* no subjects: legal */
        if (i % 5 == 0)
            udp_control(dyn, uport, PROTO_INGEST_T_HEARTBEAT, 5, 10 + (uint32_t)i, NULL);
        udp_collect(&f, target, &ut, 10);
        udp_collect(&f, dyn, &ud, 10);
    }
    assert_int_equal(srv_udp_output_stats(uo)->expired, 0);
    assert_int_equal(ut.skeletons, 1);
    assert_int_equal(ud.skeletons, 1);
    assert_int_equal(ud.frames, 25);
    /* large JSON frames to the static target: fragmented, <= 1200 bytes */
    for (int i = 0; i < 5; i++) {
        srv_pub_subject ps = {&f.view, f.poses, f.gaps, true};
        srv_pub pub = {0};
        pub.seq = 100 + (uint32_t)i;
        pub.nsubjects = 1;
        pub.subjects = &ps;
        uo->ops->frame(uo, &pub);
    }
    udp_collect(&f, target, &ut, 30);
    udp_collect(&f, dyn, &ud, 10);
    assert_int_equal(ud.frames, 30);
    assert_int_equal(ut.frames, 30);
    assert_int_equal(ut.last_seq, 104);
    assert_true(ut.max_dgram <= 1200);
    assert_int_equal(ut.bad, 0);
    /* no more heartbeats: the lease runs out, the static target stays */
    pump(&f, 450);
    assert_int_equal(srv_udp_output_stats(uo)->expired, 1);
    json_t *subs = json_array();
    uo->ops->health(uo, subs);
    assert_int_equal(json_array_size(subs), 1);
    assert_true(json_is_true(json_object_get(json_array_get(subs, 0), "static")));
    json_decref(subs);
    int before = ud.frames;
    uo->ops->frame(uo, &(srv_pub){.seq = 200});
    udp_collect(&f, dyn, &ud, 30);
    assert_int_equal(ud.frames, before);
    /* subscribe again, then unsubscribe */
    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 6, 1, "");
    pump(&f, 10);
    udp_control(dyn, uport, PROTO_INGEST_T_UNSUBSCRIBE, 6, 2, NULL);
    pump(&f, 10);
    assert_int_equal(srv_udp_output_stats(uo)->subscribes, 2);
    assert_int_equal(srv_udp_output_stats(uo)->unsubscribes, 1);
    srv_text t;
    srv_text_init(&t);
    uo->ops->metrics(uo, &t);
    assert_non_null(strstr(t.buf, "bonecap_udp_subscription_events_total{event=\"expired\"} 1\n"));
    srv_text_fini(&t);
    uo->ops->close(uo, tu_output_closed_cb);
    proto_reasm_free(ut.r);
    proto_reasm_free(ud.r);
    close(target);
    close(dyn);
    fx_close(&f);
}

static void test_udp_renewal_with_new_units_resends_the_skeleton_in_them(void **state)
{
    fx f;
    fx_open(&f, 16);
    int sport;
    int dyn = udp_sock(&sport);
    srv_udp_out_config uc;
    srv_udp_out_config_init(&uc, NULL);
    uc.addr.port = 0;
    srv_output *uo;
    assert_int_equal(srv_udp_output_open(&f.loop, &uc, &uo), 0);
    int uport = srv_udp_output_port(uo);
    uo->ops->skeleton(uo, &f.sk);
    proto_reasm_config rc = {8, PROTO_INGEST_MSG_MAX, 16};
    udp_rx ud = {0};
    assert_int_equal(proto_reasm_new(&rc, &ud.r), 0);

    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 9, 1, "units=m");
    udp_collect(&f, dyn, &ud, 30);
    assert_int_equal(ud.skeletons, 1);
    assert_string_equal(ud.skel_units, "m");
    /* the same units and axes: a renewal only */
    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 9, 2, "units=m&decimate=2");
    udp_collect(&f, dyn, &ud, 30);
    assert_int_equal(srv_udp_output_stats(uo)->renewals, 1);
    assert_int_equal(ud.skeletons, 1);
    /* new units: the skeleton again, in them, before the next frame */
    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 9, 3, "units=mm");
    udp_collect(&f, dyn, &ud, 30);
    assert_int_equal(srv_udp_output_stats(uo)->renewals, 2);
    assert_int_equal(ud.skeletons, 2);
    assert_string_equal(ud.skel_units, "mm");
    /* new axes too */
    udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 9, 4, "units=mm&axes=yup");
    udp_collect(&f, dyn, &ud, 30);
    assert_int_equal(ud.skeletons, 3);
    assert_int_equal(srv_udp_output_stats(uo)->subscribes, 1);
    assert_int_equal(srv_udp_output_stats(uo)->bad_options, 0);
    uo->ops->close(uo, tu_output_closed_cb);
    proto_reasm_free(ud.r);
    close(dyn);
    fx_close(&f);
}

/* The daemon's dispatch: every output sees the frame with the WebSocket
 * output's encoder as the shared cache, which is cleared after both. The
 * UDP output goes first here (the daemon's order is the order outputs were
 * added), so a shared pool it had emptied would fail the WebSocket encode. */
static void fx_publish_both(fx *f, srv_output *uo)
{
    f->seq++;
    for (int i = 0; i < 3; i++) {
        solver_pose *p = &f->poses[i];
        memset(p, 0, sizeof *p);
        p->p[0] = 10.0 * f->seq, p->p[1] = 20.0 * i, p->p[2] = 900.0;
        p->q[3] = 1;
        p->state = SOLVER_TRACKED;
        p->markers = 3;
        f->gaps[i] = i ? 0.25 * i : NAN;
    }
    srv_pub_subject ps = {&f->view, f->poses, f->gaps, true};
    srv_pub pub;
    memset(&pub, 0, sizeof pub);
    pub.seq = f->seq;
    pub.frame = 100 + f->seq;
    pub.rate = 250;
    pub.publish_ns = f->seq;
    pub.nsubjects = 1;
    pub.subjects = &ps;
    srv_enc *we = srv_ws_output_enc(f->out);
    pub.cache = we;
    uo->ops->frame(uo, &pub);
    f->out->ops->frame(f->out, &pub);
    srv_enc_cache_clear(we);
}

static void test_backed_up_udp_subscribers_cost_websocket_subscribers_no_frame(void **state)
{
    fx f;
    fx_open(&f, 16);
    int fd = tu_tcp_connect(f.port, 0);
    rx r = {0};
    assert_int_equal(ws_handshake(&f, fd, &r, "/stream"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1); /* skeleton */
    free(msg);

    /* 32 UDP subscribers, each with a format of its own, on one port */
    int sport;
    int dyn = udp_sock(&sport);
    srv_udp_out_config uc;
    srv_udp_out_config_init(&uc, NULL);
    uc.addr.port = 0;
    uc.queue_depth = 16;
    assert_int_equal(uc.max_subscribers, 32);
    srv_output *uo;
    assert_int_equal(srv_udp_output_open(&f.loop, &uc, &uo), 0);
    uo->ops->skeleton(uo, &f.sk);
    int uport = srv_udp_output_port(uo);
    for (uint32_t i = 0; i < 32; i++) {
        char q[64];
        snprintf(q, sizeof q, "subjects=Pat,X%u", i);
        udp_control(dyn, uport, PROTO_INGEST_T_SUBSCRIBE, 100 + i, 1, q);
    }
    pump(&f, 50);
    assert_int_equal(srv_udp_output_stats(uo)->subscribes, 32);

    /* Their socket stops taking datagrams while 40 frames are published
     * (the loop does not run, so no send completes): each UDP queue backs
     * up with datagram sets and drops its oldest. */
    blocked_port = htons((uint16_t)sport);
    for (int i = 0; i < 40; i++)
        fx_publish_both(&f, uo);

    /* the WebSocket subscriber got every frame, in order */
    for (int i = 1; i <= 40; i++) {
        assert_int_equal(ws_next(&f, fd, &r, &msg, &len, 2000), 1);
        json_t *j = json_loads(msg, 0, NULL);
        assert_non_null(j);
        assert_int_equal(json_int(j, "seq"), i);
        json_decref(j);
        free(msg);
    }
    const srv_enc_stats *ws = srv_enc_stats_get(srv_ws_output_enc(f.out));
    assert_int_equal(ws->pool_empty, 0);
    assert_int_equal(srv_http_stats_get(f.http)->encode_failed, 0);
    json_t *subs = json_array();
    f.out->ops->health(f.out, subs);
    assert_int_equal(json_int(json_array_get(subs, 0), "dropped"), 0);
    assert_int_equal(json_int(json_array_get(subs, 0), "encode_failed"), 0);
    json_decref(subs);
    /* The UDP sets lived in the UDP output's pool: the WebSocket pool held
     * at most its subscriber's queue (16 + 4) and one frame's messages (its
     * own and the 32 the UDP output fragmented), never the 32 x 17 sets. */
    assert_true(ws->in_use_max <= 20 + 33);
    /* and each UDP queue did back up: 17 sets kept, the rest dropped */
    assert_true(srv_udp_output_stats(uo)->dropped >= 32 * (40 - 17));
    assert_int_equal(srv_udp_output_stats(uo)->encode_failed, 0);
    blocked_port = 0;
    uo->ops->close(uo, tu_output_closed_cb);
    close(dyn);
    close(fd);
    free(r.buf);
    fx_close(&f);
}

/* ---- the filtered stream ---- */

static double ws_noise(uint64_t *st)
{
    double s = 0;
    for (int i = 0; i < 12; i++) {
        *st = *st * 6364136223846793005ull + 1442695040888963407ull;
        s += (double)(*st >> 11) / 9007199254740992.0;
    }
    return s - 6.0;
}

/* One frame with the pelvis at rest at x = 100 mm plus 0.5 mm noise, through
 * the UDP output (uo, may be NULL) and the WebSocket output with the shared
 * cache, as the daemon does. */
static void fx_publish_noisy(fx *f, srv_output *uo, uint64_t *st)
{
    f->seq++;
    for (int i = 0; i < 3; i++) {
        solver_pose *p = &f->poses[i];
        memset(p, 0, sizeof *p);
        p->p[0] = 100.0 + 0.5 * ws_noise(st), p->p[1] = 20.0 * i, p->p[2] = 900.0;
        p->q[3] = 1;
        p->state = i == 2 ? SOLVER_PREDICTED : SOLVER_TRACKED;
        p->markers = 3;
        f->gaps[i] = i ? 0.25 * i : NAN;
    }
    srv_pub_subject ps = {&f->view, f->poses, f->gaps, true};
    srv_pub pub;
    memset(&pub, 0, sizeof pub);
    pub.session_id = 5;
    pub.seq = f->seq;
    pub.frame = 100 + f->seq;
    pub.rate = 250;
    pub.publish_ns = f->seq;
    pub.nsubjects = 1;
    pub.subjects = &ps;
    srv_enc *we = srv_ws_output_enc(f->out);
    pub.cache = we;
    if (uo)
        uo->ops->frame(uo, &pub);
    f->out->ops->frame(f->out, &pub);
    srv_enc_cache_clear(we);
}

/* x of the pelvis, the frame number and whether the frame says it is
 * filtered, from a JSON frame message; states must be the solver's. */
static void frame_pelvis(const char *msg, double *x, long *frame, bool *filtered)
{
    json_error_t e;
    json_t *j = json_loads(msg, 0, &e);
    assert_non_null(j);
    assert_string_equal(json_string_value(json_object_get(j, "type")), "frame");
    *frame = json_int(j, "frame");
    json_t *fl = json_object_get(j, "filter");
    *filtered = fl && json_is_string(fl) && strcmp(json_string_value(fl), "oneeuro") == 0;
    json_t *bones = json_object_get(json_array_get(json_object_get(j, "subjects"), 0), "bones");
    *x = json_real_value(json_array_get(json_object_get(json_array_get(bones, 0), "p"), 0));
    assert_string_equal(json_string_value(json_object_get(json_array_get(bones, 0), "state")),
                        "tracked");
    assert_string_equal(json_string_value(json_object_get(json_array_get(bones, 2), "state")),
                        "predicted");
    json_decref(j);
}

/* A raw and a filtered WebSocket subscriber on the same output get the same
 * frame numbers; the filtered one's frames say so and their jitter is
 * several times lower; a UDP subscriber asking with the subscribe flag
 * (no filter= in its query) gets the filtered frames too, encoded from the
 * same shared cache, with the filter run once per frame. */
static void test_filtered_and_raw_subscribers_same_frames_filtered_smoother(void **state)
{
    fx f;
    fx_open(&f, 256);
    int fr = tu_tcp_connect(f.port, 0), ff = tu_tcp_connect(f.port, 0);
    rx rr = {0}, rf = {0};
    assert_int_equal(ws_handshake(&f, fr, &rr, "/stream?units=mm"), 101);
    assert_int_equal(ws_handshake(&f, ff, &rf, "/stream?units=mm&filter=oneeuro"), 101);
    char *msg;
    size_t len;
    assert_int_equal(ws_next(&f, fr, &rr, &msg, &len, 2000), 1); /* skeletons */
    free(msg);
    assert_int_equal(ws_next(&f, ff, &rf, &msg, &len, 2000), 1);
    free(msg);

    srv_udp_out_config uc;
    srv_udp_out_config_init(&uc, NULL);
    uc.addr.port = 0;
    srv_output *uo;
    assert_int_equal(srv_udp_output_open(&f.loop, &uc, &uo), 0);
    uo->ops->skeleton(uo, &f.sk);
    int sport, us = udp_sock(&sport);
    {
        proto_ingest_subscribe sb = {0};
        strcpy(sb.query, "units=mm");
        sb.query_len = strlen(sb.query);
        sb.flags = PROTO_INGEST_SUB_F_FILTERED;
        uint8_t m[64], dg[1200];
        size_t dl;
        int ml = proto_ingest_subscribe_encode(&sb, m, sizeof m);
        assert_int_equal(ml, 6 + 8 + 4);
        assert_int_equal(proto_ingest_fragment_into(PROTO_INGEST_T_SUBSCRIBE, 77, 1, m, (size_t)ml,
                                                    0, dg, sizeof dg, &dl, 1),
                         1);
        struct sockaddr_in a = tu_loopback(srv_udp_output_port(uo));
        assert_int_equal(sendto(us, dg, dl, 0, (struct sockaddr *)&a, sizeof a), (ssize_t)dl);
    }
    pump(&f, 50);
    assert_int_equal(srv_udp_output_stats(uo)->subscribes, 1);

    enum { N = 200 };
    uint64_t st = 99;
    double sr = 0, sf = 0, su = 0;
    int n = 0, nu = 0;
    proto_reasm_config rc = {8, PROTO_INGEST_MSG_MAX, 16};
    proto_reasm *ra;
    assert_int_equal(proto_reasm_new(&rc, &ra), 0);
    uint8_t dgb[2048];
    for (int i = 1; i <= N; i++) {
        fx_publish_noisy(&f, uo, &st);
        double xr, xf;
        long nr, nf;
        bool fl_r, fl_f;
        assert_int_equal(ws_next(&f, fr, &rr, &msg, &len, 2000), 1);
        frame_pelvis(msg, &xr, &nr, &fl_r);
        free(msg);
        assert_int_equal(ws_next(&f, ff, &rf, &msg, &len, 2000), 1);
        frame_pelvis(msg, &xf, &nf, &fl_f);
        free(msg);
        assert_int_equal(nr, 100 + i);
        assert_int_equal(nf, nr);
        assert_false(fl_r);
        assert_true(fl_f);
        if (i > 100) {
            sr += (xr - 100) * (xr - 100);
            sf += (xf - 100) * (xf - 100);
            n++;
        }
        ssize_t got;
        uv_run(&f.loop, UV_RUN_NOWAIT);
        while ((got = recv(us, dgb, sizeof dgb, 0)) > 0) {
            proto_ingest_msg m;
            if (proto_reasm_push(ra, dgb, (size_t)got, &m, NULL) != 1 ||
                m.type != PROTO_INGEST_T_FRAME_OUT)
                continue;
            char tmp[8192];
            size_t l = m.len < sizeof tmp - 1 ? m.len : sizeof tmp - 1;
            memcpy(tmp, m.payload, l);
            tmp[l] = 0;
            double xu;
            long nfu;
            bool flu;
            frame_pelvis(tmp, &xu, &nfu, &flu);
            assert_true(flu);
            /* the same filter, the same bytes as the WebSocket's */
            if (nfu == nf)
                assert_true(fabs(xu - xf) < 1e-9);
            if (nfu > 200) {
                su += (xu - 100) * (xu - 100);
                nu++;
            }
        }
    }
    pump(&f, 50);
    ssize_t got;
    while ((got = recv(us, dgb, sizeof dgb, 0)) > 0) {
        proto_ingest_msg m;
        if (proto_reasm_push(ra, dgb, (size_t)got, &m, NULL) == 1 &&
            m.type == PROTO_INGEST_T_FRAME_OUT) {
            char tmp[8192];
            size_t l = m.len < sizeof tmp - 1 ? m.len : sizeof tmp - 1;
            memcpy(tmp, m.payload, l);
            tmp[l] = 0;
            double xu;
            long nfu;
            bool flu;
            frame_pelvis(tmp, &xu, &nfu, &flu);
            assert_true(flu);
            if (nfu > 200) {
                su += (xu - 100) * (xu - 100);
                nu++;
            }
        }
    }
    sr = sqrt(sr / n);
    sf = sqrt(sf / n);
    su = nu ? sqrt(su / nu) : NAN;
    print_message("WebSocket: raw %.3f mm, filtered %.4f mm RMS jitter; UDP filtered %.4f mm "
                  "(%d frames)\n",
                  sr, sf, su, nu);
    assert_true(sr > 0.35 && sr < 0.65);
    assert_true(sf < sr / 4);
    assert_true(nu >= 90);
    assert_true(su < sr / 4);
    const srv_enc_stats *es = srv_enc_stats_get(srv_ws_output_enc(f.out));
    assert_int_equal(es->filtered, N); /* once per frame for three subscribers */
    proto_reasm_free(ra);
    close(us);
    close(fr);
    close(ff);
    free(rr.buf);
    free(rf.buf);
    uo->ops->close(uo, tu_output_closed_cb);
    fx_close(&f);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_accept_key_matches_rfc6455_sample),
        cmocka_unit_test(test_skeleton_then_every_frame_in_order),
        cmocka_unit_test(test_binary_frames_decode_and_subset),
        cmocka_unit_test(test_slow_subscriber_drops_while_others_get_every_frame),
        cmocka_unit_test(test_bad_client_frames_close_and_count),
        cmocka_unit_test(test_closing_subscriber_that_never_reads_is_cut),
        cmocka_unit_test(test_ping_pong_and_close_handshake),
        cmocka_unit_test(test_bad_options_get_400_naming_the_option),
        cmocka_unit_test(test_decimation_and_skeleton_change),
        cmocka_unit_test(test_udp_static_target_subscribe_heartbeat_and_lease_expiry),
        cmocka_unit_test(test_udp_renewal_with_new_units_resends_the_skeleton_in_them),
        cmocka_unit_test(test_backed_up_udp_subscribers_cost_websocket_subscribers_no_frame),
        cmocka_unit_test(test_filtered_and_raw_subscribers_same_frames_filtered_smoother),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
