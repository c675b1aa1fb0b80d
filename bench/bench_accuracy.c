/* bench_accuracy.c - accuracy of the solver modes (docs/accuracy.md).
 *
 * Synthetic sessions with ground truth (solver/synth.h) on the generic model
 * (BONECAP_MODEL or configs/models/pig_fullbody.json): walk, run, twist and
 * rom, 10 s at 100 Hz, 0.5 mm noise, skid 5-15 mm by segment (thigh
 * largest), 5 % random occlusion, 1 % mislabelled samples. Each is solved
 * in local mode (solve.h), global mode (global.h) and global+skid (the
 * global mode with skin-skid laws fitted beforehand, solver_skid_fit, from a
 * separate rom session with another seed solved in global mode) when the
 * tree has that mode (solver_new_opts; "not available" otherwise). Per bone
 * with markers: orientation error (deg, angle between solved and true
 * orientation) and position error (mm, origin distance), RMS and 95th
 * percentile over the frames where the bone is not lost.
 *
 * Real Plug-in Gait recordings (BONECAP_DATA, default ../shared/data):
 * calibrated on the static (bonecap calibrate static), the dynamic solved
 * frame by frame; joint centres (bone origins) against Vicon's stored ones
 * (LFEP, LFEO, LTIO, LCLO, LHUO, LRAO ...) and hip, knee, ankle and elbow
 * angles (solver/angles.h) against Vicon's LHipAngles etc., RMS difference
 * per component, for each mode.
 *
 * Prints tables, then "BENCH name value unit" lines. BONECAP_ACCURACY_QUICK
 * set: 3 s sessions (for `make bench`).
 */
#include <math.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "clients/cmd.h"
#include "protocol/trial.h"
#include "solver/angles.h"
#include "solver/global.h"
#include "solver/skid.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"

#define NMODES 3
static const char *const mode_names[NMODES] = {"local", "global", "global_skid"};
static const char *const mode_titles[NMODES] = {"local", "global", "global+skid"};

/* ------------------------------------------------------------- solvers --- */

typedef struct runner {
    int mode;
    solver *loc;
    solver_global *glob;
} runner;

static int runner_new(runner *r, const solver_subject *s, int mode)
{
    memset(r, 0, sizeof *r);
    r->mode = mode;
    if (mode == 0)
        return solver_new(s, &r->loc);
    if (mode == 1)
        return solver_global_new(s, NULL, &r->glob);
#ifdef BENCH_HAVE_SOLVER_OPTS
    solver_opts o;
    solver_opts_init(&o);
    o.mode = "global";
    o.skid = 1;
    return solver_new_opts(s, &o, &r->loc);
#else
    return SOLVER_EINVAL;
#endif
}

static bool mode_available(void)
{
#ifdef BENCH_HAVE_SOLVER_OPTS
    return true;
#else
    return false;
#endif
}

static int runner_solve(runner *r, const double *xyz, double t, solver_pose *P)
{
    if (r->glob)
        return solver_global_solve(r->glob, xyz, t, P, NULL, NULL);
    return solver_solve(r->loc, xyz, t, P, NULL);
}

static void runner_free(runner *r)
{
    solver_free(r->loc);
    solver_global_free(r->glob);
}

/* -------------------------------------------------------- statistics --- */

typedef struct series {
    double *v;
    size_t n, cap;
} series;

static void series_add(series *s, double x)
{
    if (s->n == s->cap) {
        size_t c = s->cap ? 2 * s->cap : 1024;
        double *v = realloc(s->v, c * sizeof *v);
        if (!v) {
            fprintf(stderr, "bench_accuracy: out of memory\n");
            exit(1);
        }
        s->v = v;
        s->cap = c;
    }
    s->v[s->n++] = x;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double series_rms(const series *s)
{
    double a = 0;
    for (size_t i = 0; i < s->n; i++)
        a += s->v[i] * s->v[i];
    return s->n ? sqrt(a / (double)s->n) : NAN;
}

static double series_p95(series *s)
{
    if (!s->n)
        return NAN;
    qsort(s->v, s->n, sizeof *s->v, cmp_double);
    size_t k = (size_t)ceil(0.95 * (double)s->n);
    return s->v[k ? k - 1 : 0];
}

static void series_free(series *s) { free(s->v); }

/* ------------------------------------------------------ synthetic part --- */

typedef struct session_data {
    size_t n, nb, nm;
    double *xyz;        /* [n][nm][3] */
    solver_pose *truth; /* [n][nb] */
    double rate;
} session_data;

static int make_session(const solver_subject *s, solver_synth_motion m, double seconds,
                        uint64_t seed, session_data *d)
{
    solver_synth_config cfg;
    solver_synth_config_init(&cfg);
    cfg.motion = m;
    cfg.rate = 100;
    cfg.noise_mm = 0.5;
    cfg.skid_mm = 15;
    cfg.skid_min_mm = 5;
    cfg.occlude = 0.05;
    cfg.mislabel = 0.01;
    cfg.seed = seed;
    solver_synth *sy = NULL;
    if (solver_synth_new(s, &cfg, &sy) != 0)
        return -1;
    d->n = (size_t)(seconds * cfg.rate);
    d->nb = s->nbones;
    d->nm = s->nmarkers;
    d->rate = cfg.rate;
    d->xyz = malloc(d->n * d->nm * 3 * sizeof *d->xyz);
    d->truth = malloc(d->n * d->nb * sizeof *d->truth);
    if (!d->xyz || !d->truth) {
        solver_synth_free(sy);
        return -1;
    }
    for (size_t f = 0; f < d->n; f++)
        solver_synth_next(sy, d->xyz + f * d->nm * 3, d->truth + f * d->nb);
    solver_synth_free(sy);
    return 0;
}

static void session_free(session_data *d)
{
    free(d->xyz);
    free(d->truth);
}

/* Solves d with r; out [n][nb] (may be NULL). Accumulates per-bone errors
 * into deg[nb], mm[nb] when given. Returns 0 or -1. */
static int solve_session(runner *r, const session_data *d, solver_pose *out, series *deg,
                         series *mm, size_t *lost)
{
    solver_pose *P = calloc(d->nb, sizeof *P);
    if (!P)
        return -1;
    for (size_t f = 0; f < d->n; f++) {
        if (runner_solve(r, d->xyz + f * d->nm * 3, (double)f / d->rate, P) != 0) {
            free(P);
            return -1;
        }
        if (out)
            memcpy(out + f * d->nb, P, d->nb * sizeof *P);
        for (size_t b = 0; deg && b < d->nb; b++) {
            const solver_pose *T = &d->truth[f * d->nb + b];
            if (P[b].state == SOLVER_LOST) {
                (*lost)++;
                continue;
            }
            series_add(&deg[b], vm_quat_angle_between(P[b].q, T->q) * 180.0 / M_PI);
            series_add(&mm[b], vm_dist(P[b].p, T->p));
        }
    }
    free(P);
    return 0;
}

/* Fits skid laws into s from a rom session (seed 99) solved in global mode. */
static int fit_skid_laws(solver_subject *s, double seconds)
{
    session_data d;
    memset(&d, 0, sizeof d);
    runner r;
    solver_pose *poses = NULL;
    int rc = -1;
    if (make_session(s, SOLVER_SYNTH_ROM, seconds, 99, &d) != 0)
        goto fail;
    poses = malloc(d.n * d.nb * sizeof *poses);
    if (!poses || runner_new(&r, s, 1) != 0)
        goto fail;
    rc = solve_session(&r, &d, poses, NULL, NULL, NULL);
    runner_free(&r);
    if (rc != 0)
        goto fail;
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    solver_error err;
    memset(&err, 0, sizeof err);
    rc = solver_skid_fit(s, d.n, poses, d.xyz, &cfg, NULL, &err);
    if (rc != 0)
        fprintf(stderr, "bench_accuracy: skid fit: %s %s\n", err.path, err.msg);
fail:
    free(poses);
    session_free(&d);
    return rc;
}

typedef struct totals {
    series deg[NMODES], mm[NMODES];
} totals;

static void synth_part(const char *model, double seconds, totals *tot, bool *have_skid)
{
    static const solver_synth_motion motions[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_RUN,
                                                  SOLVER_SYNTH_TWIST, SOLVER_SYNTH_ROM};
    solver_subject *s = NULL, *sk = NULL;
    if (cli_load_subject(model, &s) != 0 || cli_load_subject(model, &sk) != 0)
        exit(1);
    *have_skid = mode_available() && fit_skid_laws(sk, seconds) == 0;
    printf("Synthetic sessions: %s, %.0f s at 100 Hz, noise 0.5 mm, skid 5-15 mm by segment,\n"
           "5 %% occlusion, 1 %% mislabelled; error per bone, RMS / p95 (deg | mm)\n",
           model, seconds);
    for (size_t mi = 0; mi < sizeof motions / sizeof *motions; mi++) {
        session_data d;
        memset(&d, 0, sizeof d);
        if (make_session(s, motions[mi], seconds, 1 + mi, &d) != 0)
            exit(1);
        size_t nb = s->nbones;
        series *deg = calloc(NMODES * nb, sizeof *deg), *mm = calloc(NMODES * nb, sizeof *mm);
        size_t lost[NMODES] = {0};
        bool ran[NMODES] = {false};
        if (!deg || !mm)
            exit(1);
        for (int m = 0; m < NMODES; m++) {
            runner r;
            if (m == 2 && !*have_skid)
                continue;
            if (runner_new(&r, m == 2 ? sk : s, m) != 0) {
                fprintf(stderr, "bench_accuracy: cannot set up mode %s\n", mode_names[m]);
                continue;
            }
            ran[m] = solve_session(&r, &d, NULL, deg + m * nb, mm + m * nb, &lost[m]) == 0;
            runner_free(&r);
        }
        const char *mname = solver_synth_motion_name(motions[mi]);
        printf("\n### %s\n\n| bone |", mname);
        for (int m = 0; m < NMODES; m++)
            printf(" %s deg | %s mm |", mode_titles[m], mode_titles[m]);
        printf("\n|---|");
        for (int m = 0; m < NMODES; m++)
            printf("---:|---:|");
        printf("\n");
        series all_deg[NMODES], all_mm[NMODES];
        memset(all_deg, 0, sizeof all_deg);
        memset(all_mm, 0, sizeof all_mm);
        for (size_t b = 0; b < nb; b++) {
            bool own = false; /* bones without markers (toes) ride their parent */
            for (size_t k = 0; k < s->nmarkers; k++)
                own = own || s->markers[k].bone == (int)b;
            if (!own)
                continue;
            printf("| %s |", s->bones[b].name);
            for (int m = 0; m < NMODES; m++) {
                series *D = &deg[m * nb + b], *M = &mm[m * nb + b];
                if (!ran[m]) {
                    printf(" n/a | n/a |");
                    continue;
                }
                for (size_t i = 0; i < D->n; i++) {
                    series_add(&all_deg[m], D->v[i]);
                    series_add(&all_mm[m], M->v[i]);
                    series_add(&tot->deg[m], D->v[i]);
                    series_add(&tot->mm[m], M->v[i]);
                }
                double dr = series_rms(D), mr = series_rms(M);
                printf(" %.2f / %.2f | %.2f / %.2f |", dr, series_p95(D), mr, series_p95(M));
            }
            printf("\n");
        }
        printf("| **all** |");
        for (int m = 0; m < NMODES; m++) {
            if (!ran[m]) {
                printf(" not available | not available |");
                continue;
            }
            printf(" **%.2f / %.2f** | **%.2f / %.2f** |", series_rms(&all_deg[m]),
                   series_p95(&all_deg[m]), series_rms(&all_mm[m]), series_p95(&all_mm[m]));
        }
        printf("\n\nlost bone-frames: local %zu, global %zu, global+skid %zu\n", lost[0], lost[1],
               lost[2]);
        for (int m = 0; m < NMODES; m++) {
            if (ran[m]) {
                printf("BENCH synth_%s_%s_deg_rms %.3f deg\n", mname, mode_names[m],
                       series_rms(&all_deg[m]));
                printf("BENCH synth_%s_%s_mm_rms %.3f mm\n", mname, mode_names[m],
                       series_rms(&all_mm[m]));
            }
            series_free(&all_deg[m]);
            series_free(&all_mm[m]);
        }
        for (size_t i = 0; i < NMODES * nb; i++) {
            series_free(&deg[i]);
            series_free(&mm[i]);
        }
        free(deg);
        free(mm);
        session_free(&d);
    }
    solver_subject_free(s);
    solver_subject_free(sk);
}

/* ----------------------------------------------------------- real part --- */

typedef struct real_case {
    const char *name, *stat, *dyn;
    double diameter;
    long static_frame; /* 0: all frames */
} real_case;

#define NJC 12
static const char *const jc_bone[NJC] = {"femur_l", "femur_r", "tibia_l",   "tibia_r",
                                         "talus_l", "talus_r", "humerus_l", "humerus_r",
                                         "ulna_l",  "ulna_r",  "hand_l",    "hand_r"};
static const char *const jc_vicon[NJC] = {"LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO",
                                          "LCLO", "RCLO", "LHUO", "RHUO", "LRAO", "RRAO"};

#define NANG 8
static const struct {
    solver_angle_joint j;
    int side;
    const char *vicon;
} angs[NANG] = {
    {SOLVER_ANGLE_HIP, -1, "LHipAngles"},     {SOLVER_ANGLE_HIP, 1, "RHipAngles"},
    {SOLVER_ANGLE_KNEE, -1, "LKneeAngles"},   {SOLVER_ANGLE_KNEE, 1, "RKneeAngles"},
    {SOLVER_ANGLE_ANKLE, -1, "LAnkleAngles"}, {SOLVER_ANGLE_ANKLE, 1, "RAnkleAngles"},
    {SOLVER_ANGLE_ELBOW, -1, "LElbowAngles"}, {SOLVER_ANGLE_ELBOW, 1, "RElbowAngles"},
};

static proto_trial *load_trial(const char *path)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return NULL;
    proto_trial *t = NULL;
    proto_error e;
    int rc = proto_trial_read(buf, len, 0, &t, &e);
    free(buf);
    if (rc != 0) {
        fprintf(stderr, "bench_accuracy: %s: %s\n", path, e.msg);
        return NULL;
    }
    return t;
}

static solver_subject *calibrate(const char *data, const real_case *c)
{
    char out[96], trial[600], dstr[32], frames[64];
    snprintf(out, sizeof out, "/tmp/bench_accuracy_%d.json", (int)getpid());
    snprintf(trial, sizeof trial, "%s/%s", data, c->stat);
    char *argv[16];
    int argc = 0;
    argv[argc++] = "calibrate";
    argv[argc++] = "static";
    argv[argc++] = trial;
    argv[argc++] = "--quiet";
    if (c->diameter > 0) {
        snprintf(dstr, sizeof dstr, "%g", c->diameter);
        argv[argc++] = "--marker-diameter";
        argv[argc++] = dstr;
    }
    if (c->static_frame) {
        snprintf(frames, sizeof frames, "%ld:%ld", c->static_frame, c->static_frame);
        argv[argc++] = "--frames";
        argv[argc++] = frames;
    }
    argv[argc++] = "--model";
    argv[argc++] = "configs/models/pig_fullbody.json";
    argv[argc++] = "-o";
    argv[argc++] = out;
    argv[argc] = NULL;
    solver_subject *s = NULL;
    if (cmd_calibrate(argc, argv) != 0 || cli_load_subject(out, &s) != 0)
        s = NULL;
    remove(out);
    return s;
}

typedef struct real_acc {
    double jc_sum[NJC], jc_ss[NJC];
    size_t jc_n[NJC];
    double ang_ss[NANG][3];
    size_t ang_n[NANG];
} real_acc;

static void real_solve(const solver_subject *s, const proto_trial *t, runner *r, real_acc *a)
{
    memset(a, 0, sizeof *a);
    double *xyz = calloc(3 * s->nmarkers, sizeof *xyz);
    long *map = calloc(s->nmarkers, sizeof *map);
    solver_pose *P = calloc(s->nbones, sizeof *P);
    if (!xyz || !map || !P)
        exit(1);
    for (size_t m = 0; m < s->nmarkers; m++)
        map[m] = proto_trial_point_find(t, NULL, s->markers[m].name);
    int jb[NJC], ap[NANG], ad[NANG];
    long jv[NJC], av[NANG];
    for (int k = 0; k < NJC; k++) {
        jb[k] = solver_subject_bone_find(s, jc_bone[k]);
        jv[k] = proto_trial_point_find(t, NULL, jc_vicon[k]);
    }
    for (int k = 0; k < NANG; k++) {
        av[k] = proto_trial_point_find(t, NULL, angs[k].vicon);
        if (solver_angles_find(s, angs[k].j, angs[k].side, &ap[k], &ad[k]) != 0)
            av[k] = -1;
    }
    for (size_t f = 0; f < t->nframes; f++) {
        for (size_t m = 0; m < s->nmarkers; m++) {
            const float *x = map[m] >= 0 ? proto_trial_xyz(t, f, (size_t)map[m]) : NULL;
            for (int k = 0; k < 3; k++)
                xyz[3 * m + k] = x ? x[k] : NAN;
        }
        if (runner_solve(r, xyz, (double)f / t->rate, P) != 0)
            exit(1);
        for (int k = 0; k < NJC; k++) {
            if (jb[k] < 0 || jv[k] < 0 || P[jb[k]].state != SOLVER_TRACKED)
                continue;
            const float *v = proto_trial_xyz(t, f, (size_t)jv[k]);
            double vd[3] = {v[0], v[1], v[2]};
            if (!vm_isfinite3(vd))
                continue;
            double e = vm_dist(P[jb[k]].p, vd);
            a->jc_sum[k] += e;
            a->jc_ss[k] += e * e;
            a->jc_n[k]++;
        }
        for (int k = 0; k < NANG; k++) {
            if (av[k] < 0 || P[ap[k]].state != SOLVER_TRACKED || P[ad[k]].state != SOLVER_TRACKED)
                continue;
            const float *v = proto_trial_xyz(t, f, (size_t)av[k]);
            double d[3];
            if (!isfinite(v[0]) ||
                solver_angles_bones(angs[k].j, angs[k].side, P[ap[k]].q, P[ad[k]].q, d) != 0)
                continue;
            for (int c = 0; c < 3; c++) {
                double e = d[c] - v[c];
                if (e > 180)
                    e -= 360;
                if (e < -180)
                    e += 360;
                a->ang_ss[k][c] += e * e;
            }
            a->ang_n[k]++;
        }
    }
    free(xyz);
    free(map);
    free(P);
}

static void real_part(const char *data)
{
    static const real_case cases[] = {
        {"pyCGM Static/Movement", "c3d/pyCGM/Static_trial.c3d", "c3d/pyCGM/Movement_trial.c3d", 0,
         0},
        {"BTKData PiG_Calibration/PiG_Motion", "c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d",
         "c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d", 16, 0},
        {"c3d.org sample03 (static = frame 51)", "c3d/c3d.org/sample03/gait-pig.c3d",
         "c3d/c3d.org/sample03/gait-pig.c3d", 0, 51},
    };
    double knee_ss[2] = {0, 0};
    size_t knee_n[2] = {0, 0};
    printf("\nReal Plug-in Gait recordings (%s): calibrated on the static, solved frame by\n"
           "frame; joint centre - Vicon mean / RMS (mm); angle - Vicon RMS per component\n"
           "(flexion, ab/adduction, rotation; deg)\n",
           data);
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++) {
        const real_case *c = &cases[i];
        char path[600];
        snprintf(path, sizeof path, "%s/%s", data, c->dyn);
        proto_trial *t = load_trial(path);
        solver_subject *s = t ? calibrate(data, c) : NULL;
        if (!s) {
            printf("\n%s: skipped (cannot read or calibrate)\n", c->name);
            proto_trial_free(t);
            continue;
        }
        printf("\n### %s (%zu frames)\n\n| | local | global |\n|---|---:|---:|\n", c->name,
               t->nframes);
        real_acc acc[2];
        for (int m = 0; m < 2; m++) {
            runner r;
            if (runner_new(&r, s, m) != 0)
                exit(1);
            real_solve(s, t, &r, &acc[m]);
            runner_free(&r);
        }
        for (int k = 0; k < NJC; k++) {
            if (!acc[0].jc_n[k] && !acc[1].jc_n[k])
                continue;
            printf("| %s (%s) mm |", jc_bone[k], jc_vicon[k]);
            for (int m = 0; m < 2; m++) {
                double n = (double)acc[m].jc_n[k];
                printf(" %.1f / %.1f |", acc[m].jc_sum[k] / n, sqrt(acc[m].jc_ss[k] / n));
            }
            printf("\n");
        }
        for (int k = 0; k < NANG; k++) {
            if (!acc[0].ang_n[k])
                continue;
            printf("| %s deg |", angs[k].vicon);
            for (int m = 0; m < 2; m++) {
                double n = (double)acc[m].ang_n[k];
                if (angs[k].j == SOLVER_ANGLE_ELBOW)
                    printf(" %.2f |", sqrt(acc[m].ang_ss[k][0] / n));
                else
                    printf(" %.2f, %.2f, %.2f |", sqrt(acc[m].ang_ss[k][0] / n),
                           sqrt(acc[m].ang_ss[k][1] / n), sqrt(acc[m].ang_ss[k][2] / n));
            }
            printf("\n");
            if (angs[k].j == SOLVER_ANGLE_KNEE)
                for (int m = 0; m < 2; m++) {
                    knee_ss[m] += acc[m].ang_ss[k][0];
                    knee_n[m] += acc[m].ang_n[k];
                }
        }
        proto_trial_free(t);
        solver_subject_free(s);
    }
    if (knee_n[0]) {
        printf("\nBENCH pig_knee_flexion_deg_rms %.3f deg\n", sqrt(knee_ss[0] / (double)knee_n[0]));
        printf("BENCH pig_local_knee_flexion_deg_rms %.3f deg\n",
               sqrt(knee_ss[0] / (double)knee_n[0]));
        printf("BENCH pig_global_knee_flexion_deg_rms %.3f deg\n",
               sqrt(knee_ss[1] / (double)knee_n[1]));
    }
}

int main(void)
{
    const char *model = getenv("BONECAP_MODEL");
    if (!model || !*model)
        model = "configs/models/pig_fullbody.json";
    const char *data = getenv("BONECAP_DATA");
    if (!data || !*data)
        data = "../shared/data";
    double seconds = getenv("BONECAP_ACCURACY_QUICK") ? 3 : 10;
    totals tot;
    memset(&tot, 0, sizeof tot);
    bool have_skid = false;
    synth_part(model, seconds, &tot, &have_skid);
    printf("\nSummary over the four sessions (all bones with markers), RMS / p95:\n");
    for (int m = 0; m < NMODES; m++) {
        if (m == 2 && !have_skid) {
            printf("  global+skid: not available\n");
            continue;
        }
        printf("  %-12s %.2f / %.2f deg   %.2f / %.2f mm\n", mode_titles[m],
               series_rms(&tot.deg[m]), series_p95(&tot.deg[m]), series_rms(&tot.mm[m]),
               series_p95(&tot.mm[m]));
    }
    for (int m = 0; m < NMODES; m++) {
        if (m == 2 && !have_skid) {
            printf("BENCH synth_%s_deg_rms nan deg (not available)\n", mode_names[m]);
            printf("BENCH synth_%s_mm_rms nan mm (not available)\n", mode_names[m]);
            continue;
        }
        printf("BENCH synth_%s_deg_rms %.3f deg\n", mode_names[m], series_rms(&tot.deg[m]));
        printf("BENCH synth_%s_mm_rms %.3f mm\n", mode_names[m], series_rms(&tot.mm[m]));
    }
    for (int m = 0; m < NMODES; m++) {
        series_free(&tot.deg[m]);
        series_free(&tot.mm[m]);
    }
    real_part(data);
    return 0;
}
