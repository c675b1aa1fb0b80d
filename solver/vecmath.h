/* vecmath.h - small inline 3-D vector, matrix and quaternion helpers.
 *
 * Shared by solver/, clients/ and tests. Header-only, no state, no allocation.
 * Conventions (used everywhere in bonecap):
 *   - vectors are double[3]; matrices double[9] row-major, m[r*3+c];
 *   - a rotation matrix R maps bone-local to world: w = R l + t;
 *     its columns are the bone's x, y, z axes expressed in world;
 *   - quaternions are double[4] in (x, y, z, w) order, unit, w >= 0 when
 *     normalised by vm_quat_canon();
 *   - out-parameters may alias inputs unless the comment says otherwise.
 */
#ifndef BONECAP_VECMATH_H
#define BONECAP_VECMATH_H

#include <math.h>
#include <string.h>

static inline void vm_set(double o[3], double x, double y, double z)
{
    o[0] = x;
    o[1] = y;
    o[2] = z;
}
static inline void vm_copy(double o[3], const double a[3])
{
    o[0] = a[0];
    o[1] = a[1];
    o[2] = a[2];
}
static inline void vm_add(double o[3], const double a[3], const double b[3])
{
    o[0] = a[0] + b[0];
    o[1] = a[1] + b[1];
    o[2] = a[2] + b[2];
}
static inline void vm_sub(double o[3], const double a[3], const double b[3])
{
    o[0] = a[0] - b[0];
    o[1] = a[1] - b[1];
    o[2] = a[2] - b[2];
}
static inline void vm_scale(double o[3], const double a[3], double s)
{
    o[0] = a[0] * s;
    o[1] = a[1] * s;
    o[2] = a[2] * s;
}
/* o = a + s*b */
static inline void vm_axpy(double o[3], const double a[3], double s, const double b[3])
{
    o[0] = a[0] + s * b[0];
    o[1] = a[1] + s * b[1];
    o[2] = a[2] + s * b[2];
}
static inline void vm_mid(double o[3], const double a[3], const double b[3])
{
    o[0] = 0.5 * (a[0] + b[0]);
    o[1] = 0.5 * (a[1] + b[1]);
    o[2] = 0.5 * (a[2] + b[2]);
}
static inline double vm_dot(const double a[3], const double b[3])
{
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}
static inline double vm_norm(const double a[3]) { return sqrt(vm_dot(a, a)); }
static inline double vm_dist(const double a[3], const double b[3])
{
    double d[3];
    vm_sub(d, a, b);
    return vm_norm(d);
}
/* o must not alias a or b */
static inline void vm_cross(double o[3], const double a[3], const double b[3])
{
    o[0] = a[1] * b[2] - a[2] * b[1];
    o[1] = a[2] * b[0] - a[0] * b[2];
    o[2] = a[0] * b[1] - a[1] * b[0];
}
/* Normalises in place; returns the former length (0 leaves a untouched). */
static inline double vm_normalize(double a[3])
{
    double n = vm_norm(a);
    if (n > 0) {
        a[0] /= n;
        a[1] /= n;
        a[2] /= n;
    }
    return n;
}
static inline int vm_isfinite3(const double a[3])
{
    return isfinite(a[0]) && isfinite(a[1]) && isfinite(a[2]);
}

/* ---- 3x3 matrices (row-major) ---- */
static inline void vm_mat_identity(double m[9])
{
    memset(m, 0, 9 * sizeof(double));
    m[0] = m[4] = m[8] = 1.0;
}
/* o = m v ; o must not alias v */
static inline void vm_mat_mulv(double o[3], const double m[9], const double v[3])
{
    o[0] = m[0] * v[0] + m[1] * v[1] + m[2] * v[2];
    o[1] = m[3] * v[0] + m[4] * v[1] + m[5] * v[2];
    o[2] = m[6] * v[0] + m[7] * v[1] + m[8] * v[2];
}
/* o = m^T v ; o must not alias v */
static inline void vm_mat_tmulv(double o[3], const double m[9], const double v[3])
{
    o[0] = m[0] * v[0] + m[3] * v[1] + m[6] * v[2];
    o[1] = m[1] * v[0] + m[4] * v[1] + m[7] * v[2];
    o[2] = m[2] * v[0] + m[5] * v[1] + m[8] * v[2];
}
/* o = a b ; o must not alias a or b */
static inline void vm_mat_mul(double o[9], const double a[9], const double b[9])
{
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            o[r * 3 + c] = a[r * 3] * b[c] + a[r * 3 + 1] * b[3 + c] + a[r * 3 + 2] * b[6 + c];
}
/* o = a^T b ; o must not alias a or b */
static inline void vm_mat_tmul(double o[9], const double a[9], const double b[9])
{
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            o[r * 3 + c] = a[r] * b[c] + a[3 + r] * b[3 + c] + a[6 + r] * b[6 + c];
}
static inline void vm_mat_transpose(double o[9], const double m[9])
{
    double t[9];
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 3; c++)
            t[c * 3 + r] = m[r * 3 + c];
    memcpy(o, t, sizeof t);
}
static inline double vm_mat_det(const double m[9])
{
    return m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) +
           m[2] * (m[3] * m[7] - m[4] * m[6]);
}
/* Rotation whose columns are the axes x, y, z (each world-space unit vector). */
static inline void vm_mat_from_axes(double m[9], const double x[3], const double y[3],
                                    const double z[3])
{
    m[0] = x[0];
    m[1] = y[0];
    m[2] = z[0];
    m[3] = x[1];
    m[4] = y[1];
    m[5] = z[1];
    m[6] = x[2];
    m[7] = y[2];
    m[8] = z[2];
}
static inline void vm_mat_col(double o[3], const double m[9], int c)
{
    o[0] = m[c];
    o[1] = m[3 + c];
    o[2] = m[6 + c];
}

/* ---- quaternions (x, y, z, w) ---- */
static inline void vm_quat_identity(double q[4])
{
    q[0] = q[1] = q[2] = 0;
    q[3] = 1;
}
static inline void vm_quat_canon(double q[4])
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (n <= 0) {
        vm_quat_identity(q);
        return;
    }
    double s = (q[3] < 0 ? -1.0 : 1.0) / n;
    q[0] *= s;
    q[1] *= s;
    q[2] *= s;
    q[3] *= s;
}
static inline void vm_quat_conj(double o[4], const double q[4])
{
    o[0] = -q[0];
    o[1] = -q[1];
    o[2] = -q[2];
    o[3] = q[3];
}
/* o = a b (apply b first, then a); o may alias */
static inline void vm_quat_mul(double o[4], const double a[4], const double b[4])
{
    double x = a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1];
    double y = a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0];
    double z = a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3];
    double w = a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2];
    o[0] = x;
    o[1] = y;
    o[2] = z;
    o[3] = w;
}
static inline void vm_quat_to_mat(double m[9], const double q[4])
{
    double x = q[0], y = q[1], z = q[2], w = q[3];
    m[0] = 1 - 2 * (y * y + z * z);
    m[1] = 2 * (x * y - z * w);
    m[2] = 2 * (x * z + y * w);
    m[3] = 2 * (x * y + z * w);
    m[4] = 1 - 2 * (x * x + z * z);
    m[5] = 2 * (y * z - x * w);
    m[6] = 2 * (x * z - y * w);
    m[7] = 2 * (y * z + x * w);
    m[8] = 1 - 2 * (x * x + y * y);
}
/* Rotation matrix (orthonormal, det +1) to unit quaternion, canonical w >= 0. */
static inline void vm_mat_to_quat(double q[4], const double m[9])
{
    double tr = m[0] + m[4] + m[8];
    if (tr > 0) {
        double s = sqrt(tr + 1.0) * 2;
        q[3] = 0.25 * s;
        q[0] = (m[7] - m[5]) / s;
        q[1] = (m[2] - m[6]) / s;
        q[2] = (m[3] - m[1]) / s;
    } else if (m[0] > m[4] && m[0] > m[8]) {
        double s = sqrt(1.0 + m[0] - m[4] - m[8]) * 2;
        q[3] = (m[7] - m[5]) / s;
        q[0] = 0.25 * s;
        q[1] = (m[1] + m[3]) / s;
        q[2] = (m[2] + m[6]) / s;
    } else if (m[4] > m[8]) {
        double s = sqrt(1.0 + m[4] - m[0] - m[8]) * 2;
        q[3] = (m[2] - m[6]) / s;
        q[0] = (m[1] + m[3]) / s;
        q[1] = 0.25 * s;
        q[2] = (m[5] + m[7]) / s;
    } else {
        double s = sqrt(1.0 + m[8] - m[0] - m[4]) * 2;
        q[3] = (m[3] - m[1]) / s;
        q[0] = (m[2] + m[6]) / s;
        q[1] = (m[5] + m[7]) / s;
        q[2] = 0.25 * s;
    }
    vm_quat_canon(q);
}
/* Rotation by angle (rad) about a unit axis. */
static inline void vm_quat_axis_angle(double q[4], const double axis[3], double angle)
{
    double s = sin(0.5 * angle);
    q[0] = axis[0] * s;
    q[1] = axis[1] * s;
    q[2] = axis[2] * s;
    q[3] = cos(0.5 * angle);
}
/* Angle (rad, 0..pi) of the rotation taking a to b. */
static inline double vm_quat_angle_between(const double a[4], const double b[4])
{
    double d = fabs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
    if (d > 1)
        d = 1;
    return 2 * acos(d);
}
/* o = q v q* ; o must not alias v */
static inline void vm_quat_rotate(double o[3], const double q[4], const double v[3])
{
    double m[9];
    vm_quat_to_mat(m, q);
    vm_mat_mulv(o, m, v);
}
/* Minimal rotation taking unit vector a onto unit vector b (as matrix). */
static inline void vm_mat_align(double m[9], const double a[3], const double b[3])
{
    double v[3], c = vm_dot(a, b);
    vm_cross(v, a, b);
    if (c < -1 + 1e-12) {
        /* opposite: rotate pi about any axis perpendicular to a */
        double t[3] = {1, 0, 0};
        if (fabs(a[0]) > 0.9)
            vm_set(t, 0, 1, 0);
        double ax[3];
        vm_cross(ax, a, t);
        vm_normalize(ax);
        double q[4];
        vm_quat_axis_angle(q, ax, M_PI);
        vm_quat_to_mat(m, q);
        return;
    }
    double k = 1.0 / (1.0 + c);
    m[0] = c + k * v[0] * v[0];
    m[1] = k * v[0] * v[1] - v[2];
    m[2] = k * v[0] * v[2] + v[1];
    m[3] = k * v[1] * v[0] + v[2];
    m[4] = c + k * v[1] * v[1];
    m[5] = k * v[1] * v[2] - v[0];
    m[6] = k * v[2] * v[0] - v[1];
    m[7] = k * v[2] * v[1] + v[0];
    m[8] = c + k * v[2] * v[2];
}

#endif
