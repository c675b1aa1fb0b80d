/* isosurf.c - closed surfaces of label volumes by marching tetrahedra (see isosurf.h).
 *
 * DESIGN. The inside indicator is sampled into a byte mask of the volume padded by one voxel of
 * outside on every side. Each cell of that padded grid (the cube spanned by eight neighbouring
 * voxel centres, corners numbered by bits x = 1, y = 2, z = 4) is cut into the six tetrahedra
 * 0 -> e_a -> e_a + e_b -> 7 of the six orders (a, b, c) of the axes. The split is the same in
 * every cell, so two cells sharing a face cut it along the same diagonal and every edge of every
 * tetrahedron runs from a grid point p to p + d with d a nonzero 0/1 vector; (p, d) is the key
 * of the edge. The 0.5 level set of the piecewise-linear interpolant of the mask never passes
 * through a grid point, so it is a 2-manifold; inside each tetrahedron it is one triangle (one
 * corner on its own side) or one planar quad cut into two triangles (two and two), crossing each
 * cut edge at its midpoint. The triangles on a tetrahedron face depend only on that face's three
 * corners, which is why neighbours agree and the surface closes. Which way each triangle faces
 * is decided once per call, in voxel space, from the direction inside -> outside, and every
 * triangle is flipped when vox2world mirrors (negative determinant). Vertices are shared through
 * an open-addressing hash keyed by (p, d). */
#include "solver/isosurf.h"

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* The triangles of one tetrahedron case: up to two, each three cut edges given as the cell
 * corners (lo, hi) they join, lo a bit subset of hi. */
typedef struct iso_case {
    uint8_t ntri;
    uint8_t e[2][3][2];
} iso_case;

typedef struct iso_table {
    uint8_t corner[6][4]; /* cell corners of each tetrahedron */
    iso_case c[6][16];    /* by tetrahedron, then by which of its corners are inside */
} iso_table;

static void corner_xyz(int c, double p[3])
{
    p[0] = c & 1;
    p[1] = (c >> 1) & 1;
    p[2] = (c >> 2) & 1;
}

static void edge_mid(int a, int b, double p[3])
{
    double pa[3], pb[3];
    corner_xyz(a, pa);
    corner_xyz(b, pb);
    for (int k = 0; k < 3; k++)
        p[k] = 0.5 * (pa[k] + pb[k]);
}

/* Stores the edge between cell corners a and b with the lower one (the bit subset) first. */
static void put_edge(uint8_t e[2], int a, int b)
{
    int lo = (a & b) == a ? a : b;
    e[0] = (uint8_t)lo;
    e[1] = (uint8_t)(lo == a ? b : a);
}

/* Orders the triangle's edges so its normal points from the inside corners to the outside. */
static void orient(uint8_t e[3][2], const double dir[3])
{
    double p[3][3];
    for (int i = 0; i < 3; i++)
        edge_mid(e[i][0], e[i][1], p[i]);
    double u[3], v[3];
    for (int k = 0; k < 3; k++) {
        u[k] = p[1][k] - p[0][k];
        v[k] = p[2][k] - p[0][k];
    }
    double n[3] = {u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]};
    if (n[0] * dir[0] + n[1] * dir[1] + n[2] * dir[2] < 0) {
        uint8_t t0 = e[1][0], t1 = e[1][1];
        e[1][0] = e[2][0];
        e[1][1] = e[2][1];
        e[2][0] = t0;
        e[2][1] = t1;
    }
}

static void build_case(const uint8_t corner[4], int code, iso_case *c)
{
    int in[4], out[4], nin = 0, nout = 0;
    for (int i = 0; i < 4; i++) {
        if (code & (1 << i))
            in[nin++] = corner[i];
        else
            out[nout++] = corner[i];
    }
    c->ntri = 0;
    if (nin == 0 || nout == 0)
        return;
    double dir[3] = {0, 0, 0}, p[3];
    for (int i = 0; i < nout; i++) {
        corner_xyz(out[i], p);
        for (int k = 0; k < 3; k++)
            dir[k] += p[k] / nout;
    }
    for (int i = 0; i < nin; i++) {
        corner_xyz(in[i], p);
        for (int k = 0; k < 3; k++)
            dir[k] -= p[k] / nin;
    }
    if (nin == 1 || nout == 1) {
        int s = nin == 1 ? in[0] : out[0];
        const int *o = nin == 1 ? out : in;
        for (int i = 0; i < 3; i++)
            put_edge(c->e[0][i], s, o[i]);
        orient(c->e[0], dir);
        c->ntri = 1;
        return;
    }
    /* Two and two: the cut is the planar quad ac, ad, bd, bc (in this cyclic order). */
    uint8_t q[4][2];
    put_edge(q[0], in[0], out[0]);
    put_edge(q[1], in[0], out[1]);
    put_edge(q[2], in[1], out[1]);
    put_edge(q[3], in[1], out[0]);
    static const int split[2][3] = {{0, 1, 2}, {0, 2, 3}};
    for (int t = 0; t < 2; t++) {
        for (int i = 0; i < 3; i++)
            memcpy(c->e[t][i], q[split[t][i]], 2);
        orient(c->e[t], dir);
    }
    c->ntri = 2;
}

static void build_table(iso_table *tb)
{
    static const uint8_t perm[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2},
                                       {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
    for (int t = 0; t < 6; t++) {
        int a = 1 << perm[t][0], b = 1 << perm[t][1];
        uint8_t *c = tb->corner[t];
        c[0] = 0;
        c[1] = (uint8_t)a;
        c[2] = (uint8_t)(a | b);
        c[3] = 7;
        for (int code = 0; code < 16; code++)
            build_case(c, code, &tb->c[t][code]);
    }
}

/* ---- vertex hash: edge key -> vertex index, open addressing, linear probing ---- */

typedef struct iso_hash {
    uint64_t *keys; /* 0 = empty (a key is never 0: its direction is 1..7) */
    uint32_t *vals;
    size_t cap, n; /* cap is a power of two */
} iso_hash;

static uint64_t mix64(uint64_t k)
{
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdULL;
    k ^= k >> 33;
    k *= 0xc4ceb9fe1a85ec53ULL;
    k ^= k >> 33;
    return k;
}

static int hash_init(iso_hash *h, size_t cap)
{
    h->keys = calloc(cap, sizeof *h->keys);
    h->vals = malloc(cap * sizeof *h->vals);
    h->cap = cap;
    h->n = 0;
    return h->keys && h->vals ? 0 : -1;
}

static void hash_fini(iso_hash *h)
{
    free(h->keys);
    free(h->vals);
}

/* Slot of key: where it is, or the empty slot where it would go. */
static size_t hash_slot(const iso_hash *h, uint64_t key)
{
    size_t mask = h->cap - 1, i = (size_t)mix64(key) & mask;
    while (h->keys[i] && h->keys[i] != key)
        i = (i + 1) & mask;
    return i;
}

static int hash_grow(iso_hash *h)
{
    iso_hash g = {0};
    if (h->cap > SIZE_MAX / 2 / sizeof *g.keys)
        return -1;
    if (hash_init(&g, 2 * h->cap) != 0) {
        hash_fini(&g);
        return -1;
    }
    for (size_t i = 0; i < h->cap; i++)
        if (h->keys[i]) {
            size_t s = hash_slot(&g, h->keys[i]);
            g.keys[s] = h->keys[i];
            g.vals[s] = h->vals[i];
        }
    g.n = h->n;
    hash_fini(h);
    *h = g;
    return 0;
}

/* ---- the surface ---- */

typedef struct iso_run {
    const solver_volume *vol;
    const uint8_t *mask; /* padded grid, px * py * pz */
    size_t px, py, pz;
    iso_hash hash;
    solver_mesh *m;
    int flip; /* vox2world mirrors */
} iso_run;

/* Vertex index of the cut of edge (cell origin x, y, z at padded index p; corners lo, hi),
 * created on first use. Returns -1 on allocation failure. */
static long edge_vertex(iso_run *r, size_t x, size_t y, size_t z, size_t p, int lo, int hi)
{
    size_t off =
        (size_t)(lo & 1) + ((size_t)((lo >> 1) & 1) + (size_t)((lo >> 2) & 1) * r->py) * r->px;
    uint64_t key = (uint64_t)(p + off) * 8 + (uint64_t)(lo ^ hi);
    size_t s = hash_slot(&r->hash, key);
    if (r->hash.keys[s])
        return r->hash.vals[s];
    /* Voxel coordinate of the midpoint; the padding shifts the grid by one voxel. */
    double ijk[3] = {(double)x - 1 + 0.5 * ((lo & 1) + (hi & 1)),
                     (double)y - 1 + 0.5 * (((lo >> 1) & 1) + ((hi >> 1) & 1)),
                     (double)z - 1 + 0.5 * (((lo >> 2) & 1) + ((hi >> 2) & 1))};
    double w[3];
    solver_volume_to_world(r->vol, ijk, w);
    long vi = solver_mesh_add_vertex(r->m, w);
    if (vi < 0)
        return -1;
    r->hash.keys[s] = key;
    r->hash.vals[s] = (uint32_t)vi;
    if (++r->hash.n * 2 > r->hash.cap && hash_grow(&r->hash) != 0)
        return -1;
    return vi;
}

static int emit_cell(iso_run *r, const iso_table *tb, size_t x, size_t y, size_t z, size_t p,
                     int code)
{
    for (int t = 0; t < 6; t++) {
        const uint8_t *c = tb->corner[t];
        int tc = ((code >> c[0]) & 1) | ((code >> c[1]) & 1) << 1 | ((code >> c[2]) & 1) << 2 |
                 ((code >> c[3]) & 1) << 3;
        const iso_case *k = &tb->c[t][tc];
        for (int i = 0; i < k->ntri; i++) {
            long v[3];
            for (int j = 0; j < 3; j++)
                if ((v[j] = edge_vertex(r, x, y, z, p, k->e[i][j][0], k->e[i][j][1])) < 0)
                    return -1;
            long ok =
                r->flip ? solver_mesh_add_tri(r->m, (uint32_t)v[0], (uint32_t)v[2], (uint32_t)v[1])
                        : solver_mesh_add_tri(r->m, (uint32_t)v[0], (uint32_t)v[1], (uint32_t)v[2]);
            if (ok < 0)
                return -1;
        }
    }
    return 0;
}

static int march(iso_run *r)
{
    iso_table tb;
    build_table(&tb);
    const uint8_t *m = r->mask;
    size_t px = r->px, sl = r->px * r->py;
    size_t off[8];
    for (int c = 0; c < 8; c++)
        off[c] = (size_t)(c & 1) + ((size_t)((c >> 1) & 1) + (size_t)((c >> 2) & 1) * r->py) * px;
    for (size_t z = 0; z + 1 < r->pz; z++)
        for (size_t y = 0; y + 1 < r->py; y++) {
            size_t row = z * sl + y * px;
            /* Skip rows whose four corner lines are all outside. */
            if (!memchr(m + row, 1, px) && !memchr(m + row + px, 1, px) &&
                !memchr(m + row + sl, 1, px) && !memchr(m + row + sl + px, 1, px))
                continue;
            for (size_t x = 0; x + 1 < px; x++) {
                size_t p = row + x;
                int code = 0;
                for (int c = 0; c < 8; c++)
                    code |= m[p + off[c]] << c;
                if (code == 0 || code == 255)
                    continue;
                if (emit_cell(r, &tb, x, y, z, p, code) != 0)
                    return -1;
            }
        }
    return 0;
}

static double det3(const double *a)
{
    return a[0] * (a[5] * a[10] - a[6] * a[9]) - a[1] * (a[4] * a[10] - a[6] * a[8]) +
           a[2] * (a[4] * a[9] - a[5] * a[8]);
}

static void set_err(solver_error *err, const solver_volume *v, const char *fmt, ...)
{
    if (!err)
        return;
    memset(err, 0, sizeof *err);
    if (v)
        snprintf(err->source, sizeof err->source, "%.127s", v->source);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof err->msg, fmt, ap);
    va_end(ap);
}

/* Meshes the padded mask (taken: freed here). missing is the message when nothing is inside. */
static int mesh_mask(const solver_volume *v, uint8_t *mask, size_t ninside, const char *missing,
                     solver_mesh **out, solver_error *err)
{
    int rc = SOLVER_ENOMEM;
    iso_run r = {.vol = v, .mask = mask, .px = v->nx + 2, .py = v->ny + 2, .pz = v->nz + 2};
    if (ninside == 0) {
        set_err(err, v, "%s", missing);
        rc = SOLVER_EMISSING;
        goto fail;
    }
    r.flip = det3(v->vox2world) < 0;
    /* About two vertices per inside voxel on the surface of a small blob, far fewer for a
     * large one; the hash grows when needed. */
    size_t cap = 1024;
    while (cap < 4 * ninside && cap < ((size_t)1 << 22))
        cap *= 2;
    if (hash_init(&r.hash, cap) != 0)
        goto fail;
    if (!(r.m = solver_mesh_new(cap / 4, cap / 2)))
        goto fail;
    if (march(&r) != 0)
        goto fail;
    hash_fini(&r.hash);
    free(mask);
    *out = r.m;
    return SOLVER_OK;
fail:
    if (rc == SOLVER_ENOMEM)
        set_err(err, v, "out of memory meshing the surface of %zu voxels", ninside);
    hash_fini(&r.hash);
    solver_mesh_free(r.m);
    free(mask);
    return rc;
}

/* A zeroed padded mask for v, or NULL (with err set) when too large or out of memory. */
static uint8_t *new_mask(const solver_volume *v, int *rc, solver_error *err)
{
    size_t px = v->nx + 2, py = v->ny + 2, pz = v->nz + 2;
    /* Edge keys are (padded index * 8 + direction) in 64 bits and vertex indices 32 bits: a
     * padded grid above 2^40 points cannot be keyed. */
    if (px > ((size_t)1 << 20) || py > ((size_t)1 << 20) || pz > ((size_t)1 << 20) ||
        (double)px * (double)py * (double)pz > 1099511627776.0) {
        set_err(err, v, "volume too large to mesh (%g padded voxels)",
                (double)px * (double)py * (double)pz);
        *rc = SOLVER_EINVAL;
        return NULL;
    }
    uint8_t *m = calloc(px * py * pz, 1);
    if (!m) {
        set_err(err, v, "out of memory for the %g-voxel mask",
                (double)px * (double)py * (double)pz);
        *rc = SOLVER_ENOMEM;
    }
    return m;
}

static int check_volume(const solver_volume *v, solver_error *err)
{
    if (!v || !v->data || !v->nx || !v->ny || !v->nz) {
        set_err(err, v, "no volume to mesh");
        return SOLVER_EINVAL;
    }
    return SOLVER_OK;
}

int solver_isosurface_range(const solver_volume *v, float lo, float hi, solver_mesh **out,
                            solver_error *err)
{
    int rc = check_volume(v, err);
    if (rc != SOLVER_OK)
        return rc;
    uint8_t *mask = new_mask(v, &rc, err);
    if (!mask)
        return rc;
    size_t px = v->nx + 2, py = v->ny + 2, n = 0;
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++) {
            const float *src = v->data + solver_volume_index(v, 0, j, k);
            uint8_t *dst = mask + ((k + 1) * py + j + 1) * px + 1;
            for (size_t i = 0; i < v->nx; i++) {
                int in = src[i] >= lo && src[i] <= hi;
                dst[i] = (uint8_t)in;
                n += (size_t)in;
            }
        }
    char missing[160];
    if (lo == hi)
        snprintf(missing, sizeof missing, "no voxel has label %g (%zux%zux%zu volume)", lo, v->nx,
                 v->ny, v->nz);
    else
        snprintf(missing, sizeof missing, "no voxel has a value in [%g, %g] (%zux%zux%zu volume)",
                 lo, hi, v->nx, v->ny, v->nz);
    return mesh_mask(v, mask, n, missing, out, err);
}

int solver_isosurface(const solver_volume *labels, float label, solver_mesh **out,
                      solver_error *err)
{
    return solver_isosurface_range(labels, label, label, out, err);
}

/* Marks (2) every 0 voxel 6-connected to the padding, starting from padded index 0 (always in
 * the padding). Returns 0 or -1 when out of memory. */
static int flood_outside(uint8_t *mask, size_t px, size_t py, size_t pz)
{
    size_t cap = 1 << 16, n = 0, sl = px * py;
    size_t *stack = malloc(cap * sizeof *stack);
    if (!stack)
        return -1;
    mask[0] = 2;
    stack[n++] = 0;
    while (n) {
        size_t p = stack[--n], x = p % px, y = (p / px) % py, z = p / sl;
        size_t nb[6];
        int nn = 0;
        if (x > 0)
            nb[nn++] = p - 1;
        if (x + 1 < px)
            nb[nn++] = p + 1;
        if (y > 0)
            nb[nn++] = p - px;
        if (y + 1 < py)
            nb[nn++] = p + px;
        if (z > 0)
            nb[nn++] = p - sl;
        if (z + 1 < pz)
            nb[nn++] = p + sl;
        for (int i = 0; i < nn; i++) {
            if (mask[nb[i]])
                continue;
            mask[nb[i]] = 2;
            if (n == cap) {
                size_t *s2 = realloc(stack, 2 * cap * sizeof *stack);
                if (!s2) {
                    free(stack);
                    return -1;
                }
                stack = s2;
                cap *= 2;
            }
            stack[n++] = nb[i];
        }
    }
    free(stack);
    return 0;
}

int solver_isosurface_outline(const solver_volume *v, solver_mesh **out, solver_error *err)
{
    int rc = check_volume(v, err);
    if (rc != SOLVER_OK)
        return rc;
    uint8_t *mask = new_mask(v, &rc, err);
    if (!mask)
        return rc;
    size_t px = v->nx + 2, py = v->ny + 2, pz = v->nz + 2, n = 0;
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++) {
            const float *src = v->data + solver_volume_index(v, 0, j, k);
            uint8_t *dst = mask + ((k + 1) * py + j + 1) * px + 1;
            for (size_t i = 0; i < v->nx; i++)
                dst[i] = src[i] != 0 && !isnan(src[i]);
        }
    if (flood_outside(mask, px, py, pz) != 0) {
        free(mask);
        set_err(err, v, "out of memory filling the outline of %g voxels", (double)(px * py * pz));
        return SOLVER_ENOMEM;
    }
    for (size_t p = 0; p < px * py * pz; p++) {
        mask[p] = mask[p] != 2;
        n += mask[p];
    }
    return mesh_mask(v, mask, n, "no nonzero voxel to outline", out, err);
}
