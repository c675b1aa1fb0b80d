/* test_global.c - the whole-body solver mode (solver/global.h): a known
 * solution recovered exactly, synthetic sessions against ground truth next to
 * the local mode (noise, occlusion, skid, mislabelled markers), zero joint
 * gaps, hinges bending only about their axis, ranges of motion, prediction
 * flags, the no-allocation promise, the joint model in the subject file, and
 * the real Plug-in Gait recordings (joint centres against Vicon's). */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "clients/static_input.h"
#include "protocol/trial.h"
#include "solver/calib.h"
#include "solver/global.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define MODEL "configs/models/pig_fullbody.json"
#define DEG (180.0 / M_PI)
#define NB_MAX 32
#define NM_MAX 96
#define NC_MAX 64

#include "tests/alloc_count.h"

/* ------------------------------------------------------------ helpers --- */

typedef struct rng {
    uint64_t s;
} rng;

static double rng_u(rng *r)
{
    r->s ^= r->s << 13;
    r->s ^= r->s >> 7;
    r->s ^= r->s << 17;
    return (double)(r->s >> 11) / 9007199254740992.0;
}

static solver_subject *load_model(void)
{
    size_t n;
    char *buf = tu_slurp(NULL, MODEL, &n);
    solver_subject *s = NULL;
    solver_error err;
    int rc = solver_subject_parse(buf, n, MODEL, &s, &err);
    free(buf);
    if (rc)
        fail_msg("%s: %s: %s", MODEL, err.path, err.msg);
    assert_true(s->nbones <= NB_MAX && s->nmarkers <= NM_MAX);
    return s;
}

/* Test-side forward kinematics from coordinates laid out as
 * solver_global_coords() reports them (an independent reading of the
 * conventions of subject.h and global.h). */
/* Slide coordinates of bone b: 3 for a sliding joint (an anchor marker on
 * its parent, global.h), after its rotational ones. */
static size_t nslide(const solver_subject *s, size_t b)
{
    int am = s->bones[b].anchor_marker, par = s->bones[b].parent;
    return par >= 0 && am >= 0 && s->markers[am].bone == par ? 3 : 0;
}

static void fk_coords(const solver_subject *s, const double *q, solver_pose *P)
{
    size_t c = 0;
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone *bn = &s->bones[b];
        const solver_joint *j = &bn->joint;
        double J[4], t[4];
        vm_quat_identity(J);
        switch (j->type) {
        case SOLVER_JOINT_FREE: {
            double a = vm_norm(q + c + 3), ax[3] = {1, 0, 0};
            if (a > 0)
                vm_scale(ax, q + c + 3, 1 / a);
            vm_quat_axis_angle(J, ax, a);
            break;
        }
        case SOLVER_JOINT_BALL: {
            double a = vm_norm(q + c), ax[3] = {1, 0, 0};
            if (a > 0)
                vm_scale(ax, q + c, 1 / a);
            vm_quat_axis_angle(J, ax, a);
            break;
        }
        case SOLVER_JOINT_HINGE: vm_quat_axis_angle(J, j->axes[0], q[c]); break;
        case SOLVER_JOINT_UNIVERSAL:
            vm_quat_axis_angle(J, j->axes[0], q[c]);
            vm_quat_axis_angle(t, j->axes[1], q[c + 1]);
            vm_quat_mul(J, J, t);
            break;
        default: break;
        }
        if (bn->parent < 0) {
            vm_quat_mul(P[b].q, bn->rest_q, J);
            if (j->type == SOLVER_JOINT_FREE)
                vm_copy(P[b].p, q + c);
            else
                vm_copy(P[b].p, bn->rest_p);
        } else {
            const solver_pose *pp = &P[bn->parent];
            double qq[4], o[3], jc[3];
            vm_quat_mul(qq, pp->q, bn->rest_q_rel);
            vm_quat_mul(P[b].q, qq, J);
            vm_copy(jc, bn->joint_in_parent);
            if (nslide(s, b))
                vm_add(jc, jc, q + c + solver_joint_ncoords(j->type));
            vm_quat_rotate(o, pp->q, jc);
            vm_add(P[b].p, pp->p, o);
        }
        vm_quat_canon(P[b].q);
        c += (size_t)solver_joint_ncoords(j->type) + nslide(s, b);
    }
}

static void marker_xyz(const solver_subject *s, const solver_pose *P, double *xyz)
{
    for (size_t m = 0; m < s->nmarkers; m++) {
        const solver_marker *mk = &s->markers[m];
        double x[3];
        vm_quat_rotate(x, P[mk->bone].q, mk->pos);
        vm_add(xyz + 3 * m, x, P[mk->bone].p);
    }
}

/* Coordinates inside every range, well away from the bounds. */
static void random_coords(const solver_subject *s, rng *r, double *q)
{
    size_t c = 0;
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_joint *j = &s->bones[b].joint;
        int n = solver_joint_ncoords(j->type), k0 = 0;
        if (j->type == SOLVER_JOINT_FREE) {
            for (int k = 0; k < 3; k++)
                q[c + (size_t)k] = s->bones[b].rest_p[k] + 200 * (rng_u(r) - 0.5);
            k0 = 3;
        }
        for (int k = k0; k < n; k++) {
            int rk = k - k0;
            double lo = -0.6, hi = 0.6;
            if (j->nranges) {
                lo = fmax(lo, j->range_deg[rk][0] / DEG);
                hi = fmin(hi, j->range_deg[rk][1] / DEG);
            }
            q[c + (size_t)k] = lo + (0.15 + 0.7 * rng_u(r)) * (hi - lo);
        }
        /* Slides at rest: their springs make 0 the exact optimum. */
        for (size_t k = 0; k < nslide(s, b); k++)
            q[c + (size_t)n + k] = 0;
        c += (size_t)n + nslide(s, b);
    }
}

static double quat_angle_deg(const double a[4], const double b[4])
{
    return vm_quat_angle_between(a, b) * DEG;
}

/* ------------------------------------------------------ bounded hinges --- */

/* First coordinate of the bone called name (-1 if none). */
static int coord_of(const solver_subject *s, const char *name)
{
    size_t c = 0;
    for (size_t b = 0; b < s->nbones; b++) {
        if (strcmp(s->bones[b].name, name) == 0)
            return (int)c;
        c += (size_t)solver_joint_ncoords(s->bones[b].joint.type) + nslide(s, b);
    }
    return -1;
}

/* Markers that ask for both elbows bent 0.1 rad past their range: the
 * solution holds them exactly on the bound (the active set), and a warm
 * frame on the same markers converges in a few iterations instead of
 * spending its iterations on projected steps that get rejected. */
static void test_hinges_pushed_past_their_range_stop_on_the_bound(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    solver_global *g = NULL;
    assert_int_equal(solver_global_new(s, NULL, &g), SOLVER_OK);
    int cu[2] = {coord_of(s, "ulna_l"), coord_of(s, "ulna_r")};
    assert_true(cu[0] >= 0 && cu[1] >= 0);
    rng r = {777};
    double q[NC_MAX], got[NC_MAX], xyz[3 * NM_MAX];
    solver_pose P[NB_MAX], o[NB_MAX];
    random_coords(s, &r, q);
    double hi = 0; /* both elbows share their range */
    for (int k = 0; k < 2; k++) {
        const solver_bone *ub = NULL;
        for (size_t b = 0; b < s->nbones; b++)
            if (strcmp(s->bones[b].name, k ? "ulna_r" : "ulna_l") == 0)
                ub = &s->bones[b];
        assert_non_null(ub);
        hi = ub->joint.range_deg[0][1] / DEG;
        q[cu[k]] = hi + 0.1;
    }
    fk_coords(s, q, P);
    marker_xyz(s, P, xyz);
    solver_global_stats st;
    int iters = 0;
    for (int f = 0; f < 6; f++) {
        assert_int_equal(solver_global_solve(g, xyz, 0.01 * f, o, NULL, &st), SOLVER_OK);
        if (f > 0)
            iters += st.iterations;
    }
    solver_global_coords(g, got);
    print_message("  elbows asked 0.1 rad past the bound: %.9f %.9f rad (bound %.9f), %d "
                  "iterations in 5 warm frames\n",
                  got[cu[0]], got[cu[1]], hi, iters);
    for (int k = 0; k < 2; k++)
        if (!(fabs(got[cu[k]] - hi) < 1e-9))
            fail_msg("elbow %d: %.9g rad, bound %.9g", k, got[cu[k]], hi);
    /* measured: 7 iterations in the 5 warm frames (40, the maximum, when
     * the elbows were projected after each step) */
    if (!(iters <= 5 * 2))
        fail_msg("warm frames took %d iterations", iters);
    solver_global_free(g);
    solver_subject_free(s);
}

/* ------------------------------------------------------ known solution --- */

static void test_known_coordinates_are_recovered_exactly(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    solver_global *g = NULL;
    assert_int_equal(solver_global_new(s, NULL, &g), SOLVER_OK);
    size_t nc = solver_global_ncoords(g);
    /* root, hips, knees, ankles, trunk, head, shoulders (3 + 3 slides:
     * anchored on SHO), elbows, forearms, wrists */
    assert_int_equal(nc, 6 + 2 * 3 + 2 * 1 + 2 * 2 + 3 + 3 + 2 * 6 + 2 * 1 + 2 * 1 + 2 * 2);
    rng r = {12345};
    double q[NC_MAX], got[NC_MAX], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose P[NB_MAX], o[NB_MAX];
    for (int f = 0; f < 20; f++) {
        random_coords(s, &r, q);
        fk_coords(s, q, P);
        marker_xyz(s, P, xyz);
        solver_global_stats st;
        /* every frame a cold start: no warm start helps */
        solver_global_reset(g);
        assert_int_equal(solver_global_solve(g, xyz, 0.01 * f, o, gaps, &st), SOLVER_OK);
        solver_global_coords(g, got);
        for (size_t k = 0; k < nc; k++)
            if (!(fabs(got[k] - q[k]) < 1e-6))
                fail_msg("frame %d coordinate %zu: got %.9g want %.9g", f, k, got[k], q[k]);
        for (size_t b = 0; b < s->nbones; b++) {
            assert_true(vm_dist(o[b].p, P[b].p) < 1e-6);
            /* acos near 1 resolves no better than ~1e-6 deg */
            assert_true(quat_angle_deg(o[b].q, P[b].q) < 1e-5);
            assert_int_equal(o[b].state, SOLVER_TRACKED);
            if (b > 0 && !nslide(s, b))
                assert_true(gaps[b] == 0.0);
            if (nslide(s, b)) /* the slide, recovered at 0 */
                assert_true(gaps[b] < 1e-6);
        }
        assert_true(isnan(gaps[0]));
        assert_true(st.rms_mm < 1e-6);
        assert_int_equal(st.markers_used, s->nmarkers);
    }
    solver_global_free(g);
    solver_subject_free(s);
}

static void test_bad_arguments_are_rejected(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    solver_global_opts o;
    solver_global *g = NULL;
    solver_global_opts_init(&o);
    assert_int_equal(o.max_iter, 8);
    o.max_iter = 0;
    assert_int_equal(solver_global_new(s, &o, &g), SOLVER_EINVAL);
    solver_global_opts_init(&o);
    o.huber_mm = 0;
    assert_int_equal(solver_global_new(s, &o, &g), SOLVER_EINVAL);
    assert_null(g);
    assert_int_equal(solver_global_new(NULL, NULL, &g), SOLVER_EINVAL);
    assert_int_equal(solver_global_new(s, NULL, &g), SOLVER_OK);
    solver_pose P[NB_MAX];
    double xyz[3 * NM_MAX];
    assert_int_equal(solver_global_solve(g, NULL, 0, P, NULL, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_global_solve(g, xyz, 0, NULL, NULL, NULL), SOLVER_EINVAL);
    /* nothing visible: every bone lost, nothing crashes */
    for (size_t k = 0; k < 3 * s->nmarkers; k++)
        xyz[k] = NAN;
    assert_int_equal(solver_global_solve(g, xyz, 0, P, NULL, NULL), SOLVER_OK);
    for (size_t b = 0; b < s->nbones; b++)
        assert_int_equal(P[b].state, SOLVER_LOST);
    solver_global_free(g);
    solver_global_free(NULL);
    solver_global_reset(NULL);
    solver_subject_free(s);
}

/* ----------------------------------------------------- synthetic runs --- */

typedef struct acc {
    double ang2[NB_MAX], pos2[NB_MAX];
    long n[NB_MAX];
} acc;

typedef struct session {
    solver_synth_motion motion;
    double noise, skid, occlude, mislabel;
    int frames;
} session;

typedef struct result {
    double g_deg, g_mm, l_deg, l_mm; /* RMS over bones and frames */
    double g_deg_max, g_mm_max;      /* worst bone RMS */
    double max_gap;                  /* global */
    double max_slide;                /* global, sliding joints' gaps */
    double max_hinge_off;            /* deg, hinge rotation off its axis */
    double max_range_excess;         /* deg beyond a range */
    long allocs;
    double us_per_frame;
} result;

static void acc_add(acc *a, const solver_subject *s, const solver_pose *o, const solver_pose *t)
{
    for (size_t b = 0; b < s->nbones; b++) {
        if (o[b].state == SOLVER_LOST || !strncmp(s->bones[b].name, "toes", 4))
            continue; /* the toes carry no marker (fixed in the model, moving in synth) */
        double e = quat_angle_deg(o[b].q, t[b].q), d = vm_dist(o[b].p, t[b].p);
        a->ang2[b] += e * e;
        a->pos2[b] += d * d;
        a->n[b]++;
    }
}

static void acc_total(const acc *a, size_t nb, double *deg, double *mm, double *deg_max,
                      double *mm_max)
{
    double sa = 0, sp = 0;
    long n = 0;
    *deg_max = *mm_max = 0;
    for (size_t b = 0; b < nb; b++) {
        if (!a->n[b])
            continue;
        sa += a->ang2[b];
        sp += a->pos2[b];
        n += a->n[b];
        *deg_max = fmax(*deg_max, sqrt(a->ang2[b] / a->n[b]));
        *mm_max = fmax(*mm_max, sqrt(a->pos2[b] / a->n[b]));
    }
    *deg = n ? sqrt(sa / n) : NAN;
    *mm = n ? sqrt(sp / n) : NAN;
}

/* Swaps each visible marker with probability p with another visible one
 * (a labelling error of the capture system). */
static void mislabel(const solver_subject *s, rng *r, double p, double *xyz)
{
    for (size_t m = 0; m < s->nmarkers; m++) {
        if (!(rng_u(r) < p) || !vm_isfinite3(xyz + 3 * m))
            continue;
        size_t k = (size_t)(rng_u(r) * (double)s->nmarkers) % s->nmarkers;
        if (k == m || !vm_isfinite3(xyz + 3 * k))
            continue;
        double t[3];
        vm_copy(t, xyz + 3 * m);
        vm_copy(xyz + 3 * m, xyz + 3 * k);
        vm_copy(xyz + 3 * k, t);
    }
}

/* Rotation of a hinge bone relative to its parent, off its axis (deg). */
static double hinge_off_deg(const solver_bone *b, const solver_pose *o)
{
    double qc[4], J[4];
    vm_quat_conj(qc, b->rest_q_rel);
    vm_quat_mul(J, qc, o->q_rel);
    vm_quat_canon(J);
    double along = vm_dot(J, b->joint.axes[0]), v[3];
    vm_axpy(v, J, -along, b->joint.axes[0]);
    return 2 * asin(fmin(1.0, vm_norm(v))) * DEG;
}

static double range_excess_deg(const solver_subject *s, const double *q)
{
    double worst = 0;
    size_t c = 0;
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_joint *j = &s->bones[b].joint;
        int n = solver_joint_ncoords(j->type), k0 = j->type == SOLVER_JOINT_FREE ? 3 : 0;
        for (int k = 0; k < j->nranges; k++) {
            double x = q[c + (size_t)(k0 + k)] * DEG;
            worst = fmax(worst, fmax(j->range_deg[k][0] - x, x - j->range_deg[k][1]));
        }
        /* Slides (mm) within their bound. */
        for (size_t k = 0; k < nslide(s, b); k++)
            worst = fmax(worst, fabs(q[c + (size_t)n + k]) - 30.0);
        c += (size_t)n + nslide(s, b);
    }
    return worst;
}

static void run_session(const solver_subject *s, const session *se, result *res)
{
    solver_synth_config c;
    solver_synth_config_init(&c);
    c.motion = se->motion;
    c.rate = 100;
    c.noise_mm = se->noise;
    c.skid_mm = se->skid;
    c.occlude = se->occlude;
    c.seed = 7;
    solver_synth *sy = NULL;
    assert_int_equal(solver_synth_new(s, &c, &sy), 0);
    solver_global *g = NULL;
    solver *lv = NULL;
    assert_int_equal(solver_global_new(s, NULL, &g), SOLVER_OK);
    assert_int_equal(solver_new(s, &lv), SOLVER_OK);
    static acc ag, al;
    memset(&ag, 0, sizeof ag);
    memset(&al, 0, sizeof al);
    memset(res, 0, sizeof *res);
    rng r = {99};
    double xyz[3 * NM_MAX], gaps[NB_MAX], q[NC_MAX];
    solver_pose truth[NB_MAX], og[NB_MAX], ol[NB_MAX];
    double t_total = 0;
    for (int f = 0; f < se->frames; f++) {
        assert_int_equal(solver_synth_next(sy, xyz, truth), 0);
        if (se->mislabel > 0)
            mislabel(s, &r, se->mislabel, xyz);
        double t_s = f / c.rate;
#ifdef COUNT_ALLOCS
        nallocs = 0;
        count_allocs = 1;
#endif
        int64_t t0 = tu_mono_ns();
        assert_int_equal(solver_global_solve(g, xyz, t_s, og, gaps, NULL), SOLVER_OK);
        t_total += 1e-9 * (double)(tu_mono_ns() - t0);
#ifdef COUNT_ALLOCS
        count_allocs = 0;
        res->allocs += nallocs;
#endif
        assert_int_equal(solver_solve(lv, xyz, t_s, ol, NULL), SOLVER_OK);
        if (f < 5)
            continue; /* both start cold */
        acc_add(&ag, s, og, truth);
        acc_add(&al, s, ol, truth);
        for (size_t b = 1; b < s->nbones; b++) {
            /* A sliding joint's gap is its slide, bounded (global.h). */
            if (og[b].state != SOLVER_LOST && !nslide(s, b))
                res->max_gap = fmax(res->max_gap, gaps[b]);
            if (og[b].state != SOLVER_LOST && nslide(s, b))
                res->max_slide = fmax(res->max_slide, gaps[b]);
            if (s->bones[b].joint.type == SOLVER_JOINT_HINGE)
                res->max_hinge_off = fmax(res->max_hinge_off, hinge_off_deg(&s->bones[b], &og[b]));
        }
        solver_global_coords(g, q);
        res->max_range_excess = fmax(res->max_range_excess, range_excess_deg(s, q));
    }
    if (getenv("GLOBAL_DEBUG"))
        for (size_t b = 0; b < s->nbones; b++)
            if (ag.n[b])
                print_message("    %-10s global %6.2f deg %6.2f mm  local %6.2f deg %6.2f mm\n",
                              s->bones[b].name, sqrt(ag.ang2[b] / ag.n[b]),
                              sqrt(ag.pos2[b] / ag.n[b]), sqrt(al.ang2[b] / al.n[b]),
                              sqrt(al.pos2[b] / al.n[b]));
    acc_total(&ag, s->nbones, &res->g_deg, &res->g_mm, &res->g_deg_max, &res->g_mm_max);
    double dm, mm;
    acc_total(&al, s->nbones, &res->l_deg, &res->l_mm, &dm, &mm);
    res->us_per_frame = 1e6 * t_total / se->frames;
    print_message("  %-5s noise %.1f skid %4.1f occl %.2f mislabel %.2f: global %.2f deg %.2f mm "
                  "(worst bone %.2f deg %.2f mm), local %.2f deg %.2f mm; %.1f us/frame\n",
                  solver_synth_motion_name(se->motion), se->noise, se->skid, se->occlude,
                  se->mislabel, res->g_deg, res->g_mm, res->g_deg_max, res->g_mm_max, res->l_deg,
                  res->l_mm, res->us_per_frame);
    solver_free(lv);
    solver_global_free(g);
    solver_synth_free(sy);
}

static void check_invariants(const result *r)
{
    assert_true(r->max_gap == 0.0);                       /* joint gaps zero by construction */
    assert_true(r->max_slide <= 30.0 * sqrt(3.0) + 1e-9); /* slides bounded */
    assert_true(r->max_hinge_off < 1e-6);                 /* hinges bend only about their axis */
    assert_true(r->max_range_excess < 1e-9);              /* ranges respected */
#ifdef COUNT_ALLOCS
    assert_int_equal(r->allocs, 0);
#endif
}

static void test_synthetic_sessions_with_noise_match_truth(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    static const solver_synth_motion motions[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_RUN,
                                                  SOLVER_SYNTH_TWIST, SOLVER_SYNTH_ROM};
    for (size_t i = 0; i < 4; i++) {
        session se = {motions[i], 0.5, 0, 0, 0, 400};
        result r;
        run_session(s, &se, &r);
        check_invariants(&r);
        assert_true(r.g_deg <= 2.0 && r.g_mm <= 5.0);
    }
    solver_subject_free(s);
}

static void test_occlusion_and_mislabelled_markers_do_not_drag_limbs(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    static const solver_synth_motion motions[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_ROM};
    for (size_t i = 0; i < 2; i++) {
        session occ = {motions[i], 0.5, 0, 0.05, 0, 400};
        session mis = {motions[i], 0.5, 0, 0, 0.01, 400};
        result r;
        run_session(s, &occ, &r);
        check_invariants(&r);
        assert_true(r.g_deg <= 2.0 && r.g_mm <= 5.0);
        run_session(s, &mis, &r);
        check_invariants(&r);
        assert_true(r.g_deg <= 2.0 && r.g_mm <= 5.0);
        assert_true(r.g_deg < r.l_deg);
    }
    solver_subject_free(s);
}

static void test_skid_global_is_no_worse_than_local(void **state)
{
    (void)state;
    solver_subject *s = load_model();
    static const solver_synth_motion motions[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_RUN,
                                                  SOLVER_SYNTH_TWIST, SOLVER_SYNTH_ROM};
    for (size_t i = 0; i < 4; i++) {
        session se = {motions[i], 0.5, 10, 0.05, 0.01, 400};
        result r;
        run_session(s, &se, &r);
        check_invariants(&r);
        assert_true(r.g_deg <= r.l_deg);
        assert_true(r.g_mm <= r.l_mm);
    }
    solver_subject_free(s);
}

/* ------------------------------------------------------- real data --- */

static proto_trial *load_trial(const char *rel)
{
    char path[1024];
    td_path(path, sizeof path, rel);
    size_t n;
    char *buf = tu_slurp(NULL, path, &n);
    proto_trial *t = NULL;
    proto_error err;
    memset(&err, 0, sizeof err);
    int rc = proto_c3d_read((const uint8_t *)buf, n, 0, &t, &err);
    free(buf);
    if (rc)
        fail_msg("%s: byte %ld: %s", path, err.offset, err.msg);
    return t;
}

/* A subject calibrated from a static trial on the shipped model (as
 * `bonecap calibrate static --model` does, all frames). */
static solver_subject *calibrate(const char *rel, double diameter)
{
    solver_subject *model = load_model();
    proto_trial *t = load_trial(rel);
    cli_static_input si;
    assert_int_equal(cli_static_input_init(&si, t, 0, t->nframes - 1, NULL, false), 0);
    si.in.model = model;
    if (diameter > 0)
        si.in.marker_diameter = diameter;
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(&si.in, &s, NULL, &err);
    if (rc)
        fail_msg("calib_static %s: %s: %s", rel, err.path, err.msg);
    cli_static_input_fini(&si);
    proto_trial_free(t);
    solver_subject_free(model);
    return s;
}

#define NJ 12
static const char *const jbone[NJ] = {"femur_l", "femur_r", "tibia_l",   "tibia_r",
                                      "talus_l", "talus_r", "humerus_l", "humerus_r",
                                      "ulna_l",  "ulna_r",  "hand_l",    "hand_r"};
static const char *const jvicon[NJ] = {"LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO",
                                       "LCLO", "RCLO", "LHUO", "RHUO", "LRAO", "RRAO"};

typedef struct real_result {
    double mean[2][NJ]; /* [local, global] mean |joint centre - Vicon| mm */
    long n[2][NJ];
    double resid[2]; /* mean per-frame RMS marker residual, mm */
    double us;       /* global, per frame */
} real_result;

static void solve_real(const solver_subject *s, const proto_trial *t, real_result *r)
{
    memset(r, 0, sizeof *r);
    solver *lv = NULL;
    solver_global *g = NULL;
    assert_int_equal(solver_new(s, &lv), 0);
    assert_int_equal(solver_global_new(s, NULL, &g), 0);
    long map[NM_MAX], vi[NJ];
    int bi[NJ];
    assert_true(s->nmarkers <= NM_MAX && s->nbones <= NB_MAX);
    for (size_t m = 0; m < s->nmarkers; m++)
        map[m] = proto_trial_point_find(t, NULL, s->markers[m].name);
    for (int k = 0; k < NJ; k++) {
        bi[k] = solver_subject_bone_find(s, jbone[k]);
        vi[k] = proto_trial_point_find(t, NULL, jvicon[k]);
    }
    double xyz[3 * NM_MAX], sum[2][NJ] = {{0}};
    solver_pose P[2][NB_MAX];
    int64_t ns = 0;
    for (size_t f = 0; f < t->nframes; f++) {
        for (size_t m = 0; m < s->nmarkers; m++) {
            const float *x = map[m] >= 0 ? proto_trial_xyz(t, f, (size_t)map[m]) : NULL;
            for (int k = 0; k < 3; k++)
                xyz[3 * m + k] = x ? x[k] : NAN;
        }
        double ts = (double)f / t->rate;
        assert_int_equal(solver_solve(lv, xyz, ts, P[0], NULL), 0);
        solver_global_stats st;
        int64_t t0 = tu_mono_ns();
        assert_int_equal(solver_global_solve(g, xyz, ts, P[1], NULL, &st), 0);
        ns += tu_mono_ns() - t0;
        r->resid[1] += st.rms_mm;
        double ls = 0;
        size_t lc = 0;
        for (size_t b = 0; b < s->nbones; b++) {
            ls += P[0][b].err_mm * P[0][b].err_mm * P[0][b].markers;
            lc += (size_t)P[0][b].markers;
        }
        r->resid[0] += lc ? sqrt(ls / (double)lc) : 0;
        for (int mode = 0; mode < 2; mode++)
            for (int k = 0; k < NJ; k++) {
                if (bi[k] < 0 || vi[k] < 0)
                    continue;
                const float *v = proto_trial_xyz(t, f, (size_t)vi[k]);
                if (!isfinite(v[0]) || P[mode][bi[k]].state != SOLVER_TRACKED)
                    continue;
                double vd[3] = {v[0], v[1], v[2]};
                sum[mode][k] += vm_dist(P[mode][bi[k]].p, vd);
                r->n[mode][k]++;
            }
    }
    for (int mode = 0; mode < 2; mode++) {
        r->resid[mode] /= (double)t->nframes;
        for (int k = 0; k < NJ; k++)
            r->mean[mode][k] = r->n[mode][k] ? sum[mode][k] / (double)r->n[mode][k] : NAN;
    }
    r->us = 1e-3 * (double)ns / (double)t->nframes;
    solver_global_free(g);
    solver_free(lv);
}

static void print_real(const char *what, const real_result *r)
{
    print_message("  %s: marker RMS residual local %.2f mm, global %.2f mm; global %.1f us/frame\n",
                  what, r->resid[0], r->resid[1], r->us);
    for (int k = 0; k < NJ; k++)
        if (r->n[0][k] || r->n[1][k])
            print_message("    %-10s %s  local %6.2f mm  global %6.2f mm  (%ld frames)\n", jbone[k],
                          jvicon[k], r->mean[0][k], r->mean[1][k], r->n[1][k]);
}

static void test_real_recordings_joint_centres_against_vicon(void **state)
{
    (void)state;
    TD_REQUIRE();
    static const struct {
        const char *cal, *dyn;
        double diameter, lim_lower, lim_resid;
    } cases[] = {
        /* measured: lower body 9-53 mm, residual 28.8 mm (25.1 with the
         * forearm hinges projected instead of held on their bounds, 34
         * before the sliding shoulder and the weight cap) */
        {"c3d/pyCGM/Static_trial.c3d", "c3d/pyCGM/Movement_trial.c3d", 0, 60, 30},
        /* measured: lower body 3.7-9.7 mm, residual 7.9 mm (17.5 before) */
        {"c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d",
         "c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d", 16, 12, 12},
    };
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++) {
        solver_subject *s = calibrate(cases[i].cal, cases[i].diameter);
        proto_trial *t = load_trial(cases[i].dyn);
        real_result r;
        solve_real(s, t, &r);
        print_real(cases[i].dyn, &r);
        /* Regression guards at what the global mode reaches today (it is
         * worse than the local mode on these recordings: the joint chain
         * cannot follow the wands' soft-tissue motion and the shoulder is
         * fixed on the thorax, where the local rules slide it with SHO). */
        for (int k = 0; k < 6; k++) {
            assert_true(r.n[1][k] > (long)t->nframes / 2);
            assert_true(r.mean[1][k] <= cases[i].lim_lower);
        }
        assert_true(r.resid[1] < cases[i].lim_resid);
        proto_trial_free(t);
        solver_subject_free(s);
    }
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_known_coordinates_are_recovered_exactly),
        cmocka_unit_test(test_bad_arguments_are_rejected),
        cmocka_unit_test(test_hinges_pushed_past_their_range_stop_on_the_bound),
        cmocka_unit_test(test_synthetic_sessions_with_noise_match_truth),
        cmocka_unit_test(test_occlusion_and_mislabelled_markers_do_not_drag_limbs),
        cmocka_unit_test(test_skid_global_is_no_worse_than_local),
        cmocka_unit_test(test_real_recordings_joint_centres_against_vicon),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
