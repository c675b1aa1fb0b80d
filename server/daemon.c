/* daemon.c - see daemon.h.
 *
 * DESIGN. The daemon owns the current subject set and the pipeline built
 * for it, the sources and the outputs. Sources submit into the current
 * pipeline; its publish callback dispatches each frame once to every
 * output, with the outputs side's encoding cache, then clears the cache.
 *
 * Reload (SIGHUP) never stalls the loop on file I/O or solver setup: the
 * config, the subject files, the new subject set and its pipeline (solvers,
 * slots, rings) are built on the libuv threadpool (uv_queue_work). Back on
 * the loop, the new pipeline is started but held, the sources are switched
 * to it (their maps recomputed), and the old one drains: its in-flight
 * frames publish as usual. When it is empty the outputs get the new
 * skeleton, the new pipeline is released (its frames publish in order) and
 * the old one is closed and freed. So no frame is dispatched across a
 * skeleton change and subscribers stay connected.
 *
 * Shutdown closes the signal handles, sources, pipelines and outputs, each
 * reporting back through a done callback; when the count reaches zero
 * nothing is left on the loop and uv_run returns.
 */
#include "server/daemon.h"

#include <assert.h>
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "server/log.h"
#include "server/pipeline.h"
#include "server/source.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

/* What a reload builds off the loop. */
typedef struct reload_job {
    uv_work_t work;
    srv_daemon *d;
    srv_config cfg;
    uint32_t generation;
    srv_subject_set *set;
    srv_pipeline *pipeline;
    int rc;
    char why[512];
} reload_job;

struct srv_daemon {
    uv_loop_t *loop;
    srv_config cfg;
    srv_daemon_opts opts;
    uint64_t start_mono;
    uint32_t generation;

    srv_subject_set *set;     /* current; owned */
    srv_pipeline *pipeline;   /* current; owned */
    srv_subject_set *old_set; /* draining during a reload; owned */
    srv_pipeline *old_pipeline;
    srv_pipeline_stats stats;
    srv_source_stats source_stats;

    srv_output *outputs;
    srv_source *sources;
    void *pub_cache;
    void (*pub_cache_clear)(void *cache);

    uv_signal_t sig[3];
    int nsig;
    reload_job *reload; /* in progress */

    bool started, closing;
    int pending_close; /* things still closing */

    uint32_t seq;                 /* frames dispatched */
    uint64_t rate_t, rate_frames; /* input rate sample */
    double input_rate;
};

const char *srv_version(void) { return "bonecapd 0.1.0"; }

/* ---- subjects ---- */

int srv_file_read(const char *path, char **buf, size_t *len, char *why, size_t why_size)
{
    FILE *f = fopen(path, "rb");
    if (!f) {
        snprintf(why, why_size, "%s: %s", path, strerror(errno));
        return SRV_EIO;
    }
    char *b = NULL;
    size_t n = 0, cap = 0;
    for (;;) {
        if (n + 4096 > cap) {
            size_t nc = cap ? cap * 2 : 65536;
            char *nb = realloc(b, nc);
            if (!nb) {
                free(b);
                fclose(f);
                snprintf(why, why_size, "%s: out of memory", path);
                return SRV_ENOMEM;
            }
            b = nb;
            cap = nc;
        }
        size_t r = fread(b + n, 1, cap - n - 1, f);
        n += r;
        if (r == 0)
            break;
    }
    bool bad = ferror(f);
    fclose(f);
    if (bad) {
        free(b);
        snprintf(why, why_size, "%s: read error", path);
        return SRV_EIO;
    }
    b[n] = 0;
    *buf = b;
    *len = n;
    return 0;
}

/* Loads the subject files of cfg (or the command line's) into a new set. */
static int load_subjects(const srv_config *cfg, const srv_daemon_opts *opts, uint32_t gen,
                         srv_subject_set **out, char *why, size_t why_size)
{
    size_t n = opts->nsubjects ? opts->nsubjects : cfg->nsubjects;
    solver_subject *models[SRV_SUBJECTS_MAX] = {0};
    if (n == 0 || n > SRV_SUBJECTS_MAX) {
        snprintf(why, why_size, "%zu subjects (1 to %d)", n, SRV_SUBJECTS_MAX);
        return SRV_EINVAL;
    }
    for (size_t i = 0; i < n; i++) {
        const char *path = opts->nsubjects ? opts->subjects[i] : cfg->subjects[i];
        char *buf;
        size_t len;
        int rc = srv_file_read(path, &buf, &len, why, why_size);
        if (rc) {
            for (size_t k = 0; k < i; k++)
                solver_subject_free(models[k]);
            return SRV_ESUBJECT;
        }
        solver_error err;
        rc = solver_subject_parse(buf, len, path, &models[i], &err);
        free(buf);
        if (rc) {
            snprintf(why, why_size, "%s:%d:%d: %s: %s", path, err.line, err.column, err.path,
                     err.msg);
            for (size_t k = 0; k < i; k++)
                solver_subject_free(models[k]);
            return SRV_ESUBJECT;
        }
    }
    int rc = srv_subject_set_new(models, n, gen, out);
    if (rc) {
        snprintf(why, why_size, "%s",
                 rc == SRV_EINVAL ? "two subjects share a name" : "out of memory");
        return SRV_ESUBJECT;
    }
    return 0;
}

static void pipeline_config(const srv_config *cfg, size_t nsubjects, srv_pipeline_config *pc)
{
    size_t w = cfg->workers;
    if (w == 0) {
        long n = sysconf(_SC_NPROCESSORS_ONLN);
        w = n > 0 ? (size_t)n : 1;
    }
    pc->workers = w < nsubjects ? w : nsubjects;
    pc->ring_frames = cfg->ring_frames;
    pc->slots = cfg->slots;
    pc->frame_timeout_ms = cfg->frame_timeout_ms;
}

/* ---- publishing ---- */

static void publish_cb(const srv_pub *pub, void *arg)
{
    srv_daemon *d = arg;
    srv_pub p = *pub;
    p.cache = d->pub_cache;
    p.seq = ++d->seq; /* continuous across reloads (each pipeline counts its own) */
    for (srv_output *o = d->outputs; o; o = o->next)
        o->ops->frame(o, &p);
    if (d->pub_cache_clear)
        d->pub_cache_clear(d->pub_cache);
}

static void send_skeleton(srv_daemon *d)
{
    for (srv_output *o = d->outputs; o; o = o->next)
        o->ops->skeleton(o, &d->set->skeleton);
}

/* ---- construction ---- */

static void pipeline_done(srv_pipeline *p, void *arg);

int srv_daemon_new(uv_loop_t *loop, const srv_config *cfg, const srv_daemon_opts *opts,
                   srv_daemon **out)
{
    srv_daemon *d = calloc(1, sizeof *d);
    if (!d)
        return SRV_ENOMEM;
    d->loop = loop;
    d->cfg = *cfg;
    if (opts)
        d->opts = *opts;
    d->start_mono = srv_mono_ns();
    d->generation = 1;
    char why[512];
    int rc = load_subjects(&d->cfg, &d->opts, d->generation, &d->set, why, sizeof why);
    if (rc) {
        srv_log_error("daemon", "subjects: %s", why);
        free(d);
        return rc;
    }
    srv_pipeline_config pc;
    pipeline_config(&d->cfg, d->set->nsubjects, &pc);
    rc = srv_pipeline_new(d->set, &pc, &d->stats, &d->pipeline);
    if (rc) {
        srv_log_error("daemon", "pipeline: %s",
                      rc == SRV_ENOMEM ? "out of memory" : "invalid configuration");
        srv_subject_set_free(d->set);
        free(d);
        return rc;
    }
    rc = srv_pipeline_start(d->pipeline, loop, publish_cb, d);
    if (rc) {
        srv_log_error("daemon", "pipeline start: %s", uv_strerror(rc));
        /* Close what started; its close callbacks run on the next turns. */
        d->closing = true;
        d->pending_close = 1;
        srv_pipeline_close(d->pipeline, pipeline_done, d);
        while (d->pending_close)
            uv_run(loop, UV_RUN_NOWAIT);
        srv_daemon_free(d);
        return SRV_EUV;
    }
    for (size_t i = 0; i < d->set->nsubjects; i++)
        srv_log_info("daemon", "subject %s: %zu bones, %zu markers", d->set->views[i].name,
                     d->set->models[i]->nbones, d->set->models[i]->nmarkers);
    srv_log_info("daemon", "%zu solver worker(s), %zu slots, rings of %zu", pc.workers, pc.slots,
                 pc.ring_frames);
    *out = d;
    return 0;
}

int srv_daemon_add_output(srv_daemon *d, srv_output *o)
{
    if (!o || !o->ops || !o->ops->skeleton || !o->ops->frame || !o->ops->close)
        return SRV_EINVAL;
    /* Appended, so outputs see frames in the order they were added. */
    o->next = NULL;
    o->daemon = d;
    srv_output **pp = &d->outputs;
    while (*pp)
        pp = &(*pp)->next;
    *pp = o;
    if (d->started)
        o->ops->skeleton(o, &d->set->skeleton);
    return 0;
}

void srv_daemon_set_pub_cache(srv_daemon *d, void *cache, void (*clear)(void *cache))
{
    d->pub_cache = cache;
    d->pub_cache_clear = clear;
}

static void add_source(srv_daemon *d, srv_source *s)
{
    s->next = d->sources;
    d->sources = s;
}

static void signal_cb(uv_signal_t *h, int signum)
{
    srv_daemon *d = h->data;
    if (signum == SIGHUP) {
        srv_log_info("daemon", "SIGHUP: reloading");
        srv_daemon_reload(d);
    } else {
        srv_log_info("daemon", "%s: shutting down", signum == SIGTERM ? "SIGTERM" : "SIGINT");
        srv_daemon_close(d);
    }
}

int srv_daemon_start(srv_daemon *d)
{
    int rc;
    srv_source *s = NULL;
    rc = d->opts.demo ? srv_source_demo_new(d, &s) : srv_source_udp_new(d, &s);
    if (rc)
        return rc;
    add_source(d, s);
    s->ops->skeleton(s, &d->set->skeleton);
    if ((rc = s->ops->start(s))) {
        srv_log_error("daemon", "%s source: %s", s->ops->kind,
                      rc < 0 && rc > -1000 ? uv_strerror(rc) : srv_strerror(rc));
        return rc;
    }
    d->started = true;
    send_skeleton(d);
    if (!d->opts.no_signals) {
        static const int sigs[3] = {SIGTERM, SIGINT, SIGHUP};
        for (int i = 0; i < 3; i++) {
            if ((rc = uv_signal_init(d->loop, &d->sig[i])))
                return rc;
            d->nsig++;
            d->sig[i].data = d;
            if ((rc = uv_signal_start(&d->sig[i], signal_cb, sigs[i])))
                return rc;
        }
    }
    return 0;
}

/* ---- closing ---- */

static void close_one(srv_daemon *d)
{
    assert(d->pending_close > 0);
    d->pending_close--;
    if (d->pending_close == 0 && d->closing)
        srv_log_info("daemon", "closed");
}

static void source_done(srv_source *s) { close_one(s->daemon); }

static void output_done(srv_output *o) { close_one(o->daemon); }

static void pipeline_done(srv_pipeline *p, void *arg)
{
    srv_daemon *d = arg;
    if (p == d->pipeline) {
        srv_pipeline_free(p);
        d->pipeline = NULL;
    } else if (p == d->old_pipeline) {
        srv_pipeline_free(p);
        d->old_pipeline = NULL;
        srv_subject_set_free(d->old_set);
        d->old_set = NULL;
    }
    close_one(d);
}

static void sig_close_cb(uv_handle_t *h) { close_one(h->data); }

void srv_daemon_close(srv_daemon *d)
{
    if (d->closing)
        return;
    d->closing = true;
    for (int i = 0; i < d->nsig; i++) {
        d->pending_close++;
        uv_close((uv_handle_t *)&d->sig[i], sig_close_cb);
    }
    d->nsig = 0;
    srv_source *s = d->sources;
    d->sources = NULL;
    while (s) {
        srv_source *next = s->next;
        d->pending_close++;
        s->ops->close(s, source_done);
        s = next;
    }
    if (d->old_pipeline) {
        d->pending_close++;
        srv_pipeline_close(d->old_pipeline, pipeline_done, d);
    }
    if (d->pipeline) {
        d->pending_close++;
        srv_pipeline_close(d->pipeline, pipeline_done, d);
    }
    srv_output *o = d->outputs;
    d->outputs = NULL;
    while (o) {
        srv_output *next = o->next;
        d->pending_close++;
        o->ops->close(o, output_done);
        o = next;
    }
    if (d->reload)
        uv_cancel((uv_req_t *)&d->reload->work);
}

void srv_daemon_free(srv_daemon *d)
{
    if (!d)
        return;
    assert(d->pending_close == 0 && !d->reload);
    srv_pipeline_free(d->pipeline);
    srv_pipeline_free(d->old_pipeline);
    srv_subject_set_free(d->set);
    srv_subject_set_free(d->old_set);
    free(d);
}

/* ---- reload ---- */

static void reload_work_cb(uv_work_t *w)
{
    reload_job *j = container_of(w, reload_job, work);
    srv_daemon *d = j->d;
    if (d->opts.config_path) {
        srv_config_error err;
        srv_config_init(&j->cfg);
        j->rc = srv_config_load(d->opts.config_path, &j->cfg, &err);
        if (j->rc) {
            srv_config_error_format(&err, j->why, sizeof j->why);
            return;
        }
    }
    j->rc = load_subjects(&j->cfg, &d->opts, j->generation, &j->set, j->why, sizeof j->why);
    if (j->rc)
        return;
    srv_pipeline_config pc;
    pipeline_config(&j->cfg, j->set->nsubjects, &pc);
    j->rc = srv_pipeline_new(j->set, &pc, &d->stats, &j->pipeline);
    if (j->rc)
        snprintf(j->why, sizeof j->why, "pipeline: %s", srv_strerror(j->rc));
}

static void old_drained_cb(srv_pipeline *old, void *arg)
{
    srv_daemon *d = arg;
    (void)old;
    send_skeleton(d);
    for (srv_output *o = d->outputs; o; o = o->next)
        if (o->ops->reconfig)
            o->ops->reconfig(o, &d->cfg);
    srv_pipeline_hold(d->pipeline, false);
    d->pending_close++; /* the old pipeline's close is waited for like any other */
    srv_pipeline_close(d->old_pipeline, pipeline_done, d);
    srv_log_info("daemon", "reloaded: skeleton generation %u, %zu subject(s)", d->generation,
                 d->set->nsubjects);
}

static void reload_after_cb(uv_work_t *w, int status)
{
    reload_job *j = container_of(w, reload_job, work);
    srv_daemon *d = j->d;
    d->reload = NULL;
    if (status || d->closing || j->rc) {
        if (j->rc && !d->closing)
            srv_log_error("daemon", "reload failed, keeping the running configuration: %s", j->why);
        srv_pipeline_free(j->pipeline);
        srv_subject_set_free(j->set);
        free(j);
        return;
    }
    int rc = srv_pipeline_start(j->pipeline, d->loop, publish_cb, d);
    if (rc) {
        srv_log_error("daemon", "reload: pipeline start: %s", uv_strerror(rc));
        /* Close it like any pipeline, then free it in pipeline_done. */
        d->old_pipeline = j->pipeline;
        d->old_set = j->set;
        d->pending_close++;
        srv_pipeline_close(j->pipeline, pipeline_done, d);
        free(j);
        return;
    }
    const srv_config *nc = &j->cfg;
    if (memcmp(&nc->ingest, &d->cfg.ingest, sizeof nc->ingest) ||
        memcmp(&nc->http, &d->cfg.http, sizeof nc->http) ||
        memcmp(&nc->udp_subscribe, &d->cfg.udp_subscribe, sizeof nc->udp_subscribe))
        srv_log_warn("daemon", "listening addresses changed: they apply after a restart");
    /* Keep the addresses the handles are bound to. */
    srv_config keep = d->cfg;
    d->cfg = *nc;
    d->cfg.ingest = keep.ingest;
    d->cfg.http = keep.http;
    d->cfg.udp_subscribe = keep.udp_subscribe;
    srv_log_set_level(d->cfg.log_level);

    srv_pipeline_hold(j->pipeline, true);
    d->old_pipeline = d->pipeline;
    d->old_set = d->set;
    d->pipeline = j->pipeline;
    d->set = j->set;
    d->generation = j->generation;
    free(j);
    for (srv_source *s = d->sources; s; s = s->next)
        s->ops->skeleton(s, &d->set->skeleton);
    srv_pipeline_drain(d->old_pipeline, old_drained_cb, d);
}

int srv_daemon_reload(srv_daemon *d)
{
    if (d->closing)
        return SRV_EINVAL;
    if (d->reload || d->old_pipeline) {
        srv_log_warn("daemon", "reload already in progress");
        return SRV_EINVAL;
    }
    reload_job *j = calloc(1, sizeof *j);
    if (!j)
        return SRV_ENOMEM;
    j->d = d;
    j->cfg = d->cfg;
    j->generation = d->generation + 1;
    int rc = uv_queue_work(d->loop, &j->work, reload_work_cb, reload_after_cb);
    if (rc) {
        free(j);
        return rc;
    }
    d->reload = j;
    return 0;
}

/* ---- sources' services ---- */

srv_frame *srv_daemon_frame_acquire(srv_daemon *d)
{
    if (d->closing || !d->pipeline)
        return NULL;
    return srv_pipeline_acquire(d->pipeline);
}

void srv_daemon_frame_submit(srv_daemon *d, srv_frame *f) { srv_pipeline_submit(d->pipeline, f); }

void srv_daemon_frame_release(srv_daemon *d, srv_frame *f) { srv_pipeline_release(d->pipeline, f); }

srv_source_stats *srv_daemon_source_stats(srv_daemon *d) { return &d->source_stats; }

/* ---- accessors ---- */

const srv_skeleton *srv_daemon_skeleton(const srv_daemon *d) { return &d->set->skeleton; }

const srv_config *srv_daemon_config(const srv_daemon *d) { return &d->cfg; }

uv_loop_t *srv_daemon_loop(const srv_daemon *d) { return d->loop; }

bool srv_daemon_closing(const srv_daemon *d) { return d->closing; }

const srv_pipeline_stats *srv_daemon_stats(const srv_daemon *d) { return &d->stats; }

/* ---- health and metrics ---- */

static double input_rate(srv_daemon *d)
{
    uint64_t now = srv_mono_ns();
    uint64_t n = srv_counter_get(&d->source_stats.frames_received);
    if (!d->rate_t) {
        d->rate_t = d->start_mono;
        d->rate_frames = 0;
    }
    if (now - d->rate_t >= 1000000000u) {
        d->input_rate = (double)(n - d->rate_frames) / ((double)(now - d->rate_t) / 1e9);
        d->rate_t = now;
        d->rate_frames = n;
    }
    return d->input_rate;
}

#define JSET(o, k, v) json_object_set_new((o), (k), (v))
#define CNT(c) json_integer((json_int_t)srv_counter_get(&(c)))

json_t *srv_health_json(srv_daemon *d)
{
    json_t *h = json_object();
    if (!h)
        return NULL;
    JSET(h, "status", json_string(d->closing ? "closing" : "ok"));
    JSET(h, "version", json_string(srv_version()));
    JSET(h, "uptime_s", json_real((double)(srv_mono_ns() - d->start_mono) / 1e9));
    JSET(h, "input_rate_hz", json_real(input_rate(d)));
    JSET(h, "generation", json_integer(d->generation));
    json_t *fr = json_object();
    JSET(fr, "received", CNT(d->source_stats.frames_received));
    JSET(fr, "solved", CNT(d->stats.frames_solved));
    JSET(fr, "incomplete", CNT(d->stats.frames_incomplete));
    JSET(fr, "published", CNT(d->stats.frames_published));
    /* frames that never left (no free slot) apart from subject solves
     * skipped on a full work ring (the frame went out, that subject unsolved) */
    JSET(fr, "dropped", CNT(d->stats.frames_dropped));
    JSET(fr, "subject_solves_dropped", CNT(d->stats.jobs_dropped));
    JSET(fr, "malformed", CNT(d->source_stats.malformed));
    JSET(fr, "in_flight",
         json_integer(d->pipeline ? (json_int_t)srv_pipeline_in_flight(d->pipeline) : 0));
    JSET(h, "frames", fr);
    json_t *lat = json_object();
    JSET(lat, "receive_to_publish_p50_us",
         json_real(srv_hist_quantile_us(&d->stats.recv_to_publish, 0.5)));
    JSET(lat, "receive_to_publish_p99_us",
         json_real(srv_hist_quantile_us(&d->stats.recv_to_publish, 0.99)));
    JSET(h, "latency", lat);
    json_t *subs = json_array();
    for (size_t i = 0; i < d->set->nsubjects; i++) {
        const solver_subject *m = d->set->models[i];
        json_t *s = json_object();
        JSET(s, "name", json_string(m->name));
        JSET(s, "bones", json_integer((json_int_t)m->nbones));
        JSET(s, "markers", json_integer((json_int_t)m->nmarkers));
        JSET(s, "generation", json_integer(d->set->views[i].generation));
        json_array_append_new(subs, s);
    }
    JSET(h, "subjects", subs);
    json_t *srcs = json_array();
    for (srv_source *s = d->sources; s; s = s->next) {
        json_t *o = json_object();
        JSET(o, "kind", json_string(s->ops->kind));
        if (s->ops->health)
            s->ops->health(s, o);
        json_array_append_new(srcs, o);
    }
    JSET(h, "sources", srcs);
    json_t *out = json_array();
    for (srv_output *o = d->outputs; o; o = o->next)
        if (o->ops->health)
            o->ops->health(o, out);
    JSET(h, "subscribers", out);
    return h;
}

int srv_metrics_text(srv_daemon *d, srv_text *out)
{
    const srv_pipeline_stats *st = &d->stats;
    const srv_source_stats *ss = &d->source_stats;
    srv_counter_write(&ss->datagrams, "bonecap_datagrams_received_total",
                      "UDP datagrams received on the ingest port", out);
    srv_counter_write(&ss->frames_received, "bonecap_frames_received_total",
                      "Complete marker frames received from sources", out);
    srv_counter_write(&ss->malformed, "bonecap_frames_malformed_total",
                      "Datagrams or messages rejected by the decoder", out);
    srv_counter_write(&ss->no_layout, "bonecap_frames_no_layout_total",
                      "Frames dropped for want of a matching description", out);
    srv_counter_write(&ss->no_buffer, "bonecap_receive_no_buffer_total",
                      "Receive attempts with the buffer pool empty", out);
    srv_counter_write(&st->frames_in, "bonecap_frames_submitted_total",
                      "Frames submitted to the solve pipeline", out);
    srv_counter_write(&st->frames_solved, "bonecap_frames_solved_total",
                      "Frames published with every present subject solved", out);
    srv_counter_write(&st->frames_incomplete, "bonecap_frames_incomplete_total",
                      "Frames published with a present subject unsolved", out);
    srv_counter_write(&st->frames_timeout, "bonecap_frames_timeout_total",
                      "Frames published at the frame timeout", out);
    srv_counter_write(&st->frames_published, "bonecap_frames_published_total",
                      "Frames dispatched to the outputs", out);
    srv_counter_write(&st->frames_dropped, "bonecap_frames_dropped_total",
                      "Frames dropped because every slot was in flight", out);
    srv_counter_write(&st->jobs_dropped, "bonecap_subject_frames_dropped_total",
                      "Subject solves dropped because a work ring was full", out);
    srv_counter_write(&st->subjects_solved, "bonecap_subject_frames_solved_total",
                      "Subject solves completed", out);
    srv_counter_write(&st->solve_errors, "bonecap_solve_errors_total",
                      "Subject solves that returned an error", out);
    srv_hist_write(&st->solve, "bonecap_solve_seconds", "One subject's solve on its worker", out);
    srv_hist_write(&st->recv_to_solved, "bonecap_receive_to_solved_seconds",
                   "Frame received to its last subject solved (on the loop)", out);
    srv_hist_write(&st->solved_to_publish, "bonecap_solved_to_publish_seconds",
                   "Last subject solved to dispatch start", out);
    srv_hist_write(&st->recv_to_publish, "bonecap_receive_to_publish_seconds",
                   "Frame received to dispatch start", out);
    srv_hist_write(&st->dispatch, "bonecap_dispatch_seconds",
                   "Dispatch of one frame to every output", out);
    srv_text_printf(out,
                    "# HELP bonecap_uptime_seconds Seconds since start\n"
                    "# TYPE bonecap_uptime_seconds gauge\nbonecap_uptime_seconds %.3f\n",
                    (double)(srv_mono_ns() - d->start_mono) / 1e9);
    for (srv_source *s = d->sources; s; s = s->next)
        if (s->ops->metrics)
            s->ops->metrics(s, out);
    for (srv_output *o = d->outputs; o; o = o->next)
        if (o->ops->metrics)
            o->ops->metrics(o, out);
    return out->err;
}
