/* mesh.h - a triangle surface (bones, skin); bonecap works in millimetres,
 * but readers return coordinates as stored (OpenSim meshes are in metres).
 *
 * The one mesh type of bonecap: readers and writers in clients/mesh_io.c,
 * the isosurface, smoothing, decimation and distances in solver/. Triangles
 * index vertices; a closed surface is oriented with outward normals
 * (counter-clockwise seen from outside: n = (v1 - v0) x (v2 - v0)). */
#ifndef BONECAP_SOLVER_MESH_H
#define BONECAP_SOLVER_MESH_H

#include <stddef.h>
#include <stdint.h>

typedef struct solver_mesh {
    size_t nv, nt;       /* vertices, triangles in use */
    size_t cap_v, cap_t; /* allocated */
    double *v;           /* 3 * cap_v coordinates, owned */
    uint32_t *t;         /* 3 * cap_t vertex indices, owned */
} solver_mesh;

/* An empty mesh with room reserved (0 is allowed), or NULL on failure. */
solver_mesh *solver_mesh_new(size_t cap_v, size_t cap_t);
void solver_mesh_free(solver_mesh *m); /* accepts NULL */

/* Appends; grows as needed. Return the new index, or -1 on allocation
 * failure (or when more than UINT32_MAX vertices). */
long solver_mesh_add_vertex(solver_mesh *m, const double p[3]);
long solver_mesh_add_tri(solver_mesh *m, uint32_t a, uint32_t b, uint32_t c);

/* A deep copy, or NULL. */
solver_mesh *solver_mesh_copy(const solver_mesh *m);

/* Axis-aligned bounds of the vertices (zeros when empty). */
void solver_mesh_bounds(const solver_mesh *m, double lo[3], double hi[3]);

/* p <- s * R p + t for every vertex (R row-major 3x3, NULL = identity). */
void solver_mesh_transform(solver_mesh *m, const double *R, double s, const double t[3]);

#endif
