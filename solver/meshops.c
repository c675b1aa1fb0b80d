/* meshops.c - topology, volume, smoothing, decimation and components of triangle surfaces
 * (see meshops.h).
 *
 * DESIGN. Everything is built from two flat structures made per call: an open-addressing hash
 * of undirected edges (key = lower index << 32 | higher index) holding how many triangles use
 * the edge and how many run it upwards, and the vertex -> triangle incidence in compressed rows
 * (start[v] .. start[v + 1] into one array). Decimation keeps its own incidence lists, which
 * grow inside one pool, and a binary heap of candidate collapses validated lazily by per-vertex
 * stamps: a collapse bumps the stamp of the vertex it keeps, so every queued candidate that used
 * the old vertex is recognised as stale when it comes up. */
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

typedef struct dq_item {
    double cost;
    uint32_t u, v;   /* u is kept, v removed */
    uint32_t su, sv; /* their stamps when queued */
} dq_item;

typedef struct deci {
    size_t nv, nt, alive;
    double *v;   /* 3 * nv working positions */
    uint32_t *t; /* 3 * nt working triangles */
    double *q;   /* 10 * nv quadrics: a11 a12 a13 a22 a23 a33 b1 b2 b3 c */
    uint32_t *stamp, *mark, *mark2;
    uint32_t gen;
    uint8_t *fixed, *vdead, *tdead;
    size_t *ls;        /* list start in pool */
    uint32_t *ll, *lc; /* list length, capacity */
    uint32_t *pool;    /* incident triangles of every vertex */
    size_t pool_n, pool_cap;
    dq_item *heap;
    size_t hn, hcap;
    double tie; /* weight of the squared edge length in the cost */
} deci;

static void deci_fini(deci *d)
{
    free(d->v);
    free(d->t);
    free(d->q);
    free(d->stamp);
    free(d->mark);
    free(d->mark2);
    free(d->fixed);
    free(d->vdead);
    free(d->tdead);
    free(d->ls);
    free(d->ll);
    free(d->lc);
    free(d->pool);
    free(d->heap);
}

/* Room for one more queued collapse. */
static int heap_reserve(deci *d)
{
    if (d->hn < d->hcap)
        return 0;
    size_t cap = d->hcap ? 2 * d->hcap : 1024;
    dq_item *h = realloc(d->heap, cap * sizeof *h);
    if (!h)
        return -1;
    d->heap = h;
    d->hcap = cap;
    return 0;
}

static int heap_push(deci *d, double cost, uint32_t u, uint32_t v)
{
    if (heap_reserve(d) != 0)
        return -1;
    dq_item it = {cost, u, v, d->stamp[u], d->stamp[v]};
    size_t i = d->hn++;
    while (i > 0) {
        size_t p = (i - 1) / 4;
        if (d->heap[p].cost <= cost)
            break;
        d->heap[i] = d->heap[p];
        i = p;
    }
    d->heap[i] = it;
    return 0;
}

/* Puts it at slot i and moves it down to where it belongs among the first n. The heap is 4-ary:
 * half the depth of a binary one, and the four children share cache lines. */
static void sift_down(dq_item *h, size_t n, size_t i, dq_item it)
{
    for (;;) {
        size_t c = 4 * i + 1, end = c + 4 < n ? c + 4 : n;
        if (c >= n)
            break;
        for (size_t k = c + 1; k < end; k++)
            if (h[k].cost < h[c].cost)
                c = k;
        if (h[c].cost >= it.cost)
            break;
        h[i] = h[c];
        i = c;
    }
    h[i] = it;
}

static dq_item heap_pop(deci *d)
{
    dq_item top = d->heap[0], last = d->heap[--d->hn];
    if (d->hn)
        sift_down(d->heap, d->hn, 0, last);
    return top;
}

static int list_push(deci *d, uint32_t x, uint32_t t)
{
    if (d->ll[x] == d->lc[x]) {
        size_t cap = 2 * (size_t)d->lc[x] + 4;
        if (d->pool_n + cap > d->pool_cap) {
            size_t pc = 2 * d->pool_cap + cap;
            uint32_t *p = realloc(d->pool, pc * sizeof *p);
            if (!p)
                return -1;
            d->pool = p;
            d->pool_cap = pc;
        }
        memcpy(d->pool + d->pool_n, d->pool + d->ls[x], d->ll[x] * sizeof *d->pool);
        d->ls[x] = d->pool_n;
        d->lc[x] = (uint32_t)cap;
        d->pool_n += cap;
    }
    d->pool[d->ls[x] + d->ll[x]++] = t;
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
    double q[10];
    for (int k = 0; k < 10; k++)
        q[k] = d->q[10 * u + k] + d->q[10 * v + k];
    const double *a = d->v + 3 * u, *b = d->v + 3 * v;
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
    return heap_push(d, edge_target(d, u, v, p), u, v);
}

static int tri_has(const uint32_t *t, uint32_t x) { return t[0] == x || t[1] == x || t[2] == x; }

static size_t live_count(const deci *d, uint32_t x)
{
    size_t n = 0;
    for (size_t i = 0; i < d->ll[x]; i++)
        n += !d->tdead[d->pool[d->ls[x] + i]];
    return n;
}

/* Marks (mark[] = gen) the neighbours of x through its live triangles. */
static void mark_ring(deci *d, uint32_t x, uint32_t *mark, uint32_t gen)
{
    for (size_t i = 0; i < d->ll[x]; i++) {
        uint32_t t = d->pool[d->ls[x] + i];
        if (d->tdead[t])
            continue;
        for (int k = 0; k < 3; k++)
            mark[d->t[3 * t + k]] = gen;
    }
}

/* Whether moving x of every live triangle of x that lacks other to p keeps it well shaped and
 * facing the same way. */
static int fan_survives(const deci *d, uint32_t x, uint32_t other, const double p[3])
{
    for (size_t i = 0; i < d->ll[x]; i++) {
        uint32_t t = d->pool[d->ls[x] + i];
        const uint32_t *tv = d->t + 3 * t;
        if (d->tdead[t] || tri_has(tv, other))
            continue;
        const double *pt[3], *nw[3];
        for (int k = 0; k < 3; k++) {
            pt[k] = d->v + 3 * tv[k];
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
    for (size_t i = 0; i < d->ll[v]; i++) {
        uint32_t t = d->pool[d->ls[v] + i];
        const uint32_t *tv = d->t + 3 * t;
        if (d->tdead[t] || !tri_has(tv, u))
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
    /* Link condition: u and v have exactly the two opposite vertices as common neighbours. */
    uint32_t g = ++d->gen;
    mark_ring(d, u, d->mark, g);
    size_t common = 0;
    for (size_t i = 0; i < d->ll[v]; i++) {
        uint32_t t = d->pool[d->ls[v] + i];
        if (d->tdead[t])
            continue;
        for (int k = 0; k < 3; k++) {
            uint32_t w = d->t[3 * t + k];
            if (w == u || w == v || d->mark2[w] == g)
                continue;
            d->mark2[w] = g;
            common += d->mark[w] == g;
        }
    }
    if (common != 2)
        return 0;
    /* An opposite vertex of valence 3 would be left with two coinciding triangles. */
    if (live_count(d, opp[0]) <= 3 || live_count(d, opp[1]) <= 3)
        return 0;
    return fan_survives(d, u, v, p) && fan_survives(d, v, u, p);
}

static int collapse(deci *d, uint32_t u, uint32_t v, const double p[3])
{
    for (size_t i = 0; i < d->ll[v]; i++) {
        uint32_t t = d->pool[d->ls[v] + i];
        uint32_t *tv = d->t + 3 * t;
        if (d->tdead[t])
            continue;
        if (tri_has(tv, u)) {
            d->tdead[t] = 1;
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
    size_t n = 0, s = d->ls[u];
    for (size_t i = 0; i < d->ll[u]; i++)
        if (!d->tdead[d->pool[s + i]])
            d->pool[s + n++] = d->pool[s + i];
    d->ll[u] = (uint32_t)n;
    d->ll[v] = 0;
    memcpy(d->v + 3 * u, p, 3 * sizeof *p);
    for (int k = 0; k < 10; k++)
        d->q[10 * u + k] += d->q[10 * v + k];
    d->vdead[v] = 1;
    d->stamp[u]++;
    uint32_t g = ++d->gen;
    d->mark[u] = g;
    for (size_t i = 0; i < d->ll[u]; i++) {
        const uint32_t *tv = d->t + 3 * d->pool[s + i];
        for (int k = 0; k < 3; k++)
            if (d->mark[tv[k]] != g) {
                d->mark[tv[k]] = g;
                if (queue_edge(d, u, tv[k]) != 0)
                    return -1;
            }
    }
    return 0;
}

static int deci_init(deci *d, const solver_mesh *m)
{
    memset(d, 0, sizeof *d);
    size_t nv = m->nv, nt = m->nt;
    d->nv = nv;
    d->nt = nt;
    d->alive = nt;
    d->v = malloc((3 * nv + 1) * sizeof *d->v);
    d->t = malloc((3 * nt + 1) * sizeof *d->t);
    d->q = calloc(10 * nv + 1, sizeof *d->q);
    d->stamp = calloc(nv + 1, sizeof *d->stamp);
    d->mark = calloc(nv + 1, sizeof *d->mark);
    d->mark2 = calloc(nv + 1, sizeof *d->mark2);
    d->vdead = calloc(nv + 1, 1);
    d->tdead = calloc(nt + 1, 1);
    d->ls = malloc((nv + 1) * sizeof *d->ls);
    d->ll = calloc(nv + 1, sizeof *d->ll);
    d->lc = calloc(nv + 1, sizeof *d->lc);
    d->pool_cap = 2 * 3 * nt + 16;
    d->pool = malloc(d->pool_cap * sizeof *d->pool);
    d->fixed = fixed_vertices(m);
    if (!d->v || !d->t || !d->q || !d->stamp || !d->mark || !d->mark2 || !d->vdead || !d->tdead ||
        !d->ls || !d->ll || !d->lc || !d->pool || !d->fixed)
        return -1;
    memcpy(d->v, m->v, 3 * nv * sizeof *d->v);
    memcpy(d->t, m->t, 3 * nt * sizeof *d->t);
    /* Lists sized to the initial valence with room to double. */
    for (size_t i = 0; i < 3 * nt; i++)
        d->lc[m->t[i]] += 2;
    for (size_t x = 0; x < nv; x++) {
        d->ls[x] = d->pool_n;
        d->pool_n += d->lc[x];
    }
    double elen = 0;
    for (size_t t = 0; t < nt; t++) {
        const uint32_t *tv = m->t + 3 * t;
        if (tv[0] == tv[1] || tv[1] == tv[2] || tv[2] == tv[0]) {
            d->tdead[t] = 1;
            d->alive--;
            continue;
        }
        double n[3];
        tri_cross(m, t, n);
        double len = sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
        const double *a = m->v + 3 * tv[0], *b = m->v + 3 * tv[1];
        elen += sqrt((b[0] - a[0]) * (b[0] - a[0]) + (b[1] - a[1]) * (b[1] - a[1]) +
                     (b[2] - a[2]) * (b[2] - a[2]));
        if (len > 0) {
            double area = len / 2, un[3] = {n[0] / len, n[1] / len, n[2] / len};
            double dd = -(un[0] * a[0] + un[1] * a[1] + un[2] * a[2]);
            double qt[10] = {un[0] * un[0], un[0] * un[1], un[0] * un[2], un[1] * un[1],
                             un[1] * un[2], un[2] * un[2], un[0] * dd,    un[1] * dd,
                             un[2] * dd,    dd * dd};
            for (int c = 0; c < 3; c++)
                for (int k = 0; k < 10; k++)
                    d->q[10 * tv[c] + k] += area * qt[k];
        }
        for (int c = 0; c < 3; c++)
            d->pool[d->ls[tv[c]] + d->ll[tv[c]]++] = (uint32_t)t;
    }
    /* Ties (flat regions, zero error) go to the shortest edge; the weight scales with the
     * mean edge length so the rule does not depend on units. */
    double l0 = nt ? elen / (double)nt : 1;
    d->tie = 1e-9 * l0 * l0;
    return 0;
}

/* Queues every collapsible edge once, then orders the heap in one linear pass. */
static int queue_all(deci *d)
{
    d->hn = 0;
    for (size_t t = 0; t < d->nt; t++) {
        if (d->tdead[t])
            continue;
        const uint32_t *tv = d->t + 3 * t;
        for (int e = 0; e < 3; e++) {
            uint32_t a = tv[e], b = tv[(e + 1) % 3];
            if (a > b || d->fixed[a] || d->fixed[b])
                continue;
            if (heap_reserve(d) != 0)
                return -1;
            double p[3];
            dq_item it = {edge_target(d, a, b, p), a, b, d->stamp[a], d->stamp[b]};
            d->heap[d->hn++] = it;
        }
    }
    for (size_t i = d->hn / 4 + 1; i-- > 0;)
        sift_down(d->heap, d->hn, i, d->heap[i]);
    return 0;
}

static int deci_run(deci *d, size_t target)
{
    /* A collapse refused now may become allowed once its neighbourhood changed; a few passes
     * over all edges pick those up. */
    for (int pass = 0; pass < 4 && d->alive > target; pass++) {
        size_t before = d->alive;
        if (queue_all(d) != 0)
            return -1;
        while (d->hn && d->alive > target) {
            dq_item it = heap_pop(d);
            if (d->vdead[it.u] || d->vdead[it.v] || d->stamp[it.u] != it.su ||
                d->stamp[it.v] != it.sv)
                continue;
            uint32_t u = it.u, v = it.v;
            double p[3];
            edge_target(d, u, v, p);
            if (!can_collapse(d, u, v, p))
                continue;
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
    /* Commit: live triangles and the vertices they use, renumbered in order (the mark array is
     * free now and becomes the renumbering). */
    uint32_t *map = d.mark;
    for (size_t x = 0; x < d.nv; x++)
        map[x] = UINT32_MAX;
    size_t nt = 0, nv = 0;
    for (size_t t = 0; t < d.nt; t++)
        if (!d.tdead[t])
            for (int k = 0; k < 3; k++)
                map[d.t[3 * t + k]] = 0;
    for (size_t x = 0; x < d.nv; x++)
        if (map[x] == 0) {
            map[x] = (uint32_t)nv;
            memcpy(m->v + 3 * nv++, d.v + 3 * x, 3 * sizeof *m->v);
        }
    for (size_t t = 0; t < d.nt; t++)
        if (!d.tdead[t]) {
            for (int k = 0; k < 3; k++)
                m->t[3 * nt + (size_t)k] = map[d.t[3 * t + k]];
            nt++;
        }
    m->nv = nv;
    m->nt = nt;
    deci_fini(&d);
    return SOLVER_OK;
}
