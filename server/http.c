/* http.c - HTTP server, routes, WebSocket upgrade and the subscribers
 * (http.h has the design). */
#include <ctype.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include <http_parser.h>
#include <openssl/evp.h>
#include <openssl/sha.h>

#include "server/http.h"
#include "server/log.h"
#include "server/subopts.h"
#include "server/ws.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

#define URL_MAX 2048
#define FIELD_MAX 64
#define VALUE_MAX 256
#define REJECT_SLOTS 8
#define WS_GUID "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

typedef enum conn_mode { C_HTTP = 0, C_RESP, C_WS } conn_mode;

typedef struct conn {
    srv_http *h;
    uv_tcp_t tcp;
    uv_timer_t timer;
    int handles; /* open handles; the slot is free when 0 */
    bool closing, reject;
    conn_mode mode;
    uint64_t id;
    char peer[64];

    http_parser parser;
    size_t req_bytes, nheaders;
    int hstate; /* 0 start, 1 in a field, 2 in a value */
    char field[FIELD_MAX + 1];
    size_t field_len;
    char value[VALUE_MAX + 1];
    size_t value_len;
    bool value_long;
    char url[URL_MAX + 1];
    size_t url_len;
    bool url_long, too_many, body, complete, dispatched;
    bool h_upgrade, h_conn_upgrade, h_version, h_version13;
    char ws_key[32];
    bool h_key, h_key_bad;

    uint8_t rbuf[4096];
    uv_write_t wreq;
    srv_text resp;

    srv_ws ws;
    srv_ws_entry *q; /* this slot's part of the entry pool */
    srv_fmt fmt;
    uint64_t nframes; /* frames offered (decimation phase) */
    uint64_t enc_failed;
    struct conn *next, *prev; /* subscribers list */
    struct conn *next_free;
} conn;

struct srv_http {
    uv_loop_t *loop;
    srv_http_config cfg;
    srv_http_hooks hooks;
    srv_enc *enc;
    uv_tcp_t listener;
    bool listening, closing, pending_accept;
    int port;
    size_t nslots, nconns, nactive, nws;
    conn *slots;
    srv_ws_entry *entries;
    conn *free_list;
    conn *subs; /* WebSocket subscribers */
    uint64_t next_id;
    const srv_skeleton *sk;
    srv_http_stats stats;
    void (*done)(void *);
    void *done_arg;
};

static http_parser_settings settings;

void srv_http_config_init(srv_http_config *hc, const srv_config *cfg)
{
    memset(hc, 0, sizeof *hc);
    snprintf(hc->addr.host, sizeof hc->addr.host, "127.0.0.1");
    hc->addr.port = 8080;
    snprintf(hc->stream_path, sizeof hc->stream_path, "/stream");
    hc->max_conns = 256;
    hc->max_ws = 64;
    hc->max_request = 8192;
    hc->max_headers = 64;
    hc->request_timeout_ms = 5000;
    hc->close_timeout_ms = 2000;
    hc->queue_depth = 16;
    hc->ws_max_msg = 4096;
    if (cfg) {
        hc->addr = cfg->http;
        snprintf(hc->stream_path, sizeof hc->stream_path, "%s", cfg->stream_path);
        if (cfg->max_clients) {
            hc->max_ws = cfg->max_clients;
            if (hc->max_conns < hc->max_ws + 16)
                hc->max_conns = hc->max_ws + 16;
        }
        if (cfg->queue_depth)
            hc->queue_depth = cfg->queue_depth;
    }
}

/* ---- handshake helper ---- */

void srv_ws_accept_key(const char *key, size_t len, char out[29]);
void srv_ws_accept_key(const char *key, size_t len, char out[29])
{
    unsigned char md[SHA_DIGEST_LENGTH];
    char cat[64 + sizeof WS_GUID];
    if (len > 64)
        len = 64;
    memcpy(cat, key, len);
    memcpy(cat + len, WS_GUID, sizeof WS_GUID - 1);
    SHA1((const unsigned char *)cat, len + sizeof WS_GUID - 1, md);
    EVP_EncodeBlock((unsigned char *)out, md, SHA_DIGEST_LENGTH);
    out[28] = 0;
}

/* A client key is the base64 of 16 bytes: 22 alphabet characters and "==". */
static bool key_valid(const char *k, size_t n)
{
    if (n != 24 || k[22] != '=' || k[23] != '=')
        return false;
    for (size_t i = 0; i < 22; i++)
        if (!isalnum((unsigned char)k[i]) && k[i] != '+' && k[i] != '/')
            return false;
    unsigned char raw[20];
    return EVP_DecodeBlock(raw, (const unsigned char *)k, 24) == 18;
}

/* true when the comma-separated list v contains token t (any case). */
static bool has_token(const char *v, const char *t)
{
    size_t tl = strlen(t);
    const char *p = v;
    while (*p) {
        while (*p == ' ' || *p == '\t' || *p == ',')
            p++;
        const char *s = p;
        while (*p && *p != ',')
            p++;
        const char *e = p;
        while (e > s && (e[-1] == ' ' || e[-1] == '\t'))
            e--;
        if ((size_t)(e - s) == tl && strncasecmp(s, t, tl) == 0)
            return true;
    }
    return false;
}

/* ---- connections ---- */

static void conn_close(conn *c);
static void accept_one(srv_http *h);
static void listener_closed(uv_handle_t *hd);

static void slot_release(conn *c)
{
    srv_http *h = c->h;
    srv_ws_fini(&c->ws);
    srv_text_fini(&c->resp);
    c->next_free = h->free_list;
    h->free_list = c;
    h->nconns--;
    if (!c->reject)
        h->nactive--;
    if (h->closing) {
        if (h->nconns == 0 && !h->listening) {
            void (*done)(void *) = h->done;
            void *arg = h->done_arg;
            srv_enc_release(h->enc);
            free(h->entries);
            free(h->slots);
            free(h);
            if (done)
                done(arg);
        }
        return;
    }
    if (h->pending_accept) {
        h->pending_accept = false;
        accept_one(h);
    }
}

static void handle_close_cb(uv_handle_t *hd)
{
    conn *c = hd->data;
    if (--c->handles == 0)
        slot_release(c);
}

static void unlink_sub(conn *c)
{
    srv_http *h = c->h;
    if (c->mode != C_WS)
        return;
    if (c->prev)
        c->prev->next = c->next;
    else if (h->subs == c)
        h->subs = c->next;
    if (c->next)
        c->next->prev = c->prev;
    c->next = c->prev = NULL;
    h->nws--;
    h->stats.ws_closed++;
    h->stats.ws_proto_errors += c->ws.stats.proto_errors;
    h->stats.ws_dropped += c->ws.stats.dropped;
    srv_log_info("http", "subscriber %llu (%s) gone: %llu sent, %llu dropped",
                 (unsigned long long)c->id, c->peer, (unsigned long long)c->ws.stats.sent,
                 (unsigned long long)c->ws.stats.dropped);
    c->mode = C_RESP;
}

static void conn_close(conn *c)
{
    if (c->closing)
        return;
    c->closing = true;
    unlink_sub(c);
    uv_close((uv_handle_t *)&c->tcp, handle_close_cb);
    uv_close((uv_handle_t *)&c->timer, handle_close_cb);
}

static void resp_write_cb(uv_write_t *req, int status)
{
    conn *c = container_of(req, conn, wreq);
    conn_close(c);
}

/* Sends a complete response and closes after it. */
static void respond(conn *c, int code, const char *reason, const char *ctype, const char *extra,
                    const char *body, size_t blen)
{
    if (c->mode != C_HTTP || c->closing)
        return;
    c->mode = C_RESP;
    uv_read_stop((uv_stream_t *)&c->tcp);
    srv_text_printf(&c->resp,
                    "HTTP/1.1 %d %s\r\nContent-Type: %s\r\nContent-Length: %zu\r\n"
                    "Connection: close\r\nCache-Control: no-store\r\n%s\r\n",
                    code, reason, ctype, blen, extra ? extra : "");
    srv_text_append(&c->resp, body, blen);
    if (c->resp.err) {
        conn_close(c);
        return;
    }
    uv_buf_t b = uv_buf_init(c->resp.buf, (unsigned)c->resp.len);
    if (uv_write(&c->wreq, (uv_stream_t *)&c->tcp, &b, 1, resp_write_cb) < 0)
        conn_close(c);
}

static void respond_text(conn *c, int code, const char *reason, const char *extra, const char *fmt,
                         ...) __attribute__((format(printf, 5, 6)));
static void respond_text(conn *c, int code, const char *reason, const char *extra, const char *fmt,
                         ...)
{
    char body[512];
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(body, sizeof body - 1, fmt, ap);
    va_end(ap);
    if (n < 0)
        n = 0;
    if ((size_t)n > sizeof body - 2)
        n = (int)sizeof body - 2;
    body[n++] = '\n';
    body[n] = 0;
    respond(c, code, reason, "text/plain; charset=utf-8", extra, body, (size_t)n);
}

static void timer_cb(uv_timer_t *t)
{
    conn *c = t->data;
    srv_http *h = c->h;
    if (c->mode == C_HTTP) {
        h->stats.timeouts++;
        respond_text(c, 408, "Request Timeout", NULL, "request not complete within %llu ms",
                     (unsigned long long)h->cfg.request_timeout_ms);
        uv_timer_start(&c->timer, timer_cb, h->cfg.close_timeout_ms, 0);
        return;
    }
    /* an answer or a close handshake the peer does not take */
    conn_close(c);
}

static void ws_done_cb(srv_ws *w, void *arg) { conn_close(arg); }

/* A subscriber whose close frame is queued (it sent a bad frame, or its
 * queue is stuck) but not yet written: cut it after close_timeout_ms, so a
 * peer that stops reading cannot hold its slot for ever. */
static void arm_close_timer(conn *c)
{
    if (c->mode == C_WS && c->ws.close_sent && !c->closing &&
        !uv_is_active((uv_handle_t *)&c->timer))
        uv_timer_start(&c->timer, timer_cb, c->h->cfg.close_timeout_ms, 0);
}

/* ---- routes ---- */

static srv_buf *raw_buf(const char *s, size_t n)
{
    srv_buf *b = calloc(1, sizeof *b + n);
    if (!b)
        return NULL;
    b->refs = 1;
    b->cap = b->len = n;
    b->data = (uint8_t *)(b + 1);
    memcpy(b->data, s, n);
    return b;
}

static void send_skeleton(conn *c)
{
    srv_http *h = c->h;
    if (!h->sk)
        return;
    srv_fmt_skeleton(&c->fmt, h->sk);
    srv_buf *b = srv_enc_skeleton(h->enc, h->sk, &c->fmt);
    if (!b) {
        srv_ws_close(&c->ws, 1011);
        arm_close_timer(c);
        return;
    }
    if (srv_ws_send(&c->ws, b, false) < 0)
        srv_ws_close(&c->ws, 1008);
    srv_buf_release(b);
    arm_close_timer(c);
}

static void route_stream(conn *c, const char *query, size_t qlen)
{
    srv_http *h = c->h;
    if (c->parser.method != HTTP_GET) {
        h->stats.bad_method++;
        respond_text(c, 405, "Method Not Allowed", "Allow: GET\r\n", "%s takes GET only",
                     h->cfg.stream_path);
        return;
    }
    if (!c->h_upgrade || !c->h_conn_upgrade) {
        h->stats.bad_request++;
        respond_text(c, 400, "Bad Request", NULL,
                     "%s is a WebSocket: send Upgrade: websocket and Connection: Upgrade",
                     h->cfg.stream_path);
        return;
    }
    if (!c->h_version13) {
        h->stats.bad_version++;
        respond_text(c, 426, "Upgrade Required", "Sec-WebSocket-Version: 13\r\n",
                     "Sec-WebSocket-Version must be 13");
        return;
    }
    if (!c->h_key || c->h_key_bad) {
        h->stats.bad_request++;
        respond_text(c, 400, "Bad Request", NULL,
                     "Sec-WebSocket-Key missing or not the base64 of 16 bytes");
        return;
    }
    srv_subopts opts;
    char err[256];
    if (srv_subopts_parse(query, qlen, &opts, err, sizeof err) < 0) {
        h->stats.bad_request++;
        respond_text(c, 400, "Bad Request", NULL, "bad option: %s", err);
        return;
    }
    if (h->nws >= h->cfg.max_ws) {
        h->stats.ws_full++;
        respond_text(c, 503, "Service Unavailable", NULL, "too many subscribers (%zu)",
                     h->cfg.max_ws);
        return;
    }
    if (srv_fmt_init(&c->fmt, &opts) < 0) {
        h->stats.bad_request++;
        respond_text(c, 400, "Bad Request", NULL, "options too long");
        return;
    }
    if (srv_ws_init(&c->ws, (uv_stream_t *)&c->tcp, c->q, h->cfg.queue_depth + 4, h->cfg.ws_max_msg,
                    ws_done_cb, c) < 0) {
        respond_text(c, 503, "Service Unavailable", NULL, "out of memory");
        return;
    }
    char accept[29], resp[256];
    srv_ws_accept_key(c->ws_key, strlen(c->ws_key), accept);
    int n = snprintf(resp, sizeof resp,
                     "HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                     "Connection: Upgrade\r\nSec-WebSocket-Accept: %s\r\n\r\n",
                     accept);
    srv_buf *b = raw_buf(resp, (size_t)n);
    if (!b) {
        respond_text(c, 503, "Service Unavailable", NULL, "out of memory");
        return;
    }
    uv_timer_stop(&c->timer);
    c->mode = C_WS;
    c->nframes = 0;
    c->next = h->subs;
    c->prev = NULL;
    if (h->subs)
        h->subs->prev = c;
    h->subs = c;
    h->nws++;
    h->stats.upgrades++;
    srv_ws_send_raw(&c->ws, b);
    srv_buf_release(b);
    srv_log_info("http", "subscriber %llu (%s) connected: %s", (unsigned long long)c->id, c->peer,
                 c->fmt.key);
    send_skeleton(c);
}

static void dispatch(conn *c)
{
    srv_http *h = c->h;
    c->dispatched = true;
    h->stats.requests++;
    if (c->too_many) {
        h->stats.too_large++;
        respond_text(c, 431, "Request Header Fields Too Large", NULL, "more than %zu headers",
                     h->cfg.max_headers);
        return;
    }
    if (c->url_long) {
        h->stats.too_large++;
        respond_text(c, 414, "URI Too Long", NULL, "request target over %d bytes", URL_MAX);
        return;
    }
    if (c->body) {
        h->stats.too_large++;
        respond_text(c, 413, "Payload Too Large", NULL, "requests take no body");
        return;
    }
    if (c->url_len == 0 || c->url[0] != '/') {
        h->stats.bad_request++;
        respond_text(c, 400, "Bad Request", NULL, "request target must start with '/'");
        return;
    }
    char *q = memchr(c->url, '?', c->url_len);
    size_t plen = q ? (size_t)(q - c->url) : c->url_len;
    const char *query = q ? q + 1 : "";
    size_t qlen = q ? c->url_len - plen - 1 : 0;
    bool get = c->parser.method == HTTP_GET;
    if (plen == strlen(h->cfg.stream_path) && memcmp(c->url, h->cfg.stream_path, plen) == 0) {
        route_stream(c, query, qlen);
        return;
    }
    if (plen == 7 && memcmp(c->url, "/health", 7) == 0) {
        if (!get) {
            h->stats.bad_method++;
            respond_text(c, 405, "Method Not Allowed", "Allow: GET\r\n", "/health takes GET only");
            return;
        }
        h->stats.health++;
        json_t *j = h->hooks.health ? h->hooks.health(h->hooks.arg) : NULL;
        char *s = j ? json_dumps(j, JSON_COMPACT) : NULL;
        json_decref(j);
        if (!s) {
            respond_text(c, 500, "Internal Server Error", NULL, "health unavailable");
            return;
        }
        size_t n = strlen(s);
        respond(c, 200, "OK", "application/json", NULL, s, n);
        free(s);
        return;
    }
    if (plen == 8 && memcmp(c->url, "/metrics", 8) == 0) {
        if (!get) {
            h->stats.bad_method++;
            respond_text(c, 405, "Method Not Allowed", "Allow: GET\r\n", "/metrics takes GET only");
            return;
        }
        h->stats.metrics++;
        srv_text t;
        srv_text_init(&t);
        int r = h->hooks.metrics ? h->hooks.metrics(h->hooks.arg, &t) : SRV_EINVAL;
        if (r < 0 || t.err) {
            srv_text_fini(&t);
            respond_text(c, 500, "Internal Server Error", NULL, "metrics unavailable");
            return;
        }
        respond(c, 200, "OK", "text/plain; version=0.0.4", NULL, t.buf ? t.buf : "", t.len);
        srv_text_fini(&t);
        return;
    }
    h->stats.not_found++;
    respond_text(c, 404, "Not Found", NULL, "no such path (try /health, /metrics, %s)",
                 h->cfg.stream_path);
}

/* ---- http-parser callbacks ---- */

static void header_done(conn *c)
{
    if (c->hstate != 2)
        return;
    c->field[c->field_len] = 0;
    c->value[c->value_len] = 0;
    /* trim trailing blanks of the value */
    while (c->value_len &&
           (c->value[c->value_len - 1] == ' ' || c->value[c->value_len - 1] == '\t'))
        c->value[--c->value_len] = 0;
    if (strcasecmp(c->field, "upgrade") == 0)
        c->h_upgrade = has_token(c->value, "websocket");
    else if (strcasecmp(c->field, "connection") == 0)
        c->h_conn_upgrade = c->h_conn_upgrade || has_token(c->value, "upgrade");
    else if (strcasecmp(c->field, "sec-websocket-version") == 0) {
        c->h_version = true;
        c->h_version13 = strcmp(c->value, "13") == 0;
    } else if (strcasecmp(c->field, "sec-websocket-key") == 0) {
        c->h_key_bad = c->h_key || c->value_long || !key_valid(c->value, c->value_len);
        c->h_key = true;
        if (!c->h_key_bad)
            memcpy(c->ws_key, c->value, 25);
    }
    c->field_len = c->value_len = 0;
    c->value_long = false;
    c->hstate = 0;
}

static int on_url(http_parser *p, const char *at, size_t len)
{
    conn *c = p->data;
    if (c->url_len + len > URL_MAX) {
        c->url_long = true;
        return 0;
    }
    memcpy(c->url + c->url_len, at, len);
    c->url_len += len;
    c->url[c->url_len] = 0;
    return 0;
}

static int on_header_field(http_parser *p, const char *at, size_t len)
{
    conn *c = p->data;
    if (c->hstate != 1) {
        header_done(c);
        if (++c->nheaders > c->h->cfg.max_headers) {
            c->too_many = true;
            return -1;
        }
        c->hstate = 1;
        c->field_len = 0;
    }
    size_t room = FIELD_MAX - c->field_len;
    size_t n = len < room ? len : room;
    memcpy(c->field + c->field_len, at, n);
    c->field_len += n;
    return 0;
}

static int on_header_value(http_parser *p, const char *at, size_t len)
{
    conn *c = p->data;
    if (c->hstate != 2) {
        c->hstate = 2;
        c->value_len = 0;
    }
    size_t room = VALUE_MAX - c->value_len;
    if (len > room)
        c->value_long = true;
    size_t n = len < room ? len : room;
    memcpy(c->value + c->value_len, at, n);
    c->value_len += n;
    return 0;
}

static int on_headers_complete(http_parser *p)
{
    conn *c = p->data;
    header_done(c);
    if ((p->flags & F_CHUNKED) || (p->content_length > 0 && p->content_length != ULLONG_MAX))
        c->body = true;
    /* 1: no body is expected (GET); also stops a body from being parsed */
    return c->body ? 0 : 1;
}

static int on_message_complete(http_parser *p)
{
    conn *c = p->data;
    c->complete = true;
    http_parser_pause(p, 1);
    return 0;
}

static int on_body(http_parser *p, const char *at, size_t len)
{
    conn *c = p->data;
    c->complete = true; /* answer 413 now, without reading the body */
    http_parser_pause(p, 1);
    return 0;
}

static void feed_http(conn *c, const char *data, size_t len)
{
    srv_http *h = c->h;
    size_t before = c->req_bytes;
    c->req_bytes += len;
    size_t n = http_parser_execute(&c->parser, &settings, data, len);
    enum http_errno e = HTTP_PARSER_ERRNO(&c->parser);
    if (c->too_many) {
        dispatch(c);
        return;
    }
    if (e != HPE_OK && e != HPE_PAUSED) {
        h->stats.bad_request++;
        h->stats.requests++;
        respond_text(c, 400, "Bad Request", NULL, "malformed request: %s",
                     http_errno_description(e));
        return;
    }
    if (c->parser.upgrade && !c->complete)
        c->complete = true; /* http-parser stops after an upgrade request's headers */
    if (c->complete) {
        if (before + n > h->cfg.max_request) {
            h->stats.too_large++;
            h->stats.requests++;
            respond_text(c, 431, "Request Header Fields Too Large", NULL,
                         "request line and headers over %zu bytes", h->cfg.max_request);
            return;
        }
        dispatch(c);
        if (c->mode == C_WS && n < len) {
            srv_ws_on_read(&c->ws, (const uint8_t *)data + n, len - n);
            arm_close_timer(c);
        }
        return;
    }
    if (c->req_bytes > h->cfg.max_request) {
        h->stats.too_large++;
        h->stats.requests++;
        respond_text(c, 431, "Request Header Fields Too Large", NULL,
                     "request line and headers over %zu bytes", h->cfg.max_request);
        return;
    }
}

static void alloc_cb(uv_handle_t *hd, size_t suggested, uv_buf_t *buf)
{
    conn *c = hd->data;
    *buf = uv_buf_init((char *)c->rbuf, sizeof c->rbuf);
}

static void read_cb(uv_stream_t *s, ssize_t nread, const uv_buf_t *buf)
{
    conn *c = s->data;
    if (nread < 0) {
        conn_close(c);
        return;
    }
    if (nread == 0 || c->closing)
        return;
    if (c->mode == C_HTTP)
        feed_http(c, buf->base, (size_t)nread);
    else if (c->mode == C_WS) {
        srv_ws_on_read(&c->ws, (const uint8_t *)buf->base, (size_t)nread);
        arm_close_timer(c);
    }
}

/* ---- accept ---- */

static void accept_one(srv_http *h)
{
    conn *c = h->free_list;
    if (!c) {
        h->pending_accept = true; /* taken when a slot frees */
        return;
    }
    bool reject = h->nactive >= h->cfg.max_conns;
    h->free_list = c->next_free;
    srv_ws_entry *q = c->q;
    memset(c, 0, offsetof(conn, rbuf));
    c->q = q;
    memset(&c->ws, 0, sizeof c->ws);
    c->next = c->prev = c->next_free = NULL;
    c->enc_failed = 0;
    c->h = h;
    c->reject = reject;
    c->id = ++h->next_id;
    srv_text_init(&c->resp);
    h->nconns++;
    if (!reject)
        h->nactive++;
    uv_tcp_init(h->loop, &c->tcp);
    uv_timer_init(h->loop, &c->timer);
    c->tcp.data = c->timer.data = c;
    c->handles = 2;
    if (uv_accept((uv_stream_t *)&h->listener, (uv_stream_t *)&c->tcp) < 0) {
        conn_close(c);
        return;
    }
    if (reject) {
        h->stats.rejected_full++;
        conn_close(c);
        return;
    }
    h->stats.accepted++;
    struct sockaddr_storage ss;
    int sl = sizeof ss;
    c->peer[0] = 0;
    if (uv_tcp_getpeername(&c->tcp, (struct sockaddr *)&ss, &sl) == 0) {
        char ip[48] = "?";
        int port = 0;
        if (ss.ss_family == AF_INET) {
            uv_ip4_name((struct sockaddr_in *)&ss, ip, sizeof ip);
            port = ntohs(((struct sockaddr_in *)&ss)->sin_port);
        } else if (ss.ss_family == AF_INET6) {
            uv_ip6_name((struct sockaddr_in6 *)&ss, ip, sizeof ip);
            port = ntohs(((struct sockaddr_in6 *)&ss)->sin6_port);
        }
        snprintf(c->peer, sizeof c->peer, "%s:%d", ip, port);
    }
    uv_tcp_nodelay(&c->tcp, 1);
    http_parser_init(&c->parser, HTTP_REQUEST);
    c->parser.data = c;
    uv_timer_start(&c->timer, timer_cb, h->cfg.request_timeout_ms, 0);
    if (uv_read_start((uv_stream_t *)&c->tcp, alloc_cb, read_cb) < 0)
        conn_close(c);
}

static void connection_cb(uv_stream_t *server, int status)
{
    srv_http *h = container_of((uv_tcp_t *)server, srv_http, listener);
    if (status < 0 || h->closing)
        return;
    accept_one(h);
}

int srv_http_new(uv_loop_t *loop, const srv_http_config *cfg, const srv_http_hooks *hooks,
                 srv_enc *enc, srv_http **out)
{
    if (!loop || !cfg || !enc || !out || cfg->max_conns == 0 || cfg->queue_depth == 0)
        return SRV_EINVAL;
    settings.on_url = on_url;
    settings.on_header_field = on_header_field;
    settings.on_header_value = on_header_value;
    settings.on_headers_complete = on_headers_complete;
    settings.on_message_complete = on_message_complete;
    settings.on_body = on_body;
    srv_http *h = calloc(1, sizeof *h);
    if (!h)
        return SRV_ENOMEM;
    h->loop = loop;
    h->cfg = *cfg;
    if (h->cfg.max_ws > h->cfg.max_conns)
        h->cfg.max_ws = h->cfg.max_conns;
    if (hooks)
        h->hooks = *hooks;
    h->nslots = cfg->max_conns + REJECT_SLOTS;
    size_t qcap = cfg->queue_depth + 4;
    h->slots = calloc(h->nslots, sizeof *h->slots);
    h->entries = calloc(h->nslots * qcap, sizeof *h->entries);
    if (!h->slots || !h->entries) {
        free(h->slots);
        free(h->entries);
        free(h);
        return SRV_ENOMEM;
    }
    for (size_t i = h->nslots; i-- > 0;) {
        h->slots[i].q = &h->entries[i * qcap];
        h->slots[i].next_free = h->free_list;
        h->free_list = &h->slots[i];
    }
    struct sockaddr_storage ss;
    int r = uv_ip4_addr(cfg->addr.host, cfg->addr.port, (struct sockaddr_in *)&ss);
    if (r < 0)
        r = uv_ip6_addr(cfg->addr.host, cfg->addr.port, (struct sockaddr_in6 *)&ss);
    if (r == 0)
        r = uv_tcp_init(loop, &h->listener);
    if (r < 0) {
        free(h->slots);
        free(h->entries);
        free(h);
        return r;
    }
    h->listener.data = h;
    r = uv_tcp_bind(&h->listener, (struct sockaddr *)&ss, 0);
    if (r == 0)
        r = uv_listen((uv_stream_t *)&h->listener, 128, connection_cb);
    if (r < 0) {
        /* nothing else is open: close the listener and free in its close_cb */
        h->closing = true;
        h->listening = true;
        srv_log_error("http", "cannot listen on %s:%u: %s", cfg->addr.host, cfg->addr.port,
                      uv_strerror(r));
        h->enc = NULL;
        uv_close((uv_handle_t *)&h->listener, listener_closed);
        return r;
    }
    struct sockaddr_storage bound;
    int bl = sizeof bound;
    uv_tcp_getsockname(&h->listener, (struct sockaddr *)&bound, &bl);
    h->port = ntohs(bound.ss_family == AF_INET6 ? ((struct sockaddr_in6 *)&bound)->sin6_port
                                                : ((struct sockaddr_in *)&bound)->sin_port);
    h->listening = true;
    h->enc = enc;
    *out = h;
    srv_log_info("http", "listening on %s:%d (health /health, metrics /metrics, stream %s)",
                 cfg->addr.host, h->port, cfg->stream_path);
    return 0;
}

static void listener_closed(uv_handle_t *hd)
{
    srv_http *h = hd->data;
    h->listening = false;
    if (h->nconns == 0) {
        void (*done)(void *) = h->done;
        void *arg = h->done_arg;
        if (h->enc)
            srv_enc_release(h->enc);
        free(h->entries);
        free(h->slots);
        free(h);
        if (done)
            done(arg);
    }
}

void srv_http_close(srv_http *h, void (*done)(void *), void *arg)
{
    if (h->closing)
        return;
    h->closing = true;
    h->done = done;
    h->done_arg = arg;
    for (size_t i = 0; i < h->nslots; i++) {
        conn *c = &h->slots[i];
        if (c->handles > 0 && !c->closing) {
            /* subscribers hear why: 1001 going away (written now if the
             * socket takes it; the connection closes either way) */
            if (c->mode == C_WS)
                srv_ws_close(&c->ws, 1001);
            conn_close(c);
        }
    }
    uv_close((uv_handle_t *)&h->listener, listener_closed);
}

int srv_http_port(const srv_http *h) { return h->port; }
const srv_http_stats *srv_http_stats_get(const srv_http *h) { return &h->stats; }
size_t srv_http_subscribers(const srv_http *h) { return h->nws; }

/* ---- publishing ---- */

void srv_http_skeleton(srv_http *h, const srv_skeleton *sk)
{
    h->sk = sk;
    for (conn *c = h->subs, *next; c; c = next) {
        next = c->next;
        send_skeleton(c);
    }
}

void srv_http_publish(srv_http *h, const srv_pub *pub)
{
    srv_enc *e = srv_enc_for_pub(h->enc, pub);
    for (conn *c = h->subs, *next; c; c = next) {
        next = c->next;
        if (c->nframes++ % c->fmt.opts.decimate)
            continue;
        srv_buf *b = srv_enc_frame(e, pub, &c->fmt);
        if (!b) {
            c->enc_failed++;
            h->stats.encode_failed++;
            continue;
        }
        if (srv_ws_send(&c->ws, b, true) < 0 && !c->ws.close_sent) {
            srv_ws_close(&c->ws, 1008); /* its queue is full of what cannot be dropped */
            arm_close_timer(c);
        }
        srv_buf_release(b);
    }
    if (e == h->enc && pub->cache != (void *)h->enc)
        srv_enc_cache_clear(h->enc);
}

void srv_http_health(srv_http *h, json_t *subs)
{
    for (conn *c = h->subs; c; c = c->next) {
        json_t *o = json_pack(
            "{s:s,s:I,s:s,s:s,s:I,s:I,s:I,s:I,s:I}", "kind", "websocket", "id", (json_int_t)c->id,
            "peer", c->peer, "options", c->fmt.key, "decimate", (json_int_t)c->fmt.opts.decimate,
            "queued", (json_int_t)srv_ws_queued(&c->ws), "sent", (json_int_t)c->ws.stats.sent,
            "dropped", (json_int_t)c->ws.stats.dropped, "encode_failed", (json_int_t)c->enc_failed);
        if (o)
            json_array_append_new(subs, o);
    }
}

void srv_http_metrics(srv_http *h, srv_text *out)
{
    const srv_http_stats *s = &h->stats;
    srv_text_printf(out,
                    "# HELP bonecap_ws_subscribers WebSocket subscribers connected.\n"
                    "# TYPE bonecap_ws_subscribers gauge\nbonecap_ws_subscribers %zu\n",
                    h->nws);
    srv_text_printf(out,
                    "# HELP bonecap_http_connections_total TCP connections by outcome.\n"
                    "# TYPE bonecap_http_connections_total counter\n"
                    "bonecap_http_connections_total{result=\"accepted\"} %llu\n"
                    "bonecap_http_connections_total{result=\"rejected_full\"} %llu\n",
                    (unsigned long long)s->accepted, (unsigned long long)s->rejected_full);
    struct {
        const char *name;
        uint64_t v;
    } r[] = {{"health", s->health},           {"metrics", s->metrics},
             {"upgrade", s->upgrades},        {"bad_request", s->bad_request},
             {"not_found", s->not_found},     {"bad_method", s->bad_method},
             {"too_large", s->too_large},     {"timeout", s->timeouts},
             {"bad_version", s->bad_version}, {"ws_full", s->ws_full}};
    srv_text_printf(out, "# HELP bonecap_http_requests_total HTTP requests by outcome.\n"
                         "# TYPE bonecap_http_requests_total counter\n");
    for (size_t i = 0; i < sizeof r / sizeof r[0]; i++)
        srv_text_printf(out, "bonecap_http_requests_total{result=\"%s\"} %llu\n", r[i].name,
                        (unsigned long long)r[i].v);
    uint64_t perr = s->ws_proto_errors, drop = s->ws_dropped;
    for (conn *c = h->subs; c; c = c->next)
        perr += c->ws.stats.proto_errors, drop += c->ws.stats.dropped;
    srv_text_printf(
        out,
        "# HELP bonecap_ws_protocol_errors_total Bad WebSocket frames from clients.\n"
        "# TYPE bonecap_ws_protocol_errors_total counter\n"
        "bonecap_ws_protocol_errors_total %llu\n"
        "# HELP bonecap_ws_dropped_total Frames dropped for slow WebSocket subscribers.\n"
        "# TYPE bonecap_ws_dropped_total counter\nbonecap_ws_dropped_total %llu\n"
        "# HELP bonecap_ws_encode_failed_total Frames not encoded (pool empty, too big).\n"
        "# TYPE bonecap_ws_encode_failed_total counter\n"
        "bonecap_ws_encode_failed_total %llu\n",
        (unsigned long long)perr, (unsigned long long)drop, (unsigned long long)s->encode_failed);
    srv_text_printf(out,
                    "# HELP bonecap_ws_subscriber_dropped_total Frames dropped per subscriber.\n"
                    "# TYPE bonecap_ws_subscriber_dropped_total counter\n");
    for (conn *c = h->subs; c; c = c->next)
        srv_text_printf(out, "bonecap_ws_subscriber_dropped_total{id=\"%llu\",peer=\"%s\"} %llu\n",
                        (unsigned long long)c->id, c->peer,
                        (unsigned long long)c->ws.stats.dropped);
    srv_text_printf(out,
                    "# HELP bonecap_ws_subscriber_sent_total Messages written per subscriber.\n"
                    "# TYPE bonecap_ws_subscriber_sent_total counter\n");
    for (conn *c = h->subs; c; c = c->next)
        srv_text_printf(out, "bonecap_ws_subscriber_sent_total{id=\"%llu\",peer=\"%s\"} %llu\n",
                        (unsigned long long)c->id, c->peer, (unsigned long long)c->ws.stats.sent);
}
