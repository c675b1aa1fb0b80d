/* rbft.c - radial basis function transform and the generic-bone fit (see
 * rbft.h and docs/mri.md).
 *
 * DESIGN: the fit solves the symmetric indefinite system
 *   [G + lambda I  P] [a]   [p']
 *   [P^T           0] [c] = [0 ]
 * with LAPACK's Bunch-Kaufman factorisation (dsytrf / dsytrs) for the three
 * coordinates at once, and estimates its reciprocal condition number
 * (dsycon) to refuse numerically singular systems instead of returning
 * garbage. The affine block uses coordinates centred on the feature points'
 * centroid and divided by their RMS radius, so P is well scaled whatever the
 * units; the result is converted back to M p + b.
 *
 * Evaluating W costs one Gaussian per centre. Centres are kept in a uniform
 * grid whose cell side is at least the cut-off radius rc, chosen per fit so
 * that exp(-rc^2 / 2 sigma^2) * sum |a_i| is below RBF_CUTOFF_TOL: a query
 * visits the 27 cells around its own and skips every centre farther than rc,
 * changing W by less than that tolerance.
 *
 * The automatic fit (solver_rbft) is: feature points by farthest-point
 * sampling; an initial similarity from principal axes (four sign flips) or
 * from a caller's orientation prior (seven starts around it, the good fit
 * closest to the prior wins: a symmetric shaft fits about as well rolled by
 * 180 degrees, and only the prior tells which roll is right) and symmetric
 * ICP with scale; then rounds of symmetric closest-point pairing
 * and a fresh RBF fit from the original generic coordinates. */
#include "solver/rbft.h"

#include <lapacke.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "solver/vecmath.h"

#define RBF_CUTOFF_TOL 1e-9 /* largest change of W from skipped centres */
#define RBF_GRID_MAX 64     /* cells per axis of the centre grid */
#define RBF_RCOND_MIN 1e-15 /* below: numerically singular */
#define RBF_COINCIDE 1e-9   /* relative to the RMS radius: same point */
#define RBF_FLAT 1e-10      /* smallest / largest principal variance: flat */
#define ICP_ROUNDS 30
#define SIGMA_SPACING 2.5              /* automatic sigma: times the mean feature spacing */
#define SIGMA_DIAG 0.08                /* ... and at least this fraction of the diagonal */
#define LAMBDA_AUTO 1e-3               /* automatic lambda of the automatic pairing */
#define SIGMA_COARSE 4.0               /* first round's sigma, times the final one */
#define PRIOR_TURN (30.0 * M_PI / 180) /* the prior's perturbed starts */
#define PRIOR_ORTHO 1e-6               /* |R^T R - I| allowed of a prior rotation */

struct solver_rbf {
    size_t n;
    double sigma, inv2s2, rc2;
    double M[9], b[3];
    double *c, *a; /* n x 3 centres and weights, grouped by grid cell */
    double lo[3], inv_h;
    int dims[3];
    size_t *cell_start; /* ncells + 1 */
};

static void set_err(solver_error *err, const char *fmt, ...)
{
    if (!err)
        return;
    memset(err, 0, sizeof *err);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof err->msg, fmt, ap);
    va_end(ap);
}

static int all_finite(const double *x, size_t n)
{
    for (size_t i = 0; i < n; i++)
        if (!isfinite(x[i]))
            return 0;
    return 1;
}

/* ---- the fitted W ---- */

void solver_rbf_free(solver_rbf *w)
{
    if (!w)
        return;
    free(w->c);
    free(w->a);
    free(w->cell_start);
    free(w);
}

size_t solver_rbf_count(const solver_rbf *w) { return w->n; }
double solver_rbf_sigma(const solver_rbf *w) { return w->sigma; }
void solver_rbf_affine(const solver_rbf *w, double M[9], double b[3])
{
    memcpy(M, w->M, sizeof w->M);
    memcpy(b, w->b, sizeof w->b);
}

static long cell_coord(const solver_rbf *w, int axis, double x)
{
    double c = floor((x - w->lo[axis]) * w->inv_h);
    if (c < -1)
        return -2; /* far below: no neighbour cell in the grid */
    if (c > w->dims[axis])
        return w->dims[axis] + 1;
    return (long)c;
}

static size_t cell_index(const solver_rbf *w, long i, long j, long k)
{
    return ((size_t)k * (size_t)w->dims[1] + (size_t)j) * (size_t)w->dims[0] + (size_t)i;
}

/* Groups the centres (and their weights) by grid cell. c and a are n x 3. */
static int build_grid(solver_rbf *w, const double *c, const double *a)
{
    double hi[3];
    for (int k = 0; k < 3; k++)
        w->lo[k] = hi[k] = c[k];
    for (size_t i = 1; i < w->n; i++)
        for (int k = 0; k < 3; k++) {
            w->lo[k] = fmin(w->lo[k], c[3 * i + k]);
            hi[k] = fmax(hi[k], c[3 * i + k]);
        }
    double ext = fmax(hi[0] - w->lo[0], fmax(hi[1] - w->lo[1], hi[2] - w->lo[2]));
    double h = sqrt(w->rc2);
    if (!(h > ext / RBF_GRID_MAX))
        h = ext / RBF_GRID_MAX;
    if (!(h > 0))
        h = 1;
    w->inv_h = 1.0 / h;
    for (int k = 0; k < 3; k++) {
        double d = floor((hi[k] - w->lo[k]) * w->inv_h) + 1;
        w->dims[k] = d > RBF_GRID_MAX ? RBF_GRID_MAX : (int)d;
    }
    size_t ncells = (size_t)w->dims[0] * (size_t)w->dims[1] * (size_t)w->dims[2];
    size_t *cell = malloc(w->n * sizeof *cell);
    w->cell_start = calloc(ncells + 1, sizeof *w->cell_start);
    w->c = malloc(3 * w->n * sizeof *w->c);
    w->a = malloc(3 * w->n * sizeof *w->a);
    if (!cell || !w->cell_start || !w->c || !w->a) {
        free(cell);
        return SOLVER_ENOMEM;
    }
    for (size_t i = 0; i < w->n; i++) {
        long ci[3];
        for (int k = 0; k < 3; k++) {
            ci[k] = cell_coord(w, k, c[3 * i + k]);
            ci[k] = ci[k] < 0 ? 0 : ci[k] >= w->dims[k] ? w->dims[k] - 1 : ci[k];
        }
        cell[i] = cell_index(w, ci[0], ci[1], ci[2]);
        w->cell_start[cell[i] + 1]++;
    }
    for (size_t k = 0; k < ncells; k++)
        w->cell_start[k + 1] += w->cell_start[k];
    /* place: a counting sort that keeps the input order within a cell */
    size_t *fill = malloc(ncells * sizeof *fill);
    if (!fill) {
        free(cell);
        return SOLVER_ENOMEM;
    }
    memcpy(fill, w->cell_start, ncells * sizeof *fill);
    for (size_t i = 0; i < w->n; i++) {
        size_t at = fill[cell[i]]++;
        memcpy(w->c + 3 * at, c + 3 * i, 3 * sizeof *c);
        memcpy(w->a + 3 * at, a + 3 * i, 3 * sizeof *a);
    }
    free(fill);
    free(cell);
    return SOLVER_OK;
}

void solver_rbf_apply(const solver_rbf *w, const double p[3], double out[3])
{
    double x = p[0], y = p[1], z = p[2];
    double r[3];
    for (int k = 0; k < 3; k++)
        r[k] = w->M[3 * k] * x + w->M[3 * k + 1] * y + w->M[3 * k + 2] * z + w->b[k];
    long c[3], lo[3], hi[3];
    for (int k = 0; k < 3; k++) {
        c[k] = cell_coord(w, k, p[k]);
        lo[k] = c[k] - 1 < 0 ? 0 : c[k] - 1;
        hi[k] = c[k] + 1 >= w->dims[k] ? w->dims[k] - 1 : c[k] + 1;
    }
    for (long k = lo[2]; k <= hi[2]; k++)
        for (long j = lo[1]; j <= hi[1]; j++) {
            /* the cells i = lo..hi of a row are contiguous */
            size_t e0 = w->cell_start[cell_index(w, lo[0], j, k)];
            size_t e1 = lo[0] <= hi[0] ? w->cell_start[cell_index(w, hi[0], j, k) + 1] : e0;
            for (size_t e = e0; e < e1; e++) {
                const double *ce = w->c + 3 * e;
                double dx = x - ce[0], dy = y - ce[1], dz = z - ce[2];
                double d2 = dx * dx + dy * dy + dz * dz;
                if (d2 >= w->rc2)
                    continue;
                double g = exp(-d2 * w->inv2s2);
                const double *ae = w->a + 3 * e;
                r[0] += g * ae[0];
                r[1] += g * ae[1];
                r[2] += g * ae[2];
            }
        }
    memcpy(out, r, sizeof r);
}

void solver_rbf_apply_mesh(const solver_rbf *w, solver_mesh *m)
{
    for (size_t i = 0; i < m->nv; i++)
        solver_rbf_apply(w, m->v + 3 * i, m->v + 3 * i);
}

/* Centroid and RMS radius of n points. */
static void centre_scale(const double *p, size_t n, double c[3], double *s)
{
    c[0] = c[1] = c[2] = 0;
    for (size_t i = 0; i < n; i++)
        vm_add(c, c, p + 3 * i);
    vm_scale(c, c, 1.0 / (double)n);
    double s2 = 0;
    for (size_t i = 0; i < n; i++) {
        double d[3];
        vm_sub(d, p + 3 * i, c);
        s2 += vm_dot(d, d);
    }
    *s = sqrt(s2 / (double)n);
}

/* Coincident pairs, or all points in one plane: the system is singular. */
static int check_geometry(const double *p, size_t n, const double c[3], double s, solver_error *err)
{
    double tol2 = (RBF_COINCIDE * s) * (RBF_COINCIDE * s);
    if (!(s > 0)) {
        set_err(err, "all %zu feature points coincide", n);
        return SOLVER_ESINGULAR;
    }
    for (size_t i = 0; i < n; i++)
        for (size_t j = i + 1; j < n; j++) {
            double d[3];
            vm_sub(d, p + 3 * i, p + 3 * j);
            if (vm_dot(d, d) <= tol2) {
                set_err(err, "feature points %zu and %zu coincide (%g %g %g)", i, j, p[3 * i],
                        p[3 * i + 1], p[3 * i + 2]);
                return SOLVER_ESINGULAR;
            }
        }
    double C[9] = {0}, ev[3];
    for (size_t i = 0; i < n; i++) {
        double d[3];
        vm_sub(d, p + 3 * i, c);
        vm_scale(d, d, 1.0 / s);
        for (int r = 0; r < 3; r++)
            for (int q = 0; q < 3; q++)
                C[3 * r + q] += d[r] * d[q] / (double)n;
    }
    if (LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'N', 'U', 3, C, 3, ev) != 0)
        return SOLVER_EINVAL;
    if (!(ev[0] > RBF_FLAT * ev[2])) {
        set_err(err,
                "the %zu feature points lie in one plane (or on one line): the affine part "
                "of W is undetermined",
                n);
        return SOLVER_ESINGULAR;
    }
    return SOLVER_OK;
}

/* Fills the (n + 4)^2 column-major system matrix (both triangles). */
static void fill_system(double *K, const double *p, size_t n, double inv2s2, double lambda,
                        const double c[3], double s)
{
    size_t N = n + 4;
    for (size_t j = 0; j < n; j++) {
        K[j * N + j] = 1.0 + lambda;
        for (size_t i = j + 1; i < n; i++) {
            double d[3];
            vm_sub(d, p + 3 * i, p + 3 * j);
            double g = exp(-vm_dot(d, d) * inv2s2);
            K[j * N + i] = K[i * N + j] = g;
        }
        for (int k = 0; k < 3; k++) {
            double q = (p[3 * j + k] - c[k]) / s;
            K[(n + k) * N + j] = K[j * N + n + k] = q;
        }
        K[(n + 3) * N + j] = K[j * N + n + 3] = 1.0;
    }
}

static double norm1_sym(const double *K, size_t N)
{
    double best = 0;
    for (size_t j = 0; j < N; j++) {
        double s = 0;
        for (size_t i = 0; i < N; i++)
            s += fabs(K[j * N + i]);
        best = fmax(best, s);
    }
    return best;
}

/* Factorises K and solves for B in place (N x 3, column-major). */
static int solve_system(double *K, double *B, size_t N, solver_error *err)
{
    lapack_int *ipiv = malloc(N * sizeof *ipiv);
    if (!ipiv)
        return SOLVER_ENOMEM;
    int rc = SOLVER_OK;
    double anorm = norm1_sym(K, N), rcond = 0;
    lapack_int info = LAPACKE_dsytrf(LAPACK_COL_MAJOR, 'L', (lapack_int)N, K, (lapack_int)N, ipiv);
    if (info == 0)
        info = LAPACKE_dsycon(LAPACK_COL_MAJOR, 'L', (lapack_int)N, K, (lapack_int)N, ipiv, anorm,
                              &rcond);
    if (info < 0) {
        rc = info == LAPACK_WORK_MEMORY_ERROR ? SOLVER_ENOMEM : SOLVER_EINVAL;
        set_err(err, "LAPACK rejected the RBF system (info %d)", (int)info);
        goto out;
    }
    if (info > 0 || !(rcond >= RBF_RCOND_MIN)) {
        rc = SOLVER_ESINGULAR;
        set_err(err,
                "the RBF system is numerically singular (rcond %.3g): lower sigma or raise "
                "lambda",
                rcond);
        goto out;
    }
    info = LAPACKE_dsytrs(LAPACK_COL_MAJOR, 'L', (lapack_int)N, 3, K, (lapack_int)N, ipiv, B,
                          (lapack_int)N);
    if (info != 0) {
        rc = SOLVER_EINVAL;
        set_err(err, "LAPACK rejected the RBF solve (info %d)", (int)info);
    }
out:
    free(ipiv);
    return rc;
}

int solver_rbf_fit(const double *src, const double *dst, size_t n, double sigma, double lambda,
                   solver_rbf **out, solver_error *err)
{
    if (!src || !dst || !out) {
        set_err(err, "solver_rbf_fit: NULL argument");
        return SOLVER_EINVAL;
    }
    if (n < 4) {
        set_err(err, "need at least 4 feature points, got %zu", n);
        return SOLVER_EINVAL;
    }
    if (!(sigma > 0) || !isfinite(sigma) || !(lambda >= 0) || !isfinite(lambda)) {
        set_err(err, "sigma must be > 0 and lambda >= 0 (got %g, %g)", sigma, lambda);
        return SOLVER_EINVAL;
    }
    if (!all_finite(src, 3 * n) || !all_finite(dst, 3 * n)) {
        set_err(err, "a feature point coordinate is not finite");
        return SOLVER_EINVAL;
    }
    double c[3], s;
    centre_scale(src, n, c, &s);
    int rc = check_geometry(src, n, c, s, err);
    if (rc != SOLVER_OK)
        return rc;

    size_t N = n + 4;
    double *K = NULL, *B = NULL, *a = NULL;
    solver_rbf *w = calloc(1, sizeof *w);
    rc = SOLVER_ENOMEM;
    if (!w || !(K = calloc(N * N, sizeof *K)) || !(B = calloc(3 * N, sizeof *B)) ||
        !(a = malloc(3 * n * sizeof *a))) {
        set_err(err, "out of memory for %zu feature points", n);
        goto fail;
    }
    w->n = n;
    w->sigma = sigma;
    w->inv2s2 = 1.0 / (2 * sigma * sigma);
    fill_system(K, src, n, w->inv2s2, lambda, c, s);
    for (size_t i = 0; i < n; i++)
        for (int k = 0; k < 3; k++)
            B[k * N + i] = dst[3 * i + k];
    if ((rc = solve_system(K, B, N, err)) != SOLVER_OK)
        goto fail;
    double suma = 0;
    for (size_t i = 0; i < n; i++)
        for (int k = 0; k < 3; k++) {
            a[3 * i + k] = B[k * N + i];
            suma += fabs(B[k * N + i]);
        }
    /* W(p) = sum_k C_k (p - c)_k / s + C_3 + RBF part, per output axis. */
    for (int r = 0; r < 3; r++) {
        w->b[r] = B[r * N + n + 3];
        for (int k = 0; k < 3; k++) {
            w->M[3 * r + k] = B[r * N + n + k] / s;
            w->b[r] -= w->M[3 * r + k] * c[k];
        }
    }
    if (!all_finite(a, 3 * n) || !all_finite(w->M, 9) || !all_finite(w->b, 3)) {
        rc = SOLVER_ESINGULAR;
        set_err(err, "the RBF solve gave non-finite weights: lower sigma or raise lambda");
        goto fail;
    }
    w->rc2 = suma > RBF_CUTOFF_TOL ? 2 * sigma * sigma * log(suma / RBF_CUTOFF_TOL) : 0;
    if ((rc = build_grid(w, src, a)) != SOLVER_OK) {
        set_err(err, "out of memory for %zu feature points", n);
        goto fail;
    }
    free(K);
    free(B);
    free(a);
    *out = w;
    return SOLVER_OK;
fail:
    free(K);
    free(B);
    free(a);
    solver_rbf_free(w);
    return rc;
}

/* ---- similarity ---- */

int solver_similarity(const double *src, const double *dst, const double *w, size_t n,
                      int with_scale, double R[9], double *s, double t[3])
{
    if (!src || !dst || !R || !s || !t || n < 3)
        return SOLVER_EINVAL;
    double ws = 0, ms[3] = {0, 0, 0}, md[3] = {0, 0, 0};
    for (size_t i = 0; i < n; i++) {
        double wi = w ? w[i] : 1.0;
        if (!(wi >= 0) || !isfinite(wi) || !vm_isfinite3(src + 3 * i) || !vm_isfinite3(dst + 3 * i))
            return SOLVER_EINVAL;
        ws += wi;
        vm_axpy(ms, ms, wi, src + 3 * i);
        vm_axpy(md, md, wi, dst + 3 * i);
    }
    if (!(ws > 0))
        return SOLVER_EINVAL;
    vm_scale(ms, ms, 1.0 / ws);
    vm_scale(md, md, 1.0 / ws);
    /* S = sum w (d - md)(s - ms)^T / ws, and the source variance. */
    double S[9] = {0}, var = 0;
    for (size_t i = 0; i < n; i++) {
        double wi = (w ? w[i] : 1.0) / ws, a[3], b[3];
        vm_sub(a, src + 3 * i, ms);
        vm_sub(b, dst + 3 * i, md);
        var += wi * vm_dot(a, a);
        for (int r = 0; r < 3; r++)
            for (int c = 0; c < 3; c++)
                S[3 * r + c] += wi * b[r] * a[c];
    }
    double U[9], VT[9], D[3], superb[2];
    if (LAPACKE_dgesvd(LAPACK_ROW_MAJOR, 'A', 'A', 3, 3, S, 3, D, U, 3, VT, 3, superb) != 0)
        return SOLVER_ESINGULAR;
    if (!(var > 0) || !(D[0] > 0) || !(D[1] > 1e-10 * D[0]))
        return SOLVER_ESINGULAR;
    double d = vm_mat_det(U) * vm_mat_det(VT) < 0 ? -1.0 : 1.0;
    double Rn[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            Rn[3 * i + j] =
                U[3 * i] * VT[j] + U[3 * i + 1] * VT[3 + j] + d * U[3 * i + 2] * VT[6 + j];
    double sc = with_scale ? (D[0] + D[1] + d * D[2]) / var : 1.0;
    if (!(sc > 0))
        return SOLVER_ESINGULAR;
    double Rm[3];
    vm_mat_mulv(Rm, Rn, ms);
    memcpy(R, Rn, sizeof Rn);
    *s = sc;
    vm_axpy(t, md, -sc, Rm);
    return SOLVER_OK;
}

/* ---- the automatic fit ---- */

void solver_rbft_opts_init(solver_rbft_opts *o)
{
    o->sigma = 0;
    o->lambda = -1;
    o->npoints = 500;
    o->iterations = 10;
    o->with_scale = 1;
    o->use_prior = 0;
    memset(o->prior_R, 0, sizeof o->prior_R);
    o->prior_R[0] = o->prior_R[4] = o->prior_R[8] = 1;
    o->prior_tol = 0.1;
}

/* The current generic -> target map: the similarity, or a fitted W. */
typedef struct xmap {
    double R[9], s, t[3];
    const solver_rbf *w;
} xmap;

static void xmap_apply(const xmap *x, const double p[3], double o[3])
{
    if (x->w) {
        solver_rbf_apply(x->w, p, o);
        return;
    }
    double r[3];
    vm_mat_mulv(r, x->R, p);
    vm_axpy(o, x->t, x->s, r);
}

/* Up to k points of pool (m x 3) by farthest-point sampling, from the point
 * farthest from the pool's centroid. Stops early when the rest coincide with
 * points taken. Writes the points to out (k x 3); returns how many. */
static size_t fps(const double *pool, size_t m, size_t k, double *out, double *mind)
{
    double c[3], s;
    centre_scale(pool, m, c, &s);
    size_t pick = 0;
    double far = -1;
    for (size_t i = 0; i < m; i++) {
        double d = vm_dist(pool + 3 * i, c);
        if (d > far) {
            far = d;
            pick = i;
        }
    }
    for (size_t i = 0; i < m; i++)
        mind[i] = INFINITY;
    size_t got = 0;
    while (got < k) {
        memcpy(out + 3 * got, pool + 3 * pick, 3 * sizeof *pool);
        got++;
        size_t next = 0;
        double best = -1;
        for (size_t i = 0; i < m; i++) {
            double d[3];
            vm_sub(d, pool + 3 * i, pool + 3 * pick);
            double d2 = vm_dot(d, d);
            if (d2 < mind[i])
                mind[i] = d2;
            if (mind[i] > best) {
                best = mind[i];
                next = i;
            }
        }
        if (!(best > 1e-18 * s * s))
            break;
        pick = next;
    }
    return got;
}

/* k spread points on mesh m: from its vertices, plus triangle centroids
 * when the vertices are fewer than 2k. out holds k x 3. Returns the count,
 * or 0 on allocation failure. */
static size_t sample_mesh(const solver_mesh *m, size_t k, double *out)
{
    size_t extra = m->nv < 2 * k ? m->nt : 0, np = m->nv + extra;
    double *pool = malloc(3 * np * sizeof *pool), *mind = malloc(np * sizeof *mind);
    size_t got = 0;
    if (!pool || !mind)
        goto out;
    memcpy(pool, m->v, 3 * m->nv * sizeof *pool);
    for (size_t t = 0; t < extra; t++) {
        double *q = pool + 3 * (m->nv + t);
        const uint32_t *tri = m->t + 3 * t;
        for (int a = 0; a < 3; a++)
            q[a] = (m->v[3 * tri[0] + a] + m->v[3 * tri[1] + a] + m->v[3 * tri[2] + a]) / 3;
    }
    got = fps(pool, np, k, out, mind);
out:
    free(pool);
    free(mind);
    return got;
}

/* Area-weighted centroid and central second moment of a surface. */
static int surface_moments(const solver_mesh *m, double c[3], double C[9])
{
    double A = 0, S1[3] = {0, 0, 0}, S2[9] = {0};
    for (size_t t = 0; t < m->nt; t++) {
        const double *a = m->v + 3 * m->t[3 * t], *b = m->v + 3 * m->t[3 * t + 1],
                     *d = m->v + 3 * m->t[3 * t + 2];
        double ab[3], ad[3], n[3], sum[3];
        vm_sub(ab, b, a);
        vm_sub(ad, d, a);
        vm_cross(n, ab, ad);
        double area = 0.5 * vm_norm(n);
        vm_add(sum, a, b);
        vm_add(sum, sum, d);
        A += area;
        vm_axpy(S1, S1, area / 3, sum);
        /* E[x x^T] over a triangle = (sum v v^T + sum * sum^T) / 12 */
        for (int r = 0; r < 3; r++)
            for (int q = 0; q < 3; q++)
                S2[3 * r + q] +=
                    area / 12 * (a[r] * a[q] + b[r] * b[q] + d[r] * d[q] + sum[r] * sum[q]);
    }
    if (!(A > 0))
        return SOLVER_ESINGULAR;
    vm_scale(c, S1, 1.0 / A);
    for (int r = 0; r < 3; r++)
        for (int q = 0; q < 3; q++)
            C[3 * r + q] = S2[3 * r + q] / A - c[r] * c[q];
    return SOLVER_OK;
}

/* Principal axes (columns of E, ascending variance) and total variance. */
static int principal_axes(const solver_mesh *m, double c[3], double E[9], double *var)
{
    double ev[3];
    int rc = surface_moments(m, c, E);
    if (rc != SOLVER_OK)
        return rc;
    if (LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', 3, E, 3, ev) != 0)
        return SOLVER_ESINGULAR;
    *var = ev[0] + ev[1] + ev[2];
    return *var > 0 ? SOLVER_OK : SOLVER_ESINGULAR;
}

/* Workspace of the automatic fit. */
typedef struct fitws {
    const solver_mesh *generic, *target;
    solver_mesh_index *gix, *tix;
    size_t nf, nq;
    double *f;   /* nf x 3 feature points, generic coordinates */
    double *q;   /* nq x 3 target samples */
    double *src; /* 2 max(nf, nq) x 3 pair buffers */
    double *dst;
    double *disp; /* nf x 3 */
    double *cnt;  /* nf */
} fitws;

/* One symmetric ICP pass for x: pairs features to the target and target
 * samples to the generic (the inverse similarity maps them into generic
 * coordinates, where closest points are the same as after the map). Returns
 * the mean of both directions' distances (target units) and, when refit, a
 * new similarity in x. */
static double icp_pass(fitws *ws, xmap *x, int with_scale, int refit)
{
    size_t np = 0;
    double fsum = 0, bsum = 0;
    for (size_t i = 0; i < ws->nf; i++) {
        double p[3];
        xmap_apply(x, ws->f + 3 * i, p);
        fsum += solver_mesh_closest(ws->tix, p, ws->dst + 3 * np, NULL);
        memcpy(ws->src + 3 * np++, ws->f + 3 * i, 3 * sizeof(double));
    }
    for (size_t j = 0; j < ws->nq; j++) {
        double d[3], z[3];
        vm_sub(d, ws->q + 3 * j, x->t);
        vm_mat_tmulv(z, x->R, d);
        vm_scale(z, z, 1.0 / x->s);
        bsum += x->s * solver_mesh_closest(ws->gix, z, ws->src + 3 * np, NULL);
        memcpy(ws->dst + 3 * np++, ws->q + 3 * j, 3 * sizeof(double));
    }
    if (refit) {
        double R[9], s, t[3];
        if (solver_similarity(ws->src, ws->dst, NULL, np, with_scale, R, &s, t) == SOLVER_OK) {
            memcpy(x->R, R, sizeof R);
            x->s = s;
            vm_copy(x->t, t);
        }
    }
    return 0.5 * (fsum / (double)ws->nf + bsum / (double)ws->nq);
}

/* ICP with scale from rotation R and scale s0, the generic's centroid cg on
 * the target's ct. Writes the result to *x; returns its symmetric distance. */
static double icp_from(fitws *ws, int with_scale, const double R[9], double s0, const double cg[3],
                       const double ct[3], xmap *x)
{
    xmap y = {.s = s0};
    memcpy(y.R, R, sizeof y.R);
    double rc[3];
    vm_mat_mulv(rc, R, cg);
    vm_axpy(y.t, ct, -y.s, rc);
    double score = INFINITY;
    for (int it = 0; it < ICP_ROUNDS; it++) {
        double sc = icp_pass(ws, &y, with_scale, 1);
        if (fabs(score - sc) <= 1e-6 * sc)
            break;
        score = sc;
    }
    *x = y;
    return icp_pass(ws, &y, with_scale, 0);
}

/* Angle between two rotations, radians. */
static double rot_angle(const double A[9], const double B[9])
{
    double t[9];
    vm_mat_tmul(t, A, B);
    double c = 0.5 * (t[0] + t[4] + t[8] - 1);
    return acos(c > 1 ? 1 : c < -1 ? -1 : c);
}

/* From the prior: ICP from it and from it turned by PRIOR_TURN either way
 * about each of its own axes; among the starts within tol of the best
 * distance, the one closest to the prior. */
static void align_from_prior(fitws *ws, const solver_rbft_opts *o, double s0, const double cg[3],
                             const double ct[3], xmap *best)
{
    xmap cand[7];
    double score[7], lo = INFINITY;
    for (int k = 0; k < 7; k++) {
        double R[9], T[9], ax[3] = {0, 0, 0};
        memcpy(R, o->prior_R, sizeof R);
        if (k > 0) {
            ax[(k - 1) / 2] = 1;
            double q[4];
            vm_quat_axis_angle(q, ax, (k & 1 ? 1 : -1) * PRIOR_TURN);
            vm_quat_to_mat(T, q);
            vm_mat_mul(R, o->prior_R, T); /* about the generic's own axis */
        }
        score[k] = icp_from(ws, o->with_scale, R, s0, cg, ct, &cand[k]);
        lo = fmin(lo, score[k]);
    }
    int pick = 0;
    double pick_ang = INFINITY;
    for (int k = 0; k < 7; k++) {
        double a = rot_angle(cand[k].R, o->prior_R);
        if (score[k] <= lo * (1 + o->prior_tol) && a < pick_ang) {
            pick_ang = a;
            pick = k;
        }
    }
    *best = cand[pick];
}

/* Principal axes, four proper sign flips, ICP from each, keeping the best;
 * or the orientation prior (align_from_prior). */
static int initial_alignment(fitws *ws, const solver_rbft_opts *o, xmap *best, solver_error *err)
{
    double cg[3], ct[3], Eg[9], Et[9], vg, vt;
    if (principal_axes(ws->generic, cg, Eg, &vg) != SOLVER_OK ||
        principal_axes(ws->target, ct, Et, &vt) != SOLVER_OK) {
        set_err(err, "a mesh has no area: cannot align the generic bone to the target");
        return SOLVER_ESINGULAR;
    }
    double s0 = o->with_scale ? sqrt(vt / vg) : 1.0;
    if (o->use_prior) {
        align_from_prior(ws, o, s0, cg, ct, best);
        return SOLVER_OK;
    }
    double best_score = INFINITY;
    for (int flip = 0; flip < 8; flip++) {
        double D[3] = {flip & 1 ? -1 : 1, flip & 2 ? -1 : 1, flip & 4 ? -1 : 1}, R[9];
        /* R = Et D Eg^T */
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++)
                R[3 * i + j] = Et[3 * i] * D[0] * Eg[3 * j] + Et[3 * i + 1] * D[1] * Eg[3 * j + 1] +
                               Et[3 * i + 2] * D[2] * Eg[3 * j + 2];
        if (vm_mat_det(R) < 0)
            continue;
        xmap x;
        double score = icp_from(ws, o->with_scale, R, s0, cg, ct, &x);
        if (score < best_score) {
            best_score = score;
            *best = x;
        }
    }
    return SOLVER_OK;
}

/* Barycentric coordinates of q (on or near triangle abc). */
static void barycentric(const double q[3], const double a[3], const double b[3], const double c[3],
                        double l[3])
{
    double ab[3], ac[3], aq[3];
    vm_sub(ab, b, a);
    vm_sub(ac, c, a);
    vm_sub(aq, q, a);
    double d00 = vm_dot(ab, ab), d01 = vm_dot(ab, ac), d11 = vm_dot(ac, ac);
    double r0 = vm_dot(aq, ab), r1 = vm_dot(aq, ac), det = d00 * d11 - d01 * d01;
    if (!(det > 1e-24 * (d00 + d11) * (d00 + d11))) {
        l[0] = l[1] = l[2] = 1.0 / 3;
        return;
    }
    l[1] = (d11 * r0 - d01 * r1) / det;
    l[2] = (d00 * r1 - d01 * r0) / det;
    l[0] = 1 - l[1] - l[2];
}

static size_t nearest_feature(const fitws *ws, const double p[3])
{
    size_t best = 0;
    double bd = INFINITY;
    for (size_t i = 0; i < ws->nf; i++) {
        double d[3];
        vm_sub(d, ws->f + 3 * i, p);
        double d2 = vm_dot(d, d);
        if (d2 < bd) {
            bd = d2;
            best = i;
        }
    }
    return best;
}

/* One pairing round under map x: writes the new targets of the features to
 * ws->dst (nf x 3). */
static int pair_round(fitws *ws, const xmap *x)
{
    for (size_t i = 0; i < ws->nf; i++) {
        double p[3], y[3];
        xmap_apply(x, ws->f + 3 * i, p);
        memcpy(ws->src + 3 * i, p, sizeof p); /* W(p_i) */
        solver_mesh_closest(ws->tix, p, y, NULL);
        vm_sub(ws->disp + 3 * i, y, p);
        ws->cnt[i] = 1;
    }
    solver_mesh *warped = solver_mesh_copy(ws->generic);
    solver_mesh_index *wix = NULL;
    if (!warped)
        return SOLVER_ENOMEM;
    for (size_t v = 0; v < warped->nv; v++)
        xmap_apply(x, warped->v + 3 * v, warped->v + 3 * v);
    int rc = solver_mesh_index_new(warped, &wix);
    if (rc != SOLVER_OK) {
        solver_mesh_free(warped);
        return rc;
    }
    const solver_mesh *g = ws->generic;
    for (size_t j = 0; j < ws->nq; j++) {
        double z[3], l[3], o[3] = {0, 0, 0}, d[3];
        size_t tri;
        solver_mesh_closest(wix, ws->q + 3 * j, z, &tri);
        const uint32_t *t = g->t + 3 * tri;
        barycentric(z, warped->v + 3 * t[0], warped->v + 3 * t[1], warped->v + 3 * t[2], l);
        for (int k = 0; k < 3; k++)
            vm_axpy(o, o, l[k], g->v + 3 * t[k]);
        size_t i = nearest_feature(ws, o);
        vm_sub(d, ws->q + 3 * j, z);
        vm_add(ws->disp + 3 * i, ws->disp + 3 * i, d);
        ws->cnt[i] += 1;
    }
    for (size_t i = 0; i < ws->nf; i++)
        vm_axpy(ws->dst + 3 * i, ws->src + 3 * i, 1.0 / ws->cnt[i], ws->disp + 3 * i);
    solver_mesh_index_free(wix);
    solver_mesh_free(warped);
    return SOLVER_OK;
}

/* Mean distance of each point to its nearest neighbour among p (n x 3). */
static double mean_spacing(const double *p, size_t n)
{
    double sum = 0;
    for (size_t i = 0; i < n; i++) {
        double best = INFINITY;
        for (size_t j = 0; j < n; j++) {
            if (j == i)
                continue;
            double d[3];
            vm_sub(d, p + 3 * i, p + 3 * j);
            best = fmin(best, vm_dot(d, d));
        }
        sum += sqrt(best);
    }
    return n > 1 ? sum / (double)n : 0;
}

static double mesh_diag(const solver_mesh *m)
{
    double lo[3], hi[3];
    solver_mesh_bounds(m, lo, hi);
    return vm_dist(lo, hi);
}

static double auto_sigma(const double *p, size_t n, const solver_mesh *generic)
{
    return fmax(SIGMA_SPACING * mean_spacing(p, n), SIGMA_DIAG * mesh_diag(generic));
}

static bool is_rotation(const double R[9])
{
    if (!all_finite(R, 9))
        return false;
    double t[9];
    vm_mat_tmul(t, R, R);
    for (int i = 0; i < 9; i++)
        if (!(fabs(t[i] - (i % 4 == 0 ? 1.0 : 0.0)) <= PRIOR_ORTHO))
            return false;
    return vm_mat_det(R) > 0;
}

static int check_inputs(const solver_mesh *g, const solver_mesh *t, const solver_rbft_opts *o,
                        const double *lg, const double *lt, size_t nlm, solver_error *err)
{
    const solver_mesh *m[2] = {g, t};
    const char *name[2] = {"generic", "target"};
    for (int k = 0; k < 2; k++) {
        if (!m[k] || m[k]->nv < 4 || m[k]->nt < 1) {
            set_err(err, "the %s mesh needs at least 4 vertices and a triangle", name[k]);
            return SOLVER_EINVAL;
        }
        if (!all_finite(m[k]->v, 3 * m[k]->nv)) {
            set_err(err, "the %s mesh has a non-finite vertex", name[k]);
            return SOLVER_EINVAL;
        }
        for (size_t i = 0; i < 3 * m[k]->nt; i++)
            if (m[k]->t[i] >= m[k]->nv) {
                set_err(err, "%s mesh: triangle %zu indexes vertex %u of %zu", name[k], i / 3,
                        m[k]->t[i], m[k]->nv);
                return SOLVER_EINVAL;
            }
    }
    if (!isfinite(o->sigma) || !isfinite(o->lambda) || o->iterations < 1 || o->npoints < 4) {
        set_err(err, "bad options: sigma %g, lambda %g, iterations %d (>= 1), points %zu (>= 4)",
                o->sigma, o->lambda, o->iterations, o->npoints);
        return SOLVER_EINVAL;
    }
    if (o->use_prior && !is_rotation(o->prior_R)) {
        set_err(err, "prior_R is not a proper rotation (orthonormal within %g, det +1)",
                PRIOR_ORTHO);
        return SOLVER_EINVAL;
    }
    if (!(o->prior_tol >= 0 && o->prior_tol <= 10)) {
        set_err(err, "bad options: prior_tol %g (expected 0 .. 10)", o->prior_tol);
        return SOLVER_EINVAL;
    }
    if (nlm && (!lg || !lt)) {
        set_err(err, "%zu landmarks but no coordinates", nlm);
        return SOLVER_EINVAL;
    }
    return SOLVER_OK;
}

/* Fills rep's residuals at the features and the distances before / after. */
static int finish_report(const fitws *ws, const xmap *sim, const solver_rbf *w, const double *fsrc,
                         const double *fdst, size_t nf, solver_mesh *warped,
                         solver_rbft_report *rep)
{
    double s2 = 0, mx = 0;
    for (size_t i = 0; i < nf; i++) {
        double p[3];
        solver_rbf_apply(w, fsrc + 3 * i, p);
        double d = vm_dist(p, fdst + 3 * i);
        s2 += d * d;
        mx = fmax(mx, d);
    }
    rep->feature_rms = sqrt(s2 / (double)nf);
    rep->feature_max = mx;
    memcpy(rep->R, sim->R, sizeof sim->R);
    rep->scale = sim->s;
    vm_copy(rep->t, sim->t);
    solver_mesh *aligned = solver_mesh_copy(ws->generic);
    if (!aligned)
        return SOLVER_ENOMEM;
    solver_mesh_transform(aligned, sim->R, sim->s, sim->t);
    solver_mesh_index *aix = NULL, *wix = NULL;
    int rc = solver_mesh_distance(aligned, ws->tix, &rep->before);
    if (rc == SOLVER_OK)
        rc = solver_mesh_distance(warped, ws->tix, &rep->after);
    if (rc == SOLVER_OK)
        rc = solver_mesh_index_new(aligned, &aix);
    if (rc == SOLVER_OK)
        rc = solver_mesh_index_new(warped, &wix);
    if (rc == SOLVER_OK)
        rc = solver_mesh_distance(ws->target, aix, &rep->before_back);
    if (rc == SOLVER_OK)
        rc = solver_mesh_distance(ws->target, wix, &rep->after_back);
    rep->sym_mean = 0.5 * (rep->after.mean + rep->after_back.mean);
    rep->sym_max = fmax(rep->after.max, rep->after_back.max);
    solver_mesh_index_free(wix);
    solver_mesh_index_free(aix);
    solver_mesh_free(aligned);
    return rc;
}

static void fitws_fini(fitws *ws)
{
    solver_mesh_index_free(ws->gix);
    solver_mesh_index_free(ws->tix);
    free(ws->f);
    free(ws->q);
    free(ws->src);
    free(ws->dst);
    free(ws->disp);
    free(ws->cnt);
}

static int fitws_init(fitws *ws, const solver_mesh *g, const solver_mesh *t, size_t k)
{
    memset(ws, 0, sizeof *ws);
    ws->generic = g;
    ws->target = t;
    int rc = solver_mesh_index_new(t, &ws->tix);
    if (rc == SOLVER_OK)
        rc = solver_mesh_index_new(g, &ws->gix);
    if (rc != SOLVER_OK)
        return rc;
    ws->f = malloc(3 * k * sizeof *ws->f);
    ws->q = malloc(3 * k * sizeof *ws->q);
    ws->src = malloc(6 * k * sizeof *ws->src);
    ws->dst = malloc(6 * k * sizeof *ws->dst);
    ws->disp = malloc(3 * k * sizeof *ws->disp);
    ws->cnt = malloc(k * sizeof *ws->cnt);
    if (!ws->f || !ws->q || !ws->src || !ws->dst || !ws->disp || !ws->cnt)
        return SOLVER_ENOMEM;
    return SOLVER_OK;
}

/* The automatic pairing: writes the final W, the similarity and the last
 * pairs (features in ws->f, their targets in ws->dst). */
static int fit_auto(fitws *ws, const solver_rbft_opts *o, xmap *sim, solver_rbf **wout,
                    solver_rbft_report *rep, solver_error *err)
{
    ws->nf = sample_mesh(ws->generic, o->npoints, ws->f);
    ws->nq = sample_mesh(ws->target, o->npoints, ws->q);
    if (ws->nf < 4 || ws->nq < 4) {
        set_err(err, "could not sample 4 distinct points on each mesh");
        return ws->nf && ws->nq ? SOLVER_ESINGULAR : SOLVER_ENOMEM;
    }
    int rc = initial_alignment(ws, o, sim, err);
    if (rc != SOLVER_OK)
        return rc;
    double sigma = o->sigma > 0 ? o->sigma : auto_sigma(ws->f, ws->nf, ws->generic);
    double lambda = o->lambda >= 0 ? o->lambda : LAMBDA_AUTO;
    xmap cur = *sim;
    solver_rbf *w = NULL;
    for (int it = 0; it < o->iterations; it++) {
        if ((rc = pair_round(ws, &cur)) != SOLVER_OK) {
            set_err(err, "out of memory in the pairing round %d", it + 1);
            goto fail;
        }
        /* coarse to fine: over the first half of the rounds sigma shrinks
         * geometrically from SIGMA_COARSE times the final width to it */
        double half = 0.5 * o->iterations, sk = sigma;
        if (it < half)
            sk = sigma * pow(SIGMA_COARSE, 1.0 - it / half);
        solver_rbf *nw = NULL;
        if ((rc = solver_rbf_fit(ws->f, ws->dst, ws->nf, sk, lambda, &nw, err)) != SOLVER_OK)
            goto fail;
        solver_rbf_free(w);
        w = nw;
        cur.w = w;
    }
    rep->sigma = sigma;
    rep->lambda = lambda;
    rep->iterations = o->iterations;
    rep->nfeatures = ws->nf;
    *wout = w;
    return SOLVER_OK;
fail:
    solver_rbf_free(w);
    return rc;
}

static int fit_landmarks(fitws *ws, const double *lg, const double *lt, size_t nlm,
                         const solver_rbft_opts *o, xmap *sim, solver_rbf **wout,
                         solver_rbft_report *rep, solver_error *err)
{
    int rc = solver_similarity(lg, lt, NULL, nlm, o->with_scale, sim->R, &sim->s, sim->t);
    if (rc != SOLVER_OK) {
        set_err(err, "the %zu landmarks give no similarity (fewer than 3, collinear or not finite)",
                nlm);
        return rc;
    }
    double sigma = o->sigma > 0 ? o->sigma : auto_sigma(lg, nlm, ws->generic);
    double lambda = o->lambda >= 0 ? o->lambda : 0;
    if ((rc = solver_rbf_fit(lg, lt, nlm, sigma, lambda, wout, err)) != SOLVER_OK)
        return rc;
    rep->sigma = sigma;
    rep->lambda = lambda;
    rep->iterations = 0;
    rep->nfeatures = nlm;
    return SOLVER_OK;
}

int solver_rbft(const solver_mesh *generic, const solver_mesh *target, const double *lm_generic,
                const double *lm_target, size_t nlm, const solver_rbft_opts *o, solver_rbf **w,
                solver_mesh **warped, solver_rbft_report *rep, solver_error *err)
{
    solver_rbft_opts def;
    if (!o) {
        solver_rbft_opts_init(&def);
        o = &def;
    }
    int rc = check_inputs(generic, target, o, lm_generic, lm_target, nlm, err);
    if (rc != SOLVER_OK)
        return rc;
    fitws ws;
    solver_rbf *W = NULL;
    solver_mesh *out = NULL;
    solver_rbft_report r;
    memset(&r, 0, sizeof r);
    xmap sim = {.s = 1};
    size_t k = nlm > o->npoints ? nlm : o->npoints;
    if ((rc = fitws_init(&ws, generic, target, k)) != SOLVER_OK) {
        set_err(err, "out of memory indexing the meshes");
        goto fail;
    }
    if (nlm)
        rc = fit_landmarks(&ws, lm_generic, lm_target, nlm, o, &sim, &W, &r, err);
    else
        rc = fit_auto(&ws, o, &sim, &W, &r, err);
    if (rc != SOLVER_OK)
        goto fail;
    rc = SOLVER_ENOMEM;
    if (!(out = solver_mesh_copy(generic))) {
        set_err(err, "out of memory copying the generic mesh");
        goto fail;
    }
    solver_rbf_apply_mesh(W, out);
    rc = nlm ? finish_report(&ws, &sim, W, lm_generic, lm_target, nlm, out, &r)
             : finish_report(&ws, &sim, W, ws.f, ws.dst, ws.nf, out, &r);
    if (rc != SOLVER_OK) {
        set_err(err, "out of memory measuring the surface distance");
        goto fail;
    }
    if (o->use_prior && !nlm)
        r.prior_deg = rot_angle(sim.R, o->prior_R) * 180 / M_PI;
    fitws_fini(&ws);
    if (rep)
        *rep = r;
    if (warped)
        *warped = out;
    else
        solver_mesh_free(out);
    if (w)
        *w = W;
    else
        solver_rbf_free(W);
    return SOLVER_OK;
fail:
    fitws_fini(&ws);
    solver_mesh_free(out);
    solver_rbf_free(W);
    return rc;
}
