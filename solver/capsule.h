/* capsule.h - MRI-visible marker capsules (small oil-filled spheres taped to
 * the skin): detection in a volume, and snapping named marker positions to
 * the body surface. Documented in docs/mri.md.
 *
 * DESIGN. A capsule is a bright blob sitting on the body outline. Intensity
 * alone cannot separate it from subcutaneous fat or marrow once a bias field
 * is present, so detection is mostly geometric: the body is everything above
 * a relative threshold (Otsu's, on the volume's own histogram) that is not
 * connected to the volume's faces through background; a morphological
 * opening of that body with a ball a little larger than a capsule (two
 * Euclidean distance transforms, anisotropic voxels honoured) removes what
 * protrudes from the outline by less than the ball's size; what the opening
 * removed is the candidate set. Its 3-D components are filtered by voxel
 * count, extent and brightness (at least the body's median), and each centre
 * comes from the per-slice cross-sections (area -> radius r_k; the sphere
 * r_k^2 + (z_k - z0)^2 = R^2 by least squares; in-plane centre from the
 * area-weighted section centroids). Slices run along the volume's k axis.
 * Pure: no I/O, no globals; workspace is allocated per call. */
#ifndef BONECAP_SOLVER_CAPSULE_H
#define BONECAP_SOLVER_CAPSULE_H

#include <stddef.h>

#include "solver/subject.h" /* solver_error */
#include "solver/volume.h"

typedef struct solver_capsule {
    double c[3];        /* centre, world mm */
    double diameter_mm; /* from the sphere fit */
    double fit_rms_mm;  /* sphere-fit residual */
    size_t voxels;
} solver_capsule;

typedef struct solver_capsule_opts {
    double diameter_mm; /* expected (default 8) */
    double tolerance;   /* accepted relative size error (default 0.35) */
    double max_skin_mm; /* centre at most this far outside/inside the body surface (default 8) */
} solver_capsule_opts;

void solver_capsule_opts_init(solver_capsule_opts *o);

/* Bright small blobs at the body surface: threshold (robust, relative to the body's intensity
 * distribution), 3-D connected components, size/shape filter, centre from the cross-section
 * sizes across consecutive slices (sphere fit: per-slice area -> radius r_k, r_k^2 + (z_k -
 * z0)^2 = R^2 by least squares, in-plane centre from the sections' centroids), sorted by z then
 * x. Returns the count found (<= cap written) or < 0. */
int solver_capsules_detect(const solver_volume *img, const solver_capsule_opts *o,
                           solver_capsule *out, size_t cap, solver_error *err);

/* Moves p to the nearest body-surface point (body = nonzero in labels, or img > threshold when
 * labels is NULL) — for markers given as approximate named positions. 0 or < 0. */
int solver_snap_to_skin(const solver_volume *img, const solver_volume *labels, double p[3]);

#endif
