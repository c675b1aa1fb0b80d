/* angles.h - joint angles from solved bone poses in the Plug-in Gait
 * convention (docs/accuracy.md#joint-angles).
 *
 * Plug-in Gait gives every segment axes X anterior, Y to the subject's left
 * and Z proximal (right-handed on both sides) and reports a joint's angles
 * as the Cardan sequence Y-X-Z of the distal segment relative to the
 * proximal one: R = Ap^T Ad = Ry(a) Rx(b) Rz(c), a about the proximal
 * segment's Y (flexion), b about the floating axis, c about the distal
 * segment's Z. The reported components, in degrees, with s = -1 on the left
 * and +1 on the right (checked against Vicon's own segment axes and angles
 * stored in the shared recordings, tests/test_angles.c):
 *   hip    x = -a  flexion +         y = s b  adduction +   z = s c  internal rotation +
 *   knee   x =  a  flexion +         y = s b  varus +       z = s c  internal rotation +
 *   ankle  x = -(a + 90)  dorsiflexion +  y = s c  inversion +  z = s b  internal rotation +
 *          (the foot's Z runs along the foot, toe to heel, so a is -90 at neutral)
 *   elbow  x =  a  flexion + (y, z as the knee; Plug-in Gait's forearm frame
 *          makes them 0, only x is compared)
 * A bone's frame (subject.h: x anterior, y proximal, z right) maps to the
 * Plug-in Gait axes as X = x, Y = -z, Z = y, except the humerus and forearm:
 * Plug-in Gait turns their axes half a turn about the long axis (X
 * posterior, Y to the right: checked on Vicon's LHU/LRA/RHU/RRA), so there
 * X = -x, Y = z, Z = y.
 *
 * Pure: no I/O, no globals, no allocation.
 */
#ifndef BONECAP_SOLVER_ANGLES_H
#define BONECAP_SOLVER_ANGLES_H

#include <stdbool.h>

#include "subject.h"

typedef enum solver_angle_joint {
    SOLVER_ANGLE_HIP = 0,   /* pelvis -> femur */
    SOLVER_ANGLE_KNEE = 1,  /* femur -> tibia */
    SOLVER_ANGLE_ANKLE = 2, /* tibia -> talus (foot) */
    SOLVER_ANGLE_ELBOW = 3, /* humerus -> ulna (forearm) */
    SOLVER_ANGLE_NJOINTS = 4
} solver_angle_joint;

/* "hip", "knee", "ankle", "elbow"; "?" otherwise. */
const char *solver_angle_joint_name(solver_angle_joint j);

/* Cardan Y-X-Z decomposition of a rotation matrix (row-major):
 * R = Ry(abc[0]) Rx(abc[1]) Rz(abc[2]), radians, abc[1] in [-pi/2, pi/2]. */
void solver_angles_yxz(const double R[9], double abc[3]);

/* Plug-in Gait axes (columns X, Y, Z, world) of a bone with orientation q
 * (local -> world, subject.h frame); arm: the humerus/forearm mapping. */
void solver_angles_pig_axes(const double q[4], bool arm, double A[9]);

/* Angles (degrees, components as above) of joint j on side s (-1 left,
 * +1 right) from the proximal and distal segments' Plug-in Gait axes Ap, Ad
 * (row-major, columns X, Y, Z; orthonormal, right-handed). Writes deg[3]
 * only on success. Returns 0 or SOLVER_EINVAL (unknown joint, side not +-1,
 * a non-finite or non-orthonormal matrix). */
int solver_angles_pig(solver_angle_joint j, int side, const double Ap[9], const double Ad[9],
                      double deg[3]);

/* The same from the two bones' orientations qp, qd (subject.h frames; the
 * elbow's with the arm mapping). */
int solver_angles_bones(solver_angle_joint j, int side, const double qp[4], const double qd[4],
                        double deg[3]);

/* Bones of joint j on side s in a subject with the OpenSim bone names
 * (calib.h: pelvis, femur_l, tibia_l, talus_l, humerus_l, ulna_l, ... _r).
 * Writes *prox and *dist and returns 0, or returns SOLVER_EMISSING when the
 * subject lacks either bone, SOLVER_EINVAL on bad arguments. */
int solver_angles_find(const solver_subject *s, solver_angle_joint j, int side, int *prox,
                       int *dist);

#endif
