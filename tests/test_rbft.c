/* test_rbft.c - closest points and surface distances (meshdist), the RBF
 * transform (exact at the feature points, affine maps reproduced, lambda
 * smoothing, degenerate input), the Umeyama similarity, and the generic-bone
 * fit on synthetic shapes and on OpenSim's femur warped to a scaled, rotated,
 * moved and bent copy. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "clients/mesh_io.h"
#include "solver/meshdist.h"
#include "solver/rbft.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define assert_near(a, b, tol) assert_near_(a, b, tol, #a, __FILE__, __LINE__)
static void assert_near_(double a, double b, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(a - b) <= tol)) {
        print_error("%s = %.17g, expected %.17g within %.3g\n", what, a, b, tol);
        _fail(file, line);
    }
}
#define assert_below(a, b) assert_below_(a, b, #a, #b, __FILE__, __LINE__)
static void assert_below_(double a, double b, const char *wa, const char *wb, const char *file,
                          int line)
{
    if (!(a < b)) {
        print_error("%s = %.6g is not below %s = %.6g\n", wa, a, wb, b);
        _fail(file, line);
    }
}

/* Deterministic uniform numbers in [0, 1) (xorshift). */
static double rnd(uint64_t *s)
{
    *s ^= *s << 13;
    *s ^= *s >> 7;
    *s ^= *s << 17;
    return (double)(*s >> 11) / 9007199254740992.0;
}

/* ---- meshes made in code ---- */

/* An ellipsoid with semi-axes (ax, ay, az), nlat x nlon, outward. */
static solver_mesh *ellipsoid(double ax, double ay, double az, int nlat, int nlon)
{
    solver_mesh *m = solver_mesh_new(0, 0);
    assert_non_null(m);
    double top[3] = {0, ay, 0}, bot[3] = {0, -ay, 0};
    assert_true(solver_mesh_add_vertex(m, top) == 0);
    for (int i = 1; i < nlat; i++) {
        double th = M_PI * i / nlat;
        for (int j = 0; j < nlon; j++) {
            double ph = 2 * M_PI * j / nlon;
            double p[3] = {ax * sin(th) * cos(ph), ay * cos(th), az * sin(th) * sin(ph)};
            assert_true(solver_mesh_add_vertex(m, p) >= 0);
        }
    }
    long last = solver_mesh_add_vertex(m, bot);
    assert_true(last > 0);
    for (int j = 0; j < nlon; j++) {
        uint32_t a = 1 + (uint32_t)j, b = 1 + (uint32_t)((j + 1) % nlon);
        assert_true(solver_mesh_add_tri(m, 0, b, a) >= 0);
    }
    for (int i = 0; i < nlat - 2; i++)
        for (int j = 0; j < nlon; j++) {
            uint32_t a = 1 + (uint32_t)(i * nlon + j),
                     b = 1 + (uint32_t)(i * nlon + (j + 1) % nlon);
            uint32_t c = a + (uint32_t)nlon, d = b + (uint32_t)nlon;
            assert_true(solver_mesh_add_tri(m, a, b, d) >= 0);
            assert_true(solver_mesh_add_tri(m, a, d, c) >= 0);
        }
    uint32_t base = 1 + (uint32_t)((nlat - 2) * nlon);
    for (int j = 0; j < nlon; j++)
        assert_true(solver_mesh_add_tri(m, (uint32_t)last, base + (uint32_t)j,
                                        base + (uint32_t)((j + 1) % nlon)) >= 0);
    return m;
}

/* Brute-force closest distance over every triangle, through a one-triangle
 * index each (the same closest-on-triangle code, so this checks the grid). */
static double brute_closest(const solver_mesh *m, const double p[3])
{
    double best = INFINITY;
    for (size_t t = 0; t < m->nt; t++) {
        solver_mesh *one = solver_mesh_new(3, 1);
        assert_non_null(one);
        for (int k = 0; k < 3; k++)
            assert_true(solver_mesh_add_vertex(one, m->v + 3 * m->t[3 * t + k]) >= 0);
        assert_true(solver_mesh_add_tri(one, 0, 1, 2) == 0);
        solver_mesh_index *ix;
        assert_int_equal(solver_mesh_index_new(one, &ix), SOLVER_OK);
        best = fmin(best, solver_mesh_closest(ix, p, NULL, NULL));
        solver_mesh_index_free(ix);
        solver_mesh_free(one);
    }
    return best;
}

/* ---- meshdist ---- */

static void test_closest_on_one_triangle_matches_each_region(void **state)
{
    (void)state;
    solver_mesh *m = solver_mesh_new(3, 1);
    double a[3] = {0, 0, 0}, b[3] = {10, 0, 0}, c[3] = {0, 10, 0};
    solver_mesh_add_vertex(m, a);
    solver_mesh_add_vertex(m, b);
    solver_mesh_add_vertex(m, c);
    solver_mesh_add_tri(m, 0, 1, 2);
    solver_mesh_index *ix;
    assert_int_equal(solver_mesh_index_new(m, &ix), SOLVER_OK);
    struct {
        double p[3], q[3];
    } cases[] = {
        {{2, 3, 5}, {2, 3, 0}},      /* face */
        {{-3, -4, 0}, {0, 0, 0}},    /* vertex a */
        {{14, -2, 1}, {10, 0, 0}},   /* vertex b */
        {{-1, 13, 0}, {0, 10, 0}},   /* vertex c */
        {{4, -6, 0}, {4, 0, 0}},     /* edge ab */
        {{-2, 7, 3}, {0, 7, 0}},     /* edge ac */
        {{8, 8, 0}, {5, 5, 0}},      /* edge bc */
        {{100, 90, -7}, {10, 0, 0}}, /* far outside the grid */
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        double q[3];
        size_t tri = 99;
        double d = solver_mesh_closest(ix, cases[i].p, q, &tri);
        if (i == 7) { /* closest to (100, 90): on edge bc, at (10.5 - ...) */
            double e[3] = {10, 0, 0}, f[3] = {0, 10, 0}, g[3], dir[3];
            vm_sub(dir, f, e);
            double s = vm_dot((double[3]){90, 90, -7}, dir) / vm_dot(dir, dir);
            s = s < 0 ? 0 : s > 1 ? 1 : s;
            vm_axpy(g, e, s, dir);
            memcpy(cases[i].q, g, sizeof g);
        }
        for (int k = 0; k < 3; k++)
            assert_near(q[k], cases[i].q[k], 1e-12);
        assert_near(d, vm_dist(cases[i].p, cases[i].q), 1e-12);
        assert_int_equal(tri, 0);
    }
    solver_mesh_index_free(ix);
    solver_mesh_free(m);
}

static void test_closest_agrees_with_brute_force_inside_and_outside(void **state)
{
    (void)state;
    solver_mesh *m = ellipsoid(40, 120, 25, 14, 20);
    solver_mesh_index *ix;
    assert_int_equal(solver_mesh_index_new(m, &ix), SOLVER_OK);
    uint64_t s = 12345;
    for (int i = 0; i < 300; i++) {
        double span = i < 200 ? 150 : 2000; /* the last 100 well outside the grid */
        double p[3] = {(rnd(&s) - 0.5) * span, (rnd(&s) - 0.5) * span, (rnd(&s) - 0.5) * span};
        double q[3];
        size_t tri;
        double d = solver_mesh_closest(ix, p, q, &tri);
        assert_near(d, brute_closest(m, p), 1e-9);
        assert_near(vm_dist(p, q), d, 1e-9);
        assert_true(tri < m->nt);
    }
    solver_mesh_index_free(ix);
    solver_mesh_free(m);
}

static void test_mesh_index_rejects_empty_and_bad_meshes(void **state)
{
    (void)state;
    solver_mesh *m = solver_mesh_new(0, 0);
    solver_mesh_index *ix = (solver_mesh_index *)&ix;
    solver_mesh_index *const sentinel = ix;
    assert_int_equal(solver_mesh_index_new(m, &ix), SOLVER_EINVAL);
    double p[3] = {0, 0, 0};
    solver_mesh_add_vertex(m, p);
    solver_mesh_add_vertex(m, p);
    solver_mesh_add_tri(m, 0, 1, 2); /* vertex 2 does not exist */
    assert_int_equal(solver_mesh_index_new(m, &ix), SOLVER_EINVAL);
    m->t[2] = 1;
    m->v[4] = NAN;
    assert_int_equal(solver_mesh_index_new(m, &ix), SOLVER_EINVAL);
    assert_ptr_equal(ix, sentinel);
    solver_mesh_free(m);
}

static void test_distance_stats_between_nested_ellipsoids(void **state)
{
    (void)state;
    /* A sphere of radius 50 inside one of radius 53 (finely tessellated):
     * every vertex of the inner one is about 3 away. */
    solver_mesh *in = ellipsoid(50, 50, 50, 20, 30), *out = ellipsoid(53, 53, 53, 80, 120);
    solver_mesh_index *ix;
    assert_int_equal(solver_mesh_index_new(out, &ix), SOLVER_OK);
    solver_dist_stats st;
    assert_int_equal(solver_mesh_distance(in, ix, &st), SOLVER_OK);
    assert_int_equal(st.n, in->nv);
    assert_near(st.mean, 3.0, 0.05);
    assert_near(st.rms, 3.0, 0.05);
    assert_true(st.p95 <= st.max && st.mean <= st.p95 + 1e-12);
    assert_true(st.max < 3.0 + 1e-9); /* chords lie inside the outer sphere */
    solver_mesh_index_free(ix);
    solver_mesh_free(in);
    solver_mesh_free(out);
}

/* ---- RBF fit ---- */

static void random_points(double *p, size_t n, double span, uint64_t seed)
{
    for (size_t i = 0; i < 3 * n; i++)
        p[i] = (rnd(&seed) - 0.5) * span;
}

static void smooth_map(const double p[3], double o[3])
{
    o[0] = 1.1 * p[0] + 5 * sin(p[1] / 30) + 3;
    o[1] = 0.9 * p[1] + 0.002 * p[0] * p[2] - 7;
    o[2] = p[2] + 4 * cos(p[0] / 25) + 0.1 * p[1];
}

static void test_rbf_is_exact_at_the_feature_points(void **state)
{
    (void)state;
    enum { N = 150 };
    double src[3 * N], dst[3 * N];
    random_points(src, N, 200, 7);
    for (size_t i = 0; i < N; i++)
        smooth_map(src + 3 * i, dst + 3 * i);
    solver_rbf *w;
    solver_error err;
    assert_int_equal(solver_rbf_fit(src, dst, N, 30, 0, &w, &err), SOLVER_OK);
    assert_int_equal(solver_rbf_count(w), N);
    double worst = 0;
    for (size_t i = 0; i < N; i++) {
        double o[3];
        solver_rbf_apply(w, src + 3 * i, o);
        worst = fmax(worst, vm_dist(o, dst + 3 * i));
    }
    assert_below(worst, 1e-6);
    solver_rbf_free(w);
}

static void test_rbf_reproduces_an_affine_map_everywhere(void **state)
{
    (void)state;
    enum { N = 40 };
    const double A[9] = {1.2, 0.1, -0.3, 0.05, 0.8, 0.2, -0.1, 0.4, 1.5}, b[3] = {10, -20, 30};
    double src[3 * N], dst[3 * N];
    random_points(src, N, 300, 99);
    for (size_t i = 0; i < N; i++) {
        vm_mat_mulv(dst + 3 * i, A, src + 3 * i);
        vm_add(dst + 3 * i, dst + 3 * i, b);
    }
    solver_rbf *w;
    assert_int_equal(solver_rbf_fit(src, dst, N, 50, 0, &w, NULL), SOLVER_OK);
    double M[9], c[3];
    solver_rbf_affine(w, M, c);
    for (int k = 0; k < 9; k++)
        assert_near(M[k], A[k], 1e-9);
    for (int k = 0; k < 3; k++)
        assert_near(c[k], b[k], 1e-7);
    uint64_t s = 5;
    for (int i = 0; i < 100; i++) { /* points that are not feature points */
        double p[3] = {(rnd(&s) - 0.5) * 600, (rnd(&s) - 0.5) * 600, (rnd(&s) - 0.5) * 600}, o[3],
               e[3];
        solver_rbf_apply(w, p, o);
        vm_mat_mulv(e, A, p);
        vm_add(e, e, b);
        assert_below(vm_dist(o, e), 1e-6);
    }
    solver_rbf_free(w);
}

/* Held-out error of a fit to noisy samples of smooth_map, and its residual
 * at the feature points. */
static void noisy_fit(double lambda, double *held_out, double *residual)
{
    enum { N = 200 };
    double src[3 * N], dst[3 * N];
    random_points(src, N, 200, 11);
    uint64_t s = 3;
    for (size_t i = 0; i < N; i++) {
        smooth_map(src + 3 * i, dst + 3 * i);
        for (int k = 0; k < 3; k++)
            dst[3 * i + k] += (rnd(&s) - 0.5) * 4; /* +-2 */
    }
    solver_rbf *w;
    assert_int_equal(solver_rbf_fit(src, dst, N, 25, lambda, &w, NULL), SOLVER_OK);
    double r = 0, h = 0;
    for (size_t i = 0; i < N; i++) {
        double o[3];
        solver_rbf_apply(w, src + 3 * i, o);
        r += vm_dist(o, dst + 3 * i) / N;
    }
    for (int i = 0; i < 400; i++) {
        double p[3] = {(rnd(&s) - 0.5) * 160, (rnd(&s) - 0.5) * 160, (rnd(&s) - 0.5) * 160}, o[3],
               e[3];
        solver_rbf_apply(w, p, o);
        smooth_map(p, e);
        h += vm_dist(o, e) / 400;
    }
    solver_rbf_free(w);
    *held_out = h;
    *residual = r;
}

static void test_rbf_lambda_smooths_noisy_targets(void **state)
{
    (void)state;
    double h0, r0, h1, r1, h2, r2;
    noisy_fit(0, &h0, &r0);
    noisy_fit(0.1, &h1, &r1);
    noisy_fit(1.0, &h2, &r2);
    print_message("lambda 0: held-out %.3f residual %.2e; 0.1: %.3f %.3f; 1: %.3f %.3f\n", h0, r0,
                  h1, r1, h2, r2);
    assert_below(r0, 1e-6); /* interpolates the noise */
    assert_below(r0, r1);   /* residual grows with lambda */
    assert_below(r1, r2);
    assert_below(h1, 0.8 * h0); /* and the map between the points is truer */
}

static void test_rbf_rejects_degenerate_input(void **state)
{
    (void)state;
    double src[3 * 8], dst[3 * 8];
    random_points(src, 8, 100, 1);
    memcpy(dst, src, sizeof src);
    solver_rbf *const sentinel = (solver_rbf *)&src, *w = sentinel;
    solver_error err;
    assert_int_equal(solver_rbf_fit(src, dst, 3, 10, 0, &w, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "at least 4"));
    assert_int_equal(solver_rbf_fit(src, dst, 8, 0, 0, &w, &err), SOLVER_EINVAL);
    assert_int_equal(solver_rbf_fit(src, dst, 8, 10, -1, &w, &err), SOLVER_EINVAL);
    double save = src[4];
    src[4] = NAN;
    assert_int_equal(solver_rbf_fit(src, dst, 8, 10, 0, &w, &err), SOLVER_EINVAL);
    src[4] = save;
    memcpy(src + 3 * 5, src + 3 * 2, 3 * sizeof *src); /* point 5 = point 2 */
    assert_int_equal(solver_rbf_fit(src, dst, 8, 10, 0, &w, &err), SOLVER_ESINGULAR);
    assert_non_null(strstr(err.msg, "2 and 5 coincide"));
    random_points(src, 8, 100, 2);
    for (int i = 0; i < 8; i++)
        src[3 * i + 2] = 0.5 * src[3 * i] - src[3 * i + 1] + 4; /* one plane */
    assert_int_equal(solver_rbf_fit(src, dst, 8, 10, 0, &w, &err), SOLVER_ESINGULAR);
    assert_non_null(strstr(err.msg, "one plane"));
    /* distinct, not coplanar, but sigma 1e4 times the spacing: singular */
    random_points(src, 8, 100, 3);
    assert_int_equal(solver_rbf_fit(src, dst, 8, 1e6, 0, &w, &err), SOLVER_ESINGULAR);
    assert_non_null(strstr(err.msg, "sigma"));
    assert_ptr_equal(w, sentinel);
}

/* ---- similarity ---- */

static void test_similarity_recovers_rotation_scale_translation(void **state)
{
    (void)state;
    enum { N = 30 };
    double src[3 * N], dst[3 * N], R[9], q[4], axis[3] = {1, -2, 0.5};
    vm_normalize(axis);
    vm_quat_axis_angle(q, axis, 2.1);
    vm_quat_to_mat(R, q);
    const double t[3] = {100, -50, 7}, s = 1.3;
    random_points(src, N, 80, 4);
    for (size_t i = 0; i < N; i++) {
        double r[3];
        vm_mat_mulv(r, R, src + 3 * i);
        vm_axpy(dst + 3 * i, t, s, r);
    }
    double Rf[9], sf, tf[3];
    assert_int_equal(solver_similarity(src, dst, NULL, N, 1, Rf, &sf, tf), SOLVER_OK);
    for (int k = 0; k < 9; k++)
        assert_near(Rf[k], R[k], 1e-12);
    assert_near(sf, s, 1e-12);
    for (int k = 0; k < 3; k++)
        assert_near(tf[k], t[k], 1e-10);
    assert_int_equal(solver_similarity(src, dst, NULL, N, 0, Rf, &sf, tf), SOLVER_OK);
    assert_near(sf, 1.0, 0);
    for (int k = 0; k < 9; k++)
        assert_near(Rf[k], R[k], 1e-12); /* the rotation does not depend on the scale */
    for (int i = 0; i < N; i++)          /* collinear: the roll is free */
        for (int k = 0; k < 3; k++)
            src[3 * i + k] = i * (k + 1.0);
    assert_int_equal(solver_similarity(src, dst, NULL, N, 1, Rf, &sf, tf), SOLVER_ESINGULAR);
    assert_int_equal(solver_similarity(src, dst, NULL, 2, 1, Rf, &sf, tf), SOLVER_EINVAL);
}

/* ---- the generic-bone fit ---- */

/* A smooth non-affine deformation: bends along y, twists about y, then
 * scales 1.1, rotates and moves. half is the half-length along y, yc its
 * middle. */
typedef struct bend {
    double yc, half, bow, twist_deg, R[9], t[3];
} bend;

static void bend_init(bend *b, double yc, double half, double bow)
{
    b->yc = yc;
    b->half = half;
    b->bow = bow;
    b->twist_deg = 10;
    double q[4], axis[3] = {0.3, 1, -0.4};
    vm_normalize(axis);
    vm_quat_axis_angle(q, axis, 35 * M_PI / 180);
    vm_quat_to_mat(b->R, q);
    vm_set(b->t, 120, -40, 300);
}

static void bend_apply(const bend *b, const double p[3], double o[3])
{
    double u = (p[1] - b->yc) / b->half, x = p[0], z = p[2];
    x += b->bow * (1 - u * u);
    z += 0.5 * b->bow * u * u * u;
    double a = b->twist_deg * M_PI / 180 * u * u, ca = cos(a), sa = sin(a);
    double r[3] = {ca * x + sa * z, p[1], -sa * x + ca * z}, s[3];
    vm_mat_mulv(s, b->R, r);
    vm_axpy(o, b->t, 1.1, s);
}

static solver_mesh *bent_copy(const solver_mesh *m, const bend *b)
{
    solver_mesh *o = solver_mesh_copy(m);
    assert_non_null(o);
    for (size_t i = 0; i < o->nv; i++)
        bend_apply(b, m->v + 3 * i, o->v + 3 * i);
    return o;
}

static void test_rbft_with_landmarks_is_exact_at_them(void **state)
{
    (void)state;
    solver_mesh *g = ellipsoid(30, 150, 20, 16, 24);
    bend b;
    bend_init(&b, 0, 150, 10);
    solver_mesh *t = bent_copy(g, &b);
    enum { N = 12 };
    double lg[3 * N], lt[3 * N];
    for (size_t i = 0; i < N; i++) {
        memcpy(lg + 3 * i, g->v + 3 * (i * 31 % g->nv), 3 * sizeof(double));
        bend_apply(&b, lg + 3 * i, lt + 3 * i);
    }
    solver_rbf *w;
    solver_mesh *warped;
    solver_rbft_report rep;
    solver_error err;
    solver_rbft_opts o;
    solver_rbft_opts_init(&o);
    assert_int_equal(solver_rbft(g, t, lg, lt, N, &o, &w, &warped, &rep, &err), SOLVER_OK);
    assert_below(rep.feature_max, 1e-6);
    assert_int_equal(rep.nfeatures, N);
    assert_near(rep.lambda, 0, 0);
    assert_near(rep.scale, 1.1, 0.05);
    assert_below(rep.after.mean, rep.before.mean);
    for (size_t i = 0; i < N; i++) {
        double o3[3];
        solver_rbf_apply(w, lg + 3 * i, o3);
        assert_below(vm_dist(o3, lt + 3 * i), 1e-6);
    }
    assert_int_equal(warped->nv, g->nv);
    /* fewer than 4 landmarks: a clean error, nothing written */
    solver_mesh *const sentinel = (solver_mesh *)&g;
    solver_mesh *w2 = sentinel;
    assert_int_equal(solver_rbft(g, t, lg, lt, 3, &o, NULL, &w2, NULL, &err), SOLVER_EINVAL);
    assert_ptr_equal(w2, sentinel);
    solver_rbf_free(w);
    solver_mesh_free(warped);
    solver_mesh_free(t);
    solver_mesh_free(g);
}

static void test_rbft_rejects_meshes_without_triangles(void **state)
{
    (void)state;
    solver_mesh *g = ellipsoid(30, 150, 20, 8, 8), *e = solver_mesh_new(0, 0);
    solver_error err;
    assert_int_equal(solver_rbft(g, e, NULL, NULL, 0, NULL, NULL, NULL, NULL, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "target"));
    assert_int_equal(solver_rbft(e, g, NULL, NULL, 0, NULL, NULL, NULL, NULL, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "generic"));
    solver_mesh_free(g);
    solver_mesh_free(e);
}

/* Automatic fit of g to its bent copy; checks the surface distance and the
 * landmarks (nl x 3 generic points, not necessarily on the surface). */
static void auto_fit_check(const solver_mesh *g, const bend *b, const double *lm, size_t nl,
                           const double *lm_tol, const char *what)
{
    solver_mesh *t = bent_copy(g, b);
    solver_rbf *w;
    solver_mesh *warped;
    solver_rbft_report rep;
    solver_error err;
    solver_rbft_opts o;
    solver_rbft_opts_init(&o);
    int rc = solver_rbft(g, t, NULL, NULL, 0, &o, &w, &warped, &rep, &err);
    if (rc != SOLVER_OK)
        fail_msg("%s: %s", what, err.msg);
    double worst = 0;
    for (size_t i = 0; i < nl; i++) {
        double p[3], e[3];
        solver_rbf_apply(w, lm + 3 * i, p);
        bend_apply(b, lm + 3 * i, e);
        double d = vm_dist(p, e);
        worst = fmax(worst, d);
        print_message("  landmark %zu: %.2f mm (bound %.1f)\n", i, d, lm_tol[i]);
        assert_below(d, lm_tol[i]);
    }
    print_message("%s: scale %.4f, sigma %.1f, %zu features, feature rms %.3f; before mean %.2f "
                  "p95 %.2f max %.2f; after mean %.3f p95 %.3f max %.3f; landmarks worst %.2f\n",
                  what, rep.scale, rep.sigma, rep.nfeatures, rep.feature_rms, rep.before.mean,
                  rep.before.p95, rep.before.max, rep.after.mean, rep.after.p95, rep.after.max,
                  worst);
    assert_near(rep.scale, 1.1, 0.06);
    assert_int_equal(rep.iterations, o.iterations);
    assert_below(rep.after.mean, 1.0);
    assert_below(rep.after.mean, 0.3 * rep.before.mean);
    /* the warped mesh is W applied to every vertex */
    for (size_t i = 0; i < g->nv; i += 37) {
        double p[3];
        solver_rbf_apply(w, g->v + 3 * i, p);
        assert_near(vm_dist(p, warped->v + 3 * i), 0, 1e-12);
    }
    solver_rbf_free(w);
    solver_mesh_free(warped);
    solver_mesh_free(t);
}

static void test_rbft_automatic_fit_of_a_bent_ellipsoid(void **state)
{
    (void)state;
    solver_mesh *g = ellipsoid(30, 180, 22, 30, 32);
    bend b;
    bend_init(&b, 0, 180, 15);
    double lm[] = {0, 180, 0, 0, -180, 0, 30, 0, 0, 0, 0, 0, 0, 90, 0};
    /* the poles and the centre can slide on a surface this symmetric */
    const double tol[] = {5, 5, 2, 4, 2};
    auto_fit_check(g, &b, lm, sizeof lm / sizeof lm[0] / 3, tol, "ellipsoid");
    solver_mesh_free(g);
}

/* ---- the real OpenSim femur ---- */

/* An OpenSim bone through clients/mesh_io, metres to millimetres. */
static solver_mesh *read_bone_mm(const char *path)
{
    solver_mesh *m = NULL;
    proto_error err;
    if (cli_mesh_read(path, &m, &err) != 0)
        fail_msg("%s: %s", path, err.msg);
    solver_mesh_transform(m, NULL, 1000, NULL);
    return m;
}

static void test_rbft_fits_the_opensim_femur_to_a_bent_copy(void **state)
{
    (void)state;
    TD_REQUIRE();
    char path[1024];
    solver_mesh *g =
        read_bone_mm(td_path(path, sizeof path, "bones/opensim_hamner/Geometry/femur_r.vtp"));
    assert_true(g->nv > 400 && g->nt > 800);
    double lo[3], hi[3];
    solver_mesh_bounds(g, lo, hi);
    assert_true(hi[1] - lo[1] > 350 && hi[1] - lo[1] < 500); /* a femur, in mm */
    bend b;
    bend_init(&b, 0.5 * (lo[1] + hi[1]), 0.5 * (hi[1] - lo[1]), 15);
    /* landmarks: the hip joint centre (the femur's origin, inside the head),
     * the lowest, highest, most anterior and most lateral vertices */
    double lm[15] = {0, 0, 0};
    size_t pick[4] = {0, 0, 0, 0};
    for (size_t i = 0; i < g->nv; i++) {
        const double *v = g->v + 3 * i;
        if (v[1] < g->v[3 * pick[0] + 1])
            pick[0] = i;
        if (v[1] > g->v[3 * pick[1] + 1])
            pick[1] = i;
        if (v[0] > g->v[3 * pick[2]])
            pick[2] = i;
        if (v[2] > g->v[3 * pick[3] + 2])
            pick[3] = i;
    }
    for (int k = 0; k < 4; k++)
        memcpy(lm + 3 + 3 * k, g->v + 3 * pick[k], 3 * sizeof(double));
    /* The distal end of the condyles is broad and nearly flat across y: the
     * surface fit leaves the lowest vertex free to slide over it, by about
     * 10 mm here. The hip centre, the top, the anterior and the lateral
     * extremes are held by the shape. */
    const double tol[] = {2, 12, 5, 3, 2};
    auto_fit_check(g, &b, lm, 5, tol, "femur_r");
    solver_mesh_free(g);
}

/* Rotation about a unit axis by deg degrees. */
static void rot_deg(double R[9], double x, double y, double z, double deg)
{
    double a[3] = {x, y, z}, q[4];
    vm_normalize(a);
    vm_quat_axis_angle(q, a, deg * M_PI / 180);
    vm_quat_to_mat(R, q);
}

static double angle_deg(const double A[9], const double B[9])
{
    double t[9];
    vm_mat_tmul(t, A, B);
    double c = 0.5 * (t[0] + t[4] + t[8] - 1);
    return acos(c > 1 ? 1 : c < -1 ? -1 : c) * 180 / M_PI;
}

/* An ellipsoid fits itself equally well rolled 180 degrees about any axis:
 * only the prior can say which of those is right. The fit follows the prior
 * it is given, both ways, from 20 degrees off. */
static void test_rbft_prior_picks_the_roll_a_symmetric_shape_leaves_open(void **state)
{
    (void)state;
    solver_mesh *g = ellipsoid(24, 120, 16, 16, 24), *t = solver_mesh_copy(g);
    assert_non_null(t);
    double Rt[9], tt[3] = {40, -30, 200};
    rot_deg(Rt, 0.2, 1, -0.4, 75);
    solver_mesh_transform(t, Rt, 1.0, tt);
    double roll[9], Ralt[9], off[9];
    rot_deg(roll, 0, 1, 0, 180); /* the other equally good answer */
    vm_mat_mul(Ralt, Rt, roll);
    rot_deg(off, 1, 0.3, 0.5, 20);
    const double *want[2] = {Rt, Ralt};
    for (int k = 0; k < 2; k++) {
        solver_rbft_opts o;
        solver_rbft_opts_init(&o);
        o.use_prior = 1;
        o.iterations = 2;
        vm_mat_mul(o.prior_R, want[k], off);
        solver_rbft_report rep;
        solver_error err;
        assert_int_equal(solver_rbft(g, t, NULL, NULL, 0, &o, NULL, NULL, &rep, &err), SOLVER_OK);
        double e = angle_deg(rep.R, want[k]);
        print_message("  prior %d: %.3f deg from the rotation it points to, %.2f from the prior, "
                      "scale %.4f\n",
                      k, e, rep.prior_deg, rep.scale);
        assert_below(e, 1.0);
        assert_near(rep.prior_deg, 20, 1.0);
        assert_near(rep.scale, 1, 0.01);
    }
    /* a prior that is not a rotation */
    solver_rbft_opts o;
    solver_rbft_opts_init(&o);
    o.use_prior = 1;
    o.prior_R[0] = 2;
    solver_error err;
    assert_int_equal(solver_rbft(g, t, NULL, NULL, 0, &o, NULL, NULL, NULL, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "prior_R"));
    o.prior_R[0] = -1; /* orthonormal but a reflection */
    assert_int_equal(solver_rbft(g, t, NULL, NULL, 0, &o, NULL, NULL, NULL, &err), SOLVER_EINVAL);
    solver_mesh_free(t);
    solver_mesh_free(g);
}

/* A generic covering only the upper half of the target is 0 mm from it one
 * way and a whole half-length the other: the report shows both. */
static void test_rbft_report_measures_both_ways(void **state)
{
    (void)state;
    solver_mesh *t = ellipsoid(20, 100, 15, 20, 24), *g = solver_mesh_copy(t);
    assert_non_null(g);
    size_t keep = 0;
    for (size_t k = 0; k < g->nt; k++) {
        const uint32_t *tri = g->t + 3 * k;
        if (g->v[3 * tri[0] + 1] > 0 && g->v[3 * tri[1] + 1] > 0 && g->v[3 * tri[2] + 1] > 0)
            memmove(g->t + 3 * keep++, tri, 3 * sizeof *tri);
    }
    g->nt = keep;
    enum { N = 8 };
    double lm[3 * N];
    for (size_t i = 0; i < N; i++)
        memcpy(lm + 3 * i, g->v + 3 * (1 + i * 29), 3 * sizeof(double)); /* upper rows */
    for (size_t i = 0; i < N; i++)
        assert_true(lm[3 * i + 1] > 0);
    solver_rbft_report rep;
    solver_error err;
    assert_int_equal(solver_rbft(g, t, lm, lm, N, NULL, NULL, NULL, &rep, &err), SOLVER_OK);
    print_message("  one way mean %.3f max %.3f; back mean %.2f max %.2f; sym %.2f / %.2f\n",
                  rep.after.mean, rep.after.max, rep.after_back.mean, rep.after_back.max,
                  rep.sym_mean, rep.sym_max);
    assert_below(rep.after.max, 1e-6);
    /* the lowest target point is 100 mm below the generic's lowest ring at y > 0 */
    assert_near(rep.after_back.max, 100, 6);
    assert_below(20, rep.after_back.mean);
    assert_near(rep.sym_mean, 0.5 * (rep.after.mean + rep.after_back.mean), 1e-12);
    assert_near(rep.sym_max, rep.after_back.max, 0);
    assert_near(rep.before_back.max, rep.after_back.max, 1e-6); /* W is the identity here */
    assert_near(rep.prior_deg, 0, 0);
    solver_mesh_free(g);
    solver_mesh_free(t);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_closest_on_one_triangle_matches_each_region),
        cmocka_unit_test(test_closest_agrees_with_brute_force_inside_and_outside),
        cmocka_unit_test(test_mesh_index_rejects_empty_and_bad_meshes),
        cmocka_unit_test(test_distance_stats_between_nested_ellipsoids),
        cmocka_unit_test(test_rbf_is_exact_at_the_feature_points),
        cmocka_unit_test(test_rbf_reproduces_an_affine_map_everywhere),
        cmocka_unit_test(test_rbf_lambda_smooths_noisy_targets),
        cmocka_unit_test(test_rbf_rejects_degenerate_input),
        cmocka_unit_test(test_similarity_recovers_rotation_scale_translation),
        cmocka_unit_test(test_rbft_with_landmarks_is_exact_at_them),
        cmocka_unit_test(test_rbft_rejects_meshes_without_triangles),
        cmocka_unit_test(test_rbft_automatic_fit_of_a_bent_ellipsoid),
        cmocka_unit_test(test_rbft_fits_the_opensim_femur_to_a_bent_copy),
        cmocka_unit_test(test_rbft_prior_picks_the_roll_a_symmetric_shape_leaves_open),
        cmocka_unit_test(test_rbft_report_measures_both_ways),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
