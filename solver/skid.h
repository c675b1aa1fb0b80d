/* skid.h - skin-skid laws: each marker's bone-local position as a smooth
 * function of the angles of the joints that move the skin under it
 * (docs/functional.md#skin-skid-laws).
 *
 * A law, stored in the marker's bone's "models":{"skid":{"markers":{NAME:
 * {...}}}}, is
 *     pos(angles) = pos_static + offset + sum_k (lin_k a_k + quad_k a_k^2)
 * over its terms k, each one angle a_k (radians) of one joint, clamped to the
 * term's validity range (the range seen when it was fitted). The joint of a
 * term is named by its bone (the joint between that bone and its parent);
 * its angles are the Z-X-Y decomposition of the joint rotation relative to
 * rest, J = rest_q_rel^-1 q_rel = Rz(flexion) Rx(abduction) Ry(rotation),
 * the same angles solver/synth.h drives.
 *
 * Pure: no I/O, no globals. solver_skid_new and solver_skid_fit allocate;
 * solver_skid_positions never does.
 */
#ifndef BONECAP_SOLVER_SKID_H
#define BONECAP_SOLVER_SKID_H

#include <stddef.h>

#include "solve.h"
#include "subject.h"

typedef struct solver_skid solver_skid; /* all skid laws of a subject, parsed once */

/* From the subject's bones' models_json "skid" entries; marker names mapped
 * to indices once. subject is borrowed (only during the call). A "markers"
 * value that is an array (a bare list of names) declares no laws. On
 * success *out is new (free with solver_skid_free), even with no law.
 * Returns 0, SOLVER_ESCHEMA (err names the bone and the JSON path of the
 * bad value: an unknown marker, joint or angle, a malformed coefficient),
 * SOLVER_EPARSE (models_json is not JSON) or SOLVER_ENOMEM. */
int solver_skid_new(const solver_subject *s, solver_skid **out, solver_error *err);
void solver_skid_free(solver_skid *k); /* accepts NULL */

/* Number of markers with a law. */
size_t solver_skid_count(const solver_skid *k);

/* The joint angle(s) a law depends on, from the current poses (bone
 * rotations relative to their parents, solver_pose.q_rel, [nbones]), then
 * each marker's bone-local position at those angles into pos[nmarkers][3]
 * (markers without a law: their static position). Borrows k and poses.
 * Never allocates. */
void solver_skid_positions(const solver_skid *k, const solver_pose *poses, double *pos);

/* Angles of bone b's joint from its q_rel: out[0] flexion, [1] abduction,
 * [2] rotation, radians (see above). */
void solver_skid_joint_angles(const solver_subject *s, size_t b, const double q_rel[4],
                              double out[3]);

/* Fitting. */
typedef struct solver_skid_fit_config {
    double ridge;       /* ridge weight on the standardised regressors, >= 0 */
    double min_std_deg; /* an angle that varies less than this is no regressor */
    size_t min_frames;  /* frames a marker needs to get a law */
} solver_skid_fit_config;

/* Defaults: ridge 1e-2, 2 deg, 50 frames. */
void solver_skid_fit_config_init(solver_skid_fit_config *cfg);

/* Per-marker result of a fit. */
typedef struct solver_skid_fit_stat {
    size_t frames; /* frames used, 0 when no law was fitted */
    size_t terms;  /* angle terms of the law */
    double
        rms_before;   /* RMS |offset| of the observed bone-local position from the static one, mm */
    double rms_after; /* RMS |observed - law|, mm */
} solver_skid_fit_stat;

/* Fits a law for every marker of s whose bone is not the root... and for
 * root markers too (their terms come from the root's children's joints):
 * terms from the marker's bone's own joint (unless it is the root) and the
 * joints of that bone's children, each of flexion, abduction and rotation.
 * poses: [n][nbones] (q, p, q_rel; a bone whose state is not tracked is
 * skipped in that frame), xyz: [n][nmarkers][3] world mm (NaN missing).
 * The observed bone-local position of marker m in frame i is
 * R_b^T (x - p_b); its difference from the static position is regressed on
 * the angles (linear and quadratic) with ridge weight cfg->ridge on the
 * standardised regressors. Writes the laws into each bone's models_json
 * ("skid" key replaced; other model keys kept) and stats[nmarkers] (may be
 * NULL). Returns 0, SOLVER_EINVAL, SOLVER_EPARSE (a bone's models_json is
 * not JSON) or SOLVER_ENOMEM; s is unchanged on failure. */
int solver_skid_fit(solver_subject *s, size_t n, const solver_pose *poses, const double *xyz,
                    const solver_skid_fit_config *cfg, solver_skid_fit_stat *stats,
                    solver_error *err);

#endif
