/* test_tail.c - `bonecap tail` against test doubles: a tiny WebSocket server
 * written here (one TCP connection, the RFC 6455 handshake, unmasked server
 * frames, masked client frames checked) and a UDP "daemon" that takes the
 * subscription and sends frame-out messages. Checks the printed lines, the
 * --json output, drop counting, the close handshake and the error lines.
 * Runs build/bonecap. */
#define _GNU_SOURCE /* strcasestr */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <openssl/evp.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "clients/ws_client.h"
#include "protocol/ingest.h"
#include "protocol/stream.h"
#include "tests/testutil.h"

/* build/bonecap, or the one of the build tree this test runs from. */
static char bonecap[512];

static char tmpdir[64];

static int setup(void **state)
{
    snprintf(tmpdir, sizeof tmpdir, "/tmp/bonecap-tail-XXXXXX");
    assert_non_null(mkdtemp(tmpdir));
    signal(SIGPIPE, SIG_IGN);
    return 0;
}

static int teardown(void **state) { return tu_remove_tree(tmpdir); }

/* ---- child process ---- */

/* Starts bonecap with args (NULL-terminated, without the binary). */
static pid_t spawn(const char *const *args)
{
    char *argv[32];
    size_t n = 0;
    argv[n++] = bonecap;
    for (; args[n - 1] && n < 31; n++)
        argv[n] = (char *)args[n - 1];
    argv[n] = NULL;
    return tu_spawn(argv, tmpdir, "");
}

static int finish(pid_t pid, int timeout_ms)
{
    int rc = tu_wait(pid, timeout_ms);
    if (rc < 0)
        fail_msg("bonecap tail did not exit within %d ms", timeout_ms);
    return rc;
}

/* ---- WebSocket server double ---- */

static int tcp_listen(int *port)
{
    int fd = socket(AF_INET, SOCK_STREAM, 0);
    assert_true(fd >= 0);
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    struct sockaddr_in a;
    memset(&a, 0, sizeof a);
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    assert_int_equal(bind(fd, (struct sockaddr *)&a, sizeof a), 0);
    assert_int_equal(listen(fd, 4), 0);
    socklen_t sl = sizeof a;
    assert_int_equal(getsockname(fd, (struct sockaddr *)&a, &sl), 0);
    *port = ntohs(a.sin_port);
    return fd;
}

static int accept_one(int lfd)
{
    struct pollfd p = {lfd, POLLIN, 0};
    assert_int_equal(poll(&p, 1, 5000), 1);
    int fd = accept(lfd, NULL, NULL);
    assert_true(fd >= 0);
    int one = 1;
    setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    return fd;
}

static void write_all(int fd, const void *buf, size_t len)
{
    const uint8_t *b = buf;
    while (len) {
        ssize_t r = write(fd, b, len);
        assert_true(r > 0);
        b += r;
        len -= (size_t)r;
    }
}

/* Reads the HTTP request into req (NUL terminated). */
static void read_request(int fd, char *req, size_t size)
{
    size_t n = 0;
    req[0] = 0;
    while (!strstr(req, "\r\n\r\n")) {
        struct pollfd p = {fd, POLLIN, 0};
        assert_int_equal(poll(&p, 1, 5000), 1);
        ssize_t r = read(fd, req + n, size - 1 - n);
        assert_true(r > 0);
        n += (size_t)r;
        req[n] = 0;
    }
}

/* RFC 6455 section 4.2.2, computed independently of the client. */
static void accept_for(const char *req, char out[64])
{
    const char *k = strcasestr(req, "\r\nSec-WebSocket-Key:");
    assert_non_null(k);
    k += strlen("\r\nSec-WebSocket-Key:");
    while (*k == ' ')
        k++;
    char buf[128];
    size_t kl = strcspn(k, "\r");
    assert_true(kl < 64);
    snprintf(buf, sizeof buf, "%.*s258EAFA5-E914-47DA-95CA-C5AB0DC85B11", (int)kl, k);
    unsigned char md[EVP_MAX_MD_SIZE];
    unsigned int ml;
    assert_true(EVP_Digest(buf, strlen(buf), md, &ml, EVP_sha1(), NULL));
    EVP_EncodeBlock((unsigned char *)out, md, (int)ml);
}

/* Server frame: never masked. extra (may be NULL) goes out in the same
 * write, which lets a test put a frame in the handshake's segment. */
static size_t frame_bytes(uint8_t *out, bool fin, int opcode, const void *data, size_t len)
{
    size_t h = 0;
    out[h++] = (uint8_t)((fin ? 0x80 : 0) | opcode);
    if (len < 126) {
        out[h++] = (uint8_t)len;
    } else if (len < 65536) {
        out[h++] = 126;
        out[h++] = (uint8_t)(len >> 8);
        out[h++] = (uint8_t)len;
    } else {
        out[h++] = 127;
        for (int i = 7; i >= 0; i--)
            out[h++] = (uint8_t)((uint64_t)len >> (8 * i));
    }
    memcpy(out + h, data, len);
    return h + len;
}

static void ws_send(int fd, bool fin, int opcode, const void *data, size_t len)
{
    uint8_t *b = malloc(len + 16);
    assert_non_null(b);
    write_all(fd, b, frame_bytes(b, fin, opcode, data, len));
    free(b);
}

static void ws_text(int fd, const char *s) { ws_send(fd, true, 1, s, strlen(s)); }

/* Reads one client frame; asserts it is masked; returns the opcode and
 * unmasks the payload into buf (len in *n). -1 on EOF/timeout. */
static int ws_read_client(int fd, uint8_t *buf, size_t size, size_t *n)
{
    uint8_t h[14];
    size_t have = 0, need = 2;
    while (have < need) {
        struct pollfd p = {fd, POLLIN, 0};
        if (poll(&p, 1, 5000) != 1)
            return -1;
        ssize_t r = read(fd, h + have, need - have);
        if (r <= 0)
            return -1;
        have += (size_t)r;
        if (have >= 2) {
            size_t l7 = h[1] & 0x7f;
            need = 2 + (l7 == 126 ? 2 : l7 == 127 ? 8 : 0) + 4;
        }
    }
    assert_true(h[1] & 0x80); /* RFC 6455: client frames are masked */
    size_t l7 = h[1] & 0x7f, len = l7, off = 2;
    if (l7 == 126) {
        len = (size_t)h[2] << 8 | h[3];
        off = 4;
    }
    assert_true(l7 != 127 && len <= size);
    const uint8_t *mask = h + off;
    size_t got = 0;
    while (got < len) {
        ssize_t r = read(fd, buf + got, len - got);
        if (r <= 0)
            return -1;
        got += (size_t)r;
    }
    for (size_t i = 0; i < len; i++)
        buf[i] ^= mask[i % 4];
    *n = len;
    return h[0] & 0x0f;
}

/* Waits for the client's close frame (answering nothing else) and answers
 * it. Returns the status code the client sent, or -1. */
static int ws_close_handshake(int fd)
{
    uint8_t b[256];
    size_t n;
    int op;
    while ((op = ws_read_client(fd, b, sizeof b, &n)) >= 0) {
        if (op == 8) {
            int code = n >= 2 ? (b[0] << 8 | b[1]) : 0;
            uint8_t c[2] = {0x03, 0xe8};
            ws_send(fd, true, 8, c, 2);
            return code;
        }
    }
    return -1;
}

static void handshake(int fd, char *req, size_t size, const char *accept_override,
                      const char *first_frame_text)
{
    read_request(fd, req, size);
    char acc[64];
    accept_for(req, acc);
    char resp[512];
    int n = snprintf(resp, sizeof resp,
                     "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                     "Connection: Upgrade\r\nSec-WebSocket-Accept: %s\r\n\r\n",
                     accept_override ? accept_override : acc);
    uint8_t buf[4096];
    memcpy(buf, resp, (size_t)n);
    size_t len = (size_t)n;
    if (first_frame_text)
        len += frame_bytes(buf + len, true, 1, first_frame_text, strlen(first_frame_text));
    write_all(fd, buf, len);
}

/* ---- messages ---- */

static const char *skeleton_json =
    "{\"type\":\"skeleton\",\"skeleton\":1,\"units\":\"mm\",\"axes\":\"zup\",\"subjects\":["
    "{\"name\":\"Test\",\"index\":0,\"generation\":1,\"bones\":["
    "{\"index\":0,\"name\":\"pelvis\",\"parent\":-1},{\"index\":1,\"name\":\"femur_l\",\"parent\":"
    "0},"
    "{\"index\":2,\"name\":\"tibia_l\",\"parent\":1}]}]}\n";

/* A live frame object as the daemon writes it; pad adds an unknown key of
 * that many characters (clients must ignore unknown keys). */
static char *frame_json(long frame, long seq, uint64_t capture_ns, size_t pad)
{
    char *b = malloc(2048 + pad);
    assert_non_null(b);
    int n =
        snprintf(b, 2048,
                 "{\"type\":\"frame\",\"frame\":%ld,\"rate\":100,\"timecode\":\"00:00:01:%02ld\","
                 "\"units\":\"mm\",\"axes\":\"zup\",\"session\":\"00000000000000ab\",\"seq\":%ld,"
                 "\"skeleton\":1,\"capture_ns\":%llu,\"recv_ns\":%llu,\"solved_ns\":%llu,"
                 "\"publish_ns\":%llu,\"subjects\":[{\"name\":\"Test\",\"bones\":["
                 "{\"name\":\"pelvis\",\"p\":[1.5,2,%ld],\"q\":[0,0,0,1],\"state\":\"tracked\","
                 "\"err_mm\":1,\"markers\":4},"
                 "{\"name\":\"femur_l\",\"p\":[4,5,6],\"q\":[0,0,0,1],\"state\":\"tracked\",\"err_"
                 "mm\":2,\"markers\":2},"
                 "{\"name\":\"tibia_l\",\"p\":[null,null,null],\"q\":[0,0,0,1],\"state\":\"lost\","
                 "\"err_mm\":0,\"markers\":0}]}]",
                 frame, frame % 100, seq, (unsigned long long)capture_ns,
                 (unsigned long long)capture_ns + 100000, (unsigned long long)capture_ns + 200000,
                 (unsigned long long)capture_ns + 300000, frame);
    if (pad) {
        n += snprintf(b + n, 2048, ",\"pad\":\"");
        memset(b + n, 'x', pad);
        n += (int)pad;
        b[n++] = '"';
    }
    snprintf(b + n, 8, "}\n");
    return b;
}

static void expect_frame_line(const char *out, long frame, long seq)
{
    char want[256];
    snprintf(want, sizeof want,
             "frame %ld 00:00:01:%02ld seq %ld | Test 2/3 tracked err 1.50 mm pelvis (1.5, 2, %ld)"
             " femur_l (4, 5, 6) mm\n",
             frame, frame % 100, seq, frame);
    if (!strstr(out, want))
        fail_msg("stdout lacks \"%s\":\n%s", want, out);
}

/* ---- tests ---- */

static void test_ws_accept_key_matches_rfc6455_example(void **state)
{
    char out[29];
    cli_ws_accept_key("dGhlIHNhbXBsZSBub25jZQ==", out);
    assert_string_equal(out, "s3pPLMBiTxaQ9kYGzzhZRbK+xOo=");
}

static void test_tail_prints_frames_rate_drops_and_latency(void **state)
{
    int port, lfd = tcp_listen(&port);
    char url[128];
    snprintf(url, sizeof url, "ws://127.0.0.1:%d/stream?format=json", port);
    const char *args[] = {"tail", url, "--count", "5", NULL};
    pid_t pid = spawn(args);
    int fd = accept_one(lfd);
    char req[4096];
    /* the skeleton rides in the handshake's own segment */
    handshake(fd, req, sizeof req, NULL, skeleton_json);
    assert_true(!strncmp(req, "GET /stream?format=json HTTP/1.1\r\n", 34));
    assert_non_null(strcasestr(req, "\r\nUpgrade: websocket\r\n"));
    assert_non_null(strcasestr(req, "\r\nConnection: Upgrade\r\n"));
    assert_non_null(strcasestr(req, "\r\nSec-WebSocket-Version: 13\r\n"));
    assert_non_null(strcasestr(req, "\r\nHost: 127.0.0.1:"));

    uint64_t now = (uint64_t)tu_real_ns();
    char *f1 = frame_json(101, 1, now - 2000000, 0);
    char *f2 = frame_json(102, 2, now - 2000000, 300);   /* 16-bit length */
    char *f3 = frame_json(103, 3, now - 2000000, 70000); /* 64-bit length */
    ws_text(fd, f1);
    /* f2 in two fragments with a ping in between */
    size_t h = strlen(f2) / 2;
    ws_send(fd, false, 1, f2, h);
    ws_send(fd, true, 9, "hi", 2);
    ws_send(fd, true, 0, f2 + h, strlen(f2) - h);
    ws_text(fd, f3);
    /* the client answers the ping with a masked pong carrying its data */
    uint8_t b[64];
    size_t n;
    assert_int_equal(ws_read_client(fd, b, sizeof b, &n), 10);
    assert_int_equal(n, 2);
    assert_memory_equal(b, "hi", 2);

    usleep(1100 * 1000); /* one statistics line */
    now = (uint64_t)tu_real_ns();
    char *f5 = frame_json(105, 5, now - 1000000, 0); /* seq 4 never comes */
    char *f6 = frame_json(106, 6, now - 1000000, 0);
    ws_text(fd, f5);
    ws_text(fd, f6);
    /* --count 5 reached: the client closes with 1000 */
    assert_int_equal(ws_close_handshake(fd), 1000);
    assert_int_equal(finish(pid, 5000), 0);

    char *out = tu_slurp(tmpdir, "out", NULL);
    assert_true(!strncmp(out, "skeleton 1: Test (3 bones)\n", 27));
    expect_frame_line(out, 101, 1);
    expect_frame_line(out, 102, 2);
    expect_frame_line(out, 103, 3);
    expect_frame_line(out, 105, 5);
    expect_frame_line(out, 106, 6);
    free(out);
    tu_assert_file_has(tmpdir, "err", "fr/s, drops 0 (total 0), latency now-capture mean ");
    tu_assert_file_has(tmpdir, "err", "publish-capture mean 0.300 p50 0.300 max 0.300 ms");
    tu_assert_file_has(tmpdir, "err", "bonecap tail: 5 frames in ");
    tu_assert_file_has(tmpdir, "err", "1 skeletons, drops 1,");
    free(f1);
    free(f2);
    free(f3);
    free(f5);
    free(f6);
    close(fd);
    close(lfd);
}

static void test_tail_json_prints_messages_verbatim_until_server_closes(void **state)
{
    int port, lfd = tcp_listen(&port);
    char url[128];
    snprintf(url, sizeof url, "ws://127.0.0.1:%d/stream?decimate=2", port);
    const char *args[] = {"tail", url, "--json", NULL};
    pid_t pid = spawn(args);
    int fd = accept_one(lfd);
    char req[4096];
    handshake(fd, req, sizeof req, NULL, NULL);
    if (strncmp(req, "GET /stream?decimate=2 HTTP/1.1\r\n", 33))
        fail_msg("request: %s", req);
    ws_text(fd, skeleton_json);
    char *f[4];
    long seqs[4] = {2, 4, 8, 10}; /* decimate=2: 6 is the one lost */
    for (int i = 0; i < 4; i++) {
        f[i] = frame_json(200 + seqs[i], seqs[i], (uint64_t)tu_real_ns(), 0);
        if (i == 1)
            f[i][strlen(f[i]) - 1] = 0; /* without the newline: printed with one */
        ws_text(fd, f[i]);
    }
    uint8_t code[2] = {0x03, 0xe8};
    ws_send(fd, true, 8, code, 2);
    uint8_t b[64];
    size_t n;
    assert_int_equal(ws_read_client(fd, b, sizeof b, &n), 8); /* close answered */
    assert_int_equal(finish(pid, 5000), 0);

    char *out = tu_slurp(tmpdir, "out", NULL);
    size_t want_len = strlen(skeleton_json);
    for (int i = 0; i < 4; i++)
        want_len += strlen(f[i]) + (i == 1);
    char *want = malloc(want_len + 1);
    assert_non_null(want);
    strcpy(want, skeleton_json);
    for (int i = 0; i < 4; i++) {
        strcat(want, f[i]);
        if (i == 1)
            strcat(want, "\n");
    }
    assert_string_equal(out, want);
    free(want);
    free(out);
    tu_assert_file_has(tmpdir, "err", "server closed the stream (status 1000)");
    tu_assert_file_has(tmpdir, "err", "4 frames in ");
    tu_assert_file_has(tmpdir, "err", "drops 1,");
    for (int i = 0; i < 4; i++)
        free(f[i]);
    close(fd);
    close(lfd);
}

static void test_tail_connection_errors_name_the_url_and_reason(void **state)
{
    char url[128];
    int port, lfd;

    /* wrong Sec-WebSocket-Accept */
    lfd = tcp_listen(&port);
    snprintf(url, sizeof url, "ws://127.0.0.1:%d/stream", port);
    const char *a1[] = {"tail", url, NULL};
    pid_t pid = spawn(a1);
    int fd = accept_one(lfd);
    char req[4096];
    handshake(fd, req, sizeof req, "AAAAAAAAAAAAAAAAAAAAAAAAAAA=", NULL);
    assert_int_equal(finish(pid, 5000), 1);
    char want[256];
    snprintf(
        want, sizeof want,
        "bonecap tail: %s: Sec-WebSocket-Accept is \"AAAAAAAAAAAAAAAAAAAAAAAAAAA=\", expected \"",
        url);
    tu_assert_file_has(tmpdir, "err", want);
    close(fd);

    /* not an upgrade */
    pid = spawn(a1);
    fd = accept_one(lfd);
    read_request(fd, req, sizeof req);
    const char *nf = "HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n";
    write_all(fd, nf, strlen(nf));
    assert_int_equal(finish(pid, 5000), 1);
    snprintf(want, sizeof want,
             "bonecap tail: %s: server answered \"HTTP/1.1 404 Not Found\" instead of 101 "
             "Switching Protocols\n",
             url);
    tu_assert_file_has(tmpdir, "err", want);
    close(fd);
    close(lfd);

    /* nobody listening (the port just closed) */
    pid = spawn(a1);
    assert_int_equal(finish(pid, 5000), 1);
    snprintf(want, sizeof want, "bonecap tail: %s: Connection refused\n", url);
    tu_assert_file_has(tmpdir, "err", want);

    /* misuse */
    const char *a2[] = {"tail", "http://127.0.0.1:1/", NULL};
    assert_int_equal(finish(spawn(a2), 5000), 2);
    tu_assert_file_has(
        tmpdir, "err",
        "bonecap tail: http://127.0.0.1:1/: expected ws://HOST:PORT/PATH or udp://HOST:PORT");
    const char *a3[] = {"tail", "ws://127.0.0.1:8080/stream", "--count", "0", NULL};
    assert_int_equal(finish(spawn(a3), 5000), 2);
    tu_assert_file_has(tmpdir, "err", "bonecap tail: --count: expected a positive number, got '0'");
    const char *a4[] = {"tail", "udp://127.0.0.1:51002?decimate=x", NULL};
    assert_int_equal(finish(spawn(a4), 5000), 2);
    tu_assert_file_has(tmpdir, "err", "decimate=x is not a positive count");
}

static void test_tail_stops_after_seconds(void **state)
{
    int port, lfd = tcp_listen(&port);
    char url[128];
    snprintf(url, sizeof url, "ws://127.0.0.1:%d/stream", port);
    const char *args[] = {"tail", url, "--seconds", "0.3", NULL};
    int64_t t0 = tu_mono_ms();
    pid_t pid = spawn(args);
    int fd = accept_one(lfd);
    char req[4096];
    handshake(fd, req, sizeof req, NULL, skeleton_json);
    assert_int_equal(ws_close_handshake(fd), 1000);
    assert_int_equal(finish(pid, 5000), 0);
    int64_t dt = tu_mono_ms() - t0;
    assert_true(dt >= 300 && dt < 3000);
    tu_assert_file_has(tmpdir, "err", "0 frames in ");
    close(fd);
    close(lfd);
}

/* ---- UDP ---- */

typedef struct udp_send_ctx {
    int fd;
    struct sockaddr_in to;
} udp_send_ctx;

static int udp_emit(const uint8_t *d, size_t len, void *arg)
{
    udp_send_ctx *c = arg;
    ssize_t r = sendto(c->fd, d, len, 0, (struct sockaddr *)&c->to, sizeof c->to);
    return r == (ssize_t)len ? 0 : -1;
}

/* Next control message from the client: returns its type, fills from and
 * the subscribe query if any. */
static int udp_control_recv(int fd, struct sockaddr_in *from, char *query, size_t qsize)
{
    uint8_t d[1500];
    struct pollfd p = {fd, POLLIN, 0};
    if (poll(&p, 1, 5000) != 1)
        return -1;
    socklen_t sl = sizeof *from;
    ssize_t n = recvfrom(fd, d, sizeof d, 0, (struct sockaddr *)from, &sl);
    assert_true(n > 0);
    proto_ingest_hdr h;
    assert_int_equal(proto_ingest_hdr_decode(d, (size_t)n, &h, NULL), 0);
    assert_int_equal(h.frag_count, 1);
    if (h.type == PROTO_INGEST_T_SUBSCRIBE && query) {
        proto_ingest_subscribe s;
        assert_int_equal(proto_ingest_subscribe_decode(h.payload, h.payload_len, &s, NULL), 0);
        snprintf(query, qsize, "%.255s", s.query);
    }
    return h.type;
}

static void test_tail_udp_subscribes_reassembles_and_unsubscribes(void **state)
{
    int port, fd = tu_bind(SOCK_DGRAM, &port);
    char url[128];
    snprintf(url, sizeof url, "udp://127.0.0.1:%d?subjects=Test&decimate=1", port);
    const char *args[] = {"tail", url, "--count", "3", NULL};
    pid_t pid = spawn(args);
    udp_send_ctx c = {fd, {0}};
    char query[256] = "";
    assert_int_equal(udp_control_recv(fd, &c.to, query, sizeof query), PROTO_INGEST_T_SUBSCRIBE);
    assert_string_equal(query, "subjects=Test&decimate=1");

    uint64_t session = 0x77;
    uint32_t seq = 0;
    assert_true(proto_ingest_fragment(PROTO_INGEST_T_SKELETON_OUT, session, seq++,
                                      (const uint8_t *)skeleton_json, strlen(skeleton_json), 0,
                                      udp_emit, &c) == 1);
    char *f1 = frame_json(301, 1, (uint64_t)tu_real_ns(), 0);
    char *f2 = frame_json(302, 2, (uint64_t)tu_real_ns(), 3000); /* four fragments */
    char *f4 = frame_json(304, 4, (uint64_t)tu_real_ns(), 0);
    assert_int_equal(proto_ingest_fragment(PROTO_INGEST_T_FRAME_OUT, session, seq++,
                                           (const uint8_t *)f1, strlen(f1), 0, udp_emit, &c),
                     1);
    assert_int_equal(proto_ingest_fragment(PROTO_INGEST_T_FRAME_OUT, session, seq++,
                                           (const uint8_t *)f2, strlen(f2), 0, udp_emit, &c),
                     4);
    assert_int_equal(proto_ingest_fragment(PROTO_INGEST_T_FRAME_OUT, session, seq++,
                                           (const uint8_t *)f4, strlen(f4), 0, udp_emit, &c),
                     1);
    /* after the third frame: heartbeats maybe, then the unsubscribe */
    int t;
    while ((t = udp_control_recv(fd, &c.to, NULL, 0)) == PROTO_INGEST_T_HEARTBEAT)
        ;
    assert_int_equal(t, PROTO_INGEST_T_UNSUBSCRIBE);
    assert_int_equal(finish(pid, 5000), 0);

    char *out = tu_slurp(tmpdir, "out", NULL);
    assert_true(!strncmp(out, "skeleton 1: Test (3 bones)\n", 27));
    const char *want =
        "frame 302 00:00:01:02 seq 2 | Test 2/3 tracked err 1.50 mm pelvis (1.5, 2, 302)";
    if (!strstr(out, want))
        fail_msg("stdout lacks \"%s\":\n%s", want, out);
    free(out);
    tu_assert_file_has(tmpdir, "err", "3 frames in ");
    tu_assert_file_has(tmpdir, "err", "drops 1,");
    tu_assert_file_has(tmpdir, "err", "bonecap tail: udp: 7 datagrams, 4 messages, 0 lost");
    free(f1);
    free(f2);
    free(f4);
    close(fd);
}

/* One binary frame after the skeleton; tail runs with extra_arg (or none). */
static void run_binary(const char *extra_arg)
{
    int port, lfd = tcp_listen(&port);
    char url[128];
    snprintf(url, sizeof url, "ws://127.0.0.1:%d/stream?format=binary", port);
    const char *args[] = {"tail", url, "--count", "1", extra_arg, NULL};
    pid_t pid = spawn(args);
    int fd = accept_one(lfd);
    char req[4096];
    handshake(fd, req, sizeof req, NULL, skeleton_json);

    proto_bone_frame bones[2] = {
        {"pelvis", {1, 2, 3}, {0, 0, 0, 1}, "tracked", 0.5, 4},
        {"femur_l", {4, 5, 6}, {0, 0, 0, 1}, "lost", 0, 0},
    };
    proto_subject_frame sf = {"Test", 2, bones, 0, NULL, NULL};
    proto_frame fr = {7, 100, "00:00:00:07", 1, &sf};
    proto_live live;
    memset(&live, 0, sizeof live);
    live.session = 0xab;
    live.seq = 9;
    live.skeleton = 1;
    live.capture_ns = 1000000000;
    live.publish_ns = 1000001000;
    proto_frame_extra x = {&live, NULL, NULL};
    uint8_t buf[1024];
    int n = proto_frame_bin_encode(&fr, &x, PROTO_UNITS_MM, buf, sizeof buf);
    assert_true(n > 0);
    ws_send(fd, true, 2, buf, (size_t)n);
    assert_int_equal(ws_close_handshake(fd), 1000);
    assert_int_equal(finish(pid, 5000), 0);
    close(fd);
    close(lfd);
}

static void test_tail_decodes_binary_frames_with_skeleton_names(void **state)
{
    run_binary(NULL);
    tu_assert_file_has(tmpdir, "out",
                       "frame 7 00:00:00:07 seq 9 | Test 1/2 tracked err 0.50 mm pelvis (1, 2, 3)"
                       " femur_l (4, 5, 6) mm\n");
    run_binary("--json");
    tu_assert_file_has(
        tmpdir, "out",
        "{\"type\":\"frame\",\"frame\":7,\"rate\":100,\"timecode\":\"00:00:00:07\","
        "\"units\":\"mm\",\"axes\":\"zup\",\"session\":\"00000000000000ab\",\"seq\":9,"
        "\"skeleton\":1,\"capture_ns\":1000000000,");
    tu_assert_file_has(
        tmpdir, "out",
        "\"subjects\":[{\"name\":\"Test\",\"index\":0,\"bones\":[{\"name\":\"pelvis\","
        "\"index\":0,\"p\":[1,2,3],\"q\":[0,0,0,1],\"state\":\"tracked\",\"err_mm\":0.5,"
        "\"markers\":4}");
}

int main(int argc, char **argv)
{
    (void)argc;
    tu_find_binary(bonecap, sizeof bonecap, argv[0], "bonecap");
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_ws_accept_key_matches_rfc6455_example),
        cmocka_unit_test(test_tail_prints_frames_rate_drops_and_latency),
        cmocka_unit_test(test_tail_json_prints_messages_verbatim_until_server_closes),
        cmocka_unit_test(test_tail_connection_errors_name_the_url_and_reason),
        cmocka_unit_test(test_tail_stops_after_seconds),
        cmocka_unit_test(test_tail_udp_subscribes_reassembles_and_unsubscribes),
        cmocka_unit_test(test_tail_decodes_binary_frames_with_skeleton_names),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
