/* twist.c - the forearm twist model: geometry, laws, registration, JSON.
 *
 * DESIGN. A bone's twist model is what it takes to pose the bone from four
 * markers without a rigid fit of its own markers: the pose in scan 0
 * expressed in that scan's forearm frame (loc_R, loc_p), two control points
 * on the bone's axis (bone-local), and three quadratic laws in theta. Live
 * (solver_twist_pose) the scan-0 bone is carried by the live forearm frame,
 * its control-point axis is moved onto the live control points (found on
 * the live marker lines at r(theta)) and it turns by phi(theta) about that
 * axis. Calibration measures phi the same way in reverse: after the frame
 * change and the axis shift, the rotation left between the model and the
 * registered bone is split into a twist about the axis (phi) and a swing
 * (the model's error, reported), so the laws reproduce the registered scans.
 *
 * Registration is symmetric point-to-plane ICP over the bone's whole
 * surface (both ends: the radial head, the styloid and the ridges carry the
 * roll of a nearly round shaft), normals by PCA of each surface's own
 * neighbours, closest points from uniform grids, started every 15 degrees
 * about the forearm axis; the start with the best capped closest-point
 * score wins, after a final untrimmed refinement. Point-to-point ICP with
 * trimming drifted in roll by up to 5 degrees (radius) and 11 (ulna) on the
 * MRI phantom; this stays within 0.6.
 */
#include "twist.h"
#include "solve.h"
#include "vecmath.h"

#include <jansson.h>
#include <lapacke.h>

#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#define DEG (M_PI / 180.0)
/* Lengths below this (mm) give no direction. */
#define TWIST_MIN_SPAN 1e-6
/* Control points closer than this (mm) give no axis. */
#define TWIST_MIN_AXIS 1.0
/* Largest grid the closest-point search builds (cells). */
#define TWIST_MAX_CELLS (1u << 23)

/* ---- geometry ---- */

int solver_twist_frame(const double mk[4][3], double F[9], double o[3])
{
    double mw[3], me[3], z[3], e[3], x[3], y[3];
    vm_mid(mw, mk[SOLVER_TWIST_WA], mk[SOLVER_TWIST_WB]);
    vm_mid(me, mk[SOLVER_TWIST_EA], mk[SOLVER_TWIST_EB]);
    vm_sub(z, me, mw); /* proximal, as a bone's local y */
    if (!vm_isfinite3(z) || vm_normalize(z) < TWIST_MIN_SPAN)
        return SOLVER_ESINGULAR;
    vm_sub(e, mk[SOLVER_TWIST_EA], mk[SOLVER_TWIST_EB]);
    double len = vm_norm(e);
    vm_axpy(x, e, -vm_dot(e, z), z);
    if (!(vm_norm(x) > 1e-3 * len) || vm_normalize(x) < TWIST_MIN_SPAN)
        return SOLVER_ESINGULAR;
    vm_cross(y, z, x);
    vm_mat_from_axes(F, x, y, z);
    vm_copy(o, me);
    return SOLVER_OK;
}

int solver_twist_theta(const double mk[4][3], double *theta_deg)
{
    double F[9], o[3], w[3], wl[3];
    if (solver_twist_frame(mk, F, o) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    vm_sub(w, mk[SOLVER_TWIST_WA], mk[SOLVER_TWIST_WB]);
    vm_mat_tmulv(wl, F, w);
    double h = hypot(wl[0], wl[1]);
    if (!(h > 1e-3 * vm_norm(w)))
        return SOLVER_ESINGULAR;
    *theta_deg = atan2(wl[1], wl[0]) / DEG;
    return SOLVER_OK;
}

double solver_twist_unwrap(double a, double ref) { return a + 360.0 * round((ref - a) / 360.0); }

int solver_twist_cross(const double a[3], const double b[3], const double p[3], const double d[3],
                       double *r, double c[3])
{
    double m[3], u[3], w0[3];
    vm_mid(m, a, b);
    vm_sub(u, a, b);
    double half = 0.5 * vm_normalize(u);
    if (!(half > TWIST_MIN_SPAN))
        return SOLVER_ESINGULAR;
    /* Closest points of m + s u and p + t d: s = (b e - c d') / (a c - b^2)
     * with the usual dot products (u, d unit). */
    vm_sub(w0, m, p);
    double bb = vm_dot(u, d), dd = vm_dot(u, w0), ee = vm_dot(d, w0);
    double den = 1.0 - bb * bb;
    if (!(den > 1e-9))
        return SOLVER_ESINGULAR;
    double s = (bb * ee - dd) / den;
    *r = s / half;
    vm_axpy(c, m, s, u);
    return SOLVER_OK;
}

/* Solves the 3x3 system A x = b (row-major, destroyed) by Gaussian
 * elimination with partial pivoting. Returns false when singular. */
static bool solve3(double A[9], double b[3], double x[3])
{
    for (int c = 0; c < 3; c++) {
        int piv = c;
        for (int r = c + 1; r < 3; r++)
            if (fabs(A[r * 3 + c]) > fabs(A[piv * 3 + c]))
                piv = r;
        if (!(fabs(A[piv * 3 + c]) > 1e-12))
            return false;
        if (piv != c) {
            for (int k = 0; k < 3; k++) {
                double tmp = A[c * 3 + k];
                A[c * 3 + k] = A[piv * 3 + k];
                A[piv * 3 + k] = tmp;
            }
            double tmp = b[c];
            b[c] = b[piv];
            b[piv] = tmp;
        }
        for (int r = c + 1; r < 3; r++) {
            double f = A[r * 3 + c] / A[c * 3 + c];
            for (int k = c; k < 3; k++)
                A[r * 3 + k] -= f * A[c * 3 + k];
            b[r] -= f * b[c];
        }
    }
    for (int r = 2; r >= 0; r--) {
        double s = b[r];
        for (int k = r + 1; k < 3; k++)
            s -= A[r * 3 + k] * x[k];
        x[r] = s / A[r * 3 + r];
    }
    return true;
}

int solver_twist_quad_fit(const double *x, const double *y, size_t n, double c[3])
{
    if (!x || !y || !c || n < 3)
        return SOLVER_EINVAL;
    double sc = 0;
    for (size_t i = 0; i < n; i++) {
        if (!isfinite(x[i]) || !isfinite(y[i]))
            return SOLVER_EINVAL;
        if (fabs(x[i]) > sc)
            sc = fabs(x[i]);
    }
    /* Three distinct abscissae, at least. */
    size_t distinct = 0;
    for (size_t i = 0; i < n && distinct < 3; i++) {
        bool seen = false;
        for (size_t j = 0; j < i; j++)
            if (fabs(x[i] - x[j]) <= 1e-9 * (sc > 1 ? sc : 1))
                seen = true;
        distinct += !seen;
    }
    if (distinct < 3)
        return SOLVER_ESINGULAR;
    if (sc == 0)
        sc = 1;
    /* Normal equations in u = x / sc (well scaled), basis u^2, u, 1. */
    double A[9] = {0}, b[3] = {0}, u[3];
    for (size_t i = 0; i < n; i++) {
        double t = x[i] / sc, f[3] = {t * t, t, 1};
        for (int r = 0; r < 3; r++) {
            for (int k = 0; k < 3; k++)
                A[r * 3 + k] += f[r] * f[k];
            b[r] += f[r] * y[i];
        }
    }
    if (!solve3(A, b, u))
        return SOLVER_ESINGULAR;
    c[0] = u[0] / (sc * sc);
    c[1] = u[1] / sc;
    c[2] = u[2];
    return SOLVER_OK;
}

/* Signed angle (degrees) of rotation D about unit axis a (its twist in the
 * swing-twist split), and the angle of the remaining swing. */
static double twist_about(const double D[9], const double a[3], double *swing_deg)
{
    double q[4];
    vm_mat_to_quat(q, D);
    double tw = 2 * atan2(q[0] * a[0] + q[1] * a[1] + q[2] * a[2], q[3]);
    if (swing_deg) {
        double qt[4], qc[4], qs[4];
        vm_quat_axis_angle(qt, a, tw);
        vm_quat_conj(qc, qt);
        vm_quat_mul(qs, q, qc);
        double id[4] = {0, 0, 0, 1};
        *swing_deg = vm_quat_angle_between(qs, id) / DEG;
    }
    return tw / DEG;
}

/* Angle (degrees) between rotations A and B. */
static double rot_angle(const double A[9], const double B[9])
{
    double D[9];
    vm_mat_tmul(D, A, B);
    double c = 0.5 * (D[0] + D[4] + D[8] - 1);
    c = c > 1 ? 1 : c < -1 ? -1 : c;
    return acos(c) / DEG;
}

/* ---- the model ---- */

int solver_twist_model_prepare(solver_twist_model *m)
{
    double F0[9], o0[3], R0[9], q[4], d[3];
    if (solver_twist_frame((const double(*)[3])m->rest_mk, F0, o0) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    vm_sub(d, m->ctrl_w, m->ctrl_e);
    if (!(vm_norm(d) >= TWIST_MIN_AXIS))
        return SOLVER_ESINGULAR;
    memcpy(q, m->rest_q, sizeof q);
    vm_quat_canon(q);
    vm_quat_to_mat(R0, q);
    vm_mat_tmul(m->loc_R, F0, R0);
    vm_sub(d, m->rest_p, o0);
    vm_mat_tmulv(m->loc_p, F0, d);
    return SOLVER_OK;
}

/* The scan-0 bone carried by frame (F, o), then moved so that its control
 * axis runs from ce to cw (the elbow control point lands on ce). a gets the
 * unit axis. */
static void place_shift(const solver_twist_model *m, const double F[9], const double o[3],
                        const double ce[3], const double cw[3], double R2[9], double p2[3],
                        double a[3])
{
    double R1[9], p1[3], ce1[3], cw1[3], d1[3], A[9], v[3];
    vm_mat_mul(R1, F, m->loc_R);
    vm_mat_mulv(p1, F, m->loc_p);
    vm_add(p1, p1, o);
    vm_mat_mulv(ce1, R1, m->ctrl_e);
    vm_add(ce1, ce1, p1);
    vm_mat_mulv(cw1, R1, m->ctrl_w);
    vm_add(cw1, cw1, p1);
    vm_sub(d1, ce1, cw1);
    vm_normalize(d1);
    vm_sub(a, ce, cw);
    vm_normalize(a);
    vm_mat_align(A, d1, a);
    vm_mat_mul(R2, A, R1);
    vm_sub(v, p1, ce1);
    vm_mat_mulv(p2, A, v);
    vm_add(p2, p2, ce);
}

/* Point at coordinate r on the line a-b (midpoint 0, a at +1). */
static void line_point(const double a[3], const double b[3], double r, double out[3])
{
    double m[3], h[3];
    vm_mid(m, a, b);
    vm_sub(h, a, b);
    vm_axpy(out, m, 0.5 * r, h);
}

/* The control point of a marker line a-b: the point at r on the line moved
 * by d along unit(a - b) x axis. */
static void control_point(const double a[3], const double b[3], double r, double d,
                          const double axis[3], double out[3])
{
    double u[3], n[3];
    line_point(a, b, r, out);
    vm_sub(u, a, b);
    vm_cross(n, u, axis);
    if (vm_normalize(n) > TWIST_MIN_SPAN)
        vm_axpy(out, out, d, n);
}

int solver_twist_pose(const solver_twist_model *m, const double mk[4][3], double R[9], double p[3],
                      double *theta_deg)
{
    double F[9], o[3], th;
    if (!m || !mk || !R || !p)
        return SOLVER_EINVAL;
    if (solver_twist_theta(mk, &th) != SOLVER_OK || solver_twist_frame(mk, F, o) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    th = solver_twist_unwrap(th, 0.5 * (m->theta_lo + m->theta_hi));
    double phi = solver_twist_quad(m->phi, th);
    double cw[3], ce[3], ax[3];
    double rw = solver_twist_quad(m->r_wrist, th), re = solver_twist_quad(m->r_elbow, th);
    double dw = solver_twist_quad(m->d_wrist, th), de = solver_twist_quad(m->d_elbow, th);
    line_point(mk[SOLVER_TWIST_WA], mk[SOLVER_TWIST_WB], rw, cw);
    line_point(mk[SOLVER_TWIST_EA], mk[SOLVER_TWIST_EB], re, ce);
    /* The offsets depend on the axis they make: two fixed-point steps from
     * the axis through the line points (the offsets are a few mm against
     * a forearm's length, so the second step changes little). */
    for (int it = 0; it < 2; it++) {
        vm_sub(ax, ce, cw);
        if (!(vm_normalize(ax) >= TWIST_MIN_AXIS))
            return SOLVER_ESINGULAR;
        control_point(mk[SOLVER_TWIST_WA], mk[SOLVER_TWIST_WB], rw, dw, ax, cw);
        control_point(mk[SOLVER_TWIST_EA], mk[SOLVER_TWIST_EB], re, de, ax, ce);
    }
    if (!(vm_dist(cw, ce) >= TWIST_MIN_AXIS))
        return SOLVER_ESINGULAR;
    /* The bone slides along its axis as the axis tilts. */
    double sl = solver_twist_quad(m->slide, th);
    vm_sub(ax, ce, cw);
    vm_normalize(ax);
    vm_axpy(cw, cw, sl, ax);
    vm_axpy(ce, ce, sl, ax);
    double R2[9], p2[3], a[3], q[4], Q[9], v[3];
    place_shift(m, F, o, ce, cw, R2, p2, a);
    vm_quat_axis_angle(q, a, phi * DEG);
    vm_quat_to_mat(Q, q);
    vm_mat_mul(R, Q, R2);
    vm_sub(v, p2, ce);
    vm_mat_mulv(p, Q, v);
    vm_add(p, p, ce);
    if (theta_deg)
        *theta_deg = th;
    return SOLVER_OK;
}

/* ---- closest points: a uniform grid ---- */

typedef struct nn_grid {
    double lo[3], h;
    long n[3];
    size_t *start; /* ncell + 1 */
    size_t *idx;
    const double *pts;
} nn_grid;

static void grid_fini(nn_grid *g)
{
    free(g->start);
    free(g->idx);
    g->start = g->idx = NULL;
}

static long cell_of(const nn_grid *g, const double q[3], int k)
{
    double f = floor((q[k] - g->lo[k]) / g->h);
    if (!(f >= 0))
        return 0;
    if (f >= (double)g->n[k])
        return g->n[k] - 1;
    return (long)f;
}

static size_t cell_index(const nn_grid *g, long i, long j, long k)
{
    return ((size_t)k * (size_t)g->n[1] + (size_t)j) * (size_t)g->n[0] + (size_t)i;
}

static int grid_build(nn_grid *g, const double *pts, size_t n, double h)
{
    memset(g, 0, sizeof *g);
    double hi[3];
    vm_copy(g->lo, pts);
    vm_copy(hi, pts);
    for (size_t i = 1; i < n; i++)
        for (int k = 0; k < 3; k++) {
            double v = pts[3 * i + k];
            g->lo[k] = v < g->lo[k] ? v : g->lo[k];
            hi[k] = v > hi[k] ? v : hi[k];
        }
    for (;;) {
        double cells = 1;
        for (int k = 0; k < 3; k++) {
            g->n[k] = (long)floor((hi[k] - g->lo[k]) / h) + 1;
            cells *= (double)g->n[k];
        }
        if (cells <= TWIST_MAX_CELLS)
            break;
        h *= 2;
    }
    g->h = h;
    g->pts = pts;
    size_t nc = (size_t)g->n[0] * (size_t)g->n[1] * (size_t)g->n[2];
    g->start = calloc(nc + 1, sizeof *g->start);
    g->idx = malloc(n * sizeof *g->idx);
    if (!g->start || !g->idx) {
        grid_fini(g);
        return SOLVER_ENOMEM;
    }
    for (size_t i = 0; i < n; i++) {
        const double *q = pts + 3 * i;
        g->start[cell_index(g, cell_of(g, q, 0), cell_of(g, q, 1), cell_of(g, q, 2)) + 1]++;
    }
    for (size_t c = 0; c < nc; c++)
        g->start[c + 1] += g->start[c];
    for (size_t i = 0; i < n; i++) {
        const double *q = pts + 3 * i;
        size_t c = cell_index(g, cell_of(g, q, 0), cell_of(g, q, 1), cell_of(g, q, 2));
        /* start[c] is advanced as the cell fills, then restored below. */
        g->idx[g->start[c]++] = i;
    }
    for (size_t c = nc; c > 0; c--)
        g->start[c] = g->start[c - 1];
    g->start[0] = 0;
    return SOLVER_OK;
}

/* Squared distance to the nearest grid point within maxd (its index in
 * *best), or INFINITY. */
static double grid_nearest(const nn_grid *g, const double q[3], double maxd, size_t *best)
{
    long c[3] = {cell_of(g, q, 0), cell_of(g, q, 1), cell_of(g, q, 2)};
    double bd = maxd * maxd;
    bool found = false;
    long rmax = (long)ceil(maxd / g->h) + 1;
    for (long r = 0; r <= rmax; r++) {
        for (long k = c[2] - r; k <= c[2] + r; k++) {
            if (k < 0 || k >= g->n[2])
                continue;
            for (long j = c[1] - r; j <= c[1] + r; j++) {
                if (j < 0 || j >= g->n[1])
                    continue;
                bool face = labs(k - c[2]) == r || labs(j - c[1]) == r;
                for (long i = c[0] - r; i <= c[0] + r; i += (face || r == 0) ? 1 : 2 * r) {
                    if (i < 0 || i >= g->n[0])
                        continue;
                    size_t ci = cell_index(g, i, j, k);
                    for (size_t e = g->start[ci]; e < g->start[ci + 1]; e++) {
                        const double *p = g->pts + 3 * g->idx[e];
                        double d[3];
                        vm_sub(d, p, q);
                        double d2 = vm_dot(d, d);
                        if (d2 <= bd) {
                            bd = d2;
                            *best = g->idx[e];
                            found = true;
                        }
                    }
                }
            }
        }
        /* Every cell beyond shell r is at least r * h away. */
        if (found && bd <= (double)(r * r) * g->h * g->h)
            break;
    }
    return found ? bd : INFINITY;
}

/* ---- ICP ---- */

void solver_twist_opts_init(solver_twist_opts *o)
{
    o->icp_iter = 60;
    o->max_src = 4000;
    o->max_pair_mm = 30;
    o->cell_mm = 3;
}

/* One ICP point set: the points, their unit normals (sign arbitrary; zero
 * where too few neighbours give none), an evenly spaced subset used as
 * queries, and a closest-point grid over all of them. */
typedef struct icp_set {
    const double *pts;
    size_t n;
    double *nrm;
    size_t *sub, nsub;
    nn_grid g;
} icp_set;

/* A registration of src onto dst: both sets, and src's centroid. */
typedef struct icp_ctx {
    icp_set s, d;
    double cs[3];
} icp_ctx;

/* Normals closer than this cosine are not paired (60 degrees). */
#define TWIST_NORMAL_COS 0.5
/* Neighbours a normal is estimated from, at least. */
#define TWIST_NORMAL_MIN 8
/* Closest-point distance beyond which a point counts as unmatched in the
 * score that ranks starts (mm). */
#define TWIST_SCORE_CAP 5.0

/* Mean m and scatter C of the grid points within r of q; their count. */
static size_t grid_moments(const nn_grid *g, const double q[3], double r, double m[3], double C[9])
{
    long c[3] = {cell_of(g, q, 0), cell_of(g, q, 1), cell_of(g, q, 2)};
    long w = (long)ceil(r / g->h);
    size_t cnt = 0;
    double r2 = r * r;
    vm_set(m, 0, 0, 0);
    memset(C, 0, 9 * sizeof *C);
    for (long k = c[2] - w; k <= c[2] + w; k++)
        for (long j = c[1] - w; j <= c[1] + w; j++)
            for (long i = c[0] - w; i <= c[0] + w; i++) {
                if (i < 0 || j < 0 || k < 0 || i >= g->n[0] || j >= g->n[1] || k >= g->n[2])
                    continue;
                size_t ci = cell_index(g, i, j, k);
                for (size_t e = g->start[ci]; e < g->start[ci + 1]; e++) {
                    const double *p = g->pts + 3 * g->idx[e];
                    double d[3];
                    vm_sub(d, p, q);
                    if (vm_dot(d, d) > r2)
                        continue;
                    /* Moments about q (shifted below): well conditioned. */
                    vm_add(m, m, d);
                    for (int a = 0; a < 3; a++)
                        for (int b = 0; b < 3; b++)
                            C[a * 3 + b] += d[a] * d[b];
                    cnt++;
                }
            }
    if (cnt) {
        vm_scale(m, m, 1.0 / (double)cnt);
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++)
                C[a * 3 + b] -= (double)cnt * m[a] * m[b];
    }
    return cnt;
}

/* The normal at point i of the set: the least principal direction of its
 * neighbours within r (widened until there are enough), or zero. */
static void point_normal(const icp_set *s, size_t i, double r, double n[3])
{
    double m[3], C[9], w[3];
    vm_set(n, 0, 0, 0);
    size_t cnt = 0;
    for (int tries = 0; tries < 4; tries++, r *= 1.6)
        if ((cnt = grid_moments(&s->g, s->pts + 3 * i, r, m, C)) >= TWIST_NORMAL_MIN)
            break;
    if (cnt < 3)
        return;
    if (LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', 3, C, 3, w) != 0 || !(w[1] > 0))
        return;
    vm_set(n, C[0], C[3], C[6]); /* eigenvalues ascend: column 0 is the least */
    if (!(vm_normalize(n) > 0.5))
        vm_set(n, 0, 0, 0);
}

static void icp_set_fini(icp_set *s)
{
    grid_fini(&s->g);
    free(s->nrm);
    free(s->sub);
    s->nrm = NULL;
    s->sub = NULL;
}

static int icp_set_init(icp_set *s, const double *pts, size_t n, size_t max_sub, double cell)
{
    memset(s, 0, sizeof *s);
    s->pts = pts;
    s->n = n;
    size_t stride = max_sub && n > max_sub ? (n + max_sub - 1) / max_sub : 1;
    s->nsub = (n + stride - 1) / stride;
    s->nrm = malloc(3 * n * sizeof *s->nrm);
    s->sub = malloc(s->nsub * sizeof *s->sub);
    int rc = SOLVER_ENOMEM;
    if (!s->nrm || !s->sub || (rc = grid_build(&s->g, pts, n, cell)) != SOLVER_OK) {
        icp_set_fini(s);
        return rc;
    }
    for (size_t i = 0, k = 0; i < n; i += stride, k++)
        s->sub[k] = i;
    for (size_t i = 0; i < n; i++)
        point_normal(s, i, cell, s->nrm + 3 * i);
    return SOLVER_OK;
}

static void icp_ctx_fini(icp_ctx *x)
{
    icp_set_fini(&x->s);
    icp_set_fini(&x->d);
}

static int icp_ctx_init(icp_ctx *x, const double *src, size_t ns, const double *dst, size_t nd,
                        const solver_twist_opts *o)
{
    memset(x, 0, sizeof *x);
    int rc = icp_set_init(&x->s, src, ns, o->max_src, o->cell_mm);
    if (rc == SOLVER_OK)
        rc = icp_set_init(&x->d, dst, nd, o->max_src, o->cell_mm);
    if (rc != SOLVER_OK) {
        icp_ctx_fini(x);
        return rc;
    }
    vm_set(x->cs, 0, 0, 0);
    for (size_t i = 0; i < ns; i++)
        vm_add(x->cs, x->cs, src + 3 * i);
    vm_scale(x->cs, x->cs, 1.0 / (double)ns);
    return SOLVER_OK;
}

/* Normal equations of the point-to-plane residuals, linearised in a small
 * rotation w about c and a translation dt: r' = r + w . ((y - c) x n) + dt . n. */
typedef struct icp_acc {
    double H[36], g[6], d2, d2f;
    size_t n, nf; /* pairs, of them src -> dst (first) */
} icp_acc;

static void acc_pair(icp_acc *a, const double y[3], const double q[3], const double n[3],
                     const double c[3])
{
    double v[3], yc[3], J[6];
    vm_sub(v, y, q);
    double r = vm_dot(v, n);
    vm_sub(yc, y, c);
    vm_cross(J, yc, n);
    vm_copy(J + 3, n);
    for (int i = 0; i < 6; i++) {
        for (int k = 0; k < 6; k++)
            a->H[i * 6 + k] += J[i] * J[k];
        a->g[i] += J[i] * r;
    }
    a->d2 += vm_dot(v, v);
    a->n++;
}

/* Pairs both ways under (R, t): each query of src (moved) with its closest
 * dst point, each query of dst with its closest moved src point, within
 * thr and with normals within 60 degrees; every stride-th query. With acc
 * NULL only the score: the RMS of the closest distances capped at
 * TWIST_SCORE_CAP, unmatched queries counting as the cap. */
static double icp_pairs(const icp_ctx *x, const double R[9], const double t[3], double thr,
                        size_t stride, const double c[3], icp_acc *acc)
{
    double cap2 = TWIST_SCORE_CAP * TWIST_SCORE_CAP, sum = 0;
    size_t cnt = 0;
    for (int dir = 0; dir < 2; dir++) {
        const icp_set *qs = dir ? &x->d : &x->s, *ts = dir ? &x->s : &x->d;
        for (size_t k = 0; k < qs->nsub; k += stride) {
            size_t i = qs->sub[k], j = 0;
            double y[3], q[3], v[3];
            if (dir) {
                vm_sub(v, qs->pts + 3 * i, t);
                vm_mat_tmulv(q, R, v); /* the dst point in src's frame */
            } else {
                vm_mat_mulv(y, R, qs->pts + 3 * i);
                vm_add(q, y, t);
            }
            double d2 = grid_nearest(&ts->g, q, acc ? thr : TWIST_SCORE_CAP, &j);
            cnt++;
            if (!acc) {
                sum += d2 < cap2 ? d2 : cap2;
                continue;
            }
            if (!isfinite(d2))
                continue;
            size_t is = dir ? j : i, id = dir ? i : j;
            double ns[3], ys[3];
            vm_mat_mulv(ns, R, x->s.nrm + 3 * is);
            const double *nd = x->d.nrm + 3 * id;
            if (fabs(vm_dot(ns, nd)) < TWIST_NORMAL_COS)
                continue;
            vm_mat_mulv(ys, R, x->s.pts + 3 * is);
            vm_add(ys, ys, t);
            /* Forward the plane is dst's, backward the moved src's. */
            acc_pair(acc, ys, x->d.pts + 3 * id, dir ? ns : nd, c);
            if (!dir) {
                acc->nf = acc->n;
                acc->d2f = acc->d2;
            }
        }
    }
    return cnt ? sqrt(sum / (double)cnt) : INFINITY;
}

/* Solves the 6x6 symmetric positive system H x = b (destroyed) by
 * Cholesky. Returns false when not positive definite. */
static bool chol6(double H[36], double b[6], double x[6])
{
    for (int j = 0; j < 6; j++) {
        double s = H[j * 6 + j];
        for (int k = 0; k < j; k++)
            s -= H[j * 6 + k] * H[j * 6 + k];
        if (!(s > 0))
            return false;
        H[j * 6 + j] = sqrt(s);
        for (int i = j + 1; i < 6; i++) {
            double v = H[i * 6 + j];
            for (int k = 0; k < j; k++)
                v -= H[i * 6 + k] * H[j * 6 + k];
            H[i * 6 + j] = v / H[j * 6 + j];
        }
    }
    for (int i = 0; i < 6; i++) {
        double s = b[i];
        for (int k = 0; k < i; k++)
            s -= H[i * 6 + k] * x[k];
        x[i] = s / H[i * 6 + i];
    }
    for (int i = 5; i >= 0; i--) {
        double s = x[i];
        for (int k = i + 1; k < 6; k++)
            s -= H[k * 6 + i] * x[k];
        x[i] = s / H[i * 6 + i];
    }
    return true;
}

/* One Gauss-Newton step of symmetric point-to-plane ICP from (R, t).
 * *rms gets the RMS point distance of its pairs, *np their count, *move the
 * step's size (rotation rad + translation mm). */
static int icp_step(const icp_ctx *x, double R[9], double t[3], double thr, size_t stride,
                    double *rms, size_t *np, double *move)
{
    icp_acc a;
    memset(&a, 0, sizeof a);
    double c[3];
    vm_mat_mulv(c, R, x->cs);
    vm_add(c, c, t);
    icp_pairs(x, R, t, thr, stride, c, &a);
    if (a.n < 6)
        return SOLVER_ESINGULAR;
    /* A little damping: a shaft leaves its own roll and slide weakly fixed,
     * and these steps then stay small instead of undefined. */
    double tr = 0;
    for (int i = 0; i < 6; i++)
        tr += a.H[i * 7];
    for (int i = 0; i < 6; i++)
        a.H[i * 7] += 1e-6 * tr / 6 + 1e-12;
    double b[6], d[6];
    for (int i = 0; i < 6; i++)
        b[i] = -a.g[i];
    if (!chol6(a.H, b, d))
        return SOLVER_ESINGULAR;
    double w[3] = {d[0], d[1], d[2]}, ang = vm_norm(w), W[9], q[4], v[3], Rn[9];
    if (ang > 0.3) { /* a Gauss-Newton step is trusted to ~17 degrees */
        vm_scale(w, w, 0.3 / ang);
        ang = 0.3;
    }
    vm_mat_identity(W);
    if (ang > 0) {
        vm_scale(v, w, 1 / ang);
        vm_quat_axis_angle(q, v, ang);
        vm_quat_to_mat(W, q);
    }
    vm_mat_mul(Rn, W, R);
    memcpy(R, Rn, sizeof Rn);
    vm_sub(v, t, c);
    vm_mat_mulv(t, W, v);
    vm_add(t, t, c);
    vm_add(t, t, d + 3);
    *rms = sqrt(a.d2f / (double)(a.nf ? a.nf : 1));
    *np = a.nf;
    *move = ang + vm_norm(d + 3);
    return SOLVER_OK;
}

/* ICP from (R, t), refined in place: iters steps, the pairing distance
 * shrinking to 3 x the residual + a cell once settled, then (final) up to
 * 10 steps with every pair within max_pair_mm. */
static int icp_run(const icp_ctx *x, const solver_twist_opts *o, int iters, size_t stride,
                   bool final, double R[9], double t[3], double *rms_out, size_t *pairs_out)
{
    double Rc[9], tc[3], rms = INFINITY, mv = 0;
    size_t np = 0;
    memcpy(Rc, R, sizeof Rc);
    vm_copy(tc, t);
    int total = iters + (final ? 10 : 0);
    for (int it = 0; it < total; it++) {
        bool fin = it >= iters;
        double thr = o->max_pair_mm;
        if (!fin && it >= 3 && isfinite(rms) && 3 * rms + o->cell_mm < thr)
            thr = 3 * rms + o->cell_mm;
        double prev = rms;
        int rc = icp_step(x, Rc, tc, thr, stride, &rms, &np, &mv);
        if (rc != SOLVER_OK)
            return rc;
        /* Settled: no step, or steps of a few microns cycling among the
         * same pairs (the residual no longer changes). */
        if (mv < 1e-5 || (fabs(rms - prev) < 1e-4 && mv < 5e-3)) {
            if (!final || fin)
                break;
            it = iters - 1; /* settled: on to the final steps */
        }
    }
    memcpy(R, Rc, sizeof Rc);
    vm_copy(t, tc);
    *rms_out = rms;
    *pairs_out = np;
    return SOLVER_OK;
}

int solver_twist_icp(const double *src, size_t ns, const double *dst, size_t nd,
                     const solver_twist_opts *o, double R[9], double t[3], double *rms,
                     size_t *pairs)
{
    solver_twist_opts def;
    if (!o) {
        solver_twist_opts_init(&def);
        o = &def;
    }
    if (!src || !dst || !R || !t || ns < 3 || nd < 3 || o->icp_iter < 1 || !(o->cell_mm > 0) ||
        !(o->max_pair_mm > 0))
        return SOLVER_EINVAL;
    icp_ctx x;
    int rc = icp_ctx_init(&x, src, ns, dst, nd, o);
    if (rc != SOLVER_OK)
        return rc;
    double Rr[9], tr[3], e = 0;
    size_t np = 0;
    memcpy(Rr, R, sizeof Rr);
    vm_copy(tr, t);
    rc = icp_run(&x, o, o->icp_iter, 1, true, Rr, tr, &e, &np);
    if (rc == SOLVER_OK) {
        memcpy(R, Rr, sizeof Rr);
        vm_copy(t, tr);
        if (rms)
            *rms = e;
        if (pairs)
            *pairs = np;
    }
    icp_ctx_fini(&x);
    return rc;
}

/* ---- label points ---- */

int solver_twist_label_points(const solver_volume *v, int label, double **pts, size_t *n)
{
    if (!v || !v->data || !pts || !n)
        return SOLVER_EINVAL;
    float L = (float)label;
    size_t cnt = 0, cap = 1024;
    double *out = malloc(cap * 3 * sizeof *out);
    if (!out)
        return SOLVER_ENOMEM;
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++)
            for (size_t i = 0; i < v->nx; i++) {
                if (v->data[solver_volume_index(v, i, j, k)] != L)
                    continue;
                bool edge = i == 0 || j == 0 || k == 0 || i + 1 == v->nx || j + 1 == v->ny ||
                            k + 1 == v->nz;
                if (!edge)
                    edge = v->data[solver_volume_index(v, i - 1, j, k)] != L ||
                           v->data[solver_volume_index(v, i + 1, j, k)] != L ||
                           v->data[solver_volume_index(v, i, j - 1, k)] != L ||
                           v->data[solver_volume_index(v, i, j + 1, k)] != L ||
                           v->data[solver_volume_index(v, i, j, k - 1)] != L ||
                           v->data[solver_volume_index(v, i, j, k + 1)] != L;
                if (!edge)
                    continue;
                if (cnt == cap) {
                    double *nb = realloc(out, 2 * cap * 3 * sizeof *out);
                    if (!nb) {
                        free(out);
                        return SOLVER_ENOMEM;
                    }
                    out = nb;
                    cap *= 2;
                }
                double ijk[3] = {(double)i, (double)j, (double)k};
                solver_volume_to_world(v, ijk, out + 3 * cnt);
                cnt++;
            }
    if (cnt == 0) {
        free(out);
        out = NULL;
    }
    *pts = out;
    *n = cnt;
    return SOLVER_OK;
}

/* ---- calibration ---- */

/* Centroid and principal direction of pts[n][3]. */
static int principal_axis(const double *pts, size_t n, double g[3], double d[3])
{
    double c[3] = {0, 0, 0}, C[9] = {0}, w[3];
    for (size_t i = 0; i < n; i++)
        vm_add(c, c, pts + 3 * i);
    vm_scale(c, c, 1.0 / (double)n);
    for (size_t i = 0; i < n; i++) {
        double v[3];
        vm_sub(v, pts + 3 * i, c);
        for (int r = 0; r < 3; r++)
            for (int k = 0; k < 3; k++)
                C[r * 3 + k] += v[r] * v[k];
    }
    lapack_int info = LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', 3, C, 3, w);
    if (info < 0)
        return SOLVER_EINVAL;
    if (info > 0 || !(w[2] > 0) || !(w[2] > 1.5 * w[1]))
        return SOLVER_ESINGULAR; /* no clear long axis */
    vm_set(d, C[2], C[5], C[8]);
    vm_normalize(d);
    vm_copy(g, c);
    return SOLVER_OK;
}

static void set_err(solver_error *err, const char *path, const char *fmt, size_t scan, double v)
{
    if (!err)
        return;
    memset(err, 0, sizeof *err);
    snprintf(err->path, sizeof err->path, "%s", path);
    snprintf(err->msg, sizeof err->msg, fmt, scan, v);
}

/* Control points of the axis (g, d) on the scan's wrist and elbow lines. */
static int controls(const double mk[4][3], const double g[3], const double d[3], double *rw,
                    double cw[3], double *re, double ce[3])
{
    if (solver_twist_cross(mk[SOLVER_TWIST_WA], mk[SOLVER_TWIST_WB], g, d, rw, cw) != SOLVER_OK ||
        solver_twist_cross(mk[SOLVER_TWIST_EA], mk[SOLVER_TWIST_EB], g, d, re, ce) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    return SOLVER_OK;
}

/* Signed distance from the line point c to the axis point a along
 * unit(la - lb) x axis (as control_point applies it). */
static double line_offset(const double la[3], const double lb[3], const double c[3],
                          const double a[3], const double axis[3])
{
    double u[3], n[3], v[3];
    vm_sub(u, la, lb);
    vm_cross(n, u, axis);
    if (vm_normalize(n) <= TWIST_MIN_SPAN)
        return 0;
    vm_sub(v, a, c);
    return vm_dot(v, n);
}

/* Starts about the forearm axis: every TWIST_START_STEP degrees over the
 * twist difference widened by TWIST_START_WIDEN and TWIST_START_PAD both ways
 * (a radius turns further than its wrist marker line, an ulna hardly). */
#define TWIST_START_STEP 15.0
#define TWIST_START_WIDEN 1.4
#define TWIST_START_PAD 30.0
#define TWIST_MAX_STARTS 64
/* Starts refined fully: the best by the coarse score, and up to two more
 * whose coarse score is within 15 % of it. */
#define TWIST_REFINE 3
#define TWIST_REFINE_NEAR 1.15

/* The start turned by ang (degrees) about the forearm axis z through o,
 * applied after the frame change (Tf, tf). */
static void start_pose(const double Tf[9], const double tf[3], const double z[3], const double o[3],
                       double ang, double R[9], double t[3])
{
    double q[4], Q[9], w[3];
    vm_quat_axis_angle(q, z, ang * DEG);
    vm_quat_to_mat(Q, q);
    vm_mat_mul(R, Q, Tf);
    vm_sub(w, tf, o);
    vm_mat_mulv(t, Q, w);
    vm_add(t, t, o);
}

/* Registers scan k's bone onto scan 0's: coarse symmetric point-to-plane
 * ICP from starts about the forearm axis (the frame change between the
 * scans, turned every 15 degrees over the twist range), the best few by
 * the capped closest-point score refined fully, the best of those kept.
 * *turn gets the winning start's turn (degrees). */
static int register_scan(const solver_twist_scan *s0, const solver_twist_scan *sk, double dtheta,
                         const solver_twist_opts *o, solver_twist_fit *f, double *turn)
{
    double F0[9], o0[3], Fk[9], ok[3], Tf[9], tf[3], v[3], F0t[9], zk[3];
    if (solver_twist_frame(s0->mk, F0, o0) != SOLVER_OK ||
        solver_twist_frame(sk->mk, Fk, ok) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    vm_mat_transpose(F0t, F0);
    vm_mat_mul(Tf, Fk, F0t);
    vm_mat_mulv(v, Tf, o0);
    vm_sub(tf, ok, v);
    vm_mat_col(zk, Fk, 2);
    icp_ctx x;
    int rc = icp_ctx_init(&x, s0->pts, s0->npts, sk->pts, sk->npts, o);
    if (rc != SOLVER_OK)
        return rc;
    double lo = fmin(0, TWIST_START_WIDEN * dtheta) - TWIST_START_PAD;
    double hi = fmax(0, TWIST_START_WIDEN * dtheta) + TWIST_START_PAD;
    size_t ns = (size_t)floor((hi - lo) / TWIST_START_STEP) + 1;
    ns = ns > TWIST_MAX_STARTS ? TWIST_MAX_STARTS : ns;
    double sc[TWIST_MAX_STARTS], Rs[TWIST_MAX_STARTS][9], ts[TWIST_MAX_STARTS][3];
    double ang[TWIST_MAX_STARTS];
    size_t coarse = x.s.nsub > 600 ? x.s.nsub / 600 : 1;
    for (size_t s = 0; s < ns; s++) {
        double rms = 0;
        size_t np = 0;
        /* Start at 0 exactly, then both ways from it. */
        ang[s] = lo + TWIST_START_STEP * (double)s;
        ang[s] -= TWIST_START_STEP * (lo / TWIST_START_STEP - floor(lo / TWIST_START_STEP));
        start_pose(Tf, tf, zk, ok, ang[s], Rs[s], ts[s]);
        sc[s] = INFINITY;
        if (icp_run(&x, o, 8, coarse, false, Rs[s], ts[s], &rms, &np) == SOLVER_OK)
            sc[s] = icp_pairs(&x, Rs[s], ts[s], 0, coarse, x.cs, NULL);
    }
    double best = INFINITY, first = INFINITY;
    rc = SOLVER_ESINGULAR;
    for (int r = 0; r < TWIST_REFINE; r++) {
        size_t bi = ns;
        for (size_t s = 0; s < ns; s++)
            if (isfinite(sc[s]) && (bi == ns || sc[s] < sc[bi]))
                bi = s;
        if (bi == ns || sc[bi] > TWIST_REFINE_NEAR * first)
            break;
        if (r == 0)
            first = sc[bi];
        sc[bi] = INFINITY;
        double R[9], t[3], rms = 0;
        size_t np = 0;
        memcpy(R, Rs[bi], sizeof R);
        vm_copy(t, ts[bi]);
        if (icp_run(&x, o, o->icp_iter, 1, true, R, t, &rms, &np) != SOLVER_OK)
            continue;
        double score = icp_pairs(&x, R, t, 0, 1, x.cs, NULL);
        if (score < best) {
            best = score;
            memcpy(f->R, R, sizeof f->R);
            vm_copy(f->t, t);
            f->icp_rms_mm = rms;
            f->icp_pairs = np;
            *turn = ang[bi];
            rc = SOLVER_OK;
        }
    }
    icp_ctx_fini(&x);
    return rc;
}

/* The bone's axis in scan 0 (centroid g, direction d pointing proximally
 * like the forearm frame's z). */
static int ref_axis(const solver_twist_scan *s0, double g[3], double d[3])
{
    double F0[9], o0[3], z0[3];
    if (principal_axis(s0->pts, s0->npts, g, d) != SOLVER_OK ||
        solver_twist_frame(s0->mk, F0, o0) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    vm_mat_col(z0, F0, 2);
    if (vm_dot(d, z0) < 0)
        vm_scale(d, d, -1);
    return SOLVER_OK;
}

static int scan_err(solver_error *err, const solver_twist_scan *s, int code, const char *what)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->path, sizeof err->path, "scans");
        snprintf(err->msg, sizeof err->msg, "scan at %g degrees: %s", s->nominal_deg, what);
    }
    return code;
}

/* Measures scan sk against the reference s0 for a model whose reference
 * fields are set (rest, control points; laws not needed). ref: sk is s0. */
static int measure(const solver_twist_model *m, const double g0[3], const double d0[3],
                   const solver_twist_scan *s0, const solver_twist_scan *sk, bool ref,
                   const solver_twist_opts *o, solver_twist_fit *f, solver_error *err)
{
    memset(f, 0, sizeof *f);
    f->nominal_deg = sk->nominal_deg;
    double th, R0[9], turn = 0;
    if (solver_twist_theta(sk->mk, &th) != SOLVER_OK)
        return scan_err(err, sk, SOLVER_ESINGULAR, "degenerate markers (theta undefined)");
    f->theta_deg = ref ? th : solver_twist_unwrap(th, m->rest_theta + sk->nominal_deg);
    vm_quat_to_mat(R0, m->rest_q);
    int rc;
    if (ref) {
        vm_mat_identity(f->R);
    } else if ((rc = register_scan(s0, sk, f->theta_deg - m->rest_theta, o, f, &turn)) != SOLVER_OK)
        return scan_err(err, sk, rc, "registration failed (too few points pair up)");
    {
        double id[9];
        vm_mat_identity(id);
        f->rot_deg = rot_angle(f->R, id);
        f->twist_deg = solver_twist_unwrap(twist_about(f->R, d0, NULL), turn);
    }
    double gk[3], dk[3], cw[3], ce[3];
    vm_mat_mulv(gk, f->R, g0);
    vm_add(gk, gk, f->t);
    vm_mat_mulv(dk, f->R, d0);
    if (controls(sk->mk, gk, dk, &f->r_wrist, cw, &f->r_elbow, ce) != SOLVER_OK)
        return scan_err(err, sk, SOLVER_ESINGULAR, "bone axis parallel to a marker line");
    /* The control points are on the bone's axis, where it passes closest
     * to each marker line: r along the line, d off it. */
    double v[3], aw[3], ae[3];
    vm_sub(v, cw, gk);
    vm_axpy(aw, gk, vm_dot(v, dk), dk);
    vm_sub(v, ce, gk);
    vm_axpy(ae, gk, vm_dot(v, dk), dk);
    f->d_wrist = line_offset(sk->mk[SOLVER_TWIST_WA], sk->mk[SOLVER_TWIST_WB], cw, aw, dk);
    f->d_elbow = line_offset(sk->mk[SOLVER_TWIST_EA], sk->mk[SOLVER_TWIST_EB], ce, ae, dk);
    if (ref)
        return SOLVER_OK;
    /* phi: the model's scan-0 bone, carried and shifted to this scan,
     * against the registered one; the twist about the axis is phi. */
    double Fk[9], ok[3], R2[9], p2[3], a[3], Rt[9], R2t[9], D[9], te[3], ae0[3];
    if (solver_twist_frame(sk->mk, Fk, ok) != SOLVER_OK)
        return scan_err(err, sk, SOLVER_ESINGULAR, "degenerate markers (no forearm frame)");
    place_shift(m, Fk, ok, ae, aw, R2, p2, a);
    /* The registered bone's elbow control point sits on the axis too, slid
     * along it from where the axis passes the line now. */
    vm_mat_mulv(ae0, R0, m->ctrl_e);
    vm_add(ae0, ae0, m->rest_p);
    vm_mat_mulv(te, f->R, ae0);
    vm_add(te, te, f->t);
    vm_sub(v, te, ae);
    f->slide = vm_dot(v, a);
    vm_mat_mul(Rt, f->R, R0);
    vm_mat_transpose(R2t, R2);
    vm_mat_mul(D, Rt, R2t);
    f->phi_deg = solver_twist_unwrap(twist_about(D, a, &f->swing_deg), turn);
    return SOLVER_OK;
}

/* The laws' pose for scan sk against the registered one in f. */
static int model_error(const solver_twist_model *m, const solver_twist_scan *s0,
                       const solver_twist_scan *sk, solver_twist_fit *f)
{
    double Rm[9], pm[3], Rt[9], pt[3], R0[9];
    if (solver_twist_pose(m, sk->mk, Rm, pm, NULL) != SOLVER_OK)
        return SOLVER_ESINGULAR;
    vm_quat_to_mat(R0, m->rest_q);
    vm_mat_mul(Rt, f->R, R0);
    vm_mat_mulv(pt, f->R, m->rest_p);
    vm_add(pt, pt, f->t);
    f->model_deg = rot_angle(Rm, Rt);
    size_t stride = s0->npts > 2000 ? s0->npts / 2000 : 1, cnt = 0;
    double sum = 0;
    for (size_t i = 0; i < s0->npts; i += stride) {
        double l[3], v[3], a[3], b[3];
        vm_sub(v, s0->pts + 3 * i, m->rest_p);
        vm_mat_tmulv(l, R0, v);
        vm_mat_mulv(a, Rm, l);
        vm_add(a, a, pm);
        vm_mat_mulv(b, Rt, l);
        vm_add(b, b, pt);
        sum += vm_dist(a, b) * vm_dist(a, b);
        cnt++;
    }
    f->model_mm = sqrt(sum / (double)cnt);
    return SOLVER_OK;
}

static bool scan_ok(const solver_twist_scan *s)
{
    return s && s->pts && s->npts >= 10 && isfinite(s->nominal_deg);
}

int solver_twist_measure(const solver_twist_model *m, const solver_twist_scan *s0,
                         const solver_twist_scan *sk, const solver_twist_opts *o,
                         solver_twist_fit *fit, solver_error *err)
{
    solver_twist_opts def;
    if (!o) {
        solver_twist_opts_init(&def);
        o = &def;
    }
    if (!m || !scan_ok(s0) || !scan_ok(sk) || !fit) {
        set_err(err, "", "bad arguments (a scan needs 10 points)%zu%.0f", (size_t)0, 0);
        return SOLVER_EINVAL;
    }
    double g0[3], d0[3];
    if (ref_axis(s0, g0, d0) != SOLVER_OK) {
        set_err(err, "scans", "reference scan: no clear long axis of the bone%zu%.0f", (size_t)0,
                0);
        return SOLVER_ESINGULAR;
    }
    solver_twist_fit f;
    int rc = measure(m, g0, d0, s0, sk, false, o, &f, err);
    if (rc == SOLVER_OK && (rc = model_error(m, s0, sk, &f)) == SOLVER_OK)
        *fit = f;
    return rc;
}

int solver_twist_calibrate(const solver_twist_scan *scans, size_t n, const double rest_p[3],
                           const double rest_q[4], const char *const names[4],
                           const solver_twist_opts *o, solver_twist_model *m,
                           solver_twist_fit *fits, solver_error *err)
{
    solver_twist_opts def;
    if (!o) {
        solver_twist_opts_init(&def);
        o = &def;
    }
    if (!scans || n < 3 || n > SOLVER_TWIST_MAX_SCANS || !rest_p || !rest_q || !names || !m ||
        !fits) {
        set_err(err, "", "bad arguments (%zu scans%.0f)", n, 0);
        return SOLVER_EINVAL;
    }
    for (size_t k = 0; k < n; k++)
        if (!scan_ok(&scans[k])) {
            set_err(err, "scans", "scan %zu: bone has %.0f surface points (need 10)", k,
                    (double)scans[k].npts);
            return SOLVER_EINVAL;
        }
    solver_twist_model mm;
    memset(&mm, 0, sizeof mm);
    for (int i = 0; i < 4; i++) {
        snprintf(mm.names[i], sizeof mm.names[i], "%s", names[i] ? names[i] : "");
        mm.idx[i] = -1;
        vm_copy(mm.rest_mk[i], scans[0].mk[i]);
    }
    vm_copy(mm.rest_p, rest_p);
    memcpy(mm.rest_q, rest_q, sizeof mm.rest_q);
    vm_quat_canon(mm.rest_q);
    double R0[9], g0[3], d0[3];
    vm_quat_to_mat(R0, mm.rest_q);
    if (ref_axis(&scans[0], g0, d0) != SOLVER_OK) {
        set_err(err, "scans", "scan %zu: no clear long axis of the bone%.0f", 0, 0);
        return SOLVER_ESINGULAR;
    }

    /* Scan 0 fixes the reference: theta, the control points on the axis. */
    int rc = measure(&mm, g0, d0, &scans[0], &scans[0], true, o, &fits[0], err);
    if (rc != SOLVER_OK)
        return rc;
    mm.rest_theta = fits[0].theta_deg;
    {
        double cw[3], ce[3], v[3];
        /* The axis points: r along the line, moved by d (as live). */
        control_point(scans[0].mk[SOLVER_TWIST_WA], scans[0].mk[SOLVER_TWIST_WB], fits[0].r_wrist,
                      fits[0].d_wrist, d0, cw);
        control_point(scans[0].mk[SOLVER_TWIST_EA], scans[0].mk[SOLVER_TWIST_EB], fits[0].r_elbow,
                      fits[0].d_elbow, d0, ce);
        vm_sub(v, cw, rest_p);
        vm_mat_tmulv(mm.ctrl_w, R0, v);
        vm_sub(v, ce, rest_p);
        vm_mat_tmulv(mm.ctrl_e, R0, v);
    }
    if ((rc = solver_twist_model_prepare(&mm)) != SOLVER_OK) {
        set_err(err, "scans", "scan %zu: control points closer than 1 mm%.0f", 0, 0);
        return rc;
    }
    for (size_t k = 1; k < n; k++)
        if ((rc = measure(&mm, g0, d0, &scans[0], &scans[k], false, o, &fits[k], err)) != SOLVER_OK)
            return rc;

    double th[SOLVER_TWIST_MAX_SCANS], y[6][SOLVER_TWIST_MAX_SCANS];
    for (size_t k = 0; k < n; k++) {
        th[k] = fits[k].theta_deg;
        y[0][k] = fits[k].phi_deg;
        y[1][k] = fits[k].r_wrist;
        y[2][k] = fits[k].r_elbow;
        y[3][k] = fits[k].d_wrist;
        y[4][k] = fits[k].d_elbow;
        y[5][k] = fits[k].slide;
    }
    double *law[6] = {mm.phi, mm.r_wrist, mm.r_elbow, mm.d_wrist, mm.d_elbow, mm.slide};
    for (int l = 0; l < 6; l++)
        if ((rc = solver_twist_quad_fit(th, y[l], n, law[l])) != SOLVER_OK) {
            set_err(err, "scans", "laws: fewer than three distinct twists among %zu scans%.0f", n,
                    0);
            return rc;
        }
    mm.theta_lo = mm.theta_hi = th[0];
    for (size_t k = 1; k < n; k++) {
        mm.theta_lo = th[k] < mm.theta_lo ? th[k] : mm.theta_lo;
        mm.theta_hi = th[k] > mm.theta_hi ? th[k] : mm.theta_hi;
    }
    for (size_t k = 0; k < n; k++)
        if ((rc = model_error(&mm, &scans[0], &scans[k], &fits[k])) != SOLVER_OK)
            return rc;
    *m = mm;
    return SOLVER_OK;
}

/* ---- JSON ---- */

static int jerr(solver_error *err, int code, const char *path, const char *msg)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->path, sizeof err->path, "%s", path);
        snprintf(err->msg, sizeof err->msg, "%s", msg);
    }
    return code;
}

/* Reads a JSON array of n finite numbers. */
static bool get_nums(const json_t *a, double *out, size_t n)
{
    if (!json_is_array(a) || json_array_size(a) != n)
        return false;
    for (size_t i = 0; i < n; i++) {
        const json_t *v = json_array_get(a, i);
        if (!json_is_number(v) || !isfinite(json_number_value(v)))
            return false;
        out[i] = json_number_value(v);
    }
    return true;
}

static bool get_names(const json_t *a, char (*out)[SOLVER_NAME_MAX])
{
    if (!json_is_array(a) || json_array_size(a) != 2)
        return false;
    for (size_t i = 0; i < 2; i++) {
        const json_t *v = json_array_get(a, i);
        if (!json_is_string(v) || json_string_length(v) == 0 ||
            json_string_length(v) >= SOLVER_NAME_MAX)
            return false;
        snprintf(out[i], SOLVER_NAME_MAX, "%s", json_string_value(v));
    }
    return true;
}

static bool only_keys(const json_t *o, const char *const *keys, const char **bad)
{
    const char *k;
    const json_t *v;
    json_object_foreach((json_t *)o, k, v)
    {
        bool ok = false;
        for (const char *const *p = keys; *p; p++)
            ok = ok || strcmp(*p, k) == 0;
        if (!ok) {
            *bad = k;
            return false;
        }
    }
    return true;
}

static int parse_rest(const json_t *r, solver_twist_model *m, solver_error *err)
{
    static const char *const keys[] = {"theta", "markers", "bone", "control", NULL};
    const char *bad = NULL;
    char path[128];
    if (!json_is_object(r))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest", "expected an object");
    if (!only_keys(r, keys, &bad)) {
        snprintf(path, sizeof path, "$.twist.rest.%s", bad);
        return jerr(err, SOLVER_ESCHEMA, path, "unknown key");
    }
    const json_t *v = json_object_get(r, "theta");
    if (!json_is_number(v) || !isfinite(json_number_value(v)))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.theta", "expected a number (degrees)");
    m->rest_theta = json_number_value(v);
    const json_t *mk = json_object_get(r, "markers");
    if (!json_is_array(mk) || json_array_size(mk) != 4)
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.markers",
                    "expected 4 positions (wrist A, B, elbow A, B; mm)");
    for (size_t i = 0; i < 4; i++)
        if (!get_nums(json_array_get(mk, i), m->rest_mk[i], 3)) {
            snprintf(path, sizeof path, "$.twist.rest.markers[%zu]", i);
            return jerr(err, SOLVER_ESCHEMA, path, "expected [x, y, z] (mm)");
        }
    const json_t *b = json_object_get(r, "bone");
    if (!json_is_object(b) || !get_nums(json_object_get(b, "p"), m->rest_p, 3))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.bone.p", "expected [x, y, z] (mm)");
    if (!get_nums(json_object_get(b, "q"), m->rest_q, 4))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.bone.q", "expected [x, y, z, w]");
    double qn = sqrt(m->rest_q[0] * m->rest_q[0] + m->rest_q[1] * m->rest_q[1] +
                     m->rest_q[2] * m->rest_q[2] + m->rest_q[3] * m->rest_q[3]);
    if (fabs(qn - 1) > 1e-3)
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.bone.q", "not a unit quaternion");
    vm_quat_canon(m->rest_q);
    const json_t *c = json_object_get(r, "control");
    if (!json_is_object(c) || !get_nums(json_object_get(c, "wrist"), m->ctrl_w, 3))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.control.wrist",
                    "expected [x, y, z] (bone-local mm)");
    if (!get_nums(json_object_get(c, "elbow"), m->ctrl_e, 3))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.rest.control.elbow",
                    "expected [x, y, z] (bone-local mm)");
    return SOLVER_OK;
}

static int parse_twist(const json_t *t, const solver_subject *s, solver_twist_model *m,
                       solver_error *err)
{
    static const char *const keys[] = {"wrist",       "elbow",   "phi",     "r_wrist",
                                       "r_elbow",     "d_wrist", "d_elbow", "slide",
                                       "theta_range", "rest",    "poses",   NULL};
    static const char *const laws[] = {"phi", "r_wrist", "r_elbow"};
    const char *bad = NULL;
    char path[128];
    if (!json_is_object(t))
        return jerr(err, SOLVER_ESCHEMA, "$.twist", "expected an object");
    if (!only_keys(t, keys, &bad)) {
        snprintf(path, sizeof path, "$.twist.%s", bad);
        return jerr(err, SOLVER_ESCHEMA, path, "unknown key");
    }
    if (!get_names(json_object_get(t, "wrist"), m->names))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.wrist", "expected two marker names");
    if (!get_names(json_object_get(t, "elbow"), m->names + 2))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.elbow", "expected two marker names");
    double *dst[3] = {m->phi, m->r_wrist, m->r_elbow};
    for (int i = 0; i < 3; i++)
        if (!get_nums(json_object_get(t, laws[i]), dst[i], 3)) {
            snprintf(path, sizeof path, "$.twist.%s", laws[i]);
            return jerr(err, SOLVER_ESCHEMA, path, "expected [a, b, c] (a theta^2 + b theta + c)");
        }
    static const char *const offs[] = {"d_wrist", "d_elbow", "slide"};
    double *odst[3] = {m->d_wrist, m->d_elbow, m->slide};
    for (int i = 0; i < 3; i++) {
        const json_t *v = json_object_get(t, offs[i]);
        if (v && !get_nums(v, odst[i], 3)) {
            snprintf(path, sizeof path, "$.twist.%s", offs[i]);
            return jerr(err, SOLVER_ESCHEMA, path, "expected [a, b, c] (mm)");
        }
    }
    double rg[2];
    if (!get_nums(json_object_get(t, "theta_range"), rg, 2) || rg[0] > rg[1])
        return jerr(err, SOLVER_ESCHEMA, "$.twist.theta_range",
                    "expected [lo, hi] (degrees, lo <= hi)");
    m->theta_lo = rg[0];
    m->theta_hi = rg[1];
    const json_t *poses = json_object_get(t, "poses");
    if (poses && !json_is_array(poses))
        return jerr(err, SOLVER_ESCHEMA, "$.twist.poses", "expected an array");
    int rc = parse_rest(json_object_get(t, "rest"), m, err);
    if (rc != SOLVER_OK)
        return rc;
    for (int i = 0; i < 4; i++) {
        m->idx[i] = -1;
        if (!s)
            continue;
        m->idx[i] = solver_subject_marker_find(s, m->names[i]);
        if (m->idx[i] < 0) {
            snprintf(path, sizeof path, "$.twist.%s[%d]", i < 2 ? "wrist" : "elbow", i % 2);
            return jerr(err, SOLVER_ESCHEMA, path, "not a marker of the subject");
        }
    }
    if (solver_twist_model_prepare(m) != SOLVER_OK)
        return jerr(err, SOLVER_ESINGULAR, "$.twist.rest",
                    "degenerate rest markers or control points closer than 1 mm");
    return SOLVER_OK;
}

int solver_twist_model_parse(const char *models_json, const solver_subject *subject,
                             solver_twist_model *m, solver_error *err)
{
    if (!models_json)
        return 0;
    if (!m)
        return SOLVER_EINVAL;
    json_error_t je;
    json_t *root = json_loads(models_json, JSON_REJECT_DUPLICATES, &je);
    if (!root)
        return jerr(
            err, json_error_code(&je) == json_error_out_of_memory ? SOLVER_ENOMEM : SOLVER_EPARSE,
            "$", je.text);
    int rc = 0;
    const json_t *t = json_is_object(root) ? json_object_get(root, "twist") : NULL;
    if (!json_is_object(root)) {
        rc = jerr(err, SOLVER_ESCHEMA, "$", "models: expected an object");
    } else if (t) {
        solver_twist_model mm;
        memset(&mm, 0, sizeof mm);
        rc = parse_twist(t, subject, &mm, err);
        if (rc == SOLVER_OK) {
            *m = mm;
            rc = 1;
        }
    }
    json_decref(root);
    return rc;
}

static json_t *jnums(const double *v, size_t n)
{
    json_t *a = json_array();
    for (size_t i = 0; a && i < n; i++)
        if (json_array_append_new(a, json_real(v[i])) != 0) {
            json_decref(a);
            return NULL;
        }
    return a;
}

/* json_object_set_new that remembers a failure (and drops the value). */
static void jset(json_t *o, const char *k, json_t *v, bool *ok)
{
    if (!v || !o) {
        json_decref(v);
        *ok = false;
        return;
    }
    if (json_object_set_new(o, k, v) != 0)
        *ok = false;
}

static json_t *twist_json(const solver_twist_model *m, const solver_twist_fit *fits, size_t nf)
{
    bool ok = true;
    json_t *t = json_object(), *rest = json_object(), *mk = json_array(), *bone = json_object();
    json_t *ctl = json_object(), *w = json_array(), *e = json_array();
    if (w && e) {
        ok = json_array_append_new(w, json_string(m->names[0])) == 0 &&
             json_array_append_new(w, json_string(m->names[1])) == 0 &&
             json_array_append_new(e, json_string(m->names[2])) == 0 &&
             json_array_append_new(e, json_string(m->names[3])) == 0;
    }
    for (int i = 0; mk && i < 4; i++)
        if (json_array_append_new(mk, jnums(m->rest_mk[i], 3)) != 0)
            ok = false;
    double rg[2] = {m->theta_lo, m->theta_hi};
    jset(t, "wrist", w, &ok);
    jset(t, "elbow", e, &ok);
    jset(t, "phi", jnums(m->phi, 3), &ok);
    jset(t, "r_wrist", jnums(m->r_wrist, 3), &ok);
    jset(t, "r_elbow", jnums(m->r_elbow, 3), &ok);
    jset(t, "d_wrist", jnums(m->d_wrist, 3), &ok);
    jset(t, "d_elbow", jnums(m->d_elbow, 3), &ok);
    jset(t, "slide", jnums(m->slide, 3), &ok);
    jset(t, "theta_range", jnums(rg, 2), &ok);
    jset(rest, "theta", json_real(m->rest_theta), &ok);
    jset(rest, "markers", mk, &ok);
    jset(bone, "p", jnums(m->rest_p, 3), &ok);
    jset(bone, "q", jnums(m->rest_q, 4), &ok);
    jset(rest, "bone", bone, &ok);
    jset(ctl, "wrist", jnums(m->ctrl_w, 3), &ok);
    jset(ctl, "elbow", jnums(m->ctrl_e, 3), &ok);
    jset(rest, "control", ctl, &ok);
    jset(t, "rest", rest, &ok);
    if (fits && nf) {
        json_t *ps = json_array();
        for (size_t k = 0; ps && k < nf; k++) {
            const solver_twist_fit *f = &fits[k];
            json_t *p = json_object();
            jset(p, "nominal", json_real(f->nominal_deg), &ok);
            jset(p, "theta", json_real(f->theta_deg), &ok);
            jset(p, "phi", json_real(f->phi_deg), &ok);
            jset(p, "r_wrist", json_real(f->r_wrist), &ok);
            jset(p, "r_elbow", json_real(f->r_elbow), &ok);
            jset(p, "d_wrist", json_real(f->d_wrist), &ok);
            jset(p, "d_elbow", json_real(f->d_elbow), &ok);
            jset(p, "slide", json_real(f->slide), &ok);
            jset(p, "icp_rms_mm", json_real(f->icp_rms_mm), &ok);
            jset(p, "rot_deg", json_real(f->rot_deg), &ok);
            jset(p, "twist_deg", json_real(f->twist_deg), &ok);
            jset(p, "swing_deg", json_real(f->swing_deg), &ok);
            jset(p, "model_deg", json_real(f->model_deg), &ok);
            jset(p, "model_mm", json_real(f->model_mm), &ok);
            if (!p || json_array_append_new(ps, p) != 0)
                ok = false;
        }
        jset(t, "poses", ps, &ok);
    }
    if (!ok || !t) {
        json_decref(t);
        return NULL;
    }
    return t;
}

int solver_twist_store(solver_bone *b, const solver_twist_model *m, const solver_twist_fit *fits,
                       size_t nfits)
{
    if (!b || !m)
        return SOLVER_EINVAL;
    json_t *root = b->models_json ? json_loads(b->models_json, 0, NULL) : json_object();
    if (!root)
        return b->models_json ? SOLVER_EPARSE : SOLVER_ENOMEM;
    if (!json_is_object(root)) {
        json_decref(root);
        return SOLVER_EPARSE;
    }
    int rc = SOLVER_ENOMEM;
    char *text = NULL;
    json_t *t = twist_json(m, fits, nfits);
    if (!t || json_object_set_new(root, "twist", t) != 0)
        goto fail;
    text = json_dumps(root, JSON_COMPACT | JSON_REAL_PRECISION(10));
    if (!text)
        goto fail;
    free(b->models_json);
    b->models_json = text;
    rc = SOLVER_OK;
fail:
    json_decref(root);
    return rc;
}
