/* volume.h - a 3-D image (MRI/CT intensities or labels) in world millimetres.
 *
 * The one volume type of bonecap: the NIfTI reader fills it (clients/nifti_io.c),
 * the segmenter and the phantom work on it (solver/), the writer stores it.
 * Voxel (i, j, k) is data[(k * ny + j) * nx + i]; its centre in world mm is
 * A * [i j k 1]^T with A = vox2world (3x4, row-major), which carries voxel
 * size and orientation (NIfTI sform, else qform, else scaled identity).
 * Labels are stored in the same float array (0 = background, 1..N). */
#ifndef BONECAP_SOLVER_VOLUME_H
#define BONECAP_SOLVER_VOLUME_H

#include <stddef.h>

typedef struct solver_volume {
    size_t nx, ny, nz;    /* voxels along i, j, k */
    float *data;          /* nx * ny * nz, owned */
    double vox2world[12]; /* world = A [i j k 1], row-major 3x4, mm */
    double spacing[3];    /* voxel size along i, j, k, mm (column norms of A) */
    char xform[8];        /* where A came from: "sform", "qform", "pixdim" or "" (code-made) */
    char source[256];     /* file it was read from, or "" */
} solver_volume;

/* A zeroed nx*ny*nz volume with A = diag(1,1,1), spacing 1, or NULL on
 * allocation failure or zero/overflowing dimensions. */
solver_volume *solver_volume_new(size_t nx, size_t ny, size_t nz);

/* A new volume with the same geometry as v (dims, A, spacing), zeroed. */
solver_volume *solver_volume_like(const solver_volume *v);

void solver_volume_free(solver_volume *v); /* accepts NULL */

/* Sets A from voxel spacing and an origin (world of voxel 0,0,0), axes
 * aligned with world x, y, z. */
void solver_volume_set_grid(solver_volume *v, const double spacing[3], const double origin[3]);

/* Recomputes spacing[] from the columns of A (call after setting A). */
void solver_volume_update_spacing(solver_volume *v);

static inline size_t solver_volume_index(const solver_volume *v, size_t i, size_t j, size_t k)
{
    return (k * v->ny + j) * v->nx + i;
}

/* world mm of a (fractional) voxel coordinate. */
void solver_volume_to_world(const solver_volume *v, const double ijk[3], double xyz[3]);

/* Fractional voxel coordinate of a world point. Returns 0, or -1 when A is
 * singular. */
int solver_volume_to_voxel(const solver_volume *v, const double xyz[3], double ijk[3]);

/* Minimum and maximum of the finite samples (0, 0 when none). */
void solver_volume_range(const solver_volume *v, float *lo, float *hi);

#endif
