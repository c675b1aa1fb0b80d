/* test_phantom.c - the synthetic arm MRI (solver/phantom.h) and capsule
 * detection (solver/capsule.h): phantom geometry (labels, bones inside the
 * body, capsules on the skin, seeds inside their bones, theta against pose,
 * determinism), capsule centres within 1 mm of the truth with noise and bias
 * at poses 0 and 90 with no false positives, skin snapping, and bad input. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "solver/capsule.h"
#include "solver/phantom.h"
#include "solver/vecmath.h"

static void assert_double_near(double got, double want, double tol, const char *what)
{
    if (!(fabs(got - want) <= tol)) {
        print_error("%s: got %.9g, want %.9g (tolerance %.3g)\n", what, got, want, tol);
        fail();
    }
}

typedef struct fixture {
    solver_volume *img[3];
    solver_phantom_truth truth[3];
} fixture;

static const double poses[3] = {0, 90, 180};

static int setup(void **state)
{
    fixture *f = calloc(1, sizeof *f);
    if (!f)
        return -1;
    for (int p = 0; p < 3; p++) {
        solver_phantom_opts o;
        solver_phantom_opts_init(&o);
        o.pose_deg = poses[p];
        o.seed = 7 + (unsigned)p;
        if (solver_phantom_forearm(&o, &f->img[p], &f->truth[p], NULL) != SOLVER_OK)
            return -1;
    }
    *state = f;
    return 0;
}

static int teardown(void **state)
{
    fixture *f = *state;
    for (int p = 0; p < 3; p++) {
        solver_volume_free(f->img[p]);
        solver_phantom_truth_fini(&f->truth[p]);
    }
    free(f);
    return 0;
}

static int label_at(const solver_volume *lab, const double w[3])
{
    double ijk[3];
    assert_int_equal(solver_volume_to_voxel(lab, w, ijk), 0);
    long i = lround(ijk[0]), j = lround(ijk[1]), k = lround(ijk[2]);
    assert_true(i >= 0 && j >= 0 && k >= 0);
    assert_true(i < (long)lab->nx && j < (long)lab->ny && k < (long)lab->nz);
    return (int)lab->data[solver_volume_index(lab, (size_t)i, (size_t)j, (size_t)k)];
}

static void test_phantom_labels_are_anatomical_volumes(void **state)
{
    fixture *f = *state;
    for (int p = 0; p < 3; p++) {
        const solver_volume *lab = f->truth[p].labels;
        assert_int_equal(lab->nx, 160);
        assert_int_equal(lab->ny, 160);
        assert_int_equal(lab->nz, 256);
        assert_double_near(lab->spacing[2], 2, 1e-12, "slice spacing");
        size_t cnt[5] = {0};
        for (size_t i = 0; i < lab->nx * lab->ny * lab->nz; i++) {
            int l = (int)lab->data[i];
            assert_true(l >= 0 && l <= 4);
            cnt[l]++;
        }
        double vox = 2.0; /* mm^3 */
        /* cm^3: humerus 120-220, ulna 25-60, radius 30-70, arm 1500-3000 */
        assert_in_range((unsigned long)(cnt[1] * vox / 1000), 120, 220);
        assert_in_range((unsigned long)(cnt[2] * vox / 1000), 25, 60);
        assert_in_range((unsigned long)(cnt[3] * vox / 1000), 30, 70);
        assert_in_range((unsigned long)(cnt[4] * vox / 1000), 1500, 3000);
        /* the forearm bones are rigid: their volume stays within 3 % */
        if (p > 0) {
            size_t c0[5] = {0};
            const solver_volume *l0 = f->truth[0].labels;
            for (size_t i = 0; i < l0->nx * l0->ny * l0->nz; i++)
                c0[(int)l0->data[i]]++;
            for (int b = 1; b <= 3; b++)
                assert_true(fabs((double)cnt[b] - (double)c0[b]) < 0.03 * (double)c0[b]);
        }
    }
}

static void test_phantom_bones_are_inside_the_body(void **state)
{
    fixture *f = *state;
    for (int p = 0; p < 3; p++) {
        const solver_volume *lab = f->truth[p].labels;
        size_t nx = lab->nx, ny = lab->ny, nz = lab->nz, touching = 0, bone = 0;
        for (size_t k = 1; k + 1 < nz; k++)
            for (size_t j = 1; j + 1 < ny; j++)
                for (size_t i = 1; i + 1 < nx; i++) {
                    size_t x = solver_volume_index(lab, i, j, k);
                    int l = (int)lab->data[x];
                    if (l < 1 || l > 3)
                        continue;
                    bone++;
                    size_t nb[6] = {x - 1, x + 1, x - nx, x + nx, x - nx * ny, x + nx * ny};
                    for (int e = 0; e < 6; e++)
                        if (lab->data[nb[e]] == 0)
                            touching++;
                }
        assert_true(bone > 50000);
        assert_int_equal(touching, 0);
        /* seeds sit in their own bone */
        for (size_t b = 0; b < f->truth[p].nbones; b++)
            assert_int_equal(label_at(lab, f->truth[p].bones[b].seed), f->truth[p].bones[b].label);
    }
}

/* Distance from c to the nearest body voxel (label != 0) within 20 mm. */
static double dist_to_body(const solver_volume *lab, const double c[3])
{
    double best = 1e9;
    double ijk[3];
    assert_int_equal(solver_volume_to_voxel(lab, c, ijk), 0);
    for (long k = lround(ijk[2]) - 10; k <= lround(ijk[2]) + 10; k++)
        for (long j = lround(ijk[1]) - 20; j <= lround(ijk[1]) + 20; j++)
            for (long i = lround(ijk[0]) - 20; i <= lround(ijk[0]) + 20; i++) {
                if (i < 0 || j < 0 || k < 0 || i >= (long)lab->nx || j >= (long)lab->ny ||
                    k >= (long)lab->nz)
                    continue;
                if (lab->data[solver_volume_index(lab, (size_t)i, (size_t)j, (size_t)k)] == 0)
                    continue;
                double v[3] = {(double)i, (double)j, (double)k}, w[3];
                solver_volume_to_world(lab, v, w);
                double d = vm_dist(w, c);
                if (d < best)
                    best = d;
            }
    return best;
}

static void test_phantom_capsules_sit_on_the_skin(void **state)
{
    fixture *f = *state;
    for (int p = 0; p < 3; p++) {
        const solver_phantom_truth *t = &f->truth[p];
        assert_int_equal(t->nmarkers, 7);
        for (size_t m = 0; m < t->nmarkers; m++) {
            /* the centre is outside the body, the capsule's own voxels bright */
            assert_int_equal(label_at(t->labels, t->markers[m]), 0);
            double d = dist_to_body(t->labels, t->markers[m]);
            if (!(d > 3.0 && d < 5.6)) {
                print_error("pose %g %s: %.2f mm from the body\n", poses[p], t->marker_names[m], d);
                fail();
            }
        }
        /* humerus markers do not move with the twist; the wrist ones do */
        for (size_t m = 0; m < 4; m++)
            assert_double_near(vm_dist(t->markers[m], f->truth[0].markers[m]), 0, 1e-9,
                               t->marker_names[m]);
        if (p > 0)
            assert_true(vm_dist(t->markers[5], f->truth[0].markers[5]) > 30);
    }
}

static void test_phantom_twist_truth_follows_pose(void **state)
{
    fixture *f = *state;
    double prev = -1e9;
    printf("pose theta phi_ulna phi_radius\n");
    for (int p = 0; p < 3; p++) {
        const solver_phantom_truth *t = &f->truth[p];
        printf("%4.0f %6.2f %6.2f %7.2f\n", poses[p], t->theta_deg, t->phi_deg[1], t->phi_deg[2]);
        assert_double_near(t->phi_deg[0], 0, 1e-9, "humerus phi");
        assert_double_near(t->phi_deg[2], poses[p], 1e-6, "radius phi");
        assert_true(fabs(t->phi_deg[1]) <= 8);
        /* RWRB rides the ulna ~16 mm off the pronation axis and RWRA ~55 mm:
         * theta lags the pose by up to a quarter (see docs/mri.md) */
        assert_true(fabs(t->theta_deg - poses[p]) <= 0.25 * poses[p] + 0.5);
        assert_true(t->theta_deg > prev + 30);
        prev = t->theta_deg;
        /* the radius' distal centre circles the axis, its origin stays */
        assert_double_near(vm_dist(t->bones[2].p, f->truth[0].bones[2].p), 0, 1e-9, "radial head");
    }
}

/* The world is NIfTI's RAS (x right, y anterior, z up): at pose 0 every
 * bone's local x (anterior) is world +y, y (proximal) about +z, z (right)
 * about +x; the radius is lateral (right) of the ulna, the lateral
 * epicondyle's capsule right of the medial one. The ulna has an olecranon:
 * ulna voxels behind the humerus up to 15-20 mm above the elbow centre. */
static void test_phantom_world_is_ras_with_an_olecranon(void **state)
{
    fixture *f = *state;
    const solver_phantom_truth *t = &f->truth[0];
    for (size_t b = 0; b < t->nbones; b++) {
        double R[9], c[3];
        vm_quat_to_mat(R, t->bones[b].q);
        vm_mat_col(c, R, 0);
        assert_true(c[1] > 0.999);
        vm_mat_col(c, R, 1);
        assert_true(c[2] > 0.99);
        vm_mat_col(c, R, 2);
        assert_true(c[0] > 0.99);
    }
    assert_true(t->bones[2].seed[0] > t->bones[1].seed[0] + 10); /* radius lateral */
    assert_true(t->markers[2][0] > t->markers[3][0] + 50);       /* RELB right of RELM */
    /* the volume's grid is axis-aligned RAS */
    const solver_volume *lab = t->labels;
    assert_true(lab->vox2world[0] > 0 && lab->vox2world[5] > 0 && lab->vox2world[10] > 0);
    const double *el = t->bones[1].p; /* humero-ulnar joint centre */
    assert_double_near(vm_dist(el, t->bones[0].distal), 0, 1e-9, "one elbow centre");
    double top = -1e9, ymin = 1e9;
    for (size_t k = 0; k < lab->nz; k++)
        for (size_t j = 0; j < lab->ny; j++)
            for (size_t i = 0; i < lab->nx; i++) {
                if (lab->data[solver_volume_index(lab, i, j, k)] != 2)
                    continue;
                double v[3] = {(double)i, (double)j, (double)k}, w[3];
                solver_volume_to_world(lab, v, w);
                if (w[2] > top) {
                    top = w[2];
                    ymin = w[1];
                }
            }
    print_message("olecranon tip %.1f mm above the elbow centre, %.1f mm behind it\n", top - el[2],
                  el[1] - ymin);
    assert_in_range((unsigned long)lround(top - el[2]), 15, 21);
    assert_true(el[1] - ymin > 12); /* posterior */
}

static void test_phantom_is_deterministic_and_checks_options(void **state)
{
    (void)state;
    solver_phantom_opts o;
    solver_phantom_opts_init(&o);
    o.voxel_mm[0] = o.voxel_mm[1] = 2;
    o.voxel_mm[2] = 4;
    o.pose_deg = 45;
    solver_volume *a, *b, *c;
    solver_phantom_truth ta, tb, tc;
    assert_int_equal(solver_phantom_forearm(&o, &a, &ta, NULL), SOLVER_OK);
    assert_int_equal(solver_phantom_forearm(&o, &b, &tb, NULL), SOLVER_OK);
    o.seed = 99;
    assert_int_equal(solver_phantom_forearm(&o, &c, &tc, NULL), SOLVER_OK);
    size_t n = a->nx * a->ny * a->nz;
    assert_int_equal(a->nx, 80);
    assert_int_equal(a->nz, 128);
    assert_memory_equal(a->data, b->data, n * sizeof(float));
    assert_memory_equal(ta.labels->data, tb.labels->data, n * sizeof(float));
    assert_memory_equal(ta.labels->data, tc.labels->data, n * sizeof(float));
    assert_true(memcmp(a->data, c->data, n * sizeof(float)) != 0);
    solver_volume_free(a);
    solver_volume_free(b);
    solver_volume_free(c);
    solver_phantom_truth_fini(&ta);
    solver_phantom_truth_fini(&tb);
    solver_phantom_truth_fini(&tc);
    solver_phantom_truth_fini(NULL);

    solver_error err;
    solver_volume *v = (solver_volume *)&err; /* must stay untouched */
    solver_phantom_truth t;
    memset(&t, 0, sizeof t);
    solver_phantom_opts_init(&o);
    o.voxel_mm[1] = 0;
    assert_int_equal(solver_phantom_forearm(&o, &v, &t, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "voxel_mm"));
    assert_ptr_equal(v, (solver_volume *)&err);
    solver_phantom_opts_init(&o);
    o.noise = NAN;
    assert_int_equal(solver_phantom_forearm(&o, &v, &t, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "noise"));
    assert_null(t.labels);
}

static void detect_at(fixture *f, int p)
{
    const solver_phantom_truth *t = &f->truth[p];
    solver_capsule caps[32];
    solver_error err;
    int n = solver_capsules_detect(f->img[p], NULL, caps, 32, &err);
    if (n < 0)
        fail_msg("detect: %s", err.msg);
    double worst = 0;
    const char *worst_name = "";
    int used[32] = {0};
    for (size_t m = 0; m < t->nmarkers; m++) {
        int best = -1;
        double bd = 1e9;
        for (int c = 0; c < n; c++) {
            double d = vm_dist(caps[c].c, t->markers[m]);
            if (d < bd) {
                bd = d;
                best = c;
            }
        }
        if (best < 0 || bd > 1.0) {
            print_error("pose %g: %s not found within 1 mm (nearest %.2f mm)\n", poses[p],
                        t->marker_names[m], bd);
            fail();
        }
        assert_int_equal(used[best], 0);
        used[best] = 1;
        assert_true(fabs(caps[best].diameter_mm - 8) < 1.0);
        if (bd > worst) {
            worst = bd;
            worst_name = t->marker_names[m];
        }
    }
    printf("pose %3.0f: %d capsules for %zu markers, worst centre error %.3f mm (%s)\n", poses[p],
           n, t->nmarkers, worst, worst_name);
    assert_int_equal(n, (int)t->nmarkers); /* no false positives */
    for (int c = 1; c < n; c++)
        assert_true(caps[c].c[2] >= caps[c - 1].c[2]);
}

static void test_capsules_found_within_1mm_at_pose_0(void **state) { detect_at(*state, 0); }
static void test_capsules_found_within_1mm_at_pose_90(void **state) { detect_at(*state, 1); }

static void test_capsule_detection_does_not_depend_on_intensity_scale(void **state)
{
    fixture *f = *state;
    solver_volume *v = f->img[1];
    size_t n = v->nx * v->ny * v->nz;
    solver_volume *s = solver_volume_like(v);
    assert_non_null(s);
    for (size_t i = 0; i < n; i++)
        s->data[i] = 1234.0f * v->data[i] + 50.0f;
    solver_capsule caps[32];
    int k = solver_capsules_detect(s, NULL, caps, 32, NULL);
    assert_int_equal(k, (int)f->truth[1].nmarkers);
    /* cap smaller than the count: the count, cap written */
    assert_int_equal(solver_capsules_detect(s, NULL, caps, 2, NULL), k);
    solver_volume_free(s);
}

static void test_capsule_detection_survives_empty_and_tiny_volumes(void **state)
{
    (void)state;
    solver_capsule caps[4];
    solver_volume *e = solver_volume_new(30, 30, 20);
    assert_non_null(e);
    assert_int_equal(solver_capsules_detect(e, NULL, caps, 4, NULL), 0);
    for (size_t i = 0; i < 30 * 30 * 20; i++)
        e->data[i] = (float)(i % 7) * (i % 3 == 0 ? NAN : 1.0f);
    assert_true(solver_capsules_detect(e, NULL, caps, 4, NULL) >= 0);
    solver_volume_free(e);
    solver_volume *t = solver_volume_new(1, 1, 1);
    assert_non_null(t);
    t->data[0] = 5;
    assert_int_equal(solver_capsules_detect(t, NULL, caps, 4, NULL), 0);
    solver_error err;
    assert_int_equal(solver_capsules_detect(NULL, NULL, caps, 4, &err), SOLVER_EINVAL);
    solver_capsule_opts o;
    solver_capsule_opts_init(&o);
    o.diameter_mm = -1;
    assert_int_equal(solver_capsules_detect(t, &o, caps, 4, &err), SOLVER_EINVAL);
    assert_non_null(strstr(err.msg, "bad options"));
    double p[3] = {0, 0, 0};
    assert_int_equal(solver_snap_to_skin(t, NULL, p), SOLVER_EMISSING);
    solver_volume_free(t);
}

static void test_snap_to_skin_lands_on_the_body_surface(void **state)
{
    fixture *f = *state;
    const solver_phantom_truth *t = &f->truth[0];
    for (size_t m = 0; m < t->nmarkers; m++) {
        double p[3];
        vm_copy(p, t->markers[m]);
        assert_int_equal(solver_snap_to_skin(f->img[0], t->labels, p), SOLVER_OK);
        /* centre = surface + radius + 0.5 mm tape */
        double d = vm_dist(p, t->markers[m]);
        if (!(d > 3.5 && d < 5.6)) {
            print_error("%s: snapped %.2f mm away\n", t->marker_names[m], d);
            fail();
        }
    }
    /* from the image alone (threshold, holes filled) a deep point reaches the
     * same skin as from the labels; the humerus seed is far from capsules */
    double p1[3], p2[3];
    vm_copy(p1, t->bones[0].seed);
    vm_copy(p2, t->bones[0].seed);
    assert_int_equal(solver_snap_to_skin(f->img[0], t->labels, p1), SOLVER_OK);
    assert_int_equal(solver_snap_to_skin(f->img[0], NULL, p2), SOLVER_OK);
    double depth = vm_dist(p1, t->bones[0].seed);
    assert_true(depth > 30 && depth < 50);
    if (!(vm_dist(p1, p2) < 2.0)) {
        print_error("image snap %.2f mm from the label snap\n", vm_dist(p1, p2));
        fail();
    }
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_phantom_labels_are_anatomical_volumes),
        cmocka_unit_test(test_phantom_bones_are_inside_the_body),
        cmocka_unit_test(test_phantom_capsules_sit_on_the_skin),
        cmocka_unit_test(test_phantom_twist_truth_follows_pose),
        cmocka_unit_test(test_phantom_world_is_ras_with_an_olecranon),
        cmocka_unit_test(test_phantom_is_deterministic_and_checks_options),
        cmocka_unit_test(test_capsules_found_within_1mm_at_pose_0),
        cmocka_unit_test(test_capsules_found_within_1mm_at_pose_90),
        cmocka_unit_test(test_capsule_detection_does_not_depend_on_intensity_scale),
        cmocka_unit_test(test_capsule_detection_survives_empty_and_tiny_volumes),
        cmocka_unit_test(test_snap_to_skin_lands_on_the_body_surface),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
