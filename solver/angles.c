/* angles.c - Plug-in Gait joint angles from bone orientations (see angles.h). */
#include "solver/angles.h"

#include <math.h>
#include <stdio.h>
#include <string.h>

#include "solver/vecmath.h"

#define RAD2DEG (180.0 / M_PI)
#define ORTHO_TOL 1e-6

const char *solver_angle_joint_name(solver_angle_joint j)
{
    switch (j) {
    case SOLVER_ANGLE_HIP: return "hip";
    case SOLVER_ANGLE_KNEE: return "knee";
    case SOLVER_ANGLE_ANKLE: return "ankle";
    case SOLVER_ANGLE_ELBOW: return "elbow";
    case SOLVER_ANGLE_NJOINTS: break;
    }
    return "?";
}

void solver_angles_yxz(const double R[9], double abc[3])
{
    /* Ry(a) Rx(b) Rz(c): row 1 is (cos b sin c, cos b cos c, -sin b), column
     * 2 is (sin a cos b, -sin b, cos a cos b). */
    double sb = -R[5];
    if (sb > 1)
        sb = 1;
    if (sb < -1)
        sb = -1;
    abc[1] = asin(sb);
    if (hypot(R[3], R[4]) > 1e-12) {
        abc[0] = atan2(R[2], R[8]);
        abc[2] = atan2(R[3], R[4]);
    } else { /* gimbal lock (b = +-90): put it all in a */
        abc[0] = atan2(-R[6], R[0]);
        abc[2] = 0;
    }
}

void solver_angles_pig_axes(const double q[4], bool arm, double A[9])
{
    double M[9], x[3], y[3], z[3];
    vm_quat_to_mat(M, q);
    vm_mat_col(x, M, 0);
    vm_mat_col(y, M, 1);
    vm_mat_col(z, M, 2);
    if (arm)
        vm_scale(x, x, -1);
    else
        vm_scale(z, z, -1);
    vm_mat_from_axes(A, x, z, y);
}

static int orthonormal(const double A[9])
{
    for (int i = 0; i < 9; i++)
        if (!isfinite(A[i]))
            return 0;
    double P[9];
    vm_mat_tmul(P, A, A);
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            if (fabs(P[r * 3 + c] - (r == c)) > ORTHO_TOL)
                return 0;
    return vm_mat_det(A) > 0;
}

static double wrap180(double d)
{
    while (d > 180)
        d -= 360;
    while (d <= -180)
        d += 360;
    return d;
}

int solver_angles_pig(solver_angle_joint j, int side, const double Ap[9], const double Ad[9],
                      double deg[3])
{
    if (!Ap || !Ad || !deg || (side != -1 && side != 1) || !orthonormal(Ap) || !orthonormal(Ad))
        return SOLVER_EINVAL;
    double R[9], abc[3];
    vm_mat_tmul(R, Ap, Ad);
    solver_angles_yxz(R, abc);
    double a = abc[0] * RAD2DEG, b = abc[1] * RAD2DEG, c = abc[2] * RAD2DEG, s = side;
    double out[3];
    switch (j) {
    case SOLVER_ANGLE_HIP:
        out[0] = -a;
        out[1] = s * b;
        out[2] = s * c;
        break;
    case SOLVER_ANGLE_KNEE:
    case SOLVER_ANGLE_ELBOW:
        out[0] = a;
        out[1] = s * b;
        out[2] = s * c;
        break;
    case SOLVER_ANGLE_ANKLE:
        out[0] = wrap180(-(a + 90.0));
        out[1] = s * c;
        out[2] = s * b;
        break;
    default: return SOLVER_EINVAL;
    }
    for (int k = 0; k < 3; k++)
        deg[k] = out[k] + 0.0; /* no -0 */
    return 0;
}

int solver_angles_bones(solver_angle_joint j, int side, const double qp[4], const double qd[4],
                        double deg[3])
{
    if (!qp || !qd)
        return SOLVER_EINVAL;
    double Ap[9], Ad[9];
    bool arm = j == SOLVER_ANGLE_ELBOW;
    solver_angles_pig_axes(qp, arm, Ap);
    solver_angles_pig_axes(qd, arm, Ad);
    return solver_angles_pig(j, side, Ap, Ad, deg);
}

int solver_angles_find(const solver_subject *s, solver_angle_joint j, int side, int *prox,
                       int *dist)
{
    static const char *const names[SOLVER_ANGLE_NJOINTS][2] = {
        {"pelvis", "femur"}, {"femur", "tibia"}, {"tibia", "talus"}, {"humerus", "ulna"}};
    if (!s || !prox || !dist || (side != -1 && side != 1) || (int)j < 0 ||
        j >= SOLVER_ANGLE_NJOINTS)
        return SOLVER_EINVAL;
    const char sfx = side < 0 ? 'l' : 'r';
    char pn[SOLVER_NAME_MAX], dn[SOLVER_NAME_MAX];
    if (j == SOLVER_ANGLE_HIP)
        snprintf(pn, sizeof pn, "%s", names[j][0]);
    else
        snprintf(pn, sizeof pn, "%s_%c", names[j][0], sfx);
    snprintf(dn, sizeof dn, "%s_%c", names[j][1], sfx);
    int p = solver_subject_bone_find(s, pn), d = solver_subject_bone_find(s, dn);
    if (p < 0 || d < 0)
        return SOLVER_EMISSING;
    *prox = p;
    *dist = d;
    return 0;
}
