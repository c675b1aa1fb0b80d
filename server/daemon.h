/* daemon.h - bonecapd as an object: configuration, subjects, sources, the
 * solve pipeline, outputs, signals, health and metrics, on one libuv loop.
 *
 * Threads: every function here is for the loop thread (the thread running
 * uv_run on the daemon's loop), including from output callbacks. Solver
 * worker threads are internal to the daemon.
 *
 * Lifecycle:
 *     srv_daemon_new(loop, cfg, opts, &d)   loads subjects, builds solvers,
 *                                           starts the worker threads
 *     srv_daemon_add_output(d, o)...        outputs made by their constructors
 *     srv_daemon_start(d)                   opens the sources, sends the
 *                                           skeleton, installs the signals
 *     uv_run(loop, UV_RUN_DEFAULT)          until SIGTERM/SIGINT or
 *                                           srv_daemon_close()
 *     srv_daemon_free(d); uv_loop_close(loop) == 0
 */
#ifndef BONECAP_SERVER_DAEMON_H
#define BONECAP_SERVER_DAEMON_H

#include <stdbool.h>
#include <stddef.h>

#include <jansson.h>
#include <uv.h>

#include "server/config.h"
#include "server/metrics.h"
#include "server/output.h"

/* typedef struct srv_daemon srv_daemon; is in output.h. Opaque. */

/* Options from the command line, over the config file. */
typedef struct srv_daemon_opts {
    const char *config_path;     /* file reloaded on SIGHUP; NULL: defaults only */
    size_t nsubjects;            /* --subject FILE..., replacing the config's list */
    const char *const *subjects; /* [nsubjects], borrowed for the daemon's life */
    bool demo;                   /* --demo: the synthetic feed instead of UDP ingest */
    bool no_signals;             /* tests: do not install SIGTERM/SIGINT/SIGHUP handlers */
} srv_daemon_opts;

/* loop, cfg and opts are borrowed (cfg is copied; opts' strings must live as
 * long as the daemon). On success *out is new (free with srv_daemon_free
 * after the loop has finished) and the workers run. On failure returns < 0
 * (SRV_ESUBJECT: a subject file failed, logged with file:line:col) with
 * nothing left open on the loop. */
int srv_daemon_new(uv_loop_t *loop, const srv_config *cfg, const srv_daemon_opts *opts,
                   srv_daemon **out);

/* Registers an output; o is taken: the daemon calls o->ops->close() when it
 * closes. If the daemon has started, o->ops->skeleton() is called at once.
 * Returns 0 or SRV_EINVAL (NULL ops or a required callback missing; o is
 * not taken then). */
int srv_daemon_add_output(srv_daemon *d, srv_output *o);

/* The outputs side's per-frame encoding cache: the daemon puts cache in
 * every srv_pub.cache and calls clear(cache) after every output's frame()
 * returned, so encodings made for one frame are shared by all outputs and
 * dropped before the next. cache is borrowed and must stay valid until the
 * daemon has closed (after the last output's done). clear may be NULL. */
void srv_daemon_set_pub_cache(srv_daemon *d, void *cache, void (*clear)(void *cache));

/* Opens the sources (UDP ingest, or the demo feed), sends the skeleton to
 * every output, installs the signal handlers. Returns 0 or < 0 (logged). */
int srv_daemon_start(srv_daemon *d);

/* Begins a clean shutdown (what SIGTERM and SIGINT do): sources closed,
 * in-flight frames drained or dropped, every output closed, workers joined,
 * every handle closed, so uv_run returns. Idempotent. */
void srv_daemon_close(srv_daemon *d);

/* Re-reads the config file (if any) and the subject files, what SIGHUP
 * does. Subscribers stay connected: new solvers are built off the frame
 * path and swapped in at a frame boundary, and outputs get the new
 * skeleton and reconfig(). A bad config or subject keeps the running one
 * (logged). Returns 0 or < 0. */
int srv_daemon_reload(srv_daemon *d);

/* Frees the daemon after the loop has finished closing it (srv_daemon_close
 * or a signal, then uv_run returned). Accepts NULL. Closing, if not done,
 * is the caller's bug (asserted). */
void srv_daemon_free(srv_daemon *d);

/* Borrowed views, valid until the next reload (skeleton) or srv_daemon_free. */
const srv_skeleton *srv_daemon_skeleton(const srv_daemon *d);
const srv_config *srv_daemon_config(const srv_daemon *d);
uv_loop_t *srv_daemon_loop(const srv_daemon *d);
bool srv_daemon_closing(const srv_daemon *d);

/* GET /health: a new JSON object (json_decref it):
 *   {"status":"ok","version":"...","uptime_s":12.3,
 *    "session_id":"0x...","input_rate_hz":250.0,"frames":{"received":..,...},
 *    "subjects":[{"name":"Pig","bones":18,"markers":39,"generation":1}],
 *    "sources":[{"kind":"udp","addr":"127.0.0.1:51001","state":"receiving",...}],
 *    "subscribers":[ ...each output's health() objects... ]}
 * NULL on allocation failure. */
json_t *srv_health_json(srv_daemon *d);

/* GET /metrics: appends the Prometheus text exposition (counters
 * bonecap_frames_{received,solved,published,dropped,malformed}_total and
 * others, per-stage latency histograms, then each output's metrics()).
 * Returns 0 or SRV_ENOMEM (out->err). */
int srv_metrics_text(srv_daemon *d, srv_text *out);

/* "bonecapd 0.1.0". */
const char *srv_version(void);

#endif
