/* test_oneeuro.c - the One Euro pose filter (solver/oneeuro.h) on synthetic
 * signals with known truth: a step, a noisy constant, fast motion, rotations
 * with sign flips and noise, gaps, parameter checks, no allocation, and its
 * cost per bone (a micro-benchmark printed as BENCH lines). */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <cmocka.h>

#include "solver/oneeuro.h"
#include "solver/subject.h"

#define RATE 250.0
#define DT (1.0 / RATE)
#define DEG (180.0 / 3.14159265358979323846)

#include "tests/alloc_count.h"

/* ---- helpers ---- */

typedef struct rng {
    uint64_t s;
} rng;

static double rng_u(rng *r)
{
    r->s = r->s * 6364136223846793005ull + 1442695040888963407ull;
    return (double)(r->s >> 11) / 9007199254740992.0;
}

static double rng_gauss(rng *r)
{
    double u = rng_u(r), v = rng_u(r);
    if (u < 1e-300)
        u = 1e-300;
    return sqrt(-2.0 * log(u)) * cos(2.0 * 3.14159265358979323846 * v);
}

static void quat_axis_angle(double q[4], const double axis[3], double ang)
{
    double n = sqrt(axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]);
    double s = sin(ang / 2) / n;
    q[0] = axis[0] * s;
    q[1] = axis[1] * s;
    q[2] = axis[2] * s;
    q[3] = cos(ang / 2);
}

static void qmul(double o[4], const double a[4], const double b[4])
{
    double r[4];
    r[0] = a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1];
    r[1] = a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0];
    r[2] = a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3];
    r[3] = a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2];
    memcpy(o, r, sizeof r);
}

/* Angle (deg) between the rotations a and b, sign-invariant. */
static double qangle_deg(const double a[4], const double b[4])
{
    double d = fabs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
    if (d > 1)
        d = 1;
    return 2.0 * acos(d) * DEG;
}

static const double QI[4] = {0, 0, 0, 1};
static const double P0[3] = {0, 0, 0};

/* Filters a position-only signal x(t) along x; out[i] is the output. */
static void run_1d(const solver_oneeuro_params *prm, const double *x, size_t n, double *out)
{
    solver_oneeuro_bone s;
    solver_oneeuro_reset(&s, 1);
    for (size_t i = 0; i < n; i++) {
        double p[3] = {x[i], 0, 0}, po[3], qo[4];
        solver_oneeuro_step(&s, prm, (double)i * DT, p, QI, false, po, qo);
        out[i] = po[0];
    }
}

/* ---- position ---- */

static void test_defaults_are_documented_and_valid(void **st)
{
    (void)st;
    solver_oneeuro_params p;
    solver_oneeuro_params_default(&p);
    assert_true(p.min_cutoff_hz == 1.0 && p.beta == 0.007 && p.d_cutoff_hz == 1.0);
    assert_true(p.rot_min_cutoff_hz == 1.0 && p.rot_beta == 0.02 && p.max_dt_s == 0.25);
    assert_int_equal(solver_oneeuro_params_check(&p, NULL), SOLVER_OK);
}

static void test_params_check_names_the_bad_field(void **st)
{
    (void)st;
    struct {
        size_t off;
        double v;
        const char *name;
    } bad[] = {
        {offsetof(solver_oneeuro_params, min_cutoff_hz), 0.0, "min_cutoff_hz"},
        {offsetof(solver_oneeuro_params, min_cutoff_hz), NAN, "min_cutoff_hz"},
        {offsetof(solver_oneeuro_params, beta), -0.1, "beta"},
        {offsetof(solver_oneeuro_params, beta), INFINITY, "beta"},
        {offsetof(solver_oneeuro_params, d_cutoff_hz), -1.0, "d_cutoff_hz"},
        {offsetof(solver_oneeuro_params, rot_min_cutoff_hz), 2e6, "rot_min_cutoff_hz"},
        {offsetof(solver_oneeuro_params, rot_beta), -1e-9, "rot_beta"},
        {offsetof(solver_oneeuro_params, max_dt_s), 0.0, "max_dt_s"},
        {offsetof(solver_oneeuro_params, max_dt_s), 1e5, "max_dt_s"},
    };
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        solver_oneeuro_params p;
        solver_oneeuro_params_default(&p);
        memcpy((char *)&p + bad[i].off, &bad[i].v, sizeof(double));
        const char *why = NULL;
        assert_int_equal(solver_oneeuro_params_check(&p, &why), SOLVER_EINVAL);
        assert_non_null(why);
        assert_string_equal(why, bad[i].name);
    }
    /* betas of 0 are allowed: a plain low-pass */
    solver_oneeuro_params p;
    solver_oneeuro_params_default(&p);
    p.beta = p.rot_beta = 0;
    assert_int_equal(solver_oneeuro_params_check(&p, NULL), SOLVER_OK);
}

/* A 100 mm step: no overshoot, and 90% reached within a bounded lag that
 * beta shortens (a plain 1 Hz low-pass takes 0.37 s). */
static void test_step_has_bounded_lag_and_no_overshoot(void **st)
{
    (void)st;
    enum { N = 500, T0 = 50 };
    double x[N], y[N], y0[N];
    for (int i = 0; i < N; i++)
        x[i] = i < T0 ? 0.0 : 100.0;
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    run_1d(&prm, x, N, y);
    solver_oneeuro_params plain = prm;
    plain.beta = 0;
    run_1d(&plain, x, N, y0);
    int k90 = -1, k90_plain = -1;
    for (int i = 0; i < N; i++) {
        assert_true(y[i] >= -1e-12 && y[i] <= 100.0 + 1e-9); /* monotone, no overshoot */
        if (i > 0)
            assert_true(y[i] >= y[i - 1] - 1e-12);
        if (k90 < 0 && y[i] >= 90.0)
            k90 = i;
        if (k90_plain < 0 && y0[i] >= 90.0)
            k90_plain = i;
    }
    double lag = (k90 - T0) * DT, lag_plain = (k90_plain - T0) * DT;
    print_message("step 90%%: %.3f s with beta 0.007, %.3f s with beta 0\n", lag, lag_plain);
    assert_true(k90 > T0 + 1); /* it does smooth: not there the next sample */
    assert_true(lag <= 0.080); /* beta's speed-up */
    assert_true(lag_plain >= 0.30 && lag_plain <= 0.45); /* ln(10)/(2 pi 1 Hz) = 0.366 s */
    assert_true(lag < lag_plain / 4);
}

/* Standard deviation of a - truth over [from, n). */
static double rms_err(const double *a, double truth, size_t from, size_t n)
{
    double s = 0;
    for (size_t i = from; i < n; i++)
        s += (a[i] - truth) * (a[i] - truth);
    return sqrt(s / (double)(n - from));
}

/* Marker-fit noise of 0.5 mm on a bone at rest: the filtered jitter is at
 * least 6x smaller (a 1 Hz first-order low-pass at 250 Hz gives sqrt(a / (2
 * - a)) = 0.11 of the noise, a = 0.0245). */
static void test_noisy_constant_jitter_is_reduced(void **st)
{
    (void)st;
    enum { N = 5000 };
    static double x[N], y[N];
    rng r = {42};
    for (int i = 0; i < N; i++)
        x[i] = 250.0 + 0.5 * rng_gauss(&r);
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    run_1d(&prm, x, N, y);
    double raw = rms_err(x, 250.0, 500, N), filt = rms_err(y, 250.0, 500, N);
    print_message("noisy constant: raw %.3f mm, filtered %.4f mm RMS (x%.1f)\n", raw, filt,
                  raw / filt);
    assert_true(raw > 0.45 && raw < 0.55);
    assert_true(filt < raw / 6.0);
    assert_true(filt > raw / 20.0); /* not frozen: a 1 Hz filter still moves */
}

/* A 1 m/s ramp after rest (a fast limb): the steady lag behind the truth,
 * in time, is under 25 ms thanks to beta; a plain 1 Hz low-pass lags
 * 1 / (2 pi) = 159 ms. On a 2 Hz, 100 mm swing the speed (and so the
 * cut-off) drops at the turning points, where the error peaks. */
static void test_fast_motion_lag_is_small_because_of_beta(void **st)
{
    (void)st;
    enum { N = 750 };
    static double x[N], y[N], y0[N];
    for (int i = 0; i < N; i++)
        x[i] = i < 100 ? 0.0 : 1000.0 * (double)(i - 100) * DT; /* mm */
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    run_1d(&prm, x, N, y);
    solver_oneeuro_params plain = prm;
    plain.beta = 0;
    run_1d(&plain, x, N, y0);
    double lag = (x[N - 1] - y[N - 1]) / 1000.0, lag_plain = (x[N - 1] - y0[N - 1]) / 1000.0;
    print_message("1 m/s ramp: lag %.1f ms with beta 0.007, %.1f ms with beta 0\n", lag * 1e3,
                  lag_plain * 1e3);
    assert_true(lag > 0.005 && lag < 0.025);
    assert_true(lag_plain > 0.150 && lag_plain < 0.165);
    /* a 2 Hz, 100 mm swing: the worst error stays a fraction of the plain one */
    double e = 0, e0 = 0;
    for (int i = 0; i < N; i++)
        x[i] = 100.0 * sin(2 * 3.14159265358979323846 * 2.0 * i * DT);
    run_1d(&prm, x, N, y);
    run_1d(&plain, x, N, y0);
    for (int i = 250; i < N; i++) {
        e = fmax(e, fabs(y[i] - x[i]));
        e0 = fmax(e0, fabs(y0[i] - x[i]));
    }
    print_message("2 Hz 100 mm swing: max error %.1f mm with beta, %.1f mm without\n", e, e0);
    assert_true(e < 40.0);
    assert_true(e < e0 / 2.5);
}

/* ---- rotation ---- */

/* A bone turning at 180 deg/s about a tilted axis through full turns, each
 * sample rotated by 0.5 deg RMS noise and given with a random sign: every
 * output is unit with w >= 0, consecutive outputs never jump (no hemisphere
 * flip: the sign-free angle between them stays near the motion per frame),
 * the angle to the truth is bounded and smaller than the noise's on
 * average. */
static void test_rotation_unit_no_flips_bounded_error(void **st)
{
    (void)st;
    enum { N = 2500 };
    const double axis[3] = {0.3, -0.5, 0.8};
    const double speed = 180.0 / DEG; /* rad/s */
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    solver_oneeuro_bone s;
    solver_oneeuro_reset(&s, 1);
    rng r = {7};
    double prev[4] = {0}, max_err = 0, sum_err = 0, sum_raw = 0, max_step = 0;
    int nerr = 0;
    for (int i = 0; i < N; i++) {
        double truth[4], noise[4], q[4], po[3], qo[4];
        quat_axis_angle(truth, axis, speed * i * DT);
        double na[3] = {rng_gauss(&r), rng_gauss(&r), rng_gauss(&r)};
        quat_axis_angle(
            noise, na, 0.5 / DEG * sqrt(na[0] * na[0] + na[1] * na[1] + na[2] * na[2]) / sqrt(3.0));
        qmul(q, noise, truth);
        if (rng_u(&r) < 0.5)
            for (int k = 0; k < 4; k++)
                q[k] = -q[k];
        solver_oneeuro_step(&s, &prm, i * DT, P0, q, false, po, qo);
        double n = sqrt(qo[0] * qo[0] + qo[1] * qo[1] + qo[2] * qo[2] + qo[3] * qo[3]);
        assert_true(fabs(n - 1.0) < 1e-12);
        assert_true(qo[3] >= 0);
        if (i > 0)
            max_step = fmax(max_step, qangle_deg(prev, qo));
        memcpy(prev, qo, sizeof prev);
        if (i >= 250) {
            double e = qangle_deg(qo, truth);
            max_err = fmax(max_err, e);
            sum_err += e;
            sum_raw += qangle_deg(q, truth);
            nerr++;
        }
    }
    print_message("rotation 180 deg/s + 0.5 deg noise: error mean %.3f max %.3f deg (raw mean "
                  "%.3f), largest step %.3f deg (motion 0.72 deg/frame)\n",
                  sum_err / nerr, max_err, sum_raw / nerr, max_step);
    assert_true(max_step < 1.5);
    assert_true(max_err < 3.0);
    assert_true(sum_err / nerr < 2.5); /* a lag of 14 ms at 180 deg/s */
}

/* Noise only, bone at rest in an arbitrary orientation: the rotation
 * jitter (sign-free angle to the truth) drops by at least 4x. */
static void test_rotation_jitter_is_reduced(void **st)
{
    (void)st;
    enum { N = 3000 };
    const double axis[3] = {1, 2, -0.5};
    double truth[4];
    quat_axis_angle(truth, axis, 2.5);
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    solver_oneeuro_bone s;
    solver_oneeuro_reset(&s, 1);
    rng r = {99};
    double raw = 0, filt = 0;
    int n = 0;
    for (int i = 0; i < N; i++) {
        double noise[4], q[4], po[3], qo[4];
        double na[3] = {rng_gauss(&r), rng_gauss(&r), rng_gauss(&r)};
        double nn = sqrt(na[0] * na[0] + na[1] * na[1] + na[2] * na[2]);
        quat_axis_angle(noise, na, 0.5 / DEG * nn / sqrt(3.0));
        qmul(q, noise, truth);
        solver_oneeuro_step(&s, &prm, i * DT, P0, q, false, po, qo);
        if (i >= 500) {
            double er = qangle_deg(q, truth), ef = qangle_deg(qo, truth);
            raw += er * er;
            filt += ef * ef;
            n++;
        }
    }
    raw = sqrt(raw / n);
    filt = sqrt(filt / n);
    print_message("rotation at rest: raw %.3f deg, filtered %.4f deg RMS (x%.1f)\n", raw, filt,
                  raw / filt);
    assert_true(filt < raw / 4.0);
}

/* ---- gaps ---- */

static void test_lost_sample_passes_through_and_resets(void **st)
{
    (void)st;
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    solver_oneeuro_bone s;
    solver_oneeuro_reset(&s, 1);
    double po[3], qo[4];
    double a[3] = {0, 0, 0}, b[3] = {50, 0, 0};
    for (int i = 0; i < 100; i++)
        solver_oneeuro_step(&s, &prm, i * DT, a, QI, false, po, qo);
    /* filtered: a jump is smoothed */
    assert_true(solver_oneeuro_step(&s, &prm, 100 * DT, b, QI, false, po, qo));
    assert_true(po[0] > 0 && po[0] < 25);
    /* lost: the sample itself, q normalised, and the filter forgets */
    double q2[4] = {0, 0, 2, 0}; /* 180 deg about z, not unit */
    assert_false(solver_oneeuro_step(&s, &prm, 101 * DT, b, q2, true, po, qo));
    assert_true(po[0] == 50 && po[1] == 0 && po[2] == 0);
    assert_true(qo[0] == 0 && qo[1] == 0 && qo[2] == 1 && qo[3] == 0);
    assert_false(s.primed);
    /* re-acquired far away: starts there, not smoothed across the loss */
    double c[3] = {400, -20, 7};
    assert_false(solver_oneeuro_step(&s, &prm, 102 * DT, c, QI, false, po, qo));
    assert_memory_equal(po, c, sizeof c);
    assert_true(solver_oneeuro_step(&s, &prm, 103 * DT, c, QI, false, po, qo));
    assert_true(fabs(po[0] - 400) < 1e-9);
}

static void test_time_gaps_and_bad_samples_reset(void **st)
{
    (void)st;
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    solver_oneeuro_bone s;
    solver_oneeuro_reset(&s, 1);
    double po[3], qo[4], a[3] = {0, 0, 0}, b[3] = {10, 0, 0};
    solver_oneeuro_step(&s, &prm, 0.0, a, QI, false, po, qo);
    /* a step longer than max_dt_s: restart at the sample */
    assert_false(solver_oneeuro_step(&s, &prm, 0.3, b, QI, false, po, qo));
    assert_memory_equal(po, b, sizeof b);
    /* time going backwards (a restarted stream): restart */
    assert_false(solver_oneeuro_step(&s, &prm, 0.1, a, QI, false, po, qo));
    assert_memory_equal(po, a, sizeof a);
    /* the same time again: restart, never a division by zero */
    assert_false(solver_oneeuro_step(&s, &prm, 0.1, b, QI, false, po, qo));
    assert_memory_equal(po, b, sizeof b);
    /* a non-finite sample passes through and resets */
    double nan3[3] = {NAN, 0, 0};
    assert_false(solver_oneeuro_step(&s, &prm, 0.104, nan3, QI, false, po, qo));
    assert_true(isnan(po[0]));
    assert_false(s.primed);
    double q0[4] = {0, 0, 0, 0};
    assert_false(solver_oneeuro_step(&s, &prm, 0.108, a, q0, false, po, qo));
    assert_false(s.primed);
    /* then good samples filter again */
    assert_false(solver_oneeuro_step(&s, &prm, 0.112, a, QI, false, po, qo));
    assert_true(solver_oneeuro_step(&s, &prm, 0.116, b, QI, false, po, qo));
    assert_true(po[0] > 0 && po[0] < 10 && isfinite(qo[3]));
}

/* ---- purity and cost ---- */

static void run_bank(solver_oneeuro_bone *s, size_t nb, int frames, double *sink)
{
    solver_oneeuro_params prm;
    solver_oneeuro_params_default(&prm);
    const double axis[3] = {0.2, 1, 0.1};
    for (int f = 0; f < frames; f++)
        for (size_t b = 0; b < nb; b++) {
            double p[3] = {100.0 * sin(f * 0.01 + (double)b), 3.0 * (double)b, f * 0.5}, q[4],
                   po[3], qo[4];
            quat_axis_angle(q, axis, f * 0.02 + (double)b);
            solver_oneeuro_step(&s[b], &prm, f * DT, p, q, (f + (int)b) % 97 == 0, po, qo);
            sink[0] += po[0] + qo[3];
        }
}

static void test_step_never_allocates_and_is_deterministic(void **st)
{
    (void)st;
    enum { NB = 19 };
    solver_oneeuro_bone a[NB], b[NB];
    memset(a, 0xa5, sizeof a); /* any garbage: reset must be all it takes */
    solver_oneeuro_reset(a, NB);
    memset(b, 0, sizeof b);
    solver_oneeuro_reset(b, NB);
    double sa = 0, sb = 0;
#ifdef COUNT_ALLOCS
    nallocs = 0;
    count_allocs = 1;
#endif
    run_bank(a, NB, 2000, &sa);
#ifdef COUNT_ALLOCS
    count_allocs = 0;
    assert_int_equal(nallocs, 0);
    count_allocs = 1;
    void *volatile p = malloc(16); /* the counter works */
    count_allocs = 0;
    free(p);
    assert_int_equal(nallocs, 1);
#endif
    run_bank(b, NB, 2000, &sb);
    assert_memory_equal(&sa, &sb, sizeof sa);
    assert_true(isfinite(sa));
}

static double now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* Micro-benchmark: the filter's cost per bone and per 19-bone frame. */
static void test_cost_per_frame(void **st)
{
    (void)st;
    enum { NB = 19, FRAMES = 20000 };
    solver_oneeuro_bone s[NB];
    solver_oneeuro_reset(s, NB);
    double sink = 0;
    run_bank(s, NB, 200, &sink); /* warm */
    double t0 = now_s();
    run_bank(s, NB, FRAMES, &sink);
    double el = now_s() - t0;
    /* run_bank also builds the inputs (a sin and a quaternion per bone) */
    double ns_bone = el * 1e9 / ((double)FRAMES * NB);
    printf("BENCH oneeuro_ns_per_bone %.1f ns\n", ns_bone);
    printf("BENCH oneeuro_us_per_frame_19 %.3f us\n", ns_bone * NB * 1e-3);
    assert_true(isfinite(sink));
    assert_true(ns_bone < 5000.0); /* generous: a loaded 2-core machine */
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_defaults_are_documented_and_valid),
        cmocka_unit_test(test_params_check_names_the_bad_field),
        cmocka_unit_test(test_step_has_bounded_lag_and_no_overshoot),
        cmocka_unit_test(test_noisy_constant_jitter_is_reduced),
        cmocka_unit_test(test_fast_motion_lag_is_small_because_of_beta),
        cmocka_unit_test(test_rotation_unit_no_flips_bounded_error),
        cmocka_unit_test(test_rotation_jitter_is_reduced),
        cmocka_unit_test(test_lost_sample_passes_through_and_resets),
        cmocka_unit_test(test_time_gaps_and_bad_samples_reset),
        cmocka_unit_test(test_step_never_allocates_and_is_deterministic),
        cmocka_unit_test(test_cost_per_frame),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
