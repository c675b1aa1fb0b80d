/* test_solve.c - rigid fit and per-frame solver: known solutions built by
 * forward kinematics on subjects made in code, noise bounds, occlusion modes,
 * prediction, roll, gaps, restarts, outlier rejection on a synthetic walk
 * and the no-allocation promise. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>
#include <lapacke.h>

#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"

#define NB_MAX 32
#define NM_MAX 64
#define DEG (180.0 / M_PI)

/* solver_solve must not allocate (the shared counter). */
#include "tests/alloc_count.h"

/* ---- helpers ---- */
#define assert_near(a, b, tol) assert_near_(a, b, tol, #a, __FILE__, __LINE__)
static void assert_near_(double a, double b, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(a - b) <= tol)) {
        print_error("%s = %.17g, expected %.17g within %.3g\n", what, a, b, tol);
        _fail(file, line);
    }
}
#define assert_below(a, lim) assert_below_(a, lim, #a, __FILE__, __LINE__)
static void assert_below_(double a, double lim, const char *what, const char *file, int line)
{
    if (!(a < lim)) {
        print_error("%s = %.17g, expected < %.6g\n", what, a, lim);
        _fail(file, line);
    }
}

typedef struct rng {
    uint64_t s;
} rng;
static double rng_u(rng *r) /* [0, 1) */
{
    /* splitmix64 */
    uint64_t z = (r->s += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    return (double)(z >> 11) * 0x1.0p-53;
}
static double rng_gauss(rng *r)
{
    double u1 = rng_u(r), u2 = rng_u(r);
    if (u1 < 1e-300)
        u1 = 1e-300;
    return sqrt(-2 * log(u1)) * cos(2 * M_PI * u2);
}
static void rng_axis(rng *r, double a[3])
{
    do
        vm_set(a, rng_gauss(r), rng_gauss(r), rng_gauss(r));
    while (vm_normalize(a) < 1e-3);
}
/* Rotation about a random axis by a uniform angle in [0, max_rad]. */
static void rng_rot(rng *r, double q[4], double max_rad)
{
    double a[3];
    rng_axis(r, a);
    vm_quat_axis_angle(q, a, max_rad * rng_u(r));
}
/* Rotation by up to +-max_rad about the bone's local z, its flexion axis:
 * a pure hinge, which the two-point rule recovers exactly. */
static void rng_hinge(rng *r, double q[4], double max_rad)
{
    double z[3] = {0, 0, 1};
    vm_quat_axis_angle(q, z, max_rad * (2 * rng_u(r) - 1));
}
static void quat_axis_deg(double q[4], double x, double y, double z, double deg)
{
    double a[3] = {x, y, z};
    vm_normalize(a);
    vm_quat_axis_angle(q, a, deg / DEG);
}
/* Angle between two rotations, accurate near zero (acos is not: it cannot
 * resolve below about 2e-6 degrees). */
static double qerr_deg(const double a[4], const double b[4])
{
    double c[4], d[4];
    vm_quat_conj(c, a);
    vm_quat_mul(d, c, b);
    return 2 * atan2(sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), fabs(d[3])) * DEG;
}

/* ---- subjects built in code ---- */

/* Base orientation: bone x anterior = world x, y proximal = world z (up),
 * z right = world -y (facing +x). */
static void base_q(double q[4]) { quat_axis_deg(q, 1, 0, 0, 90); }

/* Adds a bone placed relative to its parent's rest pose: its origin at jl
 * (parent-local), its rest rotation the parent's times qrel. */
static int add_bone(solver_subject *s, const char *name, int parent, double jx, double jy,
                    double jz, const double qrel[4], double distal_y)
{
    int i = (int)s->nbones++;
    solver_bone *b = &s->bones[i];
    snprintf(b->name, sizeof b->name, "%s", name);
    b->parent = parent;
    double jl[3] = {jx, jy, jz};
    if (parent < 0) {
        memcpy(b->rest_q, qrel, sizeof b->rest_q);
        vm_copy(b->rest_p, jl);
    } else {
        const solver_bone *p = &s->bones[parent];
        double m[9], w[3];
        vm_quat_mul(b->rest_q, p->rest_q, qrel);
        vm_quat_canon(b->rest_q);
        vm_quat_to_mat(m, p->rest_q);
        vm_mat_mulv(w, m, jl);
        vm_add(b->rest_p, w, p->rest_p);
    }
    vm_set(b->proximal, 0, 0, 0);
    vm_set(b->distal, 0, distal_y, 0);
    b->roll_ref = -1;
    b->joint_weight = 10.0;
    return i;
}

static int add_marker(solver_subject *s, const char *name, int bone, double x, double y, double z)
{
    int k = (int)s->nmarkers++;
    solver_marker *m = &s->markers[k];
    snprintf(m->name, sizeof m->name, "%s", name);
    m->bone = bone;
    vm_set(m->pos, x, y, z);
    m->weight = 1.0;
    return k;
}

/* Bones of the chain subject. */
enum { C_PELVIS, C_FEMUR_R, C_TIBIA_R, C_TALUS_R, C_TOES_R, C_FEMUR_L, C_TIBIA_L, C_NB };

/* pelvis (4 markers) -> femur_r (2) -> tibia_r (2) -> talus_r (2) -> toes_r
 * (0), and pelvis -> femur_l (1, roll from the ankle marker) -> tibia_l (2,
 * knee flexed 30 degrees at rest). */
static solver_subject *chain_subject(void)
{
    solver_subject *s = solver_subject_new(C_NB, 13);
    assert_non_null(s);
    double q[4], id[4];
    vm_quat_identity(id);
    base_q(q);
    double yaw[4];
    quat_axis_deg(yaw, 0, 1, 0, 7); /* a little turned, so nothing is axis-aligned */
    vm_quat_mul(q, q, yaw);
    int pel = add_bone(s, "pelvis", -1, 120, -35, 950, q, 0);
    quat_axis_deg(q, 1, 0, 0, -4);
    int fr = add_bone(s, "femur_r", pel, -10, -70, 85, q, -420);
    quat_axis_deg(q, 0, 0, 1, -6);
    int tr = add_bone(s, "tibia_r", fr, 0, -420, 0, q, -400);
    quat_axis_deg(q, 0, 0, 1, 88);
    int ar = add_bone(s, "talus_r", tr, 0, -400, 0, q, -150);
    int toe = add_bone(s, "toes_r", ar, 0, -150, 0, id, -40);
    quat_axis_deg(q, 1, 0, 0, 3);
    int fl = add_bone(s, "femur_l", pel, -10, -70, -85, q, -420);
    quat_axis_deg(q, 0, 0, 1, -30);
    int tl = add_bone(s, "tibia_l", fl, 0, -420, 0, q, -400);
    assert_int_equal(pel, C_PELVIS);
    assert_int_equal(toe, C_TOES_R);
    assert_int_equal(tl, C_TIBIA_L);

    add_marker(s, "LASI", pel, 70, 20, -120);
    add_marker(s, "RASI", pel, 70, 20, 120);
    add_marker(s, "LPSI", pel, -110, 40, -45);
    add_marker(s, "RPSI", pel, -110, 40, 45);
    add_marker(s, "RTHI", fr, 15, -210, 75);
    add_marker(s, "RKNE", fr, 0, -420, 55);
    add_marker(s, "RTIB", tr, 20, -200, 60);
    add_marker(s, "RANK", tr, 0, -400, 45);
    add_marker(s, "RHEE", ar, -40, 50, 0);
    add_marker(s, "RTOE", ar, -45, -140, 10);
    add_marker(s, "LKNE", fl, 0, -420, -55);
    add_marker(s, "LTIB", tl, 20, -200, -60);
    int lank = add_marker(s, "LANK", tl, 0, -400, -45);
    s->bones[fl].roll_ref = lank;

    solver_error err;
    assert_int_equal(solver_subject_finish(s, &err), SOLVER_OK);
    return s;
}

/* A Plug-in-Gait-sized subject: 19 bones, 39 markers. */
static solver_subject *fullbody_subject(void)
{
    solver_subject *s = solver_subject_new(19, 39);
    assert_non_null(s);
    double q[4], id[4];
    vm_quat_identity(id);
    base_q(q);
    int pel = add_bone(s, "pelvis", -1, 0, 0, 940, q, 0);
    add_marker(s, "LASI", pel, 70, 20, -125);
    add_marker(s, "RASI", pel, 70, 20, 125);
    add_marker(s, "LPSI", pel, -120, 40, -45);
    add_marker(s, "RPSI", pel, -120, 40, 45);
    for (int side = 0; side < 2; side++) {
        double z = side ? 1 : -1; /* right is +z */
        const char *S = side ? "R" : "L";
        const char *sfx = side ? "_r" : "_l";
        char n[SOLVER_NAME_MAX], m[SOLVER_NAME_MAX];
        quat_axis_deg(q, 1, 0, 0, -3 * z);
        snprintf(n, sizeof n, "femur%s", sfx);
        int fe = add_bone(s, n, pel, -10, -75, 85 * z, q, -430);
        snprintf(m, sizeof m, "%sTHI", S);
        add_marker(s, m, fe, 10, -220, 75 * z);
        snprintf(m, sizeof m, "%sKNE", S);
        add_marker(s, m, fe, 0, -430, 55 * z);
        quat_axis_deg(q, 0, 0, 1, -10);
        snprintf(n, sizeof n, "tibia%s", sfx);
        int ti = add_bone(s, n, fe, 0, -430, 0, q, -400);
        snprintf(m, sizeof m, "%sTIB", S);
        add_marker(s, m, ti, 15, -200, 60 * z);
        snprintf(m, sizeof m, "%sANK", S);
        add_marker(s, m, ti, 0, -400, 40 * z);
        quat_axis_deg(q, 0, 0, 1, 85);
        snprintf(n, sizeof n, "foot%s", sfx);
        int fo = add_bone(s, n, ti, 0, -400, 0, q, -150);
        snprintf(m, sizeof m, "%sHEE", S);
        add_marker(s, m, fo, -40, 55, 0);
        snprintf(m, sizeof m, "%sTOE", S);
        add_marker(s, m, fo, -40, -140, 10 * z);
        snprintf(n, sizeof n, "toes%s", sfx);
        add_bone(s, n, fo, 0, -150, 0, id, -40);
    }
    quat_axis_deg(q, 0, 0, 1, 5);
    int th = add_bone(s, "thorax", pel, 0, 100, 0, q, 450);
    add_marker(s, "C7", th, -80, 430, 0);
    add_marker(s, "T10", th, -110, 230, 0);
    add_marker(s, "CLAV", th, 70, 400, 0);
    add_marker(s, "STRN", th, 110, 250, 0);
    add_marker(s, "RBAK", th, -100, 320, 80);
    int hd = add_bone(s, "head", th, 0, 470, 0, id, 200);
    add_marker(s, "LFHD", hd, 90, 120, -60);
    add_marker(s, "RFHD", hd, 90, 120, 60);
    add_marker(s, "LBHD", hd, -90, 110, -60);
    add_marker(s, "RBHD", hd, -90, 110, 60);
    for (int side = 0; side < 2; side++) {
        double z = side ? 1 : -1;
        const char *S = side ? "R" : "L";
        const char *sfx = side ? "_r" : "_l";
        char n[SOLVER_NAME_MAX], m[SOLVER_NAME_MAX];
        snprintf(n, sizeof n, "clavicle%s", sfx);
        int cl = add_bone(s, n, th, 20, 420, 30 * z, id, 150);
        quat_axis_deg(q, 1, 0, 0, 8 * z);
        snprintf(n, sizeof n, "humerus%s", sfx);
        int hu = add_bone(s, n, cl, -20, 0, 150 * z, q, -300);
        snprintf(m, sizeof m, "%sSHO", S);
        add_marker(s, m, hu, 0, 50, 20 * z);
        snprintf(m, sizeof m, "%sUPA", S);
        add_marker(s, m, hu, -10, -150, 50 * z);
        snprintf(m, sizeof m, "%sELB", S);
        add_marker(s, m, hu, 0, -300, 45 * z);
        quat_axis_deg(q, 0, 0, 1, 20);
        snprintf(n, sizeof n, "radius%s", sfx);
        int ra = add_bone(s, n, hu, 0, -300, 0, q, -250);
        snprintf(m, sizeof m, "%sFRA", S);
        add_marker(s, m, ra, 20, -120, 40 * z);
        snprintf(m, sizeof m, "%sWRA", S);
        add_marker(s, m, ra, 25, -250, 20 * z);
        snprintf(m, sizeof m, "%sWRB", S);
        add_marker(s, m, ra, -25, -250, 20 * z);
        snprintf(n, sizeof n, "hand%s", sfx);
        int ha = add_bone(s, n, ra, 0, -250, 0, id, -80);
        snprintf(m, sizeof m, "%sFIN", S);
        add_marker(s, m, ha, 10, -80, 10 * z);
    }
    assert_int_equal((int)s->nbones, 19);
    assert_int_equal((int)s->nmarkers, 39);
    solver_error err;
    assert_int_equal(solver_subject_finish(s, &err), SOLVER_OK);
    return s;
}

/* ---- forward kinematics ---- */
typedef struct pose_set {
    double q[NB_MAX][4];
    double p[NB_MAX][3];
} pose_set;

/* Root at (root_q, root_p); child i at q_parent * rest_q_rel * J[i], its
 * origin on the parent's joint. */
static void fk(const solver_subject *s, const double root_q[4], const double root_p[3],
               double J[][4], pose_set *out)
{
    for (size_t i = 0; i < s->nbones; i++) {
        const solver_bone *b = &s->bones[i];
        if (b->parent < 0) {
            memcpy(out->q[i], root_q, sizeof out->q[i]);
            vm_copy(out->p[i], root_p);
        } else {
            double m[9], w[3];
            vm_quat_mul(out->q[i], out->q[b->parent], b->rest_q_rel);
            vm_quat_mul(out->q[i], out->q[i], J[i]);
            vm_quat_canon(out->q[i]);
            vm_quat_to_mat(m, out->q[b->parent]);
            vm_mat_mulv(w, m, b->joint_in_parent);
            vm_add(out->p[i], w, out->p[b->parent]);
        }
    }
}

static void marker_xyz(const solver_subject *s, const pose_set *t, double *xyz)
{
    for (size_t k = 0; k < s->nmarkers; k++) {
        const solver_marker *m = &s->markers[k];
        double R[9], w[3];
        vm_quat_to_mat(R, t->q[m->bone]);
        vm_mat_mulv(w, R, m->pos);
        vm_add(xyz + 3 * k, w, t->p[m->bone]);
    }
}

static void identity_joints(double J[][4], size_t n)
{
    for (size_t i = 0; i < n; i++)
        vm_quat_identity(J[i]);
}

static void hide(const solver_subject *s, double *xyz, const char *name)
{
    int k = solver_subject_marker_find(s, name);
    assert_true(k >= 0);
    xyz[3 * k] = NAN;
}

/* Random joints for the chain: every joint up to 40 deg, except toes (no
 * markers: they follow the talus) and tibia_l (the ankle marker gives
 * femur_l its roll, valid only at the rest knee angle). */
static void chain_random_joints(rng *r, double J[][4])
{
    identity_joints(J, C_NB);
    for (int i = 1; i < C_NB; i++)
        if (i != C_TOES_R && i != C_TIBIA_L)
            rng_rot(r, J[i], 40 / DEG);
}

static void random_root(rng *r, double q[4], double p[3])
{
    double a[3];
    rng_axis(r, a);
    vm_quat_axis_angle(q, a, 2 * M_PI * rng_u(r));
    vm_quat_canon(q);
    vm_set(p, 4000 * (rng_u(r) - 0.5), 4000 * (rng_u(r) - 0.5), 800 + 400 * rng_u(r));
}

/* ---- rigid fit ---- */

static void apply_rt(const double R[9], const double t[3], const double *a, double *b, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        vm_mat_mulv(b + 3 * i, R, a + 3 * i);
        vm_add(b + 3 * i, b + 3 * i, t);
    }
}

static double mat_max_diff(const double a[9], const double b[9])
{
    double m = 0;
    for (int k = 0; k < 9; k++)
        if (fabs(a[k] - b[k]) > m)
            m = fabs(a[k] - b[k]);
    return m;
}

static void test_rigid_fit_recovers_known_motions_exactly(void **state)
{
    rng r = {11};
    double work[solver_rigid_work_size()];
    for (int trial = 0; trial < 200; trial++) {
        size_t n = 3 + (size_t)trial % 6;
        double a[3 * 8], b[3 * 8], w[8], q[4], R0[9], t0[3], R[9], t[3];
        for (size_t i = 0; i < n; i++) {
            vm_set(a + 3 * i, 200 * rng_gauss(&r), 200 * rng_gauss(&r), 200 * rng_gauss(&r));
            w[i] = 0.5 + rng_u(&r);
        }
        rng_rot(&r, q, M_PI);
        vm_quat_to_mat(R0, q);
        vm_set(t0, 3000 * rng_gauss(&r), 3000 * rng_gauss(&r), 1000 * rng_gauss(&r));
        apply_rt(R0, t0, a, b, n);
        assert_int_equal(solver_rigid_fit(a, b, w, n, R, t, work), SOLVER_OK);
        assert_below(mat_max_diff(R, R0), 1e-12);
        assert_below(vm_dist(t, t0), 1e-9);
        assert_near(vm_mat_det(R), 1.0, 1e-12);
    }
}

static void test_rigid_fit_weights_select_the_points_that_count(void **state)
{
    /* Points 0-2 moved by motion A, points 3-5 by motion B. */
    rng r = {12};
    double work[solver_rigid_work_size()];
    double a[18], b[18], qa[4], qb[4], RA[9], RB[9], tA[3] = {100, 0, 0}, tB[3] = {0, -50, 30};
    for (int i = 0; i < 6; i++)
        vm_set(a + 3 * i, 100 * rng_gauss(&r), 100 * rng_gauss(&r), 100 * rng_gauss(&r));
    quat_axis_deg(qa, 0, 0, 1, 30);
    quat_axis_deg(qb, 1, 1, 0, -20);
    vm_quat_to_mat(RA, qa);
    vm_quat_to_mat(RB, qb);
    apply_rt(RA, tA, a, b, 3);
    apply_rt(RB, tB, a + 9, b + 9, 3);

    double R[9], t[3], q[4];
    double wA[6] = {1, 1, 1, 0, 0, 0}, wB[6] = {0, 0, 0, 2, 2, 2}, wE[6] = {1, 1, 1, 1, 1, 1};
    assert_int_equal(solver_rigid_fit(a, b, wA, 6, R, t, work), SOLVER_OK);
    assert_below(mat_max_diff(R, RA), 1e-12);
    assert_below(vm_dist(t, tA), 1e-9);
    assert_int_equal(solver_rigid_fit(a, b, wB, 6, R, t, work), SOLVER_OK);
    assert_below(mat_max_diff(R, RB), 1e-12);
    assert_below(vm_dist(t, tB), 1e-9);
    /* Equal weights: a compromise, far from both. */
    assert_int_equal(solver_rigid_fit(a, b, wE, 6, R, t, work), SOLVER_OK);
    vm_mat_to_quat(q, R);
    assert_true(qerr_deg(q, qa) > 5);
    assert_true(qerr_deg(q, qb) > 5);

    /* The weighted objective is at a minimum: small rotations or shifts of
     * the answer only increase it. */
    double w[6] = {1, 3, 0.5, 2, 1, 4};
    assert_int_equal(solver_rigid_fit(a, b, w, 6, R, t, work), SOLVER_OK);
    double f0 = 0;
    for (int i = 0; i < 6; i++) {
        double x[3];
        vm_mat_mulv(x, R, a + 3 * i);
        vm_add(x, x, t);
        f0 += w[i] * (vm_dist(x, b + 3 * i) * vm_dist(x, b + 3 * i));
    }
    for (int trial = 0; trial < 50; trial++) {
        double dq[4], D[9], R2[9], t2[3], f = 0;
        rng_rot(&r, dq, 0.01);
        vm_quat_to_mat(D, dq);
        vm_mat_mul(R2, D, R);
        vm_set(t2, t[0] + rng_gauss(&r), t[1] + rng_gauss(&r), t[2] + rng_gauss(&r));
        for (int i = 0; i < 6; i++) {
            double x[3];
            vm_mat_mulv(x, R2, a + 3 * i);
            vm_add(x, x, t2);
            f += w[i] * (vm_dist(x, b + 3 * i) * vm_dist(x, b + 3 * i));
        }
        assert_true(f > f0);
    }
}

static void test_rigid_fit_rejects_degenerate_and_bad_input(void **state)
{
    double work[solver_rigid_work_size()];
    double R[9] = {0}, t[3] = {0};
    double w[4] = {1, 1, 1, 1};
    /* collinear */
    double a[12] = {0, 0, 0, 10, 20, 30, 20, 40, 60, -5, -10, -15};
    double b[12] = {1, 1, 1, 11, 21, 31, 21, 41, 61, -4, -9, -14};
    assert_int_equal(solver_rigid_fit(a, b, w, 4, R, t, work), SOLVER_ESINGULAR);
    /* coincident */
    double c[9] = {5, 5, 5, 5, 5, 5, 5, 5, 5};
    assert_int_equal(solver_rigid_fit(c, c, w, 3, R, t, work), SOLVER_ESINGULAR);
    /* nearly collinear: 1e-8 mm off a 100 mm line */
    double d[9] = {0, 0, 0, 100, 0, 0, 50, 1e-8, 0};
    assert_int_equal(solver_rigid_fit(d, d, w, 3, R, t, work), SOLVER_ESINGULAR);
    /* the out-parameters are untouched on failure */
    for (int k = 0; k < 9; k++)
        assert_true(R[k] == 0);
    /* misuse */
    double e[9] = {0, 0, 0, 100, 0, 0, 0, 100, 0};
    assert_int_equal(solver_rigid_fit(e, e, w, 3, R, t, work), SOLVER_OK);
    assert_int_equal(solver_rigid_fit(e, e, w, 2, R, t, work), SOLVER_EINVAL);
    assert_int_equal(solver_rigid_fit(NULL, e, w, 3, R, t, work), SOLVER_EINVAL);
    assert_int_equal(solver_rigid_fit(e, e, w, 3, R, t, NULL), SOLVER_EINVAL);
    double wz[3] = {0, 0, 0}, wn[3] = {1, -1, 1};
    assert_int_equal(solver_rigid_fit(e, e, wz, 3, R, t, work), SOLVER_EINVAL);
    assert_int_equal(solver_rigid_fit(e, e, wn, 3, R, t, work), SOLVER_EINVAL);
    double f[9] = {0, 0, 0, 100, 0, 0, 0, NAN, 0};
    assert_int_equal(solver_rigid_fit(e, f, w, 3, R, t, work), SOLVER_EINVAL);
}

/* det(V U^T) of the plain Kabsch SVD, computed here independently. */
static double naive_kabsch_det(const double *a, const double *b, size_t n)
{
    double ca[3] = {0}, cb[3] = {0}, H[9] = {0};
    for (size_t i = 0; i < n; i++) {
        vm_add(ca, ca, a + 3 * i);
        vm_add(cb, cb, b + 3 * i);
    }
    vm_scale(ca, ca, 1.0 / (double)n);
    vm_scale(cb, cb, 1.0 / (double)n);
    for (size_t i = 0; i < n; i++)
        for (int r = 0; r < 3; r++)
            for (int c = 0; c < 3; c++)
                H[r * 3 + c] += (a[3 * i + r] - ca[r]) * (b[3 * i + c] - cb[c]);
    double s[3], u[9], vt[9], sup[2];
    assert_int_equal(LAPACKE_dgesvd(LAPACK_ROW_MAJOR, 'A', 'A', 3, 3, H, 3, s, u, 3, vt, 3, sup),
                     0);
    return vm_mat_det(u) * vm_mat_det(vt);
}

static void test_rigid_fit_never_returns_a_reflection(void **state)
{
    double work[solver_rigid_work_size()];
    double R[9], t[3], w[5] = {1, 1, 1, 1, 1};
    /* Mirrored correspondences: b is a reflected through the plane x = 0. */
    double a[15] = {10, 0, 0, 0, 20, 0, 0, 0, 30, 40, 10, 5, -20, 15, 25};
    double b[15];
    for (int i = 0; i < 5; i++)
        vm_set(b + 3 * i, -a[3 * i], a[3 * i + 1], a[3 * i + 2]);
    assert_true(naive_kabsch_det(a, b, 5) < 0);
    assert_int_equal(solver_rigid_fit(a, b, w, 5, R, t, work), SOLVER_OK);
    assert_near(vm_mat_det(R), 1.0, 1e-12);
    double RRt[9], Id[9];
    vm_mat_identity(Id);
    vm_mat_tmul(RRt, R, R);
    assert_below(mat_max_diff(RRt, Id), 1e-12);

    /* Coplanar markers with noise: the noise flips the sign of the naive
     * solution in some trials; ours stays proper and close to the truth. */
    rng r = {13};
    int flipped = 0;
    for (int trial = 0; trial < 400; trial++) {
        double p[12], m[12], q[4], R0[9], t0[3] = {0, 0, 0}, qf[4];
        for (int i = 0; i < 4; i++)
            vm_set(p + 3 * i, 60 * rng_gauss(&r), 60 * rng_gauss(&r), 0);
        rng_rot(&r, q, M_PI);
        vm_quat_to_mat(R0, q);
        apply_rt(R0, t0, p, m, 4);
        for (int k = 0; k < 12; k++)
            m[k] += 2.0 * rng_gauss(&r);
        if (naive_kabsch_det(p, m, 4) < 0)
            flipped++;
        int rc = solver_rigid_fit(p, m, w, 4, R, t, work);
        if (rc == SOLVER_ESINGULAR)
            continue;
        assert_int_equal(rc, SOLVER_OK);
        assert_near(vm_mat_det(R), 1.0, 1e-12);
        vm_mat_to_quat(qf, R);
        assert_below(qerr_deg(qf, q), 45);
    }
    assert_true(flipped > 0);
}

static void test_rigid_work_size_covers_the_lapack_query(void **state)
{
    double A[9] = {1, 2, 3, 4, 5, 6, 7, 8, 10}, S[3], U[9], VT[9], opt = 0;
    lapack_int info =
        LAPACKE_dgesvd_work(LAPACK_COL_MAJOR, 'A', 'A', 3, 3, A, 3, S, U, 3, VT, 3, &opt, -1);
    assert_int_equal(info, 0);
    assert_true(opt >= 15);
    /* 30 doubles of the work array hold H, S, U and V^T. */
    assert_true(opt + 30 <= (double)solver_rigid_work_size());
}

/* ---- solver: known solutions ---- */

static void check_exact(const solver_subject *s, const pose_set *truth, const solver_pose *o,
                        const double *gaps, double tol_deg, double tol_mm)
{
    for (size_t i = 0; i < s->nbones; i++) {
        if (qerr_deg(o[i].q, truth->q[i]) > tol_deg || vm_dist(o[i].p, truth->p[i]) > tol_mm) {
            print_error("bone %s: %.3g deg, %.3g mm\n", s->bones[i].name,
                        qerr_deg(o[i].q, truth->q[i]), vm_dist(o[i].p, truth->p[i]));
            fail();
        }
        assert_true(o[i].q[3] >= 0);
        if (gaps && s->bones[i].parent >= 0)
            assert_below(gaps[i], tol_mm);
    }
    if (gaps)
        assert_true(isnan(gaps[0]));
}

static void test_solve_recovers_random_chain_poses_exactly(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {21};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    const int want_markers[C_NB] = {4, 2, 2, 2, 0, 1, 2};
    for (int f = 0; f < 100; f++) {
        random_root(&r, rq, rp);
        chain_random_joints(&r, J);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        solver_reset(sv); /* independent random poses: each frame a new stream */
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, gaps), SOLVER_OK);
        check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        for (int i = 0; i < C_NB; i++) {
            assert_int_equal(o[i].state, SOLVER_TRACKED);
            assert_int_equal(o[i].markers, want_markers[i]);
            assert_below(o[i].err_mm, 1e-6);
        }
        /* q_rel is the parent-relative rotation; the root's is q. */
        double qr[4], qc[4];
        vm_quat_conj(qc, truth.q[C_FEMUR_R]);
        vm_quat_mul(qr, qc, truth.q[C_TIBIA_R]);
        assert_below(qerr_deg(o[C_TIBIA_R].q_rel, qr), 1e-6);
        assert_true(memcmp(o[0].q_rel, o[0].q, sizeof o[0].q) == 0);
    }
    solver_free(sv);
    solver_subject_free(s);
}

/* Full-body joints: every joint random except the marker-less toes and
 * clavicles and the one-marker hands, which swing about an axis
 * perpendicular to the finger marker (their roll comes from the forearm). */
static void fullbody_random_joints(const solver_subject *s, rng *r, double J[][4])
{
    identity_joints(J, s->nbones);
    for (size_t i = 1; i < s->nbones; i++) {
        const char *n = s->bones[i].name;
        if (!strncmp(n, "toes", 4) || !strncmp(n, "clavicle", 8))
            continue;
        if (!strncmp(n, "hand", 4)) {
            rng_hinge(r, J[i], 40 / DEG); /* one marker: a hinge is observable */
            continue;
        }
        rng_rot(r, J[i], 35 / DEG);
    }
}

static void test_solve_recovers_random_fullbody_poses_exactly(void **state)
{
    solver_subject *s = fullbody_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {22};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    int hand = solver_subject_bone_find(s, "hand_r"), toes = solver_subject_bone_find(s, "toes_l");
    int hum = solver_subject_bone_find(s, "humerus_l");
    for (int f = 0; f < 100; f++) {
        random_root(&r, rq, rp);
        fullbody_random_joints(s, &r, J);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, gaps), SOLVER_OK);
        check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        for (size_t i = 0; i < s->nbones; i++)
            assert_int_equal(o[i].state, SOLVER_TRACKED);
        assert_int_equal(o[hand].markers, 1);
        assert_int_equal(o[toes].markers, 0);
        assert_int_equal(o[hum].markers, 3);
        assert_int_equal(o[0].markers, 4);
    }
    solver_free(sv);
    solver_subject_free(s);
}

/* Per-bone RMS orientation (deg) and position (mm) errors with 0.5 mm noise. */
static void noise_run(solver_subject *s, bool fullbody, double *rms_deg, double *rms_mm,
                      double *err_mean)
{
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {31};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    const int frames = 400;
    for (size_t i = 0; i < s->nbones; i++)
        rms_deg[i] = rms_mm[i] = err_mean[i] = 0;
    for (int f = 0; f < frames; f++) {
        random_root(&r, rq, rp);
        if (fullbody)
            fullbody_random_joints(s, &r, J);
        else
            chain_random_joints(&r, J);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        for (size_t k = 0; k < 3 * s->nmarkers; k++)
            xyz[k] += 0.5 * rng_gauss(&r);
        solver_reset(sv); /* independent random poses: each frame a new stream */
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, NULL), SOLVER_OK);
        for (size_t i = 0; i < s->nbones; i++) {
            assert_int_equal(o[i].state, SOLVER_TRACKED);
            double e = qerr_deg(o[i].q, truth.q[i]), d = vm_dist(o[i].p, truth.p[i]);
            rms_deg[i] += e * e;
            rms_mm[i] += d * d;
            err_mean[i] += o[i].err_mm / frames;
        }
    }
    for (size_t i = 0; i < s->nbones; i++) {
        rms_deg[i] = sqrt(rms_deg[i] / frames);
        rms_mm[i] = sqrt(rms_mm[i] / frames);
    }
    solver_free(sv);
}

/* Bounds measured for these seeds (largest: chain 1.00 deg tibia_r, 1.33 mm
 * toes_r; full body 1.87 deg humerus_r, 1.77 mm radius_l) with ~30 % margin.
 * Roll about a long bone's axis is the weak direction: its markers sit only
 * 20-75 mm off the axis. */
static void test_solve_with_half_millimetre_noise_stays_within_bounds(void **state)
{
    double deg[NB_MAX], mm[NB_MAX], em[NB_MAX];
    solver_subject *s = chain_subject();
    noise_run(s, false, deg, mm, em);
    for (int i = 0; i < C_NB; i++) {
        if (getenv("TEST_SOLVE_VERBOSE"))
            fprintf(stderr, "chain %-8s %.3f deg %.3f mm err %.3f mm\n", s->bones[i].name, deg[i],
                    mm[i], em[i]);
        assert_below(deg[i], 1.3);
        assert_below(mm[i], 1.7);
        assert_true(deg[i] > 0.1); /* the noise is really there */
    }
    /* The pelvis fit averages four markers. */
    assert_below(deg[C_PELVIS], 0.35);
    assert_below(mm[C_PELVIS], 0.6);
    /* The residual is about the noise for bones with markers; none for toes. */
    assert_true(em[C_PELVIS] > 0.4 && em[C_PELVIS] < 0.8);
    assert_true(em[C_TOES_R] == 0);
    solver_subject_free(s);

    s = fullbody_subject();
    noise_run(s, true, deg, mm, em);
    for (size_t i = 0; i < s->nbones; i++) {
        if (getenv("TEST_SOLVE_VERBOSE"))
            fprintf(stderr, "full  %-10s %.3f deg %.3f mm err %.3f mm\n", s->bones[i].name, deg[i],
                    mm[i], em[i]);
        assert_below(deg[i], 2.5);
        assert_below(mm[i], 2.3);
    }
    const char *wide[3] = {"pelvis", "thorax", "head"};
    for (int j = 0; j < 3; j++)
        assert_below(deg[solver_subject_bone_find(s, wide[j])], 0.45);
    solver_subject_free(s);
}

/* ---- occlusion ---- */

static void test_occlusion_switches_to_anchored_and_two_point_fits(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {41};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    int rthi = solver_subject_marker_find(s, "RTHI");
    for (int f = 0; f < 50; f++) {
        random_root(&r, rq, rp);
        chain_random_joints(&r, J);
        /* Hinges about the joint's flexion axis, which two points
         * determine exactly. */
        rng_hinge(&r, J[C_FEMUR_R], 40 / DEG);
        rng_hinge(&r, J[C_TIBIA_R], 40 / DEG);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        hide(s, xyz, "RPSI"); /* pelvis: 3 markers */
        hide(s, xyz, "RKNE"); /* femur_r: hip anchor + RTHI */
        hide(s, xyz, "RTIB"); /* tibia_r: knee anchor + RANK */
        hide(s, xyz, "LTIB"); /* tibia_l: knee anchor + LANK */
        solver_reset(sv);     /* independent random poses: each frame a new stream */
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, gaps), SOLVER_OK);
        check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        const int want[C_NB] = {3, 1, 1, 2, 0, 1, 1};
        for (int i = 0; i < C_NB; i++) {
            assert_int_equal(o[i].state, SOLVER_TRACKED);
            assert_int_equal(o[i].markers, want[i]);
            assert_below(o[i].err_mm, 1e-6);
        }
        /* A two-point bone sits exactly on its parent's joint. */
        assert_true(gaps[C_FEMUR_R] < 1e-9);
    }

    /* A general joint rotation (with roll) still gets the direction hip ->
     * RTHI and the origin exactly; only the roll is the reference one. */
    for (int f = 50; f < 100; f++) {
        random_root(&r, rq, rp);
        chain_random_joints(&r, J);
        quat_axis_deg(J[C_FEMUR_R], s->markers[rthi].pos[0], s->markers[rthi].pos[1],
                      s->markers[rthi].pos[2], 25); /* pure roll */
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        hide(s, xyz, "RKNE");
        solver_reset(sv); /* independent random poses: each frame a new stream */
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, gaps), SOLVER_OK);
        double Rt[9], Re[9], dt[3], de[3];
        vm_quat_to_mat(Rt, truth.q[C_FEMUR_R]);
        vm_quat_to_mat(Re, o[C_FEMUR_R].q);
        vm_mat_mulv(dt, Rt, s->markers[rthi].pos);
        vm_mat_mulv(de, Re, s->markers[rthi].pos);
        double c[3];
        vm_cross(c, dt, de);
        assert_below(atan2(vm_norm(c), vm_dot(dt, de)) * DEG, 1e-6);
        assert_below(vm_dist(o[C_FEMUR_R].p, truth.p[C_FEMUR_R]), 1e-6);
        /* The whole roll is missed: exactly the 25 degrees applied. */
        assert_near(qerr_deg(o[C_FEMUR_R].q, truth.q[C_FEMUR_R]), 25, 1e-6);
        assert_int_equal(o[C_FEMUR_R].markers, 1);
    }
    solver_free(sv);
    solver_subject_free(s);
}

static void test_collinear_markers_reduce_to_the_two_farthest(void **state)
{
    /* A root bar with three collinear markers along its axis: no rigid fit,
     * no parent; the two outer markers give the direction and the previous
     * rotation the roll. */
    solver_subject *s = solver_subject_new(2, 5);
    double q[4], id[4];
    vm_quat_identity(id);
    base_q(q);
    int bar = add_bone(s, "bar", -1, 0, 0, 1000, q, 300);
    int tip = add_bone(s, "tip", bar, 0, 300, 0, id, 100);
    add_marker(s, "B1", bar, 0, 50, 0);
    add_marker(s, "B2", bar, 0, 150, 0);
    add_marker(s, "B3", bar, 0, 250, 0);
    add_marker(s, "T1", tip, 0, 50, 0);
    add_marker(s, "T2", tip, 0, 100, 0);
    assert_int_equal(solver_subject_finish(s, NULL), SOLVER_OK);
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);

    double J[2][4], xyz[15], gaps[2], rp[3] = {0, 0, 1000}, sw[4], rq[4];
    solver_pose o[2];
    pose_set truth;
    identity_joints(J, 2);
    rng r = {42};
    for (int f = 0; f < 20; f++) {
        /* A hinge of the bar away from rest; the reference is the previous
         * rotation, so restart from rest every frame. */
        rng_hinge(&r, sw, 30 / DEG);
        vm_quat_mul(rq, q, sw);
        solver_reset(sv);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        assert_int_equal(solver_solve(sv, xyz, 0, o, gaps), SOLVER_OK);
        assert_int_equal(o[bar].state, SOLVER_TRACKED);
        assert_int_equal(o[bar].markers, 2);
        assert_below(qerr_deg(o[bar].q, truth.q[bar]), 1e-6);
        assert_below(vm_dist(o[bar].p, truth.p[bar]), 1e-6);
        /* The tip: anchor + two collinear markers on its axis through the
         * joint: also reduced to the anchor and the farther marker. */
        assert_int_equal(o[tip].state, SOLVER_TRACKED);
        assert_int_equal(o[tip].markers, 1);
        assert_below(qerr_deg(o[tip].q, truth.q[tip]), 1e-6);
        assert_below(gaps[tip], 1e-9);
    }
    solver_free(sv);
    solver_subject_free(s);
}

/* ---- prediction ---- */

static void test_hidden_bone_is_predicted_then_lost_then_recovers(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX], prev[NB_MAX];
    pose_set truth;
    const double dt = 1.0 / 128; /* exact in binary: frame 12 is 0.09375 s after */
    quat_axis_deg(rq, 0, 0, 1, 20);
    identity_joints(J, C_NB);
    quat_axis_deg(J[C_FEMUR_R], 0, 0, 1, 15);
    const int last_tracked = 9; /* frames 10..29 are hidden */
    for (int f = 0; f < 40; f++) {
        double t = f * dt;
        vm_set(rp, 1300 * t, 100 * t, 950);
        /* ankle at a constant rate about a fixed axis */
        quat_axis_deg(J[C_TALUS_R], 1, 0.3, 0.2, 10 + 120 * t);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        bool hidden = f > last_tracked && f < 30;
        if (hidden) {
            hide(s, xyz, "RHEE");
            hide(s, xyz, "RTOE");
        }
        assert_int_equal(solver_solve(sv, xyz, t, o, gaps), SOLVER_OK);
        int since = f - last_tracked;
        if (!hidden) {
            assert_int_equal(o[C_TALUS_R].state, SOLVER_TRACKED);
            assert_int_equal(o[C_TALUS_R].markers, 2);
            check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        } else if (since * dt <= s->predict_max_s) {
            /* 12 frames: constant angular and linear velocity extrapolate
             * exactly; the origin stays on the ankle anchor. */
            assert_true(since <= 12);
            assert_int_equal(o[C_TALUS_R].state, SOLVER_PREDICTED);
            assert_int_equal(o[C_TOES_R].state, SOLVER_PREDICTED);
            assert_int_equal(o[C_TALUS_R].markers, 0);
            assert_true(o[C_TALUS_R].err_mm == 0);
            check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        } else {
            assert_true(since >= 13);
            assert_int_equal(o[C_TALUS_R].state, SOLVER_LOST);
            assert_int_equal(o[C_TOES_R].state, SOLVER_LOST);
            assert_int_equal(o[C_TIBIA_R].state, SOLVER_TRACKED);
            assert_true(isnan(gaps[C_TALUS_R]));
            assert_true(isnan(gaps[C_TOES_R]));
            /* frozen at the last predicted pose */
            assert_memory_equal(o[C_TALUS_R].q, prev[C_TALUS_R].q, sizeof o[0].q);
            assert_memory_equal(o[C_TALUS_R].p, prev[C_TALUS_R].p, sizeof o[0].p);
            assert_true(qerr_deg(o[C_TALUS_R].q, truth.q[C_TALUS_R]) > 0.5);
        }
        memcpy(prev, o, sizeof o);
    }
    solver_free(sv);
    solver_subject_free(s);
}

static void test_root_prediction_extrapolates_and_children_stay_tracked(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    const double dt = 1.0 / 128;
    identity_joints(J, C_NB);
    double base[4], spin[4];
    base_q(base);
    for (int f = 0; f < 24; f++) {
        double t = f * dt;
        quat_axis_deg(spin, 0.2, 0.1, 1, 90 * t); /* 90 deg/s about a fixed world axis */
        vm_quat_mul(rq, spin, base);
        vm_set(rp, 1300 * t, -200 * t, 950 + 50 * t);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        if (f >= 5) {
            hide(s, xyz, "LASI");
            hide(s, xyz, "RASI");
            hide(s, xyz, "LPSI");
            hide(s, xyz, "RPSI");
        }
        assert_int_equal(solver_solve(sv, xyz, t, o, gaps), SOLVER_OK);
        solver_state want = f < 5 ? SOLVER_TRACKED : f - 4 <= 12 ? SOLVER_PREDICTED : SOLVER_LOST;
        assert_int_equal(o[C_PELVIS].state, want);
        if (want != SOLVER_LOST) {
            check_exact(s, &truth, o, gaps, 1e-6, 1e-6);
        } else {
            /* the root is lost; its children are solved from their own
             * two markers (no anchor), with the previous rotation as the
             * reference, and are no longer exact in roll */
            assert_true(isnan(gaps[C_FEMUR_R]));
            assert_int_equal(o[C_TIBIA_R].state, SOLVER_TRACKED);
        }
        assert_int_equal(o[C_FEMUR_R].state, SOLVER_TRACKED);
        /* femur_l has one marker: without the hip anchor it is predicted */
        assert_int_equal(o[C_FEMUR_L].state,
                         want == SOLVER_LOST ? SOLVER_PREDICTED : SOLVER_TRACKED);
    }
    solver_free(sv);
    solver_subject_free(s);
}

static void test_first_frame_without_markers_is_lost_at_rest(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    for (size_t k = 0; k < 3 * s->nmarkers; k++)
        xyz[k] = NAN;
    assert_int_equal(solver_solve(sv, xyz, 0.5, o, gaps), SOLVER_OK);
    for (int i = 0; i < C_NB; i++) {
        double q[4];
        memcpy(q, s->bones[i].rest_q, sizeof q);
        vm_quat_canon(q);
        assert_int_equal(o[i].state, SOLVER_LOST);
        assert_int_equal(o[i].markers, 0);
        assert_below(qerr_deg(o[i].q, q), 1e-9);
        assert_below(vm_dist(o[i].p, s->bones[i].rest_p), 1e-9);
        assert_true(isnan(gaps[i]));
    }
    assert_string_equal(solver_state_name(SOLVER_TRACKED), "tracked");
    assert_string_equal(solver_state_name(SOLVER_PREDICTED), "predicted");
    assert_string_equal(solver_state_name(SOLVER_LOST), "lost");
    solver_free(sv);
    solver_subject_free(s);
}

/* ---- roll ---- */

static void test_roll_marker_recovers_a_twisted_two_point_bone(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    const double *lkne = s->markers[solver_subject_marker_find(s, "LKNE")].pos;
    rng r = {51};
    for (int f = 0; f < 30; f++) {
        random_root(&r, rq, rp);
        identity_joints(J, C_NB);
        double twist = 10 + 50 * rng_u(&r) * (f % 2 ? 1 : -1);
        /* femur_l twisted about the hip -> knee axis, knee at rest flexion */
        quat_axis_deg(J[C_FEMUR_L], lkne[0], lkne[1], lkne[2], twist);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        solver_reset(sv); /* independent random poses: each frame a new stream */
        assert_int_equal(solver_solve(sv, xyz, f * 0.01, o, gaps), SOLVER_OK);
        assert_int_equal(o[C_FEMUR_L].state, SOLVER_TRACKED);
        assert_int_equal(o[C_FEMUR_L].markers, 1);
        assert_below(qerr_deg(o[C_FEMUR_L].q, truth.q[C_FEMUR_L]), 1e-6);
        assert_below(gaps[C_FEMUR_L], 1e-9);

        /* Without the roll marker the reference roll (pelvis times rest
         * relative) is kept: the twist is missed entirely. */
        double hidden[3 * NM_MAX];
        memcpy(hidden, xyz, sizeof hidden);
        hide(s, hidden, "LANK");
        assert_int_equal(solver_solve(sv, hidden, f * 0.01 + 0.005, o, gaps), SOLVER_OK);
        assert_int_equal(o[C_FEMUR_L].state, SOLVER_TRACKED);
        assert_near(qerr_deg(o[C_FEMUR_L].q, truth.q[C_FEMUR_L]), fabs(twist), 1e-6);
        double qref[4];
        vm_quat_mul(qref, o[C_PELVIS].q, s->bones[C_FEMUR_L].rest_q_rel);
        assert_below(qerr_deg(o[C_FEMUR_L].q, qref), 1e-6);
    }

    /* Straight knee: hip, knee and ankle nearly in line, the projection is
     * degenerate and the roll stays the reference one. */
    for (int f = 0; f < 10; f++) {
        random_root(&r, rq, rp);
        identity_joints(J, C_NB);
        quat_axis_deg(J[C_FEMUR_L], lkne[0], lkne[1], lkne[2], 30);
        quat_axis_deg(J[C_TIBIA_L], 0, 0, 1, 30); /* undoes the rest flexion */
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        assert_int_equal(solver_solve(sv, xyz, 1 + f * 0.01, o, gaps), SOLVER_OK);
        assert_int_equal(o[C_FEMUR_L].state, SOLVER_TRACKED);
        double qref[4];
        vm_quat_mul(qref, o[C_PELVIS].q, s->bones[C_FEMUR_L].rest_q_rel);
        assert_below(qerr_deg(o[C_FEMUR_L].q, qref), 1e-6);
        assert_near(qerr_deg(o[C_FEMUR_L].q, truth.q[C_FEMUR_L]), 30, 1e-6);
    }
    solver_free(sv);
    solver_subject_free(s);
}

/* ---- gaps ---- */

static void test_gaps_are_zero_when_anchored_and_show_dislocations(void **state)
{
    solver_subject *s = fullbody_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {61};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    int hum = solver_subject_bone_find(s, "humerus_r");
    int rad = solver_subject_bone_find(s, "radius_r");
    int tib = solver_subject_bone_find(s, "tibia_l");
    random_root(&r, rq, rp);
    fullbody_random_joints(s, &r, J);
    fk(s, rq, rp, J, &truth);
    marker_xyz(s, &truth, xyz);
    assert_int_equal(solver_solve(sv, xyz, 0, o, gaps), SOLVER_OK);
    check_exact(s, &truth, o, gaps, 1e-6, 1e-6);

    /* The humerus has three markers of its own (no anchor): shifting them
     * by 25 mm dislocates the shoulder by exactly 25 mm; the forearm, also
     * fitted from its own markers, stays where it was and shows the elbow. */
    const char *hm[3] = {"RSHO", "RUPA", "RELB"};
    double shift[3] = {0, 15, 20};
    for (int j = 0; j < 3; j++) {
        int k = solver_subject_marker_find(s, hm[j]);
        vm_add(xyz + 3 * k, xyz + 3 * k, shift);
    }
    assert_int_equal(solver_solve(sv, xyz, 0.01, o, gaps), SOLVER_OK);
    assert_near(gaps[hum], 25, 1e-6);
    assert_near(gaps[rad], 25, 1e-6);
    assert_below(vm_dist(o[rad].p, truth.p[rad]), 1e-6);

    /* A two-marker bone fitted with its anchor (weight 10 against 1 + 1):
     * the anchor holds it near the joint and the fit tilts instead, so the
     * gap shows only part of the 25 mm and the residual shows the rest. */
    marker_xyz(s, &truth, xyz);
    const char *tm[2] = {"LTIB", "LANK"};
    for (int j = 0; j < 2; j++) {
        int k = solver_subject_marker_find(s, tm[j]);
        vm_add(xyz + 3 * k, xyz + 3 * k, shift);
    }
    assert_int_equal(solver_solve(sv, xyz, 0.02, o, gaps), SOLVER_OK);
    if (getenv("TEST_SOLVE_VERBOSE"))
        fprintf(stderr, "tibia gap %.3f err %.3f\n", gaps[tib], o[tib].err_mm);
    assert_true(gaps[tib] > 0.5 && gaps[tib] < 5);
    assert_true(o[tib].err_mm > 3);
    assert_below(gaps[hum], 1e-6);
    solver_free(sv);
    solver_subject_free(s);
}

/* A sliding joint: femur_l's anchor follows LASI's deviation from the
 * pelvis fit (as the shoulder follows SHO on the thorax). */
static void test_anchor_marker_slides_the_joint(void **state)
{
    solver_subject *s = chain_subject();
    int lasi = solver_subject_marker_find(s, "LASI");
    s->bones[C_FEMUR_L].anchor_marker = lasi;
    assert_int_equal(solver_subject_finish(s, NULL), SOLVER_OK);
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    rng r = {71};
    random_root(&r, rq, rp);
    chain_random_joints(&r, J);
    fk(s, rq, rp, J, &truth);
    marker_xyz(s, &truth, xyz);
    assert_int_equal(solver_solve(sv, xyz, 0, o, gaps), SOLVER_OK);
    check_exact(s, &truth, o, gaps, 1e-6, 1e-6); /* no deviation: no slide */

    double shift[3] = {8, -3, 5};
    vm_add(xyz + 3 * lasi, xyz + 3 * lasi, shift);
    assert_int_equal(solver_solve(sv, xyz, 0.01, o, gaps), SOLVER_OK);
    /* expected anchor: the pelvis fit's joint plus LASI's residual */
    double R[9], j[3], m[3], dev[3];
    vm_quat_to_mat(R, o[C_PELVIS].q);
    vm_mat_mulv(j, R, s->bones[C_FEMUR_L].joint_in_parent);
    vm_add(j, j, o[C_PELVIS].p);
    vm_mat_mulv(m, R, s->markers[lasi].pos);
    vm_add(m, m, o[C_PELVIS].p);
    vm_sub(dev, xyz + 3 * lasi, m);
    assert_true(vm_norm(dev) > 3); /* the fit leaves a real residual */
    vm_add(j, j, dev);
    /* femur_l has 2 own markers + the anchor: 3 points, so the anchor is
     * matched in the least-squares sense; its gap is measured from the slid
     * joint and stays small */
    assert_below(vm_dist(o[C_FEMUR_L].p, j), 1.5);
    assert_below(gaps[C_FEMUR_L], 1.5);
    /* LASI hidden: no slide */
    hide(s, xyz, "LASI");
    assert_int_equal(solver_solve(sv, xyz, 0.02, o, gaps), SOLVER_OK);
    assert_int_equal(o[C_FEMUR_L].state, SOLVER_TRACKED);
    solver_free(sv);
    solver_subject_free(s);
}

/* ---- stream handling ---- */

/* Field by field (solver_pose has padding), bit for bit. */
static void assert_poses_equal(const solver_pose *a, const solver_pose *b, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        assert_memory_equal(a[i].p, b[i].p, sizeof a[i].p);
        assert_memory_equal(a[i].q, b[i].q, sizeof a[i].q);
        assert_memory_equal(a[i].q_rel, b[i].q_rel, sizeof a[i].q_rel);
        assert_int_equal(a[i].state, b[i].state);
        assert_memory_equal(&a[i].err_mm, &b[i].err_mm, sizeof a[i].err_mm);
        assert_int_equal(a[i].markers, b[i].markers);
    }
}

static void test_time_going_backwards_restarts_the_stream(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv, *fresh;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    assert_int_equal(solver_new(s, &fresh), SOLVER_OK);
    rng r = {71};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], g1[NB_MAX], g2[NB_MAX];
    solver_pose o[NB_MAX], o2[NB_MAX];
    pose_set truth;
    for (int f = 0; f < 10; f++) {
        random_root(&r, rq, rp);
        chain_random_joints(&r, J);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        assert_int_equal(solver_solve(sv, xyz, 5 + f * 0.01, o, g1), SOLVER_OK);
    }
    /* Same-time frame without the talus markers: a restart, so no history:
     * lost at rest rather than predicted. */
    hide(s, xyz, "RHEE");
    hide(s, xyz, "RTOE");
    hide(s, xyz, "LKNE");
    assert_int_equal(solver_solve(sv, xyz, 5.09, o, g1), SOLVER_OK);
    assert_int_equal(o[C_TALUS_R].state, SOLVER_LOST);
    assert_below(vm_dist(o[C_TALUS_R].p, s->bones[C_TALUS_R].rest_p), 1e-9);
    assert_int_equal(solver_solve(fresh, xyz, 5.09, o2, g2), SOLVER_OK);
    assert_poses_equal(o, o2, C_NB);
    assert_memory_equal(g1, g2, sizeof(double) * C_NB);

    /* And going backwards in time: the same. */
    assert_int_equal(solver_solve(sv, xyz, 5.10, o, g1), SOLVER_OK);
    assert_int_equal(solver_solve(sv, xyz, 1.0, o, g1), SOLVER_OK);
    solver_reset(fresh);
    assert_int_equal(solver_solve(fresh, xyz, 1.0, o2, g2), SOLVER_OK);
    assert_poses_equal(o, o2, C_NB);
    assert_int_equal(o[C_TALUS_R].state, SOLVER_LOST);
    assert_int_equal(o[C_TIBIA_R].state, SOLVER_TRACKED);
    solver_free(sv);
    solver_free(fresh);
    solver_subject_free(s);
}

static void test_solve_rejects_null_arguments(void **state)
{
    solver_subject *s = chain_subject();
    solver *sv = NULL;
    assert_int_equal(solver_new(NULL, &sv), SOLVER_EINVAL);
    assert_null(sv);
    assert_int_equal(solver_new(s, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double xyz[3 * NM_MAX] = {0};
    solver_pose o[NB_MAX];
    assert_int_equal(solver_solve(NULL, xyz, 0, o, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_solve(sv, NULL, 0, o, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_solve(sv, xyz, 0, NULL, NULL), SOLVER_EINVAL);
    /* all-zero markers: every set coincident, nothing fits, no failure */
    assert_int_equal(solver_solve(sv, xyz, 0, o, NULL), SOLVER_OK);
    assert_int_equal(o[C_PELVIS].state, SOLVER_LOST);
    solver_free(sv);
    solver_free(NULL);
    solver_reset(NULL);
    solver_subject_free(s);
}

/* ---- outlier rejection (local mode) on a synthetic walk ---- */

typedef enum corrupt_kind {
    CORRUPT_NONE,
    CORRUPT_SWAP, /* m0 and m1 trade positions */
    CORRUPT_WILD, /* m0 moved by off[] in world mm */
    CORRUPT_MOVE  /* m0 re-stuck off[] mm away on its bone (bone-local), for good */
} corrupt_kind;

typedef struct corrupt {
    corrupt_kind kind;
    const char *bone, *m0, *m1;
    int start, len; /* corrupted frames [start, start + len) */
    double off[3];
} corrupt;

#define OUT_FRAMES 160
#define OUT_AFTER 30 /* frames watched after the corruption ends */

typedef struct outlier_run {
    double max_deg, max_mm;     /* watched bone, corrupted frames and OUT_AFTER after */
    double all_deg, all_mm;     /* every tracked bone, same frames */
    int rej[OUT_FRAMES];        /* solver_rejected(bone) per frame */
    int markers[OUT_FRAMES];    /* its markers used per frame */
    double dev_deg[OUT_FRAMES]; /* its deviation from the clean run per frame */
    double dev_mm[OUT_FRAMES];
    size_t total; /* solver_rejected_total at the end */
    long allocs;  /* allocations inside solver_solve */
} outlier_run;

static void corrupt_frame(const solver_subject *s, const corrupt *c, const solver_pose *truth,
                          int f, double *xyz)
{
    if (c->kind == CORRUPT_NONE || f < c->start || f >= c->start + c->len)
        return;
    int k0 = solver_subject_marker_find(s, c->m0);
    assert_true(k0 >= 0);
    double *x0 = xyz + 3 * (size_t)k0;
    if (c->kind == CORRUPT_SWAP) {
        int k1 = solver_subject_marker_find(s, c->m1);
        assert_true(k1 >= 0);
        double tmp[3], *x1 = xyz + 3 * (size_t)k1;
        vm_copy(tmp, x0);
        vm_copy(x0, x1);
        vm_copy(x1, tmp);
    } else if (c->kind == CORRUPT_WILD) {
        vm_add(x0, x0, c->off);
    } else {
        double R[9], d[3];
        vm_quat_to_mat(R, truth[s->markers[k0].bone].q);
        vm_mat_mulv(d, R, c->off);
        vm_add(x0, x0, d);
    }
}

/* Walks the full-body subject (0.5 mm noise, 100 Hz) through OUT_FRAMES
 * frames twice in step, clean and with the corruption c, and records how
 * far the corrupted run's watched bone (and every bone) is from the clean
 * run's, which has the same noise: the rule's effect alone. */
static void outlier_walk(const corrupt *c, outlier_run *out)
{
    solver_subject *s = fullbody_subject();
    int bone = solver_subject_bone_find(s, c->bone);
    assert_true(bone >= 0);
    solver_synth_config cfg;
    solver_synth_config_init(&cfg);
    cfg.noise_mm = 0.5;
    cfg.seed = 5;
    solver_synth *sy;
    solver *sv, *ref;
    assert_int_equal(solver_synth_new(s, &cfg, &sy), SOLVER_OK);
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    assert_int_equal(solver_new(s, &ref), SOLVER_OK);
    memset(out, 0, sizeof *out);
    double xyz[3 * NM_MAX], bad[3 * NM_MAX];
    solver_pose truth[NB_MAX], o[NB_MAX], oc[NB_MAX];
    int end = c->start + c->len + OUT_AFTER;
    for (int f = 0; f < OUT_FRAMES; f++) {
        assert_int_equal(solver_synth_next(sy, xyz, truth), SOLVER_OK);
        memcpy(bad, xyz, sizeof(double) * 3 * s->nmarkers);
        corrupt_frame(s, c, truth, f, bad);
        assert_int_equal(solver_solve(ref, xyz, f / cfg.rate, oc, NULL), SOLVER_OK);
#ifdef COUNT_ALLOCS
        nallocs = 0;
        count_allocs = 1;
#endif
        int rc = solver_solve(sv, bad, f / cfg.rate, o, NULL);
#ifdef COUNT_ALLOCS
        count_allocs = 0;
        out->allocs += nallocs;
#endif
        assert_int_equal(rc, SOLVER_OK);
        out->rej[f] = solver_rejected(sv, (size_t)bone);
        out->markers[f] = o[bone].markers;
        out->dev_deg[f] = qerr_deg(o[bone].q, oc[bone].q);
        out->dev_mm[f] = vm_dist(o[bone].p, oc[bone].p);
        if (f < c->start || f >= end)
            continue;
        for (size_t i = 0; i < s->nbones; i++) {
            double de = qerr_deg(o[i].q, oc[i].q), dm = vm_dist(o[i].p, oc[i].p);
            out->all_deg = de > out->all_deg ? de : out->all_deg;
            out->all_mm = dm > out->all_mm ? dm : out->all_mm;
            if ((int)i == bone) {
                out->max_deg = de > out->max_deg ? de : out->max_deg;
                out->max_mm = dm > out->max_mm ? dm : out->max_mm;
            }
        }
    }
    out->total = solver_rejected_total(sv);
    assert_int_equal(solver_rejected(sv, s->nbones), 0);
    assert_int_equal(out->allocs, 0); /* rejections and stand-ins allocate nothing */
    solver_free(sv);
    solver_free(ref);
    solver_synth_free(sy);
    solver_subject_free(s);
}

static int count_rejecting(const outlier_run *r, int from, int to)
{
    int n = 0;
    for (int f = from; f < to; f++)
        n += r->rej[f] > 0;
    return n;
}

static void report(const char *what, const corrupt *c, const outlier_run *r)
{
    print_message("  %-30s %s: %.3f deg / %.3f mm (all bones %.3f deg / %.3f mm), "
                  "%d frames rejecting, total %zu\n",
                  what, c->bone, r->max_deg, r->max_mm, r->all_deg, r->all_mm,
                  count_rejecting(r, 0, OUT_FRAMES), r->total);
}

static void test_outliers_clean_walk_rejects_nothing(void **state)
{
    corrupt c = {CORRUPT_NONE, "humerus_r", NULL, NULL, 0, OUT_FRAMES - OUT_AFTER, {0, 0, 0}};
    outlier_run r;
    outlier_walk(&c, &r);
    assert_int_equal(r.total, 0);
    assert_int_equal(count_rejecting(&r, 0, OUT_FRAMES), 0);
    assert_below(r.all_deg, 1e-9); /* the two solvers agree bit for bit */
}

/* A swapped pair for one frame: both are suspect, both rejected, and the
 * bone is fitted to its remaining markers and stand-ins. Deviation from the
 * clean run measured: radius_l 0.51 deg / 0.86 mm, thorax 0.26 / 1.28,
 * head 0.55 / 1.66, pelvis 0.35 / 0.49; humerus_r 4.6 / 2.0 (its three
 * markers are nearly collinear: the clean run's roll jitters by 4 deg with
 * 0.5 mm noise, so its prediction is that poor). */
static void test_outliers_one_frame_swap_is_rejected(void **state)
{
    corrupt cs[] = {
        {CORRUPT_SWAP, "radius_l", "LFRA", "LWRA", 40, 1, {0, 0, 0}}, /* 3 markers */
        {CORRUPT_SWAP, "head", "LFHD", "LBHD", 40, 1, {0, 0, 0}},     /* 4 */
        {CORRUPT_SWAP, "pelvis", "LASI", "RPSI", 40, 1, {0, 0, 0}},   /* 4 */
        {CORRUPT_SWAP, "thorax", "C7", "STRN", 40, 1, {0, 0, 0}},     /* 5 */
        {CORRUPT_SWAP, "humerus_r", "RUPA", "RELB", 40, 1, {0, 0, 0}},
    };
    const double lim_deg[] = {1, 1, 1, 1, 6}, lim_mm[] = {2, 2, 2, 2, 3};
    for (size_t i = 0; i < sizeof cs / sizeof cs[0]; i++) {
        outlier_run r;
        outlier_walk(&cs[i], &r);
        report("swap, 1 frame", &cs[i], &r);
        assert_int_equal(r.rej[39], 0);
        assert_int_equal(r.rej[40], 2);
        assert_int_equal(r.rej[41], 0);
        assert_int_equal(r.total, 2);
        assert_below(r.max_deg, lim_deg[i]);
        assert_below(r.max_mm, lim_mm[i]);
        /* and the frame after is the clean run's again */
        assert_below(r.dev_deg[41], 1e-6);
        assert_below(r.dev_mm[41], 1e-6);
    }
}

/* A swapped pair for 20 frames. The rule rejects the pair in every frame;
 * with five markers (thorax, three left, the pair judged against a fit of
 * those) the bone stays within 0.65 deg / 3.0 mm of the clean run. With
 * fewer real points the rejected pair stands in at its predicted place for
 * three frames, then is missing (before: stand-ins fed back for all 20
 * frames drifted, radius_l 23.6 deg / 88 mm, and the head's fit accepted
 * the swap flipped, 178 deg). Measured: radius_l (one real marker left,
 * then anchored to the elbow) 3.5 deg / 4.8 mm for 3 frames, 12.4 deg /
 * 4.8 mm over the 20; head 0.94 deg / 2.5 mm. The moment the labels are
 * right again the bone is the clean run's. */
static void test_outliers_twenty_frame_swap(void **state)
{
    corrupt thorax = {CORRUPT_SWAP, "thorax", "C7", "STRN", 40, 20, {0, 0, 0}};
    outlier_run r;
    outlier_walk(&thorax, &r);
    report("swap, 20 frames", &thorax, &r);
    assert_int_equal(count_rejecting(&r, 40, 60), 20);
    assert_int_equal(r.total, 40);
    assert_below(r.max_deg, 1);
    assert_below(r.max_mm, 4);

    corrupt radius = {CORRUPT_SWAP, "radius_l", "LFRA", "LWRA", 40, 20, {0, 0, 0}};
    outlier_walk(&radius, &r);
    report("swap, 20 frames", &radius, &r);
    assert_int_equal(count_rejecting(&r, 40, 60), 20);
    assert_int_equal(r.total, 40);
    for (int f = 40; f < 43; f++) {
        assert_below(r.dev_deg[f], 4);
        assert_below(r.dev_mm[f], 5.5);
    }
    assert_below(r.max_deg, 15);
    assert_below(r.max_mm, 6);
    for (int f = 60; f < OUT_FRAMES; f++) {
        assert_int_equal(r.rej[f], 0);
        assert_below(r.dev_deg[f], 1e-6);
    }

    corrupt head = {CORRUPT_SWAP, "head", "LFHD", "LBHD", 40, 20, {0, 0, 0}};
    outlier_walk(&head, &r);
    report("swap, 20 frames", &head, &r);
    for (int f = 40; f < 60; f++)
        assert_int_equal(r.rej[f], 2);
    assert_int_equal(r.total, 40);
    assert_below(r.max_deg, 1.5);
    assert_below(r.max_mm, 3.5);
    for (int f = 60; f < OUT_FRAMES; f++)
        assert_below(r.dev_deg[f], 1e-6);
}

/* One marker 200 mm off for one frame: rejected, the bone within 0.53 deg
 * / 0.83 mm of the clean run (measured). */
static void test_outliers_wild_marker_is_rejected(void **state)
{
    corrupt cs[] = {
        {CORRUPT_WILD, "humerus_r", "RUPA", NULL, 40, 1, {200, 0, 0}},
        {CORRUPT_WILD, "radius_l", "LWRB", NULL, 40, 1, {0, 200, 0}},
        {CORRUPT_WILD, "pelvis", "RPSI", NULL, 40, 1, {0, 0, 200}},
        {CORRUPT_WILD, "head", "RFHD", NULL, 40, 1, {0, 200, 0}},
    };
    for (size_t i = 0; i < sizeof cs / sizeof cs[0]; i++) {
        outlier_run r;
        outlier_walk(&cs[i], &r);
        report("wild +200 mm", &cs[i], &r);
        assert_int_equal(r.rej[40], 1);
        assert_int_equal(r.total, 1);
        assert_below(r.max_deg, 1);
        assert_below(r.max_mm, 1.5);
    }
}

/* A marker re-stuck 60 mm away for good: rejected while the prediction is
 * trusted, re-admitted after 25 frames in a row, used from then on (the
 * bone then follows the stale calibration: head 4.0 deg / 14 mm off the
 * clean run, measured). */
static void test_outliers_moved_marker_is_readmitted(void **state)
{
    corrupt c = {CORRUPT_MOVE, "head", "RFHD", NULL, 40, OUT_FRAMES, {60, 0, 0}};
    outlier_run r;
    outlier_walk(&c, &r);
    report("re-stuck 60 mm", &c, &r);
    for (int f = 40; f < 65; f++) {
        assert_int_equal(r.rej[f], 1);
        assert_int_equal(r.markers[f], 3);
        assert_below(r.dev_deg[f], 1);
        assert_below(r.dev_mm[f], 2);
    }
    for (int f = 65; f < OUT_FRAMES; f++) {
        assert_int_equal(r.rej[f], 0);
        assert_int_equal(r.markers[f], 4);
    }
    assert_int_equal(r.total, 25);
    /* re-admitted: the bone moved to the marker's new place */
    assert_true(r.dev_mm[OUT_FRAMES - 1] > 5);
}

/* Corruptions a rigid fit with the suspects can absorb: the symmetric
 * pelvis pair LASI/RASI swapped (the fit turns 180 deg and neither suspect
 * is then far off it) and RUPA moved 60 mm on the nearly collinear
 * humerus_r (absorbed as a 106 deg roll). Neither leaves three other
 * markers to judge the suspects by, so the fit's turn from the prediction
 * rejects them. */
static void test_outliers_absorbable_corruptions_are_rejected(void **state)
{
    corrupt pelvis1 = {CORRUPT_SWAP, "pelvis", "LASI", "RASI", 40, 1, {0, 0, 0}};
    outlier_run r;
    outlier_walk(&pelvis1, &r);
    report("swap, 1 frame", &pelvis1, &r);
    assert_int_equal(r.rej[40], 2);
    assert_int_equal(r.total, 2);
    assert_below(r.max_deg, 1);
    assert_below(r.max_mm, 2);

    corrupt pelvis20 = {CORRUPT_SWAP, "pelvis", "LASI", "RASI", 40, 20, {0, 0, 0}};
    outlier_walk(&pelvis20, &r);
    report("swap, 20 frames", &pelvis20, &r);
    assert_int_equal(count_rejecting(&r, 40, 60), 20);
    assert_int_equal(r.total, 40);
    assert_below(r.max_deg, 3); /* measured 2.0 deg / 3.7 mm */
    assert_below(r.max_mm, 5);
    for (int f = 60; f < OUT_FRAMES; f++)
        assert_below(r.dev_deg[f], 1e-6);

    corrupt rupa = {CORRUPT_MOVE, "humerus_r", "RUPA", NULL, 40, 20, {60, 0, 0}};
    outlier_walk(&rupa, &r);
    report("moved 60 mm, 20 frames", &rupa, &r);
    assert_int_equal(count_rejecting(&r, 40, 60), 20);
    assert_int_equal(r.total, 20);
    /* measured 8.3 deg / 3.4 mm: the clean run's own roll jitter (4 deg)
     * enters through the prediction and the two-point rule */
    assert_below(r.max_deg, 12);
    assert_below(r.max_mm, 5);
    for (int f = 60; f < OUT_FRAMES; f++)
        assert_below(r.dev_deg[f], 1e-6);
}

/* Single-frame swaps of nearest neighbours (1 %) with 5 % occlusion in a
 * range-of-motion session: the turn check must not lock a bone onto a poor
 * prediction. Measured 11.3 deg RMS over all bones (the rule without the
 * leave-out judgement, turn check and stand-in limit: 10.9); without the
 * turn check's trusted-history condition 23.2 deg: the femurs' two-point
 * fits (roll 10-20 deg off) fed the prediction, good markers were rejected
 * and stand-ins drifted. */
static void test_outliers_rom_with_mislabels_stays_bounded(void **state)
{
    solver_subject *s = fullbody_subject();
    solver_synth_config cfg;
    solver_synth_config_init(&cfg);
    cfg.motion = SOLVER_SYNTH_ROM;
    cfg.noise_mm = 0.5;
    cfg.occlude = 0.05;
    cfg.mislabel = 0.01;
    cfg.seed = 3;
    solver_synth *sy;
    solver *sv;
    assert_int_equal(solver_synth_new(s, &cfg, &sy), SOLVER_OK);
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    double xyz[3 * NM_MAX], sum = 0;
    solver_pose truth[NB_MAX], o[NB_MAX];
    size_t n = 0;
    for (int f = 0; f < 600; f++) {
        assert_int_equal(solver_synth_next(sy, xyz, truth), SOLVER_OK);
        assert_int_equal(solver_solve(sv, xyz, f / cfg.rate, o, NULL), SOLVER_OK);
        for (size_t i = 0; i < s->nbones; i++) {
            if (truth[i].markers == 0)
                continue;
            double e = qerr_deg(o[i].q, truth[i].q);
            sum += e * e;
            n++;
        }
    }
    double rms = sqrt(sum / (double)n);
    print_message("  rom, 1 %% mislabelled: %.2f deg RMS over %zu bone-frames, %zu rejected\n", rms,
                  n, solver_rejected_total(sv));
    assert_true(solver_rejected_total(sv) > 0);
    assert_below(rms, 13);
    solver_free(sv);
    solver_synth_free(sy);
    solver_subject_free(s);
}

static void test_solve_never_allocates(void **state)
{
#ifndef COUNT_ALLOCS
    skip();
#else
    solver_subject *s = fullbody_subject();
    solver *sv;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    rng r = {81};
    double J[NB_MAX][4], rq[4], rp[3], xyz[3 * NM_MAX], gaps[NB_MAX];
    solver_pose o[NB_MAX];
    pose_set truth;
    long total = 0;
    for (int f = 0; f < 200; f++) {
        random_root(&r, rq, rp);
        fullbody_random_joints(s, &r, J);
        fk(s, rq, rp, J, &truth);
        marker_xyz(s, &truth, xyz);
        for (size_t k = 0; k < s->nmarkers; k++)
            if (rng_u(&r) < 0.2)
                xyz[3 * k + 1] = NAN; /* every mode: fits, two-point, prediction */
        nallocs = 0;
        count_allocs = 1;
        int rc = solver_solve(sv, xyz, f * 0.01, o, gaps);
        count_allocs = 0;
        assert_int_equal(rc, SOLVER_OK);
        total += nallocs;
    }
    assert_int_equal(total, 0);
    /* the counter works */
    count_allocs = 1;
    void *volatile p = malloc(16);
    count_allocs = 0;
    free(p);
    assert_int_equal(nallocs, 1);
    solver_free(sv);
    solver_subject_free(s);
#endif
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_rigid_fit_recovers_known_motions_exactly),
        cmocka_unit_test(test_rigid_fit_weights_select_the_points_that_count),
        cmocka_unit_test(test_rigid_fit_rejects_degenerate_and_bad_input),
        cmocka_unit_test(test_rigid_fit_never_returns_a_reflection),
        cmocka_unit_test(test_rigid_work_size_covers_the_lapack_query),
        cmocka_unit_test(test_solve_recovers_random_chain_poses_exactly),
        cmocka_unit_test(test_solve_recovers_random_fullbody_poses_exactly),
        cmocka_unit_test(test_solve_with_half_millimetre_noise_stays_within_bounds),
        cmocka_unit_test(test_occlusion_switches_to_anchored_and_two_point_fits),
        cmocka_unit_test(test_collinear_markers_reduce_to_the_two_farthest),
        cmocka_unit_test(test_hidden_bone_is_predicted_then_lost_then_recovers),
        cmocka_unit_test(test_root_prediction_extrapolates_and_children_stay_tracked),
        cmocka_unit_test(test_first_frame_without_markers_is_lost_at_rest),
        cmocka_unit_test(test_roll_marker_recovers_a_twisted_two_point_bone),
        cmocka_unit_test(test_gaps_are_zero_when_anchored_and_show_dislocations),
        cmocka_unit_test(test_anchor_marker_slides_the_joint),
        cmocka_unit_test(test_time_going_backwards_restarts_the_stream),
        cmocka_unit_test(test_solve_rejects_null_arguments),
        cmocka_unit_test(test_solve_never_allocates),
        cmocka_unit_test(test_outliers_clean_walk_rejects_nothing),
        cmocka_unit_test(test_outliers_one_frame_swap_is_rejected),
        cmocka_unit_test(test_outliers_twenty_frame_swap),
        cmocka_unit_test(test_outliers_wild_marker_is_rejected),
        cmocka_unit_test(test_outliers_moved_marker_is_readmitted),
        cmocka_unit_test(test_outliers_absorbable_corruptions_are_rejected),
        cmocka_unit_test(test_outliers_rom_with_mislabels_stays_bounded),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
