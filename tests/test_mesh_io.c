/* test_mesh_io.c - mesh files (clients/mesh_io.c): the 79 OpenSim generic
 * bones (.vtp) with their real counts and extents, small hand-made files of
 * every supported variant (VTP ascii / base64 / zlib / strips / pieces, OBJ,
 * STL ascii and binary, PLY ascii and both binary byte orders), exact error
 * places, lying counts, every truncation, random corruption and round trips
 * through each writer. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <dirent.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <zlib.h>

#include "clients/mesh_io.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define GEOM "bones/opensim_hamner/Geometry"

static void assert_near(double a, double b, double tol)
{
    if (!(fabs(a - b) <= tol))
        fail_msg("%.9g differs from %.9g by more than %g", a, b, tol);
}

/* Parses text (NUL-terminated) as fmt; fails the test on error. */
static solver_mesh *parse_ok(const char *fmt, const void *buf, size_t len)
{
    solver_mesh *m = NULL;
    proto_error e;
    int rc = cli_mesh_parse(buf, len, fmt, &m, &e);
    if (rc != 0)
        fail_msg("%s: rc %d line %ld byte %ld: %s", fmt, rc, e.line, e.offset, e.msg);
    assert_non_null(m);
    return m;
}

static solver_mesh *parse_str(const char *fmt, const char *s)
{
    return parse_ok(fmt, s, strlen(s));
}

/* Expects failure with rc, and the error at line (text, >0) or byte (>= 0). */
static void parse_fails(const char *fmt, const void *buf, size_t len, int rc, long line, long byte,
                        const char *needle)
{
    solver_mesh *sentinel = (solver_mesh *)(uintptr_t)0x1234, *m = sentinel;
    proto_error e;
    memset(&e, 0x55, sizeof e);
    int got = cli_mesh_parse(buf, len, fmt, &m, &e);
    if (got != rc)
        fail_msg("%s: rc %d, want %d (%s)", fmt, got, rc, got ? e.msg : "parsed");
    assert_ptr_equal(m, sentinel);
    if (line > 0)
        assert_int_equal(e.line, line);
    if (byte >= 0)
        assert_int_equal(e.offset, byte);
    if (needle && !strstr(e.msg, needle))
        fail_msg("error \"%s\" lacks \"%s\"", e.msg, needle);
}

static void tri_is(const solver_mesh *m, size_t i, uint32_t a, uint32_t b, uint32_t c)
{
    assert_true(i < m->nt);
    const uint32_t *t = m->t + 3 * i;
    if (t[0] != a || t[1] != b || t[2] != c)
        fail_msg("triangle %zu is %u %u %u, want %u %u %u", i, t[0], t[1], t[2], a, b, c);
}

/* Every index in range and every coordinate finite. */
static void assert_valid(const solver_mesh *m)
{
    for (size_t i = 0; i < 3 * m->nt; i++)
        assert_true(m->t[i] < m->nv);
    for (size_t i = 0; i < 3 * m->nv; i++)
        assert_true(isfinite(m->v[i]));
}

/* Same triangles, corner by corner, by coordinates (vertex order may differ). */
static void assert_same_geometry(const solver_mesh *a, const solver_mesh *b, double tol)
{
    assert_int_equal(a->nt, b->nt);
    for (size_t i = 0; i < 3 * a->nt; i++)
        for (int k = 0; k < 3; k++)
            assert_near(a->v[3 * a->t[i] + k], b->v[3 * b->t[i] + k], tol);
}

/* ---- a unit cube: 8 vertices, 12 outward triangles ---- */

static solver_mesh *cube(double s)
{
    /* corner i is at (bit 0, bit 1, bit 2) * s; quads wind outward */
    static const int q[6][4] = {{0, 2, 3, 1}, {4, 5, 7, 6}, {0, 1, 5, 4},
                                {2, 6, 7, 3}, {0, 4, 6, 2}, {1, 3, 7, 5}};
    solver_mesh *m = solver_mesh_new(8, 12);
    assert_non_null(m);
    for (int i = 0; i < 8; i++) {
        double p[3] = {s * (i & 1) + 0.125, s * (i >> 1 & 1) - 0.25, s * (i >> 2 & 1) + 1.0 / 3};
        assert_true(solver_mesh_add_vertex(m, p) >= 0);
    }
    for (int f = 0; f < 6; f++) {
        assert_true(solver_mesh_add_tri(m, q[f][0], q[f][1], q[f][2]) >= 0);
        assert_true(solver_mesh_add_tri(m, q[f][0], q[f][2], q[f][3]) >= 0);
    }
    return m;
}

/* Signed volume: positive for a closed outward mesh. */
static double volume(const solver_mesh *m)
{
    double v = 0;
    for (size_t i = 0; i < m->nt; i++) {
        const double *a = m->v + 3 * m->t[3 * i], *b = m->v + 3 * m->t[3 * i + 1],
                     *c = m->v + 3 * m->t[3 * i + 2];
        v += a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) +
             a[2] * (b[0] * c[1] - b[1] * c[0]);
    }
    return v / 6;
}

/* ---- the OpenSim bones ---- */

static void test_vtp_every_opensim_bone_parses_with_plausible_extent(void **state)
{
    TD_REQUIRE();
    char dir[512];
    td_path(dir, sizeof dir, GEOM);
    DIR *d = opendir(dir);
    assert_non_null(d);
    struct dirent *de;
    size_t files = 0, nv = 0, nt = 0;
    while ((de = readdir(d))) {
        size_t n = strlen(de->d_name);
        if (n < 5 || strcmp(de->d_name + n - 4, ".vtp"))
            continue;
        char path[1024];
        snprintf(path, sizeof path, "%s/%s", dir, de->d_name);
        solver_mesh *m = NULL;
        proto_error e;
        int rc = cli_mesh_read(path, &m, &e);
        if (rc)
            fail_msg("%s: line %ld: %s", path, e.line, e.msg);
        assert_true(m->nv >= 4 && m->nt >= 4);
        assert_valid(m);
        double lo[3], hi[3];
        solver_mesh_bounds(m, lo, hi);
        double ext = 0;
        for (int k = 0; k < 3; k++) {
            ext = fmax(ext, hi[k] - lo[k]);
            /* body-local frames in metres: nothing is a metre away from its joint */
            assert_true(fabs(lo[k]) < 1.0 && fabs(hi[k]) < 1.0);
        }
        /* finger bones are a few millimetres long, the pelvis and ribs 0.3 m */
        if (!(ext > 0.004 && ext < 0.6))
            fail_msg("%s: extent %g m", de->d_name, ext);
        nv += m->nv;
        nt += m->nt;
        files++;
        solver_mesh_free(m);
    }
    closedir(d);
    assert_int_equal(files, 79);
    /* totals counted independently from the XML (offsets differences minus 2) */
    assert_int_equal(nv, 31577);
    assert_int_equal(nt, 62447);
}

typedef struct bone_case {
    const char *name;
    size_t nv, nt;
    double lo[3], hi[3];
} bone_case;

static void test_vtp_opensim_bones_have_their_real_counts_and_bounds(void **state)
{
    TD_REQUIRE();
    static const bone_case cases[] = {
        {"femur_r", 456, 908, {-0.036939, -0.430285, -0.038298}, {0.035446, 0.022331, 0.061969}},
        {"tibia_r", 145, 286, {-0.031351, -0.415269, -0.029719}, {0.039, -0.02852, 0.038273}},
        {"radius_rv", 194, 384, {-0.020873, -0.238496, -0.009643}, {0.008658, 0.002313, 0.036616}},
        {"ulna_rv", 198, 392, {-0.033849, -0.244777, -0.01362}, {-0.00069, 0.013787, 0.031492}},
        {"pelvis", 125, 242, {-0.142756, -0.12087, -0.000351}, {0.0, 0.093832, 0.132935}},
        /* polygons of up to 10 corners, fan-triangulated */
        {"hat_skull", 3305, 6617, {-0.081237, 0.489081, -0.069729}, {0.087801, 0.650565, 0.069729}},
        /* Int64 connectivity, empty Verts/Lines/Strips, a CellData block */
        {"hat_ribs_scap",
         4891,
         9680,
         {-0.087827, 0.108106, -0.166785},
         {0.104939, 0.41785, 0.166785}},
    };
    for (size_t i = 0; i < sizeof cases / sizeof cases[0]; i++) {
        char rel[256], path[512];
        snprintf(rel, sizeof rel, GEOM "/%s.vtp", cases[i].name);
        solver_mesh *m = NULL;
        assert_int_equal(cli_mesh_read(td_path(path, sizeof path, rel), &m, NULL), 0);
        assert_int_equal(m->nv, cases[i].nv);
        assert_int_equal(m->nt, cases[i].nt);
        double lo[3], hi[3];
        solver_mesh_bounds(m, lo, hi);
        for (int k = 0; k < 3; k++) {
            assert_near(lo[k], cases[i].lo[k], 1e-6);
            assert_near(hi[k], cases[i].hi[k], 1e-6);
        }
        solver_mesh_free(m);
    }
}

static void test_vtp_femur_is_a_closed_outward_surface(void **state)
{
    TD_REQUIRE();
    char path[512];
    solver_mesh *m = NULL;
    assert_int_equal(cli_mesh_read(td_path(path, sizeof path, GEOM "/femur_r.vtp"), &m, NULL), 0);
    /* closed: every edge is used twice, once in each direction */
    size_t unmatched = 0;
    for (size_t i = 0; i < m->nt; i++)
        for (int k = 0; k < 3; k++) {
            uint32_t a = m->t[3 * i + k], b = m->t[3 * i + (k + 1) % 3];
            size_t found = 0;
            for (size_t j = 0; j < m->nt; j++)
                for (int l = 0; l < 3; l++)
                    found += m->t[3 * j + l] == b && m->t[3 * j + (l + 1) % 3] == a;
            unmatched += found != 1;
        }
    assert_int_equal(unmatched, 0);
    /* a femur is roughly 45 cm x 7 cm x 10 cm; its volume in m^3 is a few 1e-4 */
    double v = volume(m);
    if (!(v > 1e-4 && v < 6e-4))
        fail_msg("femur volume %g m^3", v);
    solver_mesh_free(m);
}

/* ---- VTP variants ---- */

static const char vtp_ascii[] =
    "<?xml version=\"1.0\"?>\n"
    "<VTKFile type=\"PolyData\" version=\"0.1\" byte_order=\"LittleEndian\">\n"
    "<PolyData>\n"
    "<Piece NumberOfPoints=\"4\" NumberOfPolys=\"2\">\n"
    "<PointData Normals=\"n\"><DataArray type=\"Float32\" Name=\"n\" NumberOfComponents=\"3\" "
    "format=\"ascii\">0 0 1 0 0 1 0 0 1 0 0 1</DataArray></PointData>\n"
    "<Points><DataArray type=\"Float32\" NumberOfComponents=\"3\" format=\"ascii\">\n"
    "0 0 0  1 0 0\n 1 1 0  0 1 0.5\n"
    "</DataArray></Points>\n"
    "<Polys>\n"
    "<DataArray type=\"Int32\" Name=\"connectivity\" format=\"ascii\">0 1 2 3 0 2 1</DataArray>\n"
    "<DataArray type=\"Int32\" Name=\"offsets\" format=\"ascii\">4 7</DataArray>\n"
    "</Polys>\n"
    "</Piece>\n"
    "<Piece NumberOfPoints=\"5\" NumberOfStrips=\"1\">\n"
    "<Points><DataArray type=\"Float64\" NumberOfComponents=\"3\" format=\"ascii\">\n"
    "0 0 1 1 0 1 0 1 1 1 1 1 0 2 1</DataArray></Points>\n"
    "<Strips><DataArray type=\"Int64\" Name=\"connectivity\" format=\"ascii\">0 1 2 3 4</DataArray>"
    "<DataArray type=\"Int64\" Name=\"offsets\" format=\"ascii\">5</DataArray></Strips>\n"
    "</Piece>\n"
    "</PolyData>\n"
    "</VTKFile>\n";

static void test_vtp_ascii_quads_fan_strips_alternate_and_pieces_concatenate(void **state)
{
    solver_mesh *m = parse_str("VTP", vtp_ascii);
    assert_int_equal(m->nv, 9);
    assert_int_equal(m->nt, 6);
    tri_is(m, 0, 0, 1, 2); /* quad 0 1 2 3 -> fan */
    tri_is(m, 1, 0, 2, 3);
    tri_is(m, 2, 0, 2, 1);
    tri_is(m, 3, 4, 5, 6); /* strip 0..4 of piece 2, based at vertex 4 */
    tri_is(m, 4, 6, 5, 7); /* odd triangle flipped */
    tri_is(m, 5, 6, 7, 8);
    assert_near(m->v[3 * 3 + 2], 0.5, 0);
    assert_near(m->v[3 * 8 + 1], 2.0, 0);
    /* every strip triangle faces +z, as the first does */
    for (size_t i = 3; i < 6; i++) {
        const double *a = m->v + 3 * m->t[3 * i], *b = m->v + 3 * m->t[3 * i + 1],
                     *c = m->v + 3 * m->t[3 * i + 2];
        double nz = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        assert_true(nz > 0);
    }
    solver_mesh_free(m);
}

/* base64 of n bytes appended to s. */
static void b64_append(char *s, const uint8_t *p, size_t n)
{
    static const char a[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    size_t o = strlen(s);
    for (size_t i = 0; i < n; i += 3) {
        uint32_t v = (uint32_t)p[i] << 16 | (i + 1 < n ? (uint32_t)p[i + 1] << 8 : 0) |
                     (i + 2 < n ? p[i + 2] : 0);
        s[o++] = a[v >> 18 & 63];
        s[o++] = a[v >> 12 & 63];
        s[o++] = i + 1 < n ? a[v >> 6 & 63] : '=';
        s[o++] = i + 2 < n ? a[v & 63] : '=';
    }
    s[o] = 0;
}

static void put_uint(uint8_t *p, uint64_t v, unsigned size, bool big)
{
    for (unsigned k = 0; k < size; k++)
        p[big ? size - 1 - k : k] = (uint8_t)(v >> (8 * k));
}

/* The tetrahedron: 4 points, 4 triangles. */
static const double tet_p[12] = {0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1};
static const int32_t tet_c[12] = {0, 2, 1, 0, 1, 3, 1, 2, 3, 0, 3, 2};
static const int32_t tet_o[4] = {3, 6, 9, 12};

/* Raw element bytes of an array in the given size / order. */
static size_t raw_array(uint8_t *out, const void *src, size_t n, unsigned size, bool fl, bool big)
{
    for (size_t i = 0; i < n; i++) {
        uint64_t u;
        if (fl && size == 8)
            memcpy(&u, (const double *)src + i, 8);
        else if (fl) {
            float f = (float)((const double *)src)[i];
            uint32_t u32;
            memcpy(&u32, &f, 4);
            u = u32;
        } else
            u = (uint64_t)(int64_t)((const int32_t *)src)[i];
        put_uint(out + i * size, u, size, big);
    }
    return n * size;
}

/* The binary stream of one array into out: header + data, zlib in blocks of
 * block bytes. Returns its length; *hlen is the header's. */
static size_t bin_stream(uint8_t *out, const uint8_t *raw, size_t n, unsigned hs, bool big, bool zl,
                         size_t block, size_t *hlen)
{
    uint8_t buf[4096];
    size_t hn = 0, dn = 0;
    if (!zl) {
        put_uint(out, n, hs, big);
        hn = hs;
        memcpy(buf, raw, n);
        dn = n;
    } else {
        size_t nb = (n + block - 1) / block;
        put_uint(out, nb, hs, big);
        put_uint(out + hs, block, hs, big);
        put_uint(out + 2 * hs, n % block, hs, big);
        hn = 3 * hs + nb * hs;
        for (size_t b = 0; b < nb; b++) {
            uLongf cl = sizeof buf - dn;
            size_t len = b + 1 < nb || n % block == 0 ? block : n % block;
            assert_int_equal(compress(buf + dn, &cl, raw + b * block, len), Z_OK);
            put_uint(out + 3 * hs + b * hs, cl, hs, big);
            dn += cl;
        }
    }
    memcpy(out + hn, buf, dn);
    *hlen = hn;
    return hn + dn;
}

/* One binary DataArray's base64: header and data encoded apart as VTK does
 * (split) or as one stream. */
static void vtp_bin_array(char *s, const uint8_t *raw, size_t n, unsigned hs, bool big, bool zl,
                          size_t block, bool split)
{
    uint8_t st[4096 + 256];
    size_t hn, len = bin_stream(st, raw, n, hs, big, zl, block, &hn);
    if (split) {
        b64_append(s, st, hn);
        b64_append(s, st + hn, len - hn);
    } else {
        b64_append(s, st, len);
    }
}

/* The tetrahedron with appended data, raw or base64, zlib or not; returns
 * the file length (raw data may hold NULs). */
static size_t vtp_appended(uint8_t *f, bool b64, bool zl)
{
    uint8_t raw[3][256], app[4096];
    size_t rn[3] = {raw_array(raw[0], tet_p, 12, 4, true, false),
                    raw_array(raw[1], tet_c, 12, 4, false, false),
                    raw_array(raw[2], tet_o, 4, 8, false, false)};
    size_t off[3], an = 0;
    char *t = (char *)app;
    t[0] = 0;
    for (int i = 0; i < 3; i++) {
        uint8_t st[4096];
        size_t hn, len = bin_stream(st, raw[i], rn[i], 8, false, zl, 16, &hn);
        off[i] = b64 ? strlen(t) : an;
        if (b64) {
            b64_append(t, st, hn);
            b64_append(t, st + hn, len - hn);
        } else {
            memcpy(app + an, st, len);
            an += len;
        }
    }
    if (b64)
        an = strlen(t);
    int n = snprintf((char *)f, 2048,
                     "<?xml version=\"1.0\"?>\n<VTKFile type=\"PolyData\" version=\"1.0\" "
                     "byte_order=\"LittleEndian\" header_type=\"UInt64\"%s>\n<PolyData>\n"
                     "<Piece NumberOfPoints=\"4\" NumberOfPolys=\"4\">\n<PointData/>\n"
                     "<Points><DataArray type=\"Float32\" NumberOfComponents=\"3\" "
                     "format=\"appended\" offset=\"%zu\"/></Points>\n<Polys>\n"
                     "<DataArray type=\"Int32\" Name=\"connectivity\" format=\"appended\" "
                     "offset=\"%zu\"/>\n<DataArray type=\"Int64\" Name=\"offsets\" "
                     "format=\"appended\" offset=\"%zu\"/>\n</Polys>\n</Piece>\n</PolyData>\n"
                     "<AppendedData encoding=\"%s\">\n   _",
                     zl ? " compressor=\"vtkZLibDataCompressor\"" : "", off[0], off[1], off[2],
                     b64 ? "base64" : "raw");
    memcpy(f + n, app, an);
    memcpy(f + n + an, "\n</AppendedData>\n</VTKFile>\n", 28);
    return (size_t)n + an + 28;
}

/* A binary VTP of the tetrahedron. */
static size_t vtp_binary(char *s, unsigned hs, bool big, bool zl, bool split, unsigned psize)
{
    uint8_t raw[512];
    snprintf(s, 256,
             "<VTKFile type=\"PolyData\" byte_order=\"%s\" header_type=\"UInt%u\"%s>\n"
             "<PolyData><Piece NumberOfPoints=\"4\" NumberOfPolys=\"4\">\n"
             "<Points><DataArray type=\"Float%u\" NumberOfComponents=\"3\" format=\"binary\">\n",
             big ? "BigEndian" : "LittleEndian", 8 * hs,
             zl ? " compressor=\"vtkZLibDataCompressor\"" : "", 8 * psize);
    vtp_bin_array(s, raw, raw_array(raw, tet_p, 12, psize, true, big), hs, big, zl, 20, split);
    strcat(s, "\n</DataArray></Points><Polys>"
              "<DataArray type=\"Int64\" Name=\"connectivity\" format=\"binary\">");
    vtp_bin_array(s, raw, raw_array(raw, tet_c, 12, 8, false, big), hs, big, zl, 32, split);
    strcat(s, "</DataArray><DataArray type=\"UInt32\" Name=\"offsets\" format=\"binary\">");
    vtp_bin_array(s, raw, raw_array(raw, tet_o, 4, 4, false, big), hs, big, zl, 64, split);
    strcat(s, "</DataArray></Polys></Piece></PolyData></VTKFile>\n");
    return strlen(s);
}

static void assert_tet(const solver_mesh *m)
{
    assert_int_equal(m->nv, 4);
    assert_int_equal(m->nt, 4);
    for (int i = 0; i < 12; i++) {
        assert_near(m->v[i], tet_p[i], 0);
        assert_int_equal(m->t[i], (uint32_t)tet_c[i]);
    }
    assert_near(volume(m), 1.0 / 6, 1e-15);
}

/* The tetrahedron after STL welding: corners in first-seen order. */
static void assert_tet_welded(const solver_mesh *m)
{
    static const double order[12] = {0, 0, 0, 0, 1, 0, 1, 0, 0, 0, 0, 1};
    assert_int_equal(m->nv, 4);
    assert_int_equal(m->nt, 4);
    for (int i = 0; i < 12; i++)
        assert_near(m->v[i], order[i], 0);
    for (int i = 0; i < 12; i++)
        for (int k = 0; k < 3; k++)
            assert_near(m->v[3 * m->t[i] + k], tet_p[3 * tet_c[i] + k], 0);
    assert_near(volume(m), 1.0 / 6, 1e-15);
}

static void test_vtp_binary_base64_every_header_order_and_zlib(void **state)
{
    char s[8192];
    int variants = 0;
    for (unsigned hs = 4; hs <= 8; hs += 4)
        for (int big = 0; big < 2; big++)
            for (int zl = 0; zl < 2; zl++)
                for (int split = 0; split < 2; split++)
                    for (unsigned ps = 4; ps <= 8; ps += 4) {
                        size_t n = vtp_binary(s, hs, big, zl, split, ps);
                        solver_mesh *m = parse_ok("vtp", s, n);
                        assert_tet(m);
                        solver_mesh_free(m);
                        variants++;
                    }
    assert_int_equal(variants, 32);
}

static void test_vtp_appended_raw_and_base64_as_vtk_writes_them(void **state)
{
    uint8_t f[8192];
    for (int b64 = 0; b64 < 2; b64++)
        for (int zl = 0; zl < 2; zl++) {
            size_t n = vtp_appended(f, b64, zl);
            solver_mesh *m = parse_ok("vtp", f, n);
            assert_tet(m);
            solver_mesh_free(m);
            /* every truncation before the closing '>' fails */
            for (size_t k = 0; k < n - 1; k++) {
                solver_mesh *sentinel = (solver_mesh *)(uintptr_t)0x1234, *r = sentinel;
                proto_error e;
                int rc = cli_mesh_parse(f, k, "vtp", &r, &e);
                if (rc >= 0)
                    fail_msg("appended b64 %d zlib %d cut at %zu of %zu parsed", b64, zl, k, n);
                assert_ptr_equal(r, sentinel);
                assert_true(e.line > 0 || e.offset >= 0);
            }
            /* an offset that is not one (the points' offset="0" -> "x") */
            size_t at = (size_t)(strstr((char *)f, "offset=\"") - (char *)f) + 8;
            f[at] = 'x';
            parse_fails("vtp", f, n, PROTO_EFORMAT, 6, -1, "outside AppendedData");
        }
}

static void test_vtp_rejects_bad_arrays_with_their_line(void **state)
{
    static const char head[] =
        "<VTKFile type=\"PolyData\">\n<PolyData>\n<Piece NumberOfPoints=\"3\" "
        "NumberOfPolys=\"1\">\n<Points><DataArray type=\"Float32\" "
        "NumberOfComponents=\"3\" format=\"ascii\">\n";
    char s[2048];
    /* a NaN coordinate, reported at the DataArray */
    snprintf(s, sizeof s,
             "%s0 0 0 1 0 0 nan 1 0</DataArray></Points>\n<Polys><DataArray type=\"Int32\" "
             "Name=\"connectivity\" format=\"ascii\">0 1 2</DataArray><DataArray type=\"Int32\" "
             "Name=\"offsets\" format=\"ascii\">3</DataArray></Polys></Piece></PolyData></VTKFile>",
             head);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 4, -1, "point 2 is not finite");
    /* an index out of range */
    snprintf(s, sizeof s,
             "%s0 0 0 1 0 0 0 1 0</DataArray></Points>\n<Polys><DataArray type=\"Int32\" "
             "Name=\"connectivity\" format=\"ascii\">0 1 3</DataArray><DataArray type=\"Int32\" "
             "Name=\"offsets\" format=\"ascii\">3</DataArray></Polys></Piece></PolyData></VTKFile>",
             head);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 6, -1, "index 3 out of range");
    /* offsets beyond the connectivity */
    snprintf(s, sizeof s,
             "%s0 0 0 1 0 0 0 1 0</DataArray></Points>\n<Polys><DataArray type=\"Int32\" "
             "Name=\"connectivity\" format=\"ascii\">0 1 2</DataArray><DataArray type=\"Int32\" "
             "Name=\"offsets\" format=\"ascii\">4</DataArray></Polys></Piece></PolyData></VTKFile>",
             head);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, -1, -1, "offset 0 (4)");
    /* a bad number on line 5 */
    snprintf(s, sizeof s, "%s0 0 0\n1 0 x 0 1 0</DataArray></Points></Piece></PolyData></VTKFile>",
             head);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 6, -1, "\"x\" is not a number");
    /* fewer points than announced */
    snprintf(s, sizeof s, "%s0 0 0 1 0 0</DataArray></Points></Piece></PolyData></VTKFile>", head);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, -1, -1, "NumberOfPoints=3");
    /* other dataset types, appended data, lz4 */
    const char *bad[][2] = {
        {"<VTKFile type=\"UnstructuredGrid\"></VTKFile>", "not PolyData"},
        {"<VTKFile type=\"PolyData\"><PolyData><Piece NumberOfPoints=\"1\"><Points><DataArray "
         "type=\"Float32\" NumberOfComponents=\"3\" format=\"appended\" offset=\"0\"/></Points>"
         "</Piece></PolyData></VTKFile>",
         "without AppendedData"},
        {"<VTKFile type=\"PolyData\" compressor=\"vtkLZ4DataCompressor\"><PolyData><Piece "
         "NumberOfPoints=\"1\"><Points><DataArray type=\"Float32\" NumberOfComponents=\"3\" "
         "format=\"binary\">AAAA</DataArray></Points></Piece></PolyData></VTKFile>",
         "vtkLZ4DataCompressor"},
        {"<VTKFile type=\"PolyData\"><PolyData><Piece NumberOfPoints=\"99999999999\">", "too many"},
        {"<VTKFile type=\"PolyData\"><PolyData><Piece NumberOfPoints=\"-1\">", "not a count"},
    };
    parse_fails("vtp", bad[0][0], strlen(bad[0][0]), PROTO_EUNSUP, 1, -1, bad[0][1]);
    parse_fails("vtp", bad[1][0], strlen(bad[1][0]), PROTO_EFORMAT, 1, -1, bad[1][1]);
    parse_fails("vtp", bad[2][0], strlen(bad[2][0]), PROTO_EUNSUP, 1, -1, bad[2][1]);
    parse_fails("vtp", bad[3][0], strlen(bad[3][0]), PROTO_EFORMAT, 1, -1, bad[3][1]);
    parse_fails("vtp", bad[4][0], strlen(bad[4][0]), PROTO_EFORMAT, 1, -1, bad[4][1]);
    /* broken XML names expat's reason and line */
    const char *x = "<VTKFile type=\"PolyData\">\n<PolyData>\n</Piece>";
    parse_fails("vtp", x, strlen(x), PROTO_EFORMAT, 3, -1, "XML: mismatched tag");
}

static void test_vtp_binary_lying_sizes_are_errors(void **state)
{
    static const char pre[] = "<VTKFile type=\"PolyData\"%s><PolyData><Piece NumberOfPoints=\"1\">"
                              "<Points><DataArray type=\"Float32\" NumberOfComponents=\"3\" "
                              "format=\"binary\">";
    static const char post[] = "</DataArray></Points></Piece></PolyData></VTKFile>";
    char s[1024];
    uint8_t raw[64];
    /* header says 4 GB, 12 bytes follow */
    memset(raw, 0, sizeof raw);
    put_uint(raw, 0xFFFFFFF0u, 4, false);
    snprintf(s, sizeof s, pre, "");
    b64_append(s, raw, 16);
    strcat(s, post);
    parse_fails("vtp", s, strlen(s), PROTO_ETRUNC, 1, -1, "header says 4294967280 bytes");
    /* zlib header: one block claimed to inflate to 1 GB from 8 bytes */
    put_uint(raw, 1, 4, false);
    put_uint(raw + 4, 1u << 30, 4, false);
    put_uint(raw + 8, 0, 4, false);
    put_uint(raw + 12, 8, 4, false);
    snprintf(s, sizeof s, pre, " compressor=\"vtkZLibDataCompressor\"");
    b64_append(s, raw, 24);
    strcat(s, post);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 1, -1, "compressed block 0 of 1 bad");
    /* zlib header: 2^31 blocks announced */
    put_uint(raw, 0x80000000u, 4, false);
    snprintf(s, sizeof s, pre, " compressor=\"vtkZLibDataCompressor\"");
    b64_append(s, raw, 24);
    strcat(s, post);
    parse_fails("vtp", s, strlen(s), PROTO_ETRUNC, 1, -1, "2147483648 compressed blocks");
    /* garbage where zlib data should be */
    put_uint(raw, 1, 4, false);
    put_uint(raw + 4, 12, 4, false);
    put_uint(raw + 8, 12, 4, false);
    put_uint(raw + 12, 8, 4, false);
    memset(raw + 16, 0xAB, 8);
    snprintf(s, sizeof s, pre, " compressor=\"vtkZLibDataCompressor\"");
    b64_append(s, raw, 24);
    strcat(s, post);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 1, -1, "does not inflate");
    /* bad base64 */
    snprintf(s, sizeof s, pre, "");
    strcat(s, "AAAA*AAA");
    strcat(s, post);
    parse_fails("vtp", s, strlen(s), PROTO_EFORMAT, 1, -1, "bad base64 at character 4");
}

/* ---- OBJ ---- */

static const char obj_text[] = "# a quad and a triangle\n"
                               "o thing\n"
                               "v 0 0 0\n"
                               "v 1 0 0 1.0\n" /* optional w */
                               "v 1 1 0\n"
                               "vt 0.5 0.5\n"
                               "vn 0 0 1\n"
                               "v 0 1 0 0.2 0.3 0.4\n" /* vertex colour */
                               "usemtl bone\n"
                               "s off\n"
                               "f 1/1/1 2/1/1 3//1 4  # quad\n"
                               "\r\n"
                               "v 0.5 0.5 1\r\n"
                               "f -1 -4 -3\r\n"; /* relative: 5 2 3 */

static void test_obj_quads_fan_and_references_resolve(void **state)
{
    solver_mesh *m = parse_str("obj", obj_text);
    assert_int_equal(m->nv, 5);
    assert_int_equal(m->nt, 3);
    tri_is(m, 0, 0, 1, 2);
    tri_is(m, 1, 0, 2, 3);
    tri_is(m, 2, 4, 1, 2);
    assert_near(m->v[3 * 1 + 0], 1, 0);
    assert_near(m->v[3 * 3 + 1], 1, 0);
    assert_near(m->v[3 * 4 + 2], 1, 0);
    solver_mesh_free(m);
}

static void test_obj_errors_name_their_line(void **state)
{
    const char *s = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 4, -1, "vertex 4 out of range (3 vertices)");
    s = "v 0 0 0\nv 1 0 0\nf 1 2\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 3, -1, "needs 3 vertices, found 2");
    s = "v 0 0 0\n\nv 1 nan 0\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 3, -1, "not finite");
    s = "v 0 0\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 1, -1, "found 2");
    s = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -4\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 4, -1, "vertex -4 out of range");
    s = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 0 2\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 4, -1, "bad vertex reference \"0\"");
    s = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n";
    parse_fails("obj", s, strlen(s), PROTO_EFORMAT, 4, -1, "bad vertex reference");
    /* a 300-character number */
    char big[400] = "v 1";
    memset(big + 3, '0', 300);
    strcpy(big + 303, " 0 0\n");
    parse_fails("obj", big, strlen(big), PROTO_EFORMAT, 1, -1, "too long");
}

/* ---- STL ---- */

static const char stl_ascii_tet[] = "solid tet\n"
                                    "  facet normal 0 0 -1\n    outer loop\n"
                                    "      vertex 0 0 0\n      vertex 0 1 0\n      vertex 1 0 0\n"
                                    "    endloop\n  endfacet\n"
                                    "  facet normal 0 -1 0\n    outer loop\n"
                                    "      vertex 0 0 0\n      vertex 1 0 0\n      vertex 0 0 1\n"
                                    "    endloop\n  endfacet\n"
                                    "  facet normal 1 1 1\n    outer loop\n"
                                    "      vertex 1 0 0\n      vertex 0 1 0\n      vertex 0 0 1\n"
                                    "    endloop\n  endfacet\n"
                                    "  facet normal -1 0 0\n    outer loop\n"
                                    "      vertex -0 0 0\n      vertex 0 0 1\n      vertex 0 1 0\n"
                                    "    endloop\n  endfacet\n"
                                    "endsolid tet\n";

static void test_stl_ascii_welds_shared_corners_including_minus_zero(void **state)
{
    solver_mesh *m = parse_str("stl", stl_ascii_tet);
    assert_tet_welded(m); /* 12 corners welded into the 4 vertices, in first-seen order */
    solver_mesh_free(m);
}

static void test_stl_ascii_errors_name_their_line(void **state)
{
    char s[2048];
    snprintf(s, sizeof s, "%s", stl_ascii_tet);
    memcpy(strstr(s, "vertex 0 0 1"), "vertex 0 0 q", 12);
    parse_fails("stl", s, strlen(s), PROTO_EFORMAT, 13, -1, "\"q\" is not a number");
    snprintf(s, sizeof s, "%s", stl_ascii_tet);
    memcpy(strstr(s, "vertex 0 0 1"), "vertex 0 0 inf", 14);
    parse_fails("stl", s, strlen(s), PROTO_EFORMAT, 13, -1, "not finite");
    const char *t = "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\n"
                    "endfacet\nendsolid\n";
    parse_fails("stl", t, strlen(t), PROTO_EFORMAT, 6, -1, "needs 3 vertices, found 2");
    t = "solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\n";
    parse_fails("stl", t, strlen(t), PROTO_ETRUNC, 5, -1, "facet ends early");
}

/* Binary STL of the tetrahedron (optionally a header that starts "solid"). */
static size_t stl_binary_tet(uint8_t *b, bool solid_header)
{
    memset(b, 0, 84);
    memcpy(b, solid_header ? "solid but binary" : "binary tet", solid_header ? 16 : 10);
    put_uint(b + 80, 4, 4, false);
    for (int i = 0; i < 4; i++) {
        uint8_t *f = b + 84 + 50 * i;
        memset(f, 0, 50);
        for (int c = 0; c < 3; c++)
            for (int k = 0; k < 3; k++) {
                float v = (float)tet_p[3 * tet_c[3 * i + c] + k];
                uint32_t u;
                memcpy(&u, &v, 4);
                put_uint(f + 12 + 12 * c + 4 * k, u, 4, false);
            }
    }
    return 84 + 50 * 4;
}

static void test_stl_binary_welds_and_solid_header_is_still_binary(void **state)
{
    uint8_t b[84 + 200];
    for (int solid = 0; solid < 2; solid++) {
        size_t n = stl_binary_tet(b, solid);
        solver_mesh *m = parse_ok("stl", b, n);
        assert_tet_welded(m);
        solver_mesh_free(m);
    }
    /* a NaN in triangle 2, corner 1, y: byte 84 + 100 + 12 + 12 + 4 */
    size_t n = stl_binary_tet(b, false);
    put_uint(b + 84 + 100 + 28, 0x7fc00000u, 4, false);
    parse_fails("stl", b, n, PROTO_EFORMAT, -1, 84 + 100 + 24, "triangle 2: not finite");
    /* a count of 2^32 - 1 with 4 triangles of data */
    n = stl_binary_tet(b, false);
    put_uint(b + 80, 0xFFFFFFFFu, 4, false);
    parse_fails("stl", b, n, PROTO_ETRUNC, -1, 84 + 200, "triangle 4 of 4294967295 truncated");
}

/* ---- PLY ---- */

static const char ply_ascii_tet[] = "ply\n"
                                    "format ascii 1.0\n"
                                    "comment made by hand\n"
                                    "obj_info nothing\n"
                                    "element vertex 4\n"
                                    "property float x\n"
                                    "property float nx\n"
                                    "property double y\n"
                                    "property float z\n"
                                    "property list uchar int extra\n"
                                    "property uchar red\n"
                                    "element face 2\n"
                                    "property uchar flags\n"
                                    "property list uchar int vertex_indices\n"
                                    "element edge 1\n"
                                    "property int vertex1\n"
                                    "property int vertex2\n"
                                    "end_header\n"
                                    "0 9 0 0 2 7 7 255\n"
                                    "1 9 0 0 0 255\n"
                                    "0 9 1 0 1 5 255\n"
                                    "0 9 0 1 0 255\n"
                                    "0 3 0 2 1\n"
                                    "0 4 0 1 3 2\n" /* a quad: 0 1 3, 0 3 2 */
                                    "0 1\n";

static void test_ply_ascii_skips_other_properties_and_elements(void **state)
{
    solver_mesh *m = parse_str("ply", ply_ascii_tet);
    assert_int_equal(m->nv, 4);
    assert_int_equal(m->nt, 3);
    for (int i = 0; i < 12; i++)
        assert_near(m->v[i], tet_p[i], 0);
    tri_is(m, 0, 0, 2, 1);
    tri_is(m, 1, 0, 1, 3);
    tri_is(m, 2, 0, 3, 2);
    solver_mesh_free(m);
}

/* Binary PLY of the tetrahedron: x y z as ptype, a leading uchar property,
 * faces as list ctype itype. */
static size_t ply_binary_tet(uint8_t *b, bool big, const char *ptype, unsigned psz, bool pfloat,
                             const char *ctype, unsigned csz, const char *itype, unsigned isz)
{
    int n = snprintf((char *)b, 512,
                     "ply\r\nformat binary_%s_endian 1.0\r\nelement vertex 4\r\n"
                     "property uchar q\r\nproperty %s x\r\nproperty %s y\r\nproperty %s z\r\n"
                     "element face 4\r\nproperty list %s %s vertex_indices\r\nend_header\r\n",
                     big ? "big" : "little", ptype, ptype, ptype, ctype, itype);
    size_t o = (size_t)n;
    for (int i = 0; i < 4; i++) {
        b[o++] = 0xEE;
        int32_t ip[3] = {(int32_t)tet_p[3 * i], (int32_t)tet_p[3 * i + 1],
                         (int32_t)tet_p[3 * i + 2]};
        o += pfloat ? raw_array(b + o, tet_p + 3 * i, 3, psz, true, big)
                    : raw_array(b + o, ip, 3, psz, false, big);
    }
    for (int i = 0; i < 4; i++) {
        put_uint(b + o, 3, csz, big);
        o += csz;
        o += raw_array(b + o, tet_c + 3 * i, 3, isz, false, big);
    }
    return o;
}

static void test_ply_binary_both_orders_and_any_types(void **state)
{
    uint8_t b[1024];
    for (int big = 0; big < 2; big++) {
        size_t n = ply_binary_tet(b, big, "float", 4, true, "uchar", 1, "int", 4);
        solver_mesh *m = parse_ok("PLY", b, n);
        assert_tet(m);
        solver_mesh_free(m);
        n = ply_binary_tet(b, big, "float64", 8, true, "uint16", 2, "uint8", 1);
        m = parse_ok("ply", b, n);
        assert_tet(m);
        solver_mesh_free(m);
        n = ply_binary_tet(b, big, "int", 4, false, "int", 4, "ushort",
                           2); /* integer coordinates */
        m = parse_ok("ply", b, n);
        assert_tet(m);
        solver_mesh_free(m);
    }
}

static void test_ply_errors_name_their_byte_or_line(void **state)
{
    uint8_t b[1024];
    size_t n = ply_binary_tet(b, false, "float", 4, true, "uchar", 1, "int", 4);
    size_t body = n - 4 * 13 - 4 * 13;
    /* face 2, index 1 -> 4: at body + 4*13 (vertices) + 2*13 + 1 + 4 */
    size_t at = body + 52 + 26 + 5;
    put_uint(b + at, 4, 4, false);
    parse_fails("ply", b, n, PROTO_EFORMAT, -1, (long)at, "out of range in face 2");
    n = ply_binary_tet(b, false, "float", 4, true, "uchar", 1, "int", 4);
    put_uint(b + body + 26 + 1 + 4, 0x7f800000u, 4, false); /* vertex 2 y = inf */
    parse_fails("ply", b, n, PROTO_EFORMAT, -1, (long)(body + 26), "not finite in vertex 2");
    n = ply_binary_tet(b, false, "float", 4, true, "uchar", 1, "int", 4);
    b[body + 52 + 13] = 2; /* face 1 with two corners */
    parse_fails("ply", b, n, PROTO_EFORMAT, -1, (long)(body + 52 + 13), "bad vertex count");
    /* counts the data cannot hold */
    const char *s = "ply\nformat binary_little_endian 1.0\nelement vertex 4294967296\n"
                    "property float x\nproperty float y\nproperty float z\nend_header\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 3, -1, "too many");
    s = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nelement face 99999999999\n"
        "property list uchar int vertex_indices\nend_header\n";
    parse_fails("ply", s, strlen(s), PROTO_ETRUNC, -1, (long)strlen(s), "too short");
    s = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0\n";
    parse_fails("ply", s, strlen(s), PROTO_ETRUNC, 8, -1, "data too short");
    s = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 z\n3 0 1 2\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 12, -1, "\"z\" is not a number");
    s = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0\n1 0 0\n0 1 0\n3 0 1 -1\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 13, -1, "out of range in face 0");
    s = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 3, -1, "lacks x, y or z");
    s = "ply\nformat ascii 2.0\n";
    parse_fails("ply", s, strlen(s), PROTO_EUNSUP, 2, -1, "1.0");
    s = "ply\nformat ascii 1.0\nelement vertex 1\nproperty float32x x\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 4, -1, "unknown type");
    s = "PLY\n";
    parse_fails("ply", s, strlen(s), PROTO_EFORMAT, 1, -1, "magic");
}

/* ---- every truncation, random corruption ---- */

typedef struct sample {
    const char *fmt;
    uint8_t *buf;
    size_t len;
    size_t must_fail_below; /* every truncation shorter than this fails */
} sample;

static size_t samples(sample *out)
{
    static uint8_t stl_b[300], ply_le[1024], ply_be[1024];
    static char vtp_b[8192], vtp_z[8192];
    size_t n = 0;
    out[n++] = (sample){"vtp", (uint8_t *)vtp_ascii, sizeof vtp_ascii - 1,
                        (size_t)(strrchr(vtp_ascii, '>') - vtp_ascii + 1)};
    size_t l = vtp_binary(vtp_b, 4, false, false, true, 4);
    out[n++] = (sample){"vtp", (uint8_t *)vtp_b, l, (size_t)(strrchr(vtp_b, '>') - vtp_b + 1)};
    l = vtp_binary(vtp_z, 8, true, true, true, 8);
    out[n++] = (sample){"vtp", (uint8_t *)vtp_z, l, (size_t)(strrchr(vtp_z, '>') - vtp_z + 1)};
    out[n++] = (sample){"obj", (uint8_t *)obj_text, sizeof obj_text - 1, 0};
    out[n++] = (sample){"stl", (uint8_t *)stl_ascii_tet, sizeof stl_ascii_tet - 1,
                        (size_t)(strstr(stl_ascii_tet, "endsolid") - stl_ascii_tet + 8)};
    l = stl_binary_tet(stl_b, false);
    out[n++] = (sample){"stl", stl_b, l, l};
    /* ascii PLY: a cut inside the last index may still parse (16 -> 1) */
    out[n++] = (sample){"ply", (uint8_t *)ply_ascii_tet, sizeof ply_ascii_tet - 1,
                        sizeof ply_ascii_tet - 1 - 3};
    l = ply_binary_tet(ply_le, false, "float", 4, true, "uchar", 1, "int", 4);
    out[n++] = (sample){"ply", ply_le, l, l};
    l = ply_binary_tet(ply_be, true, "double", 8, true, "int", 4, "uint", 4);
    out[n++] = (sample){"ply", ply_be, l, l};
    return n;
}

static void test_every_truncation_fails_or_gives_a_valid_mesh(void **state)
{
    sample s[16];
    size_t ns = samples(s), failures = 0;
    for (size_t i = 0; i < ns; i++) {
        solver_mesh *full = parse_ok(s[i].fmt, s[i].buf, s[i].len);
        for (size_t n = 0; n < s[i].len; n++) {
            uint8_t *copy = malloc(n + 1); /* exact size, so ASan sees overreads */
            assert_non_null(copy);
            memcpy(copy, s[i].buf, n);
            solver_mesh *m = NULL;
            proto_error e;
            memset(&e, 0, sizeof e);
            int rc = cli_mesh_parse(n ? copy : NULL, n, s[i].fmt, &m, &e);
            if (rc == 0) {
                if (n < s[i].must_fail_below)
                    fail_msg("sample %zu (%s) cut at %zu of %zu parsed", i, s[i].fmt, n, s[i].len);
                assert_valid(m);
                assert_true(m->nt <= full->nt);
                solver_mesh_free(m);
            } else {
                assert_true(rc < 0);
                assert_true(e.msg[0] != 0);
                assert_true(e.line > 0 || e.offset >= 0);
                failures++;
            }
            free(copy);
        }
        solver_mesh_free(full);
    }
    /* most cuts fail: only OBJ cuts at statement boundaries are files of their own */
    assert_true(failures > 3000);
}

static void test_random_corruption_never_crashes_and_what_parses_is_valid(void **state)
{
    sample s[16];
    size_t ns = samples(s), parsed = 0, total = 0;
    uint64_t rng = 0x2545F4914F6CDD1DULL;
    for (size_t i = 0; i < ns; i++) {
        uint8_t *copy = malloc(s[i].len);
        assert_non_null(copy);
        for (int it = 0; it < 1500; it++) {
            memcpy(copy, s[i].buf, s[i].len);
            int flips = 1 + it % 4;
            for (int f = 0; f < flips; f++) {
                rng ^= rng << 13, rng ^= rng >> 7, rng ^= rng << 17;
                size_t at = (size_t)(rng % s[i].len);
                copy[at] =
                    (uint8_t)(it % 3 == 0 ? (rng >> 32) : copy[at] ^ (1u << (rng >> 40) % 8));
            }
            solver_mesh *m = NULL;
            int rc = cli_mesh_parse(copy, s[i].len, s[i].fmt, &m, NULL);
            if (rc == 0) {
                assert_valid(m);
                solver_mesh_free(m);
                parsed++;
            }
            total++;
        }
        free(copy);
    }
    /* some corruptions land in ignored text and still parse, most do not */
    assert_true(parsed > 0 && parsed < total);
}

/* ---- writers and round trips ---- */

static void test_binary_stl_bytes_are_exact(void **state)
{
    solver_mesh *m = solver_mesh_new(3, 1);
    double p[3][3] = {{0, 0, 0}, {2, 0, 0}, {0, 2, 0}};
    for (int i = 0; i < 3; i++)
        solver_mesh_add_vertex(m, p[i]);
    solver_mesh_add_tri(m, 0, 1, 2);
    uint8_t *b;
    size_t n;
    assert_int_equal(cli_mesh_serialize(m, "STL", &b, &n), 0);
    assert_int_equal(n, 84 + 50);
    assert_memory_equal(b, "bonecap binary STL  ", 20);
    assert_int_equal(b[80] | b[81] << 8 | b[82] << 16 | b[83] << 24, 1);
    static const uint8_t facet[50] = {
        0, 0, 0, 0,    0, 0, 0, 0,    0, 0, 0x80, 0x3f, /* normal 0 0 1 */
        0, 0, 0, 0,    0, 0, 0, 0,    0, 0, 0,    0,    /* 0 0 0 */
        0, 0, 0, 0x40, 0, 0, 0, 0,    0, 0, 0,    0,    /* 2 0 0 */
        0, 0, 0, 0,    0, 0, 0, 0x40, 0, 0, 0,    0,    /* 0 2 0 */
        0, 0};
    assert_memory_equal(b + 84, facet, 50);
    free(b);
    /* bad meshes are refused */
    m->t[2] = 3;
    assert_int_equal(cli_mesh_serialize(m, "obj", &b, &n), PROTO_EINVAL);
    m->t[2] = 2;
    m->v[4] = NAN;
    assert_int_equal(cli_mesh_serialize(m, "ply", &b, &n), PROTO_EINVAL);
    m->v[4] = 1e300;
    assert_int_equal(cli_mesh_serialize(m, "stl", &b, &n), PROTO_EINVAL);
    assert_int_equal(cli_mesh_serialize(m, "obj", &b, &n), 0);
    free(b);
    assert_int_equal(cli_mesh_serialize(m, "vtp", &b, &n), PROTO_EINVAL);
    solver_mesh_free(m);
}

static void test_binary_ply_header_is_exact(void **state)
{
    solver_mesh *m = cube(1);
    uint8_t *b;
    size_t n;
    assert_int_equal(cli_mesh_serialize(m, "ply", &b, &n), 0);
    static const char hdr[] = "ply\nformat binary_little_endian 1.0\ncomment bonecap mesh\n"
                              "element vertex 8\nproperty double x\nproperty double y\n"
                              "property double z\nelement face 12\n"
                              "property list uchar uint vertex_indices\nend_header\n";
    assert_int_equal(n, sizeof hdr - 1 + 8 * 24 + 12 * 13);
    assert_memory_equal(b, hdr, sizeof hdr - 1);
    free(b);
    solver_mesh_free(m);
}

static void round_trip(const solver_mesh *m, const char *fmt, double tol)
{
    uint8_t *b;
    size_t n;
    assert_int_equal(cli_mesh_serialize(m, fmt, &b, &n), 0);
    solver_mesh *r = parse_ok(fmt, b, n);
    free(b);
    if (strcmp(fmt, "stl")) { /* OBJ, PLY: same vertices, same indices */
        assert_int_equal(r->nv, m->nv);
        assert_memory_equal(r->t, m->t, 3 * m->nt * sizeof *m->t);
        for (size_t i = 0; i < 3 * m->nv; i++)
            assert_near(r->v[i], m->v[i], tol);
    } else {
        assert_true(r->nv <= m->nv);
    }
    assert_same_geometry(m, r, tol);
    solver_mesh_free(r);
}

static void test_every_writer_round_trips(void **state)
{
    solver_mesh *m = cube(2);
    assert_near(volume(m), 8, 1e-12);
    round_trip(m, "obj", 0);
    round_trip(m, "ply", 0);
    round_trip(m, "stl", 1e-7);
    /* STL welding gives back the 8 corners of the cube exactly */
    uint8_t *b;
    size_t n;
    assert_int_equal(cli_mesh_serialize(m, "stl", &b, &n), 0);
    solver_mesh *r = parse_ok("stl", b, n);
    assert_int_equal(r->nv, 8);
    assert_near(volume(r), 8, 1e-5);
    free(b);
    solver_mesh_free(r);
    solver_mesh_free(m);
    if (!td_present())
        return;
    char path[512];
    assert_int_equal(cli_mesh_read(td_path(path, sizeof path, GEOM "/femur_r.vtp"), &m, NULL), 0);
    round_trip(m, "obj", 0);
    round_trip(m, "ply", 0);
    round_trip(m, "stl", 1e-7); /* float32: 3e-8 at 0.4 m */
    assert_int_equal(cli_mesh_serialize(m, "stl", &b, &n), 0);
    r = parse_ok("stl", b, n);
    assert_int_equal(r->nv, 456); /* the femur's vertices are distinct; welding finds all */
    free(b);
    solver_mesh_free(r);
    solver_mesh_free(m);
}

static void test_files_are_written_atomically_and_read_by_extension(void **state)
{
    char dir[] = "/tmp/bonecap-meshio-XXXXXX";
    assert_non_null(mkdtemp(dir));
    solver_mesh *m = cube(1);
    const char *names[] = {"c.obj", "c.STL", "c.ply"};
    for (int i = 0; i < 3; i++) {
        char path[256];
        snprintf(path, sizeof path, "%s/%s", dir, names[i]);
        assert_int_equal(cli_mesh_write(path, m, NULL), 0);
        solver_mesh *r = NULL;
        assert_int_equal(cli_load_mesh(path, &r), 0);
        assert_same_geometry(m, r, 1e-7);
        solver_mesh_free(r);
    }
    char path[256];
    proto_error e;
    snprintf(path, sizeof path, "%s/c.xyz", dir);
    assert_int_equal(cli_mesh_write(path, m, &e), PROTO_EINVAL);
    assert_non_null(strstr(e.msg, "unknown mesh extension \"xyz\""));
    solver_mesh *r = NULL;
    snprintf(path, sizeof path, "%s/missing.obj", dir);
    assert_int_equal(cli_mesh_read(path, &r, &e), PROTO_EINVAL);
    assert_non_null(strstr(e.msg, "No such file"));
    assert_null(r);
    assert_int_equal(cli_load_mesh(path, &r), -1);
    /* a write into a missing folder fails and leaves nothing */
    snprintf(path, sizeof path, "%s/no/c.obj", dir);
    assert_int_equal(cli_mesh_write(path, m, &e), PROTO_EINVAL);
    /* only the three meshes are left: no temporary files */
    char cmd[512];
    snprintf(cmd, sizeof cmd, "test $(ls %s | wc -l) -eq 3", dir);
    assert_int_equal(system(cmd), 0);
    solver_mesh_free(m);
    tu_remove_tree(dir);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_vtp_every_opensim_bone_parses_with_plausible_extent),
        cmocka_unit_test(test_vtp_opensim_bones_have_their_real_counts_and_bounds),
        cmocka_unit_test(test_vtp_femur_is_a_closed_outward_surface),
        cmocka_unit_test(test_vtp_ascii_quads_fan_strips_alternate_and_pieces_concatenate),
        cmocka_unit_test(test_vtp_binary_base64_every_header_order_and_zlib),
        cmocka_unit_test(test_vtp_appended_raw_and_base64_as_vtk_writes_them),
        cmocka_unit_test(test_vtp_rejects_bad_arrays_with_their_line),
        cmocka_unit_test(test_vtp_binary_lying_sizes_are_errors),
        cmocka_unit_test(test_obj_quads_fan_and_references_resolve),
        cmocka_unit_test(test_obj_errors_name_their_line),
        cmocka_unit_test(test_stl_ascii_welds_shared_corners_including_minus_zero),
        cmocka_unit_test(test_stl_ascii_errors_name_their_line),
        cmocka_unit_test(test_stl_binary_welds_and_solid_header_is_still_binary),
        cmocka_unit_test(test_ply_ascii_skips_other_properties_and_elements),
        cmocka_unit_test(test_ply_binary_both_orders_and_any_types),
        cmocka_unit_test(test_ply_errors_name_their_byte_or_line),
        cmocka_unit_test(test_every_truncation_fails_or_gives_a_valid_mesh),
        cmocka_unit_test(test_random_corruption_never_crashes_and_what_parses_is_valid),
        cmocka_unit_test(test_binary_stl_bytes_are_exact),
        cmocka_unit_test(test_binary_ply_header_is_exact),
        cmocka_unit_test(test_every_writer_round_trips),
        cmocka_unit_test(test_files_are_written_atomically_and_read_by_extension),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
