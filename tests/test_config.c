/* test_config.c - bonecapd configuration: the defaults, configs/default.json
 * (equal to them), every key's validation with the JSON path and message it
 * reports, syntax errors with line:column, and untouched output on failure. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <stdio.h>
#include <string.h>

#include "server/config.h"

static void test_defaults_are_the_documented_values(void **state)
{
    srv_config c;
    srv_config_init(&c);
    assert_string_equal(c.ingest.host, "127.0.0.1");
    assert_int_equal(c.ingest.port, 51001);
    assert_int_equal(c.ingest_buffers, 2);
    assert_int_equal(c.ingest_batch, 16);
    assert_string_equal(c.http.host, "127.0.0.1");
    assert_int_equal(c.http.port, 8080);
    assert_string_equal(c.stream_path, "/stream");
    assert_int_equal(c.max_clients, 64);
    assert_string_equal(c.udp_subscribe.host, "127.0.0.1");
    assert_int_equal(c.udp_subscribe.port, 51002);
    assert_true(c.lease_s == 10);
    assert_int_equal(c.ntargets, 0);
    assert_int_equal(c.queue_depth, 64);
    assert_int_equal(c.nsubjects, 1);
    assert_string_equal(c.subjects[0], "configs/models/pig_fullbody.json");
    assert_int_equal(c.workers, 0);
    assert_int_equal(c.ring_frames, 64);
    assert_int_equal(c.slots, 64);
    assert_true(c.frame_timeout_ms == 100);
    assert_true(c.demo_rate == 120);
    assert_string_equal(c.demo_motion, "walk");
    assert_true(c.demo_noise_mm == 0.5);
    assert_true(c.demo_occlude == 0.02);
    assert_int_equal(c.log_level, SRV_LOG_INFO);
    srv_config_error err;
    assert_int_equal(srv_config_check(&c, &err), 0);
}

static void test_default_json_loads_and_equals_the_defaults(void **state)
{
    srv_config d, c;
    srv_config_init(&d);
    srv_config_init(&c);
    srv_config_error err;
    int rc = srv_config_load("configs/default.json", &c, &err);
    if (rc) {
        char line[600];
        srv_config_error_format(&err, line, sizeof line);
        fail_msg("%s", line);
    }
    assert_memory_equal(&c, &d, sizeof c);
}

static void test_every_key_is_applied(void **state)
{
    const char *j =
        "{\"ingest\":{\"host\":\"::1\",\"port\":6000,\"buffers\":3,\"batch\":4},"
        "\"http\":{\"host\":\"0.0.0.0\",\"port\":6001,\"stream_path\":\"/s\",\"max_clients\":5},"
        "\"udp_out\":{\"host\":\"127.0.0.2\",\"port\":6002,\"lease_s\":2.5,\"targets\":"
        "[{\"host\":\"10.0.0.1\",\"port\":7000,\"options\":\"units=mm\"},{\"port\":7001}]},"
        "\"subscribers\":{\"queue_depth\":7},"
        "\"subjects\":[\"a.json\",\"b.json\"],"
        "\"pipeline\":{\"workers\":3,\"ring_frames\":128,\"slots\":9,\"frame_timeout_ms\":1.5},"
        "\"demo\":{\"rate\":250,\"motion\":\"run\",\"noise_mm\":0,\"occlude\":0.5},"
        "\"log\":{\"level\":\"debug\"},\"comment\":\"x\"}";
    srv_config c;
    srv_config_init(&c);
    srv_config_error err;
    assert_int_equal(srv_config_parse(j, strlen(j), "t.json", &c, &err), 0);
    assert_string_equal(c.ingest.host, "::1");
    assert_int_equal(c.ingest.port, 6000);
    assert_int_equal(c.ingest_buffers, 3);
    assert_int_equal(c.ingest_batch, 4);
    assert_string_equal(c.http.host, "0.0.0.0");
    assert_int_equal(c.http.port, 6001);
    assert_string_equal(c.stream_path, "/s");
    assert_int_equal(c.max_clients, 5);
    assert_string_equal(c.udp_subscribe.host, "127.0.0.2");
    assert_int_equal(c.udp_subscribe.port, 6002);
    assert_true(c.lease_s == 2.5);
    assert_int_equal(c.ntargets, 2);
    assert_string_equal(c.targets[0].addr.host, "10.0.0.1");
    assert_int_equal(c.targets[0].addr.port, 7000);
    assert_string_equal(c.targets[0].options, "units=mm");
    assert_string_equal(c.targets[1].addr.host, "127.0.0.1");
    assert_int_equal(c.targets[1].addr.port, 7001);
    assert_string_equal(c.targets[1].options, "");
    assert_int_equal(c.queue_depth, 7);
    assert_int_equal(c.nsubjects, 2);
    assert_string_equal(c.subjects[1], "b.json");
    assert_int_equal(c.workers, 3);
    assert_int_equal(c.ring_frames, 128);
    assert_int_equal(c.slots, 9);
    assert_true(c.frame_timeout_ms == 1.5);
    assert_true(c.demo_rate == 250);
    assert_string_equal(c.demo_motion, "run");
    assert_true(c.demo_noise_mm == 0);
    assert_true(c.demo_occlude == 0.5);
    assert_int_equal(c.log_level, SRV_LOG_DEBUG);
}

typedef struct bad_case {
    const char *json;
    const char *path;
    const char *msg;
} bad_case;

static const bad_case bad[] = {
    {"[]", "$", "the configuration must be a JSON object"},
    {"{\"ingset\":{}}", "$.ingset", "unknown key"},
    {"{\"ingest\":3}", "$.ingest", "must be an object"},
    {"{\"ingest\":{\"prot\":1}}", "$.ingest.prot", "unknown key"},
    {"{\"ingest\":{\"host\":\"localhost\"}}", "$.ingest.host",
     "\"localhost\" is not a numeric IPv4 or IPv6 address"},
    {"{\"ingest\":{\"host\":\"\"}}", "$.ingest.host", "must not be empty"},
    {"{\"ingest\":{\"host\":5}}", "$.ingest.host", "must be a string"},
    {"{\"ingest\":{\"port\":0}}", "$.ingest.port", "0 is out of range [1, 65535]"},
    {"{\"ingest\":{\"port\":65536}}", "$.ingest.port", "65536 is out of range [1, 65535]"},
    {"{\"ingest\":{\"port\":\"80\"}}", "$.ingest.port", "must be an integer in [1, 65535]"},
    {"{\"ingest\":{\"port\":80.5}}", "$.ingest.port", "must be an integer in [1, 65535]"},
    {"{\"ingest\":{\"buffers\":0}}", "$.ingest.buffers", "0 is out of range [1, 64]"},
    {"{\"ingest\":{\"batch\":21}}", "$.ingest.batch", "21 is out of range [1, 20]"},
    {"{\"http\":{\"port\":-1}}", "$.http.port", "-1 is out of range [1, 65535]"},
    {"{\"http\":{\"stream_path\":\"stream\"}}", "$.http.stream_path",
     "must start with '/' and contain no '?', '#' or whitespace"},
    {"{\"http\":{\"stream_path\":\"/a?b\"}}", "$.http.stream_path",
     "must start with '/' and contain no '?', '#' or whitespace"},
    {"{\"http\":{\"max_clients\":0}}", "$.http.max_clients", "0 is out of range [1, 4096]"},
    {"{\"udp_out\":{\"lease_s\":0.1}}", "$.udp_out.lease_s", "0.1 is out of range [0.5, 3600]"},
    {"{\"udp_out\":{\"lease_s\":\"x\"}}", "$.udp_out.lease_s", "must be a number in [0.5, 3600]"},
    {"{\"udp_out\":{\"port\":51001}}", "$.udp_out.port",
     "127.0.0.1:51001 is also the ingest address ($.ingest)"},
    {"{\"udp_out\":{\"targets\":{}}}", "$.udp_out.targets", "must be an array"},
    {"{\"udp_out\":{\"targets\":[5]}}", "$.udp_out.targets[0]",
     "must be an object {\"host\", \"port\", \"options\"}"},
    {"{\"udp_out\":{\"targets\":[{\"port\":1},{\"host\":\"1.2.3.4\"}]}}",
     "$.udp_out.targets[1].port", "required"},
    {"{\"udp_out\":{\"targets\":[{\"port\":1,\"opts\":\"\"}]}}", "$.udp_out.targets[0].opts",
     "unknown key"},
    {"{\"udp_out\":{\"targets\":[{\"port\":1,\"host\":\"x\"}]}}", "$.udp_out.targets[0].host",
     "\"x\" is not a numeric IPv4 or IPv6 address"},
    {"{\"subscribers\":{\"queue_depth\":5000}}", "$.subscribers.queue_depth",
     "5000 is out of range [1, 4096]"},
    {"{\"subjects\":\"a.json\"}", "$.subjects", "must be an array of subject file names"},
    {"{\"subjects\":[]}", "$.subjects", "must list 1 to 32 subject files"},
    {"{\"subjects\":[\"a\",\"\"]}", "$.subjects[1]", "must be a non-empty string (a subject file)"},
    {"{\"subjects\":[3]}", "$.subjects[0]", "must be a non-empty string (a subject file)"},
    {"{\"pipeline\":{\"workers\":65}}", "$.pipeline.workers", "65 is out of range [0, 64]"},
    {"{\"pipeline\":{\"ring_frames\":100}}", "$.pipeline.ring_frames", "100 is not a power of two"},
    {"{\"pipeline\":{\"ring_frames\":1}}", "$.pipeline.ring_frames",
     "1 is out of range [2, 65536]"},
    {"{\"pipeline\":{\"slots\":1}}", "$.pipeline.slots", "1 is out of range [2, 4096]"},
    {"{\"pipeline\":{\"frame_timeout_ms\":0}}", "$.pipeline.frame_timeout_ms",
     "0 is out of range (0, 10000]"},
    {"{\"demo\":{\"rate\":0}}", "$.demo.rate", "0 is out of range (0, 2000]"},
    {"{\"demo\":{\"rate\":2001}}", "$.demo.rate", "2001 is out of range (0, 2000]"},
    {"{\"demo\":{\"motion\":\"dance\"}}", "$.demo.motion",
     "\"dance\" is not one of walk, run, twist, rom"},
    {"{\"demo\":{\"noise_mm\":-1}}", "$.demo.noise_mm", "-1 is out of range [0, 100]"},
    {"{\"demo\":{\"occlude\":1}}", "$.demo.occlude", "1 is out of range [0, 1)"},
    {"{\"log\":{\"level\":\"loud\"}}", "$.log.level",
     "\"loud\" is not one of debug, info, warn, error"},
    {"{\"log\":{\"colour\":1}}", "$.log.colour", "unknown key"},
};

static void test_every_bad_value_names_its_key_and_why_and_leaves_the_config_alone(void **state)
{
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        srv_config c, before;
        srv_config_init(&c);
        before = c;
        srv_config_error err;
        int rc = srv_config_parse(bad[i].json, strlen(bad[i].json), "bad.json", &c, &err);
        if (rc != SRV_ECONFIG || strcmp(err.path, bad[i].path) || strcmp(err.msg, bad[i].msg))
            fail_msg("%s: got %d %s: %s; want %s: %s", bad[i].json, rc, err.path, err.msg,
                     bad[i].path, bad[i].msg);
        assert_int_equal(err.line, 0);
        assert_memory_equal(&c, &before, sizeof c);
        char line[600], want[600];
        srv_config_error_format(&err, line, sizeof line);
        snprintf(want, sizeof want, "bad.json: %s: %s", bad[i].path, bad[i].msg);
        assert_string_equal(line, want);
    }
}

static void test_syntax_errors_give_file_line_and_column(void **state)
{
    const char *j = "{\n  \"ingest\": {\n    \"port\": 51001,\n  }\n}\n";
    srv_config c;
    srv_config_init(&c);
    srv_config_error err;
    assert_int_equal(srv_config_parse(j, strlen(j), "cfg.json", &c, &err), SRV_EPARSE);
    assert_int_equal(err.line, 4);
    assert_int_equal(err.column, 3);
    char line[600];
    srv_config_error_format(&err, line, sizeof line);
    assert_int_equal(strncmp(line, "cfg.json:4:3: ", 14), 0);

    const char *dup = "{\"log\":{},\"log\":{}}";
    assert_int_equal(srv_config_parse(dup, strlen(dup), "d.json", &c, &err), SRV_EPARSE);
    assert_non_null(strstr(err.msg, "duplicate"));
}

static void test_a_missing_file_is_an_io_error_naming_it(void **state)
{
    srv_config c;
    srv_config_init(&c);
    srv_config_error err;
    assert_int_equal(srv_config_load("/nonexistent/bonecapd.json", &c, &err), SRV_EIO);
    char line[600];
    srv_config_error_format(&err, line, sizeof line);
    assert_string_equal(line, "/nonexistent/bonecapd.json: No such file or directory");
}

static void test_check_rejects_a_filled_config_without_subjects(void **state)
{
    srv_config c;
    srv_config_init(&c);
    c.nsubjects = 0;
    srv_config_error err;
    assert_int_equal(srv_config_check(&c, &err), SRV_ECONFIG);
    assert_string_equal(err.path, "$.subjects");
    assert_string_equal(srv_strerror(SRV_ECONFIG), "invalid configuration");
    assert_string_equal(srv_log_level_name(SRV_LOG_WARN), "warn");
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_defaults_are_the_documented_values),
        cmocka_unit_test(test_default_json_loads_and_equals_the_defaults),
        cmocka_unit_test(test_every_key_is_applied),
        cmocka_unit_test(test_every_bad_value_names_its_key_and_why_and_leaves_the_config_alone),
        cmocka_unit_test(test_syntax_errors_give_file_line_and_column),
        cmocka_unit_test(test_a_missing_file_is_an_io_error_naming_it),
        cmocka_unit_test(test_check_rejects_a_filled_config_without_subjects),
    };
    return cmocka_run_group_tests_name("config", tests, NULL, NULL);
}
