/* stream.h - the "frame" object bonecap publishes (docs/stream.md), encoded
 * as one JSON line. `bonecap solve`, `bonecap synth` (ground truth) and the
 * live server all write frames through this one encoder.
 *
 * Pure: encodes into a caller buffer, allocates nothing. */
#ifndef BONECAP_PROTO_STREAM_H
#define BONECAP_PROTO_STREAM_H

#include <stdbool.h>
#include <stddef.h>

typedef struct proto_bone_frame {
    const char *name;
    double p[3];        /* origin, mm (converted on output per units) */
    double q[4];        /* (x, y, z, w) */
    const char *state;  /* "tracked" | "predicted" | "lost" */
    double err_mm;      /* RMS marker residual, mm (always mm) */
    int markers;        /* markers used */
} proto_bone_frame;

typedef struct proto_subject_frame {
    const char *name;
    size_t nbones;
    const proto_bone_frame *bones;
    size_t ngaps;                   /* 0 to omit "joint_gaps_mm" */
    const char *const *gap_names;   /* child bone names */
    const double *gaps_mm;          /* NaN written as null */
} proto_subject_frame;

typedef struct proto_frame {
    long frame;                 /* the source's own frame number */
    double rate;                /* Hz */
    const char *timecode;       /* "hh:mm:ss:ff" */
    size_t nsubjects;
    const proto_subject_frame *subjects;
} proto_frame;

typedef enum proto_units { PROTO_UNITS_MM = 0, PROTO_UNITS_M = 1 } proto_units;

/* Writes the frame as one JSON object followed by '\n' into buf (NUL
 * terminated). Returns the length written (excluding NUL), or PROTO_ETRUNC
 * when size is too small (buf contents then undefined). */
int proto_frame_json(const proto_frame *f, proto_units units, char *buf, size_t size);

/* Timecode "hh:mm:ss:ff" of the frame numbered `frame` in a stream whose
 * first frame is numbered `first` (time 0), ff counting frames within the
 * second at the rounded capture rate. out must hold 16 bytes. */
void proto_timecode(long frame, long first, double rate, char out[16]);

#endif
