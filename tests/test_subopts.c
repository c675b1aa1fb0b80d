/* test_subopts.c - per-subscriber query options: every option, defaults,
 * canonical keys, and each bad value named in the error. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <stdio.h>
#include <string.h>

#include "server/config.h"
#include "server/subopts.h"

static int parse(const char *q, srv_subopts *o, char *err)
{
    return srv_subopts_parse(q, strlen(q), o, err, 256);
}

static void test_defaults_are_json_metres_zup_every_frame(void **state)
{
    srv_subopts o;
    char err[256];
    assert_int_equal(parse("", &o, err), 0);
    assert_int_equal(o.format, SRV_FORMAT_JSON);
    assert_int_equal(o.units, PROTO_UNITS_M);
    assert_int_equal(o.axes, PROTO_AXES_ZUP);
    assert_int_equal(o.decimate, 1);
    assert_int_equal(o.nsubjects, 0);
    assert_int_equal(o.nbones, 0);
    char key[256];
    assert_int_equal(srv_subopts_key(&o, key, sizeof key),
                     (int)strlen("format=json&units=m&axes=zup&subjects=&bones="));
    assert_string_equal(key, "format=json&units=m&axes=zup&subjects=&bones=");
}

static void test_every_option_parses(void **state)
{
    srv_subopts o;
    char err[256];
    assert_int_equal(parse("format=binary&units=mm&axes=yup-left&decimate=5&subjects=Zed,Al%20B"
                           "&bones=femur_l,pelvis,femur_l&filter=none&&",
                           &o, err),
                     0);
    assert_int_equal(o.format, SRV_FORMAT_BINARY);
    assert_int_equal(o.units, PROTO_UNITS_MM);
    assert_int_equal(o.axes, PROTO_AXES_YUP_LEFT);
    assert_int_equal(o.decimate, 5);
    assert_int_equal(o.nsubjects, 2);
    assert_string_equal(o.subjects[0], "Al B");
    assert_string_equal(o.subjects[1], "Zed");
    assert_int_equal(o.nbones, 2); /* sorted, duplicate removed */
    assert_string_equal(o.bones[0], "femur_l");
    assert_string_equal(o.bones[1], "pelvis");
    char key[256];
    srv_subopts_key(&o, key, sizeof key);
    assert_string_equal(
        key, "format=binary&units=mm&axes=yup-left&subjects=Al B,Zed&bones=femur_l,pelvis");
    assert_int_equal(parse("axes=yup&units=m&format=json&subjects=A+B", &o, err), 0);
    assert_int_equal(o.axes, PROTO_AXES_YUP);
    assert_string_equal(o.subjects[0], "A B");
    assert_int_equal(parse("axes=zup&decimate=1000", &o, err), 0);
    assert_int_equal(o.decimate, 1000);
}

static void test_copy_repoints_names(void **state)
{
    srv_subopts a, b;
    char err[256];
    assert_int_equal(parse("bones=x,y", &a, err), 0);
    srv_subopts_copy(&b, &a);
    memset(&a, 0, sizeof a);
    assert_string_equal(b.bones[0], "x");
    assert_string_equal(b.bones[1], "y");
}

static void test_keys_equal_when_output_bytes_equal(void **state)
{
    srv_subopts a, b;
    char err[256], ka[256], kb[256];
    assert_int_equal(parse("bones=b,a&decimate=2", &a, err), 0);
    assert_int_equal(parse("units=m&bones=a,b,a", &b, err), 0);
    srv_subopts_key(&a, ka, sizeof ka);
    srv_subopts_key(&b, kb, sizeof kb);
    assert_string_equal(ka, kb);
    assert_int_equal(srv_subopts_key(&a, ka, 10), -1);
}

/* filter=oneeuro selects the filtered stream and shows in the key (so its
 * encodings are never shared with the raw stream's); filter=none is the
 * raw stream with the raw stream's key, given or not. */
static void test_filter_selects_the_filtered_stream_and_keys_apart(void **state)
{
    srv_subopts o, raw, none;
    char err[256], k[256], kr[256], kn[256];
    assert_int_equal(parse("units=mm&filter=oneeuro&decimate=3", &o, err), 0);
    assert_int_equal(o.filter, SRV_FILTER_ONEEURO);
    assert_true(o.filter_given);
    assert_int_equal(o.decimate, 3);
    assert_int_equal(parse("units=mm", &raw, err), 0);
    assert_int_equal(raw.filter, SRV_FILTER_NONE);
    assert_false(raw.filter_given);
    assert_int_equal(parse("filter=none&units=mm", &none, err), 0);
    assert_int_equal(none.filter, SRV_FILTER_NONE);
    assert_true(none.filter_given);
    assert_int_equal(srv_subopts_key(&o, k, sizeof k),
                     (int)strlen("format=json&units=mm&axes=zup&subjects=&bones=&filter=oneeuro"));
    assert_string_equal(k, "format=json&units=mm&axes=zup&subjects=&bones=&filter=oneeuro");
    srv_subopts_key(&raw, kr, sizeof kr);
    srv_subopts_key(&none, kn, sizeof kn);
    assert_string_equal(kr, "format=json&units=mm&axes=zup&subjects=&bones=");
    assert_string_equal(kn, kr);
    /* a buffer that holds the raw key but not the filter part */
    assert_int_equal(srv_subopts_key(&o, k, strlen(kr) + 5), -1);
    /* a copy keeps it */
    srv_subopts c;
    srv_subopts_copy(&c, &o);
    assert_int_equal(c.filter, SRV_FILTER_ONEEURO);
}

static void expect_error(const char *q, const char *want)
{
    srv_subopts o;
    srv_subopts_init(&o);
    o.decimate = 77; /* untouched on failure */
    char err[256];
    assert_int_equal(parse(q, &o, err), SRV_EINVAL);
    assert_string_equal(err, want);
    assert_int_equal(o.decimate, 77);
}

static void test_bad_values_are_named(void **state)
{
    expect_error("format=xml", "format: 'xml' is not json or binary");
    expect_error("units=cm", "units: 'cm' is not m or mm");
    expect_error("axes=xup", "axes: 'xup' is not zup, yup or yup-left");
    expect_error("decimate=0", "decimate: '0' is not an integer 1..1000");
    expect_error("decimate=1001", "decimate: '1001' is not an integer 1..1000");
    expect_error("decimate=-2", "decimate: '-2' is not an integer 1..1000");
    expect_error("decimate=2x", "decimate: '2x' is not an integer 1..1000");
    expect_error("decimate=", "decimate: empty value");
    expect_error("decimate", "decimate: empty value");
    expect_error("filter=lowpass", "filter: 'lowpass' is not none or oneeuro");
    expect_error("filter=oneeuro&filter=none", "filter: given twice");
    expect_error("filter=", "filter: empty value");
    expect_error("filter=OneEuro", "filter: 'OneEuro' is not none or oneeuro");
    expect_error(
        "color=red",
        "'color': unknown option (format, units, axes, decimate, subjects, bones, filter)");
    expect_error("units=m&units=mm", "units: given twice");
    expect_error("bones=a,,b", "bones: empty name in the list");
    expect_error("subjects=%zz", "subjects: bad percent-escape or control character");
    expect_error("subjects=%0a", "subjects: bad percent-escape or control character");
    expect_error("subjects=%4", "subjects: bad percent-escape or control character");
    expect_error("bones=0123456789012345678901234567890123456789012345678901234567890123",
                 "bones: name '0123456789012345678901234567890123456789...' longer than 63 bytes");
    char q[400] = "bones=";
    for (int i = 0; i < 33; i++)
        snprintf(q + strlen(q), sizeof q - strlen(q), "%sb%d", i ? "," : "", i);
    expect_error(q, "bones: more than 32 names");
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_defaults_are_json_metres_zup_every_frame),
        cmocka_unit_test(test_every_option_parses),
        cmocka_unit_test(test_copy_repoints_names),
        cmocka_unit_test(test_keys_equal_when_output_bytes_equal),
        cmocka_unit_test(test_filter_selects_the_filtered_stream_and_keys_apart),
        cmocka_unit_test(test_bad_values_are_named),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
