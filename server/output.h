/* output.h - the interface every publisher of solved frames implements
 * (WebSocket, UDP subscribers now; OSC/VMC, VRPN, NATS, recorders later).
 * Adding an output is one new file filling a srv_output_ops, plus one
 * constructor call in server/main.c.
 *
 * Threads: every callback below runs on the loop thread, the only thread
 * that touches uv handles. None may block: a slow subscriber is the
 * output's problem (drop-oldest per subscriber, counted), never the
 * pipeline's.
 *
 * Lifetime of what the daemon passes in:
 *   - a srv_skeleton and every srv_subject_view/solver_subject it points
 *     to stay valid from the skeleton() call that delivers it until the
 *     next skeleton() call returns (after a SIGHUP reload) or close() is
 *     called. An output may keep these pointers until then, and must drop
 *     them in the next skeleton() call.
 *   - a srv_pub and everything it points to is valid only during the
 *     frame() call. Copy or encode what you need. Every srv_pub_subject's
 *     subject pointer is one of the current skeleton's views (frames are
 *     never dispatched across a skeleton change: the daemon sends the new
 *     skeleton at a frame boundary).
 */
#ifndef BONECAP_SERVER_OUTPUT_H
#define BONECAP_SERVER_OUTPUT_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <jansson.h>

#include "server/config.h"
#include "server/metrics.h"
#include "solver/solve.h"
#include "solver/subject.h"

/* One subject as the daemon currently serves it. */
typedef struct srv_subject_view {
    const char *name;            /* == model->name */
    const solver_subject *model; /* bones (parents first), markers, rest pose */
    uint32_t generation;         /* bumped each time this subject is (re)loaded */
    size_t index;                /* position in srv_skeleton.subjects */
} srv_subject_view;

/* Every subject served. Sent to each output when it is added (if the daemon
 * is running), at start, and whenever subjects change (SIGHUP reload). */
typedef struct srv_skeleton {
    uint32_t generation; /* bumped on every change, starts at 1 */
    size_t nsubjects;
    const srv_subject_view *subjects; /* [nsubjects] */
} srv_skeleton;

/* One subject's result in a published frame. */
typedef struct srv_pub_subject {
    const srv_subject_view *subject;
    const solver_pose *poses; /* [subject->model->nbones]; NULL when !solved */
    const double *gaps;       /* [nbones] mm, NaN for the root or when a bone is
                                       lost (solver_solve's gaps); NULL when !solved */
    bool solved;              /* false: the subject's markers were missing from
                                       the frame, dropped on a full ring, or its result
                                       did not come back before the frame timeout */
} srv_pub_subject;

/* SMPTE timecode standards (srv_pub.tc_std). */
#define SRV_TC_NONE 0 /* the source sent none; timecode[] is derived from frame/rate */
#define SRV_TC_24 1
#define SRV_TC_25 2
#define SRV_TC_30 3
#define SRV_TC_30DF 4
#define SRV_TC_OTHER 5

/* One solved frame, all subjects. Valid only during ops->frame(). */
typedef struct srv_pub {
    uint64_t session_id;             /* the source's stream id; changes when the sender restarts */
    uint32_t seq;                    /* the daemon's publish counter, +1 per dispatched frame
                                       (gaps never appear here; drops show in metrics) */
    uint32_t frame;                  /* the source's frame number */
    double rate;                     /* source frames per second */
    uint8_t tc_h, tc_m, tc_s, tc_f;  /* timecode hours, minutes, seconds, frames */
    uint16_t tc_sub;                 /* subframe */
    uint8_t tc_std;                  /* SRV_TC_* */
    char timecode[16];               /* "hh:mm:ss:ff", NUL-terminated (docs/stream.md) */
    uint64_t capture_ns;             /* CLOCK_REALTIME ns, the source's capture time
                                       (the receive time when the source sent none) */
    uint64_t recv_ns;                /* CLOCK_REALTIME ns, when the daemon received the
                                       frame (its last fragment) */
    uint64_t solved_ns;              /* CLOCK_REALTIME ns, when the last subject's result
                                       reached the loop thread */
    uint64_t publish_ns;             /* CLOCK_REALTIME ns, dispatch start (same for every
                                       output) */
    size_t nsubjects;                /* == the current skeleton's nsubjects */
    const srv_pub_subject *subjects; /* [nsubjects], in skeleton order */
    void *cache;                     /* the outputs side's per-frame encoding cache (see
                                       srv_daemon_set_pub_cache in daemon.h), so a frame
                                       is encoded once per format across outputs; NULL if
                                       none was set */
} srv_pub;

typedef struct srv_output srv_output;
typedef struct srv_daemon srv_daemon; /* server/daemon.h */

typedef struct srv_output_ops {
    const char *kind; /* "websocket", "udp": used in logs, /health and /metrics */

    /* The current skeleton (see lifetime rules above). Required. */
    void (*skeleton)(srv_output *o, const srv_skeleton *sk);

    /* One frame, exactly once per published frame, in publish order.
     * Required. Must not block. */
    void (*frame)(srv_output *o, const srv_pub *pub);

    /* Appends one JSON object per subscriber to the array subscribers
     * (borrowed; use json_array_append_new). Keys are the output's own,
     * e.g. {"kind":"websocket","peer":"127.0.0.1:50312","queued":0,
     * "dropped":3,"sent":1200}. May be NULL. */
    void (*health)(srv_output *o, json_t *subscribers);

    /* Appends Prometheus text lines (with # HELP/# TYPE) for the output's
     * own counters, e.g. per-subscriber drops. Metric names start with
     * "bonecap_". May be NULL. */
    void (*metrics)(srv_output *o, srv_text *out);

    /* The daemon's configuration changed (SIGHUP). cfg is borrowed for the
     * call. Listening addresses are not re-bound (the daemon logs that a
     * restart is needed); targets, lease, queue depth and similar may be
     * applied. May be NULL. */
    void (*reconfig)(srv_output *o, const srv_config *cfg);

    /* Close every handle and subscriber, then call done(o) exactly once,
     * from the last close_cb (or directly when nothing is open). done only
     * tells the daemon; the output frees its own memory right after done
     * returns, and the daemon never touches o again. No frame(),
     * skeleton() or other call follows close(). Required. */
    void (*close)(srv_output *o, void (*done)(srv_output *o));
} srv_output_ops;

/* Embed this first or anywhere in your output struct and reach yours with
 * container_of. Fill ops; next and daemon are the daemon's (set by
 * srv_daemon_add_output). */
struct srv_output {
    const srv_output_ops *ops;
    srv_output *next;
    srv_daemon *daemon;
};

/* ---- constructors of the shipped outputs (implemented on the outputs side) ---- */

/* The HTTP server on srv_daemon_config(d)->http: GET /health
 * (srv_health_json), GET /metrics (srv_metrics_text) and the WebSocket
 * stream at ->stream_path. The UDP publisher: static ->targets and dynamic
 * subscribers on ->udp_subscribe. d is borrowed and outlives the output.
 * Loop thread, before or after srv_daemon_start. On success *out is new and
 * listening, and the caller passes it to srv_daemon_add_output (which takes
 * it); on failure returns < 0 (SRV_* or a negative libuv code) after
 * logging the cause once, with nothing left open. */
int srv_http_output_new(srv_daemon *d, srv_output **out);
int srv_udp_output_new(srv_daemon *d, srv_output **out);

#endif
