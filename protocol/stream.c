/* stream.c - JSON encoding of the published "frame" object (docs/stream.md). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "stream.h"
#include "trial.h"

static const char *axes_names[] = {"zup", "yup", "yup-left"};

const char *proto_axes_name(proto_axes a) { return (unsigned)a < 3 ? axes_names[a] : "zup"; }

/* Gap names are the bone names themselves when the daemon or a solver
 * writes them (the same pointers), so the per-frame merge compares pointers
 * and falls back to the characters only for callers that copied them. */
static inline bool same_name(const char *a, const char *b)
{
    return a == b || (a && b && strcmp(a, b) == 0);
}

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

/* Appends n bytes as jw_printf would (room kept for the NUL). */
static void jw_raw(jw *w, const char *s, size_t n)
{
    if (w->full)
        return;
    if (n >= w->size - w->len) {
        w->full = true;
        return;
    }
    memcpy(w->buf + w->len, s, n);
    w->len += n;
    w->buf[w->len] = '\0';
}

/* JSON string: names here are labels from files, so escape what JSON needs.
 * Runs of plain bytes are copied, not formatted: this is per bone per frame. */
static void jw_string(jw *w, const char *s)
{
    jw_raw(w, "\"", 1);
    const unsigned char *p = (const unsigned char *)s, *run = p;
    for (; *p && !w->full; p++) {
        if (*p != '"' && *p != '\\' && *p >= 0x20)
            continue;
        jw_raw(w, (const char *)run, (size_t)(p - run));
        if (*p == '"' || *p == '\\')
            jw_printf(w, "\\%c", *p);
        else
            jw_printf(w, "\\u%04x", *p);
        run = p + 1;
    }
    jw_raw(w, (const char *)run, (size_t)(p - run));
    jw_raw(w, "\"", 1);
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
    return proto_frame_json_ex(f, NULL, units, buf, size);
}

int proto_frame_json_ex(const proto_frame *f, const proto_frame_extra *x, proto_units units,
                        char *buf, size_t size)
{
    if (!f || !buf || size == 0)
        return PROTO_EINVAL;
    jw w = {buf, size, 0, false};
    jw_printf(&w, "{\"type\":\"frame\",\"frame\":%ld,\"rate\":", f->frame);
    jw_number(&w, "%.6g", f->rate);
    jw_printf(&w, ",\"timecode\":");
    jw_string(&w, f->timecode ? f->timecode : "");
    jw_printf(&w, ",\"units\":\"%s\",", units == PROTO_UNITS_M ? "m" : "mm");
    if (x && x->live) {
        const proto_live *l = x->live;
        jw_printf(&w,
                  "\"axes\":\"%s\",\"session\":\"%016llx\",\"seq\":%lu,\"skeleton\":%lu,"
                  "\"capture_ns\":%llu,\"recv_ns\":%llu,\"solved_ns\":%llu,\"publish_ns\":%llu,",
                  proto_axes_name(l->axes), (unsigned long long)l->session, (unsigned long)l->seq,
                  (unsigned long)l->skeleton, (unsigned long long)l->capture_ns,
                  (unsigned long long)l->recv_ns, (unsigned long long)l->solved_ns,
                  (unsigned long long)l->publish_ns);
    }
    jw_printf(&w, "\"subjects\":[");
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
    unsigned h = (unsigned)((secs / 3600) % 100), m = (unsigned)((secs / 60) % 60),
             s = (unsigned)(secs % 60);
    snprintf(out, 16, "%02u:%02u:%02u:%02u", h % 100, m % 60, s % 60, (unsigned)(ff % 1000));
}

/* ---- axes ---- */

#define SQRT_HALF 0.70710678118654752440

/* Hamilton product a*b, (x, y, z, w). */
static void quat_mul(const double a[4], const double b[4], double out[4])
{
    double x = a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1];
    double y = a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0];
    double z = a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3];
    double w = a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2];
    out[0] = x, out[1] = y, out[2] = z, out[3] = w;
}

void proto_axes_point(proto_axes a, const double in[3], double out[3])
{
    double x = in[0], y = in[1], z = in[2];
    switch (a) {
    case PROTO_AXES_YUP: out[0] = x, out[1] = z, out[2] = -y; break;
    case PROTO_AXES_YUP_LEFT: out[0] = x, out[1] = z, out[2] = y; break;
    default: out[0] = x, out[1] = y, out[2] = z; break;
    }
}

void proto_axes_local(proto_axes a, const double in[3], double out[3])
{
    out[0] = in[0], out[1] = in[1];
    out[2] = a == PROTO_AXES_YUP_LEFT ? -in[2] : in[2];
}

void proto_axes_quat(proto_axes a, const double in[4], double out[4])
{
    double q[4] = {in[0], in[1], in[2], in[3]};
    if (a == PROTO_AXES_YUP) {
        static const double r[4] = {-SQRT_HALF, 0, 0, SQRT_HALF};
        quat_mul(r, q, q);
    } else if (a == PROTO_AXES_YUP_LEFT) {
        static const double c[4] = {SQRT_HALF, 0, 0, SQRT_HALF};
        double m[4] = {-q[0], -q[2], -q[1], q[3]};
        quat_mul(m, c, q);
    }
    if (q[3] < 0)
        q[0] = -q[0], q[1] = -q[1], q[2] = -q[2], q[3] = -q[3];
    out[0] = q[0], out[1] = q[1], out[2] = q[2], out[3] = q[3];
}

/* ---- selection ---- */

int proto_frame_select(const proto_frame *in, const proto_view *v, const proto_frame_store *st,
                       proto_frame *out, proto_frame_extra *x)
{
    if (!in || !v || !st || !out || !x)
        return PROTO_EINVAL;
    size_t ns = 0, nb = 0;
    /* count first so that *out and st are written only when everything fits */
    for (size_t i = 0; i < in->nsubjects; i++) {
        if (v->subjects && !v->subjects[i])
            continue;
        const bool *m = v->bones ? v->bones[i] : NULL;
        ns++;
        for (size_t b = 0; b < in->subjects[i].nbones; b++)
            nb += !m || m[b];
    }
    if (ns > st->max_subjects || nb > st->max_bones || ns > 65535)
        return PROTO_ETRUNC;
    ns = nb = 0;
    for (size_t i = 0; i < in->nsubjects; i++) {
        const proto_subject_frame *s = &in->subjects[i];
        if (v->subjects && !v->subjects[i])
            continue;
        const bool *m = v->bones ? v->bones[i] : NULL;
        proto_subject_frame *o = &st->subjects[ns];
        st->subject_index[ns] = (uint16_t)i;
        o->name = s->name;
        o->bones = &st->bones[nb];
        o->gap_names = &st->gap_names[nb];
        o->gaps_mm = &st->gaps[nb];
        o->nbones = o->ngaps = 0;
        size_t g = 0; /* gaps are in bone order: merge them by name */
        for (size_t b = 0; b < s->nbones; b++) {
            const proto_bone_frame *ib = &s->bones[b];
            bool has_gap = g < s->ngaps && same_name(s->gap_names[g], ib->name);
            double gap = has_gap ? s->gaps_mm[g] : NAN;
            g += has_gap;
            if (m && !m[b])
                continue;
            proto_bone_frame *ob = &st->bones[nb];
            *ob = *ib;
            proto_axes_point(v->axes, ib->p, ob->p);
            proto_axes_quat(v->axes, ib->q, ob->q);
            st->bone_index[nb] = (uint16_t)b;
            if (has_gap) {
                st->gap_names[(size_t)(o->gap_names - st->gap_names) + o->ngaps] = ib->name;
                st->gaps[(size_t)(o->gaps_mm - st->gaps) + o->ngaps] = gap;
                o->ngaps++;
            }
            o->nbones++;
            nb++;
        }
        ns++;
    }
    *out = *in;
    out->nsubjects = ns;
    out->subjects = st->subjects;
    x->subject_index = st->subject_index;
    x->bone_index = st->bone_index;
    return 0;
}

/* ---- skeleton message ---- */

int proto_skeleton_json(const proto_skeleton *sk, proto_units units, proto_axes axes, char *buf,
                        size_t size)
{
    if (!sk || !buf || size == 0 || (unsigned)axes > 2)
        return PROTO_EINVAL;
    double scale = units == PROTO_UNITS_M ? 0.001 : 1.0;
    const char *pfmt = units == PROTO_UNITS_M ? "%.6f" : "%.3f";
    jw w = {buf, size, 0, false};
    jw_printf(
        &w,
        "{\"type\":\"skeleton\",\"skeleton\":%lu,\"units\":\"%s\",\"axes\":\"%s\",\"subjects\":[",
        (unsigned long)sk->generation, units == PROTO_UNITS_M ? "m" : "mm", proto_axes_name(axes));
    for (size_t i = 0; i < sk->nsubjects; i++) {
        const proto_skel_subject *s = &sk->subjects[i];
        jw_printf(&w, "%s{\"name\":", i ? "," : "");
        jw_string(&w, s->name ? s->name : "");
        jw_printf(&w, ",\"index\":%zu,\"generation\":%lu,\"bones\":[", i,
                  (unsigned long)s->generation);
        for (size_t b = 0; b < s->nbones; b++) {
            const proto_skel_bone *sb = &s->bones[b];
            double p[3], q[4], d[3];
            proto_axes_point(axes, sb->rest_p, p);
            proto_axes_quat(axes, sb->rest_q, q);
            proto_axes_local(axes, sb->distal, d);
            jw_printf(&w, "%s{\"index\":%zu,\"name\":", b ? "," : "", b);
            jw_string(&w, sb->name ? sb->name : "");
            jw_printf(&w, ",\"parent\":%d,\"parent_name\":", sb->parent);
            if (sb->parent >= 0 && (size_t)sb->parent < s->nbones)
                jw_string(&w, s->bones[sb->parent].name ? s->bones[sb->parent].name : "");
            else
                jw_printf(&w, "null");
            jw_printf(&w, ",\"p\":");
            jw_vec(&w, pfmt, p, 3, scale);
            jw_printf(&w, ",\"q\":");
            jw_vec(&w, "%.7f", q, 4, 1.0);
            jw_printf(&w, ",\"distal\":");
            jw_vec(&w, pfmt, d, 3, scale);
            jw_printf(&w, ",\"length\":");
            jw_number(&w, pfmt, sb->length * scale);
            jw_printf(&w, ",\"unity\":");
            if (sb->unity && sb->unity[0])
                jw_string(&w, sb->unity);
            else
                jw_printf(&w, "null");
            jw_printf(&w, "}");
        }
        /* name maps: bone -> Unity HumanBodyBones name, only bones that have one */
        jw_printf(&w, "],\"names\":{\"unity\":{");
        bool first = true;
        for (size_t b = 0; b < s->nbones; b++) {
            const proto_skel_bone *sb = &s->bones[b];
            if (!sb->unity || !sb->unity[0])
                continue;
            jw_printf(&w, "%s", first ? "" : ",");
            jw_string(&w, sb->name ? sb->name : "");
            jw_printf(&w, ":");
            jw_string(&w, sb->unity);
            first = false;
        }
        jw_printf(&w, "}}}");
    }
    jw_printf(&w, "]}\n");
    if (w.full)
        return PROTO_ETRUNC;
    return (int)w.len;
}

/* ---- binary frames ---- */

static void put16(uint8_t *p, uint16_t v) { p[0] = (uint8_t)v, p[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *p, uint32_t v)
{
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}
static void put64(uint8_t *p, uint64_t v)
{
    for (int i = 0; i < 8; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}
static void putf32(uint8_t *p, double v)
{
    float f = (float)v;
    uint32_t u;
    memcpy(&u, &f, 4);
    put32(p, u);
}
static void putf64(uint8_t *p, double v)
{
    uint64_t u;
    memcpy(&u, &v, 8);
    put64(p, u);
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static uint64_t get64(const uint8_t *p)
{
    return (uint64_t)get32(p) | ((uint64_t)get32(p + 4) << 32);
}
static float getf32(const uint8_t *p)
{
    uint32_t u = get32(p);
    float f;
    memcpy(&f, &u, 4);
    return f;
}
static double getf64(const uint8_t *p)
{
    uint64_t u = get64(p);
    double d;
    memcpy(&d, &u, 8);
    return d;
}

static int state_code(const char *s)
{
    if (s && strcmp(s, "tracked") == 0)
        return 0;
    if (s && strcmp(s, "predicted") == 0)
        return 1;
    return 2;
}

size_t proto_frame_bin_size(const proto_frame *f)
{
    size_t n = PROTO_BIN_HDR_LEN;
    for (size_t i = 0; i < f->nsubjects; i++)
        n += PROTO_BIN_SUBJ_LEN + PROTO_BIN_BONE_LEN * f->subjects[i].nbones;
    return n;
}

int proto_frame_bin_encode(const proto_frame *f, const proto_frame_extra *x, proto_units units,
                           uint8_t *buf, size_t size)
{
    static const proto_frame_extra none = {NULL, NULL, NULL};
    if (!x)
        x = &none;
    if (!f || !buf || f->nsubjects > 65535)
        return PROTO_EINVAL;
    for (size_t i = 0; i < f->nsubjects; i++)
        if (f->subjects[i].nbones > 65535)
            return PROTO_EINVAL;
    size_t need = proto_frame_bin_size(f);
    if (need > size)
        return PROTO_ETRUNC;
    if (need > (size_t)0x7fffffff)
        return PROTO_EINVAL;
    const proto_live *l = x->live;
    double scale = units == PROTO_UNITS_M ? 0.001 : 1.0;
    uint8_t *p = buf;
    memcpy(p, PROTO_BIN_MAGIC, 4);
    put16(p + 4, PROTO_BIN_HDR_LEN);
    unsigned axes = l && (unsigned)l->axes <= 2 ? (unsigned)l->axes : 0;
    p[6] = (uint8_t)((units == PROTO_UNITS_M ? PROTO_BIN_F_UNITS_M : 0) | (axes << 1) |
                     (l ? PROTO_BIN_F_LIVE : 0));
    p[7] = 0;
    put64(p + 8, l ? l->session : 0);
    put64(p + 16, (uint64_t)(int64_t)f->frame);
    putf64(p + 24, f->rate);
    put64(p + 32, l ? l->capture_ns : 0);
    put64(p + 40, l ? l->recv_ns : 0);
    put64(p + 48, l ? l->solved_ns : 0);
    put64(p + 56, l ? l->publish_ns : 0);
    put32(p + 64, l ? l->seq : 0);
    put32(p + 68, l ? l->skeleton : 0);
    memset(p + 72, 0, 12);
    if (f->timecode) {
        size_t tl = strnlen(f->timecode, 11);
        memcpy(p + 72, f->timecode, tl);
    }
    put16(p + 84, (uint16_t)f->nsubjects);
    put16(p + 86, 0);
    p += PROTO_BIN_HDR_LEN;
    size_t base = 0;
    for (size_t i = 0; i < f->nsubjects; i++) {
        const proto_subject_frame *s = &f->subjects[i];
        put16(p, x->subject_index ? x->subject_index[i] : (uint16_t)i);
        put16(p + 2, (uint16_t)s->nbones);
        p += PROTO_BIN_SUBJ_LEN;
        size_t g = 0;
        for (size_t b = 0; b < s->nbones; b++) {
            const proto_bone_frame *bf = &s->bones[b];
            double gap = NAN;
            if (g < s->ngaps && same_name(s->gap_names[g], bf->name))
                gap = s->gaps_mm[g++];
            put16(p, x->bone_index ? x->bone_index[base + b] : (uint16_t)b);
            p[2] = (uint8_t)state_code(bf->state);
            p[3] = (uint8_t)(bf->markers < 0 ? 0 : bf->markers > 255 ? 255 : bf->markers);
            for (int k = 0; k < 3; k++)
                putf32(p + 4 + 4 * k, bf->p[k] * scale);
            for (int k = 0; k < 4; k++)
                putf32(p + 16 + 4 * k, bf->q[k]);
            putf32(p + 32, bf->err_mm);
            putf32(p + 36, gap);
            p += PROTO_BIN_BONE_LEN;
        }
        base += s->nbones;
    }
    return (int)need;
}

static int bin_fail(proto_error *err, int code, size_t off, const char *msg)
{
    if (err) {
        err->offset = (long)off;
        err->line = 0;
        snprintf(err->msg, sizeof err->msg, "%s", msg);
    }
    return code;
}

int proto_frame_bin_decode(const uint8_t *buf, size_t len, proto_bin_frame *f, proto_error *err)
{
    if (!buf || !f)
        return PROTO_EINVAL;
    f->nsubjects = f->nbones = 0;
    if (len < 4)
        return bin_fail(err, PROTO_ETRUNC, len, "shorter than the magic");
    if (memcmp(buf, "BCF", 3) != 0)
        return bin_fail(err, PROTO_EFORMAT, 0, "bad magic (want \"BCF1\")");
    if (buf[3] != '1')
        return bin_fail(err, PROTO_EUNSUP, 3, "unsupported binary frame version");
    if (len < PROTO_BIN_HDR_LEN)
        return bin_fail(err, PROTO_ETRUNC, len, "header truncated");
    size_t hl = get16(buf + 4);
    if (hl < PROTO_BIN_HDR_LEN)
        return bin_fail(err, PROTO_EFORMAT, 4, "header length below 88");
    if (hl > len)
        return bin_fail(err, PROTO_ETRUNC, len, "header longer than the message");
    uint8_t flags = buf[6];
    if (flags &
        ~(PROTO_BIN_F_UNITS_M | PROTO_BIN_F_AXES_MASK | PROTO_BIN_F_LIVE | PROTO_BIN_F_FILTERED))
        return bin_fail(err, PROTO_EFORMAT, 6, "unknown flag bits");
    unsigned axes = (flags & PROTO_BIN_F_AXES_MASK) >> 1;
    if (axes > 2)
        return bin_fail(err, PROTO_EFORMAT, 6, "unknown axes");
    if (buf[7] != 0 || get16(buf + 86) != 0)
        return bin_fail(err, PROTO_EFORMAT, buf[7] ? 7 : 86, "reserved byte not 0");
    const uint8_t *tc = buf + 72;
    size_t tl = 0;
    while (tl < 12 && tc[tl])
        tl++;
    if (tl == 12)
        return bin_fail(err, PROTO_EFORMAT, 72, "timecode not NUL-terminated");
    for (size_t k = 0; k < tl; k++)
        if (tc[k] < 0x20 || tc[k] > 0x7e)
            return bin_fail(err, PROTO_EFORMAT, 72 + k, "timecode not printable ASCII");
    for (size_t k = tl; k < 12; k++)
        if (tc[k])
            return bin_fail(err, PROTO_EFORMAT, 72 + k, "timecode padding not NUL");
    double rate = getf64(buf + 24);
    if (!isfinite(rate) || rate < 0)
        return bin_fail(err, PROTO_EFORMAT, 24, "rate not finite and >= 0");
    size_t ns = get16(buf + 84);
    if (ns > f->max_subjects)
        return bin_fail(err, PROTO_EUNSUP, 84, "more subjects than the caller's capacity");
    /* pass 1: geometry, so nothing is written on failure */
    size_t off = hl, nb = 0;
    for (size_t i = 0; i < ns; i++) {
        if (len - off < PROTO_BIN_SUBJ_LEN)
            return bin_fail(err, PROTO_ETRUNC, len, "subject header truncated");
        size_t n = get16(buf + off + 2);
        off += PROTO_BIN_SUBJ_LEN;
        if ((len - off) / PROTO_BIN_BONE_LEN < n)
            return bin_fail(err, PROTO_ETRUNC, len, "bones truncated");
        for (size_t b = 0; b < n; b++) {
            const uint8_t *bp = buf + off + b * PROTO_BIN_BONE_LEN;
            if (bp[2] > 2)
                return bin_fail(err, PROTO_EFORMAT, off + b * PROTO_BIN_BONE_LEN + 2,
                                "bone state not 0..2");
            for (int k = 0; k < 8; k++) {
                float v = getf32(bp + 4 + 4 * k);
                if (!isfinite(v) && !(k == 7 && isnan(v)))
                    return bin_fail(err, PROTO_EFORMAT,
                                    off + b * PROTO_BIN_BONE_LEN + 4 + 4 * (size_t)k,
                                    "non-finite bone value");
            }
        }
        off += n * PROTO_BIN_BONE_LEN;
        nb += n;
    }
    if (off != len)
        return bin_fail(err, PROTO_EFORMAT, off, "trailing bytes after the last subject");
    if (nb > f->max_bones)
        return bin_fail(err, PROTO_EUNSUP, 84, "more bones than the caller's capacity");
    f->flags = flags;
    f->units = flags & PROTO_BIN_F_UNITS_M ? PROTO_UNITS_M : PROTO_UNITS_MM;
    f->axes = (proto_axes)axes;
    f->session = get64(buf + 8);
    f->frame = (int64_t)get64(buf + 16);
    f->rate = rate;
    f->capture_ns = get64(buf + 32);
    f->recv_ns = get64(buf + 40);
    f->solved_ns = get64(buf + 48);
    f->publish_ns = get64(buf + 56);
    f->seq = get32(buf + 64);
    f->skeleton = get32(buf + 68);
    memcpy(f->timecode, tc, tl);
    f->timecode[tl] = 0;
    off = hl;
    nb = 0;
    for (size_t i = 0; i < ns; i++) {
        proto_bin_subject *s = &f->subjects[i];
        s->index = get16(buf + off);
        s->nbones = get16(buf + off + 2);
        s->first_bone = nb;
        off += PROTO_BIN_SUBJ_LEN;
        for (size_t b = 0; b < s->nbones; b++, nb++, off += PROTO_BIN_BONE_LEN) {
            proto_bin_bone *o = &f->bones[nb];
            const uint8_t *bp = buf + off;
            o->index = get16(bp);
            o->state = bp[2];
            o->markers = bp[3];
            for (int k = 0; k < 3; k++)
                o->p[k] = getf32(bp + 4 + 4 * k);
            for (int k = 0; k < 4; k++)
                o->q[k] = getf32(bp + 16 + 4 * k);
            o->err_mm = getf32(bp + 32);
            o->gap_mm = getf32(bp + 36);
        }
    }
    f->nsubjects = ns;
    f->nbones = nb;
    return 0;
}
