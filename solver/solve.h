/* solve.h - per-frame bone solver: the subject's configured mode ("local",
 * the method's per-bone fits described here, or "global", global.h) behind
 * one interface, with skin-skid laws (skid.h) in both.
 *
 * Local mode. Each frame, for every bone in parents-first order:
 *   - three or more visible, non-collinear own markers: weighted least-squares
 *     rigid fit (Soderkvist-Wedin, SVD via LAPACKE, reflection-safe);
 *   - fewer: the parent's joint centre is added as an anchor point and the
 *     bone is fitted to anchor + markers (3 points: rigid fit; 2 points:
 *     direction from the two points, axial roll from the bone's roll_ref
 *     marker against its rest vector, else the parent's rest-relative roll);
 *   - no information: predicted from the last two solved poses for at most
 *     subject->predict_max_s, flagged SOLVER_PREDICTED, then SOLVER_LOST;
 *   - bones with no markers at all in the subject follow their parent rigidly.
 *   - outliers (mislabelled or swapped markers): a marker far from where the
 *     bone's predicted pose puts it is suspect, and rejected for the frame
 *     when it is inconsistent with a rigid fit of the bone's other markers
 *     (of those alone when three or more remain), or when the fit keeping
 *     it turns the bone beyond a physiological step from its prediction. A
 *     rejected marker that leaves fewer than three points stands in at its
 *     predicted position for at most three frames in a row, then is missing
 *     (docs/solver.md, Outliers).
 *   - a bone with a forearm twist model ("models":{"twist":...}, solver/twist.h)
 *     is posed by the model from its four markers whenever all four are
 *     seen (tracked; err_mm/markers report its own markers against that
 *     pose), by the rules above otherwise.
 *
 * Pure library: no I/O, no threads, no globals. All memory is allocated by
 * solver_new(); solver_solve() allocates nothing in either mode (LAPACKE _work calls with
 * preallocated work arrays).
 */
#ifndef BONECAP_SOLVER_SOLVE_H
#define BONECAP_SOLVER_SOLVE_H

#include "subject.h"

typedef enum solver_state {
    SOLVER_TRACKED = 0,
    SOLVER_PREDICTED = 1,
    SOLVER_LOST = 2
} solver_state;

const char *solver_state_name(solver_state s); /* "tracked", ... */

typedef struct solver_pose {
    double p[3];     /* origin (proximal joint centre), world mm */
    double q[4];     /* local -> world, (x, y, z, w) */
    double q_rel[4]; /* relative to the parent bone (q for the root) */
    solver_state state;
    double err_mm; /* RMS residual of the bone's own markers used, mm
                           (0 when none used) */
    int markers;   /* own markers used this frame */
} solver_pose;

typedef struct solver solver;

/* subject is borrowed and must outlive the solver. The solver runs the
 * subject's mode: "local" (the rules above) or "global" (a solver_global
 * inside, global.h, default options: solver_solve and solver_reset forward
 * to it, joint gaps 0 by construction). In both modes, when the subject's
 * bones carry skin-skid laws (models.skid, skid.h), each frame the markers'
 * bone-local positions are the laws evaluated at the joint angles of the
 * previous frame's solution (rest angles after a reset) instead of the
 * static ones. On success *out is new (free with solver_free). Returns
 * SOLVER_EINVAL (inconsistent subject, or a mode other than "local" /
 * "global"; for the global mode also a bad joint model), SOLVER_ESCHEMA (a
 * bone's twist model does not parse or names a marker the subject lacks;
 * solver_twist_model_parse tells where; or a skid law is malformed or a
 * bone's models_json is not JSON, solver_skid_new tells where) or
 * SOLVER_ENOMEM. */
int solver_new(const solver_subject *subject, solver **out);
void solver_free(solver *s); /* accepts NULL */

/* Overrides for tests and benchmarks (solver_new uses the defaults). */
typedef struct solver_opts {
    const char *mode; /* "local" or "global"; NULL (default): the subject's */
    int skid;         /* 0: ignore skid laws; -1 (default) or 1: use them when present */
    int skid_passes;  /* 1 (default): laws at the previous frame's angles; 2: then the
                         frame is solved again from the same state with the laws at the
                         first solution's angles (local mode only; about twice the cost) */
} solver_opts;

/* Fills the defaults above. */
void solver_opts_init(solver_opts *o);

/* solver_new with overrides; o is read during the call only (NULL: defaults).
 * Returns what solver_new returns, and SOLVER_EINVAL for a bad option. */
int solver_new_opts(const solver_subject *subject, const solver_opts *o, solver **out);

/* "local" or "global": the mode the solver runs. */
const char *solver_mode(const solver *s);

/* Markers whose bone-local position follows a skid law (0: static model). */
size_t solver_skid_markers(const solver *s);

/* Outlier rejection (local mode; docs/solver.md). Own markers of bone
 * rejected in the last solved frame (0 for a bad bone index or the global
 * mode), and markers rejected in all frames since solver_new or the last
 * reset. */
int solver_rejected(const solver *s, size_t bone);
size_t solver_rejected_total(const solver *s);

/* Forgets history (prediction), e.g. when a stream restarts. */
void solver_reset(solver *s);

/* Solves one frame.
 *   xyz:   [subject->nmarkers][3] world mm, in subject marker order; any NaN
 *          coordinate marks the marker missing (borrowed)
 *   t_s:   capture time in seconds (monotonic within a stream)
 *   poses: [subject->nbones] out
 *   gaps:  [subject->nbones] out, may be NULL: distance (mm) between where the
 *          parent's fit places this bone's proximal joint and this bone's
 *          origin; NaN for the root or when either bone is lost
 * Returns 0, or SOLVER_EINVAL on bad arguments. Never allocates. */
int solver_solve(solver *s, const double *xyz, double t_s, solver_pose *poses, double *gaps);

/* Weighted rigid fit (exposed for calibration and tests): finds R, t
 * minimising sum w_i |R a_i + t - b_i|^2 over n >= 3 points (a: local,
 * b: world, each [n][3]). work must hold solver_rigid_work_size() doubles.
 * Returns 0, SOLVER_ESINGULAR when the points are collinear/coincident,
 * SOLVER_EINVAL on LAPACK misuse. R is row-major. */
size_t solver_rigid_work_size(void);
int solver_rigid_fit(const double *a, const double *b, const double *w, size_t n, double R[9],
                     double t[3], double *work);

#endif
