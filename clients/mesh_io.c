/* mesh_io.c - VTP, OBJ, STL and PLY readers and writers (see mesh_io.h).
 *
 * DESIGN. Every reader walks the input with explicit bounds (the buffer is
 * not NUL-terminated): text formats through a cursor that hands out
 * whitespace-separated tokens copied into a small local buffer (numbers
 * longer than that are an error), binary formats through offsets checked
 * against the length before every read. Counts announced by a file are
 * checked against the bytes left before anything is reserved, so a lying
 * header cannot make us allocate or loop for long. Vertex indices are
 * checked as faces are read, coordinates are checked finite as vertices are
 * read, and the first error is kept with its line or byte offset. STL stores
 * three corners per facet; they are welded by exact coordinates through an
 * open-addressing hash (with -0 folded onto +0) so shared vertices are
 * shared again. VTP is XML: expat drives it, the text of the few DataArrays
 * we use (Points, connectivity, offsets) is collected and decoded when the
 * element ends (ascii numbers, or base64 with a UInt32/UInt64 header, raw or
 * zlib blocks), and each <Piece> is turned into triangles when it closes. */
#include "clients/mesh_io.h"

#include <errno.h>
#include <expat.h>
#include <float.h>
#include <limits.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/stat.h>
#include <unistd.h>
#include <zlib.h>

/* Longest number token accepted in a text format. */
#define MIO_TOKEN_MAX 128
/* Most vertices a polygon may have (a guard against absurd face lists). */
#define MIO_POLY_MAX 65536u

/* ---- errors ---- */

/* Records the first error only; returns code so callers can `return seterr(...)`. */
static int seterr(proto_error *err, int code, long offset, long line, const char *fmt, ...)
{
    if (err && !err->msg[0]) {
        err->offset = offset;
        err->line = line;
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof err->msg, fmt, ap);
        va_end(ap);
        if (!err->msg[0])
            snprintf(err->msg, sizeof err->msg, "%s", proto_strerror(code));
    }
    return code;
}

#define LINE_ERR(e, code, line, ...) seterr((e), (code), -1, (line), __VA_ARGS__)
#define BYTE_ERR(e, code, off, ...) seterr((e), (code), (long)(off), 0, __VA_ARGS__)

static int nomem(proto_error *e) { return seterr(e, PROTO_ENOMEM, -1, 0, "out of memory"); }

/* ---- numbers ---- */

static bool parse_double(const char *tok, double *d)
{
    char *end;
    errno = 0;
    double v = strtod(tok, &end);
    if (end == tok || *end)
        return false;
    *d = v;
    return true;
}

static bool parse_i64(const char *tok, long long *v)
{
    char *end;
    errno = 0;
    long long x = strtoll(tok, &end, 10);
    if (end == tok || *end || errno == ERANGE)
        return false;
    *v = x;
    return true;
}

/* ---- text cursor ---- */

typedef struct txt {
    const uint8_t *p, *end;
    long line; /* 1-based line of p */
} txt;

static bool is_blank(uint8_t c)
{
    return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f';
}

static bool is_space(uint8_t c) { return is_blank(c) || c == '\n'; }

/* Skips blanks on the current line. */
static void txt_skip_blank(txt *t)
{
    while (t->p < t->end && is_blank(*t->p))
        t->p++;
}

/* Skips blanks and newlines, counting lines. */
static void txt_skip_space(txt *t)
{
    while (t->p < t->end && is_space(*t->p)) {
        if (*t->p == '\n')
            t->line++;
        t->p++;
    }
}

/* Moves past the end of the current line. */
static void txt_next_line(txt *t)
{
    while (t->p < t->end && *t->p != '\n')
        t->p++;
    if (t->p < t->end) {
        t->p++;
        t->line++;
    }
}

static bool txt_eol(txt *t)
{
    txt_skip_blank(t);
    return t->p >= t->end || *t->p == '\n';
}

/* Copies the next token (of this line when line_only, else of the stream)
 * into tok. Returns its length, 0 when there is none, -1 when it is longer
 * than MIO_TOKEN_MAX - 1 characters. */
static int txt_token(txt *t, char tok[MIO_TOKEN_MAX], bool line_only)
{
    if (line_only)
        txt_skip_blank(t);
    else
        txt_skip_space(t);
    size_t n = 0;
    while (t->p < t->end && !is_space(*t->p)) {
        if (n + 1 >= MIO_TOKEN_MAX)
            return -1;
        tok[n++] = (char)*t->p++;
    }
    tok[n] = 0;
    return (int)n;
}

/* ---- growable byte buffer (writers, VTP text) ---- */

typedef struct bbuf {
    uint8_t *b;
    size_t n, cap;
    bool nomem;
} bbuf;

static bool bbuf_reserve(bbuf *s, size_t more)
{
    if (s->nomem)
        return false;
    if (more > SIZE_MAX - s->n - 1) {
        s->nomem = true;
        return false;
    }
    if (s->n + more + 1 <= s->cap)
        return true;
    size_t cap = s->cap ? s->cap : 256;
    while (cap < s->n + more + 1) {
        if (cap > SIZE_MAX / 2) {
            cap = s->n + more + 1;
            break;
        }
        cap *= 2;
    }
    uint8_t *b = realloc(s->b, cap);
    if (!b) {
        s->nomem = true;
        return false;
    }
    s->b = b;
    s->cap = cap;
    return true;
}

static void bbuf_put(bbuf *s, const void *p, size_t n)
{
    if (!n || !bbuf_reserve(s, n))
        return;
    memcpy(s->b + s->n, p, n);
    s->n += n;
}

static void bbuf_printf(bbuf *s, const char *fmt, ...)
{
    char tmp[160];
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(tmp, sizeof tmp, fmt, ap);
    va_end(ap);
    if (n < 0 || (size_t)n >= sizeof tmp) {
        s->nomem = true;
        return;
    }
    bbuf_put(s, tmp, (size_t)n);
}

/* ---- little helpers on meshes ---- */

static bool finite3(const double p[3])
{
    return isfinite(p[0]) && isfinite(p[1]) && isfinite(p[2]);
}

/* Checks capacity hints against what the input can hold; returns a hint. */
static size_t clamp_hint(unsigned long long want, size_t limit)
{
    return want < limit ? (size_t)want : limit;
}

/* ---- vertex welding (STL) ---- */

typedef struct welder {
    solver_mesh *m;
    uint32_t *slot; /* vertex index + 1, 0 = empty */
    size_t cap;     /* power of two */
} welder;

static uint64_t mix64(uint64_t x)
{
    x ^= x >> 33;
    x *= 0xff51afd7ed558ccdULL;
    x ^= x >> 33;
    x *= 0xc4ceb9fe1a85ec53ULL;
    x ^= x >> 33;
    return x;
}

static uint64_t hash3(const double p[3])
{
    uint64_t h = 0x9e3779b97f4a7c15ULL;
    for (int k = 0; k < 3; k++) {
        double d = p[k] + 0.0; /* -0 -> +0: they compare equal */
        uint64_t b;
        memcpy(&b, &d, sizeof b);
        h = mix64(h ^ b) + (uint64_t)k;
    }
    return h;
}

static int welder_rehash(welder *w, size_t cap)
{
    uint32_t *s = calloc(cap, sizeof *s);
    if (!s)
        return -1;
    for (size_t i = 0; i < w->m->nv; i++) {
        size_t h = (size_t)hash3(w->m->v + 3 * i) & (cap - 1);
        while (s[h])
            h = (h + 1) & (cap - 1);
        s[h] = (uint32_t)(i + 1);
    }
    free(w->slot);
    w->slot = s;
    w->cap = cap;
    return 0;
}

/* Index of the vertex at p (finite), added when new; -1 on allocation failure. */
static long welder_add(welder *w, const double p[3])
{
    if (2 * (w->m->nv + 1) > w->cap) {
        if (w->cap > SIZE_MAX / 2 / sizeof *w->slot ||
            welder_rehash(w, w->cap ? 2 * w->cap : 1024) != 0)
            return -1;
    }
    size_t h = (size_t)hash3(p) & (w->cap - 1);
    while (w->slot[h]) {
        const double *q = w->m->v + 3 * (w->slot[h] - 1);
        if (q[0] == p[0] && q[1] == p[1] && q[2] == p[2])
            return (long)w->slot[h] - 1;
        h = (h + 1) & (w->cap - 1);
    }
    if (w->m->nv >= UINT32_MAX - 1)
        return -1;
    long i = solver_mesh_add_vertex(w->m, p);
    if (i >= 0)
        w->slot[h] = (uint32_t)i + 1;
    return i;
}

/* ---- OBJ ---- */

/* Counts "v" statements so positive face indices can be checked as read. */
static size_t obj_count_vertices(const uint8_t *buf, size_t len)
{
    txt t = {buf, buf + len, 1};
    size_t n = 0;
    while (t.p < t.end) {
        txt_skip_blank(&t);
        if (t.end - t.p >= 2 && t.p[0] == 'v' && is_blank(t.p[1]))
            n++;
        txt_next_line(&t);
    }
    return n;
}

static int obj_vertex(txt *t, solver_mesh *m, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    double p[3];
    for (int k = 0; k < 3; k++) {
        int n = txt_token(t, tok, true);
        if (n < 0)
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "v: number too long");
        if (n == 0)
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "v: expected 3 coordinates, found %d", k);
        if (!parse_double(tok, &p[k]))
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "v: \"%.40s\" is not a number", tok);
    }
    if (!finite3(p))
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "v: coordinate is not finite");
    if (solver_mesh_add_vertex(m, p) < 0)
        return nomem(e);
    return 0;
}

/* One "f" vertex reference ("i", "i/t", "i//n", "i/t/n") as a 0-based index. */
static int obj_ref(txt *t, char *tok, size_t nv_total, size_t nv_now, uint32_t *idx, proto_error *e)
{
    char *slash = strchr(tok, '/');
    if (slash)
        *slash = 0;
    long long v;
    if (!parse_i64(tok, &v) || v == 0)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "f: bad vertex reference \"%.40s\"", tok);
    long long i = v > 0 ? v - 1 : (long long)nv_now + v;
    if (i < 0 || (unsigned long long)i >= nv_total)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "f: vertex %lld out of range (%zu vertices)", v,
                        v > 0 ? nv_total : nv_now);
    *idx = (uint32_t)i;
    return 0;
}

static int obj_face(txt *t, solver_mesh *m, size_t nv_total, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    uint32_t first = 0, prev = 0;
    size_t n = 0;
    int len;
    while ((len = txt_token(t, tok, true)) != 0) {
        if (len < 0)
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "f: token too long");
        if (tok[0] == '#')
            break;
        uint32_t idx = 0;
        int rc = obj_ref(t, tok, nv_total, m->nv, &idx, e);
        if (rc)
            return rc;
        if (n == 0)
            first = idx;
        else if (n >= 2 && solver_mesh_add_tri(m, first, prev, idx) < 0)
            return nomem(e);
        prev = idx;
        n++;
    }
    if (n < 3)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "f: a face needs 3 vertices, found %zu", n);
    return 0;
}

static int obj_parse(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    size_t nv_total = obj_count_vertices(buf, len);
    solver_mesh *m = solver_mesh_new(nv_total, nv_total);
    if (!m)
        return nomem(e);
    txt t = {buf, buf + len, 1};
    char tok[MIO_TOKEN_MAX];
    int rc = 0;
    while (t.p < t.end) {
        int n = txt_token(&t, tok, true);
        if (n < 0) {
            rc = LINE_ERR(e, PROTO_EFORMAT, t.line, "token too long");
            goto fail;
        }
        if (n > 0 && !strcmp(tok, "v"))
            rc = obj_vertex(&t, m, e);
        else if (n > 0 && !strcmp(tok, "f"))
            rc = obj_face(&t, m, nv_total, e);
        if (rc)
            goto fail;
        txt_next_line(&t); /* other statements (vn, vt, g, usemtl, #...) are ignored */
    }
    *out = m;
    return 0;
fail:
    solver_mesh_free(m);
    return rc;
}

/* ---- STL ---- */

static bool stl_is_binary(const uint8_t *buf, size_t len)
{
    if (len >= 84) {
        uint32_t n = (uint32_t)buf[80] | (uint32_t)buf[81] << 8 | (uint32_t)buf[82] << 16 |
                     (uint32_t)buf[83] << 24;
        if (84 + 50 * (uint64_t)n == len)
            return true; /* even when the header begins with "solid" */
    }
    txt t = {buf, buf + len, 1};
    txt_skip_space(&t);
    return !((size_t)(t.end - t.p) >= 5 && !memcmp(t.p, "solid", 5) &&
             (t.end - t.p == 5 || is_space(t.p[5])));
}

static float get_f32le(const uint8_t *p)
{
    uint32_t u = (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}

static int stl_binary(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    if (len < 84)
        return BYTE_ERR(e, PROTO_ETRUNC, len, "binary STL: %zu bytes, the header needs 84", len);
    uint32_t n = (uint32_t)buf[80] | (uint32_t)buf[81] << 8 | (uint32_t)buf[82] << 16 |
                 (uint32_t)buf[83] << 24;
    if ((uint64_t)(len - 84) / 50 < n)
        return BYTE_ERR(e, PROTO_ETRUNC, 84 + 50 * (uint64_t)((len - 84) / 50),
                        "binary STL: triangle %zu of %u truncated", (len - 84) / 50, n);
    welder w = {solver_mesh_new(n / 2 + 3, n), NULL, 0};
    int rc = 0;
    if (!w.m)
        return nomem(e);
    for (uint32_t i = 0; i < n; i++) {
        const uint8_t *f = buf + 84 + 50 * (size_t)i;
        uint32_t idx[3];
        for (int c = 0; c < 3; c++) {
            const uint8_t *q = f + 12 + 12 * c;
            double p[3] = {get_f32le(q), get_f32le(q + 4), get_f32le(q + 8)};
            if (!finite3(p)) {
                rc = BYTE_ERR(e, PROTO_EFORMAT, q - buf, "binary STL: triangle %u: not finite", i);
                goto fail;
            }
            long v = welder_add(&w, p);
            if (v < 0) {
                rc = nomem(e);
                goto fail;
            }
            idx[c] = (uint32_t)v;
        }
        if (solver_mesh_add_tri(w.m, idx[0], idx[1], idx[2]) < 0) {
            rc = nomem(e);
            goto fail;
        }
    }
    free(w.slot);
    *out = w.m;
    return 0;
fail:
    free(w.slot);
    solver_mesh_free(w.m);
    return rc;
}

/* Expects the keyword kw as the next token. */
static int stl_expect(txt *t, const char *kw, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    int n = txt_token(t, tok, false);
    if (n == 0)
        return LINE_ERR(e, PROTO_ETRUNC, t->line, "ASCII STL: ends where \"%s\" was expected", kw);
    if (n < 0 || strcmp(tok, kw))
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: expected \"%s\", found \"%.40s\"",
                        kw, n < 0 ? "(long token)" : tok);
    return 0;
}

static int stl_numbers(txt *t, double p[3], const char *what, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    for (int k = 0; k < 3; k++) {
        int n = txt_token(t, tok, false);
        if (n == 0)
            return LINE_ERR(e, PROTO_ETRUNC, t->line, "ASCII STL: %s: input ends", what);
        if (n < 0 || !parse_double(tok, &p[k]))
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: %s: \"%.40s\" is not a number",
                            what, n < 0 ? "(long token)" : tok);
    }
    return 0;
}

/* One "facet normal ... outer loop vertex... endloop endfacet" (after "facet"). */
static int stl_facet(txt *t, welder *w, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    double p[3];
    int rc;
    if ((rc = stl_expect(t, "normal", e)) || (rc = stl_numbers(t, p, "normal", e)) ||
        (rc = stl_expect(t, "outer", e)) || (rc = stl_expect(t, "loop", e)))
        return rc;
    uint32_t first = 0, prev = 0;
    size_t n = 0;
    for (;;) {
        int len = txt_token(t, tok, false);
        if (len == 0)
            return LINE_ERR(e, PROTO_ETRUNC, t->line, "ASCII STL: facet ends early");
        if (len > 0 && !strcmp(tok, "endloop"))
            break;
        if (len < 0 || strcmp(tok, "vertex"))
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: expected \"vertex\"");
        if ((rc = stl_numbers(t, p, "vertex", e)))
            return rc;
        if (!finite3(p))
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: vertex is not finite");
        if (n >= MIO_POLY_MAX)
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: too many vertices in a loop");
        long v = welder_add(w, p);
        if (v < 0)
            return nomem(e);
        if (n == 0)
            first = (uint32_t)v;
        else if (n >= 2 && solver_mesh_add_tri(w->m, first, prev, (uint32_t)v) < 0)
            return nomem(e);
        prev = (uint32_t)v;
        n++;
    }
    if (n < 3)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "ASCII STL: a facet needs 3 vertices, found %zu",
                        n);
    return stl_expect(t, "endfacet", e);
}

static int stl_ascii(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    txt t = {buf, buf + len, 1};
    char tok[MIO_TOKEN_MAX];
    welder w = {solver_mesh_new(0, 0), NULL, 0};
    int rc = 0;
    if (!w.m)
        return nomem(e);
    bool in_solid = false;
    for (;;) {
        int n = txt_token(&t, tok, false);
        if (n == 0)
            break;
        if (n > 0 && !in_solid && !strcmp(tok, "solid")) {
            in_solid = true;
            txt_next_line(&t); /* the name */
        } else if (n > 0 && in_solid && !strcmp(tok, "endsolid")) {
            in_solid = false;
            txt_next_line(&t);
        } else if (n > 0 && in_solid && !strcmp(tok, "facet")) {
            if ((rc = stl_facet(&t, &w, e)))
                goto fail;
        } else {
            rc = LINE_ERR(e, PROTO_EFORMAT, t.line, "ASCII STL: unexpected \"%.40s\"",
                          n < 0 ? "(long token)" : tok);
            goto fail;
        }
    }
    if (in_solid) {
        rc = LINE_ERR(e, PROTO_ETRUNC, t.line, "ASCII STL: ends without \"endsolid\"");
        goto fail;
    }
    free(w.slot);
    *out = w.m;
    return 0;
fail:
    free(w.slot);
    solver_mesh_free(w.m);
    return rc;
}

static int stl_parse(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    return stl_is_binary(buf, len) ? stl_binary(buf, len, out, e) : stl_ascii(buf, len, out, e);
}

/* ---- PLY ---- */

#define PLY_MAX_ELEMENTS 32
#define PLY_MAX_PROPS 64

typedef enum ply_fmt { PLY_ASCII, PLY_LE, PLY_BE } ply_fmt;

typedef struct ply_type {
    const char *name, *alias;
    unsigned size;
    char kind; /* 'i' signed, 'u' unsigned, 'f' float */
} ply_type;

static const ply_type ply_types[] = {
    {"char", "int8", 1, 'i'},     {"uchar", "uint8", 1, 'u'},    {"short", "int16", 2, 'i'},
    {"ushort", "uint16", 2, 'u'}, {"int", "int32", 4, 'i'},      {"uint", "uint32", 4, 'u'},
    {"float", "float32", 4, 'f'}, {"double", "float64", 8, 'f'},
};

typedef struct ply_prop {
    const ply_type *type;       /* value (or list item) type */
    const ply_type *count_type; /* list count type, NULL for a scalar */
    char name[32];
} ply_prop;

typedef struct ply_elem {
    char name[32];
    unsigned long long count;
    ply_prop props[PLY_MAX_PROPS];
    size_t nprops;
    int xyz[3];    /* vertex: property indices of x, y, z (-1 none) */
    int face_list; /* face: the index list property (-1 none) */
    long line;     /* header line */
} ply_elem;

typedef struct ply_file {
    ply_fmt fmt;
    ply_elem el[PLY_MAX_ELEMENTS];
    size_t nel;
    size_t data; /* byte offset of the body */
    long data_line;
    int vertex, face; /* element indices, -1 none */
} ply_file;

static const ply_type *ply_type_find(const char *s)
{
    for (size_t i = 0; i < sizeof ply_types / sizeof ply_types[0]; i++)
        if (!strcmp(s, ply_types[i].name) || !strcmp(s, ply_types[i].alias))
            return &ply_types[i];
    return NULL;
}

static int ply_header_format(txt *t, ply_file *f, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    if (txt_token(t, tok, true) <= 0)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: format without a name");
    if (!strcmp(tok, "ascii"))
        f->fmt = PLY_ASCII;
    else if (!strcmp(tok, "binary_little_endian"))
        f->fmt = PLY_LE;
    else if (!strcmp(tok, "binary_big_endian"))
        f->fmt = PLY_BE;
    else
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: unknown format \"%.40s\"", tok);
    if (txt_token(t, tok, true) <= 0 || strcmp(tok, "1.0"))
        return LINE_ERR(e, PROTO_EUNSUP, t->line, "PLY: format version must be 1.0");
    return 0;
}

static int ply_header_element(txt *t, ply_file *f, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    if (f->nel == PLY_MAX_ELEMENTS)
        return LINE_ERR(e, PROTO_EUNSUP, t->line, "PLY: more than %d elements", PLY_MAX_ELEMENTS);
    ply_elem *el = &f->el[f->nel];
    memset(el, 0, sizeof *el);
    el->xyz[0] = el->xyz[1] = el->xyz[2] = el->face_list = -1;
    el->line = t->line;
    int n = txt_token(t, tok, true);
    if (n <= 0 || (size_t)n >= sizeof el->name)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: element needs a name (under 32 chars)");
    memcpy(el->name, tok, (size_t)n + 1);
    long long c;
    if (txt_token(t, tok, true) <= 0 || !parse_i64(tok, &c) || c < 0)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: element %s: bad count", el->name);
    el->count = (unsigned long long)c;
    f->nel++;
    return 0;
}

static int ply_header_property(txt *t, ply_file *f, proto_error *e)
{
    char tok[MIO_TOKEN_MAX];
    if (f->nel == 0)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: property before any element");
    ply_elem *el = &f->el[f->nel - 1];
    if (el->nprops == PLY_MAX_PROPS)
        return LINE_ERR(e, PROTO_EUNSUP, t->line, "PLY: more than %d properties", PLY_MAX_PROPS);
    ply_prop *p = &el->props[el->nprops];
    memset(p, 0, sizeof *p);
    if (txt_token(t, tok, true) <= 0)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: property without a type");
    if (!strcmp(tok, "list")) {
        if (txt_token(t, tok, true) <= 0 || !(p->count_type = ply_type_find(tok)) ||
            p->count_type->kind == 'f')
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: list count type must be an integer");
        if (txt_token(t, tok, true) <= 0)
            return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: list without an item type");
    }
    if (!(p->type = ply_type_find(tok)))
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: unknown type \"%.40s\"", tok);
    int n = txt_token(t, tok, true);
    if (n <= 0 || (size_t)n >= sizeof p->name)
        return LINE_ERR(e, PROTO_EFORMAT, t->line, "PLY: property needs a name (under 32 chars)");
    memcpy(p->name, tok, (size_t)n + 1);
    el->nprops++;
    return 0;
}

/* Finds the vertex and face elements and their properties. */
static int ply_header_roles(ply_file *f, proto_error *e)
{
    f->vertex = f->face = -1;
    for (size_t i = 0; i < f->nel; i++) {
        ply_elem *el = &f->el[i];
        if (!strcmp(el->name, "vertex") && f->vertex < 0) {
            f->vertex = (int)i;
            static const char *axes[3] = {"x", "y", "z"};
            for (size_t k = 0; k < el->nprops; k++)
                for (int a = 0; a < 3; a++)
                    if (!strcmp(el->props[k].name, axes[a]) && !el->props[k].count_type)
                        el->xyz[a] = (int)k;
            if (el->xyz[0] < 0 || el->xyz[1] < 0 || el->xyz[2] < 0)
                return LINE_ERR(e, PROTO_EFORMAT, el->line, "PLY: vertex lacks x, y or z");
            if (el->count > UINT32_MAX)
                return LINE_ERR(e, PROTO_EFORMAT, el->line, "PLY: %llu vertices is too many",
                                el->count);
        } else if (!strcmp(el->name, "face") && f->face < 0) {
            f->face = (int)i;
            for (size_t k = 0; k < el->nprops && el->face_list < 0; k++)
                if (el->props[k].count_type && (!strcmp(el->props[k].name, "vertex_indices") ||
                                                !strcmp(el->props[k].name, "vertex_index")))
                    el->face_list = (int)k;
            for (size_t k = 0; k < el->nprops && el->face_list < 0; k++)
                if (el->props[k].count_type)
                    el->face_list = (int)k;
            if (el->face_list < 0)
                return LINE_ERR(e, PROTO_EFORMAT, el->line,
                                "PLY: face lacks a vertex_indices list");
            if (el->props[el->face_list].type->kind == 'f')
                return LINE_ERR(e, PROTO_EFORMAT, el->line, "PLY: face indices must be integers");
        }
    }
    return 0;
}

static int ply_header(const uint8_t *buf, size_t len, ply_file *f, proto_error *e)
{
    txt t = {buf, buf + len, 1};
    char tok[MIO_TOKEN_MAX];
    memset(f, 0, sizeof *f);
    if (len < 3 || memcmp(buf, "ply", 3) || (len > 3 && !is_space(buf[3])))
        return LINE_ERR(e, len < 4 ? PROTO_ETRUNC : PROTO_EFORMAT, 1, "PLY: missing \"ply\" magic");
    txt_next_line(&t);
    bool have_format = false;
    for (;;) {
        if (t.p >= t.end)
            return LINE_ERR(e, PROTO_ETRUNC, t.line, "PLY: header ends without end_header");
        int n = txt_token(&t, tok, true);
        int rc = 0;
        if (n < 0)
            return LINE_ERR(e, PROTO_EFORMAT, t.line, "PLY: header token too long");
        if (n == 0 || !strcmp(tok, "comment") || !strcmp(tok, "obj_info")) {
            ; /* blank or ignored line */
        } else if (!strcmp(tok, "format")) {
            rc = ply_header_format(&t, f, e);
            have_format = true;
        } else if (!strcmp(tok, "element")) {
            rc = ply_header_element(&t, f, e);
        } else if (!strcmp(tok, "property")) {
            rc = ply_header_property(&t, f, e);
        } else if (!strcmp(tok, "end_header")) {
            if (!txt_eol(&t))
                return LINE_ERR(e, PROTO_EFORMAT, t.line, "PLY: text after end_header");
            if (t.p >= t.end)
                return LINE_ERR(e, PROTO_ETRUNC, t.line, "PLY: end_header without a newline");
            txt_next_line(&t);
            break;
        } else {
            return LINE_ERR(e, PROTO_EFORMAT, t.line, "PLY: unknown header line \"%.40s\"", tok);
        }
        if (rc)
            return rc;
        txt_next_line(&t);
    }
    if (!have_format)
        return LINE_ERR(e, PROTO_EFORMAT, t.line, "PLY: header has no format line");
    f->data = (size_t)(t.p - buf);
    f->data_line = t.line;
    return ply_header_roles(f, e);
}

/* A PLY value: exact integer for integer types, d always. */
typedef struct ply_val {
    double d;
    long long i;
} ply_val;

typedef struct ply_reader {
    const uint8_t *buf;
    size_t len, off; /* binary position */
    txt t;           /* ascii position */
    ply_fmt fmt;
    proto_error *e;
} ply_reader;

static int ply_read(ply_reader *r, const ply_type *ty, ply_val *v)
{
    if (r->fmt == PLY_ASCII) {
        char tok[MIO_TOKEN_MAX];
        int n = txt_token(&r->t, tok, false);
        if (n == 0)
            return LINE_ERR(r->e, PROTO_ETRUNC, r->t.line, "PLY: data ends early");
        if (n < 0)
            return LINE_ERR(r->e, PROTO_EFORMAT, r->t.line, "PLY: token too long");
        if (ty->kind == 'f') {
            if (!parse_double(tok, &v->d))
                return LINE_ERR(r->e, PROTO_EFORMAT, r->t.line, "PLY: \"%.40s\" is not a number",
                                tok);
            v->i = 0;
        } else {
            if (!parse_i64(tok, &v->i))
                return LINE_ERR(r->e, PROTO_EFORMAT, r->t.line, "PLY: \"%.40s\" is not an integer",
                                tok);
            v->d = (double)v->i;
        }
        return 0;
    }
    if (r->len - r->off < ty->size)
        return BYTE_ERR(r->e, PROTO_ETRUNC, r->off, "PLY: data ends inside a %s", ty->name);
    uint8_t b[8];
    for (unsigned k = 0; k < ty->size; k++)
        b[k] = r->buf[r->off + (r->fmt == PLY_LE ? k : ty->size - 1 - k)];
    r->off += ty->size;
    uint64_t u = 0;
    for (unsigned k = 0; k < ty->size; k++)
        u |= (uint64_t)b[k] << (8 * k);
    if (ty->kind == 'f') {
        if (ty->size == 4) {
            float f;
            uint32_t u32 = (uint32_t)u;
            memcpy(&f, &u32, sizeof f);
            v->d = f;
        } else {
            memcpy(&v->d, &u, sizeof v->d);
        }
        v->i = 0;
    } else if (ty->kind == 'u') {
        v->i = (long long)u;
        v->d = (double)u;
    } else {
        unsigned bits = 8 * ty->size;
        int64_t s = (int64_t)(u << (64 - bits)) >> (64 - bits);
        v->i = s;
        v->d = (double)s;
    }
    return 0;
}

static long ply_where(const ply_reader *r)
{
    return r->fmt == PLY_ASCII ? r->t.line : (long)r->off;
}

static int ply_err_at(ply_reader *r, int code, long where, const char *msg, unsigned long long i)
{
    if (r->fmt == PLY_ASCII)
        return LINE_ERR(r->e, code, where, "PLY: %s %llu", msg, i);
    return BYTE_ERR(r->e, code, where, "PLY: %s %llu", msg, i);
}

/* Reads one face list (count then indices) into triangles. */
static int ply_face_list(ply_reader *r, const ply_prop *p, unsigned long long fi, size_t nv,
                         solver_mesh *m)
{
    long where = ply_where(r);
    ply_val c;
    int rc = ply_read(r, p->count_type, &c);
    if (rc)
        return rc;
    if (c.i < 3 || c.i > (long long)MIO_POLY_MAX)
        return ply_err_at(r, PROTO_EFORMAT, where, "bad vertex count in face", fi);
    if (r->fmt != PLY_ASCII && (unsigned long long)c.i > (r->len - r->off) / p->type->size)
        return ply_err_at(r, PROTO_ETRUNC, where, "data ends inside face", fi);
    uint32_t first = 0, prev = 0;
    for (long long k = 0; k < c.i; k++) {
        long w = ply_where(r);
        ply_val v;
        if ((rc = ply_read(r, p->type, &v)))
            return rc;
        if (v.i < 0 || (unsigned long long)v.i >= nv)
            return ply_err_at(r, PROTO_EFORMAT, w, "vertex index out of range in face", fi);
        uint32_t idx = (uint32_t)v.i;
        if (k == 0)
            first = idx;
        else if (k >= 2 && solver_mesh_add_tri(m, first, prev, idx) < 0)
            return nomem(r->e);
        prev = idx;
    }
    return 0;
}

/* Skips a property that is not used (list or scalar). */
static int ply_skip(ply_reader *r, const ply_prop *p)
{
    ply_val v;
    int rc;
    if (!p->count_type)
        return ply_read(r, p->type, &v);
    long where = ply_where(r);
    if ((rc = ply_read(r, p->count_type, &v)))
        return rc;
    if (v.i < 0)
        return ply_err_at(r, PROTO_EFORMAT, where, "negative list length", 0);
    unsigned long long n = (unsigned long long)v.i;
    if (r->fmt != PLY_ASCII) {
        if (n > (r->len - r->off) / p->type->size)
            return ply_err_at(r, PROTO_ETRUNC, where, "data ends inside a list of", n);
        r->off += (size_t)n * p->type->size;
        return 0;
    }
    for (unsigned long long k = 0; k < n; k++)
        if ((rc = ply_read(r, p->type, &v)))
            return rc;
    return 0;
}

/* Smallest size of one instance of el, in bytes (binary) or tokens (ascii). */
static size_t ply_min_size(const ply_elem *el, bool ascii)
{
    size_t s = 0;
    for (size_t k = 0; k < el->nprops; k++)
        s += ascii ? 1
                   : (el->props[k].count_type ? el->props[k].count_type->size
                                              : el->props[k].type->size);
    return s;
}

static int ply_element(ply_reader *r, const ply_file *f, size_t ei, solver_mesh *m)
{
    const ply_elem *el = &f->el[ei];
    size_t nv = f->vertex >= 0 ? (size_t)f->el[f->vertex].count : 0;
    size_t minsz = ply_min_size(el, r->fmt == PLY_ASCII);
    if (minsz == 0)
        return 0; /* no properties: nothing stored */
    /* Each instance takes at least minsz bytes (ascii: minsz tokens of >= 2 bytes). */
    size_t left = r->fmt == PLY_ASCII ? (size_t)(r->t.end - r->t.p) + 1 : r->len - r->off;
    size_t unit = r->fmt == PLY_ASCII ? 2 * minsz : minsz;
    if (el->count > left / unit)
        return ply_err_at(r, PROTO_ETRUNC, ply_where(r), "data too short for the element count",
                          el->count);
    int rc;
    for (unsigned long long i = 0; i < el->count; i++) {
        long where = ply_where(r);
        double p[3] = {0, 0, 0};
        for (size_t k = 0; k < el->nprops; k++) {
            const ply_prop *pr = &el->props[k];
            if ((int)ei == f->face && (int)k == el->face_list) {
                if ((rc = ply_face_list(r, pr, i, nv, m)))
                    return rc;
                continue;
            }
            int axis = -1;
            for (int a = 0; a < 3 && (int)ei == f->vertex; a++)
                if (el->xyz[a] == (int)k)
                    axis = a;
            if (axis < 0) {
                if ((rc = ply_skip(r, pr)))
                    return rc;
                continue;
            }
            ply_val v;
            if ((rc = ply_read(r, pr->type, &v)))
                return rc;
            p[axis] = v.d;
        }
        if ((int)ei == f->vertex) {
            if (!finite3(p))
                return ply_err_at(r, PROTO_EFORMAT, where, "coordinate not finite in vertex", i);
            if (solver_mesh_add_vertex(m, p) < 0)
                return nomem(r->e);
        }
    }
    return 0;
}

static int ply_parse(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    ply_file *f = malloc(sizeof *f);
    solver_mesh *m = NULL;
    int rc;
    if (!f)
        return nomem(e);
    if ((rc = ply_header(buf, len, f, e)))
        goto fail;
    size_t body = len - f->data;
    size_t nv = f->vertex >= 0 ? (size_t)f->el[f->vertex].count : 0;
    size_t nf = f->face >= 0 ? clamp_hint(f->el[f->face].count, body / 4) : 0;
    m = solver_mesh_new(clamp_hint(nv, body / 3), nf);
    if (!m) {
        rc = nomem(e);
        goto fail;
    }
    ply_reader r = {buf, len, f->data, {buf + f->data, buf + len, f->data_line}, f->fmt, e};
    for (size_t i = 0; i < f->nel; i++)
        if ((rc = ply_element(&r, f, i, m)))
            goto fail;
    if (m->nv != nv) {
        rc = LINE_ERR(e, PROTO_EFORMAT, f->data_line, "PLY: vertex count mismatch");
        goto fail;
    }
    free(f);
    *out = m;
    return 0;
fail:
    solver_mesh_free(m);
    free(f);
    return rc;
}

/* ---- VTP (VTK XML PolyData) ---- */

typedef enum vtp_target { VT_NONE, VT_POINTS, VT_CONN, VT_OFFS } vtp_target;
enum { SEC_NONE, SEC_POINTS, SEC_POLYS, SEC_STRIPS, SEC_OTHER };

typedef struct vtp_type {
    const char *name;
    unsigned size;
    char kind;
} vtp_type;

static const vtp_type vtp_types[] = {
    {"Int8", 1, 'i'},    {"UInt8", 1, 'u'},   {"Int16", 2, 'i'}, {"UInt16", 2, 'u'},
    {"Int32", 4, 'i'},   {"UInt32", 4, 'u'},  {"Int64", 8, 'i'}, {"UInt64", 8, 'u'},
    {"Float32", 4, 'f'}, {"Float64", 8, 'f'}, {"Char", 1, 'i'},  {"UChar", 1, 'u'},
};

/* A decoded array: integers exact in iv, or doubles in dv. */
typedef struct vtp_arr {
    double *dv;
    long long *iv;
    size_t n;
    bool have;
} vtp_arr;

typedef struct vtp_ctx {
    XML_Parser xp;
    proto_error *e;
    int rc;
    solver_mesh *m;
    bool big_endian, header64, zlib;
    char compressor[64];
    bool seen_root;
    int depth, piece_depth, sec, sec_depth;
    /* current piece */
    bool in_piece;
    unsigned long long np, npolys, nstrips;
    vtp_arr pts, conn[2], offs[2]; /* [0] polys, [1] strips */
    /* DataArray being collected */
    vtp_target target;
    int arr_depth;
    const vtp_type *type;
    bool binary, appended;
    size_t app_off; /* appended: offset attribute */
    /* <AppendedData>: the bytes after its '_' up to </AppendedData> */
    const uint8_t *app;
    size_t app_len;
    bool have_app, app_b64;
    long arr_line;
    bbuf text;
} vtp_ctx;

static long vtp_line(vtp_ctx *c) { return (long)XML_GetCurrentLineNumber(c->xp); }

/* Records an error at line (0 = the parser's current line) and stops expat. */
static void vtp_fail(vtp_ctx *c, int code, long line, const char *fmt, ...)
{
    if (c->rc == 0) {
        c->rc = code;
        if (c->e && !c->e->msg[0]) {
            c->e->offset = -1;
            c->e->line = line ? line : vtp_line(c);
            va_list ap;
            va_start(ap, fmt);
            vsnprintf(c->e->msg, sizeof c->e->msg, fmt, ap);
            va_end(ap);
        }
    }
    XML_StopParser(c->xp, XML_FALSE);
}

static const char *vtp_attr(const XML_Char **attr, const char *name)
{
    for (size_t i = 0; attr[i]; i += 2)
        if (!strcmp(attr[i], name))
            return attr[i + 1];
    return NULL;
}

static void vtp_arr_free(vtp_arr *a)
{
    free(a->dv);
    free(a->iv);
    memset(a, 0, sizeof *a);
}

static void vtp_piece_reset(vtp_ctx *c)
{
    vtp_arr_free(&c->pts);
    for (int s = 0; s < 2; s++) {
        vtp_arr_free(&c->conn[s]);
        vtp_arr_free(&c->offs[s]);
    }
}

static bool vtp_count_attr(vtp_ctx *c, const XML_Char **attr, const char *name,
                           unsigned long long *v)
{
    const char *s = vtp_attr(attr, name);
    long long x = 0;
    if (s && (!parse_i64(s, &x) || x < 0)) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s=\"%.40s\" is not a count", name, s);
        return false;
    }
    *v = (unsigned long long)x;
    return true;
}

static void vtp_start_root(vtp_ctx *c, const XML_Char **attr)
{
    const char *type = vtp_attr(attr, "type");
    const char *bo = vtp_attr(attr, "byte_order");
    const char *ht = vtp_attr(attr, "header_type");
    const char *cz = vtp_attr(attr, "compressor");
    if (!type || strcmp(type, "PolyData")) {
        vtp_fail(c, PROTO_EUNSUP, 0, "VTKFile type \"%.40s\" is not PolyData", type ? type : "");
        return;
    }
    c->big_endian = bo && !strcmp(bo, "BigEndian");
    if (ht && strcmp(ht, "UInt32") && strcmp(ht, "UInt64")) {
        vtp_fail(c, PROTO_EUNSUP, 0, "header_type \"%.40s\" unsupported", ht);
        return;
    }
    c->header64 = ht && !strcmp(ht, "UInt64");
    if (cz && cz[0])
        snprintf(c->compressor, sizeof c->compressor, "%s", cz);
    c->zlib = cz && !strcmp(cz, "vtkZLibDataCompressor");
    c->seen_root = true;
}

static void vtp_start_piece(vtp_ctx *c, const XML_Char **attr)
{
    unsigned long long nv = 0, nl = 0;
    if (c->in_piece) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece inside a Piece");
        return;
    }
    if (!vtp_count_attr(c, attr, "NumberOfPoints", &c->np) ||
        !vtp_count_attr(c, attr, "NumberOfPolys", &c->npolys) ||
        !vtp_count_attr(c, attr, "NumberOfStrips", &c->nstrips) ||
        !vtp_count_attr(c, attr, "NumberOfVerts", &nv) ||
        !vtp_count_attr(c, attr, "NumberOfLines", &nl))
        return;
    if (c->np > UINT32_MAX - c->m->nv) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece: NumberOfPoints %llu is too many", c->np);
        return;
    }
    c->in_piece = true;
    c->piece_depth = c->depth;
}

static void vtp_start_array(vtp_ctx *c, const XML_Char **attr)
{
    const char *name = vtp_attr(attr, "Name");
    vtp_target tg = VT_NONE;
    if (c->sec == SEC_POINTS && c->sec_depth == c->depth - 1 && !c->pts.have)
        tg = VT_POINTS;
    else if ((c->sec == SEC_POLYS || c->sec == SEC_STRIPS) && c->sec_depth == c->depth - 1 && name)
        tg = !strcmp(name, "connectivity") ? VT_CONN : !strcmp(name, "offsets") ? VT_OFFS : VT_NONE;
    if (tg == VT_NONE)
        return; /* normals, scalars, verts, lines: ignored */
    const char *type = vtp_attr(attr, "type");
    const char *fmt = vtp_attr(attr, "format");
    const char *nc = vtp_attr(attr, "NumberOfComponents");
    c->type = NULL;
    for (size_t i = 0; type && i < sizeof vtp_types / sizeof vtp_types[0]; i++)
        if (!strcmp(type, vtp_types[i].name))
            c->type = &vtp_types[i];
    if (!c->type) {
        vtp_fail(c, PROTO_EFORMAT, 0, "DataArray: unknown type \"%.40s\"", type ? type : "");
        return;
    }
    if (tg == VT_POINTS && (!nc || strcmp(nc, "3"))) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Points DataArray needs NumberOfComponents=\"3\"");
        return;
    }
    if (tg != VT_POINTS && c->type->kind == 'f') {
        vtp_fail(c, PROTO_EFORMAT, 0, "%s DataArray must hold integers, not %s", name, type);
        return;
    }
    c->appended = fmt && !strcmp(fmt, "appended");
    if (c->appended) {
        const char *o = vtp_attr(attr, "offset");
        long long off;
        if (!c->have_app) {
            vtp_fail(c, PROTO_EFORMAT, 0, "DataArray format=\"appended\" without AppendedData");
            return;
        }
        if (!o || !parse_i64(o, &off) || off < 0 || (unsigned long long)off > c->app_len) {
            vtp_fail(c, PROTO_EFORMAT, 0, "DataArray: offset \"%.40s\" outside AppendedData",
                     o ? o : "");
            return;
        }
        c->app_off = (size_t)off;
    } else if (fmt && strcmp(fmt, "ascii") && strcmp(fmt, "binary")) {
        vtp_fail(c, PROTO_EFORMAT, 0, "DataArray: unknown format \"%.40s\"", fmt);
        return;
    }
    c->binary = fmt && !strcmp(fmt, "binary");
    if ((c->binary || c->appended) && c->compressor[0] && !c->zlib) {
        vtp_fail(c, PROTO_EUNSUP, 0, "compressor \"%.40s\" is not supported (zlib only)",
                 c->compressor);
        return;
    }
    c->target = tg;
    c->arr_depth = c->depth;
    c->arr_line = vtp_line(c);
    c->text.n = 0;
}

static void vtp_start_cb(void *arg, const XML_Char *el, const XML_Char **attr)
{
    vtp_ctx *c = arg;
    c->depth++;
    if (c->rc)
        return; /* expat may still call after XML_StopParser */
    if (c->depth == 1) {
        if (strcmp(el, "VTKFile"))
            vtp_fail(c, PROTO_EFORMAT, 0, "root element is <%.40s>, not <VTKFile>", el);
        else
            vtp_start_root(c, attr);
        return;
    }
    if (!strcmp(el, "AppendedData")) {
        vtp_fail(c, PROTO_EUNSUP, 0, "AppendedData is not supported");
    } else if (!strcmp(el, "Piece")) {
        vtp_start_piece(c, attr);
    } else if (c->in_piece && c->depth == c->piece_depth + 1) {
        c->sec = !strcmp(el, "Points")   ? SEC_POINTS
                 : !strcmp(el, "Polys")  ? SEC_POLYS
                 : !strcmp(el, "Strips") ? SEC_STRIPS
                                         : SEC_OTHER;
        c->sec_depth = c->depth;
    } else if (!strcmp(el, "DataArray") && c->in_piece && c->target == VT_NONE) {
        vtp_start_array(c, attr);
    }
}

static void vtp_text_cb(void *arg, const XML_Char *s, int len)
{
    vtp_ctx *c = arg;
    if (c->rc || c->target == VT_NONE || c->depth != c->arr_depth || len <= 0)
        return;
    bbuf_put(&c->text, s, (size_t)len);
    if (c->text.nomem)
        vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
}

/* ---- VTP array decoding ---- */

static int b64_val(uint8_t ch)
{
    if (ch >= 'A' && ch <= 'Z')
        return ch - 'A';
    if (ch >= 'a' && ch <= 'z')
        return ch - 'a' + 26;
    if (ch >= '0' && ch <= '9')
        return ch - '0' + 52;
    if (ch == '+')
        return 62;
    if (ch == '/')
        return 63;
    return -1;
}

/* Decodes base64 in place (whitespace skipped; a padded quantum may be
 * followed by another stream, as VTK encodes its header and data apart).
 * Returns the decoded length, or -1 with *bad at the offending character. */
static long b64_decode(uint8_t *s, size_t n, size_t *bad)
{
    size_t o = 0, q = 0, pad = 0;
    uint32_t acc = 0;
    for (size_t i = 0; i < n; i++) {
        uint8_t ch = s[i];
        if (is_space(ch))
            continue;
        int v = b64_val(ch);
        if (ch == '=') {
            if (q < 2) {
                *bad = i;
                return -1;
            }
            pad++;
            v = 0;
        } else if (v < 0 || pad) {
            *bad = i;
            return -1;
        }
        acc = acc << 6 | (uint32_t)v;
        if (++q == 4) {
            s[o++] = (uint8_t)(acc >> 16);
            if (pad < 2)
                s[o++] = (uint8_t)(acc >> 8);
            if (pad < 1)
                s[o++] = (uint8_t)acc;
            q = 0;
            pad = 0;
            acc = 0;
        }
    }
    if (q) {
        *bad = n;
        return -1;
    }
    return (long)o;
}

static uint64_t get_uint(const uint8_t *p, unsigned size, bool big)
{
    uint64_t u = 0;
    for (unsigned k = 0; k < size; k++)
        u |= (uint64_t)p[big ? size - 1 - k : k] << (8 * k);
    return u;
}

/* Converts raw elements of c->type into a (doubles or integers). */
static int vtp_convert(vtp_ctx *c, const uint8_t *raw, size_t nbytes, vtp_arr *a)
{
    const vtp_type *ty = c->type;
    if (nbytes % ty->size) {
        vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray: %zu bytes is not a whole number of %s",
                 nbytes, ty->name);
        return -1;
    }
    size_t n = nbytes / ty->size;
    bool fl = c->target == VT_POINTS;
    void *v = n ? malloc(n * (fl ? sizeof(double) : sizeof(long long))) : NULL;
    if (n && !v) {
        vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
        return -1;
    }
    for (size_t i = 0; i < n; i++) {
        uint64_t u = get_uint(raw + i * ty->size, ty->size, c->big_endian);
        double d;
        long long x;
        if (ty->kind == 'f') {
            if (ty->size == 4) {
                uint32_t u32 = (uint32_t)u;
                float f;
                memcpy(&f, &u32, sizeof f);
                d = f;
            } else {
                memcpy(&d, &u, sizeof d);
            }
            x = 0;
        } else if (ty->kind == 'u') {
            if (u > (uint64_t)LLONG_MAX) {
                free(v);
                vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray: value %zu too large", i);
                return -1;
            }
            x = (long long)u;
            d = (double)u;
        } else {
            unsigned bits = 8 * ty->size;
            x = (long long)((int64_t)(u << (64 - bits)) >> (64 - bits));
            d = (double)x;
        }
        if (fl)
            ((double *)v)[i] = d;
        else
            ((long long *)v)[i] = x;
    }
    a->dv = fl ? v : NULL;
    a->iv = fl ? NULL : v;
    a->n = n;
    a->have = true;
    return 0;
}

static int vtp_inflate_blocks(vtp_ctx *c, const uint8_t *d, size_t n, bbuf *outb)
{
    unsigned hs = c->header64 ? 8 : 4;
    if (n < 3 * (size_t)hs) {
        vtp_fail(c, PROTO_ETRUNC, c->arr_line, "DataArray: compressed header truncated");
        return -1;
    }
    uint64_t nb = get_uint(d, hs, c->big_endian), bs = get_uint(d + hs, hs, c->big_endian),
             last = get_uint(d + 2 * hs, hs, c->big_endian);
    if (nb > (n - 3 * hs) / hs) {
        vtp_fail(c, PROTO_ETRUNC, c->arr_line, "DataArray: %llu compressed blocks announced",
                 (unsigned long long)nb);
        return -1;
    }
    size_t pos = 3 * hs + (size_t)nb * hs;
    for (uint64_t b = 0; b < nb; b++) {
        uint64_t cs = get_uint(d + 3 * hs + b * hs, hs, c->big_endian);
        uint64_t us = (b + 1 == nb && last) ? last : bs;
        /* zlib cannot expand by more than about 1032:1; refuse bombs up front. */
        if (cs > n - pos || us > 1032 * cs + 64 || us > (uint64_t)INT32_MAX) {
            vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray: compressed block %llu of %llu bad",
                     (unsigned long long)b, (unsigned long long)nb);
            return -1;
        }
        if (!bbuf_reserve(outb, (size_t)us)) {
            vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
            return -1;
        }
        uLongf got = (uLongf)us;
        if (uncompress(outb->b + outb->n, &got, d + pos, (uLong)cs) != Z_OK || got != us) {
            vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray: zlib block %llu does not inflate",
                     (unsigned long long)b);
            return -1;
        }
        outb->n += (size_t)us;
        pos += (size_t)cs;
    }
    return 0;
}

/* A decoded binary stream d[0..n): header, then raw or zlib data (bytes past
 * the array are ignored: appended arrays follow one another). */
static int vtp_decode_stream(vtp_ctx *c, const uint8_t *d, size_t n, vtp_arr *a)
{
    unsigned hs = c->header64 ? 8 : 4;
    if (c->zlib) {
        bbuf raw = {0};
        int rc = vtp_inflate_blocks(c, d, (size_t)n, &raw);
        if (rc == 0)
            rc = vtp_convert(c, raw.b, raw.n, a);
        free(raw.b);
        return rc;
    }
    if ((size_t)n < hs) {
        vtp_fail(c, PROTO_ETRUNC, c->arr_line, "DataArray: binary header truncated");
        return -1;
    }
    uint64_t nbytes = get_uint(d, hs, c->big_endian);
    if (nbytes > (uint64_t)n - hs) {
        vtp_fail(c, PROTO_ETRUNC, c->arr_line, "DataArray: header says %llu bytes, %ld present",
                 (unsigned long long)nbytes, n - (long)hs);
        return -1;
    }
    return vtp_convert(c, d + hs, (size_t)nbytes, a);
}

static int vtp_decode_binary(vtp_ctx *c, vtp_arr *a)
{
    size_t bad = 0;
    long n = b64_decode(c->text.b, c->text.n, &bad);
    if (n < 0) {
        vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray: bad base64 at character %zu", bad);
        return -1;
    }
    return vtp_decode_stream(c, c->text.b, (size_t)n, a);
}

/* An appended array: raw bytes at app_off, or base64 from app_off on (each
 * array is its own padded stream, so decoding to the end is safe). */
static int vtp_decode_appended(vtp_ctx *c, vtp_arr *a)
{
    if (!c->app_b64)
        return vtp_decode_stream(c, c->app + c->app_off, c->app_len - c->app_off, a);
    c->text.n = 0;
    bbuf_put(&c->text, c->app + c->app_off, c->app_len - c->app_off);
    if (c->text.nomem) {
        vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
        return -1;
    }
    return vtp_decode_binary(c, a);
}

static int vtp_decode_ascii(vtp_ctx *c, vtp_arr *a)
{
    txt t = {c->text.b, c->text.b + c->text.n, c->arr_line};
    char tok[MIO_TOKEN_MAX];
    size_t cap = 0, n = 0;
    bool fl = c->target == VT_POINTS;
    void *v = NULL;
    int len;
    while ((len = txt_token(&t, tok, false)) != 0) {
        if (n == cap) {
            size_t nc = cap ? 2 * cap : 1024;
            void *q = realloc(v, nc * (fl ? sizeof(double) : sizeof(long long)));
            if (!q) {
                vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
                goto fail;
            }
            v = q;
            cap = nc;
        }
        double d;
        long long x;
        if (len < 0 || (fl ? !parse_double(tok, &d) : !parse_i64(tok, &x))) {
            vtp_fail(c, PROTO_EFORMAT, t.line, "DataArray: \"%.40s\" is not %s",
                     len < 0 ? "(long token)" : tok, fl ? "a number" : "an integer");
            goto fail;
        }
        if (fl)
            ((double *)v)[n++] = d;
        else
            ((long long *)v)[n++] = x;
    }
    a->dv = fl ? v : NULL;
    a->iv = fl ? NULL : v;
    a->n = n;
    a->have = true;
    return 0;
fail:
    free(v);
    return -1;
}

static void vtp_end_array(vtp_ctx *c)
{
    int s = c->sec == SEC_STRIPS;
    vtp_arr *a = c->target == VT_POINTS ? &c->pts
                 : c->target == VT_CONN ? &c->conn[s]
                                        : &c->offs[s];
    vtp_target tg = c->target;
    c->target = VT_NONE;
    if (a->have) {
        vtp_fail(c, PROTO_EFORMAT, c->arr_line, "DataArray %s given twice",
                 tg == VT_CONN ? "connectivity" : "offsets");
        return;
    }
    c->target = tg; /* decoders read it */
    int rc = c->appended ? vtp_decode_appended(c, a)
             : c->binary ? vtp_decode_binary(c, a)
                         : vtp_decode_ascii(c, a);
    c->target = VT_NONE;
    if (rc)
        return;
    if (tg == VT_POINTS)
        for (size_t i = 0; i < a->n; i++)
            if (!isfinite(a->dv[i])) {
                vtp_fail(c, PROTO_EFORMAT, c->arr_line, "Points: point %zu is not finite", i / 3);
                return;
            }
}

/* Checks offsets against connectivity and the announced cell count. */
static bool vtp_check_cells(vtp_ctx *c, int s, unsigned long long ncells, size_t nv)
{
    const char *sec = s ? "Strips" : "Polys";
    vtp_arr *cn = &c->conn[s], *of = &c->offs[s];
    if (ncells && (!cn->have || !of->have)) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s lacks connectivity or offsets", sec);
        return false;
    }
    if (of->n != ncells) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s has %zu offsets for %llu cells", sec, of->n,
                 ncells);
        return false;
    }
    long long prev = 0;
    for (size_t i = 0; i < of->n; i++) {
        long long o = of->iv[i];
        if (o < prev || (unsigned long long)o > cn->n) {
            vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s offset %zu (%lld) out of order or range", sec,
                     i, o);
            return false;
        }
        prev = o;
    }
    for (size_t i = 0; i < cn->n; i++)
        if (cn->iv[i] < 0 || (unsigned long long)cn->iv[i] >= nv) {
            vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s connectivity %zu: index %lld out of range",
                     sec, i, cn->iv[i]);
            return false;
        }
    return true;
}

static bool vtp_add_cells(vtp_ctx *c, int s, uint32_t base)
{
    vtp_arr *cn = &c->conn[s], *of = &c->offs[s];
    size_t start = 0;
    for (size_t i = 0; i < of->n; i++) {
        size_t end = (size_t)of->iv[i], k = end - start;
        if (k < 3) {
            vtp_fail(c, PROTO_EFORMAT, 0, "Piece: %s cell %zu has %zu points",
                     s ? "Strips" : "Polys", i, k);
            return false;
        }
        const long long *q = cn->iv + start;
        for (size_t j = 2; j < k; j++) {
            uint32_t a, b, d = base + (uint32_t)q[j];
            if (s == 0) { /* polygon fan */
                a = base + (uint32_t)q[0];
                b = base + (uint32_t)q[j - 1];
            } else if (j % 2 == 0) { /* strip, even triangle */
                a = base + (uint32_t)q[j - 2];
                b = base + (uint32_t)q[j - 1];
            } else { /* strip, odd triangle: flipped to keep the orientation */
                a = base + (uint32_t)q[j - 1];
                b = base + (uint32_t)q[j - 2];
            }
            if (solver_mesh_add_tri(c->m, a, b, d) < 0) {
                vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
                return false;
            }
        }
        start = end;
    }
    return true;
}

static void vtp_end_piece(vtp_ctx *c)
{
    c->in_piece = false;
    if (c->pts.n != 3 * c->np || (c->np && !c->pts.have)) {
        vtp_fail(c, PROTO_EFORMAT, 0, "Piece: NumberOfPoints=%llu but Points holds %zu values",
                 c->np, c->pts.n);
        return;
    }
    uint32_t base = (uint32_t)c->m->nv;
    if (!vtp_check_cells(c, 0, c->npolys, (size_t)c->np) ||
        !vtp_check_cells(c, 1, c->nstrips, (size_t)c->np))
        return;
    for (size_t i = 0; i < (size_t)c->np; i++)
        if (solver_mesh_add_vertex(c->m, c->pts.dv + 3 * i) < 0) {
            vtp_fail(c, PROTO_ENOMEM, 0, "out of memory");
            return;
        }
    if (!vtp_add_cells(c, 0, base) || !vtp_add_cells(c, 1, base))
        return;
    vtp_piece_reset(c);
}

static void vtp_end_cb(void *arg, const XML_Char *el)
{
    vtp_ctx *c = arg;
    if (c->rc)
        ; /* stopped: only the depth is kept */
    else if (c->target != VT_NONE && c->depth == c->arr_depth)
        vtp_end_array(c);
    else if (c->in_piece && c->depth == c->piece_depth)
        vtp_end_piece(c);
    else if (c->in_piece && c->depth == c->sec_depth)
        c->sec = SEC_NONE;
    c->depth--;
}

/* First occurrence of needle in h[0..n), or NULL. */
static const uint8_t *find_bytes(const uint8_t *h, size_t n, const char *needle)
{
    size_t k = strlen(needle);
    for (size_t i = 0; k <= n && i <= n - k; i++)
        if (h[i] == (uint8_t)needle[0] && !memcmp(h + i, needle, k))
            return h + i;
    return NULL;
}

/* Locates <AppendedData encoding="raw|base64"> _DATA </AppendedData>. The XML
 * before it is parsed alone (raw bytes are not XML); returns the length of
 * that part (len when there is no AppendedData) or a negative code. */
static long vtp_find_appended(vtp_ctx *c, const uint8_t *buf, size_t len)
{
    const uint8_t *a = find_bytes(buf, len, "<AppendedData");
    if (!a)
        return (long)len;
    size_t at = (size_t)(a - buf);
    const uint8_t *gt = memchr(a, '>', len - at);
    if (!gt)
        return BYTE_ERR(c->e, PROTO_ETRUNC, at, "AppendedData tag not closed");
    size_t tag = (size_t)(gt - a);
    if (find_bytes(a, tag, "encoding=\"base64\""))
        c->app_b64 = true;
    else if (!find_bytes(a, tag, "encoding=\"raw\""))
        return BYTE_ERR(c->e, PROTO_EUNSUP, at, "AppendedData encoding must be raw or base64");
    const uint8_t *p = gt + 1, *end = buf + len;
    while (p < end && is_space(*p))
        p++;
    if (p >= end || *p != '_')
        return BYTE_ERR(c->e, PROTO_EFORMAT, p - buf, "AppendedData does not start with '_'");
    p++;
    const uint8_t *close = NULL;
    for (const uint8_t *q = end; q - 15 >= p && !close; q--) /* the last one */
        if (!memcmp(q - 15, "</AppendedData>", 15))
            close = q - 15;
    if (!close)
        return BYTE_ERR(c->e, PROTO_ETRUNC, len, "AppendedData not closed");
    c->app = p;
    c->app_len = (size_t)(close - p);
    c->have_app = true;
    return (long)at;
}

/* Feeds n bytes to expat; 0 or the error code (recorded). */
static int vtp_feed(vtp_ctx *c, const uint8_t *p, size_t n, bool final)
{
    size_t off = 0;
    do { /* XML_Parse takes an int length */
        size_t k = n - off > (1u << 30) ? (1u << 30) : n - off;
        if (XML_Parse(c->xp, (const char *)p + off, (int)k, final && off + k == n) ==
            XML_STATUS_OK) {
            off += k;
            continue;
        }
        if (c->rc)
            return c->rc;
        enum XML_Error x = XML_GetErrorCode(c->xp);
        return seterr(c->e,
                      x == XML_ERROR_NO_ELEMENTS || x == XML_ERROR_UNCLOSED_TOKEN ? PROTO_ETRUNC
                                                                                  : PROTO_EFORMAT,
                      (long)XML_GetCurrentByteIndex(c->xp), (long)XML_GetCurrentLineNumber(c->xp),
                      "XML: %s", XML_ErrorString(x));
    } while (off < n);
    return c->rc;
}

static int vtp_parse(const uint8_t *buf, size_t len, solver_mesh **out, proto_error *e)
{
    vtp_ctx c;
    memset(&c, 0, sizeof c);
    c.e = e;
    c.m = solver_mesh_new(0, 0);
    c.xp = XML_ParserCreate(NULL);
    int rc = 0;
    if (!c.m || !c.xp) {
        rc = nomem(e);
        goto fail;
    }
    XML_SetUserData(c.xp, &c);
    XML_SetElementHandler(c.xp, vtp_start_cb, vtp_end_cb);
    XML_SetCharacterDataHandler(c.xp, vtp_text_cb);
    long xml = vtp_find_appended(&c, buf, len);
    if (xml < 0) {
        rc = (int)xml;
        goto fail;
    }
    if (c.have_app) { /* the XML around the AppendedData element, without it */
        const uint8_t *rest = c.app + c.app_len + 15;
        if ((rc = vtp_feed(&c, buf, (size_t)xml, false)) ||
            (rc = vtp_feed(&c, rest, len - (size_t)(rest - buf), true)))
            goto fail;
    } else if ((rc = vtp_feed(&c, buf, len, true))) {
        goto fail;
    }
    if (!c.seen_root) {
        rc = LINE_ERR(e, PROTO_EFORMAT, 1, "no VTKFile element");
        goto fail;
    }
    XML_ParserFree(c.xp);
    vtp_piece_reset(&c);
    free(c.text.b);
    *out = c.m;
    return 0;
fail:
    if (c.xp)
        XML_ParserFree(c.xp);
    vtp_piece_reset(&c);
    free(c.text.b);
    solver_mesh_free(c.m);
    return rc;
}

/* ---- parse entry points ---- */

int cli_mesh_parse(const uint8_t *buf, size_t len, const char *format, solver_mesh **out,
                   proto_error *err)
{
    static const uint8_t empty[1];
    proto_error e = {-1, 0, ""};
    int rc;
    if (!buf && !len)
        buf = empty;
    if (!out || !buf || !format)
        rc = seterr(&e, PROTO_EINVAL, -1, 0, "bad arguments");
    else if (!strcasecmp(format, "obj"))
        rc = obj_parse(buf, len, out, &e);
    else if (!strcasecmp(format, "stl"))
        rc = stl_parse(buf, len, out, &e);
    else if (!strcasecmp(format, "ply"))
        rc = ply_parse(buf, len, out, &e);
    else if (!strcasecmp(format, "vtp"))
        rc = vtp_parse(buf, len, out, &e);
    else
        rc = seterr(&e, PROTO_EINVAL, -1, 0, "unknown mesh format \"%.20s\"", format);
    if (rc && err)
        *err = e;
    return rc;
}

/* The extension of path without the dot ("" when none). */
static const char *path_ext(const char *path)
{
    const char *slash = strrchr(path, '/');
    const char *dot = strrchr(path, '.');
    return dot && (!slash || dot > slash) ? dot + 1 : "";
}

static bool known_ext(const char *ext, bool writing)
{
    return !strcasecmp(ext, "obj") || !strcasecmp(ext, "stl") || !strcasecmp(ext, "ply") ||
           (!writing && !strcasecmp(ext, "vtp"));
}

static int read_all(const char *path, uint8_t **buf, size_t *len, proto_error *e)
{
    FILE *f = fopen(path, "rb");
    if (!f)
        return seterr(e, PROTO_EINVAL, -1, 0, "%s", strerror(errno));
    struct stat st;
    uint8_t *b = NULL;
    int rc = 0;
    if (fstat(fileno(f), &st) != 0 || !S_ISREG(st.st_mode)) {
        rc = seterr(e, PROTO_EINVAL, -1, 0, "not a regular file");
        goto done;
    }
    size_t n = (size_t)st.st_size;
    if (!(b = malloc(n + 1))) {
        rc = nomem(e);
        goto done;
    }
    if (n && fread(b, 1, n, f) != n) {
        rc = seterr(e, PROTO_EINVAL, -1, 0, "read error");
        free(b);
        goto done;
    }
    *buf = b;
    *len = n;
done:
    fclose(f);
    return rc;
}

int cli_mesh_read(const char *path, solver_mesh **out, proto_error *err)
{
    proto_error e = {-1, 0, ""};
    uint8_t *buf = NULL;
    size_t len = 0;
    int rc;
    const char *ext = path ? path_ext(path) : "";
    if (!path || !out)
        rc = seterr(&e, PROTO_EINVAL, -1, 0, "bad arguments");
    else if (!known_ext(ext, false))
        rc = seterr(&e, PROTO_EINVAL, -1, 0,
                    "unknown mesh extension \"%.20s\" (want .vtp .obj .stl .ply)", ext);
    else if ((rc = read_all(path, &buf, &len, &e)) == 0)
        rc = cli_mesh_parse(buf, len, ext, out, &e);
    free(buf);
    if (rc && err)
        *err = e;
    return rc;
}

int cli_load_mesh(const char *path, solver_mesh **out)
{
    proto_error e;
    int rc = cli_mesh_read(path, out, &e);
    if (rc == 0)
        return 0;
    if (e.line > 0)
        fprintf(stderr, "bonecap: %s: line %ld: %s\n", path, e.line, e.msg);
    else if (e.offset >= 0)
        fprintf(stderr, "bonecap: %s: byte %ld: %s\n", path, e.offset, e.msg);
    else
        fprintf(stderr, "bonecap: %s: %s\n", path, e.msg[0] ? e.msg : proto_strerror(rc));
    return -1;
}

/* ---- writers ---- */

static void put_u32le(bbuf *s, uint32_t u)
{
    uint8_t b[4] = {(uint8_t)u, (uint8_t)(u >> 8), (uint8_t)(u >> 16), (uint8_t)(u >> 24)};
    bbuf_put(s, b, 4);
}

static void put_f32le(bbuf *s, double d)
{
    float f = (float)d;
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    put_u32le(s, u);
}

static void put_f64le(bbuf *s, double d)
{
    uint64_t u;
    memcpy(&u, &d, sizeof u);
    put_u32le(s, (uint32_t)u);
    put_u32le(s, (uint32_t)(u >> 32));
}

static int mesh_check(const solver_mesh *m, bool stl)
{
    for (size_t i = 0; i < 3 * m->nv; i++)
        if (!isfinite(m->v[i]) || (stl && fabs(m->v[i]) > FLT_MAX))
            return PROTO_EINVAL;
    for (size_t i = 0; i < 3 * m->nt; i++)
        if (m->t[i] >= m->nv)
            return PROTO_EINVAL;
    if (stl && m->nt > UINT32_MAX)
        return PROTO_EINVAL;
    return 0;
}

static void stl_write(bbuf *s, const solver_mesh *m)
{
    char hdr[80];
    memset(hdr, ' ', sizeof hdr);
    memcpy(hdr, "bonecap binary STL", 18);
    bbuf_put(s, hdr, sizeof hdr);
    put_u32le(s, (uint32_t)m->nt);
    if (!bbuf_reserve(s, 50 * m->nt))
        return;
    for (size_t i = 0; i < m->nt; i++) {
        const double *a = m->v + 3 * m->t[3 * i], *b = m->v + 3 * m->t[3 * i + 1],
                     *c = m->v + 3 * m->t[3 * i + 2];
        double u[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        double w[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
        double n[3] = {u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2],
                       u[0] * w[1] - u[1] * w[0]};
        double l = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        for (int k = 0; k < 3; k++)
            put_f32le(s, l > 0 && isfinite(l) ? n[k] / l : 0.0);
        for (int k = 0; k < 3; k++)
            put_f32le(s, a[k]);
        for (int k = 0; k < 3; k++)
            put_f32le(s, b[k]);
        for (int k = 0; k < 3; k++)
            put_f32le(s, c[k]);
        bbuf_put(s, "\0\0", 2);
    }
}

static void obj_write(bbuf *s, const solver_mesh *m)
{
    bbuf_printf(s, "# bonecap mesh: %zu vertices, %zu triangles\n", m->nv, m->nt);
    for (size_t i = 0; i < m->nv; i++)
        bbuf_printf(s, "v %.17g %.17g %.17g\n", m->v[3 * i], m->v[3 * i + 1], m->v[3 * i + 2]);
    for (size_t i = 0; i < m->nt; i++)
        bbuf_printf(s, "f %lu %lu %lu\n", (unsigned long)m->t[3 * i] + 1,
                    (unsigned long)m->t[3 * i + 1] + 1, (unsigned long)m->t[3 * i + 2] + 1);
}

static void ply_write(bbuf *s, const solver_mesh *m)
{
    bbuf_printf(s,
                "ply\nformat binary_little_endian 1.0\ncomment bonecap mesh\n"
                "element vertex %zu\nproperty double x\nproperty double y\nproperty double z\n",
                m->nv);
    bbuf_printf(s, "element face %zu\nproperty list uchar uint vertex_indices\nend_header\n",
                m->nt);
    if (!bbuf_reserve(s, 24 * m->nv + 13 * m->nt))
        return;
    for (size_t i = 0; i < 3 * m->nv; i++)
        put_f64le(s, m->v[i]);
    for (size_t i = 0; i < m->nt; i++) {
        bbuf_put(s, "\3", 1);
        for (int k = 0; k < 3; k++)
            put_u32le(s, m->t[3 * i + k]);
    }
}

int cli_mesh_serialize(const solver_mesh *m, const char *format, uint8_t **out, size_t *len)
{
    if (!m || !format || !out || !len)
        return PROTO_EINVAL;
    bool stl = !strcasecmp(format, "stl");
    if (!stl && strcasecmp(format, "obj") && strcasecmp(format, "ply"))
        return PROTO_EINVAL;
    int rc = mesh_check(m, stl);
    if (rc)
        return rc;
    bbuf s = {0};
    if (stl)
        stl_write(&s, m);
    else if (!strcasecmp(format, "obj"))
        obj_write(&s, m);
    else
        ply_write(&s, m);
    if (s.nomem || !bbuf_reserve(&s, 0)) {
        free(s.b);
        return PROTO_ENOMEM;
    }
    *out = s.b;
    *len = s.n;
    return 0;
}

int cli_mesh_write(const char *path, const solver_mesh *m, proto_error *err)
{
    proto_error e = {-1, 0, ""};
    uint8_t *buf = NULL;
    size_t len = 0;
    char *tmp = NULL;
    int fd = -1, rc;
    const char *ext = path ? path_ext(path) : "";
    if (!path || !m || !known_ext(ext, true)) {
        rc = seterr(&e, PROTO_EINVAL, -1, 0,
                    "unknown mesh extension \"%.20s\" (want .obj .stl .ply)", ext);
        goto done;
    }
    if ((rc = cli_mesh_serialize(m, ext, &buf, &len))) {
        seterr(&e, rc, -1, 0,
               rc == PROTO_ENOMEM ? "out of memory" : "mesh has a bad index or coordinate");
        goto done;
    }
    size_t n = strlen(path) + 16;
    if (!(tmp = malloc(n))) {
        rc = nomem(&e);
        goto done;
    }
    snprintf(tmp, n, "%s.tmpXXXXXX", path);
    if ((fd = mkstemp(tmp)) < 0) {
        rc = seterr(&e, PROTO_EINVAL, -1, 0, "%s: %s", tmp, strerror(errno));
        goto done;
    }
    for (size_t off = 0; off < len;) {
        ssize_t w = write(fd, buf + off, len - off);
        if (w < 0 && errno == EINTR)
            continue;
        if (w <= 0) {
            rc = seterr(&e, PROTO_EINVAL, -1, 0, "write error: %s", strerror(errno));
            goto done;
        }
        off += (size_t)w;
    }
    (void)fchmod(fd, 0644);
    int c = close(fd);
    fd = -1;
    if (c != 0 || rename(tmp, path) != 0) {
        rc = seterr(&e, PROTO_EINVAL, -1, 0, "%s", strerror(errno));
        goto done;
    }
    free(tmp);
    tmp = NULL;
done:
    if (fd >= 0)
        close(fd);
    if (tmp) {
        unlink(tmp);
        free(tmp);
    }
    free(buf);
    if (rc && err)
        *err = e;
    return rc;
}
