/* out_ws.c - the WebSocket output: srv_output_ops over the HTTP server
 * (server/http.h) and a buffer pool (server/encode.h). */
#include <stddef.h>
#include <stdlib.h>

#include "server/daemon.h"
#include "server/http.h"
#include "server/log.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

/* A frame must fit one buffer; a larger one is counted in encode_failed.
 * Buffers are sized for the skeleton's largest frame (srv_enc_frame_size,
 * rounded up to WS_BUF_ROUND) and never beyond WS_BUF_MAX. */
#define WS_BUF_MAX ((size_t)256 << 10)
#define WS_BUF_ROUND ((size_t)4096)

typedef struct out_ws {
    srv_output base;
    srv_http *http;
    srv_enc *enc;  /* borrowed: the http server holds it */
    srv_daemon *d; /* NULL without a daemon */
    void (*done)(srv_output *o);
} out_ws;

static void ws_skeleton(srv_output *o, const srv_skeleton *sk)
{
    out_ws *w = container_of(o, out_ws, base);
    size_t need = srv_enc_frame_size(sk);
    size_t size = (need + WS_BUF_ROUND - 1) / WS_BUF_ROUND * WS_BUF_ROUND;
    if (size > WS_BUF_MAX) {
        srv_log_warn("websocket",
                     "frames of this skeleton may reach %zu bytes; those over %zu are "
                     "not sent (bonecap_ws_encode_failed_total)",
                     need, WS_BUF_MAX);
        size = WS_BUF_MAX;
    }
    size_t old = srv_enc_buf_size(w->enc);
    if (srv_enc_resize(w->enc, size) < 0)
        srv_log_warn("websocket", "out of memory for %zu buffers of %zu bytes; keeping %zu",
                     srv_enc_nbufs(w->enc), size, old);
    else if (srv_enc_buf_size(w->enc) != old)
        srv_log_info("websocket", "frame buffers: %zu x %zu bytes (%.1f MiB)",
                     srv_enc_nbufs(w->enc), srv_enc_buf_size(w->enc),
                     (double)srv_enc_nbufs(w->enc) * (double)srv_enc_buf_size(w->enc) / 1048576.0);
    srv_http_skeleton(w->http, sk);
}

static void ws_frame(srv_output *o, const srv_pub *pub)
{
    out_ws *w = container_of(o, out_ws, base);
    /* keeps the filtered stream's filter running through decimated frames */
    srv_enc_filter_frame(srv_enc_for_pub(w->enc, pub), pub);
    srv_http_publish(w->http, pub);
}

static void ws_reconfig(srv_output *o, const srv_config *cfg)
{
    out_ws *w = container_of(o, out_ws, base);
    solver_oneeuro_params p;
    srv_enc_filter_params_from_config(cfg, &p);
    srv_enc_filter_params(w->enc, &p);
}

static void ws_health(srv_output *o, json_t *subs)
{
    out_ws *w = container_of(o, out_ws, base);
    srv_http_health(w->http, subs);
}

static void ws_metrics(srv_output *o, srv_text *out)
{
    out_ws *w = container_of(o, out_ws, base);
    srv_http_metrics(w->http, out);
    const srv_enc_stats *s = srv_enc_stats_get(w->enc);
    srv_text_printf(
        out,
        "# HELP bonecap_encode_total Frame encodings made (once per format key).\n"
        "# TYPE bonecap_encode_total counter\nbonecap_encode_total{output=\"websocket\"} %llu\n"
        "# HELP bonecap_encode_cache_hits_total Encodings shared from the per-frame cache.\n"
        "# TYPE bonecap_encode_cache_hits_total counter\n"
        "bonecap_encode_cache_hits_total{output=\"websocket\"} %llu\n"
        "# HELP bonecap_encode_buffers_in_use Pool buffers referenced now.\n"
        "# TYPE bonecap_encode_buffers_in_use gauge\n"
        "bonecap_encode_buffers_in_use{output=\"websocket\"} %llu\n"
        "# HELP bonecap_encode_pool_empty_total Encodings failed for want of a buffer.\n"
        "# TYPE bonecap_encode_pool_empty_total counter\n"
        "bonecap_encode_pool_empty_total{output=\"websocket\"} %llu\n"
        "# HELP bonecap_filter_frames_total Frames run through the One Euro filter.\n"
        "# TYPE bonecap_filter_frames_total counter\n"
        "bonecap_filter_frames_total{output=\"websocket\"} %llu\n"
        "# HELP bonecap_filter_resets_total Subjects whose filter started afresh.\n"
        "# TYPE bonecap_filter_resets_total counter\n"
        "bonecap_filter_resets_total{output=\"websocket\"} %llu\n",
        (unsigned long long)s->encodes, (unsigned long long)s->hits, (unsigned long long)s->in_use,
        (unsigned long long)s->pool_empty, (unsigned long long)s->filtered,
        (unsigned long long)s->filter_resets);
}

static void http_done(void *arg)
{
    out_ws *w = arg;
    if (w->done)
        w->done(&w->base);
    free(w);
}

static void ws_close(srv_output *o, void (*done)(srv_output *o))
{
    out_ws *w = container_of(o, out_ws, base);
    w->done = done;
    if (w->d)
        srv_daemon_set_pub_cache(w->d, NULL, NULL); /* our encoder goes with us */
    srv_http_close(w->http, http_done, w);
}

static const srv_output_ops ws_ops = {
    "websocket", ws_skeleton, ws_frame, ws_health, ws_metrics, ws_reconfig, ws_close,
};

int srv_ws_output_open(uv_loop_t *loop, const srv_http_config *hc, const srv_http_hooks *hooks,
                       const srv_enc_config *ec, srv_output **out)
{
    /* Every buffer one can be holding: each subscriber's queue (queue_depth
     * frames + 4 entries for control frames, srv_http_new's qcap), plus one
     * per entry of the frame's cache, which also holds the messages the UDP
     * output borrows to fragment. Buffers start at one WS_BUF_ROUND and
     * follow the skeleton (ws_skeleton). */
    size_t max_ws = hc->max_ws < hc->max_conns ? hc->max_ws : hc->max_conns;
    srv_enc_config def = {max_ws * (hc->queue_depth + 4) + SRV_ENC_CACHE_MAX, WS_BUF_ROUND,
                          WS_BUF_MAX};
    srv_enc *enc = NULL;
    int r = srv_enc_new(ec ? ec : &def, &enc);
    if (r < 0)
        return r;
    out_ws *w = calloc(1, sizeof *w);
    if (!w) {
        srv_enc_release(enc);
        return SRV_ENOMEM;
    }
    r = srv_http_new(loop, hc, hooks, enc, &w->http);
    if (r < 0) {
        srv_enc_release(enc);
        free(w);
        return r;
    }
    w->enc = enc;
    w->base.ops = &ws_ops;
    *out = &w->base;
    return 0;
}

srv_http *srv_ws_output_http(srv_output *o) { return container_of(o, out_ws, base)->http; }

srv_enc *srv_ws_output_enc(srv_output *o) { return container_of(o, out_ws, base)->enc; }

static json_t *daemon_health(void *arg) { return srv_health_json(arg); }

static int daemon_metrics(void *arg, srv_text *out) { return srv_metrics_text(arg, out); }

int srv_http_output_new(srv_daemon *d, srv_output **out)
{
    srv_http_config hc;
    srv_http_config_init(&hc, srv_daemon_config(d));
    srv_http_hooks hooks = {daemon_health, daemon_metrics, d};
    srv_output *o = NULL;
    int r = srv_ws_output_open(srv_daemon_loop(d), &hc, &hooks, NULL, &o);
    if (r < 0)
        return r;
    out_ws *w = container_of(o, out_ws, base);
    w->d = d;
    ws_reconfig(o, srv_daemon_config(d));
    srv_daemon_set_pub_cache(d, w->enc, srv_enc_cache_clear);
    *out = o;
    return 0;
}
