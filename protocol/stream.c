/* stream.c - JSON encoding of the published "frame" object (docs/stream.md). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "stream.h"
#include "trial.h"

/* Append-only writer over a fixed buffer; overflow is sticky. */
typedef struct jw {
    char *buf;
    size_t size, len;
    bool full;
} jw;

static void jw_printf(jw *w, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void jw_printf(jw *w, const char *fmt, ...)
{
    if (w->full)
        return;
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(w->buf + w->len, w->size - w->len, fmt, ap);
    va_end(ap);
    if (n < 0 || (size_t)n >= w->size - w->len)
        w->full = true;
    else
        w->len += (size_t)n;
}

/* JSON string: names here are labels from files, so escape what JSON needs. */
static void jw_string(jw *w, const char *s)
{
    jw_printf(w, "\"");
    for (const unsigned char *p = (const unsigned char *)s; *p && !w->full; p++) {
        if (*p == '"' || *p == '\\')
            jw_printf(w, "\\%c", *p);
        else if (*p < 0x20)
            jw_printf(w, "\\u%04x", *p);
        else
            jw_printf(w, "%c", *p);
    }
    jw_printf(w, "\"");
}

static void jw_number(jw *w, const char *fmt, double v)
{
    if (isfinite(v))
        jw_printf(w, fmt, v);
    else
        jw_printf(w, "null");
}

static void jw_vec(jw *w, const char *fmt, const double *v, int n, double scale)
{
    jw_printf(w, "[");
    for (int i = 0; i < n; i++) {
        if (i)
            jw_printf(w, ",");
        jw_number(w, fmt, v[i] * scale);
    }
    jw_printf(w, "]");
}

static void encode_subject(jw *w, const proto_subject_frame *s, proto_units units)
{
    double scale = units == PROTO_UNITS_M ? 0.001 : 1.0;
    const char *pfmt = units == PROTO_UNITS_M ? "%.6f" : "%.3f";

    jw_printf(w, "{\"name\":");
    jw_string(w, s->name ? s->name : "");
    jw_printf(w, ",\"bones\":[");
    for (size_t i = 0; i < s->nbones; i++) {
        const proto_bone_frame *b = &s->bones[i];
        jw_printf(w, "%s{\"name\":", i ? "," : "");
        jw_string(w, b->name);
        jw_printf(w, ",\"p\":");
        jw_vec(w, pfmt, b->p, 3, scale);
        jw_printf(w, ",\"q\":");
        jw_vec(w, "%.7f", b->q, 4, 1.0);
        jw_printf(w, ",\"state\":");
        jw_string(w, b->state ? b->state : "lost");
        jw_printf(w, ",\"err_mm\":");
        jw_number(w, "%.3f", b->err_mm);
        jw_printf(w, ",\"markers\":%d}", b->markers);
    }
    jw_printf(w, "]");
    if (s->ngaps) {
        jw_printf(w, ",\"joint_gaps_mm\":{");
        for (size_t i = 0; i < s->ngaps; i++) {
            if (i)
                jw_printf(w, ",");
            jw_string(w, s->gap_names[i]);
            jw_printf(w, ":");
            jw_number(w, "%.3f", s->gaps_mm[i]);
        }
        jw_printf(w, "}");
    }
    jw_printf(w, "}");
}

int proto_frame_json(const proto_frame *f, proto_units units, char *buf, size_t size)
{
    if (!f || !buf || size == 0)
        return PROTO_EINVAL;
    jw w = {buf, size, 0, false};
    jw_printf(&w, "{\"type\":\"frame\",\"frame\":%ld,\"rate\":", f->frame);
    jw_number(&w, "%.6g", f->rate);
    jw_printf(&w, ",\"timecode\":");
    jw_string(&w, f->timecode ? f->timecode : "");
    jw_printf(&w, ",\"units\":\"%s\",\"subjects\":[", units == PROTO_UNITS_M ? "m" : "mm");
    for (size_t i = 0; i < f->nsubjects; i++) {
        if (i)
            jw_printf(&w, ",");
        encode_subject(&w, &f->subjects[i], units);
    }
    jw_printf(&w, "]}\n");
    if (w.full)
        return PROTO_ETRUNC;
    return (int)w.len;
}

void proto_timecode(long frame, long first, double rate, char out[16])
{
    long fps = (long)llround(rate);
    if (fps < 1)
        fps = 1;
    long idx = frame - first;
    if (idx < 0)
        idx = 0;
    /* time 0 is the first frame; whole seconds from the rate itself so that
     * non-integer rates (69.99 Hz) do not drift */
    double t = (double)idx / (rate > 0 ? rate : 1.0);
    long secs = (long)floor(t);
    long ff = (long)floor((t - (double)secs) * (double)fps + 1e-6);
    if (ff >= fps)
        ff = fps - 1;
    unsigned h = (unsigned)((secs / 3600) % 100), m = (unsigned)((secs / 60) % 60), s = (unsigned)(secs % 60);
    snprintf(out, 16, "%02u:%02u:%02u:%02u", h % 100, m % 60, s % 60, (unsigned)(ff % 1000));
}
