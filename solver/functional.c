/* functional.c - SCoRE, SARA and their marker-only variants (functional.h).
 *
 * DESIGN. SCoRE and SARA share one linear system: per frame the rows
 * [R_p, -R_c] x = t_c - t_p with x = (c_p, c_c). It is decomposed once by
 * LAPACKE dgesvd (right singular vectors only); the least-squares solution
 * is x = sum_k v_k (v_k . A^T b) / s_k^2 over the kept singular vectors, all
 * six for SCoRE, the first five for SARA, whose sixth vector is the axis
 * in both frames. The marker variants reduce to small symmetric systems
 * (centred sphere and circle fits) solved by dsyev. */
#include "functional.h"
#include "vecmath.h"

#include <lapacke.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define DEG (M_PI / 180.0)

static int fail_with(solver_error *err, int code, const char *fmt, ...)
{
    if (err) {
        memset(err, 0, sizeof *err);
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof err->msg, fmt, ap);
        va_end(ap);
    }
    return code;
}

static bool finite_n(const double *v, size_t n)
{
    for (size_t i = 0; i < n; i++)
        if (!isfinite(v[i]))
            return false;
    return true;
}

static bool pose_ok(const double *R, const double *t) { return finite_n(R, 9) && finite_n(t, 3); }

/* Q = Rp^T Rc: the child's rotation in the parent frame. */
static void rel_rot(double Q[9], const double *Rp, const double *Rc) { vm_mat_tmul(Q, Rp, Rc); }

/* ---- SCoRE / SARA core ---- */

typedef struct pose_sys {
    size_t n;      /* frames used */
    double s[6];   /* singular values, descending */
    double vt[36]; /* V^T, row k = v_k (row-major) */
    double atb[6]; /* A^T b */
} pose_sys;

static int pose_sys_build(const double *Rp, const double *tp, const double *Rc, const double *tc,
                          size_t n, pose_sys *ps, solver_error *err)
{
    size_t used = 0;
    for (size_t i = 0; i < n; i++)
        if (pose_ok(Rp + 9 * i, tp + 3 * i) && pose_ok(Rc + 9 * i, tc + 3 * i))
            used++;
    if (used < SOLVER_FUNC_MIN_FRAMES)
        return fail_with(err, SOLVER_ESINGULAR, "%zu frames with both segments posed, need %d",
                         used, SOLVER_FUNC_MIN_FRAMES);
    size_t rows = 3 * used;
    double *A = malloc(rows * 6 * sizeof *A); /* column-major rows x 6 */
    double *work = NULL;
    if (!A)
        return fail_with(err, SOLVER_ENOMEM, "out of memory (%zu frames)", used);
    memset(ps, 0, sizeof *ps);
    size_t r = 0;
    for (size_t i = 0; i < n; i++) {
        const double *P = Rp + 9 * i, *C = Rc + 9 * i;
        if (!pose_ok(P, tp + 3 * i) || !pose_ok(C, tc + 3 * i))
            continue;
        for (int k = 0; k < 3; k++, r++) {
            double b = tc[3 * i + k] - tp[3 * i + k];
            for (int j = 0; j < 3; j++) {
                A[j * rows + r] = P[k * 3 + j];
                A[(j + 3) * rows + r] = -C[k * 3 + j];
                ps->atb[j] += P[k * 3 + j] * b;
                ps->atb[j + 3] -= C[k * 3 + j] * b;
            }
        }
    }
    double vt_col[36], superb[5], wq;
    lapack_int info = LAPACKE_dgesvd_work(LAPACK_COL_MAJOR, 'N', 'A', (lapack_int)rows, 6, A,
                                          (lapack_int)rows, ps->s, NULL, 1, vt_col, 6, &wq, -1);
    (void)superb;
    if (info != 0) {
        free(A);
        return fail_with(err, SOLVER_EINVAL, "dgesvd workspace query failed (info %d)", (int)info);
    }
    lapack_int lwork = (lapack_int)wq;
    work = malloc((size_t)lwork * sizeof *work);
    if (!work) {
        free(A);
        return fail_with(err, SOLVER_ENOMEM, "out of memory (dgesvd work)");
    }
    info = LAPACKE_dgesvd_work(LAPACK_COL_MAJOR, 'N', 'A', (lapack_int)rows, 6, A, (lapack_int)rows,
                               ps->s, NULL, 1, vt_col, 6, work, lwork);
    free(work);
    free(A);
    if (info < 0)
        return fail_with(err, SOLVER_EINVAL, "dgesvd argument %d", (int)-info);
    if (info > 0)
        return fail_with(err, SOLVER_ESINGULAR, "dgesvd did not converge");
    for (int k = 0; k < 6; k++)
        for (int j = 0; j < 6; j++)
            ps->vt[k * 6 + j] = vt_col[j * 6 + k];
    ps->n = used;
    return 0;
}

/* x = sum_{k < keep} v_k (v_k . A^T b) / s_k^2 */
static void pose_sys_solve(const pose_sys *ps, int keep, double x[6])
{
    memset(x, 0, 6 * sizeof *x);
    for (int k = 0; k < keep; k++) {
        const double *v = ps->vt + 6 * k;
        double d = 0;
        for (int j = 0; j < 6; j++)
            d += v[j] * ps->atb[j];
        d /= ps->s[k] * ps->s[k];
        for (int j = 0; j < 6; j++)
            x[j] += d * v[j];
    }
}

/* RMS of |R_p c_p + t_p - R_c c_c - t_c| over the usable frames. */
static double pose_rms(const double *Rp, const double *tp, const double *Rc, const double *tc,
                       size_t n, const double cp[3], const double cc[3])
{
    double sum = 0;
    size_t used = 0;
    for (size_t i = 0; i < n; i++) {
        if (!pose_ok(Rp + 9 * i, tp + 3 * i) || !pose_ok(Rc + 9 * i, tc + 3 * i))
            continue;
        double a[3], b[3], d[3];
        vm_mat_mulv(a, Rp + 9 * i, cp);
        vm_add(a, a, tp + 3 * i);
        vm_mat_mulv(b, Rc + 9 * i, cc);
        vm_add(b, b, tc + 3 * i);
        vm_sub(d, a, b);
        sum += vm_dot(d, d);
        used++;
    }
    return used ? sqrt(sum / (double)used) : NAN;
}

static size_t first_ok(const double *Rp, const double *tp, const double *Rc, const double *tc,
                       size_t n)
{
    for (size_t i = 0; i < n; i++)
        if (pose_ok(Rp + 9 * i, tp + 3 * i) && pose_ok(Rc + 9 * i, tc + 3 * i))
            return i;
    return n;
}

void solver_func_limits_init(solver_func_limits *lim)
{
    lim->min_rom_deg = SOLVER_FUNC_MIN_ROM_DEG;
    lim->min_rom2_deg = SOLVER_FUNC_MIN_ROM2_DEG;
    lim->max_cond = SOLVER_FUNC_MAX_COND;
}

static int sym3_eig(const double S[9], double w[3], double V[9]);

/* Rotation vector (rad) of the rotation D (row-major). */
static void rot_vector(double v[3], const double D[9])
{
    double q[4];
    vm_mat_to_quat(q, D);
    double sg = q[3] < 0 ? -1 : 1;
    double s = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    double a = 2 * atan2(s, sg * q[3]);
    double k = s > 1e-12 ? sg * a / s : 2;
    vm_set(v, k * q[0], k * q[1], k * q[2]);
}

/* The largest angle of a frame's relative rotation from the first usable
 * frame's (*rom, rad), and the range of the rotation vectors (from that
 * frame) along their second principal direction (*rom2, rad). Motion about
 * one axis only has *rom2 near 0: the centre's position along that axis is
 * then set by skin motion and noise, not by the joint. */
static int score_rom(const double *Rp, const double *tp, const double *Rc, const double *tc,
                     size_t n, double *rom, double *rom2)
{
    size_t i0 = first_ok(Rp, tp, Rc, tc, n), used = 0;
    double Q0[9], mean[3] = {0, 0, 0}, S[9] = {0}, e2[3] = {0, 0, 0};
    double lo = INFINITY, hi = -INFINITY, amax = 0;
    rel_rot(Q0, Rp + 9 * i0, Rc + 9 * i0);
    for (int pass = 0; pass < 3; pass++) {
        for (size_t i = i0; i < n; i++) {
            if (!pose_ok(Rp + 9 * i, tp + 3 * i) || !pose_ok(Rc + 9 * i, tc + 3 * i))
                continue;
            double Q[9], D[9], v[3];
            rel_rot(Q, Rp + 9 * i, Rc + 9 * i);
            vm_mat_tmul(D, Q0, Q);
            rot_vector(v, D);
            if (pass == 0) {
                if (vm_norm(v) > amax)
                    amax = vm_norm(v);
                vm_add(mean, mean, v);
                used++;
            } else if (pass == 1) {
                vm_sub(v, v, mean);
                for (int r = 0; r < 3; r++)
                    for (int c = 0; c < 3; c++)
                        S[3 * r + c] += v[r] * v[c];
            } else {
                double d = vm_dot(v, e2);
                lo = d < lo ? d : lo;
                hi = d > hi ? d : hi;
            }
        }
        if (pass == 0)
            vm_scale(mean, mean, used ? 1.0 / (double)used : 0);
        if (pass == 1) {
            double w[3], V[9];
            int rc = sym3_eig(S, w, V);
            if (rc != 0)
                return rc;
            vm_set(e2, V[1], V[4], V[7]); /* w ascending: column 1 is the middle one */
        }
    }
    *rom = amax;
    *rom2 = hi >= lo ? hi - lo : 0;
    return 0;
}

int solver_score(const double *Rp, const double *tp, const double *Rc, const double *tc, size_t n,
                 solver_func_result *out, solver_error *err)
{
    solver_func_limits lim;
    solver_func_limits_init(&lim);
    return solver_score_limits(Rp, tp, Rc, tc, n, &lim, out, err);
}

int solver_score_limits(const double *Rp, const double *tp, const double *Rc, const double *tc,
                        size_t n, const solver_func_limits *lim, solver_func_result *out,
                        solver_error *err)
{
    if (!Rp || !tp || !Rc || !tc || !lim || !out)
        return fail_with(err, SOLVER_EINVAL, "NULL argument");
    pose_sys ps;
    int rc = pose_sys_build(Rp, tp, Rc, tc, n, &ps, err);
    if (rc != 0)
        return rc;
    double rom, rom2;
    rc = score_rom(Rp, tp, Rc, tc, n, &rom, &rom2);
    if (rc != 0)
        return fail_with(err, rc, "eigen-decomposition of the rotations failed");
    double cond = ps.s[5] > 0 ? ps.s[0] / ps.s[5] : INFINITY;
    if (rom < lim->min_rom_deg * DEG)
        return fail_with(err, SOLVER_ESINGULAR,
                         "range of motion %.1f deg over %zu frames, need %.0f deg", rom / DEG, ps.n,
                         lim->min_rom_deg);
    if (!(cond <= lim->max_cond))
        return fail_with(err, SOLVER_ESINGULAR,
                         "condition number %.3g over %.0f (%.1f deg of motion, about one axis "
                         "only? a hinge needs SARA)",
                         cond, lim->max_cond, rom / DEG);
    if (rom2 < lim->min_rom2_deg * DEG)
        return fail_with(err, SOLVER_ESINGULAR,
                         "motion mostly about one axis: %.1f deg in all, %.1f deg about a second "
                         "axis, need %.0f deg (add abduction and circumduction)",
                         rom / DEG, rom2 / DEG, lim->min_rom2_deg);
    double x[6];
    pose_sys_solve(&ps, 6, x);
    solver_func_result r;
    vm_copy(r.c_parent, x);
    vm_copy(r.c_child, x + 3);
    r.axis_parent[0] = r.axis_parent[1] = r.axis_parent[2] = NAN;
    vm_copy(r.axis_child, r.axis_parent);
    r.rms_mm = pose_rms(Rp, tp, Rc, tc, n, r.c_parent, r.c_child);
    r.rom_deg = rom / DEG;
    r.rom2_deg = rom2 / DEG;
    r.cond = cond;
    r.nframes = ps.n;
    *out = r;
    return 0;
}

/* Signed angle (rad) of rotation D about unit axis a (D's own axis ~ +-a). */
static double angle_about(const double D[9], const double a[3])
{
    double q[4];
    vm_mat_to_quat(q, D);
    double s = q[0] * a[0] + q[1] * a[1] + q[2] * a[2];
    return 2 * atan2(s, q[3]);
}

int solver_sara(const double *Rp, const double *tp, const double *Rc, const double *tc, size_t n,
                const double ref[3], solver_func_result *out, solver_error *err)
{
    if (!Rp || !tp || !Rc || !tc || !out)
        return fail_with(err, SOLVER_EINVAL, "NULL argument");
    pose_sys ps;
    int rc = pose_sys_build(Rp, tp, Rc, tc, n, &ps, err);
    if (rc != 0)
        return rc;
    double cond = ps.s[4] > 0 ? ps.s[0] / ps.s[4] : INFINITY;
    double ap[3], ac[3];
    vm_copy(ap, ps.vt + 30);
    vm_copy(ac, ps.vt + 33);
    if (vm_normalize(ap) < 1e-6 || vm_normalize(ac) < 1e-6)
        return fail_with(err, SOLVER_ESINGULAR, "no common axis in the two frames");
    if (ap[2] < 0) {
        vm_scale(ap, ap, -1);
        vm_scale(ac, ac, -1);
    }
    size_t i0 = first_ok(Rp, tp, Rc, tc, n);
    double Q0[9], lo = 0, hi = 0;
    rel_rot(Q0, Rp + 9 * i0, Rc + 9 * i0);
    for (size_t i = i0; i < n; i++) {
        if (!pose_ok(Rp + 9 * i, tp + 3 * i) || !pose_ok(Rc + 9 * i, tc + 3 * i))
            continue;
        double Q[9], D[9];
        rel_rot(Q, Rp + 9 * i, Rc + 9 * i);
        vm_mat_tmul(D, Q0, Q); /* child frame */
        double a = angle_about(D, ac);
        lo = a < lo ? a : lo;
        hi = a > hi ? a : hi;
    }
    double rom = hi - lo;
    if (rom < SOLVER_FUNC_MIN_ROM_DEG * DEG)
        return fail_with(err, SOLVER_ESINGULAR,
                         "rotation about the axis spans %.1f deg over %zu frames, need %.0f deg",
                         rom / DEG, ps.n, SOLVER_FUNC_MIN_ROM_DEG);
    if (!(cond <= SOLVER_FUNC_MAX_COND))
        return fail_with(err, SOLVER_ESINGULAR, "condition number %.3g over %.0f", cond,
                         SOLVER_FUNC_MAX_COND);
    double x[6];
    pose_sys_solve(&ps, 5, x);
    /* Moving along the axis keeps both sides equal: x + s (ap, ac) with
     * R_p ap = R_c ac. Pick s for the point nearest ref. */
    if (ref && vm_isfinite3(ref)) {
        double d[3];
        vm_sub(d, ref, x);
        double s = vm_dot(d, ap);
        vm_axpy(x, x, s, ap);
        vm_axpy(x + 3, x + 3, s, ac);
    }
    solver_func_result r;
    vm_copy(r.c_parent, x);
    vm_copy(r.c_child, x + 3);
    vm_copy(r.axis_parent, ap);
    vm_copy(r.axis_child, ac);
    r.rms_mm = pose_rms(Rp, tp, Rc, tc, n, r.c_parent, r.c_child);
    r.rom_deg = rom / DEG;
    r.rom2_deg = NAN;
    r.cond = cond;
    r.nframes = ps.n;
    *out = r;
    return 0;
}

/* ---- marker variants ---- */

/* Child markers in the parent frame: y[i][j] (NaN where missing or the
 * parent is not posed). Returns frames with at least one marker. */
static size_t to_parent(const double *Rp, const double *tp, const double *xyz, size_t n, size_t m,
                        double *y)
{
    size_t used = 0;
    for (size_t i = 0; i < n; i++) {
        bool any = false, ok = pose_ok(Rp + 9 * i, tp + 3 * i);
        for (size_t j = 0; j < m; j++) {
            const double *x = xyz + 3 * (i * m + j);
            double *o = y + 3 * (i * m + j);
            if (!ok || !vm_isfinite3(x)) {
                o[0] = o[1] = o[2] = NAN;
                continue;
            }
            double d[3];
            vm_sub(d, x, tp + 3 * i);
            vm_mat_tmulv(o, Rp + 9 * i, d);
            any = true;
        }
        used += any;
    }
    return used;
}

/* Per-marker means of y over frames, and per-marker counts. */
static void marker_means(const double *y, size_t n, size_t m, double *mean, size_t *cnt)
{
    memset(mean, 0, 3 * m * sizeof *mean);
    memset(cnt, 0, m * sizeof *cnt);
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < m; j++) {
            const double *v = y + 3 * (i * m + j);
            if (!vm_isfinite3(v))
                continue;
            vm_add(mean + 3 * j, mean + 3 * j, v);
            cnt[j]++;
        }
    for (size_t j = 0; j < m; j++)
        if (cnt[j])
            vm_scale(mean + 3 * j, mean + 3 * j, 1.0 / (double)cnt[j]);
}

/* Eigen-decomposition of a symmetric 3x3 (ascending eigenvalues w, column k
 * of the row-major V the eigenvector of w[k]). */
static int sym3_eig(const double S[9], double w[3], double V[9])
{
    double a[9];
    memcpy(a, S, sizeof a);
    lapack_int info = LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', 3, a, 3, w);
    if (info != 0)
        return info < 0 ? SOLVER_EINVAL : SOLVER_ESINGULAR;
    memcpy(V, a, sizeof a);
    return 0;
}

typedef struct mk_ws {
    double *y, *mean;
    size_t *cnt;
} mk_ws;

static void mk_ws_free(mk_ws *w)
{
    free(w->y);
    free(w->mean);
    free(w->cnt);
}

static int mk_ws_init(mk_ws *w, const double *Rp, const double *tp, const double *xyz, size_t n,
                      size_t m, size_t *used, solver_error *err)
{
    memset(w, 0, sizeof *w);
    w->y = malloc(3 * n * m * sizeof *w->y + 1);
    w->mean = malloc(3 * m * sizeof *w->mean + 1);
    w->cnt = malloc(m * sizeof *w->cnt + 1);
    if (!w->y || !w->mean || !w->cnt) {
        mk_ws_free(w);
        return fail_with(err, SOLVER_ENOMEM, "out of memory (%zu frames, %zu markers)", n, m);
    }
    *used = to_parent(Rp, tp, xyz, n, m, w->y);
    if (*used < SOLVER_FUNC_MIN_FRAMES) {
        mk_ws_free(w);
        return fail_with(err, SOLVER_ESINGULAR,
                         "%zu frames with the parent posed and a child marker seen, need %d", *used,
                         SOLVER_FUNC_MIN_FRAMES);
    }
    marker_means(w->y, n, m, w->mean, w->cnt);
    return 0;
}

int solver_sphere_centre(const double *Rp, const double *tp, const double *xyz, size_t n, size_t m,
                         solver_func_result *out, solver_error *err)
{
    if (!Rp || !tp || !xyz || !out || m == 0)
        return fail_with(err, SOLVER_EINVAL, "NULL argument or no marker");
    mk_ws w;
    size_t used;
    int rc = mk_ws_init(&w, Rp, tp, xyz, n, m, &used, err);
    if (rc != 0)
        return rc;
    /* Per marker |y|^2 - 2 y.c = r^2 - |c|^2; centred: 2 (y - ybar).c =
     * |y|^2 - mean |y|^2. Normal equations M c = g. */
    double *msq = calloc(m + 1, sizeof *msq);
    if (!msq) {
        rc = fail_with(err, SOLVER_ENOMEM, "out of memory");
        goto fail;
    }
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < m; j++) {
            const double *v = w.y + 3 * (i * m + j);
            if (vm_isfinite3(v))
                msq[j] += vm_dot(v, v) / (double)w.cnt[j];
        }
    double M[9] = {0}, g[3] = {0};
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < m; j++) {
            const double *v = w.y + 3 * (i * m + j);
            if (!vm_isfinite3(v))
                continue;
            double d[3];
            vm_sub(d, v, w.mean + 3 * j);
            double rhs = vm_dot(v, v) - msq[j];
            for (int a = 0; a < 3; a++) {
                for (int b = 0; b < 3; b++)
                    M[a * 3 + b] += 4 * d[a] * d[b];
                g[a] += 2 * d[a] * rhs;
            }
        }
    double ev[3], V[9];
    if ((rc = sym3_eig(M, ev, V)) != 0) {
        fail_with(err, rc, "eigen-decomposition of the marker scatter failed");
        goto fail;
    }
    double cond = ev[0] > 0 ? sqrt(ev[2] / ev[0]) : INFINITY;
    double c[3] = {0, 0, 0};
    for (int k = 0; k < 3 && ev[0] > 0; k++) {
        double vk[3] = {V[k], V[3 + k], V[6 + k]};
        vm_axpy(c, c, vm_dot(vk, g) / ev[k], vk);
    }
    /* residual and range of motion */
    double sum = 0, rom = 0;
    size_t cntr = 0;
    for (size_t j = 0; j < m; j++) {
        double r = 0, first[3] = {NAN, NAN, NAN};
        for (size_t i = 0; i < n; i++) {
            const double *v = w.y + 3 * (i * m + j);
            if (vm_isfinite3(v))
                r += vm_dist(v, c) / (double)w.cnt[j];
        }
        for (size_t i = 0; i < n; i++) {
            const double *v = w.y + 3 * (i * m + j);
            if (!vm_isfinite3(v))
                continue;
            double d[3];
            vm_sub(d, v, c);
            double e = vm_norm(d) - r;
            sum += e * e;
            cntr++;
            vm_normalize(d);
            if (!vm_isfinite3(first)) {
                vm_copy(first, d);
                continue;
            }
            double cs = vm_dot(first, d);
            double a = acos(cs > 1 ? 1 : cs < -1 ? -1 : cs);
            rom = a > rom ? a : rom;
        }
    }
    if (rom < SOLVER_FUNC_MIN_ROM_DEG * DEG) {
        rc = fail_with(err, SOLVER_ESINGULAR,
                       "the child markers swing %.1f deg about the centre over %zu frames, need "
                       "%.0f deg",
                       rom / DEG, used, SOLVER_FUNC_MIN_ROM_DEG);
        goto fail;
    }
    if (!(cond <= SOLVER_FUNC_MAX_COND)) {
        rc = fail_with(err, SOLVER_ESINGULAR,
                       "condition number %.3g over %.0f (the markers move in a plane: a hinge?)",
                       cond, SOLVER_FUNC_MAX_COND);
        goto fail;
    }
    solver_func_result res;
    vm_copy(res.c_parent, c);
    res.c_child[0] = res.c_child[1] = res.c_child[2] = NAN;
    vm_copy(res.axis_parent, res.c_child);
    vm_copy(res.axis_child, res.c_child);
    res.rms_mm = cntr ? sqrt(sum / (double)cntr) : NAN;
    res.rom_deg = rom / DEG;
    res.rom2_deg = NAN;
    res.cond = cond;
    res.nframes = used;
    *out = res;
    rc = 0;
fail:
    free(msq);
    mk_ws_free(&w);
    return rc;
}

/* Circle of marker j in the plane normal to n through its mean: centre
 * (3-D, parent frame), radius, RMS distance from the circle and the range of
 * angle about n. Returns false when the marker has too few frames. */
static bool fit_circle(const mk_ws *w, size_t n, size_t m, size_t j, const double nrm[3],
                       double centre[3], double *sumsq, size_t *cnt, double *range)
{
    if (w->cnt[j] < 3)
        return false;
    double e1[3], e2[3], t[3] = {1, 0, 0};
    if (fabs(nrm[0]) > 0.8)
        vm_set(t, 0, 1, 0);
    vm_cross(e1, nrm, t);
    vm_normalize(e1);
    vm_cross(e2, nrm, e1);
    const double *mu = w->mean + 3 * j;
    /* centred Kasa fit: 2 (u - ubar).c = |u|^2 - mean |u|^2, u about mu */
    double msq = 0;
    for (size_t i = 0; i < n; i++) {
        const double *v = w->y + 3 * (i * m + j);
        if (!vm_isfinite3(v))
            continue;
        double d[3];
        vm_sub(d, v, mu);
        double u0 = vm_dot(d, e1), u1 = vm_dot(d, e2);
        msq += (u0 * u0 + u1 * u1) / (double)w->cnt[j];
    }
    double a00 = 0, a01 = 0, a11 = 0, g0 = 0, g1 = 0;
    for (size_t i = 0; i < n; i++) {
        const double *v = w->y + 3 * (i * m + j);
        if (!vm_isfinite3(v))
            continue;
        double d[3];
        vm_sub(d, v, mu);
        double u0 = vm_dot(d, e1), u1 = vm_dot(d, e2), rhs = u0 * u0 + u1 * u1 - msq;
        a00 += 4 * u0 * u0;
        a01 += 4 * u0 * u1;
        a11 += 4 * u1 * u1;
        g0 += 2 * u0 * rhs;
        g1 += 2 * u1 * rhs;
    }
    double det = a00 * a11 - a01 * a01;
    if (!(fabs(det) > 1e-12 * (a00 * a11 + 1e-300)))
        return false;
    double c0 = (a11 * g0 - a01 * g1) / det, c1 = (a00 * g1 - a01 * g0) / det;
    vm_copy(centre, mu);
    vm_axpy(centre, centre, c0, e1);
    vm_axpy(centre, centre, c1, e2);
    double r = 0;
    for (size_t i = 0; i < n; i++) {
        const double *v = w->y + 3 * (i * m + j);
        if (!vm_isfinite3(v))
            continue;
        double d[3];
        vm_sub(d, v, mu);
        r += hypot(vm_dot(d, e1) - c0, vm_dot(d, e2) - c1) / (double)w->cnt[j];
    }
    double prev = NAN, acc = 0, lo = 0, hi = 0;
    for (size_t i = 0; i < n; i++) {
        const double *v = w->y + 3 * (i * m + j);
        if (!vm_isfinite3(v))
            continue;
        double d[3];
        vm_sub(d, v, centre);
        double h = vm_dot(d, nrm), p0 = vm_dot(d, e1), p1 = vm_dot(d, e2);
        double rr = hypot(p0, p1) - r;
        *sumsq += h * h + rr * rr;
        (*cnt)++;
        double ang = atan2(p1, p0);
        if (isfinite(prev)) {
            double da = ang - prev;
            while (da > M_PI)
                da -= 2 * M_PI;
            while (da < -M_PI)
                da += 2 * M_PI;
            acc += da;
            lo = acc < lo ? acc : lo;
            hi = acc > hi ? acc : hi;
        }
        prev = ang;
    }
    *range = hi - lo;
    return true;
}

int solver_circle_axis(const double *Rp, const double *tp, const double *xyz, size_t n, size_t m,
                       const double ref[3], solver_func_result *out, solver_error *err)
{
    if (!Rp || !tp || !xyz || !out || m == 0)
        return fail_with(err, SOLVER_EINVAL, "NULL argument or no marker");
    mk_ws w;
    size_t used;
    int rc = mk_ws_init(&w, Rp, tp, xyz, n, m, &used, err);
    if (rc != 0)
        return rc;
    double S[9] = {0};
    for (size_t i = 0; i < n; i++)
        for (size_t j = 0; j < m; j++) {
            const double *v = w.y + 3 * (i * m + j);
            if (!vm_isfinite3(v))
                continue;
            double d[3];
            vm_sub(d, v, w.mean + 3 * j);
            for (int a = 0; a < 3; a++)
                for (int b = 0; b < 3; b++)
                    S[a * 3 + b] += d[a] * d[b];
        }
    double ev[3], V[9];
    if ((rc = sym3_eig(S, ev, V)) != 0) {
        fail_with(err, rc, "eigen-decomposition of the marker scatter failed");
        goto fail;
    }
    if (!(ev[1] > 0) || ev[0] > 0.25 * ev[1]) {
        rc = fail_with(err, SOLVER_ESINGULAR,
                       "the child markers do not move in a plane (scatter eigenvalues %.3g, "
                       "%.3g, %.3g mm^2): not a hinge, or no motion",
                       ev[2], ev[1], ev[0]);
        goto fail;
    }
    double cond = sqrt(ev[2] / ev[1]);
    double nrm[3] = {V[0], V[3], V[6]};
    vm_normalize(nrm);
    if (nrm[2] < 0)
        vm_scale(nrm, nrm, -1);
    double pt[3] = {0, 0, 0}, sumsq = 0, rom = INFINITY;
    size_t cnt = 0, ncirc = 0;
    for (size_t j = 0; j < m; j++) {
        double c[3], range;
        if (!fit_circle(&w, n, m, j, nrm, c, &sumsq, &cnt, &range))
            continue;
        vm_axpy(c, c, -vm_dot(c, nrm), nrm); /* onto the plane through 0 */
        vm_add(pt, pt, c);
        ncirc++;
        rom = range < rom ? range : rom;
    }
    if (ncirc == 0) {
        rc = fail_with(err, SOLVER_ESINGULAR, "no marker's circle could be fitted");
        goto fail;
    }
    vm_scale(pt, pt, 1.0 / (double)ncirc);
    if (rom < SOLVER_FUNC_MIN_ROM_DEG * DEG) {
        rc = fail_with(err, SOLVER_ESINGULAR,
                       "rotation about the axis spans %.1f deg over %zu frames, need %.0f deg",
                       rom / DEG, used, SOLVER_FUNC_MIN_ROM_DEG);
        goto fail;
    }
    if (!(cond <= SOLVER_FUNC_MAX_COND)) {
        rc = fail_with(err, SOLVER_ESINGULAR, "condition number %.3g over %.0f", cond,
                       SOLVER_FUNC_MAX_COND);
        goto fail;
    }
    double rms = cnt ? sqrt(sumsq / (double)cnt) : NAN;
    if (!(rms <= SOLVER_FUNC_MAX_CIRCLE_RMS_MM)) {
        rc = fail_with(err, SOLVER_ESINGULAR,
                       "the child markers stay %.1f mm RMS off their circles (over %.0f): they do "
                       "not turn about one axis (not a hinge?)",
                       rms, SOLVER_FUNC_MAX_CIRCLE_RMS_MM);
        goto fail;
    }
    if (ref && vm_isfinite3(ref))
        vm_axpy(pt, pt, vm_dot(ref, nrm), nrm);
    solver_func_result res;
    vm_copy(res.c_parent, pt);
    vm_copy(res.axis_parent, nrm);
    res.c_child[0] = res.c_child[1] = res.c_child[2] = NAN;
    vm_copy(res.axis_child, res.c_child);
    res.rms_mm = rms;
    res.rom_deg = rom / DEG;
    res.rom2_deg = NAN;
    res.cond = cond;
    res.nframes = used;
    *out = res;
    rc = 0;
fail:
    mk_ws_free(&w);
    return rc;
}
