/* test_http.c - the HTTP server on a loopback port: routes, hostile and
 * malformed requests (garbage, truncated, oversized, too many headers,
 * bodies, slowloris, too many connections, bad upgrades). After each the
 * server keeps serving and the case is counted. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>
#include <uv.h>

#include "server/http.h"
#include "server/log.h"
#include "tests/testutil.h"

typedef struct fx {
    uv_loop_t loop;
    srv_output *out;
    srv_http *http;
    int port;
    int health_calls;
} fx;

static json_t *fake_health(void *arg)
{
    ((fx *)arg)->health_calls++;
    return json_pack("{s:s,s:[]}", "status", "ok", "subscribers");
}

static int fake_metrics(void *arg, srv_text *out)
{
    return srv_text_printf(out, "# TYPE bonecap_frames_received_total counter\n"
                                "bonecap_frames_received_total 0\n");
}

static void fx_open(fx *f, size_t max_conns)
{
    memset(f, 0, sizeof *f);
    srv_log_set_level(SRV_LOG_ERROR);
    assert_int_equal(uv_loop_init(&f->loop), 0);
    srv_http_config hc;
    srv_http_config_init(&hc, NULL);
    hc.max_conns = max_conns;
    hc.max_ws = 4;
    hc.max_request = 2048;
    hc.max_headers = 16;
    hc.request_timeout_ms = 200;
    srv_http_hooks hooks = {fake_health, fake_metrics, f};
    f->port = tu_ws_open(&f->loop, &hc, &hooks, &f->out, &f->http);
}

static void fx_close(fx *f) { tu_ws_close(&f->loop, f->out); }

/* Reads until EOF (the server closes after every answer) or ms. Returns a
 * malloc'd NUL-terminated string. */
static char *read_all(fx *f, int fd, int ms, bool *eof)
{
    size_t cap = 65536, len = 0;
    char *buf = malloc(cap + 1);
    uint64_t end = uv_hrtime() + (uint64_t)ms * 1000000u;
    *eof = false;
    while (uv_hrtime() < end) {
        uv_run(&f->loop, UV_RUN_NOWAIT);
        ssize_t n = recv(fd, buf + len, cap - len, 0);
        if (n > 0) {
            len += (size_t)n;
            continue;
        }
        if (n == 0 || (n < 0 && errno == ECONNRESET)) {
            *eof = true;
            break;
        }
        usleep(200);
    }
    buf[len] = 0;
    return buf;
}

/* One request on a new connection: the whole answer, which must end with
 * the server closing. */
static char *request(fx *f, const char *req, size_t len)
{
    int fd = tu_tcp_connect(f->port, 0);
    tu_send_all(fd, req, len);
    bool eof;
    char *r = read_all(f, fd, 2000, &eof);
    assert_true(eof);
    close(fd);
    return r;
}

static int status_of(const char *r) { return strncmp(r, "HTTP/1.1 ", 9) == 0 ? atoi(r + 9) : -1; }

static const char *body_of(const char *r)
{
    const char *b = strstr(r, "\r\n\r\n");
    return b ? b + 4 : "";
}

static void expect(fx *f, const char *req, int code, const char *body)
{
    char *r = request(f, req, strlen(req));
    if (status_of(r) != code)
        fail_msg("request %.60s: got '%.80s'", req, r);
    if (body)
        assert_string_equal(body_of(r), body);
    free(r);
}

static void test_health_and_metrics(void **state)
{
    fx f;
    fx_open(&f, 8);
    char *r = request(&f, "GET /health HTTP/1.1\r\nHost: x\r\n\r\n", 33);
    assert_int_equal(status_of(r), 200);
    assert_non_null(strstr(r, "Content-Type: application/json\r\n"));
    assert_non_null(strstr(r, "Content-Length: 32\r\n"));
    assert_string_equal(body_of(r), "{\"status\":\"ok\",\"subscribers\":[]}");
    free(r);
    r = request(&f, "GET /metrics HTTP/1.0\r\n\r\n", 25);
    assert_int_equal(status_of(r), 200);
    assert_non_null(strstr(r, "Content-Type: text/plain; version=0.0.4\r\n"));
    assert_string_equal(body_of(r), "# TYPE bonecap_frames_received_total counter\n"
                                    "bonecap_frames_received_total 0\n");
    free(r);
    assert_int_equal(f.health_calls, 1);
    const srv_http_stats *s = srv_http_stats_get(f.http);
    assert_int_equal(s->health, 1);
    assert_int_equal(s->metrics, 1);
    fx_close(&f);
}

static void test_routes_and_methods(void **state)
{
    fx f;
    fx_open(&f, 8);
    expect(&f, "GET /nope HTTP/1.1\r\n\r\n", 404,
           "no such path (try /health, /metrics, /stream)\n");
    expect(&f, "GET /health/x HTTP/1.1\r\n\r\n", 404, NULL);
    expect(&f, "POST /health HTTP/1.1\r\n\r\n", 405, "/health takes GET only\n");
    expect(&f, "DELETE /metrics HTTP/1.1\r\n\r\n", 405, "/metrics takes GET only\n");
    expect(&f, "PUT /stream HTTP/1.1\r\n\r\n", 405, "/stream takes GET only\n");
    expect(&f, "GET /stream HTTP/1.1\r\n\r\n", 400,
           "/stream is a WebSocket: send Upgrade: websocket and Connection: Upgrade\n");
    expect(&f,
           "GET /stream HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Version: 8\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
           426, "Sec-WebSocket-Version must be 13\n");
    expect(&f,
           "GET /stream HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: short==\r\n\r\n",
           400, "Sec-WebSocket-Key missing or not the base64 of 16 bytes\n");
    expect(&f,
           "GET /stream HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Version: 13\r\n\r\n",
           400, "Sec-WebSocket-Key missing or not the base64 of 16 bytes\n");
    expect(&f,
           "GET /stream?axes=sideways HTTP/1.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
           "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
           400, "bad option: axes: 'sideways' is not zup, yup or yup-left\n");
    expect(&f, "GET http://x/health HTTP/1.1\r\n\r\n", 400, "request target must start with '/'\n");
    const srv_http_stats *s = srv_http_stats_get(f.http);
    assert_int_equal(s->not_found, 2);
    assert_int_equal(s->bad_method, 3);
    assert_int_equal(s->bad_version, 1);
    assert_int_equal(s->bad_request, 5);
    fx_close(&f);
}

static void test_malformed_requests_are_answered_and_counted(void **state)
{
    fx f;
    fx_open(&f, 8);
    expect(&f, "\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03garbage", 400, NULL);
    expect(&f, "GET / FOO/1.1\r\n\r\n", 400, NULL);
    expect(&f, "GET /health HTTP/1.1\r\nBad Header\r\n\r\n", 400, NULL);
    expect(&f, "GET /health HTTP/1.1\r\nContent-Length: 5\r\n\r\nhello", 413,
           "requests take no body\n");
    expect(&f, "GET /health HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n5\r\nhello\r\n0\r\n\r\n",
           413, NULL);
    /* headers over max_request (2048) */
    char big[4096];
    int n = snprintf(big, sizeof big, "GET /health HTTP/1.1\r\nX-Pad: ");
    memset(big + n, 'a', 3000);
    snprintf(big + n + 3000, sizeof big - (size_t)n - 3000, "\r\n\r\n");
    char *r = request(&f, big, strlen(big));
    assert_int_equal(status_of(r), 431);
    assert_string_equal(body_of(r), "request line and headers over 2048 bytes\n");
    free(r);
    /* more than max_headers (16) */
    char many[2048] = "GET /health HTTP/1.1\r\n";
    for (int i = 0; i < 20; i++)
        snprintf(many + strlen(many), sizeof many - strlen(many), "X-%d: y\r\n", i);
    strcat(many, "\r\n");
    expect(&f, many, 431, "more than 16 headers\n");
    /* a long URL */
    char url[4096] = "GET /";
    memset(url + 5, 'u', 2100);
    url[2105] = 0;
    strcat(url, " HTTP/1.1\r\n\r\n");
    r = request(&f, url, strlen(url));
    assert_true(status_of(r) == 414 || status_of(r) == 431);
    free(r);
    /* truncated: the client gives up half-way */
    int fd = tu_tcp_connect(f.port, 0);
    tu_send_all(fd, "GET /hea", 8);
    bool eof;
    free(read_all(&f, fd, 20, &eof));
    close(fd);
    const srv_http_stats *s = srv_http_stats_get(f.http);
    assert_int_equal(s->bad_request, 3);
    assert_true(s->too_large >= 5);
    /* still serving */
    expect(&f, "GET /health HTTP/1.1\r\n\r\n", 200, NULL);
    fx_close(&f);
}

static void test_slowloris_is_timed_out(void **state)
{
    fx f;
    fx_open(&f, 8);
    int fd = tu_tcp_connect(f.port, 0);
    const char *req = "GET /health HTTP/1.1\r\nX-Slow: ";
    uint64_t start = uv_hrtime();
    bool eof = false;
    char *r = NULL;
    /* one byte every 20 ms: the request never completes */
    for (int i = 0; i < 100 && !eof; i++) {
        tu_send_all(fd, i < 31 ? req + i : "a", 1);
        free(r);
        r = read_all(&f, fd, 20, &eof);
    }
    double ms = (double)(uv_hrtime() - start) / 1e6;
    assert_true(eof);
    assert_true(ms >= 190 && ms < 1000);
    assert_int_equal(status_of(r), 408);
    assert_string_equal(body_of(r), "request not complete within 200 ms\n");
    free(r);
    close(fd);
    /* an idle connection that sends nothing */
    fd = tu_tcp_connect(f.port, 0);
    r = read_all(&f, fd, 1000, &eof);
    assert_true(eof);
    assert_int_equal(status_of(r), 408);
    free(r);
    close(fd);
    assert_int_equal(srv_http_stats_get(f.http)->timeouts, 2);
    expect(&f, "GET /health HTTP/1.1\r\n\r\n", 200, NULL);
    fx_close(&f);
}

static void test_connections_over_the_limit_are_refused(void **state)
{
    fx f;
    fx_open(&f, 3);
    int fds[6];
    for (int i = 0; i < 6; i++)
        fds[i] = tu_tcp_connect(f.port, 0);
    bool eof;
    uint64_t end = uv_hrtime() + 500000000ull;
    while (srv_http_stats_get(f.http)->rejected_full < 3 && uv_hrtime() < end)
        uv_run(&f.loop, UV_RUN_NOWAIT);
    assert_int_equal(srv_http_stats_get(f.http)->accepted, 3);
    assert_int_equal(srv_http_stats_get(f.http)->rejected_full, 3);
    for (int i = 3; i < 6; i++) {
        char *r = read_all(&f, fds[i], 200, &eof);
        assert_true(eof);
        assert_string_equal(r, "");
        free(r);
    }
    for (int i = 0; i < 6; i++)
        close(fds[i]);
    /* the slots come back */
    for (int i = 0; i < 20; i++)
        uv_run(&f.loop, UV_RUN_NOWAIT), usleep(1000);
    expect(&f, "GET /health HTTP/1.1\r\n\r\n", 200, NULL);
    fx_close(&f);
}

static void test_pipelined_garbage_after_a_request_is_ignored(void **state)
{
    fx f;
    fx_open(&f, 8);
    const char req[] = "GET /health HTTP/1.1\r\n\r\nGET /metrics HTTP/1.1\r\n\r\n\x00\x01\x02";
    char *r = request(&f, req, sizeof req - 1);
    assert_int_equal(status_of(r), 200);
    assert_null(strstr(body_of(r), "HTTP/1.1"));
    free(r);
    assert_int_equal(srv_http_stats_get(f.http)->requests, 1);
    fx_close(&f);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_health_and_metrics),
        cmocka_unit_test(test_routes_and_methods),
        cmocka_unit_test(test_malformed_requests_are_answered_and_counted),
        cmocka_unit_test(test_slowloris_is_timed_out),
        cmocka_unit_test(test_connections_over_the_limit_are_refused),
        cmocka_unit_test(test_pipelined_garbage_after_a_request_is_ignored),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
