/* test_pipeline.c - the solve pipeline without network: synthetic sessions
 * of two subjects pushed through slots, rings and worker threads, published
 * once each, in order, with poses bit-identical to solving the same frames
 * directly; drops counted when rings and slots are tiny; clean shutdown
 * (uv_loop_close() == 0). Then the daemon with the demo feed and a capturing
 * output, a reload (SIGHUP's path), and the bonecapd binary under SIGHUP and
 * SIGTERM. Also run under ThreadSanitizer (make tsan). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/wait.h>
#include <unistd.h>

#include <uv.h>

#include "server/config.h"
#include "server/daemon.h"
#include "server/log.h"
#include "server/pipeline.h"
#include "server/source.h"
#include "solver/solve.h"
#include "solver/synth.h"
#include "protocol/ingest.h"
#include "tests/testutil.h"

#define MODEL "configs/models/pig_fullbody.json"

/* Allocation counting: this binary's malloc family forwards to glibc's and
 * counts calls from every thread (libuv, the workers, the solver), so the
 * steady-state test can assert zero. Sanitizers interpose malloc
 * themselves, so there the count is not kept and the test is skipped. */
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
#define COUNT_ALLOCS 0
#else
#define COUNT_ALLOCS 1
#include <stdatomic.h>
extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
static _Atomic size_t nallocs;
void *malloc(size_t n)
{
    atomic_fetch_add_explicit(&nallocs, 1, memory_order_relaxed);
    return __libc_malloc(n);
}
void *calloc(size_t a, size_t b)
{
    atomic_fetch_add_explicit(&nallocs, 1, memory_order_relaxed);
    return __libc_calloc(a, b);
}
void *realloc(void *p, size_t n)
{
    atomic_fetch_add_explicit(&nallocs, 1, memory_order_relaxed);
    return __libc_realloc(p, n);
}
#endif
#define NFRAMES 240
#define RATE 120.0

static solver_subject *load_model(const char *name)
{
    char *buf, why[256];
    size_t len;
    assert_int_equal(srv_file_read(MODEL, &buf, &len, why, sizeof why), 0);
    solver_subject *s = NULL;
    solver_error err;
    assert_int_equal(solver_subject_parse(buf, len, MODEL, &s, &err), 0);
    free(buf);
    snprintf(s->name, sizeof s->name, "%s", name);
    return s;
}

/* A session of NFRAMES frames per subject, and the direct solve of it. */
typedef struct session {
    size_t nsubjects;
    solver_subject *models[2]; /* reference copies (the set owns its own) */
    double *xyz[2];            /* [NFRAMES][nmarkers*3] */
    solver_pose *poses[2];     /* [NFRAMES][nbones] */
    double *gaps[2];           /* [NFRAMES][nbones] */
} session;

static void session_make(session *ss, size_t nsubjects, bool absent_second_every_7th)
{
    memset(ss, 0, sizeof *ss);
    ss->nsubjects = nsubjects;
    for (size_t s = 0; s < nsubjects; s++) {
        solver_subject *m = ss->models[s] = load_model(s ? "B" : "A");
        solver_synth_config sc;
        solver_synth_config_init(&sc);
        sc.rate = RATE;
        sc.noise_mm = 0.5;
        sc.skid_mm = 5;
        sc.occlude = 0.05;
        sc.seed = 7 + s;
        sc.motion = s ? SOLVER_SYNTH_RUN : SOLVER_SYNTH_WALK;
        solver_synth *sy;
        assert_int_equal(solver_synth_new(m, &sc, &sy), 0);
        solver *sv;
        assert_int_equal(solver_new(m, &sv), 0);
        size_t nm = 3 * m->nmarkers, nb = m->nbones;
        ss->xyz[s] = malloc(NFRAMES * nm * sizeof(double));
        ss->poses[s] = malloc(NFRAMES * nb * sizeof(solver_pose));
        ss->gaps[s] = malloc(NFRAMES * nb * sizeof(double));
        assert_non_null(ss->xyz[s]);
        assert_non_null(ss->poses[s]);
        assert_non_null(ss->gaps[s]);
        memset(ss->poses[s], 0, NFRAMES * nb * sizeof(solver_pose));
        for (size_t i = 0; i < NFRAMES; i++) {
            assert_int_equal(solver_synth_next(sy, ss->xyz[s] + i * nm, NULL), 0);
            if (s == 1 && absent_second_every_7th && i % 7 == 3)
                continue; /* not sent, so not solved either */
            double t = (double)(i + 1) / RATE;
            assert_int_equal(solver_solve(sv, ss->xyz[s] + i * nm, t, ss->poses[s] + i * nb,
                                          ss->gaps[s] + i * nb),
                             0);
        }
        solver_free(sv);
        solver_synth_free(sy);
    }
}

static void session_free(session *ss)
{
    for (size_t s = 0; s < ss->nsubjects; s++) {
        solver_subject_free(ss->models[s]);
        free(ss->xyz[s]);
        free(ss->poses[s]);
        free(ss->gaps[s]);
    }
}

static srv_subject_set *make_set(size_t n)
{
    solver_subject *m[2] = {load_model("A"), load_model("B")};
    srv_subject_set *set;
    if (n < 2)
        solver_subject_free(m[1]);
    assert_int_equal(srv_subject_set_new(m, n, 1, &set), 0);
    return set;
}

/* ---- capture ---- */

typedef struct capture {
    const session *ss;
    size_t published;
    uint32_t last_frame;
    uint32_t last_seq;
    size_t mismatches;
    size_t unsolved; /* present subjects published unsolved */
    size_t absent;   /* absent subjects published unsolved */
    bool absent_second_every_7th;
    bool check_poses;
} capture;

static void capture_cb(const srv_pub *pub, void *arg)
{
    capture *c = arg;
    c->published++;
    if (pub->seq != c->last_seq + 1 || pub->frame <= c->last_frame)
        c->mismatches++;
    c->last_seq = pub->seq;
    c->last_frame = pub->frame;
    if (pub->recv_ns == 0 || pub->publish_ns < pub->recv_ns || pub->solved_ns < pub->recv_ns ||
        pub->publish_ns < pub->solved_ns || pub->session_id != 42 || pub->rate != RATE)
        c->mismatches++;
    size_t i = pub->frame - 1;
    for (size_t s = 0; s < pub->nsubjects; s++) {
        const srv_pub_subject *ps = &pub->subjects[s];
        bool absent = s == 1 && c->absent_second_every_7th && i % 7 == 3;
        if (!ps->solved) {
            if (absent)
                c->absent++;
            else
                c->unsolved++;
            if (ps->poses || ps->gaps)
                c->mismatches++;
            continue;
        }
        if (absent)
            c->mismatches++;
        if (!c->check_poses)
            continue;
        size_t nb = ps->subject->model->nbones;
        if (memcmp(ps->poses, c->ss->poses[s] + i * nb, nb * sizeof(solver_pose)) ||
            memcmp(ps->gaps, c->ss->gaps[s] + i * nb, nb * sizeof(double)))
            c->mismatches++;
    }
}

static void fill(srv_frame *f, const session *ss, size_t i, bool absent_second_every_7th)
{
    srv_frame_hdr *h = srv_frame_header(f);
    h->session_id = 42;
    h->frame = (uint32_t)(i + 1);
    h->rate = RATE;
    snprintf(h->timecode, sizeof h->timecode, "00:00:00:%02zu", i % 120);
    h->capture_ns = h->recv_ns = srv_now_ns();
    for (size_t s = 0; s < ss->nsubjects; s++) {
        if (s == 1 && absent_second_every_7th && i % 7 == 3)
            continue;
        size_t nm = 3 * ss->models[s]->nmarkers;
        memcpy(srv_frame_markers(f, s), ss->xyz[s] + i * nm, nm * sizeof(double));
        srv_frame_set_present(f, s, true);
    }
}

static int closed;
static void closed_cb(srv_pipeline *p, void *arg) { closed++; }

static void run_session(size_t workers, bool absent)
{
    session ss;
    session_make(&ss, 2, absent);
    srv_subject_set *set = make_set(2);
    srv_pipeline_stats *st = calloc(1, sizeof *st);
    srv_pipeline_config pc = {
        .workers = workers, .ring_frames = 64, .slots = 16, .frame_timeout_ms = 10000};
    srv_pipeline *p;
    assert_int_equal(srv_pipeline_new(set, &pc, st, &p), 0);
    assert_int_equal(srv_pipeline_workers(p), workers < 2 ? workers : 2);
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    capture c = {.ss = &ss, .check_poses = true, .absent_second_every_7th = absent};
    assert_int_equal(srv_pipeline_start(p, &loop, capture_cb, &c), 0);
    for (size_t i = 0; i < NFRAMES; i++) {
        /* Never run out of slots: wait for publications instead. */
        while (srv_pipeline_in_flight(p) == pc.slots)
            uv_run(&loop, UV_RUN_ONCE);
        srv_frame *f = srv_pipeline_acquire(p);
        assert_non_null(f);
        fill(f, &ss, i, absent);
        srv_pipeline_submit(p, f);
    }
    while (c.published < NFRAMES)
        uv_run(&loop, UV_RUN_ONCE);
    assert_int_equal(c.published, NFRAMES);
    assert_int_equal(c.mismatches, 0);
    assert_int_equal(c.unsolved, 0);
    size_t nabsent = absent ? (NFRAMES + 3) / 7 : 0;
    assert_int_equal(c.absent, nabsent);
    assert_int_equal(srv_counter_get(&st->frames_in), NFRAMES);
    assert_int_equal(srv_counter_get(&st->frames_published), NFRAMES);
    assert_int_equal(srv_counter_get(&st->frames_solved), NFRAMES);
    assert_int_equal(srv_counter_get(&st->frames_incomplete), 0);
    assert_int_equal(srv_counter_get(&st->frames_dropped), 0);
    assert_int_equal(srv_counter_get(&st->jobs_dropped), 0);
    assert_int_equal(srv_counter_get(&st->subjects_solved), 2 * NFRAMES - nabsent);
    assert_int_equal(atomic_load(&st->recv_to_publish.count), NFRAMES);
    assert_int_equal(srv_pipeline_in_flight(p), 0);

    closed = 0;
    srv_pipeline_close(p, closed_cb, NULL);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(closed, 1);
    assert_int_equal(uv_loop_close(&loop), 0);
    srv_pipeline_free(p);
    srv_subject_set_free(set);
    free(st);
    session_free(&ss);
}

static void
test_two_subjects_on_two_workers_publish_every_frame_once_in_order_bit_identical(void **state)
{
    run_session(2, false);
}

static void stepped_cb(const srv_pub *pub, void *arg)
{
    uint64_t *recv = arg;
    *recv = pub->recv_ns;
}

static void test_latency_histograms_use_the_monotonic_clock_across_a_realtime_step(void **state)
{
    session ss;
    session_make(&ss, 1, false);
    srv_subject_set *set = make_set(1);
    srv_pipeline_stats *st = calloc(1, sizeof *st);
    srv_pipeline_config pc = {
        .workers = 1, .ring_frames = 4, .slots = 4, .frame_timeout_ms = 10000};
    srv_pipeline *p;
    assert_int_equal(srv_pipeline_new(set, &pc, st, &p), 0);
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    uint64_t seen = 0;
    assert_int_equal(srv_pipeline_start(p, &loop, stepped_cb, &seen), 0);
    srv_frame *f = srv_pipeline_acquire(p);
    assert_non_null(f);
    fill(f, &ss, 0, false);
    /* The wall clock was stepped back an hour between this receive and the
     * publish: the live field keeps the realtime stamp, the histograms
     * measure the monotonic interval. */
    uint64_t hour = 3600ull * 1000000000ull;
    srv_frame_hdr *h = srv_frame_header(f);
    h->recv_ns = h->capture_ns = srv_now_ns() - hour;
    h->recv_mono = srv_mono_ns();
    srv_pipeline_submit(p, f);
    while (srv_counter_get(&st->frames_published) < 1)
        uv_run(&loop, UV_RUN_ONCE);
    assert_int_equal(seen, h->recv_ns);
    assert_int_equal(atomic_load(&st->recv_to_publish.count), 1);
    assert_true(atomic_load(&st->recv_to_publish.sum_ns) < 10ull * 1000000000ull);
    assert_true(atomic_load(&st->recv_to_solved.sum_ns) < 10ull * 1000000000ull);
    assert_true(atomic_load(&st->solved_to_publish.sum_ns) < 10ull * 1000000000ull);
    closed = 0;
    srv_pipeline_close(p, closed_cb, NULL);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(closed, 1);
    assert_int_equal(uv_loop_close(&loop), 0);
    srv_pipeline_free(p);
    srv_subject_set_free(set);
    free(st);
    session_free(&ss);
}

static void test_one_worker_serving_two_subjects_gives_the_same_bits(void **state)
{
    run_session(1, false);
}

static void test_absent_subjects_publish_unsolved_without_stalling_the_frame(void **state)
{
    run_session(2, true);
}

static void test_tiny_rings_and_slots_drop_and_count_and_never_block(void **state)
{
    session ss;
    session_make(&ss, 2, false);
    srv_subject_set *set = make_set(2);
    srv_pipeline_stats *st = calloc(1, sizeof *st);
    srv_pipeline_config pc = {
        .workers = 1, .ring_frames = 2, .slots = 4, .frame_timeout_ms = 10000};
    srv_pipeline *p;
    assert_int_equal(srv_pipeline_new(set, &pc, st, &p), 0);
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    capture c = {.ss = &ss};
    assert_int_equal(srv_pipeline_start(p, &loop, capture_cb, &c), 0);
    /* Offer every frame without letting the loop run: slots run out. */
    size_t acquired = 0, refused = 0;
    for (size_t i = 0; i < NFRAMES; i++) {
        srv_frame *f = srv_pipeline_acquire(p);
        if (!f) {
            refused++;
            continue;
        }
        acquired++;
        fill(f, &ss, i, false);
        srv_pipeline_submit(p, f);
    }
    assert_int_equal(acquired, 4);
    assert_int_equal(refused, NFRAMES - 4);
    assert_int_equal(srv_counter_get(&st->frames_dropped), NFRAMES - 4);
    /* One worker's ring holds 2 jobs; 4 frames x 2 subjects were offered.
     * The worker runs meanwhile, so how many it took off the ring in time
     * depends on scheduling: at most 6 can be dropped, and every drop must
     * show as an unsolved subject below. */
    uint64_t jd = srv_counter_get(&st->jobs_dropped);
    assert_true(jd <= 6);
    while (c.published < acquired)
        uv_run(&loop, UV_RUN_ONCE);
    assert_int_equal(c.published, 4);
    assert_int_equal(c.mismatches, 0);
    assert_int_equal(c.unsolved, jd);
    assert_int_equal(srv_counter_get(&st->subjects_solved), 8 - jd);
    assert_int_equal(srv_counter_get(&st->frames_solved) + srv_counter_get(&st->frames_incomplete),
                     4);
    assert_int_equal(srv_counter_get(&st->frames_incomplete) > 0, jd > 0);
    closed = 0;
    srv_pipeline_close(p, closed_cb, NULL);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(closed, 1);
    assert_int_equal(uv_loop_close(&loop), 0);
    srv_pipeline_free(p);
    srv_subject_set_free(set);
    free(st);
    session_free(&ss);
}

static void test_close_with_frames_in_flight_drops_them_and_closes_cleanly(void **state)
{
    session ss;
    session_make(&ss, 2, false);
    srv_subject_set *set = make_set(2);
    srv_pipeline_stats *st = calloc(1, sizeof *st);
    srv_pipeline_config pc = {
        .workers = 2, .ring_frames = 64, .slots = 32, .frame_timeout_ms = 10000};
    srv_pipeline *p;
    assert_int_equal(srv_pipeline_new(set, &pc, st, &p), 0);
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    capture c = {.ss = &ss};
    assert_int_equal(srv_pipeline_start(p, &loop, capture_cb, &c), 0);
    for (size_t i = 0; i < 32; i++) {
        srv_frame *f = srv_pipeline_acquire(p);
        assert_non_null(f);
        fill(f, &ss, i, false);
        srv_pipeline_submit(p, f);
    }
    closed = 0;
    srv_pipeline_close(p, closed_cb, NULL);
    assert_null(srv_pipeline_acquire(p));
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(closed, 1);
    assert_int_equal(c.published, 0);
    assert_int_equal(uv_loop_close(&loop), 0);
    srv_pipeline_free(p);
    srv_subject_set_free(set);
    free(st);
    session_free(&ss);
}

static void test_steady_state_allocates_nothing_per_frame(void **state)
{
#if !COUNT_ALLOCS
    skip();
#else
    session ss;
    session_make(&ss, 2, false);
    srv_subject_set *set = make_set(2);
    srv_pipeline_stats *st = calloc(1, sizeof *st);
    srv_pipeline_config pc = {
        .workers = 2, .ring_frames = 64, .slots = 16, .frame_timeout_ms = 10000};
    srv_pipeline *p;
    assert_int_equal(srv_pipeline_new(set, &pc, st, &p), 0);
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    capture c = {.ss = &ss, .check_poses = true};
    assert_int_equal(srv_pipeline_start(p, &loop, capture_cb, &c), 0);
    size_t before = 0;
    for (size_t i = 0; i < NFRAMES; i++) {
        if (i == 40) {
            while (c.published < 40)
                uv_run(&loop, UV_RUN_ONCE);
            before = atomic_load(&nallocs);
        }
        while (srv_pipeline_in_flight(p) == pc.slots)
            uv_run(&loop, UV_RUN_ONCE);
        srv_frame *f = srv_pipeline_acquire(p);
        assert_non_null(f);
        fill(f, &ss, i, false);
        srv_pipeline_submit(p, f);
    }
    while (c.published < NFRAMES)
        uv_run(&loop, UV_RUN_ONCE);
    assert_true(before > 0); /* the counter sees the set-up allocations */
    size_t allocs = atomic_load(&nallocs) - before;
    assert_int_equal(c.mismatches, 0);
    assert_int_equal(allocs, 0);
    srv_pipeline_close(p, closed_cb, NULL);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(uv_loop_close(&loop), 0);
    srv_pipeline_free(p);
    srv_subject_set_free(set);
    free(st);
    session_free(&ss);
#endif
}

static void test_subject_sets_reject_duplicate_names_and_free_what_they_took(void **state)
{
    solver_subject *m[2] = {load_model("A"), load_model("A")};
    srv_subject_set *set = NULL;
    assert_int_equal(srv_subject_set_new(m, 2, 1, &set), SRV_EINVAL);
    assert_null(set);
    assert_int_equal(srv_subject_set_new(m, 0, 1, &set), SRV_EINVAL);
}

/* ---- the daemon with the demo feed and a capturing output ---- */

typedef struct test_output {
    srv_output base;
    size_t skeletons, frames, closes, order_errors, cache_clears;
    uint32_t last_seq, generation;
    size_t frames_after_reload;
    srv_daemon *d;
    bool reload_requested;
} test_output;

static int cache_token;

static void to_skeleton(srv_output *o, const srv_skeleton *sk)
{
    test_output *t = (test_output *)o;
    t->skeletons++;
    t->generation = sk->generation;
}

static void to_frame(srv_output *o, const srv_pub *pub)
{
    test_output *t = (test_output *)o;
    if (pub->seq != t->last_seq + 1)
        t->order_errors++;
    if (pub->cache != &cache_token || pub->nsubjects != 1 || !pub->subjects[0].subject ||
        pub->subjects[0].subject->generation != t->generation || pub->rate != 250)
        t->order_errors++;
    t->last_seq = pub->seq;
    t->frames++;
    if (t->generation == 2)
        t->frames_after_reload++;
    if (t->frames == 20 && !t->reload_requested) {
        t->reload_requested = true;
        assert_int_equal(srv_daemon_reload(t->d), 0);
    }
    if (t->frames_after_reload == 20)
        srv_daemon_close(t->d);
}

static void to_health(srv_output *o, json_t *subs)
{
    json_array_append_new(subs, json_pack("{s:s}", "kind", "test"));
}

static void to_metrics(srv_output *o, srv_text *out)
{
    srv_text_printf(out, "bonecap_test_output 1\n");
}

static void to_close(srv_output *o, void (*done)(srv_output *o))
{
    test_output *t = (test_output *)o;
    t->closes++;
    done(o);
}

static const srv_output_ops to_ops = {
    .kind = "test",
    .skeleton = to_skeleton,
    .frame = to_frame,
    .health = to_health,
    .metrics = to_metrics,
    .close = to_close,
};

static void clear_cache(void *cache) { (*(int *)cache)++; }

static void
test_daemon_demo_feed_reaches_an_output_through_a_reload_and_closes_cleanly(void **state)
{
    srv_log_set_level(SRV_LOG_WARN);
    srv_config cfg;
    srv_config_init(&cfg);
    cfg.demo_rate = 250;
    cfg.log_level = SRV_LOG_WARN;
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    srv_daemon_opts opts = {.demo = true, .no_signals = true};
    srv_daemon *d;
    assert_int_equal(srv_daemon_new(&loop, &cfg, &opts, &d), 0);
    test_output t = {.base.ops = &to_ops, .d = d};
    assert_int_equal(srv_daemon_add_output(d, &t.base), 0);
    cache_token = 0;
    srv_daemon_set_pub_cache(d, &cache_token, clear_cache);
    assert_int_equal(srv_daemon_start(d), 0);
    assert_int_equal(t.skeletons, 1);
    assert_int_equal(srv_daemon_skeleton(d)->generation, 1);

    json_t *h = srv_health_json(d);
    assert_non_null(h);
    assert_string_equal(json_string_value(json_object_get(h, "status")), "ok");
    assert_int_equal(json_array_size(json_object_get(h, "subjects")), 1);
    assert_int_equal(json_array_size(json_object_get(h, "subscribers")), 1);
    assert_string_equal(json_string_value(json_object_get(
                            json_array_get(json_object_get(h, "sources"), 0), "kind")),
                        "demo");
    json_decref(h);

    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(t.closes, 1);
    assert_int_equal(t.skeletons, 2);
    assert_int_equal(t.generation, 2);
    assert_int_equal(t.order_errors, 0);
    assert_int_equal(t.frames_after_reload, 20);
    /* cleared once per dispatched frame; frames still in flight when the
     * output closed at shutdown are dispatched too, so the output may have
     * seen fewer */
    const srv_pipeline_stats *st = srv_daemon_stats(d);
    assert_int_equal(cache_token, (int)srv_counter_get(&st->frames_published));
    assert_true(t.frames <= srv_counter_get(&st->frames_published));
    assert_true(t.frames + 8 >= srv_counter_get(&st->frames_published));

    srv_text txt;
    srv_text_init(&txt);
    assert_int_equal(srv_metrics_text(d, &txt), 0);
    char want[96];
    snprintf(want, sizeof want, "\nbonecap_frames_published_total %llu\n",
             (unsigned long long)srv_counter_get(&st->frames_published));
    assert_non_null(strstr(txt.buf, want));
    assert_non_null(strstr(txt.buf, "bonecap_receive_to_publish_seconds_bucket{le=\"+Inf\"}"));
    assert_null(strstr(txt.buf, "bonecap_test_output")); /* closed outputs are gone */
    srv_text_fini(&txt);
    srv_daemon_free(d);
    assert_int_equal(uv_loop_close(&loop), 0);
}

/* ---- UDP ingest over loopback ---- */

typedef struct udp_capture {
    srv_output base;
    const session *ss; /* expected poses: of the float-rounded markers */
    size_t frames, mismatches, want;
    srv_daemon *d;
    uv_timer_t guard;
} udp_capture;

static void uc_skeleton(srv_output *o, const srv_skeleton *sk) {}

static void uc_frame(srv_output *o, const srv_pub *pub)
{
    udp_capture *u = (udp_capture *)o;
    size_t i = pub->frame - 1001;
    if (pub->frame != 1001 + u->frames || pub->session_id != 0x1234 || pub->rate != RATE ||
        pub->capture_ns != 1000000000ull * 5 + i || pub->nsubjects != 2)
        u->mismatches++;
    char tc[32];
    snprintf(tc, sizeof tc, "00:00:%02zu:%02zu", i / 120, i % 120);
    if (strcmp(pub->timecode, tc))
        u->mismatches++;
    for (size_t s = 0; s < 2; s++) {
        const srv_pub_subject *ps = &pub->subjects[s];
        size_t nb = ps->subject->model->nbones;
        if (!ps->solved || memcmp(ps->poses, u->ss->poses[s] + i * nb, nb * sizeof(solver_pose)))
            u->mismatches++;
    }
    if (++u->frames == u->want)
        srv_daemon_close(u->d);
}

static void uc_close(srv_output *o, void (*done)(srv_output *o))
{
    udp_capture *u = (udp_capture *)o;
    uv_close((uv_handle_t *)&u->guard, NULL);
    done(o);
}

static const srv_output_ops uc_ops = {
    .kind = "test",
    .skeleton = uc_skeleton,
    .frame = uc_frame,
    .close = uc_close,
};

static void guard_cb(uv_timer_t *t)
{
    udp_capture *u = (udp_capture *)((char *)t - offsetof(udp_capture, guard));
    srv_daemon_close(u->d);
}

static char subject_file[2][64];

static void write_subject(const solver_subject *m, size_t k)
{
    snprintf(subject_file[k], sizeof subject_file[k], "/tmp/bonecap_subj_%d_%zu.json",
             (int)getpid(), k);
    char *txt = solver_subject_dump(m);
    assert_non_null(txt);
    FILE *f = fopen(subject_file[k], "w");
    assert_non_null(f);
    fputs(txt, f);
    fclose(f);
    free(txt);
}

typedef struct sender {
    uv_udp_t udp;
    struct sockaddr_in to;
    uint32_t seq;
} sender;

static void send_msg(sender *snd, uint8_t type, const uint8_t *msg, size_t len)
{
    static uint8_t bufs[8 * PROTO_INGEST_DGRAM_MAX];
    size_t lens[8];
    int n = proto_ingest_fragment_into(type, 0x1234, snd->seq++, msg, len, 0, bufs,
                                       PROTO_INGEST_DGRAM_MAX, lens, 8);
    assert_true(n >= 1);
    for (int k = 0; k < n; k++) {
        uv_buf_t b =
            uv_buf_init((char *)bufs + (size_t)k * PROTO_INGEST_DGRAM_MAX, (unsigned)lens[k]);
        assert_int_equal(uv_udp_try_send(&snd->udp, &b, 1, (const struct sockaddr *)&snd->to),
                         (int)lens[k]);
    }
}

static void test_udp_ingest_frames_reach_an_output_solved_like_the_direct_solve(void **state)
{
    /* Reference: the markers as the wire carries them (float32), occluded
     * ones NaN, solved directly. */
    session ss;
    session_make(&ss, 2, false);
    for (size_t s = 0; s < 2; s++) {
        const solver_subject *m = ss.models[s];
        size_t nm = 3 * m->nmarkers, nb = m->nbones;
        solver *sv;
        assert_int_equal(solver_new(m, &sv), 0);
        for (size_t i = 0; i < NFRAMES; i++) {
            double *x = ss.xyz[s] + i * nm;
            for (size_t k = 0; k < nm; k++)
                if (!isnan(x[k]))
                    x[k] = (double)(float)x[k];
            for (size_t k = 0; k < nm; k += 3)
                if (isnan(x[k]) || isnan(x[k + 1]) || isnan(x[k + 2]))
                    x[k] = x[k + 1] = x[k + 2] = NAN;
            assert_int_equal(solver_solve(sv, x, (double)(1001 + i) / RATE, ss.poses[s] + i * nb,
                                          ss.gaps[s] + i * nb),
                             0);
        }
        solver_free(sv);
        write_subject(m, s);
    }

    srv_config cfg;
    srv_config_init(&cfg);
    cfg.log_level = SRV_LOG_WARN;
    int port = 30000 + (int)(getpid() % 20000);
    cfg.ingest.port = (uint16_t)port;
    cfg.slots = 512;
    cfg.ring_frames = 512;
    cfg.frame_timeout_ms = 5000;
    const char *subs[2] = {subject_file[0], subject_file[1]};
    srv_daemon_opts opts = {.no_signals = true, .nsubjects = 2, .subjects = subs};
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    srv_daemon *d;
    assert_int_equal(srv_daemon_new(&loop, &cfg, &opts, &d), 0);
    udp_capture u = {.base.ops = &uc_ops, .ss = &ss, .want = NFRAMES, .d = d};
    assert_int_equal(uv_timer_init(&loop, &u.guard), 0);
    assert_int_equal(uv_timer_start(&u.guard, guard_cb, 20000, 0), 0);
    assert_int_equal(srv_daemon_add_output(d, &u.base), 0);
    assert_int_equal(srv_daemon_start(d), 0);

    sender snd = {0};
    assert_int_equal(uv_udp_init(&loop, &snd.udp), 0);
    assert_int_equal(uv_ip4_addr("127.0.0.1", port, &snd.to), 0);

    /* Description: subject B first (order differs from the daemon's),
     * then A with a "A:" prefix on its labels and one unknown marker. */
    static proto_ingest_subject_desc sd[4];
    static proto_ingest_name names[256];
    proto_ingest_layout l;
    proto_ingest_layout_init(&l, sd, 4, names, 256);
    l.layout_id = 7;
    const size_t order[2] = {1, 0};
    for (size_t k = 0; k < 2; k++) {
        const solver_subject *m = ss.models[order[k]];
        proto_ingest_subject_desc *d0 = &sd[l.nsubjects++];
        snprintf(d0->name, sizeof d0->name, "%s", m->name);
        d0->first_marker = l.nmarkers;
        for (size_t j = 0; j < m->nmarkers; j++) {
            if (order[k] == 0)
                snprintf(names[l.nmarkers++], sizeof names[0], "A:%s", m->markers[j].name);
            else
                snprintf(names[l.nmarkers++], sizeof names[0], "%s", m->markers[j].name);
        }
        if (order[k] == 0)
            snprintf(names[l.nmarkers++], sizeof names[0], "EXTRA");
        d0->nmarkers = l.nmarkers - d0->first_marker;
    }
    static uint8_t msg[PROTO_INGEST_MSG_MAX];
    int len = proto_ingest_desc_encode(&l, msg, sizeof msg, NULL);
    assert_true(len > 0);
    send_msg(&snd, PROTO_INGEST_T_DESC, msg, (size_t)len);

    const uint8_t garbage[] = {'B', 'C', 'A', 'P', 9, 9, 9};
    uv_buf_t gb = uv_buf_init((char *)garbage, sizeof garbage);
    assert_int_equal(uv_udp_try_send(&snd.udp, &gb, 1, (const struct sockaddr *)&snd.to),
                     (int)sizeof garbage);

    static proto_ingest_subject_frame sf[4];
    static proto_ingest_marker mk[256];
    static proto_ingest_point up[4];
    proto_ingest_frame fr;
    for (size_t i = 0; i < NFRAMES; i++) {
        proto_ingest_frame_init(&fr, sf, 4, mk, 256, up, 4);
        fr.layout_id = 7;
        fr.frame_number = (uint32_t)(1001 + i);
        fr.rate = RATE;
        fr.capture_ns = 1000000000ull * 5 + i;
        for (size_t k = 0; k < 2; k++) {
            size_t s = order[k];
            const solver_subject *m = ss.models[s];
            const double *x = ss.xyz[s] + i * 3 * m->nmarkers;
            proto_ingest_subject_frame *f0 = &sf[fr.nsubjects++];
            f0->first_marker = fr.nmarkers;
            for (size_t j = 0; j < m->nmarkers; j++) {
                proto_ingest_marker *q = &mk[fr.nmarkers++];
                if (isnan(x[3 * j])) {
                    *q = (proto_ingest_marker){0, 0, 0, PROTO_MARKER_OCCLUDED};
                } else {
                    *q = (proto_ingest_marker){(float)x[3 * j], (float)x[3 * j + 1],
                                               (float)x[3 * j + 2], 0};
                }
            }
            if (s == 0)
                mk[fr.nmarkers++] = (proto_ingest_marker){1, 2, 3, 0}; /* EXTRA */
            f0->nmarkers = fr.nmarkers - f0->first_marker;
        }
        len = proto_ingest_frame_encode(&fr, msg, sizeof msg, NULL);
        assert_true(len > 0);
        send_msg(&snd, PROTO_INGEST_T_FRAME, msg, (size_t)len);
        /* Let the daemon keep up with the socket buffer. */
        if (i % 16 == 15)
            uv_run(&loop, UV_RUN_NOWAIT);
    }
    uv_close((uv_handle_t *)&snd.udp, NULL);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    assert_int_equal(u.frames, NFRAMES);
    assert_int_equal(u.mismatches, 0);
    srv_source_stats *st = srv_daemon_source_stats(d);
    assert_int_equal(srv_counter_get(&st->frames_received), NFRAMES);
    assert_int_equal(srv_counter_get(&st->malformed), 1);
    assert_int_equal(srv_counter_get(&st->no_layout), 0);
    srv_daemon_free(d);
    assert_int_equal(uv_loop_close(&loop), 0);
    unlink(subject_file[0]);
    unlink(subject_file[1]);
    session_free(&ss);
}

/* Runs the loop until the ingest socket has taken want datagrams. */
static void run_until_datagrams(uv_loop_t *loop, srv_daemon *d, uint64_t want)
{
    srv_source_stats *st = srv_daemon_source_stats(d);
    int64_t deadline = tu_mono_ms() + 10000;
    while (srv_counter_get(&st->datagrams) < want && tu_mono_ms() < deadline) {
        uv_run(loop, UV_RUN_NOWAIT);
        uv_sleep(1);
    }
    uv_run(loop, UV_RUN_NOWAIT);
    assert_int_equal(srv_counter_get(&st->datagrams), want);
}

static json_int_t ingest_health(srv_daemon *d, const char *key, size_t *nsenders)
{
    json_t *h = srv_health_json(d);
    assert_non_null(h);
    json_t *src = json_array_get(json_object_get(h, "sources"), 0);
    json_t *v = json_object_get(src, key);
    assert_true(json_is_integer(v));
    json_int_t r = json_integer_value(v);
    *nsenders = json_array_size(json_object_get(src, "senders"));
    json_decref(h);
    return r;
}

static void test_udp_ingest_new_senders_never_evict_a_streaming_one(void **state)
{
    session ss;
    session_make(&ss, 1, false);
    const solver_subject *m = ss.models[0];
    write_subject(m, 0);
    srv_config cfg;
    srv_config_init(&cfg);
    cfg.log_level = SRV_LOG_ERROR;
    int port = tu_free_port(SOCK_DGRAM);
    cfg.ingest.port = (uint16_t)port;
    const char *subs[1] = {subject_file[0]};
    srv_daemon_opts opts = {.no_signals = true, .nsubjects = 1, .subjects = subs};
    uv_loop_t loop;
    assert_int_equal(uv_loop_init(&loop), 0);
    srv_daemon *d;
    assert_int_equal(srv_daemon_new(&loop, &cfg, &opts, &d), 0);
    assert_int_equal(srv_daemon_start(d), 0);

    static proto_ingest_subject_desc sd[1];
    static proto_ingest_name names[256];
    proto_ingest_layout l;
    proto_ingest_layout_init(&l, sd, 1, names, 256);
    l.layout_id = 3;
    snprintf(sd[0].name, sizeof sd[0].name, "%s", m->name);
    for (size_t j = 0; j < m->nmarkers; j++)
        snprintf(names[l.nmarkers++], sizeof names[0], "%s", m->markers[j].name);
    sd[0].nmarkers = l.nmarkers;
    l.nsubjects = 1;
    static uint8_t desc[PROTO_INGEST_MSG_MAX], msg[PROTO_INGEST_MSG_MAX];
    int dlen = proto_ingest_desc_encode(&l, desc, sizeof desc, NULL);
    assert_true(dlen > 0 && dlen < 1000); /* one datagram */

    static proto_ingest_subject_frame sf[1];
    static proto_ingest_marker mk[256];
    static proto_ingest_point up[1];
    proto_ingest_frame fr;
    /* 5 senders: the real one, then 4 others while it streams. */
    sender snd[6];
    memset(snd, 0, sizeof snd);
    for (size_t k = 0; k < 6; k++) {
        assert_int_equal(uv_udp_init(&loop, &snd[k].udp), 0);
        assert_int_equal(uv_ip4_addr("127.0.0.1", port, &snd[k].to), 0);
    }
    uint64_t ndgrams = 0;
    send_msg(&snd[0], PROTO_INGEST_T_DESC, desc, (size_t)dlen);
    ndgrams++;
    for (size_t i = 0; i < 20; i++) {
        if (i == 10) {
            /* the others, each with a description of its own */
            for (size_t k = 1; k < 5; k++)
                send_msg(&snd[k], PROTO_INGEST_T_DESC, desc, (size_t)dlen);
            ndgrams += 4;
            run_until_datagrams(&loop, d, ndgrams);
        }
        proto_ingest_frame_init(&fr, sf, 1, mk, 256, up, 1);
        fr.layout_id = 3;
        fr.frame_number = (uint32_t)(1 + i);
        fr.rate = RATE;
        sf[0].first_marker = 0;
        for (size_t j = 0; j < m->nmarkers; j++)
            mk[fr.nmarkers++] = (proto_ingest_marker){(float)j, 1, 2, 0};
        sf[0].nmarkers = fr.nmarkers;
        fr.nsubjects = 1;
        int len = proto_ingest_frame_encode(&fr, msg, sizeof msg, NULL);
        assert_true(len > 0 && len < 1000);
        send_msg(&snd[0], PROTO_INGEST_T_FRAME, msg, (size_t)len);
        ndgrams++;
        run_until_datagrams(&loop, d, ndgrams);
    }
    srv_source_stats *st = srv_daemon_source_stats(d);
    /* the fifth address found every entry in recent use: dropped, counted;
     * the real sender kept its layout for all 20 frames */
    size_t nsenders;
    assert_int_equal(ingest_health(d, "senders_refused", &nsenders), 1);
    assert_int_equal(nsenders, 4);
    assert_int_equal(srv_counter_get(&st->frames_received), 20);
    assert_int_equal(srv_counter_get(&st->no_layout), 0);
    assert_int_equal(srv_counter_get(&srv_daemon_stats(d)->frames_in), 20);
    srv_text t;
    srv_text_init(&t);
    assert_int_equal(srv_metrics_text(d, &t), 0);
    assert_non_null(strstr(t.buf, "\nbonecap_ingest_senders_refused_total 1\n"));
    srv_text_fini(&t);

    /* Once the others have been quiet for 2 s, a new address may take the
     * entry of the one quiet the longest (not the streaming sender). */
    int64_t until = tu_mono_ms() + 2100;
    while (tu_mono_ms() < until) {
        send_msg(&snd[0], PROTO_INGEST_T_DESC, desc, (size_t)dlen);
        ndgrams++;
        run_until_datagrams(&loop, d, ndgrams);
        uv_sleep(100);
    }
    send_msg(&snd[5], PROTO_INGEST_T_DESC, desc, (size_t)dlen);
    ndgrams++;
    run_until_datagrams(&loop, d, ndgrams);
    assert_int_equal(ingest_health(d, "senders_refused", &nsenders), 1);
    assert_int_equal(nsenders, 4);
    int len = proto_ingest_frame_encode(&fr, msg, sizeof msg, NULL);
    assert_true(len > 0);
    send_msg(&snd[0], PROTO_INGEST_T_FRAME, msg, (size_t)len);
    ndgrams++;
    run_until_datagrams(&loop, d, ndgrams);
    assert_int_equal(srv_counter_get(&st->no_layout), 0);
    assert_int_equal(srv_counter_get(&st->frames_received), 21);

    for (size_t k = 0; k < 6; k++)
        uv_close((uv_handle_t *)&snd[k].udp, NULL);
    srv_daemon_close(d);
    assert_int_equal(uv_run(&loop, UV_RUN_DEFAULT), 0);
    srv_daemon_free(d);
    assert_int_equal(uv_loop_close(&loop), 0);
    unlink(subject_file[0]);
    session_free(&ss);
}

/* ---- the binary ---- */

/* build/bonecapd next to this build's tests/ (build-asan/, build-tsan/ too). */
static char bonecapd[512] = "build/bonecapd";

static void test_bonecapd_demo_reloads_on_sighup_and_exits_0_on_sigterm(void **state)
{
    if (access(bonecapd, X_OK) != 0)
        skip();
    char cfgpath[] = "/tmp/bonecapd_test_XXXXXX";
    int fd = mkstemp(cfgpath);
    assert_true(fd >= 0);
    int base = 20000 + (int)(getpid() % 20000);
    char txt[512];
    int n = snprintf(txt, sizeof txt,
                     "{\"ingest\":{\"port\":%d},\"http\":{\"port\":%d},"
                     "\"udp_out\":{\"port\":%d},\"demo\":{\"rate\":250},"
                     "\"log\":{\"level\":\"warn\"}}",
                     base, base + 1, base + 2);
    assert_int_equal(write(fd, txt, (size_t)n), n);
    close(fd);
    pid_t pid = fork();
    assert_true(pid >= 0);
    if (pid == 0) {
        execl(bonecapd, "bonecapd", "--config", cfgpath, "--demo", (char *)NULL);
        _exit(127);
    }
    usleep(400000);
    assert_int_equal(kill(pid, SIGHUP), 0);
    usleep(400000);
    assert_int_equal(kill(pid, SIGTERM), 0);
    int status;
    assert_int_equal(waitpid(pid, &status, 0), pid);
    unlink(cfgpath);
    assert_true(WIFEXITED(status));
    assert_int_equal(WEXITSTATUS(status), 0);
}

static void test_bonecapd_misuse_exits_2_and_a_bad_config_exits_1(void **state)
{
    if (access(bonecapd, X_OK) != 0)
        skip();
    static const struct {
        const char *args;
        int status;
    } runs[] = {
        {"--bogus 2>/dev/null", 2},
        {"--config 2>/dev/null", 2},
        {"--config /nonexistent 2>/dev/null", 1},
        {"--config configs/models/pig_fullbody.json 2>/dev/null", 1},
        {"--subject /nonexistent --demo 2>/dev/null", 1},
        {"--version >/dev/null", 0},
        {"--help >/dev/null", 0},
    };
    for (size_t i = 0; i < sizeof runs / sizeof runs[0]; i++) {
        char cmd[800];
        snprintf(cmd, sizeof cmd, "%s %s", bonecapd, runs[i].args);
        int st = system(cmd);
        if (!WIFEXITED(st) || WEXITSTATUS(st) != runs[i].status)
            fail_msg("%s: status %d, want exit %d", cmd, st, runs[i].status);
    }
}

int main(int argc, char **argv)
{
    const char *slash = strrchr(argv[0], '/');
    if (slash && slash - argv[0] > 6 && !strncmp(slash - 6, "/tests", 6))
        snprintf(bonecapd, sizeof bonecapd, "%.*s/bonecapd", (int)(slash - 6 - argv[0]), argv[0]);
    (void)argc;
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(
            test_two_subjects_on_two_workers_publish_every_frame_once_in_order_bit_identical),
        cmocka_unit_test(test_one_worker_serving_two_subjects_gives_the_same_bits),
        cmocka_unit_test(test_latency_histograms_use_the_monotonic_clock_across_a_realtime_step),
        cmocka_unit_test(test_absent_subjects_publish_unsolved_without_stalling_the_frame),
        cmocka_unit_test(test_tiny_rings_and_slots_drop_and_count_and_never_block),
        cmocka_unit_test(test_close_with_frames_in_flight_drops_them_and_closes_cleanly),
        cmocka_unit_test(test_steady_state_allocates_nothing_per_frame),
        cmocka_unit_test(test_subject_sets_reject_duplicate_names_and_free_what_they_took),
        cmocka_unit_test(
            test_daemon_demo_feed_reaches_an_output_through_a_reload_and_closes_cleanly),
        cmocka_unit_test(test_udp_ingest_frames_reach_an_output_solved_like_the_direct_solve),
        cmocka_unit_test(test_udp_ingest_new_senders_never_evict_a_streaming_one),
        cmocka_unit_test(test_bonecapd_demo_reloads_on_sighup_and_exits_0_on_sigterm),
        cmocka_unit_test(test_bonecapd_misuse_exits_2_and_a_bad_config_exits_1),
    };
    return cmocka_run_group_tests_name("pipeline", tests, NULL, NULL);
}
