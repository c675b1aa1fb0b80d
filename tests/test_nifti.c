/* test_nifti.c - clients/nifti_io: NIfTI-1/2 reading and writing, DICOM through dcm2niix,
 * `bonecap mri info`. Round trips (float32, uint8, int16; .nii and .nii.gz; oblique
 * affines through sform and qform), headers built byte by byte here (NIfTI-2,
 * big-endian, scaling, units, 4-D, unsupported types), every truncation and a few
 * hundred corruptions of a small file, and the real volumes in $BONECAP_DATA/mri. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <fcntl.h>

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <unistd.h>

#include "clients/nifti_io.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

static char tmpdir[64];
static char bonecap[512];

static int setup(void **state)
{
    snprintf(tmpdir, sizeof tmpdir, "/tmp/bonecap-nifti-XXXXXX");
    assert_non_null(mkdtemp(tmpdir));
    return 0;
}

static int teardown(void **state) { return tu_remove_tree(tmpdir); }

static const char *tmp_path(char *buf, size_t size, const char *name)
{
    snprintf(buf, size, "%s/%s", tmpdir, name);
    return buf;
}

static void assert_close(double a, double b, double tol, const char *what)
{
    if (!(fabs(a - b) <= tol))
        fail_msg("%s: %.9g vs %.9g (tolerance %g)", what, a, b, tol);
}

static void assert_err_has(const char *err, const char *needle)
{
    if (!strstr(err, needle))
        fail_msg("error \"%s\" lacks \"%s\"", err, needle);
}

/* ---- volumes made here ---- */

/* A = R(axis (1,2,3), 30 deg) diag(0.7, 0.8, 1.9) + t; flip negates column 0 (det < 0). */
static void oblique_affine(double a[12], bool flip)
{
    double ax[3] = {1, 2, 3}, n = sqrt(14.0), th = 30 * M_PI / 180;
    double x = ax[0] / n, y = ax[1] / n, z = ax[2] / n, c = cos(th), s = sin(th), t = 1 - c;
    double r[9] = {t * x * x + c,     t * x * y - s * z, t * x * z + s * y,
                   t * x * y + s * z, t * y * y + c,     t * y * z - s * x,
                   t * x * z - s * y, t * y * z + s * x, t * z * z + c};
    double sc[3] = {0.7 * (flip ? -1 : 1), 0.8, 1.9}, tr[3] = {-10.5, 20.25, 33};
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++)
            a[i * 4 + j] = r[i * 3 + j] * sc[j];
        a[i * 4 + 3] = tr[i];
    }
}

static solver_volume *make_vol(size_t nx, size_t ny, size_t nz, bool flip)
{
    solver_volume *v = solver_volume_new(nx, ny, nz);
    assert_non_null(v);
    size_t n = nx * ny * nz;
    for (size_t i = 0; i < n; i++)
        v->data[i] = (float)((double)i * 0.37 - 7.125);
    oblique_affine(v->vox2world, flip);
    solver_volume_update_spacing(v);
    return v;
}

static void assert_affine_close(const solver_volume *a, const double *b, double tol)
{
    for (int i = 0; i < 12; i++) {
        char what[32];
        snprintf(what, sizeof what, "vox2world[%d]", i);
        assert_close(a->vox2world[i], b[i], tol, what);
    }
}

/* Sends stderr to tmpdir/stderr.log until quiet_end, which fails the test if anything was
 * printed there: nifticlib must stay quiet whatever the file. */
static int quiet_begin(void)
{
    char log[128];
    snprintf(log, sizeof log, "%s/stderr.log", tmpdir);
    fflush(stderr);
    int saved = dup(2);
    int fd = open(log, O_WRONLY | O_CREAT | O_TRUNC, 0600);
    assert_true(saved >= 0 && fd >= 0);
    assert_int_equal(dup2(fd, 2), 2);
    assert_int_equal(close(fd), 0);
    return saved;
}

static void quiet_end(int saved, const char *what)
{
    char log[128];
    snprintf(log, sizeof log, "%s/stderr.log", tmpdir);
    fflush(stderr);
    assert_int_equal(dup2(saved, 2), 2);
    assert_int_equal(close(saved), 0);
    size_t len;
    char *s = tu_slurp(NULL, log, &len);
    if (len)
        fail_msg("%s printed %zu bytes to stderr: %s", what, len, s);
    free(s);
}

/* cli_volume_read, checked to print nothing. */
static int read_quiet(const char *path, solver_volume **v, char *err, size_t errlen)
{
    int saved = quiet_begin();
    int rc = cli_volume_read(path, v, err, errlen);
    quiet_end(saved, path);
    return rc;
}

/* Reads a file expected to be good. */
static solver_volume *read_ok(const char *path)
{
    solver_volume *v = NULL;
    char err[1024] = "";
    if (read_quiet(path, &v, err, sizeof err))
        fail_msg("reading %s: %s", path, err);
    assert_non_null(v);
    return v;
}

/* Reads a file expected to be bad: -1, the output untouched, an error naming the file. */
static void read_bad(const char *path, const char *needle)
{
    solver_volume *sentinel = (solver_volume *)&sentinel;
    solver_volume *v = sentinel;
    char err[1024] = "";
    int rc = read_quiet(path, &v, err, sizeof err);
    if (rc != -1)
        fail_msg("%s was read (rc %d), expected an error with \"%s\"", path, rc, needle);
    assert_ptr_equal(v, sentinel);
    assert_err_has(err, path);
    if (needle)
        assert_err_has(err, needle);
}

static void write_ok(const char *path, const solver_volume *v, int dtype)
{
    char err[1024] = "";
    int saved = quiet_begin();
    int rc = cli_volume_write(path, v, dtype, err, sizeof err);
    quiet_end(saved, path);
    if (rc)
        fail_msg("writing %s: %s", path, err);
}

static void write_file(const char *path, const void *buf, size_t len)
{
    FILE *f = fopen(path, "wb");
    assert_non_null(f);
    assert_int_equal(fwrite(buf, 1, len, f), len);
    assert_int_equal(fclose(f), 0);
}

/* ---- headers built byte by byte (independently of the writer) ---- */

typedef struct hdr_spec {
    int version; /* 1 or 2 */
    bool be;     /* big-endian */
    int64_t dim[8];
    int datatype, bitpix;
    double pixdim[8];
    int64_t vox_offset; /* 0: right after the header + 4 */
    double slope, inter;
    int qcode, scode;
    double quat[6];
    double srow[12];
    int units;
} hdr_spec;

static void put(unsigned char *b, size_t off, uint64_t v, int n, bool be)
{
    for (int i = 0; i < n; i++)
        b[off + (size_t)(be ? n - 1 - i : i)] = (unsigned char)(v >> (8 * i));
}
static void putf(unsigned char *b, size_t off, double d, bool be)
{
    float f = (float)d;
    uint32_t u;
    memcpy(&u, &f, 4);
    put(b, off, u, 4, be);
}
static void putd(unsigned char *b, size_t off, double d, bool be)
{
    uint64_t u;
    memcpy(&u, &d, 8);
    put(b, off, u, 8, be);
}

/* Writes the header (and the 4 extension bytes) into b; returns vox_offset. */
static size_t mk_header(unsigned char *b, const hdr_spec *s)
{
    bool be = s->be;
    size_t len = s->version == 1 ? 348 : 540;
    size_t vo = s->vox_offset ? (size_t)s->vox_offset : len + 4;
    memset(b, 0, vo);
    put(b, 0, len, 4, be);
    if (s->version == 1) {
        for (int i = 0; i < 8; i++) {
            put(b, 40 + 2 * (size_t)i, (uint64_t)s->dim[i], 2, be);
            putf(b, 76 + 4 * (size_t)i, s->pixdim[i], be);
        }
        put(b, 70, (uint64_t)s->datatype, 2, be);
        put(b, 72, (uint64_t)s->bitpix, 2, be);
        putf(b, 108, (double)vo, be);
        putf(b, 112, s->slope, be);
        putf(b, 116, s->inter, be);
        b[123] = (unsigned char)s->units;
        put(b, 252, (uint64_t)s->qcode, 2, be);
        put(b, 254, (uint64_t)s->scode, 2, be);
        for (int i = 0; i < 6; i++)
            putf(b, 256 + 4 * (size_t)i, s->quat[i], be);
        for (int i = 0; i < 12; i++)
            putf(b, 280 + 4 * (size_t)i, s->srow[i], be);
        memcpy(b + 344, "n+1", 4);
    } else {
        memcpy(b + 4, "n+2\0\r\n\032\n", 8);
        put(b, 12, (uint64_t)s->datatype, 2, be);
        put(b, 14, (uint64_t)s->bitpix, 2, be);
        for (int i = 0; i < 8; i++) {
            put(b, 16 + 8 * (size_t)i, (uint64_t)s->dim[i], 8, be);
            putd(b, 104 + 8 * (size_t)i, s->pixdim[i], be);
        }
        put(b, 168, vo, 8, be);
        putd(b, 176, s->slope, be);
        putd(b, 184, s->inter, be);
        put(b, 344, (uint64_t)s->qcode, 4, be);
        put(b, 348, (uint64_t)s->scode, 4, be);
        for (int i = 0; i < 6; i++)
            putd(b, 352 + 8 * (size_t)i, s->quat[i], be);
        for (int i = 0; i < 12; i++)
            putd(b, 400 + 8 * (size_t)i, s->srow[i], be);
        put(b, 500, (uint64_t)s->units, 4, be);
    }
    return vo;
}

/* A 4x3x2 int16 spec with pixdim 1.5, 2, 2.5 and no xform. */
static hdr_spec small_spec(int version, bool be)
{
    hdr_spec s = {.version = version,
                  .be = be,
                  .dim = {3, 4, 3, 2, 1, 1, 1, 1},
                  .datatype = 4,
                  .bitpix = 16,
                  .pixdim = {1, 1.5, 2, 2.5, 0, 0, 0, 0},
                  .units = 2};
    return s;
}

/* Writes the header of s and n int16 voxels 0, 3, 6, ... to name; returns the file size. */
static size_t write_spec(const char *path, const hdr_spec *s, size_t n)
{
    unsigned char *b = calloc(1, 1024 + 2 * n);
    assert_non_null(b);
    size_t vo = mk_header(b, s);
    size_t min = s->version == 1 ? 352 : 544; /* a bad vox_offset must not overwrite the header */
    vo = vo < min ? min : vo;
    for (size_t i = 0; i < n; i++)
        put(b, vo + 2 * i, (uint64_t)(int16_t)(3 * i), 2, s->be);
    write_file(path, b, vo + 2 * n);
    free(b);
    return vo + 2 * n;
}

/* ---- round trips ---- */

static void round_trip_float(const char *name, bool flip)
{
    char p[256];
    tmp_path(p, sizeof p, name);
    solver_volume *v = make_vol(7, 5, 3, flip);
    write_ok(p, v, CLI_NIFTI_FLOAT32);
    solver_volume *w = read_ok(p);
    assert_int_equal(w->nx, 7);
    assert_int_equal(w->ny, 5);
    assert_int_equal(w->nz, 3);
    assert_string_equal(w->xform, "sform");
    assert_string_equal(w->source, p);
    assert_affine_close(w, v->vox2world, 1e-4);
    assert_close(w->spacing[0], 0.7, 1e-5, "spacing i");
    assert_close(w->spacing[2], 1.9, 1e-5, "spacing k");
    assert_memory_equal(w->data, v->data, 7 * 5 * 3 * sizeof(float));
    solver_volume_free(w);
    solver_volume_free(v);
}

static void test_float32_round_trip_keeps_voxels_and_oblique_affine(void **state)
{
    round_trip_float("f.nii", false);
    round_trip_float("f.nii.gz", false);
    round_trip_float("flip.nii", true);
    round_trip_float("flip.nii.gz", true);
}

/* Sets the int16 at off of a file. */
static void patch16(const char *path, long off, int v)
{
    FILE *f = fopen(path, "r+b");
    assert_non_null(f);
    unsigned char b[2] = {(unsigned char)(v & 0xff), (unsigned char)((v >> 8) & 0xff)};
    assert_int_equal(fseek(f, off, SEEK_SET), 0);
    assert_int_equal(fwrite(b, 1, 2, f), 2);
    assert_int_equal(fclose(f), 0);
}

static void test_qform_written_from_the_rotation_reproduces_the_affine(void **state)
{
    for (int flip = 0; flip < 2; flip++) {
        char p[256];
        tmp_path(p, sizeof p, flip ? "q1.nii" : "q0.nii");
        solver_volume *v = make_vol(4, 4, 4, flip);
        write_ok(p, v, CLI_NIFTI_FLOAT32);
        char *b = tu_slurp(NULL, p, NULL);
        assert_int_equal((unsigned char)b[252], 1); /* qform_code */
        assert_int_equal((unsigned char)b[254], 1); /* sform_code */
        free(b);
        patch16(p, 254, 0); /* without the sform the qform is used */
        solver_volume *w = read_ok(p);
        assert_string_equal(w->xform, "qform");
        assert_affine_close(w, v->vox2world, 1e-4);
        solver_volume_free(w);
        patch16(p, 252, 0); /* without either, pixdim */
        w = read_ok(p);
        assert_string_equal(w->xform, "pixdim");
        assert_close(w->vox2world[0], 0.7, 1e-5, "pixdim 1");
        assert_close(w->vox2world[5], 0.8, 1e-5, "pixdim 2");
        assert_close(w->vox2world[10], 1.9, 1e-5, "pixdim 3");
        assert_close(w->vox2world[3], 0, 0, "no offset");
        solver_volume_free(w);
        solver_volume_free(v);
    }
}

static void test_sheared_affine_gets_sform_only(void **state)
{
    char p[256];
    tmp_path(p, sizeof p, "shear.nii");
    solver_volume *v = make_vol(3, 3, 3, false);
    double a[12] = {1, 0.5, 0, 4, 0, 1, 0, 5, 0, 0, 2, 6};
    memcpy(v->vox2world, a, sizeof a);
    solver_volume_update_spacing(v);
    write_ok(p, v, CLI_NIFTI_FLOAT32);
    char *b = tu_slurp(NULL, p, NULL);
    assert_int_equal((unsigned char)b[252], 0);
    assert_int_equal((unsigned char)b[254], 1);
    free(b);
    solver_volume *w = read_ok(p);
    assert_string_equal(w->xform, "sform");
    assert_affine_close(w, a, 1e-6);
    solver_volume_free(w);
    solver_volume_free(v);
}

static void test_uint8_and_int16_round_and_clamp(void **state)
{
    const float in[8] = {-3.6f, 0.4f, 1.6f, 254.6f, 300.0f, NAN, -40000.0f, 40000.0f};
    const float u8[8] = {0, 0, 2, 255, 255, 0, 0, 255};
    const float i16[8] = {-4, 0, 2, 255, 300, 0, -32768, 32767};
    const char *names[4] = {"u8.nii", "u8.nii.gz", "i16.nii", "i16.nii.gz"};
    for (int t = 0; t < 4; t++) {
        solver_volume *v = solver_volume_new(2, 2, 2);
        assert_non_null(v);
        memcpy(v->data, in, sizeof in);
        char p[256];
        tmp_path(p, sizeof p, names[t]);
        write_ok(p, v, t < 2 ? CLI_NIFTI_UINT8 : CLI_NIFTI_INT16);
        solver_volume *w = read_ok(p);
        assert_memory_equal(w->data, t < 2 ? u8 : i16, sizeof u8);
        assert_string_equal(w->xform, "sform");
        assert_affine_close(w, v->vox2world, 0);
        cli_volume_info fi;
        solver_volume *x;
        char err[256];
        assert_int_equal(cli_volume_read_info(p, &x, &fi, err, sizeof err), 0);
        assert_string_equal(fi.datatype_name, t < 2 ? "UINT8" : "INT16");
        assert_int_equal(fi.gz, t % 2 == 1);
        solver_volume_free(x);
        solver_volume_free(w);
        solver_volume_free(v);
    }
}

/* nifticlib sets non-finite float voxels to 0 as it reads them; the rest pass unchanged. */
static void test_nonfinite_float_voxels_read_as_zero(void **state)
{
    const float in[8] = {NAN, 1.5f, INFINITY, -2.25f, -INFINITY, 1e30f, -0.0f, 7};
    const float want[8] = {0, 1.5f, 0, -2.25f, 0, 1e30f, -0.0f, 7}; /* -0 stays */
    const char *names[2] = {"nan.nii", "nan.nii.gz"};
    for (int gz = 0; gz < 2; gz++) {
        solver_volume *v = solver_volume_new(2, 2, 2);
        assert_non_null(v);
        memcpy(v->data, in, sizeof in);
        char p[256];
        write_ok(tmp_path(p, sizeof p, names[gz]), v, CLI_NIFTI_FLOAT32);
        solver_volume *w = read_ok(p);
        assert_memory_equal(w->data, want, sizeof want);
        solver_volume_free(w);
        solver_volume_free(v);
    }
    /* A scaled value too large for a float is 0 too: 3 i x 1e300 + 1. */
    char p[256];
    hdr_spec s = small_spec(2, true);
    s.slope = 1e300;
    s.inter = 1;
    write_spec(tmp_path(p, sizeof p, "big.nii"), &s, 24);
    solver_volume *w = read_ok(p);
    assert_close(w->data[0], 1, 0, "voxel 0");
    for (size_t i = 1; i < 24; i++)
        assert_close(w->data[i], 0, 0, "overflowed voxel");
    solver_volume_free(w);
}

static void test_write_refuses_bad_names_and_leaves_no_temp_file(void **state)
{
    solver_volume *v = make_vol(2, 2, 2, false);
    char p[256], err[512] = "";
    tmp_path(p, sizeof p, "x.img");
    assert_int_equal(cli_volume_write(p, v, CLI_NIFTI_FLOAT32, err, sizeof err), -1);
    assert_err_has(err, ".nii or .nii.gz");
    tmp_path(p, sizeof p, "no-such-dir/x.nii");
    assert_int_equal(cli_volume_write(p, v, CLI_NIFTI_FLOAT32, err, sizeof err), -1);
    assert_err_has(err, "no-such-dir/x.nii");
    tmp_path(p, sizeof p, "t.nii");
    v->vox2world[1] = v->vox2world[5] = v->vox2world[9] = 0; /* column j of zero length */
    assert_int_equal(cli_volume_write(p, v, CLI_NIFTI_FLOAT32, err, sizeof err), -1);
    assert_err_has(err, "singular");
    oblique_affine(v->vox2world, false);
    v->vox2world[3] = NAN;
    assert_int_equal(cli_volume_write(p, v, CLI_NIFTI_FLOAT32, err, sizeof err), -1);
    oblique_affine(v->vox2world, false);
    assert_int_equal(cli_volume_write(p, v, 99, err, sizeof err), -1);
    assert_err_has(err, "type");
    write_ok(p, v, CLI_NIFTI_FLOAT32);
    write_ok(p, v, CLI_NIFTI_INT16); /* replaces it */
    char cmd[512];
    snprintf(cmd, sizeof cmd, "ls %s | grep -c tmp", tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 1); /* grep found nothing */
    solver_volume_free(v);
}

/* ---- headers made here ---- */

static void test_nifti2_and_big_endian_headers_read_the_same(void **state)
{
    for (int version = 1; version <= 2; version++)
        for (int be = 0; be < 2; be++) {
            char p[256], name[32];
            snprintf(name, sizeof name, "h%d%s.nii", version, be ? "be" : "le");
            hdr_spec s = small_spec(version, be);
            write_spec(tmp_path(p, sizeof p, name), &s, 24);
            cli_volume_info fi;
            solver_volume *v;
            char err[512];
            if (cli_volume_read_info(p, &v, &fi, err, sizeof err))
                fail_msg("%s", err);
            assert_int_equal(fi.version, version);
            assert_int_equal(fi.swapped, be);
            assert_int_equal(v->nx, 4);
            assert_int_equal(v->ny, 3);
            assert_int_equal(v->nz, 2);
            assert_string_equal(v->xform, "pixdim");
            assert_close(v->spacing[0], 1.5, 0, "dx");
            assert_close(v->spacing[2], 2.5, 0, "dz");
            for (size_t i = 0; i < 24; i++)
                assert_close(v->data[i], 3.0 * (double)i, 0, "voxel");
            solver_volume_free(v);
        }
}

static void test_scaling_units_and_first_volume_of_4d(void **state)
{
    char p[256];
    hdr_spec s = small_spec(1, false);
    s.dim[0] = 4;
    s.dim[4] = 3; /* three volumes; the first is read */
    s.slope = 0.5;
    s.inter = -2;
    s.units = 1; /* metres */
    s.scode = 1;
    double sr[12] = {0.001, 0, 0, 0.1, 0, 0.002, 0, 0.2, 0, 0, -0.003, 0.3};
    memcpy(s.srow, sr, sizeof sr);
    write_spec(tmp_path(p, sizeof p, "4d.nii"), &s, 72);
    cli_volume_info fi;
    solver_volume *v;
    char err[512];
    if (cli_volume_read_info(p, &v, &fi, err, sizeof err))
        fail_msg("%s", err);
    assert_int_equal(fi.dim[4], 3);
    assert_string_equal(fi.units, "m");
    assert_int_equal(v->nx * v->ny * v->nz, 24);
    assert_close(v->data[0], -2, 0, "v0");
    assert_close(v->data[23], 23 * 3 * 0.5 - 2, 0, "v23");
    assert_close(v->vox2world[0], 1, 1e-6, "m -> mm");
    assert_close(v->vox2world[3], 100, 1e-4, "offset m -> mm");
    assert_close(v->vox2world[10], -3, 1e-6, "z");
    char codes[4];
    cli_volume_axcodes(v, codes);
    assert_string_equal(codes, "RAI");
    solver_volume_free(v);
    /* Truncating the unread volumes is still an error: the file is short. */
    write_spec(p, &s, 71);
    read_bad(p, "truncated");
    s.units = 3; /* microns */
    write_spec(p, &s, 72);
    v = read_ok(p);
    assert_close(v->vox2world[0], 1e-6, 1e-12, "um -> mm");
    solver_volume_free(v);
}

static void test_qform_only_header_uses_the_quaternion(void **state)
{
    char p[256];
    hdr_spec s = small_spec(2, false);
    s.qcode = 1;
    /* 90 degrees about z: b = c = 0, d = sin(45 deg); qfac -1 flips k. */
    s.quat[2] = sqrt(0.5);
    s.quat[3] = 10;
    s.quat[4] = 20;
    s.quat[5] = 30;
    s.pixdim[0] = -1;
    write_spec(tmp_path(p, sizeof p, "q.nii"), &s, 24);
    solver_volume *v = read_ok(p);
    assert_string_equal(v->xform, "qform");
    double want[12] = {0, -2, 0, 10, 1.5, 0, 0, 20, 0, 0, -2.5, 30};
    assert_affine_close(v, want, 1e-6);
    char codes[4];
    cli_volume_axcodes(v, codes);
    assert_string_equal(codes, "ALI");
    solver_volume_free(v);
}

static void test_unsupported_and_inconsistent_types_are_refused(void **state)
{
    char p[256];
    tmp_path(p, sizeof p, "t.nii");
    const struct {
        int dt, bitpix;
        const char *msg;
    } cases[] = {{32, 64, "COMPLEX64"},
                 {128, 24, "RGB24"},
                 {2304, 32, "RGBA32"},
                 {1792, 128, "COMPLEX128"},
                 {7, 16, "not a NIfTI datatype"},
                 {4, 32, "bitpix 32"}};
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        hdr_spec s = small_spec(1, false);
        s.datatype = cases[i].dt;
        s.bitpix = cases[i].bitpix;
        write_spec(p, &s, 200);
        read_bad(p, cases[i].msg);
    }
}

static void test_bad_header_fields_name_the_field_and_byte(void **state)
{
    char p[256];
    tmp_path(p, sizeof p, "b.nii");
    hdr_spec s;
    s = small_spec(1, false);
    s.dim[0] = 9;
    write_spec(p, &s, 24);
    read_bad(p, "dim[0] = 9 (header byte 40)");
    s = small_spec(1, false);
    s.dim[2] = 0;
    write_spec(p, &s, 24);
    read_bad(p, "dim[2] = 0 (header byte 44)");
    s = small_spec(2, false);
    s.dim[1] = s.dim[2] = s.dim[3] = 1 << 11;
    write_spec(p, &s, 24);
    read_bad(p, "more than 2^31");
    s.dim[1] = s.dim[2] = s.dim[3] = (int64_t)1 << 40;
    write_spec(p, &s, 24);
    read_bad(p, "too many voxels");
    s = small_spec(1, false);
    s.pixdim[2] = NAN;
    write_spec(p, &s, 24);
    read_bad(p, "pixdim[2] = nan (header byte 84)");
    s = small_spec(1, false);
    s.pixdim[3] = -1;
    write_spec(p, &s, 24);
    read_bad(p, "pixdim[3]");
    s = small_spec(1, false);
    s.vox_offset = 100;
    write_spec(p, &s, 24);
    read_bad(p, "vox_offset (header byte 108)");
    s = small_spec(1, false);
    s.scode = 1; /* all-zero srow */
    write_spec(p, &s, 24);
    read_bad(p, "singular");
    s = small_spec(1, false);
    s.qcode = 1;
    s.quat[0] = s.quat[1] = 0.9;
    write_spec(p, &s, 24);
    read_bad(p, "unit quaternion");
    s = small_spec(2, false);
    s.scode = 1;
    s.srow[0] = s.srow[5] = s.srow[10] = 1;
    s.srow[7] = INFINITY;
    write_spec(p, &s, 24);
    read_bad(p, "srow_y[3]");
    /* A larger vox_offset is honoured (the extension bytes are skipped). */
    s = small_spec(1, false);
    s.vox_offset = 480;
    write_spec(p, &s, 24);
    solver_volume *v = read_ok(p);
    assert_close(v->data[5], 15, 0, "voxel after a long extension area");
    solver_volume_free(v);
}

/* ---- truncation, corruption, not NIfTI ---- */

static void test_every_truncation_of_a_small_file_is_an_error(void **state)
{
    const char *names[2] = {"small.nii", "small.nii.gz"};
    for (int gz = 0; gz < 2; gz++) {
        char p[256], q[256];
        tmp_path(p, sizeof p, names[gz]);
        tmp_path(q, sizeof q, gz ? "cut.nii.gz" : "cut.nii");
        solver_volume *v = make_vol(5, 4, 3, false);
        write_ok(p, v, CLI_NIFTI_FLOAT32);
        solver_volume_free(v);
        size_t len;
        char *b = tu_slurp(NULL, p, &len);
        assert_true(len > 100);
        for (size_t n = 0; n < len; n++) {
            write_file(q, b, n);
            read_bad(q, NULL);
        }
        write_file(q, b, len);
        solver_volume_free(read_ok(q));
        free(b);
    }
}

static uint32_t lcg(uint32_t *s)
{
    *s = *s * 1664525u + 1013904223u;
    return *s >> 8;
}

static void test_random_corruptions_never_crash_and_header_or_gz_ones_are_refused(void **state)
{
    const char *names[2] = {"rc.nii", "rc.nii.gz"};
    uint32_t seed = 12345;
    for (int gz = 0; gz < 2; gz++) {
        char p[256], q[256];
        tmp_path(p, sizeof p, names[gz]);
        tmp_path(q, sizeof q, gz ? "rcq.nii.gz" : "rcq.nii");
        solver_volume *v = make_vol(6, 5, 4, false);
        write_ok(p, v, CLI_NIFTI_INT16);
        solver_volume_free(v);
        size_t len;
        char *b = tu_slurp(NULL, p, &len);
        int errors = 0, tried = 0;
        for (int t = 0; t < 300; t++) {
            char *c = malloc(len);
            assert_non_null(c);
            memcpy(c, b, len);
            int nflip = 1 + (int)(lcg(&seed) % 4);
            /* .gz: past the 10-byte gzip header, whose mtime/os bytes nobody checks. .nii:
             * every third trial flips one bit of sizeof_hdr, datatype, bitpix or the magic,
             * which must always be refused; the others flip anywhere. */
            bool must_fail = gz || t % 3 == 0;
            static const size_t checked[] = {0, 1, 2, 3, 70, 71, 72, 73, 344, 345, 346, 347};
            size_t lo = gz ? 10 : 0;
            for (int k = 0; k < nflip; k++) {
                size_t at =
                    !gz && t % 3 == 0 ? checked[lcg(&seed) % 12] : lo + lcg(&seed) % (len - lo);
                c[at] ^= (char)(1u << (lcg(&seed) % 8));
                /* The last byte of the deflate data (before the 8-byte trailer) ends in
                 * padding bits after the end-of-block code, which no decoder sees. */
                if (gz && at == len - 9)
                    must_fail = false;
                if (!gz && t % 3 == 0)
                    break;
            }
            if (!memcmp(c, b, len)) { /* two flips cancelled */
                free(c);
                continue;
            }
            write_file(q, c, len);
            free(c);
            tried++;
            solver_volume *w = NULL;
            char err[1024] = "";
            int rc = read_quiet(q, &w, err, sizeof err);
            assert_true(rc == 0 || rc == -1);
            if (rc == 0 && must_fail)
                fail_msg("trial %d: a corrupted %s was read", t, q);
            if (rc == 0) {
                assert_true(w->nx * w->ny * w->nz <= 6 * 5 * 4);
                solver_volume_free(w);
            } else {
                assert_err_has(err, q);
                errors++;
            }
        }
        assert_true(tried >= 290);
        if (!gz)
            assert_true(errors >= tried / 3);
        free(b);
    }
}

static void test_not_nifti_missing_and_misnamed_files(void **state)
{
    char p[256];
    write_file(tmp_path(p, sizeof p, "text.nii"), "hello, world\n", 13);
    read_bad(p, "not a NIfTI file");
    unsigned char zeros[400] = {0};
    write_file(tmp_path(p, sizeof p, "zeros.nii"), zeros, sizeof zeros);
    read_bad(p, "sizeof_hdr");
    write_file(tmp_path(p, sizeof p, "empty.nii"), "", 0);
    read_bad(p, "not a NIfTI file");
    read_bad(tmp_path(p, sizeof p, "missing.nii.gz"), "No such file");
    /* a valid header whose magic says .hdr/.img pair */
    hdr_spec s = small_spec(1, false);
    write_spec(tmp_path(p, sizeof p, "pair.nii"), &s, 24);
    char *b = tu_slurp(NULL, p, NULL);
    memcpy(b + 344, "ni1", 4);
    write_file(p, b, 352 + 48);
    free(b);
    read_bad(p, "magic (byte 344)");
    write_spec(tmp_path(p, sizeof p, "vol.dat"), &s, 24);
    read_bad(p, ".nii or .nii.gz");
    /* gzip data under a .nii name */
    solver_volume *v = make_vol(2, 2, 2, false);
    write_ok(tmp_path(p, sizeof p, "g.nii.gz"), v, CLI_NIFTI_FLOAT32);
    solver_volume_free(v);
    char q[256];
    assert_int_equal(rename(p, tmp_path(q, sizeof q, "g.nii")), 0);
    read_bad(q, "gzip data");
}

/* ---- statistics and axis codes ---- */

static void test_stats_skip_nonfinite_and_interpolate_percentiles(void **state)
{
    solver_volume *v = solver_volume_new(102, 1, 1);
    assert_non_null(v);
    uint32_t seed = 7;
    for (int i = 0; i < 100; i++)
        v->data[i] = (float)(i + 1);
    v->data[100] = NAN;
    v->data[101] = INFINITY;
    for (int i = 101; i > 0; i--) { /* shuffle */
        int j = (int)(lcg(&seed) % (uint32_t)(i + 1));
        float t = v->data[i];
        v->data[i] = v->data[j];
        v->data[j] = t;
    }
    cli_volume_stats st;
    assert_int_equal(cli_volume_stats_compute(v, &st), 0);
    assert_int_equal(st.finite, 100);
    assert_int_equal(st.nonzero, 100);
    assert_close(st.min, 1, 0, "min");
    assert_close(st.max, 100, 0, "max");
    assert_close(st.mean, 50.5, 1e-12, "mean");
    assert_close(st.p1, 1.99, 1e-9, "p1");
    assert_close(st.p99, 99.01, 1e-9, "p99");
    solver_volume_free(v);
}

static int cmp_float(const void *a, const void *b)
{
    float x = *(const float *)a, y = *(const float *)b;
    return (x > y) - (x < y);
}

static void test_percentiles_match_a_full_sort_with_many_ties(void **state)
{
    uint32_t seed = 99;
    for (int trial = 0; trial < 20; trial++) {
        size_t n = 1 + lcg(&seed) % 3000;
        solver_volume *v = solver_volume_new(n, 1, 1);
        assert_non_null(v);
        for (size_t i = 0; i < n; i++)
            v->data[i] = (float)(lcg(&seed) % (trial < 10 ? 7 : 100000));
        float *s = malloc(n * sizeof *s);
        assert_non_null(s);
        memcpy(s, v->data, n * sizeof *s);
        qsort(s, n, sizeof *s, cmp_float);
        cli_volume_stats st;
        assert_int_equal(cli_volume_stats_compute(v, &st), 0);
        for (int q = 0; q < 2; q++) {
            double pos = (q ? 0.99 : 0.01) * (double)(n - 1);
            size_t k = (size_t)floor(pos);
            double want = k + 1 < n ? s[k] + (pos - (double)k) * (s[k + 1] - s[k]) : s[k];
            assert_close(q ? st.p99 : st.p1, want, 1e-6 * (1 + fabs(want)), "percentile");
        }
        assert_close(st.min, s[0], 0, "min");
        assert_close(st.max, s[n - 1], 0, "max");
        free(s);
        solver_volume_free(v);
    }
}

static void test_axis_codes_follow_the_affine(void **state)
{
    solver_volume *v = solver_volume_new(2, 2, 2);
    assert_non_null(v);
    char c[4];
    cli_volume_axcodes(v, c);
    assert_string_equal(c, "RAS");
    double lps[12] = {-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0};
    memcpy(v->vox2world, lps, sizeof lps);
    solver_volume_update_spacing(v);
    cli_volume_axcodes(v, c);
    assert_string_equal(c, "LPS");
    double pir[12] = {0, 0, 1.5, 0, -0.625, 0, 0, 0, 0, -0.625, 0, 0};
    memcpy(v->vox2world, pir, sizeof pir);
    solver_volume_update_spacing(v);
    cli_volume_axcodes(v, c);
    assert_string_equal(c, "PIR");
    /* 40 degrees about z: still closest to R, A, S */
    double th = 40 * M_PI / 180;
    double rz[12] = {cos(th), -sin(th), 0, 0, sin(th), cos(th), 0, 0, 0, 0, 1, 0};
    memcpy(v->vox2world, rz, sizeof rz);
    solver_volume_update_spacing(v);
    cli_volume_axcodes(v, c);
    assert_string_equal(c, "RAS");
    solver_volume_free(v);
}

/* ---- real data ---- */

static void test_knee_dess_nifti_is_as_described(void **state)
{
    TD_REQUIRE();
    char p[512];
    td_path(p, sizeof p, "mri/knee_dess_pykneer/knee_dess_echo1_ds2x.nii.gz");
    cli_volume_info fi;
    solver_volume *v;
    char err[1024];
    if (cli_volume_read_info(p, &v, &fi, err, sizeof err))
        fail_msg("%s", err);
    assert_string_equal(fi.format, "NIfTI-1");
    assert_true(fi.gz);
    assert_string_equal(fi.datatype_name, "INT16");
    assert_int_equal(v->nx, 256);
    assert_int_equal(v->ny, 256);
    assert_int_equal(v->nz, 80);
    assert_string_equal(v->xform, "sform");
    assert_close(v->spacing[0], 0.625, 1e-6, "dx");
    assert_close(v->spacing[1], 0.625, 1e-6, "dy");
    assert_close(v->spacing[2], 1.5, 1e-6, "dz");
    char c[4];
    cli_volume_axcodes(v, c);
    assert_string_equal(c, "PIR");
    assert_close(v->vox2world[3], -13.0848, 1e-4, "origin x");
    assert_close(v->vox2world[7], 68.2026, 1e-4, "origin y");
    assert_close(v->vox2world[11], 79.6809, 1e-4, "origin z");
    cli_volume_stats st;
    assert_int_equal(cli_volume_stats_compute(v, &st), 0);
    /* Values from an independent decode of the file (Python gzip + struct, full sort). */
    assert_int_equal(st.finite, 256 * 256 * 80);
    assert_close(st.min, 0, 0, "min");
    assert_close(st.max, 14868, 0, "max");
    assert_close(st.mean, 1349.3669080734, 1e-6, "mean");
    assert_close(st.p1, 102, 0, "p1");
    assert_close(st.p99, 5798, 0, "p99");
    solver_volume_free(v);
}

/* Voxel counts per label from a TotalSegmentator labels .tsv. */
static size_t read_tsv(const char *path, int *labels, long *counts, size_t max)
{
    FILE *f = fopen(path, "r");
    assert_non_null(f);
    char line[256];
    size_t n = 0;
    while (fgets(line, sizeof line, f)) {
        int l;
        long c;
        char name[128];
        if (line[0] == '#' || sscanf(line, "%d\t%127s\t%ld", &l, name, &c) != 3)
            continue;
        assert_true(n < max);
        labels[n] = l;
        counts[n++] = c;
    }
    fclose(f);
    return n;
}

static void check_labels(const char *vol, const char *tsv, size_t nx, size_t ny, size_t nz,
                         const char *dtname)
{
    char p[512], q[512];
    td_path(p, sizeof p, vol);
    td_path(q, sizeof q, tsv);
    int labels[256];
    long counts[256];
    size_t n = read_tsv(q, labels, counts, 256);
    assert_true(n > 10);
    cli_volume_info fi;
    solver_volume *v;
    char err[1024];
    if (cli_volume_read_info(p, &v, &fi, err, sizeof err))
        fail_msg("%s", err);
    assert_string_equal(fi.datatype_name, dtname);
    assert_int_equal(v->nx, nx);
    assert_int_equal(v->ny, ny);
    assert_int_equal(v->nz, nz);
    long hist[256] = {0};
    size_t nv = nx * ny * nz, odd = 0;
    for (size_t i = 0; i < nv; i++) {
        float x = v->data[i];
        if (x >= 0 && x < 256 && x == floorf(x))
            hist[(int)x]++;
        else
            odd++;
    }
    assert_int_equal(odd, 0);
    long labelled = 0;
    for (size_t i = 0; i < n; i++) {
        if (hist[labels[i]] != counts[i])
            fail_msg("%s: label %d has %ld voxels, the .tsv says %ld", vol, labels[i],
                     hist[labels[i]], counts[i]);
        labelled += counts[i];
    }
    assert_int_equal(labelled + hist[0], (long)nv); /* no label the .tsv does not list */
    solver_volume_free(v);
}

static void test_totalsegmentator_labels_are_those_of_the_tsv(void **state)
{
    TD_REQUIRE();
    check_labels("mri/totalsegmentator/example_ct_seg_v1.nii.gz",
                 "mri/totalsegmentator/example_ct_seg_v1_labels.tsv", 122, 101, 112, "FLOAT64");
    check_labels("mri/totalsegmentator/example_mr_sm_seg.nii.gz",
                 "mri/totalsegmentator/example_mr_sm_seg_labels.tsv", 117, 91, 20, "UINT8");
}

static void test_totalsegmentator_ct_and_mr_geometry(void **state)
{
    TD_REQUIRE();
    char p[512];
    solver_volume *ct = read_ok(td_path(p, sizeof p, "mri/totalsegmentator/example_ct.nii.gz"));
    char c[4];
    cli_volume_axcodes(ct, c);
    assert_string_equal(c, "RAS");
    for (int i = 0; i < 3; i++)
        assert_close(ct->spacing[i], 3, 1e-6, "ct spacing");
    float lo, hi;
    solver_volume_range(ct, &lo, &hi);
    assert_close(lo, -1207, 0, "ct min HU");
    assert_close(hi, 3382, 0, "ct max HU");
    solver_volume *seg =
        read_ok(td_path(p, sizeof p, "mri/totalsegmentator/example_ct_seg_v1.nii.gz"));
    assert_affine_close(seg, ct->vox2world, 0); /* the mask is aligned to the CT */
    /* Bone is dense: the right femur (89, partial volume at 3 mm) and hip (91) average far
     * above the gluteus maximus (94); the .tsv's voxel counts pick the same voxels. */
    double sum[3] = {0, 0, 0};
    size_t cnt[3] = {0, 0, 0};
    const float lab[3] = {89, 91, 94};
    for (size_t i = 0; i < ct->nx * ct->ny * ct->nz; i++)
        for (int l = 0; l < 3; l++)
            if (seg->data[i] == lab[l]) {
                sum[l] += ct->data[i];
                cnt[l]++;
            }
    assert_int_equal(cnt[0], 3782);
    assert_int_equal(cnt[1], 13910);
    assert_int_equal(cnt[2], 11836);
    assert_true(sum[0] / (double)cnt[0] > 120);
    assert_true(sum[1] / (double)cnt[1] > sum[2] / (double)cnt[2] + 150);
    solver_volume_free(seg);
    solver_volume_free(ct);
    solver_volume *mr = read_ok(td_path(p, sizeof p, "mri/totalsegmentator/example_mr_sm.nii.gz"));
    cli_volume_axcodes(mr, c);
    assert_string_equal(c, "LPS");
    assert_int_equal(mr->nx * mr->ny * mr->nz, 117 * 91 * 20);
    solver_volume_free(mr);
}

static bool have_dcm2niix(void) { return system("command -v dcm2niix >/dev/null 2>&1") == 0; }

/* The mean of the voxels around a fractional voxel coordinate that sits on a voxel centre
 * (integer) or halfway between two (x.5) along each axis; -1 when it is neither or outside. */
static int block_mean(const solver_volume *v, const double ijk[3], double *mean)
{
    size_t lo[3], cnt[3];
    size_t dims[3] = {v->nx, v->ny, v->nz};
    for (int a = 0; a < 3; a++) {
        double f = ijk[a] - floor(ijk[a]);
        if (fabs(f) < 1e-3 || fabs(f - 1) < 1e-3) {
            lo[a] = (size_t)llround(ijk[a]);
            cnt[a] = 1;
        } else if (fabs(f - 0.5) < 1e-3) {
            lo[a] = (size_t)floor(ijk[a]);
            cnt[a] = 2;
        } else {
            return -1;
        }
        if (ijk[a] < -1e-3 || lo[a] + cnt[a] > dims[a])
            return -1;
    }
    double s = 0;
    for (size_t k = 0; k < cnt[2]; k++)
        for (size_t j = 0; j < cnt[1]; j++)
            for (size_t i = 0; i < cnt[0]; i++)
                s += v->data[solver_volume_index(v, lo[0] + i, lo[1] + j, lo[2] + k)];
    *mean = s / (double)(cnt[0] * cnt[1] * cnt[2]);
    return 0;
}

static void test_dicom_subset_through_dcm2niix_matches_the_nifti(void **state)
{
    TD_REQUIRE();
    if (!have_dcm2niix()) {
        fprintf(stderr, "skip: dcm2niix not installed\n");
        skip();
    }
    char p[512];
    td_path(p, sizeof p, "mri/knee_dess_pykneer/dicom_subset_echo1");
    cli_volume_info fi;
    solver_volume *d;
    char err[1024];
    if (cli_volume_read_info(p, &d, &fi, err, sizeof err))
        fail_msg("%s", err);
    assert_string_equal(fi.format, "DICOM (dcm2niix)");
    assert_string_equal(d->source, p);
    assert_string_equal(fi.datatype_name, "INT16");
    /* 8 slices of 512 x 512 at 0.3125 mm in plane, 1.5 mm apart, in whatever axis order
     * dcm2niix chose. */
    size_t dims[3] = {d->nx, d->ny, d->nz}, n512 = 0, n8 = 0;
    for (int a = 0; a < 3; a++) {
        if (dims[a] == 512) {
            n512++;
            assert_close(d->spacing[a], 0.3125, 1e-4, "in-plane spacing");
        } else if (dims[a] == 8) {
            n8++;
            assert_close(d->spacing[a], 1.5, 1e-3, "slice spacing");
        }
    }
    assert_int_equal(n512, 2);
    assert_int_equal(n8, 1);
    solver_volume *nii =
        read_ok(td_path(p, sizeof p, "mri/knee_dess_pykneer/knee_dess_echo1_ds2x.nii.gz"));
    /* Every NIfTI voxel of slices 46..53 sits at the centre of a 2 x 2 block of DICOM pixels
     * and equals their mean, rounded (SOURCES.md); the other slices are outside the subset. */
    size_t compared = 0, bad = 0, inside_other = 0;
    for (size_t k = 0; k < nii->nz; k++)
        for (size_t j = 0; j < nii->ny; j++)
            for (size_t i = 0; i < nii->nx; i++) {
                double ijk[3] = {(double)i, (double)j, (double)k}, w[3], dv[3], m;
                solver_volume_to_world(nii, ijk, w);
                assert_int_equal(solver_volume_to_voxel(d, w, dv), 0);
                if (block_mean(d, dv, &m)) {
                    assert_true(k < 46 || k > 53);
                    continue;
                }
                if (k < 46 || k > 53) {
                    inside_other++;
                    continue;
                }
                compared++;
                if (fabs(m - nii->data[solver_volume_index(nii, i, j, k)]) > 0.5 + 1e-6)
                    bad++;
            }
    assert_int_equal(compared, 256 * 256 * 8);
    assert_int_equal(inside_other, 0);
    assert_int_equal(bad, 0);
    solver_volume_free(nii);
    solver_volume_free(d);
}

static void test_folder_without_dicom_is_an_error(void **state)
{
    char p[256];
    tmp_path(p, sizeof p, "emptydir");
    assert_int_equal(mkdir(p, 0755), 0);
    solver_volume *v = NULL;
    char err[1024] = "";
    assert_int_equal(cli_volume_read(p, &v, err, sizeof err), -1);
    assert_null(v);
    assert_err_has(err, p);
    assert_err_has(err, "dcm2niix");
    assert_int_equal(rmdir(p), 0);
}

/* ---- bonecap mri info ---- */

static void test_mri_info_prints_text_and_json(void **state)
{
    if (access(bonecap, X_OK) != 0) {
        fprintf(stderr, "skip: %s not built\n", bonecap);
        skip();
    }
    char p[256], cmd[1024];
    solver_volume *v = solver_volume_new(4, 3, 2);
    assert_non_null(v);
    for (size_t i = 0; i < 24; i++)
        v->data[i] = (float)(10 * i);
    double a[12] = {-2, 0, 0, 5, 0, -1, 0, 6, 0, 0, 3, 7}; /* LPS */
    memcpy(v->vox2world, a, sizeof a);
    solver_volume_update_spacing(v);
    write_ok(tmp_path(p, sizeof p, "info.nii.gz"), v, CLI_NIFTI_INT16);
    solver_volume_free(v);

    snprintf(cmd, sizeof cmd, "%s mri info %s --json", bonecap, p);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    char *out = tu_slurp(tmpdir, "out", NULL);
    json_error_t e;
    json_t *j = json_loads(out, 0, &e);
    if (!j)
        fail_msg("not JSON (%s): %s", e.text, out);
    free(out);
    assert_string_equal(json_string_value(json_object_get(j, "format")), "NIfTI-1");
    assert_true(json_is_true(json_object_get(j, "gz")));
    json_t *dims = json_object_get(j, "dims");
    assert_int_equal(json_integer_value(json_array_get(dims, 0)), 4);
    assert_int_equal(json_integer_value(json_array_get(dims, 2)), 2);
    assert_close(json_real_value(json_array_get(json_object_get(j, "voxel_mm"), 0)), 2, 1e-9,
                 "voxel_mm");
    assert_string_equal(json_string_value(json_object_get(j, "orientation")), "LPS");
    assert_string_equal(json_string_value(json_object_get(j, "xform")), "sform");
    assert_string_equal(json_string_value(json_object_get(j, "datatype")), "INT16");
    json_t *row0 = json_array_get(json_object_get(j, "affine"), 0);
    assert_close(json_real_value(json_array_get(row0, 3)), 5, 1e-9, "affine[0][3]");
    json_t *in = json_object_get(j, "intensity");
    assert_close(json_real_value(json_object_get(in, "max")), 230, 0, "max");
    assert_close(json_real_value(json_object_get(in, "mean")), 115, 1e-9, "mean");
    json_t *box = json_object_get(j, "world_bbox_mm");
    assert_close(json_real_value(json_array_get(json_object_get(box, "min"), 0)), -1, 1e-9,
                 "bbox x min");
    assert_close(json_real_value(json_array_get(json_object_get(box, "max"), 2)), 10, 1e-9,
                 "bbox z max");
    json_decref(j);

    snprintf(cmd, sizeof cmd, "%s mri info %s", bonecap, p);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "out", "orientation:   LPS");
    tu_assert_file_has(tmpdir, "out", "4 x 3 x 2");

    snprintf(cmd, sizeof cmd, "%s mri info %s/nope.nii", bonecap, tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "nope.nii: cannot open: No such file");
    write_file(tmp_path(p, sizeof p, "junk.nii"), "junk junk junk", 14);
    snprintf(cmd, sizeof cmd, "%s mri info %s", bonecap, p);
    assert_int_equal(tu_run(cmd, tmpdir), 1);
    tu_assert_file_has(tmpdir, "err", "junk.nii: not a NIfTI file");
    snprintf(cmd, sizeof cmd, "%s mri info", bonecap);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    snprintf(cmd, sizeof cmd, "%s mri info --help", bonecap);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "out", "usage: bonecap mri info VOL");
}

int main(int argc, char **argv)
{
    (void)argc;
    tu_find_binary(bonecap, sizeof bonecap, argv[0], "bonecap");
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_float32_round_trip_keeps_voxels_and_oblique_affine),
        cmocka_unit_test(test_qform_written_from_the_rotation_reproduces_the_affine),
        cmocka_unit_test(test_sheared_affine_gets_sform_only),
        cmocka_unit_test(test_uint8_and_int16_round_and_clamp),
        cmocka_unit_test(test_nonfinite_float_voxels_read_as_zero),
        cmocka_unit_test(test_write_refuses_bad_names_and_leaves_no_temp_file),
        cmocka_unit_test(test_nifti2_and_big_endian_headers_read_the_same),
        cmocka_unit_test(test_scaling_units_and_first_volume_of_4d),
        cmocka_unit_test(test_qform_only_header_uses_the_quaternion),
        cmocka_unit_test(test_unsupported_and_inconsistent_types_are_refused),
        cmocka_unit_test(test_bad_header_fields_name_the_field_and_byte),
        cmocka_unit_test(test_every_truncation_of_a_small_file_is_an_error),
        cmocka_unit_test(test_random_corruptions_never_crash_and_header_or_gz_ones_are_refused),
        cmocka_unit_test(test_not_nifti_missing_and_misnamed_files),
        cmocka_unit_test(test_stats_skip_nonfinite_and_interpolate_percentiles),
        cmocka_unit_test(test_percentiles_match_a_full_sort_with_many_ties),
        cmocka_unit_test(test_axis_codes_follow_the_affine),
        cmocka_unit_test(test_knee_dess_nifti_is_as_described),
        cmocka_unit_test(test_totalsegmentator_labels_are_those_of_the_tsv),
        cmocka_unit_test(test_totalsegmentator_ct_and_mr_geometry),
        cmocka_unit_test(test_dicom_subset_through_dcm2niix_matches_the_nifti),
        cmocka_unit_test(test_folder_without_dicom_is_an_error),
        cmocka_unit_test(test_mri_info_prints_text_and_json),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
