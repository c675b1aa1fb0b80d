/* bench_global.c - per-frame cost of solver_global_solve() (the whole-body
 * "global" mode, solver/global.h) on the full-body model; the same inputs,
 * timing and allocation counting as bench_solver.c, which it follows.
 *
 * Inputs (each solved for at least BENCH_MIN_FRAMES frames, single core):
 *   real        the Movement_trial.c3d recording of the shared data
 *               (BONECAP_DATA, default ../shared/data), its markers mapped by
 *               name onto the subject; skipped with a message when absent;
 *   synth_walk  a synthetic walk (solver/synth.h) with 0.5 mm noise;
 *   synth_hard  the same walk with 5 mm skid and 5 % occlusion in runs,
 *               which exercises the anchored and predicted paths.
 * The subject is BONECAP_MODEL or configs/models/pig_fullbody.json.
 *
 * Each solver_global_solve() call is timed with clock_gettime(CLOCK_MONOTONIC).
 * Heap allocations are counted by interposing malloc, calloc, realloc,
 * free, posix_memalign, aligned_alloc and memalign in this binary (they
 * forward to glibc's __libc_* entry points) and counting only while a flag
 * is raised around each solver_global_solve() call: the figure must be 0.
 *
 * Prints a table, then one "BENCH name value unit" line per figure.
 */
#define BENCH_PROG "bench_global"
#define SYNTH_SEED 2024

#include "bench/solver_bench.h"
#include "solver/global.h"

typedef struct bench_result {
    size_t frames;
    double median_us, p99_us, max_us, mean_us;
    double allocs_per_frame;
    size_t allocs, frees;
    double tracked_frac;    /* tracked bone-frames / bone-frames */
    double rms_deg, rms_mm; /* worst per-bone RMS vs truth (NaN without truth) */
    double iter_mean;       /* LM iterations per frame */
    double resid_mm;        /* mean RMS marker residual per frame */
    double cost;            /* mean final robust cost per frame (stats.cost) */
} bench_result;

/* ---------------------------------------------------------------- run --- */

static int run(const bench_input *in, bench_result *r)
{
    const solver_subject *s = in->subj;
    size_t nm = s->nmarkers, nb = s->nbones;
    size_t reps = (BENCH_MIN_FRAMES + in->nframes - 1) / in->nframes;
    size_t total = reps * in->nframes;
    solver_global *sv = NULL;
    if (solver_global_new(s, NULL, &sv) != 0)
        return -1;
    solver_global_stats gst;
    double iter_sum = 0;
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
        solver_global_solve(sv, in->xyz + f * nm * 3, (double)f / in->rate, poses, gaps, &gst);
        atomic_store_explicit(&counting, false, memory_order_relaxed);
    }

    size_t k = 0, tracked = 0;
    for (size_t rep = 0; rep < reps; rep++) {
        solver_global_reset(sv);
        for (size_t f = 0; f < in->nframes; f++) {
            const double *xyz = in->xyz + f * nm * 3;
            double ts = (double)f / in->rate;
            atomic_store_explicit(&counting, true, memory_order_relaxed);
            double t0 = now_ns();
            solver_global_solve(sv, xyz, ts, poses, gaps, &gst);
            double t1 = now_ns();
            iter_sum += gst.iterations;
            r->resid_mm += gst.rms_mm;
            r->cost += gst.cost;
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
    r->iter_mean = iter_sum / (double)total;
    r->resid_mm /= (double)total;
    r->cost /= (double)total;
    solver_global_free(sv);
    return rc;
}

int main(void)
{
    if (!counter_works()) {
        fprintf(stderr, "bench_global: malloc interposition is not effective\n");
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
                "bench_global: no subject: %s absent and no static trial to calibrate (%s)\n",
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

    bench_input in[3];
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

    bench_result res[3];
    memset(res, 0, sizeof res);
    printf("global-mode solver benchmark: >= %d frames per input, one thread (%s)\n",
           BENCH_MIN_FRAMES, core_note);
    if (have_real)
        printf("  subject for real: %s (%zu bones, %zu markers)\n", real_desc, real_subj->nbones,
               real_subj->nmarkers);
    printf("  subject for synth: %s (%zu bones, %zu markers)\n", synth_desc, subj->nbones,
           subj->nmarkers);
    for (size_t i = 0; i < nin; i++) {
        if (run(&in[i], &res[i]) != 0) {
            fprintf(stderr, "bench_global: %s: solver setup failed\n", in[i].name);
            return 1;
        }
        printf("  %-11s %s; %.1f%% samples visible\n", in[i].name, in[i].note,
               100.0 * (double)in[i].visible / (double)in[i].samples);
    }
    printf("\n%-11s %8s %10s %10s %10s %10s %13s %9s %9s %9s %7s %9s %9s\n", "input", "frames",
           "median_us", "p99_us", "max_us", "mean_us", "allocs/frame", "tracked%", "rms_deg",
           "rms_mm", "iters", "resid_mm", "cost");
    for (size_t i = 0; i < nin; i++) {
        const bench_result *r = &res[i];
        printf("%-11s %8zu %10.2f %10.2f %10.2f %10.2f %13.3f %9.1f %9.3f %9.3f %7.2f %9.3f "
               "%9.1f\n",
               in[i].name, r->frames, r->median_us, r->p99_us, r->max_us, r->mean_us,
               r->allocs_per_frame, 100 * r->tracked_frac, r->rms_deg, r->rms_mm, r->iter_mean,
               r->resid_mm, r->cost);
    }
    printf("(rms: worst per-bone RMS error against the synthetic ground truth, bones with "
           "markers)\n\n");

    /* Headline figures: the real recording when present, else the clean walk. */
    const bench_result *head = &res[0];
    double worst_allocs = 0;
    for (size_t i = 0; i < nin; i++)
        worst_allocs = fmax(worst_allocs, res[i].allocs_per_frame);
    printf("BENCH global_us_p50 %.2f us\n", head->median_us);
    printf("BENCH global_us_mean %.2f us\n", head->mean_us);
    printf("BENCH global_us_p99 %.2f us\n", head->p99_us);
    printf("BENCH global_us_max %.2f us\n", head->max_us);
    printf("BENCH global_allocs_per_frame %g allocs\n", worst_allocs);
    for (size_t i = 0; i < nin; i++) {
        const bench_result *r = &res[i];
        printf("BENCH global_%s_us_median %.2f us\n", in[i].name, r->median_us);
        printf("BENCH global_%s_us_p99 %.2f us\n", in[i].name, r->p99_us);
        printf("BENCH global_%s_us_max %.2f us\n", in[i].name, r->max_us);
        printf("BENCH global_%s_allocs_per_frame %g allocs\n", in[i].name, r->allocs_per_frame);
        if (in[i].truth) {
            printf("BENCH global_%s_rms_deg %.3f deg\n", in[i].name, r->rms_deg);
            printf("BENCH global_%s_rms_mm %.3f mm\n", in[i].name, r->rms_mm);
        }
    }
    if (!have_real)
        printf("(no real-data figures: %s absent)\n", real_path);

    for (size_t i = 0; i < nin; i++) {
        free(in[i].xyz);
        free(in[i].truth);
    }
    solver_subject_free(calibrated);
    solver_subject_free(generic);
    return worst_allocs == 0 ? 0 : 1;
}
