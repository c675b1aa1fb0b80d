/* source.h - the interface every producer of marker frames implements (UDP
 * ingest and the --demo feed now; Vicon CGStream and NATS later). Adding a
 * source is one new file filling a srv_source_ops, plus one constructor.
 *
 * A source runs on the loop thread only. Per frame it asks the daemon for a
 * slot (srv_daemon_frame_acquire), fills the header and, for each subject
 * it has, the subject's marker array in the subject's own marker order
 * (index maps computed when the sender's description or the daemon's
 * skeleton changes, never per frame), then submits it. Nothing per frame
 * allocates or looks names up.
 */
#ifndef BONECAP_SERVER_SOURCE_H
#define BONECAP_SERVER_SOURCE_H

#include <jansson.h>

#include "server/daemon.h"
#include "server/metrics.h"
#include "server/output.h"
#include "server/pipeline.h"

typedef struct srv_source srv_source;

typedef struct srv_source_ops {
    const char *kind; /* "udp", "demo" */
    /* Opens handles and begins producing. Returns 0 or < 0 (logged). */
    int (*start)(srv_source *s);
    /* The subjects changed (start, SIGHUP): recompute index maps. sk stays
     * valid until the next call or close. Frames acquired after this call
     * follow sk. Required. */
    void (*skeleton)(srv_source *s, const srv_skeleton *sk);
    /* Adds the source's state to obj (borrowed), e.g. "kind", "addr",
     * "state", counters. May be NULL. */
    void (*health)(srv_source *s, json_t *obj);
    /* Appends Prometheus lines for the source's own counters. May be NULL. */
    void (*metrics)(srv_source *s, srv_text *out);
    /* Closes every handle, then calls done(s) once from the last close_cb;
     * the source frees itself after done returns. Required. */
    void (*close)(srv_source *s, void (*done)(srv_source *s));
} srv_source_ops;

struct srv_source {
    const srv_source_ops *ops;
    srv_source *next;   /* the daemon's list */
    srv_daemon *daemon; /* borrowed */
};

/* Counters every source shares (single writer: the loop thread). */
typedef struct srv_source_stats {
    srv_counter datagrams;       /* UDP datagrams received */
    srv_counter frames_received; /* complete frame messages decoded (or demo frames made) */
    srv_counter malformed;       /* datagrams or messages rejected by the decoder */
    srv_counter no_layout;       /* frames without a matching description */
    srv_counter no_buffer;       /* receive buffer pool empty (ENOBUFS) */
} srv_source_stats;

/* ---- daemon services for sources (loop thread) ---- */

/* A free slot of the current pipeline, or NULL (counted) when none is free
 * or the daemon is closing. */
srv_frame *srv_daemon_frame_acquire(srv_daemon *d);
/* Takes f; f came from srv_daemon_frame_acquire since the last skeleton(). */
void srv_daemon_frame_submit(srv_daemon *d, srv_frame *f);
/* Gives back an unsubmitted slot. */
void srv_daemon_frame_release(srv_daemon *d, srv_frame *f);
srv_source_stats *srv_daemon_source_stats(srv_daemon *d);
/* The pipeline counters and histograms (tests, benchmarks). */
const srv_pipeline_stats *srv_daemon_stats(const srv_daemon *d);

/* ---- constructors (d borrowed; on success *out is new, not started) ---- */

/* UDP ingest on srv_daemon_config(d)->ingest (recvmmsg batches). */
int srv_source_udp_new(srv_daemon *d, srv_source **out);
/* The synthetic session of every served subject at ->demo_rate. */
int srv_source_demo_new(srv_daemon *d, srv_source **out);

#endif
