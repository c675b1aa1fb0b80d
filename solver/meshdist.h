/* meshdist.h - closest points on a triangle surface and surface distances.
 *
 * A solver_mesh_index is a uniform grid over the triangles of a mesh (each
 * triangle listed in every cell its bounding box touches). A query visits
 * cells in rings of growing Chebyshev distance around the query's cell and
 * stops once no unvisited cell can hold a closer triangle, so the answer is
 * the exact closest point, not an approximation. Pure: no I/O, no globals;
 * an index is immutable after _new, so any number of threads may query it. */
#ifndef BONECAP_SOLVER_MESHDIST_H
#define BONECAP_SOLVER_MESHDIST_H

#include <stddef.h>

#include "solver/mesh.h"

typedef struct solver_mesh_index solver_mesh_index;

/* Builds the index of m's triangles. Borrows m, which must stay alive and
 * unchanged while the index is used (vertices are read, not copied). Writes
 * *out (free with solver_mesh_index_free) only on success. Returns SOLVER_OK,
 * SOLVER_ENOMEM, or SOLVER_EINVAL when m has no triangle, a triangle indexes
 * past nv, or a vertex is not finite. */
int solver_mesh_index_new(const solver_mesh *m, solver_mesh_index **out);
void solver_mesh_index_free(solver_mesh_index *ix); /* accepts NULL */

/* Distance from p to the surface; the closest point into q (may be NULL), its
 * triangle into tri (may be NULL). p must be finite. */
double solver_mesh_closest(const solver_mesh_index *ix, const double p[3], double q[3],
                           size_t *tri);

/* Distances of a set of points to a surface. p95 is the nearest-rank 95th
 * percentile (the ceil(0.95 n)-th smallest). */
typedef struct solver_dist_stats {
    double mean, rms, p95, max;
    size_t n;
} solver_dist_stats;

/* Every vertex of from to the surface indexed by to. Borrows both; writes
 * *out only on success. Returns SOLVER_OK, SOLVER_EINVAL (from has no
 * vertex or a vertex is not finite) or SOLVER_ENOMEM. */
int solver_mesh_distance(const solver_mesh *from, const solver_mesh_index *to,
                         solver_dist_stats *out);

#endif
