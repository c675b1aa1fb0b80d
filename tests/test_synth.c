/* test_synth.c - synthetic sessions: rigid geometry, zero joint gaps, noise
 * sigma, occlusion rate, skid bound, determinism, and the solver's accuracy
 * against the ground truth (the done-criterion: within 1 deg and 2 mm RMS). */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include <jansson.h>
#include <unistd.h>

#include "clients/cmd.h"
#include "clients/static_input.h"
#include "protocol/trial.h"
#include "solver/calib.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define GENERIC_MODEL "configs/models/pig_fullbody.json"

static void assert_double_near(double got, double want, double tol, const char *what)
{
    if (!(fabs(got - want) <= tol)) {
        print_error("%s: got %.9g, want %.9g (tolerance %.3g)\n", what, got, want, tol);
        fail();
    }
}

/* ------------------------------------------------ a subject built in code --- */

typedef struct bone_spec {
    const char *name;
    const char *parent;
    double p[3]; /* rest origin, world mm */
    double y[3]; /* proximal axis in world (distal -> proximal) */
    double len;  /* mm, distal at -len along y */
    double r;    /* marker offset from the bone axis, mm */
    const char *unity;
} bone_spec;

/* Standing, facing +x, z up, left = +y world; bone z (right) = -y world. */
static const bone_spec body[] = {
    {"pelvis", NULL, {0, 0, 950}, {0, 0, 1}, -150, 80, "Hips"},
    {"thorax", "pelvis", {0, 0, 1100}, {0, 0, 1}, -400, 90, "Chest"},
    {"head", "thorax", {0, 0, 1500}, {0, 0, 1}, -200, 70, "Head"},
    {"femur_l", "pelvis", {0, 90, 900}, {0, 0, 1}, 420, 60, "LeftUpperLeg"},
    {"tibia_l", "femur_l", {0, 90, 480}, {0, 0, 1}, 400, 50, "LeftLowerLeg"},
    {"foot_l", "tibia_l", {0, 90, 80}, {-0.949, 0, 0.316}, 158, 40, "LeftFoot"},
    {"femur_r", "pelvis", {0, -90, 900}, {0, 0, 1}, 420, 60, "RightUpperLeg"},
    {"tibia_r", "femur_r", {0, -90, 480}, {0, 0, 1}, 400, 50, "RightLowerLeg"},
    {"foot_r", "tibia_r", {0, -90, 80}, {-0.949, 0, 0.316}, 158, 40, "RightFoot"},
    {"humerus_l", "thorax", {0, 180, 1420}, {0, 0, 1}, 300, 50, "LeftUpperArm"},
    {"ulna_l", "humerus_l", {0, 180, 1120}, {0, 0, 1}, 250, 40, "LeftLowerArm"},
    {"radius_l", "ulna_l", {10, 190, 1120}, {0, 0, 1}, 250, 40, ""},
    {"hand_l", "radius_l", {10, 190, 870}, {0, 0, 1}, 80, 40, "LeftHand"},
    {"humerus_r", "thorax", {0, -180, 1420}, {0, 0, 1}, 300, 50, "RightUpperArm"},
    {"forearm_r", "humerus_r", {0, -180, 1120}, {0, 0, 1}, 250, 40, ""},
    {"hand_r", "forearm_r", {0, -180, 870}, {0, 0, 1}, 80, 40, "RightHand"},
};
#define NBODY (sizeof body / sizeof body[0])
#define MPB 4 /* markers per bone */

static solver_subject *code_subject(void)
{
    solver_subject *s = solver_subject_new(NBODY, NBODY * MPB);
    assert_non_null(s);
    snprintf(s->name, sizeof s->name, "synthetic");
    for (size_t i = 0; i < NBODY; i++) {
        const bone_spec *bs = &body[i];
        solver_bone *b = &s->bones[s->nbones++];
        snprintf(b->name, sizeof b->name, "%s", bs->name);
        snprintf(b->unity, sizeof b->unity, "%s", bs->unity);
        b->parent = bs->parent ? solver_subject_bone_find(s, bs->parent) : -1;
        assert_true(!bs->parent || b->parent >= 0);
        vm_copy(b->rest_p, bs->p);
        double y[3], z[3] = {0, -1, 0}, x[3], m[9];
        vm_copy(y, bs->y);
        vm_normalize(y);
        vm_cross(x, y, z);
        vm_mat_from_axes(m, x, y, z);
        vm_mat_to_quat(b->rest_q, m);
        vm_set(b->proximal, 0, 0, 0);
        vm_set(b->distal, 0, -bs->len, 0);
        /* four markers around the bone, not coplanar with its axis */
        static const double frac[MPB] = {0.25, 0.45, 0.65, 0.85};
        static const double ang[MPB] = {0.0, 1.9, 3.6, 5.0};
        for (int k = 0; k < MPB; k++) {
            solver_marker *mk = &s->markers[s->nmarkers++];
            snprintf(mk->name, sizeof mk->name, "%s_m%d", bs->name, k);
            mk->bone = (int)i;
            vm_set(mk->pos, bs->r * cos(ang[k]), -bs->len * frac[k], bs->r * sin(ang[k]));
        }
    }
    solver_error err;
    int rc = solver_subject_finish(s, &err);
    if (rc != 0)
        print_error("finish: %s: %s\n", err.path, err.msg);
    assert_int_equal(rc, 0);
    return s;
}

static solver_subject *file_subject(const char *path)
{
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    char *buf = malloc((size_t)n + 1);
    assert_non_null(buf);
    assert_int_equal(fread(buf, 1, (size_t)n, f), (size_t)n);
    fclose(f);
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = solver_subject_parse(buf, (size_t)n, path, &s, &err);
    free(buf);
    if (rc != 0) {
        print_error("%s:%d:%d: %s: %s\n", path, err.line, err.column, err.path, err.msg);
        fail();
    }
    return s;
}

/* A full-body subject calibrated (solver/calib.h, built-in Plug-in Gait
 * model) from the mean marker positions of the shared static trial and the
 * measurements in its PROCESSING group, reduced as `bonecap calibrate
 * static` does (clients/static_input.h). NULL when the data is absent. */
static solver_subject *calibrated_subject(void)
{
    char path[1024];
    td_path(path, sizeof path, "c3d/pyCGM/Static_trial.c3d");
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    uint8_t *buf = malloc((size_t)n);
    assert_non_null(buf);
    assert_int_equal(fread(buf, 1, (size_t)n, f), (size_t)n);
    fclose(f);
    proto_trial *t = NULL;
    assert_int_equal(proto_c3d_read(buf, (size_t)n, 0, &t, NULL), 0);
    free(buf);

    cli_static_input si;
    assert_int_equal(cli_static_input_init(&si, t, 0, t->nframes - 1, NULL, false), 0);
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(&si.in, &s, NULL, &err);
    if (rc != 0)
        print_error("calib_static %s: %s: %s\n", path, err.path, err.msg);
    assert_int_equal(rc, 0);
    cli_static_input_fini(&si);
    proto_trial_free(t);
    return s;
}

static solver_synth *make_synth(const solver_subject *s, solver_synth_motion m, double noise,
                                double skid, double occ, double run, uint64_t seed)
{
    solver_synth_config c;
    solver_synth_config_init(&c);
    c.motion = m;
    c.rate = 100;
    c.noise_mm = noise;
    c.skid_mm = skid;
    c.occlude = occ;
    c.occlude_run = run;
    c.seed = seed;
    solver_synth *sy = NULL;
    assert_int_equal(solver_synth_new(s, &c, &sy), 0);
    assert_non_null(sy);
    return sy;
}

/* ------------------------------------------------------------------ tests --- */

static void test_config_check_rejects_out_of_range_values(void **state)
{
    (void)state;
    solver_synth_config c;
    const char *why = NULL;
    solver_synth_config_init(&c);
    assert_int_equal(solver_synth_config_check(&c, &why), 0);
    c.rate = 0;
    assert_int_equal(solver_synth_config_check(&c, &why), SOLVER_EINVAL);
    assert_string_equal(why, "rate: must be in (0, 2000] Hz");
    c.rate = 2000;
    assert_int_equal(solver_synth_config_check(&c, NULL), 0);
    c.rate = 2000.5;
    assert_int_equal(solver_synth_config_check(&c, NULL), SOLVER_EINVAL);
    solver_synth_config_init(&c);
    c.noise_mm = NAN;
    assert_int_equal(solver_synth_config_check(&c, NULL), SOLVER_EINVAL);
    solver_synth_config_init(&c);
    c.skid_mm = -1;
    assert_int_equal(solver_synth_config_check(&c, NULL), SOLVER_EINVAL);
    solver_synth_config_init(&c);
    c.occlude = 1;
    assert_int_equal(solver_synth_config_check(&c, NULL), SOLVER_EINVAL);
    solver_synth_config_init(&c);
    c.motion = (solver_synth_motion)17;
    assert_int_equal(solver_synth_config_check(&c, NULL), SOLVER_EINVAL);

    solver_synth_motion m;
    assert_int_equal(solver_synth_motion_parse("twist", &m), 0);
    assert_int_equal(m, SOLVER_SYNTH_TWIST);
    assert_int_equal(solver_synth_motion_parse("jog", &m), SOLVER_EINVAL);
    assert_string_equal(solver_synth_motion_name(SOLVER_SYNTH_ROM), "rom");
}

static void test_bones_get_roles_and_sides_from_names(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    solver_synth *sy = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0, 0, 1);
    static const struct {
        const char *bone, *role;
        int side;
    } want[] = {
        {"pelvis", "pelvis", 0},     {"thorax", "trunk", 0},  {"head", "head", 0},
        {"femur_l", "femur", -1},    {"tibia_r", "tibia", 1}, {"foot_l", "foot", -1},
        {"humerus_r", "humerus", 1}, {"ulna_l", "ulna", -1},  {"radius_l", "radius", -1},
        {"forearm_r", "radius", 1},  {"hand_l", "hand", -1},
    };
    for (size_t i = 0; i < sizeof want / sizeof want[0]; i++) {
        int b = solver_subject_bone_find(s, want[i].bone), side = 7;
        assert_true(b >= 0);
        assert_string_equal(solver_synth_bone_role(sy, (size_t)b, &side), want[i].role);
        assert_int_equal(side, want[i].side);
    }
    assert_null(solver_synth_bone_role(sy, s->nbones, NULL));
    solver_synth_free(sy);
    solver_subject_free(s);
}

/* Runs n frames, calling check(frame, xyz, truth) on each. */
typedef void (*frame_fn)(const solver_subject *s, size_t f, const double *xyz,
                         const solver_pose *truth, void *arg);

static void run_frames(const solver_subject *s, solver_synth *sy, size_t n, frame_fn fn, void *arg)
{
    double *xyz = malloc(s->nmarkers * 3 * sizeof *xyz);
    solver_pose *truth = malloc(s->nbones * sizeof *truth);
    assert_non_null(xyz);
    assert_non_null(truth);
    for (size_t f = 0; f < n; f++) {
        assert_int_equal(solver_synth_frame(sy), f);
        assert_int_equal(solver_synth_next(sy, xyz, truth), 0);
        fn(s, f, xyz, truth, arg);
    }
    free(xyz);
    free(truth);
}

static void check_rigid(const solver_subject *s, size_t f, const double *xyz,
                        const solver_pose *truth, void *arg)
{
    (void)f;
    (void)arg;
    for (size_t i = 0; i < s->nmarkers; i++) {
        const solver_marker *a = &s->markers[i];
        const solver_pose *P = &truth[a->bone];
        double w[3];
        vm_quat_rotate(w, P->q, a->pos);
        vm_add(w, w, P->p);
        assert_double_near(vm_dist(w, xyz + 3 * i), 0, 1e-9, "marker vs truth pose");
        for (size_t j = i + 1; j < s->nmarkers; j++) {
            const solver_marker *b = &s->markers[j];
            if (b->bone != a->bone)
                continue;
            assert_double_near(vm_dist(xyz + 3 * i, xyz + 3 * j), vm_dist(a->pos, b->pos), 1e-9,
                               "inter-marker distance on one bone");
        }
    }
    for (size_t b = 0; b < s->nbones; b++) {
        assert_int_equal(truth[b].state, SOLVER_TRACKED);
        const double *q = truth[b].q;
        double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        assert_double_near(n, 1, 1e-12, "unit quaternion");
    }
}

static void test_noise_free_markers_keep_rigid_bone_geometry(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    static const solver_synth_motion motions[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_TWIST,
                                                  SOLVER_SYNTH_ROM, SOLVER_SYNTH_RUN};
    for (size_t m = 0; m < 4; m++) {
        solver_synth *sy = make_synth(s, motions[m], 0, 0, 0, 0, 3);
        run_frames(s, sy, 600, check_rigid, NULL);
        solver_synth_free(sy);
    }
    solver_subject_free(s);
}

static void check_gaps(const solver_subject *s, size_t f, const double *xyz,
                       const solver_pose *truth, void *arg)
{
    (void)f;
    (void)xyz;
    (void)arg;
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone *bn = &s->bones[b];
        if (bn->parent < 0) { /* the root's q_rel is its world rotation */
            assert_memory_equal(truth[b].q_rel, truth[b].q, sizeof truth[b].q);
            continue;
        }
        const solver_pose *pp = &truth[bn->parent];
        double j[3], rel[4], qc[4];
        vm_quat_rotate(j, pp->q, bn->joint_in_parent);
        vm_add(j, j, pp->p);
        assert_double_near(vm_dist(j, truth[b].p), 0, 1e-9, "joint gap");
        /* q_rel really is the rotation relative to the parent */
        vm_quat_conj(qc, pp->q);
        vm_quat_mul(rel, qc, truth[b].q);
        assert_double_near(vm_quat_angle_between(rel, truth[b].q_rel), 0, 1e-6, "q_rel");
    }
}

static void test_ground_truth_has_zero_joint_gaps(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    for (int m = 0; m < 4; m++) {
        solver_synth *sy = make_synth(s, (solver_synth_motion)m, 0.5, 5, 0.1, 0, 3);
        run_frames(s, sy, 400, check_gaps, NULL);
        solver_synth_free(sy);
    }
    solver_subject_free(s);
}

/* Joint angle range of bone b relative to its rest pose over a motion. */
static void joint_range(const solver_subject *s, solver_synth_motion m, const char *bone,
                        double seconds, double *max_deg)
{
    int b = solver_subject_bone_find(s, bone);
    assert_true(b >= 0);
    solver_synth *sy = make_synth(s, m, 0, 0, 0, 0, 1);
    solver_pose *truth = malloc(s->nbones * sizeof *truth);
    assert_non_null(truth);
    double mx = 0;
    for (double t = 0; t < seconds; t += 0.01) {
        assert_int_equal(solver_synth_pose_at(sy, t, truth), 0);
        double a = vm_quat_angle_between(truth[b].q_rel, s->bones[b].rest_q_rel) * 180 / M_PI;
        if (a > mx)
            mx = a;
    }
    *max_deg = mx;
    free(truth);
    solver_synth_free(sy);
}

static void test_motions_reach_their_documented_ranges(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    double a;
    joint_range(s, SOLVER_SYNTH_WALK, "tibia_l", 3, &a);
    assert_true(a > 55 && a < 65); /* knee 0..60 */
    joint_range(s, SOLVER_SYNTH_WALK, "femur_r", 3, &a);
    assert_true(a > 22 && a < 32); /* hip ~+-25 plus small ab/rotation */
    joint_range(s, SOLVER_SYNTH_TWIST, "radius_l", 6, &a);
    assert_true(a > 79 && a < 80.5); /* pronation/supination +-80 about the forearm axis */
    joint_range(s, SOLVER_SYNTH_ROM, "tibia_r", 10, &a);
    assert_true(a > 95 && a <= 100.01); /* knee to 100 */

    /* walking speed: the pelvis covers ~1.3 m in 1 s (one stride is 1.1 s) */
    solver_synth *sy = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0, 0, 1);
    solver_pose *t0 = malloc(s->nbones * sizeof *t0), *t1 = malloc(s->nbones * sizeof *t1);
    assert_non_null(t0);
    assert_non_null(t1);
    assert_int_equal(solver_synth_pose_at(sy, 0, t0), 0);
    assert_int_equal(solver_synth_pose_at(sy, 2.2, t1), 0);
    assert_double_near(t1[0].p[0] - t0[0].p[0], 2.2 * 1300, 1e-6, "pelvis forward travel");
    assert_double_near(t1[0].p[2] - t0[0].p[2], 0, 1e-6, "bob is periodic over whole strides");
    free(t0);
    free(t1);
    solver_synth_free(sy);
    solver_subject_free(s);
}

typedef struct pair_stats {
    const solver_subject *s;
    solver_synth *ref; /* same seed without the effect under test */
    double *ref_xyz;
    double sum, sum2, maxd;
    size_t n, missing, runs;
    bool *prev_missing;
    double max_ratio; /* skid: |d| / skid_mm, worst */
    double skid_mm;
} pair_stats;

static void collect(const solver_subject *s, size_t f, const double *xyz, const solver_pose *truth,
                    void *arg)
{
    (void)f;
    pair_stats *st = arg;
    assert_int_equal(solver_synth_next(st->ref, st->ref_xyz, NULL), 0);
    for (size_t m = 0; m < s->nmarkers; m++) {
        const double *a = xyz + 3 * m, *b = st->ref_xyz + 3 * m;
        bool miss = isnan(a[0]);
        assert_true(miss == (isnan(a[1]) && isnan(a[2])));
        if (miss) {
            st->missing++;
            if (!st->prev_missing[m])
                st->runs++;
            st->prev_missing[m] = true;
            continue;
        }
        st->prev_missing[m] = false;
        for (int k = 0; k < 3; k++) {
            double d = a[k] - b[k];
            st->sum += d;
            st->sum2 += d * d;
            st->n++;
        }
        double d = vm_dist(a, b);
        if (d > st->maxd)
            st->maxd = d;
        (void)truth;
    }
}

static void run_pair(pair_stats *st, solver_synth *sy, size_t frames)
{
    const solver_subject *s = st->s;
    st->ref_xyz = malloc(s->nmarkers * 3 * sizeof *st->ref_xyz);
    st->prev_missing = calloc(s->nmarkers, sizeof *st->prev_missing);
    assert_non_null(st->ref_xyz);
    assert_non_null(st->prev_missing);
    run_frames(s, sy, frames, collect, st);
    free(st->ref_xyz);
    free(st->prev_missing);
}

static void test_noise_has_the_requested_sigma(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    pair_stats st = {.s = s};
    solver_synth *sy = make_synth(s, SOLVER_SYNTH_WALK, 0.5, 0, 0, 0, 42);
    st.ref = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0, 0, 42);
    run_pair(&st, sy, 2000);
    double mean = st.sum / (double)st.n;
    double sd = sqrt(st.sum2 / (double)st.n - mean * mean);
    printf("noise: %zu coordinates, mean %.4f mm, sigma %.4f mm (want 0.5)\n", st.n, mean, sd);
    /* n = 384000: the standard error of sigma is 0.5/sqrt(2n) = 0.0006 mm */
    assert_double_near(sd, 0.5, 0.005, "noise sigma");
    assert_double_near(mean, 0, 0.005, "noise mean");
    solver_synth_free(st.ref);
    solver_synth_free(sy);
    solver_subject_free(s);
}

static void test_occlusion_rate_matches_the_probability(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    size_t frames = 4000, samples = frames * s->nmarkers;

    pair_stats st = {.s = s};
    solver_synth *sy = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0.1, 0, 7);
    st.ref = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0, 0, 7);
    run_pair(&st, sy, frames);
    double rate = (double)st.missing / (double)samples;
    double run = (double)st.missing / (double)st.runs;
    printf("occlusion 0.1: missing %.4f, mean run %.2f frames\n", rate, run);
    /* 256000 samples: sd of the rate 0.0006 */
    assert_double_near(rate, 0.1, 0.004, "independent occlusion rate");
    assert_double_near(run, 1 / 0.9, 0.03, "independent runs (geometric)");
    assert_double_near(st.maxd, 0, 0, "visible samples untouched");
    solver_synth_free(st.ref);
    solver_synth_free(sy);

    pair_stats st2 = {.s = s};
    sy = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0.1, 8, 7);
    st2.ref = make_synth(s, SOLVER_SYNTH_WALK, 0, 0, 0, 0, 7);
    run_pair(&st2, sy, frames);
    rate = (double)st2.missing / (double)samples;
    run = (double)st2.missing / (double)st2.runs;
    printf("occlusion 0.1, runs of 8: missing %.4f, mean run %.2f frames\n", rate, run);
    assert_double_near(rate, 0.1, 0.012, "occlusion rate with runs");
    assert_double_near(run, 8, 0.6, "mean run length");
    solver_synth_free(st2.ref);
    solver_synth_free(sy);
    solver_subject_free(s);
}

static void test_skid_is_bounded_and_zero_when_off(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    for (int m = 0; m < 4; m++) {
        pair_stats st = {.s = s};
        solver_synth *sy = make_synth(s, (solver_synth_motion)m, 0, 10, 0, 0, 5);
        st.ref = make_synth(s, (solver_synth_motion)m, 0, 0, 0, 0, 5);
        run_pair(&st, sy, 1000);
        printf("skid 10 mm, %s: largest displacement %.2f mm\n",
               solver_synth_motion_name((solver_synth_motion)m), st.maxd);
        assert_true(st.maxd <= 10.0 + 1e-9);
        assert_true(st.maxd > 2.0); /* it does move the skin */
        solver_synth_free(st.ref);
        solver_synth_free(sy);
    }
    /* skid 0 with noise: the difference to a skid-free twin is noise only,
     * i.e. the same bits as another generator with skid 0 */
    pair_stats st = {.s = s};
    solver_synth *sy = make_synth(s, SOLVER_SYNTH_ROM, 0.3, 0, 0, 0, 5);
    st.ref = make_synth(s, SOLVER_SYNTH_ROM, 0.3, 0, 0, 0, 5);
    run_pair(&st, sy, 500);
    assert_double_near(st.maxd, 0, 0, "skid 0 adds nothing");
    solver_synth_free(st.ref);
    solver_synth_free(sy);
    solver_subject_free(s);
}

static void test_same_seed_gives_the_same_bits(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    size_t nm = s->nmarkers, nb = s->nbones, frames = 300;
    double *a = malloc(frames * nm * 3 * sizeof *a), *b = malloc(frames * nm * 3 * sizeof *b);
    double *c = malloc(frames * nm * 3 * sizeof *c);
    solver_pose *ta = malloc(nb * sizeof *ta), *tb = malloc(nb * sizeof *tb);
    assert_true(a && b && c && ta && tb);
    solver_synth *x = make_synth(s, SOLVER_SYNTH_TWIST, 0.5, 4, 0.05, 3, 99);
    solver_synth *y = make_synth(s, SOLVER_SYNTH_TWIST, 0.5, 4, 0.05, 3, 99);
    solver_synth *z = make_synth(s, SOLVER_SYNTH_TWIST, 0.5, 4, 0.05, 3, 100);
    for (size_t f = 0; f < frames; f++) {
        assert_int_equal(solver_synth_next(x, a + f * nm * 3, ta), 0);
        assert_int_equal(solver_synth_next(y, b + f * nm * 3, tb), 0);
        assert_int_equal(solver_synth_next(z, c + f * nm * 3, NULL), 0);
        for (size_t i = 0; i < nb; i++) { /* field by field: the struct has padding */
            assert_memory_equal(ta[i].p, tb[i].p, sizeof ta[i].p);
            assert_memory_equal(ta[i].q, tb[i].q, sizeof ta[i].q);
            assert_memory_equal(ta[i].q_rel, tb[i].q_rel, sizeof ta[i].q_rel);
            assert_int_equal(ta[i].markers, tb[i].markers);
        }
    }
    assert_memory_equal(a, b, frames * nm * 3 * sizeof *a); /* NaN bits included */
    assert_memory_not_equal(a, c, frames * nm * 3 * sizeof *a);
    /* reset replays the session */
    solver_synth_reset(x);
    for (size_t f = 0; f < frames; f++)
        assert_int_equal(solver_synth_next(x, c + f * nm * 3, NULL), 0);
    assert_memory_equal(a, c, frames * nm * 3 * sizeof *a);
    solver_synth_free(x);
    solver_synth_free(y);
    solver_synth_free(z);
    free(a);
    free(b);
    free(c);
    free(ta);
    free(tb);
    solver_subject_free(s);
}

/* -------------------------------------------------- solver accuracy --- */

/* Worst per-bone RMS errors of a solved synthetic walk, for the arm bones
 * (roles humerus, ulna, radius, hand) and for the rest of the body. Bones
 * without markers only follow their parent (their own joint motion cannot be
 * seen) and are left out. */
typedef struct walk_errors {
    double body_deg, body_mm, arm_deg, arm_mm, hand_deg, hand_mm;
} walk_errors;

static bool is_arm(const char *role)
{
    return !strcmp(role, "humerus") || !strcmp(role, "ulna") || !strcmp(role, "radius");
}

static walk_errors solve_motion(const solver_subject *s, const char *label,
                                solver_synth_motion motion, double noise)
{
    size_t nb = s->nbones, nm = s->nmarkers, frames = 1000;
    solver_synth *sy = make_synth(s, motion, noise, 0, 0, 0, 11);
    solver *slv = NULL;
    assert_int_equal(solver_new(s, &slv), 0);
    double *xyz = malloc(nm * 3 * sizeof *xyz);
    solver_pose *truth = malloc(nb * sizeof *truth), *got = malloc(nb * sizeof *got);
    double *sq_ang = calloc(nb, sizeof *sq_ang), *sq_pos = calloc(nb, sizeof *sq_pos);
    assert_true(xyz && truth && got && sq_ang && sq_pos);
    for (size_t f = 0; f < frames; f++) {
        assert_int_equal(solver_synth_next(sy, xyz, truth), 0);
        assert_int_equal(solver_solve(slv, xyz, (double)f / 100.0, got, NULL), 0);
        for (size_t b = 0; b < nb; b++) {
            double a = vm_quat_angle_between(got[b].q, truth[b].q) * 180 / M_PI;
            double d = vm_dist(got[b].p, truth[b].p);
            sq_ang[b] += a * a;
            sq_pos[b] += d * d;
        }
    }
    static const char *const mnames[] = {"walk", "twist", "rom", "run"};
    printf("solver on synthetic %s (%s, %zu bones, %zu markers, noise %.2f mm, %zu frames):\n",
           (size_t)motion < 4 ? mnames[motion] : "?", label, nb, nm, noise, frames);
    printf("  %-12s %-8s %7s %9s %9s\n", "bone", "role", "markers", "rms_deg", "rms_mm");
    walk_errors e = {0, 0, 0, 0, 0, 0};
    for (size_t b = 0; b < nb; b++) {
        double ra = sqrt(sq_ang[b] / (double)frames), rp = sqrt(sq_pos[b] / (double)frames);
        int own = 0;
        for (size_t m = 0; m < nm; m++)
            own += s->markers[m].bone == (int)b;
        const char *role = solver_synth_bone_role(sy, b, NULL);
        printf("  %-12s %-8s %7d %9.3f %9.3f%s\n", s->bones[b].name, role, own, ra, rp,
               own ? "" : "  (no markers: not counted)");
        if (!own)
            continue;
        bool hand = !strcmp(role, "hand");
        double *wd = hand ? &e.hand_deg : is_arm(role) ? &e.arm_deg : &e.body_deg;
        double *wm = hand ? &e.hand_mm : is_arm(role) ? &e.arm_mm : &e.body_mm;
        *wd = fmax(*wd, ra);
        *wm = fmax(*wm, rp);
    }
    printf("  worst: body %.3f deg %.3f mm, arms %.3f deg %.3f mm, hands %.3f deg %.3f mm\n",
           e.body_deg, e.body_mm, e.arm_deg, e.arm_mm, e.hand_deg, e.hand_mm);
    free(xyz);
    free(truth);
    free(got);
    free(sq_ang);
    free(sq_pos);
    solver_free(slv);
    solver_synth_free(sy);
    return e;
}

static void test_solver_recovers_synthetic_walk_of_code_subject(void **state)
{
    (void)state;
    solver_subject *s = code_subject();
    /* four markers on every bone: the done-criterion holds everywhere */
    walk_errors e = solve_motion(s, "subject built in code", SOLVER_SYNTH_WALK, 0.5);
    assert_true(e.body_deg <= 1.0 && e.arm_deg <= 1.0 && e.hand_deg <= 1.0);
    assert_true(e.body_mm <= 2.0 && e.arm_mm <= 2.0 && e.hand_mm <= 2.0);
    /* noise-free: exact */
    e = solve_motion(s, "subject built in code", SOLVER_SYNTH_WALK, 0.0);
    assert_true(e.body_deg <= 1e-6 && e.arm_deg <= 1e-6 && e.hand_deg <= 1e-6);
    assert_true(e.body_mm <= 1e-6 && e.arm_mm <= 1e-6 && e.hand_mm <= 1e-6);
    solver_subject_free(s);
}

/* The Plug-in Gait marker set on the full body: the done-criterion (1 deg,
 * 2 mm RMS per bone at 0.5 mm noise) for every bone with markers. The arms
 * rely on the two-point rules: the ulna (WRB) and hand (FIN) turn about
 * their joint's flexion axis first, the humerus rolls by the hinge law from
 * the forearm's WRB, the radius by WRB against its rest vector. */
static void check_pig_walk(const solver_subject *s, const char *label)
{
    walk_errors e = solve_motion(s, label, SOLVER_SYNTH_WALK, 0.5);
    assert_true(e.body_deg <= 1.0);
    assert_true(e.body_mm <= 2.0);
    assert_true(e.arm_deg <= 1.0);
    assert_true(e.arm_mm <= 2.0);
    assert_true(e.hand_deg <= 1.0);
    assert_true(e.hand_mm <= 2.0);
}

/* Forearm twist (+-80 deg pronation) and range of motion (shoulder circles,
 * knee to 100 deg): the same bounds for everything but the hands. A hand
 * with one marker (FIN) and the wrist anchor has two points: its radial/
 * ulnar deviation and its roll cannot be told apart, so the hands are held
 * to a looser bound. */
static void test_solver_follows_twist_and_range_of_motion(void **state)
{
    (void)state;
    solver_subject *s = file_subject(GENERIC_MODEL);
    if (!s) {
        fprintf(stderr, "skip: %s absent\n", GENERIC_MODEL);
        skip();
    }
    const solver_synth_motion motions[2] = {SOLVER_SYNTH_TWIST, SOLVER_SYNTH_ROM};
    for (int k = 0; k < 2; k++) {
        walk_errors e = solve_motion(s, GENERIC_MODEL, motions[k], 0.5);
        assert_true(e.body_deg <= 1.0);
        assert_true(e.body_mm <= 2.0);
        assert_true(e.arm_deg <= 1.0);
        assert_true(e.arm_mm <= 2.0);
        assert_true(e.hand_deg <= 5.0);
        assert_true(e.hand_mm <= 2.0);
    }
    solver_subject_free(s);
}

static void test_solver_recovers_synthetic_walk_of_calibrated_full_body(void **state)
{
    (void)state;
    TD_REQUIRE();
    solver_subject *s = calibrated_subject();
    if (!s) {
        fprintf(stderr, "skip: Static_trial.c3d absent under %s\n", td_dir());
        skip();
    }
    check_pig_walk(s, "calibrated from pyCGM Static_trial.c3d");
    solver_subject_free(s);
}

static void test_solver_recovers_synthetic_walk_of_generic_model(void **state)
{
    (void)state;
    solver_subject *s = file_subject(GENERIC_MODEL);
    if (!s) {
        fprintf(stderr, "skip: %s absent\n", GENERIC_MODEL);
        skip();
    }
    check_pig_walk(s, GENERIC_MODEL);
    solver_subject_free(s);
}

/* ------------------------------------------------------ bonecap synth --- */

static int run_cmd(int argc, const char *const *argv)
{
    char **v = malloc((size_t)argc * sizeof *v);
    assert_non_null(v);
    for (int i = 0; i < argc; i++)
        v[i] = (char *)argv[i];
    int rc = cmd_synth(argc, v);
    free(v);
    return rc;
}

static void test_cmd_synth_writes_c3d_and_truth_that_match_the_generator(void **state)
{
    (void)state;
    char tmp[] = "/tmp/bonecap_test_synth_XXXXXX";
    assert_non_null(mkdtemp(tmp));
    char model[256], out[256], c3d[300], truth_path[300];
    snprintf(model, sizeof model, "%s/model.json", tmp);
    snprintf(out, sizeof out, "%s/a/b", tmp); /* created by the command */
    snprintf(c3d, sizeof c3d, "%s/walk.c3d", out);
    snprintf(truth_path, sizeof truth_path, "%s/walk_truth.ndjson", out);
    solver_subject *s = code_subject();
    char *json = solver_subject_dump(s);
    assert_non_null(json);
    FILE *f = fopen(model, "w");
    assert_non_null(f);
    assert_int_equal(fputs(json, f) >= 0, 1);
    assert_int_equal(fclose(f), 0);
    free(json);

    const char *argv[] = {"synth", "--model", model, "--motion",   "walk", "--seconds",
                          "0.5",   "--rate",  "100", "--noise-mm", "0.5",  "--occlude",
                          "0.1",   "--seed",  "9",   "-o",         out,    "--quiet"};
    assert_int_equal(run_cmd(sizeof argv / sizeof argv[0], argv), 0);

    /* the C3D holds exactly what the generator gives for the same options */
    size_t len;
    uint8_t *buf = (uint8_t *)tu_slurp(NULL, c3d, &len);
    proto_trial *t = NULL;
    assert_int_equal(proto_c3d_read(buf, len, 0, &t, NULL), 0);
    free(buf);
    assert_int_equal(t->nframes, 50);
    assert_int_equal(t->first_frame, 1);
    assert_double_near(t->rate, 100, 0, "rate");
    assert_int_equal(t->npoints, s->nmarkers);
    assert_int_equal(t->nsubjects, 1);
    assert_string_equal(t->subject_names[0], "synthetic");
    for (size_t m = 0; m < s->nmarkers; m++)
        assert_string_equal(t->names[m], s->markers[m].name);

    solver_synth *sy = make_synth(s, SOLVER_SYNTH_WALK, 0.5, 0, 0.1, 0, 9);
    double *xyz = malloc(s->nmarkers * 3 * sizeof *xyz);
    solver_pose *tr = malloc(50 * s->nbones * sizeof *tr);
    assert_true(xyz && tr);
    size_t missing = 0;
    for (size_t fr = 0; fr < 50; fr++) {
        assert_int_equal(solver_synth_next(sy, xyz, tr + fr * s->nbones), 0);
        for (size_t m = 0; m < s->nmarkers; m++) {
            const float *got = proto_trial_xyz(t, fr, m);
            for (int k = 0; k < 3; k++) {
                double want = xyz[3 * m + k];
                if (isnan(want))
                    assert_true(isnan(got[k]));
                else
                    assert_double_near(got[k], want, 1e-4 * fabs(want) + 1e-3, "C3D coordinate");
            }
            missing += isnan(xyz[3 * m]);
        }
    }
    assert_true(missing > 0);

    /* one frame object per line with the exact poses, frame numbers from 1 */
    buf = (uint8_t *)tu_slurp(NULL, truth_path, &len);
    size_t lines = 0;
    char *save = NULL;
    for (char *line = strtok_r((char *)buf, "\n", &save); line;
         line = strtok_r(NULL, "\n", &save)) {
        json_error_t jerr;
        json_t *o = json_loads(line, 0, &jerr);
        assert_non_null(o);
        assert_string_equal(json_string_value(json_object_get(o, "type")), "frame");
        assert_int_equal(json_integer_value(json_object_get(o, "frame")), (json_int_t)lines + 1);
        json_t *sub = json_array_get(json_object_get(o, "subjects"), 0);
        assert_string_equal(json_string_value(json_object_get(sub, "name")), "synthetic");
        json_t *bones = json_object_get(sub, "bones");
        assert_int_equal(json_array_size(bones), s->nbones);
        for (size_t b = 0; b < s->nbones; b++) {
            json_t *jb = json_array_get(bones, b);
            const solver_pose *P = &tr[lines * s->nbones + b];
            assert_string_equal(json_string_value(json_object_get(jb, "name")), s->bones[b].name);
            assert_string_equal(json_string_value(json_object_get(jb, "state")), "tracked");
            assert_int_equal(json_integer_value(json_object_get(jb, "markers")), P->markers);
            for (int k = 0; k < 3; k++)
                assert_double_near(json_number_value(json_array_get(json_object_get(jb, "p"), k)),
                                   P->p[k], 0.0006, "truth p (3 decimals)");
            for (int k = 0; k < 4; k++)
                assert_double_near(json_number_value(json_array_get(json_object_get(jb, "q"), k)),
                                   P->q[k], 1e-6, "truth q");
        }
        json_decref(o);
        lines++;
    }
    assert_int_equal(lines, 50);
    free(buf);
    free(xyz);
    free(tr);
    solver_synth_free(sy);
    proto_trial_free(t);

    /* misuse is exit status 2, naming the option */
    const char *bad_rate[] = {"synth", "--model", model, "--motion", "walk", "--seconds",
                              "1",     "--rate",  "0",   "-o",       out};
    assert_int_equal(run_cmd(sizeof bad_rate / sizeof bad_rate[0], bad_rate), 2);
    const char *bad_motion[] = {"synth", "--model", model, "--motion", "jog", "--seconds",
                                "1",     "--rate",  "100", "-o",       out};
    assert_int_equal(run_cmd(sizeof bad_motion / sizeof bad_motion[0], bad_motion), 2);
    const char *no_out[] = {"synth",     "--model", model,    "--motion", "rom",
                            "--seconds", "1",       "--rate", "100"};
    assert_int_equal(run_cmd(sizeof no_out / sizeof no_out[0], no_out), 2);
    const char *bad_occ[] = {"synth",  "--model", model,       "--motion", "rom", "--seconds", "1",
                             "--rate", "100",     "--occlude", "1",        "-o",  out};
    assert_int_equal(run_cmd(sizeof bad_occ / sizeof bad_occ[0], bad_occ), 2);
    const char *no_model[] = {"synth",    "--model", "/nonexistent/model.json",
                              "--motion", "rom",     "--seconds",
                              "1",        "--rate",  "100",
                              "-o",       out};
    assert_int_equal(run_cmd(sizeof no_model / sizeof no_model[0], no_model), 1);

    remove(c3d);
    remove(truth_path);
    rmdir(out);
    char ab[300];
    snprintf(ab, sizeof ab, "%s/a", tmp);
    rmdir(ab);
    remove(model);
    rmdir(tmp);
    solver_subject_free(s);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_config_check_rejects_out_of_range_values),
        cmocka_unit_test(test_bones_get_roles_and_sides_from_names),
        cmocka_unit_test(test_noise_free_markers_keep_rigid_bone_geometry),
        cmocka_unit_test(test_ground_truth_has_zero_joint_gaps),
        cmocka_unit_test(test_motions_reach_their_documented_ranges),
        cmocka_unit_test(test_noise_has_the_requested_sigma),
        cmocka_unit_test(test_occlusion_rate_matches_the_probability),
        cmocka_unit_test(test_skid_is_bounded_and_zero_when_off),
        cmocka_unit_test(test_same_seed_gives_the_same_bits),
        cmocka_unit_test(test_cmd_synth_writes_c3d_and_truth_that_match_the_generator),
        cmocka_unit_test(test_solver_recovers_synthetic_walk_of_code_subject),
        cmocka_unit_test(test_solver_recovers_synthetic_walk_of_calibrated_full_body),
        cmocka_unit_test(test_solver_recovers_synthetic_walk_of_generic_model),
        cmocka_unit_test(test_solver_follows_twist_and_range_of_motion),
    };
    return cmocka_run_group_tests_name("synth", tests, NULL, NULL);
}
