/* test_twist.c - the forearm twist model: theta, the laws, registration,
 * calibration on a synthetic forearm whose radius turns about an oblique
 * pronation axis (truth known at every twist), the model's JSON, and the
 * solver posing the radius from live markers (allocation-free), with its
 * fallback when a marker is missing. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "clients/cmd.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "solver/phantom.h"
#include "solver/segment.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/twist.h"
#include "solver/vecmath.h"
#include "tests/testutil.h"

#define DEG (M_PI / 180.0)

#include "tests/alloc_count.h"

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

static double rot_deg(const double A[9], const double B[9])
{
    double D[9];
    vm_mat_tmul(D, A, B);
    double c = 0.5 * (D[0] + D[4] + D[8] - 1);
    c = c > 1 ? 1 : c < -1 ? -1 : c;
    return acos(c) / DEG;
}

static void axis_rot(double R[9], const double axis[3], double deg)
{
    double a[3], q[4];
    vm_copy(a, axis);
    vm_normalize(a);
    vm_quat_axis_angle(q, a, deg * DEG);
    vm_quat_to_mat(R, q);
}

/* Applies x -> R (x - c) + c + t in place. */
static void move_point(double x[3], const double R[9], const double c[3], const double t[3])
{
    double v[3], w[3];
    vm_sub(v, x, c);
    vm_mat_mulv(w, R, v);
    vm_add(w, w, c);
    vm_add(x, w, t);
}

typedef struct rng {
    uint64_t s;
} rng;
static double rng_u(rng *r)
{
    uint64_t z = (r->s += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    z ^= z >> 31;
    return (double)(z >> 11) / 9007199254740992.0;
}
static double rng_n(rng *r)
{
    double u = rng_u(r) + 1e-300, v = rng_u(r);
    return sqrt(-2 * log(u)) * cos(2 * M_PI * v);
}

/* ---- geometry ---- */

static void test_theta_of_known_twists_and_invariance(void **st)
{
    (void)st;
    /* Elbow line along -y, forearm axis up: the wrist line at angle a in
     * the frame (x = elbow A - B = -y, z = down) is theta = a. */
    for (int a = -170; a <= 180; a += 10) {
        double mk[4][3] = {{0, 0, -250}, {0, 0, -250}, {0, -40, 0}, {0, 40, 0}};
        double x[3] = {0, -1, 0}, y[3] = {1, 0, 0}; /* y = z x x, z = (0,0,1) */
        for (int c = 0; c < 3; c++) {
            mk[0][c] += 30 * (cos(a * DEG) * x[c] + sin(a * DEG) * y[c]);
            mk[1][c] -= 30 * (cos(a * DEG) * x[c] + sin(a * DEG) * y[c]);
        }
        double th;
        assert_int_equal(solver_twist_theta((const double(*)[3])mk, &th), SOLVER_OK);
        assert_near(solver_twist_unwrap(th, a), a, 1e-9);
        /* Any rigid motion of the whole arm leaves theta alone. */
        double R[9], c0[3] = {10, 20, 30}, t[3] = {100, -50, 800};
        axis_rot(R, (double[3]){0.3, -0.5, 0.8}, 77);
        for (int k = 0; k < 4; k++)
            move_point(mk[k], R, c0, t);
        double th2;
        assert_int_equal(solver_twist_theta((const double(*)[3])mk, &th2), SOLVER_OK);
        assert_near(solver_twist_unwrap(th2, th), th, 1e-9);
    }
    /* Degenerate: wrist and elbow midpoints coincide. */
    double bad[4][3] = {{0, 1, 0}, {0, -1, 0}, {0, 1, 0}, {0, -1, 0}};
    double th = 123;
    assert_int_equal(solver_twist_theta((const double(*)[3])bad, &th), SOLVER_ESINGULAR);
    assert_near(th, 123, 0);
    assert_near(solver_twist_unwrap(-170, 180), 190, 1e-12);
    assert_near(solver_twist_unwrap(350, 0), -10, 1e-12);
}

static void test_cross_gives_the_line_coordinate(void **st)
{
    (void)st;
    double a[3] = {0, 40, 0}, b[3] = {0, -20, 0}; /* midpoint y = 10, half = 30 */
    double p[3] = {5, 25, -100}, d[3] = {0, 0, 1}, r, c[3];
    assert_int_equal(solver_twist_cross(a, b, p, d, &r, c), SOLVER_OK);
    assert_near(r, 0.5, 1e-12);
    assert_near(c[1], 25, 1e-12);
    assert_near(c[0], 0, 1e-12);
    double par[3] = {0, 1, 0};
    assert_int_equal(solver_twist_cross(a, b, p, par, &r, c), SOLVER_ESINGULAR);
    assert_int_equal(solver_twist_cross(a, a, p, d, &r, c), SOLVER_ESINGULAR);
}

static void test_quadratic_laws_exact_and_least_squares(void **st)
{
    (void)st;
    double x[3] = {0, 99.5, 172.1}, y[3], c[3];
    for (int i = 0; i < 3; i++)
        y[i] = -0.008 * x[i] * x[i] + 1.34 * x[i] + 0.7;
    assert_int_equal(solver_twist_quad_fit(x, y, 3, c), SOLVER_OK);
    assert_near(c[0], -0.008, 1e-12);
    assert_near(c[1], 1.34, 1e-10);
    assert_near(c[2], 0.7, 1e-9);
    for (int i = 0; i < 3; i++)
        assert_near(solver_twist_quad(c, x[i]), y[i], 1e-9);

    /* Least squares: symmetric noise +-e on five points of a parabola
     * leaves a known residual pattern; the fit through the clean points is
     * recovered when the noise sums out. */
    double x5[5] = {-2, -1, 0, 1, 2}, y5[5];
    double e[5] = {0.05, -0.2, 0.3, -0.2, 0.05}; /* orthogonal to 1, x, x^2 */
    for (int i = 0; i < 5; i++)
        y5[i] = 3 * x5[i] * x5[i] - x5[i] + 2 + e[i];
    assert_int_equal(solver_twist_quad_fit(x5, y5, 5, c), SOLVER_OK);
    assert_near(c[0], 3, 1e-12);
    assert_near(c[1], -1, 1e-12);
    assert_near(c[2], 2, 1e-12);

    double xs[3] = {10, 10, 20};
    c[0] = 42;
    assert_int_equal(solver_twist_quad_fit(xs, y, 3, c), SOLVER_ESINGULAR);
    assert_near(c[0], 42, 0);
    assert_int_equal(solver_twist_quad_fit(x, y, 2, c), SOLVER_EINVAL);
    double xn[3] = {0, NAN, 1};
    assert_int_equal(solver_twist_quad_fit(xn, y, 3, c), SOLVER_EINVAL);
}

/* ---- a synthetic forearm ----
 * World: x anterior, y left, z up; right arm hanging. The ulna stays; the
 * radius turns by s degrees about the pronation axis from the radial head
 * P1 to the ulnar head P2. RWRA rides the radius (radial styloid), RWRB the
 * ulna (ulnar styloid), RELB/RELM the humerus. */
static const double P1[3] = {0, -15, -10}, P2[3] = {0, 20, -250};

/* Radius rest pose: origin at the radial head, local y up the bone
 * (proximal), x anterior, z right (-y world). */
static void radius_rest(double R0[9], double p0[3])
{
    double prox[3] = {0, -15, -10}, dist[3] = {0, -28, -250}, y[3], x[3] = {1, 0, 0}, z[3];
    vm_sub(y, prox, dist);
    vm_normalize(y);
    vm_cross(z, x, y);
    vm_normalize(z);
    vm_cross(x, y, z);
    vm_mat_from_axes(R0, x, y, z);
    vm_copy(p0, prox);
}

/* Radius surface in bone-local mm: an elliptic tube 230 mm long whose
 * section and offset change along it, a styloid bump at the wrist, so no
 * rotation maps it onto itself. phase shifts the sampling. */
static size_t radius_local(double *out, size_t nl, size_t na, double phase)
{
    size_t n = 0;
    for (size_t i = 0; i < nl; i++) {
        double f = (i + phase) / (double)nl, len = 240 * f;
        double ax = 5 + 4 * f * f, az = 7 + 5 * f + 3 * sin(3 * f);
        for (size_t j = 0; j < na; j++) {
            double a = 2 * M_PI * (j + phase) / (double)na;
            double rx = ax * cos(a), rz = az * sin(a);
            if (f > 0.85 && cos(a - 0.5) > 0.6)
                rz += 6 * (f - 0.85) / 0.15 * (cos(a - 0.5) - 0.6); /* styloid */
            vm_set(out + 3 * n, rx + 2 * sin(5 * f), -len, rz + 3 * f * f);
            n++;
        }
    }
    return n;
}

typedef struct arm {
    double mk[4][3];
    double R[9], p[3]; /* true radius pose */
    double *pts;       /* radius surface, world */
    size_t npts;
} arm;

/* The arm at radius turn s, then moved rigidly by (G, about c, + t). */
static void make_arm(arm *a, double s, const double G[9], const double gt[3], size_t nl, size_t na,
                     double phase, double noise, rng *r)
{
    double R0[9], p0[3], ax[3], T[9];
    radius_rest(R0, p0);
    vm_sub(ax, P1, P2); /* turns about the axis pointing up: pronation */
    axis_rot(T, ax, s);
    static const double zero[3] = {0, 0, 0};
    /* Radius pose: x -> T (x - P1) + P1, then G. */
    double RT[9];
    vm_mat_mul(RT, T, R0);
    vm_mat_mul(a->R, G, RT);
    vm_copy(a->p, p0);
    move_point(a->p, T, P1, zero);
    move_point(a->p, G, zero, gt);
    double rsty[3] = {0, -38, -250}; /* radial styloid, moves with the radius */
    move_point(rsty, T, P1, zero);
    double init[4][3] = {{0}, {0, 30, -250}, {0, -40, 0}, {0, 35, 0}};
    vm_copy(init[0], rsty);
    for (int k = 0; k < 4; k++) {
        vm_copy(a->mk[k], init[k]);
        move_point(a->mk[k], G, zero, gt);
    }
    a->pts = NULL;
    a->npts = 0;
    if (nl == 0)
        return;
    a->pts = malloc(nl * na * 3 * sizeof *a->pts);
    assert_non_null(a->pts);
    a->npts = radius_local(a->pts, nl, na, phase);
    for (size_t i = 0; i < a->npts; i++) {
        double w[3];
        vm_mat_mulv(w, a->R, a->pts + 3 * i);
        vm_add(w, w, a->p);
        for (int c = 0; c < 3; c++)
            a->pts[3 * i + c] = w[c] + noise * rng_n(r);
    }
}

static void test_icp_recovers_rotation_about_an_offset_axis(void **st)
{
    (void)st;
    rng r = {7};
    double I[9], z[3] = {0, 0, 0};
    vm_mat_identity(I);
    arm a0, a1;
    make_arm(&a0, 0, I, z, 60, 40, 0.0, 0, &r);
    make_arm(&a1, 70, I, z, 150, 90, 0.37, 0.2, &r);
    /* Truth: x -> T (x - P1) + P1. Start 12 degrees and 5 mm off. */
    double ax[3], T[9], Rs[9], t[3], c1[3];
    vm_sub(ax, P1, P2);
    axis_rot(T, ax, 70);
    axis_rot(Rs, ax, 58);
    vm_mat_mulv(c1, Rs, P1);
    vm_sub(t, P1, c1);
    t[0] += 5;
    double rms = -1;
    size_t pairs = 0;
    assert_int_equal(solver_twist_icp(a0.pts, a0.npts, a1.pts, a1.npts, NULL, Rs, t, &rms, &pairs),
                     SOLVER_OK);
    assert_below(rot_deg(Rs, T), 0.1);
    double pt[3], pe[3] = {0, -28, -250};
    vm_copy(pt, pe);
    move_point(pt, T, P1, (double[3]){0, 0, 0});
    double pm[3];
    vm_mat_mulv(pm, Rs, pe);
    vm_add(pm, pm, t);
    print_message("icp: %.3f deg, tip %.3f mm, rms %.3f mm, %zu pairs\n", rot_deg(Rs, T),
                  vm_dist(pm, pt), rms, pairs);
    assert_below(vm_dist(pm, pt), 0.6);
    assert_below(rms, 0.7);
    assert_true(pairs > a0.npts / 2);
    /* Too few points. */
    assert_int_equal(solver_twist_icp(a0.pts, 2, a1.pts, a1.npts, NULL, Rs, t, NULL, NULL),
                     SOLVER_EINVAL);
    free(a0.pts);
    free(a1.pts);
}

static const char *const NAMES[4] = {"RWRA", "RWRB", "RELB", "RELM"};

/* Calibrates the radius model from scans at turns 0, 90, 180; the arm is
 * moved between scans (as a subject in a scanner would). */
static void calibrate_synthetic(solver_twist_model *m, solver_twist_fit fits[3])
{
    rng r = {42};
    solver_twist_scan sc[3];
    arm a[3];
    static const double turns[3] = {0, 90, 180};
    for (int k = 0; k < 3; k++) {
        double G[9], gt[3] = {3.0 * k, -4.0 * k, 2.0 * k};
        axis_rot(G, (double[3]){1, 0.3, 0}, 4.0 * k);
        make_arm(&a[k], turns[k], G, gt, k ? 150 : 60, k ? 90 : 40, k ? 0.41 : 0, 0.15, &r);
        sc[k].nominal_deg = turns[k];
        memcpy(sc[k].mk, a[k].mk, sizeof sc[k].mk);
        sc[k].pts = a[k].pts;
        sc[k].npts = a[k].npts;
    }
    double q0[4];
    vm_mat_to_quat(q0, a[0].R);
    solver_error err;
    int rc = solver_twist_calibrate(sc, 3, a[0].p, q0, NAMES, NULL, m, fits, &err);
    if (rc != SOLVER_OK)
        fail_msg("calibrate: %d %s: %s", rc, err.path, err.msg);
    for (int k = 0; k < 3; k++)
        free(a[k].pts);
}

static void test_calibration_recovers_laws_and_predicts_unseen_twists(void **st)
{
    (void)st;
    solver_twist_model m;
    solver_twist_fit fits[3];
    calibrate_synthetic(&m, fits);
    /* Measured thetas: 0 at rest, the wrist line behind the radius turn at
     * 90 (RWRB is off the pronation axis), 180 at 180. */
    print_message("thetas %.3f %.3f %.3f\n", fits[0].theta_deg, fits[1].theta_deg,
                  fits[2].theta_deg);
    assert_near(fits[0].theta_deg, 0, 1e-6);
    assert_true(fits[1].theta_deg > 70 && fits[1].theta_deg < 86);
    assert_near(fits[2].theta_deg, 180, 1.0);
    for (int k = 1; k < 3; k++) {
        print_message("scan %d: theta %.2f phi %.2f r_w %.3f r_e %.3f icp %.3f mm swing %.3f "
                      "model %.3f deg %.3f mm\n",
                      k, fits[k].theta_deg, fits[k].phi_deg, fits[k].r_wrist, fits[k].r_elbow,
                      fits[k].icp_rms_mm, fits[k].swing_deg, fits[k].model_deg, fits[k].model_mm);
        assert_below(fits[k].icp_rms_mm, 0.8);
        assert_below(fits[k].swing_deg, 0.05);
        assert_below(fits[k].model_deg, 0.05);
        assert_below(fits[k].model_mm, 0.1);
    }
    /* The radius turns about ~its own long axis by nearly the full turn. */
    assert_near(fits[1].phi_deg, 90, 6);
    assert_near(fits[2].phi_deg, 180, 6);

    /* Unseen twists, arm elsewhere: the live pose against the truth. */
    static const double unseen[2] = {45, 135};
    for (int u = 0; u < 2; u++) {
        double G[9], gt[3] = {250, -100, 900};
        axis_rot(G, (double[3]){0.2, 1, 0.4}, 35);
        arm a;
        make_arm(&a, unseen[u], G, gt, 0, 0, 0, 0, NULL);
        double R[9], p[3], th;
        assert_int_equal(solver_twist_pose(&m, (const double(*)[3])a.mk, R, p, &th), SOLVER_OK);
        double dR = rot_deg(R, a.R), dp = vm_dist(p, a.p);
        double tip_l[3] = {0, -240, 0}, tm[3], tt[3];
        vm_mat_mulv(tm, R, tip_l);
        vm_add(tm, tm, p);
        vm_mat_mulv(tt, a.R, tip_l);
        vm_add(tt, tt, a.p);
        print_message("turn %.0f: theta %.2f phi(theta) %.2f: %.3f deg, origin %.3f mm, tip %.3f "
                      "mm\n",
                      unseen[u], th, solver_twist_quad(m.phi, th), dR, dp, vm_dist(tm, tt));
        assert_near(solver_twist_quad(m.phi, th), unseen[u], 1.2);
        assert_below(dR, 0.8);
        assert_below(dp, 3.0);
        assert_below(vm_dist(tm, tt), 3.0);
    }
}

static void test_model_json_round_trip_and_errors(void **st)
{
    (void)st;
    solver_twist_model m;
    solver_twist_fit fits[3];
    calibrate_synthetic(&m, fits);
    solver_bone b;
    memset(&b, 0, sizeof b);
    b.models_json = strdup("{\"skid\":{\"sigma_mm\":4.5}}");
    assert_non_null(b.models_json);
    assert_int_equal(solver_twist_store(&b, &m, fits, 3), SOLVER_OK);
    assert_non_null(strstr(b.models_json, "\"skid\":{\"sigma_mm\":4.5}"));
    assert_non_null(strstr(b.models_json, "\"poses\":["));
    solver_twist_model m2;
    solver_error err;
    assert_int_equal(solver_twist_model_parse(b.models_json, NULL, &m2, &err), 1);
    for (int i = 0; i < 3; i++) {
        assert_near(m2.phi[i], m.phi[i], 1e-9 * (1 + fabs(m.phi[i])));
        assert_near(m2.r_wrist[i], m.r_wrist[i], 1e-9 * (1 + fabs(m.r_wrist[i])));
    }
    assert_string_equal(m2.names[3], "RELM");
    assert_int_equal(m2.idx[0], -1);
    /* The same pose from the parsed model. */
    arm a;
    double I[9], z[3] = {0, 0, 0};
    vm_mat_identity(I);
    make_arm(&a, 60, I, z, 0, 0, 0, 0, NULL);
    double R1[9], p1[3], R2[9], p2[3];
    assert_int_equal(solver_twist_pose(&m, (const double(*)[3])a.mk, R1, p1, NULL), SOLVER_OK);
    assert_int_equal(solver_twist_pose(&m2, (const double(*)[3])a.mk, R2, p2, NULL), SOLVER_OK);
    assert_below(rot_deg(R1, R2), 1e-6);
    assert_below(vm_dist(p1, p2), 1e-6);
    free(b.models_json);

    /* No twist model; not JSON; schema errors name the path. */
    assert_int_equal(solver_twist_model_parse(NULL, NULL, &m2, &err), 0);
    assert_int_equal(solver_twist_model_parse("{\"skid\":{}}", NULL, &m2, &err), 0);
    assert_int_equal(solver_twist_model_parse("{\"twist\":", NULL, &m2, &err), SOLVER_EPARSE);
    assert_int_equal(solver_twist_model_parse("{\"twist\":[]}", NULL, &m2, &err), SOLVER_ESCHEMA);
    assert_string_equal(err.path, "$.twist");
    assert_int_equal(solver_twist_model_parse("{\"twist\":{\"wrist\":[\"A\"]}}", NULL, &m2, &err),
                     SOLVER_ESCHEMA);
    assert_string_equal(err.path, "$.twist.wrist");
    assert_int_equal(solver_twist_model_parse("{\"twist\":{\"bogus\":1}}", NULL, &m2, &err),
                     SOLVER_ESCHEMA);
    assert_string_equal(err.path, "$.twist.bogus");
    assert_int_equal(
        solver_twist_model_parse("{\"twist\":{\"wrist\":[\"A\",\"B\"],\"elbow\":[\"C\",\"D\"],"
                                 "\"phi\":[1,2,3],\"r_wrist\":[1,2,3],\"r_elbow\":[1,2,\"x\"]}}",
                                 NULL, &m2, &err),
        SOLVER_ESCHEMA);
    assert_string_equal(err.path, "$.twist.r_elbow");
}

/* ---- the MRI phantom: segment, register, fit, predict ---- */

typedef struct ph_scan {
    double pose;
    double mk[4][3];
    double *pts[2]; /* ulna, radius surface points from the segmentation */
    size_t npts[2];
    solver_phantom_bone truth[2];
    double phi_true[2];
    double dice[2];
} ph_scan;

static int truth_marker(const solver_phantom_truth *t, const char *name)
{
    for (size_t i = 0; i < t->nmarkers; i++)
        if (strcmp(t->marker_names[i], name) == 0)
            return (int)i;
    fail_msg("phantom has no marker %s", name);
    return -1;
}

static void phantom_scan(double pose, unsigned seed, ph_scan *sc)
{
    solver_phantom_opts o;
    solver_phantom_opts_init(&o);
    o.pose_deg = pose;
    o.seed = seed;
    solver_volume *img = NULL;
    solver_phantom_truth t;
    solver_error err;
    memset(&t, 0, sizeof t);
    assert_int_equal(solver_phantom_forearm(&o, &img, &t, &err), SOLVER_OK);
    sc->pose = pose;
    for (int k = 0; k < 4; k++)
        vm_copy(sc->mk[k], t.markers[truth_marker(&t, NAMES[k])]);
    /* Ulna and radius from the segmenter, seeded where the truth says. */
    solver_seg_bone sb[2];
    memset(sb, 0, sizeof sb);
    for (int b = 0; b < 2; b++) {
        const solver_phantom_bone *tb = &t.bones[b + 1];
        snprintf(sb[b].name, sizeof sb[b].name, "%s", tb->name);
        assert_int_equal(solver_volume_to_voxel(img, tb->seed, sb[b].seed), 0);
        sb[b].method = SOLVER_SEG_AUTO;
        sc->truth[b] = *tb;
        sc->phi_true[b] = t.phi_deg[b + 1];
    }
    solver_volume *lab = NULL;
    int rc = solver_segment(img, sb, 2, NULL, &lab, NULL, &err);
    if (rc != SOLVER_OK)
        fail_msg("segment at %g: %s", pose, err.msg);
    for (int b = 0; b < 2; b++) {
        sc->dice[b] = solver_dice(lab, (float)(b + 1), t.labels, (float)(t.bones[b + 1].label));
        assert_int_equal(solver_twist_label_points(lab, b + 1, &sc->pts[b], &sc->npts[b]),
                         SOLVER_OK);
        assert_true(sc->npts[b] > 1000);
    }
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_phantom_truth_fini(&t);
}

static solver_twist_scan as_scan(const ph_scan *p, int b)
{
    solver_twist_scan s;
    s.nominal_deg = p->pose;
    memcpy(s.mk, p->mk, sizeof s.mk);
    s.pts = p->pts[b];
    s.npts = p->npts[b];
    return s;
}

/* The registration f (scan 0 -> scan k) against the truth: the angle of
 * the rotation between them (*deg), and f's twist about the phantom's
 * pronation axis (pose-0 ulnar head -> radial head), degrees. */
static void reg_vs_truth(const ph_scan *s0, const ph_scan *sk, int b, const solver_twist_fit *f,
                         double *deg, double *twist)
{
    double R0[9], R0t[9], Rk[9], M[9], n[3], q[4];
    vm_quat_to_mat(R0, s0->truth[b].q);
    vm_mat_transpose(R0t, R0);
    vm_quat_to_mat(Rk, sk->truth[b].q);
    vm_mat_mul(M, Rk, R0t);
    *deg = rot_deg(f->R, M);
    vm_sub(n, s0->truth[1].p, s0->truth[0].distal);
    vm_normalize(n);
    vm_mat_to_quat(q, f->R);
    *twist = 2 * atan2(q[0] * n[0] + q[1] * n[1] + q[2] * n[2], q[3]) / DEG;
}

static void test_phantom_laws_predict_unseen_twists(void **st)
{
    (void)st;
    static const double poses[5] = {0, 90, 180, 45, 135};
    ph_scan ps[5];
    for (int k = 0; k < 5; k++)
        phantom_scan(poses[k], 11u + (unsigned)k, &ps[k]);
    static const char *const bn[2] = {"ulna", "radius"};
    for (int b = 0; b < 2; b++) {
        solver_twist_scan sc[3] = {as_scan(&ps[0], b), as_scan(&ps[1], b), as_scan(&ps[2], b)};
        solver_twist_model m;
        solver_twist_fit fits[3];
        solver_error err;
        const solver_phantom_bone *t0 = &ps[0].truth[b];
        int rc = solver_twist_calibrate(sc, 3, t0->p, t0->q, NAMES, NULL, &m, fits, &err);
        if (rc != SOLVER_OK)
            fail_msg("%s: calibrate %d: %s", bn[b], rc, err.msg);
        print_message("%s: phi = %.3g t^2 + %.4g t + %.3g; r_w = %.3g t^2 + %.3g t + %.3g\n", bn[b],
                      m.phi[0], m.phi[1], m.phi[2], m.r_wrist[0], m.r_wrist[1], m.r_wrist[2]);
        for (int k = 0; k < 3; k++) {
            print_message("  fit %3.0f: dice %.3f theta %7.2f phi %7.2f (true %7.2f) icp %.2f mm "
                          "model %.2f deg %.2f mm\n",
                          poses[k], ps[k].dice[b], fits[k].theta_deg, fits[k].phi_deg,
                          ps[k].phi_true[b], fits[k].icp_rms_mm, fits[k].model_deg,
                          fits[k].model_mm);
            double rd, rt;
            reg_vs_truth(&ps[0], &ps[k], b, &fits[k], &rd, &rt);
            print_message("    registration vs truth %.2f deg, its twist about the pronation "
                          "axis %.2f (true %.2f); rotation %.2f deg, %.2f about the bone axis\n",
                          rd, rt, ps[k].phi_true[b], fits[k].rot_deg, fits[k].twist_deg);
            assert_below(fits[k].icp_rms_mm, 1.5);
            /* The registration itself (measured <= 0.61 deg, twist <= 0.61). */
            assert_below(rd, 1.0);
            assert_below(fabs(rt - ps[k].phi_true[b]), 1.0);
            /* phi is about the bone's own (control-point) axis, the truth
             * about the pronation axis: for the swaying ulna they differ by
             * up to 1.5 degrees (radius 0.55). */
            assert_below(fabs(fits[k].phi_deg - ps[k].phi_true[b]), b ? 1.0 : 2.5);
        }
        for (int k = 3; k < 5; k++) {
            solver_twist_scan sk = as_scan(&ps[k], b);
            solver_twist_fit f;
            assert_int_equal(solver_twist_measure(&m, &sc[0], &sk, NULL, &f, &err), SOLVER_OK);
            double law = solver_twist_quad(m.phi, f.theta_deg);
            double R[9], p[3], Rt[9];
            assert_int_equal(solver_twist_pose(&m, (const double(*)[3])ps[k].mk, R, p, NULL),
                             SOLVER_OK);
            vm_quat_to_mat(Rt, ps[k].truth[b].q);
            double dR = rot_deg(R, Rt), dp = vm_dist(p, ps[k].truth[b].p);
            double dl[3], dd[3];
            vm_sub(dl, ps[k].truth[b].distal, ps[k].truth[b].p);
            vm_mat_tmulv(dd, Rt, dl); /* distal, bone-local */
            vm_mat_mulv(dl, R, dd);
            vm_add(dl, dl, p);
            double dtip = vm_dist(dl, ps[k].truth[b].distal);
            print_message("  unseen %3.0f: dice %.3f theta %7.2f law phi %7.2f registered %7.2f "
                          "true %7.2f; live pose %.2f deg, origin %.2f mm, distal %.2f mm\n",
                          poses[k], ps[k].dice[b], f.theta_deg, law, f.phi_deg, ps[k].phi_true[b],
                          dR, dp, dtip);
            double rd, rt;
            reg_vs_truth(&ps[0], &ps[k], b, &f, &rd, &rt);
            print_message("    registration vs truth %.2f deg, its twist about the pronation "
                          "axis %.2f; rotation %.2f deg, %.2f about the bone axis\n",
                          rd, rt, f.rot_deg, f.twist_deg);
            assert_below(rd, 1.0);
            assert_below(fabs(rt - ps[k].phi_true[b]), 1.0);
            /* The law against the truth. Ulna: within 1.5 degrees (measured
             * 1.1 / 1.4). Radius: 1.4 / 2.1 - not the registration (within
             * 0.25 of the truth here) but the law's form: theta is S-shaped
             * in the pronation (the ulnar-styloid capsule is off the
             * pronation axis), and a quadratic through 0 / 90 / 180 misses
             * 135 by 2.5 degrees even through exact phi (1.3 at 45). */
            assert_below(fabs(law - f.phi_deg), b ? 3.0 : 1.0);
            assert_below(fabs(law - ps[k].phi_true[b]), b ? 3.0 : 2.0);
            assert_below(dR, b ? 3.5 : 1.5);
            assert_below(dp, 2.0);
            assert_below(dtip, 3.0);
        }
    }
    for (int k = 0; k < 5; k++)
        for (int b = 0; b < 2; b++)
            free(ps[k].pts[b]);
}

/* ---- bonecap calibrate twist, end to end on phantom volumes ---- */

/* The subject of the reference phantom: its three bones at their truth
 * poses, its markers in bone-local coordinates. */
static solver_subject *phantom_subject(const solver_phantom_truth *t)
{
    solver_subject *s = solver_subject_new(3, t->nmarkers);
    assert_non_null(s);
    for (int i = 0; i < 3; i++) {
        solver_bone *b = &s->bones[i];
        const solver_phantom_bone *tb = &t->bones[i];
        snprintf(b->name, sizeof b->name, "%s", tb->name);
        b->parent = i == 0 ? -1 : 0;
        vm_copy(b->rest_p, tb->p);
        memcpy(b->rest_q, tb->q, sizeof b->rest_q);
        double R[9], v[3];
        vm_quat_to_mat(R, tb->q);
        vm_sub(v, tb->distal, tb->p);
        vm_mat_tmulv(b->distal, R, v);
        b->roll_ref = -1;
        b->anchor_marker = -1;
        b->joint_weight = 10;
        s->nbones++;
    }
    for (size_t k = 0; k < t->nmarkers; k++) {
        solver_marker *m = &s->markers[k];
        int bi = t->marker_bone[k];
        snprintf(m->name, sizeof m->name, "%s", t->marker_names[k]);
        m->bone = bi;
        m->weight = 1;
        double R[9], v[3];
        vm_quat_to_mat(R, s->bones[bi].rest_q);
        vm_sub(v, t->markers[k], s->bones[bi].rest_p);
        vm_mat_tmulv(m->pos, R, v);
        s->nmarkers++;
    }
    solver_error err;
    assert_int_equal(solver_subject_finish(s, &err), SOLVER_OK);
    return s;
}

static void test_calibrate_twist_command_on_phantom_volumes(void **st)
{
    (void)st;
    char dir[] = "/tmp/bc-twist-cliXXXXXX";
    assert_non_null(mkdtemp(dir));
    static const double poses[3] = {0, 90, 180};
    char vol[3][300], arg[3][400], seedf[3][300], sarg[3][400], subj[300], out[300];
    solver_subject *s = NULL;
    for (int k = 0; k < 3; k++) {
        solver_phantom_opts o;
        solver_phantom_opts_init(&o);
        o.pose_deg = poses[k];
        o.seed = 21u + (unsigned)k;
        solver_volume *img = NULL;
        solver_phantom_truth t;
        memset(&t, 0, sizeof t);
        assert_int_equal(solver_phantom_forearm(&o, &img, &t, NULL), SOLVER_OK);
        snprintf(vol[k], sizeof vol[k], "%.200s/pose%d.nii", dir, (int)poses[k]);
        char e[256];
        if (cli_volume_write(vol[k], img, CLI_NIFTI_FLOAT32, e, sizeof e) != 0)
            fail_msg("write %s: %s", vol[k], e);
        snprintf(arg[k], sizeof arg[k], "%d:%.250s", (int)poses[k], vol[k]);
        /* Seeds from the truth (the bone's own mid-slice point). */
        snprintf(seedf[k], sizeof seedf[k], "%.200s/seeds%d.json", dir, (int)poses[k]);
        FILE *f = fopen(seedf[k], "w");
        assert_non_null(f);
        fprintf(f, "{\"units\":\"mm\",\"seeds\":[");
        for (int b = 1; b < 3; b++)
            fprintf(f, "%s{\"name\":\"%s\",\"p\":[%.3f,%.3f,%.3f]}", b > 1 ? "," : "",
                    t.bones[b].name, t.bones[b].seed[0], t.bones[b].seed[1], t.bones[b].seed[2]);
        fprintf(f, "]}\n");
        assert_int_equal(fclose(f), 0);
        snprintf(sarg[k], sizeof sarg[k], "%d:%.250s", (int)poses[k], seedf[k]);
        if (k == 0)
            s = phantom_subject(&t);
        solver_volume_free(img);
        solver_phantom_truth_fini(&t);
    }
    snprintf(subj, sizeof subj, "%s/subject.json", dir);
    snprintf(out, sizeof out, "%s/twist.json", dir);
    assert_int_equal(cli_save_subject(subj, s), 0);
    solver_subject_free(s);

    char *argv[] = {"twist", "--pose",    arg[0],  "--pose",  arg[1],  "--pose",
                    arg[2],  "--seeds",   sarg[0], "--seeds", sarg[1], "--seeds",
                    sarg[2], "--subject", subj,    "-o",      out,     NULL};
    assert_int_equal(calib_twist_main(17, argv), 0);
    solver_subject *r = NULL;
    assert_int_equal(cli_load_subject(out, &r), 0);
    for (int b = 1; b < 3; b++) {
        solver_twist_model m;
        solver_error err;
        assert_int_equal(solver_twist_model_parse(r->bones[b].models_json, r, &m, &err), 1);
        assert_int_equal(m.idx[0], solver_subject_marker_find(r, "RWRA"));
        /* The radius turns with the twist, the ulna hardly. */
        double at = solver_twist_quad(m.phi, 0.5 * (m.theta_lo + m.theta_hi));
        print_message("%s: theta %.1f..%.1f, phi at mid %.2f\n", r->bones[b].name, m.theta_lo,
                      m.theta_hi, at);
        if (b == 2)
            assert_near(solver_twist_quad(m.phi, m.theta_hi), 180, 3);
        else
            assert_below(fabs(solver_twist_quad(m.phi, m.theta_hi)), 12);
    }
    solver *sv = NULL;
    assert_int_equal(solver_new(r, &sv), SOLVER_OK);
    solver_free(sv);
    solver_subject_free(r);

    /* Misuse: two poses only; a pose without a colon. */
    char *two[] = {"twist", "--pose", arg[0], "--pose", arg[1], "--subject", subj, "-o", out, NULL};
    assert_int_equal(calib_twist_main(9, two), 2);
    char *bad[] = {"twist", "--pose",    vol[0], "--pose", arg[1], "--pose",
                   arg[2],  "--subject", subj,   "-o",     out,    NULL};
    assert_int_equal(calib_twist_main(11, bad), 2);
    assert_int_equal(tu_remove_tree(dir), 0);
}

/* ---- the solver ---- */

enum { B_HUM, B_ULNA, B_RAD };
enum { M_SHO, M_UPA, M_ELB, M_ELM, M_WRB, M_FRM, M_WRA, M_RAD2, NMK };

/* humerus (SHO, UPA, ELB, ELM) -> ulna (WRB, FRM) and radius (WRA, RAD2),
 * all at the synthetic forearm's turn 0; the radius carries the model. */
static solver_subject *arm_subject(const solver_twist_model *m, const solver_twist_fit *fits)
{
    solver_subject *s = solver_subject_new(3, NMK);
    assert_non_null(s);
    double R0[9], p0[3], q0[4];
    radius_rest(R0, p0);
    vm_mat_to_quat(q0, R0);
    static const char *const bn[3] = {"humerus_r", "ulna_r", "radius_r"};
    static const double bp[3][3] = {{0, -5, 300}, {0, 15, -10}, {0, -15, -10}};
    for (int i = 0; i < 3; i++) {
        solver_bone *b = &s->bones[i];
        snprintf(b->name, sizeof b->name, "%s", bn[i]);
        b->parent = i == 0 ? -1 : B_HUM;
        vm_copy(b->rest_p, i == B_RAD ? p0 : bp[i]);
        memcpy(b->rest_q, q0, sizeof q0); /* all roughly along the arm */
        vm_set(b->distal, 0, i == 0 ? -300 : -240, 0);
        b->roll_ref = -1;
        b->anchor_marker = -1;
        b->joint_weight = 10;
        s->nbones++;
    }
    /* Markers from world positions at rest. */
    static const char *const mn[NMK] = {"RSHO", "RUPA", "RELB", "RELM",
                                        "RWRB", "RFRM", "RWRA", "RRAD"};
    static const double mw[NMK][3] = {{0, -30, 320},  {40, -35, 150}, {0, -40, 0},
                                      {0, 35, 0},     {0, 30, -250},  {30, 25, -120},
                                      {0, -38, -250}, {25, -35, -120}};
    static const int mb[NMK] = {B_HUM, B_HUM, B_HUM, B_HUM, B_ULNA, B_ULNA, B_RAD, B_RAD};
    for (int k = 0; k < NMK; k++) {
        solver_marker *mk = &s->markers[k];
        snprintf(mk->name, sizeof mk->name, "%s", mn[k]);
        mk->bone = mb[k];
        mk->weight = 1;
        double v[3], Rb[9];
        vm_quat_to_mat(Rb, s->bones[mb[k]].rest_q);
        vm_sub(v, mw[k], s->bones[mb[k]].rest_p);
        vm_mat_tmulv(mk->pos, Rb, v);
        s->nmarkers++;
    }
    s->bones[B_RAD].roll_ref = M_WRB;
    if (m)
        assert_int_equal(solver_twist_store(&s->bones[B_RAD], m, fits, 3), SOLVER_OK);
    solver_error err;
    assert_int_equal(solver_subject_finish(s, &err), SOLVER_OK);
    return s;
}

/* Marker positions of the synthetic arm at turn s: the rest positions
 * carried by the true bone motions. */
static void arm_markers(const solver_subject *sub, double s_deg, double *xyz)
{
    double I[9], z[3] = {0, 0, 0};
    vm_mat_identity(I);
    arm a;
    make_arm(&a, s_deg, I, z, 0, 0, 0, 0, NULL);
    double R0[9], p0[3];
    radius_rest(R0, p0);
    for (int k = 0; k < NMK; k++) {
        const solver_marker *mk = &sub->markers[k];
        const solver_bone *b = &sub->bones[mk->bone];
        double Rb[9], w[3];
        vm_quat_to_mat(Rb, b->rest_q);
        vm_mat_mulv(w, Rb, mk->pos);
        vm_add(w, w, b->rest_p);
        if (mk->bone == B_RAD) {
            double Rw[9], l[3], v[3];
            vm_sub(v, w, p0);
            vm_mat_tmulv(l, R0, v);
            memcpy(Rw, a.R, sizeof Rw);
            vm_mat_mulv(w, Rw, l);
            vm_add(w, w, a.p);
        }
        vm_copy(xyz + 3 * k, w);
    }
}

static void test_solver_poses_radius_from_twist_without_allocating(void **st)
{
    (void)st;
    solver_twist_model m;
    solver_twist_fit fits[3];
    calibrate_synthetic(&m, fits);
    solver_subject *sub = arm_subject(&m, fits);
    solver_subject *plain = arm_subject(NULL, NULL);
    solver *s = NULL, *sp = NULL;
    assert_int_equal(solver_new(sub, &s), SOLVER_OK);
    assert_int_equal(solver_new(plain, &sp), SOLVER_OK);
    solver_pose o[3], op[3];
    double xyz[3 * NMK];
    double worst_tw = 0, worst_plain = 0;
    for (int f = 0; f < 19; f++) {
        double turn = 10.0 * f;
        arm_markers(sub, turn, xyz);
        arm a;
        double I[9], z[3] = {0, 0, 0};
        vm_mat_identity(I);
        make_arm(&a, turn, I, z, 0, 0, 0, 0, NULL);
#ifdef COUNT_ALLOCS
        nallocs = 0;
        count_allocs = 1;
#endif
        assert_int_equal(solver_solve(s, xyz, 0.01 * (f + 1), o, NULL), SOLVER_OK);
#ifdef COUNT_ALLOCS
        count_allocs = 0;
        assert_int_equal(nallocs, 0);
#endif
        assert_int_equal(solver_solve(sp, xyz, 0.01 * (f + 1), op, NULL), SOLVER_OK);
        /* The solver's radius is the model's pose. */
        double mk[4][3], R[9], p[3], Rs[9];
        vm_copy(mk[0], xyz + 3 * M_WRA);
        vm_copy(mk[1], xyz + 3 * M_WRB);
        vm_copy(mk[2], xyz + 3 * M_ELB);
        vm_copy(mk[3], xyz + 3 * M_ELM);
        assert_int_equal(solver_twist_pose(&m, (const double(*)[3])mk, R, p, NULL), SOLVER_OK);
        vm_quat_to_mat(Rs, o[B_RAD].q);
        assert_below(rot_deg(Rs, R), 1e-5);
        assert_below(vm_dist(o[B_RAD].p, p), 1e-6);
        assert_int_equal(o[B_RAD].state, SOLVER_TRACKED);
        assert_int_equal(o[B_RAD].markers, 2);
        double e = rot_deg(Rs, a.R);
        worst_tw = e > worst_tw ? e : worst_tw;
        double Rp[9];
        vm_quat_to_mat(Rp, op[B_RAD].q);
        e = rot_deg(Rp, a.R);
        worst_plain = e > worst_plain ? e : worst_plain;
        /* Humerus and ulna are not touched by the model. */
        assert_below(vm_quat_angle_between(o[B_ULNA].q, op[B_ULNA].q), 1e-12);
    }
    print_message("radius over 0..180: twist model worst %.3f deg, rigid rules worst %.3f deg\n",
                  worst_tw, worst_plain);
    assert_below(worst_tw, 2.0);

    /* RWRB hidden: the twist needs all four, so the radius falls back to the
     * rules exactly as a solver without the model does. */
    arm_markers(sub, 60, xyz);
    for (int c = 0; c < 3; c++)
        xyz[3 * M_WRB + c] = NAN;
    assert_int_equal(solver_solve(s, xyz, 1.0, o, NULL), SOLVER_OK);
    assert_int_equal(solver_solve(sp, xyz, 1.0, op, NULL), SOLVER_OK);
    for (int i = 0; i < 3; i++) {
        assert_below(vm_quat_angle_between(o[i].q, op[i].q), 1e-12);
        assert_below(vm_dist(o[i].p, op[i].p), 1e-9);
        assert_int_equal(o[i].state, op[i].state);
    }
    solver_free(s);
    solver_free(sp);
    solver_subject_free(sub);
    solver_subject_free(plain);
}

static void test_solver_rejects_a_model_naming_unknown_markers(void **st)
{
    (void)st;
    solver_twist_model m;
    solver_twist_fit fits[3];
    calibrate_synthetic(&m, fits);
    snprintf(m.names[1], sizeof m.names[1], "NOPE");
    solver_subject *sub = arm_subject(&m, fits);
    solver_error err;
    assert_int_equal(solver_twist_model_parse(sub->bones[B_RAD].models_json, sub, &m, &err),
                     SOLVER_ESCHEMA);
    assert_string_equal(err.path, "$.twist.wrist[1]");
    solver *s = (solver *)&err;
    assert_int_equal(solver_new(sub, &s), SOLVER_ESCHEMA);
    assert_ptr_equal(s, (solver *)&err);
    solver_subject_free(sub);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_theta_of_known_twists_and_invariance),
        cmocka_unit_test(test_cross_gives_the_line_coordinate),
        cmocka_unit_test(test_quadratic_laws_exact_and_least_squares),
        cmocka_unit_test(test_icp_recovers_rotation_about_an_offset_axis),
        cmocka_unit_test(test_calibration_recovers_laws_and_predicts_unseen_twists),
        cmocka_unit_test(test_model_json_round_trip_and_errors),
        cmocka_unit_test(test_phantom_laws_predict_unseen_twists),
        cmocka_unit_test(test_calibrate_twist_command_on_phantom_volumes),
        cmocka_unit_test(test_solver_poses_radius_from_twist_without_allocating),
        cmocka_unit_test(test_solver_rejects_a_model_naming_unknown_markers),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
