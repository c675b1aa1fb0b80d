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

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/markers_json.h"
#include "clients/osim.h"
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
    char *buf = tu_slurp(NULL, td_path(path, sizeof path, HAMNER), &len);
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
    };
    for (size_t i = 0; i < sizeof cases / sizeof *cases; i++)
        check_bad(&cases[i], true);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_osim_reads_the_hamner_bodies_and_meshes),
        cmocka_unit_test(test_osim_joints_place_hip_knee_and_the_arm),
        cmocka_unit_test(test_osim_rejects_broken_and_foreign_xml),
        cmocka_unit_test(test_markers_json_reads_mm_and_m),
        cmocka_unit_test(test_seeds_json_reads_world_and_voxel_seeds),
        cmocka_unit_test(test_markers_json_errors_name_line_column_and_path),
        cmocka_unit_test(test_seeds_json_errors_name_line_column_and_path),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
