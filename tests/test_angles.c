/* test_angles.c - Plug-in Gait joint angles (solver/angles.h): known
 * relative rotations (pure flexion, abduction, rotation, combined, left and
 * right signs, the ankle's 90-degree foot), bad input, then the real
 * recordings: Vicon's own segment axes (XXXO/A/L/P) must give back Vicon's
 * own angles, and the knee flexion of our calibrated and solved bones is
 * compared with Vicon's LKneeAngles/RKneeAngles. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

#include "clients/cmd.h"
#include "protocol/trial.h"
#include "solver/angles.h"
#include "solver/solve.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"

#define DEG (M_PI / 180.0)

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

/* Bone orientation (subject.h frame) = rest * Rz(flex) Rx(abd) Ry(rot),
 * the joint-angle law solver/synth.h drives. */
static void bone_q(double q[4], const double rest[4], double flex, double abd, double rot)
{
    static const double X[3] = {1, 0, 0}, Y[3] = {0, 1, 0}, Z[3] = {0, 0, 1};
    double qz[4], qx[4], qy[4], t[4];
    vm_quat_axis_angle(qz, Z, flex);
    vm_quat_axis_angle(qx, X, abd);
    vm_quat_axis_angle(qy, Y, rot);
    vm_quat_mul(t, rest, qz);
    vm_quat_mul(t, t, qx);
    vm_quat_mul(q, t, qy);
}

static void angles_of(solver_angle_joint j, int side, double flex, double abd, double rot,
                      double deg[3])
{
    const double I[4] = {0, 0, 0, 1};
    double qp[4], qd[4];
    /* a tilted, turned proximal segment: the angles are relative */
    bone_q(qp, I, 0.3, -0.2, 0.7);
    bone_q(qd, qp, flex, abd, rot);
    assert_int_equal(solver_angles_bones(j, side, qp, qd, deg), 0);
}

static void test_pure_flexion_has_plug_in_gait_signs(void **state)
{
    (void)state;
    double d[3];
    for (int side = -1; side <= 1; side += 2) {
        /* hip: +z on the bone is flexion (the thigh swings forward) */
        angles_of(SOLVER_ANGLE_HIP, side, 30 * DEG, 0, 0, d);
        assert_near(d[0], 30.0, 1e-9);
        assert_near(d[1], 0.0, 1e-9);
        assert_near(d[2], 0.0, 1e-9);
        /* knee: the shank swings back, -z, and Plug-in Gait calls it +flexion */
        angles_of(SOLVER_ANGLE_KNEE, side, -60 * DEG, 0, 0, d);
        assert_near(d[0], 60.0, 1e-9);
        assert_near(d[1], 0.0, 1e-9);
        assert_near(d[2], 0.0, 1e-9);
        /* elbow: the forearm swings forward, +z, flexion + (the arm's axes
         * are turned half a turn, so the sign differs from the knee's) */
        angles_of(SOLVER_ANGLE_ELBOW, side, 90 * DEG, 0, 0, d);
        assert_near(d[0], 90.0, 1e-9);
        angles_of(SOLVER_ANGLE_KNEE, side, 10 * DEG, 0, 0, d);
        assert_near(d[0], -10.0, 1e-9); /* hyperextension */
    }
}

static void test_abduction_and_rotation_signs_mirror_between_sides(void **state)
{
    (void)state;
    double d[3];
    /* Left limb: abduction is +x (away from the midline, to the left),
     * internal rotation turns the toes to the right: -y (looking down). */
    angles_of(SOLVER_ANGLE_HIP, -1, 0, 12 * DEG, 0, d);
    assert_near(d[0], 0.0, 1e-9);
    assert_near(d[1], -12.0, 1e-9); /* adduction + */
    assert_near(d[2], 0.0, 1e-9);
    angles_of(SOLVER_ANGLE_HIP, -1, 0, 0, -25 * DEG, d);
    assert_near(d[2], 25.0, 1e-9); /* internal + */
    assert_near(d[0], 0.0, 1e-9);
    assert_near(d[1], 0.0, 1e-9);
    /* Right limb: the mirror images give the same numbers. */
    angles_of(SOLVER_ANGLE_HIP, 1, 0, -12 * DEG, 0, d);
    assert_near(d[1], -12.0, 1e-9);
    angles_of(SOLVER_ANGLE_HIP, 1, 0, 0, 25 * DEG, d);
    assert_near(d[2], 25.0, 1e-9);
    /* knee varus (adduction of the shank) and internal rotation */
    angles_of(SOLVER_ANGLE_KNEE, -1, 0, -5 * DEG, -8 * DEG, d);
    assert_near(d[1], 5.0, 1e-9);
    assert_near(d[2], 8.0, 1e-9);
    angles_of(SOLVER_ANGLE_KNEE, 1, 0, 5 * DEG, 8 * DEG, d);
    assert_near(d[1], 5.0, 1e-9);
    assert_near(d[2], 8.0, 1e-9);
}

static void test_combined_rotation_is_the_y_x_z_cardan_sequence(void **state)
{
    (void)state;
    /* Flexion, then abduction, then rotation in the bone's axes is exactly
     * Plug-in Gait's Y-X-Z sequence (Y = -z, X = x, Z = y), so the three
     * come back separately even when all are large. */
    double d[3];
    angles_of(SOLVER_ANGLE_HIP, -1, 40 * DEG, 20 * DEG, -30 * DEG, d);
    assert_near(d[0], 40.0, 1e-9);
    assert_near(d[1], -20.0, 1e-9);
    assert_near(d[2], 30.0, 1e-9);
    angles_of(SOLVER_ANGLE_HIP, 1, 40 * DEG, -20 * DEG, 30 * DEG, d);
    assert_near(d[0], 40.0, 1e-9);
    assert_near(d[1], -20.0, 1e-9);
    assert_near(d[2], 30.0, 1e-9);
    angles_of(SOLVER_ANGLE_KNEE, 1, -95 * DEG, 7 * DEG, 15 * DEG, d);
    assert_near(d[0], 95.0, 1e-9);
    assert_near(d[1], 7.0, 1e-9);
    assert_near(d[2], 15.0, 1e-9);
    /* The other order (rotation first) is not the same joint angle. */
    const double I[4] = {0, 0, 0, 1}, Y[3] = {0, 1, 0}, Z[3] = {0, 0, 1};
    double qy[4], qz[4], qd[4];
    vm_quat_axis_angle(qy, Y, 30 * DEG);
    vm_quat_axis_angle(qz, Z, 40 * DEG);
    vm_quat_mul(qd, qy, qz);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_HIP, 1, I, qd, d), 0);
    assert_true(fabs(d[0] - 40.0) > 1.0 || fabs(d[1]) > 1.0 || fabs(d[2] - 30.0) > 1.0);

    /* Round trip of the bare decomposition. */
    double qx[4], R[9], abc[3];
    const double X[3] = {1, 0, 0};
    vm_quat_axis_angle(qy, Y, 1.1);
    vm_quat_axis_angle(qx, X, -0.6);
    vm_quat_axis_angle(qz, Z, 2.5);
    vm_quat_mul(qd, qy, qx);
    vm_quat_mul(qd, qd, qz);
    vm_quat_to_mat(R, qd);
    solver_angles_yxz(R, abc);
    assert_near(abc[0], 1.1, 1e-12);
    assert_near(abc[1], -0.6, 1e-12);
    assert_near(abc[2], 2.5, 1e-12);
}

static void test_ankle_counts_from_the_foot_at_right_angles(void **state)
{
    (void)state;
    /* A foot bone's y runs from the toe to the ankle (posterior): at neutral
     * it is the shank's turned by +90 deg about z (anterior x to up). */
    const double I[4] = {0, 0, 0, 1};
    double foot0[4], q[4], d[3];
    bone_q(foot0, I, 90 * DEG, 0, 0);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_ANKLE, -1, I, foot0, d), 0);
    assert_near(d[0], 0.0, 1e-9);
    assert_near(d[1], 0.0, 1e-9);
    assert_near(d[2], 0.0, 1e-9);
    /* toes up 15 deg: the foot turns 15 more about z: dorsiflexion + */
    bone_q(q, foot0, 15 * DEG, 0, 0);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_ANKLE, -1, I, q, d), 0);
    assert_near(d[0], 15.0, 1e-9);
    /* plantarflexion 40 */
    bone_q(q, foot0, -40 * DEG, 0, 0);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_ANKLE, 1, I, q, d), 0);
    assert_near(d[0], -40.0, 1e-9);
    /* about the foot's long axis (its y) is inversion; left + is -y... */
    bone_q(q, foot0, 0, 0, -10 * DEG);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_ANKLE, -1, I, q, d), 0);
    assert_near(d[0], 0.0, 1e-9);
    assert_near(d[1], 10.0, 1e-9);
    assert_near(d[2], 0.0, 1e-9);
    assert_int_equal(solver_angles_bones(SOLVER_ANGLE_ANKLE, 1, I, q, d), 0);
    assert_near(d[1], -10.0, 1e-9);
}

static void test_bad_input_is_refused_without_output(void **state)
{
    (void)state;
    const double I9[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    const double refl[9] = {-1, 0, 0, 0, 1, 0, 0, 0, 1};
    const double skew[9] = {1, 0.1, 0, 0, 1, 0, 0, 0, 1};
    double nanm[9];
    memcpy(nanm, I9, sizeof nanm);
    nanm[4] = NAN;
    double d[3] = {7, 7, 7};
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 0, I9, I9, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 2, I9, I9, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_NJOINTS, 1, I9, I9, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 1, refl, I9, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 1, I9, skew, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 1, I9, nanm, d), SOLVER_EINVAL);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 1, NULL, I9, d), SOLVER_EINVAL);
    assert_near(d[0], 7.0, 0);
    assert_near(d[1], 7.0, 0);
    assert_near(d[2], 7.0, 0);
    assert_int_equal(solver_angles_pig(SOLVER_ANGLE_KNEE, 1, I9, I9, d), 0);
    assert_near(d[0], 0.0, 0);
    assert_string_equal(solver_angle_joint_name(SOLVER_ANGLE_ANKLE), "ankle");
    assert_string_equal(solver_angle_joint_name(SOLVER_ANGLE_NJOINTS), "?");
}

static void test_joints_are_found_by_opensim_bone_names(void **state)
{
    (void)state;
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject("configs/models/pig_fullbody.json", &s), 0);
    int p = -1, d = -1;
    assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_HIP, 1, &p, &d), 0);
    assert_string_equal(s->bones[p].name, "pelvis");
    assert_string_equal(s->bones[d].name, "femur_r");
    assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_ELBOW, -1, &p, &d), 0);
    assert_string_equal(s->bones[p].name, "humerus_l");
    assert_string_equal(s->bones[d].name, "ulna_l");
    assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_ANKLE, -1, &p, &d), 0);
    assert_string_equal(s->bones[d].name, "talus_l");
    assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_KNEE, 0, &p, &d), SOLVER_EINVAL);
    strcpy(s->bones[d].name, "foot_l");
    p = d = -5;
    assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_ANKLE, -1, &p, &d), SOLVER_EMISSING);
    assert_int_equal(p, -5);
    solver_subject_free(s);
}

/* ------------------------------------------------------ real recordings --- */

static proto_trial *load_trial(const char *rel)
{
    char path[512];
    uint8_t *buf;
    size_t len;
    assert_int_equal(cli_read_file(td_path(path, sizeof path, rel), &buf, &len), 0);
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

/* Vicon's axes of segment seg (e.g. "LFE") in frame f from its O/A/L/P
 * points (columns X = A - O, Y = L - O, Z = P - O). Returns 0 or -1. */
static int vicon_axes(const proto_trial *t, const char *seg, size_t f, double A[9])
{
    const char sfx[4] = {'O', 'A', 'L', 'P'};
    double v[4][3];
    for (int i = 0; i < 4; i++) {
        char n[16];
        snprintf(n, sizeof n, "%s%c", seg, sfx[i]);
        long p = proto_trial_point_find(t, NULL, n);
        if (p < 0)
            return -1;
        const float *x = proto_trial_xyz(t, f, (size_t)p);
        for (int k = 0; k < 3; k++)
            v[i][k] = x[k];
        if (!vm_isfinite3(v[i]))
            return -1;
    }
    double ax[3][3];
    for (int i = 0; i < 3; i++) {
        vm_sub(ax[i], v[i + 1], v[0]);
        if (!(vm_normalize(ax[i]) > 0))
            return -1;
    }
    vm_mat_from_axes(A, ax[0], ax[1], ax[2]);
    return 0;
}

static void test_vicon_segment_axes_give_back_vicon_angles(void **state)
{
    (void)state;
    TD_REQUIRE();
    static const struct {
        const char *prox, *dist, *angles;
        solver_angle_joint j;
        int side, ncomp;
    } J[] = {
        {"PEL", "LFE", "LHipAngles", SOLVER_ANGLE_HIP, -1, 3},
        {"PEL", "RFE", "RHipAngles", SOLVER_ANGLE_HIP, 1, 3},
        {"LFE", "LTI", "LKneeAngles", SOLVER_ANGLE_KNEE, -1, 3},
        {"RFE", "RTI", "RKneeAngles", SOLVER_ANGLE_KNEE, 1, 3},
        {"LTI", "LFO", "LAnkleAngles", SOLVER_ANGLE_ANKLE, -1, 3},
        {"RTI", "RFO", "RAnkleAngles", SOLVER_ANGLE_ANKLE, 1, 3},
        {"LHU", "LRA", "LElbowAngles", SOLVER_ANGLE_ELBOW, -1, 1},
        {"RHU", "RRA", "RElbowAngles", SOLVER_ANGLE_ELBOW, 1, 1},
    };
    static const char *const trials[] = {"c3d/pyCGM/Movement_trial.c3d",
                                         "c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d"};
    for (size_t ti = 0; ti < sizeof trials / sizeof *trials; ti++) {
        proto_trial *t = load_trial(trials[ti]);
        fprintf(stderr, "  %s: worst |ours - Vicon| from Vicon's axes (deg):", trials[ti]);
        for (size_t k = 0; k < sizeof J / sizeof *J; k++) {
            long ap = proto_trial_point_find(t, NULL, J[k].angles);
            assert_true(ap >= 0);
            double worst = 0;
            size_t n = 0;
            for (size_t f = 0; f < t->nframes; f++) {
                double Ap[9], Ad[9], d[3];
                const float *v = proto_trial_xyz(t, f, (size_t)ap);
                if (vicon_axes(t, J[k].prox, f, Ap) || vicon_axes(t, J[k].dist, f, Ad) ||
                    !isfinite(v[0]))
                    continue;
                assert_int_equal(solver_angles_pig(J[k].j, J[k].side, Ap, Ad, d), 0);
                for (int c = 0; c < J[k].ncomp; c++) {
                    double e = fabs(d[c] - v[c]);
                    if (e > 180)
                        e = 360 - e;
                    if (e > worst)
                        worst = e;
                }
                n++;
            }
            fprintf(stderr, " %s %.3f (%zu)", J[k].angles, worst, n);
            assert_true(n > t->nframes / 2);
            /* reached: < 0.0005 deg (float storage of the O/A/L/P points) */
            assert_true(worst < 0.005);
        }
        fprintf(stderr, "\n");
        proto_trial_free(t);
    }
}

/* Knee flexion of our bones (calibrated on the static, solved frame by frame
 * in local mode) against Vicon's. */
static void knee_flexion_rms(const char *stat, double diam, const char *dyn, double rms[2],
                             double mean[2])
{
    char out[96], trial[512], dstr[32];
    snprintf(out, sizeof out, "/tmp/test_angles_%d.json", (int)getpid());
    char *argv[12];
    int argc = 0;
    argv[argc++] = "calibrate";
    argv[argc++] = "static";
    argv[argc++] = (char *)td_path(trial, sizeof trial, stat);
    argv[argc++] = "--quiet";
    if (diam > 0) {
        snprintf(dstr, sizeof dstr, "%g", diam);
        argv[argc++] = "--marker-diameter";
        argv[argc++] = dstr;
    }
    argv[argc++] = "--model";
    argv[argc++] = "configs/models/pig_fullbody.json";
    argv[argc++] = "-o";
    argv[argc++] = out;
    argv[argc] = NULL;
    assert_int_equal(cmd_calibrate(argc, argv), 0);
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(out, &s), 0);
    remove(out);
    proto_trial *t = load_trial(dyn);
    solver *sv = NULL;
    assert_int_equal(solver_new(s, &sv), 0);
    double *xyz = calloc(3 * s->nmarkers, sizeof *xyz);
    long *map = calloc(s->nmarkers, sizeof *map);
    solver_pose *P = calloc(s->nbones, sizeof *P);
    assert_non_null(xyz);
    assert_non_null(map);
    assert_non_null(P);
    for (size_t m = 0; m < s->nmarkers; m++)
        map[m] = proto_trial_point_find(t, NULL, s->markers[m].name);
    int pb[2], db[2];
    long va[2];
    for (int i = 0; i < 2; i++) {
        assert_int_equal(solver_angles_find(s, SOLVER_ANGLE_KNEE, i ? 1 : -1, &pb[i], &db[i]), 0);
        va[i] = proto_trial_point_find(t, NULL, i ? "RKneeAngles" : "LKneeAngles");
        assert_true(va[i] >= 0);
    }
    double ss[2] = {0, 0}, sm[2] = {0, 0};
    size_t n[2] = {0, 0};
    for (size_t f = 0; f < t->nframes; f++) {
        for (size_t m = 0; m < s->nmarkers; m++) {
            const float *x = map[m] >= 0 ? proto_trial_xyz(t, f, (size_t)map[m]) : NULL;
            for (int k = 0; k < 3; k++)
                xyz[3 * m + k] = x ? x[k] : NAN;
        }
        assert_int_equal(solver_solve(sv, xyz, (double)f / t->rate, P, NULL), 0);
        for (int i = 0; i < 2; i++) {
            const float *v = proto_trial_xyz(t, f, (size_t)va[i]);
            if (!isfinite(v[0]) || P[pb[i]].state != SOLVER_TRACKED ||
                P[db[i]].state != SOLVER_TRACKED)
                continue;
            double d[3];
            assert_int_equal(
                solver_angles_bones(SOLVER_ANGLE_KNEE, i ? 1 : -1, P[pb[i]].q, P[db[i]].q, d), 0);
            double e = d[0] - v[0];
            ss[i] += e * e;
            sm[i] += e;
            n[i]++;
        }
    }
    for (int i = 0; i < 2; i++) {
        assert_true(n[i] > t->nframes / 2);
        rms[i] = sqrt(ss[i] / (double)n[i]);
        mean[i] = sm[i] / (double)n[i];
    }
    fprintf(stderr,
            "  %s: knee flexion - Vicon RMS L %.2f R %.2f deg (mean L %+.2f R %+.2f), %zu frames\n",
            dyn, rms[0], rms[1], mean[0], mean[1], n[0]);
    free(xyz);
    free(map);
    free(P);
    solver_free(sv);
    proto_trial_free(t);
    solver_subject_free(s);
}

static void test_knee_flexion_of_solved_bones_follows_vicon(void **state)
{
    (void)state;
    TD_REQUIRE();
    double rms[2], mean[2];
    knee_flexion_rms("c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d", 16,
                     "c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d", rms, mean);
    /* reached: 0.21 / 0.26 deg RMS (local mode); the goal is 2 deg */
    assert_true(rms[0] < 0.4);
    assert_true(rms[1] < 0.4);
    knee_flexion_rms("c3d/pyCGM/Static_trial.c3d", 0, "c3d/pyCGM/Movement_trial.c3d", rms, mean);
    /* reached: 0.42 / 0.72 deg (Vicon re-applies its knee rule on the moving
     * thigh wand every frame; a calibrated femur does not) */
    assert_true(rms[0] < 0.8);
    assert_true(rms[1] < 1.0);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_pure_flexion_has_plug_in_gait_signs),
        cmocka_unit_test(test_abduction_and_rotation_signs_mirror_between_sides),
        cmocka_unit_test(test_combined_rotation_is_the_y_x_z_cardan_sequence),
        cmocka_unit_test(test_ankle_counts_from_the_foot_at_right_angles),
        cmocka_unit_test(test_bad_input_is_refused_without_output),
        cmocka_unit_test(test_joints_are_found_by_opensim_bone_names),
        cmocka_unit_test(test_vicon_segment_axes_give_back_vicon_angles),
        cmocka_unit_test(test_knee_flexion_of_solved_bones_follows_vicon),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
