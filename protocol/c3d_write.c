/* c3d_write.c - C3D encoder (Intel, DEC or MIPS; float or scaled int16).
 *
 * Layout: block 1 header, parameter section from block 2, point data from
 * the next free block. Parameters are appended to a growable buffer with
 * each record's next-offset patched once the following record starts; the
 * last record's offset is 0. Every 16-bit integer and float goes through
 * wr_u16/wr_f32, which encode in the chosen processor's format.
 */
#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/trial.h"

#define C3D_BLOCK 512
#define LABELS_PER_PARAM 255

typedef struct c3d_wr {
    uint8_t *buf;
    size_t len, cap;
    int proc;
    bool nomem;
    size_t last_link; /* offset field of the previous parameter record */
    int ngroups;
} c3d_wr;

static void wr_reserve(c3d_wr *w, size_t n)
{
    if (w->nomem || n <= w->cap - w->len)
        return;
    size_t ncap = w->cap ? w->cap : 4096;
    while (ncap - w->len < n) {
        if (ncap > SIZE_MAX / 2) {
            w->nomem = true;
            return;
        }
        ncap *= 2;
    }
    uint8_t *nb = realloc(w->buf, ncap);
    if (!nb) {
        w->nomem = true;
        return;
    }
    w->buf = nb;
    w->cap = ncap;
}

static void wr_bytes(c3d_wr *w, const void *p, size_t n)
{
    wr_reserve(w, n);
    if (w->nomem)
        return;
    memcpy(w->buf + w->len, p, n);
    w->len += n;
}

static void wr_u8(c3d_wr *w, uint8_t v) { wr_bytes(w, &v, 1); }

static void wr_fill(c3d_wr *w, uint8_t v, size_t n)
{
    wr_reserve(w, n);
    if (w->nomem)
        return;
    memset(w->buf + w->len, v, n);
    w->len += n;
}

static void enc_u16(const c3d_wr *w, uint8_t *p, uint16_t v)
{
    if (w->proc == 86) {
        p[0] = (uint8_t)(v >> 8);
        p[1] = (uint8_t)v;
    } else {
        p[0] = (uint8_t)v;
        p[1] = (uint8_t)(v >> 8);
    }
}

static void enc_f32(const c3d_wr *w, uint8_t *p, float f)
{
    uint32_t bits;
    if (w->proc == 85) {
        /* VAX F-float is IEEE * 4 with the 16-bit halves swapped. Values a
         * VAX cannot hold (too large, or denormal) become the limit or 0. */
        double g = (double)f * 4.0;
        if (!(fabs(g) >= FLT_MIN))
            g = 0.0;
        if (g > FLT_MAX)
            g = FLT_MAX;
        if (g < -FLT_MAX)
            g = -FLT_MAX;
        float gf = (float)g;
        memcpy(&bits, &gf, sizeof bits);
        p[0] = (uint8_t)(bits >> 16);
        p[1] = (uint8_t)(bits >> 24);
        p[2] = (uint8_t)bits;
        p[3] = (uint8_t)(bits >> 8);
        return;
    }
    memcpy(&bits, &f, sizeof bits);
    if (w->proc == 86) {
        p[0] = (uint8_t)(bits >> 24);
        p[1] = (uint8_t)(bits >> 16);
        p[2] = (uint8_t)(bits >> 8);
        p[3] = (uint8_t)bits;
    } else {
        p[0] = (uint8_t)bits;
        p[1] = (uint8_t)(bits >> 8);
        p[2] = (uint8_t)(bits >> 16);
        p[3] = (uint8_t)(bits >> 24);
    }
}

static void wr_u16(c3d_wr *w, uint16_t v)
{
    uint8_t b[2];
    enc_u16(w, b, v);
    wr_bytes(w, b, 2);
}

static void wr_i16(c3d_wr *w, int v) { wr_u16(w, (uint16_t)(v & 0xffff)); }

static void wr_f32(c3d_wr *w, float f)
{
    uint8_t b[4];
    enc_f32(w, b, f);
    wr_bytes(w, b, 4);
}

/* ---- parameter records ---- */

/* Starts a record (group when id < 0) and links the previous one to it. */
static void rec_begin(c3d_wr *w, int id, const char *name)
{
    if (w->last_link && !w->nomem)
        enc_u16(w, w->buf + w->last_link, (uint16_t)(w->len - w->last_link));
    size_t n = strlen(name);
    wr_u8(w, (uint8_t)n);
    wr_u8(w, (uint8_t)(int8_t)id);
    wr_bytes(w, name, n);
    w->last_link = w->len;
    wr_u16(w, 0);
}

static void group(c3d_wr *w, int id, const char *name)
{
    rec_begin(w, -id, name);
    wr_u8(w, 0); /* no description */
}

static void param_head(c3d_wr *w, int gid, const char *name, int type, int ndims, const int *dims)
{
    rec_begin(w, gid, name);
    wr_u8(w, (uint8_t)(int8_t)type);
    wr_u8(w, (uint8_t)ndims);
    for (int i = 0; i < ndims; i++)
        wr_u8(w, (uint8_t)dims[i]);
}

/* Returns the offset of the value so it can be patched later. */
static size_t param_i16(c3d_wr *w, int gid, const char *name, int v)
{
    param_head(w, gid, name, PROTO_PARAM_INT16, 0, NULL);
    size_t at = w->len;
    wr_i16(w, v);
    wr_u8(w, 0);
    return at;
}

static void param_i16v(c3d_wr *w, int gid, const char *name, const int *v, int n)
{
    param_head(w, gid, name, PROTO_PARAM_INT16, 1, &n);
    for (int i = 0; i < n; i++)
        wr_i16(w, v[i]);
    wr_u8(w, 0);
}

static void param_f32(c3d_wr *w, int gid, const char *name, float v)
{
    param_head(w, gid, name, PROTO_PARAM_FLOAT, 0, NULL);
    wr_f32(w, v);
    wr_u8(w, 0);
}

static void param_str(c3d_wr *w, int gid, const char *name, const char *s)
{
    int n = (int)strlen(s);
    param_head(w, gid, name, PROTO_PARAM_CHAR, 1, &n);
    wr_bytes(w, s, (size_t)n);
    wr_u8(w, 0);
}

/* Writes strs[0..n) as NAME, NAME2, NAME3 ... of at most 255 columns each,
 * blank padded to a common width (1 when all are empty). */
static void param_strv(c3d_wr *w, int gid, const char *name, const char *const *strs, size_t n)
{
    size_t width = 1;
    for (size_t i = 0; i < n; i++)
        if (strs && strlen(strs[i]) > width)
            width = strlen(strs[i]);
    size_t part = 1;
    size_t i = 0;
    do {
        char pname[40];
        if (part == 1)
            snprintf(pname, sizeof pname, "%s", name);
        else
            snprintf(pname, sizeof pname, "%s%zu", name, part);
        size_t k = n - i < LABELS_PER_PARAM ? n - i : LABELS_PER_PARAM;
        int dims[2] = {(int)width, (int)k};
        param_head(w, gid, pname, PROTO_PARAM_CHAR, 2, dims);
        for (size_t j = 0; j < k; j++) {
            const char *s = strs ? strs[i + j] : "";
            size_t len = strlen(s);
            wr_bytes(w, s, len);
            wr_fill(w, ' ', width - len);
        }
        wr_u8(w, 0);
        i += k;
        part++;
    } while (i < n);
}

/* ---- spec checks and data ---- */

static int fail(proto_error *err, int code, const char *msg)
{
    if (err) {
        err->offset = -1;
        err->line = 0;
        snprintf(err->msg, sizeof err->msg, "%s", msg);
    }
    return code;
}

static int check_spec(const proto_c3d_spec *s, proto_error *err)
{
    if (!s)
        return fail(err, PROTO_EINVAL, "no spec");
    if (!(s->rate > 0) || !isfinite(s->rate))
        return fail(err, PROTO_EINVAL, "rate must be positive");
    if (s->first_frame < 0 || s->first_frame > 0x7fffffffL)
        return fail(err, PROTO_EINVAL, "first_frame out of range");
    if (s->npoints > 65535)
        return fail(err, PROTO_EINVAL, "more than 65535 points");
    if (s->nframes > 0x7fffffffUL - (size_t)s->first_frame)
        return fail(err, PROTO_EINVAL, "too many frames");
    if (s->processor != 0 && (s->processor < 84 || s->processor > 86))
        return fail(err, PROTO_EINVAL, "processor must be 84, 85 or 86");
    if (s->npoints && !s->labels)
        return fail(err, PROTO_EINVAL, "labels missing");
    if (s->npoints && s->nframes && !s->xyz)
        return fail(err, PROTO_EINVAL, "coordinates missing");
    for (size_t i = 0; i < s->npoints; i++)
        if (!s->labels[i] || strlen(s->labels[i]) > 255)
            return fail(err, PROTO_EINVAL, "label missing or longer than 255 characters");
    if (s->subject && (!s->subject[0] || strlen(s->subject) > 255))
        return fail(err, PROTO_EINVAL, "subject name empty or longer than 255 characters");
    return 0;
}

static bool present(const float *p) { return isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]); }

/* Integer scale: the largest coordinate maps to 32000 counts. */
static float int_scale(const proto_c3d_spec *s)
{
    double m = 0;
    size_t n = s->nframes * s->npoints;
    for (size_t i = 0; i < n; i++) {
        const float *p = s->xyz + 3 * i;
        if (!present(p))
            continue;
        for (int k = 0; k < 3; k++)
            if (fabs(p[k]) > m)
                m = fabs(p[k]);
    }
    return m > 0 ? (float)(m / 32000.0) : 0.1f;
}

static void write_points(c3d_wr *w, const proto_c3d_spec *s, float scale)
{
    size_t n = s->nframes * s->npoints;
    for (size_t i = 0; i < n && !w->nomem; i++) {
        const float *p = s->xyz + 3 * i;
        bool ok = present(p);
        if (s->integer) {
            int q[3] = {0, 0, 0};
            for (int k = 0; k < 3 && ok; k++) {
                double v = nearbyint(p[k] / scale);
                q[k] = (int)(v > 32767 ? 32767 : v < -32767 ? -32767 : v);
            }
            for (int k = 0; k < 3; k++)
                wr_i16(w, q[k]);
            /* A present point stored as exactly (0,0,0) gets residual 1:
             * readers treat zeros with residual 0 as a gap. */
            wr_i16(w, !ok ? -1 : (q[0] || q[1] || q[2]) ? 0 : 1);
        } else {
            for (int k = 0; k < 3; k++)
                wr_f32(w, ok ? p[k] : 0.0f);
            wr_f32(w, !ok ? -1.0f : (p[0] != 0 || p[1] != 0 || p[2] != 0) ? 0.0f : 1.0f);
        }
    }
}

static void write_header(c3d_wr *w, const proto_c3d_spec *s, float scale, size_t data_block,
                         long first)
{
    uint8_t *h = w->buf;
    h[0] = 2;
    h[1] = 0x50;
    long last = first + (long)s->nframes - 1;
    enc_u16(w, h + 2, (uint16_t)s->npoints);
    enc_u16(w, h + 6, (uint16_t)(first > 65535 ? 65535 : first));
    enc_u16(w, h + 8, (uint16_t)(last > 65535 ? 65535 : last < 0 ? 0 : last));
    enc_u16(w, h + 10, 10);
    enc_f32(w, h + 12, scale);
    enc_u16(w, h + 16, (uint16_t)data_block);
    enc_f32(w, h + 20, (float)s->rate);
}

int proto_c3d_write(const proto_c3d_spec *spec, uint8_t **out, size_t *len, proto_error *err)
{
    int rc = check_spec(spec, err);
    if (rc < 0)
        return rc;
    if (!out || !len)
        return fail(err, PROTO_EINVAL, "no output pointer");
    c3d_wr w = {NULL, 0, 0, spec->processor ? spec->processor : 84, false, 0, 0};
    long first = spec->first_frame ? spec->first_frame : 1;
    long last = first + (long)spec->nframes - 1;
    float scale = spec->integer ? int_scale(spec) : -0.1f;

    wr_fill(&w, 0, C3D_BLOCK); /* header, filled in at the end */
    size_t psec = w.len;
    wr_u8(&w, 1);
    wr_u8(&w, 0x50);
    wr_u8(&w, 0); /* block count, patched */
    wr_u8(&w, (uint8_t)w.proc);

    group(&w, 1, "POINT");
    param_i16(&w, 1, "USED", (int)spec->npoints);
    param_f32(&w, 1, "SCALE", scale);
    param_f32(&w, 1, "RATE", (float)spec->rate);
    size_t ds_at = param_i16(&w, 1, "DATA_START", 0);
    param_i16(&w, 1, "FRAMES", spec->nframes > 65535 ? 65535 : (int)spec->nframes);
    if (spec->nframes > 65535)
        param_f32(&w, 1, "LONG_FRAMES", (float)spec->nframes);
    param_str(&w, 1, "UNITS", "mm");
    param_strv(&w, 1, "LABELS", spec->labels, spec->npoints);
    param_strv(&w, 1, "DESCRIPTIONS", NULL, spec->npoints);

    group(&w, 2, "ANALOG");
    param_i16(&w, 2, "USED", 0);
    param_f32(&w, 2, "RATE", (float)spec->rate);

    group(&w, 3, "TRIAL");
    int sf[2] = {(int)(first & 0xffff), (int)(first >> 16)};
    int ef[2] = {(int)(last & 0xffff), (int)(last >> 16)};
    param_i16v(&w, 3, "ACTUAL_START_FIELD", sf, 2);
    param_i16v(&w, 3, "ACTUAL_END_FIELD", ef, 2);

    group(&w, 4, "MANUFACTURER");
    param_str(&w, 4, "SOFTWARE", "bonecap");

    if (spec->subject) {
        group(&w, 5, "SUBJECTS");
        param_i16(&w, 5, "USED", 1);
        param_i16(&w, 5, "USES_PREFIXES", 0);
        param_strv(&w, 5, "NAMES", &spec->subject, 1);
    }

    size_t psize = w.len - psec;
    size_t nblocks = (psize + C3D_BLOCK - 1) / C3D_BLOCK;
    wr_fill(&w, 0, nblocks * C3D_BLOCK - psize);
    size_t data_block = 2 + nblocks;
    if (data_block > 65535) {
        free(w.buf);
        return fail(err, PROTO_EINVAL, "parameter section too large");
    }
    write_points(&w, spec, scale);
    size_t tail = w.len % C3D_BLOCK;
    if (tail)
        wr_fill(&w, 0, C3D_BLOCK - tail);
    if (w.nomem) {
        free(w.buf);
        return fail(err, PROTO_ENOMEM, "out of memory");
    }
    /* The block counter is one byte; readers that need more use DATA_START. */
    w.buf[psec + 2] = (uint8_t)(nblocks > 255 ? 255 : nblocks);
    enc_u16(&w, w.buf + ds_at, (uint16_t)data_block);
    write_header(&w, spec, scale, data_block, first);
    *out = w.buf;
    *len = w.len;
    return 0;
}
