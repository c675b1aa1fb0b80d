/* trc_read.c - OpenSim TRC (PathFileType 4, X/Y/Z) decoder.
 *
 * Layout: line 1 "PathFileType 4 (X/Y/Z) name", line 2 the names of the
 * header values on line 3 (DataRate, CameraRate, NumFrames, NumMarkers,
 * Units, OrigDataRate, OrigDataStartFrame, OrigNumFrames), line 4
 * "Frame# Time M1 _ _ M2 _ _ ...", line 5 "X1 Y1 Z1 ...", then data lines
 * "frame time x y z ..." after optional blank lines. Cells are tab
 * separated; an empty cell is a missing coordinate. Errors carry the line.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/trial.h"

typedef struct trc_cell {
    const char *s;
    size_t n;
} trc_cell;

typedef struct trc_rd {
    const char *p, *end;
    long line;       /* number of the line last returned */
    trc_cell *cells; /* cells of that line */
    size_t ncells, cap;
    proto_error *err;
} trc_rd;

#if defined(__GNUC__)
__attribute__((format(printf, 4, 5)))
#endif
static int
fail(const trc_rd *r, int code, long line, const char *fmt, ...)
{
    if (r->err) {
        va_list ap;
        va_start(ap, fmt);
        r->err->offset = -1;
        r->err->line = line;
        vsnprintf(r->err->msg, sizeof r->err->msg, fmt, ap);
        va_end(ap);
    }
    return code;
}

/* Splits the next line into tab-separated cells (CR and trailing blanks of
 * each cell dropped). Returns 1 with a line, 0 at end of input, < 0 on
 * allocation failure. */
static int next_line(trc_rd *r)
{
    if (r->p >= r->end)
        return 0;
    const char *s = r->p;
    const char *nl = memchr(s, '\n', (size_t)(r->end - s));
    const char *e = nl ? nl : r->end;
    r->p = nl ? nl + 1 : r->end;
    r->line++;
    r->ncells = 0;
    for (;;) {
        const char *tab = memchr(s, '\t', (size_t)(e - s));
        const char *ce = tab ? tab : e;
        if (r->ncells == r->cap) {
            size_t ncap = r->cap ? r->cap * 2 : 64;
            trc_cell *nc = realloc(r->cells, ncap * sizeof *nc);
            if (!nc)
                return fail(r, PROTO_ENOMEM, r->line, "out of memory");
            r->cells = nc;
            r->cap = ncap;
        }
        const char *cs = s;
        while (cs < ce && (*cs == ' ' || *cs == '\r'))
            cs++;
        const char *cend = ce;
        while (cend > cs && (cend[-1] == ' ' || cend[-1] == '\r'))
            cend--;
        r->cells[r->ncells].s = cs;
        r->cells[r->ncells].n = (size_t)(cend - cs);
        r->ncells++;
        if (!tab)
            break;
        s = tab + 1;
    }
    return 1;
}

/* True when cells [from, ncells) are all empty (trailing tabs). */
static bool line_blank_from(const trc_rd *r, size_t from)
{
    for (size_t i = from; i < r->ncells; i++)
        if (r->cells[i].n)
            return false;
    return true;
}

static bool line_blank(const trc_rd *r) { return line_blank_from(r, 0); }

static bool cell_is(const trc_cell *c, const char *s)
{
    return c->n == strlen(s) && !memcmp(c->s, s, c->n);
}

/* Parses a cell as a number; empty cells give NaN. Returns false when the
 * cell holds something else. */
static bool cell_num(const trc_cell *c, double *v)
{
    char tmp[64];
    if (c->n == 0) {
        *v = NAN;
        return true;
    }
    if (c->n >= sizeof tmp)
        return false;
    memcpy(tmp, c->s, c->n);
    tmp[c->n] = '\0';
    char *endp;
    *v = strtod(tmp, &endp);
    return endp != tmp && *endp == '\0';
}

typedef struct trc_hdr {
    double rate, camera_rate;
    long nframes, nmarkers, orig_start;
    char units[8];
} trc_hdr;

static int read_header(trc_rd *r, trc_hdr *h)
{
    int rc;
    if ((rc = next_line(r)) <= 0)
        return rc < 0 ? rc : fail(r, PROTO_ETRUNC, 1, "empty file");
    if (r->ncells < 2 || !cell_is(&r->cells[0], "PathFileType") || !cell_is(&r->cells[1], "4"))
        return fail(r, PROTO_EUNSUP, r->line, "not a PathFileType 4 TRC file");
    if ((rc = next_line(r)) <= 0)
        return rc < 0 ? rc : fail(r, PROTO_ETRUNC, 2, "header names line missing");
    size_t nnames = r->ncells;
    trc_cell names[16];
    if (nnames > 16)
        nnames = 16;
    memcpy(names, r->cells, nnames * sizeof names[0]);
    /* names[] points into the input buffer, so it survives next_line. */
    if ((rc = next_line(r)) <= 0)
        return rc < 0 ? rc : fail(r, PROTO_ETRUNC, 3, "header values line missing");
    memset(h, 0, sizeof *h);
    h->nframes = h->nmarkers = -1;
    h->orig_start = 1;
    strcpy(h->units, "mm");
    for (size_t i = 0; i < nnames && i < r->ncells; i++) {
        const trc_cell *c = &r->cells[i];
        double v;
        if (cell_is(&names[i], "Units")) {
            if (c->n == 0 || c->n >= sizeof h->units)
                return fail(r, PROTO_EFORMAT, r->line, "bad Units value");
            memcpy(h->units, c->s, c->n);
            h->units[c->n] = '\0';
            continue;
        }
        if (!names[i].n || c->n == 0)
            continue;
        if (!cell_num(c, &v) || !isfinite(v) || v < 0 || v > 1e9)
            return fail(r, PROTO_EFORMAT, r->line, "header value %zu (%.*s) is not a number", i + 1,
                        (int)names[i].n, names[i].s);
        if (cell_is(&names[i], "DataRate"))
            h->rate = v;
        else if (cell_is(&names[i], "CameraRate"))
            h->camera_rate = v;
        else if (cell_is(&names[i], "NumFrames"))
            h->nframes = (long)v;
        else if (cell_is(&names[i], "NumMarkers"))
            h->nmarkers = (long)v;
        else if (cell_is(&names[i], "OrigDataStartFrame"))
            h->orig_start = (long)v;
    }
    if (!(h->rate > 0))
        return fail(r, PROTO_EFORMAT, 3, "DataRate missing or not positive");
    return 0;
}

static char *cell_dup(const trc_cell *c)
{
    char *s = malloc(c->n + 1);
    if (s) {
        memcpy(s, c->s, c->n);
        s[c->n] = '\0';
    }
    return s;
}

static int read_markers(trc_rd *r, const trc_hdr *h, proto_trial *t)
{
    int rc;
    if ((rc = next_line(r)) <= 0)
        return rc < 0 ? rc : fail(r, PROTO_ETRUNC, r->line + 1, "marker names line missing");
    if (r->ncells < 2 || !cell_is(&r->cells[0], "Frame#"))
        return fail(r, PROTO_EFORMAT, r->line, "marker line does not start with Frame#");
    /* Each name sits at column 2 + 3k, followed by two empty cells. */
    size_t n = 0;
    for (size_t i = 2; i < r->ncells; i += 3)
        if (r->cells[i].n)
            n = (i - 2) / 3 + 1;
    if (h->nmarkers >= 0 && (size_t)h->nmarkers != n)
        return fail(r, PROTO_EFORMAT, r->line, "%zu marker names but NumMarkers is %ld", n,
                    h->nmarkers);
    t->npoints = n;
    t->labels = calloc(n ? n : 1, sizeof(char *));
    t->names = calloc(n ? n : 1, sizeof(char *));
    t->subjects = calloc(n ? n : 1, sizeof(char *));
    t->descriptions = calloc(n ? n : 1, sizeof(char *));
    t->kinds = calloc(n ? n : 1, sizeof *t->kinds);
    if (!t->labels || !t->names || !t->subjects || !t->descriptions || !t->kinds)
        return fail(r, PROTO_ENOMEM, r->line, "out of memory");
    for (size_t k = 0; k < n; k++) {
        const trc_cell *c = &r->cells[2 + 3 * k];
        if (c->n == 0)
            return fail(r, PROTO_EFORMAT, r->line, "marker %zu has no name", k + 1);
        t->labels[k] = cell_dup(c);
        t->names[k] = cell_dup(c);
        t->subjects[k] = strdup("");
        t->descriptions[k] = strdup("");
        if (!t->labels[k] || !t->names[k] || !t->subjects[k] || !t->descriptions[k])
            return fail(r, PROTO_ENOMEM, r->line, "out of memory");
    }
    /* Line 5 names the coordinate columns (X1 Y1 Z1 ...); nothing to keep. */
    if ((rc = next_line(r)) <= 0)
        return rc < 0 ? rc : fail(r, PROTO_ETRUNC, r->line + 1, "coordinate names line missing");
    return 0;
}

static int grow_frames(trc_rd *r, proto_trial *t, size_t *cap)
{
    if (t->nframes < *cap)
        return 0;
    size_t ncap = *cap ? *cap * 2 : 256;
    size_t per = t->npoints ? t->npoints : 1;
    if (ncap > SIZE_MAX / (3 * sizeof(float)) / per)
        return fail(r, PROTO_ENOMEM, r->line, "too many frames");
    float *nx = realloc(t->xyz, ncap * per * 3 * sizeof *nx);
    if (!nx)
        return fail(r, PROTO_ENOMEM, r->line, "out of memory");
    t->xyz = nx;
    float *nr = realloc(t->residual, ncap * per * sizeof *nr);
    if (!nr)
        return fail(r, PROTO_ENOMEM, r->line, "out of memory");
    t->residual = nr;
    *cap = ncap;
    return 0;
}

static int read_rows(trc_rd *r, proto_trial *t)
{
    size_t cap = 0;
    int rc;
    while ((rc = next_line(r)) > 0) {
        if (line_blank(r))
            continue;
        double frame, time;
        if (!cell_num(&r->cells[0], &frame) || !isfinite(frame) || fabs(frame) > 1e12)
            return fail(r, PROTO_EFORMAT, r->line, "frame number is not a number");
        if (r->ncells < 2 || !cell_num(&r->cells[1], &time))
            return fail(r, PROTO_EFORMAT, r->line, "time is not a number");
        if (r->ncells > 2 + 3 * t->npoints && !line_blank_from(r, 2 + 3 * t->npoints))
            return fail(r, PROTO_EFORMAT, r->line, "%zu cells, more than %zu markers need",
                        r->ncells, t->npoints);
        if ((rc = grow_frames(r, t, &cap)) < 0)
            return rc;
        if (t->nframes == 0)
            t->first_frame = (long)frame;
        float *dst = t->xyz + t->nframes * t->npoints * 3;
        float *res = t->residual + t->nframes * t->npoints;
        for (size_t k = 0; k < t->npoints; k++) {
            double c[3];
            bool missing = false;
            for (int j = 0; j < 3; j++) {
                size_t col = 2 + 3 * k + (size_t)j;
                c[j] = NAN;
                if (col < r->ncells && !cell_num(&r->cells[col], &c[j]))
                    return fail(r, PROTO_EFORMAT, r->line, "column %zu (%s %c) is not a number",
                                col + 1, t->labels[k], "XYZ"[j]);
                if (!isfinite(c[j]))
                    missing = true;
            }
            for (int j = 0; j < 3; j++)
                dst[3 * k + j] = missing ? NAN : (float)(c[j] * t->unit_to_mm);
            res[k] = missing ? -1.0f : 0.0f;
        }
        t->nframes++;
    }
    return rc;
}

int proto_trc_read(const uint8_t *buf, size_t len, proto_trial **out, proto_error *err)
{
    trc_rd r = {(const char *)buf, (const char *)buf + len, 0, NULL, 0, 0, err};
    proto_trial *t = NULL;
    trc_hdr h;
    int rc;
    if (!buf || !out) {
        rc = fail(&r, PROTO_EINVAL, 0, "no input buffer or output pointer");
        goto fail;
    }
    if ((rc = read_header(&r, &h)) < 0)
        goto fail;
    if (!(t = calloc(1, sizeof *t))) {
        rc = fail(&r, PROTO_ENOMEM, r.line, "out of memory");
        goto fail;
    }
    strcpy(t->format, "trc");
    t->rate = h.rate;
    t->first_frame = h.orig_start;
    t->point_scale = 1.0;
    t->is_float = true;
    snprintf(t->units, sizeof t->units, "%s", h.units);
    if (!strcmp(h.units, "mm"))
        t->unit_to_mm = 1.0;
    else if (!strcmp(h.units, "m"))
        t->unit_to_mm = 1000.0;
    else if (!strcmp(h.units, "cm"))
        t->unit_to_mm = 10.0;
    else {
        rc = fail(&r, PROTO_EUNSUP, 3, "unsupported Units '%s' (mm, cm or m)", h.units);
        goto fail;
    }
    if ((rc = read_markers(&r, &h, t)) < 0 || (rc = read_rows(&r, t)) < 0)
        goto fail;
    if (!t->xyz && !(t->xyz = malloc(sizeof *t->xyz))) {
        rc = fail(&r, PROTO_ENOMEM, r.line, "out of memory");
        goto fail;
    }
    free(r.cells);
    *out = t;
    return 0;
fail:
    free(r.cells);
    proto_trial_free(t);
    return rc;
}
