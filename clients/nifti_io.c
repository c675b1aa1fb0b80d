/* nifti_io.c - NIfTI-1/2 and DICOM volumes in and out of solver_volume (see nifti_io.h).
 *
 * DESIGN. nifticlib (nifti2_io) does the file format: it parses the header (either
 * version, either byte order), computes the qform and sform matrices, reads the first
 * 3-D volume through znzlib (.nii or .nii.gz) swapped to host order, and writes the
 * NIfTI-1 file. It is kept quiet (debug level 0) and it trusts its input: a bit-flipped
 * dim or vox_offset makes it allocate what the header claims, and its reader reports
 * neither a short .gz stream past the bytes it needs nor a bad gzip trailer. So before
 * nifticlib sees a file, a thin pre-check of ours reads the header bytes (gzip or not),
 * lets nifticlib swap them into its own nifti_1_header / nifti_2_header struct, checks
 * every field we rely on (sizeof_hdr, magic, dims, datatype and bitpix, vox_offset,
 * pixdim, xform codes, sform, quaternion), and checks that the file really holds
 * vox_offset + all the voxels: a .nii by its size, a .nii.gz by inflating the whole
 * stream (which also checks the CRC and length in the trailer). Only then is the file
 * handed to nifti_image_read, and the bytes nifticlib loads are compared with what the
 * header promised. What stays here is what nifticlib does not do: the conversion of
 * every stored type to float with scl_slope/scl_inter, the choice of sform / qform /
 * pixdim and the unit scaling, and, for writing, the temporary name, the fsync and the
 * rename that make a write atomic, plus a re-check of the written file before the rename.
 * A DICOM folder is converted by dcm2niix (run without a shell) into a private temporary
 * folder that is removed afterwards. */
#include "clients/nifti_io.h"

#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <stddef.h>
#include <math.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>
#include <zlib.h>

#include <nifti2_io.h>

#include "solver/select.h"

#define HDR1_SIZE 348
#define HDR2_SIZE 540
/* The largest first volume we accept, in voxels (the float copy is 8 GiB). */
#define MAX_VOXELS ((int64_t)1 << 31)
/* dcm2niix gets this long before it is killed. */
#define DCM2NIIX_TIMEOUT_S 300

/* ---- errors ---- */

static void set_err(char *err, size_t errlen, const char *fmt, ...)
{
    if (!err || !errlen)
        return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err, errlen, fmt, ap);
    va_end(ap);
}

static bool has_suffix(const char *s, const char *suf)
{
    size_t n = strlen(s), m = strlen(suf);
    return n >= m && !strcasecmp(s + n - m, suf);
}

/* ---- the pre-check: header fields ---- */

/* The header fields we check, copied from nifticlib's struct (host order). */
typedef struct nii_hdr {
    int version; /* 1 or 2 */
    bool swapped;
    int64_t dim[8];
    int datatype, bitpix, bytes; /* bytes per voxel */
    double pixdim[8];
    int64_t vox_offset;
    int qform_code, sform_code;
    double quatern[6]; /* b c d, qoffset x y z */
    double srow[12];   /* srow_x, srow_y, srow_z */
    int64_t nvox_all;  /* all volumes */
    int64_t nvox3;     /* first 3-D volume */
} nii_hdr;

/* Byte offsets of the fields, for messages. */
typedef struct hdr_offsets {
    int dim, dim_w, datatype, bitpix, pixdim, pixdim_w, vox_offset, qform, sform, quatern,
        quatern_w, srow, srow_w;
} hdr_offsets;

#define O1(f) (int)offsetof(nifti_1_header, f)
#define O2(f) (int)offsetof(nifti_2_header, f)
static const hdr_offsets offs1 = {O1(dim),
                                  2,
                                  O1(datatype),
                                  O1(bitpix),
                                  O1(pixdim),
                                  4,
                                  O1(vox_offset),
                                  O1(qform_code),
                                  O1(sform_code),
                                  O1(quatern_b),
                                  4,
                                  O1(srow_x),
                                  4};
static const hdr_offsets offs2 = {O2(dim),
                                  8,
                                  O2(datatype),
                                  O2(bitpix),
                                  O2(pixdim),
                                  8,
                                  O2(vox_offset),
                                  O2(qform_code),
                                  O2(sform_code),
                                  O2(quatern_b),
                                  8,
                                  O2(srow_x),
                                  8};

_Static_assert(sizeof(nifti_1_header) == HDR1_SIZE, "NIfTI-1 header size");
_Static_assert(sizeof(nifti_2_header) == HDR2_SIZE, "NIfTI-2 header size");

static void copy_v1(const nifti_1_header *s, nii_hdr *h)
{
    for (int i = 0; i < 8; i++) {
        h->dim[i] = s->dim[i];
        h->pixdim[i] = s->pixdim[i];
    }
    h->datatype = s->datatype;
    h->bitpix = s->bitpix;
    double vo = s->vox_offset;
    h->vox_offset = (isfinite(vo) && vo >= 0 && vo < 1e15 && vo == floor(vo)) ? (int64_t)vo : -1;
    h->qform_code = s->qform_code;
    h->sform_code = s->sform_code;
    const float q[6] = {s->quatern_b, s->quatern_c, s->quatern_d,
                        s->qoffset_x, s->qoffset_y, s->qoffset_z};
    for (int i = 0; i < 6; i++)
        h->quatern[i] = q[i];
    for (int i = 0; i < 4; i++) {
        h->srow[i] = s->srow_x[i];
        h->srow[4 + i] = s->srow_y[i];
        h->srow[8 + i] = s->srow_z[i];
    }
}

static void copy_v2(const nifti_2_header *s, nii_hdr *h)
{
    for (int i = 0; i < 8; i++) {
        h->dim[i] = s->dim[i];
        h->pixdim[i] = s->pixdim[i];
    }
    h->datatype = s->datatype;
    h->bitpix = s->bitpix;
    h->vox_offset = s->vox_offset;
    h->qform_code = s->qform_code;
    h->sform_code = s->sform_code;
    const double q[6] = {s->quatern_b, s->quatern_c, s->quatern_d,
                         s->qoffset_x, s->qoffset_y, s->qoffset_z};
    for (int i = 0; i < 6; i++)
        h->quatern[i] = q[i];
    for (int i = 0; i < 4; i++) {
        h->srow[i] = s->srow_x[i];
        h->srow[4 + i] = s->srow_y[i];
        h->srow[8 + i] = s->srow_z[i];
    }
}

/* True when the 3x4 affine a has sane finite entries, no column shorter than 1e-9 and is far
 * from singular (|det| >= 1e-6 times the product of the column lengths). The reader demands it
 * of an sform and the writer of vox2world, so what is written can be read. */
static bool affine_is_regular(const double *a)
{
    double len[3] = {0, 0, 0};
    for (int i = 0; i < 12; i++) {
        if (!isfinite(a[i]) || fabs(a[i]) > 1e9)
            return false;
        if (i % 4 < 3)
            len[i % 4] += a[i] * a[i];
    }
    for (int c = 0; c < 3; c++)
        if (!(sqrt(len[c]) >= 1e-9))
            return false;
    double det = a[0] * (a[5] * a[10] - a[6] * a[9]) - a[1] * (a[4] * a[10] - a[6] * a[8]) +
                 a[2] * (a[4] * a[9] - a[5] * a[8]);
    return fabs(det) >= 1e-6 * sqrt(len[0] * len[1] * len[2]);
}

static int check_dims(const char *path, nii_hdr *h, const hdr_offsets *o, char *err, size_t errlen)
{
    if (h->dim[0] < 1 || h->dim[0] > 7) {
        set_err(err, errlen, "%s: dim[0] = %lld (header byte %d): must be 1..7", path,
                (long long)h->dim[0], o->dim);
        return -1;
    }
    int64_t n = 1;
    for (int i = 1; i <= 7; i++) {
        if (i > h->dim[0]) {
            h->dim[i] = 1;
            continue;
        }
        if (h->dim[i] < 1) {
            set_err(err, errlen, "%s: dim[%d] = %lld (header byte %d): must be >= 1", path, i,
                    (long long)h->dim[i], o->dim + i * o->dim_w);
            return -1;
        }
        if (h->dim[i] > INT64_MAX / 64 / n) {
            set_err(err, errlen, "%s: dim[%d] = %lld (header byte %d): too many voxels", path, i,
                    (long long)h->dim[i], o->dim + i * o->dim_w);
            return -1;
        }
        n *= h->dim[i];
    }
    h->nvox_all = n;
    h->nvox3 = h->dim[1] * h->dim[2] * h->dim[3];
    if (h->nvox3 > MAX_VOXELS) {
        set_err(err, errlen,
                "%s: %lld x %lld x %lld voxels (dim, header byte %d): more than 2^31 in one "
                "volume",
                path, (long long)h->dim[1], (long long)h->dim[2], (long long)h->dim[3], o->dim);
        return -1;
    }
    return 0;
}

/* Complex, RGB and binary voxels are not intensities. */
static bool dtype_is_intensity(int dt)
{
    return dt != DT_COMPLEX64 && dt != DT_COMPLEX128 && dt != DT_COMPLEX256 && dt != DT_RGB24 &&
           dt != DT_RGBA32 && dt != DT_BINARY;
}

static int check_type(const char *path, nii_hdr *h, const hdr_offsets *o, char *err, size_t errlen)
{
    int swapsize = 0;
    h->bytes = 0;
    if (h->datatype != DT_BINARY && nifti_is_valid_datatype(h->datatype))
        nifti_datatype_sizes(h->datatype, &h->bytes, &swapsize);
    if (h->datatype != DT_BINARY && h->bytes <= 0) {
        set_err(err, errlen, "%s: datatype %d (header byte %d) is not a NIfTI datatype", path,
                h->datatype, o->datatype);
        return -1;
    }
    if (!dtype_is_intensity(h->datatype)) {
        set_err(err, errlen,
                "%s: datatype %s (%d, header byte %d) is not supported (complex, RGB and binary "
                "volumes cannot be read as intensities)",
                path, nifti_datatype_string(h->datatype), h->datatype, o->datatype);
        return -1;
    }
    if (h->bitpix != 8 * h->bytes) {
        set_err(err, errlen, "%s: bitpix %d (header byte %d) does not match datatype %s (%d bits)",
                path, h->bitpix, o->bitpix, nifti_datatype_string(h->datatype), 8 * h->bytes);
        return -1;
    }
    if (h->nvox_all > INT64_MAX / 2 / h->bytes) {
        set_err(err, errlen, "%s: data size overflows (dim, header byte %d)", path, o->dim);
        return -1;
    }
    return 0;
}

static int check_codes(const char *path, const nii_hdr *h, const hdr_offsets *o, char *err,
                       size_t errlen)
{
    bool qbad = h->qform_code < 0 || h->qform_code > 5;
    if (qbad || h->sform_code < 0 || h->sform_code > 5) {
        set_err(err, errlen, "%s: %s_code %d (header byte %d): must be 0..5", path,
                qbad ? "qform" : "sform", qbad ? h->qform_code : h->sform_code,
                qbad ? o->qform : o->sform);
        return -1;
    }
    return 0;
}

static int check_sform(const char *path, const nii_hdr *h, const hdr_offsets *o, char *err,
                       size_t errlen)
{
    for (int i = 0; i < 12; i++)
        if (!isfinite(h->srow[i]) || fabs(h->srow[i]) > 1e9) {
            set_err(err, errlen, "%s: srow_%c[%d] = %g (header byte %d) is not a sane number", path,
                    "xyz"[i / 4], i % 4, h->srow[i], o->srow + i * o->srow_w);
            return -1;
        }
    if (!affine_is_regular(h->srow)) {
        set_err(err, errlen,
                "%s: the sform (srow_x/y/z, header byte %d) is singular or has a column "
                "shorter than 1e-9",
                path, o->srow);
        return -1;
    }
    return 0;
}

static int check_qform(const char *path, const nii_hdr *h, const hdr_offsets *o, char *err,
                       size_t errlen)
{
    static const char *const names[6] = {"quatern_b", "quatern_c", "quatern_d",
                                         "qoffset_x", "qoffset_y", "qoffset_z"};
    for (int i = 0; i < 6; i++)
        if (!isfinite(h->quatern[i]) || fabs(h->quatern[i]) > 1e9) {
            set_err(err, errlen, "%s: %s = %g (header byte %d) is not a sane number", path,
                    names[i], h->quatern[i], o->quatern + i * o->quatern_w);
            return -1;
        }
    double bcd = h->quatern[0] * h->quatern[0] + h->quatern[1] * h->quatern[1] +
                 h->quatern[2] * h->quatern[2];
    if (bcd > 1.0 + 1e-4) {
        set_err(err, errlen,
                "%s: quatern_b/c/d (header byte %d) are not a unit quaternion (b^2+c^2+d^2 = %g)",
                path, o->quatern, bcd);
        return -1;
    }
    return 0;
}

static int check_geometry(const char *path, const nii_hdr *h, const hdr_offsets *o, char *err,
                          size_t errlen)
{
    int64_t min_off = h->version == 1 ? HDR1_SIZE + 4 : HDR2_SIZE + 4;
    if (h->vox_offset < min_off) {
        set_err(err, errlen,
                "%s: vox_offset (header byte %d) is not a whole number >= %lld (data must follow "
                "the header in a .nii)",
                path, o->vox_offset, (long long)min_off);
        return -1;
    }
    for (int i = 1; i <= 3 && i <= h->dim[0]; i++) {
        double p = h->pixdim[i];
        if (!(isfinite(p) && p >= 1e-9 && p <= 1e9)) {
            set_err(err, errlen, "%s: pixdim[%d] = %g (header byte %d): must be in [1e-9, 1e9]",
                    path, i, p, o->pixdim + i * o->pixdim_w);
            return -1;
        }
    }
    if (check_codes(path, h, o, err, errlen))
        return -1;
    if (h->sform_code > 0)
        return check_sform(path, h, o, err, errlen);
    if (h->qform_code > 0)
        return check_qform(path, h, o, err, errlen);
    return 0;
}

/* The version and byte order from sizeof_hdr (byte 0), or 0. */
static int header_version(const unsigned char *b, bool *swapped)
{
    int32_t le;
    memcpy(&le, b, 4);
    int32_t sw = le;
    nifti_swap_4bytes(1, &sw);
    *swapped = le != HDR1_SIZE && le != HDR2_SIZE;
    int32_t sz = *swapped ? sw : le;
    return sz == HDR1_SIZE ? 1 : sz == HDR2_SIZE ? 2 : 0;
}

/* Checks the first n bytes of a file: magic, then nifticlib swaps the header into its struct
 * and we check the fields. */
static int parse_header(const char *path, const unsigned char *b, size_t n, nii_hdr *h, char *err,
                        size_t errlen)
{
    memset(h, 0, sizeof *h);
    if (n < 4) {
        set_err(err, errlen, "%s: not a NIfTI file: %zu bytes, shorter than a header", path, n);
        return -1;
    }
    h->version = header_version(b, &h->swapped);
    if (!h->version) {
        int32_t le;
        memcpy(&le, b, 4);
        set_err(err, errlen, "%s: not a NIfTI file: sizeof_hdr (byte 0) is %d, not 348 or 540",
                path, le);
        return -1;
    }
    size_t need = h->version == 1 ? HDR1_SIZE : HDR2_SIZE;
    if (n < need) {
        set_err(err, errlen, "%s: truncated NIfTI-%d header: %zu of %zu bytes", path, h->version, n,
                need);
        return -1;
    }
    if (h->version == 1) {
        if (memcmp(b + offsetof(nifti_1_header, magic), "n+1", 4)) {
            set_err(err, errlen,
                    "%s: magic (byte 344) is not \"n+1\": not a single-file NIfTI-1 (.hdr/.img "
                    "pairs and ANALYZE are not read)",
                    path);
            return -1;
        }
        nifti_1_header s;
        memcpy(&s, b, sizeof s);
        if (h->swapped)
            swap_nifti_header(&s, 1);
        copy_v1(&s, h);
    } else {
        if (memcmp(b + offsetof(nifti_2_header, magic), "n+2\0\r\n\032\n", 8)) {
            set_err(err, errlen,
                    "%s: magic (byte 4) is not \"n+2\\0\\r\\n\\032\\n\": not a single-file "
                    "NIfTI-2",
                    path);
            return -1;
        }
        nifti_2_header s;
        memcpy(&s, b, sizeof s);
        if (h->swapped)
            swap_nifti_header(&s, 2);
        copy_v2(&s, h);
    }
    const hdr_offsets *o = h->version == 1 ? &offs1 : &offs2;
    if (check_dims(path, h, o, err, errlen) || check_type(path, h, o, err, errlen) ||
        check_geometry(path, h, o, err, errlen))
        return -1;
    return 0;
}

/* ---- the pre-check: the bytes are really there ---- */

/* Reads up to len bytes; returns how many (short only at the end of the data or on error). */
static size_t zread(gzFile z, void *buf, size_t len)
{
    size_t got = 0;
    while (got < len) {
        size_t n = len - got > (1u << 30) ? (1u << 30) : len - got;
        int r = gzread(z, (unsigned char *)buf + got, (unsigned)n);
        if (r <= 0)
            break;
        got += (size_t)r;
    }
    return got;
}

/* Why a read stopped short (or "end of file"). */
static const char *zwhy(gzFile z)
{
    int e;
    const char *m = gzerror(z, &e);
    if (e == Z_OK)
        return "end of file";
    if (e == Z_BUF_ERROR)
        return "truncated gzip stream";
    return e == Z_ERRNO ? strerror(errno) : m;
}

/* For .gz: inflates the rest of the stream (pos bytes read so far) to its end, which checks
 * the trailer (CRC, size), and checks its length against the header's. */
static int check_gz_rest(const char *path, gzFile z, const nii_hdr *h, int64_t pos, char *err,
                         size_t errlen)
{
    int64_t need = h->vox_offset + h->nvox_all * h->bytes;
    enum { CHUNK = 1 << 18 };
    unsigned char *chunk = malloc(CHUNK);
    if (!chunk) {
        set_err(err, errlen, "%s: out of memory", path);
        return -1;
    }
    size_t r;
    while ((r = zread(z, chunk, CHUNK)) > 0)
        pos += (int64_t)r;
    free(chunk);
    int e;
    gzerror(z, &e);
    if (e == Z_BUF_ERROR && pos < need) {
        set_err(err, errlen,
                "%s: truncated: the data ends at byte %lld (vox_offset %lld + %lld voxels x %d "
                "bytes) but the data stops at byte %lld (truncated gzip stream)",
                path, (long long)need, (long long)h->vox_offset, (long long)h->nvox_all, h->bytes,
                (long long)pos);
        return -1;
    }
    if (e != Z_OK) {
        set_err(err, errlen, "%s: %s at uncompressed byte %lld", path, zwhy(z), (long long)pos);
        return -1;
    }
    if (pos < need) {
        set_err(err, errlen,
                "%s: truncated: the data ends at byte %lld (vox_offset %lld + %lld voxels x %d "
                "bytes) but the uncompressed stream has %lld",
                path, (long long)need, (long long)h->vox_offset, (long long)h->nvox_all, h->bytes,
                (long long)pos);
        return -1;
    }
    return 0;
}

/* Opens path, checks the header and that the file holds all the data it claims; nothing is
 * allocated from the header's numbers. */
static int precheck_file(const char *path, nii_hdr *h, bool *gz, char *err, size_t errlen)
{
    FILE *f = fopen(path, "rb");
    if (!f) {
        set_err(err, errlen, "%s: cannot open: %s", path, strerror(errno));
        return -1;
    }
    unsigned char magic[2] = {0, 0};
    size_t nm = fread(magic, 1, 2, f);
    struct stat st;
    int fs = fstat(fileno(f), &st);
    fclose(f);
    if (fs != 0) {
        set_err(err, errlen, "%s: cannot stat: %s", path, strerror(errno));
        return -1;
    }
    *gz = nm == 2 && magic[0] == 0x1f && magic[1] == 0x8b;
    if (*gz && !has_suffix(path, ".gz")) {
        set_err(err, errlen, "%s: gzip data in a file whose name does not end in .gz", path);
        return -1;
    }
    gzFile z = gzopen(path, "rb"); /* also reads uncompressed files, unchanged */
    if (!z) {
        set_err(err, errlen, "%s: cannot open: %s", path, strerror(errno ? errno : ENOMEM));
        return -1;
    }
    gzbuffer(z, 1 << 17);
    int rc = -1;
    unsigned char hb[HDR2_SIZE];
    size_t nh = zread(z, hb, sizeof hb);
    int e;
    gzerror(z, &e);
    if (e != Z_OK && nh < HDR1_SIZE) {
        set_err(err, errlen, "%s: %s at byte %zu, in the header", path, zwhy(z), nh);
        goto fail;
    }
    if (parse_header(path, hb, nh, h, err, errlen))
        goto fail;
    int64_t need = h->vox_offset + h->nvox_all * h->bytes;
    if (!*gz && (int64_t)st.st_size < need) {
        set_err(err, errlen,
                "%s: truncated: the data ends at byte %lld (vox_offset %lld + %lld voxels x %d "
                "bytes) but the file has %lld",
                path, (long long)need, (long long)h->vox_offset, (long long)h->nvox_all, h->bytes,
                (long long)st.st_size);
        goto fail;
    }
    if (*gz && check_gz_rest(path, z, h, (int64_t)nh, err, errlen))
        goto fail;
    rc = 0;
fail:
    if (gzclose_r(z) != Z_OK && rc == 0) {
        set_err(err, errlen, "%s: read error (truncated or corrupt gzip stream)", path);
        rc = -1;
    }
    return rc;
}

/* ---- reading through nifticlib ---- */

/* nifticlib prints diagnostics unless told otherwise (its default level is 1). */
static void nifti_quiet(void) { nifti_set_debug_level(0); }

/* nifticlib's image must describe what the pre-check accepted. */
static bool nim_matches(const nifti_image *nim, const nii_hdr *h)
{
    /* nifticlib names a single-file NIfTI-2 read from a .nii NIFTI_FTYPE_NIFTI1_1. */
    bool onefile =
        nim->nifti_type == NIFTI_FTYPE_NIFTI1_1 || nim->nifti_type == NIFTI_FTYPE_NIFTI2_1;
    if (!onefile || nim->datatype != h->datatype || nim->nbyper != h->bytes ||
        nim->iname_offset != h->vox_offset || nim->nvox != h->nvox_all)
        return false;
    for (int i = 1; i <= 3; i++)
        if (nim->dim[i] != h->dim[i])
            return false;
    return true;
}

/* Reads the header with nifticlib and loads the first 3-D volume (host byte order) into
 * *data (malloc'd by nifticlib). */
static int nifti_load(const char *path, const nii_hdr *h, nifti_image **out, void **data, char *err,
                      size_t errlen)
{
    nifti_quiet();
    nifti_image *nim = nifti_image_read(path, 0);
    if (!nim) {
        set_err(err, errlen, "%s: nifticlib could not read the header", path);
        return -1;
    }
    if (!nim_matches(nim, h)) {
        set_err(err, errlen,
                "%s: nifticlib read the header differently (dims, datatype or "
                "vox_offset)",
                path);
        nifti_image_free(nim);
        return -1;
    }
    /* nifti_image_load reads every volume (the pre-check proved they are all in the file);
     * the first is kept. Its brick and collapsed readers are not used: on a 4-D .nii.gz
     * with odd dims past the first volume they fail and print whatever the debug level. */
    void *d = NULL;
    int64_t want = h->nvox3 * h->bytes, got = -1;
    if (nifti_image_load(nim) == 0 && nim->data) {
        d = nim->data;
        nim->data = NULL;
        got = want;
        void *shrunk = h->nvox_all > h->nvox3 ? realloc(d, (size_t)want) : NULL;
        if (shrunk)
            d = shrunk;
    }
    if (got != want) {
        set_err(err, errlen,
                "%s: truncated: nifticlib read %lld of the %lld bytes of the first volume "
                "(vox_offset %lld)",
                path, (long long)(got < 0 ? 0 : got), (long long)want, (long long)h->vox_offset);
        free(d);
        nifti_image_free(nim);
        return -1;
    }
    *out = nim;
    *data = d;
    return 0;
}

/* Voxel i of host-order data of type dt as a double. */
static double voxel_value(const void *data, size_t i, int dt)
{
    const unsigned char *p = data;
#define VOX(type)                                                                                  \
    do {                                                                                           \
        type x;                                                                                    \
        memcpy(&x, p + i * sizeof x, sizeof x);                                                    \
        return (double)x;                                                                          \
    } while (0)
    switch (dt) {
    case DT_UINT8: VOX(uint8_t);
    case DT_INT8: VOX(int8_t);
    case DT_INT16: VOX(int16_t);
    case DT_UINT16: VOX(uint16_t);
    case DT_INT32: VOX(int32_t);
    case DT_UINT32: VOX(uint32_t);
    case DT_INT64: VOX(int64_t);
    case DT_UINT64: VOX(uint64_t);
    case DT_FLOAT32: VOX(float);
    case DT_FLOAT64: VOX(double);
    case DT_FLOAT128: {
        long double x = 0;
        memcpy(&x, p + 16 * i, sizeof x < 16 ? sizeof x : 16);
        return (double)x;
    }
    default: return NAN;
    }
#undef VOX
}

static double units_factor(int xyz_units, const char **name)
{
    switch (xyz_units) {
    case NIFTI_UNITS_METER: *name = "m"; return 1000.0;
    case NIFTI_UNITS_MM: *name = "mm"; return 1.0;
    case NIFTI_UNITS_MICRON: *name = "um"; return 0.001;
    default: *name = "unknown"; return 1.0;
    }
}

/* vox2world from nifticlib's sto_xyz (sform_code > 0) or qto_xyz (the quaternion when
 * qform_code > 0, else nifticlib's pixdim diagonal), times f (units to mm). */
static int set_affine(solver_volume *v, const nifti_image *nim, const nii_hdr *h, double f)
{
    const nifti_dmat44 *m = nim->sform_code > 0 ? &nim->sto_xyz : &nim->qto_xyz;
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 4; c++)
            v->vox2world[r * 4 + c] = m->m[r][c];
    snprintf(v->xform, sizeof v->xform, "%s",
             nim->sform_code > 0   ? "sform"
             : nim->qform_code > 0 ? "qform"
                                   : "pixdim");
    /* An axis the file does not have may carry any pixdim; it is one voxel thick. */
    if (nim->sform_code <= 0 && nim->qform_code <= 0)
        for (int c = (int)h->dim[0]; c < 3; c++)
            if (!(v->vox2world[c * 4 + c] >= 1e-9 && v->vox2world[c * 4 + c] <= 1e9))
                v->vox2world[c * 4 + c] = 1;
    for (int i = 0; i < 12; i++) {
        v->vox2world[i] *= f;
        if (!isfinite(v->vox2world[i]))
            return -1;
    }
    solver_volume_update_spacing(v);
    return 0;
}

static void fill_info(cli_volume_info *info, const nii_hdr *h, const nifti_image *nim, bool gz,
                      double slope, double inter, double f, const char *uname)
{
    memset(info, 0, sizeof *info);
    snprintf(info->format, sizeof info->format, "NIfTI-%d", h->version);
    info->version = h->version;
    info->gz = gz;
    info->swapped = h->swapped;
    memcpy(info->dim, h->dim, sizeof info->dim);
    info->datatype = nim->datatype;
    snprintf(info->datatype_name, sizeof info->datatype_name, "%s",
             nifti_datatype_string(nim->datatype));
    info->scl_slope = slope;
    info->scl_inter = inter;
    info->qform_code = nim->qform_code;
    info->sform_code = nim->sform_code;
    info->unit_to_mm = f;
    snprintf(info->units, sizeof info->units, "%s", uname);
    info->vox_offset = nim->iname_offset;
}

static int read_nifti(const char *path, solver_volume **out, cli_volume_info *info, char *err,
                      size_t errlen)
{
    nii_hdr h;
    bool gz;
    if (!has_suffix(path, ".nii") && !has_suffix(path, ".nii.gz")) {
        set_err(err, errlen, "%s: not a volume: a NIfTI file is named .nii or .nii.gz", path);
        return -1;
    }
    if (precheck_file(path, &h, &gz, err, errlen))
        return -1;
    nifti_image *nim;
    void *data;
    if (nifti_load(path, &h, &nim, &data, err, errlen))
        return -1;
    int rc = -1;
    solver_volume *v = solver_volume_new((size_t)h.dim[1], (size_t)h.dim[2], (size_t)h.dim[3]);
    if (!v) {
        set_err(err, errlen, "%s: out of memory for %lld voxels", path, (long long)h.nvox3);
        goto fail;
    }
    double slope = nim->scl_slope, inter = nim->scl_inter;
    if (!isfinite(slope) || slope == 0 || !isfinite(inter)) {
        slope = 1;
        inter = 0;
    }
    /* nifticlib reads non-finite floats as 0; a scaled value that is not finite as a float
     * (scl_inter = 1e300, ...) does the same, so no volume read holds NaN or Inf. */
    bool identity = slope == 1 && inter == 0; /* keeps -0 as -0 */
    for (size_t i = 0; i < (size_t)h.nvox3; i++) {
        double d = voxel_value(data, i, nim->datatype);
        float x = (float)(identity ? d : d * slope + inter);
        v->data[i] = isfinite(x) ? x : 0;
    }
    const char *uname;
    double f = units_factor(nim->xyz_units, &uname);
    if (set_affine(v, nim, &h, f)) {
        set_err(err, errlen, "%s: the %s affine is not finite in mm", path, v->xform);
        solver_volume_free(v);
        goto fail;
    }
    snprintf(v->source, sizeof v->source, "%s", path);
    if (info)
        fill_info(info, &h, nim, gz, slope, inter, f, uname);
    *out = v;
    rc = 0;
fail:
    free(data);
    nifti_image_free(nim);
    return rc;
}

/* ---- DICOM through dcm2niix ---- */

static void remove_dir(const char *dir)
{
    DIR *d = opendir(dir);
    if (d) {
        struct dirent *e;
        char p[4096];
        while ((e = readdir(d))) {
            if (!strcmp(e->d_name, ".") || !strcmp(e->d_name, ".."))
                continue;
            snprintf(p, sizeof p, "%s/%s", dir, e->d_name);
            unlink(p);
        }
        closedir(d);
    }
    rmdir(dir);
}

/* The last non-empty line of dir/log that mentions an error or a warning, else the last one. */
static void log_tail(const char *log, char *buf, size_t size)
{
    buf[0] = 0;
    FILE *f = fopen(log, "r");
    if (!f)
        return;
    char line[512];
    bool have_err = false;
    while (fgets(line, sizeof line, f)) {
        line[strcspn(line, "\r\n")] = 0;
        if (!line[0])
            continue;
        bool e = strstr(line, "rror") || strstr(line, "arning");
        if (e || !have_err)
            snprintf(buf, size, "%s", line);
        have_err |= e;
    }
    fclose(f);
}

/* Runs dcm2niix on folder into tmp; returns its exit status, 127 when it is not installed,
 * -1 when it could not be started or ran too long. */
static int run_dcm2niix(const char *folder, const char *tmp, const char *log)
{
    pid_t pid = fork();
    if (pid < 0)
        return -1;
    if (pid == 0) {
        int fd = open(log, O_WRONLY | O_CREAT | O_TRUNC, 0600);
        int nul = open("/dev/null", O_RDONLY);
        if (fd < 0 || nul < 0)
            _exit(126);
        dup2(nul, 0);
        dup2(fd, 1);
        dup2(fd, 2);
        execlp("dcm2niix", "dcm2niix", "-b", "n", "-z", "n", "-w", "1", "-f", "vol", "-o", tmp,
               folder, (char *)NULL);
        _exit(127);
    }
    int st;
    time_t end = time(NULL) + DCM2NIIX_TIMEOUT_S;
    for (;;) {
        pid_t r = waitpid(pid, &st, WNOHANG);
        if (r == pid)
            break;
        if (r < 0 && errno != EINTR)
            return -1;
        if (time(NULL) > end) {
            kill(pid, SIGKILL);
            waitpid(pid, &st, 0);
            return -1;
        }
        usleep(10000);
    }
    return WIFEXITED(st) ? WEXITSTATUS(st) : -1;
}

/* The first (by name) .nii written into dir, into buf. */
static int find_nii(const char *dir, char *buf, size_t size, int *count)
{
    DIR *d = opendir(dir);
    if (!d)
        return -1;
    struct dirent *e;
    char best[256] = "";
    *count = 0;
    while ((e = readdir(d))) {
        if (!has_suffix(e->d_name, ".nii") || strlen(e->d_name) >= sizeof best)
            continue;
        (*count)++;
        if (!best[0] || strcmp(e->d_name, best) < 0)
            snprintf(best, sizeof best, "%s", e->d_name);
    }
    closedir(d);
    if (!best[0])
        return -1;
    snprintf(buf, size, "%s/%s", dir, best);
    return 0;
}

static int read_dicom(const char *folder, solver_volume **out, cli_volume_info *info, char *err,
                      size_t errlen)
{
    const char *t = getenv("TMPDIR");
    char tmp[1024], log[1100], nii[1400], tail[512];
    snprintf(tmp, sizeof tmp, "%s/bonecap-dcm.XXXXXX", t && *t ? t : "/tmp");
    if (!mkdtemp(tmp)) {
        set_err(err, errlen, "%s: cannot create a temporary folder %s: %s", folder, tmp,
                strerror(errno));
        return -1;
    }
    snprintf(log, sizeof log, "%s/dcm2niix.log", tmp);
    int rc = -1, n = 0;
    int st = run_dcm2niix(folder, tmp, log);
    log_tail(log, tail, sizeof tail);
    if (st == 127) {
        set_err(err, errlen,
                "%s: a folder is read as a DICOM series with dcm2niix, which is not "
                "installed (apt-get install dcm2niix)",
                folder);
        goto fail;
    }
    if (find_nii(tmp, nii, sizeof nii, &n)) {
        set_err(err, errlen, "%s: dcm2niix made no NIfTI (exit %d)%s%s", folder, st,
                tail[0] ? ": " : "", tail);
        goto fail;
    }
    solver_volume *v;
    if (read_nifti(nii, &v, info, err, errlen))
        goto fail;
    snprintf(v->source, sizeof v->source, "%s", folder);
    if (info) {
        snprintf(info->format, sizeof info->format, "DICOM (dcm2niix)");
        info->gz = false;
    }
    *out = v;
    rc = 0;
fail:
    remove_dir(tmp);
    return rc;
}

/* ---- public reading ---- */

int cli_volume_read_info(const char *path, solver_volume **out, cli_volume_info *info, char *err,
                         size_t errlen)
{
    if (!path || !out) {
        set_err(err, errlen, "no path given");
        return -1;
    }
    struct stat st;
    if (stat(path, &st) != 0) {
        set_err(err, errlen, "%s: cannot open: %s", path, strerror(errno));
        return -1;
    }
    cli_volume_info tmp;
    int rc = S_ISDIR(st.st_mode) ? read_dicom(path, out, &tmp, err, errlen)
                                 : read_nifti(path, out, &tmp, err, errlen);
    if (rc == 0 && info)
        *info = tmp;
    return rc;
}

int cli_volume_read(const char *path, solver_volume **out, char *err, size_t errlen)
{
    return cli_volume_read_info(path, out, NULL, err, errlen);
}

int cli_load_volume(const char *path, solver_volume **out)
{
    char err[1024];
    if (cli_volume_read(path, out, err, sizeof err)) {
        fprintf(stderr, "bonecap: %s\n", err);
        return -1;
    }
    return 0;
}

/* ---- writing through nifticlib ---- */

/* True when the columns of A's 3x3 part are orthogonal (a rotation times a scale). */
static bool is_rotation_scale(const double *a, const double *s)
{
    for (int c = 0; c < 3; c++)
        if (!(s[c] > 0))
            return false;
    for (int c = 0; c < 3; c++)
        for (int d = c + 1; d < 3; d++) {
            double dot = 0;
            for (int r = 0; r < 3; r++)
                dot += a[r * 4 + c] * a[r * 4 + d];
            if (fabs(dot / (s[c] * s[d])) > 1e-6)
                return false;
        }
    return true;
}

static double clampd(double x, double lo, double hi)
{
    if (!(x == x))
        return 0;
    return x < lo ? lo : x > hi ? hi : x;
}

/* The voxels in the file's type, host byte order (nifticlib records the order). */
static void *encode_data(const solver_volume *v, int dtype, size_t n)
{
    int bytes = dtype == CLI_NIFTI_UINT8 ? 1 : dtype == CLI_NIFTI_INT16 ? 2 : 4;
    unsigned char *d = malloc(n * (size_t)bytes);
    if (!d)
        return NULL;
    if (dtype == CLI_NIFTI_FLOAT32) {
        memcpy(d, v->data, n * sizeof(float));
        return d;
    }
    for (size_t i = 0; i < n; i++) {
        double x = nearbyint(v->data[i]);
        if (dtype == CLI_NIFTI_UINT8) {
            d[i] = (unsigned char)clampd(x, 0, 255);
        } else {
            int16_t s = (int16_t)clampd(x, -32768, 32767);
            memcpy(d + 2 * i, &s, 2);
        }
    }
    return d;
}

/* Sets nim's geometry from vox2world: the sform always (code 1), the qform (code 1) through
 * nifticlib's nifti_dmat44_to_quatern when the columns are orthogonal, pixdim the column
 * lengths, units mm. */
static void set_nim_geometry(nifti_image *nim, const double *a)
{
    nifti_dmat44 m;
    memset(&m, 0, sizeof m);
    for (int r = 0; r < 3; r++)
        for (int c = 0; c < 4; c++)
            m.m[r][c] = a[r * 4 + c];
    m.m[3][3] = 1;
    double s[3];
    for (int c = 0; c < 3; c++)
        s[c] = sqrt(a[c] * a[c] + a[4 + c] * a[4 + c] + a[8 + c] * a[8 + c]);
    nim->sform_code = NIFTI_XFORM_SCANNER_ANAT;
    nim->sto_xyz = m;
    nim->sto_ijk = nifti_dmat44_inverse(m);
    nim->dx = nim->pixdim[1] = s[0];
    nim->dy = nim->pixdim[2] = s[1];
    nim->dz = nim->pixdim[3] = s[2];
    nim->qfac = 1;
    nim->quatern_b = nim->quatern_c = nim->quatern_d = 0;
    nim->qoffset_x = a[3];
    nim->qoffset_y = a[7];
    nim->qoffset_z = a[11];
    nim->qform_code = NIFTI_XFORM_UNKNOWN;
    if (is_rotation_scale(a, s)) {
        double dx, dy, dz;
        nifti_dmat44_to_quatern(m, &nim->quatern_b, &nim->quatern_c, &nim->quatern_d,
                                &nim->qoffset_x, &nim->qoffset_y, &nim->qoffset_z, &dx, &dy, &dz,
                                &nim->qfac);
        nim->qform_code = NIFTI_XFORM_SCANNER_ANAT;
        nim->qto_xyz = m;
        nim->qto_ijk = nim->sto_ijk;
    }
    nim->pixdim[0] = nim->qfac;
    nim->xyz_units = NIFTI_UNITS_MM;
    nim->time_units = NIFTI_UNITS_UNKNOWN;
}

/* A NIfTI-1 single-file image of v for nifticlib to write to fname; data is taken (freed with
 * the image). NULL when out of memory. */
static nifti_image *make_nim(const solver_volume *v, int code, void *data, const char *fname)
{
    const int64_t dims[8] = {3, (int64_t)v->nx, (int64_t)v->ny, (int64_t)v->nz, 1, 1, 1, 1};
    nifti_image *nim = nifti_make_new_nim(dims, code, 0);
    if (!nim) {
        free(data);
        return NULL;
    }
    nim->data = data;
    nim->nifti_type = NIFTI_FTYPE_NIFTI1_1;
    nim->scl_slope = 1;
    nim->scl_inter = 0;
    snprintf(nim->descrip, sizeof nim->descrip, "bonecap");
    set_nim_geometry(nim, v->vox2world);
    if (nifti_set_filenames(nim, fname, 0, 1)) {
        nifti_image_free(nim);
        return NULL;
    }
    return nim;
}

/* nifticlib writes nim (header and data) to its fname; 0 when every call reported success
 * and the file is on disk (fsync). */
static int nim_write(nifti_image *nim)
{
    nifti_quiet();
    /* 1: write the data, 2: leave the file open, so a failed close is seen. */
    znzFile fp = nifti_image_write_hdr_img(nim, 3, "wb");
    if (znz_isnull(fp))
        return -1;
    if (znzclose(fp) != 0)
        return -1;
    int fd = open(nim->fname, O_RDONLY);
    if (fd < 0)
        return -1;
    int rc = fsync(fd);
    return close(fd) == 0 && rc == 0 ? 0 : -1;
}

/* path + ".tmpXXXXXX" + the extension nifticlib needs to choose the format, created empty
 * (mode 0644). Returns a malloc'd name or NULL with err. */
static char *make_temp(const char *path, bool gz, char *err, size_t errlen)
{
    const char *ext = gz ? ".nii.gz" : ".nii";
    size_t plen = strlen(path) + 32;
    char *tmp = malloc(plen);
    if (!tmp) {
        set_err(err, errlen, "%s: out of memory", path);
        return NULL;
    }
    snprintf(tmp, plen, "%s.tmpXXXXXX%s", path, ext);
    int fd = mkstemps(tmp, (int)strlen(ext));
    if (fd < 0) {
        set_err(err, errlen, "%s: cannot create %s: %s", path, tmp, strerror(errno));
        free(tmp);
        return NULL;
    }
    if (fchmod(fd, 0644) != 0 || close(fd) != 0) {
        set_err(err, errlen, "%s: cannot create %s: %s", path, tmp, strerror(errno));
        unlink(tmp);
        free(tmp);
        return NULL;
    }
    return tmp;
}

static int check_write_args(const char *path, const solver_volume *v, int dtype, int *code,
                            char *err, size_t errlen)
{
    if (!path || !v || !v->data) {
        set_err(err, errlen, "%s: nothing to write", path ? path : "(null)");
        return -1;
    }
    if (!has_suffix(path, ".nii.gz") && !has_suffix(path, ".nii")) {
        set_err(err, errlen, "%s: the name must end in .nii or .nii.gz", path);
        return -1;
    }
    *code = dtype == CLI_NIFTI_FLOAT32 ? DT_FLOAT32
            : dtype == CLI_NIFTI_UINT8 ? DT_UINT8
            : dtype == CLI_NIFTI_INT16 ? DT_INT16
                                       : 0;
    if (!*code) {
        set_err(err, errlen, "%s: unknown output type %d", path, dtype);
        return -1;
    }
    if (v->nx > 32767 || v->ny > 32767 || v->nz > 32767 || !v->nx || !v->ny || !v->nz) {
        set_err(err, errlen, "%s: %zux%zux%zu voxels do not fit a NIfTI-1 header (1..32767)", path,
                v->nx, v->ny, v->nz);
        return -1;
    }
    if (!affine_is_regular(v->vox2world)) {
        set_err(err, errlen,
                "%s: vox2world is not finite, singular, or has an entry above 1e9 or a column "
                "shorter than 1e-9 mm",
                path);
        return -1;
    }
    return 0;
}

int cli_volume_write(const char *path, const solver_volume *v, int dtype, char *err, size_t errlen)
{
    int code;
    if (check_write_args(path, v, dtype, &code, err, errlen))
        return -1;
    bool gz = has_suffix(path, ".nii.gz");
    void *data = encode_data(v, dtype, v->nx * v->ny * v->nz);
    if (!data) {
        set_err(err, errlen, "%s: out of memory", path);
        return -1;
    }
    char *tmp = make_temp(path, gz, err, errlen);
    if (!tmp) {
        free(data);
        return -1;
    }
    int rc = -1;
    nifti_image *nim = make_nim(v, code, data, tmp);
    if (!nim) {
        set_err(err, errlen, "%s: out of memory", path);
        goto fail;
    }
    errno = 0;
    if (nim_write(nim) != 0) {
        set_err(err, errlen, "%s: write error on %s: %s", path, tmp,
                errno ? strerror(errno) : "nifticlib reported a failure");
        goto fail;
    }
    /* What goes into place must pass our own reader's checks (size, gzip trailer). */
    nii_hdr h;
    bool zgz;
    char why[512];
    if (precheck_file(tmp, &h, &zgz, why, sizeof why)) {
        set_err(err, errlen, "%s: the file nifticlib wrote does not check: %s", path, why);
        goto fail;
    }
    if (rename(tmp, path) != 0) {
        set_err(err, errlen, "%s: cannot rename %s into place: %s", path, tmp, strerror(errno));
        goto fail;
    }
    rc = 0;
fail:
    if (rc)
        unlink(tmp);
    free(tmp);
    nifti_image_free(nim);
    return rc;
}

/* ---- statistics and orientation ---- */

/* Linear-interpolated percentile p (0..100) of a[0..n), n > 0. */
static double percentile(float *a, size_t n, double p)
{
    double pos = p / 100.0 * (double)(n - 1);
    size_t k = (size_t)floor(pos);
    double fr = pos - (double)k;
    double lo = solver_select_kthf(a, n, k);
    if (fr == 0 || k + 1 >= n)
        return lo;
    /* After the selection everything right of k is >= a[k]: the next order statistic is their
     * minimum. */
    float hi = a[k + 1];
    for (size_t i = k + 2; i < n; i++)
        if (a[i] < hi)
            hi = a[i];
    return lo + fr * (hi - lo);
}

int cli_volume_stats_compute(const solver_volume *v, cli_volume_stats *st)
{
    size_t n = v->nx * v->ny * v->nz, m = 0, nz = 0;
    float *a = malloc((n ? n : 1) * sizeof *a);
    if (!a)
        return -1;
    double sum = 0, lo = 0, hi = 0;
    for (size_t i = 0; i < n; i++) {
        float x = v->data[i];
        if (!isfinite(x))
            continue;
        if (!m || x < lo)
            lo = x;
        if (!m || x > hi)
            hi = x;
        sum += x;
        nz += x != 0;
        a[m++] = x;
    }
    cli_volume_stats s = {.finite = m, .nonzero = nz, .min = lo, .max = hi};
    if (m) {
        s.mean = sum / (double)m;
        s.p1 = percentile(a, m, 1);
        s.p99 = percentile(a, m, 99);
    }
    free(a);
    *st = s;
    return 0;
}

void cli_volume_axcodes(const solver_volume *v, char codes[4])
{
    static const int perms[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2},
                                    {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
    const double *a = v->vox2world;
    int best = 0;
    double best_score = -1;
    for (int p = 0; p < 6; p++) {
        double score = 0;
        for (int c = 0; c < 3; c++) {
            double s = v->spacing[c] > 0 ? v->spacing[c] : 1;
            score += fabs(a[perms[p][c] * 4 + c]) / s;
        }
        if (score > best_score + 1e-12) {
            best_score = score;
            best = p;
        }
    }
    for (int c = 0; c < 3; c++) {
        int r = perms[best][c];
        bool pos = a[r * 4 + c] >= 0;
        codes[c] = pos ? "RAS"[r] : "LPI"[r];
    }
    codes[3] = 0;
}
