/* http.h - the HTTP server: GET /health, GET /metrics and the WebSocket
 * stream (RFC 6455 upgrade at stream_path), on one uv_tcp listener.
 *
 * DESIGN. Every connection lives in a slot of a pool allocated by
 * srv_http_new (max_conns slots: the TCP handle, a timer, the parser, the
 * request buffers, the WebSocket queue), so accepting and serving allocate
 * nothing except the wslay context of an upgraded connection and the text
 * of a /health or /metrics answer. A slot goes back to the free list in
 * the close_cb of its last handle. Requests are parsed by http-parser with
 * our limits: request line + headers at most max_request bytes and
 * max_headers headers, no body, and the whole request within
 * request_timeout_ms of the connection (slowloris); anything else gets 400,
 * 404, 405, 408, 413, 426, 431 or 503 with a one-line text body, and the
 * connection is closed after the answer (no keep-alive). Every case is
 * counted in srv_http_stats. A connection beyond max_conns is closed at
 * once (counted).
 *
 * The WebSocket subscribers: after the upgrade the connection's options
 * (the query string, server/subopts.h) are parsed into an srv_fmt;
 * srv_http_skeleton sends every subscriber the skeleton message and
 * srv_http_publish one frame, each encoded once per format key through the
 * srv_enc and queued by reference on each subscriber (server/ws.h).
 *
 * Threads: loop thread only.
 */
#ifndef BONECAP_SERVER_HTTP_H
#define BONECAP_SERVER_HTTP_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <jansson.h>
#include <uv.h>

#include "server/config.h"
#include "server/encode.h"
#include "server/metrics.h"
#include "server/output.h"

typedef struct srv_http_config {
    srv_endpoint addr;    /* port 0: an ephemeral port (srv_http_port) */
    char stream_path[64]; /* "/stream" */
    size_t max_conns;     /* connections at once, HTTP and WebSocket */
    size_t max_ws;        /* WebSocket subscribers at once (<= max_conns) */
    size_t max_request;   /* bytes of request line + headers */
    size_t max_headers;
    uint64_t request_timeout_ms; /* a request must be complete this soon */
    uint64_t close_timeout_ms;   /* a closing WebSocket is cut after this */
    size_t queue_depth;          /* messages queued per subscriber */
    size_t ws_max_msg;           /* largest message a client may send */
} srv_http_config;

/* The documented defaults over cfg's http section when cfg is non-NULL. */
void srv_http_config_init(srv_http_config *hc, const srv_config *cfg);

typedef struct srv_http_hooks {
    json_t *(*health)(void *arg);             /* new reference, NULL: 500 */
    int (*metrics)(void *arg, srv_text *out); /* 0 or < 0: 500 */
    void *arg;
} srv_http_hooks;

typedef struct srv_http_stats {
    uint64_t accepted, rejected_full, requests;
    uint64_t health, metrics, upgrades;
    uint64_t bad_request; /* 400: parse errors, bad headers, bad options */
    uint64_t not_found, bad_method, too_large, timeouts, bad_version, ws_full;
    uint64_t ws_closed;       /* subscribers gone */
    uint64_t ws_proto_errors; /* of subscribers gone: their bad frames */
    uint64_t ws_dropped;      /* of subscribers gone: frames dropped */
    uint64_t encode_failed;   /* a frame for a subscriber could not be encoded */
} srv_http_stats;

typedef struct srv_http srv_http;

/* Listens on cfg->addr. loop borrowed for the server's life, hooks copied;
 * enc (its creator's reference) is taken on success and released after the
 * close. Returns 0 and *out, or < 0 (a libuv code from bind/listen,
 * SRV_ENOMEM; enc not taken). On a bind/listen failure the listener handle
 * is closing: run the loop once before uv_loop_close. */
int srv_http_new(uv_loop_t *loop, const srv_http_config *cfg, const srv_http_hooks *hooks,
                 srv_enc *enc, srv_http **out);

/* Closes the listener and every connection; done(arg) runs from the last
 * close_cb, then the server is freed (do not touch it after). */
void srv_http_close(srv_http *h, void (*done)(void *arg), void *arg);

int srv_http_port(const srv_http *h);
const srv_http_stats *srv_http_stats_get(const srv_http *h);
size_t srv_http_subscribers(const srv_http *h);

/* The current skeleton (borrowed until the next call): every subscriber
 * is sent the skeleton message, and new ones get it on connect. NULL: none. */
void srv_http_skeleton(srv_http *h, const srv_skeleton *sk);
/* Sends pub to every subscriber whose decimation takes it. */
void srv_http_publish(srv_http *h, const srv_pub *pub);

/* Sec-WebSocket-Accept for a client key: base64(SHA-1(key GUID)) with
 * libcrypto, 28 characters + NUL. */
void srv_ws_accept_key(const char *key, size_t len, char out[29]);

/* One JSON object per subscriber / Prometheus lines (output.h's health and
 * metrics). */
void srv_http_health(srv_http *h, json_t *subscribers);
void srv_http_metrics(srv_http *h, srv_text *out);

/* ---- the WebSocket output (server/out_ws.c) ----
 *
 * srv_http_output_new (output.h) serves srv_daemon_config(d)'s http section
 * with srv_health_json/srv_metrics_text as hooks and installs its encoder as
 * the daemon's pub cache. srv_ws_output_open is the same without a daemon
 * (tests, tools): hooks copied, ec sizes the pool (NULL: sized from hc).
 * Returns 0 and *out, or < 0 with nothing left open (run the loop once). */
int srv_ws_output_open(uv_loop_t *loop, const srv_http_config *hc, const srv_http_hooks *hooks,
                       const srv_enc_config *ec, srv_output **out);
/* The HTTP server behind an output made by either constructor. */
srv_http *srv_ws_output_http(srv_output *o);
srv_enc *srv_ws_output_enc(srv_output *o);

/* ---- the UDP output (server/out_udp.c) ----
 *
 * Frames go from one UDP socket bound to cfg->addr (the subscription port)
 * to static targets and to dynamic subscribers: a subscribe datagram
 * (protocol/ingest.h) with the query options starts a lease that heartbeat
 * datagrams from the same address and session renew; unsubscribe or expiry
 * ends it (counted). Each frame is encoded once per format key into a
 * datagram set (<= 1200-byte datagrams, ingest fragment headers, type
 * frame-out) shared by reference; each subscriber has a bounded queue of
 * sets, drop-oldest. Sent with uv_udp_try_send, uv_udp_send when the socket
 * is full. */
typedef struct srv_udp_out_config {
    srv_endpoint addr;      /* port 0: ephemeral (srv_udp_output_port) */
    double lease_s;         /* default and longest lease */
    size_t max_subscribers; /* dynamic ones */
    size_t queue_depth;     /* datagram sets queued per subscriber */
    size_t ntargets;
    srv_udp_target targets[SRV_TARGETS_MAX];
    uint64_t sweep_ms; /* lease check period */
} srv_udp_out_config;

void srv_udp_out_config_init(srv_udp_out_config *uc, const srv_config *cfg);
int srv_udp_output_open(uv_loop_t *loop, const srv_udp_out_config *uc, srv_output **out);
int srv_udp_output_port(srv_output *o);

typedef struct srv_udp_out_stats {
    uint64_t subscribes, renewals, heartbeats, unsubscribes, expired;
    uint64_t unknown;           /* heartbeats/unsubscribes from no subscriber */
    uint64_t malformed;         /* datagrams that are not a control message */
    uint64_t bad_options, full; /* subscribe refused */
    uint64_t sent, dropped, send_errors, encode_failed;
} srv_udp_out_stats;
const srv_udp_out_stats *srv_udp_output_stats(srv_output *o);

#endif
