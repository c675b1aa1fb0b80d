/* meshops.h - checks and clean-up of triangle surfaces: topology (closed,
 * manifold, oriented, components, Euler characteristic), enclosed volume and
 * area, Taubin smoothing, edge-collapse decimation, largest component.
 * Meshes are borrowed (const) or modified in place; nothing is kept.
 * Pure: no I/O, no globals; call from any thread. */
#ifndef BONECAP_SOLVER_MESHOPS_H
#define BONECAP_SOLVER_MESHOPS_H

#include <stddef.h>

#include "solver/mesh.h"
#include "solver/subject.h" /* solver_error */

typedef struct solver_mesh_topo {
    /* edges used by one triangle / by more than two (a triangle with a
     * repeated vertex counts as one non-manifold edge) / by two triangles
     * that run it the same way */
    size_t boundary_edges, nonmanifold_edges, misoriented_edges, components;
    long euler;                     /* V - E + F, V = vertices used by a triangle */
    int closed, manifold, oriented; /* booleans */
} solver_mesh_topo;

/* Fills *out. closed: at least one triangle and no boundary edge; manifold:
 * no non-manifold edge and every vertex's triangles form one fan (no two
 * surfaces touching at a vertex); oriented: no misoriented edge.
 * components counts the pieces connected through shared vertices. A closed
 * oriented manifold of genus g per component has euler = 2 * (components - g).
 * Returns SOLVER_OK, SOLVER_EINVAL (a vertex index >= nv; *out untouched) or
 * SOLVER_ENOMEM. */
int solver_mesh_topology(const solver_mesh *m, solver_mesh_topo *out);

/* Enclosed volume by the divergence theorem (mm^3 for mm meshes): signed,
 * > 0 when a closed surface is outward, meaningless for an open one. */
double solver_mesh_volume(const solver_mesh *m);
double solver_mesh_area(const solver_mesh *m);

/* Taubin lambda/mu smoothing (lambda 0.5, mu -0.53, umbrella weights; no
 * shrinkage): iterations rounds of one lambda and one mu step. Vertices on a
 * boundary or a non-manifold edge stay fixed. Topology never changes.
 * Returns SOLVER_OK, SOLVER_EINVAL (iterations < 0, bad index; err says
 * which) or SOLVER_ENOMEM (mesh unchanged). err is optional. */
int solver_mesh_smooth(solver_mesh *m, int iterations, solver_error *err);

/* Edge-collapse decimation down to at most target_triangles, least
 * quadric error (then shortest) edges first (costs within 0.8 % of each
 * other count as equal), each collapsed vertex placed
 * where the summed plane quadrics of both ends are least. Collapses that
 * would break manifoldness (link condition, a valence-3 neighbour), flip or
 * fold a triangle's normal or create a degenerate or sliver triangle are
 * refused, and vertices on a boundary or a non-manifold edge never move, so
 * a closed oriented manifold stays one with the same genus. It stops early
 * when no allowed collapse is left (m->nt then says where). Unused vertices
 * are removed and the rest renumbered. Returns SOLVER_OK, SOLVER_EINVAL (bad
 * index; err says which) or SOLVER_ENOMEM (mesh unchanged; also for meshes of
 * 700 million triangles or more). */
int solver_mesh_decimate(solver_mesh *m, size_t target_triangles, solver_error *err);

/* Keeps only the largest connected component (by triangle count; pieces
 * connect through shared vertices), drops the vertices no longer used and
 * renumbers the rest. Returns the number of triangles removed (0 when there
 * is at most one component), SOLVER_EINVAL (bad index) or SOLVER_ENOMEM
 * (mesh unchanged). */
long solver_mesh_keep_largest(solver_mesh *m);

/* Drops triangles with a repeated vertex and vertices no triangle uses,
 * renumbering the rest. Returns the number of vertices removed, or
 * SOLVER_EINVAL / SOLVER_ENOMEM (mesh unchanged). */
long solver_mesh_compact(solver_mesh *m);

#endif
