/* source_demo.c - the --demo feed: a synthetic session (solver_synth) of
 * every served subject, paced by a uv_timer to absolute deadlines at the
 * configured rate and submitted into the same pipeline as decoded frames.
 * uv timers have millisecond resolution, so each tick emits every frame
 * whose deadline has passed (at most DEMO_BURST; beyond that the feed skips
 * ahead rather than bursting) and re-arms for the next deadline. */
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "protocol/stream.h"
#include "server/log.h"
#include "server/source.h"
#include "solver/synth.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))
#define DEMO_BURST 8

typedef struct demo_source {
    srv_source base;
    uv_timer_t timer;
    bool timer_init;
    const srv_skeleton *sk;
    size_t nsynth;
    solver_synth **synth; /* [nsynth], owned */
    double **scratch;     /* [nsynth] markers for frames with no slot */
    double rate;
    uint64_t session;
    uint64_t t0;   /* monotonic ns of frame 0's deadline */
    uint64_t next; /* index of the next frame */
    uint64_t skipped;
    void (*done)(srv_source *s);
} demo_source;

static void demo_free_synth(demo_source *ds)
{
    for (size_t i = 0; i < ds->nsynth; i++) {
        solver_synth_free(ds->synth[i]);
        free(ds->scratch[i]);
    }
    free(ds->synth);
    free(ds->scratch);
    ds->synth = NULL;
    ds->scratch = NULL;
    ds->nsynth = 0;
}

static void demo_skeleton(srv_source *s, const srv_skeleton *sk)
{
    demo_source *ds = (demo_source *)s;
    const srv_config *cfg = srv_daemon_config(s->daemon);
    demo_free_synth(ds);
    ds->sk = sk;
    ds->rate = cfg->demo_rate;
    ds->synth = calloc(sk->nsubjects, sizeof *ds->synth);
    ds->scratch = calloc(sk->nsubjects, sizeof *ds->scratch);
    if (!ds->synth || !ds->scratch) {
        srv_log_error("demo", "out of memory building the synthetic session");
        return;
    }
    for (size_t i = 0; i < sk->nsubjects; i++) {
        solver_synth_config sc;
        solver_synth_config_init(&sc);
        solver_synth_motion_parse(cfg->demo_motion, &sc.motion);
        sc.rate = cfg->demo_rate;
        sc.noise_mm = cfg->demo_noise_mm;
        sc.occlude = cfg->demo_occlude;
        sc.skid_mm = 5;
        sc.seed = 1 + i;
        const solver_subject *m = sk->subjects[i].model;
        ds->scratch[i] = malloc((m->nmarkers ? m->nmarkers : 1) * 3 * sizeof(double));
        if (!ds->scratch[i] || solver_synth_new(m, &sc, &ds->synth[i])) {
            free(ds->scratch[i]);
            srv_log_error("demo", "cannot synthesise subject %s", m->name);
            break;
        }
        ds->nsynth = i + 1;
    }
    /* Keep the clock and frame numbering across reloads; the generators
     * start over at their frame 0. */
}

static void emit(demo_source *ds)
{
    srv_daemon *d = ds->base.daemon;
    srv_frame *f = srv_daemon_frame_acquire(d);
    uint64_t now = srv_now_ns();
    for (size_t i = 0; i < ds->nsynth; i++) {
        double *xyz = f ? srv_frame_markers(f, i) : ds->scratch[i];
        solver_synth_next(ds->synth[i], xyz, NULL);
        if (f)
            srv_frame_set_present(f, i, true);
    }
    srv_counter_add(&srv_daemon_source_stats(d)->frames_received, 1);
    ds->next++;
    if (!f)
        return;
    srv_frame_hdr *h = srv_frame_header(f);
    h->session_id = ds->session;
    h->frame = (uint32_t)ds->next; /* 1-based, as bonecap synth numbers frames */
    h->rate = ds->rate;
    h->tc_std = SRV_TC_NONE;
    proto_timecode((long)h->frame, 1, ds->rate, h->timecode);
    h->capture_ns = now;
    h->recv_ns = now;
    h->recv_mono = srv_mono_ns();
    srv_daemon_frame_submit(d, f);
}

static void demo_timer_cb(uv_timer_t *t)
{
    demo_source *ds = container_of(t, demo_source, timer);
    if (srv_daemon_closing(ds->base.daemon))
        return;
    double period_ns = 1e9 / ds->rate;
    uint64_t now = srv_mono_ns();
    int n = 0;
    while (ds->t0 + (uint64_t)((double)ds->next * period_ns) <= now) {
        if (n++ == DEMO_BURST) {
            /* Far behind (a stall): restart the clock from now. */
            ds->skipped++;
            ds->t0 = now - (uint64_t)((double)ds->next * period_ns);
            break;
        }
        emit(ds);
    }
    uint64_t due = ds->t0 + (uint64_t)((double)ds->next * period_ns);
    now = srv_mono_ns();
    uint64_t ms = due > now ? (due - now + 999999) / 1000000 : 0;
    uv_timer_start(&ds->timer, demo_timer_cb, ms, 0);
}

static int demo_start(srv_source *s)
{
    demo_source *ds = (demo_source *)s;
    int rc = uv_timer_init(srv_daemon_loop(s->daemon), &ds->timer);
    if (rc)
        return rc;
    ds->timer_init = true;
    ds->t0 = srv_mono_ns();
    ds->session = (srv_now_ns() ^ ((uint64_t)getpid() << 32)) | 1;
    srv_log_info("demo", "synthetic %s of %zu subject(s) at %g Hz",
                 srv_daemon_config(s->daemon)->demo_motion, ds->nsynth, ds->rate);
    return uv_timer_start(&ds->timer, demo_timer_cb, 0, 0);
}

static void demo_health(srv_source *s, json_t *obj)
{
    demo_source *ds = (demo_source *)s;
    json_object_set_new(obj, "kind", json_string("demo"));
    json_object_set_new(obj, "state", json_string(ds->timer_init ? "running" : "stopped"));
    json_object_set_new(obj, "rate_hz", json_real(ds->rate));
    json_object_set_new(obj, "frames", json_integer((json_int_t)ds->next));
    json_object_set_new(obj, "stalls", json_integer((json_int_t)ds->skipped));
}

static void demo_close_cb(uv_handle_t *h)
{
    demo_source *ds = container_of((uv_timer_t *)h, demo_source, timer);
    void (*done)(srv_source *) = ds->done;
    demo_free_synth(ds);
    done(&ds->base);
    free(ds);
}

static void demo_close(srv_source *s, void (*done)(srv_source *s))
{
    demo_source *ds = (demo_source *)s;
    ds->done = done;
    if (ds->timer_init) {
        uv_close((uv_handle_t *)&ds->timer, demo_close_cb);
        return;
    }
    demo_free_synth(ds);
    done(s);
    free(ds);
}

static const srv_source_ops demo_ops = {
    .kind = "demo",
    .start = demo_start,
    .skeleton = demo_skeleton,
    .health = demo_health,
    .metrics = NULL,
    .close = demo_close,
};

int srv_source_demo_new(srv_daemon *d, srv_source **out)
{
    demo_source *ds = calloc(1, sizeof *ds);
    if (!ds)
        return SRV_ENOMEM;
    ds->base.ops = &demo_ops;
    ds->base.daemon = d;
    ds->rate = srv_daemon_config(d)->demo_rate;
    *out = &ds->base;
    return 0;
}
