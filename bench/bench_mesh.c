/* bench_mesh.c - time of the surface pipeline of `bonecap mri mesh`: solver_isosurface(), 10
 * rounds of solver_mesh_smooth(), then solver_mesh_decimate() to a quarter, to a tenth and to
 * 20,000 triangles (each from the same smoothed surface).
 *
 * The volumes are built here (no data needed):
 *   femur  a femur-sized label (a 12 mm shaft with a 25 mm condyle ball, 341,448 voxels) in a
 *          256 x 256 x 200 volume of 0.6 x 0.6 x 1 mm voxels (the test's shape, ~285k triangles);
 *   dense  a bumpy ball (mean radius 95 voxels, three lobes of +-8 voxels and a fine ripple) in
 *          a 256 x 256 x 224 volume of 0.5 mm voxels: ~1.9 million triangles, as dense as the
 *          real knee femur of `bonecap mri segment`.
 * With BONECAP_BENCH_LABELS=labels.nii.gz (a label volume, e.g. from `bonecap mri segment`) a
 * third row meshes label 1 of it (BONECAP_BENCH_LABEL=V picks another).
 * Every decimated surface is checked: closed, manifold, oriented, the Euler characteristic of
 * the input, volume within 3 %; a failed check exits 1. One run each, one core. Prints a table,
 * then "BENCH mesh_iso_ms", "BENCH mesh_decimate_ms" (femur, to a tenth) and the same for the
 * dense shape (to a quarter), with their triangle counts. Times are CPU time of the process (one
 * thread), which a loaded machine inflates less than wall time. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "clients/nifti_io.h"
#include "solver/isosurf.h"
#include "solver/meshops.h"

static double now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
    return 1e3 * (double)ts.tv_sec + 1e-6 * (double)ts.tv_nsec;
}

static solver_volume *femur_volume(void)
{
    solver_volume *v = solver_volume_new(256, 256, 200);
    if (!v)
        return NULL;
    double sp[3] = {0.6, 0.6, 1.0}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++)
            for (size_t i = 0; i < v->nx; i++) {
                double x = 0.6 * (double)i - 77, y = 0.6 * (double)j - 77, z = (double)k;
                double zc = z - 40;
                int in =
                    (x * x + y * y <= 144 && z >= 40 && z <= 190) || x * x + y * y + zc * zc <= 625;
                v->data[solver_volume_index(v, i, j, k)] = in;
            }
    return v;
}

static solver_volume *dense_volume(void)
{
    solver_volume *v = solver_volume_new(256, 256, 224);
    if (!v)
        return NULL;
    double sp[3] = {0.5, 0.5, 0.5}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    for (size_t k = 0; k < v->nz; k++)
        for (size_t j = 0; j < v->ny; j++)
            for (size_t i = 0; i < v->nx; i++) {
                double x = (double)i - 127.5, y = (double)j - 127.5, z = (double)k - 111.5;
                double r = sqrt(x * x + y * y + z * z), az = atan2(y, x),
                       el = r > 0 ? acos(z / r) : 0;
                double rr = 95 + 8 * cos(3 * az) * sin(el) + 2.5 * sin(11 * az) * sin(9 * el);
                v->data[solver_volume_index(v, i, j, k)] = r <= rr;
            }
    return v;
}

typedef struct row {
    const char *name;
    size_t nt;
    double iso_ms, smooth_ms;
    size_t out_nt[3];
    double deci_ms[3], dvol[3];
} row;

/* 0 when m is a closed oriented manifold with Euler characteristic euler. */
static int check(const char *what, const solver_mesh *m, long euler)
{
    solver_mesh_topo t;
    if (solver_mesh_topology(m, &t) != SOLVER_OK) {
        fprintf(stderr, "bench_mesh: %s: topology failed\n", what);
        return -1;
    }
    if (!t.closed || !t.manifold || !t.oriented || t.euler != euler) {
        fprintf(stderr,
                "bench_mesh: %s: closed %d manifold %d oriented %d euler %ld (expected %ld)\n",
                what, t.closed, t.manifold, t.oriented, t.euler, euler);
        return -1;
    }
    return 0;
}

static int run(const char *name, const solver_volume *v, float label, row *r)
{
    memset(r, 0, sizeof *r);
    r->name = name;
    solver_mesh *m = NULL, *c = NULL;
    solver_error e;
    int rc = -1;
    double t0 = now_ms();
    if (solver_isosurface(v, label, &m, &e) != SOLVER_OK) {
        fprintf(stderr, "bench_mesh: %s: %s\n", name, e.msg);
        return -1;
    }
    r->iso_ms = now_ms() - t0;
    r->nt = m->nt;
    solver_mesh_topo t;
    if (solver_mesh_topology(m, &t) != SOLVER_OK)
        goto fail;
    t0 = now_ms();
    if (solver_mesh_smooth(m, 10, &e) != SOLVER_OK)
        goto fail;
    r->smooth_ms = now_ms() - t0;
    double vol0 = solver_mesh_volume(m);
    size_t target[3] = {m->nt / 4, m->nt / 10, 20000};
    for (int k = 0; k < 3; k++) {
        if (!(c = solver_mesh_copy(m)))
            goto fail;
        t0 = now_ms();
        if (solver_mesh_decimate(c, target[k], &e) != SOLVER_OK) {
            fprintf(stderr, "bench_mesh: %s: %s\n", name, e.msg);
            goto fail;
        }
        r->deci_ms[k] = now_ms() - t0;
        r->out_nt[k] = c->nt;
        r->dvol[k] = 100 * (solver_mesh_volume(c) / vol0 - 1);
        if (check(name, c, t.euler) != 0 || fabs(r->dvol[k]) > 3 || c->nt > target[k])
            goto fail;
        solver_mesh_free(c);
        c = NULL;
    }
    rc = 0;
fail:
    solver_mesh_free(c);
    solver_mesh_free(m);
    return rc;
}

static void print_row(const row *r)
{
    printf("%-6s %9zu %7.0f %7.0f", r->name, r->nt, r->iso_ms, r->smooth_ms);
    for (int k = 0; k < 3; k++)
        printf("  %8zu %7.0f %+5.2f", r->out_nt[k], r->deci_ms[k], r->dvol[k]);
    printf("\n");
}

int main(void)
{
    row rows[3];
    int n = 0;
    solver_volume *v = femur_volume();
    if (!v || run("femur", v, 1, &rows[n++]) != 0)
        goto fail;
    solver_volume_free(v);
    v = dense_volume();
    if (!v || run("dense", v, 1, &rows[n++]) != 0)
        goto fail;
    solver_volume_free(v);
    v = NULL;
    const char *path = getenv("BONECAP_BENCH_LABELS"), *lab = getenv("BONECAP_BENCH_LABEL");
    if (path && *path) {
        char err[256];
        if (cli_volume_read(path, &v, err, sizeof err) != 0) {
            fprintf(stderr, "bench_mesh: %s: %s\n", path, err);
            return 1;
        }
        if (run("labels", v, lab ? (float)atof(lab) : 1, &rows[n++]) != 0)
            goto fail;
        solver_volume_free(v);
    }
    printf("CPU times in ms (one thread); each decimation starts from the smoothed surface; dvol = "
           "volume change in %%\n");
    printf("%-6s %9s %7s %7s  %8s %7s %5s  %8s %7s %5s  %8s %7s %5s\n", "shape", "triangles", "iso",
           "smooth", "1/4", "ms", "dvol", "1/10", "ms", "dvol", "20k", "ms", "dvol");
    for (int i = 0; i < n; i++)
        print_row(&rows[i]);
    printf("BENCH mesh_iso_ms %.1f ms\n", rows[0].iso_ms);
    printf("BENCH mesh_iso_triangles %zu triangles\n", rows[0].nt);
    printf("BENCH mesh_decimate_ms %.1f ms\n", rows[0].deci_ms[1]);
    printf("BENCH mesh_decimate_triangles %zu triangles\n", rows[0].out_nt[1]);
    printf("BENCH mesh_dense_iso_ms %.1f ms\n", rows[1].iso_ms);
    printf("BENCH mesh_dense_iso_triangles %zu triangles\n", rows[1].nt);
    printf("BENCH mesh_dense_decimate_ms %.1f ms\n", rows[1].deci_ms[0]);
    printf("BENCH mesh_dense_decimate_triangles %zu triangles\n", rows[1].out_nt[0]);
    return 0;
fail:
    fprintf(stderr, "bench_mesh: %s failed\n", n ? rows[n - 1].name : "volume");
    solver_volume_free(v);
    return 1;
}
