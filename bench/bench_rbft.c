/* bench_rbft.c - cost of the RBF transform and of closest-point queries.
 *
 * A synthetic long bone (an ellipsoid 360 x 60 x 44 mm, 20,000 vertices,
 * 40,000 triangles) and a smoothly bent, scaled, rotated copy of it:
 *   fit       solver_rbf_fit with 500 feature points spread over the bone
 *             (every 40th vertex), sigma 30 mm, lambda 0.001 as in the
 *             automatic fit (dsytrf + dsycon);
 *   apply     solver_rbf_apply_mesh on all 20,000 vertices;
 *   rbft      fit + apply: the figure with the < 200 ms goal of issue 4;
 *   query     solver_mesh_closest on the 40,000-triangle index, random points
 *             within 10 mm of the surface;
 *   auto      the whole automatic solver_rbft (alignment, 10 rounds of
 *             pairing and fitting, distances) of the generic to the copy.
 * Each figure is the median of BENCH_REPS runs (auto: BENCH_AUTO_REPS), single thread (LAPACK as
 * linked). Prints a table, then one "BENCH name value unit" line each. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "solver/meshdist.h"
#include "solver/rbft.h"
#include "solver/vecmath.h"

#define BENCH_REPS 7
#define BENCH_AUTO_REPS 3
#define NLAT 142
#define NLON 141
#define NQUERY 20000

static double now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1e3 + ts.tv_nsec / 1e6;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

static double median(double *v, size_t n)
{
    qsort(v, n, sizeof *v, cmp);
    return v[n / 2];
}

static solver_mesh *ellipsoid(double ax, double ay, double az)
{
    solver_mesh *m = solver_mesh_new((size_t)(NLAT - 1) * NLON + 2, (size_t)2 * NLAT * NLON);
    if (!m)
        return NULL;
    double top[3] = {0, ay, 0}, bot[3] = {0, -ay, 0};
    solver_mesh_add_vertex(m, top);
    for (int i = 1; i < NLAT; i++)
        for (int j = 0; j < NLON; j++) {
            double th = M_PI * i / NLAT, ph = 2 * M_PI * j / NLON;
            double p[3] = {ax * sin(th) * cos(ph), ay * cos(th), az * sin(th) * sin(ph)};
            if (solver_mesh_add_vertex(m, p) < 0)
                goto fail;
        }
    uint32_t last = (uint32_t)solver_mesh_add_vertex(m, bot);
    for (uint32_t j = 0; j < NLON; j++)
        solver_mesh_add_tri(m, 0, 1 + (j + 1) % NLON, 1 + j);
    for (uint32_t i = 0; i + 2 < NLAT; i++)
        for (uint32_t j = 0; j < NLON; j++) {
            uint32_t a = 1 + i * NLON + j, b = 1 + i * NLON + (j + 1) % NLON;
            if (solver_mesh_add_tri(m, a, b, b + NLON) < 0 ||
                solver_mesh_add_tri(m, a, b + NLON, a + NLON) < 0)
                goto fail;
        }
    uint32_t base = 1 + (NLAT - 2) * NLON;
    for (uint32_t j = 0; j < NLON; j++)
        solver_mesh_add_tri(m, last, base + j, base + (j + 1) % NLON);
    return m;
fail:
    solver_mesh_free(m);
    return NULL;
}

static void bend(const double p[3], double o[3])
{
    double u = p[1] / 180, r[3] = {p[0] + 12 * (1 - u * u), p[1], p[2] + 6 * u * u * u}, q[4], R[9],
           s[3], axis[3] = {0.3, 1, -0.4};
    vm_normalize(axis);
    vm_quat_axis_angle(q, axis, 0.6);
    vm_quat_to_mat(R, q);
    vm_mat_mulv(s, R, r);
    vm_set(o, 1.1 * s[0] + 100, 1.1 * s[1] - 40, 1.1 * s[2] + 300);
}

int main(void)
{
    solver_mesh *g = ellipsoid(30, 180, 22), *t = NULL, *work = NULL;
    if (!g || !(t = solver_mesh_copy(g)) || !(work = solver_mesh_copy(g))) {
        fprintf(stderr, "bench_rbft: out of memory\n");
        return 1;
    }
    for (size_t i = 0; i < t->nv; i++)
        bend(g->v + 3 * i, t->v + 3 * i);
    size_t nf = 0, step = g->nv / 500;
    double *src = malloc(3 * 500 * sizeof *src), *dst = malloc(3 * 500 * sizeof *dst);
    for (size_t i = 0; i < g->nv && nf < 500; i += step, nf++) {
        memcpy(src + 3 * nf, g->v + 3 * i, 3 * sizeof *src);
        memcpy(dst + 3 * nf, t->v + 3 * i, 3 * sizeof *dst);
    }
    double fit[BENCH_REPS], apply[BENCH_REPS], total[BENCH_REPS], query[BENCH_REPS],
        autom[BENCH_REPS];
    solver_error err;
    solver_mesh_index *ix = NULL;
    if (solver_mesh_index_new(t, &ix) != SOLVER_OK) {
        fprintf(stderr, "bench_rbft: cannot index the target\n");
        return 1;
    }
    uint64_t seed = 88172645463325252ull;
    double sink = 0;
    solver_rbft_report rep;
    memset(&rep, 0, sizeof rep);
    for (int r = 0; r < BENCH_REPS; r++) {
        solver_rbf *w;
        double t0 = now_ms();
        if (solver_rbf_fit(src, dst, nf, 30, 1e-3, &w, &err) != SOLVER_OK) {
            fprintf(stderr, "bench_rbft: fit: %s\n", err.msg);
            return 1;
        }
        double t1 = now_ms();
        memcpy(work->v, g->v, 3 * g->nv * sizeof *g->v);
        solver_rbf_apply_mesh(w, work);
        double t2 = now_ms();
        fit[r] = t1 - t0;
        apply[r] = t2 - t1;
        total[r] = t2 - t0;
        solver_rbf_free(w);

        double t3 = now_ms();
        for (int q = 0; q < NQUERY; q++) {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            const double *v = t->v + 3 * (seed % t->nv);
            double p[3] = {v[0] + (double)(seed >> 40 & 255) / 12.8 - 10, v[1] + 3, v[2] - 2};
            sink += solver_mesh_closest(ix, p, NULL, NULL);
        }
        query[r] = (now_ms() - t3) * 1000 / NQUERY;

        if (r >= BENCH_AUTO_REPS)
            continue;
        double t4 = now_ms();
        if (solver_rbft(g, t, NULL, NULL, 0, NULL, NULL, NULL, &rep, &err) != SOLVER_OK) {
            fprintf(stderr, "bench_rbft: rbft: %s\n", err.msg);
            return 1;
        }
        autom[r] = now_ms() - t4;
    }
    double mf = median(fit, BENCH_REPS), ma = median(apply, BENCH_REPS),
           mt = median(total, BENCH_REPS), mq = median(query, BENCH_REPS),
           mauto = median(autom, BENCH_AUTO_REPS);
    printf("RBF transform, %zu feature points, %zu-vertex mesh (median of %d)\n", nf, g->nv,
           BENCH_REPS);
    printf("  %-34s %10.2f ms\n", "fit (n = 500)", mf);
    printf("  %-34s %10.2f ms   (%zu vertices)\n", "apply", ma, g->nv);
    printf("  %-34s %10.2f ms   (goal < 200 ms)\n", "fit + apply", mt);
    printf("  %-34s %10.3f us   (%zu triangles)\n", "closest-point query", mq, t->nt);
    printf("  %-34s %10.1f ms   (distance %.2f -> %.3f mm mean)\n", "automatic fit (solver_rbft)",
           mauto, rep.before.mean, rep.after.mean);
    printf("BENCH rbft_ms %.2f ms\n", mt);
    printf("BENCH rbft_fit_ms %.2f ms\n", mf);
    printf("BENCH rbft_apply_ms %.2f ms\n", ma);
    printf("BENCH meshdist_query_us %.3f us\n", mq);
    printf("BENCH rbft_auto_ms %.1f ms\n", mauto);
    if (!(sink > 0))
        return 1;
    solver_mesh_index_free(ix);
    free(src);
    free(dst);
    solver_mesh_free(work);
    solver_mesh_free(t);
    solver_mesh_free(g);
    return 0;
}
