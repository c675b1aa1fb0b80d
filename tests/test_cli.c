/* test_cli.c - the bonecap command line end to end: a synthetic session is
 * written, dumped and solved; bad inputs give one clear message naming the
 * file and the place, and a non-zero exit status. Runs build/bonecap. */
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
#include <sys/wait.h>
#include <unistd.h>

#include "tests/testutil.h"

#define BONECAP "build/bonecap"
#define MODEL "configs/models/pig_fullbody.json"

static char tmpdir[64];

static int setup(void **state)
{
    snprintf(tmpdir, sizeof tmpdir, "/tmp/bonecap-cli-XXXXXX");
    assert_non_null(mkdtemp(tmpdir));
    char cmd[512];
    snprintf(cmd, sizeof cmd,
             BONECAP " synth --model " MODEL " --motion walk --seconds 2 --rate 100"
                     " --noise-mm 0.5 --occlude 0.02 --seed 7 -o %s/s",
             tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    return 0;
}

static int teardown(void **state) { return tu_remove_tree(tmpdir); }

static void test_dump_lists_every_frame_with_its_number(void **state)
{
    char cmd[512];
    snprintf(cmd, sizeof cmd, BONECAP " c3d dump %s/s/walk.c3d --frames 11:20", tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    char *out = tu_slurp(tmpdir, "out", NULL);
    int n = 0;
    for (char *l = strtok(out, "\n"); l; l = strtok(NULL, "\n"), n++) {
        json_error_t e;
        json_t *j = json_loads(l, 0, &e);
        assert_non_null(j);
        assert_int_equal(json_integer_value(json_object_get(j, "frame")), 11 + n);
        json_t *m = json_object_get(j, "markers");
        assert_int_equal(json_object_size(m), 40);
        json_t *lasi = json_object_get(m, "LASI");
        assert_true(json_is_null(lasi) || json_array_size(lasi) == 3);
        json_decref(j);
    }
    assert_int_equal(n, 10);
    free(out);
}

static void test_solve_writes_one_frame_object_per_frame(void **state)
{
    char cmd[512];
    snprintf(cmd, sizeof cmd,
             BONECAP " solve %s/s/walk.c3d --subject " MODEL " --units m -o %s/bones.ndjson",
             tmpdir, tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "err", "200 frames");
    char *out = tu_slurp(tmpdir, "bones.ndjson", NULL);
    char *truth = tu_slurp(tmpdir, "s/walk_truth.ndjson", NULL);
    char *save_o, *save_t;
    char *lo = strtok_r(out, "\n", &save_o), *lt = strtok_r(truth, "\n", &save_t);
    int n = 0;
    double worst = 0;
    for (; lo && lt; lo = strtok_r(NULL, "\n", &save_o), lt = strtok_r(NULL, "\n", &save_t), n++) {
        json_error_t e;
        json_t *jo = json_loads(lo, 0, &e), *jt = json_loads(lt, 0, &e);
        assert_non_null(jo);
        assert_non_null(jt);
        assert_string_equal(json_string_value(json_object_get(jo, "type")), "frame");
        assert_int_equal(json_integer_value(json_object_get(jo, "frame")), n + 1);
        assert_string_equal(json_string_value(json_object_get(jo, "units")), "m");
        json_t *so = json_array_get(json_object_get(jo, "subjects"), 0);
        json_t *st = json_array_get(json_object_get(jt, "subjects"), 0);
        json_t *bo = json_object_get(so, "bones"), *bt = json_object_get(st, "bones");
        assert_int_equal(json_array_size(bo), 19);
        assert_non_null(json_object_get(so, "joint_gaps_mm"));
        /* pelvis position (m) against the truth (mm) */
        json_t *po = json_object_get(json_array_get(bo, 0), "p");
        json_t *pt = json_object_get(json_array_get(bt, 0), "p");
        for (int c = 0; c < 3; c++) {
            double d = fabs(json_real_value(json_array_get(po, c)) * 1000 -
                            json_number_value(json_array_get(pt, c)));
            if (d > worst)
                worst = d;
        }
        json_decref(jo);
        json_decref(jt);
    }
    assert_int_equal(n, 200);
    assert_null(lo);
    assert_true(worst < 5.0); /* 0.5 mm noise: pelvis within a few mm */
    free(out);
    free(truth);
}

static void test_truncated_c3d_names_file_and_byte(void **state)
{
    char cmd[512];
    snprintf(cmd, sizeof cmd, "head -c 3000 %s/s/walk.c3d > %s/cut.c3d", tmpdir, tmpdir);
    assert_int_equal(system(cmd), 0);
    snprintf(cmd, sizeof cmd, BONECAP " c3d info %s/cut.c3d", tmpdir);
    assert_int_not_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "err", "cut.c3d: byte ");
    snprintf(cmd, sizeof cmd, BONECAP " solve %s/cut.c3d --subject " MODEL, tmpdir);
    assert_int_not_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "err", "cut.c3d: byte ");
}

static void test_bad_subject_names_line_column_and_path(void **state)
{
    char cmd[512];
    /* femur_l's parent misspelt: the loader must say where */
    snprintf(cmd, sizeof cmd,
             "sed '0,/\"parent\": \"pelvis\"/s//\"parent\": \"pelvix\"/' " MODEL " > %s/bad.json",
             tmpdir);
    assert_int_equal(system(cmd), 0);
    snprintf(cmd, sizeof cmd, BONECAP " solve %s/s/walk.c3d --subject %s/bad.json", tmpdir, tmpdir);
    assert_int_not_equal(tu_run(cmd, tmpdir), 0);
    char *e = tu_slurp(tmpdir, "err", NULL);
    char want[160];
    snprintf(want, sizeof want, "%s/bad.json:", tmpdir);
    assert_non_null(strstr(e, want));
    assert_non_null(strstr(e, ".parent"));
    assert_non_null(strstr(e, "pelvix"));
    int line = 0, col = 0;
    const char *p = strstr(e, want) + strlen(want);
    assert_int_equal(sscanf(p, "%d:%d", &line, &col), 2);
    assert_true(line > 1 && col > 1);
    free(e);
}

static void test_bad_options_are_refused(void **state)
{
    char cmd[512];
    snprintf(cmd, sizeof cmd, BONECAP " synth --model " MODEL " --motion walk --rate 0 -o %s/x",
             tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "--rate");
    snprintf(cmd, sizeof cmd, BONECAP " solve %s/s/walk.c3d --subject " MODEL " --units km",
             tmpdir);
    assert_int_equal(tu_run(cmd, tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "--units");
    assert_int_equal(tu_run(BONECAP " frobnicate", tmpdir), 2);
    tu_assert_file_has(tmpdir, "err", "unknown command");
    snprintf(cmd, sizeof cmd, BONECAP " c3d info %s/does-not-exist.c3d", tmpdir);
    assert_int_not_equal(tu_run(cmd, tmpdir), 0);
    tu_assert_file_has(tmpdir, "err", "does-not-exist.c3d: No such file");
}

int main(void)
{
    if (access(BONECAP, X_OK) != 0) {
        fprintf(stderr, "test_cli: %s not built (run make first)\n", BONECAP);
        return 1;
    }
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_dump_lists_every_frame_with_its_number),
        cmocka_unit_test(test_solve_writes_one_frame_object_per_frame),
        cmocka_unit_test(test_truncated_c3d_names_file_and_byte),
        cmocka_unit_test(test_bad_subject_names_line_column_and_path),
        cmocka_unit_test(test_bad_options_are_refused),
    };
    return cmocka_run_group_tests(tests, setup, teardown);
}
