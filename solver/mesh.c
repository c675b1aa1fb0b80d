/* mesh.c - the solver_mesh container (see mesh.h). */
#include "solver/mesh.h"

#include <stdlib.h>
#include <string.h>

solver_mesh *solver_mesh_new(size_t cap_v, size_t cap_t)
{
    solver_mesh *m = calloc(1, sizeof *m);
    if (!m)
        return NULL;
    if (cap_v && !(m->v = malloc(3 * cap_v * sizeof *m->v)))
        goto fail;
    if (cap_t && !(m->t = malloc(3 * cap_t * sizeof *m->t)))
        goto fail;
    m->cap_v = cap_v;
    m->cap_t = cap_t;
    return m;
fail:
    solver_mesh_free(m);
    return NULL;
}

void solver_mesh_free(solver_mesh *m)
{
    if (!m)
        return;
    free(m->v);
    free(m->t);
    free(m);
}

static int grow(void **p, size_t *cap, size_t need, size_t elem)
{
    if (need <= *cap)
        return 0;
    size_t n = *cap ? *cap : 64;
    while (n < need) {
        if (n > SIZE_MAX / 2 / elem)
            return -1;
        n *= 2;
    }
    void *q = realloc(*p, n * elem);
    if (!q)
        return -1;
    *p = q;
    *cap = n;
    return 0;
}

long solver_mesh_add_vertex(solver_mesh *m, const double p[3])
{
    if (m->nv >= UINT32_MAX)
        return -1;
    if (grow((void **)&m->v, &m->cap_v, m->nv + 1, 3 * sizeof *m->v))
        return -1;
    memcpy(m->v + 3 * m->nv, p, 3 * sizeof *p);
    return (long)m->nv++;
}

long solver_mesh_add_tri(solver_mesh *m, uint32_t a, uint32_t b, uint32_t c)
{
    if (grow((void **)&m->t, &m->cap_t, m->nt + 1, 3 * sizeof *m->t))
        return -1;
    uint32_t *t = m->t + 3 * m->nt;
    t[0] = a;
    t[1] = b;
    t[2] = c;
    return (long)m->nt++;
}

solver_mesh *solver_mesh_copy(const solver_mesh *m)
{
    solver_mesh *o = solver_mesh_new(m->nv, m->nt);
    if (!o)
        return NULL;
    if (m->nv)
        memcpy(o->v, m->v, 3 * m->nv * sizeof *m->v);
    if (m->nt)
        memcpy(o->t, m->t, 3 * m->nt * sizeof *m->t);
    o->nv = m->nv;
    o->nt = m->nt;
    return o;
}

void solver_mesh_bounds(const solver_mesh *m, double lo[3], double hi[3])
{
    for (int k = 0; k < 3; k++)
        lo[k] = hi[k] = m->nv ? m->v[k] : 0;
    for (size_t i = 1; i < m->nv; i++)
        for (int k = 0; k < 3; k++) {
            double x = m->v[3 * i + k];
            if (x < lo[k])
                lo[k] = x;
            if (x > hi[k])
                hi[k] = x;
        }
}

void solver_mesh_transform(solver_mesh *m, const double *R, double s, const double t[3])
{
    for (size_t i = 0; i < m->nv; i++) {
        double *p = m->v + 3 * i, q[3];
        for (int r = 0; r < 3; r++)
            q[r] = R ? R[r * 3] * p[0] + R[r * 3 + 1] * p[1] + R[r * 3 + 2] * p[2] : p[r];
        for (int r = 0; r < 3; r++)
            p[r] = s * q[r] + (t ? t[r] : 0);
    }
}
