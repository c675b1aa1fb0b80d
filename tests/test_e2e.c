/* test_e2e.c - the live path end to end, as a studio runs it: a subject is
 * calibrated from a real Plug-in Gait static trial, bonecapd serves it, the
 * matching motion trial is replayed as a live UDP feed, and a WebSocket and
 * a UDP subscriber (bonecap tail) receive every frame - in order, none
 * missing, finite, and equal to `bonecap solve` on the same file. Hostile
 * datagrams and HTTP requests sent meanwhile are counted, not fatal.
 * Runs build/bonecapd and build/bonecap as child processes. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <jansson.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "protocol/ingest.h"
#include "tests/testdata.h"
#include "tests/http_get.h"

#include "tests/testutil.h"

#define STATIC_TRIAL "c3d/pyCGM/Static_trial.c3d"
#define MOTION_TRIAL "c3d/pyCGM/Movement_trial.c3d"
#define MOTION_FRAMES 323
#define MOTION_FIRST 695

static json_t *health(int port) { return http_get_json(port, "/health"); }

static char dir[64];

static size_t subscribers(int port)
{
    json_t *h = health(port);
    size_t n = h ? json_array_size(json_object_get(h, "subscribers")) : 0;
    json_decref(h);
    return n;
}

/* Hostile input while serving: garbage and truncated datagrams at the ingest
 * port, a garbage and an oversized HTTP request. */
static int hostile(int ingest_port, int http_port)
{
    int fd = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in a = {.sin_family = AF_INET,
                            .sin_port = htons((uint16_t)ingest_port),
                            .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    uint8_t pkt[1200];
    unsigned seed = 99;
    int sent = 0;
    for (int i = 0; i < 200; i++) {
        size_t n = 1 + (size_t)(rand_r(&seed) % sizeof pkt);
        for (size_t k = 0; k < n; k++)
            pkt[k] = (uint8_t)rand_r(&seed);
        if (i % 2) /* a plausible header with garbage behind it */
            memcpy(pkt, "BCAP\x01\x02\x20\x00", n < 8 ? n : 8);
        if (sendto(fd, pkt, n, 0, (struct sockaddr *)&a, sizeof a) == (ssize_t)n)
            sent++;
    }
    close(fd);
    int t = socket(AF_INET, SOCK_STREAM, 0);
    a.sin_port = htons((uint16_t)http_port);
    if (connect(t, (struct sockaddr *)&a, sizeof a) == 0) {
        const char junk[] = "\x16\x03\x01\x02\x00GARBAGE / HTTP/9.9\r\n\r\n";
        ssize_t w = write(t, junk, sizeof junk - 1);
        (void)w;
    }
    close(t);
    t = socket(AF_INET, SOCK_STREAM, 0);
    if (connect(t, (struct sockaddr *)&a, sizeof a) == 0) {
        char big[70000];
        memset(big, 'A', sizeof big);
        memcpy(big, "GET /", 5);
        ssize_t w = write(t, big, sizeof big);
        (void)w;
    }
    close(t);
    return sent;
}

static json_t *load_lines(const char *name, size_t *nframes)
{
    char path[128];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    FILE *f = fopen(path, "r");
    assert_non_null(f);
    json_t *frames = json_array();
    char *line = NULL;
    size_t cap = 0;
    while (getline(&line, &cap, f) > 0) {
        json_error_t e;
        json_t *j = json_loads(line, 0, &e);
        if (!j)
            fail_msg("%s: not JSON: %.80s", name, line);
        const char *type = json_string_value(json_object_get(j, "type"));
        if (type && !strcmp(type, "frame"))
            json_array_append(frames, j);
        json_decref(j);
    }
    free(line);
    fclose(f);
    *nframes = json_array_size(frames);
    return frames;
}

/* Every frame once, in order, finite, and equal to the offline solve. */
static void check_stream(const char *name, json_t *offline)
{
    size_t n;
    json_t *frames = load_lines(name, &n);
    if (n != MOTION_FRAMES)
        fail_msg("%s: %zu frames, want %d", name, n, MOTION_FRAMES);
    double worst = 0;
    for (size_t i = 0; i < n; i++) {
        json_t *f = json_array_get(frames, i), *o = json_array_get(offline, i);
        assert_int_equal(json_integer_value(json_object_get(f, "frame")), MOTION_FIRST + (long)i);
        assert_int_equal(json_integer_value(json_object_get(o, "frame")), MOTION_FIRST + (long)i);
        json_t *lb = json_object_get(json_array_get(json_object_get(f, "subjects"), 0), "bones");
        json_t *ob = json_object_get(json_array_get(json_object_get(o, "subjects"), 0), "bones");
        assert_int_equal(json_array_size(lb), json_array_size(ob));
        for (size_t b = 0; b < json_array_size(lb); b++) {
            json_t *x = json_array_get(lb, b), *y = json_array_get(ob, b);
            assert_string_equal(json_string_value(json_object_get(x, "name")),
                                json_string_value(json_object_get(y, "name")));
            assert_string_equal(json_string_value(json_object_get(x, "state")),
                                json_string_value(json_object_get(y, "state")));
            const char *keys[2] = {"p", "q"};
            for (int k = 0; k < 2; k++) {
                json_t *xa = json_object_get(x, keys[k]), *ya = json_object_get(y, keys[k]);
                assert_int_equal(json_array_size(xa), k ? 4 : 3);
                for (size_t c = 0; c < json_array_size(xa); c++) {
                    json_t *xv = json_array_get(xa, c), *yv = json_array_get(ya, c);
                    assert_true(json_is_number(xv)); /* finite: null is never a number */
                    double d = fabs(json_number_value(xv) - json_number_value(yv));
                    if (d > worst)
                        worst = d;
                }
            }
        }
    }
    fprintf(stderr, "  %s: %zu frames %d..%zu in order, worst difference from bonecap solve %g\n",
            name, n, MOTION_FIRST, MOTION_FIRST + n - 1, worst);
    assert_true(worst <= 1e-6);
    json_decref(frames);
}

static void test_replay_reaches_websocket_and_udp_subscribers_complete(void **state)
{
    TD_REQUIRE();
    char st[512], mo[512];
    td_path(st, sizeof st, STATIC_TRIAL);
    td_path(mo, sizeof mo, MOTION_TRIAL);
    if (access(st, R_OK) || access(mo, R_OK)) {
        fprintf(stderr, "skip: %s or %s absent\n", st, mo);
        skip();
    }
    snprintf(dir, sizeof dir, "/tmp/bonecap-e2e-XXXXXX");
    assert_non_null(mkdtemp(dir));

    char subject[128], config[128], cmd[1024];
    snprintf(subject, sizeof subject, "%s/subject.json", dir);
    snprintf(cmd, sizeof cmd, "build/bonecap calibrate static %s -o %s 2>/dev/null", st, subject);
    assert_int_equal(system(cmd), 0);

    int in_port = tu_free_port(SOCK_DGRAM), http_port = tu_free_port(SOCK_STREAM);
    int sub_port = tu_free_port(SOCK_DGRAM);
    snprintf(config, sizeof config, "%s/config.json", dir);
    FILE *c = fopen(config, "w");
    assert_non_null(c);
    fprintf(c,
            "{\"ingest\": {\"host\": \"127.0.0.1\", \"port\": %d},\n"
            " \"http\": {\"host\": \"127.0.0.1\", \"port\": %d},\n"
            " \"udp_out\": {\"host\": \"127.0.0.1\", \"port\": %d},\n"
            " \"subscribers\": {\"queue_depth\": 1024},\n"
            " \"subjects\": [\"%s\"]}\n",
            in_port, http_port, sub_port, subject);
    fclose(c);

    char *dargv[] = {"build/bonecapd", "--config", config, NULL};
    pid_t d = tu_spawn(dargv, dir, "bonecapd.");
    json_t *h = NULL;
    for (int i = 0; i < 200 && !(h = health(http_port)); i++)
        usleep(20000);
    assert_non_null(h);
    json_decref(h);

    char ws_url[128], udp_url[128], to[64];
    snprintf(ws_url, sizeof ws_url, "ws://127.0.0.1:%d/stream?units=mm", http_port);
    snprintf(udp_url, sizeof udp_url, "udp://127.0.0.1:%d?units=mm", sub_port);
    char count[16];
    snprintf(count, sizeof count, "%d", MOTION_FRAMES);
    char *wargv[] = {"build/bonecap", "tail", ws_url,      "--json", "--quiet",
                     "--count",       count,  "--seconds", "60",     NULL};
    char *uargv[] = {"build/bonecap", "tail", udp_url,     "--json", "--quiet",
                     "--count",       count,  "--seconds", "60",     NULL};
    pid_t w = tu_spawn(wargv, dir, "ws."), u = tu_spawn(uargv, dir, "udp.");
    for (int i = 0; i < 200 && subscribers(http_port) < 2; i++)
        usleep(20000);
    assert_int_equal(subscribers(http_port), 2);

    int bad = hostile(in_port, http_port);

    snprintf(to, sizeof to, "127.0.0.1:%d", in_port);
    char *rargv[] = {"build/bonecap", "replay", mo, "--to", to, "--speed", "4", NULL};
    pid_t r = tu_spawn(rargv, dir, "replay.");
    assert_int_equal(tu_wait(r, 60000), 0);
    assert_int_equal(tu_wait(w, 30000), 0);
    assert_int_equal(tu_wait(u, 30000), 0);

    /* the daemon counted the hostile datagrams and kept serving */
    h = health(http_port);
    assert_non_null(h);
    json_t *fr = json_object_get(h, "frames");
    json_int_t malformed = json_integer_value(json_object_get(fr, "malformed"));
    json_int_t published = json_integer_value(json_object_get(fr, "published"));
    fprintf(stderr, "  daemon: %lld published, %lld malformed of %d hostile datagrams\n",
            (long long)published, (long long)malformed, bad);
    assert_true(malformed >= bad / 2);
    assert_true(published >= MOTION_FRAMES);
    json_decref(h);

    kill(d, SIGTERM);
    assert_int_equal(tu_wait(d, 10000), 0);

    snprintf(cmd, sizeof cmd,
             "build/bonecap solve %s --subject %s --units mm --quiet -o %s/solve.ndjson", mo,
             subject, dir);
    assert_int_equal(system(cmd), 0);
    size_t n;
    json_t *offline = load_lines("solve.ndjson", &n);
    assert_int_equal(n, MOTION_FRAMES);
    check_stream("ws.out", offline);
    check_stream("udp.out", offline);
    json_decref(offline);

    assert_int_equal(tu_remove_tree(dir), 0);
}

int main(void)
{
    if (access("build/bonecapd", X_OK) || access("build/bonecap", X_OK)) {
        fprintf(stderr, "test_e2e: build/bonecapd and build/bonecap must be built first\n");
        return 1;
    }
    signal(SIGPIPE, SIG_IGN);
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_replay_reaches_websocket_and_udp_subscribers_complete),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
