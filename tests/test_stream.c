/* test_stream.c - the published frame object: exact bytes, units, limits. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <jansson.h>
#include <math.h>
#include <string.h>

#include "protocol/stream.h"
#include "protocol/trial.h"

static proto_bone_frame bones[2] = {
    {"pelvis", {100.0, -20.5, 950.25}, {0, 0, 0.7071068, 0.7071068}, "tracked", 0.812, 4},
    {"femur_l", {80.0, 70.0, 900.0}, {0, 0, 0, 1}, "predicted", 0.0, 0},
};
static const char *gap_names[1] = {"femur_l"};

static void test_golden_mm(void **state)
{
    double gaps[1] = {1.25};
    proto_subject_frame s = {"Col", 2, bones, 1, gap_names, gaps};
    proto_frame f = {695, 120.0, "00:00:05:94", 1, &s};
    char buf[1024];
    int n = proto_frame_json(&f, PROTO_UNITS_MM, buf, sizeof buf);
    const char *want =
        "{\"type\":\"frame\",\"frame\":695,\"rate\":120,\"timecode\":\"00:00:05:94\","
        "\"units\":\"mm\",\"subjects\":[{\"name\":\"Col\",\"bones\":["
        "{\"name\":\"pelvis\",\"p\":[100.000,-20.500,950.250],\"q\":[0.0000000,0.0000000,"
        "0.7071068,0.7071068],\"state\":\"tracked\",\"err_mm\":0.812,\"markers\":4},"
        "{\"name\":\"femur_l\",\"p\":[80.000,70.000,900.000],\"q\":[0.0000000,0.0000000,"
        "0.0000000,1.0000000],\"state\":\"predicted\",\"err_mm\":0.000,\"markers\":0}],"
        "\"joint_gaps_mm\":{\"femur_l\":1.250}}]}\n";
    assert_string_equal(buf, want);
    assert_int_equal(n, (int)strlen(want));
}

static void test_metres_and_nan(void **state)
{
    double gaps[1] = {NAN};
    proto_subject_frame s = {"A\"B", 2, bones, 1, gap_names, gaps};
    proto_frame f = {1, 69.99, "00:00:00:00", 1, &s};
    char buf[1024];
    int n = proto_frame_json(&f, PROTO_UNITS_M, buf, sizeof buf);
    assert_true(n > 0);
    json_error_t e;
    json_t *j = json_loads(buf, 0, &e);
    assert_non_null(j);
    json_t *s0 = json_array_get(json_object_get(j, "subjects"), 0);
    assert_string_equal(json_string_value(json_object_get(s0, "name")), "A\"B");
    json_t *p = json_object_get(json_array_get(json_object_get(s0, "bones"), 0), "p");
    assert_float_equal(json_real_value(json_array_get(p, 2)), 0.95025, 1e-9);
    assert_true(json_is_null(json_object_get(json_object_get(s0, "joint_gaps_mm"), "femur_l")));
    assert_string_equal(json_string_value(json_object_get(j, "units")), "m");
    json_decref(j);
}

static void test_truncation(void **state)
{
    proto_subject_frame s = {"Col", 2, bones, 0, NULL, NULL};
    proto_frame f = {1, 100, "00:00:00:00", 1, &s};
    char buf[1024];
    int full = proto_frame_json(&f, PROTO_UNITS_MM, buf, sizeof buf);
    assert_true(full > 0);
    assert_null(strstr(buf, "joint_gaps_mm"));
    /* every buffer shorter than the line + NUL must be refused */
    for (int size = 1; size <= full; size++)
        assert_int_equal(proto_frame_json(&f, PROTO_UNITS_MM, buf, (size_t)size), PROTO_ETRUNC);
    assert_int_equal(proto_frame_json(&f, PROTO_UNITS_MM, buf, (size_t)full + 1), full);
}

static void test_timecode(void **state)
{
    char tc[16];
    proto_timecode(695, 695, 120, tc);
    assert_string_equal(tc, "00:00:00:00");
    proto_timecode(695 + 120 * 61 + 7, 695, 120, tc);
    assert_string_equal(tc, "00:01:01:07");
    proto_timecode(1 + 250 * 3600 * 2 + 249, 1, 250, tc);
    assert_string_equal(tc, "02:00:00:249");
    proto_timecode(70, 1, 69.99, tc); /* 69 frames = 0.9859 s */
    assert_string_equal(tc, "00:00:00:69");
}

static void test_names_escaped_exactly_and_truncation_still_refused(void **state)
{
    proto_subject_frame s = {"q\"b\\s\x01"
                             "e",
                             0,
                             bones,
                             0,
                             NULL,
                             NULL};
    proto_frame f = {7, 100, "00:00:00:07", 1, &s};
    char buf[256];
    int n = proto_frame_json(&f, PROTO_UNITS_MM, buf, sizeof buf);
    const char *want = "{\"type\":\"frame\",\"frame\":7,\"rate\":100,\"timecode\":\"00:00:00:07\","
                       "\"units\":\"mm\",\"subjects\":[{\"name\":\"q\\\"b\\\\s\\u0001e\","
                       "\"bones\":[]}]}\n";
    assert_string_equal(buf, want);
    assert_int_equal(n, (int)strlen(want));
    for (int size = 1; size <= n; size++)
        assert_int_equal(proto_frame_json(&f, PROTO_UNITS_MM, buf, (size_t)size), PROTO_ETRUNC);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_golden_mm),
        cmocka_unit_test(test_metres_and_nan),
        cmocka_unit_test(test_truncation),
        cmocka_unit_test(test_timecode),
        cmocka_unit_test(test_names_escaped_exactly_and_truncation_still_refused),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
