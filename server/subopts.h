/* subopts.h - per-subscriber options: the query string of GET /stream and
 * of a UDP subscribe datagram (docs/stream.md, "Subscriber options").
 *
 *   format=json|binary      default json
 *   units=m|mm              default m (the live stream's default)
 *   axes=zup|yup|yup-left   default zup
 *   decimate=N              1..1000, every Nth published frame; default 1
 *   subjects=A,B            only these subjects (names); default all
 *   bones=pelvis,femur_l    only these bones, in every subject; default all
 *   filter=none|oneeuro     the raw stream (default) or the One Euro filtered
 *                           one (docs/stream.md, "Filtered stream")
 *
 * Values are percent-decoded ('+' is a space). A key given twice, an unknown
 * key, an empty or bad value are errors that name the key and the value.
 * Pure: no allocation, any thread.
 */
#ifndef BONECAP_SERVER_SUBOPTS_H
#define BONECAP_SERVER_SUBOPTS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "protocol/stream.h"

#define SRV_SUBOPTS_NAMES_MAX 32  /* names in subjects= or bones= */
#define SRV_SUBOPTS_TEXT_MAX 1024 /* bytes of all names, NUL separated */
#define SRV_DECIMATE_MAX 1000

typedef enum srv_format { SRV_FORMAT_JSON = 0, SRV_FORMAT_BINARY = 1 } srv_format;

/* Which stream a subscriber gets: the solver's poses as they are, or the
 * same frames with every bone's pose One Euro filtered (server/encode.h). */
typedef enum srv_filter { SRV_FILTER_NONE = 0, SRV_FILTER_ONEEURO = 1 } srv_filter;

typedef struct srv_subopts {
    srv_format format;
    proto_units units;
    proto_axes axes;
    unsigned decimate;                           /* >= 1 */
    srv_filter filter;                           /* SRV_FILTER_NONE */
    bool filter_given;                           /* filter= was in the query */
    size_t nsubjects;                            /* 0: all */
    const char *subjects[SRV_SUBOPTS_NAMES_MAX]; /* point into text */
    size_t nbones;                               /* 0: all */
    const char *bones[SRV_SUBOPTS_NAMES_MAX];
    char text[SRV_SUBOPTS_TEXT_MAX];
} srv_subopts;

/* The defaults (json, m, zup, 1, everything). */
void srv_subopts_init(srv_subopts *o);

/* Parses q[0..len) (without '?'). On success fills *o (pointers into o's
 * own text, so *o must not be copied by assignment: use srv_subopts_copy)
 * and returns 0. On failure returns SRV_EINVAL, leaves *o untouched and
 * writes a one-line reason into err[0..errsize) such as
 * "decimate: '0' is not an integer 1..1000". */
int srv_subopts_parse(const char *q, size_t len, srv_subopts *o, char *err, size_t errsize);

/* Deep copy (re-points the names into dst's text). */
void srv_subopts_copy(srv_subopts *dst, const srv_subopts *src);

/* Canonical form of everything except decimate, e.g.
 * "format=json&units=m&axes=zup&subjects=A,B&bones=", with "&filter=oneeuro"
 * appended for the filtered stream (the raw stream's key has no filter
 * part) - two subscribers get the same encoded bytes exactly when their
 * keys are equal. Returns the
 * length, or -1 when size is too small. */
int srv_subopts_key(const srv_subopts *o, char *buf, size_t size);

#endif
