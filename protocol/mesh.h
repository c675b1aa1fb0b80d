/* mesh.h - a triangle surface in millimetres (bones, skin).
 *
 * The one mesh type of bonecap: readers and writers in protocol/mesh_io.c,
 * the isosurface, smoothing, decimation and distances in solver/. Triangles
 * index vertices; a closed surface is oriented with outward normals
 * (counter-clockwise seen from outside: n = (v1 - v0) x (v2 - v0)). */
#ifndef BONECAP_PROTOCOL_MESH_H
#define BONECAP_PROTOCOL_MESH_H

#include <stddef.h>
#include <stdint.h>

typedef struct bc_mesh {
    size_t nv, nt;       /* vertices, triangles in use */
    size_t cap_v, cap_t; /* allocated */
    double *v;           /* 3 * cap_v coordinates, owned */
    uint32_t *t;         /* 3 * cap_t vertex indices, owned */
} bc_mesh;

/* An empty mesh with room reserved (0 is allowed), or NULL on failure. */
bc_mesh *bc_mesh_new(size_t cap_v, size_t cap_t);
void bc_mesh_free(bc_mesh *m); /* accepts NULL */

/* Appends; grows as needed. Return the new index, or -1 on allocation
 * failure (or when more than UINT32_MAX vertices). */
long bc_mesh_add_vertex(bc_mesh *m, const double p[3]);
long bc_mesh_add_tri(bc_mesh *m, uint32_t a, uint32_t b, uint32_t c);

/* A deep copy, or NULL. */
bc_mesh *bc_mesh_copy(const bc_mesh *m);

/* Axis-aligned bounds of the vertices (zeros when empty). */
void bc_mesh_bounds(const bc_mesh *m, double lo[3], double hi[3]);

/* p <- s * R p + t for every vertex (R row-major 3x3, NULL = identity). */
void bc_mesh_transform(bc_mesh *m, const double *R, double s, const double t[3]);

#endif
