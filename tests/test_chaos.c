/* test_chaos.c - every allocation the loaders and constructors make may fail:
 * failing allocation N for N = 1, 2, ... until the call succeeds must give a
 * clean error each time, never a crash, and leave nothing allocated (the
 * STYLE.md rule, as Jansson's test_chaos does). The binary replaces malloc,
 * calloc, realloc and free with counting versions over glibc's own. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/ingest.h"
#include "protocol/trial.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "tests/testutil.h"

#include "tests/alloc_fail.h"

#ifdef CHAOS
static void arm(long n)
{
    nalloc = 0;
    live = 0;
    fail_at = n;
    armed = 1;
}
static void disarm(void) { armed = 0; }
#endif

/* Runs fn(arg) failing allocation 1, 2, ... until it succeeds; each failure
 * must return < 0 and free everything; the success frees with done(). */
typedef int (*chaos_fn)(void *arg, void **out);
typedef void (*chaos_done)(void *obj);

static void chaos_run(const char *what, chaos_fn fn, chaos_done done, void *arg)
{
#ifdef CHAOS
    long n = 1;
    for (;; n++) {
        void *obj = NULL;
        arm(n);
        int rc = fn(arg, &obj);
        long made = nalloc;
        if (rc == 0) {
            /* the success path: its free releases all it took */
            assert_non_null(obj);
            done(obj);
            disarm();
            if (live != 0)
                fail_msg("%s: freeing the result left %ld block(s)", what, (long)live);
            break;
        }
        disarm();
        if (live != 0)
            fail_msg("%s: failing allocation %ld of %ld leaked %ld block(s)", what, n, made,
                     (long)live);
        assert_null(obj);
        if (n > 100000)
            fail_msg("%s: still failing after %ld allocations", what, n);
    }
    fprintf(stderr, "  %s: %ld allocation failures, each a clean error without leaks\n", what,
            n - 1);
    assert_true(n > 1); /* it does allocate, so the test exercised something */
#else
    (void)what;
    (void)fn;
    (void)done;
    (void)arg;
    skip();
#endif
}

/* Skips the calling test where allocations cannot be failed (sanitizers),
 * before it allocates anything of its own: skip() leaves the test at once. */
static void chaos_require(void)
{
#ifndef CHAOS
    skip();
#endif
}

/* ---- subjects ---- */

typedef struct text {
    char *buf;
    size_t len;
} text;

static int parse_subject(void *arg, void **out)
{
    text *t = arg;
    solver_subject *s = NULL;
    solver_error err;
    int rc = solver_subject_parse(t->buf, t->len, "good.json", &s, &err);
    if (rc == 0)
        *out = s;
    else
        assert_true(err.msg[0] != 0);
    return rc;
}
static void free_subject(void *obj) { solver_subject_free(obj); }

static void test_subject_parse_survives_every_allocation_failure(void **state)
{
    chaos_require();
    text t;
    t.buf = tu_slurp(NULL, "tests/data/subjects/good.json", &t.len);
    chaos_run("solver_subject_parse", parse_subject, free_subject, &t);
    free(t.buf);
}

static int dump_subject(void *arg, void **out)
{
    char *txt = solver_subject_dump(arg);
    *out = txt;
    return txt ? 0 : -1;
}
static void free_text(void *obj) { free(obj); }

static void test_subject_dump_survives_every_allocation_failure(void **state)
{
    chaos_require();
    text t;
    t.buf = tu_slurp(NULL, "tests/data/subjects/good.json", &t.len);
    solver_subject *s = NULL;
    assert_int_equal(solver_subject_parse(t.buf, t.len, "good.json", &s, NULL), 0);
    chaos_run("solver_subject_dump", dump_subject, free_text, s);
    solver_subject_free(s);
    free(t.buf);
}

static int new_solver(void *arg, void **out)
{
    solver *sv = NULL;
    int rc = solver_new(arg, &sv);
    if (rc == 0)
        *out = sv;
    return rc;
}
static void free_solver(void *obj) { solver_free(obj); }

static void test_solver_new_survives_every_allocation_failure(void **state)
{
    chaos_require();
    text t;
    t.buf = tu_slurp(NULL, "configs/models/pig_fullbody.json", &t.len);
    solver_subject *s = NULL;
    assert_int_equal(solver_subject_parse(t.buf, t.len, "pig_fullbody.json", &s, NULL), 0);
    chaos_run("solver_new", new_solver, free_solver, s);
    solver_subject_free(s);
    free(t.buf);
}

/* ---- recordings ---- */

typedef struct blob {
    uint8_t *buf;
    size_t len;
} blob;

static int read_trial(void *arg, void **out)
{
    blob *b = arg;
    proto_trial *t = NULL;
    proto_error err;
    int rc = proto_trial_read(b->buf, b->len, PROTO_READ_ANALOG, &t, &err);
    if (rc == 0)
        *out = t;
    return rc;
}
static void free_trial(void *obj) { proto_trial_free(obj); }

static void test_c3d_read_survives_every_allocation_failure(void **state)
{
    chaos_require();
    /* a small file of our own writer: 3 labelled points, 20 frames, a gap */
    enum { NF = 20, NP = 3 };
    const char *labels[NP] = {"LASI", "RASI", "SACR"};
    float xyz[NF * NP * 3];
    for (int i = 0; i < NF * NP * 3; i++)
        xyz[i] = (float)(i * 1.5);
    xyz[3 * (5 * NP + 1)] = NAN;
    proto_c3d_spec spec = {.rate = 100,
                           .first_frame = 1,
                           .nframes = NF,
                           .npoints = NP,
                           .labels = labels,
                           .xyz = xyz,
                           .subject = "Test"};
    blob b;
    assert_int_equal(proto_c3d_write(&spec, &b.buf, &b.len, NULL), 0);
    chaos_run("proto_c3d_read", read_trial, free_trial, &b);
    free(b.buf);
}

static void test_trc_read_survives_every_allocation_failure(void **state)
{
    chaos_require();
    static const char trc[] =
        "PathFileType\t4\t(X/Y/Z)\tx.trc\n"
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\t"
        "OrigNumFrames\n"
        "60\t60\t3\t2\tmm\t60\t1\t3\n"
        "Frame#\tTime\tA\t\t\tB\t\t\n"
        "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\n"
        "\n"
        "1\t0\t1\t2\t3\t4\t5\t6\n"
        "2\t0.0167\t1\t2\t3\t\t\t\n"
        "3\t0.0333\t1\t2\t3\t4\t5\t6\n";
    blob b = {(uint8_t *)trc, sizeof trc - 1};
    chaos_run("proto_trc_read", read_trial, free_trial, &b);
}

/* ---- ingest startup structures ---- */

static int new_reasm(void *arg, void **out)
{
    proto_reasm_config cfg = {.slots = 8, .max_msg = 16384, .max_age = 8};
    proto_reasm *r = NULL;
    int rc = proto_reasm_new(&cfg, &r);
    if (rc == 0)
        *out = r;
    return rc;
}
static void free_reasm(void *obj) { proto_reasm_free(obj); }

static int new_layout(void *arg, void **out)
{
    proto_ingest_layout *l = proto_ingest_layout_new(4, 64);
    *out = l;
    return l ? 0 : -1;
}
static void free_layout(void *obj) { proto_ingest_layout_free(obj); }

static void test_ingest_startup_survives_every_allocation_failure(void **state)
{
    chaos_require();
    chaos_run("proto_reasm_new", new_reasm, free_reasm, NULL);
    chaos_run("proto_ingest_layout_new", new_layout, free_layout, NULL);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_subject_parse_survives_every_allocation_failure),
        cmocka_unit_test(test_subject_dump_survives_every_allocation_failure),
        cmocka_unit_test(test_solver_new_survives_every_allocation_failure),
        cmocka_unit_test(test_c3d_read_survives_every_allocation_failure),
        cmocka_unit_test(test_trc_read_survives_every_allocation_failure),
        cmocka_unit_test(test_ingest_startup_survives_every_allocation_failure),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
