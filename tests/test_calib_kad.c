/* test_calib_kad.c - Plug-in Gait's Knee Alignment Device (KAD) and medial
 * malleolus rules in the static calibration (solver/calib.c).
 *
 * The shared recordings hold no static trial with a KAD or medial malleolus
 * marker carrying data (sample04 labels them but never sees them), so the
 * rules are checked on a virtual subject: the generic standing markers with
 * a device built on each knee and a medial malleolus placed with a known
 * tibial torsion. The data test checks that labels without data change
 * nothing. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "clients/cmd.h"
#include "protocol/trial.h"
#include "solver/calib.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"

/* Side of the Motion Lab Systems device: 5.66 in between any two markers. */
#define KAD_SIDE 143.764
#define MAX_PTS 64

static void near_(double got, double want, double tol, const char *what, int line)
{
    if (!(fabs(got - want) <= tol)) {
        fprintf(stderr, "line %d: %s = %.6f, want %.6f (tol %g)\n", line, what, got, want, tol);
        fail();
    }
}
#define assert_near(got, want, tol) near_((got), (want), (tol), #got, __LINE__)

static const double *joint_p(const calib_report *r, const char *name)
{
    for (size_t i = 0; i < r->njoints; i++)
        if (!strcmp(r->joints[i].name, name))
            return r->joints[i].p;
    fail_msg("joint %s not reported", name);
    return NULL;
}

static calib_point *pt(calib_point *pts, size_t n, const char *name)
{
    for (size_t i = 0; i < n; i++)
        if (!strcmp(pts[i].name, name))
            return &pts[i];
    fail_msg("point %s missing", name);
    return NULL;
}

static void add_pt(calib_point *pts, size_t *n, const char *name, const double p[3])
{
    assert_true(*n < MAX_PTS);
    snprintf(pts[*n].name, sizeof pts[*n].name, "%s", name);
    vm_copy(pts[*n].p, p);
    (*n)++;
}

/* Rotates p about the line through o along unit axis by angle (radians). */
static void rotate_about(double out[3], const double p[3], const double o[3], const double axis[3],
                         double angle)
{
    double q[4], d[3], r[3];
    vm_quat_axis_angle(q, axis, angle);
    vm_sub(d, p, o);
    vm_quat_rotate(r, q, d);
    vm_add(out, o, r);
}

typedef struct vsubject {
    calib_point pts[MAX_PTS];
    size_t n;
    calib_input in;
    calib_report ref; /* the plain markers' calibration */
} vsubject;

static void vsubject_init(vsubject *v)
{
    memset(v, 0, sizeof *v);
    calib_input_init(&v->in);
    int n = calib_generic_markers(1750, 14, v->pts, MAX_PTS, v->in.meas);
    assert_true(n > 0);
    v->n = (size_t)n;
    v->in.markers = v->pts;
    v->in.nmarkers = v->n;
    solver_subject *s = NULL;
    assert_int_equal(calib_static(&v->in, &s, &v->ref, NULL), 0);
    solver_subject_free(s);
}

/* Puts a KAD on the knee of side sd: corner at KNE, KAX along the knee
 * flexion axis (KNE - knee centre), KD1 and KD2 on the two other arms,
 * turned by spin about that axis. */
static void add_kad(vsubject *v, int sd, double spin)
{
    const char S = sd ? 'R' : 'L';
    char n[16];
    snprintf(n, sizeof n, "%cKNE", S);
    const double *kne = pt(v->pts, v->n, n)->p;
    const double *kjc = joint_p(&v->ref, sd ? "knee_r" : "knee_l");
    const double *hjc = joint_p(&v->ref, sd ? "hip_r" : "hip_l");
    double e1[3], up[3], e2[3], e3[3], t[3];
    vm_sub(e1, kne, kjc);
    vm_normalize(e1);
    vm_sub(t, hjc, kjc);
    vm_axpy(up, t, -vm_dot(t, e1), e1);
    vm_normalize(up);
    double q[4];
    vm_quat_axis_angle(q, e1, spin);
    vm_quat_rotate(e2, q, up);
    vm_cross(e3, e1, e2);
    double a = KAD_SIDE / sqrt(2.0), p[3];
    vm_axpy(p, kne, a, e1);
    snprintf(n, sizeof n, "%cKAX", S);
    add_pt(v->pts, &v->n, n, p);
    vm_axpy(p, kne, a, e2);
    snprintf(n, sizeof n, "%cKD1", S);
    add_pt(v->pts, &v->n, n, p);
    vm_axpy(p, kne, a, e3);
    snprintf(n, sizeof n, "%cKD2", S);
    add_pt(v->pts, &v->n, n, p);
    v->in.nmarkers = v->n;
}

/* Removes a point by name (moves the last one into its place). */
static void drop(vsubject *v, const char *name)
{
    calib_point *p = pt(v->pts, v->n, name);
    *p = v->pts[--v->n];
    v->in.nmarkers = v->n;
}

static void test_kad_vertex_is_the_corner_of_the_device(void **state)
{
    (void)state;
    /* An arbitrary orthonormal frame and corner. */
    double e1[3] = {0.36, 0.48, 0.8}, e2[3], e3[3], k[3] = {120, -40, 510}, ref[3], got[3];
    double h[3] = {0, 0, 1};
    vm_normalize(e1);
    vm_cross(e2, e1, h);
    vm_normalize(e2);
    vm_cross(e3, e1, e2);
    double a = KAD_SIDE / sqrt(2.0), kax[3], kd1[3], kd2[3];
    vm_axpy(kax, k, a, e1);
    vm_axpy(kd1, k, a, e2);
    vm_axpy(kd2, k, a, e3);
    /* A reference point on the corner's side, and one beyond the markers. */
    vm_axpy(ref, k, -60, e1);
    assert_int_equal(calib_kad_vertex(kax, kd1, kd2, ref, got), 0);
    assert_near(vm_dist(got, k), 0, 1e-9);
    assert_int_equal(calib_kad_vertex(kd2, kax, kd1, ref, got), 0); /* any marker order */
    assert_near(vm_dist(got, k), 0, 1e-9);
    double far[3], mirror[3],
        n[3] = {e1[0] + e2[0] + e3[0], e1[1] + e2[1] + e3[1], e1[2] + e2[2] + e3[2]};
    vm_normalize(n);
    vm_axpy(far, k, 400, n);
    assert_int_equal(calib_kad_vertex(kax, kd1, kd2, far, got), 0);
    vm_axpy(mirror, k, 2 * KAD_SIDE / sqrt(6.0), n);
    assert_near(vm_dist(got, mirror), 0, 1e-9);
    /* Collinear markers have no corner; the output is untouched. */
    double line2[3] = {kax[0] + 10, kax[1], kax[2]}, line3[3] = {kax[0] + 20, kax[1], kax[2]};
    double keep[3] = {7, 8, 9};
    assert_int_equal(calib_kad_vertex(kax, line2, line3, ref, keep), SOLVER_ESINGULAR);
    assert_near(keep[0] + keep[1] + keep[2], 24, 0);
}

static void test_axis_angle_is_signed_about_the_axis(void **state)
{
    (void)state;
    double z[3] = {0, 0, 2}, x[3] = {1, 0, 5}, y[3] = {0, 3, -1};
    assert_near(calib_axis_angle(z, x, y), 90, 1e-12);
    assert_near(calib_axis_angle(z, y, x), -90, 1e-12);
    assert_true(isnan(calib_axis_angle(z, z, x)));
}

/* The KAD defines the knee flexion axis: a thigh wand turned about the
 * thigh no longer moves the knee centre, the turn is reported as the thigh
 * rotation offset, and the KAD corner stands in for the KNE marker. */
static void test_kad_fixes_the_knee_axis_whatever_the_thigh_wand(void **state)
{
    (void)state;
    static vsubject v;
    vsubject_init(&v);
    const double turn = 20.0 * 3.14159265358979323846 / 180.0;
    double kne_ref[2][3];
    for (int sd = 0; sd < 2; sd++) {
        char n[16];
        snprintf(n, sizeof n, "%cKNE", sd ? 'R' : 'L');
        vm_copy(kne_ref[sd], pt(v.pts, v.n, n)->p);
        add_kad(&v, sd, 0.7 + sd);
        /* Turn the wand externally about the hip-KNE line. */
        double ax[3];
        const double *hjc = joint_p(&v.ref, sd ? "hip_r" : "hip_l");
        vm_sub(ax, hjc, kne_ref[sd]);
        vm_normalize(ax);
        snprintf(n, sizeof n, "%cTHI", sd ? 'R' : 'L');
        calib_point *thi = pt(v.pts, v.n, n);
        rotate_about(thi->p, thi->p, kne_ref[sd], ax, sd ? -turn : turn);
    }
    drop(&v, "LKNE");
    drop(&v, "RKNE");

    solver_subject *s = NULL;
    calib_report r;
    assert_int_equal(calib_static(&v.in, &s, &r, NULL), 0);
    for (int sd = 0; sd < 2; sd++) {
        const char *knee = sd ? "knee_r" : "knee_l", *ankle = sd ? "ankle_r" : "ankle_l";
        assert_true(r.kad[sd]);
        assert_false(r.mal[sd]);
        assert_near(vm_dist(joint_p(&r, knee), joint_p(&v.ref, knee)), 0, 1e-6);
        /* No medial malleolus: the ankle follows the KAD axis (zero
         * torsion), which the generic model's shank wand also gives. */
        assert_near(vm_dist(joint_p(&r, ankle), joint_p(&v.ref, ankle)), 0, 1e-6);
        assert_near(r.thigh_rotation[sd], -20.0, 1e-6);
        assert_near(r.tibial_torsion[sd], 0.0, 1e-6);
        /* The subject's KNE sits at the device's corner. */
        int mi = solver_subject_marker_find(s, sd ? "RKNE" : "LKNE");
        assert_true(mi >= 0);
        const solver_marker *m = &s->markers[mi];
        const solver_bone *b = &s->bones[m->bone];
        double R[9], w[3];
        vm_quat_to_mat(R, b->rest_q);
        vm_mat_mulv(w, R, m->pos);
        vm_add(w, w, b->rest_p);
        assert_near(vm_dist(w, kne_ref[sd]), 0, 1e-6);
    }
    solver_subject_free(s);

    /* Without the device the turned wand moves the knee centre. */
    static vsubject plain;
    plain = v;
    plain.in.markers = plain.pts;
    for (const char *const *n =
             (const char *const[]){"LKAX", "LKD1", "LKD2", "RKAX", "RKD1", "RKD2", NULL};
         *n; n++)
        drop(&plain, *n);
    add_pt(plain.pts, &plain.n, "LKNE", kne_ref[0]);
    add_pt(plain.pts, &plain.n, "RKNE", kne_ref[1]);
    plain.in.nmarkers = plain.n;
    assert_int_equal(calib_static(&plain.in, &s, &r, NULL), 0);
    assert_false(r.kad[0]);
    assert_true(isnan(r.thigh_rotation[0]));
    assert_true(vm_dist(joint_p(&r, "knee_l"), joint_p(&v.ref, "knee_l")) > 15);
    solver_subject_free(s);
}

/* The medial malleolus gives the ankle width and the ankle axis: the ankle
 * centre lies in the plane of the knee centre and both malleoli, at the
 * chord distance from ANK with the right angle, and the angle between the
 * knee and ankle axes is the tibial torsion. */
static void test_medial_malleolus_measures_width_and_tibial_torsion(void **state)
{
    (void)state;
    static vsubject v;
    vsubject_init(&v);
    const double torsion = 18.0 * 3.14159265358979323846 / 180.0, width = 66.0;
    for (int sd = 0; sd < 2; sd++) {
        add_kad(&v, sd, 0.3);
        const char *ankle = sd ? "ankle_r" : "ankle_l", *knee = sd ? "knee_r" : "knee_l";
        const double *ank = pt(v.pts, v.n, sd ? "RANK" : "LANK")->p;
        double med[3], up[3], mal[3];
        vm_sub(med, joint_p(&v.ref, ankle), ank);
        vm_normalize(med);
        vm_sub(up, joint_p(&v.ref, knee), joint_p(&v.ref, ankle));
        vm_normalize(up);
        /* External torsion turns the lateral malleolus back: about up by
         * +torsion on the left, -torsion on the right. */
        double tip[3];
        vm_axpy(tip, ank, width + 14.0, med);
        rotate_about(mal, tip, ank, up, sd ? -torsion : torsion);
        add_pt(v.pts, &v.n, sd ? "RMAL" : "LMAL", mal);
    }
    v.in.nmarkers = v.n;
    v.in.meas[CALIB_L_ANKLE_WIDTH].value = NAN;
    v.in.meas[CALIB_R_ANKLE_WIDTH].value = NAN;

    solver_subject *s = NULL;
    calib_report r;
    assert_int_equal(calib_static(&v.in, &s, &r, NULL), 0);
    for (int sd = 0; sd < 2; sd++) {
        const calib_meas *w = &r.meas[sd ? CALIB_R_ANKLE_WIDTH : CALIB_L_ANKLE_WIDTH];
        assert_near(w->value, width, 1e-9);
        assert_non_null(strstr(w->source, sd ? "RANK-RMAL" : "LANK-LMAL"));
        assert_true(r.mal[sd]);
        const double *ajc = joint_p(&r, sd ? "ankle_r" : "ankle_l");
        const double *kjc = joint_p(&r, sd ? "knee_r" : "knee_l");
        const double *ank = pt(v.pts, v.n, sd ? "RANK" : "LANK")->p;
        const double *mal = pt(v.pts, v.n, sd ? "RMAL" : "LMAL")->p;
        double a[3], b[3], c[3], nrm[3];
        vm_sub(a, kjc, ajc);
        vm_sub(b, ank, ajc);
        assert_near(vm_norm(b), width / 2 + 7.0, 1e-9);
        assert_near(vm_dot(a, b) / (vm_norm(a) * vm_norm(b)), 0, 1e-9);
        vm_sub(a, kjc, ank);
        vm_sub(b, mal, ank);
        vm_cross(nrm, a, b);
        vm_normalize(nrm);
        vm_sub(c, ajc, ank);
        assert_near(vm_dot(c, nrm), 0, 1e-9);
        /* On MAL's side of the knee-ANK line. */
        assert_true(vm_dot(c, b) > 0);
        /* Measured about the tibia's own axis, the torsion is the one built
         * in to a fraction of a degree. */
        assert_near(r.tibial_torsion[sd], 18.0, 0.5);
        fprintf(stderr, "  %s tibial torsion built 18.0, measured %.3f deg\n",
                sd ? "right" : "left", r.tibial_torsion[sd]);
    }
    solver_subject_free(s);
}

/* Mean position of one subject's markers in one frame, as calib_point. */
static size_t frame_points(const proto_trial *t, const char *subject, long frame, calib_point *pts,
                           size_t cap, calib_point *outs, size_t *nouts)
{
    size_t f = (size_t)(frame - t->first_frame), n = 0;
    *nouts = 0;
    for (size_t i = 0; i < t->npoints; i++) {
        if (strcmp(t->subjects[i], subject))
            continue;
        calib_point *p = NULL;
        if (t->kinds[i] == PROTO_POINT_MARKER && n < cap)
            p = &pts[n++];
        else if (t->kinds[i] == PROTO_POINT_MODELED && *nouts < cap)
            p = &outs[(*nouts)++];
        if (!p)
            continue;
        const float *x = proto_trial_xyz(t, f, i);
        snprintf(p->name, sizeof p->name, "%s", t->names[i]);
        for (int k = 0; k < 3; k++)
            p->p[k] = x[k];
    }
    return n;
}

/* sample04 labels KAX KD1 KD2 and MAL but never sees them: the plain rules
 * apply, unchanged by the labels. */
static void test_sample04_kad_labels_without_data_change_nothing(void **state)
{
    (void)state;
    TD_REQUIRE();
    char path[512];
    proto_trial *t = NULL;
    assert_int_equal(
        cli_load_trial(td_path(path, sizeof path, "c3d/c3d.org/sample04/sub_labels.c3d"), 0, &t),
        0);
    static calib_point pts[128], outs[128], kept[128];
    size_t nouts, n = frame_points(t, "Matt", 101, pts, 128, outs, &nouts), nk = 0;
    for (size_t i = 0; i < n; i++) {
        const char *m = pts[i].name;
        if (strstr(m, "KAX") || strstr(m, "KD1") || strstr(m, "KD2") || strstr(m, "MAL"))
            assert_false(vm_isfinite3(pts[i].p));
        else
            kept[nk++] = pts[i];
    }
    assert_int_equal(n - nk, 8);
    calib_input in;
    calib_input_init(&in);
    in.markers = pts;
    in.nmarkers = n;
    solver_subject *s = NULL;
    calib_report r, r2;
    assert_int_equal(calib_static(&in, &s, &r, NULL), 0);
    solver_subject_free(s);
    in.markers = kept;
    in.nmarkers = nk;
    assert_int_equal(calib_static(&in, &s, &r2, NULL), 0);
    solver_subject_free(s);
    fprintf(stderr, "  sample04 frame 101 static - Vicon (mm):");
    for (int sd = 0; sd < 2; sd++) {
        assert_false(r.kad[sd]);
        assert_false(r.mal[sd]);
    }
    for (size_t j = 0; j < r.njoints; j++) {
        assert_near(vm_dist(r.joints[j].p, r2.joints[j].p), 0, 0);
        for (size_t k = 0; r.joints[j].vicon[0] && k < nouts; k++)
            if (!strcmp(outs[k].name, r.joints[j].vicon))
                fprintf(stderr, " %s %.2f", outs[k].name, vm_dist(outs[k].p, r.joints[j].p));
    }
    fprintf(stderr, "\n");
    proto_trial_free(t);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_kad_vertex_is_the_corner_of_the_device),
        cmocka_unit_test(test_axis_angle_is_signed_about_the_axis),
        cmocka_unit_test(test_kad_fixes_the_knee_axis_whatever_the_thigh_wand),
        cmocka_unit_test(test_medial_malleolus_measures_width_and_tibial_torsion),
        cmocka_unit_test(test_sample04_kad_labels_without_data_change_nothing),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
