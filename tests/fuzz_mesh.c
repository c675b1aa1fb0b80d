/* fuzz_mesh.c - libFuzzer target over the mesh readers of clients/mesh_io.c
 * (VTP through expat and zlib, OBJ, STL ascii and binary, PLY ascii and
 * binary), compiled into this translation unit.
 *
 * The first byte picks the format (modulo 4: vtp, obj, stl, ply); the rest
 * is the file. Checked: no crash or sanitizer report; a failure returns a
 * negative code with a message and a line or byte offset, and leaves the
 * output untouched; a success gives a mesh whose indices are all in range
 * and whose coordinates are all finite, and which every writer serialises
 * and the matching reader reads back with the same triangle count (and, for
 * OBJ and PLY, the same vertex count).
 *
 * Build and run (the Makefile's fuzz rule adds protocol/ and solver/):
 *   make B=build build/fuzz/fuzz_mesh
 *   build/fuzz/fuzz_mesh -max_len=4096 tests/corpus/mesh
 */
#include "clients/mesh_io.c"

static const char *const fz_formats[4] = {"vtp", "obj", "stl", "ply"};

static void fz_check_round_trip(const solver_mesh *m)
{
    static const char *const out[3] = {"obj", "ply", "stl"};
    for (int i = 0; i < 3; i++) {
        uint8_t *b = NULL;
        size_t n = 0;
        int rc = cli_mesh_serialize(m, out[i], &b, &n);
        if (rc == PROTO_EINVAL && i == 2)
            continue; /* a coordinate beyond float range: STL cannot hold it */
        if (rc)
            abort();
        solver_mesh *r = NULL;
        if (cli_mesh_parse(b, n, out[i], &r, NULL) != 0)
            abort();
        if (r->nt != m->nt || (i < 2 && r->nv != m->nv) || r->nv > m->nv)
            abort();
        solver_mesh_free(r);
        free(b);
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    if (size == 0)
        return 0;
    const char *fmt = fz_formats[data[0] % 4];
    solver_mesh *sentinel = (solver_mesh *)(uintptr_t)0x10, *m = sentinel;
    proto_error e;
    memset(&e, 0, sizeof e);
    int rc = cli_mesh_parse(data + 1, size - 1, fmt, &m, &e);
    if (rc != 0) {
        if (rc > 0 || m != sentinel || !e.msg[0] || (e.line <= 0 && e.offset < 0))
            abort();
        return 0;
    }
    for (size_t i = 0; i < 3 * m->nt; i++)
        if (m->t[i] >= m->nv)
            abort();
    for (size_t i = 0; i < 3 * m->nv; i++)
        if (!isfinite(m->v[i]))
            abort();
    if (m->nt <= 4096)
        fz_check_round_trip(m);
    solver_mesh_free(m);
    return 0;
}
