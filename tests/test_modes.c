/* test_modes.c - the configured solver mode behind solver_new (solve.h):
 * a subject in "global" mode solves exactly as solver_global_solve does
 * (poses, joint gaps - zero at every joint that does not slide - reset), skin-skid laws fitted on a synthetic
 * session with skid bring the bones closer to the truth in both modes, a
 * subject without laws (or with laws that change nothing) solves bit for bit
 * as before, and no mode allocates per frame. */
#include <math.h>
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include <cmocka.h>

#include "solver/global.h"
#include "solver/skid.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"
#include "tests/testutil.h"

#define MODEL "configs/models/pig_fullbody.json"
#define DEG (180.0 / M_PI)

/* ---- allocation counting (glibc): solver_solve must not allocate ----
 * Not under AddressSanitizer, which supplies its own allocator. */
#if defined(__GLIBC__) && !defined(__SANITIZE_ADDRESS__)
#define COUNT_ALLOCS 1
extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void __libc_free(void *);
static volatile int count_allocs;
static volatile long nallocs;
/* Failure injection: while fail_at > 0, the fail_at-th allocation (counted
 * by nseen) returns NULL; live counts blocks handed out and not freed. */
static volatile long fail_at, nseen, live;
static int inject(void)
{
    if (count_allocs)
        nallocs++;
    if (fail_at > 0 && ++nseen == fail_at) {
        return 1;
    }
    return 0;
}
void *malloc(size_t n)
{
    if (inject())
        return NULL;
    void *p = __libc_malloc(n);
    live += p != NULL;
    return p;
}
void *calloc(size_t a, size_t b)
{
    if (inject())
        return NULL;
    void *p = __libc_calloc(a, b);
    live += p != NULL;
    return p;
}
void *realloc(void *p, size_t n)
{
    if (inject())
        return NULL;
    void *q = __libc_realloc(p, n);
    live += p == NULL && q != NULL;
    return q;
}
void free(void *p)
{
    live -= p != NULL;
    __libc_free(p);
}
#endif

/* ---- helpers ---- */

static solver_subject *load_model(const char *mode)
{
    size_t len;
    char *txt = tu_slurp(NULL, MODEL, &len);
    solver_subject *s = NULL;
    solver_error err;
    int rc = solver_subject_parse(txt, len, MODEL, &s, &err);
    free(txt);
    if (rc != 0)
        fail_msg("%s: %s: %s", err.source, err.path, err.msg);
    snprintf(s->mode, sizeof s->mode, "%s", mode);
    return s;
}

/* A recorded synthetic session: markers and truth per frame. */
typedef struct session {
    size_t n, nm, nb;
    double rate;
    double *xyz;        /* [n][nm][3] */
    solver_pose *truth; /* [n][nb] */
} session;

static session record(const solver_subject *s, solver_synth_motion motion, double seconds,
                      double skid_mm, double occlude, uint64_t seed)
{
    solver_synth_config cfg;
    solver_synth_config_init(&cfg);
    cfg.motion = motion;
    cfg.rate = 50;
    cfg.noise_mm = 0.5;
    cfg.skid_mm = skid_mm;
    cfg.occlude = occlude;
    cfg.seed = seed;
    solver_synth *sy = NULL;
    assert_int_equal(solver_synth_new(s, &cfg, &sy), 0);
    session ss = {(size_t)(seconds * cfg.rate), s->nmarkers, s->nbones, cfg.rate, NULL, NULL};
    ss.xyz = malloc(ss.n * ss.nm * 3 * sizeof *ss.xyz);
    ss.truth = malloc(ss.n * ss.nb * sizeof *ss.truth);
    assert_non_null(ss.xyz);
    assert_non_null(ss.truth);
    for (size_t i = 0; i < ss.n; i++)
        assert_int_equal(solver_synth_next(sy, ss.xyz + 3 * ss.nm * i, ss.truth + ss.nb * i), 0);
    solver_synth_free(sy);
    return ss;
}

static void session_free(session *ss)
{
    free(ss->xyz);
    free(ss->truth);
}

/* Frames [from, n) of ss (a view, not a copy). */
static session tail_of(const session *ss, size_t from)
{
    session t = *ss;
    t.n = ss->n - from;
    t.xyz = ss->xyz + from * ss->nm * 3;
    t.truth = ss->truth + from * ss->nb;
    return t;
}

/* Every field of two poses equal, bit for bit (NaN equal to NaN). */
static void assert_same_bits(const double *a, const double *b, size_t n, const char *what,
                             size_t frame, size_t bone)
{
    if (memcmp(a, b, n * sizeof *a) != 0)
        fail_msg("frame %zu bone %zu: %s differs (%.17g vs %.17g)", frame, bone, what, a[0], b[0]);
}

static void assert_same_pose(const solver_pose *a, const solver_pose *b, size_t frame, size_t bone)
{
    assert_same_bits(a->p, b->p, 3, "p", frame, bone);
    assert_same_bits(a->q, b->q, 4, "q", frame, bone);
    assert_same_bits(a->q_rel, b->q_rel, 4, "q_rel", frame, bone);
    assert_same_bits(&a->err_mm, &b->err_mm, 1, "err_mm", frame, bone);
    assert_int_equal(a->state, b->state);
    assert_int_equal(a->markers, b->markers);
}

/* Rotation angle (deg) between two unit quaternions. */
static double quat_angle_deg(const double a[4], const double b[4])
{
    double d = fabs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]);
    return 2 * acos(d > 1 ? 1 : d) * DEG;
}

/* The bones whose accuracy the skid tests judge: those under the skid that
 * laws can describe (trunk and limbs; the toes carry no marker, the hands
 * a single one). */
static const char *const judged[] = {"pelvis",  "femur_l",   "tibia_l",   "femur_r",  "tibia_r",
                                     "torso",   "humerus_l", "humerus_r", "ulna_l",   "ulna_r",
                                     "talus_l", "talus_r",   "radius_l",  "radius_r", "head"};
#define NJUDGED (sizeof judged / sizeof judged[0])

typedef struct accuracy {
    double deg[NJUDGED], mm[NJUDGED]; /* RMS per judged bone */
    double mean_deg, mean_mm;         /* mean of those */
    double worst_deg, worst_mm;
} accuracy;

/* Solves ss with a solver made by opts and measures it against the truth. */
static accuracy solve_accuracy(const solver_subject *s, const solver_opts *o, const session *ss)
{
    solver *sv = NULL;
    assert_int_equal(solver_new_opts(s, o, &sv), SOLVER_OK);
    solver_pose *poses = calloc(s->nbones, sizeof *poses);
    assert_non_null(poses);
    int bi[NJUDGED];
    for (size_t j = 0; j < NJUDGED; j++) {
        bi[j] = solver_subject_bone_find(s, judged[j]);
        assert_true(bi[j] >= 0);
    }
    double sd[NJUDGED] = {0}, sm[NJUDGED] = {0};
    long cnt[NJUDGED] = {0};
    for (size_t i = 0; i < ss->n; i++) {
        assert_int_equal(
            solver_solve(sv, ss->xyz + 3 * ss->nm * i, (double)i / ss->rate, poses, NULL),
            SOLVER_OK);
        const solver_pose *T = ss->truth + ss->nb * i;
        for (size_t j = 0; j < NJUDGED; j++) {
            const solver_pose *P = &poses[bi[j]], *Q = &T[bi[j]];
            if (P->state == SOLVER_LOST)
                continue;
            double a = quat_angle_deg(P->q, Q->q), d = vm_dist(P->p, Q->p);
            sd[j] += a * a;
            sm[j] += d * d;
            cnt[j]++;
        }
    }
    accuracy r;
    memset(&r, 0, sizeof r);
    for (size_t j = 0; j < NJUDGED; j++) {
        assert_true(cnt[j] > (long)ss->n / 2);
        r.deg[j] = sqrt(sd[j] / (double)cnt[j]);
        r.mm[j] = sqrt(sm[j] / (double)cnt[j]);
        r.mean_deg += r.deg[j] / NJUDGED;
        r.mean_mm += r.mm[j] / NJUDGED;
        r.worst_deg = fmax(r.worst_deg, r.deg[j]);
        r.worst_mm = fmax(r.worst_mm, r.mm[j]);
    }
    free(poses);
    solver_free(sv);
    return r;
}

/* Fits skid laws into s from the truth poses and markers of a range of
 * motion with skid (the first 20 s of seed's session); returns the number
 * of markers with a law. */
static size_t fit_laws(solver_subject *s, double skid_mm, uint64_t seed)
{
    session fit = record(s, SOLVER_SYNTH_ROM, 20, skid_mm, 0, seed);
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    solver_error err;
    int rc = solver_skid_fit(s, fit.n, fit.truth, fit.xyz, &cfg, NULL, &err);
    if (rc != 0)
        fail_msg("solver_skid_fit: %s: %s", err.path, err.msg);
    session_free(&fit);
    solver_skid *k = NULL;
    assert_int_equal(solver_skid_new(s, &k, &err), 0);
    size_t n = solver_skid_count(k);
    solver_skid_free(k);
    return n;
}

/* ---- tests ---- */

/* A subject in mode "global" through solver_new / solver_solve: the same
 * bits as solver_global_solve on the same frames, gaps 0 (NaN for the
 * root), and solver_reset forwards (the first frame again gives the first
 * answer). */
static void test_global_subject_solves_as_solver_global(void **st)
{
    (void)st;
    solver_subject *s = load_model("global");
    session ss = record(s, SOLVER_SYNTH_WALK, 6, 5, 0.05, 11);
    solver *sv = NULL;
    solver_global *g = NULL;
    assert_int_equal(solver_new(s, &sv), SOLVER_OK);
    assert_string_equal(solver_mode(sv), "global");
    assert_int_equal(solver_skid_markers(sv), 0);
    assert_int_equal(solver_global_new(s, NULL, &g), SOLVER_OK);
    size_t nb = s->nbones;
    solver_pose *pa = calloc(nb, sizeof *pa), *pb = calloc(nb, sizeof *pb),
                *first = calloc(nb, sizeof *first);
    double *ga = calloc(nb, sizeof *ga), *gb = calloc(nb, sizeof *gb);
    assert_true(pa && pb && first && ga && gb);
    size_t gaps_checked = 0;
    for (size_t i = 0; i < ss.n; i++) {
        const double *x = ss.xyz + 3 * ss.nm * i;
        double t = (double)i / ss.rate;
        assert_int_equal(solver_solve(sv, x, t, pa, ga), SOLVER_OK);
        assert_int_equal(solver_global_solve(g, x, t, pb, gb, NULL), SOLVER_OK);
        for (size_t b = 0; b < nb; b++) {
            assert_same_pose(&pa[b], &pb[b], i, b);
            assert_same_bits(&ga[b], &gb[b], 1, "gap", i, b);
            if (s->bones[b].parent < 0) {
                assert_true(isnan(ga[b]));
            } else if (pa[b].state != SOLVER_LOST && s->bones[b].anchor_marker < 0) {
                assert_true(ga[b] == 0.0); /* on the parent's joint centre by construction */
                gaps_checked++;
            } else if (pa[b].state != SOLVER_LOST) {
                /* a sliding joint (anchor marker): whatever global.h says, the same bits */
                assert_true(ga[b] >= 0.0 && isfinite(ga[b]));
            }
        }
        if (i == 0)
            memcpy(first, pa, nb * sizeof *first);
    }
    size_t fixed = 0;
    for (size_t b = 1; b < nb; b++)
        fixed += s->bones[b].anchor_marker < 0;
    assert_true(fixed >= nb - 3);
    assert_true(gaps_checked > ss.n * fixed * 9 / 10);
    solver_reset(sv);
    assert_int_equal(solver_solve(sv, ss.xyz, 0.0, pa, NULL), SOLVER_OK);
    for (size_t b = 0; b < nb; b++)
        assert_same_pose(&pa[b], &first[b], 0, b);

    /* A local subject keeps the local mode; the override switches it. */
    solver *lv = NULL;
    solver_opts o;
    solver_opts_init(&o);
    o.mode = "local";
    assert_int_equal(solver_new_opts(s, &o, &lv), SOLVER_OK);
    assert_string_equal(solver_mode(lv), "local");
    solver_free(lv);
    o.mode = "whole";
    lv = (solver *)&o; /* must stay untouched on failure */
    assert_int_equal(solver_new_opts(s, &o, &lv), SOLVER_EINVAL);
    assert_ptr_equal(lv, (solver *)&o);
    snprintf(s->mode, sizeof s->mode, "local");
    assert_int_equal(solver_new(s, &lv), SOLVER_OK);
    assert_string_equal(solver_mode(lv), "local");
    solver_free(lv);

    free(pa);
    free(pb);
    free(first);
    free(ga);
    free(gb);
    solver_global_free(g);
    solver_free(sv);
    session_free(&ss);
    solver_subject_free(s);
}

/* Replaces bone b's models with json. */
static void set_models(solver_subject *s, const char *bone, const char *json)
{
    int b = solver_subject_bone_find(s, bone);
    assert_true(b >= 0);
    free(s->bones[b].models_json);
    s->bones[b].models_json = strdup(json);
    assert_non_null(s->bones[b].models_json);
}

/* Laws that move nothing (every coefficient 0) for three markers. */
#define ZERO_LAWS_FEMUR_L                                                                          \
    "{\"skid\":{\"markers\":{\"LTHI\":{\"offset\":[0,0,0],\"terms\":[{\"joint\":\"tibia_l\","      \
    "\"angle\":\"flexion\",\"coef\":[[0,0,0],[0,0,0]],\"range_deg\":[-170,170]}]},"                \
    "\"LKNE\":{\"offset\":[0,0,0],\"terms\":[]}}}}"
#define ZERO_LAWS_HUMERUS_R                                                                        \
    "{\"skid\":{\"markers\":{\"RUPA\":{\"offset\":[0,0,0],\"terms\":[{\"joint\":"                  \
    "\"humerus_r\",\"angle\":\"rotation\",\"coef\":[[0,0,0],[0,0,0]],\"range_deg\":[-90,90]}]}}}}"

/* Solves ss with two solvers side by side and requires the same bits. */
static void assert_same_solutions(const solver_subject *sa, const solver_opts *oa,
                                  const solver_subject *sb, const solver_opts *ob,
                                  const session *ss)
{
    solver *a = NULL, *b = NULL;
    assert_int_equal(solver_new_opts(sa, oa, &a), SOLVER_OK);
    assert_int_equal(solver_new_opts(sb, ob, &b), SOLVER_OK);
    size_t nb = sa->nbones;
    solver_pose *pa = calloc(nb, sizeof *pa), *pb = calloc(nb, sizeof *pb);
    double *ga = calloc(nb, sizeof *ga), *gb = calloc(nb, sizeof *gb);
    assert_true(pa && pb && ga && gb);
    for (size_t i = 0; i < ss->n; i++) {
        const double *x = ss->xyz + 3 * ss->nm * i;
        double t = (double)i / ss->rate;
        assert_int_equal(solver_solve(a, x, t, pa, ga), SOLVER_OK);
        assert_int_equal(solver_solve(b, x, t, pb, gb), SOLVER_OK);
        for (size_t k = 0; k < nb; k++) {
            assert_same_pose(&pa[k], &pb[k], i, k);
            assert_same_bits(&ga[k], &gb[k], 1, "gap", i, k);
        }
    }
    free(pa);
    free(pb);
    free(ga);
    free(gb);
    solver_free(a);
    solver_free(b);
}

/* Without laws nothing changes: a subject whose skid model declares no laws
 * (a list of names), laws that move nothing (all coefficients 0, through
 * the whole skid path every frame) and fitted laws switched off by the
 * option all solve bit for bit as the plain subject, in both modes. */
static void test_subject_without_laws_solves_bit_identically(void **st)
{
    (void)st;
    static const char *const modes[] = {"local", "global"};
    for (int mi = 0; mi < 2; mi++) {
        solver_subject *plain = load_model(modes[mi]);
        session ss = record(plain, SOLVER_SYNTH_WALK, 4, 8, 0.05, 5);

        solver_subject *listed = load_model(modes[mi]);
        set_models(listed, "femur_l", "{\"skid\":{\"markers\":[\"LTHI\"]}}");
        solver *sv = NULL;
        assert_int_equal(solver_new(listed, &sv), SOLVER_OK);
        assert_int_equal(solver_skid_markers(sv), 0);
        solver_free(sv);
        assert_same_solutions(plain, NULL, listed, NULL, &ss);

        solver_subject *zero = load_model(modes[mi]);
        set_models(zero, "femur_l", ZERO_LAWS_FEMUR_L);
        set_models(zero, "humerus_r", ZERO_LAWS_HUMERUS_R);
        assert_int_equal(solver_new(zero, &sv), SOLVER_OK);
        assert_int_equal(solver_skid_markers(sv), 3);
        solver_free(sv);
        assert_same_solutions(plain, NULL, zero, NULL, &ss);

        solver_subject *fitted = load_model(modes[mi]);
        assert_true(fit_laws(fitted, 10, 3) >= 20);
        solver_opts off;
        solver_opts_init(&off);
        off.skid = 0;
        assert_same_solutions(plain, NULL, fitted, &off, &ss);

        solver_subject_free(fitted);
        solver_subject_free(zero);
        solver_subject_free(listed);
        session_free(&ss);
        solver_subject_free(plain);
    }
}

/* A malformed law makes the subject unusable, named at solver_new. */
static void test_malformed_skid_law_is_refused(void **st)
{
    (void)st;
    solver_subject *s = load_model("local");
    set_models(s, "femur_l",
               "{\"skid\":{\"markers\":{\"NOPE\":{\"offset\":[0,0,0],\"terms\":[]}}}}");
    solver *sv = (solver *)s;
    assert_int_equal(solver_new(s, &sv), SOLVER_ESCHEMA);
    assert_ptr_equal(sv, (solver *)s);
    set_models(s, "femur_l", "{\"skid\":");
    assert_int_equal(solver_new(s, &sv), SOLVER_ESCHEMA);
    assert_ptr_equal(sv, (solver *)s);
    solver_subject_free(s);
}

static void print_accuracy(const char *what, const accuracy *a)
{
    print_message("%-28s mean %.3f deg %.3f mm, worst %.3f deg %.3f mm\n", what, a->mean_deg,
                  a->mean_mm, a->worst_deg, a->worst_mm);
}

/* Laws fitted on the first 20 s of a range-of-motion session with 12 mm
 * skid, then the solver on held-out motion with the same skid (the 10 s
 * after, and a walk): the bones come closer to the truth in both modes. */
static void test_fitted_skid_laws_reduce_bone_errors_in_both_modes(void **st)
{
    (void)st;
    static const char *const modes[] = {"local", "global"};
    for (int mi = 0; mi < 2; mi++) {
        solver_subject *s = load_model(modes[mi]);
        assert_true(fit_laws(s, 12, 3) >= 20);
        session rom = record(s, SOLVER_SYNTH_ROM, 30, 12, 0, 3);
        session held = tail_of(&rom, 1000);
        session walk = record(s, SOLVER_SYNTH_WALK, 10, 12, 0, 3);
        const session *tests[2] = {&held, &walk};
        const char *names[2] = {"rom held out", "walk"};
        for (int ti = 0; ti < 2; ti++) {
            solver_opts o;
            solver_opts_init(&o);
            o.skid = 0;
            accuracy a0 = solve_accuracy(s, &o, tests[ti]);
            o.skid = 1;
            accuracy a1 = solve_accuracy(s, &o, tests[ti]);
            char what[64];
            snprintf(what, sizeof what, "%s %s, static", modes[mi], names[ti]);
            print_accuracy(what, &a0);
            snprintf(what, sizeof what, "%s %s, skid laws", modes[mi], names[ti]);
            print_accuracy(what, &a1);
            if (mi == 0) {
                o.skid_passes = 2;
                accuracy a2 = solve_accuracy(s, &o, tests[ti]);
                snprintf(what, sizeof what, "%s %s, laws 2 passes", modes[mi], names[ti]);
                print_accuracy(what, &a2);
            }
            /* Measured: the laws take the mean bone error to 0.33-0.58 of
             * the static model's in degrees and 0.25-0.71 in mm (the global
             * solver's own figures move while it is tuned). */
            assert_true(a1.mean_deg <= 0.75 * a0.mean_deg);
            assert_true(a1.mean_mm <= 0.85 * a0.mean_mm);
            assert_true(a1.worst_mm < a0.worst_mm);
            if (mi == 1) {
                assert_true(a1.mean_deg < 0.5);
                assert_true(a1.mean_mm < 1.0);
            }
            for (size_t j = 0; j < NJUDGED; j++)
                print_message("    %-10s %.3f -> %.3f deg  %.3f -> %.3f mm\n", judged[j], a0.deg[j],
                              a1.deg[j], a0.mm[j], a1.mm[j]);
        }
        session_free(&walk);
        session_free(&rom);
        solver_subject_free(s);
    }
}

/* Allocation-free per frame in both modes, with skid laws, through
 * occlusion, a reset and a restart of time. */
static void test_no_mode_allocates_per_frame(void **st)
{
    (void)st;
#ifndef COUNT_ALLOCS
    skip();
#else
    static const char *const modes[] = {"local", "global"};
    for (int mi = 0; mi < 2; mi++) {
        solver_subject *s = load_model(modes[mi]);
        assert_true(fit_laws(s, 10, 4) >= 20);
        session ss = record(s, SOLVER_SYNTH_WALK, 3, 10, 0.1, 2);
        for (int passes = 1; passes <= 2; passes++) {
            solver_opts o;
            solver_opts_init(&o);
            o.skid_passes = passes;
            solver *sv = NULL;
            assert_int_equal(solver_new_opts(s, &o, &sv), SOLVER_OK);
            assert_true(solver_skid_markers(sv) >= 20);
            solver_pose *poses = calloc(s->nbones, sizeof *poses);
            double *gaps = calloc(s->nbones, sizeof *gaps);
            assert_true(poses && gaps);
            /* The counter works: an allocation under the flag is seen. */
            nallocs = 0;
            count_allocs = 1;
            void *probe = malloc(8);
            count_allocs = 0;
            free(probe);
            assert_int_equal(nallocs, 1);
            nallocs = 0;
            for (size_t i = 0; i < ss.n; i++) {
                double t = (double)i / ss.rate;
                if (i == ss.n / 2)
                    solver_reset(sv);
                if (i == 3 * ss.n / 4)
                    t = 0; /* time going back: a new stream */
                count_allocs = 1;
                int rc = solver_solve(sv, ss.xyz + 3 * ss.nm * i, t, poses, gaps);
                count_allocs = 0;
                assert_int_equal(rc, SOLVER_OK);
            }
            assert_int_equal(nallocs, 0);
            free(poses);
            free(gaps);
            solver_free(sv);
        }
        session_free(&ss);
        solver_subject_free(s);
    }
#endif
}

/* solver_new fails cleanly at every allocation of a global subject with
 * skid laws (the local tables, the laws' JSON, the global solver): an
 * error code, *out untouched, nothing leaked; then it succeeds. */
static void test_solver_new_survives_every_allocation_failure(void **st)
{
    (void)st;
#ifndef COUNT_ALLOCS
    skip();
#else
    solver_subject *s = load_model("global");
    set_models(s, "femur_l", ZERO_LAWS_FEMUR_L);
    set_models(s, "humerus_r", ZERO_LAWS_HUMERUS_R);
    long n = 1, nomem = 0, absorbed = 0;
    for (;; n++) {
        solver *sv = (solver *)s;
        long before = live;
        nseen = 0;
        fail_at = n;
        int rc = solver_new(s, &sv);
        fail_at = 0;
        if (rc == SOLVER_OK) {
            assert_int_equal(solver_skid_markers(sv), 3);
            assert_string_equal(solver_mode(sv), "global");
            solver_free(sv);
            assert_int_equal(live, before);
            /* Jansson absorbs a few failures itself (it then allocates
             * elsewhere); done when no allocation was failed at all. */
            if (nseen < n)
                break;
            absorbed++;
            continue;
        }
        /* Jansson reports an allocation failing inside json_loads as a
         * parse error, which the twist and skid parsers pass on: the
         * subject then reads as unusable (SOLVER_ESCHEMA). */
        if (rc == SOLVER_ENOMEM)
            nomem++;
        else if (rc != SOLVER_ESCHEMA)
            fail_msg("allocation %ld: solver_new returned %d", n, rc);
        assert_ptr_equal(sv, (solver *)s);
        if (live != before)
            fail_msg("allocation %ld failed: %ld blocks leaked", n, live - before);
    }
    print_message("solver_new (global, skid laws): %ld allocations, each failure clean "
                  "(%ld SOLVER_ENOMEM, %ld absorbed by jansson, the others in JSON parsing)\n",
                  n - 1, nomem, absorbed);
    assert_true(n > 40);
    assert_true(nomem > 30);
    assert_true(nomem + absorbed < n - 1); /* some failed inside the JSON parsers */
    solver_subject_free(s);
#endif
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_global_subject_solves_as_solver_global),
        cmocka_unit_test(test_subject_without_laws_solves_bit_identically),
        cmocka_unit_test(test_malformed_skid_law_is_refused),
        cmocka_unit_test(test_fitted_skid_laws_reduce_bone_errors_in_both_modes),
        cmocka_unit_test(test_no_mode_allocates_per_frame),
        cmocka_unit_test(test_solver_new_survives_every_allocation_failure),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
