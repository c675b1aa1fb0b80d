/* test_subject.c - the subject model: construction, the JSON schema and its
 * errors (path and line:column), units, bone ordering, dump round trip and
 * robustness against mutated input. Fixtures in tests/data/subjects/. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <dirent.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "solver/subject.h"
#include "solver/vecmath.h"
#include "tests/testutil.h"

#define FIXTURES "tests/data/subjects/"

/* cmocka's assert_float_equal casts to float; this one prints doubles. */
#define assert_near(a, b, tol) assert_near_(a, b, tol, #a, __FILE__, __LINE__)
static void assert_near_(double a, double b, double tol, const char *what, const char *file,
                         int line)
{
    if (!(fabs(a - b) <= tol)) {
        print_error("%s = %.17g, expected %.17g (tolerance %g)\n", what, a, b, tol);
        _fail(file, line);
    }
}

static solver_subject *load(const char *path)
{
    size_t len;
    char *buf = tu_slurp(NULL, path, &len);
    solver_subject *s = NULL;
    solver_error e;
    int rc = solver_subject_parse(buf, len, path, &s, &e);
    if (rc != 0)
        print_error("%s:%d:%d: %s: %s\n", e.source, e.line, e.column, e.path, e.msg);
    assert_int_equal(rc, 0);
    assert_non_null(s);
    free(buf);
    return s;
}

static int parse_str(const char *text, solver_subject **out, solver_error *e)
{
    return solver_subject_parse(text, strlen(text), "inline", out, e);
}

static void test_strerror_names_every_code(void **state)
{
    assert_string_equal(solver_strerror(SOLVER_OK), "success");
    assert_string_equal(solver_strerror(SOLVER_EPARSE), "invalid JSON");
    assert_string_equal(solver_strerror(SOLVER_ESCHEMA), "invalid subject");
    for (int c = SOLVER_EMISSING; c <= SOLVER_OK; c++)
        assert_string_not_equal(solver_strerror(c), "unknown error");
    assert_string_equal(solver_strerror(-99), "unknown error");
}

static void test_new_and_finish_build_a_subject_in_code(void **state)
{
    solver_subject *s = solver_subject_new(3, 2);
    solver_error e;
    assert_non_null(s);
    assert_int_equal(s->nbones, 0);
    assert_int_equal(s->nmarkers, 0);
    assert_string_equal(s->mode, "local");
    assert_near(s->marker_diameter, 14.0, 0);
    assert_near(s->predict_max_s, 0.1, 0);
    /* Every slot starts with the file defaults. */
    assert_int_equal(s->bones[2].parent, -1);
    assert_int_equal(s->bones[2].roll_ref, -1);
    assert_near(s->bones[2].joint_weight, 10.0, 0);
    assert_near(s->bones[2].rest_q[3], 1.0, 0);
    assert_near(s->markers[1].weight, 1.0, 0);

    /* pelvis turned 90 degrees about world z; femur hangs below. */
    double qz[4], z[3] = {0, 0, 1};
    vm_quat_axis_angle(qz, z, M_PI / 2);
    solver_bone *p = &s->bones[s->nbones++];
    strcpy(p->name, "pelvis");
    vm_set(p->rest_p, 100, 200, 950);
    memcpy(p->rest_q, qz, sizeof qz);
    vm_set(p->distal, 0, 120, 0);
    solver_bone *f = &s->bones[s->nbones++];
    strcpy(f->name, "femur_l");
    f->parent = 0;
    vm_set(f->rest_p, 100, 290, 870); /* 90 along world y, 80 down */
    vm_set(f->distal, 0, -420, 0);
    solver_marker *m = &s->markers[s->nmarkers++];
    strcpy(m->name, "LKNE");
    m->bone = 1;
    vm_set(m->pos, 0, -420, -50);
    f->roll_ref = 0;

    assert_int_equal(solver_subject_finish(s, &e), 0);
    assert_near(p->length, 120, 1e-12);
    assert_near(f->length, 420, 1e-12);
    /* Root: the parent frame is the world. */
    assert_near(p->joint_in_parent[2], 950, 1e-12);
    /* World +y is the pelvis's local +x after a +90 degree turn about z. */
    assert_near(f->joint_in_parent[0], 90, 1e-9);
    assert_near(f->joint_in_parent[1], 0, 1e-9);
    assert_near(f->joint_in_parent[2], -80, 1e-9);
    /* rest_q_rel = conj(pelvis) * femur = a -90 degree turn about z. */
    assert_near(f->rest_q_rel[2], -sqrt(0.5), 1e-12);
    assert_near(f->rest_q_rel[3], sqrt(0.5), 1e-12);

    assert_int_equal(solver_subject_bone_find(s, "femur_l"), 1);
    assert_int_equal(solver_subject_bone_find(s, "femur_r"), -1);
    assert_int_equal(solver_subject_marker_find(s, "LKNE"), 0);
    assert_int_equal(solver_subject_marker_find(s, "LASI"), -1);
    assert_int_equal(solver_subject_bone_find(NULL, "x"), -1);

    /* Structural errors: child before parent, duplicate name, bad quaternion,
     * marker on a missing bone. Each is restored after the check. */
    p->parent = 1;
    assert_int_equal(solver_subject_finish(s, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.bones[0]");
    assert_int_equal(e.line, 0);
    p->parent = -1;
    strcpy(f->name, "pelvis");
    assert_int_equal(solver_subject_finish(s, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.bones[1]");
    assert_non_null(strstr(e.msg, "duplicate bone name 'pelvis'"));
    strcpy(f->name, "femur_l");
    f->rest_q[3] = 0.5;
    assert_int_equal(solver_subject_finish(s, &e), SOLVER_ESCHEMA);
    f->rest_q[3] = 1;
    m->bone = 2;
    assert_int_equal(solver_subject_finish(s, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.markers[0]");
    m->bone = 1;
    assert_int_equal(solver_subject_finish(s, &e), 0);
    assert_string_equal(e.msg, "");

    /* A code-built subject dumps and parses back. */
    char *text = solver_subject_dump(s);
    assert_non_null(text);
    solver_subject *t = NULL;
    assert_int_equal(parse_str(text, &t, &e), 0);
    assert_int_equal(t->nbones, 2);
    assert_int_equal(t->bones[1].roll_ref, 0);
    assert_near(t->bones[1].joint_in_parent[0], 90, 1e-6);
    free(text);
    solver_subject_free(t);
    solver_subject_free(s);
    solver_subject_free(NULL);
}

static void test_good_subject_loads_with_exact_values(void **state)
{
    solver_subject *s = load(FIXTURES "good.json");
    assert_string_equal(s->name, "New_Col");
    assert_string_equal(s->model, "pig_lowerbody");
    assert_string_equal(s->mode, "local");
    assert_near(s->marker_diameter, 14.0, 0);
    assert_near(s->predict_max_s, 0.1, 0);
    assert_int_equal(s->nbones, 6);
    assert_int_equal(s->nmarkers, 12);
    assert_int_equal(s->nassign, 2);

    const char *names[6] = {"pelvis", "femur_l", "femur_r", "tibia_l", "tibia_r", "talus_l"};
    const int parents[6] = {-1, 0, 0, 1, 2, 3};
    for (int i = 0; i < 6; i++) {
        assert_string_equal(s->bones[i].name, names[i]);
        assert_int_equal(s->bones[i].parent, parents[i]);
    }
    const solver_bone *pel = &s->bones[0], *fl = &s->bones[1], *fr = &s->bones[2];
    assert_near(pel->rest_p[2], 950, 0);
    assert_near(pel->rest_q[0], sqrt(0.5), 1e-15); /* 0.7071067812 normalised */
    assert_near(pel->length, 130, 1e-12);
    assert_string_equal(pel->unity, "Hips");
    assert_string_equal(pel->mesh, "meshes/pelvis.stl");
    assert_null(pel->models_json);
    assert_near(pel->joint_weight, 10, 0);
    assert_near(fl->distal[1], -420, 0);
    assert_near(fl->length, 420, 1e-12);
    assert_near(fl->joint_weight, 20, 0);
    assert_int_equal(fl->roll_ref, 4); /* LTHI */
    assert_int_equal(fr->roll_ref, 6); /* RTHI */
    assert_int_equal(s->bones[3].roll_ref, -1);
    assert_string_equal(fl->models_json, "{\"skid\":{\"sigma_mm\":4.5,\"markers\":[\"LTHI\"]}}");
    assert_string_equal(s->bones[5].mesh, "");
    /* Left hip centre in the pelvis frame (origin mid-hips): to the left. */
    assert_near(fl->joint_in_parent[0], 0, 1e-9);
    assert_near(fl->joint_in_parent[1], 0, 1e-9);
    assert_near(fl->joint_in_parent[2], -85, 1e-9);
    assert_near(s->bones[3].joint_in_parent[1], -420, 1e-9); /* knee below the hip */
    assert_near(fl->rest_q_rel[3], 1, 1e-9);
    /* talus q (0.5, 0.5, 0.5, 0.5) relative to the tibia's x+90. */
    double want[4], qc[4];
    vm_quat_conj(qc, s->bones[3].rest_q);
    vm_quat_mul(want, qc, s->bones[5].rest_q);
    vm_quat_canon(want);
    for (int k = 0; k < 4; k++)
        assert_near(s->bones[5].rest_q_rel[k], want[k], 1e-12);

    const solver_marker *kne = &s->markers[5];
    assert_string_equal(kne->name, "LKNE");
    assert_int_equal(kne->bone, 1);
    assert_near(kne->pos[2], -50, 0);
    assert_near(kne->weight, 2.0, 0);
    assert_near(s->markers[0].weight, 1.0, 0);
    assert_int_equal(s->markers[11].bone, 4);
    assert_string_equal(s->assign[0].marker, "LTHI2");
    assert_int_equal(s->assign[0].bone, 1);
    assert_string_equal(s->assign[1].marker, "RTHI2");
    assert_int_equal(s->assign[1].bone, 2);
    assert_string_equal(s->calibration_json,
                        "{\"method\":\"static\",\"trial\":\"Static01.c3d\",\"frames\":[120,240],"
                        "\"measurements\":{\"leg_length_l\":905,\"leg_length_r\":900}}");
    solver_subject_free(s);
}

/* Same subject: every number compared within tol (mm). */
static void assert_same_subject(const solver_subject *a, const solver_subject *b, double tol)
{
    assert_string_equal(a->name, b->name);
    assert_string_equal(a->model, b->model);
    assert_string_equal(a->mode, b->mode);
    assert_near(a->marker_diameter, b->marker_diameter, tol);
    assert_near(a->predict_max_s, b->predict_max_s, tol);
    assert_int_equal(a->nbones, b->nbones);
    assert_int_equal(a->nmarkers, b->nmarkers);
    assert_int_equal(a->nassign, b->nassign);
    for (size_t i = 0; i < a->nbones; i++) {
        const solver_bone *x = &a->bones[i], *y = &b->bones[i];
        assert_string_equal(x->name, y->name);
        assert_int_equal(x->parent, y->parent);
        for (int k = 0; k < 3; k++) {
            assert_near(x->rest_p[k], y->rest_p[k], tol);
            assert_near(x->proximal[k], y->proximal[k], tol);
            assert_near(x->distal[k], y->distal[k], tol);
            assert_near(x->joint_in_parent[k], y->joint_in_parent[k], tol);
        }
        for (int k = 0; k < 4; k++) {
            assert_near(x->rest_q[k], y->rest_q[k], 1e-9);
            assert_near(x->rest_q_rel[k], y->rest_q_rel[k], 1e-9);
        }
        assert_near(x->length, y->length, tol);
        assert_near(x->joint_weight, y->joint_weight, 1e-9);
        assert_string_equal(x->mesh, y->mesh);
        assert_string_equal(x->unity, y->unity);
        assert_int_equal(x->roll_ref, y->roll_ref);
        if (x->models_json || y->models_json) {
            assert_non_null(x->models_json);
            assert_non_null(y->models_json);
            assert_string_equal(x->models_json, y->models_json);
        }
    }
    for (size_t i = 0; i < a->nmarkers; i++) {
        const solver_marker *x = &a->markers[i], *y = &b->markers[i];
        assert_string_equal(x->name, y->name);
        assert_int_equal(x->bone, y->bone);
        for (int k = 0; k < 3; k++)
            assert_near(x->pos[k], y->pos[k], tol);
        assert_near(x->weight, y->weight, 1e-9);
    }
    for (size_t i = 0; i < a->nassign; i++) {
        assert_string_equal(a->assign[i].marker, b->assign[i].marker);
        assert_int_equal(a->assign[i].bone, b->assign[i].bone);
    }
    if (a->calibration_json || b->calibration_json) {
        assert_non_null(a->calibration_json);
        assert_non_null(b->calibration_json);
        assert_string_equal(a->calibration_json, b->calibration_json);
    }
}

static void test_metres_are_scaled_to_mm(void **state)
{
    solver_subject *mm = load(FIXTURES "good.json");
    solver_subject *m = load(FIXTURES "good_m.json");
    assert_near(m->bones[1].rest_p[2], 950, 1e-9);
    assert_near(m->markers[5].pos[1], -420, 1e-9);
    assert_near(m->marker_diameter, 14, 1e-12);
    assert_near(m->predict_max_s, 0.1, 0); /* seconds are not a length */
    assert_same_subject(m, mm, 1e-9);
    /* dump always writes mm */
    char *text = solver_subject_dump(m);
    assert_non_null(strstr(text, "\"units\": \"mm\""));
    assert_non_null(strstr(text, "\"p\": [0.0, 85.0, 950.0]"));
    free(text);
    solver_subject_free(m);
    solver_subject_free(mm);
}

static void test_bones_are_stored_parents_first_and_markers_remapped(void **state)
{
    solver_subject *ref = load(FIXTURES "good.json");
    solver_subject *s = load(FIXTURES "good_unordered.json");
    /* File order: tibia_l femur_l talus_l pelvis femur_r tibia_r. Each bone
     * keeps its place unless an ancestor from later in the file must come
     * first. */
    const char *names[6] = {"pelvis", "femur_l", "tibia_l", "talus_l", "femur_r", "tibia_r"};
    const int parents[6] = {-1, 0, 1, 2, 0, 4};
    assert_int_equal(s->nbones, 6);
    for (int i = 0; i < 6; i++) {
        assert_string_equal(s->bones[i].name, names[i]);
        assert_int_equal(s->bones[i].parent, parents[i]);
        int r = solver_subject_bone_find(ref, names[i]);
        assert_near(s->bones[i].joint_in_parent[0], ref->bones[r].joint_in_parent[0], 1e-12);
        assert_near(s->bones[i].joint_in_parent[2], ref->bones[r].joint_in_parent[2], 1e-12);
    }
    for (size_t i = 0; i < s->nmarkers; i++)
        assert_string_equal(s->bones[s->markers[i].bone].name,
                            ref->bones[ref->markers[i].bone].name);
    assert_string_equal(s->bones[s->assign[1].bone].name, "femur_r");
    assert_string_equal(s->bones[1].models_json, ref->bones[1].models_json);
    solver_subject_free(s);
    solver_subject_free(ref);
}

typedef struct bad_case {
    const char *file;
    int rc;
    const char *path;
    int line, column;
    const char *msg_part;
} bad_case;

static const bad_case bad_cases[] = {
    {"syntax_comma", SOLVER_EPARSE, "$.name", 4, 9, "'}' expected"},
    {"syntax_trailing", SOLVER_EPARSE, "$.markers[2]", 14, 3, "unexpected token"},
    {"empty", SOLVER_EPARSE, "$", 1, 0, "expected near end of file"},
    {"duplicate_key", SOLVER_EPARSE, "$.name", 3, 24, "duplicate object key"},
    {"nan", SOLVER_EPARSE, "$.bones[0].rest.p[2]", 7, 29, "invalid token"},
    {"overflow", SOLVER_EPARSE, "$.bones[0].rest.p[2]", 7, 31, "real number overflow"},
    {"not_object", SOLVER_ESCHEMA, "$", 1, 1, "expected the subject object, got an array"},
    {"version", SOLVER_ESCHEMA, "$.bonecap_subject", 2, 22, "format version"},
    {"missing_units", SOLVER_ESCHEMA, "$.units", 1, 1, "missing required key 'units'"},
    {"units", SOLVER_ESCHEMA, "$.units", 4, 12, "allowed: \"mm\", \"m\""},
    {"mode", SOLVER_ESCHEMA, "$.mode", 4, 26, "allowed: \"local\""},
    {"diameter", SOLVER_ESCHEMA, "$.marker_diameter", 4, 37, "out of range (0, 50]"},
    {"predict", SOLVER_ESCHEMA, "$.predict_max_s", 4, 35, "out of range [0, 10]"},
    {"unknown_top_key", SOLVER_ESCHEMA, "$.marker_diamter", 4, 18,
     "unknown key 'marker_diamter' (did you mean 'marker_diameter'?)"},
    {"empty_bones", SOLVER_ESCHEMA, "$.bones", 5, 12, "got 0"},
    {"missing_key", SOLVER_ESCHEMA, "$.bones[1].distal", 8, 5, "missing required key 'distal'"},
    {"wrong_type", SOLVER_ESCHEMA, "$.bones[1].distal", 9, 64, "expected an array, got a string"},
    {"wrong_count", SOLVER_ESCHEMA, "$.bones[1].distal", 9, 64, "expected 3 numbers, got 2"},
    {"unknown_key", SOLVER_ESCHEMA, "$.bones[1].parnet", 8, 25,
     "unknown key 'parnet' (did you mean 'parent'?)"},
    {"unknown_parent", SOLVER_ESCHEMA, "$.bones[1].parent", 8, 35, "unknown bone 'pelvs'"},
    {"parent_type", SOLVER_ESCHEMA, "$.bones[1].parent", 8, 35,
     "expected a string, got an integer"},
    {"cycle", SOLVER_ESCHEMA, "$.bones[1].parent", 7, 35,
     "parent cycle: talus_l -> tibia_l -> femur_l -> talus_l"},
    {"self_parent", SOLVER_ESCHEMA, "$.bones[0].parent", 4, 34, "parent cycle: pelvis -> pelvis"},
    {"duplicate_bone", SOLVER_ESCHEMA, "$.bones[1].name", 8, 14, "duplicate bone name 'pelvis'"},
    {"long_name", SOLVER_ESCHEMA, "$.bones[1].name", 8, 14, "longer than 47 bytes"},
    {"quat", SOLVER_ESCHEMA, "$.bones[1].rest.q", 9, 39, "not a unit quaternion (|q| = 0.99"},
    {"huge", SOLVER_ESCHEMA, "$.bones[0].rest.p[2]", 7, 27, "out of range (|x| < 1e5 mm)"},
    {"length", SOLVER_ESCHEMA, "$.bones[1].length", 9, 88,
     "length 418.5 mm does not match |distal - proximal| = 420 mm"},
    {"axes", SOLVER_ESCHEMA, "$.bones[1].axes", 8, 53, "unsupported axes"},
    {"unity", SOLVER_ESCHEMA, "$.bones[1].unity", 8, 54,
     "'LeftThigh' is not a Unity HumanBodyBones name"},
    {"unity_dup", SOLVER_ESCHEMA, "$.bones[1].unity", 8, 54,
     "Unity bone 'Hips' already used by bone 'pelvis'"},
    {"roll_ref", SOLVER_ESCHEMA, "$.bones[1].roll_ref", 8, 57, "unknown marker 'LTHX'"},
    {"joint_weight", SOLVER_ESCHEMA, "$.bones[1].joint_weight", 8, 61, "must be > 0 (got -1)"},
    {"models_type", SOLVER_ESCHEMA, "$.bones[1].models", 8, 55, "expected an object"},
    {"duplicate_marker", SOLVER_ESCHEMA, "$.markers[1].name", 13, 14,
     "duplicate marker name 'LASI'"},
    {"marker_bone", SOLVER_ESCHEMA, "$.markers[1].bone", 13, 30, "unknown bone 'femur_x'"},
    {"weight_zero", SOLVER_ESCHEMA, "$.markers[0].weight", 12, 72, "must be > 0 (got 0)"},
    {"weight_type", SOLVER_ESCHEMA, "$.markers[0].weight", 12, 72, "expected a number"},
    {"assign_conflict", SOLVER_ESCHEMA, "$.assign.LASI", 15, 14, "already defined in $.markers"},
    {"assign_bone", SOLVER_ESCHEMA, "$.assign.LTHI2", 15, 23, "unknown bone 'femur_x'"},
};

static void test_bad_fixtures_report_path_and_position(void **state)
{
    for (size_t i = 0; i < sizeof bad_cases / sizeof bad_cases[0]; i++) {
        const bad_case *c = &bad_cases[i];
        char path[256];
        size_t len;
        snprintf(path, sizeof path, FIXTURES "bad/%s.json", c->file);
        char *buf = tu_slurp(NULL, path, &len);
        solver_subject *s = (solver_subject *)&len; /* must stay untouched */
        solver_error e;
        int rc = solver_subject_parse(buf, len, path, &s, &e);
        if (rc != c->rc || strcmp(e.path, c->path) != 0 || e.line != c->line ||
            e.column != c->column || !strstr(e.msg, c->msg_part))
            print_error("%s: rc %d, got %s:%d:%d: %s: %s\n", c->file, rc, e.source, e.line,
                        e.column, e.path, e.msg);
        assert_int_equal(rc, c->rc);
        assert_string_equal(e.source, path);
        assert_string_equal(e.path, c->path);
        assert_int_equal(e.line, c->line);
        assert_int_equal(e.column, c->column);
        assert_non_null(strstr(e.msg, c->msg_part));
        assert_ptr_equal(s, (solver_subject *)&len);
        free(buf);
    }
    /* Every bad fixture on disk is in the table. */
    size_t files = 0;
    DIR *d = opendir(FIXTURES "bad");
    assert_non_null(d);
    for (struct dirent *de; (de = readdir(d));) {
        size_t n = strlen(de->d_name);
        if (n > 5 && strcmp(de->d_name + n - 5, ".json") == 0)
            files++;
    }
    closedir(d);
    assert_int_equal(files, sizeof bad_cases / sizeof bad_cases[0]);
}

static void test_quaternions_are_normalised_and_canonical(void **state)
{
    static const char fmt[] =
        "{\"bonecap_subject\": 1, \"name\": \"q\", \"units\": \"mm\", \"bones\": ["
        "{\"name\": \"b\", \"parent\": null, \"rest\": {\"p\": [0, 0, 0], \"q\": %s},"
        " \"distal\": [0, -1, 0]}], \"markers\": []}";
    char text[512];
    solver_subject *s = NULL;
    solver_error e;

    snprintf(text, sizeof text, fmt, "[0, 0, 0, -1.0005]");
    assert_int_equal(parse_str(text, &s, &e), 0);
    assert_near(s->bones[0].rest_q[3], 1.0, 1e-15);
    solver_subject_free(s);

    snprintf(text, sizeof text, fmt, "[0.6, 0, 0, -0.8]");
    assert_int_equal(parse_str(text, &s, &e), 0);
    assert_near(s->bones[0].rest_q[0], -0.6, 1e-15);
    assert_near(s->bones[0].rest_q[3], 0.8, 1e-15);
    solver_subject_free(s);

    snprintf(text, sizeof text, fmt, "[0, 0, 0, 1.0011]");
    assert_int_equal(parse_str(text, &s, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.bones[0].rest.q");
    assert_int_equal(e.line, 1);
    assert_int_equal(e.column, 122);
    assert_string_equal(e.source, "inline");

    snprintf(text, sizeof text, fmt, "[0, 0, 0, 1, 0]");
    assert_int_equal(parse_str(text, &s, &e), SOLVER_ESCHEMA);
    assert_non_null(strstr(e.msg, "expected 4 numbers, got 5"));
    snprintf(text, sizeof text, fmt, "[0, 0, true, 1]");
    assert_int_equal(parse_str(text, &s, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.bones[0].rest.q[2]");
    assert_int_equal(e.column, 129);
}

static void test_dump_parses_back_to_the_same_subject(void **state)
{
    solver_subject *a = load(FIXTURES "good_unordered.json");
    char *t1 = solver_subject_dump(a);
    assert_non_null(t1);
    assert_int_equal(t1[strlen(t1) - 1], '\n');
    solver_subject *b = NULL;
    solver_error e;
    assert_int_equal(parse_str(t1, &b, &e), 0);
    assert_same_subject(a, b, 0);
    char *t2 = solver_subject_dump(b);
    assert_string_equal(t1, t2); /* the written text is a fixed point */
    free(t1);
    free(t2);
    solver_subject_free(b);

    /* Irrational values survive to 10 significant digits, and the text
     * still reaches a fixed point after one trip. */
    uint64_t x = 88172645463325252u;
    for (size_t i = 0; i < a->nbones; i++) {
        solver_bone *bone = &a->bones[i];
        double axis[3];
        for (int k = 0; k < 3; k++) {
            x ^= x << 13, x ^= x >> 7, x ^= x << 17;
            axis[k] = (double)(x % 2000001) / 1e6 - 1.0;
            bone->rest_p[k] += M_PI * (k + 1);
            bone->distal[k] += exp(1.0) * (double)i;
        }
        vm_normalize(axis);
        vm_quat_axis_angle(bone->rest_q, axis, 0.1 + 0.7 * (double)i);
        vm_quat_canon(bone->rest_q);
    }
    a->markers[3].pos[0] = 1.0 / 3.0;
    a->markers[3].weight = 2.0 / 3.0;
    assert_int_equal(solver_subject_finish(a, &e), 0);
    t1 = solver_subject_dump(a);
    assert_int_equal(parse_str(t1, &b, &e), 0);
    assert_same_subject(a, b, 1e-6);
    t2 = solver_subject_dump(b);
    assert_string_equal(t1, t2);
    solver_subject *c = NULL;
    assert_int_equal(parse_str(t2, &c, &e), 0);
    char *t3 = solver_subject_dump(c);
    assert_string_equal(t2, t3);
    free(t1);
    free(t2);
    free(t3);
    solver_subject_free(c);
    solver_subject_free(b);
    solver_subject_free(a);
}

/* Override (-DSUBJECT_MUTANTS=n) for a longer run; the time limit applies to
 * the default count. */
#ifndef SUBJECT_MUTANTS
#define SUBJECT_MUTANTS 4000
#endif

static uint64_t rng_next(uint64_t *x)
{
    *x ^= *x << 13;
    *x ^= *x >> 7;
    *x ^= *x << 17;
    return *x;
}

static void test_mutants_never_crash(void **state)
{
    static const char alphabet[] = "{}[]\":,.-+0123456789eE \n\\tnulfas\x01\xc3\xff";
    size_t len;
    char *good = tu_slurp(NULL, FIXTURES "good.json", &len);
    char *buf = malloc(len * 2 + 64);
    uint64_t x = 0x9E3779B97F4A7C15u;
    int ok = 0, parse = 0, schema = 0;
    clock_t t0 = clock();
    assert_non_null(buf);

    for (int iter = 0; iter < SUBJECT_MUTANTS; iter++) {
        size_t n = len;
        memcpy(buf, good, len);
        int edits = 1 + (int)(rng_next(&x) % 3);
        for (int k = 0; k < edits && n > 0; k++) {
            size_t at = rng_next(&x) % n;
            switch (rng_next(&x) % 5) {
            case 0: /* replace a byte */
                buf[at] = alphabet[rng_next(&x) % (sizeof alphabet - 1)];
                break;
            case 1: { /* delete a short run */
                size_t d = 1 + rng_next(&x) % 16;
                if (d > n - at)
                    d = n - at;
                memmove(buf + at, buf + at + d, n - at - d);
                n -= d;
                break;
            }
            case 2: /* insert a byte */
                if (n < len * 2) {
                    memmove(buf + at + 1, buf + at, n - at);
                    buf[at] = alphabet[rng_next(&x) % (sizeof alphabet - 1)];
                    n++;
                }
                break;
            case 3: /* truncate */ n = at; break;
            default: { /* change a digit, keeping the JSON valid more often */
                for (size_t j = at; j < n; j++)
                    if (buf[j] >= '0' && buf[j] <= '9') {
                        buf[j] = (char)('0' + rng_next(&x) % 10);
                        break;
                    }
                break;
            }
            }
        }
        solver_subject *s = NULL;
        solver_error e;
        int rc = solver_subject_parse(buf, n, "mutant", &s, &e);
        if (rc == 0) {
            ok++;
            char *text = solver_subject_dump(s);
            assert_non_null(text);
            solver_subject *t = NULL;
            assert_int_equal(parse_str(text, &t, &e), 0);
            solver_subject_free(t);
            free(text);
            solver_subject_free(s);
            continue;
        }
        assert_true(rc == SOLVER_EPARSE || rc == SOLVER_ESCHEMA);
        assert_null(s);
        assert_true(e.msg[0] != '\0');
        assert_int_equal(e.path[0], '$');
        assert_true(e.line >= 0 && e.column >= 0);
        if (rc == SOLVER_EPARSE)
            parse++;
        else
            schema++;
        /* Schema errors point inside the text. */
        if (rc == SOLVER_ESCHEMA)
            assert_true(e.line >= 1);
    }
    double secs = (double)(clock() - t0) / CLOCKS_PER_SEC;
    /* All three outcomes must actually be exercised. */
    assert_true(ok > 50);
    assert_true(parse > 500);
    assert_true(schema > 200);
    if (SUBJECT_MUTANTS == 4000)
        assert_true(secs < 2.0);
    free(buf);
    free(good);
}

static void test_the_documented_example_is_valid_and_is_the_fixture(void **state)
{
    size_t len, glen;
    char *doc = tu_slurp(NULL, "docs/subject.md", &len);
    char *good = tu_slurp(NULL, FIXTURES "good.json", &glen);
    char *start = strstr(doc, "```json\n");
    assert_non_null(start);
    start += strlen("```json\n");
    char *end = strstr(start, "```");
    assert_non_null(end);
    assert_int_equal((size_t)(end - start), glen);
    assert_memory_equal(start, good, glen);
    solver_subject *s = NULL;
    solver_error e;
    assert_int_equal(solver_subject_parse(start, (size_t)(end - start), "docs", &s, &e), 0);
    assert_int_equal(s->nbones, 6);
    solver_subject_free(s);
    free(good);
    free(doc);
}

static void test_bad_arguments_are_rejected(void **state)
{
    solver_subject *s = NULL;
    solver_error e;
    assert_int_equal(solver_subject_parse(NULL, 0, NULL, &s, &e), SOLVER_EINVAL);
    assert_string_equal(e.source, "");
    assert_int_equal(solver_subject_parse("{}", 2, "x", NULL, NULL), SOLVER_EINVAL);
    assert_int_equal(solver_subject_parse("{}", 2, "x", &s, NULL), SOLVER_ESCHEMA);
    assert_null(s);
    assert_int_equal(solver_subject_finish(NULL, &e), SOLVER_EINVAL);
    assert_null(solver_subject_dump(NULL));
    /* A subject with no bones is not finished. */
    solver_subject *empty = solver_subject_new(0, 0);
    assert_non_null(empty);
    assert_int_equal(solver_subject_finish(empty, &e), SOLVER_ESCHEMA);
    assert_string_equal(e.path, "$.bones");
    solver_subject_free(empty);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_strerror_names_every_code),
        cmocka_unit_test(test_new_and_finish_build_a_subject_in_code),
        cmocka_unit_test(test_good_subject_loads_with_exact_values),
        cmocka_unit_test(test_metres_are_scaled_to_mm),
        cmocka_unit_test(test_bones_are_stored_parents_first_and_markers_remapped),
        cmocka_unit_test(test_bad_fixtures_report_path_and_position),
        cmocka_unit_test(test_quaternions_are_normalised_and_canonical),
        cmocka_unit_test(test_dump_parses_back_to_the_same_subject),
        cmocka_unit_test(test_mutants_never_crash),
        cmocka_unit_test(test_the_documented_example_is_valid_and_is_the_fixture),
        cmocka_unit_test(test_bad_arguments_are_rejected),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
