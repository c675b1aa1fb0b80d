/* c3d_read.c - C3D decoder over a byte buffer.
 *
 * DESIGN: the file is read in the order its own pointers dictate. Block 1 is
 * the header; its first byte locates the parameter section, whose 4th byte
 * names the processor (84 Intel, 85 DEC, 86 MIPS). Every 16-bit integer and
 * 32-bit float after that point, header included, is read through one
 * processor-aware reader (rd_u16/rd_i16/rd_f32), so endianness and VAX
 * floats are handled in exactly one place. The parameter chain is decoded
 * into t->params first; everything else (point count, scale, data start,
 * frame count, labels, kinds, units, events, analog) is then derived from
 * those parameters, falling back to the header only when a parameter is
 * absent. Only then is the data section read.
 *
 * Every offset is checked against the buffer (or the parameter section end)
 * before it is dereferenced, and every product of counts is checked against
 * the bytes that remain, so a hostile file can cost at most a few times its
 * own size in memory and never reads outside buf[0..len). The first problem
 * found is reported in proto_error with the byte offset where it was seen.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "protocol/trial.h"

#define C3D_BLOCK 512
#define C3D_HDR_EVENT_KEY 12345
#define C3D_HDR_MAX_EVENTS 18
#define C3D_PROC_INTEL 84
#define C3D_PROC_DEC 85
#define C3D_PROC_MIPS 86

/* Byte offsets of header fields (C3D words are 1-based, 2 bytes each). */
#define HDR_NPOINTS 2
#define HDR_ANALOG_TOTAL 4
#define HDR_FIRST 6
#define HDR_LAST 8
#define HDR_SCALE 12
#define HDR_DATA_START 16
#define HDR_ANALOG_PER_FRAME 18
#define HDR_RATE 20
#define HDR_EVENT_KEY 298
#define HDR_EVENT_COUNT 300
#define HDR_EVENT_TIMES 304
#define HDR_EVENT_LABELS 396

typedef struct c3d_rd {
    const uint8_t *buf;
    size_t len;
    int proc;
    proto_error *err;
} c3d_rd;

typedef struct c3d_hdr {
    size_t param_off; /* first byte of the parameter section */
    size_t param_end; /* one past its last byte (clamped to the buffer) */
    unsigned npoints;
    unsigned analog_total;
    unsigned first, last;
    unsigned data_block;
    unsigned analog_per_frame;
    float scale, rate;
} c3d_hdr;

#if defined(__GNUC__)
__attribute__((format(printf, 4, 5)))
#endif
static int
fail(const c3d_rd *r, int code, size_t off, const char *fmt, ...)
{
    if (r->err) {
        va_list ap;
        va_start(ap, fmt);
        r->err->offset = (long)off;
        r->err->line = 0;
        vsnprintf(r->err->msg, sizeof r->err->msg, fmt, ap);
        va_end(ap);
    }
    return code;
}

static int fail_nomem(const c3d_rd *r, size_t off)
{
    return fail(r, PROTO_ENOMEM, off, "out of memory");
}

/* ---- primitives: callers check bounds with rd_need first ---- */

static int rd_need(const c3d_rd *r, size_t off, size_t n, const char *what)
{
    if (off > r->len || n > r->len - off)
        return fail(r, PROTO_ETRUNC, off > r->len ? r->len : off,
                    "%s needs %zu bytes from byte %zu but the file ends at byte %zu", what, n, off,
                    r->len);
    return 0;
}

static uint16_t rd_u16(const c3d_rd *r, size_t off)
{
    const uint8_t *p = r->buf + off;
    if (r->proc == C3D_PROC_MIPS)
        return (uint16_t)(p[0] << 8 | p[1]);
    return (uint16_t)(p[1] << 8 | p[0]);
}

static int16_t rd_i16(const c3d_rd *r, size_t off)
{
    uint16_t v = rd_u16(r, off);
    return v < 0x8000 ? (int16_t)v : (int16_t)((int)v - 0x10000);
}

static float rd_f32(const c3d_rd *r, size_t off)
{
    const uint8_t *p = r->buf + off;
    uint32_t bits;
    float f;
    switch (r->proc) {
    case C3D_PROC_MIPS:
        bits = (uint32_t)p[0] << 24 | (uint32_t)p[1] << 16 | (uint32_t)p[2] << 8 | p[3];
        break;
    case C3D_PROC_DEC:
        /* VAX F-float: the two 16-bit halves are swapped relative to IEEE
         * little-endian, and the exponent bias is 2 higher (hence / 4). An
         * exponent of 0 is zero whatever the mantissa says. */
        bits = (uint32_t)p[2] | (uint32_t)p[3] << 8 | (uint32_t)p[0] << 16 | (uint32_t)p[1] << 24;
        if (((bits >> 23) & 0xff) == 0)
            return 0.0f;
        memcpy(&f, &bits, sizeof f);
        return f / 4.0f;
    default: bits = (uint32_t)p[3] << 24 | (uint32_t)p[2] << 16 | (uint32_t)p[1] << 8 | p[0]; break;
    }
    memcpy(&f, &bits, sizeof f);
    return f;
}

/* Copies a fixed-width text field, stopping at NUL and dropping trailing
 * blanks, truncated to size - 1. */
static void copy_field(char *dst, size_t size, const uint8_t *src, size_t n)
{
    const uint8_t *nul = memchr(src, 0, n);
    if (nul)
        n = (size_t)(nul - src);
    while (n > 0 && (src[n - 1] == ' ' || src[n - 1] == '\t'))
        n--;
    if (n >= size)
        n = size - 1;
    memcpy(dst, src, n);
    dst[n] = '\0';
}

/* ---- header ---- */

static int read_header(c3d_rd *r, c3d_hdr *h)
{
    int rc;
    if ((rc = rd_need(r, 0, C3D_BLOCK, "header block")) < 0)
        return rc;
    if (r->buf[0] == 0)
        return fail(r, PROTO_EFORMAT, 0, "parameter section pointer (header byte 0) is 0");
    h->param_off = (size_t)(r->buf[0] - 1) * C3D_BLOCK;
    if ((rc = rd_need(r, h->param_off, 4, "parameter section header")) < 0)
        return rc;
    int proc = r->buf[h->param_off + 3];
    if (proc < C3D_PROC_INTEL || proc > C3D_PROC_MIPS)
        return fail(r, PROTO_EUNSUP, h->param_off + 3,
                    "unknown processor type %d (expected 84 Intel, 85 DEC or 86 MIPS)", proc);
    r->proc = proc;

    h->npoints = rd_u16(r, HDR_NPOINTS);
    h->analog_total = rd_u16(r, HDR_ANALOG_TOTAL);
    h->first = rd_u16(r, HDR_FIRST);
    h->last = rd_u16(r, HDR_LAST);
    h->scale = rd_f32(r, HDR_SCALE);
    h->data_block = rd_u16(r, HDR_DATA_START);
    h->analog_per_frame = rd_u16(r, HDR_ANALOG_PER_FRAME);
    h->rate = rd_f32(r, HDR_RATE);

    /* The section is nominally nblocks long, but the byte counter saturates
     * at 255 blocks, so let the header's data start extend it. */
    size_t end = h->param_off + (size_t)r->buf[h->param_off + 2] * C3D_BLOCK;
    if (h->data_block > r->buf[0]) {
        size_t data_off = (size_t)(h->data_block - 1) * C3D_BLOCK;
        if (data_off > end)
            end = data_off;
    }
    if (end <= h->param_off + 4 || end > r->len)
        end = r->len;
    h->param_end = end;
    return 0;
}

/* ---- parameter section ---- */

static int params_push(const c3d_rd *r, proto_trial *t, int8_t **gids, size_t *cap, size_t off)
{
    if (t->nparams < *cap)
        return 0;
    size_t ncap = *cap ? *cap * 2 : 32;
    proto_param *np = realloc(t->params, ncap * sizeof *np);
    if (!np)
        return fail_nomem(r, off);
    t->params = np;
    int8_t *ng = realloc(*gids, ncap);
    if (!ng)
        return fail_nomem(r, off);
    *gids = ng;
    *cap = ncap;
    return 0;
}

static void format_dims(char *buf, size_t size, const int *dims, int ndims)
{
    size_t n = 0;
    buf[0] = '\0';
    if (ndims == 0)
        snprintf(buf, size, "scalar");
    for (int i = 0; i < ndims && n < size; i++)
        n += (size_t)snprintf(buf + n, size - n, "%s%d", i ? "x" : "", dims[i]);
}

/* Decodes one parameter record body (type byte onwards) at off into p. */
static int read_param_body(const c3d_rd *r, size_t off, size_t end, const char *gname,
                           proto_param *p)
{
    if (end - off < 2)
        return fail(r, PROTO_ETRUNC, off,
                    "parameter %s:%s type/dims run past section end (byte %zu)", gname, p->name,
                    end);
    p->type = (int8_t)r->buf[off];
    int nd = (int8_t)r->buf[off + 1];
    if (p->type != PROTO_PARAM_CHAR && p->type != PROTO_PARAM_BYTE &&
        p->type != PROTO_PARAM_INT16 && p->type != PROTO_PARAM_FLOAT)
        return fail(r, PROTO_EFORMAT, off, "parameter %s:%s has invalid type %d", gname, p->name,
                    p->type);
    if (nd < 0 || nd > 7)
        return fail(r, PROTO_EFORMAT, off + 1, "parameter %s:%s has %d dimensions (0..7 allowed)",
                    gname, p->name, nd);
    if ((size_t)nd > end - off - 2)
        return fail(r, PROTO_ETRUNC, off + 1,
                    "parameter %s:%s dimensions run past section end (byte %zu)", gname, p->name,
                    end);
    p->ndims = nd;
    size_t esize = (size_t)abs(p->type);
    size_t data = off + 2 + (size_t)nd;
    size_t avail = end - data;
    size_t count = 1;
    bool too_big = false;
    for (int i = 0; i < nd; i++) {
        p->dims[i] = r->buf[off + 2 + i];
        count *= (size_t)p->dims[i];
        if (count > avail)
            too_big = true; /* keep multiplying only while it cannot overflow */
        if (too_big)
            count = avail + 1;
    }
    if (too_big || count * esize > avail) {
        char dims[40];
        format_dims(dims, sizeof dims, p->dims, nd);
        return fail(r, PROTO_ETRUNC, off, "parameter %s:%s dims %s exceed section end (byte %zu)",
                    gname, p->name, dims, end);
    }
    p->count = count;
    size_t nbytes = count * esize;
    size_t dlen_at = data + nbytes;
    if (dlen_at >= end)
        return fail(r, PROTO_ETRUNC, dlen_at,
                    "parameter %s:%s description length runs past section end (byte %zu)", gname,
                    p->name, end);
    size_t dlen = r->buf[dlen_at];
    if (dlen > end - dlen_at - 1)
        return fail(r, PROTO_ETRUNC, dlen_at,
                    "parameter %s:%s description (%zu bytes) runs past section end (byte %zu)",
                    gname, p->name, dlen, end);

    /* Char data keeps one extra NUL so it can be printed directly. */
    p->data = malloc(nbytes + (p->type == PROTO_PARAM_CHAR ? 1 : 0) + 1);
    p->desc = malloc(dlen + 1);
    if (!p->data || !p->desc)
        return fail_nomem(r, off);
    const uint8_t *src = r->buf + data;
    switch (p->type) {
    case PROTO_PARAM_CHAR:
        memcpy(p->data, src, nbytes);
        ((char *)p->data)[nbytes] = '\0';
        break;
    case PROTO_PARAM_BYTE: memcpy(p->data, src, nbytes); break;
    case PROTO_PARAM_INT16:
        for (size_t i = 0; i < count; i++)
            ((int16_t *)p->data)[i] = rd_i16(r, data + 2 * i);
        break;
    default:
        for (size_t i = 0; i < count; i++)
            ((float *)p->data)[i] = rd_f32(r, data + 4 * i);
        break;
    }
    copy_field(p->desc, dlen + 1, r->buf + dlen_at + 1, dlen);
    return 0;
}

static int read_params(c3d_rd *r, const c3d_hdr *h, proto_trial *t)
{
    char gnames[129][32];
    memset(gnames, 0, sizeof gnames);
    int8_t *gids = NULL;
    size_t cap = 0;
    size_t pos = h->param_off + 4, end = h->param_end;
    int rc = 0;

    /* Each record's next-offset must move strictly forward; 0 ends the chain
     * and so does a zero name length, so the walk always terminates. */
    while (pos < end) {
        if (r->buf[pos] == 0)
            break;
        if (end - pos < 2) {
            rc = fail(r, PROTO_ETRUNC, pos,
                      "parameter record header runs past section end (byte %zu)", end);
            goto fail;
        }
        int nlen = (int8_t)r->buf[pos];
        int gid = (int8_t)r->buf[pos + 1];
        size_t alen = (size_t)abs(nlen);
        size_t link = pos + 2 + alen;
        if (link > end || end - link < 2) {
            rc = fail(r, PROTO_ETRUNC, pos,
                      "parameter record name runs past section end (byte %zu)", end);
            goto fail;
        }
        char name[32];
        copy_field(name, sizeof name, r->buf + pos + 2, alen);
        int rel = rd_i16(r, link);
        if (rel < 0) {
            rc = fail(r, PROTO_EFORMAT, link,
                      "parameter chain loops: record %s points back by %d bytes", name, -rel);
            goto fail;
        }
        if (gid == 0) {
            rc = fail(r, PROTO_EFORMAT, pos + 1, "record %s has group id 0", name);
            goto fail;
        }
        if (gid < 0) {
            int id = -gid;
            if (!gnames[id][0])
                snprintf(gnames[id], sizeof gnames[id], "%s", name);
        } else {
            if ((rc = params_push(r, t, &gids, &cap, pos)) < 0)
                goto fail;
            proto_param *p = &t->params[t->nparams];
            memset(p, 0, sizeof *p);
            snprintf(p->name, sizeof p->name, "%s", name);
            p->locked = nlen < 0;
            gids[t->nparams] = (int8_t)gid;
            t->nparams++; /* counted before decoding so teardown frees it */
            char gname[32];
            if (gnames[gid][0])
                snprintf(gname, sizeof gname, "%s", gnames[gid]);
            else
                snprintf(gname, sizeof gname, "group%d", gid);
            if ((rc = read_param_body(r, link + 2, end, gname, p)) < 0)
                goto fail;
        }
        if (rel == 0)
            break;
        pos = link + (size_t)rel;
    }
    /* Groups may follow their parameters, so names are resolved last. */
    for (size_t i = 0; i < t->nparams; i++)
        snprintf(t->params[i].group, sizeof t->params[i].group, "%s", gnames[gids[i]]);
    free(gids);
    return 0;
fail:
    free(gids);
    return rc;
}

/* ---- parameter helpers ---- */

/* Element idx of GROUP:NAME as a number; integers are read unsigned when
 * as_unsigned (counts and block numbers that may exceed 32767). */
static bool param_num(const proto_trial *t, const char *g, const char *n, size_t idx,
                      bool as_unsigned, double *v)
{
    const proto_param *p = proto_trial_param(t, g, n);
    double d;
    if (!p || proto_param_double(p, idx, &d) != 0)
        return false;
    if (as_unsigned && d < 0 && p->type == PROTO_PARAM_INT16)
        d += 65536.0;
    else if (as_unsigned && d < 0 && p->type == PROTO_PARAM_BYTE)
        d += 256.0;
    /* Counts stored as floats by some writers must still fit a frame or
     * block number (32 bits); anything else is treated as absent. */
    if (!isfinite(d) || (as_unsigned && (d < 0 || d > 4294967295.0)))
        return false;
    *v = d;
    return true;
}

static bool param_str(const proto_trial *t, const char *g, const char *n, char *buf, size_t size)
{
    const proto_param *p = proto_trial_param(t, g, n);
    return p && proto_param_string(p, 0, buf, size) == 0;
}

static size_t param_nstrings(const proto_param *p)
{
    if (!p || p->type != PROTO_PARAM_CHAR)
        return 0;
    size_t w = p->ndims > 0 ? (size_t)p->dims[0] : 1;
    return w ? p->count / w : 0;
}

/* Fills v[0..n) from GROUP:NAME, GROUP:NAME2, GROUP:NAME3 ... in order
 * (the C3D way past 255 entries). Entries with no string stay NULL. */
static int param_strings(const c3d_rd *r, const proto_trial *t, const char *g, const char *name,
                         char **v, size_t n)
{
    size_t k = 0;
    for (int part = 1; k < n; part++) {
        char pname[48];
        if (part == 1)
            snprintf(pname, sizeof pname, "%s", name);
        else
            snprintf(pname, sizeof pname, "%s%d", name, part);
        const proto_param *p = proto_trial_param(t, g, pname);
        size_t cnt = param_nstrings(p);
        if (cnt == 0)
            break;
        for (size_t i = 0; i < cnt && k < n; i++, k++) {
            char s[256];
            proto_param_string(p, i, s, sizeof s);
            if (!(v[k] = strdup(s)))
                return fail_nomem(r, 0);
        }
    }
    return 0;
}

/* Element idx of a numeric array continued as NAME2, NAME3 ... (each part
 * holds at most 255 values, ANALOG:SCALE2 and friends). */
static bool param_num_cont(const proto_trial *t, const char *g, const char *name, size_t idx,
                           double *v)
{
    for (int part = 1; part < 1000; part++) {
        char pname[48];
        if (part == 1)
            snprintf(pname, sizeof pname, "%s", name);
        else
            snprintf(pname, sizeof pname, "%s%d", name, part);
        const proto_param *p = proto_trial_param(t, g, pname);
        if (!p || p->count == 0)
            return false;
        if (idx < p->count)
            return param_num(t, g, pname, idx, false, v);
        idx -= p->count;
    }
    return false;
}

static char **strv_new(size_t n) { return calloc(n ? n : 1, sizeof(char *)); }

/* ---- points: count, labels, subjects, kinds, units ---- */

/* PiG segment names: XXXO/XXXA/XXXL/XXXP are model outputs even in old
 * files that do not list them in POINT:MODELED_MARKERS. */
static bool is_pig_virtual(const char *name)
{
    static const char *const seg[] = {"PEL", "LFE", "RFE", "LTI", "RTI", "LFO", "RFO",
                                      "LTO", "RTO", "HED", "TRX", "LCL", "RCL", "LHU",
                                      "RHU", "LRA", "RRA", "LHN", "RHN"};
    if (strlen(name) != 4 || !strchr("OALP", name[3]))
        return false;
    for (size_t i = 0; i < sizeof seg / sizeof seg[0]; i++)
        if (!strncmp(name, seg[i], 3))
            return true;
    return false;
}

static bool is_unlabelled(const char *name)
{
    if (name[0] != '*' || !name[1])
        return false;
    for (const char *s = name + 1; *s; s++)
        if (*s < '0' || *s > '9')
            return false;
    return true;
}

static int mark_kind(const c3d_rd *r, proto_trial *t, const char *pname, proto_point_kind kind)
{
    const proto_param *p = proto_trial_param(t, "POINT", pname);
    size_t n = param_nstrings(p);
    for (size_t j = 0; j < n; j++) {
        char s[256];
        proto_param_string(p, j, s, sizeof s);
        if (!s[0])
            continue;
        for (size_t i = 0; i < t->npoints; i++)
            if (t->kinds[i] == PROTO_POINT_MARKER &&
                (!strcmp(t->labels[i], s) || !strcmp(t->names[i], s)))
                t->kinds[i] = kind;
    }
    (void)r;
    return 0;
}

/* Kind named by a POINT:TYPE_GROUPS type ("ANGLE", "MODELED_MARKER" ...). */
static bool kind_from_type(const char *type, proto_point_kind *kind)
{
    static const struct {
        const char *type;
        proto_point_kind kind;
    } map[] = {
        {"ANGLE", PROTO_POINT_ANGLE},
        {"FORCE", PROTO_POINT_FORCE},
        {"MOMENT", PROTO_POINT_MOMENT},
        {"POWER", PROTO_POINT_POWER},
        {"MODELED_MARKER", PROTO_POINT_MODELED},
        {"SCALAR", PROTO_POINT_OTHER},
        {"REACTION", PROTO_POINT_FORCE},
    };
    for (size_t i = 0; i < sizeof map / sizeof map[0]; i++)
        if (!strcasecmp(type, map[i].type)) {
            *kind = map[i].kind;
            return true;
        }
    return false;
}

/* Kinds come from the lists POINT:TYPE_GROUPS names (pairs of list
 * parameter and type), then from the usual Vicon list names in case
 * TYPE_GROUPS is absent, then from label conventions. */
static void classify_points(const c3d_rd *r, proto_trial *t)
{
    static const struct {
        const char *param;
        proto_point_kind kind;
    } lists[] = {
        {"ANGLES", PROTO_POINT_ANGLE},
        {"FORCES", PROTO_POINT_FORCE},
        {"MOMENTS", PROTO_POINT_MOMENT},
        {"POWERS", PROTO_POINT_POWER},
        {"MODELED_MARKERS", PROTO_POINT_MODELED},
    };
    const proto_param *tg = proto_trial_param(t, "POINT", "TYPE_GROUPS");
    size_t ntg = param_nstrings(tg);
    for (size_t j = 0; j + 1 < ntg; j += 2) {
        char list[64], type[64];
        proto_point_kind kind;
        proto_param_string(tg, j, list, sizeof list);
        proto_param_string(tg, j + 1, type, sizeof type);
        if (list[0] && kind_from_type(type, &kind))
            mark_kind(r, t, list, kind);
    }
    for (size_t k = 0; k < sizeof lists / sizeof lists[0]; k++)
        mark_kind(r, t, lists[k].param, lists[k].kind);
    for (size_t i = 0; i < t->npoints; i++) {
        if (t->kinds[i] != PROTO_POINT_MARKER)
            continue;
        if (is_unlabelled(t->names[i]))
            t->kinds[i] = PROTO_POINT_OTHER;
        else if (is_pig_virtual(t->names[i]))
            t->kinds[i] = PROTO_POINT_MODELED;
    }
}

static int split_labels(const c3d_rd *r, proto_trial *t)
{
    for (size_t i = 0; i < t->npoints; i++) {
        if (!t->labels[i]) {
            char gen[32];
            snprintf(gen, sizeof gen, "*%zu", i);
            if (!(t->labels[i] = strdup(gen)))
                return fail_nomem(r, 0);
        }
        if (!t->descriptions[i] && !(t->descriptions[i] = strdup("")))
            return fail_nomem(r, 0);
        const char *l = t->labels[i];
        const char *colon = strchr(l, ':');
        size_t plen = (colon && colon != l && colon[1]) ? (size_t)(colon - l) : 0;
        t->subjects[i] = malloc(plen + 1);
        t->names[i] = strdup(plen ? colon + 1 : l);
        if (!t->subjects[i] || !t->names[i])
            return fail_nomem(r, 0);
        memcpy(t->subjects[i], l, plen);
        t->subjects[i][plen] = '\0';
    }
    return 0;
}

static int read_subjects(const c3d_rd *r, proto_trial *t)
{
    const proto_param *p = proto_trial_param(t, "SUBJECTS", "NAMES");
    size_t n = param_nstrings(p);
    double used;
    if (n && param_num(t, "SUBJECTS", "USED", 0, true, &used) && used < (double)n)
        n = (size_t)used;
    if (n) {
        if (!(t->subject_names = strv_new(n)))
            return fail_nomem(r, 0);
        int rc = param_strings(r, t, "SUBJECTS", "NAMES", t->subject_names, n);
        t->nsubjects = n;
        return rc;
    }
    /* No SUBJECTS group: the distinct label prefixes, in order of appearance. */
    if (!(t->subject_names = strv_new(t->npoints)))
        return fail_nomem(r, 0);
    for (size_t i = 0; i < t->npoints; i++) {
        if (!t->subjects[i][0])
            continue;
        size_t j = 0;
        while (j < t->nsubjects && strcmp(t->subject_names[j], t->subjects[i]))
            j++;
        if (j < t->nsubjects)
            continue;
        if (!(t->subject_names[t->nsubjects] = strdup(t->subjects[i])))
            return fail_nomem(r, 0);
        t->nsubjects++;
    }
    return 0;
}

static void read_units(proto_trial *t)
{
    char u[32];
    t->unit_to_mm = 1.0;
    if (!param_str(t, "POINT", "UNITS", u, sizeof u))
        return;
    snprintf(t->units, sizeof t->units, "%.7s", u);
    if (!strcasecmp(u, "m"))
        t->unit_to_mm = 1000.0;
    else if (!strcasecmp(u, "cm"))
        t->unit_to_mm = 10.0;
    else if (!strcasecmp(u, "dm"))
        t->unit_to_mm = 100.0;
}

static int read_points_meta(const c3d_rd *r, const c3d_hdr *h, proto_trial *t)
{
    double v;
    size_t n = h->npoints;
    if (param_num(t, "POINT", "USED", 0, true, &v))
        n = (size_t)v;
    if (n > 65535)
        return fail(r, PROTO_EFORMAT, 0, "POINT:USED %zu exceeds 65535", n);
    t->npoints = n;
    t->labels = strv_new(n);
    t->names = strv_new(n);
    t->subjects = strv_new(n);
    t->descriptions = strv_new(n);
    t->kinds = calloc(n ? n : 1, sizeof *t->kinds);
    if (!t->labels || !t->names || !t->subjects || !t->descriptions || !t->kinds)
        return fail_nomem(r, 0);
    int rc;
    if ((rc = param_strings(r, t, "POINT", "LABELS", t->labels, n)) < 0 ||
        (rc = param_strings(r, t, "POINT", "DESCRIPTIONS", t->descriptions, n)) < 0 ||
        (rc = split_labels(r, t)) < 0 || (rc = read_subjects(r, t)) < 0)
        return rc;
    classify_points(r, t);
    read_units(t);
    return 0;
}

/* ---- timing, storage and data layout ---- */

/* A 32-bit frame number stored as two int16 words (low, high). */
static bool trial_field(const proto_trial *t, const char *name, unsigned long *v)
{
    double lo, hi;
    if (!param_num(t, "TRIAL", name, 0, true, &lo) || !param_num(t, "TRIAL", name, 1, true, &hi))
        return false;
    *v = (unsigned long)lo + (unsigned long)hi * 65536ul;
    return true;
}

static void read_frames(const c3d_hdr *h, proto_trial *t)
{
    double v;
    unsigned long start, end;
    size_t n = h->last >= h->first ? (size_t)(h->last - h->first) + 1 : 0;
    t->first_frame = h->first;
    if (param_num(t, "POINT", "FRAMES", 0, true, &v))
        n = (size_t)v;
    /* Past 65535 frames the header and POINT:FRAMES saturate; the TRIAL
     * fields and POINT:LONG_FRAMES carry the real numbers. */
    bool have_trial = trial_field(t, "ACTUAL_START_FIELD", &start) &&
                      trial_field(t, "ACTUAL_END_FIELD", &end) && end >= start;
    if (have_trial && end - start + 1 > n && end - start + 1 > 65535)
        n = end - start + 1;
    if (param_num(t, "POINT", "LONG_FRAMES", 0, false, &v) && v > (double)n && v < 4294967296.0)
        n = (size_t)v;
    if (have_trial && (start > 65535 || h->first == 0))
        t->first_frame = (long)start;
    t->nframes = n;
}

static void read_scale_rate(const c3d_hdr *h, proto_trial *t)
{
    double v;
    /* The parameter wins when it disagrees with the header: some writers
     * leave a stale header scale behind. */
    t->point_scale = h->scale;
    if (param_num(t, "POINT", "SCALE", 0, false, &v) && v != 0.0)
        t->point_scale = v;
    if (!isfinite(t->point_scale))
        t->point_scale = 1.0;
    t->is_float = t->point_scale < 0;
    t->rate = isfinite(h->rate) && h->rate > 0 ? h->rate : 0.0;
    if (param_num(t, "POINT", "RATE", 0, false, &v) && v > 0)
        t->rate = v;
}

typedef struct c3d_layout {
    size_t data_off;     /* first byte of frame 0 */
    size_t wsize;        /* 2 for int16, 4 for float */
    size_t analog_total; /* analog values per point frame */
    size_t stride;       /* bytes per frame */
} c3d_layout;

static void read_analog_meta(const c3d_hdr *h, proto_trial *t, c3d_layout *lay)
{
    double v;
    size_t used = 0;
    lay->analog_total = h->analog_total;
    if (param_num(t, "ANALOG", "USED", 0, true, &v) && v <= 65535)
        used = (size_t)v;
    double arate = 0;
    if (param_num(t, "ANALOG", "RATE", 0, false, &v) && v > 0)
        arate = v;
    size_t per = 0;
    if (used && lay->analog_total % used == 0)
        per = lay->analog_total / used;
    else if (used && arate > 0 && t->rate > 0 && arate / t->rate < 65536.0)
        per = (size_t)lround(arate / t->rate);
    /* The frame layout must match what the analog reader walks, so the
     * channel count and samples define it whenever both are known. */
    if (used && per)
        lay->analog_total = used * per;
    else
        used = per = 0;
    t->analog_channels = used;
    t->analog_per_frame = per;
    t->analog_rate = arate > 0 ? arate : t->rate * (double)per;
}

static int read_layout(const c3d_rd *r, const c3d_hdr *h, proto_trial *t, c3d_layout *lay)
{
    double v;
    size_t block = h->data_block;
    if (param_num(t, "POINT", "DATA_START", 0, true, &v))
        block = (size_t)v;
    if (block <= r->buf[0])
        return fail(r, PROTO_EFORMAT, HDR_DATA_START,
                    "data start block %zu is not after the parameter section (block %u)", block,
                    r->buf[0]);
    lay->data_off = (block - 1) * C3D_BLOCK;
    if (lay->data_off > r->len)
        return fail(r, PROTO_ETRUNC, r->len,
                    "data section starts at block %zu (byte %zu), past the end of the file", block,
                    lay->data_off);
    lay->wsize = t->is_float ? 4 : 2;
    read_analog_meta(h, t, lay);
    lay->stride = (4 * t->npoints + lay->analog_total) * lay->wsize;
    size_t avail = r->len - lay->data_off;
    if (lay->stride && t->nframes > avail / lay->stride)
        return fail(r, PROTO_ETRUNC, lay->data_off,
                    "data section needs %zu frames x %zu bytes but only %zu bytes follow",
                    t->nframes, lay->stride, avail);
    return 0;
}

/* ---- data section ---- */

/* The 4th word of a point, as the int16 the standard defines: camera mask
 * in the high byte, residual in the low byte, negative = invalid. Float
 * files store that integer as a float (Vicon DEC writes 65535.0 for -1). */
static int point_word(const c3d_rd *r, size_t off, bool is_float, bool *nan)
{
    *nan = false;
    if (!is_float)
        return rd_i16(r, off);
    float f = rd_f32(r, off);
    if (isnan(f)) {
        *nan = true;
        return -1;
    }
    if (f < -32768.0f || f > 65535.0f)
        return f < 0 ? -1 : 0x7fff;
    int iv = (int)f;
    return iv > 32767 ? iv - 65536 : iv;
}

static int read_point_data(const c3d_rd *r, proto_trial *t, const c3d_layout *lay)
{
    size_t nvals = t->nframes * t->npoints; /* bounded by the data section size */
    t->xyz = malloc((nvals ? nvals : 1) * 3 * sizeof *t->xyz);
    t->residual = malloc((nvals ? nvals : 1) * sizeof *t->residual);
    if (!t->xyz || !t->residual)
        return fail_nomem(r, lay->data_off);
    double scale = fabs(t->point_scale);
    for (size_t f = 0; f < t->nframes && t->npoints; f++) {
        size_t base = lay->data_off + f * lay->stride;
        for (size_t p = 0; p < t->npoints; p++) {
            size_t off = base + p * 4 * lay->wsize;
            float c[3];
            for (int k = 0; k < 3; k++) {
                size_t o = off + (size_t)k * lay->wsize;
                c[k] = t->is_float ? rd_f32(r, o) : (float)(rd_i16(r, o) * scale);
            }
            bool nan;
            int w = point_word(r, off + 3 * lay->wsize, t->is_float, &nan);
            bool missing = nan || w < 0 || isnan(c[0]) || isnan(c[1]) || isnan(c[2]) ||
                           (c[0] == 0 && c[1] == 0 && c[2] == 0 && w == 0);
            float *dst = t->xyz + (f * t->npoints + p) * 3;
            proto_point_kind kind = t->kinds[p];
            double u = (kind == PROTO_POINT_ANGLE || kind == PROTO_POINT_FORCE ||
                        kind == PROTO_POINT_MOMENT || kind == PROTO_POINT_POWER)
                           ? 1.0
                           : t->unit_to_mm;
            for (int k = 0; k < 3; k++)
                dst[k] = missing ? NAN : (float)(c[k] * u);
            t->residual[f * t->npoints + p] = missing ? -1.0f : (float)((w & 0xff) * scale);
        }
    }
    return 0;
}

static int read_analog_data(const c3d_rd *r, proto_trial *t, const c3d_layout *lay)
{
    size_t nch = t->analog_channels, per = t->analog_per_frame;
    if (!nch)
        return 0;
    t->analog_labels = strv_new(nch);
    size_t nsamp = t->nframes * per * nch; /* bounded by the data section size */
    t->analog = malloc((nsamp ? nsamp : 1) * sizeof *t->analog);
    double *gain = malloc(nch * 2 * sizeof *gain);
    if (!t->analog_labels || !t->analog || !gain) {
        free(gain);
        return fail_nomem(r, lay->data_off);
    }
    int rc = param_strings(r, t, "ANALOG", "LABELS", t->analog_labels, nch);
    for (size_t c = 0; rc == 0 && c < nch; c++)
        if (!t->analog_labels[c] && !(t->analog_labels[c] = strdup("")))
            rc = fail_nomem(r, 0);
    if (rc < 0) {
        free(gain);
        return rc;
    }
    double gen = 1.0, v;
    if (param_num(t, "ANALOG", "GEN_SCALE", 0, false, &v))
        gen = v;
    char fmt[16] = "";
    param_str(t, "ANALOG", "FORMAT", fmt, sizeof fmt);
    bool is_unsigned = !strcasecmp(fmt, "UNSIGNED");
    for (size_t c = 0; c < nch; c++) {
        gain[2 * c] = param_num_cont(t, "ANALOG", "SCALE", c, &v) ? v * gen : gen;
        gain[2 * c + 1] = param_num_cont(t, "ANALOG", "OFFSET", c, &v) ? v : 0.0;
    }
    size_t aoff = 4 * t->npoints * lay->wsize;
    for (size_t f = 0; f < t->nframes; f++) {
        for (size_t s = 0; s < per; s++) {
            size_t off = lay->data_off + f * lay->stride + aoff + s * nch * lay->wsize;
            float *dst = t->analog + (f * per + s) * nch;
            for (size_t c = 0; c < nch; c++) {
                size_t o = off + c * lay->wsize;
                double raw = t->is_float ? rd_f32(r, o) : is_unsigned ? rd_u16(r, o) : rd_i16(r, o);
                dst[c] = (float)((raw - gain[2 * c + 1]) * gain[2 * c]);
            }
        }
    }
    free(gain);
    return 0;
}

/* ---- events and software ---- */

static int events_push(const c3d_rd *r, proto_trial *t, size_t *cap, proto_event **ev)
{
    if (t->nevents == *cap) {
        size_t ncap = *cap ? *cap * 2 : 16;
        proto_event *ne = realloc(t->events, ncap * sizeof *ne);
        if (!ne)
            return fail_nomem(r, 0);
        t->events = ne;
        *cap = ncap;
    }
    *ev = &t->events[t->nevents++];
    memset(*ev, 0, sizeof **ev);
    return 0;
}

static int read_events(const c3d_rd *r, proto_trial *t)
{
    size_t cap = 0;
    proto_event *ev;
    int rc;
    if (rd_u16(r, HDR_EVENT_KEY) == C3D_HDR_EVENT_KEY) {
        int n = rd_i16(r, HDR_EVENT_COUNT);
        if (n < 0 || n > C3D_HDR_MAX_EVENTS)
            return fail(r, PROTO_EFORMAT, HDR_EVENT_COUNT,
                        "header declares %d events (0..18 allowed)", n);
        for (int i = 0; i < n; i++) {
            if ((rc = events_push(r, t, &cap, &ev)) < 0)
                return rc;
            ev->time_s = rd_f32(r, HDR_EVENT_TIMES + 4 * (size_t)i);
            copy_field(ev->label, sizeof ev->label, r->buf + HDR_EVENT_LABELS + 4 * i, 4);
            ev->from_header = true;
        }
    }
    const proto_param *times = proto_trial_param(t, "EVENT", "TIMES");
    size_t n = times ? times->count / 2 : 0;
    double v;
    if (param_num(t, "EVENT", "USED", 0, true, &v) && v < (double)n)
        n = (size_t)v;
    const proto_param *labels = proto_trial_param(t, "EVENT", "LABELS");
    const proto_param *ctx = proto_trial_param(t, "EVENT", "CONTEXTS");
    for (size_t i = 0; i < n; i++) {
        double m = 0, s = 0;
        proto_param_double(times, 2 * i, &m);
        proto_param_double(times, 2 * i + 1, &s);
        if ((rc = events_push(r, t, &cap, &ev)) < 0)
            return rc;
        ev->time_s = m * 60.0 + s;
        if (labels)
            proto_param_string(labels, i, ev->label, sizeof ev->label);
        if (ctx)
            proto_param_string(ctx, i, ev->context, sizeof ev->context);
    }
    return 0;
}

static void read_software(proto_trial *t)
{
    char parts[3][64] = {"", "", ""};
    param_str(t, "MANUFACTURER", "COMPANY", parts[0], sizeof parts[0]);
    param_str(t, "MANUFACTURER", "SOFTWARE", parts[1], sizeof parts[1]);
    if (!param_str(t, "MANUFACTURER", "VERSION_LABEL", parts[2], sizeof parts[2])) {
        /* Vicon stores VERSION as numbers: major, minor, build. */
        double a, b, c;
        if (param_num(t, "MANUFACTURER", "VERSION", 0, false, &a) &&
            param_num(t, "MANUFACTURER", "VERSION", 1, false, &b)) {
            if (param_num(t, "MANUFACTURER", "VERSION", 2, false, &c))
                snprintf(parts[2], sizeof parts[2], "%g.%g.%g", a, b, c);
            else
                snprintf(parts[2], sizeof parts[2], "%g.%g", a, b);
        }
    }
    /* "Vicon" + "Vicon Nexus" reads better as "Vicon Nexus". */
    if (parts[0][0] && !strncmp(parts[1], parts[0], strlen(parts[0])))
        parts[0][0] = '\0';
    size_t n = 0;
    t->software[0] = '\0';
    for (int i = 0; i < 3; i++) {
        if (!parts[i][0] || n >= sizeof t->software - 1)
            continue;
        n += (size_t)snprintf(t->software + n, sizeof t->software - n, "%s%s", n ? " " : "",
                              parts[i]);
    }
}

/* ---- entry point ---- */

int proto_c3d_read(const uint8_t *buf, size_t len, unsigned flags, proto_trial **out,
                   proto_error *err)
{
    c3d_rd r = {buf, len, C3D_PROC_INTEL, err};
    c3d_hdr h;
    c3d_layout lay = {0, 0, 0, 0};
    proto_trial *t = NULL;
    int rc;
    if (!buf || !out) {
        rc = fail(&r, PROTO_EINVAL, 0, "no input buffer or output pointer");
        goto fail;
    }
    if ((rc = read_header(&r, &h)) < 0)
        goto fail;
    if (!(t = calloc(1, sizeof *t))) {
        rc = fail_nomem(&r, 0);
        goto fail;
    }
    strcpy(t->format, "c3d");
    t->processor = r.proc;
    if ((rc = read_params(&r, &h, t)) < 0)
        goto fail;
    read_scale_rate(&h, t);
    read_frames(&h, t);
    if ((rc = read_points_meta(&r, &h, t)) < 0 || (rc = read_layout(&r, &h, t, &lay)) < 0 ||
        (rc = read_point_data(&r, t, &lay)) < 0)
        goto fail;
    if ((flags & PROTO_READ_ANALOG) && (rc = read_analog_data(&r, t, &lay)) < 0)
        goto fail;
    if ((rc = read_events(&r, t)) < 0)
        goto fail;
    read_software(t);
    *out = t;
    return 0;
fail:
    proto_trial_free(t);
    return rc;
}
