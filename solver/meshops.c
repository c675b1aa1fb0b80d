/* meshops.c - topology, volume, smoothing, decimation and components of triangle surfaces
 * (see meshops.h).
 *
 * DESIGN. Everything is built from two flat structures made per call: an open-addressing hash
 * of undirected edges (key = lower index << 32 | higher index) holding how many triangles use
 * the edge and how many run it upwards, and the vertex -> triangle incidence in compressed rows
 * (start[v] .. start[v + 1] into one array). Decimation keeps its own incidence lists, which
 * grow inside one pool, 128-byte vertex records, and a monotone radix heap of candidate
 * collapses validated lazily by per-vertex stamps: a collapse bumps the stamps of both ends, so
 * every queued candidate that used either is recognised as stale (and dropped while the heap
 * deals a bucket out, or when it comes up). */
#include "solver/meshops.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static void set_err(solver_error *err, const char *fmt, ...)
{
    if (!err)
        return;
    memset(err, 0, sizeof *err);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof err->msg, fmt, ap);
    va_end(ap);
}

/* SOLVER_OK, or SOLVER_EINVAL naming the first triangle with an index >= nv. */
static int check_indices(const solver_mesh *m, solver_error *err)
{
    for (size_t i = 0; i < 3 * m->nt; i++)
        if (m->t[i] >= m->nv) {
            set_err(err, "triangle %zu: vertex index %u >= %zu vertices", i / 3, m->t[i], m->nv);
            return SOLVER_EINVAL;
        }
    return SOLVER_OK;
}

/* ---- edge hash ---- */

typedef struct edge_hash {
    uint64_t *keys; /* UINT64_MAX = empty */
    uint32_t *count, *up;
    size_t cap, n;
} edge_hash;

static uint64_t mix64(uint64_t k)
{
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    k *= 0xc4ceb9fe1a85ec53ULL;
    k ^= k >> 33;
    return k;
}

static void edges_fini(edge_hash *h)
{
    free(h->keys);
    free(h->count);
    free(h->up);
    memset(h, 0, sizeof *h);
}

/* Every edge of every non-degenerate triangle. Returns 0 or -1 (out of memory). */
static int edges_build(const solver_mesh *m, edge_hash *h)
{
    memset(h, 0, sizeof *h);
    size_t cap = 16;
    while (cap < 3 * m->nt + 16)
        cap *= 2;
    h->keys = malloc(cap * sizeof *h->keys);
    h->count = calloc(cap, sizeof *h->count);
    h->up = calloc(cap, sizeof *h->up);
    if (!h->keys || !h->count || !h->up) {
        edges_fini(h);
        return -1;
    }
    memset(h->keys, 0xff, cap * sizeof *h->keys);
    h->cap = cap;
    for (size_t t = 0; t < m->nt; t++) {
        const uint32_t *v = m->t + 3 * t;
        if (v[0] == v[1] || v[1] == v[2] || v[2] == v[0])
            continue;
        for (int e = 0; e < 3; e++) {
            uint32_t a = v[e], b = v[(e + 1) % 3];
            uint64_t key = a < b ? (uint64_t)a << 32 | b : (uint64_t)b << 32 | a;
            size_t i = (size_t)mix64(key) & (cap - 1);
            while (h->keys[i] != UINT64_MAX && h->keys[i] != key)
                i = (i + 1) & (cap - 1);
            if (h->keys[i] == UINT64_MAX) {
                h->keys[i] = key;
                h->n++;
            }
            h->count[i]++;
            h->up[i] += a < b;
        }
    }
    return 0;
}

/* ---- vertex -> triangle incidence ---- */

typedef struct vt_rows {
    size_t *start; /* nv + 1 */
    uint32_t *tri; /* start[nv] entries */
} vt_rows;

/* Safe to call twice: a failed build already released. */
static void rows_fini(vt_rows *r)
{
    free(r->start);
    free(r->tri);
    r->start = NULL;
    r->tri = NULL;
}

static int rows_build(const solver_mesh *m, vt_rows *r)
{
    r->start = calloc(m->nv + 1, sizeof *r->start);
    r->tri = malloc((3 * m->nt + 1) * sizeof *r->tri);
    if (!r->start || !r->tri) {
        rows_fini(r);
        return -1;
    }
    for (size_t i = 0; i < 3 * m->nt; i++)
        r->start[m->t[i] + 1]++;
    for (size_t v = 0; v < m->nv; v++)
        r->start[v + 1] += r->start[v];
    size_t *fill = malloc((m->nv + 1) * sizeof *fill);
    if (!fill) {
        rows_fini(r);
        return -1;
    }
    memcpy(fill, r->start, (m->nv + 1) * sizeof *fill);
    for (size_t i = 0; i < 3 * m->nt; i++) {
        uint32_t v = m->t[i];
        /* A degenerate triangle lists a repeated vertex once per corner; harmless. */
        r->tri[fill[v]++] = (uint32_t)(i / 3);
    }
    free(fill);
    return 0;
}

/* ---- union-find ---- */

static uint32_t uf_find(uint32_t *p, uint32_t x)
{
    while (p[x] != x) {
        p[x] = p[p[x]];
        x = p[x];
    }
    return x;
}

static void uf_union(uint32_t *p, uint32_t a, uint32_t b)
{
    a = uf_find(p, a);
    b = uf_find(p, b);
    if (a != b)
        p[a < b ? b : a] = a < b ? a : b;
}

/* Parent array joining the vertices of every triangle, or NULL. */
static uint32_t *components(const solver_mesh *m)
{
    uint32_t *p = malloc((m->nv + 1) * sizeof *p);
    if (!p)
        return NULL;
    for (size_t v = 0; v < m->nv; v++)
        p[v] = (uint32_t)v;
    for (size_t t = 0; t < m->nt; t++) {
        uf_union(p, m->t[3 * t], m->t[3 * t + 1]);
        uf_union(p, m->t[3 * t], m->t[3 * t + 2]);
    }
    return p;
}

/* ---- topology ---- */

/* Whether the triangles around v form one fan: the edges opposite v (its link) are connected.
 * buf has room for 2 * (number of incident triangles) link vertices. */
static int vertex_is_fan(const solver_mesh *m, const vt_rows *r, uint32_t v, uint32_t *lv,
                         uint32_t *lp)
{
    size_t n = 0;
    for (size_t i = r->start[v]; i < r->start[v + 1]; i++) {
        const uint32_t *t = m->t + 3 * r->tri[i];
        if (t[0] == t[1] || t[1] == t[2] || t[2] == t[0])
            continue;
        int c = t[0] == v ? 0 : t[1] == v ? 1 : 2;
        uint32_t ab[2] = {t[(c + 1) % 3], t[(c + 2) % 3]}, id[2];
        for (int k = 0; k < 2; k++) {
            size_t j = 0;
            while (j < n && lv[j] != ab[k])
                j++;
            if (j == n) {
                lv[n] = ab[k];
                lp[n] = (uint32_t)n;
                n++;
            }
            id[k] = (uint32_t)j;
        }
        uf_union(lp, id[0], id[1]);
    }
    for (size_t j = 1; j < n; j++)
        if (uf_find(lp, (uint32_t)j) != uf_find(lp, 0))
            return 0;
    return 1;
}

static size_t nonfan_vertices(const solver_mesh *m, const vt_rows *r, int *enomem)
{
    size_t most = 0, bad = 0;
    for (size_t v = 0; v < m->nv; v++)
        if (r->start[v + 1] - r->start[v] > most)
            most = r->start[v + 1] - r->start[v];
    uint32_t *lv = malloc((2 * most + 1) * sizeof *lv), *lp = malloc((2 * most + 1) * sizeof *lp);
    if (!lv || !lp) {
        *enomem = 1;
        free(lv);
        free(lp);
        return 0;
    }
    for (size_t v = 0; v < m->nv; v++)
        if (r->start[v + 1] > r->start[v] && !vertex_is_fan(m, r, (uint32_t)v, lv, lp))
            bad++;
    free(lv);
    free(lp);
    return bad;
}

int solver_mesh_topology(const solver_mesh *m, solver_mesh_topo *out)
{
    if (check_indices(m, NULL) != SOLVER_OK)
        return SOLVER_EINVAL;
    solver_mesh_topo o;
    memset(&o, 0, sizeof o);
    edge_hash h;
    vt_rows r = {0};
    uint32_t *uf = NULL;
    int rc = SOLVER_ENOMEM, enomem = 0;
    if (edges_build(m, &h) != 0)
        return SOLVER_ENOMEM;
    if (rows_build(m, &r) != 0 || !(uf = components(m)))
        goto fail;
    for (size_t i = 0; i < h.cap; i++) {
        if (h.keys[i] == UINT64_MAX)
            continue;
        if (h.count[i] == 1)
            o.boundary_edges++;
        else if (h.count[i] > 2)
            o.nonmanifold_edges++;
        else if (h.up[i] != 1)
            o.misoriented_edges++;
    }
    for (size_t t = 0; t < m->nt; t++) {
        const uint32_t *v = m->t + 3 * t;
        if (v[0] == v[1] || v[1] == v[2] || v[2] == v[0])
            o.nonmanifold_edges++;
    }
    size_t used = 0;
    for (size_t v = 0; v < m->nv; v++)
        if (r.start[v + 1] > r.start[v]) {
            used++;
            if (uf_find(uf, (uint32_t)v) == v)
                o.components++;
        }
    size_t nonfan = nonfan_vertices(m, &r, &enomem);
    if (enomem)
        goto fail;
    o.euler = (long)used - (long)h.n + (long)m->nt;
    o.closed = m->nt > 0 && o.boundary_edges == 0;
    o.manifold = o.nonmanifold_edges == 0 && nonfan == 0;
    o.oriented = o.misoriented_edges == 0;
    *out = o;
    rc = SOLVER_OK;
fail:
    free(uf);
    rows_fini(&r);
    edges_fini(&h);
    return rc;
}

/* ---- measures ---- */

static void tri_cross(const solver_mesh *m, size_t t, double n[3])
{
    const double *a = m->v + 3 * m->t[3 * t], *b = m->v + 3 * m->t[3 * t + 1],
                 *c = m->v + 3 * m->t[3 * t + 2];
    double u[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    double w[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
    n[0] = u[1] * w[2] - u[2] * w[1];
    n[1] = u[2] * w[0] - u[0] * w[2];
    n[2] = u[0] * w[1] - u[1] * w[0];
}

double solver_mesh_volume(const solver_mesh *m)
{
    /* Relative to the first vertex, which keeps the sum well conditioned far from the origin. */
    if (!m->nv)
        return 0;
    const double *o = m->v;
    double s = 0;
    for (size_t t = 0; t < m->nt; t++) {
        const double *a = m->v + 3 * m->t[3 * t], *b = m->v + 3 * m->t[3 * t + 1],
                     *c = m->v + 3 * m->t[3 * t + 2];
        double p[3] = {a[0] - o[0], a[1] - o[1], a[2] - o[2]};
        double q[3] = {b[0] - o[0], b[1] - o[1], b[2] - o[2]};
        double r[3] = {c[0] - o[0], c[1] - o[1], c[2] - o[2]};
        s += p[0] * (q[1] * r[2] - q[2] * r[1]) - p[1] * (q[0] * r[2] - q[2] * r[0]) +
             p[2] * (q[0] * r[1] - q[1] * r[0]);
    }
    return s / 6;
}

double solver_mesh_area(const solver_mesh *m)
{
    double s = 0, n[3];
    for (size_t t = 0; t < m->nt; t++) {
        tri_cross(m, t, n);
        s += sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    }
    return s / 2;
}

/* ---- fixed vertices: on an edge not shared by exactly two triangles ---- */

static uint8_t *fixed_vertices(const solver_mesh *m)
{
    uint8_t *f = calloc(m->nv + 1, 1);
    edge_hash h;
    if (!f || edges_build(m, &h) != 0) {
        free(f);
        return NULL;
    }
    for (size_t i = 0; i < h.cap; i++)
        if (h.keys[i] != UINT64_MAX && h.count[i] != 2) {
            f[h.keys[i] >> 32] = 1;
            f[h.keys[i] & 0xffffffffu] = 1;
        }
    for (size_t t = 0; t < m->nt; t++) {
        const uint32_t *v = m->t + 3 * t;
        if (v[0] == v[1] || v[1] == v[2] || v[2] == v[0])
            f[v[0]] = f[v[1]] = f[v[2]] = 1;
    }
    edges_fini(&h);
    return f;
}

/* ---- smoothing ---- */

/* Unique neighbours of every vertex in compressed rows. */
static int neighbours_build(const solver_mesh *m, const vt_rows *r, size_t **start_out,
                            uint32_t **nb_out)
{
    size_t *start = calloc(m->nv + 1, sizeof *start);
    uint32_t *nb = malloc((2 * 3 * m->nt + 1) * sizeof *nb);
    uint32_t *seen = malloc((m->nv + 1) * sizeof *seen);
    if (!start || !nb || !seen)
        goto fail;
    for (size_t v = 0; v < m->nv; v++)
        seen[v] = UINT32_MAX;
    size_t n = 0;
    for (size_t v = 0; v < m->nv; v++) {
        start[v] = n;
        for (size_t i = r->start[v]; i < r->start[v + 1]; i++) {
            const uint32_t *t = m->t + 3 * r->tri[i];
            for (int k = 0; k < 3; k++)
                if (t[k] != v && seen[t[k]] != v) {
                    seen[t[k]] = (uint32_t)v;
                    nb[n++] = t[k];
                }
        }
    }
    start[m->nv] = n;
    free(seen);
    *start_out = start;
    *nb_out = nb;
    return 0;
fail:
    free(start);
    free(nb);
    free(seen);
    return -1;
}

static void umbrella_step(solver_mesh *m, const size_t *start, const uint32_t *nb,
                          const uint8_t *fixed, double f, double *d)
{
    for (size_t v = 0; v < m->nv; v++) {
        double *dv = d + 3 * v;
        dv[0] = dv[1] = dv[2] = 0;
        size_t n = start[v + 1] - start[v];
        if (!n || fixed[v])
            continue;
        for (size_t i = start[v]; i < start[v + 1]; i++)
            for (int k = 0; k < 3; k++)
                dv[k] += m->v[3 * nb[i] + k];
        for (int k = 0; k < 3; k++)
            dv[k] = f * (dv[k] / (double)n - m->v[3 * v + k]);
    }
    for (size_t i = 0; i < 3 * m->nv; i++)
        m->v[i] += d[i];
}

int solver_mesh_smooth(solver_mesh *m, int iterations, solver_error *err)
{
    if (iterations < 0) {
        set_err(err, "smoothing iterations %d < 0", iterations);
        return SOLVER_EINVAL;
    }
    int rc = check_indices(m, err);
    if (rc != SOLVER_OK || iterations == 0 || m->nt == 0)
        return rc;
    rc = SOLVER_ENOMEM;
    vt_rows r = {0};
    size_t *start = NULL;
    uint32_t *nb = NULL;
    uint8_t *fixed = NULL;
    double *d = NULL;
    if (rows_build(m, &r) != 0 || neighbours_build(m, &r, &start, &nb) != 0 ||
        !(fixed = fixed_vertices(m)) || !(d = malloc((3 * m->nv + 1) * sizeof *d))) {
        set_err(err, "out of memory smoothing %zu vertices", m->nv);
        goto fail;
    }
    for (int it = 0; it < iterations; it++) {
        umbrella_step(m, start, nb, fixed, 0.5, d);
        umbrella_step(m, start, nb, fixed, -0.53, d);
    }
    rc = SOLVER_OK;
fail:
    free(d);
    free(fixed);
    free(nb);
    free(start);
    rows_fini(&r);
    return rc;
}

/* ---- compaction ---- */

/* Keeps the triangles with keep[t] (all when keep is NULL) that have three distinct vertices,
 * then the vertices they use, in order. Returns the number of vertices removed or -1 when out of
 * memory (mesh unchanged). */
static long compact(solver_mesh *m, const uint8_t *keep)
{
    uint32_t *map = malloc((m->nv + 1) * sizeof *map);
    if (!map)
        return -1;
    for (size_t v = 0; v < m->nv; v++)
        map[v] = UINT32_MAX;
    size_t nt = 0;
    for (size_t t = 0; t < m->nt; t++) {
        const uint32_t *s = m->t + 3 * t;
        if ((keep && !keep[t]) || s[0] == s[1] || s[1] == s[2] || s[2] == s[0])
            continue;
        uint32_t a = s[0], b = s[1], c = s[2];
        uint32_t *d = m->t + 3 * nt++;
        d[0] = a;
        d[1] = b;
        d[2] = c;
        map[a] = map[b] = map[c] = 0;
    }
    size_t nv = 0;
    for (size_t v = 0; v < m->nv; v++)
        if (map[v] == 0) {
            map[v] = (uint32_t)nv;
            memmove(m->v + 3 * nv, m->v + 3 * v, 3 * sizeof *m->v);
            nv++;
        }
    for (size_t i = 0; i < 3 * nt; i++)
        m->t[i] = map[m->t[i]];
    long removed = (long)(m->nv - nv);
    m->nv = nv;
    m->nt = nt;
    free(map);
    return removed;
}

long solver_mesh_compact(solver_mesh *m)
{
    if (check_indices(m, NULL) != SOLVER_OK)
        return SOLVER_EINVAL;
    long n = compact(m, NULL);
    return n < 0 ? SOLVER_ENOMEM : n;
}

long solver_mesh_keep_largest(solver_mesh *m)
{
    if (check_indices(m, NULL) != SOLVER_OK)
        return SOLVER_EINVAL;
    if (m->nt == 0)
        return 0;
    long rc = SOLVER_ENOMEM;
    uint32_t *uf = components(m);
    size_t *count = calloc(m->nv + 1, sizeof *count);
    uint8_t *keep = malloc(m->nt);
    if (!uf || !count || !keep)
        goto fail;
    uint32_t best = 0;
    for (size_t t = 0; t < m->nt; t++) {
        uint32_t c = uf_find(uf, m->t[3 * t]);
        if (++count[c] > count[best] || (count[c] == count[best] && c < best))
            best = c;
    }
    size_t removed = 0;
    for (size_t t = 0; t < m->nt; t++) {
        keep[t] = uf_find(uf, m->t[3 * t]) == best;
        removed += !keep[t];
    }
    if (removed && compact(m, keep) < 0)
        goto fail;
    rc = (long)removed;
fail:
    free(keep);
    free(count);
    free(uf);
    return rc;
}

/* ---- decimation ---- */

/* A candidate collapse. key orders the queue: the bits of the cost as a float, which for costs
 * >= 0 sort as the costs do. */
typedef struct dq_item {
    uint32_t key;
    uint32_t u, v;   /* u is kept, v removed */
    uint32_t su, sv; /* their stamps when queued */
} dq_item;

typedef struct dq_bucket {
    dq_item *a;
    size_t n, cap;
} dq_bucket;

/* The queue is a monotone radix heap: bucket 0 holds keys equal to the last key popped (last),
 * bucket i > 0 the keys whose highest bit differing from last is bit i - 1. A pop that finds
 * bucket 0 empty takes the lowest non-empty bucket, makes its least key the new last and deals
 * the bucket out again into lower ones; an item moves down at most 32 times in its life, always
 * through flat arrays, so stale items cost a few copies instead of a sift through a heap of
 * millions. Keys below last (a collapse can make a neighbouring edge cheaper than the one just
 * done) are queued at last, i.e. next. */
#define DQ_DROP_BITS 16
#define DQ_BUCKETS (33 - DQ_DROP_BITS)

#if defined(__GNUC__) || defined(__clang__)
#define PREFETCH(p) __builtin_prefetch(p)
#else
#define PREFETCH(p) ((void)(p))
#endif

/* Everything the collapse loop reads about a vertex, in two cache lines: the first holds what
 * the manifold and shape checks read of every neighbour, the second most of the quadric. */
typedef struct dvert {
    double p[3];     /* working position */
    uint32_t stamp;  /* bumped whenever the vertex moves, merges or dies */
    uint32_t val;    /* live triangles at the vertex */
    uint32_t ls;     /* start of its triangle list in the pool */
    uint32_t ll, lc; /* length and capacity of that list */
    uint32_t mark;   /* scratch */
    double q[10];    /* quadric: a11 a12 a13 a22 a23 a33 b1 b2 b3 c */
} dvert;
_Static_assert(sizeof(dvert) == 128, "a vertex record is two cache lines");

#define DEAD_TRI UINT32_MAX /* first corner of a collapsed triangle */

typedef struct deci {
    size_t nv, nt, alive;
    void *vraw;  /* allocation holding vx */
    dvert *vx;   /* nv records, 64-byte aligned */
    uint32_t *t; /* 3 * nt working triangles */
    uint32_t gen;
    uint8_t *fixed;
    uint32_t *pool; /* incident triangles of every vertex (fewer than 2^32 entries) */
    size_t pool_n, pool_cap;
    dq_bucket dq[DQ_BUCKETS];
    uint32_t dq_last;
    dq_bucket refused; /* popped while current but not allowed then */
    double tie;        /* weight of the squared edge length in the cost */
} deci;

static void deci_fini(deci *d)
{
    free(d->vraw);
    free(d->t);
    free(d->fixed);
    free(d->pool);
    for (int i = 0; i < DQ_BUCKETS; i++)
        free(d->dq[i].a);
    free(d->refused.a);
}

static int bucket_add(dq_bucket *b, dq_item it)
{
    if (b->n == b->cap) {
        size_t cap = b->cap ? 2 * b->cap : 256;
        dq_item *a = realloc(b->a, cap * sizeof *a);
        if (!a)
            return -1;
        b->a = a;
        b->cap = cap;
    }
    b->a[b->n++] = it;
    return 0;
}

/* 1 + the index of the highest bit set in x, 0 for 0. */
static int bit_length(uint32_t x)
{
#if defined(__GNUC__) || defined(__clang__)
    return x ? 32 - __builtin_clz(x) : 0;
#else
    int n = 0;
    while (x) {
        x >>= 1;
        n++;
    }
    return n;
#endif
}

/* The cost rounded down to 7 significant bits (steps under 0.8 %): collapses whose costs agree
 * that closely are taken as equal, so they leave the queue in batches whose records can be
 * fetched ahead. */
static uint32_t cost_key(double cost)
{
    float f = (float)cost;
    uint32_t k;
    memcpy(&k, &f, sizeof k);
    return k >> DQ_DROP_BITS;
}

/* Whether neither end has changed (moved, merged or died) since it was queued. */
static int dq_current(const deci *d, const dq_item *it)
{
    return d->vx[it->u].stamp == it->su && d->vx[it->v].stamp == it->sv;
}

static int dq_push(deci *d, dq_item it)
{
    if (it.key < d->dq_last)
        it.key = d->dq_last;
    return bucket_add(&d->dq[bit_length(it.key ^ d->dq_last)], it);
}

/* The least item into *out: 1, or 0 when the queue is empty, or -1 when out of memory. */
static int dq_pop(deci *d, dq_item *out)
{
    if (!d->dq[0].n) {
        int i = 1;
        while (i < DQ_BUCKETS && !d->dq[i].n)
            i++;
        if (i == DQ_BUCKETS)
            return 0;
        dq_bucket *b = &d->dq[i];
        uint32_t least = UINT32_MAX;
        for (size_t k = 0; k < b->n; k++)
            if (b->a[k].key < least)
                least = b->a[k].key;
        d->dq_last = least;
        /* Every item lands in a bucket below i: it shares bits i - 1 and up with least. Stale
         * items are dropped here, in a loop whose stamp look-ups do not wait on each other. */
        for (size_t k = 0; k < b->n; k++) {
            if (k + 8 < b->n) {
                PREFETCH(&d->vx[b->a[k + 8].u].stamp);
                PREFETCH(&d->vx[b->a[k + 8].v].stamp);
            }
            if (dq_current(d, b->a + k) &&
                bucket_add(&d->dq[bit_length(b->a[k].key ^ least)], b->a[k]) != 0)
                return -1;
        }
        b->n = 0;
        if (!d->dq[0].n)
            return dq_pop(d, out);
    }
    *out = d->dq[0].a[--d->dq[0].n];
    return 1;
}

static int list_push(deci *d, uint32_t x, uint32_t t)
{
    dvert *r = d->vx + x;
    if (r->ll == r->lc) {
        size_t cap = 2 * (size_t)r->lc + 4;
        if (d->pool_n + cap > UINT32_MAX)
            return -1;
        if (d->pool_n + cap > d->pool_cap) {
            size_t pc = 2 * d->pool_cap + cap;
            uint32_t *p = realloc(d->pool, pc * sizeof *p);
            if (!p)
                return -1;
            d->pool = p;
            d->pool_cap = pc;
        }
        memcpy(d->pool + d->pool_n, d->pool + r->ls, r->ll * sizeof *d->pool);
        r->ls = (uint32_t)d->pool_n;
        r->lc = (uint32_t)cap;
        d->pool_n += cap;
    }
    d->pool[r->ls + r->ll++] = t;
    return 0;
}

static double quad_err(const double *q, const double *x)
{
    return q[0] * x[0] * x[0] + q[3] * x[1] * x[1] + q[5] * x[2] * x[2] +
           2 * (q[1] * x[0] * x[1] + q[2] * x[0] * x[2] + q[4] * x[1] * x[2]) +
           2 * (q[6] * x[0] + q[7] * x[1] + q[8] * x[2]) + q[9];
}

/* A x for the 3x3 symmetric part of q. */
static void quad_mul(const double *q, const double *x, double *y)
{
    y[0] = q[0] * x[0] + q[1] * x[1] + q[2] * x[2];
    y[1] = q[1] * x[0] + q[3] * x[1] + q[4] * x[2];
    y[2] = q[2] * x[0] + q[4] * x[1] + q[5] * x[2];
}

/* Where the merged vertex of edge (u, v) goes and what it costs: the least-error point of the
 * summed quadric when it is well defined and near the edge, else the best point on the edge. */
static double edge_target(const deci *d, uint32_t u, uint32_t v, double p[3])
{
    const dvert *ru = d->vx + u, *rv = d->vx + v;
    double q[10];
    for (int k = 0; k < 10; k++)
        q[k] = ru->q[k] + rv->q[k];
    const double *a = ru->p, *b = rv->p;
    double e[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
    double len2 = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
    /* Best point on the segment a + s e. */
    double ae[3], ee[3];
    quad_mul(q, a, ae);
    quad_mul(q, e, ee);
    double den = e[0] * ee[0] + e[1] * ee[1] + e[2] * ee[2];
    double num = e[0] * (ae[0] + q[6]) + e[1] * (ae[1] + q[7]) + e[2] * (ae[2] + q[8]);
    double s = den > 0 ? -num / den : 0.5;
    s = s < 0 ? 0 : s > 1 ? 1 : s;
    for (int k = 0; k < 3; k++)
        p[k] = a[k] + s * e[k];
    double best = quad_err(q, p);
    /* The free optimum, A x = -b, by cofactors when A is well conditioned. */
    double c0 = q[3] * q[5] - q[4] * q[4], c1 = q[2] * q[4] - q[1] * q[5],
           c2 = q[1] * q[4] - q[2] * q[3];
    double det = q[0] * c0 + q[1] * c1 + q[2] * c2, tr = q[0] + q[3] + q[5];
    if (tr > 0 && fabs(det) > 1e-6 * tr * tr * tr) {
        double inv[9] = {c0,
                         c1,
                         c2,
                         c1,
                         q[0] * q[5] - q[2] * q[2],
                         q[1] * q[2] - q[0] * q[4],
                         c2,
                         q[1] * q[2] - q[0] * q[4],
                         q[0] * q[3] - q[1] * q[1]};
        double x[3];
        for (int r = 0; r < 3; r++)
            x[r] = -(inv[3 * r] * q[6] + inv[3 * r + 1] * q[7] + inv[3 * r + 2] * q[8]) / det;
        double m2 = 0;
        for (int k = 0; k < 3; k++)
            m2 += (x[k] - 0.5 * (a[k] + b[k])) * (x[k] - 0.5 * (a[k] + b[k]));
        double ex = quad_err(q, x);
        if (m2 <= len2 && ex < best) {
            memcpy(p, x, sizeof x);
            best = ex;
        }
    }
    return (best > 0 ? best : 0) + d->tie * len2;
}

static int queue_edge(deci *d, uint32_t u, uint32_t v)
{
    double p[3];
    dq_item it = {cost_key(edge_target(d, u, v, p)), u, v, d->vx[u].stamp, d->vx[v].stamp};
    return dq_push(d, it);
}

static int tri_has(const uint32_t *t, uint32_t x) { return t[0] == x || t[1] == x || t[2] == x; }

/* The triangles listed at x, dead ones included (tv[0] == DEAD_TRI). */
static const uint32_t *list_of(const deci *d, uint32_t x) { return d->pool + d->vx[x].ls; }

/* Marks (mark = gen) the neighbours of x through its live triangles. */
static void mark_ring(deci *d, uint32_t x, uint32_t gen)
{
    const uint32_t *l = list_of(d, x);
    for (size_t i = 0; i < d->vx[x].ll; i++) {
        const uint32_t *tv = d->t + 3 * (size_t)l[i];
        if (tv[0] == DEAD_TRI)
            continue;
        for (int k = 0; k < 3; k++)
            d->vx[tv[k]].mark = gen;
    }
}

/* Whether moving x of every live triangle of x that lacks other to p keeps it well shaped and
 * facing the same way. */
static int fan_survives(const deci *d, uint32_t x, uint32_t other, const double p[3])
{
    const uint32_t *l = list_of(d, x);
    for (size_t i = 0; i < d->vx[x].ll; i++) {
        const uint32_t *tv = d->t + 3 * (size_t)l[i];
        if (tv[0] == DEAD_TRI || tri_has(tv, other))
            continue;
        const double *pt[3], *nw[3];
        for (int k = 0; k < 3; k++) {
            pt[k] = d->vx[tv[k]].p;
            nw[k] = tv[k] == x ? p : pt[k];
        }
        double n0[3], n1[3], l2 = 0;
        for (int pass = 0; pass < 2; pass++) {
            const double *const *c = pass ? nw : pt;
            double e1[3], e2[3], *n = pass ? n1 : n0;
            for (int k = 0; k < 3; k++) {
                e1[k] = c[1][k] - c[0][k];
                e2[k] = c[2][k] - c[0][k];
                if (pass)
                    l2 += e1[k] * e1[k] + e2[k] * e2[k] + (e2[k] - e1[k]) * (e2[k] - e1[k]);
            }
            n[0] = e1[1] * e2[2] - e1[2] * e2[1];
            n[1] = e1[2] * e2[0] - e1[0] * e2[2];
            n[2] = e1[0] * e2[1] - e1[1] * e2[0];
        }
        double a0 = sqrt(n0[0] * n0[0] + n0[1] * n0[1] + n0[2] * n0[2]);
        double a1 = sqrt(n1[0] * n1[0] + n1[1] * n1[1] + n1[2] * n1[2]);
        /* Quality 2 sqrt(3) |n| / sum of squared sides: 1 equilateral, 0 degenerate. */
        if (!(l2 > 0) || 3.4641016151377544 * a1 / l2 < 0.05)
            return 0;
        if (n0[0] * n1[0] + n0[1] * n1[1] + n0[2] * n1[2] < 0.5 * a0 * a1)
            return 0;
    }
    return 1;
}

/* Whether collapsing v into u at p keeps the surface a manifold with sound triangles. */
static int can_collapse(deci *d, uint32_t u, uint32_t v, const double p[3])
{
    if (d->fixed[u] || d->fixed[v])
        return 0;
    uint32_t opp[2];
    size_t nshared = 0;
    const uint32_t *lv = list_of(d, v);
    size_t nlv = d->vx[v].ll;
    for (size_t i = 0; i < nlv; i++) {
        const uint32_t *tv = d->t + 3 * (size_t)lv[i];
        if (tv[0] == DEAD_TRI || !tri_has(tv, u))
            continue;
        if (nshared == 2)
            return 0;
        for (int k = 0; k < 3; k++)
            if (tv[k] != u && tv[k] != v)
                opp[nshared] = tv[k];
        nshared++;
    }
    if (nshared != 2 || opp[0] == opp[1])
        return 0;
    /* An opposite vertex of valence 3 would be left with two coinciding triangles. */
    if (d->vx[opp[0]].val <= 3 || d->vx[opp[1]].val <= 3)
        return 0;
    /* Link condition: u and v have exactly the two opposite vertices as common neighbours. */
    /* u's ring gets mark g, and a common neighbour g + 1 once counted. */
    uint32_t g = d->gen += 2;
    mark_ring(d, u, g);
    size_t common = 0;
    for (size_t i = 0; i < nlv; i++) {
        const uint32_t *tv = d->t + 3 * (size_t)lv[i];
        if (tv[0] == DEAD_TRI)
            continue;
        for (int k = 0; k < 3; k++) {
            dvert *w = d->vx + tv[k];
            if (tv[k] != u && tv[k] != v && w->mark == g) {
                w->mark = g + 1;
                common++;
            }
        }
    }
    if (common != 2)
        return 0;
    return fan_survives(d, u, v, p) && fan_survives(d, v, u, p);
}

static int collapse(deci *d, uint32_t u, uint32_t v, const double p[3])
{
    dvert *ru = d->vx + u, *rv = d->vx + v;
    for (size_t i = 0; i < rv->ll; i++) {
        uint32_t t = d->pool[rv->ls + i];
        uint32_t *tv = d->t + 3 * (size_t)t;
        if (tv[0] == DEAD_TRI)
            continue;
        if (tri_has(tv, u)) {
            for (int k = 0; k < 3; k++)
                d->vx[tv[k]].val--;
            tv[0] = DEAD_TRI;
            d->alive--;
            continue;
        }
        for (int k = 0; k < 3; k++)
            if (tv[k] == v)
                tv[k] = u;
        if (list_push(d, u, t) != 0)
            return -1;
    }
    /* Drop u's dead triangles from its list. */
    size_t n = 0, s = ru->ls;
    for (size_t i = 0; i < ru->ll; i++)
        if (d->t[3 * (size_t)d->pool[s + i]] != DEAD_TRI)
            d->pool[s + n++] = d->pool[s + i];
    ru->ll = ru->val = (uint32_t)n;
    rv->ll = 0;
    memcpy(ru->p, p, sizeof ru->p);
    for (int k = 0; k < 10; k++)
        ru->q[k] += rv->q[k];
    ru->stamp++;
    rv->stamp++; /* every queued collapse of v is stale now */
    uint32_t g = ++d->gen;
    ru->mark = g;
    for (size_t i = 0; i < n; i++) {
        const uint32_t *tv = d->t + 3 * (size_t)d->pool[s + i];
        for (int k = 0; k < 3; k++) {
            dvert *w = d->vx + tv[k];
            if (w->mark != g) {
                w->mark = g;
                if (!d->fixed[tv[k]] && queue_edge(d, u, tv[k]) != 0)
                    return -1;
            }
        }
    }
    return 0;
}

/* Vertices on an edge not used by exactly two live triangles never move (triangles with a
 * repeated vertex were fixed already). Counts each neighbour of x over x's list. Returns 0 or
 * -1 (out of memory). */
static int deci_fix_edges(deci *d)
{
    uint32_t *cnt = malloc((d->nv + 1) * sizeof *cnt);
    if (!cnt)
        return -1;
    for (size_t x = 0; x < d->nv; x++) {
        const uint32_t *l = list_of(d, (uint32_t)x);
        uint32_t g = ++d->gen, nl = d->vx[x].ll;
        for (uint32_t i = 0; i < nl; i++)
            for (int k = 0; k < 3; k++) {
                uint32_t y = d->t[3 * (size_t)l[i] + k];
                if (d->vx[y].mark != g) {
                    d->vx[y].mark = g;
                    cnt[y] = 0;
                }
                cnt[y]++;
            }
        for (uint32_t i = 0; i < nl; i++)
            for (int k = 0; k < 3; k++) {
                uint32_t y = d->t[3 * (size_t)l[i] + k];
                if (y != x && cnt[y] != 2)
                    d->fixed[x] = d->fixed[y] = 1;
            }
    }
    free(cnt);
    return 0;
}

/* The plane quadric of triangle t weighted by its area, added to its corners; returns the
 * length of its first edge. */
static double add_quadric(deci *d, const solver_mesh *m, size_t t)
{
    const uint32_t *tv = m->t + 3 * t;
    double n[3];
    tri_cross(m, t, n);
    double len = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    const double *a = m->v + 3 * tv[0], *b = m->v + 3 * tv[1];
    if (len > 0) {
        double area = len / 2, un[3] = {n[0] / len, n[1] / len, n[2] / len};
        double dd = -(un[0] * a[0] + un[1] * a[1] + un[2] * a[2]);
        double qt[10] = {un[0] * un[0], un[0] * un[1], un[0] * un[2], un[1] * un[1], un[1] * un[2],
                         un[2] * un[2], un[0] * dd,    un[1] * dd,    un[2] * dd,    dd * dd};
        for (int c = 0; c < 3; c++)
            for (int k = 0; k < 10; k++)
                d->vx[tv[c]].q[k] += area * qt[k];
    }
    return sqrt((b[0] - a[0]) * (b[0] - a[0]) + (b[1] - a[1]) * (b[1] - a[1]) +
                (b[2] - a[2]) * (b[2] - a[2]));
}

static int deci_init(deci *d, const solver_mesh *m)
{
    memset(d, 0, sizeof *d);
    size_t nv = m->nv, nt = m->nt;
    d->nv = nv;
    d->nt = nt;
    d->alive = nt;
    /* One spare record so the 64-byte aligned start still leaves nv + 1 of them. */
    d->vraw = calloc(nv + 2, sizeof *d->vx);
    d->t = malloc((3 * nt + 1) * sizeof *d->t);
    d->pool_cap = 2 * 3 * nt + 16;
    d->pool = malloc(d->pool_cap * sizeof *d->pool);
    d->fixed = calloc(nv + 1, 1);
    if (!d->vraw || !d->t || !d->pool || !d->fixed || d->pool_cap > UINT32_MAX)
        return -1;
    d->vx = (dvert *)((char *)d->vraw + (64 - (uintptr_t)d->vraw % 64) % 64);
    for (size_t x = 0; x < nv; x++)
        memcpy(d->vx[x].p, m->v + 3 * x, sizeof d->vx[x].p);
    memcpy(d->t, m->t, 3 * nt * sizeof *d->t);
    /* Lists sized to the initial valence with room to double. */
    for (size_t i = 0; i < 3 * nt; i++)
        d->vx[m->t[i]].lc += 2;
    for (size_t x = 0; x < nv; x++) {
        d->vx[x].ls = (uint32_t)d->pool_n;
        d->pool_n += d->vx[x].lc;
    }
    double elen = 0;
    for (size_t t = 0; t < nt; t++) {
        uint32_t *tv = d->t + 3 * t;
        if (tv[0] == tv[1] || tv[1] == tv[2] || tv[2] == tv[0]) {
            d->fixed[tv[0]] = d->fixed[tv[1]] = d->fixed[tv[2]] = 1;
            tv[0] = DEAD_TRI;
            d->alive--;
            continue;
        }
        elen += add_quadric(d, m, t);
        for (int c = 0; c < 3; c++) {
            dvert *r = d->vx + tv[c];
            d->pool[r->ls + r->ll++] = (uint32_t)t;
            r->val++;
        }
    }
    if (deci_fix_edges(d) != 0)
        return -1;
    /* Ties (flat regions, zero error) go to the shortest edge; the weight scales with the
     * mean edge length so the rule does not depend on units. */
    double l0 = nt ? elen / (double)nt : 1;
    d->tie = 1e-9 * l0 * l0;
    return 0;
}

/* Queues every collapsible edge once (the queue is empty). */
static int queue_all(deci *d)
{
    d->dq_last = 0;
    for (size_t t = 0; t < d->nt; t++) {
        const uint32_t *tv = d->t + 3 * t;
        if (tv[0] == DEAD_TRI)
            continue;
        for (int e = 0; e < 3; e++) {
            uint32_t a = tv[e], b = tv[(e + 1) % 3];
            if (a > b || d->fixed[a] || d->fixed[b])
                continue;
            if (queue_edge(d, a, b) != 0)
                return -1;
        }
    }
    return 0;
}

/* Queues again the refused collapses still current (the queue is empty): their cost has not
 * changed, but their neighbourhood may have. */
static int queue_refused(deci *d)
{
    d->dq_last = 0;
    for (size_t i = 0; i < d->refused.n; i++) {
        dq_item it = d->refused.a[i];
        if (dq_current(d, &it) && dq_push(d, it) != 0)
            return -1;
    }
    d->refused.n = 0;
    return 0;
}

/* Fetches what the checks will read for the collapses about to leave bucket 0, in steps that
 * each need the previous one: records eight ahead, their lists four ahead, the triangles of
 * the removed vertex two ahead. */
static void prefetch_ahead(const deci *d)
{
    const dq_bucket *b = d->dq;
    if (b->n > 8) {
        const dq_item *it = b->a + b->n - 8;
        PREFETCH(d->vx + it->u);
        PREFETCH(d->vx + it->v);
    }
    if (b->n > 4) {
        const dq_item *it = b->a + b->n - 4;
        PREFETCH(d->pool + d->vx[it->u].ls);
        PREFETCH(d->pool + d->vx[it->v].ls);
    }
    if (b->n > 2) {
        const dq_item *it = b->a + b->n - 2;
        const dvert *r = d->vx + it->v;
        if (r->stamp == it->sv)
            for (uint32_t i = 0; i < r->ll; i++)
                PREFETCH(d->t + 3 * (size_t)d->pool[r->ls + i]);
    }
}

static int deci_run(deci *d, size_t target)
{
    if (queue_all(d) != 0)
        return -1;
    /* A collapse refused now may become allowed once its neighbourhood changed; a few more
     * rounds over the refused ones pick those up. */
    for (int round = 0; round < 8 && d->alive > target; round++) {
        size_t before = d->alive;
        if (round > 0 && queue_refused(d) != 0)
            return -1;
        dq_item it;
        int got;
        while (d->alive > target && (got = dq_pop(d, &it)) != 0) {
            if (got < 0)
                return -1;
            prefetch_ahead(d);
            if (!dq_current(d, &it))
                continue;
            uint32_t u = it.u, v = it.v;
            double p[3];
            edge_target(d, u, v, p);
            if (!can_collapse(d, u, v, p)) {
                if (bucket_add(&d->refused, it) != 0)
                    return -1;
                continue;
            }
            if (collapse(d, u, v, p) != 0)
                return -1;
        }
        if (d->alive == before)
            break;
    }
    return 0;
}

int solver_mesh_decimate(solver_mesh *m, size_t target_triangles, solver_error *err)
{
    int rc = check_indices(m, err);
    if (rc != SOLVER_OK || m->nt <= target_triangles)
        return rc;
    deci d;
    if (deci_init(&d, m) != 0 || deci_run(&d, target_triangles) != 0) {
        deci_fini(&d);
        set_err(err, "out of memory decimating %zu triangles", m->nt);
        return SOLVER_ENOMEM;
    }
    /* Commit: live triangles and the vertices they use, renumbered in order (the mark fields
     * are free now and become the renumbering). */
    for (size_t x = 0; x < d.nv; x++)
        d.vx[x].mark = UINT32_MAX;
    size_t nt = 0, nv = 0;
    for (size_t t = 0; t < d.nt; t++)
        if (d.t[3 * t] != DEAD_TRI)
            for (int k = 0; k < 3; k++)
                d.vx[d.t[3 * t + k]].mark = 0;
    for (size_t x = 0; x < d.nv; x++)
        if (d.vx[x].mark == 0) {
            d.vx[x].mark = (uint32_t)nv;
            memcpy(m->v + 3 * nv++, d.vx[x].p, 3 * sizeof *m->v);
        }
    for (size_t t = 0; t < d.nt; t++)
        if (d.t[3 * t] != DEAD_TRI) {
            for (int k = 0; k < 3; k++)
                m->t[3 * nt + (size_t)k] = d.vx[d.t[3 * t + k]].mark;
            nt++;
        }
    m->nv = nv;
    m->nt = nt;
    deci_fini(&d);
    return SOLVER_OK;
}
