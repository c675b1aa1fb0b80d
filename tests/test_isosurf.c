/* test_isosurf.c - surfaces of label volumes (solver/isosurf.h) and the mesh operations
 * (solver/meshops.h): voxelised sphere, box, torus, two blobs, anisotropic voxels, a mirrored
 * oblique affine, one voxel, an absent label, the body outline; topology checks on broken meshes;
 * Taubin smoothing, decimation and the largest component; the time for a 256x256x200 volume. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/mesh_io.h"
#include "clients/nifti_io.h"
#include "solver/isosurf.h"
#include "solver/meshops.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

static char bonecap[512]; /* the bonecap binary next to this test binary's build tree */

/* cmocka's assert_float_equal casts to float; this one prints doubles. */
#define assert_near(a, b, tol) assert_near_(a, b, tol, #a, __FILE__, __LINE__)
static void assert_near_(double a, double b, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(a - b) <= tol)) {
        print_error("%s = %.17g, expected %.17g (tolerance %g)\n", what, a, b, tol);
        _fail(file, line);
    }
}

/* Relative difference check: |a - b| <= rel * |b|. */
#define assert_rel(a, b, rel) assert_near_(a, b, (rel)*fabs(b), #a, __FILE__, __LINE__)

typedef int (*shape_fn)(const double w[3], const double *prm);

/* Sets every voxel whose centre (world) the shape contains to value; returns how many. */
static size_t fill(solver_volume *v, shape_fn f, const double *prm, float value)
{
    size_t n = 0;
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++)
            for (size_t i = 0; i < v->nx; i++) {
                double ijk[3] = {(double)i, (double)j, (double)k}, w[3];
                solver_volume_to_world(v, ijk, w);
                if (f(w, prm)) {
                    v->data[solver_volume_index(v, i, j, k)] = value;
                    n++;
                }
            }
    return n;
}

/* prm: centre x y z, radius. */
static int ball(const double w[3], const double *p)
{
    double dx = w[0] - p[0], dy = w[1] - p[1], dz = w[2] - p[2];
    return dx * dx + dy * dy + dz * dz <= p[3] * p[3];
}

/* prm: lo x y z, hi x y z. */
static int box(const double w[3], const double *p)
{
    for (int k = 0; k < 3; k++)
        if (w[k] < p[k] || w[k] > p[3 + k])
            return 0;
    return 1;
}

/* prm: centre x y z, R, r (axis z). */
static int torus(const double w[3], const double *p)
{
    double dx = w[0] - p[0], dy = w[1] - p[1], dz = w[2] - p[2];
    double q = sqrt(dx * dx + dy * dy) - p[3];
    return q * q + dz * dz <= p[4] * p[4];
}

/* prm: centre x y z, inner radius, outer radius. */
static int shell(const double w[3], const double *p)
{
    double dx = w[0] - p[0], dy = w[1] - p[1], dz = w[2] - p[2];
    double r2 = dx * dx + dy * dy + dz * dz;
    return r2 >= p[3] * p[3] && r2 <= p[4] * p[4];
}

static double voxel_volume(const solver_volume *v)
{
    const double *a = v->vox2world;
    return fabs(a[0] * (a[5] * a[10] - a[6] * a[9]) - a[1] * (a[4] * a[10] - a[6] * a[8]) +
                a[2] * (a[4] * a[9] - a[5] * a[8]));
}

static solver_mesh *mesh_label(const solver_volume *v, float label)
{
    solver_mesh *m = NULL;
    solver_error e;
    int rc = solver_isosurface(v, label, &m, &e);
    if (rc != SOLVER_OK)
        print_error("isosurface: %s\n", e.msg);
    assert_int_equal(rc, SOLVER_OK);
    assert_non_null(m);
    return m;
}

static solver_mesh_topo topo(const solver_mesh *m)
{
    solver_mesh_topo t;
    assert_int_equal(solver_mesh_topology(m, &t), SOLVER_OK);
    return t;
}

/* Closed, manifold, oriented, with the given component count and Euler characteristic. */
static void assert_closed_surface(const solver_mesh *m, size_t components, long euler)
{
    solver_mesh_topo t = topo(m);
    if (!t.closed || !t.manifold || !t.oriented || t.components != components || t.euler != euler)
        print_error("boundary %zu nonmanifold %zu misoriented %zu components %zu euler %ld\n",
                    t.boundary_edges, t.nonmanifold_edges, t.misoriented_edges, t.components,
                    t.euler);
    assert_true(t.closed);
    assert_true(t.manifold);
    assert_true(t.oriented);
    assert_int_equal(t.boundary_edges, 0);
    assert_int_equal(t.nonmanifold_edges, 0);
    assert_int_equal(t.misoriented_edges, 0);
    assert_int_equal(t.components, components);
    assert_int_equal(t.euler, euler);
}

static double mean_radius(const solver_mesh *m, const double c[3])
{
    double s = 0;
    for (size_t i = 0; i < m->nv; i++) {
        const double *p = m->v + 3 * i;
        s += sqrt((p[0] - c[0]) * (p[0] - c[0]) + (p[1] - c[1]) * (p[1] - c[1]) +
                  (p[2] - c[2]) * (p[2] - c[2]));
    }
    return s / (double)m->nv;
}

/* Standard deviation of the vertex distances from c, relative to r. */
static double radius_spread(const solver_mesh *m, const double c[3], double r)
{
    double s = 0, s2 = 0;
    for (size_t i = 0; i < m->nv; i++) {
        const double *p = m->v + 3 * i;
        double d = sqrt((p[0] - c[0]) * (p[0] - c[0]) + (p[1] - c[1]) * (p[1] - c[1]) +
                        (p[2] - c[2]) * (p[2] - c[2]));
        s += d;
        s2 += d * d;
    }
    double mean = s / (double)m->nv;
    return sqrt(s2 / (double)m->nv - mean * mean) / r;
}

static solver_volume *sphere_volume(size_t n, double r, size_t *count)
{
    solver_volume *v = solver_volume_new(n, n, n);
    assert_non_null(v);
    double prm[4] = {(double)(n - 1) / 2, (double)(n - 1) / 2, (double)(n - 1) / 2, r};
    *count = fill(v, ball, prm, 1);
    return v;
}

/* ---- surfaces ---- */

static void test_sphere_is_a_closed_outward_sphere_of_the_voxel_volume(void **state)
{
    size_t n;
    solver_volume *v = sphere_volume(28, 10, &n);
    solver_mesh *m = mesh_label(v, 1);
    assert_closed_surface(m, 1, 2);
    double vol = solver_mesh_volume(m);
    assert_true(vol > 0);
    assert_rel(vol, (double)n, 0.02);
    assert_rel(vol, 4.0 / 3 * M_PI * 1000, 0.03);
    /* The staircase has more area than the sphere (about 4/3 of it at this size). */
    double area = solver_mesh_area(m);
    assert_true(area > 4 * M_PI * 100);
    assert_true(area < 1.35 * 4 * M_PI * 100);
    /* Every vertex lies half way between an inside and an outside voxel centre: within one
     * voxel diagonal of the sphere. */
    double c[3] = {13.5, 13.5, 13.5}, lo[3], hi[3];
    for (size_t i = 0; i < m->nv; i++) {
        const double *p = m->v + 3 * i;
        double d = sqrt((p[0] - c[0]) * (p[0] - c[0]) + (p[1] - c[1]) * (p[1] - c[1]) +
                        (p[2] - c[2]) * (p[2] - c[2]));
        assert_near(d, 10, 0.9);
    }
    solver_mesh_bounds(m, lo, hi);
    for (int k = 0; k < 3; k++) {
        assert_near(lo[k], 3.5, 1e-12);
        assert_near(hi[k], 23.5, 1e-12);
    }
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_box_has_flat_faces_half_a_voxel_out(void **state)
{
    solver_volume *v = solver_volume_new(30, 26, 22);
    assert_non_null(v);
    double prm[6] = {4, 5, 6, 23, 20, 17}; /* 20 x 16 x 12 voxels */
    size_t n = fill(v, box, prm, 3);
    assert_int_equal(n, 20 * 16 * 12);
    solver_mesh *m = mesh_label(v, 3);
    assert_closed_surface(m, 1, 2);
    double lo[3], hi[3];
    solver_mesh_bounds(m, lo, hi);
    for (int k = 0; k < 3; k++) {
        assert_near(lo[k], prm[k] - 0.5, 1e-12);
        assert_near(hi[k], prm[3 + k] + 0.5, 1e-12);
    }
    /* The faces are exact, the twelve edges and eight corners chamfered. */
    double vol = solver_mesh_volume(m);
    assert_true(vol < (double)n);
    assert_rel(vol, (double)n, 0.05);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_torus_has_genus_one(void **state)
{
    solver_volume *v = solver_volume_new(34, 34, 16);
    assert_non_null(v);
    double prm[5] = {16.5, 16.5, 7.5, 10, 4};
    size_t n = fill(v, torus, prm, 2);
    solver_mesh *m = mesh_label(v, 2);
    assert_closed_surface(m, 1, 0);
    double vol = solver_mesh_volume(m);
    assert_rel(vol, (double)n, 0.03);
    assert_rel(vol, 2 * M_PI * M_PI * 10 * 16, 0.05);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_two_blobs_are_two_components_and_keep_largest_keeps_the_big_one(void **state)
{
    solver_volume *v = solver_volume_new(40, 20, 20);
    assert_non_null(v);
    double a[4] = {10, 9.5, 9.5, 7}, b[4] = {30, 9.5, 9.5, 4};
    size_t na = fill(v, ball, a, 1), nb = fill(v, ball, b, 1);
    solver_mesh *m = mesh_label(v, 1);
    assert_closed_surface(m, 2, 4);
    assert_rel(solver_mesh_volume(m), (double)(na + nb), 0.04);
    size_t nt = m->nt;
    long removed = solver_mesh_keep_largest(m);
    assert_true(removed > 0);
    assert_int_equal(m->nt + (size_t)removed, nt);
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), (double)na, 0.04);
    double lo[3], hi[3];
    solver_mesh_bounds(m, lo, hi);
    assert_true(hi[0] < 20); /* only the blob at x = 10 is left */
    assert_int_equal(solver_mesh_keep_largest(m), 0);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_anisotropic_voxels_keep_slice_thickness(void **state)
{
    /* 1 x 1 x 3 mm voxels: a 12 mm sphere spans 9 slices. */
    solver_volume *v = solver_volume_new(32, 32, 12);
    assert_non_null(v);
    double sp[3] = {1, 1, 3}, org[3] = {-15.5, -15.5, -16.5};
    solver_volume_set_grid(v, sp, org);
    double prm[4] = {0, 0, 0, 12};
    size_t n = fill(v, ball, prm, 1);
    solver_mesh *m = mesh_label(v, 1);
    assert_closed_surface(m, 1, 2);
    double vol = solver_mesh_volume(m);
    assert_rel(vol, (double)n * 3, 0.03);
    assert_rel(vol, 4.0 / 3 * M_PI * 1728, 0.06);
    /* Vertices sit on slices or half way between them, 1.5 mm apart in z. */
    double lo[3], hi[3];
    for (size_t i = 0; i < m->nv; i++) {
        double s = (m->v[3 * i + 2] - org[2]) / 1.5;
        assert_near(s, round(s), 1e-9);
    }
    solver_mesh_bounds(m, lo, hi);
    assert_near(lo[2], -12, 1.5 + 1e-9);
    assert_near(hi[2], 12, 1.5 + 1e-9);
    assert_near(lo[0], -12, 1 + 1e-9);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_mirrored_oblique_affine_stays_outward_and_in_world(void **state)
{
    /* vox2world = R(30 deg about z) diag(0.8, 0.8, -2) with an origin: determinant < 0. */
    solver_volume *v = solver_volume_new(24, 24, 24);
    assert_non_null(v);
    double c = cos(M_PI / 6), s = sin(M_PI / 6);
    double a[12] = {0.8 * c, -0.8 * s, 0, 100, 0.8 * s, 0.8 * c, 0, -50, 0, 0, -2, 30};
    memcpy(v->vox2world, a, sizeof a);
    solver_volume_update_spacing(v);
    double ijk[3] = {11.5, 11.5, 11.5}, ctr[4];
    solver_volume_to_world(v, ijk, ctr);
    ctr[3] = 8;
    size_t n = fill(v, ball, ctr, 5);
    assert_true(n > 500);
    solver_mesh *m = mesh_label(v, 5);
    assert_closed_surface(m, 1, 2);
    double vol = solver_mesh_volume(m);
    assert_true(vol > 0);
    assert_rel(vol, (double)n * voxel_volume(v), 0.03);
    assert_rel(vol, 4.0 / 3 * M_PI * 512, 0.08);
    /* Centroid of the vertices near the world centre of the ball. */
    double g[3] = {0, 0, 0};
    for (size_t i = 0; i < m->nv; i++)
        for (int k = 0; k < 3; k++)
            g[k] += m->v[3 * i + k] / (double)m->nv;
    for (int k = 0; k < 3; k++)
        assert_near(g[k], ctr[k], 1.0);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_one_voxel_gives_the_24_triangle_star(void **state)
{
    solver_volume *v = solver_volume_new(3, 3, 3);
    assert_non_null(v);
    double sp[3] = {2, 1, 1}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    v->data[solver_volume_index(v, 1, 1, 1)] = 4;
    solver_mesh *m = mesh_label(v, 4);
    /* Each of the 24 tetrahedra around the voxel centre cuts one corner triangle; 14 edges
     * leave the centre. The region is 24 corner tetrahedra of 1/48 voxel: half a voxel. */
    assert_int_equal(m->nt, 24);
    assert_int_equal(m->nv, 14);
    assert_closed_surface(m, 1, 2);
    assert_near(solver_mesh_volume(m), 0.5 * 2, 1e-12);
    solver_mesh_free(m);
    /* A voxel in a corner of the volume is closed by the padding. */
    memset(v->data, 0, 27 * sizeof *v->data);
    v->data[0] = 4;
    m = mesh_label(v, 4);
    assert_int_equal(m->nt, 24);
    assert_closed_surface(m, 1, 2);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_absent_label_is_missing_and_leaves_out_alone(void **state)
{
    size_t n;
    solver_volume *v = sphere_volume(10, 3, &n);
    solver_mesh *sentinel = (solver_mesh *)&n, *m = sentinel;
    solver_error e;
    assert_int_equal(solver_isosurface(v, 7, &m, &e), SOLVER_EMISSING);
    assert_ptr_equal(m, sentinel);
    assert_non_null(strstr(e.msg, "no voxel has label 7"));
    assert_int_equal(solver_isosurface_range(v, 2, 9, &m, &e), SOLVER_EMISSING);
    assert_non_null(strstr(e.msg, "[2, 9]"));
    memset(v->data, 0, 1000 * sizeof *v->data);
    assert_int_equal(solver_isosurface_outline(v, &m, &e), SOLVER_EMISSING);
    assert_ptr_equal(m, sentinel);
    assert_int_equal(solver_isosurface(NULL, 1, &m, NULL), SOLVER_EINVAL);
    solver_volume_free(v);
}

static void test_outline_fills_a_skin_shell_into_one_body_surface(void **state)
{
    /* A skin shell (label 3) around a gap of 0 around a bone (label 1). */
    solver_volume *v = solver_volume_new(30, 30, 30);
    assert_non_null(v);
    double sk[5] = {14.5, 14.5, 14.5, 10, 12}, bone[4] = {14.5, 14.5, 14.5, 5};
    fill(v, shell, sk, 3);
    fill(v, ball, bone, 1);
    solver_volume *full = solver_volume_like(v);
    assert_non_null(full);
    size_t nbody = fill(full, ball, (double[]){14.5, 14.5, 14.5, 12}, 1);
    solver_volume_free(full);
    solver_mesh *m = NULL;
    solver_error e;
    assert_int_equal(solver_isosurface_outline(v, &m, &e), SOLVER_OK);
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), (double)nbody, 0.03);
    solver_mesh_free(m);
    /* The plain union has the shell's inner and outer sheets and the bone. */
    assert_int_equal(solver_isosurface_range(v, 1, 3, &m, &e), SOLVER_OK);
    assert_closed_surface(m, 3, 6);
    assert_true(solver_mesh_volume(m) < 0.8 * (double)nbody);
    solver_mesh_free(m);
    solver_volume_free(v);
}

/* ---- topology of broken meshes ---- */

static solver_mesh *tetrahedron(double dx)
{
    solver_mesh *m = solver_mesh_new(4, 4);
    assert_non_null(m);
    const double p[4][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    for (int i = 0; i < 4; i++) {
        double q[3] = {p[i][0] + dx, p[i][1], p[i][2]};
        assert_true(solver_mesh_add_vertex(m, q) >= 0);
    }
    const uint32_t t[4][3] = {{0, 2, 1}, {0, 1, 3}, {0, 3, 2}, {1, 2, 3}};
    for (int i = 0; i < 4; i++)
        assert_true(solver_mesh_add_tri(m, t[i][0], t[i][1], t[i][2]) >= 0);
    return m;
}

static void test_topology_finds_holes_flips_and_pinches(void **state)
{
    solver_mesh *m = tetrahedron(0);
    assert_closed_surface(m, 1, 2);
    assert_near(solver_mesh_volume(m), 1.0 / 6, 1e-15);
    assert_near(solver_mesh_area(m), 1.5 + sqrt(3) / 2, 1e-12);
    /* A hole. */
    m->nt = 3;
    solver_mesh_topo t = topo(m);
    assert_false(t.closed);
    assert_int_equal(t.boundary_edges, 3);
    assert_true(t.manifold);
    assert_true(t.oriented);
    assert_int_equal(t.euler, 1);
    m->nt = 4;
    /* A flipped triangle: its three edges run the same way as their neighbours'. */
    uint32_t x = m->t[9];
    m->t[9] = m->t[10];
    m->t[10] = x;
    t = topo(m);
    assert_true(t.closed);
    assert_false(t.oriented);
    assert_int_equal(t.misoriented_edges, 3);
    assert_true(solver_mesh_volume(m) < 1.0 / 6);
    /* An index out of range. */
    m->t[0] = 4;
    assert_int_equal(solver_mesh_topology(m, &t), SOLVER_EINVAL);
    assert_int_equal(solver_mesh_smooth(m, 1, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_mesh_decimate(m, 1, NULL), SOLVER_EINVAL);
    solver_mesh_free(m);
    /* Two tetrahedra sharing one vertex: every edge is fine, the vertex is not. */
    m = tetrahedron(0);
    solver_mesh *b = tetrahedron(-1);
    /* b's vertex 1 is (0, 0, 0): reuse m's vertex 0. */
    for (int i = 0; i < 4; i++)
        if (i != 1)
            assert_true(solver_mesh_add_vertex(m, b->v + 3 * i) >= 0);
    const uint32_t map[4] = {4, 0, 5, 6};
    for (size_t i = 0; i < 4; i++)
        assert_true(solver_mesh_add_tri(m, map[b->t[3 * i]], map[b->t[3 * i + 1]],
                                        map[b->t[3 * i + 2]]) >= 0);
    t = topo(m);
    assert_true(t.closed);
    assert_true(t.oriented);
    assert_int_equal(t.nonmanifold_edges, 0);
    assert_false(t.manifold);
    assert_int_equal(t.components, 1);
    solver_mesh_free(b);
    solver_mesh_free(m);
}

/* ---- smoothing and decimation ---- */

static void test_taubin_smoothing_keeps_volume_and_rounds_the_sphere(void **state)
{
    size_t n;
    solver_volume *v = sphere_volume(28, 10, &n);
    solver_mesh *m = mesh_label(v, 1);
    double c[3] = {13.5, 13.5, 13.5};
    double vol0 = solver_mesh_volume(m), spread0 = radius_spread(m, c, 10);
    double area0 = solver_mesh_area(m), r0 = mean_radius(m, c);
    size_t nv = m->nv, nt = m->nt;
    solver_error e;
    assert_int_equal(solver_mesh_smooth(m, 10, &e), SOLVER_OK);
    assert_int_equal(m->nv, nv);
    assert_int_equal(m->nt, nt);
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), vol0, 0.03);
    /* The staircase flattens (less spread of the radius, less area) but the sphere does not
     * shrink: the mean radius stays. */
    double spread = radius_spread(m, c, 10);
    assert_true(spread < 0.8 * spread0);
    assert_true(solver_mesh_area(m) < 0.9 * area0);
    assert_rel(mean_radius(m, c), r0, 0.005);
    assert_int_equal(solver_mesh_smooth(m, -1, &e), SOLVER_EINVAL);
    assert_non_null(strstr(e.msg, "-1"));
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_decimation_to_a_fifth_keeps_a_closed_oriented_manifold(void **state)
{
    size_t n;
    solver_volume *v = sphere_volume(32, 12, &n);
    solver_mesh *m = mesh_label(v, 1);
    assert_int_equal(solver_mesh_smooth(m, 5, NULL), SOLVER_OK);
    double vol0 = solver_mesh_volume(m), c[3] = {15.5, 15.5, 15.5};
    size_t target = m->nt / 5;
    solver_error e;
    assert_int_equal(solver_mesh_decimate(m, target, &e), SOLVER_OK);
    assert_true(m->nt <= target);
    assert_true(m->nt >= target - 2);
    assert_int_equal(m->nv, m->nt / 2 + 2); /* closed genus 0: V = F / 2 + 2, no loose vertex */
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), vol0, 0.03);
    assert_true(radius_spread(m, c, 12) < 0.03);
    /* Below what a closed surface allows it stops at the last allowed collapse. */
    assert_int_equal(solver_mesh_decimate(m, 0, &e), SOLVER_OK);
    assert_true(m->nt >= 4);
    assert_closed_surface(m, 1, 2);
    assert_true(solver_mesh_volume(m) > 0);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_decimation_keeps_the_torus_hole_and_the_box_faces(void **state)
{
    solver_volume *v = solver_volume_new(34, 34, 16);
    assert_non_null(v);
    double prm[5] = {16.5, 16.5, 7.5, 10, 4};
    fill(v, torus, prm, 2);
    solver_mesh *m = mesh_label(v, 2);
    double vol0 = solver_mesh_volume(m);
    assert_int_equal(solver_mesh_decimate(m, m->nt / 5, NULL), SOLVER_OK);
    assert_closed_surface(m, 1, 0);
    assert_rel(solver_mesh_volume(m), vol0, 0.03);
    solver_mesh_free(m);
    solver_volume_free(v);

    v = solver_volume_new(26, 22, 18);
    assert_non_null(v);
    double b[6] = {3, 3, 3, 22, 18, 14};
    fill(v, box, b, 1);
    m = mesh_label(v, 1);
    vol0 = solver_mesh_volume(m);
    size_t nt0 = m->nt;
    assert_int_equal(solver_mesh_decimate(m, nt0 / 10, NULL), SOLVER_OK);
    assert_true(m->nt <= nt0 / 10);
    assert_closed_surface(m, 1, 2);
    /* Flat faces decimate without error: bounds and volume barely move. */
    assert_rel(solver_mesh_volume(m), vol0, 0.01);
    double lo[3], hi[3];
    solver_mesh_bounds(m, lo, hi);
    assert_near(lo[0], 2.5, 1e-6);
    assert_near(hi[1], 18.5, 1e-6);
    solver_mesh_free(m);
    solver_volume_free(v);
}

static void test_open_mesh_boundary_stays_put_under_smoothing_and_decimation(void **state)
{
    /* A flat-ish open grid patch: its border vertices never move. */
    solver_mesh *m = solver_mesh_new(0, 0);
    assert_non_null(m);
    const int g = 12;
    for (int j = 0; j <= g; j++)
        for (int i = 0; i <= g; i++) {
            double p[3] = {i, j, 0.05 * sin(i) * cos(j)};
            assert_true(solver_mesh_add_vertex(m, p) >= 0);
        }
    for (int j = 0; j < g; j++)
        for (int i = 0; i < g; i++) {
            uint32_t a = (uint32_t)(j * (g + 1) + i), b = a + 1, c = a + (uint32_t)g + 1, d = c + 1;
            assert_true(solver_mesh_add_tri(m, a, b, d) >= 0);
            assert_true(solver_mesh_add_tri(m, a, d, c) >= 0);
        }
    solver_mesh_topo t0 = topo(m);
    assert_int_equal(t0.boundary_edges, 4 * g);
    assert_int_equal(solver_mesh_smooth(m, 3, NULL), SOLVER_OK);
    assert_near(m->v[3 * g], g, 0); /* corner (g, 0) */
    assert_near(m->v[3 * g + 1], 0, 0);
    assert_int_equal(solver_mesh_decimate(m, 50, NULL), SOLVER_OK);
    solver_mesh_topo t = topo(m);
    assert_int_equal(t.boundary_edges, 4 * g);
    assert_true(t.manifold);
    assert_true(t.oriented);
    assert_true(m->nt < 2 * g * g);
    solver_mesh_free(m);
}

/* ---- speed ---- */

static void test_a_femur_sized_label_in_256x256x200_meshes_fast(void **state)
{
    solver_volume *v = solver_volume_new(256, 256, 200);
    assert_non_null(v);
    double sp[3] = {0.6, 0.6, 1.0}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    /* A shaft of radius 12 mm along z with a 25 mm condyle ball at the lower end. */
    size_t n = 0;
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++)
            for (size_t i = 0; i < v->nx; i++) {
                double x = 0.6 * (double)i - 77, y = 0.6 * (double)j - 77, z = (double)k;
                double zc = z - 40;
                int in =
                    (x * x + y * y <= 144 && z >= 40 && z <= 190) || x * x + y * y + zc * zc <= 625;
                if (in) {
                    v->data[solver_volume_index(v, i, j, k)] = 1;
                    n++;
                }
            }
    int64_t t0 = tu_mono_ns();
    solver_mesh *m = mesh_label(v, 1);
    double iso_s = (double)(tu_mono_ns() - t0) / 1e9;
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), (double)n * 0.36, 0.02);
    t0 = tu_mono_ns();
    assert_int_equal(solver_mesh_smooth(m, 10, NULL), SOLVER_OK);
    double smooth_s = (double)(tu_mono_ns() - t0) / 1e9;
    size_t nt = m->nt;
    t0 = tu_mono_ns();
    assert_int_equal(solver_mesh_decimate(m, nt / 10, NULL), SOLVER_OK);
    double deci_s = (double)(tu_mono_ns() - t0) / 1e9;
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m), (double)n * 0.36, 0.03);
    fprintf(stderr,
            "femur-sized label: %zu voxels -> %zu triangles in %.3f s; smooth x10 %.3f s; "
            "decimate to %zu in %.3f s\n",
            n, nt, iso_s, smooth_s, m->nt, deci_s);
    assert_true(iso_s < 2.0);
    solver_mesh_free(m);
    solver_volume_free(v);
}

/* A dense torus (R 70, r 25 voxels: over 500k triangles) decimated to a quarter stays one
 * closed oriented manifold of genus 1 with no loose vertex, keeps its volume, stays on the
 * torus and has no degenerate triangle. */
static void test_dense_torus_decimates_to_a_quarter_keeping_every_guarantee(void **state)
{
    solver_volume *v = solver_volume_new(196, 196, 56);
    assert_non_null(v);
    double prm[5] = {97.5, 97.5, 27.5, 70, 25};
    fill(v, torus, prm, 1);
    solver_mesh *m = mesh_label(v, 1);
    assert_true(m->nt >= 500000);
    assert_int_equal(solver_mesh_smooth(m, 5, NULL), SOLVER_OK);
    double vol0 = solver_mesh_volume(m);
    size_t nt0 = m->nt, target = nt0 / 4;
    solver_error e;
    int64_t t0 = tu_mono_ns();
    assert_int_equal(solver_mesh_decimate(m, target, &e), SOLVER_OK);
    double s = (double)(tu_mono_ns() - t0) / 1e9;
    fprintf(stderr, "dense torus: %zu -> %zu triangles in %.3f s\n", nt0, m->nt, s);
    assert_true(m->nt <= target);
    assert_true(m->nt >= target - 2);
    assert_int_equal(m->nv, m->nt / 2); /* genus 1: V = F / 2 */
    assert_closed_surface(m, 1, 0);
    assert_rel(solver_mesh_volume(m), vol0, 0.01);
    /* Every vertex within a voxel of the torus surface, every triangle of positive area. */
    double worst = 0;
    for (size_t i = 0; i < m->nv; i++) {
        const double *p = m->v + 3 * i;
        double q = hypot(p[0] - prm[0], p[1] - prm[1]) - prm[3];
        double d = fabs(hypot(q, p[2] - prm[2]) - prm[4]);
        worst = d > worst ? d : worst;
    }
    assert_true(worst < 1.0);
    for (size_t t = 0; t < m->nt; t++) {
        const double *a = m->v + 3 * m->t[3 * t], *b = m->v + 3 * m->t[3 * t + 1],
                     *c = m->v + 3 * m->t[3 * t + 2];
        double u[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        double w[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
        double n[3] = {u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2],
                       u[0] * w[1] - u[1] * w[0]};
        assert_true(n[0] * n[0] + n[1] * n[1] + n[2] * n[2] > 1e-12);
    }
    assert_true(s < 10.0);
    solver_mesh_free(m);
    solver_volume_free(v);
}

/* ---- allocation failures ---- */

/* Allocation 1, 2, ... fails in turn while armed (tests/alloc_fail.h). */
#include "tests/alloc_fail.h"

enum { OP_ISO, OP_OUTLINE, OP_TOPO, OP_SMOOTH, OP_DECIMATE, OP_LARGEST, OP_COMPACT };

/* Runs op on a copy of m (or on v) failing allocation 1, 2, ... until it succeeds: every failure
 * is SOLVER_ENOMEM, leaks nothing and leaves the mesh as it was. Returns the failures seen. */
static long chaos_op(int op, const solver_volume *v, const solver_mesh *m)
{
#ifdef CHAOS
    long n = 1;
    for (;; n++) {
        solver_mesh *c = solver_mesh_copy(m), *out = NULL;
        assert_non_null(c);
        solver_mesh_topo t;
        nalloc = 0;
        live = 0;
        fail_at = n;
        armed = 1;
        long rc = op == OP_ISO        ? solver_isosurface(v, 1, &out, NULL)
                  : op == OP_OUTLINE  ? solver_isosurface_outline(v, &out, NULL)
                  : op == OP_TOPO     ? solver_mesh_topology(c, &t)
                  : op == OP_SMOOTH   ? solver_mesh_smooth(c, 2, NULL)
                  : op == OP_DECIMATE ? solver_mesh_decimate(c, c->nt / 4, NULL)
                  : op == OP_LARGEST  ? solver_mesh_keep_largest(c)
                                      : solver_mesh_compact(c);
        solver_mesh_free(out);
        armed = 0;
        if (live != 0)
            fail_msg("op %d: failing allocation %ld leaked %ld block(s)", op, n, (long)live);
        if (rc >= 0) {
            solver_mesh_free(c);
            break;
        }
        assert_int_equal(rc, SOLVER_ENOMEM);
        assert_int_equal(c->nv, m->nv);
        assert_int_equal(c->nt, m->nt);
        assert_memory_equal(c->v, m->v, 3 * m->nv * sizeof *m->v);
        assert_memory_equal(c->t, m->t, 3 * m->nt * sizeof *m->t);
        solver_mesh_free(c);
        if (n > 10000)
            fail_msg("op %d: still failing after %ld allocations", op, n);
    }
    return n - 1;
#else
    (void)op;
    (void)v;
    (void)m;
    return 0;
#endif
}

static void test_every_allocation_failure_is_a_clean_enomem(void **state)
{
#ifndef CHAOS
    skip(); /* needs glibc's allocator and no sanitizer */
#endif
    solver_volume *v = solver_volume_new(30, 16, 16);
    assert_non_null(v);
    double a[4] = {8, 7.5, 7.5, 5}, b[4] = {22, 7.5, 7.5, 3};
    fill(v, ball, a, 1);
    fill(v, ball, b, 1);
    solver_mesh *m = mesh_label(v, 1);
    for (int op = OP_ISO; op <= OP_COMPACT; op++) {
        long failures = chaos_op(op, v, m);
        fprintf(stderr, "  op %d: %ld allocation failures, each a clean SOLVER_ENOMEM\n", op,
                failures);
        /* Everything allocates; compaction of a clean mesh needs one map. */
        assert_true(failures >= 1);
    }
    solver_mesh_free(m);
    solver_volume_free(v);
}

/* ---- bonecap mri mesh ---- */

/* A 1.5 x 1.5 x 2 mm label volume: femur_r (1) and tibia_r (2) balls inside a skin shell (3)
 * with a gap of 0 between, its sidecar, in a new temp folder. */
static void write_phantom(char *dir, size_t n[3], double *body_ml)
{
    strcpy(dir, "/tmp/bonecap-iso-XXXXXX");
    assert_non_null(mkdtemp(dir));
    solver_volume *v = solver_volume_new(40, 40, 36);
    assert_non_null(v);
    double sp[3] = {1.5, 1.5, 2}, org[3] = {-30, -30, -35};
    solver_volume_set_grid(v, sp, org);
    double fem[4] = {0, 0, 10, 9}, tib[4] = {0, 0, -12, 8}, sk[5] = {0, 0, 0, 24, 28};
    n[0] = fill(v, ball, fem, 1);
    n[1] = fill(v, ball, tib, 2);
    n[2] = fill(v, shell, sk, 3);
    solver_volume *full = solver_volume_like(v);
    assert_non_null(full);
    double body[4] = {0, 0, 0, 28};
    *body_ml = (double)fill(full, ball, body, 1) * 4.5 / 1000;
    solver_volume_free(full);
    char path[600], err[256];
    snprintf(path, sizeof path, "%s/labels.nii.gz", dir);
    if (cli_volume_write(path, v, CLI_NIFTI_UINT8, err, sizeof err) != 0)
        fail_msg("%s", err);
    solver_volume_free(v);
    snprintf(path, sizeof path, "%s/labels.json", dir);
    FILE *f = fopen(path, "w");
    assert_non_null(f);
    fprintf(f, "{\"source\":\"phantom\",\"labels\":[{\"value\":1,\"name\":\"femur_r\"},"
               "{\"value\":2,\"name\":\"tibia_r\"},{\"value\":3,\"name\":\"skin\"}]}\n");
    fclose(f);
}

static solver_mesh *read_mesh(const char *dir, const char *name)
{
    char path[700];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    solver_mesh *m = NULL;
    proto_error pe;
    if (cli_mesh_read(path, &m, &pe) != 0)
        fail_msg("%s: %s", path, pe.msg);
    return m;
}

static void test_mri_mesh_writes_closed_surfaces_per_label_and_the_body_outline(void **state)
{
    char dir[64], cmd[1024], out[128];
    size_t n[3];
    double body_ml;
    write_phantom(dir, n, &body_ml);
    snprintf(out, sizeof out, "%s/meshes", dir);
    snprintf(cmd, sizeof cmd,
             "%s mri mesh %s/labels.nii.gz -o %s --format stl --format obj --smooth 5 "
             "--decimate 0.5",
             bonecap, dir, out);
    int rc = tu_run(cmd, dir);
    if (rc != 0) {
        char *e = tu_slurp(dir, "err", NULL);
        print_error("%s\n", e);
        free(e);
    }
    assert_int_equal(rc, 0);
    tu_assert_file_has(dir, "out", "femur_r");
    tu_assert_file_has(dir, "err", "skin:");
    const char *names[3] = {"femur_r", "tibia_r", "skin"};
    for (int i = 0; i < 3; i++) {
        char file[80];
        snprintf(file, sizeof file, "%s.stl", names[i]);
        solver_mesh *m = read_mesh(out, file);
        assert_closed_surface(m, 1, 2);
        double ml = solver_mesh_volume(m) / 1000;
        if (i < 2)
            assert_rel(ml, (double)n[i] * 4.5 / 1000, 0.05);
        else
            assert_rel(ml, body_ml, 0.04); /* the shell filled: the whole body */
        /* OBJ holds the same surface (doubles, not floats). */
        snprintf(file, sizeof file, "%s.obj", names[i]);
        solver_mesh *o = read_mesh(out, file);
        assert_int_equal(o->nt, m->nt);
        assert_rel(solver_mesh_volume(o) / 1000, ml, 1e-5);
        solver_mesh_free(o);
        solver_mesh_free(m);
    }
    json_error_t je;
    char idx[200];
    snprintf(idx, sizeof idx, "%s/meshes.json", out);
    json_t *j = json_load_file(idx, 0, &je);
    assert_non_null(j);
    json_t *ms = json_object_get(j, "meshes");
    assert_int_equal(json_array_size(ms), 3);
    json_t *sk = json_array_get(ms, 2);
    assert_string_equal(json_string_value(json_object_get(sk, "name")), "skin");
    assert_true(json_is_true(json_object_get(sk, "closed")));
    assert_int_equal(json_integer_value(json_object_get(sk, "euler")), 2);
    json_decref(j);

    /* Only one label, by name, as PLY, decimated to a triangle budget. */
    snprintf(cmd, sizeof cmd,
             "%s mri mesh %s/labels.nii.gz -o %s/one --label tibia_r --format ply "
             "--max-triangles 300 --quiet",
             bonecap, dir, dir);
    assert_int_equal(tu_run(cmd, dir), 0);
    snprintf(out, sizeof out, "%s/one", dir);
    solver_mesh *m = read_mesh(out, "tibia_r.ply");
    assert_true(m->nt <= 300 && m->nt >= 290);
    assert_closed_surface(m, 1, 2);
    solver_mesh_free(m);
    char *err = tu_slurp(dir, "err", NULL);
    assert_int_equal(strlen(err), 0);
    free(err);
    assert_int_equal(tu_remove_tree(dir), 0);
}

static void test_mri_mesh_without_sidecar_names_values_and_rejects_misuse(void **state)
{
    char dir[64], cmd[1024], path[200];
    size_t n[3];
    double body_ml;
    write_phantom(dir, n, &body_ml);
    snprintf(path, sizeof path, "%s/labels.json", dir);
    assert_int_equal(remove(path), 0);
    snprintf(cmd, sizeof cmd, "%s mri mesh %s/labels.nii.gz -o %s/m --label 2", bonecap, dir, dir);
    assert_int_equal(tu_run(cmd, dir), 0);
    tu_assert_file_has(dir, "out", "label_2");
    snprintf(path, sizeof path, "%s/m", dir);
    solver_mesh *m = read_mesh(path, "label_2.stl");
    assert_rel(solver_mesh_volume(m) / 1000, (double)n[1] * 4.5 / 1000, 0.05);
    solver_mesh_free(m);

    struct {
        const char *args;
        int status;
        const char *msg;
    } bad[] = {
        {"--max-triangles 100 --decimate 0.5", 2, "not both"},
        {"--format vrml", 2, "expected stl, obj or ply"},
        {"--decimate 1.5", 2, "expected a fraction"},
        {"--label nosuch", 1, "--label nosuch: no such label"},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        snprintf(cmd, sizeof cmd, "%s mri mesh %s/labels.nii.gz -o %s/b %s", bonecap, dir, dir,
                 bad[i].args);
        assert_int_equal(tu_run(cmd, dir), bad[i].status);
        tu_assert_file_has(dir, "err", bad[i].msg);
    }
    /* A broken sidecar is an error naming the JSON path. */
    snprintf(path, sizeof path, "%s/labels.json", dir);
    FILE *f = fopen(path, "w");
    assert_non_null(f);
    fprintf(f, "{\"labels\":[{\"value\":1,\"name\":\"a\"},{\"value\":0,\"name\":\"b\"}]}");
    fclose(f);
    snprintf(cmd, sizeof cmd, "%s mri mesh %s/labels.nii.gz -o %s/b", bonecap, dir, dir);
    assert_int_equal(tu_run(cmd, dir), 1);
    tu_assert_file_has(dir, "err", "$.labels[1].value");
    assert_int_equal(tu_remove_tree(dir), 0);
}

/* ---- real data ---- */

static void test_real_ct_femur_mask_meshes_to_one_closed_surface(void **state)
{
    TD_REQUIRE();
    char p[512];
    solver_volume *v = NULL;
    char err[256];
    td_path(p, sizeof p, "mri/totalsegmentator/example_ct_seg_v1.nii.gz");
    if (cli_volume_read(p, &v, err, sizeof err) != 0)
        fail_msg("%s", err);
    /* TotalSegmentator "total" class 89 is femur_right (example_ct_seg_v1_labels.tsv: 3782
     * voxels of 3 mm). */
    size_t n = 0;
    for (size_t i = 0; i < v->nx * v->ny * v->nz; i++)
        n += v->data[i] == 89;
    assert_int_equal(n, 3782);
    solver_mesh *m = mesh_label(v, 89);
    solver_mesh_keep_largest(m);
    assert_closed_surface(m, 1, 2);
    double ml = solver_mesh_volume(m) / 1000;
    assert_rel(ml, 3782 * 27.0 / 1000, 0.03);
    assert_int_equal(solver_mesh_smooth(m, 10, NULL), SOLVER_OK);
    assert_int_equal(solver_mesh_decimate(m, m->nt / 5, NULL), SOLVER_OK);
    assert_closed_surface(m, 1, 2);
    assert_rel(solver_mesh_volume(m) / 1000, ml, 0.03);
    /* The scan holds the femoral head and neck (the box is 93 x 67 x 48 mm): bone-sized. */
    double lo[3], hi[3], most = 0;
    solver_mesh_bounds(m, lo, hi);
    for (int k = 0; k < 3; k++)
        most = hi[k] - lo[k] > most ? hi[k] - lo[k] : most;
    assert_true(most > 50 && most < 250);
    solver_mesh_free(m);
    solver_volume_free(v);
}

int main(int argc, char **argv)
{
    (void)argc;
    tu_find_binary(bonecap, sizeof bonecap, argv[0], "bonecap");
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_sphere_is_a_closed_outward_sphere_of_the_voxel_volume),
        cmocka_unit_test(test_box_has_flat_faces_half_a_voxel_out),
        cmocka_unit_test(test_torus_has_genus_one),
        cmocka_unit_test(test_two_blobs_are_two_components_and_keep_largest_keeps_the_big_one),
        cmocka_unit_test(test_anisotropic_voxels_keep_slice_thickness),
        cmocka_unit_test(test_mirrored_oblique_affine_stays_outward_and_in_world),
        cmocka_unit_test(test_one_voxel_gives_the_24_triangle_star),
        cmocka_unit_test(test_absent_label_is_missing_and_leaves_out_alone),
        cmocka_unit_test(test_outline_fills_a_skin_shell_into_one_body_surface),
        cmocka_unit_test(test_topology_finds_holes_flips_and_pinches),
        cmocka_unit_test(test_taubin_smoothing_keeps_volume_and_rounds_the_sphere),
        cmocka_unit_test(test_decimation_to_a_fifth_keeps_a_closed_oriented_manifold),
        cmocka_unit_test(test_decimation_keeps_the_torus_hole_and_the_box_faces),
        cmocka_unit_test(test_open_mesh_boundary_stays_put_under_smoothing_and_decimation),
        cmocka_unit_test(test_a_femur_sized_label_in_256x256x200_meshes_fast),
        cmocka_unit_test(test_dense_torus_decimates_to_a_quarter_keeping_every_guarantee),
        cmocka_unit_test(test_every_allocation_failure_is_a_clean_enomem),
        cmocka_unit_test(test_mri_mesh_writes_closed_surfaces_per_label_and_the_body_outline),
        cmocka_unit_test(test_mri_mesh_without_sidecar_names_values_and_rejects_misuse),
        cmocka_unit_test(test_real_ct_femur_mask_meshes_to_one_closed_surface),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
