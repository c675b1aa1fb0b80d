/* pipeline.c - see pipeline.h for the design. */
#include "server/pipeline.h"

#include <assert.h>
#include <math.h>
#include <stdatomic.h>
#include <stdlib.h>
#include <string.h>

#include "server/config.h"
#include "server/log.h"
#include "server/ring.h"
#include "solver/solve.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

/* ---- subject sets ---- */

int srv_subject_set_new(solver_subject **models, size_t n, uint32_t generation,
                        srv_subject_set **out)
{
    srv_subject_set *set = NULL;
    int rc = SRV_EINVAL;
    if (n == 0 || n > SRV_SUBJECTS_MAX)
        goto fail;
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < i; j++)
            if (!strcmp(models[i]->name, models[j]->name))
                goto fail;
    rc = SRV_ENOMEM;
    set = calloc(1, sizeof *set);
    if (!set)
        goto fail;
    set->views = calloc(n, sizeof *set->views);
    set->models = calloc(n, sizeof *set->models);
    if (!set->views || !set->models)
        goto fail;
    for (size_t i = 0; i < n; i++) {
        set->models[i] = models[i];
        set->views[i].name = models[i]->name;
        set->views[i].model = models[i];
        set->views[i].generation = generation;
        set->views[i].index = i;
    }
    set->nsubjects = n;
    set->skeleton.generation = generation;
    set->skeleton.nsubjects = n;
    set->skeleton.subjects = set->views;
    *out = set;
    return 0;
fail:
    if (set) {
        free(set->views);
        free(set->models);
        free(set);
    }
    for (size_t i = 0; i < n; i++)
        solver_subject_free(models[i]);
    return rc;
}

void srv_subject_set_free(srv_subject_set *set)
{
    if (!set)
        return;
    for (size_t i = 0; i < set->nsubjects; i++)
        solver_subject_free(set->models[i]);
    free(set->models);
    free(set->views);
    free(set);
}

/* ---- slots ---- */

typedef struct srv_job {
    srv_frame *frame;
    size_t subject;
    bool reset;      /* solver_reset before solving (new session) */
    int rc;          /* solver_solve's return, written by the worker */
    uint64_t t0, t1; /* worker's monotonic ns around the solve */
} srv_job;

typedef enum slot_state { SLOT_FREE = 0, SLOT_FILLING, SLOT_QUEUED, SLOT_PUBLISHED } slot_state;

struct srv_frame {
    srv_frame_hdr hdr;
    slot_state state;
    size_t pending; /* jobs not yet back */
    uint64_t submit_mono;
    uint64_t solved_ns;
    uint64_t solved_mono; /* the same instant, CLOCK_MONOTONIC */
    bool *present;        /* [nsubjects] */
    bool *solved;         /* [nsubjects] */
    double **xyz;         /* [nsubjects] -> [nmarkers*3] */
    solver_pose **poses;  /* [nsubjects] -> [nbones] */
    double **gaps;        /* [nsubjects] -> [nbones] */
    srv_job *jobs;        /* [nsubjects] */
    size_t nsubjects;
    size_t *nmarkers; /* borrowed from the pipeline */
};

srv_frame_hdr *srv_frame_header(srv_frame *f) { return &f->hdr; }

double *srv_frame_markers(srv_frame *f, size_t s)
{
    assert(s < f->nsubjects);
    return f->xyz[s];
}

void srv_frame_set_present(srv_frame *f, size_t s, bool present)
{
    assert(s < f->nsubjects);
    f->present[s] = present;
}

static void frame_free(srv_frame *f)
{
    if (!f)
        return;
    for (size_t s = 0; s < f->nsubjects; s++) {
        if (f->xyz)
            free(f->xyz[s]);
        if (f->poses)
            free(f->poses[s]);
        if (f->gaps)
            free(f->gaps[s]);
    }
    free(f->present);
    free(f->solved);
    free(f->xyz);
    free(f->poses);
    free(f->gaps);
    free(f->jobs);
    free(f);
}

static srv_frame *frame_new(const srv_subject_set *set)
{
    size_t n = set->nsubjects;
    srv_frame *f = calloc(1, sizeof *f);
    if (!f)
        return NULL;
    f->present = calloc(n, sizeof *f->present);
    f->solved = calloc(n, sizeof *f->solved);
    f->xyz = calloc(n, sizeof *f->xyz);
    f->poses = calloc(n, sizeof *f->poses);
    f->gaps = calloc(n, sizeof *f->gaps);
    f->jobs = calloc(n, sizeof *f->jobs);
    if (!f->present || !f->solved || !f->xyz || !f->poses || !f->gaps || !f->jobs) {
        frame_free(f);
        return NULL;
    }
    f->nsubjects = n;
    for (size_t s = 0; s < n; s++) {
        const solver_subject *m = set->models[s];
        f->xyz[s] = malloc((m->nmarkers ? m->nmarkers : 1) * 3 * sizeof(double));
        f->poses[s] = calloc(m->nbones, sizeof(solver_pose));
        f->gaps[s] = calloc(m->nbones, sizeof(double));
        if (!f->xyz[s] || !f->poses[s] || !f->gaps[s]) {
            frame_free(f);
            return NULL;
        }
        f->jobs[s].frame = f;
        f->jobs[s].subject = s;
    }
    return f;
}

/* ---- workers ---- */

typedef struct srv_worker {
    srv_ring work;    /* loop -> worker */
    srv_ring results; /* worker -> loop */
    alignas(SRV_CACHE_LINE) _Atomic int sleeping;
    _Atomic int stop;
    uv_sem_t sem;
    bool sem_ok;
    uv_thread_t thread;
    bool started;
    bool wake; /* loop: pushed since the last wake-up */
    struct srv_pipeline *p;
    size_t index;
} srv_worker;

struct srv_pipeline {
    const srv_subject_set *set;
    srv_pipeline_config cfg;
    srv_pipeline_stats *stats;
    size_t nsubjects;
    size_t nworkers;
    srv_worker **workers; /* [nworkers], each cache-line aligned */
    solver **solvers;     /* [nsubjects]; solver s used only by worker s % nworkers */
    size_t *nmarkers;     /* [nsubjects] */
    bool *reset_pending;  /* [nsubjects]: the next job resets the solver */
    uint64_t session;
    bool have_session;

    srv_frame **slots; /* [nslots] */
    size_t nslots;
    srv_frame **free_stack; /* [nslots] */
    size_t nfree;
    srv_frame **fifo;             /* [nslots] ring of queued or published-waiting frames */
    size_t fifo_head, fifo_count; /* frames submitted, not yet published */
    size_t outstanding;           /* jobs pushed, not yet back */
    size_t in_flight;             /* slots not free */

    srv_pub pub;
    srv_pub_subject *pub_subjects; /* [nsubjects] */
    uint32_t seq;

    uv_loop_t *loop;
    uv_async_t async;
    uv_timer_t timer;
    int handles; /* initialised handles not yet closed */
    bool started, closing, held;
    srv_publish_cb cb;
    void *cb_arg;
    void (*drain_cb)(srv_pipeline *p, void *arg);
    void *drain_arg;
    void (*done)(srv_pipeline *p, void *arg);
    void *done_arg;
};

static void worker_main(void *arg)
{
    srv_worker *w = arg;
    srv_pipeline *p = w->p;
    for (;;) {
        void *item;
        while (srv_ring_pop(&w->work, &item)) {
            if (atomic_load_explicit(&w->stop, memory_order_acquire))
                return;
            srv_job *j = item;
            srv_frame *f = j->frame;
            solver *sv = p->solvers[j->subject];
            if (j->reset)
                solver_reset(sv);
            double t_s = (double)f->hdr.frame / f->hdr.rate;
            j->t0 = srv_mono_ns();
            j->rc = solver_solve(sv, f->xyz[j->subject], t_s, f->poses[j->subject],
                                 f->gaps[j->subject]);
            j->t1 = srv_mono_ns();
            /* The result ring holds every job that can be in flight. */
            bool ok = srv_ring_push(&w->results, j);
            assert(ok);
            (void)ok;
            uv_async_send(&p->async);
        }
        if (atomic_load_explicit(&w->stop, memory_order_acquire))
            return;
        atomic_store(&w->sleeping, 1);
        atomic_thread_fence(memory_order_seq_cst);
        if (!srv_ring_empty(&w->work)) {
            atomic_store(&w->sleeping, 0);
            continue;
        }
        uv_sem_wait(&w->sem);
        atomic_store(&w->sleeping, 0);
    }
}

static void worker_wake(srv_worker *w)
{
    atomic_thread_fence(memory_order_seq_cst);
    if (atomic_exchange(&w->sleeping, 0))
        uv_sem_post(&w->sem);
}

static void worker_free(srv_worker *w)
{
    if (!w)
        return;
    srv_ring_fini(&w->work);
    srv_ring_fini(&w->results);
    if (w->sem_ok)
        uv_sem_destroy(&w->sem);
    free(w);
}

/* ---- construction ---- */

void srv_pipeline_free(srv_pipeline *p)
{
    if (!p)
        return;
    assert(!p->started || p->handles == 0);
    if (p->workers)
        for (size_t i = 0; i < p->nworkers; i++)
            worker_free(p->workers[i]);
    free(p->workers);
    if (p->solvers)
        for (size_t s = 0; s < p->nsubjects; s++)
            solver_free(p->solvers[s]);
    free(p->solvers);
    if (p->slots)
        for (size_t i = 0; i < p->nslots; i++)
            frame_free(p->slots[i]);
    free(p->slots);
    free(p->free_stack);
    free(p->fifo);
    free(p->nmarkers);
    free(p->reset_pending);
    free(p->pub_subjects);
    free(p);
}

int srv_pipeline_new(const srv_subject_set *set, const srv_pipeline_config *pc,
                     srv_pipeline_stats *stats, srv_pipeline **out)
{
    if (!set || !pc || !stats || set->nsubjects == 0 || pc->workers < 1 || pc->slots < 2 ||
        pc->ring_frames < 2 || (pc->ring_frames & (pc->ring_frames - 1)) ||
        !(pc->frame_timeout_ms > 0))
        return SRV_EINVAL;
    int rc = SRV_ENOMEM;
    srv_pipeline *p = calloc(1, sizeof *p);
    if (!p)
        return SRV_ENOMEM;
    p->set = set;
    p->cfg = *pc;
    p->stats = stats;
    p->nsubjects = set->nsubjects;
    p->nworkers = pc->workers < set->nsubjects ? pc->workers : set->nsubjects;
    p->nslots = pc->slots;

    p->solvers = calloc(p->nsubjects, sizeof *p->solvers);
    p->nmarkers = calloc(p->nsubjects, sizeof *p->nmarkers);
    p->reset_pending = calloc(p->nsubjects, sizeof *p->reset_pending);
    p->pub_subjects = calloc(p->nsubjects, sizeof *p->pub_subjects);
    p->workers = calloc(p->nworkers, sizeof *p->workers);
    p->slots = calloc(p->nslots, sizeof *p->slots);
    p->free_stack = calloc(p->nslots, sizeof *p->free_stack);
    p->fifo = calloc(p->nslots, sizeof *p->fifo);
    if (!p->solvers || !p->nmarkers || !p->reset_pending || !p->pub_subjects || !p->workers ||
        !p->slots || !p->free_stack || !p->fifo)
        goto fail;
    for (size_t s = 0; s < p->nsubjects; s++) {
        p->nmarkers[s] = set->models[s]->nmarkers;
        rc = solver_new(set->models[s], &p->solvers[s]);
        if (rc)
            goto fail;
    }
    rc = SRV_ENOMEM;
    for (size_t i = 0; i < p->nslots; i++) {
        if (!(p->slots[i] = frame_new(set)))
            goto fail;
        p->slots[i]->nmarkers = p->nmarkers;
        p->free_stack[p->nfree++] = p->slots[i];
    }
    for (size_t i = 0; i < p->nworkers; i++) {
        srv_worker *w = srv_aligned_calloc(SRV_CACHE_LINE, sizeof *w);
        if (!w)
            goto fail;
        p->workers[i] = w;
        w->p = p;
        w->index = i;
        size_t mine = 0;
        for (size_t s = i; s < p->nsubjects; s += p->nworkers)
            mine++;
        /* Every job of this worker's subjects that can be in flight. */
        size_t rcap = srv_pow2_ceil(mine * p->nslots);
        if ((rc = srv_ring_init(&w->work, pc->ring_frames)) ||
            (rc = srv_ring_init(&w->results, rcap < 2 ? 2 : rcap)))
            goto fail;
        rc = SRV_ENOMEM;
        if (uv_sem_init(&w->sem, 0))
            goto fail;
        w->sem_ok = true;
        atomic_init(&w->sleeping, 0);
        atomic_init(&w->stop, 0);
    }
    p->pub.subjects = p->pub_subjects;
    p->pub.nsubjects = p->nsubjects;
    *out = p;
    return 0;
fail:
    srv_pipeline_free(p);
    return rc;
}

size_t srv_pipeline_in_flight(const srv_pipeline *p) { return p->in_flight; }

size_t srv_pipeline_workers(const srv_pipeline *p) { return p->nworkers; }

const srv_subject_set *srv_pipeline_subjects(const srv_pipeline *p) { return p->set; }

/* ---- loop side ---- */

static void slot_free(srv_pipeline *p, srv_frame *f)
{
    assert(f->state != SLOT_FREE && f->pending == 0);
    f->state = SLOT_FREE;
    p->free_stack[p->nfree++] = f;
    assert(p->in_flight > 0);
    p->in_flight--;
}

static void check_drained(srv_pipeline *p)
{
    if (p->drain_cb && p->in_flight == 0 && p->outstanding == 0) {
        void (*cb)(srv_pipeline *, void *) = p->drain_cb;
        p->drain_cb = NULL;
        cb(p, p->drain_arg);
    }
}

static void publish(srv_pipeline *p, srv_frame *f, bool timed_out)
{
    srv_pipeline_stats *st = p->stats;
    srv_pub *pub = &p->pub;
    const srv_frame_hdr *h = &f->hdr;
    bool complete = true;
    pub->session_id = h->session_id;
    pub->seq = ++p->seq;
    pub->frame = h->frame;
    pub->rate = h->rate;
    pub->tc_h = h->tc_h;
    pub->tc_m = h->tc_m;
    pub->tc_s = h->tc_s;
    pub->tc_f = h->tc_f;
    pub->tc_sub = h->tc_sub;
    pub->tc_std = h->tc_std;
    memcpy(pub->timecode, h->timecode, sizeof pub->timecode);
    pub->timecode[sizeof pub->timecode - 1] = 0;
    pub->capture_ns = h->capture_ns ? h->capture_ns : h->recv_ns;
    pub->recv_ns = h->recv_ns;
    for (size_t s = 0; s < p->nsubjects; s++) {
        srv_pub_subject *ps = &p->pub_subjects[s];
        ps->subject = &p->set->views[s];
        ps->solved = f->solved[s];
        ps->poses = f->solved[s] ? f->poses[s] : NULL;
        ps->gaps = f->solved[s] ? f->gaps[s] : NULL;
        if (f->present[s] && !f->solved[s])
            complete = false;
    }
    pub->publish_ns = srv_now_ns();
    pub->solved_ns = f->solved_ns ? f->solved_ns : pub->publish_ns;
    /* The histograms take CLOCK_MONOTONIC stamps: a realtime step (NTP,
     * settimeofday) between receive and publish must not show as latency. */
    uint64_t publish_mono = srv_mono_ns();
    uint64_t recv_mono = h->recv_mono ? h->recv_mono : f->submit_mono;
    uint64_t solved_mono = f->solved_mono ? f->solved_mono : publish_mono;
    srv_hist_observe(&st->recv_to_solved, (int64_t)(solved_mono - recv_mono));
    srv_hist_observe(&st->solved_to_publish, (int64_t)(publish_mono - solved_mono));
    srv_hist_observe(&st->recv_to_publish, (int64_t)(publish_mono - recv_mono));
    srv_counter_add(complete ? &st->frames_solved : &st->frames_incomplete, 1);
    if (timed_out)
        srv_counter_add(&st->frames_timeout, 1);
    uint64_t t0 = srv_mono_ns();
    p->cb(pub, p->cb_arg);
    srv_hist_observe(&st->dispatch, (int64_t)(srv_mono_ns() - t0));
    srv_counter_add(&st->frames_published, 1);
}

static void try_publish(srv_pipeline *p)
{
    if (p->closing)
        return;
    uint64_t now = 0;
    uint64_t timeout_ns = (uint64_t)(p->cfg.frame_timeout_ms * 1e6);
    while (p->fifo_count && !p->held) {
        srv_frame *f = p->fifo[p->fifo_head];
        bool timed_out = false;
        if (f->pending) {
            if (!now)
                now = srv_mono_ns();
            if (now - f->submit_mono < timeout_ns)
                break;
            timed_out = true;
        }
        p->fifo_head = (p->fifo_head + 1) % p->nslots;
        p->fifo_count--;
        publish(p, f, timed_out);
        if (f->pending)
            f->state = SLOT_PUBLISHED; /* freed when its last job is back */
        else
            slot_free(p, f);
    }
    if (!p->fifo_count && uv_is_active((uv_handle_t *)&p->timer))
        uv_timer_stop(&p->timer);
    check_drained(p);
}

static void async_cb(uv_async_t *a)
{
    srv_pipeline *p = container_of(a, srv_pipeline, async);
    uint64_t now_rt = 0, now_mono = 0;
    for (size_t i = 0; i < p->nworkers; i++) {
        srv_worker *w = p->workers[i];
        void *item;
        while (srv_ring_pop(&w->results, &item)) {
            srv_job *j = item;
            srv_frame *f = j->frame;
            if (!now_rt) {
                now_rt = srv_now_ns();
                now_mono = srv_mono_ns();
            }
            assert(f->pending > 0 && p->outstanding > 0);
            f->pending--;
            p->outstanding--;
            srv_hist_observe(&p->stats->solve, (int64_t)(j->t1 - j->t0));
            if (j->rc == 0) {
                srv_counter_add(&p->stats->subjects_solved, 1);
                if (f->state == SLOT_QUEUED)
                    f->solved[j->subject] = true;
            } else {
                srv_counter_add(&p->stats->solve_errors, 1);
            }
            if (f->state == SLOT_QUEUED) {
                f->solved_ns = now_rt;
                f->solved_mono = now_mono;
            } else if (f->state == SLOT_PUBLISHED && f->pending == 0)
                slot_free(p, f);
        }
    }
    try_publish(p);
}

static void timer_cb(uv_timer_t *t)
{
    srv_pipeline *p = container_of(t, srv_pipeline, timer);
    try_publish(p);
}

int srv_pipeline_start(srv_pipeline *p, uv_loop_t *loop, srv_publish_cb cb, void *arg)
{
    int rc;
    p->loop = loop;
    p->cb = cb;
    p->cb_arg = arg;
    p->started = true;
    if ((rc = uv_async_init(loop, &p->async, async_cb)))
        return rc;
    p->handles++;
    if ((rc = uv_timer_init(loop, &p->timer)))
        return rc;
    p->handles++;
    for (size_t i = 0; i < p->nworkers; i++) {
        if ((rc = uv_thread_create(&p->workers[i]->thread, worker_main, p->workers[i])))
            return rc;
        p->workers[i]->started = true;
    }
    return 0;
}

srv_frame *srv_pipeline_acquire(srv_pipeline *p)
{
    if (p->closing || p->nfree == 0) {
        srv_counter_add(&p->stats->frames_dropped, 1);
        return NULL;
    }
    srv_frame *f = p->free_stack[--p->nfree];
    p->in_flight++;
    f->state = SLOT_FILLING;
    memset(&f->hdr, 0, sizeof f->hdr);
    for (size_t s = 0; s < p->nsubjects; s++) {
        double *x = f->xyz[s];
        for (size_t k = 0; k < 3 * p->nmarkers[s]; k++)
            x[k] = NAN;
        f->present[s] = false;
        f->solved[s] = false;
    }
    f->pending = 0;
    f->solved_ns = 0;
    f->solved_mono = 0;
    return f;
}

void srv_pipeline_release(srv_pipeline *p, srv_frame *f)
{
    assert(f->state == SLOT_FILLING);
    slot_free(p, f);
    check_drained(p);
}

void srv_pipeline_submit(srv_pipeline *p, srv_frame *f)
{
    assert(f->state == SLOT_FILLING && f->hdr.rate > 0);
    srv_pipeline_stats *st = p->stats;
    srv_counter_add(&st->frames_in, 1);
    if (!p->have_session || p->session != f->hdr.session_id) {
        for (size_t s = 0; s < p->nsubjects; s++)
            p->reset_pending[s] = p->have_session;
        p->session = f->hdr.session_id;
        p->have_session = true;
    }
    f->state = SLOT_QUEUED;
    f->submit_mono = srv_mono_ns();
    for (size_t s = 0; s < p->nsubjects; s++) {
        if (!f->present[s])
            continue;
        srv_worker *w = p->workers[s % p->nworkers];
        srv_job *j = &f->jobs[s];
        j->reset = p->reset_pending[s];
        j->rc = 0;
        f->pending++;
        if (srv_ring_push(&w->work, j)) {
            p->reset_pending[s] = false;
            p->outstanding++;
            w->wake = true;
        } else {
            f->pending--;
            srv_counter_add(&st->jobs_dropped, 1);
        }
    }
    for (size_t i = 0; i < p->nworkers; i++)
        if (p->workers[i]->wake) {
            p->workers[i]->wake = false;
            worker_wake(p->workers[i]);
        }
    p->fifo[(p->fifo_head + p->fifo_count) % p->nslots] = f;
    p->fifo_count++;
    if (f->pending && !uv_is_active((uv_handle_t *)&p->timer)) {
        uint64_t ms = (uint64_t)(p->cfg.frame_timeout_ms / 2);
        uv_timer_start(&p->timer, timer_cb, ms ? ms : 1, ms ? ms : 1);
    }
    if (!f->pending)
        try_publish(p);
}

void srv_pipeline_hold(srv_pipeline *p, bool hold)
{
    p->held = hold;
    if (!hold && p->started)
        try_publish(p);
}

void srv_pipeline_drain(srv_pipeline *p, void (*cb)(srv_pipeline *p, void *arg), void *arg)
{
    p->drain_cb = cb;
    p->drain_arg = arg;
    check_drained(p);
}

static void close_cb(uv_handle_t *h)
{
    srv_pipeline *p = h->data;
    assert(p->handles > 0);
    if (--p->handles == 0 && p->done)
        p->done(p, p->done_arg);
}

void srv_pipeline_close(srv_pipeline *p, void (*done)(srv_pipeline *p, void *arg), void *arg)
{
    assert(!p->closing);
    p->closing = true;
    p->done = done;
    p->done_arg = arg;
    p->drain_cb = NULL;
    for (size_t i = 0; i < p->nworkers; i++) {
        srv_worker *w = p->workers[i];
        if (!w->started)
            continue;
        atomic_store(&w->stop, 1);
        uv_sem_post(&w->sem);
        uv_thread_join(&w->thread);
        w->started = false;
    }
    int n = p->handles;
    if (n == 0) {
        if (done)
            done(p, arg);
        return;
    }
    /* handles were initialised in order: async, then timer */
    p->async.data = p;
    uv_close((uv_handle_t *)&p->async, close_cb);
    if (n > 1) {
        p->timer.data = p;
        uv_close((uv_handle_t *)&p->timer, close_cb);
    }
}
