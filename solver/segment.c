/* segment.c - slice-by-slice bone and skin segmentation (see segment.h).
 *
 * DESIGN. The volume is copied once into slice-major planes (plane s holds
 * the W x H pixels of slice s along the slice axis) and smoothed there by a
 * 3x3 median, so every later step works on contiguous 2-D images whatever
 * the slice axis. A body pass then thresholds every plane at the volume's
 * Otsu level, keeps the largest 4-connected region, fills its holes and
 * records the plane's body median and the 1/3 and 2/3 quantiles of the body
 * intensities (from one histogram over the volume's range). Bones are then
 * tracked one after the other: the seed slice first, then outwards in both
 * directions, each slice's region found from the previous centroid and
 * checked against the previous region (it must overlap it and must not
 * balloon). Labels are kept as one byte per voxel in the planes and
 * scattered into the output volume at the end. */
#include "solver/segment.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define HIST_BINS 2048
#define SPARSE_WIN 3     /* half width of the 7x7 window */
#define SPARSE_MIN 16    /* candidates needed among the 48 neighbours */
#define RAYS 72          /* shell rays per slice */
#define RAY_MAX_MM 60.0  /* a shell wider than this radius is not searched */
#define RING_DEPTH 0.70  /* a ring's minimum must be below this fraction of the muscle level */
#define RAYS_VALID 0.60  /* fraction of rays that must find the ring (tracking) */
#define RAYS_AUTO 0.75   /* fraction AUTO asks for at the seed before choosing SHELL */
#define SEED_NEAR_MM 3.0 /* a seed farther than this from every candidate is not on one */
#define MIN_AREA_PX 4    /* smaller regions have vanished */
#define OVERLAP_MIN 0.30 /* of the smaller of two consecutive regions */
#define GROWTH_MAX 2.5   /* a region larger than this times the previous one leaked */
#define MIN_BODY_PX 16   /* a body region smaller than this is noise */
#define CLIP_MM 2.0      /* a section reaches at most this (or one slice spacing) past the last */
#define OPEN_MM 2.0      /* strands thinner than twice this are cut from a section */
#define OPEN_FRAC 0.3    /* ... and never more than this fraction of its equivalent radius */
#define CLOSE_MM 2.0     /* gaps and notches narrower than twice this are closed */
#define LEAK_GROWTH 1.6  /* a section this much larger than the last is checked for a leak */

typedef struct seg_ctx {
    size_t W, H, ns, wh;    /* plane size, number of slices, W * H */
    size_t su, sv, ss;      /* volume strides along the plane's u, v and the slice axis */
    double du, dv;          /* pixel size along u and v, mm */
    double ds;              /* slice spacing, mm */
    const float *raw;       /* the input voxels (borrowed) */
    float *sm;              /* smoothed planes, ns * wh */
    uint8_t *body;          /* body mask planes (holes filled) */
    uint8_t *lab;           /* label planes */
    float *med, *q13, *q23; /* per slice: body median and quantiles */
    /* per-slice workspace */
    uint8_t *m0, *m1, *m2, *prev, *cur, *start;
    int32_t *integ; /* (W + 1) * (H + 1) */
    size_t *queue;  /* wh */
    int32_t *cc;    /* wh component labels */
    size_t *ccsize; /* wh / 2 + 2 */
    float *tmp;     /* wh */
    /* morphology workspace */
    uint8_t *m3, *m4;
    float *d2;       /* wh squared distances */
    double *lf, *lz; /* one line: max(W, H, ns) + 1 */
    size_t *lv;      /* one line: max(W, H, ns) */
} seg_ctx;

static void err_msg(solver_error *err, const char *fmt, ...)
{
    if (!err || err->msg[0])
        return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof err->msg, fmt, ap);
    va_end(ap);
}

void solver_seg_opts_init(solver_seg_opts *o)
{
    memset(o, 0, sizeof *o);
    o->slice_axis = 2;
}

const char *solver_seg_method_name(solver_seg_method m)
{
    switch (m) {
    case SOLVER_SEG_AUTO: return "auto";
    case SOLVER_SEG_SHELL: return "shell";
    case SOLVER_SEG_THRESHOLD: return "threshold";
    default: return "?";
    }
}

/* ---- smoothing ---- */

static inline void sort3(float *a, float *b, float *c)
{
    float t;
    if (*a > *b) {
        t = *a;
        *a = *b;
        *b = t;
    }
    if (*b > *c) {
        t = *b;
        *b = *c;
        *c = t;
    }
    if (*a > *b) {
        t = *a;
        *a = *b;
        *b = t;
    }
}

static inline float med3(float a, float b, float c)
{
    sort3(&a, &b, &c);
    return b;
}

/* 3x3 median of src into dst (W x H), the border replicated. With every
 * column of three sorted, the median of the nine is the median of (the
 * largest of the three minima, the median of the medians, the smallest of
 * the maxima). */
static void median3x3(const float *src, float *dst, size_t W, size_t H)
{
    for (size_t y = 0; y < H; y++) {
        const float *r0 = src + (y ? y - 1 : 0) * W;
        const float *r1 = src + y * W;
        const float *r2 = src + (y + 1 < H ? y + 1 : y) * W;
        float lo[3], mi[3], hi[3];
        for (size_t x = 0; x < W; x++) {
            if (x == 0) {
                for (int c = 0; c < 3; c++) {
                    size_t xx = c == 0 ? 0 : (size_t)(c - 1) < W ? (size_t)(c - 1) : W - 1;
                    float a = r0[xx], b = r1[xx], d = r2[xx];
                    sort3(&a, &b, &d);
                    lo[c] = a;
                    mi[c] = b;
                    hi[c] = d;
                }
            } else {
                size_t xx = x + 1 < W ? x + 1 : W - 1;
                float a = r0[xx], b = r1[xx], d = r2[xx];
                sort3(&a, &b, &d);
                lo[0] = lo[1];
                mi[0] = mi[1];
                hi[0] = hi[1];
                lo[1] = lo[2];
                mi[1] = mi[2];
                hi[1] = hi[2];
                lo[2] = a;
                mi[2] = b;
                hi[2] = d;
            }
            float l = fmaxf(lo[0], fmaxf(lo[1], lo[2]));
            float h = fminf(hi[0], fminf(hi[1], hi[2]));
            dst[y * W + x] = med3(l, med3(mi[0], mi[1], mi[2]), h);
        }
    }
}

/* ---- masks and regions ---- */

/* Floods the 4-connected region of mask value `want` containing start into
 * out (set to 1). Returns the pixels reached. */
static size_t flood(const uint8_t *mask, uint8_t want, size_t W, size_t H, size_t start,
                    uint8_t *out, size_t *queue)
{
    if (mask[start] != want || out[start])
        return 0;
    size_t head = 0, tail = 0, n = 0;
    queue[tail++] = start;
    out[start] = 1;
    while (head < tail) {
        size_t p = queue[head++], x = p % W, y = p / W;
        n++;
        size_t nb[4];
        int k = 0;
        if (x > 0)
            nb[k++] = p - 1;
        if (x + 1 < W)
            nb[k++] = p + 1;
        if (y > 0)
            nb[k++] = p - W;
        if (y + 1 < H)
            nb[k++] = p + W;
        for (int i = 0; i < k; i++)
            if (mask[nb[i]] == want && !out[nb[i]]) {
                out[nb[i]] = 1;
                queue[tail++] = nb[i];
            }
    }
    return n;
}

/* Sets every pixel of mask not 4-connected to the plane's border through
 * background (a hole) to 1. tmp is wh bytes. */
static void fill_holes(uint8_t *mask, size_t W, size_t H, uint8_t *tmp, size_t *queue)
{
    memset(tmp, 0, W * H);
    for (size_t x = 0; x < W; x++) {
        flood(mask, 0, W, H, x, tmp, queue);
        flood(mask, 0, W, H, (H - 1) * W + x, tmp, queue);
    }
    for (size_t y = 0; y < H; y++) {
        flood(mask, 0, W, H, y * W, tmp, queue);
        flood(mask, 0, W, H, y * W + W - 1, tmp, queue);
    }
    for (size_t p = 0; p < W * H; p++)
        if (!tmp[p])
            mask[p] = 1;
}

/* Labels the 4-connected regions of mask in c->cc (1..n, 0 outside) and
 * stores in c->ccsize[i] each region's size, or, with ref, how many of its
 * pixels are set in ref. Returns n. */
static size_t label_regions(seg_ctx *c, const uint8_t *mask, const uint8_t *ref)
{
    size_t W = c->W, H = c->H, wh = c->wh, n = 0;
    memset(c->cc, 0, wh * sizeof *c->cc);
    for (size_t p = 0; p < wh; p++) {
        if (!mask[p] || c->cc[p])
            continue;
        n++;
        size_t head = 0, tail = 0, count = 0;
        c->queue[tail++] = p;
        c->cc[p] = (int32_t)n;
        while (head < tail) {
            size_t q = c->queue[head++], x = q % W, y = q / W;
            count += ref ? ref[q] != 0 : 1;
            size_t nb[4];
            int k = 0;
            if (x > 0)
                nb[k++] = q - 1;
            if (x + 1 < W)
                nb[k++] = q + 1;
            if (y > 0)
                nb[k++] = q - W;
            if (y + 1 < H)
                nb[k++] = q + W;
            for (int i = 0; i < k; i++)
                if (mask[nb[i]] && !c->cc[nb[i]]) {
                    c->cc[nb[i]] = (int32_t)n;
                    c->queue[tail++] = nb[i];
                }
        }
        c->ccsize[n] = count;
    }
    return n;
}

/* Keeps the 4-connected regions of mask at least 1/256 the size of the
 * largest (and at least MIN_BODY_PX): a limb cut by dark bone into two parts
 * keeps both, noise specks go. Returns the pixels kept. */
static size_t keep_large(seg_ctx *c, uint8_t *mask)
{
    size_t wh = c->wh, n = label_regions(c, mask, NULL);
    size_t big = 0, kept = 0;
    for (size_t i = 1; i <= n; i++)
        if (c->ccsize[i] > big)
            big = c->ccsize[i];
    size_t min = big / 256 > MIN_BODY_PX ? big / 256 : MIN_BODY_PX;
    for (size_t p = 0; p < wh; p++) {
        mask[p] = c->cc[p] && c->ccsize[c->cc[p]] >= min;
        kept += mask[p];
    }
    return kept;
}

/* Fills mask between its outermost pixels along every row AND along every
 * column: closes holes, also those a limb cut by the field of view leaves
 * open at the border, and shallow concavities. tmp is wh bytes. */
static void fill_spans(uint8_t *mask, size_t W, size_t H, uint8_t *tmp)
{
    memset(tmp, 0, W * H);
    for (size_t y = 0; y < H; y++) {
        size_t a = W, b = 0;
        for (size_t x = 0; x < W; x++)
            if (mask[y * W + x]) {
                if (a == W)
                    a = x;
                b = x;
            }
        for (size_t x = a; x < W && x <= b; x++)
            tmp[y * W + x] = 1;
    }
    for (size_t x = 0; x < W; x++) {
        size_t a = H, b = 0;
        for (size_t y = 0; y < H; y++)
            if (mask[y * W + x]) {
                if (a == H)
                    a = y;
                b = y;
            }
        for (size_t y = 0; y < H; y++)
            mask[y * W + x] = tmp[y * W + x] && a < H && y >= a && y <= b;
    }
}

/* The pixels between the outermost pixels of mask along their row OR along
 * their column into out: a dark bone a limb's cut by the field of view
 * leaves open at the border lies in it (the body mask, which asks for both,
 * loses it), the background beyond the skin does not. */
static void span_hull(const uint8_t *mask, size_t W, size_t H, uint8_t *out)
{
    memset(out, 0, W * H);
    for (size_t y = 0; y < H; y++) {
        size_t a = W, b = 0;
        for (size_t x = 0; x < W; x++)
            if (mask[y * W + x]) {
                a = a == W ? x : a;
                b = x;
            }
        for (size_t x = a; x < W && x <= b; x++)
            out[y * W + x] = 1;
    }
    for (size_t x = 0; x < W; x++) {
        size_t a = H, b = 0;
        for (size_t y = 0; y < H; y++)
            if (mask[y * W + x]) {
                a = a == H ? y : a;
                b = y;
            }
        for (size_t y = a; y < H && y <= b; y++)
            out[y * W + x] = 1;
    }
}

/* ---- morphology: exact Euclidean distances in mm ----
 *
 * Erosion, dilation, opening and closing by a disc (a ball in 3-D) of
 * radius r mm are thresholds of the squared Euclidean distance transform,
 * computed exactly and separably (one lower envelope of parabolas per line,
 * each axis with its own pixel size, so anisotropic voxels give round
 * structuring elements). Only a window around the mask is transformed; a
 * feature outside the window does not exist, so a mask cut by the window
 * (the field of view) is not eroded at the cut. */

#define DT_BIG 1e20

/* Squared distance transform of one line of n samples at stride st of d
 * (in: 0 at a feature, DT_BIG elsewhere; out: squared mm to the nearest
 * feature along the lines done so far), sample spacing h mm. f, z (n + 1)
 * and v (n) are workspace. */
static void edt_line(float *d, size_t n, size_t st, double h, double *f, double *z, size_t *v)
{
    for (size_t q = 0; q < n; q++)
        f[q] = d[q * st];
    size_t k = 0;
    v[0] = 0;
    z[0] = -INFINITY;
    z[1] = INFINITY;
    for (size_t q = 1; q < n; q++) {
        double xq = (double)q * h, s;
        for (;;) {
            double xr = (double)v[k] * h;
            s = ((f[q] + xq * xq) - (f[v[k]] + xr * xr)) / (2 * (xq - xr));
            if (s > z[k] || k == 0)
                break;
            k--;
        }
        k++;
        v[k] = q;
        z[k] = s;
        z[k + 1] = INFINITY;
    }
    k = 0;
    for (size_t q = 0; q < n; q++) {
        double xq = (double)q * h;
        while (z[k + 1] < xq)
            k++;
        double e = xq - (double)v[k] * h;
        d[q * st] = (float)(e * e + f[v[k]]);
    }
}

/* A window of the plane, [x0, x1) x [y0, y1); empty when x0 >= x1. */
typedef struct win2 {
    size_t x0, x1, y0, y1;
} win2;

/* The bounding box of m grown by r_mm (plus two pixels), clipped to the plane. */
static win2 mask_window(const seg_ctx *c, const uint8_t *m, double r_mm)
{
    win2 w = {c->W, 0, c->H, 0};
    for (size_t y = 0; y < c->H; y++)
        for (size_t x = 0; x < c->W; x++)
            if (m[y * c->W + x]) {
                w.x0 = x < w.x0 ? x : w.x0;
                w.x1 = x + 1 > w.x1 ? x + 1 : w.x1;
                w.y0 = y < w.y0 ? y : w.y0;
                w.y1 = y + 1 > w.y1 ? y + 1 : w.y1;
            }
    if (w.x0 >= w.x1)
        return w;
    size_t mu = (size_t)ceil(r_mm / c->du) + 2, mv = (size_t)ceil(r_mm / c->dv) + 2;
    w.x0 = w.x0 > mu ? w.x0 - mu : 0;
    w.y0 = w.y0 > mv ? w.y0 - mv : 0;
    w.x1 = w.x1 + mu < c->W ? w.x1 + mu : c->W;
    w.y1 = w.y1 + mv < c->H ? w.y1 + mv : c->H;
    return w;
}

/* c->d2 over window w: squared mm from each pixel to the nearest pixel of
 * the window where (m != 0) == want. */
static void dist2(seg_ctx *c, const uint8_t *m, int want, win2 w)
{
    size_t W = c->W;
    for (size_t y = w.y0; y < w.y1; y++)
        for (size_t x = w.x0; x < w.x1; x++)
            c->d2[y * W + x] = ((m[y * W + x] != 0) == want) ? 0.0f : (float)DT_BIG;
    for (size_t y = w.y0; y < w.y1; y++)
        edt_line(c->d2 + y * W + w.x0, w.x1 - w.x0, 1, c->du, c->lf, c->lz, c->lv);
    for (size_t x = w.x0; x < w.x1; x++)
        edt_line(c->d2 + w.y0 * W + x, w.y1 - w.y0, W, c->dv, c->lf, c->lz, c->lv);
}

/* Erodes (dilates) m by a disc of r mm inside window w. */
static void erode2(seg_ctx *c, uint8_t *m, double r, win2 w)
{
    if (w.x0 >= w.x1)
        return;
    dist2(c, m, 0, w);
    float r2 = (float)(r * r * (1 + 1e-6));
    for (size_t y = w.y0; y < w.y1; y++)
        for (size_t x = w.x0; x < w.x1; x++)
            m[y * c->W + x] = m[y * c->W + x] && c->d2[y * c->W + x] > r2;
}

static void dilate2(seg_ctx *c, uint8_t *m, double r, win2 w)
{
    if (w.x0 >= w.x1)
        return;
    dist2(c, m, 1, w);
    float r2 = (float)(r * r * (1 + 1e-6));
    for (size_t y = w.y0; y < w.y1; y++)
        for (size_t x = w.x0; x < w.x1; x++)
            m[y * c->W + x] = c->d2[y * c->W + x] <= r2;
}

static size_t mask_count(const uint8_t *m, size_t n)
{
    size_t k = 0;
    for (size_t p = 0; p < n; p++)
        k += m[p] != 0;
    return k;
}

static void centroid(const seg_ctx *c, const uint8_t *m, double uv[2])
{
    double su = 0, sv = 0;
    size_t n = 0;
    for (size_t p = 0; p < c->wh; p++)
        if (m[p]) {
            su += (double)(p % c->W);
            sv += (double)(p / c->W);
            n++;
        }
    if (n) {
        uv[0] = su / (double)n;
        uv[1] = sv / (double)n;
    }
}

/* ---- volume statistics ---- */

typedef struct hist_range {
    float lo, hi;
} hist_range;

static size_t hist_bin(hist_range r, float v)
{
    if (!(v > r.lo))
        return 0;
    double t = (double)(v - r.lo) / (double)(r.hi - r.lo) * HIST_BINS;
    return t >= HIST_BINS ? HIST_BINS - 1 : (size_t)t;
}

static float bin_value(hist_range r, double b)
{
    return (float)(r.lo + (r.hi - r.lo) * b / HIST_BINS);
}

/* The value below which a fraction f of the histogram's samples lie. */
static float hist_quantile(const size_t *h, size_t total, hist_range r, double f)
{
    double want = f * (double)total, acc = 0;
    for (size_t b = 0; b < HIST_BINS; b++) {
        if (acc + (double)h[b] >= want && h[b]) {
            double frac = (want - acc) / (double)h[b];
            return bin_value(r, (double)b + frac);
        }
        acc += (double)h[b];
    }
    return r.hi;
}

/* Otsu's threshold: the level that maximises the between-class variance. */
static float otsu(const size_t *h, hist_range r)
{
    double total = 0, sum = 0;
    for (size_t b = 0; b < HIST_BINS; b++) {
        total += (double)h[b];
        sum += (double)b * (double)h[b];
    }
    double w0 = 0, s0 = 0, best = -1;
    size_t tb = 0;
    for (size_t b = 0; b < HIST_BINS; b++) {
        w0 += (double)h[b];
        s0 += (double)b * (double)h[b];
        double w1 = total - w0;
        if (w0 <= 0 || w1 <= 0)
            continue;
        double m0 = s0 / w0, m1 = (sum - s0) / w1;
        double v = w0 * w1 * (m0 - m1) * (m0 - m1);
        if (v > best) {
            best = v;
            tb = b;
        }
    }
    return bin_value(r, (double)tb + 1);
}

/* The triangle threshold for a histogram with one dominant peak and a long
 * tail to the right (an MRI's dark background): the bin farthest below the
 * line from the peak to the 99th percentile. r.hi when the peak is at or
 * beyond that percentile. */
static float triangle(const size_t *h, hist_range r)
{
    size_t bp = 0, be = 0, total = 0, acc = 0;
    for (size_t b = 0; b < HIST_BINS; b++) {
        if (h[b] > h[bp])
            bp = b;
        total += h[b];
    }
    /* the tail ends at the 99th percentile: a few very bright voxels (vessels,
     * capsules, artefacts) must not flatten the line */
    for (be = 0; be < HIST_BINS; be++) {
        acc += h[be];
        if ((double)acc >= 0.99 * (double)total)
            break;
    }
    if (be <= bp + 1)
        return r.hi;
    double best = -1, hp = (double)h[bp];
    size_t tb = bp + 1;
    for (size_t b = bp + 1; b < be; b++) {
        double line = hp * (double)(be - b) / (double)(be - bp);
        double gap = line - (double)h[b];
        if (gap > best) {
            best = gap;
            tb = b;
        }
    }
    return bin_value(r, (double)tb + 1);
}

/* ---- context ---- */

static void ctx_fini(seg_ctx *c)
{
    free(c->sm);
    free(c->body);
    free(c->lab);
    free(c->med);
    free(c->q13);
    free(c->q23);
    free(c->m0);
    free(c->m1);
    free(c->m2);
    free(c->prev);
    free(c->cur);
    free(c->start);
    free(c->integ);
    free(c->queue);
    free(c->cc);
    free(c->ccsize);
    free(c->tmp);
    free(c->m3);
    free(c->m4);
    free(c->d2);
    free(c->lf);
    free(c->lz);
    free(c->lv);
}

static int ctx_init(seg_ctx *c, const solver_volume *img, int axis)
{
    memset(c, 0, sizeof *c);
    size_t n[3] = {img->nx, img->ny, img->nz};
    size_t st[3] = {1, img->nx, img->nx * img->ny};
    int a_u = axis == 0 ? 1 : 0, a_v = axis == 2 ? 1 : 2;
    c->W = n[a_u];
    c->H = n[a_v];
    c->ns = n[axis];
    c->wh = c->W * c->H;
    c->su = st[a_u];
    c->sv = st[a_v];
    c->ss = st[axis];
    c->du = img->spacing[a_u] > 0 ? img->spacing[a_u] : 1;
    c->dv = img->spacing[a_v] > 0 ? img->spacing[a_v] : 1;
    c->ds = img->spacing[axis] > 0 ? img->spacing[axis] : 1;
    c->raw = img->data;
    size_t nv = c->wh * c->ns;
    c->sm = malloc(nv * sizeof *c->sm);
    c->body = calloc(nv, 1);
    c->lab = calloc(nv, 1);
    c->med = calloc(c->ns, sizeof *c->med);
    c->q13 = calloc(c->ns, sizeof *c->q13);
    c->q23 = calloc(c->ns, sizeof *c->q23);
    c->m0 = malloc(c->wh);
    c->m1 = malloc(c->wh);
    c->m2 = malloc(c->wh);
    c->prev = malloc(c->wh);
    c->cur = malloc(c->wh);
    c->start = malloc(c->wh);
    c->integ = malloc((c->W + 1) * (c->H + 1) * sizeof *c->integ);
    c->queue = malloc(c->wh * sizeof *c->queue);
    c->cc = malloc(c->wh * sizeof *c->cc);
    c->ccsize = malloc((c->wh / 2 + 2) * sizeof *c->ccsize);
    c->tmp = malloc(c->wh * sizeof *c->tmp);
    size_t nl = c->W > c->H ? c->W : c->H;
    nl = (nl > c->ns ? nl : c->ns) + 1;
    c->m3 = malloc(c->wh);
    c->m4 = malloc(c->wh);
    c->d2 = malloc(c->wh * sizeof *c->d2);
    c->lf = malloc(nl * sizeof *c->lf);
    c->lz = malloc(nl * sizeof *c->lz);
    c->lv = malloc(nl * sizeof *c->lv);
    if (!c->m3 || !c->m4 || !c->d2 || !c->lf || !c->lz || !c->lv) {
        ctx_fini(c);
        return SOLVER_ENOMEM;
    }
    if (!c->sm || !c->body || !c->lab || !c->med || !c->q13 || !c->q23 || !c->m0 || !c->m1 ||
        !c->m2 || !c->prev || !c->cur || !c->start || !c->integ || !c->queue || !c->cc ||
        !c->ccsize || !c->tmp) {
        ctx_fini(c);
        return SOLVER_ENOMEM;
    }
    return SOLVER_OK;
}

/* Gathers every slice into its plane, median-smoothed; non-finite samples
 * count as 0. Returns the smoothed range. */
static hist_range smooth_all(seg_ctx *c, const float *data)
{
    hist_range r = {INFINITY, -INFINITY};
    for (size_t s = 0; s < c->ns; s++) {
        for (size_t v = 0; v < c->H; v++)
            for (size_t u = 0; u < c->W; u++) {
                float x = data[s * c->ss + v * c->sv + u * c->su];
                c->tmp[v * c->W + u] = isfinite(x) ? x : 0.0f;
            }
        float *pl = c->sm + s * c->wh;
        median3x3(c->tmp, pl, c->W, c->H);
        for (size_t p = 0; p < c->wh; p++) {
            r.lo = fminf(r.lo, pl[p]);
            r.hi = fmaxf(r.hi, pl[p]);
        }
    }
    if (!(r.hi > r.lo))
        r.hi = r.lo + 1;
    return r;
}

/* The body pass: per slice the body mask and its intensity statistics. */
static void body_pass(seg_ctx *c, hist_range r, size_t *hist)
{
    memset(hist, 0, HIST_BINS * sizeof *hist);
    size_t nv = c->wh * c->ns;
    for (size_t p = 0; p < nv; p++)
        hist[hist_bin(r, c->sm[p])]++;
    /* Otsu splits the body from the background when the background is a
     * class of its own; a noisy background that is the histogram's dominant
     * peak with the tissue as its long tail is split better by the triangle
     * rule. The lower of the two keeps dark tissue in the body. */
    float t = fminf(otsu(hist, r), triangle(hist, r));
    for (size_t s = 0; s < c->ns; s++) {
        const float *pl = c->sm + s * c->wh;
        uint8_t *b = c->body + s * c->wh;
        for (size_t p = 0; p < c->wh; p++)
            b[p] = pl[p] > t;
        if (keep_large(c, b) < MIN_BODY_PX)
            memset(b, 0, c->wh);
        else
            fill_spans(b, c->W, c->H, c->m0);
        memset(hist, 0, HIST_BINS * sizeof *hist);
        size_t n = 0;
        for (size_t p = 0; p < c->wh; p++)
            if (b[p]) {
                hist[hist_bin(r, pl[p])]++;
                n++;
            }
        if (n == 0) {
            for (size_t p = 0; p < c->wh; p++)
                hist[hist_bin(r, pl[p])]++;
            n = c->wh;
        }
        c->med[s] = hist_quantile(hist, n, r, 0.5);
        c->q13[s] = hist_quantile(hist, n, r, 1.0 / 3.0);
        c->q23[s] = hist_quantile(hist, n, r, 2.0 / 3.0);
    }
}

/* ---- THRESHOLD ---- */

static float raw_at(const seg_ctx *c, size_t s, size_t x, size_t y);

/* Dark marrow: the thin bright lines around it (cartilage, the signal of
 * the periosteum) are a barrier the 3x3 median blurs into gaps. A pixel of
 * the unsmoothed slice above level, or 4-adjacent to one, is no candidate:
 * a line up to two pixels thin and broken by gaps of up to two pixels still
 * separates the marrow from the dark fat beyond it. */
static void cut_barrier(seg_ctx *c, size_t s, float level, uint8_t *cand)
{
    size_t W = c->W, H = c->H;
    for (size_t y = 0; y < H; y++)
        for (size_t x = 0; x < W; x++) {
            size_t p = y * W + x;
            if (!cand[p])
                continue;
            int hit = raw_at(c, s, x, y) > level;
            hit = hit || (x > 0 && raw_at(c, s, x - 1, y) > level);
            hit = hit || (x + 1 < W && raw_at(c, s, x + 1, y) > level);
            hit = hit || (y > 0 && raw_at(c, s, x, y - 1) > level);
            hit = hit || (y + 1 < H && raw_at(c, s, x, y + 1) > level);
            if (hit)
                cand[p] = 2;
        }
    for (size_t p = 0; p < c->wh; p++)
        cand[p] = cand[p] == 1;
}

/* The candidate region nearest seed (pixel coordinates) in slice s of bone
 * `label`, holes filled, into out; *dist_mm is the seed's distance to it. Returns its area
 * (0 when there is no candidate left). */
static size_t threshold_region(seg_ctx *c, size_t s, const double seed[2], int dark, float ref,
                               uint8_t label, uint8_t *out, double *dist_mm)
{
    size_t W = c->W, H = c->H, wh = c->wh;
    const float *pl = c->sm + s * wh;
    const uint8_t *b = c->body + s * wh;
    int has_body = mask_count(b, wh) > 0;
    /* the top (bottom) third, but never nearer the body's median than half
     * way to the bone's own level: where muscle fills more than two thirds
     * of the body its brighter half must not become candidates */
    float half = 0.5f * (c->med[s] + ref);
    float t = dark ? fminf(c->q13[s], half) : fmaxf(c->q23[s], half);
    uint8_t *cand = c->m1;
    const uint8_t *taken = c->lab + s * wh; /* other bones are barriers, an earlier seed
                                                of the same bone is not */
    /* dark bone: within the body's row or column spans (c->m2 is free until
     * the sparse test below) */
    const uint8_t *inb = b;
    if (dark && has_body) {
        span_hull(b, W, H, c->m2);
        inb = c->m2;
    }
    for (size_t p = 0; p < wh; p++) {
        int in = (!has_body || inb[p]) && (!taken[p] || taken[p] == label);
        cand[p] = in && (dark ? pl[p] <= t : pl[p] >= t);
    }
    if (dark)
        cut_barrier(c, s, half, cand);
    /* integral image: integ[(y + 1) * (W + 1) + x + 1] = candidates in [0..x] x [0..y] */
    int32_t *I = c->integ;
    size_t W1 = W + 1;
    memset(I, 0, W1 * sizeof *I);
    for (size_t y = 0; y < H; y++) {
        int32_t row = 0;
        I[(y + 1) * W1] = 0;
        for (size_t x = 0; x < W; x++) {
            row += cand[y * W + x];
            I[(y + 1) * W1 + x + 1] = I[y * W1 + x + 1] + row;
        }
    }
    uint8_t *keep = c->m2;
    double best = INFINITY;
    size_t bestp = 0;
    for (size_t y = 0; y < H; y++) {
        size_t y0 = y >= SPARSE_WIN ? y - SPARSE_WIN : 0;
        size_t y1 = y + SPARSE_WIN < H ? y + SPARSE_WIN + 1 : H;
        for (size_t x = 0; x < W; x++) {
            size_t p = y * W + x;
            keep[p] = 0;
            if (!cand[p])
                continue;
            size_t x0 = x >= SPARSE_WIN ? x - SPARSE_WIN : 0;
            size_t x1 = x + SPARSE_WIN < W ? x + SPARSE_WIN + 1 : W;
            int32_t n = I[y1 * W1 + x1] - I[y0 * W1 + x1] - I[y1 * W1 + x0] + I[y0 * W1 + x0];
            if (n - 1 < SPARSE_MIN)
                continue;
            keep[p] = 1;
            double eu = ((double)x - seed[0]) * c->du, ev = ((double)y - seed[1]) * c->dv;
            double d2 = eu * eu + ev * ev;
            if (d2 < best) {
                best = d2;
                bestp = p;
            }
        }
    }
    memset(out, 0, wh);
    if (!isfinite(best))
        return 0;
    flood(keep, 1, W, H, bestp, out, c->queue);
    fill_holes(out, W, H, c->m0, c->queue);
    *dist_mm = sqrt(best);
    return mask_count(out, wh);
}

/* ---- SHELL ---- */

/* Bilinear sample of the unsmoothed slice s at plane point (u, v): the 3x3
 * median would erase a cortex one pixel thin, the rays need it. */
static float raw_at(const seg_ctx *c, size_t s, size_t x, size_t y)
{
    float v = c->raw[s * c->ss + y * c->sv + x * c->su];
    return isfinite(v) ? v : 0.0f;
}

static float sample(const seg_ctx *c, size_t s, double u, double v)
{
    double fu = floor(u), fv = floor(v);
    size_t x = (size_t)fu, y = (size_t)fv;
    double a = u - fu, b = v - fv;
    size_t x1 = x + 1 < c->W ? x + 1 : x, y1 = y + 1 < c->H ? y + 1 : y;
    double v00 = raw_at(c, s, x, y), v10 = raw_at(c, s, x1, y);
    double v01 = raw_at(c, s, x, y1), v11 = raw_at(c, s, x1, y1);
    return (float)((v00 * (1 - a) + v10 * a) * (1 - b) + (v01 * (1 - a) + v11 * a) * b);
}

/* Walks one ray from o (pixels) along the mm direction (cu, cv). Returns the
 * contour radius in mm (where the intensity climbs from the ring's minimum
 * half-way back to the muscle level m), or -1 when the ray leaves the body,
 * the plane or RAY_MAX_MM without crossing a ring deep enough. */
static double ray_exit(const seg_ctx *c, size_t s, const double o[2], double cu, double cv, float m)
{

    const uint8_t *b = c->body + s * c->wh;
    double step = 0.25 * fmin(c->du, c->dv);
    int in_ring = 0;
    float lo = INFINITY, last = 0;
    for (double r = 0; r <= RAY_MAX_MM; r += step) {
        double u = o[0] + r * cu / c->du, v = o[1] + r * cv / c->dv;
        if (u < 0 || v < 0 || u > (double)(c->W - 1) || v > (double)(c->H - 1))
            return -1;
        size_t p = (size_t)lround(v) * c->W + (size_t)lround(u);
        if (!b[p] && r > 0)
            return -1;
        float x = sample(c, s, u, v);
        if (!in_ring) {
            if (x < m)
                in_ring = 1;
        }
        if (in_ring) {
            lo = fminf(lo, x);
            float exit = 0.5f * (lo + m);
            if (lo < RING_DEPTH * m && x > exit) {
                /* linear interpolation of the crossing between the samples */
                double t = x > last ? (double)(exit - last) / (double)(x - last) : 1;
                return r - step + t * step;
            }
        }
        last = x;
    }
    return -1;
}

/* The pixel nearest o with the brightest value within radius_mm, when o
 * itself is not brighter than the muscle level m (it must be in the core). */
static int core_origin(const seg_ctx *c, size_t s, double o[2], float m, double radius_mm)
{
    const float *pl = c->sm + s * c->wh;
    long x0 = lround(o[0]), y0 = lround(o[1]);
    if (x0 >= 0 && y0 >= 0 && (size_t)x0 < c->W && (size_t)y0 < c->H &&
        pl[(size_t)y0 * c->W + (size_t)x0] > m)
        return 0;
    long ru = (long)ceil(radius_mm / c->du), rv = (long)ceil(radius_mm / c->dv);
    float best = m;
    long bx = -1, by = -1;
    for (long y = y0 - rv; y <= y0 + rv; y++)
        for (long x = x0 - ru; x <= x0 + ru; x++) {
            if (x < 0 || y < 0 || (size_t)x >= c->W || (size_t)y >= c->H)
                continue;
            double eu = (double)(x - x0) * c->du, ev = (double)(y - y0) * c->dv;
            if (eu * eu + ev * ev > radius_mm * radius_mm)
                continue;
            float v = pl[(size_t)y * c->W + (size_t)x];
            if (v > best) {
                best = v;
                bx = x;
                by = y;
            }
        }
    if (bx < 0)
        return -1;
    o[0] = (double)bx;
    o[1] = (double)by;
    return 0;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

/* Median of the valid radii (>= 0) among r[i - k .. i + k] (circular), or -1. */
static double ray_median(const double *r, int i, int k)
{
    double w[RAYS];
    int n = 0;
    for (int d = -k; d <= k; d++) {
        double x = r[((i + d) % RAYS + RAYS) % RAYS];
        if (x >= 0)
            w[n++] = x;
    }
    if (!n)
        return -1;
    qsort(w, (size_t)n, sizeof *w, cmp_double);
    return n % 2 ? w[n / 2] : 0.5 * (w[n / 2 - 1] + w[n / 2]);
}

/* Fills the polygon (pixel coordinates) into out by scanlines: a pixel is
 * in when its centre is. */
static void fill_polygon(const seg_ctx *c, const double *pu, const double *pv, int n, uint8_t *out)
{
    memset(out, 0, c->wh);
    double vmin = INFINITY, vmax = -INFINITY;
    for (int i = 0; i < n; i++) {
        vmin = fmin(vmin, pv[i]);
        vmax = fmax(vmax, pv[i]);
    }
    long y0 = (long)ceil(vmin), y1 = (long)floor(vmax);
    if (y0 < 0)
        y0 = 0;
    if (y1 >= (long)c->H)
        y1 = (long)c->H - 1;
    double xs[RAYS];
    for (long y = y0; y <= y1; y++) {
        int k = 0;
        for (int i = 0; i < n; i++) {
            int j = (i + 1) % n;
            double a = pv[i], b = pv[j];
            if ((a <= (double)y && b > (double)y) || (b <= (double)y && a > (double)y))
                xs[k++] = pu[i] + ((double)y - a) / (b - a) * (pu[j] - pu[i]);
        }
        qsort(xs, (size_t)k, sizeof *xs, cmp_double);
        for (int i = 0; i + 1 < k; i += 2) {
            long xa = (long)ceil(xs[i]), xb = (long)floor(xs[i + 1]);
            if (xa < 0)
                xa = 0;
            if (xb >= (long)c->W)
                xb = (long)c->W - 1;
            for (long x = xa; x <= xb; x++)
                out[(size_t)y * c->W + (size_t)x] = 1;
        }
    }
}

/* One shell contour from origin o; returns the area and the fraction of rays
 * that found the ring in *valid. */
static size_t shell_once(seg_ctx *c, size_t s, const double o[2], uint8_t *out, double *valid)
{
    float m = c->med[s];
    double r[RAYS], rr[RAYS], pu[RAYS], pv[RAYS];
    int nvalid = 0;
    for (int i = 0; i < RAYS; i++) {
        double a = 2 * M_PI * i / RAYS;
        r[i] = ray_exit(c, s, o, cos(a), sin(a), m);
        nvalid += r[i] >= 0;
    }
    *valid = (double)nvalid / RAYS;
    memset(out, 0, c->wh);
    if (*valid < RAYS_VALID)
        return 0;
    /* a ray that leaked through a gap in the ring or stopped early on noise
     * disagrees with its neighbours: replace it by their median */
    for (int i = 0; i < RAYS; i++) {
        double md = ray_median(r, i, 3);
        if (md < 0)
            md = ray_median(r, i, RAYS / 2);
        rr[i] = (r[i] < 0 || fabs(r[i] - md) > 0.25 * md + fmax(c->du, c->dv)) ? md : r[i];
    }
    for (int i = 0; i < RAYS; i++) {
        double a = 2 * M_PI * i / RAYS;
        pu[i] = o[0] + rr[i] * cos(a) / c->du;
        pv[i] = o[1] + rr[i] * sin(a) / c->dv;
    }
    fill_polygon(c, pu, pv, RAYS, out);
    return mask_count(out, c->wh);
}

/* The shell region of slice s from seed: rays from the core point nearest
 * the seed, then once more from the first contour's centroid. */
static size_t shell_region(seg_ctx *c, size_t s, const double seed[2], double search_mm,
                           uint8_t *out, double *valid)
{
    double o[2] = {seed[0], seed[1]};
    *valid = 0;
    memset(out, 0, c->wh);
    if (core_origin(c, s, o, c->med[s], search_mm) != 0)
        return 0;
    size_t n = shell_once(c, s, o, out, valid);
    if (n == 0)
        return 0;
    centroid(c, out, o);
    if (core_origin(c, s, o, c->med[s], search_mm) != 0)
        return n;
    double v2;
    size_t n2 = shell_once(c, s, o, c->m0, &v2);
    if (n2 == 0)
        return n;
    memcpy(out, c->m0, c->wh);
    *valid = v2;
    return n2;
}

/* ---- tracking ---- */

typedef struct bone_state {
    uint8_t label; /* the bone's label value (seeds of one bone share it) */
    solver_seg_method method;
    int dark;
    float ref; /* the bone's intensity at the seed (smoothed 3x3 mean) */
    size_t first, last, overlap;
    size_t rollbacks; /* slices redone after a sudden growth */
} bone_state;

static size_t find_region(seg_ctx *c, size_t s, const double seed[2], const bone_state *bs,
                          double search_mm, uint8_t *out)
{
    if (bs->method == SOLVER_SEG_SHELL) {
        double valid;
        return shell_region(c, s, seed, search_mm, out, &valid);
    }
    /* the region must be at the seed, as in the seed slice: a bone that
     * ended leaves only regions elsewhere */
    double d = INFINITY;
    size_t n = threshold_region(c, s, seed, bs->dark, bs->ref, bs->label, out, &d);
    return d <= fmax(SEED_NEAR_MM, 0.5 * search_mm) ? n : 0;
}

/* Keeps the 4-connected part of m nearest seed (clipping may have cut the
 * region in pieces). Returns its size. */
static size_t keep_nearest(seg_ctx *c, uint8_t *m, const double seed[2])
{
    double best = INFINITY;
    size_t bp = 0;
    for (size_t p = 0; p < c->wh; p++)
        if (m[p]) {
            double eu = ((double)(p % c->W) - seed[0]) * c->du;
            double ev = ((double)(p / c->W) - seed[1]) * c->dv;
            if (eu * eu + ev * ev < best) {
                best = eu * eu + ev * ev;
                bp = p;
            }
        }
    if (!isfinite(best))
        return 0;
    memset(c->m0, 0, c->wh);
    size_t n = flood(m, 1, c->W, c->H, bp, c->m0, c->queue);
    memcpy(m, c->m0, c->wh);
    return n;
}

/* Keeps the 4-connected part of m that overlaps ref most (ref NULL, or no
 * part overlapping it: the part nearest seed). Returns its size. */
static size_t keep_best(seg_ctx *c, uint8_t *m, const uint8_t *ref, const double seed[2])
{
    if (!ref)
        return keep_nearest(c, m, seed);
    size_t wh = c->wh, n = label_regions(c, m, ref);
    size_t best = 0, bo = 0;
    for (size_t i = 1; i <= n; i++)
        if (c->ccsize[i] > bo) {
            bo = c->ccsize[i];
            best = i;
        }
    if (!best)
        return keep_nearest(c, m, seed);
    size_t kept = 0;
    for (size_t p = 0; p < wh; p++) {
        m[p] = c->cc[p] == (int32_t)best;
        kept += m[p];
    }
    return kept;
}

/* Cleans the raw region m of bone `label` in slice s: cut to within clip_mm
 * of prev (a round bound: a section moves little between slices, a leak
 * would not stop growing); opened by a disc of open_mm, keeping the opened
 * part that overlaps prev most (or nearest the seed) and what of m lies
 * within open_mm plus a pixel of it, so strands thinner than 2 open_mm
 * (ligaments, a gap in the cortex into fat) are cut off but the bone's own
 * outline is kept; then closed by a disc of CLOSE_MM within the pixels no
 * other bone holds, and its holes filled. prev NULL in the seed slice.
 * Returns the area left. */
static size_t refine_slice(seg_ctx *c, size_t s, uint8_t label, uint8_t *m, const uint8_t *prev,
                           const double seed[2], double clip_mm, double open_mm)
{
    size_t wh = c->wh;
    const uint8_t *l = c->lab + s * wh;
    uint8_t *t = c->m3;
    double px = fmax(c->du, c->dv);
    if (prev) {
        memcpy(t, prev, wh);
        dilate2(c, t, clip_mm, mask_window(c, t, clip_mm));
        for (size_t p = 0; p < wh; p++)
            m[p] = m[p] && t[p];
    }
    if (mask_count(m, wh) < MIN_AREA_PX)
        return 0;
    if (open_mm >= px) {
        memcpy(t, m, wh);
        erode2(c, t, open_mm, mask_window(c, t, 0));
        if (mask_count(t, wh) >= MIN_AREA_PX) {
            keep_best(c, t, prev, seed);
            dilate2(c, t, open_mm + px, mask_window(c, t, open_mm + px));
            for (size_t p = 0; p < wh; p++)
                m[p] = m[p] && t[p];
        }
    }
    if (keep_best(c, m, prev, seed) < MIN_AREA_PX)
        return 0;
    memcpy(t, m, wh);
    win2 w = mask_window(c, t, CLOSE_MM);
    dilate2(c, t, CLOSE_MM, w);
    erode2(c, t, CLOSE_MM, w);
    const uint8_t *b = c->body + s * wh;
    int has_body = mask_count(b, wh) > 0;
    for (size_t p = 0; p < wh; p++)
        if (t[p] && (!has_body || b[p]) && (!l[p] || l[p] == label))
            m[p] = 1;
    fill_holes(m, c->W, c->H, c->m4, c->queue);
    for (size_t p = 0; p < wh; p++)
        if (l[p] && l[p] != label)
            m[p] = 0;
    return keep_best(c, m, prev, seed);
}

/* Writes region m of slice s as label. Pixels another bone took stay its
 * own (counted in overlap; an earlier seed of the same bone takes nothing) and the part of m left nearest the seed is
 * kept, so each bone stays one connected region; m is updated to it. */
static size_t commit(seg_ctx *c, size_t s, uint8_t *m, const double seed[2], uint8_t label,
                     bone_state *bs)
{
    uint8_t *l = c->lab + s * c->wh;
    size_t taken = 0;
    for (size_t p = 0; p < c->wh; p++)
        if (m[p] && l[p] && l[p] != label) {
            m[p] = 0;
            taken++;
        }
    size_t n = taken ? keep_nearest(c, m, seed) : mask_count(m, c->wh);
    if (n < MIN_AREA_PX)
        return 0;
    bs->overlap += taken;
    for (size_t p = 0; p < c->wh; p++)
        if (m[p])
            l[p] = label;
    if (s < bs->first)
        bs->first = s;
    if (s > bs->last)
        bs->last = s;
    return n;
}

/* Clears the pixels of m farther than a box of margin_mm from prev: a bone's
 * section moves little from one slice to the next, a leak into a touching
 * structure of the same intensity would grow without bound. */
static void clip_to_prev(seg_ctx *c, const uint8_t *prev, uint8_t *m, double margin_mm)
{
    size_t W = c->W, H = c->H, W1 = W + 1;
    int32_t *I = c->integ;
    memset(I, 0, W1 * sizeof *I);
    for (size_t y = 0; y < H; y++) {
        int32_t row = 0;
        I[(y + 1) * W1] = 0;
        for (size_t x = 0; x < W; x++) {
            row += prev[y * W + x] != 0;
            I[(y + 1) * W1 + x + 1] = I[y * W1 + x + 1] + row;
        }
    }
    size_t rx = (size_t)ceil(margin_mm / c->du), ry = (size_t)ceil(margin_mm / c->dv);
    for (size_t y = 0; y < H; y++) {
        size_t y0 = y >= ry ? y - ry : 0, y1 = y + ry + 1 < H ? y + ry + 1 : H;
        for (size_t x = 0; x < W; x++) {
            size_t p = y * W + x;
            if (!m[p])
                continue;
            size_t x0 = x >= rx ? x - rx : 0, x1 = x + rx + 1 < W ? x + rx + 1 : W;
            if (I[y1 * W1 + x1] - I[y0 * W1 + x1] - I[y1 * W1 + x0] + I[y0 * W1 + x0] == 0)
                m[p] = 0;
        }
    }
}

/* The section of the bone in slice s from the previous one (prev) into out:
 * SHELL cut to a box clip_mm past prev, THRESHOLD refined (refine_slice).
 * Returns its area. */
static size_t section(seg_ctx *c, size_t s, uint8_t label, const bone_state *bs,
                      const uint8_t *prev, const double seed[2], double search_mm, double clip_mm,
                      double open_mm, uint8_t *out)
{
    size_t area = find_region(c, s, seed, bs, search_mm, out);
    if (area < MIN_AREA_PX)
        return 0;
    if (bs->method == SOLVER_SEG_THRESHOLD)
        return refine_slice(c, s, label, out, prev, seed, clip_mm, open_mm);
    clip_to_prev(c, prev, out, clip_mm);
    return keep_nearest(c, out, seed);
}

/* Follows the bone from slice s0 (region in c->prev on entry) in direction
 * dir (+1 or -1) until the region vanishes, stops overlapping the previous
 * one or balloons. */
static void track(seg_ctx *c, size_t s0, int dir, uint8_t label, bone_state *bs,
                  const uint8_t *start, size_t area0)
{
    uint8_t *prev = c->prev, *cur = c->cur;
    memcpy(prev, start, c->wh);
    size_t parea = area0;
    for (size_t s = s0; (dir > 0) ? s + 1 < c->ns : s > 0;) {
        s = dir > 0 ? s + 1 : s - 1;
        double seed[2];
        centroid(c, prev, seed);
        double r_eq = sqrt((double)parea * c->du * c->dv / M_PI);
        double search = fmax(3.0, 0.5 * r_eq), clip = fmax(CLIP_MM, c->ds);
        double open = fmin(OPEN_MM, OPEN_FRAC * r_eq);
        size_t area = section(c, s, label, bs, prev, seed, search, clip, open, cur);
        /* a leak shows as a sudden growth: roll the slice back and redo it
         * with the bound one pixel past the last section and twice the
         * opening, which keeps a bone that really widens growing slowly */
        if (area >= MIN_AREA_PX && bs->method == SOLVER_SEG_THRESHOLD &&
            (double)area > LEAK_GROWTH * (double)parea + 4 * MIN_AREA_PX) {
            area = section(c, s, label, bs, prev, seed, search, fmax(c->du, c->dv), 2 * open, cur);
            bs->rollbacks++;
        }
        if (area < MIN_AREA_PX)
            break;
        size_t both = 0;
        for (size_t p = 0; p < c->wh; p++)
            both += prev[p] && cur[p];
        size_t small = area < parea ? area : parea;
        if ((double)both < OVERLAP_MIN * (double)small)
            break;
        if ((double)area > GROWTH_MAX * (double)parea + 4 * MIN_AREA_PX)
            break;
        if ((area = commit(c, s, cur, seed, label, bs)) == 0)
            break;
        memcpy(prev, cur, c->wh);
        parea = area;
    }
}

/* Mean of the smoothed 3x3 neighbourhood of a plane point. */
static float local_mean(const seg_ctx *c, size_t s, const double uv[2])
{
    const float *pl = c->sm + s * c->wh;
    long x0 = lround(uv[0]), y0 = lround(uv[1]);
    double sum = 0;
    int n = 0;
    for (long y = y0 - 1; y <= y0 + 1; y++)
        for (long x = x0 - 1; x <= x0 + 1; x++)
            if (x >= 0 && y >= 0 && (size_t)x < c->W && (size_t)y < c->H) {
                sum += pl[(size_t)y * c->W + (size_t)x];
                n++;
            }
    return n ? (float)(sum / n) : 0.0f;
}

/* Finds one seed of the bone with label value `label` in its seed slice,
 * chooses its method, and tracks it both ways; *seed_px is the plane stack
 * index of a pixel the seed slice's region holds (nearest the seed). */
static int segment_bone(seg_ctx *c, int axis, const solver_seg_bone *bone, uint8_t label,
                        bone_state *bs, size_t *seed_px, solver_error *err)
{
    int a_u = axis == 0 ? 1 : 0, a_v = axis == 2 ? 1 : 2;
    long sl = lround(bone->seed[axis]);
    size_t s0 = sl < 0 ? 0 : (size_t)sl >= c->ns ? c->ns - 1 : (size_t)sl;
    double seed[2] = {bone->seed[a_u], bone->seed[a_v]};
    float m = c->med[s0], ic = local_mean(c, s0, seed);
    bs->first = SIZE_MAX;
    bs->last = 0;
    bs->overlap = 0;
    bs->rollbacks = 0;
    bs->label = label;
    bs->dark = ic < m;
    bs->ref = ic;
    bs->method = bone->method;
    uint8_t *reg = c->start;
    size_t area = 0;
    if (bs->method != SOLVER_SEG_THRESHOLD) {
        double valid = 0;
        area = ic > m ? shell_region(c, s0, seed, SEED_NEAR_MM, reg, &valid) : 0;
        if (bs->method == SOLVER_SEG_SHELL && area < MIN_AREA_PX) {
            err_msg(err,
                    "bone %s: no dark ring around a bright core at the seed (%g, %g, %g) "
                    "(%.0f%% of the rays found one)",
                    bone->name, bone->seed[0], bone->seed[1], bone->seed[2], 100 * valid);
            return SOLVER_EMISSING;
        }
        if (bs->method == SOLVER_SEG_AUTO)
            bs->method = (area >= MIN_AREA_PX && valid >= RAYS_AUTO) ? SOLVER_SEG_SHELL
                                                                     : SOLVER_SEG_THRESHOLD;
    }
    if (bs->method == SOLVER_SEG_THRESHOLD) {
        double d = INFINITY;
        area = threshold_region(c, s0, seed, bs->dark, ic, label, reg, &d);
        if (area < MIN_AREA_PX || d > SEED_NEAR_MM) {
            err_msg(err,
                    "bone %s: the seed (%g, %g, %g) is not on a bone candidate (the %s third "
                    "of slice %zu's intensities; nearest %.1f mm away)",
                    bone->name, bone->seed[0], bone->seed[1], bone->seed[2],
                    bs->dark ? "bottom" : "top", s0, isfinite(d) ? d : -1.0);
            return SOLVER_EMISSING;
        }
    }
    if (bs->method == SOLVER_SEG_THRESHOLD) {
        double r_eq = sqrt((double)area * c->du * c->dv / M_PI);
        area = refine_slice(c, s0, label, reg, NULL, seed, 0, fmin(OPEN_MM, OPEN_FRAC * r_eq));
    }
    if (area < MIN_AREA_PX || (area = commit(c, s0, reg, seed, label, bs)) == 0) {
        err_msg(err, "bone %s: the seed (%g, %g, %g) is on a bone segmented before it", bone->name,
                bone->seed[0], bone->seed[1], bone->seed[2]);
        return SOLVER_EMISSING;
    }
    double best = INFINITY;
    for (size_t p = 0; p < c->wh; p++)
        if (reg[p]) {
            double eu = ((double)(p % c->W) - seed[0]) * c->du;
            double ev = ((double)(p / c->W) - seed[1]) * c->dv;
            if (eu * eu + ev * ev < best) {
                best = eu * eu + ev * ev;
                *seed_px = s0 * c->wh + p;
            }
        }
    track(c, s0, +1, label, bs, reg, area);
    track(c, s0, -1, label, bs, reg, area);
    return SOLVER_OK;
}

/* ---- the 3-D pass ---- */

/* A box of the plane stack (x along u, y along v, z along slices). */
typedef struct box3 {
    size_t lo[3], hi[3], n[3];
} box3;

/* Squared distance transform over box b of d (b.n[0] * b.n[1] * b.n[2],
 * 0 at features, DT_BIG elsewhere), each axis with its own spacing. */
static void dist3(seg_ctx *c, float *d, const box3 *b)
{
    size_t nx = b->n[0], ny = b->n[1], nz = b->n[2];
    for (size_t z = 0; z < nz; z++)
        for (size_t y = 0; y < ny; y++)
            edt_line(d + (z * ny + y) * nx, nx, 1, c->du, c->lf, c->lz, c->lv);
    for (size_t z = 0; z < nz; z++)
        for (size_t x = 0; x < nx; x++)
            edt_line(d + z * ny * nx + x, ny, nx, c->dv, c->lf, c->lz, c->lv);
    if (nz > 1)
        for (size_t y = 0; y < ny; y++)
            for (size_t x = 0; x < nx; x++)
                edt_line(d + y * nx + x, nz, nx * ny, c->ds, c->lf, c->lz, c->lv);
}

/* Floods the 6-connected region of m value `from` containing start to
 * value `to`. Returns its size. */
static size_t flood3(uint8_t *m, const box3 *b, size_t start, uint8_t from, uint8_t to, uint32_t *q)
{
    size_t nx = b->n[0], nxy = nx * b->n[1], nv = nxy * b->n[2], head = 0, tail = 0;
    if (m[start] != from)
        return 0;
    m[start] = to;
    q[tail++] = (uint32_t)start;
    while (head < tail) {
        size_t p = q[head++], x = p % nx, y = (p / nx) % b->n[1], z = p / nxy;
        size_t nb[6];
        int k = 0;
        if (x > 0)
            nb[k++] = p - 1;
        if (x + 1 < nx)
            nb[k++] = p + 1;
        if (y > 0)
            nb[k++] = p - nx;
        if (y + 1 < b->n[1])
            nb[k++] = p + nx;
        if (z > 0)
            nb[k++] = p - nxy;
        if (z + 1 < b->n[2])
            nb[k++] = p + nxy;
        for (int i = 0; i < k; i++)
            if (nb[i] < nv && m[nb[i]] == from) {
                m[nb[i]] = to;
                q[tail++] = (uint32_t)nb[i];
            }
    }
    return tail;
}

/* The 3-D clean-up of bone `label` in c->lab: closed by a ball of CLOSE_MM
 * (notches and tunnels between slices, which the slice-by-slice tracking
 * leaves, closed) within the voxels no other bone holds, enclosed cavities
 * filled, and only the largest 6-connected part kept; with several seeds
 * (seed_px[0..nseed), plane stack indexes, borrowed) also every part that
 * holds one. Returns SOLVER_OK or SOLVER_ENOMEM (labels unchanged). */
static int clean_3d(seg_ctx *c, uint8_t label, const size_t *seed_px, size_t nseed)
{
    size_t dim[3] = {c->W, c->H, c->ns};
    double sp[3] = {c->du, c->dv, c->ds};
    box3 b = {{c->W, c->H, c->ns}, {0, 0, 0}, {0, 0, 0}};
    for (size_t s = 0; s < c->ns; s++)
        for (size_t p = 0; p < c->wh; p++)
            if (c->lab[s * c->wh + p] == label) {
                size_t at[3] = {p % c->W, p / c->W, s};
                for (int a = 0; a < 3; a++) {
                    b.lo[a] = at[a] < b.lo[a] ? at[a] : b.lo[a];
                    b.hi[a] = at[a] + 1 > b.hi[a] ? at[a] + 1 : b.hi[a];
                }
            }
    if (b.lo[0] >= b.hi[0])
        return SOLVER_OK;
    for (int a = 0; a < 3; a++) {
        size_t mg = (size_t)ceil(CLOSE_MM / sp[a]) + 2;
        b.lo[a] = b.lo[a] > mg ? b.lo[a] - mg : 0;
        b.hi[a] = b.hi[a] + mg < dim[a] ? b.hi[a] + mg : dim[a];
        b.n[a] = b.hi[a] - b.lo[a];
    }
    size_t nv = b.n[0] * b.n[1] * b.n[2];
    if (nv > UINT32_MAX)
        return SOLVER_OK;
    uint8_t *m = malloc(nv);
    float *d = malloc(nv * sizeof *d);
    uint32_t *q = malloc(nv * sizeof *q);
    int rc = SOLVER_ENOMEM;
    if (!m || !d || !q)
        goto fail;
#define LAB(x, y, z) c->lab[((z) + b.lo[2]) * c->wh + ((y) + b.lo[1]) * c->W + (x) + b.lo[0]]
    size_t v = 0;
    for (size_t z = 0; z < b.n[2]; z++)
        for (size_t y = 0; y < b.n[1]; y++)
            for (size_t x = 0; x < b.n[0]; x++, v++) {
                m[v] = LAB(x, y, z) == label;
                d[v] = m[v] ? 0.0f : (float)DT_BIG;
            }
    /* closing: dilate, then erode the dilation */
    float r2 = (float)(CLOSE_MM * CLOSE_MM * (1 + 1e-6));
    dist3(c, d, &b);
    for (v = 0; v < nv; v++)
        d[v] = d[v] <= r2 ? (float)DT_BIG : 0.0f;
    dist3(c, d, &b);
    v = 0;
    for (size_t z = 0; z < b.n[2]; z++)
        for (size_t y = 0; y < b.n[1]; y++)
            for (size_t x = 0; x < b.n[0]; x++, v++) {
                uint8_t l = LAB(x, y, z);
                if (d[v] > r2 && (l == 0 || l == label))
                    m[v] = 1;
            }
    /* cavities: background not reached from the box's faces */
    v = 0;
    for (size_t z = 0; z < b.n[2]; z++)
        for (size_t y = 0; y < b.n[1]; y++)
            for (size_t x = 0; x < b.n[0]; x++, v++)
                if (!m[v] && (x == 0 || y == 0 || z == 0 || x + 1 == b.n[0] || y + 1 == b.n[1] ||
                              z + 1 == b.n[2]))
                    flood3(m, &b, v, 0, 2, q);
    /* the largest 6-connected part */
    size_t best = 0, bp = 0;
    for (v = 0; v < nv; v++) {
        if (m[v] == 0) {
            m[v] = 1; /* a cavity */
        }
    }
    for (v = 0; v < nv; v++)
        if (m[v] == 1) {
            size_t n = flood3(m, &b, v, 1, 3, q);
            if (n > best) {
                best = n;
                bp = v;
            }
        }
    flood3(m, &b, bp, 3, 4, q);
    for (size_t i = 0; nseed > 1 && i < nseed; i++) {
        size_t s = seed_px[i] / c->wh, p = seed_px[i] % c->wh, x = p % c->W, y = p / c->W;
        if (s < b.lo[2] || s >= b.hi[2] || y < b.lo[1] || y >= b.hi[1] || x < b.lo[0] ||
            x >= b.hi[0])
            continue;
        v = ((s - b.lo[2]) * b.n[1] + (y - b.lo[1])) * b.n[0] + (x - b.lo[0]);
        if (m[v] == 3)
            flood3(m, &b, v, 3, 4, q);
    }
    v = 0;
    for (size_t z = 0; z < b.n[2]; z++)
        for (size_t y = 0; y < b.n[1]; y++)
            for (size_t x = 0; x < b.n[0]; x++, v++) {
                uint8_t *l = &LAB(x, y, z);
                if (m[v] == 4 && (*l == 0 || *l == label))
                    *l = label;
                else if (*l == label)
                    *l = 0;
            }
#undef LAB
    rc = SOLVER_OK;
fail:
    free(m);
    free(d);
    free(q);
    return rc;
}

int solver_segment(const solver_volume *img, const solver_seg_bone *bones, size_t nbones,
                   const solver_seg_opts *o, solver_volume **labels, solver_seg_report *rep,
                   solver_error *err)
{
    solver_seg_opts def;
    if (!o) {
        solver_seg_opts_init(&def);
        o = &def;
    }
    if (!img || !img->data || !labels || (nbones && !bones)) {
        err_msg(err, "no volume or no output");
        return SOLVER_EINVAL;
    }
    if (nbones == 0 || nbones > SOLVER_SEG_MAX_BONES) {
        err_msg(err, "%zu bones given, expected 1 to %d", nbones, SOLVER_SEG_MAX_BONES);
        return SOLVER_EINVAL;
    }
    if (o->slice_axis < 0 || o->slice_axis > 2) {
        err_msg(err, "slice axis %d is not 0, 1 or 2", o->slice_axis);
        return SOLVER_EINVAL;
    }
    int axis = o->slice_axis;
    size_t dims[3] = {img->nx, img->ny, img->nz};
    int a_u = axis == 0 ? 1 : 0, a_v = axis == 2 ? 1 : 2;
    if (dims[a_u] < 3 || dims[a_v] < 3) {
        err_msg(err, "volume %zux%zux%zu: slices along axis %d are thinner than 3 voxels", dims[0],
                dims[1], dims[2], axis);
        return SOLVER_EINVAL;
    }
    for (size_t b = 0; b < nbones; b++) {
        const double *sd = bones[b].seed;
        for (int a = 0; a < 3; a++)
            if (!isfinite(sd[a]) || sd[a] < -0.5 || sd[a] > (double)dims[a] - 0.5) {
                err_msg(err, "bone %s: seed (%g, %g, %g) is outside the %zux%zux%zu volume",
                        bones[b].name, sd[0], sd[1], sd[2], dims[0], dims[1], dims[2]);
                return SOLVER_EINVAL;
            }
        if (bones[b].method != SOLVER_SEG_AUTO && bones[b].method != SOLVER_SEG_SHELL &&
            bones[b].method != SOLVER_SEG_THRESHOLD) {
            err_msg(err, "bone %s: unknown method %d", bones[b].name, (int)bones[b].method);
            return SOLVER_EINVAL;
        }
    }

    int rc = SOLVER_ENOMEM;
    seg_ctx c;
    size_t *hist = NULL;
    solver_volume *out = NULL;
    bone_state bs[SOLVER_SEG_MAX_BONES];
    size_t label_of[SOLVER_SEG_MAX_BONES], seed_px[SOLVER_SEG_MAX_BONES];
    size_t nlab = solver_seg_labels(bones, nbones, label_of);
    if (ctx_init(&c, img, axis) != SOLVER_OK) {
        err_msg(err, "out of memory for a %zux%zux%zu volume", dims[0], dims[1], dims[2]);
        return SOLVER_ENOMEM;
    }
    hist = malloc(HIST_BINS * sizeof *hist);
    out = solver_volume_like(img);
    if (!hist || !out) {
        err_msg(err, "out of memory for a %zux%zux%zu volume", dims[0], dims[1], dims[2]);
        goto fail;
    }
    hist_range r = smooth_all(&c, img->data);
    body_pass(&c, r, hist);
    if (o->progress_cb)
        o->progress_cb(1.0 / (double)(nbones + 1), o->arg);

    for (size_t b = 0; b < nbones; b++) {
        rc = segment_bone(&c, axis, &bones[b], (uint8_t)label_of[b], &bs[b], &seed_px[b], err);
        if (rc != SOLVER_OK)
            goto fail;
        if (o->progress_cb)
            o->progress_cb((double)(b + 2) / (double)(nbones + 1), o->arg);
    }
    for (size_t l = 1; l <= nlab; l++) {
        size_t px[SOLVER_SEG_MAX_BONES], np = 0, first = nbones;
        for (size_t b = 0; b < nbones; b++)
            if (label_of[b] == l) {
                px[np++] = seed_px[b];
                first = first < b ? first : b;
            }
        if (clean_3d(&c, (uint8_t)l, px, np) != SOLVER_OK) {
            rc = SOLVER_ENOMEM;
            err_msg(err, "out of memory for the 3-D pass of bone %s", bones[first].name);
            goto fail;
        }
    }
    solver_seg_report rp;
    memset(&rp, 0, sizeof rp);
    uint8_t skin = o->skin ? (uint8_t)(nlab + 1) : 0;
    for (size_t s = 0; s < c.ns; s++)
        for (size_t v = 0; v < c.H; v++)
            for (size_t u = 0; u < c.W; u++) {
                size_t p = s * c.wh + v * c.W + u;
                uint8_t l = c.lab[p];
                if (!l && c.body[p])
                    l = skin;
                out->data[s * c.ss + v * c.sv + u * c.su] = l;
                rp.voxels[l]++;
            }
    const double *A = img->vox2world;
    double det = A[0] * (A[5] * A[10] - A[6] * A[9]) - A[1] * (A[4] * A[10] - A[6] * A[8]) +
                 A[2] * (A[4] * A[9] - A[5] * A[8]);
    for (size_t l = 0; l <= nlab + 1; l++)
        rp.volume_mm3[l] = (double)rp.voxels[l] * fabs(det);
    for (size_t l = 1; l <= nlab; l++)
        rp.first_slice[l] = SIZE_MAX;
    for (size_t b = nbones; b-- > 0;) { /* the first seed of a bone names its method */
        size_t l = label_of[b];
        rp.first_slice[l] = bs[b].first < rp.first_slice[l] ? bs[b].first : rp.first_slice[l];
        rp.last_slice[l] = bs[b].last > rp.last_slice[l] ? bs[b].last : rp.last_slice[l];
        rp.used[l] = bs[b].method;
        rp.dark[l] = bs[b].method == SOLVER_SEG_THRESHOLD && bs[b].dark;
        rp.overlap[l] += bs[b].overlap;
    }
    if (rep)
        *rep = rp;
    *labels = out;
    out = NULL;
    rc = SOLVER_OK;
fail:
    free(hist);
    solver_volume_free(out);
    ctx_fini(&c);
    return rc;
}

size_t solver_seg_labels(const solver_seg_bone *bones, size_t nbones, size_t *label_of)
{
    size_t n = 0;
    for (size_t b = 0; b < nbones; b++) {
        size_t l = 0;
        for (size_t k = 0; k < b && !l; k++)
            if (!strcmp(bones[k].name, bones[b].name))
                l = label_of[k];
        label_of[b] = l ? l : ++n;
    }
    return n;
}

double solver_dice(const solver_volume *x, float a, const solver_volume *y, float b)
{
    if (!x || !y || x->nx != y->nx || x->ny != y->ny || x->nz != y->nz)
        return NAN;
    size_t n = x->nx * x->ny * x->nz, nx = 0, ny = 0, both = 0;
    for (size_t p = 0; p < n; p++) {
        int in_x = x->data[p] == a, in_y = y->data[p] == b;
        nx += (size_t)in_x;
        ny += (size_t)in_y;
        both += (size_t)(in_x && in_y);
    }
    if (nx + ny == 0)
        return 1.0;
    return 2.0 * (double)both / (double)(nx + ny);
}
