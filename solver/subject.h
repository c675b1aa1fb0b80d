/* subject.h - a calibrated subject (or a generic model): bones, markers,
 * rest pose. Documented for users in docs/subject.md.
 *
 * Conventions: lengths in millimetres; world = the lab frame of the trial the
 * subject was calibrated from (z up); each bone's local frame has x anterior,
 * y proximal (along the bone, distal -> proximal joint), z to the subject's
 * right; its origin is the bone's proximal joint centre. Quaternions are
 * (x, y, z, w). Bones are stored parents-first (loading reorders and checks).
 */
#ifndef BONECAP_SOLVER_SUBJECT_H
#define BONECAP_SOLVER_SUBJECT_H

#include <stdbool.h>
#include <stddef.h>

#define SOLVER_OK 0
#define SOLVER_EINVAL -1    /* bad argument or internal misuse (LAPACK info < 0) */
#define SOLVER_ESINGULAR -2 /* genuinely singular / degenerate geometry */
#define SOLVER_ENOMEM -3
#define SOLVER_EPARSE -4   /* not valid JSON */
#define SOLVER_ESCHEMA -5  /* valid JSON, invalid subject */
#define SOLVER_EMISSING -6 /* required marker or measurement absent */

const char *solver_strerror(int code);

#define SOLVER_NAME_MAX 48

/* First error of a load or a computation. */
typedef struct solver_error {
    char source[128]; /* file name given by the caller, or "" */
    int line, column; /* 1-based position in the JSON text, 0 when unknown */
    char path[128];   /* JSON path, e.g. "$.bones[3].parent" */
    char msg[200];
} solver_error;

/* Joint model of a bone: how it moves relative to its parent in the global
 * solver mode (solver/global.h; the local mode ignores it). The joint
 * rotation J is relative to the rest pose and expressed in the bone's own
 * frame: R_bone = R_parent * rest_rel * J.
 *   free       root only: 3 translations + a free rotation (6 coordinates)
 *   ball       a free rotation, 3 coordinates (the rotation vector of J,
 *              components about the bone-local x, y, z axes)
 *   hinge      J = Rot(axes[0], a0), 1 coordinate
 *   universal  J = Rot(axes[0], a0) Rot(axes[1], a1), 2 coordinates
 *   fixed      J = I, none (the bone rides its parent rigidly)
 * Ranges (degrees) bound the rotational coordinates (ball: each rotation
 * vector component; none for free). Default when absent: the root free,
 * every other bone ball, unlimited. */
typedef enum solver_joint_type {
    SOLVER_JOINT_FREE = 0,
    SOLVER_JOINT_BALL = 1,
    SOLVER_JOINT_HINGE = 2,
    SOLVER_JOINT_UNIVERSAL = 3,
    SOLVER_JOINT_FIXED = 4
} solver_joint_type;

#define SOLVER_JOINT_MAX_RANGES 3

typedef struct solver_joint {
    solver_joint_type type;
    bool given;        /* set by the file or by code (then written back);
                          false: the default above, filled in by finish */
    double axes[2][3]; /* bone-local unit axes (hinge: [0]; universal: both) */
    int nranges;       /* 0 (unlimited) or the joint's rotational coordinates */
    double range_deg[SOLVER_JOINT_MAX_RANGES][2]; /* [lo, hi] per coordinate */
} solver_joint;

/* "free", "ball", "hinge", "universal", "fixed"; "?" otherwise. */
const char *solver_joint_type_name(solver_joint_type t);
/* Coordinates of a joint type: 6, 3, 1, 2, 0 (0 for an unknown value). */
int solver_joint_ncoords(solver_joint_type t);
/* Rotational coordinates (those ranges apply to): 3, 3, 1, 2, 0. */
int solver_joint_nrot(solver_joint_type t);

typedef struct solver_bone {
    char name[SOLVER_NAME_MAX];
    int parent;          /* index into bones, -1 for the root */
    double rest_p[3];    /* rest position of the origin, world mm */
    double rest_q[4];    /* rest orientation, local -> world */
    double proximal[3];  /* proximal joint centre, bone-local (normally 0) */
    double distal[3];    /* distal joint centre, bone-local */
    double length;       /* |distal - proximal| mm */
    char mesh[256];      /* optional mesh file, "" if none */
    char unity[32];      /* Unity HumanBodyBones name, "" if none */
    int roll_ref;        /* marker index used for axial roll when the bone
                                has only two points, -1 if none */
    double joint_weight; /* weight of the parent joint anchor */
    int anchor_marker;   /* marker index (riding the parent) whose deviation
                                from the parent's fit the joint anchor follows,
                                -1 if none (e.g. the shoulder follows SHO) */
    char *models_json;   /* per-bone models (twist, skid...) kept verbatim
                                as compact JSON text, NULL if none; owned */
    solver_joint joint;  /* joint to the parent (global mode) */

    /* derived at load (not stored in the file) */
    double joint_in_parent[3]; /* this origin in the parent's frame */
    double rest_q_rel[4];      /* rest rotation relative to the parent */
} solver_bone;

typedef struct solver_marker {
    char name[SOLVER_NAME_MAX];
    int bone;      /* index into bones */
    double pos[3]; /* bone-local position, mm */
    double weight; /* > 0 */
} solver_marker;

/* Marker-to-bone override for markers not in the marker list (models only). */
typedef struct solver_assign {
    char marker[SOLVER_NAME_MAX];
    int bone;
} solver_assign;

typedef struct solver_subject {
    char name[64];
    char model[64];         /* model it was calibrated from, or "" */
    char mode[16];          /* "local" (per-bone fits, solve.h) or "global"
                               (whole-body joint coordinates, global.h) */
    double marker_diameter; /* mm */
    double predict_max_s;   /* how long a bone may be predicted before lost */
    size_t nbones;
    solver_bone *bones;
    size_t nmarkers;
    solver_marker *markers;
    size_t nassign;
    solver_assign *assign;
    char *calibration_json; /* how it was calibrated (measurements, method),
                                  compact JSON kept verbatim; NULL if none; owned */
} solver_subject;

/* Parses a subject from JSON text buf[0..len). source names the input in
 * errors (file name). On success *out is new (free with solver_subject_free).
 * On failure returns < 0 and fills err (optional) with line:column and the
 * JSON path of the first problem. */
int solver_subject_parse(const char *buf, size_t len, const char *source, solver_subject **out,
                         solver_error *err);

/* Serialises to indented JSON text, newline-terminated. Returns a malloc'd
 * string the caller frees with free(), or NULL on allocation failure. */
char *solver_subject_dump(const solver_subject *s);

/* Allocates an empty subject with room for nbones bones and nmarkers markers
 * (counts set to 0); defaults filled (mode "local", diameter 14, 0.1 s). */
solver_subject *solver_subject_new(size_t nbones, size_t nmarkers);

/* Recomputes derived fields (joint_in_parent, rest_q_rel, length) and checks
 * structure (parents first, unique names, unit quaternions). Call after
 * building a subject in code. Returns 0 or < 0 with err filled. */
int solver_subject_finish(solver_subject *s, solver_error *err);

/* Accepts NULL. */
void solver_subject_free(solver_subject *s);

/* Index by name or -1. Not for the per-frame path: map names once. */
int solver_subject_bone_find(const solver_subject *s, const char *name);
int solver_subject_marker_find(const solver_subject *s, const char *name);

#endif
