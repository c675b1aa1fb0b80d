/* nifti_io.c - NIfTI-1/2 and DICOM volumes in and out of solver_volume (see nifti_io.h).
 *
 * DESIGN. nifticlib trusts its input (a bit-flipped dim or vox_offset makes it
 * allocate what the header claims), prints to stderr, and its nifti_image_write
 * reports no errors; its nifti2_io.h also needs -I/usr/include/nifti, which the
 * Makefile does not pass. So the file format is handled here, in one pass over a
 * zlib stream (zlib reads uncompressed files unchanged): the header is decoded in
 * either byte order at the offsets of nifticlib's own nifti1.h/nifti2.h structs
 * and every field we rely on is checked; the size is checked against stat for a
 * .nii before anything is allocated; the first 3-D volume is read into a buffer
 * that grows only as data really arrives; and for a .gz the rest of the stream is
 * inflated to its end so a short file or a bad trailer (CRC, length) is an error.
 * The writer builds the 348-byte NIfTI-1 header and writes it to a temporary
 * file with checked stdio/zlib calls, then renames it into place. A DICOM folder
 * is converted by dcm2niix (run without a shell) into a private temporary folder
 * that is removed afterwards. */
#include "clients/nifti_io.h"

#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <stddef.h>
#include <assert.h>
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

#include <nifti/nifti1.h>
#include <nifti/nifti2.h>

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

/* ---- datatypes ---- */

typedef struct dtype_desc {
    int code;
    int bytes;
    const char *name;
    bool ok; /* we convert it to float */
} dtype_desc;

static const dtype_desc dtypes[] = {
    {DT_UINT8, 1, "UINT8", true},
    {DT_INT16, 2, "INT16", true},
    {DT_INT32, 4, "INT32", true},
    {DT_FLOAT32, 4, "FLOAT32", true},
    {DT_FLOAT64, 8, "FLOAT64", true},
    {DT_INT8, 1, "INT8", true},
    {DT_UINT16, 2, "UINT16", true},
    {DT_UINT32, 4, "UINT32", true},
    {DT_INT64, 8, "INT64", true},
    {DT_UINT64, 8, "UINT64", true},
    {DT_FLOAT128, 16, "FLOAT128", true},
    {DT_COMPLEX64, 8, "COMPLEX64", false},
    {DT_COMPLEX128, 16, "COMPLEX128", false},
    {DT_COMPLEX256, 32, "COMPLEX256", false},
    {DT_RGB24, 3, "RGB24", false},
    {DT_RGBA32, 4, "RGBA32", false},
    {DT_BINARY, 0, "BINARY", false},
};

static const dtype_desc *dtype_find(int code)
{
    for (size_t i = 0; i < sizeof dtypes / sizeof dtypes[0]; i++)
        if (dtypes[i].code == code)
            return &dtypes[i];
    return NULL;
}

/* ---- header decoding (either byte order) ---- */

typedef struct nii_hdr {
    int version; /* 1 or 2 */
    bool swapped;
    int64_t dim[8];
    int datatype, bitpix;
    double pixdim[8];
    int64_t vox_offset;
    double scl_slope, scl_inter;
    int qform_code, sform_code;
    double quatern[6]; /* b c d, qoffset x y z */
    double srow[12];   /* srow_x, srow_y, srow_z */
    int xyzt_units;
    const dtype_desc *dt;
    int64_t nvox_all; /* all volumes */
    int64_t nvox3;    /* first 3-D volume */
} nii_hdr;

static uint64_t get_u(const unsigned char *p, int n, bool swap)
{
    uint64_t v = 0;
    for (int i = 0; i < n; i++) {
        int b = swap ? i : n - 1 - i; /* little-endian on disk unless swapped */
        v = (v << 8) | p[b];
    }
    return v;
}

static int16_t get_i16(const unsigned char *b, size_t off, bool swap)
{
    return (int16_t)get_u(b + off, 2, swap);
}
static int32_t get_i32(const unsigned char *b, size_t off, bool swap)
{
    return (int32_t)get_u(b + off, 4, swap);
}
static int64_t get_i64(const unsigned char *b, size_t off, bool swap)
{
    return (int64_t)get_u(b + off, 8, swap);
}
static double get_f32(const unsigned char *b, size_t off, bool swap)
{
    uint32_t u = (uint32_t)get_u(b + off, 4, swap);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
static double get_f64(const unsigned char *b, size_t off, bool swap)
{
    uint64_t u = get_u(b + off, 8, swap);
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

/* Little-endian reads of the host: the formats are defined that way unless
 * swapped, and get_u() assembles bytes explicitly, so no host assumption. */

static void decode_v1(const unsigned char *b, bool sw, nii_hdr *h)
{
    for (int i = 0; i < 8; i++) {
        h->dim[i] = get_i16(b, 40 + 2 * (size_t)i, sw);
        h->pixdim[i] = get_f32(b, 76 + 4 * (size_t)i, sw);
    }
    h->datatype = get_i16(b, 70, sw);
    h->bitpix = get_i16(b, 72, sw);
    double vo = get_f32(b, 108, sw);
    h->vox_offset = (isfinite(vo) && vo >= 0 && vo < 1e15 && vo == floor(vo)) ? (int64_t)vo : -1;
    h->scl_slope = get_f32(b, 112, sw);
    h->scl_inter = get_f32(b, 116, sw);
    h->xyzt_units = b[123];
    h->qform_code = get_i16(b, 252, sw);
    h->sform_code = get_i16(b, 254, sw);
    for (int i = 0; i < 6; i++)
        h->quatern[i] = get_f32(b, 256 + 4 * (size_t)i, sw);
    for (int i = 0; i < 12; i++)
        h->srow[i] = get_f32(b, 280 + 4 * (size_t)i, sw);
}

static void decode_v2(const unsigned char *b, bool sw, nii_hdr *h)
{
    for (int i = 0; i < 8; i++) {
        h->dim[i] = get_i64(b, 16 + 8 * (size_t)i, sw);
        h->pixdim[i] = get_f64(b, 104 + 8 * (size_t)i, sw);
    }
    h->datatype = get_i16(b, 12, sw);
    h->bitpix = get_i16(b, 14, sw);
    h->vox_offset = get_i64(b, 168, sw);
    h->scl_slope = get_f64(b, 176, sw);
    h->scl_inter = get_f64(b, 184, sw);
    h->qform_code = get_i32(b, 344, sw);
    h->sform_code = get_i32(b, 348, sw);
    for (int i = 0; i < 6; i++)
        h->quatern[i] = get_f64(b, 352 + 8 * (size_t)i, sw);
    for (int i = 0; i < 12; i++)
        h->srow[i] = get_f64(b, 400 + 8 * (size_t)i, sw);
    h->xyzt_units = get_i32(b, 500, sw);
}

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

/* The decoders use literal offsets; nifticlib's structs pin them. */
static_assert(sizeof(nifti_1_header) == HDR1_SIZE, "NIfTI-1 header size");
static_assert(sizeof(nifti_2_header) == HDR2_SIZE, "NIfTI-2 header size");
static_assert(offsetof(nifti_1_header, dim) == 40 && offsetof(nifti_1_header, pixdim) == 76 &&
                  offsetof(nifti_1_header, vox_offset) == 108 &&
                  offsetof(nifti_1_header, xyzt_units) == 123 &&
                  offsetof(nifti_1_header, qform_code) == 252 &&
                  offsetof(nifti_1_header, quatern_b) == 256 &&
                  offsetof(nifti_1_header, srow_x) == 280 && offsetof(nifti_1_header, magic) == 344,
              "NIfTI-1 offsets");
static_assert(offsetof(nifti_2_header, dim) == 16 && offsetof(nifti_2_header, pixdim) == 104 &&
                  offsetof(nifti_2_header, vox_offset) == 168 &&
                  offsetof(nifti_2_header, qform_code) == 344 &&
                  offsetof(nifti_2_header, quatern_b) == 352 &&
                  offsetof(nifti_2_header, srow_x) == 400 &&
                  offsetof(nifti_2_header, xyzt_units) == 500,
              "NIfTI-2 offsets");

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

/* Checks the decoded fields. */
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
        if (i == 3)
            h->nvox3 = n;
    }
    if (h->dim[0] < 3)
        h->nvox3 = n;
    h->nvox_all = n;
    if (h->nvox3 > MAX_VOXELS) {
        set_err(err, errlen,
                "%s: %lld x %lld x %lld voxels (dim, header byte %d): more than 2^31 in one "
                "volume",
                path, (long long)h->dim[1], (long long)h->dim[2], (long long)h->dim[3], o->dim);
        return -1;
    }
    return 0;
}

static int check_type(const char *path, nii_hdr *h, const hdr_offsets *o, char *err, size_t errlen)
{
    h->dt = dtype_find(h->datatype);
    if (!h->dt) {
        set_err(err, errlen, "%s: datatype %d (header byte %d) is not a NIfTI datatype", path,
                h->datatype, o->datatype);
        return -1;
    }
    if (!h->dt->ok) {
        set_err(err, errlen,
                "%s: datatype %s (%d, header byte %d) is not supported (complex, RGB and binary "
                "volumes cannot be read as intensities)",
                path, h->dt->name, h->datatype, o->datatype);
        return -1;
    }
    if (h->bitpix != 8 * h->dt->bytes) {
        set_err(err, errlen, "%s: bitpix %d (header byte %d) does not match datatype %s (%d bits)",
                path, h->bitpix, o->bitpix, h->dt->name, 8 * h->dt->bytes);
        return -1;
    }
    if (h->nvox_all > INT64_MAX / 2 / h->dt->bytes) {
        set_err(err, errlen, "%s: data size overflows (dim, header byte %d)", path, o->dim);
        return -1;
    }
    return 0;
}

static int check_geometry(const char *path, nii_hdr *h, const hdr_offsets *o, char *err,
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
    for (int i = 1; i <= 3; i++) {
        double p = h->pixdim[i];
        if (i <= h->dim[0] && !(isfinite(p) && p >= 1e-9 && p <= 1e9)) {
            set_err(err, errlen, "%s: pixdim[%d] = %g (header byte %d): must be in [1e-9, 1e9]",
                    path, i, p, o->pixdim + i * o->pixdim_w);
            return -1;
        }
        if (i > h->dim[0] && !(isfinite(p) && p >= 1e-9 && p <= 1e9))
            h->pixdim[i] = 1; /* an axis the file does not have */
    }
    if (h->qform_code < 0 || h->qform_code > 5 || h->sform_code < 0 || h->sform_code > 5) {
        set_err(err, errlen, "%s: %s_code %d (header byte %d): must be 0..5", path,
                (h->qform_code < 0 || h->qform_code > 5) ? "qform" : "sform",
                (h->qform_code < 0 || h->qform_code > 5) ? h->qform_code : h->sform_code,
                (h->qform_code < 0 || h->qform_code > 5) ? o->qform : o->sform);
        return -1;
    }
    if (h->sform_code > 0) {
        for (int i = 0; i < 12; i++)
            if (!isfinite(h->srow[i]) || fabs(h->srow[i]) > 1e9) {
                set_err(err, errlen, "%s: srow_%c[%d] = %g (header byte %d) is not a sane number",
                        path, "xyz"[i / 4], i % 4, h->srow[i], o->srow + i * o->srow_w);
                return -1;
            }
        if (!affine_is_regular(h->srow)) {
            set_err(err, errlen,
                    "%s: the sform (srow_x/y/z, header byte %d) is singular or has a column "
                    "shorter than 1e-9",
                    path, o->srow);
            return -1;
        }
    } else if (h->qform_code > 0) {
        for (int i = 0; i < 6; i++)
            if (!isfinite(h->quatern[i]) || fabs(h->quatern[i]) > 1e9) {
                set_err(err, errlen, "%s: %s = %g (header byte %d) is not a sane number", path,
                        (const char *[]){"quatern_b", "quatern_c", "quatern_d", "qoffset_x",
                                         "qoffset_y", "qoffset_z"}[i],
                        h->quatern[i], o->quatern + i * o->quatern_w);
                return -1;
            }
        double bcd = h->quatern[0] * h->quatern[0] + h->quatern[1] * h->quatern[1] +
                     h->quatern[2] * h->quatern[2];
        if (bcd > 1.0 + 1e-4) {
            set_err(err, errlen,
                    "%s: quatern_b/c/d (header byte %d) are not a unit quaternion (b^2+c^2+d^2 = "
                    "%g)",
                    path, o->quatern, bcd);
            return -1;
        }
    }
    return 0;
}

/* Decodes and checks the first n bytes of a file. */
static int parse_header(const char *path, const unsigned char *b, size_t n, nii_hdr *h, char *err,
                        size_t errlen)
{
    memset(h, 0, sizeof *h);
    if (n < 4) {
        set_err(err, errlen, "%s: not a NIfTI file: %zu bytes, shorter than a header", path, n);
        return -1;
    }
    int32_t le = get_i32(b, 0, false), be = get_i32(b, 0, true);
    if (le == HDR1_SIZE || be == HDR1_SIZE) {
        h->version = 1;
        h->swapped = le != HDR1_SIZE;
    } else if (le == HDR2_SIZE || be == HDR2_SIZE) {
        h->version = 2;
        h->swapped = le != HDR2_SIZE;
    } else {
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
        if (memcmp(b + 344, "n+1", 4)) {
            set_err(err, errlen,
                    "%s: magic (byte 344) is not \"n+1\": not a single-file NIfTI-1 (.hdr/.img "
                    "pairs and ANALYZE are not read)",
                    path);
            return -1;
        }
        decode_v1(b, h->swapped, h);
    } else {
        if (memcmp(b + 4, "n+2\0\r\n\032\n", 8)) {
            set_err(err, errlen,
                    "%s: magic (byte 4) is not \"n+2\\0\\r\\n\\032\\n\": not a single-file "
                    "NIfTI-2",
                    path);
            return -1;
        }
        decode_v2(b, h->swapped, h);
    }
    const hdr_offsets *o = h->version == 1 ? &offs1 : &offs2;
    if (check_dims(path, h, o, err, errlen) || check_type(path, h, o, err, errlen) ||
        check_geometry(path, h, o, err, errlen))
        return -1;
    return 0;
}

/* ---- reading a file ---- */

static bool has_suffix(const char *s, const char *suf)
{
    size_t n = strlen(s), m = strlen(suf);
    return n >= m && !strcasecmp(s + n - m, suf);
}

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

/* Reads the first 3-D volume's bytes at vox_offset into a buffer that grows as data arrives
 * (a bit-flipped dim in a short .gz cannot make us allocate its claim). */
static int read_brick(const char *path, gzFile z, const nii_hdr *h, size_t pos, unsigned char **out,
                      char *err, size_t errlen)
{
    unsigned char skip[4096];
    while (pos < (size_t)h->vox_offset) {
        size_t n = (size_t)h->vox_offset - pos;
        size_t r = zread(z, skip, n > sizeof skip ? sizeof skip : n);
        pos += r;
        if (r == 0) {
            set_err(err, errlen, "%s: %s at byte %zu, before vox_offset %lld", path, zwhy(z), pos,
                    (long long)h->vox_offset);
            return -1;
        }
    }
    size_t need = (size_t)h->nvox3 * (size_t)h->dt->bytes, have = 0, cap = 0;
    unsigned char *buf = NULL;
    while (have < need) {
        if (have == cap) {
            size_t ncap = cap ? cap * 2 : ((size_t)1 << 20);
            ncap = ncap > need ? need : ncap;
            unsigned char *nb = realloc(buf, ncap);
            if (!nb) {
                free(buf);
                set_err(err, errlen, "%s: out of memory for %zu bytes of voxels", path, need);
                return -1;
            }
            buf = nb;
            cap = ncap;
        }
        size_t r = zread(z, buf + have, cap - have);
        have += r;
        if (r == 0) {
            free(buf);
            set_err(err, errlen,
                    "%s: truncated: the first volume ends at byte %zu (vox_offset %lld + %lld "
                    "voxels x %d bytes) but the data stops at byte %zu (%s)",
                    path, (size_t)h->vox_offset + need, (long long)h->vox_offset,
                    (long long)h->nvox3, h->dt->bytes, (size_t)h->vox_offset + have, zwhy(z));
            return -1;
        }
    }
    *out = buf;
    return 0;
}

/* For .gz: inflates the rest of the stream, checking its length against the header's and its
 * trailer (CRC, size). pos is the uncompressed bytes read so far. */
static int check_gz_rest(const char *path, gzFile z, const nii_hdr *h, int64_t pos, char *err,
                         size_t errlen)
{
    int64_t need = h->vox_offset + h->nvox_all * h->dt->bytes;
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
    if (e != Z_OK) {
        set_err(err, errlen, "%s: %s at uncompressed byte %lld", path, zwhy(z), (long long)pos);
        return -1;
    }
    if (pos < need) {
        set_err(err, errlen,
                "%s: truncated: the data ends at byte %lld (vox_offset %lld + %lld voxels x %d "
                "bytes) but the uncompressed stream has %lld",
                path, (long long)need, (long long)h->vox_offset, (long long)h->nvox_all,
                h->dt->bytes, (long long)pos);
        return -1;
    }
    return 0;
}

/* Opens path, decodes and checks the header, checks the size, and reads the first volume's
 * bytes (as stored: file byte order) into *data. */
static int load_file(const char *path, nii_hdr *h, bool *gz, unsigned char **data, char *err,
                     size_t errlen)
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
    int64_t need = h->vox_offset + h->nvox_all * h->dt->bytes;
    if (!*gz && (int64_t)st.st_size < need) {
        set_err(err, errlen,
                "%s: truncated: the data ends at byte %lld (vox_offset %lld + %lld voxels x %d "
                "bytes) but the file has %lld",
                path, (long long)need, (long long)h->vox_offset, (long long)h->nvox_all,
                h->dt->bytes, (long long)st.st_size);
        goto fail;
    }
    /* A NIfTI-1 header was read past its end when the data starts early; step back. */
    size_t pos = nh;
    if ((int64_t)nh > h->vox_offset) {
        if (gzseek(z, (z_off_t)h->vox_offset, SEEK_SET) < 0) {
            set_err(err, errlen, "%s: cannot seek to vox_offset %lld", path,
                    (long long)h->vox_offset);
            goto fail;
        }
        pos = (size_t)h->vox_offset;
    }
    unsigned char *buf;
    if (read_brick(path, z, h, pos, &buf, err, errlen))
        goto fail;
    if (*gz && check_gz_rest(path, z, h, h->vox_offset + h->nvox3 * h->dt->bytes, err, errlen)) {
        free(buf);
        goto fail;
    }
    *data = buf;
    rc = 0;
fail:
    if (gzclose_r(z) != Z_OK && rc == 0) {
        free(*data);
        set_err(err, errlen, "%s: read error (truncated or corrupt gzip stream)", path);
        rc = -1;
    }
    return rc;
}

/* Voxel i of the stored bytes as a double. */
static double voxel_value(const unsigned char *data, size_t i, int dt, int bytes, bool swap)
{
    const unsigned char *p = data + i * (size_t)bytes;
    if (dt == DT_FLOAT128) {
        unsigned char t[16];
        for (int k = 0; k < 16; k++)
            t[k] = swap ? p[15 - k] : p[k];
        long double ld;
        memcpy(&ld, t, sizeof ld < 16 ? sizeof ld : 16);
        return (double)ld;
    }
    uint64_t u = get_u(p, bytes, swap);
    switch (dt) {
    case DT_UINT8:
    case DT_UINT16:
    case DT_UINT32:
    case DT_UINT64: return (double)u;
    case DT_INT8: return (int8_t)u;
    case DT_INT16: return (int16_t)u;
    case DT_INT32: return (int32_t)u;
    case DT_INT64: return (double)(int64_t)u;
    case DT_FLOAT32: {
        uint32_t w = (uint32_t)u;
        float f;
        memcpy(&f, &w, sizeof f);
        return f;
    }
    case DT_FLOAT64: {
        double d;
        memcpy(&d, &u, sizeof d);
        return d;
    }
    default: return NAN;
    }
}

static double units_factor(int xyzt_units, const char **name)
{
    switch (xyzt_units & 7) {
    case NIFTI_UNITS_METER: *name = "m"; return 1000.0;
    case NIFTI_UNITS_MM: *name = "mm"; return 1.0;
    case NIFTI_UNITS_MICRON: *name = "um"; return 0.001;
    default: *name = "unknown"; return 1.0;
    }
}

/* The qform matrix (3x4) from the quaternion, pixdim and qfac (NIfTI-1 section on method 2:
 * R from the unit quaternion (a, b, c, d), a = sqrt(1 - b^2 - c^2 - d^2), columns scaled by
 * pixdim[1..3], the third also by qfac). */
static void qform_matrix(const nii_hdr *h, double m[12])
{
    double b = h->quatern[0], c = h->quatern[1], d = h->quatern[2];
    double a2 = 1.0 - (b * b + c * c + d * d);
    double a;
    if (a2 < 1e-7) { /* a 180 degree rotation: renormalise b, c, d */
        double s = sqrt(b * b + c * c + d * d);
        b /= s;
        c /= s;
        d /= s;
        a = 0;
    } else {
        a = sqrt(a2);
    }
    double r[9] = {a * a + b * b - c * c - d * d, 2 * (b * c - a * d),
                   2 * (b * d + a * c),           2 * (b * c + a * d),
                   a * a + c * c - b * b - d * d, 2 * (c * d - a * b),
                   2 * (b * d - a * c),           2 * (c * d + a * b),
                   a * a + d * d - b * b - c * c};
    double qfac = h->pixdim[0] < 0 ? -1 : 1;
    double s[3] = {h->pixdim[1], h->pixdim[2], h->pixdim[3] * qfac};
    for (int row = 0; row < 3; row++) {
        for (int col = 0; col < 3; col++)
            m[row * 4 + col] = r[row * 3 + col] * s[col];
        m[row * 4 + 3] = h->quatern[3 + row];
    }
}

/* vox2world from the checked header. */
static void set_affine(solver_volume *v, const nii_hdr *h, double f)
{
    if (h->sform_code > 0) {
        for (int i = 0; i < 12; i++)
            v->vox2world[i] = h->srow[i] * f;
        snprintf(v->xform, sizeof v->xform, "sform");
    } else if (h->qform_code > 0) {
        qform_matrix(h, v->vox2world);
        for (int i = 0; i < 12; i++)
            v->vox2world[i] *= f;
        snprintf(v->xform, sizeof v->xform, "qform");
    } else {
        memset(v->vox2world, 0, sizeof v->vox2world);
        for (int r = 0; r < 3; r++)
            v->vox2world[r * 4 + r] = h->pixdim[r + 1] * f;
        snprintf(v->xform, sizeof v->xform, "pixdim");
    }
    solver_volume_update_spacing(v);
}

static void fill_info(cli_volume_info *info, const nii_hdr *h, bool gz, double slope, double inter,
                      double f, const char *uname)
{
    memset(info, 0, sizeof *info);
    snprintf(info->format, sizeof info->format, "NIfTI-%d", h->version);
    info->version = h->version;
    info->gz = gz;
    info->swapped = h->swapped;
    memcpy(info->dim, h->dim, sizeof info->dim);
    info->datatype = h->datatype;
    snprintf(info->datatype_name, sizeof info->datatype_name, "%s", h->dt->name);
    info->scl_slope = slope;
    info->scl_inter = inter;
    info->qform_code = h->qform_code;
    info->sform_code = h->sform_code;
    info->unit_to_mm = f;
    snprintf(info->units, sizeof info->units, "%s", uname);
    info->vox_offset = h->vox_offset;
}

static int read_nifti(const char *path, solver_volume **out, cli_volume_info *info, char *err,
                      size_t errlen)
{
    nii_hdr h;
    bool gz;
    unsigned char *data = NULL;
    if (!has_suffix(path, ".nii") && !has_suffix(path, ".nii.gz")) {
        set_err(err, errlen, "%s: not a volume: a NIfTI file is named .nii or .nii.gz", path);
        return -1;
    }
    if (load_file(path, &h, &gz, &data, err, errlen))
        return -1;
    solver_volume *v = solver_volume_new((size_t)h.dim[1], (size_t)h.dim[2], (size_t)h.dim[3]);
    if (!v) {
        free(data);
        set_err(err, errlen, "%s: out of memory for %lld voxels", path, (long long)h.nvox3);
        return -1;
    }
    double slope = h.scl_slope, inter = h.scl_inter;
    if (!isfinite(slope) || slope == 0 || !isfinite(inter)) {
        slope = 1;
        inter = 0;
    }
    for (size_t i = 0; i < (size_t)h.nvox3; i++)
        v->data[i] =
            (float)(voxel_value(data, i, h.datatype, h.dt->bytes, h.swapped) * slope + inter);
    free(data);
    const char *uname;
    double f = units_factor(h.xyzt_units, &uname);
    set_affine(v, &h, f);
    snprintf(v->source, sizeof v->source, "%s", path);
    if (info)
        fill_info(info, &h, gz, slope, inter, f, uname);
    *out = v;
    return 0;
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

/* ---- writing ---- */

static void put_u(unsigned char *b, size_t off, uint64_t v, int n)
{
    for (int i = 0; i < n; i++)
        b[off + (size_t)i] = (unsigned char)(v >> (8 * i));
}
static void put_i16(unsigned char *b, size_t off, int v) { put_u(b, off, (uint16_t)(int16_t)v, 2); }
static void put_f32(unsigned char *b, size_t off, double d)
{
    float f = (float)d;
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    put_u(b, off, u, 4);
}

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

/* The NIfTI quaternion (b, c, d; a >= 0 implied) and qfac of A = R diag(s) [diag(1,1,qfac)],
 * A's columns orthogonal with norms s. */
static void rotation_to_quatern(const double *a, const double *s, double *qb, double *qc,
                                double *qd, double *qfac)
{
    double r[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            r[i][j] = a[i * 4 + j] / s[j];
    double det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) -
                 r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0]) +
                 r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    *qfac = det < 0 ? -1 : 1;
    if (det < 0)
        for (int i = 0; i < 3; i++)
            r[i][2] = -r[i][2];
    double tr = r[0][0] + r[1][1] + r[2][2], qa, b, c, d;
    if (tr > 0) {
        qa = 0.5 * sqrt(1 + tr);
        b = (r[2][1] - r[1][2]) / (4 * qa);
        c = (r[0][2] - r[2][0]) / (4 * qa);
        d = (r[1][0] - r[0][1]) / (4 * qa);
    } else if (r[0][0] >= r[1][1] && r[0][0] >= r[2][2]) {
        b = 0.5 * sqrt(1 + r[0][0] - r[1][1] - r[2][2]);
        qa = (r[2][1] - r[1][2]) / (4 * b);
        c = (r[0][1] + r[1][0]) / (4 * b);
        d = (r[0][2] + r[2][0]) / (4 * b);
    } else if (r[1][1] >= r[2][2]) {
        c = 0.5 * sqrt(1 + r[1][1] - r[0][0] - r[2][2]);
        qa = (r[0][2] - r[2][0]) / (4 * c);
        b = (r[0][1] + r[1][0]) / (4 * c);
        d = (r[1][2] + r[2][1]) / (4 * c);
    } else {
        d = 0.5 * sqrt(1 + r[2][2] - r[0][0] - r[1][1]);
        qa = (r[1][0] - r[0][1]) / (4 * d);
        b = (r[0][2] + r[2][0]) / (4 * d);
        c = (r[1][2] + r[2][1]) / (4 * d);
    }
    double sign = qa < 0 ? -1 : 1; /* NIfTI stores the quaternion with a >= 0 */
    *qb = sign * b;
    *qc = sign * c;
    *qd = sign * d;
}

/* The 348-byte header plus the 4-byte extension flag (no extensions). */
static void build_header(unsigned char *b, const solver_volume *v, int code, int bytes)
{
    memset(b, 0, HDR1_SIZE + 4);
    put_u(b, 0, HDR1_SIZE, 4);
    put_i16(b, 40, 3);
    put_i16(b, 42, (int)v->nx);
    put_i16(b, 44, (int)v->ny);
    put_i16(b, 46, (int)v->nz);
    for (int i = 4; i < 8; i++)
        put_i16(b, 40 + 2 * (size_t)i, 1);
    put_i16(b, 70, code);
    put_i16(b, 72, 8 * bytes);
    double s[3];
    for (int c = 0; c < 3; c++) {
        double q = 0;
        for (int r = 0; r < 3; r++)
            q += v->vox2world[r * 4 + c] * v->vox2world[r * 4 + c];
        s[c] = sqrt(q);
    }
    const double *a = v->vox2world;
    double qfac = 1;
    double qb = 0, qc = 0, qd = 0;
    bool rot = is_rotation_scale(a, s);
    if (rot)
        rotation_to_quatern(a, s, &qb, &qc, &qd, &qfac);
    put_f32(b, 76, qfac);
    for (int c = 0; c < 3; c++)
        put_f32(b, 80 + 4 * (size_t)c, s[c] > 0 ? s[c] : 1);
    put_f32(b, 108, HDR1_SIZE + 4);
    put_f32(b, 112, 1); /* scl_slope */
    put_f32(b, 116, 0); /* scl_inter */
    b[123] = NIFTI_UNITS_MM;
    memcpy(b + 148, "bonecap", 7); /* descrip */
    put_i16(b, 252, rot ? NIFTI_XFORM_SCANNER_ANAT : NIFTI_XFORM_UNKNOWN);
    put_i16(b, 254, NIFTI_XFORM_SCANNER_ANAT);
    put_f32(b, 256, qb);
    put_f32(b, 260, qc);
    put_f32(b, 264, qd);
    for (int r = 0; r < 3; r++)
        put_f32(b, 268 + 4 * (size_t)r, a[r * 4 + 3]);
    for (int i = 0; i < 12; i++)
        put_f32(b, 280 + 4 * (size_t)i, a[i]);
    memcpy(b + 344, "n+1", 4);
}

static double clampd(double x, double lo, double hi)
{
    if (!(x == x))
        return 0;
    return x < lo ? lo : x > hi ? hi : x;
}

/* The voxels in the file's type and byte order (little-endian). */
static unsigned char *encode_data(const solver_volume *v, int dtype, size_t n, size_t *len)
{
    int bytes = dtype == CLI_NIFTI_UINT8 ? 1 : dtype == CLI_NIFTI_INT16 ? 2 : 4;
    unsigned char *d = malloc(n * (size_t)bytes);
    if (!d)
        return NULL;
    for (size_t i = 0; i < n; i++) {
        double x = v->data[i];
        if (dtype == CLI_NIFTI_UINT8) {
            d[i] = (unsigned char)clampd(nearbyint(x), 0, 255);
        } else if (dtype == CLI_NIFTI_INT16) {
            put_u(d, 2 * i, (uint16_t)(int16_t)clampd(nearbyint(x), -32768, 32767), 2);
        } else {
            uint32_t u;
            memcpy(&u, &v->data[i], sizeof u);
            put_u(d, 4 * i, u, 4);
        }
    }
    *len = n * (size_t)bytes;
    return d;
}

static int write_bytes(int fd, bool gz, const unsigned char *hdr, size_t hlen,
                       const unsigned char *data, size_t dlen)
{
    if (gz) {
        gzFile z = gzdopen(fd, "wb6");
        if (!z) {
            close(fd);
            return -1;
        }
        bool ok = gzwrite(z, hdr, (unsigned)hlen) == (int)hlen;
        for (size_t off = 0; ok && off < dlen;) {
            size_t n = dlen - off > (1u << 24) ? (1u << 24) : dlen - off;
            ok = gzwrite(z, data + off, (unsigned)n) == (int)n;
            off += n;
        }
        return (gzclose_w(z) == Z_OK && ok) ? 0 : -1;
    }
    FILE *f = fdopen(fd, "wb");
    if (!f) {
        close(fd);
        return -1;
    }
    bool ok = fwrite(hdr, 1, hlen, f) == hlen && fwrite(data, 1, dlen, f) == dlen &&
              fflush(f) == 0 && fsync(fileno(f)) == 0;
    return (fclose(f) == 0 && ok) ? 0 : -1;
}

int cli_volume_write(const char *path, const solver_volume *v, int dtype, char *err, size_t errlen)
{
    if (!path || !v || !v->data) {
        set_err(err, errlen, "%s: nothing to write", path ? path : "(null)");
        return -1;
    }
    bool gz = has_suffix(path, ".nii.gz");
    if (!gz && !has_suffix(path, ".nii")) {
        set_err(err, errlen, "%s: the name must end in .nii or .nii.gz", path);
        return -1;
    }
    int code = dtype == CLI_NIFTI_FLOAT32 ? DT_FLOAT32
               : dtype == CLI_NIFTI_UINT8 ? DT_UINT8
               : dtype == CLI_NIFTI_INT16 ? DT_INT16
                                          : 0;
    if (!code) {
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
    unsigned char hdr[HDR1_SIZE + 4];
    size_t dlen;
    build_header(hdr, v, code, dtype == CLI_NIFTI_UINT8 ? 1 : dtype == CLI_NIFTI_INT16 ? 2 : 4);
    unsigned char *data = encode_data(v, dtype, v->nx * v->ny * v->nz, &dlen);
    if (!data) {
        set_err(err, errlen, "%s: out of memory", path);
        return -1;
    }
    int rc = -1;
    size_t plen = strlen(path) + 16;
    char *tmp = malloc(plen);
    if (!tmp) {
        set_err(err, errlen, "%s: out of memory", path);
        goto fail;
    }
    snprintf(tmp, plen, "%s.tmpXXXXXX", path);
    int fd = mkstemp(tmp);
    if (fd < 0) {
        set_err(err, errlen, "%s: cannot create %s: %s", path, tmp, strerror(errno));
        goto fail;
    }
    if (fchmod(fd, 0644) != 0 || write_bytes(fd, gz, hdr, sizeof hdr, data, dlen) != 0) {
        set_err(err, errlen, "%s: write error: %s", path, errno ? strerror(errno) : "short write");
        unlink(tmp);
        goto fail;
    }
    if (rename(tmp, path) != 0) {
        set_err(err, errlen, "%s: cannot rename %s into place: %s", path, tmp, strerror(errno));
        unlink(tmp);
        goto fail;
    }
    rc = 0;
fail:
    free(tmp);
    free(data);
    return rc;
}

/* ---- statistics and orientation ---- */

/* The k-th smallest of a[0..n) (partially reorders a). */
static float select_kth(float *a, size_t n, size_t k)
{
    size_t lo = 0, hi = n - 1;
    while (lo < hi) {
        float p = a[lo + (hi - lo) / 2];
        size_t i = lo, j = hi;
        while (i <= j) {
            while (a[i] < p)
                i++;
            while (a[j] > p)
                j--;
            if (i <= j) {
                float t = a[i];
                a[i] = a[j];
                a[j] = t;
                i++;
                if (j == 0)
                    break;
                j--;
            }
        }
        if (k <= j)
            hi = j;
        else if (k >= i)
            lo = i;
        else
            break;
    }
    return a[k];
}

/* Linear-interpolated percentile p (0..100) of a[0..n), n > 0. */
static double percentile(float *a, size_t n, double p)
{
    double pos = p / 100.0 * (double)(n - 1);
    size_t k = (size_t)floor(pos);
    double fr = pos - (double)k;
    double lo = select_kth(a, n, k);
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
