/* osim.h - the generic skeleton of an OpenSim 4 model (.osim XML).
 *
 * What is read (expat; no I/O here, the caller reads the file):
 *   - bodies: <BodySet><objects><Body name=..>, each with the <Mesh>es of its
 *     <attached_geometry> (<mesh_file>, <scale_factors>);
 *   - joints: every element under <JointSet><objects> (CustomJoint,
 *     WeldJoint, PinJoint, ...), their <socket_parent_frame> and
 *     <socket_child_frame>, which name <PhysicalOffsetFrame>s of the joint's
 *     <frames> whose <socket_parent> is /bodyset/<body> (or /ground), with
 *     <translation> (model length units) and <orientation> (x-y-z body-fixed
 *     radians); the default values of the joint's coordinates; and for a
 *     CustomJoint its <SpatialTransform> (three rotation and three translation
 *     axes, each a Constant, LinearFunction, SimmSpline (natural cubic
 *     spline) or PiecewiseLinearFunction of one coordinate).
 * Lengths are kept in the model's units (OpenSim: metres); `length_scale`
 * is 1000 / (metres per unit) so callers can convert to millimetres.
 *
 * Frames. Each body's frame has its origin at its joint with its parent
 * when the child offset's translation is 0 (it is, in the models shipped with
 * OpenSim; a non-zero one is honoured by osim_body_in). OpenSim's body axes
 * are x anterior, y proximal (up), z to the right: the convention of
 * bonecap's bones (solver/subject.h), and body names match bonecap's bone
 * names (femur_r, tibia_r, humerus_r, ulna_r, radius_r, ...).
 *
 * The model pose used throughout is the default one: every coordinate at
 * its <default_value>. Joint types other than CustomJoint, PinJoint (about
 * the offset's z) and SliderJoint (along its x) contribute no motion of
 * their own (WeldJoint is exact; Ball/Free/Planar joints are exact when their
 * defaults are 0, as in the OpenSim models).
 */
#ifndef BONECAP_CLIENTS_OSIM_H
#define BONECAP_CLIENTS_OSIM_H

#include <stdbool.h>
#include <stddef.h>

#define OSIM_NAME_MAX 64
#define OSIM_SPLINE_MAX 32

typedef struct osim_mesh {
    char file[128];  /* <mesh_file> as written (relative to the model's Geometry/) */
    double scale[3]; /* <scale_factors> */
} osim_mesh;

typedef struct osim_body {
    char name[OSIM_NAME_MAX];
    size_t nmeshes;
    osim_mesh *meshes; /* owned */
} osim_body;

/* One function of a SpatialTransform axis, evaluated at a coordinate value. */
typedef struct osim_func {
    enum {
        OSIM_FN_NONE,
        OSIM_FN_CONSTANT,
        OSIM_FN_LINEAR,
        OSIM_FN_SPLINE,
        OSIM_FN_PIECEWISE,
        OSIM_FN_OTHER
    } kind;
    double value;    /* constant */
    double coefs[2]; /* linear: coefs[0] * x + coefs[1] */
    size_t npts;     /* spline / piecewise points */
    double x[OSIM_SPLINE_MAX], y[OSIM_SPLINE_MAX];
} osim_func;

typedef struct osim_axis {
    char coord[OSIM_NAME_MAX]; /* driving coordinate, "" for none */
    double axis[3];
    osim_func fn;
} osim_axis;

typedef struct osim_joint {
    char name[OSIM_NAME_MAX];
    char type[32];           /* element name: "CustomJoint", "WeldJoint", ... */
    int parent, child;       /* body indices; parent -1 is ground */
    double loc_parent[3];    /* location of the joint (the child's origin at the default
                               * pose) in the parent body frame: parent offset translation
                               * plus the default SpatialTransform translation */
    double offset_parent[3]; /* the parent offset frame's translation alone */
    double orient_parent[3]; /* the parent offset frame's orientation, rad (x-y-z body-fixed) */
    double loc_child[3];     /* the child offset frame's translation (in the child frame) */
    double orient_child[3];
    double R_default[9]; /* rotation of the child offset frame relative to the parent
                               * offset frame at the default pose (row-major) */
    double t_default[3]; /* its translation, in the parent offset frame */
    bool unsupported;    /* a SpatialTransform function this reader cannot evaluate */
} osim_joint;

typedef struct osim_model {
    double length_scale; /* millimetres per model length unit (1000 for metres) */
    size_t nbodies;
    osim_body *bodies; /* owned, file order */
    size_t njoints;
    osim_joint *joints; /* owned, file order */
} osim_model;

/* Parses buf[0..len). On success returns 0 and *out is new (free with
 * osim_free). On failure returns -1, *out is untouched and err (errlen bytes,
 * optional) says why: "line N: <expat message>", "joint knee_r: parent frame
 * 'x' not found in its <frames>", "no <BodySet> (not an OpenSim 4 model)",
 * "out of memory". */
int osim_parse(const char *buf, size_t len, osim_model **out, char *err, size_t errlen);

void osim_free(osim_model *m); /* accepts NULL */

/* Body index by name, or -1. */
int osim_body_find(const osim_model *m, const char *name);

/* The joint whose child is body, or NULL (the root has ground as its parent,
 * so only bodies without any joint return NULL). Borrowed. */
const osim_joint *osim_parent_joint(const osim_model *m, int body);

/* Pose of body b's frame in the frame of its ancestor a (a may equal b: the
 * identity) at the default pose: x_a = R x_b + t (R row-major, t in model
 * units). Returns 0, or -1 when a is not an ancestor of b or a joint on the
 * way has an unsupported function. */
int osim_body_in(const osim_model *m, int a, int b, double R[9], double t[3]);

/* The distal joint of body b: the origin of the child that bonecap's model
 * chain continues with, in b's frame (model units), at the default pose.
 * The chain: pelvis->torso, femur->tibia, tibia->talus, talus->toes (via
 * calcn), humerus->ulna, ulna->hand (via radius), radius->hand; a body not
 * in that list with exactly one child uses it. *child (optional) is set to
 * the child body's index. Returns 0, or -1 when b has no such child. */
int osim_distal(const osim_model *m, int b, double p[3], int *child);

#endif
