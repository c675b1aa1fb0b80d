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
#include <unistd.h>

#include <cmocka.h>

#include <jansson.h>

#include "solver/functional.h"
#include "solver/skid.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "protocol/trial.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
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
    if (isfinite(r->rom2_deg))
        print_message("  motion about a second axis %.1f deg\n", r->rom2_deg);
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

/* --------------------------------------------------------- skid laws --- */

/* RMS over frames and markers of bone-local offsets from the static
 * positions: observed (truth poses) vs the law's prediction. */
static void skid_errors(const solver_subject *s, const solver_skid *k, const session *ss,
                        const char *bone, double *before, double *after)
{
    int b = solver_subject_bone_find(s, bone);
    double *pos = malloc(s->nmarkers * 3 * sizeof *pos);
    assert_non_null(pos);
    double sb = 0, sa = 0;
    size_t cnt = 0;
    for (size_t i = 0; i < ss->n; i++) {
        const solver_pose *P = ss->truth + i * ss->nb;
        solver_skid_positions(k, P, pos);
        for (size_t m = 0; m < s->nmarkers; m++) {
            const double *x = ss->xyz + 3 * (i * ss->nm + m);
            if (s->markers[m].bone != b || !vm_isfinite3(x))
                continue;
            double w[3], l[3], qc[4];
            vm_sub(w, x, P[b].p);
            vm_quat_conj(qc, P[b].q);
            vm_quat_rotate(l, qc, w);
            sb += vm_dist(l, s->markers[m].pos) * vm_dist(l, s->markers[m].pos);
            sa += vm_dist(l, pos + 3 * m) * vm_dist(l, pos + 3 * m);
            cnt++;
        }
    }
    free(pos);
    *before = sqrt(sb / (double)cnt);
    *after = sqrt(sa / (double)cnt);
}

static void test_skid_laws_fitted_on_true_poses_predict_held_out_skid(void **st)
{
    (void)st;
    solver_subject *s = load_model(false);
    session fit = record(s, 20, 12, 0.5, 3);
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    solver_skid_fit_stat *stat = calloc(s->nmarkers, sizeof *stat);
    assert_non_null(stat);
    solver_error err;
    assert_int_equal(solver_skid_fit(s, fit.n, fit.truth, fit.xyz, &cfg, stat, &err), 0);
    int lthi = solver_subject_marker_find(s, "LTHI");
    print_message("fit LTHI: %zu frames, %zu terms, %.2f -> %.2f mm\n", stat[lthi].frames,
                  stat[lthi].terms, stat[lthi].rms_before, stat[lthi].rms_after);
    assert_true(stat[lthi].frames == fit.n);
    assert_true(stat[lthi].terms >= 3);
    /* the laws survive a dump and parse */
    char *txt = solver_subject_dump(s);
    assert_non_null(txt);
    assert_non_null(strstr(txt, "\"skid\""));
    solver_subject *s2 = NULL;
    assert_int_equal(solver_subject_parse(txt, strlen(txt), "dump", &s2, &err), 0);
    free(txt);
    solver_skid *k = NULL;
    int rc = solver_skid_new(s2, &k, &err);
    if (rc != 0)
        fail_msg("solver_skid_new: %s: %s", err.path, err.msg);
    assert_true(solver_skid_count(k) >= 20);
    /* held out: the 20 s after the fitted ones, same skid (same seed), noise-free */
    session all = record(s2, 40, 12, 0, 3);
    session test = {all.n - fit.n, all.nm, all.nb, all.xyz + fit.n * all.nm * 3,
                    all.truth + fit.n * all.nb};
    const char *bones[] = {"femur_l", "tibia_l", "humerus_r", "torso", "pelvis"};
    for (size_t i = 0; i < sizeof bones / sizeof bones[0]; i++) {
        double before, after;
        skid_errors(s2, k, &test, bones[i], &before, &after);
        print_message("skid %-9s held out: %.2f mm RMS -> %.2f mm with the laws\n", bones[i],
                      before, after);
        assert_true(before > 1.5);
        /* the torso's markers depend on four joints (12 angles): its law
         * generalises least (0.93 of 1.73 mm as measured) */
        assert_true(after < (i == 3 ? 0.6 : 0.25) * before);
    }
    solver_skid_free(k);
    session_free(&all);
    session_free(&fit);
    free(stat);
    solver_subject_free(s2);
    solver_subject_free(s);
}

/* The torso posed from its five markers at the law's positions against the
 * static ones, at held-out frames: the bone error falls. */
static void test_skid_positions_reduce_the_bone_error_of_a_rigid_fit(void **st)
{
    (void)st;
    solver_subject *s = load_model(false);
    session fit = record(s, 20, 12, 0.5, 5);
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    solver_error err;
    assert_int_equal(solver_skid_fit(s, fit.n, fit.truth, fit.xyz, &cfg, NULL, &err), 0);
    solver_skid *k = NULL;
    assert_int_equal(solver_skid_new(s, &k, &err), 0);
    session all = record(s, 30, 12, 0.5, 5); /* the 10 s after the fitted ones */
    session test = {all.n - fit.n, all.nm, all.nb, all.xyz + fit.n * all.nm * 3,
                    all.truth + fit.n * all.nb};
    int b = solver_subject_bone_find(s, "torso");
    double *pos = malloc(s->nmarkers * 3 * sizeof *pos), a[2][8 * 3], w[8 * 3], wt[8];
    double *work = malloc(solver_rigid_work_size() * sizeof *work);
    assert_true(pos && work);
    double se[2] = {0, 0}, sd[2] = {0, 0};
    for (size_t i = 0; i < test.n; i++) {
        const solver_pose *P = test.truth + i * test.nb;
        solver_skid_positions(k, P, pos);
        size_t n = 0;
        for (size_t m = 0; m < s->nmarkers && n < 8; m++) {
            const double *x = test.xyz + 3 * (i * test.nm + m);
            if (s->markers[m].bone != b || !vm_isfinite3(x))
                continue;
            vm_copy(a[0] + 3 * n, s->markers[m].pos);
            vm_copy(a[1] + 3 * n, pos + 3 * m);
            vm_copy(w + 3 * n, x);
            wt[n++] = 1;
        }
        for (int v = 0; v < 2; v++) {
            double R[9], t[3], q[4];
            assert_int_equal(solver_rigid_fit(a[v], w, wt, n, R, t, work), 0);
            vm_mat_to_quat(q, R);
            se[v] += vm_dist(t, P[b].p) * vm_dist(t, P[b].p);
            double ang = vm_quat_angle_between(q, P[b].q) / DEG;
            sd[v] += ang * ang;
        }
    }
    for (int v = 0; v < 2; v++) {
        se[v] = sqrt(se[v] / (double)test.n);
        sd[v] = sqrt(sd[v] / (double)test.n);
    }
    print_message("torso rigid fit: static positions %.2f mm / %.2f deg, skid laws %.2f mm / "
                  "%.2f deg RMS\n",
                  se[0], sd[0], se[1], sd[1]);
    assert_true(se[1] < 0.7 * se[0]);
    assert_true(sd[1] < 0.7 * sd[0]);
    free(pos);
    free(work);
    solver_skid_free(k);
    session_free(&all);
    session_free(&fit);
    solver_subject_free(s);
}

static void test_skid_new_rejects_bad_laws_and_ignores_name_lists(void **st)
{
    (void)st;
    solver_subject *s = load_model(false);
    int b = solver_subject_bone_find(s, "femur_l");
    solver_skid *k = NULL;
    solver_error err;
    struct {
        const char *json, *msg;
    } cases[] = {
        {"{\"skid\":{\"markers\":{\"LASI\":{\"terms\":[]}}}}", "not a marker of bone femur_l"},
        {"{\"skid\":{\"markers\":{\"LTHI\":{}}}}", "needs \"terms\""},
        {"{\"skid\":{\"markers\":{\"LTHI\":{\"terms\":[{\"joint\":\"pelvis\",\"angle\":"
         "\"flexion\"}]}}}}",
         "not a bone with a parent"},
        {"{\"skid\":{\"markers\":{\"LTHI\":{\"terms\":[{\"joint\":\"femur_l\",\"angle\":"
         "\"twist\"}]}}}}",
         "not flexion"},
        {"{\"skid\":{\"markers\":{\"LTHI\":{\"terms\":[{\"joint\":\"femur_l\",\"angle\":"
         "\"flexion\",\"coef\":[[1,2,3]],\"range_deg\":[0,1]}]}}}}",
         "coef must be"},
        {"{\"skid\":{\"markers\":{\"LTHI\":{\"terms\":[{\"joint\":\"femur_l\",\"angle\":"
         "\"flexion\",\"coef\":[[1,2,3],[0,0,0]],\"range_deg\":[5,1]}]}}}}",
         "need lo <= hi"},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        free(s->bones[b].models_json);
        s->bones[b].models_json = strdup(cases[i].json);
        k = (solver_skid *)&err; /* must stay untouched */
        assert_int_equal(solver_skid_new(s, &k, &err), SOLVER_ESCHEMA);
        assert_ptr_equal(k, (solver_skid *)&err);
        if (!strstr(err.msg, cases[i].msg))
            fail_msg("case %zu: %s: %s", i, err.path, err.msg);
    }
    /* a good law: evaluated, clamped to its range */
    free(s->bones[b].models_json);
    s->bones[b].models_json =
        strdup("{\"skid\":{\"markers\":{\"LTHI\":{\"offset\":[1,0,0],\"terms\":[{\"joint\":"
               "\"tibia_l\",\"angle\":\"flexion\",\"coef\":[[10,0,0],[0,5,0]],\"range_deg\":[-"
               "57.29577951308232,0]}]}}}}");
    assert_int_equal(solver_skid_new(s, &k, &err), 0);
    assert_int_equal(solver_skid_count(k), 1);
    solver_pose *P = calloc(s->nbones, sizeof *P);
    double *pos = malloc(s->nmarkers * 3 * sizeof *pos);
    assert_true(P && pos);
    for (size_t i = 0; i < s->nbones; i++)
        memcpy(P[i].q_rel, s->bones[i].rest_q_rel, sizeof P[i].q_rel);
    int t = solver_subject_bone_find(s, "tibia_l"), m = solver_subject_marker_find(s, "LTHI");
    const double z[3] = {0, 0, 1};
    double J[4];
    vm_quat_axis_angle(J, z, -2.0); /* beyond the range: clamped to -1 rad */
    vm_quat_mul(P[t].q_rel, s->bones[t].rest_q_rel, J);
    solver_skid_positions(k, P, pos);
    const double *p0 = s->markers[m].pos;
    assert_true(fabs(pos[3 * m] - (p0[0] + 1 - 10)) < 1e-9);
    assert_true(fabs(pos[3 * m + 1] - (p0[1] + 5)) < 1e-9);
    assert_true(fabs(pos[3 * m + 2] - p0[2]) < 1e-9);
    int lkne = solver_subject_marker_find(s, "LKNE");
    assert_memory_equal(pos + 3 * lkne, s->markers[lkne].pos, 3 * sizeof(double));
    solver_skid_free(k);
    /* the placeholder form: a list of names declares no laws */
    free(s->bones[b].models_json);
    s->bones[b].models_json = strdup("{\"skid\":{\"sigma_mm\":4.5,\"markers\":[\"LTHI\"]}}");
    assert_int_equal(solver_skid_new(s, &k, &err), 0);
    assert_int_equal(solver_skid_count(k), 0);
    solver_skid_free(k);
    free(P);
    free(pos);
    solver_subject_free(s);
}

/* ------------------------------------------ the command, real and synthetic --- */

static const char *bonecap_bin;
#define CLI_DIR "/tmp/bonecap_test_functional"

static void cli_dir_fresh(void)
{
    tu_remove_tree(CLI_DIR);
    assert_int_equal(system("mkdir -p " CLI_DIR), 0);
}

/* Runs "bonecap ARGS" in CLI_DIR (stdout/stderr in CLI_DIR/out, err) and
 * fails with its stderr unless it exits with want. */
static void run_expect(int want, const char *fmt, ...)
{
    char args[1024], cmd[1800];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(args, sizeof args, fmt, ap);
    va_end(ap);
    snprintf(cmd, sizeof cmd, "%s %s", bonecap_bin, args);
    int rc = tu_run(cmd, CLI_DIR);
    if (rc != want) {
        char *e = tu_slurp(CLI_DIR, "err", NULL);
        fail_msg("%s: exit %d, want %d:\n%s", cmd, rc, want, e);
    }
}

static solver_subject *load_subject_file(const char *path)
{
    size_t len;
    char *txt = tu_slurp(NULL, path, &len);
    solver_subject *s = NULL;
    solver_error err;
    int rc = solver_subject_parse(txt, len, path, &s, &err);
    free(txt);
    if (rc != 0)
        fail_msg("%s: %s: %s", path, err.path, err.msg);
    return s;
}

static proto_trial *load_trial_file(const char *path)
{
    size_t len;
    char *buf = tu_slurp(NULL, path, &len);
    proto_trial *t = NULL;
    proto_error pe;
    int rc = proto_trial_read((const uint8_t *)buf, len, 0, &t, &pe);
    free(buf);
    if (rc != 0)
        fail_msg("%s: cannot read (%d)", path, rc);
    return t;
}

static const double *jip(const solver_subject *s, const char *bone)
{
    int b = solver_subject_bone_find(s, bone);
    assert_true(b > 0);
    return s->bones[b].joint_in_parent;
}

/* Mean over the trial of the stored point `label` in the pelvis frame of
 * subject s, the pelvis posed frame by frame by the local solver; the SD of
 * its distance from that mean in *sd_mm. */
static void pelvis_mean(const solver_subject *s, const proto_trial *t, const char *label,
                        double mean[3], double *sd_mm)
{
    long pt = proto_trial_point_find(t, NULL, label);
    if (pt < 0)
        fail_msg("%s not in the trial", label);
    size_t nm = s->nmarkers, k = 0;
    double *xyz = malloc(nm * 3 * sizeof *xyz);
    double *loc = malloc(t->nframes * 3 * sizeof *loc);
    solver_pose *poses = malloc(s->nbones * sizeof *poses);
    long *map = malloc(nm * sizeof *map);
    assert_true(xyz && loc && poses && map);
    for (size_t m = 0; m < nm; m++)
        map[m] = proto_trial_point_find(t, NULL, s->markers[m].name);
    solver *sv = NULL;
    assert_int_equal(solver_new(s, &sv), 0);
    int pel = solver_subject_bone_find(s, "pelvis");
    double sum[3] = {0, 0, 0};
    for (size_t i = 0; i < t->nframes; i++) {
        for (size_t m = 0; m < nm; m++) {
            const float *f = map[m] < 0 ? NULL : proto_trial_xyz(t, i, (size_t)map[m]);
            vm_set(xyz + 3 * m, f ? f[0] : NAN, f ? f[1] : NAN, f ? f[2] : NAN);
        }
        solver_solve(sv, xyz, (double)i / t->rate, poses, NULL);
        const float *f = proto_trial_xyz(t, i, (size_t)pt);
        if (poses[pel].state != SOLVER_TRACKED || !isfinite(f[0]))
            continue;
        double w[3] = {f[0], f[1], f[2]}, d[3], qc[4];
        vm_sub(d, w, poses[pel].p);
        vm_quat_conj(qc, poses[pel].q);
        vm_quat_rotate(loc + 3 * k, qc, d);
        vm_add(sum, sum, loc + 3 * k);
        k++;
    }
    assert_true(k >= t->nframes / 2);
    vm_scale(mean, sum, 1.0 / (double)k);
    double ss = 0;
    for (size_t i = 0; i < k; i++)
        ss += pow(vm_dist(loc + 3 * i, mean), 2);
    *sd_mm = sqrt(ss / (double)k);
    solver_free(sv);
    free(map);
    free(poses);
    free(loc);
    free(xyz);
}

/* BTKData FunctionalWalk.c3d: a subject calibrated from FunctionalStatic.c3d
 * (whose thigh and shank clusters join the femurs and tibias), then
 * calibrate rom on the walk. The walk's hip motion is mostly flexion, so
 * SCoRE refuses both hips; forced, it lands 55-60 mm from Vicon's own SCoRE
 * centres (RightHipCenterScore ...) along the flexion axis. The static
 * trial has no motion at all and is refused joint by joint. */
static void test_real_functional_walk_hips_refused_and_compared(void **state)
{
    (void)state;
    TD_REQUIRE();
    char st[1024], wk[1024];
    td_path(st, sizeof st, "c3d/BTKData/FunctionalStatic.c3d");
    td_path(wk, sizeof wk, "c3d/BTKData/FunctionalWalk.c3d");
    cli_dir_fresh();
    run_expect(0, "calibrate static %s --quiet -o " CLI_DIR "/fs.json", st);
    /* the static trial: no motion, every joint refused, exit 1 */
    run_expect(1, "calibrate rom %s --subject " CLI_DIR "/fs.json -o " CLI_DIR "/x.json", st);
    tu_assert_file_has(CLI_DIR, "err", "hip_l (femur_l, score): refused: range of motion 0.");
    tu_assert_file_has(CLI_DIR, "err", "knee_r (tibia_r, sara): refused: rotation about the axis");
    tu_assert_file_has(CLI_DIR, "err", "no joint could be calibrated");
    assert_int_equal(access(CLI_DIR "/x.json", F_OK), -1);
    /* the walk: hips refused for one-axis motion, knees by SARA */
    run_expect(0, "calibrate rom %s --subject " CLI_DIR "/fs.json -o " CLI_DIR "/fw.json", wk);
    tu_assert_file_has(CLI_DIR, "err",
                       "hip_l (femur_l, score): refused: motion mostly about one axis");
    tu_assert_file_has(CLI_DIR, "err",
                       "hip_r (femur_r, score): refused: motion mostly about one axis");
    tu_assert_file_has(CLI_DIR, "err", "2 joint(s) calibrated, 2 refused");
    /* forced */
    run_expect(0,
               "calibrate rom %s --subject " CLI_DIR "/fs.json --joints hip_l,hip_r "
               "--min-rom2-deg 0 -o " CLI_DIR "/forced.json",
               wk);
    solver_subject *reg = load_subject_file(CLI_DIR "/fs.json");
    solver_subject *fw = load_subject_file(CLI_DIR "/fw.json");
    solver_subject *fo = load_subject_file(CLI_DIR "/forced.json");
    proto_trial *t = load_trial_file(wk);
    static const char *const side[2] = {"femur_l", "femur_r"};
    static const char *const vic[2][3] = {
        {"LeftHipCenterScore", "LeftHipCenterGamage", "LeftHipCenterNM"},
        {"RightHipCenterScore", "RightHipCenterGamage", "RightHipCenterNM"}};
    double d_reg[2], d_forced[2];
    for (int k = 0; k < 2; k++) {
        /* refused: the hip is the regression one, unchanged */
        assert_true(vm_dist(jip(fw, side[k]), jip(reg, side[k])) < 1e-6);
        double v[3][3], sd[3];
        for (int m = 0; m < 3; m++)
            pelvis_mean(reg, t, vic[k][m], v[m], &sd[m]);
        d_reg[k] = vm_dist(jip(reg, side[k]), v[0]);
        d_forced[k] = vm_dist(jip(fo, side[k]), v[0]);
        print_message("%s: Vicon Score (sd %.1f mm) to regression %.1f mm, to our forced SCoRE "
                      "%.1f mm; Gamage %.1f, NM %.1f mm from Vicon Score\n",
                      side[k], sd[0], d_reg[k], d_forced[k], vm_dist(v[1], v[0]),
                      vm_dist(v[2], v[0]));
        /* Vicon's own methods agree within 17 mm of each other */
        assert_true(vm_dist(v[1], v[0]) < 17 && vm_dist(v[2], v[0]) < 17);
        /* forced SCoRE from gait is far off: the reason for the refusal */
        assert_true(d_forced[k] > 40 && d_forced[k] < 80);
        assert_true(d_forced[k] > d_reg[k] + 20);
    }
    assert_true(d_reg[0] < 35 && d_reg[1] < 8);
    proto_trial_free(t);
    solver_subject_free(fo);
    solver_subject_free(fw);
    solver_subject_free(reg);
    tu_remove_tree(CLI_DIR);
}

/* The generic model with bone b's origin moved by d (world mm, rest pose),
 * its markers and distal point re-expressed so that they stay put: a
 * subject whose joint centre is wrong by |d|. Written to path. */
static void write_shifted_model(const char *path, const char *const *bones, const double (*d)[3],
                                size_t nb)
{
    size_t len;
    char *txt = tu_slurp(NULL, GENERIC_MODEL, &len);
    json_error_t je;
    json_t *root = json_loadb(txt, len, 0, &je);
    free(txt);
    assert_non_null(root);
    solver_subject *s = load_model(false);
    for (size_t k = 0; k < nb; k++) {
        int b = solver_subject_bone_find(s, bones[k]);
        assert_true(b > 0);
        double qc[4], dl[3];
        vm_quat_conj(qc, s->bones[b].rest_q);
        vm_quat_rotate(dl, qc, d[k]);
        json_t *bj = json_array_get(json_object_get(root, "bones"), (size_t)b);
        assert_string_equal(json_string_value(json_object_get(bj, "name")), bones[k]);
        json_t *rp = json_object_get(json_object_get(bj, "rest"), "p");
        json_t *dist = json_object_get(bj, "distal");
        assert_true(json_is_array(rp) && json_is_array(dist));
        json_t *prox = json_object_get(bj, "proximal");
        double len2 = 0;
        for (size_t c = 0; c < 3; c++) {
            double nd = s->bones[b].distal[c] - dl[c];
            double pr = prox ? json_number_value(json_array_get(prox, c)) : 0;
            json_array_set_new(rp, c, json_real(s->bones[b].rest_p[c] + d[k][c]));
            json_array_set_new(dist, c, json_real(nd));
            len2 += (nd - pr) * (nd - pr);
        }
        json_object_set_new(bj, "length", json_real(sqrt(len2)));
        size_t i;
        json_t *mk;
        json_array_foreach(json_object_get(root, "markers"), i, mk)
        {
            if (strcmp(json_string_value(json_object_get(mk, "bone")), bones[k]))
                continue;
            json_t *pos = json_object_get(mk, "pos");
            for (size_t c = 0; c < 3; c++)
                json_array_set_new(pos, c,
                                   json_real(json_number_value(json_array_get(pos, c)) - dl[c]));
        }
    }
    solver_subject_free(s);
    assert_int_equal(json_dump_file(root, path, JSON_INDENT(1)), 0);
    json_decref(root);
}

/* bonecap calibrate rom through the binary on a synthetic rom session of
 * the generic model, with a subject whose left hip and right shoulder are
 * 20 mm off: exit 0, the subject written loads, those centres come back to
 * the truth, the rest stay; misuse exits 2, a trial without motion 1. */
static void test_cli_calibrate_rom_moves_joints_to_truth(void **state)
{
    (void)state;
    cli_dir_fresh();
    run_expect(0, "synth --model " GENERIC_MODEL " --motion rom --seconds 12 --rate 50 "
                  "--noise-mm 0.5 --seed 7 --quiet -o " CLI_DIR "/syn");
    static const char *const moved[2] = {"femur_l", "humerus_r"};
    static const double d[2][3] = {{12, -10, 13}, {-8, 15, 11}};
    write_shifted_model(CLI_DIR "/off.json", moved, d, 2);
    solver_subject *truth = load_model(false);
    solver_subject *off = load_subject_file(CLI_DIR "/off.json");
    for (int k = 0; k < 2; k++)
        assert_true(fabs(vm_dist(jip(off, moved[k]), jip(truth, moved[k])) - 20.0) < 0.5);
    run_expect(0, "calibrate rom " CLI_DIR "/syn/rom.c3d --subject " CLI_DIR "/off.json -o " CLI_DIR
                  "/out.json");
    tu_assert_file_has(CLI_DIR, "err", "8 joint(s) calibrated, 0 refused");
    tu_assert_file_has(CLI_DIR, "err", "hip_l      sphere");
    solver_subject *out = load_subject_file(CLI_DIR "/out.json");
    static const char *const all[] = {"femur_l", "femur_r", "humerus_l", "humerus_r",
                                      "tibia_l", "tibia_r", "ulna_l",    "ulna_r"};
    for (size_t k = 0; k < sizeof all / sizeof all[0]; k++) {
        double e_in = vm_dist(jip(off, all[k]), jip(truth, all[k]));
        double e_out = vm_dist(jip(out, all[k]), jip(truth, all[k]));
        print_message("%-10s %5.1f mm from truth -> %5.2f mm\n", all[k], e_in, e_out);
        assert_true(e_out < 2.0);
        int b = solver_subject_bone_find(out, all[k]);
        assert_non_null(strstr(out->bones[b].models_json, "\"functional\""));
    }
    /* misuse: exit 2 and the reason */
    run_expect(2, "calibrate rom " CLI_DIR "/syn/rom.c3d -o " CLI_DIR "/x.json");
    tu_assert_file_has(CLI_DIR, "err", "a trial, --subject FILE and -o FILE are required");
    run_expect(2, "calibrate rom " CLI_DIR "/syn/rom.c3d --subject " CLI_DIR
                  "/off.json --joints hip_l,ankle_l -o " CLI_DIR "/x.json");
    tu_assert_file_has(CLI_DIR, "err", "--joints: unknown joint 'ankle_l'");
    run_expect(2, "calibrate rom " CLI_DIR "/syn/rom.c3d --subject " CLI_DIR
                  "/off.json --min-rom2-deg -3 -o " CLI_DIR "/x.json");
    /* no motion: the first 0.3 s, refused joint by joint, exit 1 */
    run_expect(1, "calibrate rom " CLI_DIR "/syn/rom.c3d --frames 1:15 --joints hip_l,knee_l "
                  "--subject " CLI_DIR "/off.json -o " CLI_DIR "/x.json");
    tu_assert_file_has(CLI_DIR, "err", "hip_l (femur_l, sphere): refused:");
    tu_assert_file_has(CLI_DIR, "err", "knee_l (tibia_l, circle): refused:");
    tu_assert_file_has(CLI_DIR, "err", "no joint could be calibrated");
    assert_int_equal(access(CLI_DIR "/x.json", F_OK), -1);
    solver_subject_free(out);
    solver_subject_free(off);
    solver_subject_free(truth);
    tu_remove_tree(CLI_DIR);
}

int main(int argc, char **argv)
{
    (void)argc;
    static char bin[1024];
    tu_find_binary(bin, sizeof bin, argv[0], "bonecap");
    bonecap_bin = bin;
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
        cmocka_unit_test(test_skid_laws_fitted_on_true_poses_predict_held_out_skid),
        cmocka_unit_test(test_skid_positions_reduce_the_bone_error_of_a_rigid_fit),
        cmocka_unit_test(test_skid_new_rejects_bad_laws_and_ignores_name_lists),
        cmocka_unit_test(test_real_functional_walk_hips_refused_and_compared),
        cmocka_unit_test(test_cli_calibrate_rom_moves_joints_to_truth),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
