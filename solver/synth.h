/* synth.h - synthetic marker sessions with ground truth.
 *
 * Drives a subject (a calibrated subject or a generic model) through a
 * scripted motion and produces, frame by frame, the marker positions a
 * camera system would report (with soft-tissue skid, Gaussian noise and
 * occlusions) together with the exact bone poses that produced them.
 * Used by `bonecap synth`, the solver tests and the solver benchmark.
 *
 * DESIGN. Bones are classified once, at solver_synth_new(), into roles
 * (pelvis, trunk, femur, tibia, foot, humerus, ulna, radius/forearm,
 * hand...) and sides, from the bone's Unity name when set, else from its
 * name (e.g. "femur_l", "LeftUpperArm", "LFE"), else from where its rest
 * position lies. A motion is a set of closed-form joint-angle laws per role
 * (flexion about the bone's local z, ab/adduction about x, axial rotation
 * about y); bones of unknown role stay at rest relative to their parent.
 * Forward kinematics, parents first:
 *     root:  q = rest_q * J_root(t),            p = rest_p + path(t)
 *     child: q = q_parent * rest_q_rel * J(t),  p = p_parent + q_parent * joint_in_parent
 * so every child origin lies exactly on its parent's joint (zero gaps).
 * Markers: world = q_bone * (pos + skid) + p_bone, plus noise, or NaN.
 *
 * Skid law (soft tissue). Each marker m gets, from the seeded PRNG, a unit
 * direction u_m and a unit sensitivity axis a_m (both bone-local). The
 * joints that move the skin under it are its bone's own joint (unless the
 * bone is the root) and the joints of the bone's children (the six nearest
 * at most), weighted by w_j = (1 / (d_j + 50 mm)) / sum, d_j the distance
 * from the marker to joint j in the bone frame. With r_j the rotation vector
 * (axis * angle, rad) of joint j relative to rest:
 *     skid_m = skid_mm * k_role * u_m * sum_j w_j tanh((a_m . r_j) / 0.5)
 * k_role is 1.0 for the femur, 0.8 humerus, 0.6 tibia and forearm bones,
 * 0.5 pelvis, trunk and unknown bones, 0.3 foot, toes, hand and clavicle,
 * 0.2 head and neck. Hence |skid_m| <= k_role * skid_mm <= skid_mm, the
 * skid is a smooth function of the joint angles, zero at rest and zero when
 * skid_mm is 0. With skid_min_mm > 0 the per-segment scale k_role * skid_mm
 * is raised to at least skid_min_mm (skid_mm 15, skid_min_mm 5: femur 15,
 * humerus 12, tibia and forearm 9, pelvis and trunk 7.5, foot, hand, head
 * 5 mm), so the segments range from skid_min_mm to skid_mm, thigh largest.
 *
 * Noise: each coordinate of each visible sample gets N(0, noise_mm^2).
 * Occlusion: per marker, a two-state Markov chain whose stationary missing
 * probability is occlude. With occlude_run <= 1/(1 - occlude) each sample is
 * missing independently with probability occlude; with a longer
 * occlude_run (mean length of a missing run, frames) the misses come in
 * runs of that mean length at the same overall rate.
 *
 * Mislabels: with mislabel > 0, after noise and occlusion each visible
 * sample, in marker order, starts a swap with probability mislabel / 2: it
 * trades positions with the nearest other visible sample of the frame not
 * yet swapped (a labeller confusing neighbours), so about a fraction
 * mislabel of the visible samples carry another marker's position. The
 * draws come from a second PRNG stream, so noise and occlusion are the same
 * with or without mislabels.
 *
 * Pure: no I/O, no globals, no clocks. The same subject, config and seed
 * give the same bits. All memory is allocated by solver_synth_new().
 * A solver_synth is used by one thread at a time.
 */
#ifndef BONECAP_SOLVER_SYNTH_H
#define BONECAP_SOLVER_SYNTH_H

#include <stddef.h>
#include <stdint.h>

#include "solve.h"
#include "subject.h"

typedef enum solver_synth_motion {
    SOLVER_SYNTH_WALK = 0,  /* gait at 1.3 m/s, stride 1.1 s */
    SOLVER_SYNTH_TWIST = 1, /* forearm pronation/supination +-80 deg, arm motion */
    SOLVER_SYNTH_ROM = 2,   /* range of motion: hip/shoulder circles, knee to 100 deg */
    SOLVER_SYNTH_RUN = 3    /* running at 3.5 m/s, stride 0.7 s */
} solver_synth_motion;

/* "walk", "twist", "rom", "run"; "?" for an unknown value. */
const char *solver_synth_motion_name(solver_synth_motion m);
/* Parses a motion name. Returns 0 and sets *out, or SOLVER_EINVAL. */
int solver_synth_motion_parse(const char *name, solver_synth_motion *out);

/* Configuration, filled by the caller (start from solver_synth_config_init). */
typedef struct solver_synth_config {
    solver_synth_motion motion;
    double rate;        /* frames per second, (0, 2000] */
    double noise_mm;    /* Gaussian sigma per coordinate, >= 0 */
    double skid_mm;     /* maximum soft-tissue displacement, >= 0 */
    double occlude;     /* probability that a sample is missing, [0, 1) */
    double occlude_run; /* mean missing-run length in frames, >= 0 (0: independent) */
    uint64_t seed;
    double mislabel;    /* fraction of visible samples swapped with a neighbour, [0, 0.5] */
    double skid_min_mm; /* floor of the per-segment skid scale, [0, skid_mm] (0: none) */
} solver_synth_config;

/* Defaults: walk, 100 Hz, no noise, no skid, no occlusion, seed 1, no
 * mislabels, no skid floor. */
void solver_synth_config_init(solver_synth_config *cfg);

/* Checks a config. Returns 0, or SOLVER_EINVAL with a static message naming
 * the field in *why (optional). */
int solver_synth_config_check(const solver_synth_config *cfg, const char **why);

typedef struct solver_synth solver_synth;

/* subject and cfg are borrowed; subject must outlive the generator (cfg is
 * copied). Returns 0 with *out new (free with solver_synth_free), or
 * SOLVER_EINVAL (bad config, subject without bones) or SOLVER_ENOMEM. */
int solver_synth_new(const solver_subject *subject, const solver_synth_config *cfg,
                     solver_synth **out);
void solver_synth_free(solver_synth *sy); /* accepts NULL */

/* Rewinds to frame 0 and reseeds: the next frames repeat the first ones. */
void solver_synth_reset(solver_synth *sy);

/* Index of the frame the next solver_synth_next() call produces (0-based;
 * its time is index / rate seconds). */
size_t solver_synth_frame(const solver_synth *sy);

/* Produces the next frame and advances.
 *   xyz:   [nmarkers][3] out, world mm, subject marker order, NaN if missing
 *   truth: [nbones] out, may be NULL: the exact bone poses (state tracked,
 *          err_mm 0, markers = the bone's visible markers this frame,
 *          q_rel relative to the parent, q for the root)
 * Returns 0, or SOLVER_EINVAL on NULL arguments. Never allocates. */
int solver_synth_next(solver_synth *sy, double *xyz, solver_pose *truth);

/* Noise-, skid- and occlusion-free bone poses at time t_s (seconds), for the
 * configured motion. Does not touch the generator's frame or PRNG state.
 * truth: [nbones] out (state tracked, err_mm 0, markers = own marker count).
 * Returns 0 or SOLVER_EINVAL. Never allocates. */
int solver_synth_pose_at(const solver_synth *sy, double t_s, solver_pose *truth);

/* Role the generator gave bone b: "pelvis", "trunk", "neck", "head",
 * "clavicle", "humerus", "ulna", "radius", "hand", "femur", "tibia", "foot",
 * "toes" or "other"; side is -1 left, +1 right, 0 midline (may be NULL).
 * Returns NULL when b is out of range. For diagnostics and tests. */
const char *solver_synth_bone_role(const solver_synth *sy, size_t b, int *side);

#endif
