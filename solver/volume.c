/* volume.c - the solver_volume container (see volume.h). */
#include "solver/volume.h"

#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

solver_volume *solver_volume_new(size_t nx, size_t ny, size_t nz)
{
    if (!nx || !ny || !nz || nx > SIZE_MAX / ny || nx * ny > SIZE_MAX / nz ||
        nx * ny * nz > SIZE_MAX / sizeof(float))
        return NULL;
    solver_volume *v = calloc(1, sizeof *v);
    if (!v)
        return NULL;
    v->data = calloc(nx * ny * nz, sizeof *v->data);
    if (!v->data) {
        free(v);
        return NULL;
    }
    v->nx = nx;
    v->ny = ny;
    v->nz = nz;
    v->vox2world[0] = v->vox2world[5] = v->vox2world[10] = 1;
    v->spacing[0] = v->spacing[1] = v->spacing[2] = 1;
    return v;
}

solver_volume *solver_volume_like(const solver_volume *v)
{
    solver_volume *o = solver_volume_new(v->nx, v->ny, v->nz);
    if (!o)
        return NULL;
    memcpy(o->vox2world, v->vox2world, sizeof o->vox2world);
    memcpy(o->spacing, v->spacing, sizeof o->spacing);
    memcpy(o->xform, v->xform, sizeof o->xform);
    return o;
}

void solver_volume_free(solver_volume *v)
{
    if (!v)
        return;
    free(v->data);
    free(v);
}

void solver_volume_set_grid(solver_volume *v, const double spacing[3], const double origin[3])
{
    memset(v->vox2world, 0, sizeof v->vox2world);
    for (int r = 0; r < 3; r++) {
        v->vox2world[r * 4 + r] = spacing[r];
        v->vox2world[r * 4 + 3] = origin[r];
    }
    solver_volume_update_spacing(v);
}

void solver_volume_update_spacing(solver_volume *v)
{
    for (int c = 0; c < 3; c++) {
        double s = 0;
        for (int r = 0; r < 3; r++)
            s += v->vox2world[r * 4 + c] * v->vox2world[r * 4 + c];
        v->spacing[c] = sqrt(s);
    }
}

void solver_volume_to_world(const solver_volume *v, const double ijk[3], double xyz[3])
{
    const double *a = v->vox2world;
    for (int r = 0; r < 3; r++)
        xyz[r] = a[r * 4] * ijk[0] + a[r * 4 + 1] * ijk[1] + a[r * 4 + 2] * ijk[2] + a[r * 4 + 3];
}

int solver_volume_to_voxel(const solver_volume *v, const double xyz[3], double ijk[3])
{
    const double *a = v->vox2world;
    /* inverse of the 3x3 part by cofactors */
    double m0 = a[0], m1 = a[1], m2 = a[2], m3 = a[4], m4 = a[5], m5 = a[6], m6 = a[8], m7 = a[9],
           m8 = a[10];
    double c0 = m4 * m8 - m5 * m7, c1 = m5 * m6 - m3 * m8, c2 = m3 * m7 - m4 * m6;
    double det = m0 * c0 + m1 * c1 + m2 * c2;
    if (!(fabs(det) > 1e-12))
        return -1;
    double inv[9] = {c0, m2 * m7 - m1 * m8, m1 * m5 - m2 * m4,
                     c1, m0 * m8 - m2 * m6, m2 * m3 - m0 * m5,
                     c2, m1 * m6 - m0 * m7, m0 * m4 - m1 * m3};
    double d[3] = {xyz[0] - a[3], xyz[1] - a[7], xyz[2] - a[11]};
    for (int r = 0; r < 3; r++)
        ijk[r] = (inv[r * 3] * d[0] + inv[r * 3 + 1] * d[1] + inv[r * 3 + 2] * d[2]) / det;
    return 0;
}

void solver_volume_range(const solver_volume *v, float *lo, float *hi)
{
    size_t n = v->nx * v->ny * v->nz;
    float l = INFINITY, h = -INFINITY;
    for (size_t i = 0; i < n; i++) {
        float x = v->data[i];
        if (!isfinite(x))
            continue;
        if (x < l)
            l = x;
        if (x > h)
            h = x;
    }
    if (l > h)
        l = h = 0;
    *lo = l;
    *hi = h;
}
