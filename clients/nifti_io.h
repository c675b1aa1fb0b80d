/* nifti_io.h - volumes on disk: NIfTI-1/2 (.nii, .nii.gz), DICOM series folders through
 * dcm2niix, into and out of solver_volume.
 *
 * nifticlib (nifti2_io, kept quiet) reads and writes the files: header parsing in either
 * version and byte order, the qform/sform matrices, the first 3-D volume through znzlib, and
 * the NIfTI-1 writer. Before it sees a file, a pre-check of ours checks sizeof_hdr and magic,
 * dims, datatype and bitpix, vox_offset, pixdim and the xform fields, and that the file really
 * holds vox_offset + the data (for .gz by inflating the whole stream and checking its
 * trailer), so corrupt or truncated input gives an error naming the file and the header field
 * or byte offset, never a crash, a hang, a huge allocation or a message on stderr. Call from
 * one thread at a time (nifticlib keeps a global debug level, set to 0 on every call). */
#ifndef BONECAP_CLIENTS_NIFTI_IO_H
#define BONECAP_CLIENTS_NIFTI_IO_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "solver/volume.h"

#define CLI_NIFTI_FLOAT32 1
#define CLI_NIFTI_UINT8 2
#define CLI_NIFTI_INT16 3

/* Reads a .nii / .nii.gz (NIfTI-1 or -2) or a DICOM series folder (converted with
 * dcm2niix into a private temp dir under $TMPDIR or /tmp, then read, temp removed; when the
 * folder holds several series the first NIfTI by name is read). Applies scl_slope/scl_inter; first
 * 3-D volume of a 4-D file; vox2world from sform (code > 0), else qform, else pixdim scaling
 * (xform "sform"/"qform"/"pixdim"), in mm (honour xyzt_units: metres/microns converted).
 * All dtypes nifticlib reads except complex/RGB (clear error). NaN and infinite FLOAT32/64
 * voxels read as 0 (nifticlib replaces them), and so does a voxel whose scaled value is not
 * finite as a float: *out never holds NaN or Inf. On failure returns -1 and writes
 * "reason" (naming the file and, when known, the byte offset / header field) into err.
 * On success *out is new (free with solver_volume_free) and its source is path. */
int cli_volume_read(const char *path, solver_volume **out, char *err, size_t errlen);

/* Writes .nii or .nii.gz (by extension) as NIfTI-1 through nifticlib with sform AND qform from
 * vox2world (qform from the rotation part by nifti_dmat44_to_quatern; if A is not a
 * rotation+scale, qform code 0), dtype as above (UINT8/INT16 round and clamp). Atomic: written
 * to PATH.tmpXXXXXX.nii[.gz], fsync'd, checked by the reader's pre-check, renamed into place.
 * Returns 0 or -1 with err.
 * Borrows v. NaN voxels become 0 in UINT8/INT16 files. */
int cli_volume_write(const char *path, const solver_volume *v, int dtype, char *err, size_t errlen);

/* cli_volume_read that prints "bonecap: PATH: reason" to stderr on failure; returns 0 or -1. */
int cli_load_volume(const char *path, solver_volume **out);

/* What the file said besides the volume, for `bonecap mri info`. */
typedef struct cli_volume_info {
    char format[24];        /* "NIfTI-1", "NIfTI-2" or "DICOM (dcm2niix)" */
    int version;            /* 1 or 2: the NIfTI that was read (after dcm2niix for DICOM) */
    bool gz;                /* the file was gzip-compressed */
    bool swapped;           /* the header was in the other byte order */
    int64_t dim[8];         /* NIfTI dim[]: dim[0] = axes, dim[1..7] sizes (1 past dim[0]) */
    int datatype;           /* NIfTI DT_* code of the stored voxels */
    char datatype_name[16]; /* "INT16", "FLOAT32", ... */
    double scl_slope;       /* applied when finite and nonzero (else 1, 0 were used) */
    double scl_inter;
    int qform_code, sform_code;
    double unit_to_mm; /* the xyzt_units factor applied to the affine */
    char units[12];    /* "mm", "m", "um" or "unknown" (mm assumed) */
    int64_t vox_offset;
} cli_volume_info;

/* cli_volume_read that also fills *info (borrowed, written only on success). */
int cli_volume_read_info(const char *path, solver_volume **out, cli_volume_info *info, char *err,
                         size_t errlen);

/* Intensity statistics over the finite voxels of v (borrowed). */
typedef struct cli_volume_stats {
    size_t finite;   /* voxels with a finite value */
    size_t nonzero;  /* finite voxels != 0 */
    double min, max; /* 0, 0 when none is finite */
    double mean;
    double p1, p99; /* 1st and 99th percentile, linear between order statistics */
} cli_volume_stats;

/* Fills *st. Returns 0, or -1 when out of memory (the percentiles need a copy). */
int cli_volume_stats_compute(const solver_volume *v, cli_volume_stats *st);

/* Axis codes of the voxel axes i, j, k from the affine: the world direction (RAS+ world: R, A, S
 * for +x, +y, +z; L, P, I for -x, -y, -z) each axis points to, by the closest permutation of the
 * world axes. Writes 3 letters and a NUL into codes[4]. */
void cli_volume_axcodes(const solver_volume *v, char codes[4]);

#endif
