/* capsule.c - MRI capsule markers: detection and skin snapping (see capsule.h). */
#include "solver/capsule.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define BIG 1e30

void solver_capsule_opts_init(solver_capsule_opts *o)
{
    o->diameter_mm = 8;
    o->tolerance = 0.35;
    o->max_skin_mm = 8;
}

static void set_err(solver_error *err, const char *fmt, const char *what, double a)
{
    if (!err)
        return;
    memset(err, 0, sizeof *err);
    snprintf(err->msg, sizeof err->msg, fmt, what, a);
}

/* Otsu's threshold over the finite samples (256 bins between min and max);
 * +inf when the volume is flat (nothing is foreground). */
static double otsu(const solver_volume *v)
{
    float lo, hi;
    solver_volume_range(v, &lo, &hi);
    if (!(hi > lo))
        return INFINITY;
    enum { NB = 256 };
    double h[NB] = {0}, w = (NB - 1) / ((double)hi - lo);
    size_t n = v->nx * v->ny * v->nz, cnt = 0;
    for (size_t i = 0; i < n; i++) {
        float x = v->data[i];
        if (!isfinite(x))
            continue;
        h[(int)((x - lo) * w)]++;
        cnt++;
    }
    double sum = 0;
    for (int b = 0; b < NB; b++)
        sum += b * h[b];
    double wb = 0, sb = 0, best = -1;
    int tb = 0;
    for (int b = 0; b < NB - 1; b++) {
        wb += h[b];
        sb += b * h[b];
        double wf = (double)cnt - wb;
        if (wb <= 0 || wf <= 0)
            continue;
        double mb = sb / wb, mf = (sum - sb) / wf;
        double between = wb * wf * (mb - mf) * (mb - mf);
        if (between > best) {
            best = between;
            tb = b;
        }
    }
    return lo + (tb + 1) / w;
}

/* 1-D squared distance transform along a line (Felzenszwalb-Huttenlocher),
 * sample spacing s: d[p] = min_q (s (p - q))^2 + f[q]. v, z are workspaces of
 * n and n + 1 entries. */
static void dt1(const double *f, double *d, size_t n, double s, size_t *v, double *z)
{
    size_t k = 0;
    int any = 0;
    for (size_t q = 0; q < n; q++) {
        if (f[q] >= BIG)
            continue;
        double xq = s * (double)q;
        if (!any) {
            v[0] = q;
            z[0] = -BIG;
            z[1] = BIG;
            any = 1;
            continue;
        }
        for (;;) {
            double xv = s * (double)v[k];
            double x = ((f[q] + xq * xq) - (f[v[k]] + xv * xv)) / (2 * (xq - xv));
            if (x <= z[k] && k > 0) {
                k--;
                continue;
            }
            if (x <= z[k]) { /* k == 0: q dominates everywhere */
                v[0] = q;
                z[0] = -BIG;
                z[1] = BIG;
                break;
            }
            k++;
            v[k] = q;
            z[k] = x;
            z[k + 1] = BIG;
            break;
        }
    }
    if (!any) {
        for (size_t p = 0; p < n; p++)
            d[p] = BIG;
        return;
    }
    k = 0;
    for (size_t p = 0; p < n; p++) {
        double xp = s * (double)p;
        while (z[k + 1] < xp)
            k++;
        double xv = s * (double)v[k];
        d[p] = (xp - xv) * (xp - xv) + f[v[k]];
    }
}

/* Squared Euclidean distance (mm^2) from every voxel to the nearest voxel
 * with seed[i] != 0, into out (BIG where there is no seed). */
static int edt(const solver_volume *g, const uint8_t *seed, float *out)
{
    size_t nx = g->nx, ny = g->ny, nz = g->nz;
    size_t m = nx > ny ? nx : ny;
    m = m > nz ? m : nz;
    double *f = malloc(m * sizeof *f), *d = malloc(m * sizeof *d), *z = malloc((m + 1) * sizeof *z);
    size_t *v = malloc(m * sizeof *v);
    float *buf = out; /* squared distances below BIG fit a float */
    int rc = SOLVER_ENOMEM;
    if (!f || !d || !z || !v)
        goto fail;
    size_t n = nx * ny * nz;
    for (size_t i = 0; i < n; i++)
        buf[i] = seed[i] ? 0.0f : (float)BIG;
    size_t dims[3] = {nx, ny, nz}, stride[3] = {1, nx, nx * ny};
    for (int a = 0; a < 3; a++) {
        size_t len = dims[a], st = stride[a];
        /* every line along axis a: its start runs over the other two axes */
        for (size_t idx = 0; idx < n; idx++) {
            if ((idx / st) % len != 0)
                continue;
            for (size_t p = 0; p < len; p++)
                f[p] = buf[idx + p * st] >= (float)BIG ? BIG : buf[idx + p * st];
            dt1(f, d, len, g->spacing[a], v, z);
            for (size_t p = 0; p < len; p++)
                buf[idx + p * st] = d[p] >= BIG ? (float)BIG : (float)d[p];
        }
    }
    rc = SOLVER_OK;
fail:
    free(v);
    free(z);
    free(d);
    free(f);
    return rc;
}

/* Marks in out (1) the background connected (6-neighbours) to a side face
 * of the volume (i or j at its first or last value) through voxels with fg ==
 * 0. The slice-end faces (k) do not seed: a limb runs through them, and the
 * dark cortex of a bone cut there would leak "outside" along the shaft. queue
 * holds n entries. */
static void flood_outside(const solver_volume *g, const uint8_t *fg, uint8_t *out, uint32_t *queue)
{
    size_t nx = g->nx, ny = g->ny, nz = g->nz, head = 0, tail = 0;
    for (size_t k = 0; k < nz; k++)
        for (size_t j = 0; j < ny; j++)
            for (size_t i = 0; i < nx; i++) {
                if (!(i == 0 || j == 0 || i == nx - 1 || j == ny - 1))
                    continue;
                size_t x = solver_volume_index(g, i, j, k);
                if (!fg[x] && !out[x]) {
                    out[x] = 1;
                    queue[tail++] = (uint32_t)x;
                }
            }
    while (head < tail) {
        size_t x = queue[head++];
        size_t i = x % nx, j = (x / nx) % ny, k = x / (nx * ny);
        size_t nb[6];
        int c = 0;
        if (i > 0)
            nb[c++] = x - 1;
        if (i + 1 < nx)
            nb[c++] = x + 1;
        if (j > 0)
            nb[c++] = x - nx;
        if (j + 1 < ny)
            nb[c++] = x + nx;
        if (k > 0)
            nb[c++] = x - nx * ny;
        if (k + 1 < nz)
            nb[c++] = x + nx * ny;
        for (int e = 0; e < c; e++)
            if (!fg[nb[e]] && !out[nb[e]]) {
                out[nb[e]] = 1;
                queue[tail++] = (uint32_t)nb[e];
            }
    }
}

/* Median of the finite samples where mask != 0 (256-bin histogram). */
static double masked_median(const solver_volume *v, const uint8_t *mask)
{
    float lo, hi;
    solver_volume_range(v, &lo, &hi);
    if (!(hi > lo))
        return lo;
    enum { NB = 256 };
    double h[NB] = {0}, w = (NB - 1) / ((double)hi - lo), cnt = 0;
    size_t n = v->nx * v->ny * v->nz;
    for (size_t i = 0; i < n; i++)
        if (mask[i] && isfinite(v->data[i])) {
            h[(int)((v->data[i] - lo) * w)]++;
            cnt++;
        }
    double acc = 0;
    for (int b = 0; b < NB; b++) {
        acc += h[b];
        if (acc >= 0.5 * cnt)
            return lo + (b + 0.5) / w;
    }
    return hi;
}

/* One candidate component: per-slice sections and the sphere fit. */
typedef struct comp {
    size_t lo[3], hi[3], count;
    double sum_int;
} comp;

typedef struct section {
    double n, si, sj; /* voxels, sums of i and j */
} section;

/* Sphere from the sections of slices k0..k1 (voxel units scaled by the
 * spacing). Returns 0 and fills c (voxel coordinates), R and rms, or -1. */
static int sphere_fit(const solver_volume *g, const section *sec, size_t k0, size_t k1,
                      double cijk[3], double *R, double *rms)
{
    double sx = g->spacing[0], sy = g->spacing[1], sz = g->spacing[2];
    double a11 = 0, a12 = 0, a22 = 0, b1 = 0, b2 = 0, wsum = 0, ci = 0, cj = 0;
    size_t ns = 0;
    for (size_t k = k0; k <= k1; k++) {
        const section *s = &sec[k - k0];
        if (s->n <= 0)
            continue;
        double r2 = s->n * sx * sy / M_PI, zk = (double)k * sz;
        /* r2 + zk^2 = 2 zk z0 + c */
        a11 += 4 * zk * zk;
        a12 += 2 * zk;
        a22 += 1;
        b1 += 2 * zk * (r2 + zk * zk);
        b2 += r2 + zk * zk;
        ci += s->si;
        cj += s->sj;
        wsum += s->n;
        ns++;
    }
    if (ns == 0 || wsum <= 0)
        return -1;
    double z0, c;
    double det = a11 * a22 - a12 * a12;
    if (ns == 1 || fabs(det) < 1e-12 * a11 * a22) {
        /* one section: the centre is in that slice, R its radius */
        z0 = a12 / 2 / a22;
        c = b2 / a22 - 2 * z0 * z0;
    } else {
        z0 = (b1 * a22 - b2 * a12) / det;
        c = (a11 * b2 - a12 * b1) / det;
    }
    double R2 = c + z0 * z0;
    if (!(R2 > 0))
        return -1;
    double r = sqrt(R2), e2 = 0;
    for (size_t k = k0; k <= k1; k++) {
        const section *s = &sec[k - k0];
        if (s->n <= 0)
            continue;
        double r2 = s->n * sx * sy / M_PI, dz = (double)k * sz - z0;
        double e = sqrt(r2 + dz * dz) - r;
        e2 += e * e;
    }
    cijk[0] = ci / wsum;
    cijk[1] = cj / wsum;
    cijk[2] = z0 / sz;
    *R = r;
    *rms = sqrt(e2 / (double)ns);
    return 0;
}

typedef struct detect_ws {
    uint8_t *fg, *mask; /* mask: outside -> eroded -> candidates */
    float *dist;
    uint32_t *queue;
    section *sec;
} detect_ws;

static void ws_free(detect_ws *w)
{
    free(w->fg);
    free(w->mask);
    free(w->dist);
    free(w->queue);
    free(w->sec);
}

/* Collects the 26-connected component of candidate voxel x (mask == 1),
 * marking it 2; fills c and the per-slice sections (indexed from c->lo[2]).
 * The component's voxels are left in queue[0..count). */
static void grow(const solver_volume *img, detect_ws *w, size_t x, comp *c)
{
    size_t nx = img->nx, ny = img->ny, nz = img->nz, head = 0, tail = 0;
    memset(c, 0, sizeof *c);
    for (int a = 0; a < 3; a++)
        c->lo[a] = SIZE_MAX;
    w->mask[x] = 2;
    w->queue[tail++] = (uint32_t)x;
    while (head < tail) {
        size_t y = w->queue[head++];
        size_t p[3] = {y % nx, (y / nx) % ny, y / (nx * ny)};
        for (int a = 0; a < 3; a++) {
            c->lo[a] = p[a] < c->lo[a] ? p[a] : c->lo[a];
            c->hi[a] = p[a] > c->hi[a] ? p[a] : c->hi[a];
        }
        c->count++;
        c->sum_int += img->data[y];
        for (int dk = -1; dk <= 1; dk++)
            for (int dj = -1; dj <= 1; dj++)
                for (int di = -1; di <= 1; di++) {
                    if ((p[0] == 0 && di < 0) || (p[0] + 1 >= nx && di > 0) ||
                        (p[1] == 0 && dj < 0) || (p[1] + 1 >= ny && dj > 0) ||
                        (p[2] == 0 && dk < 0) || (p[2] + 1 >= nz && dk > 0))
                        continue;
                    size_t q =
                        solver_volume_index(img, p[0] + (size_t)(long)di, p[1] + (size_t)(long)dj,
                                            p[2] + (size_t)(long)dk);
                    if (w->mask[q] == 1) {
                        w->mask[q] = 2;
                        w->queue[tail++] = (uint32_t)q;
                    }
                }
    }
}

/* Judges one component; writes *out and returns 1 when it is a capsule. */
static int judge(const solver_volume *img, const solver_capsule_opts *o, detect_ws *w,
                 const comp *c, double body_median, double r_open, solver_capsule *out)
{
    const double *sp = img->spacing;
    double dmax = o->diameter_mm * (1 + o->tolerance), dmin = o->diameter_mm * (1 - o->tolerance);
    double vox = sp[0] * sp[1] * sp[2];
    double vexp = M_PI / 6 * o->diameter_mm * o->diameter_mm * o->diameter_mm;
    double tl = 1 - o->tolerance, th = 1 + o->tolerance;
    double vol = (double)c->count * vox;
    if (vol < vexp * tl * tl * tl || vol > vexp * th * th * th)
        return 0;
    for (int a = 0; a < 3; a++)
        if ((double)(c->hi[a] - c->lo[a] + 1) * sp[a] > dmax + 2 * sp[a])
            return 0;
    if (c->sum_int / (double)c->count < body_median)
        return 0;
    size_t k0 = c->lo[2], k1 = c->hi[2], nk = k1 - k0 + 1;
    memset(w->sec, 0, nk * sizeof *w->sec);
    for (size_t e = 0; e < c->count; e++) {
        size_t y = w->queue[e];
        size_t i = y % img->nx, j = (y / img->nx) % img->ny, k = y / (img->nx * img->ny);
        section *s = &w->sec[k - k0];
        s->n++;
        s->si += (double)i;
        s->sj += (double)j;
    }
    double cijk[3], R, rms;
    if (sphere_fit(img, w->sec, k0, k1, cijk, &R, &rms) != 0)
        return 0;
    if (2 * R < dmin || 2 * R > dmax)
        return 0;
    /* distance of the centre outside the opened body: dist - r_open */
    long ci = lround(cijk[0]), cj = lround(cijk[1]), ck = lround(cijk[2]);
    if (ci < 0 || cj < 0 || ck < 0 || ci >= (long)img->nx || cj >= (long)img->ny ||
        ck >= (long)img->nz)
        return 0;
    double d2 = w->dist[solver_volume_index(img, (size_t)ci, (size_t)cj, (size_t)ck)];
    if (d2 >= (float)BIG * 0.5f || sqrt(d2) - r_open > o->max_skin_mm)
        return 0;
    double ijk[3] = {cijk[0], cijk[1], cijk[2]};
    solver_volume_to_world(img, ijk, out->c);
    out->diameter_mm = 2 * R;
    out->fit_rms_mm = rms;
    out->voxels = c->count;
    return 1;
}

static int cmp_capsule(const void *a, const void *b)
{
    const solver_capsule *x = a, *y = b;
    if (x->c[2] != y->c[2])
        return x->c[2] < y->c[2] ? -1 : 1;
    if (x->c[0] != y->c[0])
        return x->c[0] < y->c[0] ? -1 : 1;
    return 0;
}

/* Builds fg, the eroded body and dist (squared mm to the eroded body). */
static int body_open(const solver_volume *img, detect_ws *w, double r_open)
{
    size_t n = img->nx * img->ny * img->nz;
    double t = otsu(img);
    for (size_t i = 0; i < n; i++)
        w->fg[i] = img->data[i] > t;
    memset(w->mask, 0, n);
    flood_outside(img, w->fg, w->mask, w->queue);
    int rc = edt(img, w->mask, w->dist); /* to the outside */
    if (rc != SOLVER_OK)
        return rc;
    double r2 = r_open * r_open;
    for (size_t i = 0; i < n; i++)
        w->mask[i] = !w->mask[i] && w->dist[i] > r2; /* eroded body */
    return edt(img, w->mask, w->dist);
}

int solver_capsules_detect(const solver_volume *img, const solver_capsule_opts *o,
                           solver_capsule *out, size_t cap, solver_error *err)
{
    solver_capsule_opts def;
    if (!o) {
        solver_capsule_opts_init(&def);
        o = &def;
    }
    if (!img || !img->data || (!out && cap)) {
        set_err(err, "capsules: %s%.0f", "no volume", 0);
        return SOLVER_EINVAL;
    }
    if (!(o->diameter_mm > 0 && o->diameter_mm < 1000) ||
        !(o->tolerance >= 0 && o->tolerance < 1) || !(o->max_skin_mm >= 0)) {
        set_err(err, "capsules: %s (diameter %g mm)", "bad options", o->diameter_mm);
        return SOLVER_EINVAL;
    }
    size_t n = img->nx * img->ny * img->nz;
    if (n >= UINT32_MAX) {
        set_err(err, "capsules: %s (%.0f voxels)", "volume too large", (double)n);
        return SOLVER_EINVAL;
    }
    for (int a = 0; a < 3; a++)
        if (!(img->spacing[a] > 0)) {
            set_err(err, "capsules: %s %.0f", "zero voxel size along axis", a);
            return SOLVER_EINVAL;
        }
    detect_ws w = {calloc(n, 1), calloc(n, 1), malloc(n * sizeof(float)),
                   malloc(n * sizeof(uint32_t)), malloc(img->nz * sizeof(section))};
    int rc = SOLVER_ENOMEM;
    solver_capsule *found = NULL;
    size_t nfound = 0, capf = 0;
    if (!w.fg || !w.mask || !w.dist || !w.queue || !w.sec)
        goto nomem;
    /* a ball a little larger than any accepted capsule cannot fit inside one */
    double r_open = 0.5 * o->diameter_mm * (1 + o->tolerance);
    rc = body_open(img, &w, r_open);
    if (rc != SOLVER_OK)
        goto nomem;
    double r2 = r_open * r_open;
    for (size_t i = 0; i < n; i++)
        w.mask[i] = w.fg[i] && w.dist[i] > r2; /* bright, not in the opened body */
    /* the brightness bar: the median of the body's foreground */
    for (size_t i = 0; i < n; i++)
        w.fg[i] = w.fg[i] && !w.mask[i];
    double body_median = masked_median(img, w.fg);
    for (size_t x = 0; x < n; x++) {
        if (w.mask[x] != 1)
            continue;
        comp c;
        grow(img, &w, x, &c);
        solver_capsule cs;
        if (!judge(img, o, &w, &c, body_median, r_open, &cs))
            continue;
        if (nfound == capf) {
            size_t nc = capf ? 2 * capf : 16;
            solver_capsule *g = realloc(found, nc * sizeof *g);
            if (!g)
                goto nomem;
            found = g;
            capf = nc;
        }
        found[nfound++] = cs;
    }
    if (nfound)
        qsort(found, nfound, sizeof *found, cmp_capsule);
    for (size_t i = 0; i < nfound && i < cap; i++)
        out[i] = found[i];
    free(found);
    ws_free(&w);
    return nfound > (size_t)INT32_MAX ? INT32_MAX : (int)nfound;

nomem:
    set_err(err, "capsules: %s for %.0f voxels", "out of memory", (double)n);
    free(found);
    ws_free(&w);
    return SOLVER_ENOMEM;
}

/* Nearest body-surface point to p over the body mask in (nonzero = body). */
static int snap_mask(const solver_volume *g, const uint8_t *in, double p[3])
{
    size_t nx = g->nx, ny = g->ny, nz = g->nz;
    double best = INFINITY, bp[3] = {0, 0, 0};
    static const int off[6][3] = {{-1, 0, 0}, {1, 0, 0},  {0, -1, 0},
                                  {0, 1, 0},  {0, 0, -1}, {0, 0, 1}};
    for (size_t k = 0; k < nz; k++)
        for (size_t j = 0; j < ny; j++)
            for (size_t i = 0; i < nx; i++) {
                if (!in[solver_volume_index(g, i, j, k)])
                    continue;
                /* each face towards a non-body neighbour is a piece of skin */
                for (int f = 0; f < 6; f++) {
                    long a = (long)i + off[f][0], b = (long)j + off[f][1], c = (long)k + off[f][2];
                    if (a < 0 || b < 0 || c < 0 || a >= (long)nx || b >= (long)ny || c >= (long)nz)
                        continue;
                    if (in[solver_volume_index(g, (size_t)a, (size_t)b, (size_t)c)])
                        continue;
                    double ijk[3] = {(double)i + 0.5 * off[f][0], (double)j + 0.5 * off[f][1],
                                     (double)k + 0.5 * off[f][2]},
                           w[3];
                    solver_volume_to_world(g, ijk, w);
                    double d = (w[0] - p[0]) * (w[0] - p[0]) + (w[1] - p[1]) * (w[1] - p[1]) +
                               (w[2] - p[2]) * (w[2] - p[2]);
                    if (d < best) {
                        best = d;
                        memcpy(bp, w, sizeof bp);
                    }
                }
            }
    if (!isfinite(best))
        return SOLVER_EMISSING;
    memcpy(p, bp, sizeof bp);
    return SOLVER_OK;
}

int solver_snap_to_skin(const solver_volume *img, const solver_volume *labels, double p[3])
{
    const solver_volume *g = labels ? labels : img;
    if (!g || !g->data || !p || !isfinite(p[0]) || !isfinite(p[1]) || !isfinite(p[2]))
        return SOLVER_EINVAL;
    size_t n = g->nx * g->ny * g->nz;
    if (n >= UINT32_MAX)
        return SOLVER_EINVAL;
    uint8_t *in = calloc(n, 1), *fg = NULL;
    uint32_t *queue = NULL;
    int rc = SOLVER_ENOMEM;
    if (!in)
        goto fail;
    if (labels) {
        for (size_t i = 0; i < n; i++)
            in[i] = labels->data[i] != 0 && !isnan(labels->data[i]);
    } else {
        /* the body as the detector sees it: above threshold, holes filled */
        fg = calloc(n, 1);
        queue = malloc(n * sizeof *queue);
        if (!fg || !queue)
            goto fail;
        double t = otsu(img);
        for (size_t i = 0; i < n; i++)
            fg[i] = img->data[i] > t;
        memset(in, 0, n);
        flood_outside(img, fg, in, queue);
        for (size_t i = 0; i < n; i++)
            in[i] = !in[i];
    }
    rc = snap_mask(g, in, p);
fail:
    free(queue);
    free(fg);
    free(in);
    return rc;
}
