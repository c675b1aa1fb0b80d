/* test_calib_mri.c - `bonecap calibrate mri`: the OpenSim model reader on the
 * real Hamner model, the markers.json / seeds.json reader (good files and
 * errors with line:column and JSON path), and the whole pipeline end to end
 * on the forearm phantom: volume -> labels -> meshes -> fitted generic bones
 * -> markers -> subject -> solve. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <jansson.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/markers_json.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "clients/osim.h"
#include "solver/phantom.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define HAMNER "bones/opensim_hamner/FullBodyModel_Hamner2010_v2_0.osim"

#define assert_near(a, b, tol) assert_near_(a, b, tol, #a, __FILE__, __LINE__)
static void assert_near_(double a, double b, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(a - b) <= tol)) {
        print_error("%s = %.17g, expected %.17g (tolerance %g)\n", what, a, b, tol);
        _fail(file, line);
    }
}

/* ---- the OpenSim reader ---- */

static osim_model *load_hamner(void)
{
    char path[512];
    size_t len;
    char *buf = tu_slurp(td_dir(), HAMNER, &len);
    td_path(path, sizeof path, HAMNER);
    osim_model *m = NULL;
    char err[200] = "";
    int rc = osim_parse(buf, len, &m, err, sizeof err);
    free(buf);
    if (rc != 0)
        print_error("%s: %s\n", path, err);
    assert_int_equal(rc, 0);
    return m;
}

static void test_osim_reads_the_hamner_bodies_and_meshes(void **state)
{
    TD_REQUIRE();
    osim_model *m = load_hamner();
    assert_near(m->length_scale, 1000, 0);
    assert_int_equal(m->nbodies, 20);
    assert_int_equal(m->njoints, 20);
    int f = osim_body_find(m, "femur_r");
    assert_true(f >= 0);
    assert_int_equal(m->bodies[f].nmeshes, 1);
    assert_string_equal(m->bodies[f].meshes[0].file, "femur_r.vtp");
    assert_near(m->bodies[f].meshes[0].scale[0], 1, 0);
    int p = osim_body_find(m, "pelvis");
    assert_int_equal(m->bodies[p].nmeshes, 3);
    assert_string_equal(m->bodies[p].meshes[1].file, "pelvis.vtp");
    int h = osim_body_find(m, "hand_r");
    assert_true(m->bodies[h].nmeshes > 20);
    /* The hand's bones are scaled 0.85; the body frame's own 0.2 axes are not a mesh. */
    assert_near(m->bodies[h].meshes[0].scale[1], 0.85, 1e-12);
    assert_int_equal(osim_body_find(m, "no_such_bone"), -1);
    osim_free(m);
}

static void test_osim_joints_place_hip_knee_and_the_arm(void **state)
{
    TD_REQUIRE();
    osim_model *m = load_hamner();
    int pel = osim_body_find(m, "pelvis"), fem = osim_body_find(m, "femur_r");
    int tib = osim_body_find(m, "tibia_r");
    const osim_joint *hip = osim_parent_joint(m, fem);
    assert_non_null(hip);
    assert_string_equal(hip->name, "hip_r");
    assert_string_equal(hip->type, "CustomJoint");
    assert_int_equal(hip->parent, pel);
    assert_near(hip->loc_parent[0], -0.0707, 1e-12);
    assert_near(hip->loc_parent[1], -0.0661, 1e-12);
    assert_near(hip->loc_parent[2], 0.0835, 1e-12);
    assert_near(vm_norm(hip->loc_child), 0, 0);
    /* The knee sits where the SimmSplines of knee_angle_r put it at 0 rad:
     * x between the knots -0.0031 (at -0.1745) and -0.005227 (at 0.1973),
     * y between -0.3966 and -0.395264. */
    const osim_joint *knee = osim_parent_joint(m, tib);
    assert_string_equal(knee->name, "knee_r");
    assert_int_equal(knee->parent, fem);
    assert_true(knee->loc_parent[0] < -0.0031 && knee->loc_parent[0] > -0.005227);
    assert_true(knee->loc_parent[1] < -0.395264 && knee->loc_parent[1] > -0.3966);
    assert_near(knee->loc_parent[2], 0, 1e-15);
    double d[3];
    int child;
    assert_int_equal(osim_distal(m, fem, d, &child), 0);
    assert_int_equal(child, tib);
    assert_near(d[1], knee->loc_parent[1], 1e-15);
    /* The ulna ends at the wrist: through the radius to the hand. */
    int ul = osim_body_find(m, "ulna_r"), hand = osim_body_find(m, "hand_r");
    assert_int_equal(osim_distal(m, ul, d, &child), 0);
    assert_int_equal(child, hand);
    assert_near(d[0], -0.006727 - 0.008797, 1e-9);
    assert_near(d[1], -0.013007 - 0.235841, 1e-9);
    assert_near(d[2], 0.026083 + 0.01361, 1e-9);
    int hum = osim_body_find(m, "humerus_r");
    assert_int_equal(osim_distal(m, hum, d, &child), 0);
    assert_int_equal(child, ul);
    assert_near(d[1], -0.286273, 1e-12);
    /* Not an ancestor: no transform. */
    double R[9], t[3];
    assert_int_equal(osim_body_in(m, tib, fem, R, t), -1);
    assert_int_equal(osim_distal(m, hand, d, NULL), -1);
    osim_free(m);
}

static void test_osim_rejects_broken_and_foreign_xml(void **state)
{
    osim_model *m = NULL;
    char err[200];
    const char *bad = "<OpenSimDocument><Model><BodySet><objects><Body name=\"a\">";
    assert_int_equal(osim_parse(bad, strlen(bad), &m, err, sizeof err), -1);
    assert_null(m);
    assert_non_null(strstr(err, "line 1"));
    const char *foreign = "<svg><g/></svg>";
    assert_int_equal(osim_parse(foreign, strlen(foreign), &m, err, sizeof err), -1);
    assert_non_null(strstr(err, "not an OpenSim 4 model"));
    const char *dangling =
        "<OpenSimDocument><Model><BodySet><objects><Body name=\"a\"/></objects></BodySet>"
        "<JointSet><objects><WeldJoint name=\"w\"><socket_parent_frame>p</socket_parent_frame>"
        "<socket_child_frame>c</socket_child_frame><frames><PhysicalOffsetFrame name=\"c\">"
        "<socket_parent>/bodyset/a</socket_parent><translation>0 0 0</translation>"
        "</PhysicalOffsetFrame></frames></WeldJoint></objects></JointSet></Model>"
        "</OpenSimDocument>";
    assert_int_equal(osim_parse(dangling, strlen(dangling), &m, err, sizeof err), -1);
    assert_string_equal(err, "joint w: parent frame 'p' not found in its <frames>");
    const char *badnum = "<OpenSimDocument><Model><BodySet><objects><Body name=\"a\">"
                         "<attached_geometry><Mesh><scale_factors>1 x 1</scale_factors>"
                         "</Mesh></attached_geometry></Body></objects></BodySet></Model>"
                         "</OpenSimDocument>";
    assert_int_equal(osim_parse(badnum, strlen(badnum), &m, err, sizeof err), -1);
    assert_string_equal(err, "line 1: <scale_factors> needs 3 numbers");
    assert_null(m);
}

/* ---- markers.json and seeds.json ---- */

static void test_markers_json_reads_mm_and_m(void **state)
{
    const char *mm = "{\"units\": \"mm\", \"markers\": [\n"
                     "  {\"name\": \"RELB\", \"p\": [1, 2.5, -3], \"diameter_mm\": 8},\n"
                     "  {\"name\": \"RWRA\", \"p\": [4, 5, 6], \"fit_rms_mm\": 0.25, \"bone\": "
                     "\"radius_r\"}]}";
    cli_marker *m = NULL;
    size_t n = 0;
    solver_error e;
    assert_int_equal(cli_markers_parse(mm, strlen(mm), "x", &m, &n, &e), 0);
    assert_int_equal(n, 2);
    assert_string_equal(m[0].name, "RELB");
    assert_near(m[0].p[1], 2.5, 0);
    assert_near(m[0].diameter_mm, 8, 0);
    assert_true(isnan(m[0].fit_rms_mm));
    assert_near(m[1].fit_rms_mm, 0.25, 0);
    /* Round trip through the writer. */
    char *txt = cli_markers_dump(m, n);
    assert_non_null(txt);
    cli_marker *m2 = NULL;
    size_t n2 = 0;
    assert_int_equal(cli_markers_parse(txt, strlen(txt), "dump", &m2, &n2, &e), 0);
    assert_int_equal(n2, 2);
    assert_memory_equal(m2[1].p, m[1].p, sizeof m[1].p);
    assert_true(isnan(m2[1].diameter_mm));
    free(txt);
    free(m2);
    free(m);
    const char *metres = "{\"units\": \"m\", \"markers\": [{\"name\": \"A\", \"p\": [0.1, 0.2, "
                         "-0.003]}]}";
    assert_int_equal(cli_markers_parse(metres, strlen(metres), "x", &m, &n, &e), 0);
    assert_near(m[0].p[0], 100, 1e-12);
    assert_near(m[0].p[2], -3, 1e-12);
    free(m);
    const char *empty = "{\"markers\": []}";
    m = (cli_marker *)&e; /* an empty list gives NULL, not the old pointer */
    assert_int_equal(cli_markers_parse(empty, strlen(empty), "x", &m, &n, &e), 0);
    assert_int_equal(n, 0);
    assert_null(m);
}

static void test_seeds_json_reads_world_and_voxel_seeds(void **state)
{
    const char *txt = "{\"units\": \"m\", \"seeds\": [\n"
                      "  {\"name\": \"femur_r\", \"p\": [0.01, 0.02, 0.03]},\n"
                      "  {\"name\": \"tibia_r\", \"voxel\": [10, 20.5, 30], \"method\": "
                      "\"shell\"}]}";
    cli_seed *s = NULL;
    size_t n = 0;
    solver_error e;
    assert_int_equal(cli_seeds_parse(txt, strlen(txt), "s", &s, &n, &e), 0);
    assert_int_equal(n, 2);
    assert_false(s[0].has_voxel);
    assert_near(s[0].p[2], 30, 1e-12);
    assert_string_equal(s[0].method, "auto");
    assert_true(s[1].has_voxel);
    assert_near(s[1].voxel[1], 20.5, 0); /* voxel indices are not scaled */
    assert_string_equal(s[1].method, "shell");
    char *dump = cli_seeds_dump(s, n);
    assert_non_null(strstr(dump, "\"voxel\""));
    assert_non_null(strstr(dump, "\"shell\""));
    free(dump);
    free(s);
}

/* A name repeated in seeds.json is another seed of the same bone: read in
 * file order, not refused; markers.json still refuses it (bad cases below). */
static void test_seeds_json_reads_several_seeds_of_one_bone(void **state)
{
    const char *txt = "{\"seeds\": [\n"
                      "  {\"name\": \"humerus_r\", \"p\": [1, 2, 3]},\n"
                      "  {\"name\": \"ulna_r\", \"p\": [4, 5, 6]},\n"
                      "  {\"name\": \"humerus_r\", \"voxel\": [7, 8, 9]}]}";
    cli_seed *s = NULL;
    size_t n = 0;
    solver_error e;
    memset(&e, 0, sizeof e);
    int rc = cli_seeds_parse(txt, strlen(txt), "s", &s, &n, &e);
    if (rc != 0)
        fail_msg("rc %d %d:%d %s: %s", rc, e.line, e.column, e.path, e.msg);
    assert_int_equal(n, 3);
    assert_string_equal(s[0].name, "humerus_r");
    assert_string_equal(s[2].name, "humerus_r");
    assert_false(s[0].has_voxel);
    assert_true(s[2].has_voxel);
    assert_near(s[2].voxel[2], 9, 0);
    /* Dumped and read back, both seeds are kept. */
    char *dump = cli_seeds_dump(s, n);
    cli_seed *s2 = NULL;
    size_t n2 = 0;
    assert_int_equal(cli_seeds_parse(dump, strlen(dump), "dump", &s2, &n2, &e), 0);
    assert_int_equal(n2, 3);
    assert_string_equal(s2[2].name, "humerus_r");
    assert_near(s2[2].voxel[0], 7, 0);
    free(s2);
    free(dump);
    free(s);
}

typedef struct bad_case {
    const char *text;
    int rc, line, col;
    const char *path, *msg;
} bad_case;

static void check_bad(const bad_case *b, bool seeds)
{
    solver_error e;
    cli_marker *m = (cli_marker *)0x1;
    cli_seed *s = (cli_seed *)0x1;
    size_t n = 77;
    int rc = seeds ? cli_seeds_parse(b->text, strlen(b->text), "f.json", &s, &n, &e)
                   : cli_markers_parse(b->text, strlen(b->text), "f.json", &m, &n, &e);
    if (rc != b->rc || e.line != b->line || e.column != b->col || strcmp(e.path, b->path) ||
        !strstr(e.msg, b->msg))
        fail_msg("%s\n-> rc %d %d:%d %s: %s (expected rc %d %d:%d %s: %s)", b->text, rc, e.line,
                 e.column, e.path, e.msg, b->rc, b->line, b->col, b->path, b->msg);
    assert_string_equal(e.source, "f.json");
    assert_int_equal(n, 77); /* outputs untouched */
    assert_ptr_equal(m, (cli_marker *)0x1);
    assert_ptr_equal(s, (cli_seed *)0x1);
}

static void test_markers_json_errors_name_line_column_and_path(void **state)
{
    static const bad_case cases[] = {
        {"{\"markers\": [\n  {\"name\": \"A\", \"p\": [1, 2,]}]}", SOLVER_EPARSE, 2, 28, "$",
         "unexpected token"},
        {"[1, 2]", SOLVER_ESCHEMA, 1, 1, "$", "expected an object"},
        {"{\"units\": \"in\", \"markers\": []}", SOLVER_ESCHEMA, 1, 11, "$.units",
         "expected \"mm\" or \"m\""},
        {"{\"marks\": []}", SOLVER_ESCHEMA, 1, 1, "$", "missing \"markers\""},
        {"{\"markers\": {}}", SOLVER_ESCHEMA, 1, 13, "$.markers", "expected an array"},
        {"{\"markers\": [\n {\"name\": \"A\", \"p\": [1, 2, 3]},\n {\"name\": \"B\", \"p\": [1, "
         "\"2\", 3]}]}",
         SOLVER_ESCHEMA, 3, 25, "$.markers[1].p[1]", "expected a finite number"},
        {"{\"markers\": [{\"name\": \"A\", \"p\": [1, 2]}]}", SOLVER_ESCHEMA, 1, 33,
         "$.markers[0].p", "expected an array of 3 numbers"},
        {"{\"markers\": [{\"p\": [1, 2, 3]}]}", SOLVER_ESCHEMA, 1, 14, "$.markers[0]",
         "missing \"name\""},
        {"{\"markers\": [{\"name\": \"\", \"p\": [1, 2, 3]}]}", SOLVER_ESCHEMA, 1, 23,
         "$.markers[0].name", "empty name"},
        {"{\"markers\": [{\"name\": \"A\", \"p\": [1,2,3]},\n{\"name\": \"A\", \"p\": [1,2,3]}]}",
         SOLVER_ESCHEMA, 2, 10, "$.markers[1].name", "duplicate name \"A\""},
        {"{\"markers\": [{\"name\": \"A\", \"p\": [1,2,3], \"diameter_mm\": -8}]}", SOLVER_ESCHEMA,
         1, 57, "$.markers[0].diameter_mm", "expected a number >= 0"},
        {"{\"markers\": [7]}", SOLVER_ESCHEMA, 1, 14, "$.markers[0]", "expected an object"},
    };
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++)
        check_bad(&cases[i], false);
}

static void test_seeds_json_errors_name_line_column_and_path(void **state)
{
    static const bad_case cases[] = {
        {"{\"seeds\": [{\"name\": \"femur_r\"}]}", SOLVER_ESCHEMA, 1, 12, "$.seeds[0]",
         "exactly one of"},
        {"{\"seeds\": [{\"name\": \"f\", \"p\": [1,2,3], \"voxel\": [1,2,3]}]}", SOLVER_ESCHEMA, 1,
         12, "$.seeds[0]", "exactly one of"},
        {"{\"seeds\": [\n{\"name\": \"f\", \"voxel\": [1,2,3], \"method\": \"magic\"}]}",
         SOLVER_ESCHEMA, 2, 43, "$.seeds[0].method", "expected \"auto\", \"shell\""},
        {"{\"seeds\": [{\"name\": 5, \"voxel\": [1,2,3]}]}", SOLVER_ESCHEMA, 1, 21,
         "$.seeds[0].name", "expected a string"},
        /* An error after a repeated name is still located. */
        {"{\"seeds\": [{\"name\": \"f\", \"p\": [1,2,3]},\n{\"name\": \"f\", \"p\": [1,\"x\",3]}]}",
         SOLVER_ESCHEMA, 2, 23, "$.seeds[1].p[1]", "expected a finite number"},
    };
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++)
        check_bad(&cases[i], true);
}

/* ---- end to end on the phantom ---- */

typedef struct e2e {
    char dir[64];
    solver_volume *img;
    solver_phantom_truth truth;
    solver_subject *s;  /* from the segmented volume: the real pipeline */
    solver_subject *s2; /* from the truth labels (--labels): the fit's own error */
} e2e;

static e2e g_e2e; /* built once by the first end-to-end test, shared by the others */

static void e2e_write_inputs(e2e *t)
{
    char path[256], err[300];
    snprintf(path, sizeof path, "%s/volume.nii.gz", t->dir);
    if (cli_volume_write(path, t->img, CLI_NIFTI_FLOAT32, err, sizeof err) != 0)
        fail_msg("%s", err);
    snprintf(path, sizeof path, "%s/labels.nii.gz", t->dir);
    if (cli_volume_write(path, t->truth.labels, CLI_NIFTI_UINT8, err, sizeof err) != 0)
        fail_msg("%s", err);
    cli_seed seeds[3];
    memset(seeds, 0, sizeof seeds);
    for (size_t i = 0; i < t->truth.nbones; i++) {
        snprintf(seeds[i].name, sizeof seeds[i].name, "%s", t->truth.bones[i].name);
        vm_copy(seeds[i].p, t->truth.bones[i].seed);
        snprintf(seeds[i].method, sizeof seeds[i].method, "auto");
    }
    snprintf(path, sizeof path, "%s/seeds.json", t->dir);
    assert_int_equal(cli_seeds_write(path, seeds, t->truth.nbones), 0);
    cli_marker marks[SOLVER_PHANTOM_MAX_MARKERS];
    for (size_t i = 0; i < t->truth.nmarkers; i++) {
        snprintf(marks[i].name, sizeof marks[i].name, "%s", t->truth.marker_names[i]);
        vm_copy(marks[i].p, t->truth.markers[i]);
        marks[i].diameter_mm = 8;
        marks[i].fit_rms_mm = NAN;
    }
    snprintf(path, sizeof path, "%s/markers.json", t->dir);
    assert_int_equal(cli_markers_write(path, marks, t->truth.nmarkers), 0);
}

/* Runs `bonecap calibrate mri` (its very function) on the files (the seeds
 * file seeds_name in t->dir), optionally with a label volume, and loads the
 * subject it wrote. */
static solver_subject *e2e_calibrate(e2e *t, const char *labels, const char *seeds_name,
                                     const char *name)
{
    char vol[600], seeds[600], markers[600], out[600];
    snprintf(vol, sizeof vol, "%.400s/volume.nii.gz", t->dir);
    snprintf(seeds, sizeof seeds, "%.400s/%s", t->dir, seeds_name);
    snprintf(markers, sizeof markers, "%.400s/markers.json", t->dir);
    snprintf(out, sizeof out, "%.400s/%s", t->dir, name);
    char *argv[16] = {"mri",     "--volume", vol,
                      "--seeds", seeds,      "--markers",
                      markers,   "--model",  "configs/models/pig_fullbody.json",
                      "-o",      out};
    int argc = 11;
    if (labels) {
        argv[argc++] = "--labels";
        argv[argc++] = (char *)labels;
    }
    int64_t t0 = tu_mono_ms();
    int rc = calib_mri_main(argc, argv);
    fprintf(stderr, "calibrate mri on the phantom%s: %.1f s\n", labels ? " (truth labels)" : "",
            (double)(tu_mono_ms() - t0) / 1000);
    assert_int_equal(rc, 0);
    size_t len;
    char *txt = tu_slurp(t->dir, name, &len);
    solver_subject *s = NULL;
    solver_error err;
    int prc = solver_subject_parse(txt, len, out, &s, &err);
    if (prc != 0)
        fail_msg("%s:%d:%d: %s: %s", out, err.line, err.column, err.path, err.msg);
    free(txt);
    return s;
}

/* Phantom -> files -> `bonecap calibrate mri` (its very function) -> subject. */
static e2e *e2e_get(void)
{
    e2e *t = &g_e2e;
    if (t->s)
        return t;
    snprintf(t->dir, sizeof t->dir, "/tmp/calmri.XXXXXX");
    assert_non_null(mkdtemp(t->dir));
    solver_error err;
    memset(&err, 0, sizeof err);
    assert_int_equal(solver_phantom_forearm(NULL, &t->img, &t->truth, &err), 0);
    e2e_write_inputs(t);
    t->s = e2e_calibrate(t, NULL, "seeds.json", "subject.json");
    char labels[600];
    snprintf(labels, sizeof labels, "%.400s/labels.nii.gz", t->dir);
    t->s2 = e2e_calibrate(t, labels, "seeds.json", "subject2.json");
    return t;
}

static int e2e_teardown(void **state)
{
    e2e *t = &g_e2e;
    solver_subject_free(t->s);
    solver_subject_free(t->s2);
    solver_volume_free(t->img);
    solver_phantom_truth_fini(&t->truth);
    int rc = t->dir[0] && !getenv("CALMRI_KEEP") ? tu_remove_tree(t->dir) : 0;
    memset(t, 0, sizeof *t);
    return rc;
}

/* The subject has the three bones, the meshes and the calibration record. */
static void test_e2e_phantom_gives_a_subject_with_meshes(void **state)
{
    TD_REQUIRE();
    e2e *t = e2e_get();
    const solver_subject *s = t->s;
    assert_int_equal(s->nbones, 3);
    /* Model order, parents first: humerus (a root: the torso was not seeded), ulna, radius. */
    assert_string_equal(s->bones[0].name, "humerus_r");
    assert_int_equal(s->bones[0].parent, -1);
    assert_string_equal(s->bones[1].name, "ulna_r");
    assert_int_equal(s->bones[1].parent, 0);
    assert_string_equal(s->bones[2].name, "radius_r");
    assert_int_equal(s->bones[2].parent, 1);
    assert_string_equal(s->bones[0].unity, "RightUpperArm");
    assert_string_equal(s->bones[2].unity, "RightLowerArm");
    assert_string_equal(s->bones[0].roll_ref >= 0 ? s->markers[s->bones[0].roll_ref].name : "",
                        "RWRB");
    assert_int_equal(s->nmarkers, t->truth.nmarkers);
    assert_near(s->marker_diameter, 8, 1e-9);
    for (size_t b = 0; b < 3; b++) {
        char want[64];
        snprintf(want, sizeof want, "meshes/%s.stl", s->bones[b].name);
        assert_string_equal(s->bones[b].mesh, want);
        tu_assert_file_has(t->dir, want, ""); /* exists */
        snprintf(want, sizeof want, "meshes/%s_mri.stl", s->bones[b].name);
        tu_assert_file_has(t->dir, want, "");
    }
    assert_non_null(s->calibration_json);
    assert_non_null(strstr(s->calibration_json, "\"method\":\"mri\""));
    assert_non_null(strstr(s->calibration_json, "\"feature_rms_mm\""));
}

/* Every marker rides the bone it rides in the truth. */
static void test_e2e_phantom_markers_ride_their_true_bones(void **state)
{
    TD_REQUIRE();
    e2e *t = e2e_get();
    for (size_t i = 0; i < t->truth.nmarkers; i++) {
        int k = solver_subject_marker_find(t->s, t->truth.marker_names[i]);
        assert_true(k >= 0);
        const char *got = t->s->bones[t->s->markers[k].bone].name;
        const char *want = t->truth.bones[t->truth.marker_bone[i]].name;
        if (strcmp(got, want))
            fail_msg("marker %s on %s, truth %s", t->truth.marker_names[i], got, want);
    }
}

/* Pose errors of a calibrated subject against the phantom's truth. */
static void pose_errors(const e2e *t, const solver_subject *s, const char *what, double origin[3],
                        double distal[3], double axes[3], double all[3])
{
    for (size_t b = 0; b < t->truth.nbones; b++) {
        const solver_phantom_bone *tb = &t->truth.bones[b];
        int k = solver_subject_bone_find(s, tb->name);
        assert_true(k >= 0);
        const solver_bone *sb = &s->bones[k];
        double R[9], dw[3];
        vm_quat_to_mat(R, sb->rest_q);
        vm_mat_mulv(dw, R, sb->distal);
        vm_add(dw, dw, sb->rest_p);
        origin[b] = vm_dist(sb->rest_p, tb->p);
        distal[b] = vm_dist(dw, tb->distal);
        /* The long axis (y) is what the shaft determines; the roll about it
         * is reported, not bounded (the phantom's bones have few features). */
        double Rt[9], yf[3], yt[3];
        vm_quat_to_mat(Rt, tb->q);
        vm_mat_col(yf, R, 1);
        vm_mat_col(yt, Rt, 1);
        double c = vm_dot(yf, yt);
        axes[b] = acos(c > 1 ? 1 : c) * 180 / M_PI;
        all[b] = vm_quat_angle_between(sb->rest_q, tb->q) * 180 / M_PI;
        fprintf(stderr,
                "  %-14s %-9s origin %5.1f mm, distal %5.1f mm, long axis %5.1f deg, "
                "all axes %5.1f deg\n",
                what, tb->name, origin[b], distal[b], axes[b], all[b]);
    }
}

/* Where the fitted generic bones put the joint centres and axes, against the
 * truth. The bounds are what the pipeline reaches today plus a margin
 * (docs/mri.md has the figures and why they are not smaller):
 * the phantom's bones are not OpenSim's shapes (its humeral head and
 * epicondyles, the ulna's trochlear notch, the radial head differ by several
 * mm), the ulna's distal joint is the radiocarpal centre in OpenSim but the
 * ulnar head in the phantom, and the OpenSim radius is posed about 38 degrees
 * from the phantom's supinated radius about its long axis, so its full axes
 * are bounded loosely and its long axis tightly. The anatomical orientation
 * prior is what keeps the humerus and ulna rolls right (they were 55-172
 * degrees off from the principal-axis flips). */
static void test_e2e_phantom_bone_origins_near_the_truth(void **state)
{
    TD_REQUIRE();
    e2e *t = e2e_get();
    /* humerus, ulna, radius */
    static const double seg_origin[3] = {17, 16, 8}, seg_distal[3] = {15, 17, 20};
    static const double lab_origin[3] = {16, 18, 8}, lab_distal[3] = {14, 18, 20};
    static const double seg_all[3] = {9, 9, 45}, lab_all[3] = {9, 16, 45};
    double o[3], d[3], a[3], all[3];
    pose_errors(t, t->s, "segmented", o, d, a, all);
    for (int b = 0; b < 3; b++) {
        assert_true(o[b] < seg_origin[b]);
        assert_true(d[b] < seg_distal[b]);
        assert_true(a[b] < 7);
        assert_true(all[b] < seg_all[b]);
    }
    pose_errors(t, t->s2, "truth labels", o, d, a, all);
    for (int b = 0; b < 3; b++) {
        assert_true(o[b] < lab_origin[b]);
        assert_true(d[b] < lab_distal[b]);
        assert_true(a[b] < 7);
        assert_true(all[b] < lab_all[b]);
    }
}

/* `bonecap solve` on the calibrated subject: the markers moved rigidly move
 * the humerus by exactly that motion. */
static void test_e2e_phantom_solve_follows_a_known_motion(void **state)
{
    TD_REQUIRE();
    e2e *t = e2e_get();
    const solver_subject *s = t->s;
    solver *sv = NULL;
    assert_int_equal(solver_new(s, &sv), 0);
    double *xyz = calloc(s->nmarkers * 3, sizeof *xyz);
    solver_pose *p0 = calloc(s->nbones, sizeof *p0), *p1 = calloc(s->nbones, sizeof *p1);
    for (size_t i = 0; i < t->truth.nmarkers; i++) {
        int k = solver_subject_marker_find(s, t->truth.marker_names[i]);
        vm_copy(&xyz[3 * k], t->truth.markers[i]);
    }
    assert_int_equal(solver_solve(sv, xyz, 0.0, p0, NULL), 0);
    int h = solver_subject_bone_find(s, "humerus_r");
    /* With the calibration markers the humerus sits at its rest pose. */
    assert_near(vm_dist(p0[h].p, s->bones[h].rest_p), 0, 1e-6);
    /* 25 degrees about a tilted axis and a translation, applied to every marker. */
    double axis[3] = {0.3, -0.5, 0.81}, qm[4], Rm[9], tm[3] = {40, -25, 60};
    vm_normalize(axis);
    vm_quat_axis_angle(qm, axis, 25 * M_PI / 180);
    vm_quat_to_mat(Rm, qm);
    for (size_t k = 0; k < s->nmarkers; k++) {
        double q[3];
        vm_mat_mulv(q, Rm, &xyz[3 * k]);
        vm_add(&xyz[3 * k], q, tm);
    }
    assert_int_equal(solver_solve(sv, xyz, 0.01, p1, NULL), 0);
    double want_p[3], want_q[4];
    vm_mat_mulv(want_p, Rm, p0[h].p);
    vm_add(want_p, want_p, tm);
    vm_quat_mul(want_q, qm, p0[h].q);
    double dp = vm_dist(p1[h].p, want_p);
    double dq = vm_quat_angle_between(p1[h].q, want_q) * 180 / M_PI;
    fprintf(stderr, "  solve: humerus %.4f mm, %.4f deg from the known motion\n", dp, dq);
    assert_int_equal(p1[h].state, SOLVER_TRACKED);
    assert_true(dp < 1.0);
    assert_true(dq < 1.0);
    free(p1);
    free(p0);
    free(xyz);
    solver_free(sv);
}

/* Truth label at world point p (-1 outside the volume). */
static int truth_label_at(const e2e *t, const double p[3])
{
    const solver_volume *l = t->truth.labels;
    double v[3];
    if (solver_volume_to_voxel(l, p, v) != 0)
        return -1;
    long i = lround(v[0]), j = lround(v[1]), k = lround(v[2]);
    if (i < 0 || j < 0 || k < 0 || i >= (long)l->nx || j >= (long)l->ny || k >= (long)l->nz)
        return -1;
    return (int)l->data[solver_volume_index(l, (size_t)i, (size_t)j, (size_t)k)];
}

/* A second humerus seed on the bone's long axis, off the first seed's slice,
 * with the truth's humerus all around it (2 mm each way). */
static void second_humerus_seed(const e2e *t, double out[3])
{
    const solver_phantom_bone *h = &t->truth.bones[0];
    assert_string_equal(h->name, "humerus_r");
    double R[9], y[3];
    vm_quat_to_mat(R, h->q);
    vm_mat_col(y, R, 1);
    static const double along[] = {40, -40, 30, -30, 20, -20};
    for (size_t a = 0; a < sizeof along / sizeof *along; a++) {
        double p[3];
        for (int c = 0; c < 3; c++)
            p[c] = h->seed[c] + along[a] * y[c];
        bool inside = true;
        for (int d = 0; d < 27 && inside; d++) {
            double q[3] = {p[0] + 2 * (d % 3 - 1), p[1] + 2 * (d / 3 % 3 - 1),
                           p[2] + 2 * (d / 9 - 1)};
            inside = truth_label_at(t, q) == h->label;
        }
        if (inside) {
            fprintf(stderr, "  second humerus seed %+.0f mm along the long axis\n", along[a]);
            vm_copy(out, p);
            return;
        }
    }
    fail_msg("no point of the humerus 20-40 mm from its seed along its axis");
}

/* The humerus's "voxels" in a subject's calibration record. */
static double calib_voxels(const solver_subject *s, const char *bone)
{
    json_error_t je;
    json_t *root = json_loads(s->calibration_json, 0, &je);
    assert_non_null(root);
    json_t *v = json_object_get(json_object_get(json_object_get(root, "bones"), bone), "voxels");
    assert_true(json_is_integer(v));
    double n = (double)json_integer_value(v);
    json_decref(root);
    return n;
}

/* Two seeds for the humerus (the second last in the file, after the other
 * bones): still three bones, one label and one mesh each, and the same
 * figures as with one seed within the noise of the segmentation. */
static void test_e2e_phantom_two_humerus_seeds_give_the_same_bones(void **state)
{
    TD_REQUIRE();
    e2e *t = e2e_get();
    cli_seed seeds[4];
    memset(seeds, 0, sizeof seeds);
    for (size_t i = 0; i < 3; i++) {
        snprintf(seeds[i].name, sizeof seeds[i].name, "%s", t->truth.bones[i].name);
        vm_copy(seeds[i].p, t->truth.bones[i].seed);
        snprintf(seeds[i].method, sizeof seeds[i].method, "auto");
    }
    seeds[3] = seeds[0];
    second_humerus_seed(t, seeds[3].p);
    char path[256];
    snprintf(path, sizeof path, "%.200s/seeds2.json", t->dir);
    assert_int_equal(cli_seeds_write(path, seeds, 4), 0);
    solver_subject *s = e2e_calibrate(t, NULL, "seeds2.json", "subject3.json");
    assert_int_equal(s->nbones, 3);
    assert_int_equal(s->nmarkers, t->s->nmarkers);
    for (size_t b = 0; b < 3; b++) {
        const solver_bone *x = &s->bones[b], *y1 = &t->s->bones[b];
        assert_string_equal(x->name, y1->name);
        assert_int_equal(x->parent, y1->parent);
        double dq = vm_quat_angle_between(x->rest_q, y1->rest_q) * 180 / M_PI;
        double dp = vm_dist(x->rest_p, y1->rest_p), dl = fabs(x->length - y1->length);
        double v1 = calib_voxels(t->s, x->name), v2 = calib_voxels(s, x->name);
        fprintf(stderr,
                "  %-9s two seeds vs one: origin %.2f mm, axes %.2f deg, length %.2f mm, "
                "voxels %.0f vs %.0f\n",
                x->name, dp, dq, dl, v2, v1);
        assert_true(dp < 2.0);
        assert_true(dq < 2.0);
        assert_true(dl < 2.0);
        assert_true(fabs(v2 - v1) <= 0.02 * v1);
    }
    for (size_t i = 0; i < s->nmarkers; i++) {
        int k = solver_subject_marker_find(t->s, s->markers[i].name);
        assert_true(k >= 0);
        assert_string_equal(s->bones[s->markers[i].bone].name,
                            t->s->bones[t->s->markers[k].bone].name);
    }
    /* One label, one mesh: no second humerus entry in the record. */
    const char *c = strstr(s->calibration_json, "\"humerus_r\":{");
    assert_non_null(c);
    assert_null(strstr(c + 1, "\"humerus_r\":{"));
    solver_subject_free(s);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_osim_reads_the_hamner_bodies_and_meshes),
        cmocka_unit_test(test_osim_joints_place_hip_knee_and_the_arm),
        cmocka_unit_test(test_osim_rejects_broken_and_foreign_xml),
        cmocka_unit_test(test_markers_json_reads_mm_and_m),
        cmocka_unit_test(test_seeds_json_reads_world_and_voxel_seeds),
        cmocka_unit_test(test_seeds_json_reads_several_seeds_of_one_bone),
        cmocka_unit_test(test_markers_json_errors_name_line_column_and_path),
        cmocka_unit_test(test_seeds_json_errors_name_line_column_and_path),
        cmocka_unit_test(test_e2e_phantom_gives_a_subject_with_meshes),
        cmocka_unit_test(test_e2e_phantom_markers_ride_their_true_bones),
        cmocka_unit_test(test_e2e_phantom_bone_origins_near_the_truth),
        cmocka_unit_test(test_e2e_phantom_solve_follows_a_known_motion),
        cmocka_unit_test(test_e2e_phantom_two_humerus_seeds_give_the_same_bones),
    };
    return cmocka_run_group_tests(tests, NULL, e2e_teardown);
}
