/* calib.c - static calibration by the Plug-in Gait rules.
 *
 * DESIGN. calib_static() runs in four steps, all on mean static positions:
 *   1. find the markers the rules need and decide which body parts can be
 *      calibrated (the lower body is required; the upper body, head and
 *      hands are omitted when none of their markers is in the trial);
 *   2. complete the measurements (caller values first, then estimates);
 *   3. compute the joint centres (or take Vicon's stored ones) and a world
 *      frame for every bone;
 *   4. build the subject: bones in the model's order with rest pose and
 *      distal point, the model's markers in their bone frames, and any extra
 *      marker of the trial on the nearest bone (or as the model's "assign"
 *      map says).
 * The model (a solver_subject, or the built-in table below) supplies names,
 * parents, Unity names, roll references and weights; the geometry always
 * comes from the rules, which are keyed by the OpenSim bone names.
 */
#include "solver/calib.h"

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "solver/vecmath.h"

/* ---- Davis 1991 constants, as Plug-in Gait uses them ---- */
#define HIP_THETA 0.500000178813934
#define HIP_BETA 0.314000427722931
#define HIP_C_SLOPE 0.115
#define HIP_C_OFFSET 15.3
#define ATD_SLOPE 0.1288
#define ATD_OFFSET 48.56

/* ---- estimates when a measurement is absent (fractions of mean leg length) ---- */
#define EST_KNEE_WIDTH 0.115
#define EST_ANKLE_WIDTH 0.075
#define EST_SHOULDER_OFFSET 0.05
#define EST_ELBOW_WIDTH 0.085
#define EST_WRIST_WIDTH 0.06
#define EST_HAND_THICKNESS 0.033

/* Lumbar (L5/S1) point: from the midpoint of the hip centres, up and back in
 * the pelvis frame, as fractions of the inter-ASIS distance (ratios of the
 * generic OpenSim gait model: back joint 148 mm above and 30 mm behind the
 * hip midpoint for 256 mm between the ASIS). */
#define LUMBAR_UP 0.58
#define LUMBAR_BACK 0.12
/* Toes: length of the toes segment as a fraction of ankle-to-TOE distance. */
#define TOES_FRACTION 0.3
/* Weight of the parent's joint anchor in a bone's fit (the subject default). */
#define DEFAULT_JOINT_WEIGHT 10.0
/* Tie between two bones for an extra marker: prefer the proximal one. */
#define EXTRA_TIE_MM 5.0

int calib_chord(const double a[3], const double b[3], const double c[3], double delta,
                const double *toward, double out[3])
{
    double u[3], w[3], v[3];
    vm_sub(u, b, c);
    double len = vm_normalize(u);
    if (!(len > 0) || !(delta > 0) || delta >= len)
        return SOLVER_ESINGULAR;
    vm_sub(w, a, c);
    vm_axpy(v, w, -vm_dot(w, u), u);
    if (vm_normalize(v) < 1e-9 * (vm_norm(w) + 1))
        return SOLVER_ESINGULAR;
    double s = -1.0; /* away from a */
    if (toward)
        s = vm_dot(v, toward) >= 0 ? 1.0 : -1.0;
    double ca = delta / len;
    double sa = sqrt(1.0 - ca * ca);
    double j[3];
    vm_axpy(j, c, delta * ca, u);
    vm_axpy(j, j, s * delta * sa, v);
    vm_copy(out, j);
    return 0;
}

int calib_kad_vertex(const double kax[3], const double kd1[3], const double kd2[3],
                     const double ref[3], double out[3])
{
    double e1[3], e2[3], n[3], m[3], p[2][3];
    vm_sub(e1, kd1, kax);
    vm_sub(e2, kd2, kax);
    vm_cross(n, e1, e2);
    double side = (vm_dist(kax, kd1) + vm_dist(kax, kd2) + vm_dist(kd1, kd2)) / 3.0;
    if (!(vm_normalize(n) > 1e-9 * side * side) || !(side > 0))
        return SOLVER_ESINGULAR;
    for (int k = 0; k < 3; k++)
        m[k] = (kax[k] + kd1[k] + kd2[k]) / 3.0;
    /* Three perpendicular arms of length a = s / sqrt(2): the corner lies
     * a / sqrt(3) = s / sqrt(6) from the centroid of their tips. */
    double h = side / sqrt(6.0);
    vm_axpy(p[0], m, h, n);
    vm_axpy(p[1], m, -h, n);
    vm_copy(out, vm_dist(p[0], ref) <= vm_dist(p[1], ref) ? p[0] : p[1]);
    return 0;
}

double calib_axis_angle(const double axis[3], const double u[3], const double v[3])
{
    double a[3], pu[3], pv[3], x[3];
    vm_copy(a, axis);
    if (!(vm_normalize(a) > 0))
        return NAN;
    vm_axpy(pu, u, -vm_dot(u, a), a);
    vm_axpy(pv, v, -vm_dot(v, a), a);
    if (!(vm_normalize(pu) > 0) || !(vm_normalize(pv) > 0))
        return NAN;
    vm_cross(x, pu, pv);
    return atan2(vm_dot(x, a), vm_dot(pu, pv)) * 180.0 / 3.14159265358979323846;
}

double calib_asis_troc_estimate(double leg_length) { return ATD_SLOPE * leg_length - ATD_OFFSET; }

void calib_hip_regression(double mean_leg, double asis_troc, double inter_asis,
                          double marker_radius, int side, double out[3])
{
    double c = HIP_C_SLOPE * mean_leg - HIP_C_OFFSET;
    double t = asis_troc + marker_radius;
    out[0] = c * cos(HIP_THETA) * sin(HIP_BETA) - t * cos(HIP_BETA);
    out[1] = (side >= 0 ? 1.0 : -1.0) * (inter_asis / 2.0 - c * sin(HIP_THETA));
    out[2] = -c * cos(HIP_THETA) * cos(HIP_BETA) - t * sin(HIP_BETA);
}

/* ---- measurement names ---- */
static const char *const meas_names[CALIB_NMEAS] = {
    "Bodymass",
    "Height",
    "InterAsisDistance",
    "LeftLegLength",
    "RightLegLength",
    "LeftAsisTrocanterDistance",
    "RightAsisTrocanterDistance",
    "LeftKneeWidth",
    "RightKneeWidth",
    "LeftAnkleWidth",
    "RightAnkleWidth",
    "LeftShoulderOffset",
    "RightShoulderOffset",
    "LeftElbowWidth",
    "RightElbowWidth",
    "LeftWristWidth",
    "RightWristWidth",
    "LeftHandThickness",
    "RightHandThickness",
};

const char *calib_meas_name(calib_meas_id id)
{
    return (id >= 0 && id < CALIB_NMEAS) ? meas_names[id] : "";
}

int calib_meas_find(const char *name)
{
    for (int i = 0; i < CALIB_NMEAS; i++) {
        const char *n = meas_names[i];
        if (!strcasecmp(name, n))
            return i;
        /* C3D PROCESSING spelling: "Left" -> "L", "Right" -> "R". */
        const char *rest = NULL;
        char letter = 0;
        if (!strncmp(n, "Left", 4))
            rest = n + 4, letter = 'L';
        else if (!strncmp(n, "Right", 5))
            rest = n + 5, letter = 'R';
        if (rest && (name[0] == letter || name[0] == letter + 32) && !strcasecmp(name + 1, rest))
            return i;
    }
    return -1;
}

void calib_input_init(calib_input *in)
{
    memset(in, 0, sizeof *in);
    for (int i = 0; i < CALIB_NMEAS; i++)
        in->meas[i].value = NAN;
    in->marker_diameter = 14.0;
}

/* ---- the built-in model ---- */
enum { G_LOWER = 0, G_UPPER, G_HEAD, G_HAND };

typedef struct bone_def {
    const char *name, *parent, *unity, *roll_ref;
    int group;
    const char *anchor_marker; /* the joint slides with this parent marker */
    int joint;                 /* joint model (global mode), J_* below */
} bone_def;

/* Joint models of the built-in model (subject.h solver_joint; bone-local
 * axes x anterior, y proximal, z right, so flexion is about z on both
 * sides; ranges generous but anatomical, ab/adduction and axial rotation
 * symmetric because their sign flips with the side). They are relative to
 * the static pose the subject is calibrated in (elbows often flexed 20-30
 * degrees there, knees a little), hence the margins past full extension. */
enum {
    J_FREE,
    J_HIP,
    J_KNEE,
    J_ANKLE,
    J_TOES,
    J_TRUNK,
    J_HEAD,
    J_SHOULDER,
    J_ELBOW,
    J_RADIUS,
    J_WRIST
};

typedef struct joint_def {
    solver_joint_type type;
    double axes[2][3];
    int nranges;
    double range_deg[3][2];
} joint_def;

static const joint_def pig_joints[] = {
    [J_FREE] = {SOLVER_JOINT_FREE, {{0, 0, 1}, {1, 0, 0}}, 0, {{0}}},
    /* hip: ab/adduction, axial rotation, flexion (+) / extension */
    [J_HIP] = {SOLVER_JOINT_BALL, {{0, 0, 1}, {1, 0, 0}}, 3, {{-80, 80}, {-90, 90}, {-70, 150}}},
    /* knee: flexion is negative about z (the shank swings back) */
    [J_KNEE] = {SOLVER_JOINT_HINGE, {{0, 0, 1}, {1, 0, 0}}, 1, {{-170, 40}}},
    /* ankle: dorsi/plantar flexion about z, then inversion/eversion about x */
    [J_ANKLE] = {SOLVER_JOINT_UNIVERSAL, {{0, 0, 1}, {1, 0, 0}}, 2, {{-80, 80}, {-60, 60}}},
    [J_TOES] = {SOLVER_JOINT_FIXED, {{0, 0, 1}, {1, 0, 0}}, 0, {{0}}},
    /* torso on the pelvis: side bending, axial twist, flexion (-) */
    [J_TRUNK] = {SOLVER_JOINT_BALL, {{0, 0, 1}, {1, 0, 0}}, 3, {{-50, 50}, {-60, 60}, {-100, 60}}},
    [J_HEAD] = {SOLVER_JOINT_BALL, {{0, 0, 1}, {1, 0, 0}}, 3, {{-70, 70}, {-90, 90}, {-80, 80}}},
    [J_SHOULDER] = {SOLVER_JOINT_BALL,
                    {{0, 0, 1}, {1, 0, 0}},
                    3,
                    {{-160, 160}, {-120, 120}, {-100, 180}}},
    /* elbow: flexion is positive about z */
    [J_ELBOW] = {SOLVER_JOINT_HINGE, {{0, 0, 1}, {1, 0, 0}}, 1, {{-60, 170}}},
    /* radius on the ulna: pronation/supination about the forearm's long
     * axis (the axis itself is set per subject, see radius_axis) */
    [J_RADIUS] = {SOLVER_JOINT_HINGE, {{0, 1, 0}, {1, 0, 0}}, 1, {{-120, 120}}},
    /* wrist: flexion/extension about z, then radial/ulnar deviation about x */
    [J_WRIST] = {SOLVER_JOINT_UNIVERSAL, {{0, 0, 1}, {1, 0, 0}}, 2, {{-100, 100}, {-60, 60}}},
};

static const bone_def pig_bones[] = {
    {"pelvis", NULL, "Hips", NULL, G_LOWER, NULL, J_FREE},
    {"femur_l", "pelvis", "LeftUpperLeg", NULL, G_LOWER, NULL, J_HIP},
    {"tibia_l", "femur_l", "LeftLowerLeg", NULL, G_LOWER, NULL, J_KNEE},
    {"talus_l", "tibia_l", "LeftFoot", NULL, G_LOWER, NULL, J_ANKLE},
    {"toes_l", "talus_l", "LeftToes", NULL, G_LOWER, NULL, J_TOES},
    {"femur_r", "pelvis", "RightUpperLeg", NULL, G_LOWER, NULL, J_HIP},
    {"tibia_r", "femur_r", "RightLowerLeg", NULL, G_LOWER, NULL, J_KNEE},
    {"talus_r", "tibia_r", "RightFoot", NULL, G_LOWER, NULL, J_ANKLE},
    {"toes_r", "talus_r", "RightToes", NULL, G_LOWER, NULL, J_TOES},
    {"torso", "pelvis", "Spine", NULL, G_UPPER, NULL, J_TRUNK},
    {"head", "torso", "Head", NULL, G_HEAD, NULL, J_HEAD},
    {"humerus_l", "torso", "LeftUpperArm", "LWRB", G_UPPER, "LSHO", J_SHOULDER},
    {"ulna_l", "humerus_l", "", NULL, G_UPPER, NULL, J_ELBOW},
    {"radius_l", "ulna_l", "LeftLowerArm", "LWRB", G_UPPER, NULL, J_RADIUS},
    {"hand_l", "radius_l", "LeftHand", NULL, G_HAND, NULL, J_WRIST},
    {"humerus_r", "torso", "RightUpperArm", "RWRB", G_UPPER, "RSHO", J_SHOULDER},
    {"ulna_r", "humerus_r", "", NULL, G_UPPER, NULL, J_ELBOW},
    {"radius_r", "ulna_r", "RightLowerArm", "RWRB", G_UPPER, NULL, J_RADIUS},
    {"hand_r", "radius_r", "RightHand", NULL, G_HAND, NULL, J_WRIST},
};
#define NPIG_BONES (sizeof pig_bones / sizeof pig_bones[0])

typedef struct marker_def {
    const char *name, *bone;
    double weight;
} marker_def;

/* The knee and ankle markers sit on the epicondyle and malleolus, next to
 * the joint centres the rules hang from them; the wands (THI, TIB) move with
 * the soft tissue. Weighting KNE and ANK like the joint anchor keeps the
 * solved knee and ankle centres on them (docs/calibration.md). */
#define BONY_WEIGHT 10.0

static const marker_def pig_markers[] = {
    {"LASI", "pelvis", 1.0},
    {"RASI", "pelvis", 1.0},
    {"LPSI", "pelvis", 1.0},
    {"RPSI", "pelvis", 1.0},
    {"SACR", "pelvis", 1.0},
    {"LTHI", "femur_l", 1.0},
    {"LKNE", "femur_l", BONY_WEIGHT},
    {"LTIB", "tibia_l", 1.0},
    {"LANK", "tibia_l", BONY_WEIGHT},
    {"LHEE", "talus_l", 1.0},
    {"LTOE", "talus_l", 1.0},
    {"RTHI", "femur_r", 1.0},
    {"RKNE", "femur_r", BONY_WEIGHT},
    {"RTIB", "tibia_r", 1.0},
    {"RANK", "tibia_r", BONY_WEIGHT},
    {"RHEE", "talus_r", 1.0},
    {"RTOE", "talus_r", 1.0},
    {"C7", "torso", 1.0},
    {"T10", "torso", 1.0},
    {"CLAV", "torso", 1.0},
    {"STRN", "torso", 1.0},
    {"RBAK", "torso", 1.0},
    {"LSHO", "torso", 1.0},
    {"RSHO", "torso", 1.0},
    {"LFHD", "head", 1.0},
    {"RFHD", "head", 1.0},
    {"LBHD", "head", 1.0},
    {"RBHD", "head", 1.0},
    {"LUPA", "humerus_l", 1.0},
    {"LELB", "humerus_l", 1.0},
    {"LWRB", "ulna_l", 1.0},
    {"LFRM", "radius_l", 1.0},
    {"LWRA", "radius_l", 1.0},
    {"LFIN", "hand_l", 1.0},
    {"RUPA", "humerus_r", 1.0},
    {"RELB", "humerus_r", 1.0},
    {"RWRB", "ulna_r", 1.0},
    {"RFRM", "radius_r", 1.0},
    {"RWRA", "radius_r", 1.0},
    {"RFIN", "hand_r", 1.0},
};
#define NPIG_MARKERS (sizeof pig_markers / sizeof pig_markers[0])

/* Markers the rules need, per group. The pelvis also needs LPSI+RPSI or SACR. */
static const char *const req_lower[] = {"LASI", "RASI", "LTHI", "LKNE", "LTIB", "LANK",
                                        "LTOE", "RTHI", "RKNE", "RTIB", "RANK", "RTOE"};
static const char *const req_upper[] = {"C7",   "T10",  "CLAV", "STRN", "LSHO", "RSHO",
                                        "LELB", "RELB", "LWRA", "LWRB", "RWRA", "RWRB"};
/* Markers whose presence means "this trial has a Plug-in Gait upper body"
 * (C7 alone does not: lower-body sets often carry it). */
static const char *const trig_upper[] = {"CLAV", "STRN", "T10",  "LSHO", "RSHO",
                                         "LELB", "RELB", "LWRA", "RWRA"};
static const char *const req_head[] = {"LFHD", "RFHD", "LBHD", "RBHD"};
static const char *const req_hand[] = {"LFIN", "RFIN"};

/* ---- internal model description (from a solver_subject or the table) ---- */
typedef struct mbone {
    char name[SOLVER_NAME_MAX], parent[SOLVER_NAME_MAX];
    char unity[32], mesh[256], roll_ref[SOLVER_NAME_MAX], anchor_marker[SOLVER_NAME_MAX];
    double joint_weight;
    const char *models_json; /* borrowed from the model */
    solver_joint joint;
} mbone;

typedef struct mmarker {
    char name[SOLVER_NAME_MAX], bone[SOLVER_NAME_MAX];
    double weight;
} mmarker;

typedef struct mmodel {
    char name[64], mode[16];
    double predict_max_s;
    size_t nbones, nmarkers, nassign;
    mbone *bones;
    mmarker *markers;
    mmarker *assign; /* weight unused */
} mmodel;

static void mmodel_fini(mmodel *m)
{
    free(m->bones);
    free(m->markers);
    free(m->assign);
}

static void copy_name(char *dst, size_t size, const char *src)
{
    snprintf(dst, size, "%s", src ? src : "");
}

static int mmodel_init(mmodel *m, const solver_subject *s)
{
    memset(m, 0, sizeof *m);
    size_t nb = s ? s->nbones : NPIG_BONES;
    size_t nm = s ? s->nmarkers : NPIG_MARKERS;
    size_t na = s ? s->nassign : 0;
    m->bones = calloc(nb ? nb : 1, sizeof *m->bones);
    m->markers = calloc(nm ? nm : 1, sizeof *m->markers);
    m->assign = calloc(na ? na : 1, sizeof *m->assign);
    if (!m->bones || !m->markers || !m->assign) {
        mmodel_fini(m);
        return SOLVER_ENOMEM;
    }
    m->nbones = nb;
    m->nmarkers = nm;
    m->nassign = na;
    if (!s) {
        copy_name(m->name, sizeof m->name, "pig_fullbody");
        copy_name(m->mode, sizeof m->mode, "local");
        m->predict_max_s = 0.1;
        for (size_t i = 0; i < nb; i++) {
            mbone *b = &m->bones[i];
            copy_name(b->name, sizeof b->name, pig_bones[i].name);
            copy_name(b->parent, sizeof b->parent, pig_bones[i].parent);
            copy_name(b->unity, sizeof b->unity, pig_bones[i].unity);
            copy_name(b->roll_ref, sizeof b->roll_ref, pig_bones[i].roll_ref);
            copy_name(b->anchor_marker, sizeof b->anchor_marker, pig_bones[i].anchor_marker);
            b->joint_weight = DEFAULT_JOINT_WEIGHT;
            const joint_def *jd = &pig_joints[pig_bones[i].joint];
            b->joint.type = jd->type;
            b->joint.given = true;
            memcpy(b->joint.axes, jd->axes, sizeof b->joint.axes);
            b->joint.nranges = jd->nranges;
            memcpy(b->joint.range_deg, jd->range_deg, sizeof b->joint.range_deg);
        }
        for (size_t i = 0; i < nm; i++) {
            copy_name(m->markers[i].name, SOLVER_NAME_MAX, pig_markers[i].name);
            copy_name(m->markers[i].bone, SOLVER_NAME_MAX, pig_markers[i].bone);
            m->markers[i].weight = pig_markers[i].weight;
        }
        return 0;
    }
    copy_name(m->name, sizeof m->name, s->model[0] ? s->model : s->name);
    copy_name(m->mode, sizeof m->mode, s->mode[0] ? s->mode : "local");
    m->predict_max_s = s->predict_max_s;
    for (size_t i = 0; i < nb; i++) {
        const solver_bone *sb = &s->bones[i];
        mbone *b = &m->bones[i];
        copy_name(b->name, sizeof b->name, sb->name);
        if (sb->parent >= 0 && (size_t)sb->parent < nb)
            copy_name(b->parent, sizeof b->parent, s->bones[sb->parent].name);
        copy_name(b->unity, sizeof b->unity, sb->unity);
        copy_name(b->mesh, sizeof b->mesh, sb->mesh);
        if (sb->roll_ref >= 0 && (size_t)sb->roll_ref < s->nmarkers)
            copy_name(b->roll_ref, sizeof b->roll_ref, s->markers[sb->roll_ref].name);
        if (sb->anchor_marker >= 0 && (size_t)sb->anchor_marker < s->nmarkers)
            copy_name(b->anchor_marker, sizeof b->anchor_marker,
                      s->markers[sb->anchor_marker].name);
        b->joint_weight = sb->joint_weight > 0 ? sb->joint_weight : DEFAULT_JOINT_WEIGHT;
        b->models_json = sb->models_json;
        b->joint = sb->joint;
    }
    for (size_t i = 0; i < nm; i++) {
        const solver_marker *sm = &s->markers[i];
        copy_name(m->markers[i].name, SOLVER_NAME_MAX, sm->name);
        if (sm->bone >= 0 && (size_t)sm->bone < nb)
            copy_name(m->markers[i].bone, SOLVER_NAME_MAX, s->bones[sm->bone].name);
        m->markers[i].weight = sm->weight > 0 ? sm->weight : 1.0;
    }
    for (size_t i = 0; i < na; i++) {
        copy_name(m->assign[i].name, SOLVER_NAME_MAX, s->assign[i].marker);
        if (s->assign[i].bone >= 0 && (size_t)s->assign[i].bone < nb)
            copy_name(m->assign[i].bone, SOLVER_NAME_MAX, s->bones[s->assign[i].bone].name);
    }
    return 0;
}

/* A radius hinged on its ulna pronates about the line from its origin (the
 * elbow centre) to the ulna's marker farthest from it (WRB, on the ulnar
 * styloid), else to the ulna's distal end: the forearm's long axis through
 * the distal radio-ulnar joint. Set in the radius frame of subject s. */
static void radius_axis(solver_subject *s, size_t i)
{
    solver_bone *b = &s->bones[i];
    if (strncmp(b->name, "radius", 6) || b->joint.type != SOLVER_JOINT_HINGE || b->parent < 0 ||
        strncmp(s->bones[b->parent].name, "ulna", 4))
        return;
    const solver_bone *u = &s->bones[b->parent];
    double Rr[9], Ru[9], far[3], best = -1;
    vm_quat_to_mat(Rr, b->rest_q);
    vm_quat_to_mat(Ru, u->rest_q);
    vm_mat_mulv(far, Ru, u->distal);
    vm_add(far, far, u->rest_p);
    for (size_t m = 0; m < s->nmarkers; m++) {
        if (s->markers[m].bone != b->parent)
            continue;
        double w[3];
        vm_mat_mulv(w, Ru, s->markers[m].pos);
        vm_add(w, w, u->rest_p);
        double dd = vm_dist(w, b->rest_p);
        if (dd > best) {
            best = dd;
            vm_copy(far, w);
        }
    }
    double d[3], l[3];
    vm_sub(d, far, b->rest_p);
    vm_mat_tmulv(l, Rr, d);
    if (vm_normalize(l) > 1.0)
        vm_copy(b->joint.axes[0], l);
}

/* ---- marker access ---- */
typedef struct ctx {
    const calib_input *in;
    calib_report *rep;
    solver_error *err;
    double r; /* marker radius */
    /* Per side (0 left, 1 right), set before the measurements: a Knee
     * Alignment Device seen (then vkne is its virtual KNE), the medial
     * malleolus marker seen (NULL when not), and the knee point the rules
     * hang the knee centre from (the KNE marker or vkne). */
    bool kad[2];
    double vkne[2][3];
    const double *mal[2];
    const double *kne[2];
} ctx;

static void set_err(ctx *c, const char *fmt, const char *arg)
{
    if (c->err) {
        snprintf(c->err->msg, sizeof c->err->msg, fmt, arg);
    }
}

/* Index of a marker in the input, or -1. */
static long find_point(const calib_point *pts, size_t n, const char *name)
{
    for (size_t i = 0; i < n; i++)
        if (!strcasecmp(pts[i].name, name))
            return (long)i;
    return -1;
}

/* 1 present and seen, 0 absent, -1 labelled but never seen. */
static int marker_state(const ctx *c, const char *name)
{
    long i = find_point(c->in->markers, c->in->nmarkers, name);
    if (i < 0)
        return 0;
    return vm_isfinite3(c->in->markers[i].p) ? 1 : -1;
}

static const double *mk(const ctx *c, const char *name)
{
    long i = find_point(c->in->markers, c->in->nmarkers, name);
    return (i >= 0 && vm_isfinite3(c->in->markers[i].p)) ? c->in->markers[i].p : NULL;
}

static int need(ctx *c, const char *name)
{
    int st = marker_state(c, name);
    if (st == 1)
        return 0;
    if (c->rep) {
        copy_name(c->rep->missing, sizeof c->rep->missing, name);
        c->rep->missing_empty = st < 0;
    }
    if (st < 0)
        set_err(c, "marker %s is missing from every static frame", name);
    else
        set_err(c, "marker %s is not in the static trial", name);
    return SOLVER_EMISSING;
}

/* A part is attempted when at least one of its markers is seen: labels that
 * never carry data (a full-body label set on a lower-body session) do not
 * count. */
static bool any_seen(const ctx *c, const char *const *names, size_t n)
{
    for (size_t i = 0; i < n; i++)
        if (marker_state(c, names[i]) == 1)
            return true;
    return false;
}

static int need_all(ctx *c, const char *const *names, size_t n)
{
    for (size_t i = 0; i < n; i++) {
        int rc = need(c, names[i]);
        if (rc)
            return rc;
    }
    return 0;
}

/* ---- geometry ---- */
/* Rotation with y along ydir and z as close to zhint as possible, x = y x z. */
static int frame_yz(const double ydir[3], const double zhint[3], double R[9])
{
    double x[3], y[3], z[3];
    vm_copy(y, ydir);
    if (!(vm_normalize(y) > 0))
        return SOLVER_ESINGULAR;
    vm_axpy(z, zhint, -vm_dot(zhint, y), y);
    if (!(vm_normalize(z) > 1e-9))
        return SOLVER_ESINGULAR;
    vm_cross(x, y, z);
    vm_mat_from_axes(R, x, y, z);
    return 0;
}

/* Rotation with x along xdir and z as close to zhint as possible, y = z x x. */
static int frame_xz(const double xdir[3], const double zhint[3], double R[9])
{
    double x[3], y[3], z[3];
    vm_copy(x, xdir);
    if (!(vm_normalize(x) > 0))
        return SOLVER_ESINGULAR;
    vm_axpy(z, zhint, -vm_dot(zhint, x), x);
    if (!(vm_normalize(z) > 1e-9))
        return SOLVER_ESINGULAR;
    vm_cross(y, z, x);
    vm_mat_from_axes(R, x, y, z);
    return 0;
}

static double dist_to_segment(const double p[3], const double a[3], const double b[3])
{
    double ab[3], ap[3];
    vm_sub(ab, b, a);
    vm_sub(ap, p, a);
    double l2 = vm_dot(ab, ab);
    double t = l2 > 0 ? vm_dot(ap, ab) / l2 : 0;
    if (t < 0)
        t = 0;
    if (t > 1)
        t = 1;
    double q[3];
    vm_axpy(q, a, t, ab);
    return vm_dist(p, q);
}

/* Where the rules put each bone. */
typedef struct bone_geo {
    bool ok;
    double o[3]; /* origin, world */
    double R[9]; /* local -> world */
    double d[3]; /* distal point, world */
} bone_geo;

typedef struct geo {
    bone_geo b[NPIG_BONES];
} geo;

static int pig_index(const char *bone)
{
    for (size_t i = 0; i < NPIG_BONES; i++)
        if (!strcmp(pig_bones[i].name, bone))
            return (int)i;
    return -1;
}

static void add_joint(ctx *c, const char *name, const double p[3], const char *vicon, bool from)
{
    calib_report *r = c->rep;
    if (!r || r->njoints >= CALIB_MAX_JOINTS)
        return;
    copy_name(r->joints[r->njoints].name, sizeof r->joints[0].name, name);
    vm_copy(r->joints[r->njoints].p, p);
    copy_name(r->joints[r->njoints].vicon, sizeof r->joints[0].vicon, vicon);
    r->joints[r->njoints].from_outputs = from;
    r->njoints++;
}

/* A joint centre: computed by the rule, or taken from the Vicon outputs. */
static int joint(ctx *c, const char *name, const char *vicon, const char *alt,
                 const double computed[3], double out[3])
{
    if (c->in->use_model_outputs && vicon) {
        long i = -1;
        if (c->in->outputs)
            i = find_point(c->in->outputs, c->in->noutputs, vicon);
        if ((i < 0 || !vm_isfinite3(c->in->outputs[i].p)) && alt && c->in->outputs)
            i = find_point(c->in->outputs, c->in->noutputs, alt);
        if (i < 0 || !vm_isfinite3(c->in->outputs[i].p)) {
            if (c->rep) {
                copy_name(c->rep->missing, sizeof c->rep->missing, vicon);
                c->rep->missing_empty = i >= 0;
            }
            set_err(c, "Vicon output %s is not in the static trial", vicon);
            return SOLVER_EMISSING;
        }
        vm_copy(out, c->in->outputs[i].p);
        add_joint(c, name, out, vicon, true);
        return 0;
    }
    vm_copy(out, computed);
    add_joint(c, name, out, vicon ? vicon : "", false);
    return 0;
}

static void set_meas(calib_meas *m, double v, const char *src)
{
    m->value = v;
    copy_name(m->source, sizeof m->source, src);
}

static bool have(const calib_meas *m) { return isfinite(m->value) && m->value != 0; }

static const char *const knee_medial[] = {"KNEin", "KNEM", "MKNE", "KNM", NULL};
static const char *const ankle_medial[] = {"ANKin", "ANKM", "MANK", "MMAL",
                                           "MAL",   "MED",  "MMA",  NULL};
/* The Knee Alignment Device's markers (Plug-in Gait names, after the side letter). */
static const char *const kad_names[] = {"KAX", "KD1", "KD2"};

/* Width from a medial marker: centre distance less one marker diameter. */
static bool medial_width(ctx *c, char side, const char *lateral, const char *const *suffixes,
                         double *w, char *src, size_t srcsize)
{
    char lat[16], med[16];
    snprintf(lat, sizeof lat, "%c%s", side, lateral);
    const double *pl = mk(c, lat);
    if (!pl)
        return false;
    for (size_t k = 0; suffixes[k]; k++) {
        snprintf(med, sizeof med, "%c%s", side, suffixes[k]);
        const double *pm = mk(c, med);
        if (pm) {
            *w = vm_dist(pl, pm) - 2 * c->r;
            snprintf(src, srcsize, "estimated: %s-%s minus diameter", lat, med);
            return *w > 0;
        }
    }
    return false;
}

/* Fills meas[] with the caller's values and estimates for the rest. */
static void complete_measurements(ctx *c, calib_meas *m, bool upper)
{
    const calib_input *in = c->in;
    for (int i = 0; i < CALIB_NMEAS; i++) {
        m[i] = in->meas[i];
        if (!have(&m[i])) {
            m[i].value = NAN;
            m[i].source[0] = 0;
        } else if (!m[i].source[0]) {
            copy_name(m[i].source, sizeof m[i].source, "given");
        }
    }
    const char sides[2] = {'L', 'R'};
    for (int s = 0; s < 2; s++) {
        int id = s ? CALIB_R_LEG : CALIB_L_LEG;
        if (!have(&m[id])) {
            char a[8], n[8];
            snprintf(a, sizeof a, "%cASI", sides[s]);
            snprintf(n, sizeof n, "%cANK", sides[s]);
            set_meas(&m[id], vm_dist(mk(c, a), c->kne[s]) + vm_dist(c->kne[s], mk(c, n)),
                     c->kad[s] ? "estimated: ASIS-KAD knee-ANK marker path"
                               : "estimated: ASIS-KNE-ANK marker path");
        }
    }
    double leg = 0.5 * (m[CALIB_L_LEG].value + m[CALIB_R_LEG].value);
    if (!have(&m[CALIB_INTER_ASIS]))
        set_meas(&m[CALIB_INTER_ASIS], vm_dist(mk(c, "LASI"), mk(c, "RASI")),
                 "estimated: ASIS marker distance");
    for (int s = 0; s < 2; s++) {
        int atd = s ? CALIB_R_ASIS_TROC : CALIB_L_ASIS_TROC;
        int legid = s ? CALIB_R_LEG : CALIB_L_LEG;
        if (!have(&m[atd]))
            set_meas(&m[atd], calib_asis_troc_estimate(m[legid].value),
                     "estimated: 0.1288 LegLength - 48.56");
        struct {
            int id;
            double frac;
            const char *lateral;
            const char *const *medial;
            bool upper;
        } w[] = {
            {s ? CALIB_R_KNEE_WIDTH : CALIB_L_KNEE_WIDTH, EST_KNEE_WIDTH, "KNE", knee_medial,
             false},
            {s ? CALIB_R_ANKLE_WIDTH : CALIB_L_ANKLE_WIDTH, EST_ANKLE_WIDTH, "ANK", ankle_medial,
             false},
            {s ? CALIB_R_SHOULDER_OFFSET : CALIB_L_SHOULDER_OFFSET, EST_SHOULDER_OFFSET, NULL, NULL,
             true},
            {s ? CALIB_R_ELBOW_WIDTH : CALIB_L_ELBOW_WIDTH, EST_ELBOW_WIDTH, NULL, NULL, true},
            {s ? CALIB_R_WRIST_WIDTH : CALIB_L_WRIST_WIDTH, EST_WRIST_WIDTH, NULL, NULL, true},
            {s ? CALIB_R_HAND_THICKNESS : CALIB_L_HAND_THICKNESS, EST_HAND_THICKNESS, NULL, NULL,
             true},
        };
        for (size_t k = 0; k < sizeof w / sizeof w[0]; k++) {
            if (have(&m[w[k].id]) || (w[k].upper && !upper))
                continue;
            double v;
            char src[64];
            if (w[k].medial &&
                medial_width(c, sides[s], w[k].lateral, w[k].medial, &v, src, sizeof src)) {
                set_meas(&m[w[k].id], v, src);
            } else {
                snprintf(src, sizeof src, "estimated: %.3g x mean leg length", w[k].frac);
                set_meas(&m[w[k].id], w[k].frac * leg, src);
            }
        }
    }
}

/* Computes every joint centre and bone frame. */
static int compute_geometry(ctx *c, const calib_meas *m, bool upper, bool head, bool hands, geo *g)
{
    const double r = c->r;
    int rc;
    memset(g, 0, sizeof *g);

    /* Pelvis (Vicon frame: origin mid-ASIS, y to LASI, x forward, z up). */
    const double *lasi = mk(c, "LASI"), *rasi = mk(c, "RASI");
    double sacr[3], mid_asis[3], px[3], py[3], pz[3], t[3];
    if (mk(c, "LPSI") && mk(c, "RPSI"))
        vm_mid(sacr, mk(c, "LPSI"), mk(c, "RPSI"));
    else
        vm_copy(sacr, mk(c, "SACR"));
    vm_mid(mid_asis, lasi, rasi);
    vm_sub(py, lasi, rasi);
    if (!(vm_normalize(py) > 0))
        return SOLVER_ESINGULAR;
    vm_sub(t, mid_asis, sacr);
    vm_axpy(px, t, -vm_dot(t, py), py);
    if (!(vm_normalize(px) > 0))
        return SOLVER_ESINGULAR;
    vm_cross(pz, px, py);

    double leg = 0.5 * (m[CALIB_L_LEG].value + m[CALIB_R_LEG].value);
    double iad = m[CALIB_INTER_ASIS].value;
    double hjc[2][3], kjc[2][3], ajc[2][3], toe[2][3];
    const char sides[2] = {'L', 'R'};
    for (int s = 0; s < 2; s++) {
        double h[3], w[3];
        calib_hip_regression(leg, m[s ? CALIB_R_ASIS_TROC : CALIB_L_ASIS_TROC].value, iad, r,
                             s ? -1 : 1, h);
        vm_copy(w, mid_asis);
        vm_axpy(w, w, h[0], px);
        vm_axpy(w, w, h[1], py);
        vm_axpy(w, w, h[2], pz);
        if ((rc = joint(c, s ? "hip_r" : "hip_l", s ? "RFEP" : "LFEP", NULL, w, hjc[s])))
            return rc;
    }
    for (int s = 0; s < 2; s++) {
        char thi[8], kne[8], tib[8], ank[8];
        snprintf(thi, sizeof thi, "%cTHI", sides[s]);
        snprintf(kne, sizeof kne, "%cKNE", sides[s]);
        snprintf(tib, sizeof tib, "%cTIB", sides[s]);
        snprintf(ank, sizeof ank, "%cANK", sides[s]);
        char kax[8];
        snprintf(kax, sizeof kax, "%cKAX", sides[s]);
        double w[3], wthi[3];
        double dk = m[s ? CALIB_R_KNEE_WIDTH : CALIB_L_KNEE_WIDTH].value / 2 + r;
        /* With a KAD the plane of the chord is that of the hip centre, the
         * virtual KNE and KAX, which contains the knee flexion axis; the
         * thigh wand plane gives the thigh rotation offset. */
        const double *plane = c->kad[s] ? mk(c, kax) : mk(c, thi);
        if (!c->in->use_model_outputs && calib_chord(plane, hjc[s], c->kne[s], dk, NULL, w) != 0) {
            set_err(c,
                    c->kad[s] ? "knee rule degenerate (%s, KAD and hip collinear or too close)"
                              : "knee rule degenerate (%s, thigh marker and hip collinear or "
                                "too close)",
                    kne);
            return SOLVER_ESINGULAR;
        }
        if ((rc = joint(c, s ? "knee_r" : "knee_l", s ? "RFEO" : "LFEO", NULL, w, kjc[s])))
            return rc;
        if (c->rep && c->kad[s] &&
            calib_chord(mk(c, thi), hjc[s], c->kne[s], dk, NULL, wthi) == 0) {
            double ax[3], u[3], v[3];
            vm_sub(ax, hjc[s], c->kne[s]);
            vm_sub(u, wthi, c->kne[s]);
            vm_sub(v, kjc[s], c->kne[s]);
            c->rep->thigh_rotation[s] = (s ? -1.0 : 1.0) * calib_axis_angle(ax, u, v);
        }
        double da = m[s ? CALIB_R_ANKLE_WIDTH : CALIB_L_ANKLE_WIDTH].value / 2 + r;
        /* The ankle chord's plane: both malleoli when the medial one is seen
         * (the centre on its side), else the KAD axis, else the shank wand. */
        int arc;
        if (c->mal[s]) {
            double toward[3];
            vm_sub(toward, c->mal[s], mk(c, ank));
            arc = calib_chord(c->mal[s], kjc[s], mk(c, ank), da, toward, w);
        } else {
            arc = calib_chord(c->kad[s] ? mk(c, kax) : mk(c, tib), kjc[s], mk(c, ank), da, NULL, w);
        }
        if (!c->in->use_model_outputs && arc != 0) {
            set_err(c, "ankle rule degenerate (%s, tibia marker and knee collinear)", ank);
            return SOLVER_ESINGULAR;
        }
        if ((rc = joint(c, s ? "ankle_r" : "ankle_l", s ? "RTIO" : "LTIO", NULL, w, ajc[s])))
            return rc;
        if (c->rep && (c->kad[s] || c->mal[s])) {
            /* Knee axis lateral = knee point - knee centre; ankle axis
             * lateral = ANK - ankle centre; about the tibia's proximal axis
             * an external rotation is positive on the left, negative on the
             * right. */
            double ax[3], u[3], v[3];
            vm_sub(ax, kjc[s], ajc[s]);
            vm_sub(u, c->kne[s], kjc[s]);
            vm_sub(v, mk(c, ank), ajc[s]);
            c->rep->tibial_torsion[s] = (s ? -1.0 : 1.0) * calib_axis_angle(ax, u, v);
        }
    }

    /* Pelvis bone: origin mid-hip, y up, z right. */
    double right[3], mid_hip[3], lumbar[3];
    vm_scale(right, py, -1);
    vm_mid(mid_hip, hjc[0], hjc[1]);
    vm_copy(lumbar, mid_hip);
    vm_axpy(lumbar, lumbar, LUMBAR_UP * iad, pz);
    vm_axpy(lumbar, lumbar, -LUMBAR_BACK * iad, px);
    bone_geo *b = &g->b[pig_index("pelvis")];
    vm_mat_from_axes(b->R, px, pz, right);
    vm_copy(b->o, mid_hip);
    vm_copy(b->d, lumbar);
    b->ok = true;

    for (int s = 0; s < 2; s++) {
        const double sign = s ? 1.0 : -1.0; /* lateral = sign * right */
        char ank[8], toem[8];
        snprintf(ank, sizeof ank, "%cANK", sides[s]);
        snprintf(toem, sizeof toem, "%cTOE", sides[s]);
        double y[3], z[3];
        bone_geo *fe = &g->b[pig_index(s ? "femur_r" : "femur_l")];
        vm_sub(y, hjc[s], kjc[s]);
        vm_sub(z, c->kne[s], kjc[s]);
        vm_scale(z, z, sign);
        if (frame_yz(y, z, fe->R))
            return SOLVER_ESINGULAR;
        vm_copy(fe->o, hjc[s]);
        vm_copy(fe->d, kjc[s]);
        fe->ok = true;

        bone_geo *ti = &g->b[pig_index(s ? "tibia_r" : "tibia_l")];
        vm_sub(y, kjc[s], ajc[s]);
        vm_sub(z, mk(c, ank), ajc[s]);
        vm_scale(z, z, sign);
        if (frame_yz(y, z, ti->R))
            return SOLVER_ESINGULAR;
        vm_copy(ti->o, kjc[s]);
        vm_copy(ti->d, ajc[s]);
        ti->ok = true;

        bone_geo *ta = &g->b[pig_index(s ? "talus_r" : "talus_l")];
        vm_sub(y, ajc[s], mk(c, toem));
        vm_mat_col(z, ti->R, 2);
        if (frame_yz(y, z, ta->R))
            return SOLVER_ESINGULAR;
        double xf[3], yf[3];
        vm_mat_col(xf, ta->R, 0);
        vm_mat_col(yf, ta->R, 1);
        vm_axpy(toe[s], mk(c, toem), -r, xf); /* toe joint under the TOE marker */
        vm_copy(ta->o, ajc[s]);
        vm_copy(ta->d, toe[s]);
        ta->ok = true;
        add_joint(c, s ? "toe_r" : "toe_l", toe[s], "", false);

        bone_geo *to = &g->b[pig_index(s ? "toes_r" : "toes_l")];
        memcpy(to->R, ta->R, sizeof to->R);
        vm_copy(to->o, toe[s]);
        vm_axpy(to->d, toe[s], -TOES_FRACTION * vm_dist(ajc[s], mk(c, toem)), yf);
        to->ok = true;
    }
    add_joint(c, "lumbar", lumbar, "", false);
    if (!upper)
        return 0;

    /* Thorax (Plug-in Gait): up from mid STRN/T10 to mid CLAV/C7, forward
     * from mid C7/T10 to mid CLAV/STRN, origin CLAV moved back one radius. */
    const double *clav = mk(c, "CLAV"), *c7 = mk(c, "C7"), *strn = mk(c, "STRN"),
                 *t10 = mk(c, "T10");
    double upm[3], lom[3], fr[3], bk[3], tup[3], tfx[3], tz[3], tho[3], neck[3];
    vm_mid(upm, clav, c7);
    vm_mid(lom, strn, t10);
    vm_mid(fr, clav, strn);
    vm_mid(bk, c7, t10);
    vm_sub(tup, upm, lom);
    if (!(vm_normalize(tup) > 0))
        return SOLVER_ESINGULAR;
    vm_sub(t, fr, bk);
    vm_axpy(tfx, t, -vm_dot(t, tup), tup);
    if (!(vm_normalize(tfx) > 0))
        return SOLVER_ESINGULAR;
    vm_cross(tz, tfx, tup);
    vm_axpy(tho, clav, -r, tfx);
    vm_mid(neck, c7, clav);
    add_joint(c, "thorax", tho, "TRXO", false);
    bone_geo *tb = &g->b[pig_index("torso")];
    vm_mat_from_axes(tb->R, tfx, tup, tz);
    vm_copy(tb->o, lumbar);
    vm_copy(tb->d, neck);
    tb->ok = true;
    add_joint(c, "neck", neck, "", false);

    if (head) {
        const double *lf = mk(c, "LFHD"), *rf = mk(c, "RFHD"), *lb = mk(c, "LBHD"),
                     *rb = mk(c, "RBHD");
        double f[3], bh[3], l[3], rr[3], x[3], z[3], cen[3];
        vm_mid(f, lf, rf);
        vm_mid(bh, lb, rb);
        vm_mid(l, lf, lb);
        vm_mid(rr, rf, rb);
        vm_sub(x, f, bh);
        vm_sub(z, rr, l);
        bone_geo *hb = &g->b[pig_index("head")];
        if (frame_xz(x, z, hb->R))
            return SOLVER_ESINGULAR;
        vm_mid(cen, f, bh);
        vm_copy(hb->o, neck);
        vm_copy(hb->d, cen);
        hb->ok = true;
    }

    for (int s = 0; s < 2; s++) {
        const double sign = s ? 1.0 : -1.0;
        char n[8];
        snprintf(n, sizeof n, "%cSHO", sides[s]);
        const double *sho = mk(c, n);
        snprintf(n, sizeof n, "%cELB", sides[s]);
        const double *elb = mk(c, n);
        snprintf(n, sizeof n, "%cWRA", sides[s]);
        const double *wra = mk(c, n);
        snprintf(n, sizeof n, "%cWRB", sides[s]);
        const double *wrb = mk(c, n);
        double sh[3], wand[3], a[3], toward[3], sjc[3], ejc[3], wjc[3], wri[3], w[3];

        /* Shoulder: wand perpendicular to the thorax x axis and to SHO. */
        vm_sub(sh, sho, tho);
        if (s)
            vm_cross(wand, sh, tfx);
        else
            vm_cross(wand, tfx, sh);
        if (!(vm_normalize(wand) > 0))
            return SOLVER_ESINGULAR;
        vm_add(a, tho, wand);
        vm_scale(toward, wand, -1);
        double dsho = m[s ? CALIB_R_SHOULDER_OFFSET : CALIB_L_SHOULDER_OFFSET].value + r;
        if (!c->in->use_model_outputs && calib_chord(a, tho, sho, dsho, toward, w) != 0) {
            set_err(c, "shoulder rule degenerate (%s)", sides[s] == 'L' ? "LSHO" : "RSHO");
            return SOLVER_ESINGULAR;
        }
        if ((rc = joint(c, s ? "shoulder_r" : "shoulder_l", s ? "RCLO" : "LCLO",
                        s ? "RHUP" : "LHUP", w, sjc)))
            return rc;

        /* Elbow: in the plane of the humerus and the normal of the plane
         * (shoulder centre, ELB, wrist midpoint); medial of ELB. */
        double n1[3], n2[3], nrm[3];
        vm_mid(wri, wra, wrb);
        vm_sub(n1, sjc, elb);
        vm_sub(n2, wri, elb);
        vm_cross(nrm, n1, n2);
        if (!(vm_normalize(nrm) > 0)) {
            set_err(c, "elbow rule degenerate: the %s elbow is straight", s ? "right" : "left");
            return SOLVER_ESINGULAR;
        }
        vm_add(a, elb, nrm);
        vm_scale(toward, nrm, s ? 1.0 : -1.0);
        double delb = m[s ? CALIB_R_ELBOW_WIDTH : CALIB_L_ELBOW_WIDTH].value / 2 + r;
        if (!c->in->use_model_outputs && calib_chord(a, sjc, elb, delb, toward, w) != 0) {
            set_err(c, "elbow rule degenerate (%s)", s ? "RELB" : "LELB");
            return SOLVER_ESINGULAR;
        }
        if ((rc = joint(c, s ? "elbow_r" : "elbow_l", s ? "RHUO" : "LHUO", NULL, w, ejc)))
            return rc;

        /* Wrist: palmar of the bar midpoint, perpendicular to bar and forearm. */
        double bar[3], fa[3], palm[3];
        vm_sub(bar, wra, wrb);
        vm_sub(fa, ejc, wri);
        if (s)
            vm_cross(palm, fa, bar);
        else
            vm_cross(palm, bar, fa);
        if (!(vm_normalize(palm) > 0))
            return SOLVER_ESINGULAR;
        vm_axpy(w, wri, m[s ? CALIB_R_WRIST_WIDTH : CALIB_L_WRIST_WIDTH].value / 2 + r, palm);
        if ((rc = joint(c, s ? "wrist_r" : "wrist_l", s ? "RRAO" : "LRAO", NULL, w, wjc)))
            return rc;

        double y[3], z[3];
        bone_geo *hu = &g->b[pig_index(s ? "humerus_r" : "humerus_l")];
        vm_sub(y, sjc, ejc);
        vm_sub(z, elb, ejc);
        vm_scale(z, z, sign);
        if (frame_yz(y, z, hu->R))
            return SOLVER_ESINGULAR;
        vm_copy(hu->o, sjc);
        vm_copy(hu->d, ejc);
        hu->ok = true;

        /* Radius: thumb side is lateral in the anatomical position. */
        bone_geo *ra = &g->b[pig_index(s ? "radius_r" : "radius_l")];
        vm_sub(y, ejc, wjc);
        vm_scale(z, bar, sign);
        if (frame_yz(y, z, ra->R))
            return SOLVER_ESINGULAR;
        vm_copy(ra->o, ejc);
        vm_copy(ra->d, wjc);
        ra->ok = true;

        /* Ulna: hinged to the humerus, ends at the ulnar side of the wrist. */
        bone_geo *ul = &g->b[pig_index(s ? "ulna_r" : "ulna_l")];
        double uw[3], half[3];
        vm_sub(half, wrb, wri);
        vm_add(uw, wjc, half);
        vm_sub(y, ejc, uw);
        vm_mat_col(z, hu->R, 2);
        if (frame_yz(y, z, ul->R))
            return SOLVER_ESINGULAR;
        vm_copy(ul->o, ejc);
        vm_copy(ul->d, uw);
        ul->ok = true;

        if (hands) {
            snprintf(n, sizeof n, "%cFIN", sides[s]);
            const double *fin = mk(c, n);
            double hnd[3];
            double dh = m[s ? CALIB_R_HAND_THICKNESS : CALIB_L_HAND_THICKNESS].value / 2 + r;
            if (calib_chord(wri, wjc, fin, dh, NULL, hnd) != 0) {
                set_err(c, "hand rule degenerate (%s)", n);
                return SOLVER_ESINGULAR;
            }
            add_joint(c, s ? "hand_r" : "hand_l", hnd, "", false);
            bone_geo *hb = &g->b[pig_index(s ? "hand_r" : "hand_l")];
            vm_sub(y, wjc, hnd);
            vm_scale(z, bar, sign);
            if (frame_yz(y, z, hb->R))
                return SOLVER_ESINGULAR;
            vm_copy(hb->o, wjc);
            vm_copy(hb->d, hnd);
            hb->ok = true;
        }
    }
    return 0;
}

/* ---- calibration record (JSON kept in the subject) ---- */
static char *calibration_json(const ctx *c, const calib_meas *m, const calib_report *rep)
{
    json_t *root = json_object();
    json_t *meas = json_object();
    json_t *jc = json_object();
    json_t *extra = json_object();
    json_t *dropped = json_array();
    char *txt = NULL;
    if (!root || !meas || !jc || !extra || !dropped)
        goto fail;
    json_object_set_new(root, "method", json_string("plug-in-gait static"));
    json_object_set_new(root, "marker_diameter", json_real(c->in->marker_diameter));
    json_object_set_new(root, "joint_centres_from",
                        json_string(c->in->use_model_outputs ? "vicon outputs" : "rules"));
    for (int i = 0; i < CALIB_NMEAS; i++) {
        if (!isfinite(m[i].value))
            continue;
        json_t *e = json_object();
        if (!e)
            goto fail;
        json_object_set_new(e, "value", json_real(round(m[i].value * 1000) / 1000));
        json_object_set_new(e, "source", json_string(m[i].source));
        json_object_set_new(meas, meas_names[i], e);
    }
    json_object_set_new(root, "measurements", meas);
    meas = NULL;
    for (size_t i = 0; rep && i < rep->njoints; i++) {
        json_t *a = json_array();
        if (!a)
            goto fail;
        for (int k = 0; k < 3; k++)
            json_array_append_new(a, json_real(round(rep->joints[i].p[k] * 1000) / 1000));
        json_object_set_new(jc, rep->joints[i].name, a);
    }
    json_object_set_new(root, "joint_centres", jc);
    jc = NULL;
    for (size_t i = 0; rep && i < rep->nextra; i++)
        json_object_set_new(extra, rep->extra[i].marker,
                            rep->extra[i].bone[0] ? json_string(rep->extra[i].bone) : json_null());
    json_object_set_new(root, "extra_markers", extra);
    extra = NULL;
    for (size_t i = 0; rep && i < rep->ndropped; i++)
        json_array_append_new(dropped, json_string(rep->dropped[i]));
    json_object_set_new(root, "absent_markers", dropped);
    dropped = NULL;
    json_object_set_new(root, "parts",
                        json_pack("{s:b,s:b,s:b,s:b}", "lower_body", 1, "upper_body",
                                  rep->upper_body, "head", rep->head, "hands", rep->hands));
    txt = json_dumps(root, JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10));
fail:
    json_decref(meas);
    json_decref(jc);
    json_decref(extra);
    json_decref(dropped);
    json_decref(root);
    return txt;
}

/* ---- subject assembly ---- */
static int model_marker_find(const mmodel *mm, const char *name)
{
    for (size_t i = 0; i < mm->nmarkers; i++)
        if (!strcasecmp(mm->markers[i].name, name))
            return (int)i;
    return -1;
}

static int out_bone_find(const solver_subject *s, const char *name)
{
    for (size_t i = 0; i < s->nbones; i++)
        if (!strcmp(s->bones[i].name, name))
            return (int)i;
    return -1;
}

static void to_local(const bone_geo *b, const double w[3], double l[3])
{
    double d[3];
    vm_sub(d, w, b->o);
    vm_mat_tmulv(l, b->R, d);
}

/* Computed points that old files may list as markers: Plug-in Gait segment
 * points (PELO, LFEA ...), joint centres, angles, forces, unlabelled points. */
static bool looks_like_output(const char *n)
{
    static const char *const seg[] = {"PEL", "LFE", "RFE", "LTI", "RTI", "LFO", "RFO",
                                      "LTO", "RTO", "HED", "TRX", "LCL", "RCL", "LHU",
                                      "RHU", "LRA", "RRA", "LHN", "RHN"};
    size_t len = strlen(n);
    if (len == 4 && strchr("OALP", n[3]))
        for (size_t i = 0; i < sizeof seg / sizeof *seg; i++)
            if (!strncmp(n, seg[i], 3))
                return true;
    if (!n[0] || n[0] == '*' || n[0] == '#')
        return true;
    static const char *const words[] = {"Angle",        "Force",  "Moment", "Power",
                                        "CentreOfMass", "Center", "Centre"};
    for (size_t i = 0; i < sizeof words / sizeof *words; i++)
        if (strstr(n, words[i]))
            return true;
    return len >= 3 && !strcmp(n + len - 2, "JC");
}

static bool is_required(const char *name)
{
    const char *const *lists[] = {req_lower, req_upper, req_head, req_hand};
    size_t lens[] = {sizeof req_lower / sizeof *req_lower, sizeof req_upper / sizeof *req_upper,
                     sizeof req_head / sizeof *req_head, sizeof req_hand / sizeof *req_hand};
    for (size_t l = 0; l < 4; l++)
        for (size_t i = 0; i < lens[l]; i++)
            if (!strcasecmp(lists[l][i], name))
                return true;
    return false;
}

int calib_static(const calib_input *in, solver_subject **out, calib_report *rep, solver_error *err)
{
    calib_report local_rep;
    if (!rep)
        rep = &local_rep;
    memset(rep, 0, sizeof *rep);
    ctx c = {.in = in, .rep = rep, .err = err, .r = 0};
    if (!in || !out || !(in->marker_diameter > 0) || (in->nmarkers && !in->markers)) {
        if (err)
            snprintf(err->msg, sizeof err->msg, "bad calibration input");
        return SOLVER_EINVAL;
    }
    c.r = in->marker_diameter / 2;

    mmodel mm;
    int rc = mmodel_init(&mm, in->model);
    if (rc)
        return rc;
    solver_subject *s = NULL;
    geo *g = calloc(1, sizeof *g);
    if (!g) {
        rc = SOLVER_ENOMEM;
        goto fail;
    }

    /* 1. Which parts can be calibrated. A Knee Alignment Device seen in
     * the static replaces the KNE marker of its side (Plug-in Gait). */
    for (int sd = 0; sd < 2; sd++) {
        rep->thigh_rotation[sd] = NAN;
        rep->tibial_torsion[sd] = NAN;
        char n[16];
        c.kad[sd] = true;
        for (size_t k = 0; k < sizeof kad_names / sizeof *kad_names; k++) {
            snprintf(n, sizeof n, "%c%s", sd ? 'R' : 'L', kad_names[k]);
            c.kad[sd] = c.kad[sd] && mk(&c, n);
        }
        for (size_t k = 0; !c.mal[sd] && ankle_medial[k]; k++) {
            snprintf(n, sizeof n, "%c%s", sd ? 'R' : 'L', ankle_medial[k]);
            c.mal[sd] = mk(&c, n);
        }
    }
    for (size_t i = 0; i < sizeof req_lower / sizeof *req_lower; i++) {
        const char *n = req_lower[i];
        if (!strcmp(n + 1, "KNE") && c.kad[n[0] == 'R'])
            continue;
        if ((rc = need(&c, n)))
            goto fail;
    }
    for (int sd = 0; sd < 2; sd++) {
        char n[16];
        if (!c.kad[sd]) {
            snprintf(n, sizeof n, "%cKNE", sd ? 'R' : 'L');
            c.kne[sd] = mk(&c, n);
            continue;
        }
        /* The device's corner is the one on the leg's side: nearer the
         * midpoint of ASIS and ankle marker than its mirror image. */
        const double *p[3];
        double ref[3];
        for (size_t k = 0; k < 3; k++) {
            snprintf(n, sizeof n, "%c%s", sd ? 'R' : 'L', kad_names[k]);
            p[k] = mk(&c, n);
        }
        vm_mid(ref, mk(&c, sd ? "RASI" : "LASI"), mk(&c, sd ? "RANK" : "LANK"));
        if (calib_kad_vertex(p[0], p[1], p[2], ref, c.vkne[sd])) {
            set_err(&c, "knee alignment device degenerate (%s markers collinear)",
                    sd ? "RKAX RKD1 RKD2" : "LKAX LKD1 LKD2");
            rc = SOLVER_ESINGULAR;
            goto fail;
        }
        c.kne[sd] = c.vkne[sd];
    }
    memcpy(rep->kad, c.kad, sizeof rep->kad);
    rep->mal[0] = c.mal[0] != NULL;
    rep->mal[1] = c.mal[1] != NULL;
    if (!(mk(&c, "LPSI") && mk(&c, "RPSI")) && !mk(&c, "SACR")) {
        /* Name the marker the user most likely lacks. */
        const char *miss = marker_state(&c, "SACR") != 0   ? "SACR"
                           : marker_state(&c, "LPSI") != 1 ? "LPSI"
                                                           : "RPSI";
        rc = need(&c, miss);
        goto fail;
    }
    bool upper = any_seen(&c, trig_upper, sizeof trig_upper / sizeof *trig_upper);
    if (upper && (rc = need_all(&c, req_upper, sizeof req_upper / sizeof *req_upper)))
        goto fail;
    bool head = upper && any_seen(&c, req_head, 4);
    if (head && (rc = need_all(&c, req_head, 4)))
        goto fail;
    bool hands = upper && any_seen(&c, req_hand, 2);
    if (hands && (rc = need_all(&c, req_hand, 2)))
        goto fail;
    rep->upper_body = upper;
    rep->head = head;
    rep->hands = hands;

    /* 2. Measurements. */
    complete_measurements(&c, rep->meas, upper);

    /* 3. Geometry. */
    if ((rc = compute_geometry(&c, rep->meas, upper, head, hands, g)))
        goto fail;

    /* Which model bones are produced: known rule, part calibrated, parent kept. */
    bool *keep = calloc(mm.nbones ? mm.nbones : 1, sizeof *keep);
    if (!keep) {
        rc = SOLVER_ENOMEM;
        goto fail;
    }
    size_t nkeep = 0;
    for (size_t i = 0; i < mm.nbones; i++) {
        int pi = pig_index(mm.bones[i].name);
        if (pi < 0) {
            if (err)
                snprintf(err->msg, sizeof err->msg,
                         "model bone %.47s has no calibration rule (known: pelvis, femur, "
                         "tibia, talus, toes, torso, head, humerus, ulna, radius, hand)",
                         mm.bones[i].name);
            free(keep);
            rc = SOLVER_EINVAL;
            goto fail;
        }
        keep[i] = g->b[pi].ok;
        if (keep[i] && mm.bones[i].parent[0]) {
            bool parent_kept = false;
            for (size_t k = 0; k < i; k++)
                if (keep[k] && !strcmp(mm.bones[k].name, mm.bones[i].parent))
                    parent_kept = true;
            keep[i] = parent_kept;
        }
        nkeep += keep[i];
    }

    /* Count markers: model markers present + extra markers. */
    size_t cap = mm.nmarkers + in->nmarkers;
    s = solver_subject_new(nkeep, cap);
    if (!s) {
        free(keep);
        rc = SOLVER_ENOMEM;
        goto fail;
    }
    copy_name(s->name, sizeof s->name, in->name && in->name[0] ? in->name : "subject");
    copy_name(s->model, sizeof s->model, mm.name);
    copy_name(s->mode, sizeof s->mode, mm.mode);
    s->marker_diameter = in->marker_diameter;
    if (mm.predict_max_s > 0)
        s->predict_max_s = mm.predict_max_s;

    /* Bones, parents first (model order, which parsing already checked). */
    for (size_t i = 0; i < mm.nbones; i++) {
        if (!keep[i])
            continue;
        int pi = pig_index(mm.bones[i].name);
        if (pi < 0)
            continue; /* cannot happen: keep[] holds only known bones */
        const bone_geo *bg = &g->b[pi];
        solver_bone *b = &s->bones[s->nbones]; /* defaults from solver_subject_new */
        copy_name(b->name, sizeof b->name, mm.bones[i].name);
        b->parent = mm.bones[i].parent[0] ? out_bone_find(s, mm.bones[i].parent) : -1;
        vm_copy(b->rest_p, bg->o);
        vm_mat_to_quat(b->rest_q, bg->R);
        vm_set(b->proximal, 0, 0, 0);
        to_local(bg, bg->d, b->distal);
        b->length = vm_norm(b->distal);
        copy_name(b->mesh, sizeof b->mesh, mm.bones[i].mesh);
        copy_name(b->unity, sizeof b->unity, mm.bones[i].unity);
        b->roll_ref = -1;
        b->anchor_marker = -1;
        b->joint_weight = mm.bones[i].joint_weight;
        b->joint = mm.bones[i].joint;
        if (mm.bones[i].models_json) {
            b->models_json = strdup(mm.bones[i].models_json);
            if (!b->models_json) {
                free(keep);
                rc = SOLVER_ENOMEM;
                goto fail;
            }
        }
        s->nbones++;
    }
    free(keep);

    /* Model markers on kept bones. */
    for (size_t i = 0; i < mm.nmarkers; i++) {
        int bi = out_bone_find(s, mm.markers[i].bone);
        const double *p = mk(&c, mm.markers[i].name);
        if (bi < 0)
            continue; /* its bone is omitted */
        /* A KNE the KAD replaced sits where the device's corner was, which
         * is where the dynamic trials' KNE marker goes. */
        for (int sd = 0; !p && sd < 2; sd++)
            if (c.kad[sd] && !strcasecmp(mm.markers[i].name, sd ? "RKNE" : "LKNE"))
                p = c.vkne[sd];
        if (!p) {
            /* Required markers were checked above; others are optional. */
            if (rep->ndropped < CALIB_MAX_NOTES)
                copy_name(rep->dropped[rep->ndropped++], SOLVER_NAME_MAX, mm.markers[i].name);
            continue;
        }
        solver_marker *sm = &s->markers[s->nmarkers++];
        copy_name(sm->name, sizeof sm->name, mm.markers[i].name);
        sm->bone = bi;
        to_local(&g->b[pig_index(s->bones[bi].name)], p, sm->pos);
        sm->weight = mm.markers[i].weight;
    }

    /* Extra markers: the assign map, else the nearest bone segment. */
    for (size_t i = 0; i < in->nmarkers; i++) {
        const calib_point *pt = &in->markers[i];
        if (model_marker_find(&mm, pt->name) >= 0 || is_required(pt->name) ||
            looks_like_output(pt->name))
            continue;
        if (!vm_isfinite3(pt->p)) {
            if (rep->ndropped < CALIB_MAX_NOTES)
                copy_name(rep->dropped[rep->ndropped++], SOLVER_NAME_MAX, pt->name);
            continue;
        }
        int best = -1;
        double bestd = INFINITY;
        bool by_assign = false;
        for (size_t k = 0; k < mm.nassign; k++) {
            if (!strcasecmp(mm.assign[k].name, pt->name)) {
                best = out_bone_find(s, mm.assign[k].bone);
                by_assign = true;
            }
        }
        if (by_assign && best >= 0) {
            const bone_geo *bg = &g->b[pig_index(s->bones[best].name)];
            bestd = dist_to_segment(pt->p, bg->o, bg->d);
        } else if (!by_assign) {
            for (size_t k = 0; k < s->nbones; k++) {
                const bone_geo *bg = &g->b[pig_index(s->bones[k].name)];
                double d = dist_to_segment(pt->p, bg->o, bg->d);
                /* Bones come parents first, so a near tie keeps the proximal. */
                if (d < bestd - EXTRA_TIE_MM) {
                    bestd = d;
                    best = (int)k;
                }
            }
            if (bestd > CALIB_EXTRA_MAX_DIST)
                best = -1;
        }
        if (rep->nextra < CALIB_MAX_NOTES) {
            copy_name(rep->extra[rep->nextra].marker, SOLVER_NAME_MAX, pt->name);
            copy_name(rep->extra[rep->nextra].bone, SOLVER_NAME_MAX,
                      best >= 0 ? s->bones[best].name : "");
            rep->extra[rep->nextra].dist = bestd;
            rep->extra[rep->nextra].by_assign = by_assign;
            rep->nextra++;
        }
        if (best < 0)
            continue;
        solver_marker *sm = &s->markers[s->nmarkers++];
        copy_name(sm->name, sizeof sm->name, pt->name);
        sm->bone = best;
        to_local(&g->b[pig_index(s->bones[best].name)], pt->p, sm->pos);
        sm->weight = 1.0;
    }

    /* Roll references and sliding-joint markers by name; an anchor marker
     * counts only when it rides the parent in this subject. */
    for (size_t i = 0; i < s->nbones; i++) {
        for (size_t k = 0; k < mm.nbones; k++) {
            if (strcmp(mm.bones[k].name, s->bones[i].name))
                continue;
            for (size_t j = 0; j < s->nmarkers; j++) {
                if (mm.bones[k].roll_ref[0] &&
                    !strcasecmp(s->markers[j].name, mm.bones[k].roll_ref))
                    s->bones[i].roll_ref = (int)j;
                if (mm.bones[k].anchor_marker[0] &&
                    !strcasecmp(s->markers[j].name, mm.bones[k].anchor_marker) &&
                    s->markers[j].bone == s->bones[i].parent)
                    s->bones[i].anchor_marker = (int)j;
            }
        }
    }

    for (size_t i = 0; i < s->nbones; i++)
        radius_axis(s, i);

    /* The model's assign map travels with the subject. */
    if (mm.nassign) {
        s->assign = calloc(mm.nassign, sizeof *s->assign);
        if (!s->assign) {
            rc = SOLVER_ENOMEM;
            goto fail;
        }
        for (size_t k = 0; k < mm.nassign; k++) {
            int bi = out_bone_find(s, mm.assign[k].bone);
            /* A marker the trial had is now a subject marker: the file format
             * forbids listing it in both places. */
            if (bi < 0 || solver_subject_marker_find(s, mm.assign[k].name) >= 0)
                continue;
            copy_name(s->assign[s->nassign].marker, SOLVER_NAME_MAX, mm.assign[k].name);
            s->assign[s->nassign].bone = bi;
            s->nassign++;
        }
    }

    s->calibration_json = calibration_json(&c, rep->meas, rep);
    if (!s->calibration_json) {
        rc = SOLVER_ENOMEM;
        goto fail;
    }
    if ((rc = solver_subject_finish(s, err)))
        goto fail;

    free(g);
    mmodel_fini(&mm);
    *out = s;
    return 0;

fail:
    solver_subject_free(s);
    free(g);
    mmodel_fini(&mm);
    return rc;
}
