/* isosurf.h - closed triangle surfaces of label volumes (bones, skin).
 *
 * Marching tetrahedra over the voxel centres: every cell of eight voxel
 * centres is cut into the same six tetrahedra, and the surface is the 0.5
 * level set of the piecewise-linear interpolant of the inside indicator
 * (1 inside, 0 outside), with the volume padded by one voxel of outside so
 * the result is always closed, 2-manifold and consistently oriented with
 * outward normals (solver/mesh.h). Vertices are in world mm through the
 * volume's vox2world, so slice thickness and oblique or mirrored
 * (negative-determinant) affines are honoured. The surface passes half way
 * between inside and outside voxel centres, so its volume is close to the
 * voxel count times the voxel volume for shapes a few voxels thick or more.
 * Pure: no I/O, no globals; call from any thread. */
#ifndef BONECAP_SOLVER_ISOSURF_H
#define BONECAP_SOLVER_ISOSURF_H

#include "solver/subject.h" /* solver_error */
#include "solver/mesh.h"
#include "solver/volume.h"

/* Surface of the voxels whose value equals label. labels is borrowed. On
 * success *out is a new mesh (free with solver_mesh_free). Returns SOLVER_OK,
 * SOLVER_EMISSING (no voxel has the label; err says so), SOLVER_EINVAL (no
 * volume or more voxels than 32-bit vertex indices can mesh) or
 * SOLVER_ENOMEM. err is optional; *out is written only on success. */
int solver_isosurface(const solver_volume *labels, float label, solver_mesh **out,
                      solver_error *err);

/* The same for the voxels with lo <= value <= hi (NaN is never inside). */
int solver_isosurface_range(const solver_volume *v, float lo, float hi, solver_mesh **out,
                            solver_error *err);

/* The body outline: the surface of every voxel that cannot be reached from
 * outside the volume through voxels of value 0 (6-connected flood fill),
 * i.e. the union of all nonzero labels with enclosed cavities filled, so a
 * skin label that is only a shell still gives one outer surface. Returns as
 * solver_isosurface (SOLVER_EMISSING when every voxel is 0). */
int solver_isosurface_outline(const solver_volume *v, solver_mesh **out, solver_error *err);

#endif
