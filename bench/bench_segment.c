/* bench_segment.c - time of solver_segment() on a 256 x 256 x 200 volume.
 *
 * The volume is built here (no data needed): a limb of radius 70 mm with a
 * 5 mm bright fat layer, muscle, two long bones with a 2.5 mm dark cortex and
 * a bright core running through every slice, and a complex bright blob bone
 * without cortex, Gaussian noise of 10 % of the muscle level; voxels 0.6 x
 * 0.6 x 1 mm. Three bones (two by SHELL, one by THRESHOLD, chosen by AUTO)
 * and the skin are segmented BENCH_RUNS times on one core; the median run is
 * the figure. Prints a table, then "BENCH mri_segment_s <value> s".
 * Goal (issue 4): under 3 s. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "solver/segment.h"

#define NX 256
#define NY 256
#define NZ 200
#define BENCH_RUNS 3

static uint64_t rng = 0x2545f4914f6cdd1dULL;

static double gauss(void)
{
    double u[2];
    for (int i = 0; i < 2; i++) {
        rng ^= rng >> 12;
        rng ^= rng << 25;
        rng ^= rng >> 27;
        u[i] = ((double)((rng * 2685821657736338717ULL) >> 11) + 1) / 9007199254740993.0;
    }
    return sqrt(-2 * log(u[0])) * cos(2 * M_PI * u[1]);
}

static float value_at(double x, double y, double z)
{
    double r = hypot(x, y);
    if (r > 70)
        return 5;
    if (r > 65)
        return 230;
    double r1 = hypot(x + 25, y), r2 = hypot(x - 20, y - 15);
    if (r1 <= 14)
        return r1 > 11.5 ? 25 : 200;
    if (r2 <= 10)
        return r2 > 7.5 ? 25 : 200;
    double e = pow((x - 5) / 15, 2) + pow((y + 35) / 9, 2) + pow((z - 100) / 40, 2);
    if (e <= 1)
        return 190;
    return 100;
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

int main(void)
{
    solver_volume *v = solver_volume_new(NX, NY, NZ);
    if (!v) {
        fprintf(stderr, "bench_segment: out of memory\n");
        return 1;
    }
    double sp[3] = {0.6, 0.6, 1.0}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    for (size_t k = 0; k < NZ; k++)
        for (size_t j = 0; j < NY; j++)
            for (size_t i = 0; i < NX; i++) {
                double x = ((double)i - NX / 2.0) * 0.6, y = ((double)j - NY / 2.0) * 0.6;
                v->data[solver_volume_index(v, i, j, k)] =
                    (float)(value_at(x, y, (double)k) + 10 * gauss());
            }
    solver_seg_bone bones[3] = {
        {.name = "radius", .seed = {NX / 2.0 - 25 / 0.6, NY / 2.0, 100}},
        {.name = "ulna", .seed = {NX / 2.0 + 20 / 0.6, NY / 2.0 + 15 / 0.6, 100}},
        {.name = "blob", .seed = {NX / 2.0 + 5 / 0.6, NY / 2.0 - 35 / 0.6, 100}},
    };
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.skin = 1;
    double t[BENCH_RUNS];
    solver_seg_report rep;
    for (int r = 0; r < BENCH_RUNS; r++) {
        solver_volume *lab = NULL;
        solver_error err = {0};
        double t0 = now_s();
        int rc = solver_segment(v, bones, 3, &o, &lab, &rep, &err);
        t[r] = now_s() - t0;
        if (rc != SOLVER_OK) {
            fprintf(stderr, "bench_segment: %s\n", err.msg);
            solver_volume_free(v);
            return 1;
        }
        solver_volume_free(lab);
    }
    qsort(t, BENCH_RUNS, sizeof *t, cmp);
    printf("segmentation of a %dx%dx%d volume (%.1f M voxels), 3 bones + skin, %d runs\n", NX, NY,
           NZ, NX * NY * NZ / 1e6, BENCH_RUNS);
    printf("%-8s %-10s %10s %10s  slices\n", "label", "method", "voxels", "ml");
    for (int b = 1; b <= 3; b++)
        printf("%-8s %-10s %10zu %10.1f  %zu..%zu\n", bones[b - 1].name,
               solver_seg_method_name(rep.used[b]), rep.voxels[b], rep.volume_mm3[b] / 1000,
               rep.first_slice[b], rep.last_slice[b]);
    printf("%-8s %-10s %10zu %10.1f\n", "skin", "", rep.voxels[4], rep.volume_mm3[4] / 1000);
    printf("time: min %.3f s, median %.3f s, max %.3f s (goal < 3 s)\n", t[0], t[BENCH_RUNS / 2],
           t[BENCH_RUNS - 1]);
    printf("BENCH mri_segment_s %.3f s\n", t[BENCH_RUNS / 2]);
    solver_volume_free(v);
    return 0;
}
