/* global.h - whole-body ("global") solver mode: every frame, one damped
 * Gauss-Newton / Levenberg-Marquardt fit of the skeleton's joint
 * coordinates to all visible markers at once (docs/global.md).
 *
 * Each bone moves relative to its parent by its joint model (subject.h,
 * solver_joint): the root free (3 translations + a rotation), ball joints a
 * rotation, hinges one angle, universal joints two, fixed joints none. Child
 * origins sit on the parent's joint centre by construction, so joint gaps are
 * zero. The marker residuals go through a robust (Cauchy) loss, re-weighted
 * every iteration, so a mislabelled or swapped marker far from where the
 * skeleton puts it loses its pull. Ranges of motion are enforced by
 * projection after every step.
 *
 * Pure library: no I/O, no threads, no globals. solver_global_new() allocates
 * everything; solver_global_solve() allocates nothing. One thread at a time
 * per solver_global.
 */
#ifndef BONECAP_SOLVER_GLOBAL_H
#define BONECAP_SOLVER_GLOBAL_H

#include <stddef.h>

#include "solver/solve.h" /* solver_pose */

typedef struct solver_global_opts {
    int max_iter;      /* LM iterations per frame (default 8) */
    double huber_mm;   /* robust loss scale on marker residuals, mm (default 10):
                        the Cauchy loss c^2/2 log(1 + r^2/c^2) */
    double lambda0;    /* initial damping (default 1e-3, relative to the diagonal) */
    double tol;        /* stop when the step is below tol (rad or mm) (default 1e-6) */
    double prior_mm;   /* weak prior on every rotational coordinate of a warm
                        frame towards its predicted value (last frame moved
                        on by its velocity): a deviation of 1 rad costs as
                        much as a marker residual of prior_mm (default 3;
                        0 = off). Markers dominate wherever they determine a
                        coordinate (a marker 100 mm from the axis weighs
                        about 1000 times more); it holds the ones they do
                        not (a hand's roll about wrist-FIN) in place. */
    double weight_cap; /* marker weights above this are lowered to it in the
                          fit (0 = the subject's weights as they are) */
} solver_global_opts;

/* Fills the defaults above. */
void solver_global_opts_init(solver_global_opts *o);

typedef struct solver_global_stats {
    int iterations;      /* LM iterations this frame (accepted or not) */
    double cost, rms_mm; /* final robust cost, RMS marker residual (used markers) */
    size_t markers_used; /* visible markers on solved bones */
} solver_global_stats;

typedef struct solver_global solver_global;

/* s is borrowed and must outlive the solver; o is copied (NULL: defaults).
 * On success *out is new (free with solver_global_free). Returns
 * SOLVER_EINVAL (inconsistent subject or options out of range: max_iter
 * 1..1000, huber_mm > 0, lambda0 >= 0, tol >= 0, prior_mm >= 0) or SOLVER_ENOMEM. */
int solver_global_new(const solver_subject *s, const solver_global_opts *o, solver_global **out);
void solver_global_free(solver_global *g); /* accepts NULL */

/* Forgets the previous frames (warm start and prediction). */
void solver_global_reset(solver_global *g);

/* Same contract as solver_solve (solve.h): xyz [nmarkers][3], NaN = missing;
 * poses [nbones]; gaps may be NULL (all 0 by construction, NaN for the root /
 * lost bones); never allocates. A bone with too little information this
 * frame (no marker on it or its descendants constrains it) keeps its
 * coordinates from prediction (last velocity, bounded by predict_max_s) and
 * is flagged SOLVER_PREDICTED, then SOLVER_LOST; err_mm and markers as in the
 * local mode. Bones with no marker in their whole subtree in the subject
 * (e.g. toes) follow their parent and take its state. st may be NULL.
 * Returns 0 or SOLVER_EINVAL on bad arguments. */
int solver_global_solve(solver_global *g, const double *xyz, double t_s, solver_pose *poses,
                        double *gaps, solver_global_stats *st);

/* Bone-local marker positions to fit instead of the subject's (e.g. skin-skid
 * compensated positions a caller updates between frames): mpos
 * [nmarkers][3] mm is borrowed, read at every solver_global_solve(), and
 * must outlive the solver or be replaced; NULL returns to the subject's. */
void solver_global_set_marker_positions(solver_global *g, const double *mpos);

/* Number of joint coordinates: the sum over bones of solver_joint_ncoords,
 * plus 3 for each sliding joint (a bone whose anchor_marker rides its
 * parent, subject.h: the shoulder follows SHO). A sliding joint's centre
 * moves by a slide s (mm, the parent's axes), each component bounded to
 * +-30 mm and held by a spring; its anchor marker moves with s, and its
 * reported gap is |s| instead of 0. */
size_t solver_global_ncoords(const solver_global *g);

/* Last solution's coordinates, bones in order: free root p (mm, world) then
 * the rotation vector of J (rad); ball the rotation vector of J (rad, about
 * the bone-local x, y, z); hinge / universal the angle(s) (rad); a sliding
 * joint's slide (mm, 3) after its bone's rotational ones. q holds
 * solver_global_ncoords() doubles. */
void solver_global_coords(const solver_global *g, double *q);

#endif
