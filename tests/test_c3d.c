/* test_c3d.c - C3D/TRC readers and the C3D writer: every real file under
 * the data folder, the six encodings of c3d.org sample01, missing-sample
 * rules, prefixes, events, hand-made corruptions, every truncation and
 * seeded random byte damage, and writer round trips. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "protocol/trial.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

/* ---- helpers ---- */

static void assert_near(double a, double b, double tol, const char *what)
{
    if (!(fabs(a - b) <= tol)) {
        fprintf(stderr, "%s: %.6f vs %.6f (tolerance %g)\n", what, a, b, tol);
        fail();
    }
}

static proto_trial *load(const char *rel)
{
    size_t len;
    uint8_t *b = (uint8_t *)tu_slurp(td_dir(), rel, &len);
    proto_trial *t = NULL;
    proto_error e;
    memset(&e, 0, sizeof e);
    int rc = proto_trial_read(b, len, 0, &t, &e);
    if (rc != 0)
        fprintf(stderr, "%s: byte %ld line %ld: %s\n", rel, e.offset, e.line, e.msg);
    assert_int_equal(rc, 0);
    free(b);
    return t;
}

static size_t count_missing(const proto_trial *t)
{
    size_t n = 0;
    for (size_t i = 0; i < t->nframes * t->npoints; i++)
        n += isnan(t->xyz[3 * i]) != 0;
    return n;
}

static size_t count_kind(const proto_trial *t, proto_point_kind k)
{
    size_t n = 0;
    for (size_t i = 0; i < t->npoints; i++)
        n += t->kinds[i] == k;
    return n;
}

/* ---- every real file ---- */

typedef struct file_fact {
    const char *rel;
    int processor;
    bool is_float;
    double rate;
    long first;
    size_t nframes, npoints;
    int label_width; /* POINT:LABELS dims[0], 0 for TRC */
    const char *units;
    size_t nevents, analog;
    const char *marker; /* a point and its coordinates at frame index fi */
    size_t fi;
    double x, y, z;
    size_t missing; /* NaN samples over the whole file */
} file_fact;

/* Figures from SOURCES.md (rate, frames, first frame, points, label width,
 * units, processor, events, analog); coordinates printed once by this
 * reader and cross-checked: sample01 agrees across six encodings, tennis
 * agrees with its _nan and 2players copies, gait-pig LASI is within 6 mm
 * of gait-raw LASI, TRC values equal the text. */
static const file_fact facts[] = {
    {"c3d/BTKData/FunctionalStatic.c3d", 85, 1, 120, 16, 655, 116, 30, "mm", 0, 36, "LASI", 0,
     596.881, 669.851, 927.962, 20960},
    {"c3d/BTKData/FunctionalWalk.c3d", 84, 1, 120, 480, 438, 146, 21, "mm", 11, 36, "LASI", 0,
     -1686.453, 697.767, 900.730, 16671},
    {"c3d/BTKData/PiG_Calibration-FlatFoot-Full.c3d", 84, 1, 100, 30, 94, 137, 30, "mm", 0, 38,
     "LASI", 0, 13.406, 163.245, 909.362, 0},
    {"c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d", 84, 1, 100, 148, 315, 193, 21, "mm", 12, 38,
     "LASI", 0, -1923.979, 372.746, 900.998, 6048},
    {"c3d/BTKData/shd01.c3d", 84, 1, 250, 91, 237, 27, 16, "mm", 0, 6, "LASI", 0, 472.082, 404.324,
     1019.924, 0},
    {"c3d/c3d.org/sample00/pyCGM2_lower_limb_CGM24_Walking01.c3d", 84, 1, 100, 63, 493, 171, 30,
     "mm", 18, 6, "LASI", 0, 276.517, 3589.433, 953.359, 10563},
    {"c3d/c3d.org/sample01/Eb015pi.c3d", 84, 0, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample01/Eb015pr.c3d", 84, 1, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample01/Eb015si.c3d", 86, 0, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample01/Eb015sr.c3d", 86, 1, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample01/Eb015vi.c3d", 85, 0, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample01/Eb015vr.c3d", 85, 1, 50, 1, 450, 26, 4, "mm", 3, 16, "RFT1", 0, 248.583,
     226.833, 37.417, 226},
    {"c3d/c3d.org/sample03/gait-pig.c3d", 85, 0, 50, 1, 142, 77, 30, "mm", 9, 30, "LASI", 0,
     -307.400, 685.975, 930.279, 2355},
    {"c3d/c3d.org/sample03/gait-raw.c3d", 85, 0, 50, 1, 142, 27, 30, "mm", 0, 30, "LASI", 0,
     -301.627, 683.500, 930.240, 2089},
    {"c3d/c3d.org/sample04/sub_labels.c3d", 85, 0, 60, 1, 333, 114, 30, "mm", 8, 36, "LASI", 6,
     2200.944, 200.518, 723.666, 20815},
    {"c3d/c3d.org/sample32/vicon_zerowire.c3d", 84, 1, 100, 306, 306, 55, 30, "mm", 10, 13, "LASI",
     0, 1839.424, 137.296, 854.721, 4655},
    {"c3d/c3d.org/sample33/bigparlove.c3d", 84, 1, 200, 1, 323, 205, 30, "mm", 0, 30, "Lasi", 0,
     -1267.821, 582.292, 1125.458, 1798},
    {"c3d/kineticstoolkit/kinematics_racing_probing_acromion_R.c3d", 84, 1, 69.5, 1, 140, 41, 18,
     "m", 0, 0, "Probe1", 0, -723.255, 1196.694, 110.039, 2},
    {"c3d/kineticstoolkit/kinematics_racing_probing_medial_epicondyle_R.c3d", 84, 1, 69.5, 1, 140,
     41, 18, "m", 0, 0, "Probe1", 0, -702.243, 707.060, 161.442, 0},
    {"c3d/kineticstoolkit/kinematics_racing_probing_olecrane_R.c3d", 84, 1, 69.5, 1, 140, 41, 18,
     "m", 0, 0, "Probe1", 0, -747.718, 710.835, 136.925, 140},
    {"c3d/kineticstoolkit/kinematics_racing_probing_radial_styloid_R.c3d", 84, 1, 69.5, 1, 140, 41,
     18, "m", 0, 0, "Probe1", 0, -340.478, 732.109, 12.137, 250},
    {"c3d/kineticstoolkit/kinematics_racing_probing_ulnar_styloid_R.c3d", 84, 1, 69.5, 1, 140, 41,
     18, "m", 0, 0, "Probe1", 0, -372.300, 699.870, 95.167, 0},
    {"c3d/kineticstoolkit/kinematics_racing_propulsion.c3d", 84, 1, 69.993, 1, 700, 41, 18, "m", 0,
     0, "WheelchairRearR", 0, -937.529, 846.170, -293.362, 6384},
    {"c3d/kineticstoolkit/kinematics_racing_static.c3d", 84, 1, 69.9, 1, 700, 41, 18, "m", 0, 0,
     "WheelchairRearR", 0, -933.778, 847.671, -291.162, 5883},
    {"c3d/kineticstoolkit/kinematics_tennis_serve.c3d", 84, 1, 50, 1, 1092, 39, 12, "m", 0, 0,
     "LASI", 0, -297.654, 1928.545, 894.852, 0},
    {"c3d/kineticstoolkit/kinematics_tennis_serve_2players.c3d", 84, 1, 50, 52, 599, 78, 12, "m", 0,
     0, "LASI", 0, -292.260, 1947.105, 895.763, 0},
    {"c3d/kineticstoolkit/kinematics_tennis_serve_nan.c3d", 84, 1, 50, 1, 1092, 39, 12, "m", 0, 0,
     "LASI", 0, -297.654, 1928.545, 894.852, 145},
    {"c3d/pyCGM/Movement_trial.c3d", 84, 1, 120, 695, 323, 239, 30, "mm", 0, 69, "LASI", 0,
     1036.808, 56.717, 1696.679, 2735},
    {"c3d/pyCGM/Sample_Static.c3d", 84, 1, 100, 1, 275, 141, 30, "mm", 0, 10, "LASI", 0, 138.629,
     362.258, 1029.949, 0},
    {"c3d/pyCGM/Static_trial.c3d", 84, 1, 120, 1, 498, 179, 30, "mm", 0, 69, "LASI", 0, -588.351,
     427.002, 767.183, 493},
    {"c3d/trc/opensim-models/subject02_running.trc", 0, 1, 60, 1, 600, 41, 0, "mm", 0, 0, "R.ASIS",
     0, 809.009, 1034.518, -64.611, 0},
    {"c3d/trc/opensim-models/subject02_static.trc", 0, 1, 60, 1, 300, 49, 0, "mm", 0, 0, "R.ASIS",
     0, 623.996, 1069.763, 164.409, 0},
};

static void test_every_real_file_matches_its_documented_facts(void **state)
{
    (void)state;
    TD_REQUIRE();
    for (size_t i = 0; i < sizeof facts / sizeof facts[0]; i++) {
        const file_fact *ff = &facts[i];
        proto_trial *t = load(ff->rel);
        fprintf(stderr, "  %s\n", ff->rel);
        assert_string_equal(t->format, ff->processor ? "c3d" : "trc");
        assert_int_equal(t->processor, ff->processor);
        assert_int_equal(t->is_float, ff->is_float);
        assert_near(t->rate, ff->rate, 0.001, "rate");
        assert_int_equal(t->first_frame, ff->first);
        assert_int_equal(t->nframes, ff->nframes);
        assert_int_equal(t->npoints, ff->npoints);
        assert_string_equal(t->units, ff->units);
        assert_near(t->unit_to_mm, strcmp(ff->units, "m") ? 1.0 : 1000.0, 0, "unit_to_mm");
        assert_int_equal(t->nevents, ff->nevents);
        assert_int_equal(t->analog_channels, ff->analog);
        if (ff->label_width) {
            const proto_param *p = proto_trial_param(t, "POINT", "LABELS");
            assert_non_null(p);
            assert_int_equal(p->dims[0], ff->label_width);
        }
        long pi = proto_trial_point_find(t, NULL, ff->marker);
        assert_true(pi >= 0);
        const float *x = proto_trial_xyz(t, ff->fi, (size_t)pi);
        assert_near(x[0], ff->x, 0.0015, "x");
        assert_near(x[1], ff->y, 0.0015, "y");
        assert_near(x[2], ff->z, 0.0015, "z");
        assert_int_equal(count_missing(t), ff->missing);
        for (size_t p = 0; p < t->npoints; p++) {
            assert_non_null(t->labels[p]);
            assert_non_null(t->names[p]);
            assert_non_null(t->subjects[p]);
        }
        proto_trial_free(t);
    }
}

/* ---- sample01: six encodings of one trial ---- */

static void test_sample01_six_encodings_agree_on_every_sample(void **state)
{
    (void)state;
    TD_REQUIRE();
    static const char *const enc[6] = {"pr", "sr", "vr", "pi", "si", "vi"};
    proto_trial *t[6];
    for (int k = 0; k < 6; k++) {
        char rel[80];
        snprintf(rel, sizeof rel, "c3d/c3d.org/sample01/Eb015%s.c3d", enc[k]);
        t[k] = load(rel);
        assert_int_equal(t[k]->nframes, 450);
        assert_int_equal(t[k]->npoints, 26);
        /* 48 labels are stored for 26 used points. */
        const proto_param *lp = proto_trial_param(t[k], "POINT", "LABELS");
        assert_int_equal(lp->dims[1], 48);
        assert_int_equal(t[k]->nevents, 3);
    }
    double q = fabs(t[3]->point_scale) / 2 + 1e-3;
    size_t n = 450 * 26 * 3;
    for (int k = 1; k < 6; k++) {
        double tol_abs = k < 3 ? 0 : q;
        for (size_t i = 0; i < n; i++) {
            float a = t[0]->xyz[i], b = t[k]->xyz[i];
            assert_int_equal(isnan(a) != 0, isnan(b) != 0);
            if (isnan(a))
                continue;
            double tol = tol_abs ? tol_abs : 1e-6 * fmax(1.0, fabs(a));
            assert_near(a, b, tol, enc[k]);
        }
        for (size_t p = 0; p < 26; p++)
            assert_string_equal(t[0]->labels[p], t[k]->labels[p]);
    }
    /* Header events (key 12345 at word 150). */
    static const char *const lab[3] = {"RIC", "RHS", "RTO"};
    static const double tim[3] = {2.72, 5.40, 7.32};
    for (int k = 0; k < 6; k++) {
        for (int e = 0; e < 3; e++) {
            assert_string_equal(t[k]->events[e].label, lab[e]);
            assert_near(t[k]->events[e].time_s, tim[e], 1e-4, "event time");
            assert_true(t[k]->events[e].from_header);
        }
        proto_trial_free(t[k]);
    }
}

/* ---- missing samples ---- */

static void test_dec_real_65535_residual_is_missing(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *t = load("c3d/BTKData/FunctionalStatic.c3d");
    long lfhd = proto_trial_point_find(t, NULL, "LFHD");
    long lasi = proto_trial_point_find(t, NULL, "LASI");
    assert_true(lfhd >= 0 && lasi >= 0);
    /* The raw 4th word of LFHD in frame 0 is the VAX float 65535.0. */
    const proto_param *ds = proto_trial_param(t, "POINT", "DATA_START");
    double block;
    assert_int_equal(proto_param_double(ds, 0, &block), 0);
    size_t len;
    uint8_t *b = (uint8_t *)tu_slurp(td_dir(), "c3d/BTKData/FunctionalStatic.c3d", &len);
    const uint8_t *w = b + ((size_t)block - 1) * 512 + (size_t)lfhd * 16 + 12;
    uint32_t bits =
        (uint32_t)w[2] | (uint32_t)w[3] << 8 | (uint32_t)w[0] << 16 | (uint32_t)w[1] << 24;
    float f;
    memcpy(&f, &bits, sizeof f);
    assert_near(f / 4, 65535.0, 0, "raw residual");
    free(b);
    assert_true(isnan(proto_trial_xyz(t, 0, (size_t)lfhd)[0]));
    assert_near(t->residual[lfhd], -1, 0, "residual");
    assert_false(isnan(proto_trial_xyz(t, 0, (size_t)lasi)[0]));
    assert_true(t->residual[lasi] >= 0);
    proto_trial_free(t);
}

static void test_int_zero_samples_with_zero_residual_are_missing(void **state)
{
    (void)state;
    TD_REQUIRE();
    const char *rel = "c3d/c3d.org/sample03/gait-pig.c3d";
    proto_trial *t = load(rel);
    size_t len;
    uint8_t *b = (uint8_t *)tu_slurp(td_dir(), rel, &len);
    /* Scan the raw DEC int16 data for (0,0,0,0) quadruples independently. */
    const proto_param *ds = proto_trial_param(t, "POINT", "DATA_START");
    double block;
    assert_int_equal(proto_param_double(ds, 0, &block), 0);
    size_t base = ((size_t)block - 1) * 512;
    size_t stride = (t->npoints * 4 + t->analog_channels * t->analog_per_frame) * 2;
    size_t zeros = 0;
    for (size_t f = 0; f < t->nframes; f++)
        for (size_t p = 0; p < t->npoints; p++) {
            const uint8_t *q = b + base + f * stride + p * 8;
            bool z = true;
            for (int k = 0; k < 8; k++)
                z &= q[k] == 0;
            if (z) {
                zeros++;
                assert_true(isnan(proto_trial_xyz(t, f, p)[0]));
            }
        }
    assert_int_equal(zeros, 583);
    free(b);
    proto_trial_free(t);
}

static void test_nan_file_matches_gapless_file_where_present(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *a = load("c3d/kineticstoolkit/kinematics_tennis_serve.c3d");
    proto_trial *b = load("c3d/kineticstoolkit/kinematics_tennis_serve_nan.c3d");
    proto_trial *two = load("c3d/kineticstoolkit/kinematics_tennis_serve_2players.c3d");
    assert_int_equal(a->nframes * a->npoints, b->nframes * b->npoints);
    size_t nan = 0;
    for (size_t i = 0; i < a->nframes * a->npoints * 3; i++) {
        if (isnan(b->xyz[i])) {
            nan++;
            continue;
        }
        assert_near(a->xyz[i], b->xyz[i], 1e-3, "nan file");
    }
    assert_int_equal(nan, 145 * 3);
    /* Units "m" (NUL padded in the OptiTrack file) become mm: frame 52 of
     * the 2-player copy is frame 52 of the original. */
    long pa = proto_trial_point_find(a, "Derrick", "LASI");
    long pt = proto_trial_point_find(two, "Derrick", "LASI");
    assert_true(pa >= 0 && pt >= 0);
    for (int k = 0; k < 3; k++)
        assert_near(proto_trial_xyz(a, 51, (size_t)pa)[k], proto_trial_xyz(two, 0, (size_t)pt)[k],
                    1e-3, "2players");
    const proto_param *u = proto_trial_param(a, "POINT", "UNITS");
    assert_int_equal(u->dims[0], 4);
    assert_memory_equal(u->data, "m\0\0\0", 4);
    proto_trial_free(a);
    proto_trial_free(b);
    proto_trial_free(two);
}

/* ---- prefixes, groups, events, kinds ---- */

static void test_subject_prefixes_are_split(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *t = load("c3d/BTKData/shd01.c3d");
    for (size_t i = 0; i < t->npoints; i++) {
        assert_string_equal(t->subjects[i], "AbcdeFghijk");
        assert_int_equal(strncmp(t->labels[i], "AbcdeFghijk:", 12), 0);
        assert_string_equal(t->names[i], t->labels[i] + 12);
    }
    assert_int_equal(t->nsubjects, 1);
    assert_string_equal(t->subject_names[0], "AbcdeFghijk");
    proto_trial_free(t);

    t = load("c3d/kineticstoolkit/kinematics_tennis_serve_2players.c3d");
    assert_int_equal(t->nsubjects, 2);
    long d = proto_trial_point_find(t, "Derrick", "LASI");
    long v = proto_trial_point_find(t, "Viktor", "LASI");
    assert_true(d >= 0 && v >= 0 && d != v);
    assert_string_equal(t->labels[v], "Viktor:LASI");
    assert_string_equal(t->names[v], "LASI");
    assert_int_equal(proto_trial_point_find(t, NULL, "Viktor:LASI"), v);
    proto_trial_free(t);

    t = load("c3d/c3d.org/sample04/sub_labels.c3d");
    long c7 = proto_trial_point_find(t, "Matt", "C7");
    long h = proto_trial_point_find(t, "", "H");
    assert_true(c7 >= 0 && h >= 0);
    proto_trial_free(t);
}

static void test_bigparlove_duplicate_group_and_data_start_188(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *t = load("c3d/c3d.org/sample33/bigparlove.c3d");
    double ds;
    assert_int_equal(proto_param_double(proto_trial_param(t, "POINT", "DATA_START"), 0, &ds), 0);
    assert_near(ds, 188, 0, "DATA_START");
    size_t n = 0;
    for (size_t i = 0; i < t->nparams; i++)
        n += !strcmp(t->params[i].group, "PROCESSING");
    assert_int_equal(n, 2879);
    assert_non_null(proto_trial_param(t, "processing", "markerdiameter"));
    proto_trial_free(t);
}

static void test_event_group_times_labels_contexts(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *t = load("c3d/BTKData/PiG_Motion-FlatFoot-Full.c3d");
    assert_int_equal(t->nevents, 12);
    assert_string_equal(t->events[0].label, "Foot Strike");
    assert_string_equal(t->events[0].context, "Left");
    assert_near(t->events[0].time_s, 3.05, 1e-4, "t0");
    assert_string_equal(t->events[11].label, "Foot Off");
    assert_string_equal(t->events[11].context, "Right");
    assert_near(t->events[11].time_s, 4.17, 1e-4, "t11");
    for (size_t i = 0; i < 12; i++)
        assert_false(t->events[i].from_header);
    proto_trial_free(t);
}

static void test_point_kinds_from_type_groups(void **state)
{
    (void)state;
    TD_REQUIRE();
    proto_trial *t = load("c3d/pyCGM/Movement_trial.c3d");
    assert_int_equal(count_kind(t, PROTO_POINT_MARKER), 39);
    assert_int_equal(count_kind(t, PROTO_POINT_MODELED), 78);
    assert_int_equal(count_kind(t, PROTO_POINT_ANGLE), 26);
    assert_int_equal(count_kind(t, PROTO_POINT_FORCE), 20);
    assert_int_equal(count_kind(t, PROTO_POINT_MOMENT), 18);
    assert_int_equal(count_kind(t, PROTO_POINT_POWER), 16);
    assert_int_equal(count_kind(t, PROTO_POINT_OTHER), 42); /* *NN */
    assert_int_equal(t->kinds[proto_trial_point_find(t, NULL, "LFEO")], PROTO_POINT_MODELED);
    assert_int_equal(t->kinds[proto_trial_point_find(t, NULL, "CentreOfMass")],
                     PROTO_POINT_MODELED);
    assert_string_equal(t->software, "Vicon Nexus 2.6.1.101432h");
    proto_trial_free(t);
    /* Old DEC file without MODELED_MARKERS: PiG names still classify. */
    t = load("c3d/c3d.org/sample03/gait-pig.c3d");
    assert_int_equal(count_kind(t, PROTO_POINT_MARKER), 13);
    assert_int_equal(count_kind(t, PROTO_POINT_MODELED), 36);
    assert_int_equal(count_kind(t, PROTO_POINT_ANGLE), 10);
    proto_trial_free(t);
}

static void test_analog_read_on_request(void **state)
{
    (void)state;
    TD_REQUIRE();
    size_t len;
    uint8_t *b = (uint8_t *)tu_slurp(td_dir(), "c3d/c3d.org/sample01/Eb015pi.c3d", &len);
    proto_trial *ti = NULL, *tr = NULL;
    assert_int_equal(proto_c3d_read(b, len, PROTO_READ_ANALOG, &ti, NULL), 0);
    free(b);
    b = (uint8_t *)tu_slurp(td_dir(), "c3d/c3d.org/sample01/Eb015pr.c3d", &len);
    assert_int_equal(proto_c3d_read(b, len, PROTO_READ_ANALOG, &tr, NULL), 0);
    free(b);
    assert_int_equal(ti->analog_channels, 16);
    assert_int_equal(ti->analog_per_frame, 4);
    assert_near(ti->analog_rate, 200, 0, "analog rate");
    assert_non_null(ti->analog);
    assert_non_null(ti->analog_labels);
    /* Integer and float encodings of the same samples agree after scaling. */
    size_t n = 450 * 4 * 16;
    double maxd = 0;
    for (size_t i = 0; i < n; i++)
        maxd = fmax(maxd, fabs(ti->analog[i] - tr->analog[i]));
    assert_true(maxd < 1e-3);
    proto_trial_free(ti);
    proto_trial_free(tr);
}

/* ---- TRC ---- */

static int trc_parse(const char *text, proto_trial **t, proto_error *e)
{
    memset(e, 0, sizeof *e);
    return proto_trial_read((const uint8_t *)text, strlen(text), 0, t, e);
}

static void test_trc_units_gaps_and_errors(void **state)
{
    (void)state;
    const char *ok = "PathFileType\t4\t(X/Y/Z)\tx.trc\n"
                     "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataSta"
                     "rtFrame\tOrigNumFrames\n"
                     "100\t100\t2\t2\tm\t100\t7\t2\n"
                     "Frame#\tTime\tA\t\t\tB\t\t\n"
                     "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
                     "\n"
                     "7\t0.00\t0.1\t0.2\t0.3\t\t\t\n"
                     "8\t0.01\t0.4\t0.5\t0.6\t1\t2\t3\r\n";
    proto_trial *t = NULL;
    proto_error e;
    assert_int_equal(trc_parse(ok, &t, &e), 0);
    assert_string_equal(t->format, "trc");
    assert_int_equal(t->nframes, 2);
    assert_int_equal(t->npoints, 2);
    assert_int_equal(t->first_frame, 7);
    assert_near(t->rate, 100, 0, "rate");
    assert_near(proto_trial_xyz(t, 0, 0)[2], 300, 1e-3, "m to mm");
    assert_true(isnan(proto_trial_xyz(t, 0, 1)[0]));
    assert_near(proto_trial_xyz(t, 1, 1)[1], 2000, 1e-3, "B y");
    proto_trial_free(t);

    char bad[1024];
    snprintf(bad, sizeof bad, "%s", ok);
    char *p = strstr(bad, "0.5");
    p[0] = 'x';
    t = (proto_trial *)0x1;
    assert_int_equal(trc_parse(bad, &t, &e), PROTO_EFORMAT);
    assert_ptr_equal(t, (proto_trial *)0x1);
    assert_int_equal(e.line, 8);
    assert_int_equal(e.offset, -1);
    assert_non_null(strstr(e.msg, "not a number"));

    snprintf(bad, sizeof bad, "%s", ok);
    p = strstr(bad, "\t2\tm");
    p[1] = '3';
    assert_int_equal(trc_parse(bad, &t, &e), PROTO_EFORMAT);
    assert_int_equal(e.line, 4);
    assert_non_null(strstr(e.msg, "NumMarkers"));

    assert_int_equal(trc_parse("PathFileType\t4\t(X/Y/Z)\n", &t, &e), PROTO_ETRUNC);
    assert_int_equal(e.line, 2);
    /* Every truncation of the good file returns cleanly. */
    for (size_t n = 0; n < strlen(ok); n++) {
        proto_trial *u = NULL;
        int rc = proto_trial_read((const uint8_t *)ok, n, 0, &u, &e);
        if (rc == 0)
            proto_trial_free(u);
        else
            assert_true(e.msg[0] != '\0');
    }
}

/* ---- writer round trips ---- */

typedef struct synth {
    size_t nf, np;
    char **labels;
    float *xyz;
} synth;

static void synth_make(synth *s, size_t nf, size_t np)
{
    s->nf = nf;
    s->np = np;
    s->labels = calloc(np, sizeof *s->labels);
    s->xyz = malloc(nf * np * 3 * sizeof *s->xyz);
    assert_non_null(s->labels);
    assert_non_null(s->xyz);
    for (size_t p = 0; p < np; p++) {
        s->labels[p] = malloc(16);
        snprintf(s->labels[p], 16, "M%zu", p);
    }
    uint32_t r = 12345;
    for (size_t i = 0; i < nf * np * 3; i++) {
        r = r * 1664525u + 1013904223u;
        s->xyz[i] = (float)((double)(r >> 8) / (1 << 24) * 4000.0 - 2000.0);
    }
    for (size_t i = 0; i < nf * np; i += 7)
        s->xyz[3 * i + (i % 3)] = NAN; /* gaps */
    if (nf * np > 3)
        s->xyz[3] = s->xyz[4] = s->xyz[5] = 0.0f; /* a point exactly at the origin */
}

static void synth_free(synth *s)
{
    for (size_t p = 0; p < s->np; p++)
        free(s->labels[p]);
    free(s->labels);
    free(s->xyz);
}

static uint8_t *write_spec(const synth *s, int proc, bool integer, const char *subject, size_t *len)
{
    proto_c3d_spec spec = {.rate = 120,
                           .first_frame = 40,
                           .nframes = s->nf,
                           .npoints = s->np,
                           .labels = (const char *const *)s->labels,
                           .xyz = s->xyz,
                           .subject = subject,
                           .processor = proc,
                           .integer = integer};
    uint8_t *buf = NULL;
    proto_error e;
    memset(&e, 0, sizeof e);
    assert_int_equal(proto_c3d_write(&spec, &buf, len, &e), 0);
    assert_int_equal(*len % 512, 0);
    return buf;
}

static void check_round_trip(const synth *s, int proc, bool integer)
{
    size_t len;
    uint8_t *buf = write_spec(s, proc, integer, "Alice", &len);
    proto_trial *t = NULL;
    proto_error e;
    assert_int_equal(proto_trial_read(buf, len, 0, &t, &e), 0);
    assert_int_equal(t->processor, proc);
    assert_int_equal(t->is_float, !integer);
    assert_int_equal(t->nframes, s->nf);
    assert_int_equal(t->npoints, s->np);
    assert_int_equal(t->first_frame, 40);
    assert_near(t->rate, 120, 0, "rate");
    assert_string_equal(t->units, "mm");
    assert_int_equal(t->nsubjects, 1);
    assert_string_equal(t->subject_names[0], "Alice");
    assert_string_equal(t->software, "bonecap");
    double tol = integer ? fabs(t->point_scale) / 2 + 1e-4 : 0;
    for (size_t p = 0; p < s->np; p++)
        assert_string_equal(t->labels[p], s->labels[p]);
    for (size_t i = 0; i < s->nf * s->np; i++) {
        const float *a = s->xyz + 3 * i, *b = t->xyz + 3 * i;
        bool gap = isnan(a[0]) || isnan(a[1]) || isnan(a[2]);
        assert_int_equal(gap, isnan(b[0]) != 0);
        assert_near(t->residual[i], gap ? -1 : 0, fabs(t->point_scale) + 1e-6, "residual");
        for (int k = 0; k < 3 && !gap; k++)
            assert_near(a[k], b[k], tol, "coordinate");
    }
    proto_trial_free(t);
    free(buf);
}

static void test_writer_round_trips_all_processors_float_and_int(void **state)
{
    (void)state;
    synth s;
    synth_make(&s, 30, 12);
    for (int proc = 84; proc <= 86; proc++) {
        check_round_trip(&s, proc, false);
        check_round_trip(&s, proc, true);
    }
    synth_free(&s);
    /* Over 255 points: LABELS2 / DESCRIPTIONS2. */
    synth_make(&s, 3, 300);
    for (int proc = 84; proc <= 86; proc++)
        check_round_trip(&s, proc, proc == 85);
    synth_free(&s);
}

static void test_writer_over_65535_frames_uses_trial_fields(void **state)
{
    (void)state;
    synth s;
    synth_make(&s, 70000, 1);
    check_round_trip(&s, 84, false);
    synth_free(&s);
}

static void test_writer_rejects_bad_specs(void **state)
{
    (void)state;
    uint8_t *buf = (uint8_t *)0x1;
    size_t len = 7;
    proto_error e;
    proto_c3d_spec spec = {.rate = 0};
    assert_int_equal(proto_c3d_write(&spec, &buf, &len, &e), PROTO_EINVAL);
    spec.rate = 100;
    spec.processor = 83;
    assert_int_equal(proto_c3d_write(&spec, &buf, &len, &e), PROTO_EINVAL);
    spec.processor = 0;
    spec.npoints = 1;
    assert_int_equal(proto_c3d_write(&spec, &buf, &len, &e), PROTO_EINVAL);
    assert_ptr_equal(buf, (uint8_t *)0x1);
    assert_int_equal(len, 7);
    assert_true(e.msg[0] != '\0');
}

/* ---- corruption ---- */

/* Reads buf and checks the contract: success, or a negative code with a
 * message, an offset inside the input and *out untouched. */
static int read_checked(const uint8_t *buf, size_t len)
{
    proto_trial *t = (proto_trial *)0x1;
    proto_error e;
    memset(&e, 0, sizeof e);
    int rc = proto_trial_read(buf, len, PROTO_READ_ANALOG, &t, &e);
    if (rc == 0) {
        assert_ptr_not_equal(t, (proto_trial *)0x1);
        proto_trial_free(t);
        return 0;
    }
    assert_true(rc < 0);
    assert_ptr_equal(t, (proto_trial *)0x1);
    assert_true(e.msg[0] != '\0');
    assert_true(e.offset >= -1 && e.offset <= (long)len);
    return rc;
}

static size_t find_param_from(const uint8_t *buf, size_t len, const char *name, size_t from)
{
    size_t n = strlen(name);
    for (size_t i = from; i + n < len; i++)
        if ((size_t)buf[i] == n && !memcmp(buf + i + 2, name, n))
            return i;
    fail_msg("parameter %s not found", name);
    return 0;
}

static size_t find_param(const uint8_t *buf, size_t len, const char *name)
{
    return find_param_from(buf, len, name, 514);
}

static void test_every_truncation_of_a_written_file_fails_cleanly(void **state)
{
    (void)state;
    synth s;
    synth_make(&s, 10, 5);
    for (int proc = 84; proc <= 86; proc++) {
        size_t len;
        uint8_t *buf = write_spec(&s, proc, proc == 86, "Bob", &len);
        for (size_t n = 0; n < len; n++) {
            uint8_t *cut = malloc(n ? n : 1);
            memcpy(cut, buf, n);
            int rc = read_checked(cut, n);
            /* The data section is needed whole. */
            if (n < len - 511)
                assert_true(rc < 0);
            free(cut);
        }
        free(buf);
    }
    synth_free(&s);
}

static void test_truncations_of_a_real_file_fail_cleanly(void **state)
{
    (void)state;
    TD_REQUIRE();
    size_t len;
    uint8_t *b = (uint8_t *)tu_slurp(
        td_dir(), "c3d/kineticstoolkit/kinematics_racing_probing_ulnar_styloid_R.c3d", &len);
    size_t data = 0;
    for (size_t n = 0; n < len; n += n < 8192 ? 1 : 509) {
        uint8_t *cut = malloc(n ? n : 1);
        memcpy(cut, b, n);
        if (read_checked(cut, n) == 0 && !data)
            data = n;
        free(cut);
    }
    /* Nothing parses before the data section is complete. */
    assert_true(data == 0 || data > 8192);
    assert_int_equal(read_checked(b, len), 0);
    free(b);
}

static void test_random_byte_damage_never_crashes(void **state)
{
    (void)state;
    TD_REQUIRE();
    size_t len;
    uint8_t *orig = (uint8_t *)tu_slurp(td_dir(), "c3d/c3d.org/sample01/Eb015vi.c3d", &len);
    uint8_t *b = malloc(len);
    uint32_t r = 0x9e3779b9u;
    size_t fails = 0;
    for (int it = 0; it < 1500; it++) {
        memcpy(b, orig, len);
        int nhits = 1 + it % 4;
        for (int h = 0; h < nhits; h++) {
            r ^= r << 13;
            r ^= r >> 17;
            r ^= r << 5;
            /* Mostly header and parameters (first 6 KB), sometimes data. */
            size_t pos = (r >> 8) % (it % 5 == 0 ? len : 6144);
            uint8_t v = (uint8_t)r;
            b[pos] = (it & 1) ? (uint8_t)(b[pos] ^ (1u << (v & 7))) : v;
        }
        fails += read_checked(b, len) < 0;
    }
    fprintf(stderr, "  %zu of 1500 damaged files rejected\n", fails);
    free(b);
    free(orig);
}

static void test_hand_made_corruptions_report_offset_and_cause(void **state)
{
    (void)state;
    synth s;
    synth_make(&s, 4, 3);
    size_t len;
    uint8_t *good = write_spec(&s, 84, false, NULL, &len);
    uint8_t *b = malloc(len);
    proto_trial *t = NULL;
    proto_error e;

#define RESET() memcpy(b, good, len)
#define EXPECT(code, needle)                                                                       \
    do {                                                                                           \
        memset(&e, 0, sizeof e);                                                                   \
        t = (proto_trial *)0x1;                                                                    \
        assert_int_equal(proto_c3d_read(b, len, 0, &t, &e), code);                                 \
        assert_ptr_equal(t, (proto_trial *)0x1);                                                   \
        if (!strstr(e.msg, needle))                                                                \
            fail_msg("message '%s' lacks '%s'", e.msg, needle);                                    \
    } while (0)

    /* DATA_START past the end of the file (header and parameter). */
    RESET();
    size_t ds = find_param(b, len, "DATA_START") + 2 + 10 + 2 + 2;
    b[ds] = 0x60;
    b[ds + 1] = 0xea;
    b[16] = 0x60;
    b[17] = 0xea;
    EXPECT(PROTO_ETRUNC, "past the end");
    assert_int_equal(e.offset, (long)len);

    /* Absurd POINT:USED. */
    RESET();
    size_t used = find_param(b, len, "USED") + 2 + 4 + 2 + 2;
    b[used] = 0x30;
    b[used + 1] = 0x75;
    EXPECT(PROTO_ETRUNC, "data section needs");

    /* Negative number of dimensions. */
    RESET();
    size_t lab = find_param(b, len, "LABELS");
    b[lab + 2 + 6 + 2 + 1] = 0xff;
    EXPECT(PROTO_EFORMAT, "dimensions");
    assert_int_equal(e.offset, (long)(lab + 2 + 6 + 2 + 1));

    /* Label dims far larger than the section. */
    RESET();
    b[lab + 2 + 6 + 2 + 2] = 200;
    b[lab + 2 + 6 + 2 + 3] = 250;
    EXPECT(PROTO_ETRUNC, "dims 200x250 exceed section end (byte 1024)");
    assert_int_equal(e.offset, (long)(lab + 2 + 6 + 2));

    /* A chain pointing backwards is an error; a 0 link ends the chain. */
    RESET();
    size_t link = used - 4;
    b[link] = 0xf0;
    b[link + 1] = 0xff;
    EXPECT(PROTO_EFORMAT, "loops");
    RESET();
    b[link] = 0;
    b[link + 1] = 0;
    memset(&e, 0, sizeof e);
    assert_int_equal(proto_c3d_read(b, len, 0, &t, &e), 0); /* header fallbacks */
    proto_trial_free(t);

    /* Fewer labels than points: the rest are named *N. */
    RESET();
    b[lab + 2 + 6 + 2 + 3] = 1;
    memset(&e, 0, sizeof e);
    assert_int_equal(proto_c3d_read(b, len, 0, &t, &e), 0);
    assert_string_equal(t->labels[0], "M0");
    assert_string_equal(t->labels[2], "*2");
    assert_int_equal(t->kinds[2], PROTO_POINT_OTHER);
    proto_trial_free(t);

    /* ANALOG:USED that does not divide header word 3 (found by the fuzzer:
     * the analog walk once ran past the frame the layout check covered). */
    RESET();
    size_t aused = find_param_from(b, len, "USED", used + 4) + 2 + 4 + 2 + 2;
    b[aused] = 2;
    b[4] = 1;
    /* Cut exactly where 4 frames of 12 + 1 words end, so an overrun is
     * outside the allocation (ASan, valgrind). */
    size_t cut = 1024 + 4 * (12 + 1) * 4;
    uint8_t *exact = malloc(cut);
    memcpy(exact, b, cut);
    assert_int_equal(read_checked(exact, cut), PROTO_ETRUNC);
    free(exact);
    b[4] = 3;
    read_checked(b, len);

    /* Unknown processor, bad type, zero parameter pointer, no magic. */
    RESET();
    b[515] = 99;
    EXPECT(PROTO_EUNSUP, "processor");
    assert_int_equal(e.offset, 515);
    RESET();
    b[lab + 2 + 6 + 2] = 3;
    EXPECT(PROTO_EFORMAT, "invalid type 3");
    RESET();
    b[0] = 0;
    EXPECT(PROTO_EFORMAT, "pointer");
    RESET();
    b[1] = 0x51;
    memset(&e, 0, sizeof e);
    assert_int_equal(proto_trial_read(b, len, 0, &t, &e), PROTO_EFORMAT);
    assert_non_null(strstr(e.msg, "neither"));

    free(b);
    free(good);
    synth_free(&s);
#undef RESET
#undef EXPECT
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_every_real_file_matches_its_documented_facts),
        cmocka_unit_test(test_sample01_six_encodings_agree_on_every_sample),
        cmocka_unit_test(test_dec_real_65535_residual_is_missing),
        cmocka_unit_test(test_int_zero_samples_with_zero_residual_are_missing),
        cmocka_unit_test(test_nan_file_matches_gapless_file_where_present),
        cmocka_unit_test(test_subject_prefixes_are_split),
        cmocka_unit_test(test_bigparlove_duplicate_group_and_data_start_188),
        cmocka_unit_test(test_event_group_times_labels_contexts),
        cmocka_unit_test(test_point_kinds_from_type_groups),
        cmocka_unit_test(test_analog_read_on_request),
        cmocka_unit_test(test_trc_units_gaps_and_errors),
        cmocka_unit_test(test_writer_round_trips_all_processors_float_and_int),
        cmocka_unit_test(test_writer_over_65535_frames_uses_trial_fields),
        cmocka_unit_test(test_writer_rejects_bad_specs),
        cmocka_unit_test(test_every_truncation_of_a_written_file_fails_cleanly),
        cmocka_unit_test(test_truncations_of_a_real_file_fail_cleanly),
        cmocka_unit_test(test_random_byte_damage_never_crashes),
        cmocka_unit_test(test_hand_made_corruptions_report_offset_and_cause),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
