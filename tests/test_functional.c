/* test_functional.c - functional joint calibration (SCoRE, SARA, sphere and
 * circle fits) on synthetic range-of-motion sessions whose true centres and
 * axes are known, refusals of degenerate motion, and the skin-skid laws
 * (fitted from a session with known skid, checked on held-out frames). */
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

#include "solver/functional.h"
#include "solver/skid.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"
#include "tests/testutil.h"

#define GENERIC_MODEL "configs/models/pig_fullbody.json"
#define DEG (M_PI / 180.0)

/* Extra markers (technical clusters) so that thigh and shank can be posed
 * from their own markers for SCoRE/SARA proper. */
static const struct {
    const char *name, *bone;
    double pos[3];
} cluster_markers[] = {
    {"LTC1", "femur_l", {45, -150, -70}},  {"LTC2", "femur_l", {50, -260, -75}},
    {"LTC3", "femur_l", {-25, -205, -85}}, {"LSC1", "tibia_l", {40, -120, -60}},
    {"LSC2", "tibia_l", {45, -230, -55}},  {"LSC3", "tibia_l", {-20, -180, -65}},
};

static solver_subject *load_model(bool with_clusters)
{
    size_t len;
    char *txt = tu_slurp(NULL, GENERIC_MODEL, &len);
    json_error_t je;
    json_t *root = json_loadb(txt, len, 0, &je);
    free(txt);
    assert_non_null(root);
    if (with_clusters) {
        json_t *mk = json_object_get(root, "markers");
        for (size_t i = 0; i < sizeof cluster_markers / sizeof cluster_markers[0]; i++)
            json_array_append_new(
                mk, json_pack("{s:s,s:s,s:[f,f,f]}", "name", cluster_markers[i].name, "bone",
                              cluster_markers[i].bone, "pos", cluster_markers[i].pos[0],
                              cluster_markers[i].pos[1], cluster_markers[i].pos[2]));
    }
    char *out = json_dumps(root, JSON_COMPACT);
    json_decref(root);
    solver_subject *s = NULL;
    solver_error err;
    int rc = solver_subject_parse(out, strlen(out), GENERIC_MODEL, &s, &err);
    free(out);
    if (rc != 0)
        fail_msg("%s: %s: %s", err.source, err.path, err.msg);
    return s;
}

/* A recorded synthetic session: markers and truth per frame. */
typedef struct session {
    size_t n, nm, nb;
    double *xyz;        /* [n][nm][3] */
    solver_pose *truth; /* [n][nb] */
} session;

static session record(const solver_subject *s, double seconds, double skid_mm, double noise_mm,
                      uint64_t seed)
{
    solver_synth_config cfg;
    solver_synth_config_init(&cfg);
    cfg.motion = SOLVER_SYNTH_ROM;
    cfg.rate = 50;
    cfg.noise_mm = noise_mm;
    cfg.skid_mm = skid_mm;
    cfg.seed = seed;
    solver_synth *sy = NULL;
    assert_int_equal(solver_synth_new(s, &cfg, &sy), 0);
    session ss = {(size_t)(seconds * cfg.rate), s->nmarkers, s->nbones, NULL, NULL};
    ss.xyz = malloc(ss.n * ss.nm * 3 * sizeof *ss.xyz);
    ss.truth = malloc(ss.n * ss.nb * sizeof *ss.truth);
    assert_non_null(ss.xyz);
    assert_non_null(ss.truth);
    for (size_t i = 0; i < ss.n; i++)
        assert_int_equal(solver_synth_next(sy, ss.xyz + 3 * ss.nm * i, ss.truth + ss.nb * i), 0);
    solver_synth_free(sy);
    return ss;
}

static void session_free(session *ss)
{
    free(ss->xyz);
    free(ss->truth);
}

/* Rigid fit of bone b's own markers in every frame into R[n][9], t[n][3]
 * (NaN when fewer than three are seen). */
static void fit_bone(const solver_subject *s, const session *ss, int b, double *R, double *t)
{
    size_t nm = s->nmarkers;
    double *a = malloc(nm * 3 * sizeof *a), *w = malloc(nm * 3 * sizeof *w),
           *wt = malloc(nm * sizeof *wt), *work = malloc(solver_rigid_work_size() * sizeof *work);
    assert_true(a && w && wt && work);
    for (size_t i = 0; i < ss->n; i++) {
        size_t k = 0;
        for (size_t m = 0; m < nm; m++) {
            const double *x = ss->xyz + 3 * (i * nm + m);
            if (s->markers[m].bone != b || !vm_isfinite3(x))
                continue;
            vm_copy(a + 3 * k, s->markers[m].pos);
            vm_copy(w + 3 * k, x);
            wt[k++] = 1;
        }
        if (k < 3 || solver_rigid_fit(a, w, wt, k, R + 9 * i, t + 3 * i, work) != 0) {
            for (int j = 0; j < 9; j++)
                R[9 * i + j] = NAN;
            t[3 * i] = t[3 * i + 1] = t[3 * i + 2] = NAN;
        }
    }
    free(a);
    free(w);
    free(wt);
    free(work);
}

/* Poses of bone b from the truth. */
static void truth_bone(const session *ss, int b, double *R, double *t)
{
    for (size_t i = 0; i < ss->n; i++) {
        const solver_pose *p = &ss->truth[i * ss->nb + (size_t)b];
        vm_quat_to_mat(R + 9 * i, p->q);
        vm_copy(t + 3 * i, p->p);
    }
}

/* The child's markers, [n][m][3]. Returns m. */
static size_t child_markers(const solver_subject *s, const session *ss, int b, const char *only,
                            double *out)
{
    size_t k = 0;
    for (size_t m = 0; m < s->nmarkers; m++) {
        if (s->markers[m].bone != b || (only && !strstr(only, s->markers[m].name)))
            continue;
        k++;
    }
    size_t j = 0;
    for (size_t m = 0; m < s->nmarkers; m++) {
        if (s->markers[m].bone != b || (only && !strstr(only, s->markers[m].name)))
            continue;
        for (size_t i = 0; i < ss->n; i++)
            vm_copy(out + 3 * (i * k + j), ss->xyz + 3 * (i * s->nmarkers + m));
        j++;
    }
    return k;
}

typedef struct pair {
    solver_subject *s;
    session ss;
    int parent, child;
    double *Rp, *tp, *Rc, *tc;
} pair;

static pair pair_new(const char *child, bool clusters, double seconds, double skid, double noise)
{
    pair p;
    p.s = load_model(clusters);
    p.child = solver_subject_bone_find(p.s, child);
    assert_true(p.child > 0);
    p.parent = p.s->bones[p.child].parent;
    p.ss = record(p.s, seconds, skid, noise, 7);
    p.Rp = malloc(p.ss.n * 9 * sizeof(double));
    p.Rc = malloc(p.ss.n * 9 * sizeof(double));
    p.tp = malloc(p.ss.n * 3 * sizeof(double));
    p.tc = malloc(p.ss.n * 3 * sizeof(double));
    assert_true(p.Rp && p.Rc && p.tp && p.tc);
    return p;
}

static void pair_free(pair *p)
{
    free(p->Rp);
    free(p->Rc);
    free(p->tp);
    free(p->tc);
    session_free(&p->ss);
    solver_subject_free(p->s);
}

static void print_res(const char *what, const solver_func_result *r, double err_mm, double err_deg)
{
    print_message("%s: %.2f mm from truth, axis %.2f deg, rms %.2f mm, rom %.1f deg, cond %.3g, "
                  "%zu frames\n",
                  what, err_mm, err_deg, r->rms_mm, r->rom_deg, r->cond, r->nframes);
}

/* ------------------------------------------------------------- SCoRE --- */

static void score_hip(double skid, double tol_mm)
{
    pair p = pair_new("femur_l", true, 12, skid, 0.5);
    fit_bone(p.s, &p.ss, p.parent, p.Rp, p.tp);
    fit_bone(p.s, &p.ss, p.child, p.Rc, p.tc);
    solver_func_result r;
    solver_error err;
    int rc = solver_score(p.Rp, p.tp, p.Rc, p.tc, p.ss.n, &r, &err);
    if (rc != 0)
        fail_msg("solver_score: %s", err.msg);
    const double *want = p.s->bones[p.child].joint_in_parent;
    double zero[3] = {0, 0, 0};
    double e = vm_dist(r.c_parent, want), ec = vm_dist(r.c_child, zero);
    print_res(skid > 0 ? "SCoRE hip (skid 10 mm)" : "SCoRE hip", &r, e, 0);
    print_message("  child-frame centre %.2f mm from the truth\n", ec);
    assert_true(e < tol_mm);
    assert_true(ec < (skid > 0 ? 3 * tol_mm : tol_mm)); /* the cluster itself skids */
    assert_true(r.rom_deg > 40);
    assert_true(r.rms_mm < (skid > 0 ? 10 : 1.5));
    pair_free(&p);
}

static void test_score_finds_the_hip_centre(void **st)
{
    (void)st;
    score_hip(0, 2);
}

static void test_score_finds_the_hip_centre_under_skid(void **st)
{
    (void)st;
    score_hip(10, 5);
}

static void test_score_refuses_a_hinge_and_too_little_motion(void **st)
{
    (void)st;
    pair p = pair_new("tibia_l", true, 12, 0, 0.5);
    fit_bone(p.s, &p.ss, p.parent, p.Rp, p.tp);
    fit_bone(p.s, &p.ss, p.child, p.Rc, p.tc);
    solver_func_result r;
    memset(&r, 0x5a, sizeof r);
    solver_func_result keep = r;
    solver_error err;
    assert_int_equal(solver_score(p.Rp, p.tp, p.Rc, p.tc, p.ss.n, &r, &err), SOLVER_ESINGULAR);
    print_message("hinge to SCoRE: %s\n", err.msg);
    assert_non_null(strstr(err.msg, "condition number"));
    assert_memory_equal(&r, &keep, sizeof r);
    /* the hip over 0.4 s: too little motion */
    pair h = pair_new("femur_l", true, 0.4, 0, 0.5);
    fit_bone(h.s, &h.ss, h.parent, h.Rp, h.tp);
    fit_bone(h.s, &h.ss, h.child, h.Rc, h.tc);
    assert_int_equal(solver_score(h.Rp, h.tp, h.Rc, h.tc, h.ss.n, &r, &err), SOLVER_ESINGULAR);
    print_message("0.4 s of hip motion: %s\n", err.msg);
    assert_non_null(strstr(err.msg, "deg"));
    /* too few frames */
    assert_int_equal(solver_score(h.Rp, h.tp, h.Rc, h.tc, 5, &r, &err), SOLVER_ESINGULAR);
    assert_non_null(strstr(err.msg, "5 frames"));
    assert_int_equal(solver_score(NULL, h.tp, h.Rc, h.tc, 5, &r, &err), SOLVER_EINVAL);
    assert_memory_equal(&r, &keep, sizeof r);
    pair_free(&h);
    pair_free(&p);
}

/* -------------------------------------------------------------- SARA --- */

static double axis_err_deg(const double a[3], const double b[3])
{
    double c = fabs(vm_dot(a, b)) / (vm_norm(a) * vm_norm(b));
    return acos(c > 1 ? 1 : c) / DEG;
}

static void sara_knee(double skid, double tol_deg, double tol_mm)
{
    pair p = pair_new("tibia_l", true, 12, skid, 0.5);
    fit_bone(p.s, &p.ss, p.parent, p.Rp, p.tp);
    fit_bone(p.s, &p.ss, p.child, p.Rc, p.tc);
    const solver_bone *tb = &p.s->bones[p.child];
    solver_func_result r;
    solver_error err;
    int rc = solver_sara(p.Rp, p.tp, p.Rc, p.tc, p.ss.n, tb->joint_in_parent, &r, &err);
    if (rc != 0)
        fail_msg("solver_sara: %s", err.msg);
    /* flexion is about the tibia's z */
    double zc[3] = {0, 0, 1}, zp[3];
    vm_quat_rotate(zp, tb->rest_q_rel, zc);
    double ea = axis_err_deg(r.axis_child, zc), eap = axis_err_deg(r.axis_parent, zp);
    double e = vm_dist(r.c_parent, tb->joint_in_parent);
    print_res(skid > 0 ? "SARA knee (skid 10 mm)" : "SARA knee", &r, e, ea);
    assert_true(ea < tol_deg);
    assert_true(eap < tol_deg);
    assert_true(e < tol_mm);
    assert_true(r.rom_deg > 80 && r.rom_deg < 110); /* 0..100 deg */
    pair_free(&p);
}

static void test_sara_finds_the_knee_axis(void **st)
{
    (void)st;
    sara_knee(0, 1, 3);
}

static void test_sara_finds_the_knee_axis_under_skid(void **st)
{
    (void)st;
    sara_knee(10, 4, 8);
}

static void test_sara_refuses_too_little_motion(void **st)
{
    (void)st;
    pair p = pair_new("tibia_l", true, 0.4, 0, 0.5);
    fit_bone(p.s, &p.ss, p.parent, p.Rp, p.tp);
    fit_bone(p.s, &p.ss, p.child, p.Rc, p.tc);
    solver_func_result r;
    solver_error err;
    assert_int_equal(solver_sara(p.Rp, p.tp, p.Rc, p.tc, p.ss.n, NULL, &r, &err), SOLVER_ESINGULAR);
    print_message("0.4 s of knee motion: %s\n", err.msg);
    assert_non_null(strstr(err.msg, "spans"));
    pair_free(&p);
}

/* ----------------------------------------- marker-only variants (PiG) --- */

static void test_sphere_finds_the_hip_from_two_thigh_markers(void **st)
{
    (void)st;
    pair p = pair_new("femur_l", false, 12, 0, 0.5);
    fit_bone(p.s, &p.ss, p.parent, p.Rp, p.tp);
    double *xyz = malloc(p.ss.n * 8 * 3 * sizeof *xyz);
    assert_non_null(xyz);
    size_t m = child_markers(p.s, &p.ss, p.child, NULL, xyz);
    assert_int_equal(m, 2);
    solver_func_result r;
    solver_error err;
    int rc = solver_sphere_centre(p.Rp, p.tp, xyz, p.ss.n, m, &r, &err);
    if (rc != 0)
        fail_msg("solver_sphere_centre: %s", err.msg);
    double e = vm_dist(r.c_parent, p.s->bones[p.child].joint_in_parent);
    print_res("sphere hip (LTHI, LKNE)", &r, e, 0);
    assert_true(e < 3);
    assert_true(r.rms_mm < 1.5);
    /* a hinge's markers move in a plane: refused */
    pair k = pair_new("tibia_l", false, 12, 0, 0.5);
    truth_bone(&k.ss, k.parent, k.Rp, k.tp);
    m = child_markers(k.s, &k.ss, k.child, NULL, xyz);
    assert_int_equal(solver_sphere_centre(k.Rp, k.tp, xyz, k.ss.n, m, &r, &err), SOLVER_ESINGULAR);
    print_message("knee markers to the sphere fit: %s\n", err.msg);
    free(xyz);
    pair_free(&k);
    pair_free(&p);
}

static void circle_knee(double skid, double tol_deg, double tol_mm)
{
    pair p = pair_new("tibia_l", false, 12, skid, 0.5);
    truth_bone(&p.ss, p.parent, p.Rp, p.tp);
    double *xyz = malloc(p.ss.n * 8 * 3 * sizeof *xyz);
    assert_non_null(xyz);
    size_t m = child_markers(p.s, &p.ss, p.child, NULL, xyz);
    assert_int_equal(m, 2);
    const solver_bone *tb = &p.s->bones[p.child];
    solver_func_result r;
    solver_error err;
    int rc = solver_circle_axis(p.Rp, p.tp, xyz, p.ss.n, m, tb->joint_in_parent, &r, &err);
    if (rc != 0)
        fail_msg("solver_circle_axis: %s", err.msg);
    double zc[3] = {0, 0, 1}, zp[3];
    vm_quat_rotate(zp, tb->rest_q_rel, zc);
    double ea = axis_err_deg(r.axis_parent, zp), e = vm_dist(r.c_parent, tb->joint_in_parent);
    print_res(skid > 0 ? "circle knee (LTIB, LANK; skid 10 mm)" : "circle knee (LTIB, LANK)", &r, e,
              ea);
    assert_true(ea < tol_deg);
    assert_true(e < tol_mm);
    free(xyz);
    pair_free(&p);
}

static void test_circle_finds_the_knee_axis_from_two_shank_markers(void **st)
{
    (void)st;
    circle_knee(0, 1, 2);
    circle_knee(10, 5, 10);
}

static void test_circle_refuses_a_ball_joint_and_no_motion(void **st)
{
    (void)st;
    pair p = pair_new("femur_l", false, 12, 0, 0.5);
    truth_bone(&p.ss, p.parent, p.Rp, p.tp);
    double *xyz = malloc(p.ss.n * 8 * 3 * sizeof *xyz);
    assert_non_null(xyz);
    size_t m = child_markers(p.s, &p.ss, p.child, NULL, xyz);
    solver_func_result r;
    solver_error err;
    assert_int_equal(solver_circle_axis(p.Rp, p.tp, xyz, p.ss.n, m, NULL, &r, &err),
                     SOLVER_ESINGULAR);
    print_message("hip markers to the circle fit: %s\n", err.msg);
    assert_non_null(strstr(err.msg, "not a hinge"));
    pair_free(&p);
    pair k = pair_new("tibia_l", false, 0.3, 0, 0.5);
    truth_bone(&k.ss, k.parent, k.Rp, k.tp);
    m = child_markers(k.s, &k.ss, k.child, NULL, xyz);
    assert_int_equal(solver_circle_axis(k.Rp, k.tp, xyz, k.ss.n, m, NULL, &r, &err),
                     SOLVER_ESINGULAR);
    print_message("0.3 s of knee markers: %s\n", err.msg);
    free(xyz);
    pair_free(&k);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_score_finds_the_hip_centre),
        cmocka_unit_test(test_score_finds_the_hip_centre_under_skid),
        cmocka_unit_test(test_score_refuses_a_hinge_and_too_little_motion),
        cmocka_unit_test(test_sara_finds_the_knee_axis),
        cmocka_unit_test(test_sara_finds_the_knee_axis_under_skid),
        cmocka_unit_test(test_sara_refuses_too_little_motion),
        cmocka_unit_test(test_sphere_finds_the_hip_from_two_thigh_markers),
        cmocka_unit_test(test_circle_finds_the_knee_axis_from_two_shank_markers),
        cmocka_unit_test(test_circle_refuses_a_ball_joint_and_no_motion),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
