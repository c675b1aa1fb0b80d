/* stream.h - the "frame" object bonecap publishes (docs/stream.md), encoded
 * as one JSON line. `bonecap solve`, `bonecap synth` (ground truth) and the
 * live server all write frames through this one encoder.
 *
 * Pure: encodes into a caller buffer, allocates nothing. */
#ifndef BONECAP_PROTO_STREAM_H
#define BONECAP_PROTO_STREAM_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "protocol/trial.h" /* PROTO_* codes, proto_error */

typedef struct proto_bone_frame {
    const char *name;
    double p[3];       /* origin, mm (converted on output per units) */
    double q[4];       /* (x, y, z, w) */
    const char *state; /* "tracked" | "predicted" | "lost" */
    double err_mm;     /* RMS marker residual, mm (always mm) */
    int markers;       /* markers used */
} proto_bone_frame;

typedef struct proto_subject_frame {
    const char *name;
    size_t nbones;
    const proto_bone_frame *bones;
    size_t ngaps;                 /* 0 to omit "joint_gaps_mm" */
    const char *const *gap_names; /* child bone names */
    const double *gaps_mm;        /* NaN written as null */
} proto_subject_frame;

/* World axes of a published frame (docs/stream.md, "Axes"). */
typedef enum proto_axes {
    PROTO_AXES_ZUP = 0,     /* the marker source's lab frame, z up, right-handed */
    PROTO_AXES_YUP = 1,     /* y up, right-handed */
    PROTO_AXES_YUP_LEFT = 2 /* y up, left-handed (Unity) */
} proto_axes;

/* The fields only the live stream carries. With proto_frame.live NULL the
 * JSON is exactly what `bonecap solve` writes. */
typedef struct proto_live {
    uint64_t session;    /* the source's stream id (written as 16 hex digits) */
    uint32_t seq;        /* the daemon's publish counter */
    uint32_t skeleton;   /* generation of the skeleton message this frame follows */
    proto_axes axes;     /* axes the positions/quaternions are already in */
    uint64_t capture_ns; /* CLOCK_REALTIME ns: source capture */
    uint64_t recv_ns;    /* ... daemon received the frame */
    uint64_t solved_ns;  /* ... last subject solved */
    uint64_t publish_ns; /* ... daemon started publishing it */
} proto_live;

typedef struct proto_frame {
    long frame;           /* the source's own frame number */
    double rate;          /* Hz */
    const char *timecode; /* "hh:mm:ss:ff" */
    size_t nsubjects;
    const proto_subject_frame *subjects;
} proto_frame;

/* What the live stream adds to a frame. Every field may be NULL. */
typedef struct proto_frame_extra {
    const proto_live *live; /* timing and ids; NULL outside the live stream */
    /* Binary form: position of each subject in the skeleton message
     * ([nsubjects]), and of each bone in its subject, flattened over the
     * subjects in order ([sum of nbones]). NULL means positional (0, 1, ...). */
    const uint16_t *subject_index;
    const uint16_t *bone_index;
} proto_frame_extra;

typedef enum proto_units { PROTO_UNITS_MM = 0, PROTO_UNITS_M = 1 } proto_units;

/* Writes the frame as one JSON object followed by '\n' into buf (NUL
 * terminated). Returns the length written (excluding NUL), or PROTO_ETRUNC
 * when size is too small (buf contents then undefined). */
int proto_frame_json(const proto_frame *f, proto_units units, char *buf, size_t size);

/* The same with the live stream's fields (docs/stream.md, "Live fields")
 * after "units"; x NULL or x->live NULL gives exactly proto_frame_json. */
int proto_frame_json_ex(const proto_frame *f, const proto_frame_extra *x, proto_units units,
                        char *buf, size_t size);

/* Timecode "hh:mm:ss:ff" of the frame numbered `frame` in a stream whose
 * first frame is numbered `first` (time 0), ff counting frames within the
 * second at the rounded capture rate. out must hold 16 bytes. */
void proto_timecode(long frame, long first, double rate, char out[16]);

/* ---- axes conversion (docs/stream.md, "Axes") ----
 *
 * zup:      identity.
 * yup:      p' = (x, z, -y); q' = r * q with r = 90 deg about -x; bone-local
 *           axes unchanged.
 * yup-left: p' = (x, z, y) (a mirror); q' = m(q) * c where m(q) = (-qx, -qz,
 *           -qy, qw) and c = 90 deg about +x; bone-local vectors (a, b, c)
 *           become (a, b, -c) (x anterior, y along the bone, z to the left).
 * Quaternions come out with w >= 0. in and out may alias. */
void proto_axes_point(proto_axes a, const double in[3], double out[3]);
void proto_axes_quat(proto_axes a, const double in[4], double out[4]);
void proto_axes_local(proto_axes a, const double in[3], double out[3]);
const char *proto_axes_name(proto_axes a); /* "zup", "yup", "yup-left" */

/* ---- selection and conversion into caller storage ---- */

/* Which subjects and bones a subscriber receives. NULL masks keep all. */
typedef struct proto_view {
    proto_axes axes;
    const bool *subjects;     /* [in->nsubjects] */
    const bool *const *bones; /* [in->nsubjects] masks [that subject's nbones], each may be NULL */
} proto_view;

/* Caller arrays the selected frame is written into. */
typedef struct proto_frame_store {
    size_t max_subjects, max_bones; /* bones: total over subjects */
    proto_subject_frame *subjects;  /* [max_subjects] */
    uint16_t *subject_index;        /* [max_subjects] */
    proto_bone_frame *bones;        /* [max_bones] */
    uint16_t *bone_index;           /* [max_bones] */
    const char **gap_names;         /* [max_bones] */
    double *gaps;                   /* [max_bones] */
} proto_frame_store;

/* Writes into *out the frame in keeping only the selected subjects and
 * bones (gaps of dropped bones go too), with positions and quaternions
 * converted to v->axes, and into x->subject_index/bone_index (pointed at
 * st's arrays; x->live is left as it is) each kept one's position in the
 * input. Names are borrowed from in. Returns 0, or PROTO_ETRUNC when st is
 * too small (*out and *x untouched). Allocates nothing. */
int proto_frame_select(const proto_frame *in, const proto_view *v, const proto_frame_store *st,
                       proto_frame *out, proto_frame_extra *x);

/* ---- skeleton message (docs/stream.md, "Skeleton") ---- */

typedef struct proto_skel_bone {
    const char *name;
    int parent;        /* index in the subject's bones, -1 for the root */
    double rest_p[3];  /* rest origin, world mm (z up) */
    double rest_q[4];  /* rest orientation, local -> world */
    double distal[3];  /* distal joint centre, bone-local mm */
    double length;     /* mm */
    const char *unity; /* Unity HumanBodyBones name, NULL or "" if none */
} proto_skel_bone;

typedef struct proto_skel_subject {
    const char *name;
    uint32_t generation; /* bumped when this subject is reloaded */
    size_t nbones;
    const proto_skel_bone *bones;
} proto_skel_subject;

typedef struct proto_skeleton {
    uint32_t generation; /* frames carry it as "skeleton" */
    size_t nsubjects;
    const proto_skel_subject *subjects;
} proto_skeleton;

/* Writes the skeleton message as one JSON object plus '\n' (NUL terminated),
 * positions and lengths in units, converted to axes. Returns the length or
 * PROTO_ETRUNC / PROTO_EINVAL. Allocates nothing. */
int proto_skeleton_json(const proto_skeleton *sk, proto_units units, proto_axes axes, char *buf,
                        size_t size);

/* ---- compact binary frame (docs/stream.md, "Binary frames") ---- */

#define PROTO_BIN_MAGIC "BCF1"
#define PROTO_BIN_HDR_LEN 88
#define PROTO_BIN_SUBJ_LEN 4
#define PROTO_BIN_BONE_LEN 40
#define PROTO_BIN_F_UNITS_M 0x01u   /* positions in metres (else mm) */
#define PROTO_BIN_F_AXES_MASK 0x06u /* proto_axes << 1 */
#define PROTO_BIN_F_LIVE 0x08u      /* session/seq/timing fields are meaningful */
#define PROTO_BIN_F_FILTERED 0x10u  /* poses One Euro filtered (?filter=oneeuro) */

/* Bytes proto_frame_bin_encode writes for f. */
size_t proto_frame_bin_size(const proto_frame *f);

/* Encodes f with x (optional: live fields, skeleton indices) into buf,
 * positions scaled to units; they are already in x->live->axes (zup when
 * there is no live). Returns the length, PROTO_ETRUNC (size too small), or
 * PROTO_EINVAL (more than 65535 subjects or bones in a subject). */
int proto_frame_bin_encode(const proto_frame *f, const proto_frame_extra *x, proto_units units,
                           uint8_t *buf, size_t size);

typedef struct proto_bin_bone {
    uint16_t index;  /* position in the subject's skeleton bones */
    uint8_t state;   /* 0 tracked, 1 predicted, 2 lost */
    uint8_t markers; /* saturates at 255 */
    float p[3], q[4];
    float err_mm;
    float gap_mm; /* NaN: none (root, lost) */
} proto_bin_bone;

typedef struct proto_bin_subject {
    uint16_t index; /* position in the skeleton's subjects */
    size_t nbones;
    size_t first_bone; /* into proto_bin_frame.bones */
} proto_bin_subject;

/* Decoded frame. Caller storage for subjects and bones. */
typedef struct proto_bin_frame {
    uint8_t flags;
    proto_units units;
    proto_axes axes;
    uint64_t session;
    int64_t frame;
    double rate;
    uint64_t capture_ns, recv_ns, solved_ns, publish_ns;
    uint32_t seq, skeleton;
    char timecode[16];
    size_t nsubjects, max_subjects;
    proto_bin_subject *subjects; /* borrowed [max_subjects] */
    size_t nbones, max_bones;
    proto_bin_bone *bones; /* borrowed [max_bones] */
} proto_bin_frame;

/* Decodes a binary frame (borrowed). Strict: magic, header length, flags,
 * states, timecode text, counts against the buffer and no trailing bytes.
 * Returns 0, PROTO_ETRUNC, PROTO_EFORMAT, or PROTO_EUNSUP (over f's
 * capacities or a newer magic); fills err (offset, message). On failure the
 * counts in *f are left 0. Allocates nothing. */
int proto_frame_bin_decode(const uint8_t *buf, size_t len, proto_bin_frame *f, proto_error *err);

#endif
