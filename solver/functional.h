/* functional.h - functional joint calibration: joint centres and hinge axes
 * from a range-of-motion trial (docs/functional.md).
 *
 * Two families, by what the trial gives of the child segment:
 *
 *   - both segments posed (each has three or more markers, rigid fits):
 *       solver_score  ball joint, SCoRE (Ehrig et al. 2006): c_p in the
 *                     parent frame and c_c in the child frame minimising
 *                     sum_i |R_p,i c_p + t_p,i - R_c,i c_c - t_c,i|^2;
 *       solver_sara   hinge, SARA (Ehrig et al. 2007): the same system has
 *                     a one-dimensional null space along the axis; its
 *                     direction in both frames and the point on it nearest
 *                     a reference point;
 *   - only the parent posed, the child seen through one or more of its
 *     markers (Plug-in Gait's thigh, shank, upper arm and forearm):
 *       solver_sphere_centre  ball joint: in the parent frame each child
 *                     marker stays at a fixed distance from the centre
 *                     (linear sphere fit, one radius per marker);
 *       solver_circle_axis    hinge: in the parent frame each child marker
 *                     moves on a circle about the axis (common plane
 *                     normal, then circle centres).
 *
 * Poses are arrays over frames: R[n][9] (row-major, local -> world), t[n][3]
 * (mm); a frame with any non-finite value is skipped. Marker positions are
 * xyz[n][m][3] world mm, NaN when missing. Every function refuses, with
 * SOLVER_ESINGULAR and a message saying what was seen, motion too small to
 * determine its result (or, for the marker fits, motion of the wrong
 * kind): fewer than SOLVER_FUNC_MIN_FRAMES usable frames, a
 * range of motion under SOLVER_FUNC_MIN_ROM_DEG or a condition number over
 * SOLVER_FUNC_MAX_COND. They allocate (calibration, not the frame path), do
 * no I/O and keep no state. Out-parameters are written only on success.
 */
#ifndef BONECAP_SOLVER_FUNCTIONAL_H
#define BONECAP_SOLVER_FUNCTIONAL_H

#include <stddef.h>

#include "subject.h"

#define SOLVER_FUNC_MIN_FRAMES 20
#define SOLVER_FUNC_MIN_ROM_DEG 15.0
#define SOLVER_FUNC_MAX_COND 50.0
#define SOLVER_FUNC_MAX_CIRCLE_RMS_MM 10.0
#define SOLVER_FUNC_MIN_ROM2_DEG 30.0

typedef struct solver_func_result {
    double c_parent[3];    /* centre (ball) or point on the axis (hinge), parent frame mm */
    double c_child[3];     /* the same point in the child frame; NaN for the marker methods */
    double axis_parent[3]; /* hinge: unit axis, parent frame; NaN for ball joints */
    double axis_child[3];  /* hinge: unit axis, child frame; NaN unless solver_sara */
    double rms_mm;         /* RMS residual of the fit (see each function) */
    double rom_deg;        /* range of motion seen (see each function) */
    double rom2_deg;       /* SCoRE: motion about a second axis (see there); NaN otherwise */
    double cond;           /* condition number of what determined the result */
    size_t nframes;        /* frames used */
} solver_func_result;

/* SCoRE. Rp, tp, Rc, tc borrowed, n frames. rms_mm: RMS over frames of the
 * distance between the centre as placed by the parent and by the child;
 * rom_deg: the largest angle of a frame's relative rotation from the first
 * frame's; cond: ratio of the largest to the smallest singular value of the
 * 3n x 6 system (huge for motion about one axis only: use solver_sara);
 * rom2_deg: the range of the frames' rotation vectors (from the first
 * frame's relative rotation) along their second principal direction. A
 * fit with rom2_deg under SOLVER_FUNC_MIN_ROM2_DEG is refused: with motion
 * about one axis (gait: mostly flexion) the centre's position along that
 * axis is set by skin motion, not by the joint (FunctionalWalk.c3d: 55 mm).
 * Returns 0, SOLVER_EINVAL (NULL arguments), SOLVER_ESINGULAR, SOLVER_ENOMEM. */
int solver_score(const double *Rp, const double *tp, const double *Rc, const double *tc, size_t n,
                 solver_func_result *out, solver_error *err);

/* The refusal limits of solver_score_limits. */
typedef struct solver_func_limits {
    double min_rom_deg;  /* SOLVER_FUNC_MIN_ROM_DEG */
    double min_rom2_deg; /* SOLVER_FUNC_MIN_ROM2_DEG */
    double max_cond;     /* SOLVER_FUNC_MAX_COND */
} solver_func_limits;

/* Fills lim with the defaults above. */
void solver_func_limits_init(solver_func_limits *lim);

/* solver_score with the given limits (lim borrowed); solver_score is this
 * with solver_func_limits_init's. Lowering min_rom2_deg shows what a trial
 * about one axis would give (tests, comparisons); it is not a calibration. */
int solver_score_limits(const double *Rp, const double *tp, const double *Rc, const double *tc,
                        size_t n, const solver_func_limits *lim, solver_func_result *out,
                        solver_error *err);

/* SARA. As solver_score; ref (parent frame, may be NULL: the minimum-norm
 * point) picks the point of the axis reported (the one nearest ref). The
 * axis is oriented so that its parent-frame z component is >= 0. rms_mm: as
 * SCoRE, at that point; rom_deg: range (max - min) of the rotation angle
 * about the axis; cond: largest over fifth singular value (the sixth is the
 * axis's null direction). */
int solver_sara(const double *Rp, const double *tp, const double *Rc, const double *tc, size_t n,
                const double ref[3], solver_func_result *out, solver_error *err);

/* Ball joint centre from the parent's poses and m child markers (xyz
 * borrowed, [n][m][3]). rms_mm: RMS of each marker's distance from the
 * centre about its mean; rom_deg: the largest angle, seen from the centre,
 * between a marker's direction in a frame and in its first frame; cond:
 * square root of the largest over the smallest eigenvalue of the markers'
 * scatter in the parent frame (large when they move in a plane). */
int solver_sphere_centre(const double *Rp, const double *tp, const double *xyz, size_t n, size_t m,
                         solver_func_result *out, solver_error *err);

/* Hinge axis from the parent's poses and m child markers. ref as in
 * solver_sara. rms_mm: RMS distance of the markers from their fitted
 * circles; rom_deg: the smallest range of angle about the axis among the
 * markers; cond: sqrt(l1 / l2) of the eigenvalues l1 >= l2 >= l3 of the
 * markers' scatter. Refused also when the motion is not planar (l3 > l2 / 4)
 * or the markers stay more than SOLVER_FUNC_MAX_CIRCLE_RMS_MM off their
 * circles (a ball joint's markers on spherical caps). */
int solver_circle_axis(const double *Rp, const double *tp, const double *xyz, size_t n, size_t m,
                       const double ref[3], solver_func_result *out, solver_error *err);

#endif
