/* test_calib.c - static calibration: the Plug-in Gait rules on hand-computed
 * geometry, then on every shared Plug-in Gait recording against the joint
 * centres Vicon stored (static, and solved frame by frame on the dynamic
 * trials), the variants (lower body, SACR, extra markers, Vicon outputs), the
 * command line and the shipped generic model. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>
#include <unistd.h>

#include "clients/cmd.h"
#include "clients/static_input.h"
#include "clients/vsk.h"
#include "protocol/trial.h"
#include "solver/calib.h"
#include "solver/solve.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"

#define GENERIC_MODEL "configs/models/pig_fullbody.json"

static void assert_near_(double got, double want, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(got - want) <= tol)) {
        print_error("%s:%d: %s: got %.9g, want %.9g (tolerance %.3g)\n", file, line, what, got,
                    want, tol);
        _fail(file, line);
    }
}
#define assert_near(got, want, tol) assert_near_((got), (want), (tol), #got, __FILE__, __LINE__)

static void assert_at_most_(double got, double limit, const char *what, const char *file, int line)
{
    if (!(got <= limit)) {
        print_error("%s:%d: %s: %.3f mm exceeds %.3f mm\n", file, line, what, got, limit);
        _fail(file, line);
    }
}

/* ------------------------------------------------------------ rules --- */

static void test_chord_rule_puts_the_joint_at_the_right_angle(void **state)
{
    (void)state;
    /* Knee at the origin, hip 400 mm above, knee marker 60 mm lateral (+y),
     * thigh wand lateral of the hip-marker line: the rule must give back the
     * origin (|j - c| = 60, (b - j) . (c - j) = 0, in the plane x = 0). */
    const double b[3] = {0, 0, 400}, c[3] = {0, 60, 0}, a[3] = {0, 100, 200};
    double j[3];
    assert_int_equal(calib_chord(a, b, c, 60.0, NULL, j), 0);
    assert_near(j[0], 0.0, 1e-9);
    assert_near(j[1], 0.0, 1e-9);
    assert_near(j[2], 0.0, 1e-9);
    /* toward = medial (-y) picks the same solution ... */
    const double medial[3] = {0, -1, 0}, lateral[3] = {0, 1, 0};
    assert_int_equal(calib_chord(a, b, c, 60.0, medial, j), 0);
    assert_near(vm_norm(j), 0.0, 1e-9);
    /* ... and toward = lateral the mirror image about the line b-c:
     * j' = c + 2((j - c).u)u - (j - c), u = (b - c)/|b - c| = (0, -60, 400)/404.4750;
     * (j - c).u = 3600/404.4750 = 8.90042, so j' = (0, 117.35942, 17.60391). */
    assert_int_equal(calib_chord(a, b, c, 60.0, lateral, j), 0);
    assert_near(j[0], 0.0, 1e-9);
    assert_near(j[1], 120.0 - 2 * 3600.0 * 60.0 / 163600.0, 1e-9);
    assert_near(j[2], 2 * 3600.0 * 400.0 / 163600.0, 1e-9);
    assert_near(j[1], 117.35942, 1e-5);
    assert_near(j[2], 17.60391, 1e-5);
    /* The wand on the other side of the line flips the default choice. */
    const double a2[3] = {0, -100, 200};
    assert_int_equal(calib_chord(a2, b, c, 60.0, NULL, j), 0);
    assert_near(j[1], 117.35942, 1e-5);

    /* Degenerate: delta reaching the top, collinear points. */
    assert_int_equal(calib_chord(a, b, c, 500.0, NULL, j), SOLVER_ESINGULAR);
    assert_int_equal(calib_chord(a, b, c, 0.0, NULL, j), SOLVER_ESINGULAR);
    const double on_line[3] = {0, 30, 200};
    assert_int_equal(calib_chord(on_line, b, c, 60.0, NULL, j), SOLVER_ESINGULAR);
}

static void test_hip_regression_matches_hand_computation(void **state)
{
    (void)state;
    /* Mean leg 940 mm, ASIS-trochanter 72.512 mm (= 0.1288 * 940 - 48.56),
     * inter-ASIS 215.909 mm, 7 mm radius. By hand (theta 0.500000178813934,
     * beta 0.314000427722931): C = 0.115 * 940 - 15.3 = 92.8;
     * cos(theta) = 0.8775825, sin(theta) = 0.4794257, cos(beta) = 0.9511056,
     * sin(beta) = 0.3088659;
     * x = 92.8 * 0.8775825 * 0.3088659 - 79.512 * 0.9511056 = -50.4704
     * y = 215.909 / 2 - 92.8 * 0.4794257 = 63.4638 (left, +)
     * z = -92.8 * 0.8775825 * 0.9511056 - 79.512 * 0.3088659 = -102.0163 */
    assert_near(calib_asis_troc_estimate(940.0), 72.512, 1e-9);
    double h[3];
    calib_hip_regression(940.0, 72.512, 215.909, 7.0, +1, h);
    assert_near(h[0], -50.4704, 1e-3);
    assert_near(h[1], 63.4638, 1e-3);
    assert_near(h[2], -102.0163, 1e-3);
    double r[3];
    calib_hip_regression(940.0, 72.512, 215.909, 7.0, -1, r);
    assert_near(r[0], h[0], 1e-12);
    assert_near(r[1], -h[1], 1e-12);
    assert_near(r[2], h[2], 1e-12);
}

static void test_measurement_names_accept_vsk_and_c3d_spellings(void **state)
{
    (void)state;
    assert_int_equal(calib_meas_find("LeftKneeWidth"), CALIB_L_KNEE_WIDTH);
    assert_int_equal(calib_meas_find("LKneeWidth"), CALIB_L_KNEE_WIDTH);
    assert_int_equal(calib_meas_find("LKNEEWIDTH"), CALIB_L_KNEE_WIDTH);
    assert_int_equal(calib_meas_find("rkneewidth"), CALIB_R_KNEE_WIDTH);
    assert_int_equal(calib_meas_find("InterAsisDistance"), CALIB_INTER_ASIS);
    assert_int_equal(calib_meas_find("INTERASISDISTANCE"), CALIB_INTER_ASIS);
    assert_int_equal(calib_meas_find("LASISTROCANTERDISTANCE"), CALIB_L_ASIS_TROC);
    assert_int_equal(calib_meas_find("RightHandThickness"), CALIB_R_HAND_THICKNESS);
    assert_int_equal(calib_meas_find("Bodymass"), CALIB_BODYMASS);
    assert_int_equal(calib_meas_find("KneeWidth"), -1);
    assert_int_equal(calib_meas_find("LLegLengthX"), -1);
    assert_string_equal(calib_meas_name(CALIB_R_ELBOW_WIDTH), "RightElbowWidth");
}

/* -------------------------------------------------------------- vsk --- */

static void test_vsk_reads_parameters_with_and_without_values(void **state)
{
    (void)state;
    const char *xml = "<?xml version=\"1.0\"?>\n<KinematicModel MODEL=\"PlugInGait\">\n"
                      "<Parameters>\n"
                      "  <StaticParameter NAME=\"LeftKneeWidth\" VALUE=\"105\" PRIOR=\"120\"/>\n"
                      "  <StaticParameter NAME=\"LeftAsisTrocanterDistance\" PRIOR=\"0\"/>\n"
                      "  <Parameter NAME=\"HEADy\" VALUE=\"70.5\" HIDDEN=\"1\"/>\n"
                      "  <Marker NAME=\"LASI\" VALUE=\"3\"/>\n"
                      "</Parameters></KinematicModel>\n";
    vsk_file *v = NULL;
    char err[128];
    assert_int_equal(vsk_parse(xml, strlen(xml), &v, err, sizeof err), 0);
    assert_string_equal(v->model, "PlugInGait");
    assert_int_equal(v->nparams, 3);
    const vsk_param *p = vsk_find(v, "leftkneewidth");
    assert_non_null(p);
    assert_true(p->has_value);
    assert_near(p->value, 105.0, 0);
    p = vsk_find(v, "LeftAsisTrocanterDistance");
    assert_non_null(p);
    assert_false(p->has_value);
    assert_true(isnan(p->value));
    assert_near(vsk_find(v, "HEADy")->value, 70.5, 0);
    assert_null(vsk_find(v, "LASI"));
    vsk_free(v);

    const char *bad = "<KinematicModel><Parameter NAME=\"x\" VALUE=\"1\"></KinematicModel>";
    v = NULL;
    assert_int_equal(vsk_parse(bad, strlen(bad), &v, err, sizeof err), -1);
    assert_null(v);
    assert_true(strncmp(err, "line 1: ", 8) == 0);
    vsk_free(NULL);
}

static void test_vsk_files_give_the_subject_measurements(void **state)
{
    (void)state;
    TD_REQUIRE();
    char path[512];
    uint8_t *buf;
    size_t len;
    vsk_file *v;
    char err[128];
    assert_int_equal(
        cli_read_file(td_path(path, sizeof path, "c3d/pyCGM/Sample_SM.vsk"), &buf, &len), 0);
    assert_int_equal(vsk_parse((char *)buf, len, &v, err, sizeof err), 0);
    free(buf);
    assert_near(vsk_find(v, "InterAsisDistance")->value, 215.908996582031, 1e-9);
    assert_near(vsk_find(v, "LeftLegLength")->value, 940, 0);
    assert_false(vsk_find(v, "LeftAsisTrocanterDistance")->has_value);
    assert_near(vsk_find(v, "RightWristWidth")->value, 55, 0);
    vsk_free(v);
    assert_int_equal(cli_read_file(td_path(path, sizeof path, "c3d/pyCGM/Test.vsk"), &buf, &len),
                     0);
    assert_int_equal(vsk_parse((char *)buf, len, &v, err, sizeof err), 0);
    free(buf);
    assert_string_equal(v->model, "PlugInGait FullBody Ai");
    assert_near(vsk_find(v, "LeftKneeWidth")->value, 144, 0);
    assert_near(vsk_find(v, "RightAnkleWidth")->value, 89, 0);
    vsk_free(v);
}

/* ----------------------------------------------------- trial helpers --- */

static proto_trial *load_trial(const char *rel)
{
    char path[512];
    uint8_t *buf;
    size_t len;
    if (cli_read_file(td_path(path, sizeof path, rel), &buf, &len) != 0)
        return NULL;
    proto_trial *t = NULL;
    proto_error e;
    memset(&e, 0, sizeof e);
    int rc = proto_trial_read(buf, len, 0, &t, &e);
    free(buf);
    if (rc != 0)
        print_error("%s: %s\n", rel, e.msg);
    assert_int_equal(rc, 0);
    return t;
}

/* Mean of point p over frame indices [i0, i1], NaN when never seen. */
static void mean_of(const proto_trial *t, long p, size_t i0, size_t i1, double out[3])
{
    double s[3] = {0, 0, 0};
    size_t n = 0;
    for (size_t f = i0; p >= 0 && f <= i1; f++) {
        const float *x = proto_trial_xyz(t, f, (size_t)p);
        if (isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2])) {
            for (int k = 0; k < 3; k++)
                s[k] += x[k];
            n++;
        }
    }
    for (int k = 0; k < 3; k++)
        out[k] = n ? s[k] / (double)n : NAN;
}

static const double *joint_of(const calib_report *r, const char *name)
{
    for (size_t i = 0; i < r->njoints; i++)
        if (!strcmp(r->joints[i].name, name))
            return r->joints[i].p;
    return NULL;
}

static long find_point(const proto_trial *t, const char *name)
{
    return proto_trial_point_find(t, NULL, name);
}

/* ----------------------------------------- static joint centres vs Vicon --- */

typedef struct static_case {
    const char *trial, *vsk;
    double diameter; /* 0 = default 14 */
    long frame;      /* file frame to calibrate on, 0 = all frames */
    bool upper;
    double lim_hip, lim_knee, lim_ankle, lim_upper;
} static_case;

/* Joint name, Vicon output. */
static const char *const compare_pairs[][2] = {
    {"hip_l", "LFEP"},   {"hip_r", "RFEP"},   {"knee_l", "LFEO"},     {"knee_r", "RFEO"},
    {"ankle_l", "LTIO"}, {"ankle_r", "RTIO"}, {"shoulder_l", "LCLO"}, {"shoulder_r", "RCLO"},
    {"elbow_l", "LHUO"}, {"elbow_r", "RHUO"}, {"wrist_l", "LRAO"},    {"wrist_r", "RRAO"},
};

/* Calibrates through the command line; returns the subject. */
static solver_subject *calibrate_cli(const static_case *c, const char *out)
{
    char trial[512], vsk[512], frames[64], diam[32];
    td_path(trial, sizeof trial, c->trial);
    char *argv[16];
    int argc = 0;
    argv[argc++] = "calibrate";
    argv[argc++] = "static";
    argv[argc++] = trial;
    argv[argc++] = "--quiet";
    if (c->vsk) {
        argv[argc++] = "--vsk";
        td_path(vsk, sizeof vsk, c->vsk);
        argv[argc++] = vsk;
    }
    if (c->frame) {
        snprintf(frames, sizeof frames, "%ld:%ld", c->frame, c->frame);
        argv[argc++] = "--frames";
        argv[argc++] = frames;
    }
    if (c->diameter > 0) {
        snprintf(diam, sizeof diam, "%g", c->diameter);
        argv[argc++] = "--marker-diameter";
        argv[argc++] = diam;
    }
    argv[argc++] = "--model";
    argv[argc++] = GENERIC_MODEL;
    argv[argc++] = "-o";
    argv[argc++] = (char *)out;
    argv[argc] = NULL;
    assert_int_equal(cmd_calibrate(argc, argv), 0);
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(out, &s), 0);
    return s;
}

/* Distance of every computed joint centre (from the subject's calibration
 * record) to Vicon's mean over the same frames; checks the limits. */
static void check_static(const static_case *c)
{
    char out[64];
    snprintf(out, sizeof out, "build/tests/calib_static_%d.json", (int)getpid());
    solver_subject *s = calibrate_cli(c, out);
    remove(out);
    proto_trial *t = load_trial(c->trial);
    size_t i0 = 0, i1 = t->nframes - 1;
    if (c->frame)
        i0 = i1 = (size_t)(c->frame - t->first_frame);
    json_t *cal = json_loads(s->calibration_json, 0, NULL);
    assert_non_null(cal);
    json_t *jc = json_object_get(cal, "joint_centres");
    assert_non_null(jc);
    fprintf(stderr, "  %-45s", c->trial);
    size_t n = c->upper ? 12 : 6;
    for (size_t k = 0; k < n; k++) {
        json_t *a = json_object_get(jc, compare_pairs[k][0]);
        assert_non_null(a);
        double ours[3], vic[3];
        for (int i = 0; i < 3; i++)
            ours[i] = json_real_value(json_array_get(a, (size_t)i));
        mean_of(t, find_point(t, compare_pairs[k][1]), i0, i1, vic);
        assert_true(vm_isfinite3(vic));
        double d = vm_dist(ours, vic);
        fprintf(stderr, " %s %.2f", compare_pairs[k][1], d);
        double lim = k < 2 ? c->lim_hip : k < 4 ? c->lim_knee : k < 6 ? c->lim_ankle : c->lim_upper;
        assert_at_most_(d, lim, compare_pairs[k][1], __FILE__, __LINE__);
    }
    fprintf(stderr, "\n");
    json_decref(cal);
    proto_trial_free(t);
    solver_subject_free(s);
}

static void test_static_joint_centres_match_vicon_on_processed_statics(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* Measured subjects: the rules must reproduce Vicon (notes: to a
     * hundredth of a millimetre); 0.5 mm leaves room for float storage. */
    static const static_case cases[] = {
        {"c3d/pyCGM/Sample_Static.c3d", "c3d/pyCGM/Sample_SM.vsk", 0, 0, true, 0.5, 0.5, 0.5, 0.5},
        {"c3d/pyCGM/Static_trial.c3d", NULL, 0, 0, true, 0.5, 0.5, 0.5, 0.5},
        {"c3d/pyCGM/Static_trial.c3d", "c3d/pyCGM/Test.vsk", 0, 0, true, 0.5, 0.5, 0.5, 0.5},
        {"c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d", NULL, 16, 0, true, 0.5, 0.5, 0.5, 0.5},
    };
    fprintf(stderr, "static joint centre - Vicon (mm):\n");
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++)
        check_static(&cases[i]);
}

static void test_static_joint_centres_on_gait_trials_with_estimated_measurements(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* c3d.org sample03/04 have no static and no measurements: one frame of
     * the walk is the static pose, every measurement is estimated.
     * sample03 meets the goals (hip 15, knee/ankle 10 mm). sample04 does not:
     * Vicon's knee and ankle centres there are rotated about the hip-KNE
     * (knee-ANK) axis by about 48 / 19 degrees (left / right knee) away from
     * the thigh-wand plane - a thigh-rotation offset from a knee-alignment
     * static that the file does not store - so the markers alone cannot give
     * them; its bounds are what the rules achieve, as a regression guard. */
    static const static_case s03 = {
        "c3d/c3d.org/sample03/gait-pig.c3d", NULL, 0, 51, false, 15, 10, 10, 0};
    static const static_case s04 = {
        "c3d/c3d.org/sample04/sub_labels.c3d", NULL, 0, 101, false, 35, 55, 45, 0};
    fprintf(stderr, "static joint centre - Vicon (mm), estimated measurements:\n");
    check_static(&s03);
    check_static(&s04);
}

/* -------------------------------------------- solved dynamic trials --- */

/* Joint centres the solver places (bone origins) against Vicon's stored
 * ones: hips, knees, ankles (the criterion), then shoulders, elbows
 * and wrists where the trial has the upper body (printed, held to a looser
 * bound: Vicon re-applies its rules every frame, so its elbow moves with
 * flexion and twist while a calibrated bone does not - see the notes). */
#define NJ 12
static const char *const jbone[NJ] = {"femur_l", "femur_r", "tibia_l",   "tibia_r",
                                      "talus_l", "talus_r", "humerus_l", "humerus_r",
                                      "ulna_l",  "ulna_r",  "hand_l",    "hand_r"};
static const char *const jvicon[NJ] = {"LFEP", "RFEP", "LFEO", "RFEO", "LTIO", "RTIO",
                                       "LCLO", "RCLO", "LHUO", "RHUO", "LRAO", "RRAO"};
static const char *const jname[NJ] = {"hip_l",   "hip_r",   "knee_l",     "knee_r",
                                      "ankle_l", "ankle_r", "shoulder_l", "shoulder_r",
                                      "elbow_l", "elbow_r", "wrist_l",    "wrist_r"};

typedef struct dyn_result {
    double mean[NJ];
    size_t n[NJ];
    bool present[NJ];
} dyn_result;

static void solve_and_compare(const solver_subject *s, const proto_trial *t, dyn_result *r)
{
    memset(r, 0, sizeof *r);
    solver *sv = NULL;
    assert_int_equal(solver_new(s, &sv), 0);
    long *map = calloc(s->nmarkers, sizeof *map);
    double *xyz = calloc(3 * s->nmarkers, sizeof *xyz);
    solver_pose *poses = calloc(s->nbones, sizeof *poses);
    assert_non_null(map);
    assert_non_null(xyz);
    assert_non_null(poses);
    for (size_t m = 0; m < s->nmarkers; m++)
        map[m] = find_point(t, s->markers[m].name);
    int bi[NJ];
    long vi[NJ];
    for (int k = 0; k < NJ; k++) {
        bi[k] = solver_subject_bone_find(s, jbone[k]);
        vi[k] = find_point(t, jvicon[k]);
        r->present[k] = bi[k] >= 0 && vi[k] >= 0;
        if (k < 6)
            assert_true(r->present[k]); /* every trial here has the lower body */
    }
    double sum[NJ] = {0};
    for (size_t f = 0; f < t->nframes; f++) {
        for (size_t m = 0; m < s->nmarkers; m++) {
            const float *x = map[m] >= 0 ? proto_trial_xyz(t, f, (size_t)map[m]) : NULL;
            for (int k = 0; k < 3; k++)
                xyz[3 * m + k] = x ? x[k] : NAN;
        }
        assert_int_equal(solver_solve(sv, xyz, (double)f / t->rate, poses, NULL), 0);
        for (int k = 0; k < NJ; k++) {
            if (!r->present[k])
                continue;
            const float *v = proto_trial_xyz(t, f, (size_t)vi[k]);
            if (!isfinite(v[0]) || poses[bi[k]].state != SOLVER_TRACKED)
                continue;
            double vd[3] = {v[0], v[1], v[2]};
            sum[k] += vm_dist(poses[bi[k]].p, vd);
            r->n[k]++;
        }
    }
    for (int k = 0; k < NJ; k++)
        r->mean[k] = r->n[k] ? sum[k] / (double)r->n[k] : NAN;
    free(map);
    free(xyz);
    free(poses);
    solver_free(sv);
}

typedef struct dyn_case {
    static_case cal;
    const char *dynamic;
    double lim_hip, lim_knee, lim_ankle, lim_upper;
} dyn_case;

static void check_dynamic(const dyn_case *c)
{
    char out[64];
    snprintf(out, sizeof out, "build/tests/calib_dyn_%d.json", (int)getpid());
    solver_subject *s = calibrate_cli(&c->cal, out);
    remove(out);
    proto_trial *t = load_trial(c->dynamic);
    dyn_result r;
    solve_and_compare(s, t, &r);
    fprintf(stderr, "  %-42s", c->dynamic);
    for (int k = 0; k < NJ; k++)
        if (r.present[k])
            fprintf(stderr, "%s %s %.2f (%zu)", k == 6 ? "\n  " : "", jname[k], r.mean[k], r.n[k]);
    fprintf(stderr, "\n");
    for (int k = 0; k < NJ; k++) {
        if (!r.present[k])
            continue;
        assert_true(r.n[k] > t->nframes / 2);
        double lim = k < 2 ? c->lim_hip : k < 4 ? c->lim_knee : k < 6 ? c->lim_ankle : c->lim_upper;
        assert_at_most_(r.mean[k], lim, jname[k], __FILE__, __LINE__);
    }
    proto_trial_free(t);
    solver_subject_free(s);
}

static void test_solved_joint_centres_follow_vicon_on_dynamic_trials(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* The criterion: knee and ankle within 10 mm mean, hips 15 mm. */
    static const dyn_case cases[] = {
        {{"c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d", NULL, 16, 0, true, 0, 0, 0, 0},
         "c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d",
         15,
         10,
         10,
         15},
        {{"c3d/c3d.org/sample03/gait-pig.c3d", NULL, 0, 51, false, 0, 0, 0, 0},
         "c3d/c3d.org/sample03/gait-pig.c3d",
         15,
         10,
         10,
         1000},
    };
    fprintf(stderr, "solved joint centre - Vicon, mean over frames (mm) (frames):\n");
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++)
        check_dynamic(&cases[i]);
}

static void test_solved_joint_centres_on_movement_trial_are_bounded(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* Movement_trial misses the criterion: Vicon's own knee-to-ankle distance
     * (|LFEO - LTIO|) there runs from 316 mm at 80 degrees of knee flexion to
     * 387 mm, against 401 mm in Static_trial, because its frame-by-frame
     * rules follow the thigh and shank wands as they move on the soft tissue.
     * No rigid shank can be within 10 mm of both ends; the rigid solve splits
     * the difference. These bounds guard against regressions. */
    static const dyn_case c = {{"c3d/pyCGM/Static_trial.c3d", NULL, 0, 0, true, 0, 0, 0, 0},
                               "c3d/pyCGM/Movement_trial.c3d",
                               15,
                               30,
                               30,
                               50};
    fprintf(stderr, "solved joint centre - Vicon on Movement_trial (mm):\n");
    check_dynamic(&c);
}

static void test_solved_joint_centres_on_sample04_are_bounded(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* See the static sample04 case: Vicon's knee/ankle there come from an
     * unstored thigh-rotation offset, so these bounds are regression guards,
     * not the criterion. */
    static const dyn_case c = {
        {"c3d/c3d.org/sample04/sub_labels.c3d", NULL, 0, 101, false, 0, 0, 0, 0},
        "c3d/c3d.org/sample04/sub_labels.c3d",
        40,
        60,
        50,
        1000};
    fprintf(stderr, "solved joint centre - Vicon on sample04 (mm):\n");
    check_dynamic(&c);
}

/* ------------------------------------------------------------ variants --- */

/* A trial and its calibration input, reduced as `bonecap calibrate static`
 * does (all frames, no subject name given). */
typedef struct cal_fixture {
    proto_trial *t;
    cli_static_input si;
} cal_fixture;

static void fixture_load(cal_fixture *f, const char *rel)
{
    f->t = load_trial(rel);
    assert_int_equal(cli_static_input_init(&f->si, f->t, 0, f->t->nframes - 1, NULL, false), 0);
}

static void fixture_free(cal_fixture *f)
{
    cli_static_input_fini(&f->si);
    proto_trial_free(f->t);
}

static calib_point *point_named(cal_fixture *f, const char *name)
{
    for (size_t i = 0; i < f->si.in.nmarkers; i++)
        if (!strcasecmp(f->si.markers[i].name, name))
            return &f->si.markers[i];
    return NULL;
}

/* Removes a marker from the input (keeps order). */
static void drop_point(cal_fixture *f, const char *name)
{
    for (size_t i = 0; i < f->si.in.nmarkers; i++)
        if (!strcasecmp(f->si.markers[i].name, name)) {
            memmove(&f->si.markers[i], &f->si.markers[i + 1],
                    (f->si.in.nmarkers - i - 1) * sizeof *f->si.markers);
            f->si.in.nmarkers--;
            return;
        }
}

static void test_missing_marker_is_named(void **state)
{
    (void)state;
    TD_REQUIRE();
    cal_fixture f;
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    solver_subject *s = NULL;
    calib_report rep;
    solver_error err;

    vm_set(point_named(&f, "RKNE")->p, NAN, NAN, NAN);
    memset(&err, 0, sizeof err);
    assert_int_equal(calib_static(&f.si.in, &s, &rep, &err), SOLVER_EMISSING);
    assert_null(s);
    assert_string_equal(rep.missing, "RKNE");
    assert_true(rep.missing_empty);
    assert_string_equal(err.msg, "marker RKNE is missing from every static frame");

    drop_point(&f, "RKNE");
    memset(&err, 0, sizeof err);
    assert_int_equal(calib_static(&f.si.in, &s, &rep, &err), SOLVER_EMISSING);
    assert_string_equal(rep.missing, "RKNE");
    assert_false(rep.missing_empty);
    assert_string_equal(err.msg, "marker RKNE is not in the static trial");

    /* An upper-body trial must have all of its upper-body markers. */
    fixture_free(&f);
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    drop_point(&f, "LWRB");
    assert_int_equal(calib_static(&f.si.in, &s, &rep, &err), SOLVER_EMISSING);
    assert_string_equal(rep.missing, "LWRB");

    /* An optional marker (the heel) is only reported. */
    fixture_free(&f);
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    drop_point(&f, "LHEE");
    assert_int_equal(calib_static(&f.si.in, &s, &rep, &err), 0);
    assert_int_equal(solver_subject_marker_find(s, "LHEE"), -1);
    bool reported = false;
    for (size_t i = 0; i < rep.ndropped; i++)
        reported |= !strcmp(rep.dropped[i], "LHEE");
    assert_true(reported);
    solver_subject_free(s);
    fixture_free(&f);
}

/* Captures what fn writes to stderr. */
static char *capture_stderr(int (*fn)(int, char **), int argc, char **argv, int *status)
{
    char tmpl[] = "/tmp/bonecap_calib_stderr_XXXXXX";
    int fd = mkstemp(tmpl);
    assert_true(fd >= 0);
    fflush(stderr);
    int saved = dup(2);
    dup2(fd, 2);
    *status = fn(argc, argv);
    fflush(stderr);
    dup2(saved, 2);
    close(saved);
    lseek(fd, 0, SEEK_SET);
    static char buf[4096];
    ssize_t n = read(fd, buf, sizeof buf - 1);
    buf[n > 0 ? n : 0] = 0;
    close(fd);
    unlink(tmpl);
    return buf;
}

static void test_command_line_names_a_marker_missing_from_every_frame(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* Static_trial with RKNE blanked, written back as a C3D. */
    proto_trial *t = load_trial("c3d/pyCGM/Static_trial.c3d");
    size_t np = 0;
    const char **labels = calloc(t->npoints, sizeof *labels);
    float *xyz = calloc(t->nframes * t->npoints * 3, sizeof *xyz);
    assert_non_null(labels);
    assert_non_null(xyz);
    long rk = find_point(t, "RKNE");
    size_t *src = calloc(t->npoints, sizeof *src);
    for (size_t p = 0; p < t->npoints; p++)
        if (t->kinds[p] == PROTO_POINT_MARKER) {
            src[np] = p;
            labels[np++] = t->names[p];
        }
    for (size_t f = 0; f < t->nframes; f++)
        for (size_t k = 0; k < np; k++)
            for (int c = 0; c < 3; c++)
                xyz[(f * np + k) * 3 + c] =
                    (long)src[k] == rk ? NAN : proto_trial_xyz(t, f, src[k])[c];
    proto_c3d_spec spec = {.rate = t->rate,
                           .first_frame = 1,
                           .nframes = t->nframes,
                           .npoints = np,
                           .labels = labels,
                           .xyz = xyz,
                           .subject = "Test"};
    uint8_t *buf;
    size_t len;
    assert_int_equal(proto_c3d_write(&spec, &buf, &len, NULL), 0);
    char path[64];
    snprintf(path, sizeof path, "build/tests/Static_noRKNE_%d.c3d", (int)getpid());
    FILE *fp = fopen(path, "wb");
    assert_non_null(fp);
    assert_int_equal(fwrite(buf, 1, len, fp), len);
    fclose(fp);
    free(buf);

    char *argv[] = {"calibrate", "static", path, "-o", "build/tests/never.json", NULL};
    int status;
    char *msg = capture_stderr(cmd_calibrate, 5, argv, &status);
    assert_int_equal(status, 1);
    char want[160];
    snprintf(want, sizeof want, "bonecap: marker RKNE missing from every frame of %s 1:%zu\n",
             strrchr(path, '/') + 1, t->nframes);
    assert_string_equal(msg, want);

    char *argv2[] = {
        "calibrate", "static", path, "--frames", "10:20", "-o", "build/tests/never.json", NULL};
    msg = capture_stderr(cmd_calibrate, 7, argv2, &status);
    snprintf(want, sizeof want, "bonecap: marker RKNE missing from every frame of %s 10:20\n",
             strrchr(path, '/') + 1);
    assert_string_equal(msg, want);

    char *argv3[] = {"calibrate", "static", path, NULL};
    msg = capture_stderr(cmd_calibrate, 3, argv3, &status);
    assert_int_equal(status, 2);
    remove(path);
    free(labels);
    free(src);
    free(xyz);
    proto_trial_free(t);
}

static void test_lower_body_trial_gives_lower_body_subject(void **state)
{
    (void)state;
    TD_REQUIRE();
    cal_fixture f;
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    solver_subject *full = NULL, *low = NULL;
    calib_report rf, rl;
    solver_error err;
    assert_int_equal(calib_static(&f.si.in, &full, &rf, &err), 0);
    static const char *const upper[] = {"LFHD", "RFHD", "LBHD", "RBHD", "C7",   "T10",
                                        "CLAV", "STRN", "RBAK", "LSHO", "LUPA", "LELB",
                                        "LFRM", "LWRA", "LWRB", "LFIN", "RSHO", "RUPA",
                                        "RELB", "RFRM", "RWRA", "RWRB", "RFIN"};
    for (size_t i = 0; i < sizeof upper / sizeof *upper; i++)
        drop_point(&f, upper[i]);
    assert_int_equal(calib_static(&f.si.in, &low, &rl, &err), 0);
    assert_true(rf.upper_body && rf.head && rf.hands);
    assert_false(rl.upper_body || rl.head || rl.hands);
    assert_int_equal(full->nbones, 19);
    assert_int_equal(low->nbones, 9);
    assert_int_equal(solver_subject_bone_find(low, "torso"), -1);
    assert_int_equal(low->nmarkers, 16); /* 4 pelvis + 2 x (THI KNE TIB ANK HEE TOE) */
    for (size_t b = 0; b < low->nbones; b++) {
        int k = solver_subject_bone_find(full, low->bones[b].name);
        assert_true(k >= 0);
        assert_near(vm_dist(low->bones[b].rest_p, full->bones[k].rest_p), 0, 1e-9);
    }
    solver_subject_free(full);
    solver_subject_free(low);
    fixture_free(&f);
}

static void test_sacr_replaces_the_posterior_pelvis_markers(void **state)
{
    (void)state;
    TD_REQUIRE();
    cal_fixture f;
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    solver_subject *psis = NULL, *sacr = NULL;
    calib_report rp, rs;
    solver_error err;
    assert_int_equal(calib_static(&f.si.in, &psis, &rp, &err), 0);
    double mid[3];
    vm_mid(mid, point_named(&f, "LPSI")->p, point_named(&f, "RPSI")->p);
    calib_point *l = point_named(&f, "LPSI");
    assert_non_null(l);
    memcpy(l->name, "SACR", 5);
    vm_copy(l->p, mid);
    drop_point(&f, "RPSI");
    assert_int_equal(calib_static(&f.si.in, &sacr, &rs, &err), 0);
    for (size_t k = 0; k < 6; k++) {
        const double *a = joint_of(&rp, compare_pairs[k][0]),
                     *b = joint_of(&rs, compare_pairs[k][0]);
        assert_near(vm_dist(a, b), 0, 1e-9);
    }
    int m = solver_subject_marker_find(sacr, "SACR");
    assert_true(m >= 0);
    assert_int_equal(sacr->markers[m].bone, solver_subject_bone_find(sacr, "pelvis"));
    assert_int_equal(solver_subject_marker_find(sacr, "LPSI"), -1);
    /* Without either the pelvis cannot be framed: SACR is named. */
    drop_point(&f, "SACR");
    assert_int_equal(calib_static(&f.si.in, &sacr, &rs, &err), SOLVER_EMISSING);
    assert_string_equal(rs.missing, "LPSI");
    solver_subject_free(psis);
    solver_subject_free(sacr);
    fixture_free(&f);
}

static const char *extra_bone(const calib_report *r, const char *marker)
{
    for (size_t i = 0; i < r->nextra; i++)
        if (!strcmp(r->extra[i].marker, marker))
            return r->extra[i].bone;
    return NULL;
}

static void test_extra_markers_go_to_the_nearest_bone(void **state)
{
    (void)state;
    TD_REQUIRE();
    /* FunctionalStatic: medial knee/ankle markers and thigh/shank clusters. */
    cal_fixture f;
    fixture_load(&f, "c3d/BTKData/FunctionalStatic.c3d");
    solver_subject *s = NULL;
    calib_report r;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(&f.si.in, &s, &r, &err);
    if (rc)
        print_error("%s\n", err.msg);
    assert_int_equal(rc, 0);
    fprintf(stderr, "  FunctionalStatic extra markers:");
    for (size_t i = 0; i < r.nextra; i++)
        fprintf(stderr, " %s->%s(%.0f)", r.extra[i].marker,
                r.extra[i].bone[0] ? r.extra[i].bone : "-", r.extra[i].dist);
    fprintf(stderr, "\n");
    /* Its medial knee/ankle markers are labelled but never seen: reported. */
    for (const char *const *n = (const char *const[]){"LKNEin", "RKNEin", "LANKin", NULL}; *n;
         n++) {
        bool listed = false;
        for (size_t i = 0; i < r.ndropped; i++)
            listed |= !strcmp(r.dropped[i], *n);
        assert_true(listed);
        assert_null(extra_bone(&r, *n));
    }
    static const char *const lf[] = {"LF01", "LF02", "LF03", "LF04", "LF05"};
    static const char *const rt[] = {"RT01", "RT02", "RT03", "RT04", "RT05"};
    for (int i = 0; i < 5; i++) {
        assert_string_equal(extra_bone(&r, lf[i]), "femur_l");
        assert_string_equal(extra_bone(&r, rt[i]), "tibia_r");
    }
    /* Each extra marker sits at its static position in its bone's frame. */
    int m = solver_subject_marker_find(s, "LF03");
    assert_true(m >= 0);
    const solver_bone *b = &s->bones[s->markers[m].bone];
    double R[9], w[3];
    vm_quat_to_mat(R, b->rest_q);
    vm_mat_mulv(w, R, s->markers[m].pos);
    vm_add(w, w, b->rest_p);
    assert_near(vm_dist(w, point_named(&f, "LF03")->p), 0, 1e-6);
    /* The functional hip centres are outputs, not markers. */
    assert_null(extra_bone(&r, "LeftHipCenter"));
    solver_subject_free(s);

    /* Medial markers: put LKNEin / LANKin where a medial marker would be if
     * Vicon's knee and ankle centres (measured widths 99 and 65 mm, 14 mm
     * markers) were midway between the lateral and medial marker centres.
     * They join the femur and tibia (the proximal bone wins the tie at the
     * joint), and without the measurements the widths come back from them. */
    double kjc[3], ajc[3];
    mean_of(f.t, find_point(f.t, "LFEO"), 0, f.t->nframes - 1, kjc);
    mean_of(f.t, find_point(f.t, "LTIO"), 0, f.t->nframes - 1, ajc);
    calib_point *kin = point_named(&f, "LKNEin"), *ain = point_named(&f, "LANKin");
    assert_non_null(kin);
    assert_non_null(ain);
    for (int k = 0; k < 3; k++) {
        kin->p[k] = 2 * kjc[k] - point_named(&f, "LKNE")->p[k];
        ain->p[k] = 2 * ajc[k] - point_named(&f, "LANK")->p[k];
    }
    f.si.in.meas[CALIB_L_KNEE_WIDTH].value = NAN;
    f.si.in.meas[CALIB_L_ANKLE_WIDTH].value = NAN;
    assert_int_equal(calib_static(&f.si.in, &s, &r, &err), 0);
    assert_string_equal(extra_bone(&r, "LKNEin"), "femur_l");
    assert_string_equal(extra_bone(&r, "LANKin"), "tibia_l");
    assert_string_equal(r.meas[CALIB_L_KNEE_WIDTH].source, "estimated: LKNE-LKNEin minus diameter");
    assert_string_equal(r.meas[CALIB_L_ANKLE_WIDTH].source,
                        "estimated: LANK-LANKin minus diameter");
    assert_near(r.meas[CALIB_L_KNEE_WIDTH].value, 99, 0.05);
    assert_near(r.meas[CALIB_L_ANKLE_WIDTH].value, 65, 0.05);
    assert_near(r.meas[CALIB_R_KNEE_WIDTH].value, 99, 0);
    solver_subject_free(s);

    /* The model's assign map overrides the nearest bone. */
    solver_subject *model = NULL;
    assert_int_equal(cli_load_subject(GENERIC_MODEL, &model), 0);
    solver_assign *as = realloc(model->assign, (model->nassign + 1) * sizeof *as);
    assert_non_null(as);
    model->assign = as;
    snprintf(as[model->nassign].marker, SOLVER_NAME_MAX, "LF03");
    as[model->nassign].bone = solver_subject_bone_find(model, "tibia_l");
    model->nassign++;
    f.si.in.model = model;
    assert_int_equal(calib_static(&f.si.in, &s, &r, &err), 0);
    assert_string_equal(extra_bone(&r, "LF03"), "tibia_l");
    for (size_t i = 0; i < r.nextra; i++)
        if (!strcmp(r.extra[i].marker, "LF03"))
            assert_true(r.extra[i].by_assign);
    /* Markers that became subject markers are not listed in assign too. */
    for (size_t i = 0; i < s->nassign; i++)
        assert_int_equal(solver_subject_marker_find(s, s->assign[i].marker), -1);
    char *txt = solver_subject_dump(s);
    assert_non_null(txt);
    solver_subject *back = NULL;
    assert_int_equal(solver_subject_parse(txt, strlen(txt), "dump", &back, NULL), 0);
    free(txt);
    solver_subject_free(back);
    solver_subject_free(s);
    solver_subject_free(model);
    fixture_free(&f);
}

static void test_use_model_outputs_takes_vicon_joint_centres(void **state)
{
    (void)state;
    TD_REQUIRE();
    cal_fixture f;
    fixture_load(&f, "c3d/pyCGM/Static_trial.c3d");
    f.si.in.use_model_outputs = true;
    solver_subject *s = NULL;
    calib_report r;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(&f.si.in, &s, &r, &err);
    if (rc)
        print_error("%s\n", err.msg);
    assert_int_equal(rc, 0);
    for (size_t k = 0; k < 12; k++) {
        const double *a = joint_of(&r, compare_pairs[k][0]);
        double v[3];
        mean_of(f.t, find_point(f.t, compare_pairs[k][1]), 0, f.t->nframes - 1, v);
        assert_near(vm_dist(a, v), 0, 1e-9);
    }
    assert_true(r.joints[0].from_outputs);
    /* Tibia origin is the Vicon knee centre. */
    int tb = solver_subject_bone_find(s, "tibia_l");
    double v[3];
    mean_of(f.t, find_point(f.t, "LFEO"), 0, f.t->nframes - 1, v);
    assert_near(vm_dist(s->bones[tb].rest_p, v), 0, 1e-9);
    solver_subject_free(s);
    /* Without the outputs the missing one is named. */
    s = NULL;
    f.si.in.noutputs = 0;
    assert_int_equal(calib_static(&f.si.in, &s, &r, &err), SOLVER_EMISSING);
    assert_string_equal(r.missing, "LFEP");
    assert_null(s);
    fixture_free(&f);
}

/* ------------------------------------------------------ generic model --- */

static void test_generic_model_is_the_calibration_of_generic_markers(void **state)
{
    (void)state;
    /* Regenerate with the command and compare to the shipped file byte for byte. */
    char out[64];
    snprintf(out, sizeof out, "build/tests/pig_fullbody_%d.json", (int)getpid());
    char *argv[] = {"calibrate", "generic", "--quiet", "-o", out, NULL};
    assert_int_equal(cmd_calibrate(5, argv), 0);
    uint8_t *a, *b;
    size_t la, lb;
    assert_int_equal(cli_read_file(out, &a, &la), 0);
    assert_int_equal(cli_read_file(GENERIC_MODEL, &b, &lb), 0);
    if (la != lb || memcmp(a, b, la))
        print_error("%s differs from a fresh 'bonecap calibrate generic': regenerate it\n",
                    GENERIC_MODEL);
    assert_int_equal(la, lb);
    assert_memory_equal(a, b, la);
    free(a);
    free(b);
    remove(out);

    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(GENERIC_MODEL, &s), 0);
    assert_int_equal(s->nbones, 19);
    assert_string_equal(s->model, "pig_fullbody");
    static const char *const unity[][2] = {
        {"pelvis", "Hips"},
        {"femur_l", "LeftUpperLeg"},
        {"tibia_r", "RightLowerLeg"},
        {"talus_l", "LeftFoot"},
        {"toes_r", "RightToes"},
        {"torso", "Spine"},
        {"head", "Head"},
        {"humerus_l", "LeftUpperArm"},
        {"ulna_l", ""},
        {"radius_r", "RightLowerArm"},
        {"hand_l", "LeftHand"},
    };
    for (size_t i = 0; i < sizeof unity / sizeof *unity; i++) {
        int k = solver_subject_bone_find(s, unity[i][0]);
        assert_true(k >= 0);
        assert_string_equal(s->bones[k].unity, unity[i][1]);
    }
    /* Plausible adult of 1.75 m: standing on z = 0, facing +x, hips at about
     * half the height, head on top, arms down. */
    int pel = solver_subject_bone_find(s, "pelvis");
    int head = solver_subject_bone_find(s, "head");
    int hand = solver_subject_bone_find(s, "hand_l");
    int toe = solver_subject_bone_find(s, "toes_l");
    assert_near(s->bones[pel].rest_p[2], 900, 50);
    assert_true(s->bones[head].rest_p[2] > 1400);
    assert_true(s->bones[hand].rest_p[2] < s->bones[pel].rest_p[2]);
    assert_true(s->bones[toe].rest_p[0] > s->bones[pel].rest_p[0] + 100);
    assert_true(s->bones[toe].rest_p[2] > 0 && s->bones[toe].rest_p[2] < 60);
    /* Every bone's x axis points forward-ish or up (foot), z to the right (-y). */
    for (size_t i = 0; i < s->nbones; i++) {
        double R[9];
        vm_quat_to_mat(R, s->bones[i].rest_q);
        double z[3];
        vm_mat_col(z, R, 2);
        if (strncmp(s->bones[i].name, "radius", 6) && strncmp(s->bones[i].name, "hand", 4))
            assert_true(z[1] < -0.8);
    }
    /* All markers, including the Ai extras and SACR. */
    static const char *const want[] = {"LASI", "SACR", "LTHI", "RHEE", "C7",  "RBAK",
                                       "LFHD", "LUPA", "LFRM", "RWRB", "RFIN"};
    for (size_t i = 0; i < sizeof want / sizeof *want; i++)
        assert_true(solver_subject_marker_find(s, want[i]) >= 0);
    assert_int_equal(s->nmarkers, 40);
    solver_subject_free(s);
}

static void test_generic_markers_recalibrate_to_their_construction(void **state)
{
    (void)state;
    calib_point pts[64];
    calib_input in;
    calib_input_init(&in);
    int n = calib_generic_markers(1750, 14, pts, 64, in.meas);
    assert_int_equal(n, 40);
    assert_int_equal(calib_generic_markers(1750, 14, pts, 10, in.meas), SOLVER_EINVAL);
    n = calib_generic_markers(1750, 14, pts, 64, in.meas);
    in.markers = pts;
    in.nmarkers = (size_t)n;
    solver_subject *s = NULL;
    calib_report r;
    solver_error err;
    assert_int_equal(calib_static(&in, &s, &r, &err), 0);
    /* Knees and ankles were built straight below the hips at 0.285 H and
     * 0.045 H, so the chord rules must return them exactly. */
    const double *hip = joint_of(&r, "hip_l"), *knee = joint_of(&r, "knee_l"),
                 *ankle = joint_of(&r, "ankle_l");
    assert_near(knee[0], hip[0], 1e-9);
    assert_near(knee[1], hip[1], 1e-9);
    assert_near(knee[2], 0.285 * 1750, 1e-9);
    assert_near(ankle[1], hip[1], 1e-9);
    assert_near(ankle[2], 0.045 * 1750, 1e-9);
    solver_subject_free(s);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_chord_rule_puts_the_joint_at_the_right_angle),
        cmocka_unit_test(test_hip_regression_matches_hand_computation),
        cmocka_unit_test(test_measurement_names_accept_vsk_and_c3d_spellings),
        cmocka_unit_test(test_vsk_reads_parameters_with_and_without_values),
        cmocka_unit_test(test_vsk_files_give_the_subject_measurements),
        cmocka_unit_test(test_static_joint_centres_match_vicon_on_processed_statics),
        cmocka_unit_test(test_static_joint_centres_on_gait_trials_with_estimated_measurements),
        cmocka_unit_test(test_solved_joint_centres_follow_vicon_on_dynamic_trials),
        cmocka_unit_test(test_solved_joint_centres_on_movement_trial_are_bounded),
        cmocka_unit_test(test_solved_joint_centres_on_sample04_are_bounded),
        cmocka_unit_test(test_missing_marker_is_named),
        cmocka_unit_test(test_command_line_names_a_marker_missing_from_every_frame),
        cmocka_unit_test(test_lower_body_trial_gives_lower_body_subject),
        cmocka_unit_test(test_sacr_replaces_the_posterior_pelvis_markers),
        cmocka_unit_test(test_extra_markers_go_to_the_nearest_bone),
        cmocka_unit_test(test_use_model_outputs_takes_vicon_joint_centres),
        cmocka_unit_test(test_generic_model_is_the_calibration_of_generic_markers),
        cmocka_unit_test(test_generic_markers_recalibrate_to_their_construction),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
