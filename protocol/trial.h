/* trial.h - a recorded marker trial, read from C3D or OpenSim TRC files.
 *
 * Pure codec: every function works on caller-supplied byte buffers; nothing
 * here opens files, prints or exits. All point coordinates are returned in
 * millimetres (POINT:UNITS "m" or "cm" is converted) for position-like points;
 * angle/force/moment/power points (POINT:TYPE_GROUPS) keep their own units.
 * A missing sample (residual < 0, DEC 65535.0 residual, exact zero with zero
 * residual, NaN) is stored as NaN in all three coordinates.
 */
#ifndef BONECAP_PROTO_TRIAL_H
#define BONECAP_PROTO_TRIAL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* Error codes (negative, as everywhere in bonecap). */
#define PROTO_OK 0
#define PROTO_ETRUNC -1  /* input ends before a structure it announces */
#define PROTO_EFORMAT -2 /* a field holds an impossible value */
#define PROTO_ENOMEM -3  /* allocation failed */
#define PROTO_EUNSUP -4  /* valid but unsupported (e.g. unknown processor) */
#define PROTO_EINVAL -5  /* caller passed bad arguments */

const char *proto_strerror(int code);

/* First error of a decode: byte offset into the input (or line number for
 * text formats, with offset = -1) and a message naming what was wrong. */
typedef struct proto_error {
    long offset; /* byte offset, -1 when not applicable */
    long line;   /* 1-based line for text formats, 0 otherwise */
    char msg[200];
} proto_error;

/* What a POINT entry holds (from POINT:TYPE_GROUPS or name conventions). */
typedef enum proto_point_kind {
    PROTO_POINT_MARKER = 0, /* measured or labelled marker */
    PROTO_POINT_MODELED,    /* model output position (PiG virtual points) */
    PROTO_POINT_ANGLE,
    PROTO_POINT_FORCE,
    PROTO_POINT_MOMENT,
    PROTO_POINT_POWER,
    PROTO_POINT_OTHER /* e.g. CentreOfMass scalar outputs, unlabelled *NN */
} proto_point_kind;

/* C3D parameter types */
#define PROTO_PARAM_CHAR -1
#define PROTO_PARAM_BYTE 1
#define PROTO_PARAM_INT16 2
#define PROTO_PARAM_FLOAT 4

typedef struct proto_param {
    char group[32]; /* group name as stored (case preserved) */
    char name[32];
    int type;  /* PROTO_PARAM_* */
    int ndims; /* 0..7 */
    int dims[7];
    size_t count; /* number of elements (product of dims; 1 when ndims 0) */
    void *data;   /* decoded host-order values: char / int8 / int16 / float */
    bool locked;
    char *desc; /* NUL-terminated description, may be "" */
} proto_param;

typedef struct proto_event {
    char label[64];
    char context[32]; /* "Left", "Right", "General" or "" */
    double time_s;
    bool from_header; /* from the header event block rather than EVENT group */
} proto_event;

typedef struct proto_trial {
    /* source */
    char format[8];     /* "c3d" or "trc" */
    int processor;      /* 84 Intel, 85 DEC, 86 MIPS; 0 for TRC */
    bool is_float;      /* REAL storage (POINT:SCALE < 0) */
    double point_scale; /* POINT:SCALE as stored */
    char units[8];      /* POINT:UNITS as found, trimmed ("mm", "m") */
    double unit_to_mm;  /* factor applied to positions */

    /* timing */
    double rate;      /* points per second */
    long first_frame; /* file's own number of the first frame */
    size_t nframes;

    /* points: labels stripped of trailing blanks/NUL */
    size_t npoints;
    char **labels;       /* full label as stored, e.g. "Derrick:LASI" */
    char **names;        /* label without subject prefix, e.g. "LASI" */
    char **subjects;     /* subject prefix without ':' or "" */
    char **descriptions; /* POINT:DESCRIPTIONS or "" */
    proto_point_kind *kinds;
    float *xyz;      /* [nframes][npoints][3], mm, NaN when missing */
    float *residual; /* [nframes][npoints], -1 when missing; may be NULL */

    /* analog (only read with PROTO_READ_ANALOG; counts always filled) */
    size_t analog_channels;
    size_t analog_per_frame; /* samples per point frame */
    double analog_rate;
    char **analog_labels; /* NULL unless read */
    float *analog;        /* [nframes*analog_per_frame][channels], scaled; NULL unless read */

    /* events */
    size_t nevents;
    proto_event *events;

    /* subjects (SUBJECTS:NAMES, or prefixes seen in labels) */
    size_t nsubjects;
    char **subject_names;

    /* parameters, in file order (C3D only) */
    size_t nparams;
    proto_param *params;
    char software[64]; /* MANUFACTURER:SOFTWARE / COMPANY / version, or "" */
} proto_trial;

/* Read flags */
#define PROTO_READ_ANALOG 0x1u

/* Decodes a C3D file held in buf[0..len). On success *out is a new trial the
 * caller frees with proto_trial_free(). On failure returns < 0, *out is
 * untouched and err (optional) says where and what. */
int proto_c3d_read(const uint8_t *buf, size_t len, unsigned flags, proto_trial **out,
                   proto_error *err);

/* Decodes an OpenSim TRC text file (tab separated, PathFileType 4). */
int proto_trc_read(const uint8_t *buf, size_t len, proto_trial **out, proto_error *err);

/* Dispatches on content: C3D when byte 1 is 0x50, TRC when it starts with
 * "PathFileType". */
int proto_trial_read(const uint8_t *buf, size_t len, unsigned flags, proto_trial **out,
                     proto_error *err);

/* Accepts NULL. */
void proto_trial_free(proto_trial *t);

/* Point index by name: exact match on the un-prefixed name, then on the full
 * label, then case-insensitively. subject may be NULL (any subject) or a
 * prefix to restrict the match. Returns index >= 0 or -1. */
long proto_trial_point_find(const proto_trial *t, const char *subject, const char *name);

/* Coordinates of point p in frame f (borrowed pointer into t->xyz). */
static inline const float *proto_trial_xyz(const proto_trial *t, size_t f, size_t p)
{
    return t->xyz + (f * t->npoints + p) * 3;
}

/* Parameter lookup, case-insensitive on group and name, searching every
 * group of that name (C3D files may repeat a group). Returns borrowed pointer
 * or NULL. */
const proto_param *proto_trial_param(const proto_trial *t, const char *group, const char *name);
/* Element idx as double (numeric params). Returns 0 or PROTO_EINVAL. */
int proto_param_double(const proto_param *p, size_t idx, double *out);
/* String element idx (char params: column idx of a 2-D array, trimmed) into
 * buf. Returns 0 or PROTO_EINVAL. */
int proto_param_string(const proto_param *p, size_t idx, char *buf, size_t size);

/* ---- writing (used by `bonecap synth` and tests) ---- */
typedef struct proto_c3d_spec {
    double rate;
    long first_frame;
    size_t nframes, npoints;
    const char *const *labels; /* npoints labels */
    const float *xyz;          /* [nframes][npoints][3] mm, NaN = missing */
    const char *subject;       /* optional: written as SUBJECTS:NAMES, not prefixed */
    int processor;             /* 84 (default when 0), 85 or 86 */
    bool integer;              /* int16 scaled storage instead of float */
} proto_c3d_spec;

/* Encodes a C3D file (Intel/DEC/MIPS, float or integer). On success *out is
 * a malloc'd buffer of *len bytes that the caller frees with free(). */
int proto_c3d_write(const proto_c3d_spec *spec, uint8_t **out, size_t *len, proto_error *err);

#endif
