/* phantom.h - a synthetic MRI of a right arm (upper arm + forearm, elbow
 * extended) with its ground truth: labels, bone poses, capsule markers and
 * the forearm twist. Documented in docs/mri.md.
 *
 * World is NIfTI's RAS+ in mm (what scanners write): x to the subject's
 * right (lateral for this right arm), y anterior, z up, on an axis-aligned
 * grid; bones' local axes are x anterior, y proximal, z right, so at pose 0
 * local x = world +y, y ~ +z, z ~ +x. The elbow joint centre (trochlea) is at
 * (-12, -3, 0), the shoulder at the top, slices run along z (volume k axis
 * = world z). Tissues are T1-like: background ~0, skin + subcutaneous fat
 * 0.8, muscle 0.45, cortical bone 0.05 (a 1-3 mm shell), marrow 0.9, oil
 * capsules 1.0, then a smooth multiplicative bias and Rician noise.
 *
 * pose_deg is forearm pronation: the radius rotates by pose_deg about the
 * anatomical axis through the radial-head and ulnar-head centres (pose 0),
 * counter-clockwise seen from above (the thumb goes lateral -> anterior ->
 * medial); the ulna moves by a few degrees (a small sway of its distal end
 * and a small twist, smooth in pose); the forearm soft tissue twists with the
 * radius, fully at the wrist and fading to none at the elbow.
 * Pure: no I/O, no globals; the same options give the same bits. */
#ifndef BONECAP_SOLVER_PHANTOM_H
#define BONECAP_SOLVER_PHANTOM_H

#include "solver/subject.h" /* solver_error, SOLVER_NAME_MAX */
#include "solver/volume.h"

#define SOLVER_PHANTOM_MAX_MARKERS 16

typedef struct solver_phantom_opts {
    double pose_deg;    /* pronation twist, degrees (0 .. 180 typical) */
    double noise;       /* noise std as a fraction of muscle intensity (default 0.05) */
    double bias;        /* amplitude of the smooth intensity bias (default 0.15) */
    double voxel_mm[3]; /* default 1, 1, 2 */
    double capsule_mm;  /* default 8 */
    unsigned seed;      /* noise seed */
} solver_phantom_opts;

/* Defaults: pose 0, noise 0.05, bias 0.15, voxel 1 x 1 x 2 mm, capsule 8 mm,
 * seed 1. */
void solver_phantom_opts_init(solver_phantom_opts *o);

typedef struct solver_phantom_bone {
    char name[SOLVER_NAME_MAX]; /* "humerus_r", "ulna_r", "radius_r" */
    int label;                  /* 1, 2, 3 */
    double p[3], q[4];          /* pose: origin = proximal joint centre, axes as solver/subject.h
                                   (x anterior, y proximal, z to the right), quaternion x,y,z,w */
    double distal[3];           /* distal joint centre, world */
    double seed[3];             /* a world point well inside the bone in a mid slice */
} solver_phantom_bone;

typedef struct solver_phantom_truth {
    solver_volume *labels; /* 1 humerus_r, 2 ulna_r, 3 radius_r, 4 body tissue not bone
                              (skin/fat/muscle, capsules excluded), 0 outside; owned */
    size_t nbones;
    solver_phantom_bone bones[3];
    size_t nmarkers;
    char marker_names[SOLVER_PHANTOM_MAX_MARKERS][SOLVER_NAME_MAX];
    double markers[SOLVER_PHANTOM_MAX_MARKERS][3]; /* capsule centres, world mm */
    int marker_bone[SOLVER_PHANTOM_MAX_MARKERS];   /* index into bones it rides */
    double theta_deg;  /* twist measured from the capsule lines as defined above */
    double phi_deg[3]; /* each bone's rotation relative to pose 0, signed about its axis */
} solver_phantom_truth;

/* Builds the phantom at o (NULL = defaults). On success *img is a new volume
 * (free with solver_volume_free) and *truth is filled (release with
 * solver_phantom_truth_fini; truth->labels has img's geometry). Returns
 * SOLVER_OK, SOLVER_EINVAL (a non-finite or out-of-range option: voxel sizes
 * in [0.25, 10] mm, capsule in [2, 30] mm, noise in [0, 2], bias in [0, 0.9],
 * |pose| <= 360) or SOLVER_ENOMEM, with err (optional) naming the option.
 *
 * Ground truth, in the RAS world (mm, degrees):
 *   markers: RUPA, RUPB (upper arm), RELB, RELM (lateral and medial
 *     epicondyles; humerus), RFRM (forearm; radius), RWRA (radial styloid;
 *     radius), RWRB (ulnar styloid; ulna). Each capsule sits on the skin: its
 *     centre is capsule_mm / 2 + 0.5 mm outside the body surface along a
 *     bone-fixed direction.
 *   theta_deg: the signed angle, in the plane normal to the forearm axis
 *     (pose-0 ulnar-head centre -> radial-head centre, pointing up), from the
 *     line RELM -> RELB to the line RWRB -> RWRA, positive in pronation, in
 *     (-90, 270]. The elbow capsules are placed so that theta is 0 at pose 0.
 *   phi_deg: the twist part (swing-twist) of each bone's rotation relative to
 *     pose 0 about that same axis (humerus: 0; radius: pose_deg). */
int solver_phantom_forearm(const solver_phantom_opts *o, solver_volume **img,
                           solver_phantom_truth *truth, solver_error *err);

/* Frees truth->labels and zeroes truth; accepts NULL and a zeroed struct. */
void solver_phantom_truth_fini(solver_phantom_truth *t);

#endif
