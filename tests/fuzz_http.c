/* fuzz_http.c - libFuzzer target over the HTTP request parser, the route
 * and WebSocket handshake decisions, and the WebSocket frame receive path
 * of server/http.c and server/ws.c.
 *
 * The server files are compiled into this translation unit with the few
 * libuv calls that touch a socket (uv_write, uv_try_write, uv_read_stop,
 * uv_close, timers) replaced by recorders, so one input is one connection
 * with no socket and no loop: the input is fed in chunks whose size comes
 * from its first byte; if the request upgraded, the bytes after it are
 * WebSocket frames. Checked: no crash or sanitizer report, every answer
 * is a well-formed status line, and the connection's slot, queue entries
 * and buffers all come back (no leak).
 *
 * Build (needs the server libraries, unlike the protocol fuzzers):
 *   clang -I. -D_DEFAULT_SOURCE -std=c11 -g -O1 -fsanitize=fuzzer,address,undefined \
 *     tests/fuzz_http.c server/metrics.c server/log.c server/config.c protocol/stream.c \
 *     solver/*.c \
 *     -o build/fuzz/fuzz_http -luv -lwslay -lhttp_parser -lcrypto -ljansson -llapacke -llapack -lblas -lm
 *   build/fuzz/fuzz_http tests/corpus/http
 */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <uv.h>

static char fz_out[1 << 16];
static size_t fz_out_len;

static int fz_record(const uv_buf_t *bufs, unsigned n)
{
    size_t total = 0;
    for (unsigned i = 0; i < n; i++) {
        size_t l = bufs[i].len;
        if (fz_out_len + l > sizeof fz_out)
            l = sizeof fz_out - fz_out_len;
        memcpy(fz_out + fz_out_len, bufs[i].base, l);
        fz_out_len += l;
        total += bufs[i].len;
    }
    return (int)total;
}

static int fz_uv_try_write(uv_stream_t *s, const uv_buf_t *bufs, unsigned n)
{
    return fz_record(bufs, n);
}

static int fz_uv_write(uv_write_t *req, uv_stream_t *s, const uv_buf_t *bufs, unsigned n,
                       uv_write_cb cb)
{
    fz_record(bufs, n);
    cb(req, 0);
    return 0;
}

static int fz_uv_read_stop(uv_stream_t *s) { return 0; }

static void fz_uv_close(uv_handle_t *h, uv_close_cb cb)
{
    if (cb)
        cb(h);
}

static int fz_uv_timer_start(uv_timer_t *t, uv_timer_cb cb, uint64_t a, uint64_t b) { return 0; }

static int fz_uv_timer_stop(uv_timer_t *t) { return 0; }

#define uv_try_write fz_uv_try_write
#define uv_write fz_uv_write
#define uv_read_stop fz_uv_read_stop
#define uv_close fz_uv_close
#define uv_timer_start fz_uv_timer_start
#define uv_timer_stop fz_uv_timer_stop

#include "server/encode.c"
#include "server/subopts.c"
#undef container_of
#include "server/ws.c"
#undef container_of
#include "server/http.c"

static json_t *fz_health(void *arg) { return json_pack("{s:s}", "status", "ok"); }

static int fz_metrics(void *arg, srv_text *out) { return srv_text_printf(out, "bonecap_x 1\n"); }

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static srv_http *h;
    if (!h) {
        srv_log_set_level(SRV_LOG_ERROR + 1);
        h = calloc(1, sizeof *h);
        srv_http_config_init(&h->cfg, NULL);
        h->cfg.max_request = 2048;
        h->cfg.max_headers = 16;
        h->cfg.queue_depth = 4;
        h->cfg.max_conns = 1;
        h->cfg.max_ws = 1;
        h->hooks = (srv_http_hooks){fz_health, fz_metrics, NULL};
        srv_enc_config ec = {64, 4096, 0};
        srv_enc_new(&ec, &h->enc);
        h->nslots = 1;
        h->slots = calloc(1, sizeof *h->slots);
        h->entries = calloc(h->cfg.queue_depth + 4, sizeof *h->entries);
        h->slots[0].q = h->entries;
        h->free_list = &h->slots[0];
        settings.on_url = on_url;
        settings.on_header_field = on_header_field;
        settings.on_header_value = on_header_value;
        settings.on_headers_complete = on_headers_complete;
        settings.on_message_complete = on_message_complete;
        settings.on_body = on_body;
    }
    if (size == 0)
        return 0;
    size_t chunk = (size_t)(data[0] % 64) + 1;
    data++, size--;
    /* what accept_one does, without the socket */
    conn *c = h->free_list;
    if (!c)
        abort();
    h->free_list = c->next_free;
    srv_ws_entry *q = c->q;
    memset(c, 0, offsetof(conn, rbuf));
    c->q = q;
    memset(&c->ws, 0, sizeof c->ws);
    c->next = c->prev = c->next_free = NULL;
    c->h = h;
    c->tcp.data = c->timer.data = c;
    c->handles = 2;
    srv_text_init(&c->resp);
    h->nconns++;
    h->nactive++;
    http_parser_init(&c->parser, HTTP_REQUEST);
    c->parser.data = c;
    fz_out_len = 0;
    size_t free_before = srv_enc_free_count(h->enc);

    for (size_t off = 0; off < size && !c->closing; off += chunk) {
        size_t n = size - off < chunk ? size - off : chunk;
        if (c->mode == C_HTTP)
            feed_http(c, (const char *)data + off, n);
        else if (c->mode == C_WS)
            srv_ws_on_read(&c->ws, data + off, n);
        else
            break;
    }
    if (fz_out_len && memcmp(fz_out, "HTTP/1.1 ", 9) != 0)
        abort();
    if (!c->closing)
        conn_close(c);
    if (h->free_list != c || h->nconns != 0 || h->nws != 0)
        abort();
    /* the skeleton cache is empty (no skeleton), so every pool buffer is back */
    if (srv_enc_free_count(h->enc) != free_before)
        abort();
    return 0;
}
