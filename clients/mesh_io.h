/* mesh_io.h - triangle mesh files: VTK XML PolyData (.vtp), Wavefront OBJ,
 * STL (ASCII and binary) and PLY (ascii, binary little and big endian).
 *
 * The parser and serialiser work on byte buffers (no I/O); the _read/_write
 * and cli_load_mesh wrappers touch files. Every function is reentrant and may
 * be called from any thread. Coordinates are returned as stored: no unit
 * change (the OpenSim .vtp bones are in metres, MRI meshes in millimetres).
 * docs/mri.md lists the supported subset of each format.
 *
 * Return codes are the PROTO_* codes of protocol/trial.h: PROTO_OK (0),
 * PROTO_ETRUNC (input ends early), PROTO_EFORMAT (impossible value: index out
 * of range, NaN coordinate, count overflow, bad token), PROTO_EUNSUP (valid
 * but unsupported: a VTP compressor other than zlib), PROTO_ENOMEM,
 * PROTO_EINVAL (bad arguments, unknown format). */
#ifndef BONECAP_CLIENTS_MESH_IO_H
#define BONECAP_CLIENTS_MESH_IO_H

#include <stddef.h>
#include <stdint.h>

#include "protocol/trial.h" /* proto_error */
#include "solver/mesh.h"

/* format: "vtp", "obj", "stl", "ply" (case-insensitive). Parses buf[0..len)
 * (borrowed; need not be NUL-terminated). Polygons with more than 3 vertices
 * are fan-triangulated (v0 vi vi+1); VTP <Polys> (connectivity/offsets) and
 * <Strips> of every <Piece>, concatenated (arrays ascii, inline base64 or
 * appended raw/base64, uncompressed or zlib); STL ASCII and binary (vertices
 * welded by exact coordinates, so the topology is recovered); PLY ascii and
 * binary_little_endian/big_endian (vertex x,y,z of any numeric type, face list
 * with any count/index types; other elements and properties skipped).
 * On success *out is a new mesh (free with solver_mesh_free) and 0 is
 * returned; it may hold no triangles (an OBJ of only "v" lines, a PLY point
 * cloud, an empty binary STL), so callers that need a surface check m->nt. On failure *out is untouched, a negative PROTO_* code is returned
 * and err (optional) names the place: err->line (1-based, text formats and
 * VTP) or err->offset (byte offset, binary formats; -1 otherwise) and
 * err->msg what was wrong. */
int cli_mesh_parse(const uint8_t *buf, size_t len, const char *format, solver_mesh **out,
                   proto_error *err);

/* Reads path (borrowed) and parses it by its extension (.vtp .obj .stl .ply,
 * any case). Same results as cli_mesh_parse; file errors are PROTO_EINVAL
 * with the reason in err->msg. Prints nothing. */
int cli_mesh_read(const char *path, solver_mesh **out, proto_error *err);

/* Serialises m (borrowed): "stl" binary (80-byte header, float32 facets with
 * their unit normals), "obj" text (v with %.17g, 1-based f), "ply"
 * binary_little_endian (double x y z, uchar/uint vertex_indices). On success
 * *out is malloc'd (free with free()) and *len its size; returns 0.
 * PROTO_EINVAL for an unknown format, an index out of range, a non-finite
 * coordinate (or one beyond float range for STL), more than UINT32_MAX
 * triangles for STL; PROTO_ENOMEM. Outputs untouched on failure. */
int cli_mesh_serialize(const solver_mesh *m, const char *format, uint8_t **out, size_t *len);

/* Serialises m by the extension of path and writes it atomically (a temp
 * file in the same folder, then rename). 0 or a negative code with err
 * (optional) filled. Prints nothing. */
int cli_mesh_write(const char *path, const solver_mesh *m, proto_error *err);

/* cli_mesh_read, printing "bonecap: PATH: line N: msg" or
 * "bonecap: PATH: byte N: msg" (or "bonecap: PATH: msg") to stderr on
 * failure. Returns 0 or -1. */
int cli_load_mesh(const char *path, solver_mesh **out);

#endif
