/* pipeline.h - the solve pipeline: frame slots, worker threads, rings, frame
 * assembly and ordered publication.
 *
 * DESIGN. A pipeline serves one srv_subject_set (one skeleton generation).
 * At srv_pipeline_new every allocation is made: a pool of frame slots, each
 * holding, per subject, the marker array the solver reads, the poses and
 * gaps it writes, and one job record; one solver per subject; per worker a
 * work ring (loop -> worker) and a result ring (worker -> loop), SPSC.
 * Subject s is solved by worker s % nworkers, which owns its solver, so
 * subjects spread over cores and each solver sees its frames in order.
 *
 *   source (loop)  -> acquire slot, fill markers -> submit
 *   submit (loop)  -> one job per present subject pushed to its worker's
 *                     work ring (full: the subject is dropped for that frame,
 *                     counted), worker woken if asleep (semaphore)
 *   worker thread  -> pop job, solver_solve into the slot, push job to its
 *                     result ring (sized to hold every job that can be in
 *                     flight, so it never fills), uv_async_send
 *   async (loop)   -> drain every result ring; mark subjects solved; publish
 *                     from the head of the in-flight FIFO each frame whose
 *                     jobs are all back, or which is older than the frame
 *                     timeout (its missing subjects published as unsolved;
 *                     the slot returns to the pool when its last job is back)
 *
 * Frames are published in submission order, each exactly once. In steady
 * state nothing allocates and nothing locks: rings are atomics, slots are
 * recycled through a free stack only the loop thread touches. A worker with
 * an empty ring sleeps on a semaphore after announcing it in an atomic flag
 * (checked by the loop after each push, with seq_cst fences on both sides,
 * so a wake-up is never lost and a busy worker is never signalled).
 *
 * The solver's time argument is frame / rate seconds (the source's frame
 * number), and a solver is reset when the session id changes, so solving
 * the same frames directly with solver_solve gives the same bits.
 *
 * Threads: srv_subject_set_* and srv_pipeline_new/_free may run on any one
 * thread (the daemon builds reloads on the libuv threadpool); everything
 * else is the loop thread's.
 */
#ifndef BONECAP_SERVER_PIPELINE_H
#define BONECAP_SERVER_PIPELINE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <uv.h>

#include "server/metrics.h"
#include "server/output.h"
#include "solver/subject.h"

/* ---- the subjects one pipeline serves ---- */

typedef struct srv_subject_set {
    srv_skeleton skeleton; /* skeleton.subjects == views */
    size_t nsubjects;
    srv_subject_view *views; /* [nsubjects], owned */
    solver_subject **models; /* [nsubjects], owned */
} srv_subject_set;

/* Takes models[0..n) (each solver_subject and the array's contents; the
 * array itself is borrowed) even on failure. Names must be unique.
 * generation is stamped on the skeleton and every view. Returns 0 with *out
 * new (free with srv_subject_set_free), SRV_EINVAL (n == 0, n >
 * SRV_SUBJECTS_MAX, duplicate names) or SRV_ENOMEM. */
int srv_subject_set_new(solver_subject **models, size_t n, uint32_t generation,
                        srv_subject_set **out);
void srv_subject_set_free(srv_subject_set *set); /* accepts NULL */

/* ---- statistics (owned by the caller, so they outlive reloads) ---- */

/* Single writer: the loop thread. Any thread may read. */
typedef struct srv_pipeline_stats {
    srv_counter frames_in;         /* submitted to a pipeline */
    srv_counter frames_dropped;    /* refused: no free slot */
    srv_counter jobs_dropped;      /* a subject dropped from a frame: work ring full */
    srv_counter subjects_solved;   /* subject results back from the workers */
    srv_counter solve_errors;      /* solver_solve returned an error */
    srv_counter frames_solved;     /* published with every present subject solved */
    srv_counter frames_incomplete; /* published with a present subject unsolved */
    srv_counter frames_timeout;    /* ... of which because the frame timed out */
    srv_counter frames_published;
    srv_hist solve;             /* one subject's solver_solve, on its worker */
    srv_hist recv_to_solved;    /* receive -> last result on the loop */
    srv_hist solved_to_publish; /* last result -> dispatch start */
    srv_hist recv_to_publish;   /* receive -> dispatch start */
    srv_hist dispatch;          /* dispatch start -> every output's frame() returned */
} srv_pipeline_stats;

/* ---- frames ---- */

/* What the source knows about a frame; the fields of srv_pub it fills. */
typedef struct srv_frame_hdr {
    uint64_t session_id;
    uint32_t frame;
    double rate; /* > 0 */
    uint8_t tc_h, tc_m, tc_s, tc_f;
    uint16_t tc_sub;
    uint8_t tc_std; /* SRV_TC_* */
    char timecode[16];
    uint64_t capture_ns, recv_ns; /* CLOCK_REALTIME (the wire and live fields) */
    uint64_t recv_mono;           /* CLOCK_MONOTONIC ns of recv_ns, for the latency
                                       histograms; 0: the submit time is used */
} srv_frame_hdr;

typedef struct srv_frame srv_frame; /* one slot; opaque */

/* The header to fill (zeroed by acquire). */
srv_frame_hdr *srv_frame_header(srv_frame *f);
/* Subject s's marker array, [model->nmarkers][3] mm in the subject's marker
 * order, all NaN after acquire (NaN = missing). */
double *srv_frame_markers(srv_frame *f, size_t s);
/* Marks subject s present (its markers filled) or absent (not solved, and
 * published unsolved). All absent after acquire. */
void srv_frame_set_present(srv_frame *f, size_t s, bool present);

/* ---- the pipeline ---- */

typedef struct srv_pipeline_config {
    size_t workers;          /* >= 1; more than subjects are not started */
    size_t ring_frames;      /* work ring capacity, power of two >= 2 */
    size_t slots;            /* frames in flight, >= 2 */
    double frame_timeout_ms; /* > 0 */
} srv_pipeline_config;

typedef struct srv_pipeline srv_pipeline;

/* Called on the loop thread once per published frame, in order. pub is
 * valid only during the call. */
typedef void (*srv_publish_cb)(const srv_pub *pub, void *arg);

/* Builds solvers, slots and rings; starts nothing. set and stats are
 * borrowed and must outlive the pipeline. Returns 0 with *out new, or
 * SRV_EINVAL / SRV_ENOMEM / a SOLVER_* code from solver_new. */
int srv_pipeline_new(const srv_subject_set *set, const srv_pipeline_config *pc,
                     srv_pipeline_stats *stats, srv_pipeline **out);

/* Loop thread: initialises the async and timer handles on loop and starts
 * the workers. Returns 0 or < 0 (a libuv code); after a failure, still
 * srv_pipeline_close it (handles may be open). */
int srv_pipeline_start(srv_pipeline *p, uv_loop_t *loop, srv_publish_cb cb, void *arg);

/* A free slot, or NULL (counted in frames_dropped) when every slot is in
 * flight or the pipeline is closing. The caller fills it and submits or
 * releases it. */
srv_frame *srv_pipeline_acquire(srv_pipeline *p);
/* Takes f. Its header must carry rate > 0. */
void srv_pipeline_submit(srv_pipeline *p, srv_frame *f);
/* Gives back an acquired, unsubmitted slot. */
void srv_pipeline_release(srv_pipeline *p, srv_frame *f);

/* While held, completed frames wait in order instead of being published
 * (the daemon holds a new pipeline until the old one has drained). */
void srv_pipeline_hold(srv_pipeline *p, bool hold);

/* Calls cb(p, arg) once, as soon as no frame is in flight and no job is
 * outstanding (at once if so now). The caller stops submitting first. */
void srv_pipeline_drain(srv_pipeline *p, void (*cb)(srv_pipeline *p, void *arg), void *arg);

/* Frames submitted and not yet returned to the pool. */
size_t srv_pipeline_in_flight(const srv_pipeline *p);
size_t srv_pipeline_workers(const srv_pipeline *p);
const srv_subject_set *srv_pipeline_subjects(const srv_pipeline *p);

/* Stops: frames in flight are dropped unpublished, workers are stopped and
 * joined (each finishes at most the solve it is in), handles closed, then
 * done(p, arg) runs from the last close_cb. Then srv_pipeline_free. Safe on
 * a pipeline whose start failed or never ran (done is then called at once
 * when no handle was initialised). */
void srv_pipeline_close(srv_pipeline *p, void (*done)(srv_pipeline *p, void *arg), void *arg);

/* Frees everything (solvers, slots, rings). Accepts NULL. Only after done,
 * or on a pipeline never started. */
void srv_pipeline_free(srv_pipeline *p);

#endif
