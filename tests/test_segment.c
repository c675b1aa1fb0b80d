/* test_segment.c - bone and skin segmentation (solver/segment.h) on volumes
 * built here with known labels, and on the real knee MRI. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "clients/nifti_io.h"
#include "solver/isosurf.h"
#include "solver/meshops.h"
#include "solver/phantom.h"
#include "solver/segment.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

static size_t components(const solver_volume *v, float l, double c[3]);

/* ---- synthetic volumes ---- */

static uint64_t rng_state;

static double rng_uniform(void)
{
    /* xorshift64*, deterministic */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (double)((rng_state * 2685821657736338717ULL) >> 11) / 9007199254740992.0;
}

static double rng_gauss(void)
{
    double u = rng_uniform(), v = rng_uniform();
    if (u < 1e-300)
        u = 1e-300;
    return sqrt(-2 * log(u)) * cos(2 * M_PI * v);
}

enum { T_BG = 5, T_FAT = 230, T_MUSCLE = 100, T_RING = 25, T_CORE = 200, T_BLOB = 190 };

/* A long bone across the slices: centre (cx, cy) mm, outer radius r, cortex
 * thickness t, present for slices [k0, k1]. */
typedef struct long_bone {
    double cx, cy, r, t;
    size_t k0, k1;
} long_bone;

/* The intensity and the truth label of a point of the forearm-like volume:
 * body radius 32 mm with a 4 mm bright fat/skin layer, muscle, the bones. */
static void long_point(const long_bone *lb, size_t nb, double x, double y, size_t k, double *val,
                       int *label)
{
    double rb = hypot(x, y);
    *label = 0;
    *val = T_BG;
    if (rb > 32)
        return;
    *label = (int)nb + 1;
    *val = rb > 28 ? T_FAT : T_MUSCLE;
    for (size_t b = 0; b < nb; b++) {
        if (k < lb[b].k0 || k > lb[b].k1)
            continue;
        double r = hypot(x - lb[b].cx, y - lb[b].cy);
        if (r <= lb[b].r) {
            *label = (int)b + 1;
            *val = r > lb[b].r - lb[b].t ? T_RING : T_CORE;
        }
    }
}

/* Builds the image (3x3 supersampled in-plane: partial volume at edges) and
 * the truth labels. The volume is nx x ny x nz with spacing 0.8, 0.8, 2 mm;
 * when transpose is set the slices run along i instead of k (the volume is
 * nz x ny x nx). */
static void make_long(const long_bone *lb, size_t nb, size_t nx, size_t ny, size_t nz, double noise,
                      int transpose, solver_volume **img, solver_volume **truth)
{
    size_t d[3] = {nx, ny, nz};
    if (transpose) {
        d[0] = nz;
        d[2] = nx;
    }
    solver_volume *v = solver_volume_new(d[0], d[1], d[2]);
    solver_volume *t = solver_volume_new(d[0], d[1], d[2]);
    assert_non_null(v);
    assert_non_null(t);
    double sp[3] = {0.8, 0.8, 2.0}, org[3] = {-10, 20, 30};
    if (transpose) {
        sp[0] = 2.0;
        sp[2] = 0.8;
    }
    solver_volume_set_grid(v, sp, org);
    solver_volume_set_grid(t, sp, org);
    rng_state = 0x9e3779b97f4a7c15ULL;
    for (size_t k = 0; k < nz; k++)
        for (size_t j = 0; j < ny; j++)
            for (size_t i = 0; i < nx; i++) {
                double x = ((double)i - (double)nx / 2) * 0.8;
                double y = ((double)j - (double)ny / 2) * 0.8;
                double sum = 0, val;
                int lab;
                for (int a = -1; a <= 1; a++)
                    for (int b = -1; b <= 1; b++) {
                        long_point(lb, nb, x + a * 0.8 / 3, y + b * 0.8 / 3, k, &val, &lab);
                        sum += val;
                    }
                long_point(lb, nb, x, y, k, &val, &lab);
                size_t p =
                    transpose ? solver_volume_index(v, k, j, i) : solver_volume_index(v, i, j, k);
                v->data[p] = (float)(sum / 9 + noise * rng_gauss());
                t->data[p] = (float)lab;
            }
    *img = v;
    *truth = t;
}

static const long_bone two_bones[] = {
    {-8, 0, 11, 2.5, 4, 35},
    {12, 6, 7.5, 2.0, 8, 31},
};

static void seed_of(const long_bone *lb, size_t nx, size_t ny, size_t k, double seed[3])
{
    seed[0] = lb->cx / 0.8 + (double)nx / 2;
    seed[1] = lb->cy / 0.8 + (double)ny / 2;
    seed[2] = (double)k;
}

static void run_long(double noise, double min_dice)
{
    solver_volume *img, *truth, *lab = NULL;
    make_long(two_bones, 2, 96, 96, 40, noise, 0, &img, &truth);
    solver_seg_bone bones[2] = {{.name = "radius"}, {.name = "ulna"}};
    seed_of(&two_bones[0], 96, 96, 20, bones[0].seed);
    seed_of(&two_bones[1], 96, 96, 20, bones[1].seed);
    bones[0].seed[0] += 3; /* off-centre, still in the core */
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.skin = 1;
    solver_seg_report rep;
    solver_error err = {0};
    int rc = solver_segment(img, bones, 2, &o, &lab, &rep, &err);
    if (rc != SOLVER_OK)
        fail_msg("segment: %d %s", rc, err.msg);
    for (int b = 1; b <= 2; b++) {
        double d = solver_dice(lab, (float)b, truth, (float)b);
        fprintf(stderr, "long bone %d noise %.0f: dice %.4f method %s slices %zu..%zu\n", b, noise,
                d, solver_seg_method_name(rep.used[b]), rep.first_slice[b], rep.last_slice[b]);
        if (d < min_dice)
            fail_msg("bone %d: dice %.4f < %.2f", b, d, min_dice);
        assert_int_equal(rep.used[b], SOLVER_SEG_SHELL);
        assert_true(labs((long)rep.first_slice[b] - (long)two_bones[b - 1].k0) <= 1);
        assert_true(labs((long)rep.last_slice[b] - (long)two_bones[b - 1].k1) <= 1);
    }
    double ds = solver_dice(lab, 3, truth, 3);
    fprintf(stderr, "skin dice %.4f\n", ds);
    assert_true(ds >= 0.97);
    /* the report counts what the volume holds; voxel volume 0.8 * 0.8 * 2 */
    size_t n1 = 0;
    for (size_t p = 0; p < 96 * 96 * 40; p++)
        n1 += lab->data[p] == 1;
    assert_int_equal(rep.voxels[1], n1);
    assert_true(fabs(rep.volume_mm3[1] - (double)n1 * 1.28) < 1e-6 * (double)n1);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

static void test_long_bones_noiseless_dice_above_095(void **state)
{
    (void)state;
    run_long(0, 0.95);
}

static void test_long_bones_with_noise_dice_above_090(void **state)
{
    (void)state;
    run_long(12, 0.90);
}

/* The threshold method on a long bone finds the bright core only: a lower
 * Dice than the shell, which proves the rays reach the cortex. */
static void test_threshold_on_long_bone_misses_the_cortex(void **state)
{
    (void)state;
    solver_volume *img, *truth, *lab = NULL;
    make_long(two_bones, 1, 96, 96, 40, 0, 0, &img, &truth);
    solver_seg_bone bone = {.name = "radius", .method = SOLVER_SEG_THRESHOLD};
    seed_of(&two_bones[0], 96, 96, 20, bone.seed);
    solver_seg_report rep;
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, &rep, NULL), SOLVER_OK);
    double d = solver_dice(lab, 1, truth, 1);
    /* core radius 8.5 of 11: (8.5/11)^2 = 0.60 of the area, Dice ~0.75 */
    assert_true(d > 0.6 && d < 0.85);
    assert_int_equal(rep.used[1], SOLVER_SEG_THRESHOLD);
    assert_int_equal(rep.dark[1], 0);
    assert_int_equal(rep.voxels[2], 0); /* no skin asked */
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

static void test_slice_axis_i(void **state)
{
    (void)state;
    solver_volume *img, *truth, *lab = NULL;
    make_long(two_bones, 2, 96, 96, 40, 8, 1, &img, &truth);
    solver_seg_bone bone = {.name = "radius"};
    double s[3];
    seed_of(&two_bones[0], 96, 96, 20, s);
    bone.seed[0] = s[2];
    bone.seed[1] = s[1];
    bone.seed[2] = s[0];
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.slice_axis = 0;
    solver_seg_report rep;
    assert_int_equal(solver_segment(img, &bone, 1, &o, &lab, &rep, NULL), SOLVER_OK);
    double d = solver_dice(lab, 1, truth, 1);
    fprintf(stderr, "slice axis i: dice %.4f\n", d);
    assert_true(d >= 0.93);
    assert_int_equal(rep.first_slice[1], 4);
    assert_int_equal(rep.last_slice[1], 35);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

/* A complex bone: a bright blob with no cortex (two overlapping
 * ellipsoids), a bright vessel 6 mm away that must not be taken, in muscle
 * under a bright fat layer. 96 x 96 x 32 voxels of 1 x 1 x 1.5 mm. */
static void blob_point(double x, double y, double z, double *val, int *label)
{
    double rb = hypot(x, y);
    *val = T_BG;
    *label = 0;
    if (rb > 42)
        return;
    *label = 2;
    *val = rb > 38 ? T_FAT : T_MUSCLE;
    double e1 = pow(x / 14, 2) + pow(y / 9, 2) + pow(z / 14, 2);
    double e2 = pow((x - 9) / 8, 2) + pow((y - 8) / 9, 2) + pow((z - 3) / 10, 2);
    if (e1 <= 1 || e2 <= 1) {
        *label = 1;
        *val = T_BLOB;
    } else if (hypot(x + 4, y + 17) <= 3) {
        *val = T_BLOB; /* vessel: bright, not bone */
    }
}

static void make_blob(double noise, solver_volume **img, solver_volume **truth)
{
    solver_volume *v = solver_volume_new(96, 96, 32), *t = solver_volume_new(96, 96, 32);
    assert_non_null(v);
    assert_non_null(t);
    double sp[3] = {1, 1, 1.5}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    solver_volume_set_grid(t, sp, org);
    rng_state = 12345;
    for (size_t k = 0; k < 32; k++)
        for (size_t j = 0; j < 96; j++)
            for (size_t i = 0; i < 96; i++) {
                double x = (double)i - 48, y = (double)j - 48, z = ((double)k - 16) * 1.5;
                double sum = 0, val;
                int lab;
                for (int a = -1; a <= 1; a++)
                    for (int b = -1; b <= 1; b++) {
                        blob_point(x + a / 3.0, y + b / 3.0, z, &val, &lab);
                        sum += val;
                    }
                blob_point(x, y, z, &val, &lab);
                size_t p = solver_volume_index(v, i, j, k);
                v->data[p] = (float)(sum / 9 + noise * rng_gauss());
                t->data[p] = (float)lab;
            }
    *img = v;
    *truth = t;
}

static void run_blob(double noise, double min_dice)
{
    solver_volume *img, *truth, *lab = NULL;
    make_blob(noise, &img, &truth);
    solver_seg_bone bone = {.name = "talus", .seed = {44, 50, 16}};
    solver_seg_report rep;
    solver_error err = {0};
    int rc = solver_segment(img, &bone, 1, NULL, &lab, &rep, &err);
    if (rc != SOLVER_OK)
        fail_msg("segment: %d %s", rc, err.msg);
    double d = solver_dice(lab, 1, truth, 1);
    fprintf(stderr, "blob noise %.0f: dice %.4f method %s slices %zu..%zu\n", noise, d,
            solver_seg_method_name(rep.used[1]), rep.first_slice[1], rep.last_slice[1]);
    assert_int_equal(rep.used[1], SOLVER_SEG_THRESHOLD);
    if (d < min_dice)
        fail_msg("dice %.4f < %.2f", d, min_dice);
    /* the vessel is never taken */
    assert_true(lab->data[solver_volume_index(lab, 44, 31, 16)] == 0);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

static void test_blob_noiseless_dice_above_095(void **state)
{
    (void)state;
    run_blob(0, 0.95);
}

static void test_blob_with_noise_dice_above_090(void **state)
{
    (void)state;
    run_blob(12, 0.90);
}

/* A forked bone (a femur's shaft and two condyles, cut along the slices):
 * a bright shaft 28 x 16 mm in slices 4..14, then two arms 10 x 16 mm, 18 mm
 * apart centre to centre, in slices 15..27. A seed in the shaft loses both
 * arms at the fork (the shaft's centroid falls in the gap between them, as
 * the knee's femur loses its lateral condyle); a seed in each arm, under
 * the same name, brings them. 96 x 96 x 32 voxels
 * of 1 x 1 x 1.5 mm; truth label 1 the bone, 2 the body. */
static void fork_point(double x, double y, size_t k, double *val, int *label)
{
    double rb = hypot(x, y);
    *val = T_BG;
    *label = 0;
    if (rb > 42)
        return;
    *label = 2;
    *val = rb > 38 ? T_FAT : T_MUSCLE;
    int shaft = k >= 4 && k <= 14 && pow(x / 14, 2) + pow(y / 8, 2) <= 1;
    int arms =
        k >= 15 && k <= 27 &&
        (pow((x + 9) / 5, 2) + pow(y / 8, 2) <= 1 || pow((x - 9) / 5, 2) + pow(y / 8, 2) <= 1);
    if (shaft || arms) {
        *label = 1;
        *val = T_BLOB;
    }
}

static void make_fork(solver_volume **img, solver_volume **truth)
{
    solver_volume *v = solver_volume_new(96, 96, 32), *t = solver_volume_new(96, 96, 32);
    assert_non_null(v);
    assert_non_null(t);
    double sp[3] = {1, 1, 1.5}, org[3] = {0, 0, 0};
    solver_volume_set_grid(v, sp, org);
    solver_volume_set_grid(t, sp, org);
    rng_state = 777;
    for (size_t k = 0; k < 32; k++)
        for (size_t j = 0; j < 96; j++)
            for (size_t i = 0; i < 96; i++) {
                double x = (double)i - 48, y = (double)j - 48, sum = 0, val;
                int lab;
                for (int a = -1; a <= 1; a++)
                    for (int b = -1; b <= 1; b++) {
                        fork_point(x + a / 3.0, y + b / 3.0, k, &val, &lab);
                        sum += val;
                    }
                fork_point(x, y, k, &val, &lab);
                size_t p = solver_volume_index(v, i, j, k);
                v->data[p] = (float)(sum / 9 + 8 * rng_gauss());
                t->data[p] = (float)lab;
            }
    *img = v;
    *truth = t;
}

static void test_several_seeds_make_one_bone(void **state)
{
    (void)state;
    solver_volume *img, *truth, *lab = NULL;
    make_fork(&img, &truth);
    /* seeds: the shaft (slice 9), the arm at x = +9, the arm at x = -9
     * (slice 24), and the first arm's seed under another name */
    solver_seg_bone b[4] = {{.name = "femur", .seed = {48, 48, 9}},
                            {.name = "femur", .seed = {57, 48, 24}},
                            {.name = "femur", .seed = {39, 48, 20}},
                            {.name = "other", .seed = {57, 48, 24}}};
    size_t lof[4];
    assert_int_equal(solver_seg_labels(b, 4, lof), 2);
    assert_int_equal(lof[0], 1);
    assert_int_equal(lof[1], 1);
    assert_int_equal(lof[2], 1);
    assert_int_equal(lof[3], 2);
    solver_seg_report rep;
    /* one seed: the shaft only */
    assert_int_equal(solver_segment(img, b, 1, NULL, &lab, &rep, NULL), SOLVER_OK);
    double d1 = solver_dice(lab, 1, truth, 1);
    size_t arm_b = solver_volume_index(lab, 57, 48, 24),
           arm_a = solver_volume_index(lab, 39, 48, 24);
    int one_has_b = lab->data[arm_b] == 1, one_has_a = lab->data[arm_a] == 1;
    solver_volume_free(lab);
    lab = NULL;
    /* three seeds of one name: one label holding both arms, skin after it */
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.skin = 1;
    assert_int_equal(solver_segment(img, b, 3, &o, &lab, &rep, NULL), SOLVER_OK);
    double d2 = solver_dice(lab, 1, truth, 1), ds = solver_dice(lab, 2, truth, 2);
    fprintf(
        stderr,
        "fork: one seed dice %.4f (arms %d %d), three seeds dice %.4f slices %zu..%zu, skin %.4f\n",
        d1, one_has_a, one_has_b, d2, rep.first_slice[1], rep.last_slice[1], ds);
    assert_true(!one_has_a && !one_has_b);
    assert_true(d1 < 0.8);
    assert_true(d2 >= 0.95);
    assert_true(lab->data[arm_a] == 1 && lab->data[arm_b] == 1);
    assert_true(rep.first_slice[1] <= 5 && rep.last_slice[1] >= 26 && rep.last_slice[1] <= 28);
    assert_true(ds > 0.95); /* label 2 is the skin: three seeds, one bone */
    assert_int_equal(rep.voxels[3], 0);
    double c[3];
    assert_int_equal(components(lab, 1, c), 1);
    solver_volume_free(lab);
    lab = NULL;
    /* the second seed under another name is a bone of its own: the arm it
     * holds is not taken by the first */
    assert_int_equal(
        solver_segment(img, (solver_seg_bone[]){b[0], b[3]}, 2, NULL, &lab, &rep, NULL), SOLVER_OK);
    assert_true(lab->data[arm_b] == 2);
    assert_true(lab->data[solver_volume_index(lab, 48, 48, 9)] == 1);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

static void test_errors_name_the_bone_and_leave_the_output(void **state)
{
    (void)state;
    solver_volume *img, *truth;
    make_long(two_bones, 2, 96, 96, 40, 0, 0, &img, &truth);
    solver_volume *lab = (solver_volume *)(uintptr_t)1; /* must stay untouched */
    solver_seg_bone bone = {.name = "femur_r", .seed = {50, 40, 40}};
    solver_error err = {0};
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, NULL, &err), SOLVER_EINVAL);
    assert_ptr_equal(lab, (solver_volume *)(uintptr_t)1);
    assert_non_null(strstr(err.msg, "femur_r"));
    assert_non_null(strstr(err.msg, "outside"));
    bone.seed[2] = -1;
    memset(&err, 0, sizeof err);
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, NULL, &err), SOLVER_EINVAL);
    bone.seed[2] = NAN;
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, NULL, NULL), SOLVER_EINVAL);
    /* in muscle, 10 mm from either bone: not on a candidate */
    bone.seed[0] = 48;
    bone.seed[1] = 48 - 14 / 0.8;
    bone.seed[2] = 20;
    memset(&err, 0, sizeof err);
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, NULL, &err), SOLVER_EMISSING);
    assert_non_null(strstr(err.msg, "femur_r"));
    /* SHELL asked on a seed in muscle */
    bone.method = SOLVER_SEG_SHELL;
    assert_int_equal(solver_segment(img, &bone, 1, NULL, &lab, NULL, &err), SOLVER_EMISSING);
    assert_ptr_equal(lab, (solver_volume *)(uintptr_t)1);
    /* counts and axes */
    solver_seg_bone many[SOLVER_SEG_MAX_BONES + 1];
    memset(many, 0, sizeof many);
    assert_int_equal(solver_segment(img, many, SOLVER_SEG_MAX_BONES + 1, NULL, &lab, NULL, NULL),
                     SOLVER_EINVAL);
    assert_int_equal(solver_segment(img, many, 0, NULL, &lab, NULL, NULL), SOLVER_EINVAL);
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.slice_axis = 3;
    seed_of(&two_bones[0], 96, 96, 20, bone.seed);
    assert_int_equal(solver_segment(img, &bone, 1, &o, &lab, NULL, NULL), SOLVER_EINVAL);
    assert_ptr_equal(lab, (solver_volume *)(uintptr_t)1);
    solver_volume_free(img);
    solver_volume_free(truth);
}

static void test_dice_counts_overlap(void **state)
{
    (void)state;
    solver_volume *a = solver_volume_new(10, 1, 1), *b = solver_volume_new(10, 1, 1);
    solver_volume *c = solver_volume_new(9, 1, 1);
    for (int i = 0; i < 4; i++)
        a->data[i] = 1; /* 0..3 */
    for (int i = 2; i < 8; i++)
        b->data[i] = 2; /* 2..7 */
    /* |A n B| = 2, |A| + |B| = 10 */
    assert_true(fabs(solver_dice(a, 1, b, 2) - 0.4) < 1e-12);
    assert_true(fabs(solver_dice(a, 5, b, 5) - 1.0) < 1e-12);
    assert_true(isnan(solver_dice(a, 1, c, 1)));
    solver_volume_free(a);
    solver_volume_free(b);
    solver_volume_free(c);
}

static int progress_calls;
static double progress_last;

static void progress_cb(double done, void *arg)
{
    assert_true(done >= progress_last && done <= 1.0);
    progress_last = done;
    progress_calls++;
    (*(int *)arg)++;
}

static void test_progress_reaches_one(void **state)
{
    (void)state;
    solver_volume *img, *truth, *lab = NULL;
    make_long(two_bones, 2, 96, 96, 40, 0, 0, &img, &truth);
    solver_seg_bone bones[2] = {{.name = "a"}, {.name = "b"}};
    seed_of(&two_bones[0], 96, 96, 20, bones[0].seed);
    seed_of(&two_bones[1], 96, 96, 20, bones[1].seed);
    int n = 0;
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.progress_cb = progress_cb;
    o.arg = &n;
    progress_calls = 0;
    progress_last = 0;
    assert_int_equal(solver_segment(img, bones, 2, &o, &lab, NULL, NULL), SOLVER_OK);
    assert_int_equal(n, 3);
    assert_true(fabs(progress_last - 1.0) < 1e-12);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_volume_free(truth);
}

/* ---- the forearm phantom (solver/phantom.h), with noise ---- */

static void run_phantom(double pose, double noise)
{
    solver_phantom_opts po;
    solver_phantom_opts_init(&po);
    po.pose_deg = pose;
    po.noise = noise;
    solver_volume *img = NULL, *lab = NULL;
    solver_phantom_truth truth;
    memset(&truth, 0, sizeof truth);
    solver_error err = {0};
    if (solver_phantom_forearm(&po, &img, &truth, &err) != SOLVER_OK)
        fail_msg("phantom: %s", err.msg);
    solver_seg_bone bones[3];
    memset(bones, 0, sizeof bones);
    for (size_t b = 0; b < truth.nbones; b++) {
        snprintf(bones[b].name, sizeof bones[b].name, "%s", truth.bones[b].name);
        assert_int_equal(solver_volume_to_voxel(img, truth.bones[b].seed, bones[b].seed), 0);
    }
    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.skin = 1;
    solver_seg_report rep;
    int rc = solver_segment(img, bones, truth.nbones, &o, &lab, &rep, &err);
    if (rc != SOLVER_OK)
        fail_msg("segment: %s", err.msg);
    for (size_t b = 0; b < truth.nbones; b++) {
        float l = (float)truth.bones[b].label;
        double d = solver_dice(lab, (float)(b + 1), truth.labels, l);
        fprintf(stderr, "phantom pose %.0f noise %.2f %s: dice %.4f (%s, slices %zu..%zu)\n", pose,
                noise, bones[b].name, d, solver_seg_method_name(rep.used[b + 1]),
                rep.first_slice[b + 1], rep.last_slice[b + 1]);
        if (d < 0.90)
            fail_msg("%s at pose %.0f: dice %.4f < 0.90", bones[b].name, pose, d);
    }
    double ds = solver_dice(lab, (float)(truth.nbones + 1), truth.labels, 4);
    fprintf(stderr, "phantom pose %.0f skin (body tissue) dice %.4f\n", pose, ds);
    assert_true(ds >= 0.90);
    solver_volume_free(lab);
    solver_volume_free(img);
    solver_phantom_truth_fini(&truth);
}

static void test_phantom_twist_0_dice_above_090(void **state)
{
    (void)state;
    run_phantom(0, 0.05);
}

static void test_phantom_twist_90_dice_above_090(void **state)
{
    (void)state;
    run_phantom(90, 0.05);
}

/* ---- the real knee MRI (no ground truth) ----
 *
 * knee_dess_echo1_ds2x.nii.gz: sagittal 3T DESS of a right knee, 256 x 256
 * x 80 voxels of 0.625 x 0.625 x 1.5 mm, i posterior, j inferior, k right.
 * In this water-excitation sequence marrow is dark and cartilage bright, so
 * AUTO takes the dark threshold. The seeds were chosen by looking at slice
 * pictures: slice k = 25 cuts the medial femoral condyle (a dark disc
 * about 45 x 55 mm bounded by bright cartilage, centre near i 118, j 120) and
 * below the joint line the medial tibial plateau (centre near i 120,
 * j 200). One seed per bone loses the lateral compartment (the femur's
 * tracking stops at the intercondylar notch, slice 49); the second seeds
 * are in slice 55's lateral condyle (centre near i 120, j 110) and slice
 * 50's lateral plateau (i 105, j 180, the anterior half the first tibia
 * seed's tracking had dropped). */

static const char *bonecap_bin;

#define KNEE "mri/knee_dess_pykneer/knee_dess_echo1_ds2x.nii.gz"
#define KNEE_DIR "/tmp/bonecap_test_segment_knee"

/* Number of 6-connected components of label l, and the voxel count of the
 * largest; the centroid (voxel coordinates) of the label in c. */
static size_t components(const solver_volume *v, float l, double c[3])
{
    size_t nx = v->nx, ny = v->ny, nz = v->nz, n = nx * ny * nz, ncomp = 0, cnt = 0;
    uint8_t *seen = calloc(n, 1);
    size_t *q = malloc(n * sizeof *q);
    assert_non_null(seen);
    assert_non_null(q);
    c[0] = c[1] = c[2] = 0;
    for (size_t p = 0; p < n; p++) {
        if (v->data[p] != l || seen[p])
            continue;
        ncomp++;
        size_t head = 0, tail = 0;
        q[tail++] = p;
        seen[p] = 1;
        while (head < tail) {
            size_t a = q[head++], i = a % nx, j = (a / nx) % ny, k = a / (nx * ny);
            c[0] += (double)i;
            c[1] += (double)j;
            c[2] += (double)k;
            cnt++;
            size_t nb[6];
            int m = 0;
            if (i > 0)
                nb[m++] = a - 1;
            if (i + 1 < nx)
                nb[m++] = a + 1;
            if (j > 0)
                nb[m++] = a - nx;
            if (j + 1 < ny)
                nb[m++] = a + nx;
            if (k > 0)
                nb[m++] = a - nx * ny;
            if (k + 1 < nz)
                nb[m++] = a + nx * ny;
            for (int t = 0; t < m; t++)
                if (!seen[nb[t]] && v->data[nb[t]] == l) {
                    seen[nb[t]] = 1;
                    q[tail++] = nb[t];
                }
        }
    }
    for (int a = 0; a < 3; a++)
        c[a] /= cnt ? (double)cnt : 1;
    free(seen);
    free(q);
    return ncomp;
}

static void test_knee_femur_and_tibia(void **state)
{
    (void)state;
    TD_REQUIRE();
    char knee[1024], cmd[1536];
    td_path(knee, sizeof knee, KNEE);
    tu_remove_tree(KNEE_DIR);
    assert_int_equal(system("mkdir -p " KNEE_DIR), 0);
    snprintf(cmd, sizeof cmd,
             "%s mri segment %s --bone femur_r=vox:118,120,25 --bone tibia_r=vox:120,200,25 "
             "--bone femur_r=vox:120,110,55 --bone tibia_r=vox:105,180,50 "
             "--skin -o " KNEE_DIR "/labels.nii.gz --png " KNEE_DIR "/png --png-every 10",
             bonecap_bin, knee);
    int rc = tu_run(cmd, KNEE_DIR);
    if (rc != 0) {
        char *e = tu_slurp(KNEE_DIR, "err", NULL);
        fail_msg("exit %d: %s", rc, e);
    }
    solver_volume *lab = NULL;
    char err[512];
    if (cli_volume_read(KNEE_DIR "/labels.nii.gz", &lab, err, sizeof err) != 0)
        fail_msg("%s", err);
    assert_int_equal(lab->nx, 256);
    assert_int_equal(lab->nz, 80);
    double vox_ml = 0.625 * 0.625 * 1.5 / 1000;
    const double seeds[2][2][3] = {{{118, 120, 25}, {120, 110, 55}},
                                   {{120, 200, 25}, {105, 180, 50}}};
    /* The field of view is 160 mm (i, anterior-posterior) x 160 mm (j,
     * superior-inferior) x 120 mm (k, medial-lateral); the joint line is
     * near j = 160, so about 95 mm of femur and 60 mm of tibia are imaged.
     * Upper bounds: the femoral condyle block (at most 85 x 65 x 45 mm,
     * about 250 ml as a box) plus a 30 mm shaft over the remaining 50 mm
     * (35 ml); the tibial plateau block (at most 85 x 60 x 40 mm, about
     * 200 ml as a box). Anything more has leaked into the soft tissue, as
     * the old tracking did. Lower bounds: with one seed per bone the medial
     * condyle and the shaft gave 95 ml of femur and 100 ml of tibia; the
     * lateral condyle adds some 40 ml (about 45 x 50 x 20 mm), so a femur
     * under 120 ml has lost it again; a tibia under 80 ml has lost its
     * anterior half or its shaft. */
    const double ml_lo[2] = {120, 80}, ml_hi[2] = {285, 200};
    double cw[2][3];
    for (int b = 0; b < 2; b++) {
        float l = (float)(b + 1);
        size_t n = 0, in_seed_slice = 0, in_second = 0;
        for (size_t p = 0; p < lab->nx * lab->ny * lab->nz; p++) {
            n += lab->data[p] == l;
            in_seed_slice += lab->data[p] == l && p / (256 * 256) == 25;
            in_second += lab->data[p] == l && p / (256 * 256) == (size_t)seeds[b][1][2];
        }
        double c[3];
        size_t nc = components(lab, l, c);
        double ml = (double)n * vox_ml, area = (double)in_seed_slice * 0.625 * 0.625;
        double area2 = (double)in_second * 0.625 * 0.625;
        fprintf(stderr,
                "knee %s: %.1f ml, %zu component(s), seed-slice areas %.0f mm2 (slice 25), "
                "%.0f mm2 (slice %.0f)\n",
                b ? "tibia" : "femur", ml, nc, area, area2, seeds[b][1][2]);
        assert_int_equal(nc, 1);
        assert_true(ml >= ml_lo[b] && ml <= ml_hi[b]);
        for (int k = 0; k < 2; k++) {
            const double *sd = seeds[b][k];
            size_t sp = solver_volume_index(lab, (size_t)sd[0], (size_t)sd[1], (size_t)sd[2]);
            assert_true(lab->data[sp] == l);
        }
        /* the condyles' sections at the seeds: about 45 x 55 mm (medial)
         * and 40 x 45 mm (lateral); the lateral plateau with the tibial
         * shaft to the field's edge: about 45 x 60 mm */
        if (b == 0)
            assert_true(area > 1200 && area < 3500 && area2 > 1000 && area2 < 3000);
        else
            assert_true(area2 > 1500 && area2 < 4000);
        solver_volume_to_world(lab, c, cw[b]);
        /* one closed surface, genus 0 or nearly (the old tracking left the
         * femur at Euler -132 and the tibia at -226: tunnels of leaks) */
        solver_mesh *mesh = NULL;
        assert_int_equal(solver_isosurface(lab, l, &mesh, NULL), SOLVER_OK);
        solver_mesh_topo topo;
        assert_int_equal(solver_mesh_topology(mesh, &topo), SOLVER_OK);
        double mvol = solver_mesh_volume(mesh) / 1000;
        fprintf(stderr, "knee %s surface: %zu triangles, %zu component(s), Euler %ld, %.1f ml\n",
                b ? "tibia" : "femur", mesh->nt, topo.components, topo.euler, mvol);
        assert_true(topo.closed);
        assert_true(topo.manifold);
        assert_int_equal(topo.components, 1);
        assert_true(topo.euler >= -2 && topo.euler <= 2);
        assert_true(fabs(mvol - ml) < 0.02 * ml);
        solver_mesh_free(mesh);
        /* a bone has no gaps along the slices: every slice from the first to
         * the last holds some of it */
        size_t k0 = 80, k1 = 0;
        for (size_t p = 0; p < lab->nx * lab->ny * lab->nz; p++)
            if (lab->data[p] == l) {
                size_t k = p / (256 * 256);
                k0 = k < k0 ? k : k0;
                k1 = k > k1 ? k : k1;
            }
        for (size_t k = k0; k <= k1; k++) {
            size_t in = 0;
            for (size_t p = k * 256 * 256; p < (k + 1) * 256 * 256; p++)
                in += lab->data[p] == l;
            assert_true(in > 0);
        }
        /* medial-lateral extent in mm: both condyles (plateau halves), the
         * lateral one to slice 58 or beyond (the lateral condyle spans
         * slices 46..63), and at most the knee's width */
        double ext = (double)(k1 - k0 + 1) * 1.5;
        fprintf(stderr, "knee %s: slices %zu..%zu, %.0f mm medial-lateral\n", b ? "tibia" : "femur",
                k0, k1, ext);
        assert_true(k0 <= 20 && k1 >= 58);
        assert_true(ext >= 60 && ext <= 100);
        /* no leak into the infrapatellar fat pad: the box in front of the
         * joint (i 70..88, j 148..166) in slices 34..46, between the
         * patellar tendon and the bones, holds no bone */
        size_t fat = 0;
        for (size_t k = 34; k <= 46; k++)
            for (size_t j = 148; j <= 166; j++)
                for (size_t i = 70; i <= 88; i++)
                    fat += lab->data[solver_volume_index(lab, i, j, k)] == l;
        fprintf(stderr, "knee %s: %zu voxels in the fat pad box\n", b ? "tibia" : "femur", fat);
        assert_true(fat < 100);
    }
    /* world z is superior (RAS): the femur's centroid is above the tibia's */
    fprintf(stderr, "knee centroids z: femur %.1f mm, tibia %.1f mm\n", cw[0][2], cw[1][2]);
    assert_true(cw[0][2] > cw[1][2] + 20);
    solver_volume_free(lab);
    tu_assert_file_has(KNEE_DIR, "labels.json", "\"name\": \"femur_r\"");
    tu_assert_file_has(KNEE_DIR, "labels.json", "\"name\": \"skin\"");
    /* each bone once, with both its seeds */
    char *js = tu_slurp(KNEE_DIR, "labels.json", NULL);
    const char *f1 = strstr(js, "\"name\": \"femur_r\"");
    assert_non_null(f1);
    assert_null(strstr(f1 + 1, "\"name\": \"femur_r\""));
    assert_non_null(strstr(js, "\"seeds_voxel\""));
    assert_non_null(strstr(js, "\"value\": 3")); /* the skin after two bones */
    assert_null(strstr(js, "\"value\": 4"));
    free(js);
    tu_assert_file_has(KNEE_DIR, "labels.json", "\"method\": \"threshold\"");
    size_t len;
    char *png = tu_slurp(KNEE_DIR "/png", "slice_k0025.png", &len);
    assert_true(len > 1000);
    assert_memory_equal(png, "\x89PNG\r\n\x1a\n", 8);
    free(png);
    png = tu_slurp(KNEE_DIR "/png", "slice_k0040.png", &len); /* every 10th with bone */
    free(png);
    tu_remove_tree(KNEE_DIR);
}

static void test_cli_rejects_bad_seeds(void **state)
{
    (void)state;
    TD_REQUIRE();
    char knee[1024], cmd[1536];
    td_path(knee, sizeof knee, KNEE);
    tu_remove_tree(KNEE_DIR);
    assert_int_equal(system("mkdir -p " KNEE_DIR), 0);
    snprintf(cmd, sizeof cmd, "%s mri segment %s --bone femur_r=1,2 -o " KNEE_DIR "/l.nii.gz",
             bonecap_bin, knee);
    assert_int_equal(tu_run(cmd, KNEE_DIR), 2);
    tu_assert_file_has(KNEE_DIR, "err", "expected three numbers");
    snprintf(cmd, sizeof cmd,
             "%s mri segment %s --bone femur_r=vox:118,120,300 -o " KNEE_DIR "/l.nii.gz",
             bonecap_bin, knee);
    assert_int_equal(tu_run(cmd, KNEE_DIR), 1);
    tu_assert_file_has(KNEE_DIR, "err", "bone femur_r: seed (118, 120, 300) is outside");
    /* a JSON seed file in world mm: the voxel (118, 120, 25) */
    FILE *f = fopen(KNEE_DIR "/seeds.json", "w");
    assert_non_null(f);
    solver_volume *v = NULL;
    char err[512];
    if (cli_volume_read(knee, &v, err, sizeof err) != 0)
        fail_msg("%s", err);
    double ijk[3] = {118, 120, 25}, xyz[3];
    solver_volume_to_world(v, ijk, xyz);
    solver_volume_free(v);
    fprintf(f, "{\"units\":\"mm\",\"seeds\":[{\"name\":\"femur_r\",\"p\":[%.4f,%.4f,%.4f]}]}\n",
            xyz[0], xyz[1], xyz[2]);
    fclose(f);
    snprintf(cmd, sizeof cmd,
             "%s mri segment %s --seeds " KNEE_DIR "/seeds.json --quiet -o " KNEE_DIR "/l.nii",
             bonecap_bin, knee);
    assert_int_equal(tu_run(cmd, KNEE_DIR), 0);
    tu_assert_file_has(KNEE_DIR, "l.json", "\"name\": \"femur_r\"");
    tu_assert_file_has(KNEE_DIR, "out", "femur_r");
    /* the same name twice in the file: two seeds of one bone, listed once */
    f = fopen(KNEE_DIR "/seeds2.json", "w");
    assert_non_null(f);
    fprintf(f,
            "{\"units\":\"mm\",\"seeds\":[{\"name\":\"femur_r\",\"p\":[%.4f,%.4f,%.4f]},"
            "{\"name\":\"femur_r\",\"voxel\":[120,110,55]}]}\n",
            xyz[0], xyz[1], xyz[2]);
    fclose(f);
    snprintf(cmd, sizeof cmd,
             "%s mri segment %s --seeds " KNEE_DIR "/seeds2.json --quiet -o " KNEE_DIR "/l2.nii",
             bonecap_bin, knee);
    assert_int_equal(tu_run(cmd, KNEE_DIR), 0);
    char *js = tu_slurp(KNEE_DIR, "l2.json", NULL);
    const char *f1 = strstr(js, "\"name\": \"femur_r\"");
    assert_non_null(f1);
    assert_null(strstr(f1 + 1, "\"name\": \"femur_r\""));
    assert_non_null(strstr(js, "55.0"));
    free(js);
    tu_assert_file_has(KNEE_DIR, "out", "..63  2"); /* the lateral condyle, two seeds */
    tu_remove_tree(KNEE_DIR);
}

int main(int argc, char **argv)
{
    (void)argc;
    static char bin[1024];
    tu_find_binary(bin, sizeof bin, argv[0], "bonecap");
    bonecap_bin = bin;
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_long_bones_noiseless_dice_above_095),
        cmocka_unit_test(test_long_bones_with_noise_dice_above_090),
        cmocka_unit_test(test_threshold_on_long_bone_misses_the_cortex),
        cmocka_unit_test(test_slice_axis_i),
        cmocka_unit_test(test_blob_noiseless_dice_above_095),
        cmocka_unit_test(test_blob_with_noise_dice_above_090),
        cmocka_unit_test(test_several_seeds_make_one_bone),
        cmocka_unit_test(test_errors_name_the_bone_and_leave_the_output),
        cmocka_unit_test(test_dice_counts_overlap),
        cmocka_unit_test(test_progress_reaches_one),
        cmocka_unit_test(test_phantom_twist_0_dice_above_090),
        cmocka_unit_test(test_phantom_twist_90_dice_above_090),
        cmocka_unit_test(test_knee_femur_and_tibia),
        cmocka_unit_test(test_cli_rejects_bad_seeds),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
