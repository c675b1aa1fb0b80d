/* twist.h - the forearm twist model (the method's section 8.2).
 *
 * The radius and the ulna twist about each other as the forearm pronates, so
 * markers alone cannot place them. From MRI scans of the forearm at a few
 * twists (0, 90 and 180 degrees nominal) this module measures, for one bone:
 *   theta  the twist: the angle between the line through the two wrist
 *          markers and the line through the two elbow markers, about the
 *          forearm axis (degrees);
 *   phi    the bone's rotation about its own axis relative to scan 0
 *          (degrees), from a rigid registration (ICP) of its surface points;
 *   r      where the bone's axis crosses the wrist and the elbow marker
 *          lines, on a 1-D axis along each line (midpoint 0, markers at
 *          +1 = first, -1 = second);
 * and fits phi(theta), r_wrist(theta), r_elbow(theta) as quadratics
 * a theta^2 + b theta + c. A bone's axis seldom meets a marker line
 * exactly: the signed distance d between them (along line x axis) gets a
 * quadratic law too (d_wrist, d_elbow, mm), so the control points are the
 * axis points themselves; and as the axis tilts the bone point nearest the
 * elbow line changes, which a last law (slide, mm along the axis) keeps. Live, the four markers give theta, the laws give
 * phi and the two control points, and the bone is posed from them
 * (solver_twist_pose); docs/mri.md has the whole derivation.
 *
 * Frames. The forearm frame F of four markers (wrist A, wrist B, elbow A,
 * elbow B; e.g. RWRA, RWRB, RELB, RELM) has its origin at the elbow
 * midpoint, z along the forearm axis pointing proximally (wrist midpoint
 * to elbow midpoint, as a bone's local y), x along elbow A - elbow B made
 * perpendicular to z, y = z x x. theta is the angle of (wrist A - wrist B)
 * in F's x-y plane, measured from x about z: for a right arm with RWRA,
 * RWRB, RELB, RELM, positive in pronation. phi is signed about the bone's
 * axis pointing proximally too.
 *
 * Pure library: no I/O, no globals. solver_twist_pose() and the geometry
 * helpers allocate nothing (they run per frame in solver_solve); the
 * calibration and JSON functions allocate.
 */
#ifndef BONECAP_SOLVER_TWIST_H
#define BONECAP_SOLVER_TWIST_H

#include <stddef.h>

#include "subject.h"
#include "volume.h"

/* Marker slots of the model, in this order everywhere ([4][3] arrays). */
enum { SOLVER_TWIST_WA = 0, SOLVER_TWIST_WB = 1, SOLVER_TWIST_EA = 2, SOLVER_TWIST_EB = 3 };

/* ---- geometry (allocation-free) ---- */

/* The forearm frame of four markers mk[4][3] (world mm): F row-major,
 * columns x, y, z in world; o the elbow midpoint. Returns 0, or
 * SOLVER_ESINGULAR when the wrist and elbow midpoints coincide or the elbow
 * line is parallel to the forearm axis. */
int solver_twist_frame(const double mk[4][3], double F[9], double o[3]);

/* The twist of four markers, degrees in (-180, 180]. Returns 0 or
 * SOLVER_ESINGULAR (as solver_twist_frame, or the wrist line parallel to
 * the forearm axis). */
int solver_twist_theta(const double mk[4][3], double *theta_deg);

/* The representative of angle a (degrees) nearest to ref (a + 360 k). */
double solver_twist_unwrap(double a, double ref);

/* The point of the line a-b closest to the line through p with direction d
 * (unit), as the 1-D coordinate r (midpoint 0, a at +1, b at -1) and the
 * point c. Returns 0, or SOLVER_ESINGULAR when a == b or the lines are
 * parallel. */
int solver_twist_cross(const double a[3], const double b[3], const double p[3], const double d[3],
                       double *r, double c[3]);

/* Least-squares quadratic y = c[0] x^2 + c[1] x + c[2] through n >= 3
 * points (exact for 3). Returns 0, SOLVER_EINVAL (n < 3, non-finite), or
 * SOLVER_ESINGULAR (fewer than three distinct x). c written on success. */
int solver_twist_quad_fit(const double *x, const double *y, size_t n, double c[3]);

static inline double solver_twist_quad(const double c[3], double x)
{
    return (c[0] * x + c[1]) * x + c[2];
}

/* ---- the model of one bone ---- */

typedef struct solver_twist_model {
    char names[4][SOLVER_NAME_MAX]; /* marker names: wrist A, B, elbow A, B */
    int idx[4];                     /* their subject marker indices (-1 unknown) */
    double phi[3];                  /* phi(theta) degrees */
    double r_wrist[3], r_elbow[3];  /* control point coordinates */
    double d_wrist[3], d_elbow[3];  /* control point offsets off the lines, mm */
    double slide[3];                /* the bone's slide along its axis, mm */
    double theta_lo, theta_hi;      /* twists the laws were fitted over */
    /* Scan 0 (the reference), in the world of that scan. */
    double rest_theta;
    double rest_mk[4][3];
    double rest_p[3], rest_q[4]; /* the bone's pose */
    double ctrl_w[3], ctrl_e[3]; /* its control points, bone-local mm */
    /* Derived by solver_twist_model_prepare (not stored). */
    double loc_R[9], loc_p[3]; /* the bone in the scan-0 forearm frame */
} solver_twist_model;

/* Computes the derived fields. Returns 0 or SOLVER_ESINGULAR (degenerate
 * rest markers or control points closer than 1 mm). */
int solver_twist_model_prepare(solver_twist_model *m);

/* Reads the "twist" member of a bone's models object (compact JSON text,
 * solver_bone.models_json; NULL means none). subject (borrowed, may be NULL)
 * maps the marker names to indices; a name it does not have is an error.
 * Returns 1 and fills *m when there is a twist model, 0 when there is none
 * (m untouched), or SOLVER_EPARSE / SOLVER_ESCHEMA / SOLVER_ESINGULAR with
 * err (optional) naming the JSON path ("$.twist.phi[1]"). */
int solver_twist_model_parse(const char *models_json, const solver_subject *subject,
                             solver_twist_model *m, solver_error *err);

/* Poses the bone from the four markers mk[4][3] (world mm, model slot
 * order): R (bone-local -> world, row-major), p (origin, world mm), theta
 * (degrees, unwrapped to the calibrated range; may be NULL). Steps: the
 * scan-0 bone is placed in the live forearm frame; moved so that its
 * control-point axis lies on the live control points (minimal rotation of
 * the axis about the elbow control point, which lands on the live one);
 * rotated by phi(theta) about that axis. Never allocates. Returns 0, or
 * SOLVER_ESINGULAR for degenerate markers (outputs untouched). */
int solver_twist_pose(const solver_twist_model *m, const double mk[4][3], double R[9], double p[3],
                      double *theta_deg);

/* ---- calibration ---- */

/* One scan of the forearm, as seen by one bone. */
typedef struct solver_twist_scan {
    double nominal_deg; /* the twist the scan was taken at (a label) */
    double mk[4][3];    /* the four markers in this scan, world mm */
    const double *pts;  /* [npts][3] the bone's surface points, world mm (borrowed) */
    size_t npts;
} solver_twist_scan;

typedef struct solver_twist_opts {
    int icp_iter;       /* iterations per start, default 60 */
    size_t max_src;     /* scan-0 points used by ICP (evenly subsampled), default 4000 */
    double max_pair_mm; /* closest points farther than this are not paired, default 30 */
    double cell_mm;     /* closest-point grid cell, default 3 */
} solver_twist_opts;

void solver_twist_opts_init(solver_twist_opts *o);

/* Most scans one calibration takes. */
#define SOLVER_TWIST_MAX_SCANS 16

/* What calibration measured in one scan. */
typedef struct solver_twist_fit {
    double nominal_deg, theta_deg, phi_deg, r_wrist, r_elbow, d_wrist, d_elbow, slide;
    double R[9], t[3]; /* registration: scan-0 world -> this scan's world */
    double icp_rms_mm; /* RMS closest-point distance after registration */
    double rot_deg;    /* the angle of R (the bone's whole rotation from scan 0) */
    double twist_deg;  /* R's twist about the bone's scan-0 long axis (signed, proximal) */
    size_t icp_pairs;  /* points paired in the last iteration */
    double swing_deg;  /* rotation the axis shift + twist leaves out */
    double model_deg;  /* the laws' pose against the registered one */
    double model_mm;   /* RMS over the bone's points, same comparison */
} solver_twist_fit;

/* Fits the model of one bone from 3 <= n <= SOLVER_TWIST_MAX_SCANS scans; scans[0] is the reference
 * (phi 0) and rest_p/rest_q the bone's pose in it (e.g. the subject's rest
 * pose when the subject was made from that scan). names[4] (borrowed) are
 * the marker names stored in the model. Registration of scan k (as
 * solver_twist_icp) starts from the frame change between the scans' forearm
 * frames, turned about the forearm axis every 15 degrees from -30 to 1.4 x
 * the twist difference + 30; after a coarse run from each, the best by a
 * capped closest-point score (and any within 15 % of it, three at most) are
 * refined fully and the best kept. fits[n] receives the per-scan figures.
 * Returns 0, SOLVER_EINVAL (bad arguments, too few points), SOLVER_ENOMEM,
 * or SOLVER_ESINGULAR (degenerate markers or bone, thetas too close), with
 * err naming the scan. */
int solver_twist_calibrate(const solver_twist_scan *scans, size_t n, const double rest_p[3],
                           const double rest_q[4], const char *const names[4],
                           const solver_twist_opts *o, solver_twist_model *m,
                           solver_twist_fit *fits, solver_error *err);

/* Measures one more scan sk against the reference scan s0 of a calibrated
 * model m (both borrowed): registration, theta, phi, r, d, slide, and how
 * far the laws' pose is from the registered one (model_deg, model_mm) -
 * for scans not used in the fit. Returns as solver_twist_calibrate. */
int solver_twist_measure(const solver_twist_model *m, const solver_twist_scan *s0,
                         const solver_twist_scan *sk, const solver_twist_opts *o,
                         solver_twist_fit *fit, solver_error *err);

/* Rigid registration (ICP) of points src[ns][3] onto dst[nd][3]: starts at
 * (R, t) and refines them in place (src -> dst). Symmetric point-to-plane:
 * normals from each surface's neighbours (PCA within cell_mm, widened where
 * sparse), pairs both ways (src -> closest dst, dst -> closest src) with
 * normals within 60 degrees, trimmed to 3 x the residual + cell_mm once
 * settled, then up to 10 steps untrimmed (max_pair_mm). rms gets the RMS
 * closest-point distance of the src -> dst pairs of the last step, pairs
 * their count (both optional). Returns 0, SOLVER_EINVAL, SOLVER_ENOMEM, or
 * SOLVER_ESINGULAR when fewer than 3 points pair up. */
int solver_twist_icp(const double *src, size_t ns, const double *dst, size_t nd,
                     const solver_twist_opts *o, double R[9], double t[3], double *rms,
                     size_t *pairs);

/* Surface voxels of one label (voxels of that value with a 6-neighbour of
 * another value or on the border) as world points. *pts is malloc'd
 * ([n][3], free with free()), *n their count (0 gives *pts NULL). Returns 0
 * or SOLVER_ENOMEM / SOLVER_EINVAL. */
int solver_twist_label_points(const solver_volume *labels, int label, double **pts, size_t *n);

/* Writes the model (and the per-scan figures, fits may be NULL) as the
 * "twist" member of the bone's models object, replacing any previous one
 * and keeping the other models. Returns 0, SOLVER_ENOMEM, or SOLVER_EPARSE
 * when the bone's models_json is not a JSON object. */
int solver_twist_store(solver_bone *b, const solver_twist_model *m, const solver_twist_fit *fits,
                       size_t nfits);

#endif
