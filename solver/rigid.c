/* rigid.c - weighted least-squares rigid fit (Soderkvist-Wedin / Kabsch).
 *
 * DESIGN: the weighted cross-covariance H = sum w (a - a_bar)(b - b_bar)^T is
 * decomposed with LAPACK's dgesvd through LAPACKE's _work interface, so the
 * caller's work array is the only memory touched and nothing is allocated.
 * H is written straight into column-major storage, so LAPACKE passes it to
 * Fortran without a transposed copy. The rotation is V diag(1, 1, d) U^T with
 * d = sign(det(V U^T)): the smallest singular direction absorbs the sign so a
 * noisy near-planar or mirrored set still yields a proper rotation.
 */
#include "solve.h"
#include "vecmath.h"

#include <lapacke.h>

/* Layout of the caller's work array, in doubles. */
#define RIGID_A 0       /* 3x3 column-major H (overwritten by LAPACK) */
#define RIGID_S 9       /* singular values */
#define RIGID_U 12      /* 3x3 column-major U */
#define RIGID_VT 21     /* 3x3 column-major V^T */
#define RIGID_LWORK0 30 /* start of LAPACK's own work */
/* dgesvd needs at least 5 * 3 = 15 doubles for 3x3 with full U and V^T; the
 * blocked optimum reported by a workspace query is well below this (the test
 * suite checks the query against it). */
#define RIGID_LWORK 480
#define RIGID_WORK (RIGID_LWORK0 + RIGID_LWORK)

/* Relative and absolute floors on the second singular value: below them the
 * points are collinear or coincident and the roll about their line is
 * undetermined. */
#define RIGID_REL_TOL 1e-6
#define RIGID_ABS_TOL 1e-9

size_t solver_rigid_work_size(void) { return RIGID_WORK; }

static double det_colmajor(const double *m)
{
    /* The determinant is transpose-invariant, so the row-major helper works
     * on column-major storage as well. */
    return vm_mat_det(m);
}

int solver_rigid_fit(const double *a, const double *b, const double *w, size_t n, double R[9],
                     double t[3], double *work)
{
    if (!a || !b || !w || !R || !t || !work || n < 3)
        return SOLVER_EINVAL;

    double wsum = 0, ca[3] = {0, 0, 0}, cb[3] = {0, 0, 0};
    for (size_t i = 0; i < n; i++) {
        double wi = w[i];
        if (!(wi >= 0) || !isfinite(wi))
            return SOLVER_EINVAL;
        wsum += wi;
        vm_axpy(ca, ca, wi, a + 3 * i);
        vm_axpy(cb, cb, wi, b + 3 * i);
    }
    if (!(wsum > 0))
        return SOLVER_EINVAL;
    vm_scale(ca, ca, 1.0 / wsum);
    vm_scale(cb, cb, 1.0 / wsum);

    /* H[r][c] = sum w da[r] db[c], stored column-major at A[c * 3 + r]. */
    double *A = work + RIGID_A;
    memset(A, 0, 9 * sizeof(double));
    for (size_t i = 0; i < n; i++) {
        double da[3], db[3];
        vm_sub(da, a + 3 * i, ca);
        vm_sub(db, b + 3 * i, cb);
        vm_scale(da, da, w[i]);
        for (int c = 0; c < 3; c++)
            for (int r = 0; r < 3; r++)
                A[c * 3 + r] += da[r] * db[c];
    }
    for (int k = 0; k < 9; k++)
        if (!isfinite(A[k]))
            return SOLVER_EINVAL;

    double *S = work + RIGID_S, *U = work + RIGID_U, *VT = work + RIGID_VT;
    lapack_int info = LAPACKE_dgesvd_work(LAPACK_COL_MAJOR, 'A', 'A', 3, 3, A, 3, S, U, 3, VT, 3,
                                          work + RIGID_LWORK0, RIGID_LWORK);
    if (info < 0)
        return SOLVER_EINVAL;
    if (info > 0)
        return SOLVER_ESINGULAR;
    if (!(S[0] > 0) || S[1] < RIGID_REL_TOL * S[0] || S[1] < RIGID_ABS_TOL)
        return SOLVER_ESINGULAR;

    /* R = V D U^T: R[i][j] = sum_k V[i][k] d_k U[j][k], with
     * V[i][k] = VT[i * 3 + k] and U[j][k] = U[k * 3 + j] in column-major. */
    double d = det_colmajor(U) * det_colmajor(VT) < 0 ? -1.0 : 1.0;
    double Rn[9];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            Rn[i * 3 + j] = VT[i * 3 + 0] * U[0 * 3 + j] + VT[i * 3 + 1] * U[1 * 3 + j] +
                            d * VT[i * 3 + 2] * U[2 * 3 + j];
    double Ra[3];
    vm_mat_mulv(Ra, Rn, ca);
    memcpy(R, Rn, sizeof Rn);
    vm_sub(t, cb, Ra);
    return SOLVER_OK;
}
