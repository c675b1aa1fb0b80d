/* calib.h - static calibration: a subject from one standing trial.
 *
 * Pure numeric code (no I/O). The caller reduces the static trial to one mean
 * position per marker, gathers the subject measurements it has (C3D
 * PROCESSING group, Vicon .vsk, command line) and calls calib_static(). The
 * joint centres follow the published Plug-in Gait rules (documented with
 * formulas and sources in docs/calibration.md):
 *   hip       Davis et al. 1991 regression in the pelvis frame;
 *   knee      chord rule: KneeWidth/2 + marker radius from KNE, in the plane
 *             of hip centre, THI and KNE, right angle at the joint centre;
 *             with a Knee Alignment Device (KAX KD1 KD2) the device's corner
 *             replaces KNE and KAX replaces THI;
 *   ankle     chord rule with knee centre, TIB, ANK and AnkleWidth; a medial
 *             malleolus marker (MAL ...) replaces TIB and gives the width,
 *             else a KAD's KAX does;
 *   shoulder  chord rule: ShoulderOffset + radius from SHO, plane of the
 *             thorax origin, SHO and the thorax "wand" direction;
 *   elbow     chord rule: ElbowWidth/2 + radius from ELB, plane of the
 *             shoulder centre, ELB and the elbow-flexion normal;
 *   wrist     WristWidth/2 + radius from the WRA/WRB midpoint,
 *             perpendicular to the bar and to the forearm (palmar);
 *   hand      chord rule: HandThickness/2 + radius from FIN.
 * Missing measurements are estimated from the markers by documented rules;
 * every value carries its source.
 *
 * Bones (OpenSim names) and frames follow subject.h: origin at the proximal
 * joint centre, x anterior, y proximal (superior for pelvis, torso and head),
 * z to the subject's right.
 */
#ifndef BONECAP_SOLVER_CALIB_H
#define BONECAP_SOLVER_CALIB_H

#include <stdbool.h>
#include <stddef.h>

#include "subject.h"

/* ---- geometric rules (exposed for tests and the generic model) ---- */

/* Chord rule. Finds the point j at distance delta from the marker c, in the
 * plane of a, b and c, such that the angle b-j-c is a right angle. Of the two
 * solutions it returns the one whose offset j - c points more along toward;
 * toward == NULL means "away from a" (the side opposite the wand, as in
 * Plug-in Gait's knee and ankle rules). Returns 0, or SOLVER_ESINGULAR when
 * a, b, c are collinear or delta >= |b - c|. */
int calib_chord(const double a[3], const double b[3], const double c[3], double delta,
                const double *toward, double out[3]);

/* Davis/Newington hip regression. Gives the hip centre of one side in the
 * Vicon pelvis frame (origin mid-ASIS, x forward, y to the left, z up), mm:
 *   C = 0.115 L - 15.3, theta = 0.5 rad, beta = 0.314 rad,
 *   x = C cos(theta) sin(beta) - (atd + r) cos(beta)
 *   y = side * (iad/2 - C sin(theta))        side = +1 left, -1 right
 *   z = -C cos(theta) cos(beta) - (atd + r) sin(beta)
 * with L the mean leg length, atd the ASIS-trochanter distance, r the marker
 * radius and iad the inter-ASIS distance. */
void calib_hip_regression(double mean_leg, double asis_troc, double inter_asis,
                          double marker_radius, int side, double out[3]);

/* Plug-in Gait's estimate of the ASIS-trochanter distance: 0.1288 L - 48.56. */
double calib_asis_troc_estimate(double leg_length);

/* Knee Alignment Device (KAD). The device's three arms meet at right angles
 * at its corner, which rests on the lateral knee; the markers KAX (on the
 * arm along the knee flexion axis), KD1 and KD2 sit one arm length from it,
 * so they form an equilateral triangle of side s and the corner lies
 * s / sqrt(6) from the triangle's centroid along its normal. Of the two
 * such points this returns the one nearer ref (a point on the leg's medial
 * side of the device, e.g. the midpoint of the hip centre and the ankle
 * marker). The result is Plug-in Gait's virtual KNE marker. Returns 0, or
 * SOLVER_ESINGULAR when the three markers are collinear. */
int calib_kad_vertex(const double kax[3], const double kd1[3], const double kd2[3],
                     const double ref[3], double out[3]);

/* Signed angle (degrees) from u to v about axis, both projected onto the
 * plane perpendicular to axis: positive when the turn from u to v is
 * anticlockwise looking down axis. NaN when a projection vanishes. */
double calib_axis_angle(const double axis[3], const double u[3], const double v[3]);

/* ---- measurements ---- */

typedef enum calib_meas_id {
    CALIB_BODYMASS = 0,
    CALIB_HEIGHT,
    CALIB_INTER_ASIS,
    CALIB_L_LEG,
    CALIB_R_LEG,
    CALIB_L_ASIS_TROC,
    CALIB_R_ASIS_TROC,
    CALIB_L_KNEE_WIDTH,
    CALIB_R_KNEE_WIDTH,
    CALIB_L_ANKLE_WIDTH,
    CALIB_R_ANKLE_WIDTH,
    CALIB_L_SHOULDER_OFFSET,
    CALIB_R_SHOULDER_OFFSET,
    CALIB_L_ELBOW_WIDTH,
    CALIB_R_ELBOW_WIDTH,
    CALIB_L_WRIST_WIDTH,
    CALIB_R_WRIST_WIDTH,
    CALIB_L_HAND_THICKNESS,
    CALIB_R_HAND_THICKNESS,
    CALIB_NMEAS
} calib_meas_id;

/* Vicon subject-parameter name of a measurement ("LeftKneeWidth"). */
const char *calib_meas_name(calib_meas_id id);

/* Measurement id from a Vicon name, case-insensitively, in either the .vsk
 * spelling ("LeftKneeWidth", "InterAsisDistance") or the C3D PROCESSING
 * spelling ("LKneeWidth", "LASISTROCANTERDISTANCE"); -1 when unknown. */
int calib_meas_find(const char *name);

typedef struct calib_meas {
    double value;    /* mm (kg for Bodymass); NaN = absent */
    char source[64]; /* where it came from, e.g. "vsk", "c3d PROCESSING",
                            "option", "estimated: marker path" */
} calib_meas;

/* ---- calibration ---- */

/* A named point: a marker's mean static position (world mm), or a Vicon
 * model output. Any NaN coordinate = labelled but never seen. */
typedef struct calib_point {
    char name[SOLVER_NAME_MAX];
    double p[3];
} calib_point;

typedef struct calib_input {
    const calib_point *markers; /* borrowed; un-prefixed names */
    size_t nmarkers;
    calib_meas meas[CALIB_NMEAS]; /* caller fills what it has; NaN = absent */
    double marker_diameter;       /* mm, > 0 */
    const solver_subject *model;  /* borrowed; NULL = the built-in Plug-in Gait model */
    const char *name;             /* subject name, may be NULL */
    bool use_model_outputs;       /* take joint centres from outputs[] */
    const calib_point *outputs;   /* borrowed Vicon outputs (LFEP, LFEO, LTIO,
                                     LCLO, LHUO, LRAO ...); may be NULL */
    size_t noutputs;
} calib_input;

/* Initialises in: no markers, every measurement absent, 14 mm markers. */
void calib_input_init(calib_input *in);

#define CALIB_MAX_JOINTS 24
#define CALIB_MAX_NOTES 64

/* What the calibration did, for the report and the tests. */
typedef struct calib_report {
    calib_meas meas[CALIB_NMEAS]; /* values used, with sources */
    size_t njoints;
    struct {
        char name[24];     /* "hip_l", "knee_r", "shoulder_l" ... */
        double p[3];       /* world mm */
        char vicon[8];     /* the Vicon output it corresponds to */
        bool from_outputs; /* taken from the Vicon outputs */
    } joints[CALIB_MAX_JOINTS];
    bool upper_body, head, hands;
    size_t nextra; /* markers beyond the model */
    struct {
        char marker[SOLVER_NAME_MAX];
        char bone[SOLVER_NAME_MAX]; /* "" when left out */
        double dist;                /* to the bone's segment, mm */
        bool by_assign;             /* chosen by the model's assign map */
    } extra[CALIB_MAX_NOTES];
    size_t ndropped; /* optional model markers absent */
    char dropped[CALIB_MAX_NOTES][SOLVER_NAME_MAX];
    char missing[SOLVER_NAME_MAX]; /* on SOLVER_EMISSING: the marker
                                              or output that was missing */
    bool missing_empty;            /* it is labelled but never seen */
    /* Per side (0 left, 1 right): which optional calibration markers the
     * rules used, and the angles they measured (degrees, NaN when not
     * measured). kad: KAX KD1 KD2 seen, the knee flexion axis came from the
     * device and the virtual KNE stood in for the KNE marker. mal: a medial
     * malleolus marker seen, the ankle centre lies in the plane of the knee
     * centre and both malleoli. thigh_rotation: Plug-in Gait's thigh
     * rotation offset, the angle about the thigh axis from the THI-wand
     * plane to the KAD plane. tibial_torsion: the angle about the tibia
     * axis from the knee flexion axis to the ankle axis (AJC to ANK),
     * positive for external rotation of the ankle axis; thigh_rotation is
     * positive when the KAD's axis is externally rotated from the wand's. */
    bool kad[2], mal[2];
    double thigh_rotation[2], tibial_torsion[2];
} calib_report;

/* Extra markers farther than this from every bone segment are left out. */
#define CALIB_EXTRA_MAX_DIST 200.0

/* Calibrates a subject. Borrows in; on success *out is a new subject (free
 * with solver_subject_free) already passed through solver_subject_finish.
 * rep (optional) is filled on success and, as far as known, on failure.
 * Returns 0, SOLVER_EMISSING (a required marker absent or never seen, or a
 * Vicon output missing with use_model_outputs; rep->missing names it),
 * SOLVER_ESINGULAR (degenerate geometry), SOLVER_EINVAL (bad input or a
 * model bone without a rule) or SOLVER_ENOMEM. err (optional) says why. */
int calib_static(const calib_input *in, solver_subject **out, calib_report *rep, solver_error *err);

/* ---- the generic model ---- */

/* Virtual static markers of a generic adult of the given height (mm),
 * standing, facing +x, z up, arms down with the elbows slightly flexed,
 * built from standard anthropometric proportions (docs/calibration.md).
 * Fills up to cap points into pts and the measurements into meas (sources
 * "generic"). Returns the number of points, or SOLVER_EINVAL when cap is too
 * small. */
int calib_generic_markers(double height, double marker_diameter, calib_point *pts, size_t cap,
                          calib_meas meas[CALIB_NMEAS]);

#endif
