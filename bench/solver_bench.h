/* solver_bench.h - what bench_solver.c and bench_global.c share: heap
 * allocation counting, timing, loading the subject and the real recording
 * (calibrated from its static), the synthetic walks, one core.
 *
 * Include it once, in the one source file of a benchmark binary: it defines
 * malloc, calloc, realloc, free, posix_memalign, aligned_alloc and memalign
 * (forwarding to glibc's __libc_* entry points; counting only while
 * `counting` is raised). Define BENCH_PROG (the program name for messages)
 * and SYNTH_SEED before including it. */
#ifndef BONECAP_BENCH_SOLVER_BENCH_H
#define BONECAP_BENCH_SOLVER_BENCH_H

#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "clients/static_input.h"
#include "protocol/trial.h"
#include "solver/calib.h"
#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "solver/vecmath.h"

#define BENCH_MIN_FRAMES 20000
#define BENCH_WARMUP 200
#define DEFAULT_MODEL "configs/models/pig_fullbody.json"
#define REAL_TRIAL "c3d/pyCGM/Movement_trial.c3d"
#define STATIC_TRIAL "c3d/pyCGM/Static_trial.c3d"

/* ------------------------------------------------ allocation counting --- */

extern void *__libc_malloc(size_t n);
extern void *__libc_calloc(size_t n, size_t m);
extern void *__libc_realloc(void *p, size_t n);
extern void __libc_free(void *p);
extern void *__libc_memalign(size_t align, size_t n);

static atomic_bool counting;
static atomic_size_t n_allocs, n_frees;

static inline void count_alloc(void)
{
    if (atomic_load_explicit(&counting, memory_order_relaxed))
        atomic_fetch_add_explicit(&n_allocs, 1, memory_order_relaxed);
}

void *malloc(size_t n)
{
    count_alloc();
    return __libc_malloc(n);
}

void *calloc(size_t n, size_t m)
{
    count_alloc();
    return __libc_calloc(n, m);
}

void *realloc(void *p, size_t n)
{
    count_alloc();
    return __libc_realloc(p, n);
}

void free(void *p)
{
    if (p && atomic_load_explicit(&counting, memory_order_relaxed))
        atomic_fetch_add_explicit(&n_frees, 1, memory_order_relaxed);
    __libc_free(p);
}

int posix_memalign(void **out, size_t align, size_t n)
{
    count_alloc();
    void *p = __libc_memalign(align, n);
    if (!p)
        return ENOMEM;
    *out = p;
    return 0;
}

void *aligned_alloc(size_t align, size_t n)
{
    count_alloc();
    return __libc_memalign(align, n);
}

void *memalign(size_t align, size_t n)
{
    count_alloc();
    return __libc_memalign(align, n);
}

/* ------------------------------------------------------------ helpers --- */

static double now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static char *read_file(const char *path, size_t *len)
{
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    struct stat st;
    if (fstat(fileno(f), &st) != 0 || !S_ISREG(st.st_mode)) {
        fclose(f);
        return NULL;
    }
    size_t n = (size_t)st.st_size;
    char *b = malloc(n + 1);
    if (b && n && fread(b, 1, n, f) != n) {
        free(b);
        b = NULL;
    }
    fclose(f);
    if (b) {
        b[n] = 0;
        *len = n;
    }
    return b;
}

static solver_subject *load_subject(const char *path)
{
    size_t len;
    char *buf = read_file(path, &len);
    if (!buf) {
        fprintf(stderr, BENCH_PROG ": %s: %s\n", path, strerror(errno));
        return NULL;
    }
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = solver_subject_parse(buf, len, path, &s, &err);
    free(buf);
    if (rc != 0) {
        fprintf(stderr, BENCH_PROG ": %s:%d:%d: %s: %s\n", path, err.line, err.column, err.path,
                err.msg[0] ? err.msg : solver_strerror(rc));
        return NULL;
    }
    return s;
}

/* Only one core: pin to the CPU we run on, and keep OpenBLAS (when it is the
 * BLAS in use) single-threaded. Writes what it did into note. */
static void single_core(char *note, size_t size)
{
    /* POSIX guarantees dlsym's object pointer converts to a function
     * pointer; copy it bytewise so ISO C's -Wpedantic agrees. */
    void (*set_threads)(int) = NULL;
    int (*get_threads)(void) = NULL;
    void *sym = dlsym(RTLD_DEFAULT, "openblas_set_num_threads");
    memcpy(&set_threads, &sym, sizeof sym);
    sym = dlsym(RTLD_DEFAULT, "openblas_get_num_threads");
    memcpy(&get_threads, &sym, sizeof sym);
    if (set_threads)
        set_threads(1);
    int cpu = sched_getcpu();
    bool pinned = false;
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        pinned = sched_setaffinity(0, sizeof set, &set) == 0;
    }
    char threads[48];
    if (get_threads)
        snprintf(threads, sizeof threads, "OpenBLAS threads %d", get_threads());
    else
        snprintf(threads, sizeof threads, "no OpenBLAS thread control found");
    snprintf(note, size, "%s CPU %d, %s", pinned ? "pinned to" : "not pinned, on", cpu, threads);
}

static proto_trial *load_trial(const char *path)
{
    size_t len;
    char *buf = read_file(path, &len);
    if (!buf)
        return NULL;
    proto_trial *t = NULL;
    proto_error err;
    memset(&err, 0, sizeof err);
    int rc = proto_c3d_read((const uint8_t *)buf, len, 0, &t, &err);
    free(buf);
    if (rc != 0) {
        fprintf(stderr, BENCH_PROG ": %s: byte %ld: %s\n", path, err.offset, err.msg);
        return NULL;
    }
    return t;
}

/* Calibrates model (NULL: the built-in Plug-in Gait model) from the mean
 * marker positions of a static trial and the measurements of its
 * PROCESSING group, reduced as `bonecap calibrate static` does
 * (clients/static_input.h). Returns a new subject or NULL (reason in why). */
static solver_subject *calibrate(const char *path, const solver_subject *model, char *why,
                                 size_t whysize)
{
    proto_trial *t = load_trial(path);
    if (!t) {
        snprintf(why, whysize, "%s unreadable", path);
        return NULL;
    }
    cli_static_input si;
    if (cli_static_input_init(&si, t, 0, t->nframes - 1, NULL, false) != 0) {
        cli_static_input_fini(&si);
        proto_trial_free(t);
        snprintf(why, whysize, "out of memory");
        return NULL;
    }
    si.in.model = model;
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(&si.in, &s, NULL, &err);
    if (rc != 0) {
        snprintf(why, whysize, "calib_static: %.127s%s%.199s", err.path, err.path[0] ? ": " : "",
                 err.msg[0] ? err.msg : solver_strerror(rc));
        s = NULL;
    }
    cli_static_input_fini(&si);
    proto_trial_free(t);
    return s;
}

/* ------------------------------------------------------------- inputs --- */

typedef struct bench_input {
    char name[32];
    char note[160];
    const solver_subject *subj;
    size_t nframes;
    double rate;
    double *xyz;        /* [nframes][nmarkers][3] */
    solver_pose *truth; /* [nframes][nbones] or NULL */
    size_t visible, samples;
} bench_input;

static int load_real(bench_input *in, const solver_subject *s, const char *path)
{
    proto_trial *t = load_trial(path);
    if (!t)
        return -1;
    /* Restrict to the subject's own labels only when labels carry prefixes
     * (SUBJECTS:NAMES alone leaves the per-point subject empty). */
    const char *prefix = NULL;
    for (size_t i = 0; i < t->npoints; i++)
        if (t->subjects[i] && !strcmp(t->subjects[i], s->name))
            prefix = s->name;
    size_t nm = s->nmarkers, mapped = 0;
    long *map = calloc(nm ? nm : 1, sizeof *map);
    in->xyz = malloc((t->nframes * nm * 3 + 1) * sizeof *in->xyz);
    if (!map || !in->xyz) {
        free(map);
        proto_trial_free(t);
        return -1;
    }
    for (size_t m = 0; m < nm; m++) {
        map[m] = proto_trial_point_find(t, prefix, s->markers[m].name);
        mapped += map[m] >= 0;
    }
    in->samples = t->nframes * nm;
    for (size_t f = 0; f < t->nframes; f++)
        for (size_t m = 0; m < nm; m++) {
            double *d = in->xyz + (f * nm + m) * 3;
            if (map[m] < 0) {
                d[0] = d[1] = d[2] = NAN;
                continue;
            }
            const float *p = proto_trial_xyz(t, f, (size_t)map[m]);
            vm_set(d, p[0], p[1], p[2]);
            in->visible += vm_isfinite3(d);
        }
    snprintf(in->name, sizeof in->name, "real");
    snprintf(in->note, sizeof in->note,
             "Movement_trial.c3d, %zu frames at %g Hz, %zu/%zu markers mapped", t->nframes, t->rate,
             mapped, nm);
    in->subj = s;
    in->nframes = t->nframes;
    in->rate = t->rate;
    free(map);
    proto_trial_free(t);
    return mapped ? 0 : -1;
}

static int make_synth(bench_input *in, const solver_subject *s, const char *name, double noise,
                      double skid, double occ, double run)
{
    solver_synth_config c;
    solver_synth_config_init(&c);
    c.motion = SOLVER_SYNTH_WALK;
    c.rate = 100;
    c.noise_mm = noise;
    c.skid_mm = skid;
    c.occlude = occ;
    c.occlude_run = run;
    c.seed = SYNTH_SEED;
    solver_synth *sy = NULL;
    if (solver_synth_new(s, &c, &sy) != 0)
        return -1;
    size_t n = 2000, nm = s->nmarkers, nb = s->nbones;
    in->xyz = malloc(n * nm * 3 * sizeof *in->xyz);
    in->truth = malloc(n * nb * sizeof *in->truth);
    if (!in->xyz || !in->truth) {
        solver_synth_free(sy);
        return -1;
    }
    for (size_t f = 0; f < n; f++)
        solver_synth_next(sy, in->xyz + f * nm * 3, in->truth + f * nb);
    in->samples = n * nm;
    for (size_t k = 0; k < n * nm; k++)
        in->visible += !isnan(in->xyz[3 * k]);
    solver_synth_free(sy);
    snprintf(in->name, sizeof in->name, "%s", name);
    snprintf(in->note, sizeof in->note,
             "synthetic walk, %zu frames at 100 Hz, noise %.1f mm, skid %.0f mm, occlusion %.0f%%",
             n, noise, skid, 100 * occ);
    in->subj = s;
    in->nframes = n;
    in->rate = 100;
    return 0;
}

/* The counter must see an allocation made through the ordinary entry
 * points, or a 0 would prove nothing. */
static bool counter_works(void)
{
    atomic_store(&n_allocs, 0);
    atomic_store(&counting, true);
    void *volatile p = malloc(24);
    void *volatile q = calloc(3, 8);
    atomic_store(&counting, false);
    free(p);
    free(q);
    return atomic_load(&n_allocs) == 2;
}

#endif
