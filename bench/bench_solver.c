/* bench_solver.c - per-frame cost of solver_solve() on the full-body model.
 *
 * Inputs (each solved for at least BENCH_MIN_FRAMES frames, single core):
 *   real        the Movement_trial.c3d recording of the shared data
 *               (BONECAP_DATA, default ../shared/data), its markers mapped by
 *               name onto the subject; skipped with a message when absent;
 *   synth_walk  a synthetic walk (solver/synth.h) with 0.5 mm noise;
 *   synth_hard  the same walk with 5 mm skid and 5 % occlusion in runs,
 *               which exercises the anchored and predicted paths;
 *   synth_skid  the walk with 12 mm skid and 5 % occlusion, solved by a
 *               copy of the subject with skin-skid laws fitted on a
 *               synthetic range of motion of the same skin, with and
 *               without the laws (solver_opts.skid).
 * The subject is BONECAP_MODEL or configs/models/pig_fullbody.json. Every
 * input runs in the local and in the global mode (solver_opts.mode).
 *
 * Each solver_solve() call is timed with clock_gettime(CLOCK_MONOTONIC).
 * Heap allocations are counted by interposing malloc, calloc, realloc,
 * free, posix_memalign, aligned_alloc and memalign in this binary (they
 * forward to glibc's __libc_* entry points) and counting only while a flag
 * is raised around each solver_solve() call: the figure must be 0.
 *
 * Prints a table, then one "BENCH name value unit" line per figure.
 */
#define BENCH_PROG "bench_solver"
#define SYNTH_SEED 2024
#define SKID_MM 12.0

#include "bench/solver_bench.h"
#include "solver/skid.h"

typedef struct bench_result {
    size_t frames;
    double median_us, p99_us, max_us, mean_us;
    double allocs_per_frame;
    size_t allocs, frees;
    double tracked_frac;    /* tracked bone-frames / bone-frames */
    double rms_deg, rms_mm; /* worst per-bone RMS vs truth (NaN without truth) */
} bench_result;

/* A fresh copy of the model at path with skin-skid laws fitted
 * (solver_skid_fit) on the truth poses and markers of a 20 s
 * range-of-motion session with skid_mm skid and the synthetic walk's seed
 * (the same skin). NULL (why says it) on failure. */
static solver_subject *with_skid_laws(const char *path, double skid_mm, char *why, size_t whysize)
{
    solver_subject *s = load_subject(path);
    if (!s) {
        snprintf(why, whysize, "cannot load %s", path);
        return NULL;
    }
    solver_synth_config c;
    solver_synth_config_init(&c);
    c.motion = SOLVER_SYNTH_ROM;
    c.rate = 50;
    c.noise_mm = 0.5;
    c.skid_mm = skid_mm;
    c.seed = SYNTH_SEED;
    size_t n = 1000, nm = s->nmarkers, nb = s->nbones;
    solver_synth *sy = NULL;
    double *xyz = malloc(n * nm * 3 * sizeof *xyz);
    solver_pose *truth = malloc(n * nb * sizeof *truth);
    solver_skid *k = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = -1;
    if (!xyz || !truth || solver_synth_new(s, &c, &sy) != 0) {
        snprintf(why, whysize, "no memory for the fit session");
        goto done;
    }
    for (size_t f = 0; f < n; f++)
        solver_synth_next(sy, xyz + f * nm * 3, truth + f * nb);
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    if (solver_skid_fit(s, n, truth, xyz, &cfg, NULL, &err) != 0 ||
        solver_skid_new(s, &k, &err) != 0) {
        snprintf(why, whysize, "skid fit: %.80s: %.100s", err.path, err.msg);
        goto done;
    }
    snprintf(why, whysize,
             "generic model with skid laws for %zu markers, fitted on a %zu-frame synthetic "
             "range of motion with %.0f mm skid (same skin)",
             solver_skid_count(k), n, skid_mm);
    rc = 0;
done:
    solver_skid_free(k);
    solver_synth_free(sy);
    free(truth);
    free(xyz);
    if (rc != 0) {
        solver_subject_free(s);
        return NULL;
    }
    return s;
}

typedef struct bench_case {
    size_t in;      /* input index */
    solver_opts o;  /* mode and skid */
    char label[24]; /* BENCH name suffix: "", "_global", "_laws", "_global_static", ... */
    bench_result r;
} bench_case;

/* ---------------------------------------------------------------- run --- */

static int run(const bench_input *in, const solver_opts *o, bench_result *r)
{
    const solver_subject *s = in->subj;
    size_t nm = s->nmarkers, nb = s->nbones;
    size_t reps = (BENCH_MIN_FRAMES + in->nframes - 1) / in->nframes;
    size_t total = reps * in->nframes;
    solver *sv = NULL;
    if (solver_new_opts(s, o, &sv) != 0)
        return -1;
    double *dt = malloc(total * sizeof *dt);
    solver_pose *poses = malloc(nb * sizeof *poses);
    double *gaps = malloc(nb * sizeof *gaps);
    double *sq_ang = calloc(nb, sizeof *sq_ang), *sq_pos = calloc(nb, sizeof *sq_pos);
    int rc = -1;
    if (!dt || !poses || !gaps || !sq_ang || !sq_pos)
        goto done;

    atomic_store(&n_allocs, 0);
    atomic_store(&n_frees, 0);
    /* warm-up (caches, branch predictors); its allocations count too */
    for (size_t f = 0; f < BENCH_WARMUP && f < in->nframes; f++) {
        atomic_store_explicit(&counting, true, memory_order_relaxed);
        solver_solve(sv, in->xyz + f * nm * 3, (double)f / in->rate, poses, gaps);
        atomic_store_explicit(&counting, false, memory_order_relaxed);
    }

    size_t k = 0, tracked = 0;
    for (size_t rep = 0; rep < reps; rep++) {
        solver_reset(sv);
        for (size_t f = 0; f < in->nframes; f++) {
            const double *xyz = in->xyz + f * nm * 3;
            double ts = (double)f / in->rate;
            atomic_store_explicit(&counting, true, memory_order_relaxed);
            double t0 = now_ns();
            solver_solve(sv, xyz, ts, poses, gaps);
            double t1 = now_ns();
            atomic_store_explicit(&counting, false, memory_order_relaxed);
            dt[k++] = (t1 - t0) * 1e-3;
            for (size_t b = 0; b < nb; b++)
                tracked += poses[b].state == SOLVER_TRACKED;
            if (rep == 0 && in->truth) {
                const solver_pose *tr = in->truth + f * nb;
                for (size_t b = 0; b < nb; b++) {
                    double a = vm_quat_angle_between(poses[b].q, tr[b].q) * 180 / M_PI;
                    double d = vm_dist(poses[b].p, tr[b].p);
                    sq_ang[b] += a * a;
                    sq_pos[b] += d * d;
                }
            }
        }
    }
    r->frames = total;
    r->allocs = atomic_load(&n_allocs);
    r->frees = atomic_load(&n_frees);
    r->allocs_per_frame = (double)r->allocs / (double)(total + BENCH_WARMUP);
    r->tracked_frac = (double)tracked / (double)(total * nb);
    double sum = 0;
    for (size_t i = 0; i < total; i++)
        sum += dt[i];
    r->mean_us = sum / (double)total;
    qsort(dt, total, sizeof *dt, cmp_double);
    r->median_us = total % 2 ? dt[total / 2] : 0.5 * (dt[total / 2 - 1] + dt[total / 2]);
    size_t i99 = (size_t)ceil(0.99 * (double)total) - 1;
    r->p99_us = dt[i99];
    r->max_us = dt[total - 1];
    r->rms_deg = r->rms_mm = NAN;
    if (in->truth) {
        /* a bone without markers only follows its parent: its own joint
         * motion is unobservable, so it is left out of the accuracy figure */
        int *own = calloc(nb, sizeof *own);
        for (size_t m = 0; own && m < nm; m++)
            own[s->markers[m].bone]++;
        r->rms_deg = r->rms_mm = 0;
        for (size_t b = 0; b < nb; b++) {
            if (own && own[b] == 0)
                continue;
            double ra = sqrt(sq_ang[b] / (double)in->nframes);
            double rp = sqrt(sq_pos[b] / (double)in->nframes);
            r->rms_deg = fmax(r->rms_deg, ra);
            r->rms_mm = fmax(r->rms_mm, rp);
        }
        free(own);
    }
    rc = 0;
done:
    free(sq_pos);
    free(sq_ang);
    free(gaps);
    free(poses);
    free(dt);
    solver_free(sv);
    return rc;
}

int main(void)
{
    if (!counter_works()) {
        fprintf(stderr, "bench_solver: malloc interposition is not effective\n");
        return 1;
    }
    char core_note[128];
    single_core(core_note, sizeof core_note);
    const char *data = getenv("BONECAP_DATA");
    if (!data || !*data)
        data = "../shared/data";
    char real_path[1024], static_path[1024], why[1200] = "";
    snprintf(real_path, sizeof real_path, "%s/%s", data, REAL_TRIAL);
    snprintf(static_path, sizeof static_path, "%s/%s", data, STATIC_TRIAL);
    struct stat st;
    bool real_present = stat(real_path, &st) == 0;

    /* The generic model; without it the built-in Plug-in Gait model,
     * calibrated on the static trial, stands in for it. */
    const char *model = getenv("BONECAP_MODEL");
    if (!model || !*model)
        model = DEFAULT_MODEL;
    solver_subject *generic = stat(model, &st) == 0 ? load_subject(model) : NULL;
    /* The subject for the real recording: calibrated from the static trial of
     * the same session when the calibration API manages it, else the generic
     * model. */
    solver_subject *calibrated = NULL;
    if (real_present)
        calibrated = calibrate(static_path, generic, why, sizeof why);
    solver_subject *real_subj = calibrated ? calibrated : generic;
    solver_subject *synth_subj = generic ? generic : calibrated;
    if (!synth_subj) {
        fprintf(stderr,
                "bench_solver: no subject: %s absent and no static trial to calibrate (%s)\n",
                model, why[0] ? why : static_path);
        return 1;
    }
    char real_desc[1400], synth_desc[1200];
    if (calibrated)
        snprintf(real_desc, sizeof real_desc, "%s calibrated from %s (calib_static)",
                 generic ? model : "built-in Plug-in Gait model", STATIC_TRIAL);
    else
        snprintf(real_desc, sizeof real_desc, "generic model %s (calibration failed: %s)", model,
                 why);
    if (generic)
        snprintf(synth_desc, sizeof synth_desc, "generic model %s", model);
    else
        snprintf(synth_desc, sizeof synth_desc, "%s absent: the calibrated subject", model);

    bench_input in[4];
    memset(in, 0, sizeof in);
    size_t nin = 0;
    bool have_real = false;
    if (!real_present) {
        printf("real recording %s absent: benchmarking synthetic input only\n", real_path);
    } else if (!real_subj || load_real(&in[nin], real_subj, real_path) != 0) {
        printf("real recording %s unusable (see above): benchmarking synthetic input only\n",
               real_path);
        free(in[nin].xyz);
        memset(&in[nin], 0, sizeof in[nin]);
    } else {
        nin++;
        have_real = true;
    }
    solver_subject *subj = synth_subj;
    if (make_synth(&in[nin], subj, "synth_walk", 0.5, 0, 0, 0) == 0)
        nin++;
    if (make_synth(&in[nin], subj, "synth_hard", 0.5, 5, 0.05, 5) == 0)
        nin++;
    /* The same walk with 12 mm skid, for a copy of the subject carrying skid
     * laws fitted on a range-of-motion session of the same skin. */
    char skid_why[200] = "";
    solver_subject *skidded = with_skid_laws(model, SKID_MM, skid_why, sizeof skid_why);
    if (skidded && make_synth(&in[nin], skidded, "synth_skid", 0.5, SKID_MM, 0.05, 5) == 0)
        nin++;
    else
        printf("synth_skid skipped: %s\n", skid_why[0] ? skid_why : "no input");

    /* Every input in both modes; the skid input also without its laws. */
    bench_case cs[12];
    size_t nc = 0;
    for (size_t i = 0; i < nin; i++)
        for (int g = 0; g < 2; g++) {
            bool skid = in[i].subj == skidded;
            for (int laws = skid ? 0 : 1; laws <= 1; laws++) {
                bench_case *c = &cs[nc++];
                memset(c, 0, sizeof *c);
                c->in = i;
                solver_opts_init(&c->o);
                c->o.mode = g ? "global" : "local";
                c->o.skid = laws ? -1 : 0;
                snprintf(c->label, sizeof c->label, "%s%s", g ? "_global" : "",
                         !skid  ? ""
                         : laws ? "_laws"
                                : "_static");
            }
        }

    printf("solver benchmark: >= %d frames per input, one thread (%s)\n", BENCH_MIN_FRAMES,
           core_note);
    if (have_real)
        printf("  subject for real: %s (%zu bones, %zu markers)\n", real_desc, real_subj->nbones,
               real_subj->nmarkers);
    printf("  subject for synth: %s (%zu bones, %zu markers)\n", synth_desc, subj->nbones,
           subj->nmarkers);
    if (skidded)
        printf("  subject for synth_skid: %s\n", skid_why);
    for (size_t i = 0; i < nin; i++)
        printf("  %-11s %s; %.1f%% samples visible\n", in[i].name, in[i].note,
               100.0 * (double)in[i].visible / (double)in[i].samples);
    for (size_t k = 0; k < nc; k++) {
        if (run(&in[cs[k].in], &cs[k].o, &cs[k].r) != 0) {
            fprintf(stderr, "bench_solver: %s%s: solver setup failed\n", in[cs[k].in].name,
                    cs[k].label);
            return 1;
        }
    }
    printf("\n%-11s %-6s %-6s %8s %10s %10s %10s %10s %13s %9s %9s %9s\n", "input", "mode", "skid",
           "frames", "median_us", "p99_us", "max_us", "mean_us", "allocs/frame", "tracked%",
           "rms_deg", "rms_mm");
    for (size_t k = 0; k < nc; k++) {
        const bench_result *r = &cs[k].r;
        bool skid = in[cs[k].in].subj == skidded;
        printf("%-11s %-6s %-6s %8zu %10.2f %10.2f %10.2f %10.2f %13.3f %9.1f %9.3f %9.3f\n",
               in[cs[k].in].name, cs[k].o.mode,
               !skid          ? "-"
               : cs[k].o.skid ? "laws"
                              : "static",
               r->frames, r->median_us, r->p99_us, r->max_us, r->mean_us, r->allocs_per_frame,
               100 * r->tracked_frac, r->rms_deg, r->rms_mm);
    }
    printf("(rms: worst per-bone RMS error against the synthetic ground truth, bones with "
           "markers)\n\n");

    /* Headline figures: the real recording when present, else the clean
     * walk; local mode first (cs[0]), global mode (cs[1]). */
    double worst_allocs = 0;
    for (size_t k = 0; k < nc; k++)
        worst_allocs = fmax(worst_allocs, cs[k].r.allocs_per_frame);
    const bench_result *head = &cs[0].r, *ghead = &cs[1].r;
    printf("BENCH solver_us_median %.2f us\n", head->median_us);
    printf("BENCH solver_us_p99 %.2f us\n", head->p99_us);
    printf("BENCH solver_us_max %.2f us\n", head->max_us);
    printf("BENCH solver_global_us_median %.2f us\n", ghead->median_us);
    printf("BENCH solver_global_us_p99 %.2f us\n", ghead->p99_us);
    printf("BENCH solver_global_us_max %.2f us\n", ghead->max_us);
    printf("BENCH solver_allocs_per_frame %g allocs\n", worst_allocs);
    for (size_t k = 0; k < nc; k++) {
        const bench_result *r = &cs[k].r;
        const bench_input *bi = &in[cs[k].in];
        const char *l = cs[k].label;
        printf("BENCH solver_%s%s_us_median %.2f us\n", bi->name, l, r->median_us);
        printf("BENCH solver_%s%s_us_p99 %.2f us\n", bi->name, l, r->p99_us);
        printf("BENCH solver_%s%s_us_max %.2f us\n", bi->name, l, r->max_us);
        printf("BENCH solver_%s%s_allocs_per_frame %g allocs\n", bi->name, l, r->allocs_per_frame);
        if (bi->truth) {
            printf("BENCH solver_%s%s_rms_deg %.3f deg\n", bi->name, l, r->rms_deg);
            printf("BENCH solver_%s%s_rms_mm %.3f mm\n", bi->name, l, r->rms_mm);
        }
    }
    if (!have_real)
        printf("(no real-data figures: %s absent)\n", real_path);

    for (size_t i = 0; i < nin; i++) {
        free(in[i].xyz);
        free(in[i].truth);
    }
    solver_subject_free(skidded);
    solver_subject_free(calibrated);
    solver_subject_free(generic);
    return worst_allocs == 0 ? 0 : 1;
}
