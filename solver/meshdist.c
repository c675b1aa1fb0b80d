/* meshdist.c - closest points on a triangle surface (see meshdist.h).
 *
 * DESIGN: the index is a uniform grid in compressed-row form: cell_start
 * (ncells + 1 offsets) into cell_tri (triangle numbers). The grid has about
 * one cell per triangle, at most GRID_MAX cells along an axis. A query starts
 * at the cell holding p (clamped into the grid) and visits rings of cells at
 * Chebyshev distance k = 0, 1, 2, ...; every cell of ring k is at least
 * (k - 1) * hmin away from p, whether p is inside the grid or beyond a face
 * (hmin is the smallest cell side), so once the best distance found is at most
 * that bound no farther ring can improve it. Cells whose box is already
 * farther than the best are skipped without testing their triangles. A
 * triangle in several cells may be tested more than once; that costs a
 * little time and keeps queries free of per-query state, so the index is
 * shared read-only between threads. */
#include "solver/meshdist.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "solver/subject.h"
#include "solver/vecmath.h"

#define GRID_MAX 128

struct solver_mesh_index {
    const solver_mesh *m;
    double lo[3], h[3], inv_h[3], hmin;
    int dims[3];
    size_t *cell_start; /* ncells + 1 */
    uint32_t *cell_tri;
};

static size_t cell_id(const solver_mesh_index *ix, int i, int j, int k)
{
    return ((size_t)k * (size_t)ix->dims[1] + (size_t)j) * (size_t)ix->dims[0] + (size_t)i;
}

static int clampi(int v, int lo, int hi) { return v < lo ? lo : v > hi ? hi : v; }

static int cell_of(const solver_mesh_index *ix, int axis, double x)
{
    double c = floor((x - ix->lo[axis]) * ix->inv_h[axis]);
    if (!(c > 0))
        return 0;
    if (c >= ix->dims[axis] - 1)
        return ix->dims[axis] - 1;
    return (int)c;
}

static void tri_cells(const solver_mesh_index *ix, const uint32_t *t, int c0[3], int c1[3])
{
    const double *v = ix->m->v;
    for (int a = 0; a < 3; a++) {
        double lo = v[3 * t[0] + a], hi = lo;
        for (int k = 1; k < 3; k++) {
            double x = v[3 * t[k] + a];
            lo = x < lo ? x : lo;
            hi = x > hi ? x : hi;
        }
        c0[a] = cell_of(ix, a, lo);
        c1[a] = cell_of(ix, a, hi);
    }
}

static int check_mesh(const solver_mesh *m)
{
    if (!m || m->nt == 0 || m->nv == 0)
        return SOLVER_EINVAL;
    for (size_t i = 0; i < 3 * m->nv; i++)
        if (!isfinite(m->v[i]))
            return SOLVER_EINVAL;
    for (size_t i = 0; i < 3 * m->nt; i++)
        if (m->t[i] >= m->nv)
            return SOLVER_EINVAL;
    return SOLVER_OK;
}

/* Grid geometry: about one cell per triangle over the vertices' bounds. */
static void grid_layout(solver_mesh_index *ix)
{
    const solver_mesh *m = ix->m;
    double lo[3], hi[3], ext[3];
    solver_mesh_bounds(m, lo, hi);
    double diag = sqrt((hi[0] - lo[0]) * (hi[0] - lo[0]) + (hi[1] - lo[1]) * (hi[1] - lo[1]) +
                       (hi[2] - lo[2]) * (hi[2] - lo[2]));
    double floor_ext = 1e-6 * diag + 1e-9;
    for (int a = 0; a < 3; a++)
        ext[a] = hi[a] - lo[a] > floor_ext ? hi[a] - lo[a] : floor_ext;
    double cell = cbrt(ext[0] * ext[1] * ext[2] / (double)m->nt);
    for (int a = 0; a < 3; a++) {
        double d = ceil(ext[a] / cell);
        ix->dims[a] = d < 1 ? 1 : d > GRID_MAX ? GRID_MAX : (int)d;
        ix->h[a] = ext[a] / ix->dims[a];
        ix->inv_h[a] = 1.0 / ix->h[a];
        ix->lo[a] = lo[a];
    }
    ix->hmin = fmin(ix->h[0], fmin(ix->h[1], ix->h[2]));
}

int solver_mesh_index_new(const solver_mesh *m, solver_mesh_index **out)
{
    int rc = check_mesh(m);
    if (rc != SOLVER_OK)
        return rc;
    solver_mesh_index *ix = calloc(1, sizeof *ix);
    if (!ix)
        return SOLVER_ENOMEM;
    ix->m = m;
    grid_layout(ix);
    size_t ncells = (size_t)ix->dims[0] * (size_t)ix->dims[1] * (size_t)ix->dims[2];
    rc = SOLVER_ENOMEM;
    if (!(ix->cell_start = calloc(ncells + 1, sizeof *ix->cell_start)))
        goto fail;
    /* Pass 1 counts the triangles of each cell, pass 2 places them. */
    for (size_t t = 0; t < m->nt; t++) {
        int c0[3], c1[3];
        tri_cells(ix, m->t + 3 * t, c0, c1);
        for (int k = c0[2]; k <= c1[2]; k++)
            for (int j = c0[1]; j <= c1[1]; j++)
                for (int i = c0[0]; i <= c1[0]; i++)
                    ix->cell_start[cell_id(ix, i, j, k) + 1]++;
    }
    for (size_t c = 0; c < ncells; c++)
        ix->cell_start[c + 1] += ix->cell_start[c];
    size_t total = ix->cell_start[ncells];
    size_t *fill = malloc(ncells * sizeof *fill);
    if (!fill || !(ix->cell_tri = malloc(total * sizeof *ix->cell_tri))) {
        free(fill);
        goto fail;
    }
    memcpy(fill, ix->cell_start, ncells * sizeof *fill);
    for (size_t t = 0; t < m->nt; t++) {
        int c0[3], c1[3];
        tri_cells(ix, m->t + 3 * t, c0, c1);
        for (int k = c0[2]; k <= c1[2]; k++)
            for (int j = c0[1]; j <= c1[1]; j++)
                for (int i = c0[0]; i <= c1[0]; i++)
                    ix->cell_tri[fill[cell_id(ix, i, j, k)]++] = (uint32_t)t;
    }
    free(fill);
    *out = ix;
    return SOLVER_OK;
fail:
    solver_mesh_index_free(ix);
    return rc;
}

void solver_mesh_index_free(solver_mesh_index *ix)
{
    if (!ix)
        return;
    free(ix->cell_start);
    free(ix->cell_tri);
    free(ix);
}

/* Closest point to p on the segment a-b. */
static void closest_on_segment(const double p[3], const double a[3], const double b[3], double q[3])
{
    double ab[3], ap[3];
    vm_sub(ab, b, a);
    vm_sub(ap, p, a);
    double l2 = vm_dot(ab, ab), s = l2 > 0 ? vm_dot(ap, ab) / l2 : 0;
    s = s < 0 ? 0 : s > 1 ? 1 : s;
    vm_axpy(q, a, s, ab);
}

/* A triangle of (near) zero area: the closest of its three edges. */
static void closest_on_sliver(const double p[3], const double a[3], const double b[3],
                              const double c[3], double q[3])
{
    const double *e[3][2] = {{a, b}, {b, c}, {c, a}};
    double best = INFINITY;
    vm_copy(q, a);
    for (int k = 0; k < 3; k++) {
        double r[3], d[3];
        closest_on_segment(p, e[k][0], e[k][1], r);
        vm_sub(d, p, r);
        if (vm_dot(d, d) < best) {
            best = vm_dot(d, d);
            vm_copy(q, r);
        }
    }
}

/* Closest point to p on triangle abc, by the Voronoi region of p: a vertex,
 * an edge, or the face. The dot products d1..d6 are the projections of p
 * (relative to each vertex) on the two edge vectors from a. */
static void closest_on_tri(const double p[3], const double a[3], const double b[3],
                           const double c[3], double q[3])
{
    double ab[3], ac[3], ap[3], bp[3], cp[3], n[3];
    vm_sub(ab, b, a);
    vm_sub(ac, c, a);
    vm_cross(n, ab, ac);
    double scale = vm_dot(ab, ab) + vm_dot(ac, ac);
    if (!(vm_dot(n, n) > 1e-24 * scale * scale)) {
        closest_on_sliver(p, a, b, c, q);
        return;
    }
    vm_sub(ap, p, a);
    double d1 = vm_dot(ab, ap), d2 = vm_dot(ac, ap);
    if (d1 <= 0 && d2 <= 0) {
        vm_copy(q, a);
        return;
    }
    vm_sub(bp, p, b);
    double d3 = vm_dot(ab, bp), d4 = vm_dot(ac, bp);
    if (d3 >= 0 && d4 <= d3) {
        vm_copy(q, b);
        return;
    }
    double vc = d1 * d4 - d3 * d2;
    if (vc <= 0 && d1 >= 0 && d3 <= 0) {
        vm_axpy(q, a, d1 / (d1 - d3), ab);
        return;
    }
    vm_sub(cp, p, c);
    double d5 = vm_dot(ab, cp), d6 = vm_dot(ac, cp);
    if (d6 >= 0 && d5 <= d6) {
        vm_copy(q, c);
        return;
    }
    double vb = d5 * d2 - d1 * d6;
    if (vb <= 0 && d2 >= 0 && d6 <= 0) {
        vm_axpy(q, a, d2 / (d2 - d6), ac);
        return;
    }
    double va = d3 * d6 - d5 * d4;
    if (va <= 0 && d4 - d3 >= 0 && d5 - d6 >= 0) {
        double bc[3];
        vm_sub(bc, c, b);
        vm_axpy(q, b, (d4 - d3) / ((d4 - d3) + (d5 - d6)), bc);
        return;
    }
    double inv = 1.0 / (va + vb + vc);
    for (int k = 0; k < 3; k++)
        q[k] = a[k] + ab[k] * vb * inv + ac[k] * vc * inv;
}

/* Squared distance from p to the box of cell (i, j, k). */
static double cell_dist2(const solver_mesh_index *ix, const double p[3], const int c[3])
{
    double d2 = 0;
    for (int a = 0; a < 3; a++) {
        double lo = ix->lo[a] + c[a] * ix->h[a], hi = lo + ix->h[a];
        double d = p[a] < lo ? lo - p[a] : p[a] > hi ? p[a] - hi : 0;
        d2 += d * d;
    }
    return d2;
}

typedef struct query {
    const double *p;
    double best2, q[3];
    size_t tri;
} query;

static void visit_cell(const solver_mesh_index *ix, query *qs, int i, int j, int k)
{
    int c[3] = {i, j, k};
    if (cell_dist2(ix, qs->p, c) >= qs->best2)
        return;
    size_t id = cell_id(ix, i, j, k);
    const double *v = ix->m->v;
    for (size_t e = ix->cell_start[id]; e < ix->cell_start[id + 1]; e++) {
        const uint32_t *t = ix->m->t + 3 * (size_t)ix->cell_tri[e];
        double r[3], d[3];
        closest_on_tri(qs->p, v + 3 * t[0], v + 3 * t[1], v + 3 * t[2], r);
        vm_sub(d, qs->p, r);
        double d2 = vm_dot(d, d);
        if (d2 < qs->best2) {
            qs->best2 = d2;
            vm_copy(qs->q, r);
            qs->tri = ix->cell_tri[e];
        }
    }
}

/* Visits the cells at Chebyshev distance exactly r from c0 (inside the
 * grid). Returns 0 when the ring lies wholly outside the grid. */
static int visit_ring(const solver_mesh_index *ix, query *qs, const int c0[3], int r)
{
    int lo[3], hi[3], any = 0;
    for (int a = 0; a < 3; a++) {
        lo[a] = clampi(c0[a] - r, 0, ix->dims[a] - 1);
        hi[a] = clampi(c0[a] + r, 0, ix->dims[a] - 1);
        if (c0[a] - r >= 0 || c0[a] + r < ix->dims[a])
            any = 1;
    }
    if (!any)
        return 0;
    for (int k = lo[2]; k <= hi[2]; k++)
        for (int j = lo[1]; j <= hi[1]; j++) {
            int edge = abs(k - c0[2]) == r || abs(j - c0[1]) == r;
            if (edge) {
                for (int i = lo[0]; i <= hi[0]; i++)
                    visit_cell(ix, qs, i, j, k);
            } else {
                /* only the two ends of the row are on the ring */
                if (c0[0] - r >= 0)
                    visit_cell(ix, qs, c0[0] - r, j, k);
                if (r > 0 && c0[0] + r < ix->dims[0])
                    visit_cell(ix, qs, c0[0] + r, j, k);
            }
        }
    return 1;
}

double solver_mesh_closest(const solver_mesh_index *ix, const double p[3], double q[3], size_t *tri)
{
    query qs = {.p = p, .best2 = INFINITY, .tri = 0};
    int c0[3];
    for (int a = 0; a < 3; a++)
        c0[a] = cell_of(ix, a, p[a]);
    for (int r = 0;; r++) {
        double bound = (r - 1) * ix->hmin;
        if (r > 0 && bound > 0 && bound * bound >= qs.best2)
            break;
        if (!visit_ring(ix, &qs, c0, r))
            break;
    }
    if (q)
        vm_copy(q, qs.q);
    if (tri)
        *tri = qs.tri;
    return sqrt(qs.best2);
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

int solver_mesh_distance(const solver_mesh *from, const solver_mesh_index *to,
                         solver_dist_stats *out)
{
    if (!from || !to || from->nv == 0)
        return SOLVER_EINVAL;
    for (size_t i = 0; i < 3 * from->nv; i++)
        if (!isfinite(from->v[i]))
            return SOLVER_EINVAL;
    double *d = malloc(from->nv * sizeof *d);
    if (!d)
        return SOLVER_ENOMEM;
    double sum = 0, sum2 = 0;
    for (size_t i = 0; i < from->nv; i++) {
        d[i] = solver_mesh_closest(to, from->v + 3 * i, NULL, NULL);
        sum += d[i];
        sum2 += d[i] * d[i];
    }
    qsort(d, from->nv, sizeof *d, cmp_double);
    size_t n = from->nv, rank = (size_t)ceil(0.95 * (double)n);
    out->n = n;
    out->mean = sum / (double)n;
    out->rms = sqrt(sum2 / (double)n);
    out->p95 = d[(rank ? rank : 1) - 1];
    out->max = d[n - 1];
    free(d);
    return SOLVER_OK;
}
