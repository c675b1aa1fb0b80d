/* bench_e2e.c - bonecapd end to end: added latency, CPU, capacity, memory
 * and heap allocations of the live server, measured from outside it.
 *
 * The benchmark starts build/bonecapd as a child process on free loopback
 * ports with a generated configuration. Its subjects are copies of
 * configs/models/pig_fullbody.json (BONECAP_MODEL) renamed S00, S01, ...,
 * written into a temporary directory, in the model's solver mode or the one
 * BONECAP_E2E_MODE names ("local" or "global"; the daemon runs each
 * subject's mode through solver_new). Then, in this process:
 *   - a sender thread paced to absolute deadlines (clock_nanosleep
 *     TIMER_ABSTIME on CLOCK_MONOTONIC) at 250 Hz sends ingest datagrams
 *     (docs/protocol.md): a description every second and one frame per
 *     tick, with synthetic walking markers (solver/synth.h) and capture_ns =
 *     CLOCK_REALTIME just before the frame is encoded and sent;
 *   - a receiver thread reads every subscriber with epoll: WebSocket
 *     subscribers (its own minimal RFC 6455 reader over plain sockets, so
 *     the receive time is taken right after read() returns) on
 *     /stream?units=mm (JSON), and UDP subscribers that subscribe with
 *     "format=binary&units=mm" and send a heartbeat every second.
 * Latency of a frame message = CLOCK_REALTIME when the read() that
 * completed it returned - capture_ns: from the datagram being sent to the
 * frame being read by a subscriber, i.e. the daemon's added latency plus
 * loopback and this process's wake-up.
 *
 * Phases:
 *   1. latency: 4 subjects, 32 WebSocket + 8 UDP subscribers; 5 s warm-up,
 *      then a steady window (30 s; BONECAP_SOAK_S seconds when set, the
 *      10-minute soak of `make soak`). Over the window: latency
 *      p50/p99/max, frames missing per subscriber, daemon CPU (utime+stime
 *      from /proc/PID/stat), VmRSS growth, heap allocations per frame.
 *   2. capacity: 4, 8, ... 32 subjects (32 is the daemon's limit,
 *      SRV_SUBJECTS_MAX), the daemon restarted per step, 1 WebSocket
 *      subscriber, 2 s warm-up + 5 s window. A step passes with no dropped
 *      or incomplete frame in /health and no frame missing at the
 *      subscriber. Skipped in soak mode.
 *
 * Allocations: the daemon of phase 1 runs with LD_PRELOAD of a counting
 * interposer (malloc, calloc, realloc, posix_memalign, aligned_alloc,
 * memalign, valloc, pvalloc, free), built by this benchmark with $CC (cc)
 * into build/bench/alloc_count.so. It forwards to glibc's __libc_* entry
 * points and counts into a shared file mapping this process reads, so the
 * counter is sampled without talking to the daemon; no HTTP request is made
 * inside the window (a /health request allocates).
 *
 * Prints tables, then one "BENCH name value unit" line per figure. Exits 1
 * only when the harness fails (daemon does not start, no frames arrive), or
 * in soak mode when RSS grew by more than BONECAP_SOAK_MAX_KB (512).
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <errno.h>
#include <fcntl.h>
#include <jansson.h>
#include <math.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <pthread.h>
#include <signal.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "clients/ws_client.h" /* cli_ws_accept_key */
#include "protocol/ingest.h"
#include "protocol/stream.h"
#include "solver/subject.h"
#include "solver/synth.h"
#include "tests/http_get.h"

#define DEFAULT_MODEL "configs/models/pig_fullbody.json"
#define DAEMON "build/bonecapd"
#define RATE 250.0
#define MAX_SUBJECTS 32 /* the daemon's SRV_SUBJECTS_MAX */
#define MAX_WS 32
#define MAX_UDP 8
#define SYNTH_GENERATORS 4 /* distinct walks; other subjects are shifted copies */
#define HIST_BINS 65536    /* 1 us bins; slower frames land in the last one */
#define WS_BUF (1u << 20)

/* ------------------------------------------------------------ helpers --- */

static json_t *health(int port) { return http_get_json(port, "/health"); }

static int64_t ns_of(clockid_t c)
{
    struct timespec ts;
    clock_gettime(c, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}
static int64_t real_ns(void) { return ns_of(CLOCK_REALTIME); }
static int64_t mono_ns(void) { return ns_of(CLOCK_MONOTONIC); }

static void sleep_until_mono(int64_t t)
{
    struct timespec ts = {(time_t)(t / 1000000000), (long)(t % 1000000000)};
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) == EINTR)
        ;
}

static void sleep_ms(int ms) { sleep_until_mono(mono_ns() + (int64_t)ms * 1000000); }

static double env_num(const char *name, double def)
{
    const char *s = getenv(name);
    if (!s || !*s)
        return def;
    char *end;
    double v = strtod(s, &end);
    return *end ? def : v;
}

static int free_port(int type)
{
    int fd = socket(AF_INET, type, 0);
    struct sockaddr_in a = {.sin_family = AF_INET, .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    socklen_t n = sizeof a;
    int port = -1;
    if (fd >= 0 && bind(fd, (struct sockaddr *)&a, sizeof a) == 0 &&
        getsockname(fd, (struct sockaddr *)&a, &n) == 0)
        port = ntohs(a.sin_port);
    if (fd >= 0)
        close(fd);
    return port;
}

static struct sockaddr_in loopback(int port)
{
    struct sockaddr_in a = {.sin_family = AF_INET,
                            .sin_port = htons((uint16_t)port),
                            .sin_addr.s_addr = htonl(INADDR_LOOPBACK)};
    return a;
}

/* Latency histogram, 1 us bins, exact maximum kept aside. */
typedef struct hist {
    uint64_t n;
    int64_t max_ns;
    double sum_us;
    uint32_t bins[HIST_BINS];
} hist;

static void hist_add(hist *h, int64_t ns)
{
    if (ns < 0)
        ns = 0;
    int64_t us = ns / 1000;
    h->bins[us < HIST_BINS ? us : HIST_BINS - 1]++;
    h->n++;
    h->sum_us += (double)ns / 1000.0;
    if (ns > h->max_ns)
        h->max_ns = ns;
}

/* Nearest-rank quantile in us (bin upper edge is not used: a bin k holds
 * [k, k+1) us, reported as k + 0.5). */
static double hist_q(const hist *h, double q)
{
    if (!h->n)
        return NAN;
    uint64_t rank = (uint64_t)ceil(q * (double)h->n);
    if (rank < 1)
        rank = 1;
    uint64_t c = 0;
    for (size_t k = 0; k < HIST_BINS; k++) {
        c += h->bins[k];
        if (c >= rank)
            return k == HIST_BINS - 1 ? (double)h->max_ns / 1000.0 : (double)k + 0.5;
    }
    return (double)h->max_ns / 1000.0;
}

/* ------------------------------------------------------- /proc access --- */

/* utime + stime of pid, in seconds; -1 if unreadable. */
static double proc_cpu_s(pid_t pid)
{
    char path[64], buf[1024];
    snprintf(path, sizeof path, "/proc/%d/stat", (int)pid);
    FILE *f = fopen(path, "r");
    if (!f)
        return -1;
    size_t n = fread(buf, 1, sizeof buf - 1, f);
    fclose(f);
    buf[n] = 0;
    char *p = strrchr(buf, ')');
    if (!p)
        return -1;
    unsigned long long ut = 0, st = 0;
    /* fields after the name: 3 state, 4..13, then 14 utime, 15 stime */
    if (sscanf(p + 2, "%*c %*d %*d %*d %*d %*d %*u %*u %*u %*u %*u %llu %llu", &ut, &st) != 2)
        return -1;
    return (double)(ut + st) / (double)sysconf(_SC_CLK_TCK);
}

/* VmRSS of pid in kB, -1 if unreadable. */
static long proc_rss_kb(pid_t pid)
{
    char path[64], line[256];
    snprintf(path, sizeof path, "/proc/%d/status", (int)pid);
    FILE *f = fopen(path, "r");
    if (!f)
        return -1;
    long kb = -1;
    while (fgets(line, sizeof line, f))
        if (sscanf(line, "VmRSS: %ld", &kb) == 1)
            break;
    fclose(f);
    return kb;
}

static double self_cpu_s(void)
{
    struct rusage ru;
    getrusage(RUSAGE_SELF, &ru);
    return (double)ru.ru_utime.tv_sec + 1e-6 * (double)ru.ru_utime.tv_usec +
           (double)ru.ru_stime.tv_sec + 1e-6 * (double)ru.ru_stime.tv_usec;
}

/* --------------------------------------------------- allocation counter --- */

static const char interposer_src[] =
    "#define _GNU_SOURCE\n"
    "#include <errno.h>\n#include <fcntl.h>\n#include <stdatomic.h>\n#include <stddef.h>\n"
    "#include <stdint.h>\n#include <stdlib.h>\n#include <sys/mman.h>\n#include <unistd.h>\n"
    "extern void *__libc_malloc(size_t);\nextern void *__libc_calloc(size_t, size_t);\n"
    "extern void *__libc_realloc(void *, size_t);\nextern void __libc_free(void *);\n"
    "extern void *__libc_memalign(size_t, size_t);\nextern void *__libc_valloc(size_t);\n"
    "extern void *__libc_pvalloc(size_t);\n"
    "static _Atomic uint64_t early[2];\n"
    "static _Atomic uint64_t *ctr = early;\n"
    "__attribute__((constructor)) static void ac_init(void) {\n"
    "  const char *p = getenv(\"BONECAP_ALLOC_COUNTER\");\n"
    "  if (!p) return;\n"
    "  int fd = open(p, O_RDWR);\n"
    "  if (fd < 0) return;\n"
    "  void *m = mmap(NULL, 4096, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);\n"
    "  close(fd);\n"
    "  if (m == MAP_FAILED) return;\n"
    "  _Atomic uint64_t *c = m;\n"
    "  atomic_store(&c[0], atomic_load(&early[0]));\n"
    "  atomic_store(&c[1], atomic_load(&early[1]));\n"
    "  ctr = c;\n"
    "}\n"
    "#define A() atomic_fetch_add_explicit(&ctr[0], 1, memory_order_relaxed)\n"
    "void *malloc(size_t n) { A(); return __libc_malloc(n); }\n"
    "void *calloc(size_t n, size_t m) { A(); return __libc_calloc(n, m); }\n"
    "void *realloc(void *p, size_t n) { A(); return __libc_realloc(p, n); }\n"
    "void *memalign(size_t a, size_t n) { A(); return __libc_memalign(a, n); }\n"
    "void *aligned_alloc(size_t a, size_t n) { A(); return __libc_memalign(a, n); }\n"
    "void *valloc(size_t n) { A(); return __libc_valloc(n); }\n"
    "void *pvalloc(size_t n) { A(); return __libc_pvalloc(n); }\n"
    "int posix_memalign(void **out, size_t a, size_t n) {\n"
    "  A();\n"
    "  if (a < sizeof(void *) || (a & (a - 1))) return EINVAL;\n"
    "  void *p = __libc_memalign(a, n);\n"
    "  if (!p) return ENOMEM;\n"
    "  *out = p;\n"
    "  return 0;\n"
    "}\n"
    "void free(void *p) {\n"
    "  if (p) atomic_fetch_add_explicit(&ctr[1], 1, memory_order_relaxed);\n"
    "  __libc_free(p);\n"
    "}\n";

typedef struct alloc_counter {
    char so[512];
    char file[256];
    volatile uint64_t *ctr; /* [0] allocations, [1] frees; written by the daemon */
} alloc_counter;

static int alloc_counter_init(alloc_counter *ac, const char *dir)
{
    memset(ac, 0, sizeof *ac);
    char src[256], cmd[1400], cwd[256];
    if (!getcwd(cwd, sizeof cwd))
        return -1;
    snprintf(src, sizeof src, "%s/alloc_count.c", dir);
    snprintf(ac->so, sizeof ac->so, "%s/build/bench/alloc_count.so", cwd);
    snprintf(ac->file, sizeof ac->file, "%s/alloc_count.bin", dir);
    FILE *f = fopen(src, "w");
    if (!f || fputs(interposer_src, f) < 0 || fclose(f) != 0)
        return -1;
    const char *cc = getenv("CC");
    snprintf(cmd, sizeof cmd, "%s -O2 -std=c11 -shared -fPIC -o %s %s", cc && *cc ? cc : "cc",
             ac->so, src);
    if (system(cmd) != 0)
        return -1;
    int fd = open(ac->file, O_RDWR | O_CREAT | O_TRUNC, 0600);
    if (fd < 0 || ftruncate(fd, 4096) != 0)
        return -1;
    void *m = mmap(NULL, 4096, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    close(fd);
    if (m == MAP_FAILED)
        return -1;
    ac->ctr = m;
    return 0;
}

static uint64_t allocs_now(const alloc_counter *ac)
{
    return ac->ctr ? __atomic_load_n(&ac->ctr[0], __ATOMIC_RELAXED) : 0;
}

/* -------------------------------------------------------------- daemon --- */

typedef struct daemon_run {
    pid_t pid;
    int in_port, http_port, sub_port;
    char dir[128];
    char errlog[192];
} daemon_run;

typedef struct health_frames {
    long long received, solved, incomplete, published, dropped, malformed;
    size_t nsubs;
    long long sub_dropped; /* summed over subscribers */
    double p50_us, p99_us; /* the daemon's own receive-to-publish histogram */
} health_frames;

static int health_frames_get(int port, health_frames *out)
{
    json_t *h = health(port);
    if (!h)
        return -1;
    json_t *fr = json_object_get(h, "frames");
    memset(out, 0, sizeof *out);
    out->received = json_integer_value(json_object_get(fr, "received"));
    out->solved = json_integer_value(json_object_get(fr, "solved"));
    out->incomplete = json_integer_value(json_object_get(fr, "incomplete"));
    out->published = json_integer_value(json_object_get(fr, "published"));
    /* frames that never left plus subject solves skipped on a full ring:
     * either means the subjects were not all served */
    out->dropped = json_integer_value(json_object_get(fr, "dropped")) +
                   json_integer_value(json_object_get(fr, "subject_solves_dropped"));
    out->malformed = json_integer_value(json_object_get(fr, "malformed"));
    json_t *subs = json_object_get(h, "subscribers");
    out->nsubs = json_array_size(subs);
    for (size_t i = 0; i < out->nsubs; i++)
        out->sub_dropped += json_integer_value(json_object_get(json_array_get(subs, i), "dropped"));
    json_t *lat = json_object_get(h, "latency");
    out->p50_us = json_number_value(json_object_get(lat, "receive_to_publish_p50_us"));
    out->p99_us = json_number_value(json_object_get(lat, "receive_to_publish_p99_us"));
    json_decref(h);
    return 0;
}

/* Writes nsubjects renamed copies of the model (once, for the largest
 * count) into dir/S00.json ..., with "mode" replaced when mode is set. */
static int write_subjects(const char *dir, const char *model, int n, const char *mode)
{
    json_error_t e;
    json_t *root = json_load_file(model, 0, &e);
    if (!root) {
        fprintf(stderr, "bench_e2e: %s: %s\n", model, e.text);
        return -1;
    }
    if (mode)
        json_object_set_new(root, "mode", json_string(mode));
    for (int i = 0; i < n; i++) {
        char name[16], path[256];
        snprintf(name, sizeof name, "S%02d", i);
        snprintf(path, sizeof path, "%s/%s.json", dir, name);
        json_object_set_new(root, "name", json_string(name));
        if (json_dump_file(root, path, JSON_INDENT(1)) != 0) {
            json_decref(root);
            return -1;
        }
    }
    json_decref(root);
    return 0;
}

static int daemon_start(daemon_run *d, const char *dir, int nsubjects, const alloc_counter *ac,
                        int tag, double frame_timeout_ms)
{
    memset(d, 0, sizeof *d);
    snprintf(d->dir, sizeof d->dir, "%s", dir);
    d->in_port = free_port(SOCK_DGRAM);
    d->http_port = free_port(SOCK_STREAM);
    d->sub_port = free_port(SOCK_DGRAM);
    while (d->sub_port == d->in_port)
        d->sub_port = free_port(SOCK_DGRAM);
    char cfg[192];
    snprintf(cfg, sizeof cfg, "%s/config%d.json", dir, tag);
    snprintf(d->errlog, sizeof d->errlog, "%s/bonecapd%d.err", dir, tag);
    FILE *f = fopen(cfg, "w");
    if (!f)
        return -1;
    fprintf(f,
            "{\"ingest\": {\"host\": \"127.0.0.1\", \"port\": %d},\n"
            " \"http\": {\"host\": \"127.0.0.1\", \"port\": %d, \"max_clients\": 64},\n"
            " \"udp_out\": {\"host\": \"127.0.0.1\", \"port\": %d},\n"
            " \"subscribers\": {\"queue_depth\": 256},\n"
            " \"pipeline\": {\"workers\": %d, \"ring_frames\": 256, \"slots\": 256, "
            "\"frame_timeout_ms\": %g},\n"
            " \"log\": {\"level\": \"warn\"},\n"
            " \"subjects\": [",
            d->in_port, d->http_port, d->sub_port, (int)env_num("BONECAP_E2E_WORKERS", 0),
            frame_timeout_ms);
    for (int i = 0; i < nsubjects; i++)
        fprintf(f, "%s\"%s/S%02d.json\"", i ? ", " : "", dir, i);
    fprintf(f, "]}\n");
    if (fclose(f) != 0)
        return -1;
    pid_t pid = fork();
    if (pid < 0)
        return -1;
    if (pid == 0) {
        int e = open(d->errlog, O_WRONLY | O_CREAT | O_TRUNC, 0644);
        int o = open("/dev/null", O_WRONLY);
        if (e < 0 || o < 0)
            _exit(127);
        dup2(o, 1);
        dup2(e, 2);
        if (ac) {
            setenv("LD_PRELOAD", ac->so, 1);
            setenv("BONECAP_ALLOC_COUNTER", ac->file, 1);
        }
        char *argv[] = {DAEMON, "--config", cfg, NULL};
        execv(argv[0], argv);
        _exit(127);
    }
    d->pid = pid;
    for (int i = 0; i < 250; i++) {
        json_t *h = health(d->http_port);
        if (h) {
            json_decref(h);
            return 0;
        }
        int st;
        if (waitpid(pid, &st, WNOHANG) == pid) {
            d->pid = 0;
            break;
        }
        sleep_ms(20);
    }
    fprintf(stderr, "bench_e2e: bonecapd did not answer /health (log: %s)\n", d->errlog);
    return -1;
}

/* SIGTERM, wait up to 10 s; returns the exit status or -1. */
static int daemon_stop(daemon_run *d)
{
    if (d->pid <= 0)
        return -1;
    kill(d->pid, SIGTERM);
    int st;
    for (int i = 0; i < 1000; i++) {
        if (waitpid(d->pid, &st, WNOHANG) == d->pid) {
            d->pid = 0;
            return WIFEXITED(st) ? WEXITSTATUS(st) : 128 + WTERMSIG(st);
        }
        sleep_ms(10);
    }
    kill(d->pid, SIGKILL);
    waitpid(d->pid, &st, 0);
    d->pid = 0;
    return -1;
}

/* -------------------------------------------------------------- sender --- */

typedef struct sender {
    int nsubjects;
    int fd;
    uint64_t session;
    uint32_t seq;
    uint32_t total_frames; /* frames 1..total_frames */
    int64_t start_mono;    /* deadline of frame 1 */
    const solver_subject *model;
    solver_synth *gen[SYNTH_GENERATORS];
    double *xyz; /* [nmarkers][3] */
    proto_ingest_layout *layout;
    proto_ingest_frame *frame;
    uint8_t *msg;
    size_t msg_cap;
    _Atomic uint32_t last_sent;
    uint32_t win_lo, win_hi; /* lateness is counted for these frames only */
    uint64_t late, send_errors;
    int64_t max_late_ns;
    hist wake; /* wake-up lateness in the window */
    pthread_t th;
} sender;

static int emit_cb(const uint8_t *dgram, size_t len, void *arg)
{
    sender *s = arg;
    if (send(s->fd, dgram, len, 0) != (ssize_t)len)
        s->send_errors++;
    return 0;
}

static void send_message(sender *s, uint8_t type, const uint8_t *msg, size_t len)
{
    proto_ingest_fragment(type, s->session, s->seq++, msg, len, 0, emit_cb, s);
}

static void send_description(sender *s)
{
    int n = proto_ingest_desc_encode(s->layout, s->msg, s->msg_cap, NULL);
    if (n > 0)
        send_message(s, PROTO_INGEST_T_DESC, s->msg, (size_t)n);
}

static void *sender_main(void *arg)
{
    sender *s = arg;
    size_t nm = s->model->nmarkers;
    const int64_t period = (int64_t)llround(1e9 / RATE);
    for (uint32_t k = 1; k <= s->total_frames; k++) {
        int64_t deadline = s->start_mono + (int64_t)(k - 1) * period;
        int64_t now = mono_ns();
        if (now > deadline && k >= s->win_lo && k < s->win_hi) {
            s->late++;
            if (now - deadline > s->max_late_ns)
                s->max_late_ns = now - deadline;
        }
        if (now < deadline)
            sleep_until_mono(deadline);
        if (k >= s->win_lo && k < s->win_hi)
            hist_add(&s->wake, mono_ns() - deadline);
        if ((k - 1) % (uint32_t)RATE == 0)
            send_description(s);
        proto_ingest_frame *f = s->frame;
        f->frame_number = k;
        for (int g = 0; g < SYNTH_GENERATORS && g < s->nsubjects; g++) {
            solver_synth_next(s->gen[g], s->xyz, NULL);
            for (int subj = g; subj < s->nsubjects; subj += SYNTH_GENERATORS) {
                /* each copy walks 2 m to the side of the previous one */
                float dy = 2000.0f * (float)(subj / SYNTH_GENERATORS);
                proto_ingest_marker *m = &f->markers[(size_t)subj * nm];
                for (size_t i = 0; i < nm; i++) {
                    const double *p = &s->xyz[3 * i];
                    bool occ = !isfinite(p[0]) || !isfinite(p[1]) || !isfinite(p[2]);
                    m[i].flags = occ ? PROTO_MARKER_OCCLUDED : 0;
                    m[i].x = occ ? 0 : (float)p[0];
                    m[i].y = occ ? 0 : (float)p[1] + dy;
                    m[i].z = occ ? 0 : (float)p[2];
                }
            }
        }
        f->capture_ns = (uint64_t)real_ns();
        int n = proto_ingest_frame_encode(f, s->msg, s->msg_cap, NULL);
        if (n > 0)
            send_message(s, PROTO_INGEST_T_FRAME, s->msg, (size_t)n);
        else
            s->send_errors++;
        atomic_store_explicit(&s->last_sent, k, memory_order_release);
    }
    return NULL;
}

static void sender_fini(sender *s)
{
    for (int g = 0; g < SYNTH_GENERATORS; g++)
        solver_synth_free(s->gen[g]);
    free(s->xyz);
    free(s->msg);
    proto_ingest_layout_free(s->layout);
    proto_ingest_frame_free(s->frame);
    if (s->fd >= 0)
        close(s->fd);
    memset(s, 0, sizeof *s);
    s->fd = -1;
}

static int sender_init(sender *s, const solver_subject *model, int nsubjects, int port,
                       uint32_t total_frames)
{
    memset(s, 0, sizeof *s);
    s->fd = -1;
    s->model = model;
    s->nsubjects = nsubjects;
    s->total_frames = total_frames;
    size_t nm = model->nmarkers;
    s->xyz = calloc(nm * 3, sizeof *s->xyz);
    if (!s->xyz)
        goto fail;
    for (int g = 0; g < SYNTH_GENERATORS; g++) {
        solver_synth_config sc;
        solver_synth_config_init(&sc);
        sc.motion = SOLVER_SYNTH_WALK;
        sc.rate = RATE;
        sc.noise_mm = 0.5;
        sc.seed = 1000 + (uint64_t)g;
        if (solver_synth_new(model, &sc, &s->gen[g]) != 0)
            goto fail;
        /* desynchronise the walkers: each starts a quarter stride later */
        for (int i = 0; i < g * 70; i++)
            solver_synth_next(s->gen[g], s->xyz, NULL);
    }
    s->layout = proto_ingest_layout_new((size_t)nsubjects, (size_t)nsubjects * nm);
    s->frame = proto_ingest_frame_new((size_t)nsubjects, (size_t)nsubjects * nm, 0);
    s->msg_cap = PROTO_INGEST_MSG_MAX;
    s->msg = malloc(s->msg_cap);
    if (!s->xyz || !s->layout || !s->frame || !s->msg)
        goto fail;
    proto_ingest_layout *l = s->layout;
    l->layout_id = 1;
    for (int i = 0; i < nsubjects; i++) {
        proto_ingest_subject_desc *sd = &l->subjects[i];
        snprintf(sd->name, sizeof sd->name, "S%02d", i);
        sd->nmarkers = nm;
        sd->first_marker = (size_t)i * nm;
        for (size_t m = 0; m < nm; m++)
            snprintf(l->markers[(size_t)i * nm + m], sizeof l->markers[0], "%s",
                     model->markers[m].name);
    }
    l->nsubjects = (size_t)nsubjects;
    l->nmarkers = (size_t)nsubjects * nm;
    proto_ingest_frame *f = s->frame;
    f->layout_id = 1;
    f->rate = RATE;
    f->nsubjects = (size_t)nsubjects;
    f->nmarkers = (size_t)nsubjects * nm;
    for (int i = 0; i < nsubjects; i++) {
        f->subjects[i].nmarkers = nm;
        f->subjects[i].first_marker = (size_t)i * nm;
    }
    uint64_t sess = ((uint64_t)getpid() << 32) ^ (uint64_t)real_ns();
    s->session = sess ? sess : 1;
    s->fd = socket(AF_INET, SOCK_DGRAM, 0);
    int sz = 4 << 20;
    setsockopt(s->fd, SOL_SOCKET, SO_SNDBUF, &sz, sizeof sz);
    struct sockaddr_in a = loopback(port);
    if (s->fd < 0 || connect(s->fd, (struct sockaddr *)&a, sizeof a) != 0)
        goto fail;
    return 0;
fail:
    sender_fini(s);
    return -1;
}

static int sender_start(sender *s, int64_t lead_ns)
{
    s->start_mono = mono_ns() + lead_ns;
    return pthread_create(&s->th, NULL, sender_main, s);
}

/* Monotonic deadline of frame k. */
static int64_t frame_deadline(const sender *s, uint32_t k)
{
    return s->start_mono + (int64_t)(k - 1) * (int64_t)llround(1e9 / RATE);
}

/* ----------------------------------------------------------- receivers --- */

typedef struct sub {
    bool ws;
    int fd;
    bool closed;
    /* WebSocket reader */
    uint8_t *buf;
    size_t len, cap;
    uint8_t *msg; /* a message assembled from continuation frames */
    size_t msg_len, msg_cap;
    int msg_op;
    /* UDP */
    proto_reasm *reasm;
    uint64_t session;
    uint32_t seq;
    /* results */
    uint8_t *seen; /* [total_frames + 1] */
    uint64_t frames, skeletons, dups, bad, window_frames;
} sub;

typedef struct receiver {
    sub subs[MAX_WS + MAX_UDP];
    int nsubs, nws;
    int ep;
    int sub_port;
    uint32_t total_frames;
    _Atomic uint32_t win_lo, win_hi; /* frames [lo, hi) are measured */
    _Atomic bool stop;
    hist all, ws, udp;
    hist st_recv, st_solve, st_pub, st_read; /* WebSocket, from the live fields */
    proto_bin_frame bin;
    proto_bin_subject *bin_subj;
    proto_bin_bone *bin_bones;
    pthread_t th;
    int64_t last_hb;
} receiver;

static void record(receiver *r, sub *s, long frame, uint64_t capture, int64_t t,
                   const uint64_t *live)
{
    s->frames++;
    if (frame < 1 || (uint64_t)frame > r->total_frames) {
        s->bad++;
        return;
    }
    if (s->seen[frame]) {
        s->dups++;
        return;
    }
    s->seen[frame] = 1;
    uint32_t lo = atomic_load_explicit(&r->win_lo, memory_order_relaxed);
    uint32_t hi = atomic_load_explicit(&r->win_hi, memory_order_relaxed);
    if ((uint32_t)frame < lo || (uint32_t)frame >= hi)
        return;
    s->window_frames++;
    int64_t lat = t - (int64_t)capture;
    hist_add(&r->all, lat);
    hist_add(s->ws ? &r->ws : &r->udp, lat);
    if (live) { /* capture, recv, solved, publish */
        hist_add(&r->st_recv, (int64_t)(live[1] - live[0]));
        hist_add(&r->st_solve, (int64_t)(live[2] - live[1]));
        hist_add(&r->st_pub, (int64_t)(live[3] - live[2]));
        hist_add(&r->st_read, t - (int64_t)live[3]);
    }
}

static bool json_u64(const char *s, size_t len, const char *key, uint64_t *out)
{
    const char *p = memmem(s, len, key, strlen(key));
    if (!p)
        return false;
    p += strlen(key);
    char *end;
    unsigned long long v = strtoull(p, &end, 10);
    if (end == p)
        return false;
    *out = v;
    return true;
}

/* A complete WebSocket text message: a JSON frame or skeleton. Only the
 * head is looked at: "frame" and the live fields come before "subjects". */
static void ws_message(receiver *r, sub *s, int op, const uint8_t *data, size_t len, int64_t t)
{
    static const char fr[] = "{\"type\":\"frame\"";
    if (op == 0x2) { /* format=binary: a binary frame */
        if (proto_frame_bin_decode(data, len, &r->bin, NULL) != 0) {
            s->bad++;
            return;
        }
        uint64_t live[4] = {r->bin.capture_ns, r->bin.recv_ns, r->bin.solved_ns, r->bin.publish_ns};
        record(r, s, (long)r->bin.frame, r->bin.capture_ns, t, live);
    } else if (len >= sizeof fr - 1 && memcmp(data, fr, sizeof fr - 1) == 0) {
        size_t head = len < 600 ? len : 600;
        const char *c = (const char *)data;
        uint64_t frame, live[4];
        if (!json_u64(c, head, "\"frame\":", &frame) ||
            !json_u64(c, head, "\"capture_ns\":", &live[0]) ||
            !json_u64(c, head, "\"recv_ns\":", &live[1]) ||
            !json_u64(c, head, "\"solved_ns\":", &live[2]) ||
            !json_u64(c, head, "\"publish_ns\":", &live[3])) {
            s->bad++;
            return;
        }
        record(r, s, (long)frame, live[0], t, live);
    } else if (len > 20 && memmem(data, 20, "skeleton", 8)) {
        s->skeletons++;
    } else {
        s->bad++;
    }
}

/* Parses every complete frame in s->buf (RFC 6455, server frames unmasked). */
static void ws_parse(receiver *r, sub *s, int64_t t)
{
    size_t off = 0;
    for (;;) {
        size_t avail = s->len - off;
        uint8_t *p = s->buf + off;
        if (avail < 2)
            break;
        int op = p[0] & 0x0f;
        bool fin = p[0] & 0x80;
        uint64_t plen = p[1] & 0x7f;
        size_t hdr = 2;
        if (p[1] & 0x80) { /* a server never masks */
            s->bad++;
            s->closed = true;
            return;
        }
        if (plen == 126) {
            if (avail < 4)
                break;
            plen = (uint64_t)p[2] << 8 | p[3];
            hdr = 4;
        } else if (plen == 127) {
            if (avail < 10)
                break;
            plen = 0;
            for (int i = 0; i < 8; i++)
                plen = plen << 8 | p[2 + i];
            hdr = 10;
        }
        if (hdr + plen > s->cap) {
            size_t nc = s->cap;
            while (nc < hdr + plen)
                nc *= 2;
            uint8_t *nb = realloc(s->buf, nc);
            if (!nb) {
                s->closed = true;
                return;
            }
            s->buf = nb, s->cap = nc;
            p = s->buf + off;
        }
        if (avail < hdr + plen)
            break;
        const uint8_t *pl = p + hdr;
        if (op == 0x8) {
            s->closed = true;
        } else if (op == 0x1 || op == 0x2 || op == 0x0) {
            if (fin && op != 0x0) {
                ws_message(r, s, op, pl, (size_t)plen, t);
            } else {
                if (op != 0x0) {
                    s->msg_len = 0;
                    s->msg_op = op;
                }
                if (s->msg_len + plen > s->msg_cap) {
                    size_t nc = (s->msg_len + plen) * 2;
                    uint8_t *nb = realloc(s->msg, nc);
                    if (!nb) {
                        s->closed = true;
                        return;
                    }
                    s->msg = nb, s->msg_cap = nc;
                }
                memcpy(s->msg + s->msg_len, pl, (size_t)plen);
                s->msg_len += (size_t)plen;
                if (fin)
                    ws_message(r, s, s->msg_op, s->msg, s->msg_len, t);
            }
        } /* ping/pong: the daemon sends none; ignored */
        off += hdr + (size_t)plen;
    }
    if (off) {
        memmove(s->buf, s->buf + off, s->len - off);
        s->len -= off;
    }
}

static void ws_readable(receiver *r, sub *s)
{
    while (!s->closed) {
        if (s->len == s->cap) {
            uint8_t *nb = realloc(s->buf, s->cap * 2);
            if (!nb)
                return;
            s->buf = nb, s->cap *= 2;
        }
        ssize_t n = read(s->fd, s->buf + s->len, s->cap - s->len);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0 && errno == EAGAIN)
            return;
        if (n <= 0) {
            s->closed = true;
            return;
        }
        int64_t t = real_ns();
        s->len += (size_t)n;
        ws_parse(r, s, t);
    }
}

static void udp_readable(receiver *r, sub *s)
{
    uint8_t dg[PROTO_INGEST_DGRAM_MAX + 16];
    for (;;) {
        ssize_t n = recv(s->fd, dg, sizeof dg, 0);
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0)
            return;
        int64_t t = real_ns();
        proto_ingest_msg m;
        int rc = proto_reasm_push(s->reasm, dg, (size_t)n, &m, NULL);
        if (rc < 0) {
            s->bad++;
            continue;
        }
        if (rc == 0)
            continue;
        if (m.type == PROTO_INGEST_T_SKELETON_OUT) {
            s->skeletons++;
        } else if (m.type == PROTO_INGEST_T_FRAME_OUT) {
            if (proto_frame_bin_decode(m.payload, m.len, &r->bin, NULL) != 0) {
                s->bad++;
                continue;
            }
            record(r, s, (long)r->bin.frame, r->bin.capture_ns, t, NULL);
        }
    }
}

static int udp_control(sub *s, int port, uint8_t type, const char *query)
{
    uint8_t msg[PROTO_INGEST_QUERY_MAX + 8], dg[PROTO_INGEST_DGRAM_MAX];
    size_t len = 0, lens[1];
    if (type == PROTO_INGEST_T_SUBSCRIBE) {
        proto_ingest_subscribe sb = {.lease_ms = 5000};
        sb.query_len = strlen(query);
        memcpy(sb.query, query, sb.query_len + 1);
        int n = proto_ingest_subscribe_encode(&sb, msg, sizeof msg);
        if (n < 0)
            return -1;
        len = (size_t)n;
    }
    if (proto_ingest_fragment_into(type, s->session, s->seq++, msg, len, 0, dg, sizeof dg, lens,
                                   1) != 1)
        return -1;
    struct sockaddr_in a = loopback(port);
    return sendto(s->fd, dg, lens[0], 0, (struct sockaddr *)&a, sizeof a) == (ssize_t)lens[0] ? 0
                                                                                              : -1;
}

/* Blocking WebSocket handshake, then non-blocking. */
static int ws_open(sub *s, int port, const char *target)
{
    s->fd = socket(AF_INET, SOCK_STREAM, 0);
    if (s->fd < 0)
        return -1;
    struct timeval tv = {3, 0};
    setsockopt(s->fd, SOL_SOCKET, SO_RCVTIMEO, &tv, sizeof tv);
    int one = 1;
    setsockopt(s->fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    struct sockaddr_in a = loopback(port);
    if (connect(s->fd, (struct sockaddr *)&a, sizeof a) != 0)
        return -1;
    const char *key = "YmVuY2hfZTJlIGtleSAxNg==";
    char req[512], accept[29];
    int n = snprintf(
        req, sizeof req,
        "GET %s HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nUpgrade: websocket\r\n"
        "Connection: Upgrade\r\nSec-WebSocket-Key: %s\r\nSec-WebSocket-Version: 13\r\n\r\n",
        target, port, key);
    if (write(s->fd, req, (size_t)n) != n)
        return -1;
    s->cap = WS_BUF;
    s->buf = malloc(s->cap);
    if (!s->buf)
        return -1;
    char *end = NULL;
    while (!end) {
        if (s->len + 1 >= s->cap)
            return -1;
        ssize_t r = read(s->fd, s->buf + s->len, s->cap - s->len - 1);
        if (r <= 0)
            return -1;
        s->len += (size_t)r;
        s->buf[s->len] = 0;
        end = strstr((char *)s->buf, "\r\n\r\n");
    }
    cli_ws_accept_key(key, accept);
    if (strncmp((char *)s->buf, "HTTP/1.1 101", 12) != 0 || !strstr((char *)s->buf, accept))
        return -1;
    size_t hl = (size_t)(end + 4 - (char *)s->buf);
    memmove(s->buf, s->buf + hl, s->len - hl);
    s->len -= hl;
    fcntl(s->fd, F_SETFL, fcntl(s->fd, F_GETFL) | O_NONBLOCK);
    return 0;
}

static char ws_target[256] = "/stream?units=mm";

static void *receiver_main(void *arg)
{
    receiver *r = arg;
    struct epoll_event ev[64];
    while (!atomic_load(&r->stop)) {
        int n = epoll_wait(r->ep, ev, 64, 50);
        for (int i = 0; i < n; i++) {
            sub *s = &r->subs[ev[i].data.u32];
            if (s->ws)
                ws_readable(r, s);
            else
                udp_readable(r, s);
            if (s->closed)
                epoll_ctl(r->ep, EPOLL_CTL_DEL, s->fd, NULL);
        }
        int64_t now = mono_ns();
        if (now - r->last_hb >= 1000000000) {
            r->last_hb = now;
            for (int i = r->nws; i < r->nsubs; i++)
                udp_control(&r->subs[i], r->sub_port, PROTO_INGEST_T_HEARTBEAT, NULL);
        }
    }
    return NULL;
}

static void receiver_fini(receiver *r)
{
    for (int i = 0; i < r->nsubs; i++) {
        sub *s = &r->subs[i];
        if (!s->ws && s->fd >= 0)
            udp_control(s, r->sub_port, PROTO_INGEST_T_UNSUBSCRIBE, NULL);
        if (s->fd >= 0)
            close(s->fd);
        free(s->buf);
        free(s->msg);
        free(s->seen);
        proto_reasm_free(s->reasm);
    }
    if (r->ep >= 0)
        close(r->ep);
    free(r->bin_subj);
    free(r->bin_bones);
    free(r);
}

/* Connects nws WebSocket and nudp UDP subscribers and waits until each has
 * its skeleton. */
static receiver *receiver_new(const daemon_run *d, int nws, int nudp, uint32_t total_frames)
{
    receiver *r = calloc(1, sizeof *r);
    if (!r)
        return NULL;
    r->ep = epoll_create1(0);
    r->sub_port = d->sub_port;
    r->total_frames = total_frames;
    r->win_lo = r->win_hi = UINT32_MAX;
    r->bin_subj = calloc(MAX_SUBJECTS, sizeof *r->bin_subj);
    r->bin_bones = calloc(MAX_SUBJECTS * 64, sizeof *r->bin_bones);
    if (!r->bin_subj || !r->bin_bones)
        goto fail;
    r->bin.subjects = r->bin_subj;
    r->bin.max_subjects = MAX_SUBJECTS;
    r->bin.bones = r->bin_bones;
    r->bin.max_bones = MAX_SUBJECTS * 64;
    for (int i = 0; i < nws + nudp; i++) {
        sub *s = &r->subs[i];
        s->fd = -1;
        s->ws = i < nws;
        r->nsubs++;
        s->seen = calloc(total_frames + 1, 1);
        if (!s->seen)
            goto fail;
        if (s->ws) {
            r->nws++;
            if (ws_open(s, d->http_port, ws_target) != 0) {
                fprintf(stderr, "bench_e2e: WebSocket subscriber %d: handshake failed\n", i);
                goto fail;
            }
            ws_parse(r, s, real_ns()); /* bytes that came with the 101 answer */
        } else {
            proto_reasm_config rc = {.slots = 8, .max_msg = PROTO_INGEST_MSG_MAX, .max_age = 16};
            if (proto_reasm_new(&rc, &s->reasm) != 0)
                goto fail;
            s->fd = socket(AF_INET, SOCK_DGRAM | SOCK_NONBLOCK, 0);
            int sz = 8 << 20;
            setsockopt(s->fd, SOL_SOCKET, SO_RCVBUF, &sz, sizeof sz);
            struct sockaddr_in a = loopback(0);
            if (s->fd < 0 || bind(s->fd, (struct sockaddr *)&a, sizeof a) != 0)
                goto fail;
            s->session = ((uint64_t)getpid() << 20) + 1000 + (uint64_t)i;
            if (udp_control(s, d->sub_port, PROTO_INGEST_T_SUBSCRIBE, "format=binary&units=mm") !=
                0)
                goto fail;
        }
        struct epoll_event ev = {.events = EPOLLIN, .data.u32 = (uint32_t)i};
        if (epoll_ctl(r->ep, EPOLL_CTL_ADD, s->fd, &ev) != 0)
            goto fail;
    }
    r->last_hb = mono_ns();
    if (pthread_create(&r->th, NULL, receiver_main, r) != 0)
        goto fail;
    /* every subscriber has its skeleton within 5 s */
    for (int t = 0; t < 500; t++) {
        int ok = 0;
        for (int i = 0; i < r->nsubs; i++)
            ok += __atomic_load_n(&r->subs[i].skeletons, __ATOMIC_RELAXED) > 0;
        if (ok == r->nsubs)
            return r;
        sleep_ms(10);
    }
    for (int i = 0; i < r->nsubs; i++)
        if (!r->subs[i].skeletons)
            fprintf(stderr, "bench_e2e: subscriber %d (%s) has no skeleton after 5 s (%llu bad)\n",
                    i, r->subs[i].ws ? "ws" : "udp", (unsigned long long)r->subs[i].bad);
    atomic_store(&r->stop, true);
    pthread_join(r->th, NULL);
fail:
    receiver_fini(r);
    return NULL;
}

static void receiver_stop(receiver *r)
{
    atomic_store(&r->stop, true);
    pthread_join(r->th, NULL);
}

/* Frames of [lo, hi) a subscriber never received. */
static uint64_t missing(const sub *s, uint32_t lo, uint32_t hi)
{
    uint64_t m = 0;
    for (uint32_t k = lo; k < hi; k++)
        m += !s->seen[k];
    return m;
}

/* ------------------------------------------------------------- phase 1 --- */

typedef struct latency_result {
    double p50, p99, p999, max, mean;
    double ws_p50, ws_p99, ws_max, udp_p50, udp_p99, udp_max;
    double st_recv[2], st_solve[2], st_pub[2], st_read[2]; /* p50, p99 */
    uint64_t samples;
    uint32_t window_frames;
    uint64_t missing_ws, missing_udp, worst_missing;
    int subs_missing;
    double daemon_cpu_pct, bench_cpu_pct, loadavg[3];
    long rss_start, rss_end, rss_max;
    uint64_t allocs;
    double allocs_per_frame;
    bool allocs_live;
    health_frames h0, h1;
    uint64_t late, send_errors;
    double max_late_us, wake_p50, wake_p99, wake_p999;
    double window_s;
} latency_result;

static int phase_latency(const char *dir, const solver_subject *model, alloc_counter *ac,
                         double warm_s, double steady_s, bool soak, latency_result *res)
{
    memset(res, 0, sizeof *res);
    daemon_run d;
    if (daemon_start(&d, dir, 4, ac, 0, 100) != 0) /* 100 ms: the daemon default */
        return -1;
    uint32_t warm = (uint32_t)(warm_s * RATE), win = (uint32_t)(steady_s * RATE);
    uint32_t total = warm + win + (uint32_t)(0.5 * RATE);
    receiver *r = receiver_new(&d, MAX_WS, MAX_UDP, total);
    sender snd;
    if (!r || sender_init(&snd, model, 4, d.in_port, total) != 0) {
        if (r) {
            receiver_stop(r);
            receiver_fini(r);
        }
        daemon_stop(&d);
        return -1;
    }
    uint32_t lo = warm + 1, hi = warm + 1 + win;
    r->win_lo = lo;
    r->win_hi = hi;
    snd.win_lo = lo;
    snd.win_hi = hi;
    sender_start(&snd, 20000000);

    /* window start: just before frame lo is sent */
    sleep_until_mono(frame_deadline(&snd, lo) - 150000000);
    health_frames_get(d.http_port, &res->h0);
    sleep_until_mono(frame_deadline(&snd, lo) - 2000000);
    int64_t t0 = mono_ns();
    double c0 = proc_cpu_s(d.pid), b0 = self_cpu_s();
    uint64_t a0 = allocs_now(ac);
    res->rss_start = res->rss_max = proc_rss_kb(d.pid);
    res->allocs_live = a0 > 0; /* the daemon's start-up allocated through the interposer */
    if (soak)
        printf("soak: %.0f s window, RSS after warm-up %ld kB\n", steady_s, res->rss_start);
    /* RSS samples every 10 s through the window */
    for (int64_t t = t0 + 10000000000LL; t < frame_deadline(&snd, hi) - 500000000;
         t += 10000000000LL) {
        sleep_until_mono(t);
        long kb = proc_rss_kb(d.pid);
        if (kb > res->rss_max)
            res->rss_max = kb;
        if (soak)
            printf("soak: %.0f s RSS %ld kB\n", (double)(t - t0) / 1e9, kb);
        fflush(stdout);
    }
    /* window end: just before frame hi would be sent */
    sleep_until_mono(frame_deadline(&snd, hi) - 2000000);
    int64_t t1 = mono_ns();
    uint64_t a1 = allocs_now(ac);
    double c1 = proc_cpu_s(d.pid), b1 = self_cpu_s();
    res->rss_end = proc_rss_kb(d.pid);
    if (res->rss_end > res->rss_max)
        res->rss_max = res->rss_end;
    pthread_join(snd.th, NULL);
    sleep_ms(300); /* the last frames drain */
    health_frames_get(d.http_port, &res->h1);
    receiver_stop(r);

    double wall = (double)(t1 - t0) / 1e9;
    res->window_s = wall;
    res->daemon_cpu_pct = 100.0 * (c1 - c0) / wall;
    res->bench_cpu_pct = 100.0 * (b1 - b0) / wall;
    getloadavg(res->loadavg, 3);
    res->window_frames = win;
    res->allocs = a1 - a0;
    res->allocs_per_frame = (double)res->allocs / (double)win;
    res->samples = r->all.n;
    res->p50 = hist_q(&r->all, 0.5);
    res->p99 = hist_q(&r->all, 0.99);
    res->p999 = hist_q(&r->all, 0.999);
    res->max = (double)r->all.max_ns / 1000.0;
    res->mean = r->all.n ? r->all.sum_us / (double)r->all.n : NAN;
    res->ws_p50 = hist_q(&r->ws, 0.5), res->ws_p99 = hist_q(&r->ws, 0.99);
    res->ws_max = (double)r->ws.max_ns / 1000.0;
    res->udp_p50 = hist_q(&r->udp, 0.5), res->udp_p99 = hist_q(&r->udp, 0.99);
    res->udp_max = (double)r->udp.max_ns / 1000.0;
    res->st_recv[0] = hist_q(&r->st_recv, 0.5), res->st_recv[1] = hist_q(&r->st_recv, 0.99);
    res->st_solve[0] = hist_q(&r->st_solve, 0.5), res->st_solve[1] = hist_q(&r->st_solve, 0.99);
    res->st_pub[0] = hist_q(&r->st_pub, 0.5), res->st_pub[1] = hist_q(&r->st_pub, 0.99);
    res->st_read[0] = hist_q(&r->st_read, 0.5), res->st_read[1] = hist_q(&r->st_read, 0.99);
    for (int i = 0; i < r->nsubs; i++) {
        uint64_t m = missing(&r->subs[i], lo, hi);
        if (r->subs[i].ws)
            res->missing_ws += m;
        else
            res->missing_udp += m;
        if (m > res->worst_missing)
            res->worst_missing = m;
        res->subs_missing += m > 0;
        if (r->subs[i].bad || r->subs[i].dups || r->subs[i].closed)
            fprintf(stderr, "bench_e2e: subscriber %d (%s): %llu bad, %llu duplicate%s\n", i,
                    r->subs[i].ws ? "ws" : "udp", (unsigned long long)r->subs[i].bad,
                    (unsigned long long)r->subs[i].dups, r->subs[i].closed ? ", closed" : "");
    }
    res->late = snd.late;
    res->send_errors = snd.send_errors;
    res->max_late_us = (double)snd.wake.max_ns / 1000.0;
    res->wake_p50 = hist_q(&snd.wake, 0.5);
    res->wake_p99 = hist_q(&snd.wake, 0.99);
    res->wake_p999 = hist_q(&snd.wake, 0.999);
    receiver_fini(r);
    sender_fini(&snd);
    int rc = daemon_stop(&d);
    if (rc != 0)
        fprintf(stderr, "bench_e2e: bonecapd exited with %d (log: %s)\n", rc, d.errlog);
    return res->samples ? 0 : -1;
}

/* ------------------------------------------------------------- phase 2 --- */

/* frame_timeout_ms of the capacity steps (see main) */
static double cap_timeout_ms = 500;

typedef struct cap_step {
    int nsubjects;
    bool ran, pass;
    long long dropped, incomplete;
    uint64_t missing, window;
    double cpu_pct, p50, p99, max, solve_p99;
    double daemon_p99;
} cap_step;

static int phase_capacity_step(const char *dir, const solver_subject *model, cap_step *st)
{
    daemon_run d;
    if (daemon_start(&d, dir, st->nsubjects, NULL, 100 + st->nsubjects, cap_timeout_ms) != 0)
        return -1;
    const double warm_s = 2, win_s = 5;
    uint32_t warm = (uint32_t)(warm_s * RATE), win = (uint32_t)(win_s * RATE);
    uint32_t total = warm + win + (uint32_t)(0.5 * RATE);
    receiver *r = receiver_new(&d, 1, 0, total);
    sender snd;
    if (!r || sender_init(&snd, model, st->nsubjects, d.in_port, total) != 0) {
        if (r) {
            receiver_stop(r);
            receiver_fini(r);
        }
        daemon_stop(&d);
        return -1;
    }
    uint32_t lo = warm + 1, hi = warm + 1 + win;
    r->win_lo = lo;
    r->win_hi = hi;
    snd.win_lo = lo;
    snd.win_hi = hi;
    sender_start(&snd, 20000000);
    health_frames h0, h1;
    sleep_until_mono(frame_deadline(&snd, lo) - 150000000);
    int hr = health_frames_get(d.http_port, &h0);
    sleep_until_mono(frame_deadline(&snd, lo) - 2000000);
    int64_t t0 = mono_ns();
    double c0 = proc_cpu_s(d.pid);
    sleep_until_mono(frame_deadline(&snd, hi) - 2000000);
    double c1 = proc_cpu_s(d.pid);
    int64_t t1 = mono_ns();
    pthread_join(snd.th, NULL);
    sleep_ms(300);
    hr |= health_frames_get(d.http_port, &h1);
    receiver_stop(r);
    st->ran = hr == 0;
    st->dropped = h1.dropped - h0.dropped;
    st->incomplete = h1.incomplete - h0.incomplete;
    st->missing = missing(&r->subs[0], lo, hi);
    st->window = win;
    st->cpu_pct = 100.0 * (c1 - c0) / ((double)(t1 - t0) / 1e9);
    st->p50 = hist_q(&r->all, 0.5);
    st->p99 = hist_q(&r->all, 0.99);
    st->max = (double)r->all.max_ns / 1000.0;
    st->solve_p99 = hist_q(&r->st_solve, 0.99);
    st->daemon_p99 = h1.p99_us;
    st->pass = st->ran && st->dropped == 0 && st->incomplete == 0 && st->missing == 0 &&
               snd.send_errors == 0;
    receiver_fini(r);
    sender_fini(&snd);
    int rc = daemon_stop(&d);
    if (rc != 0)
        fprintf(stderr, "bench_e2e: bonecapd (%d subjects) exited with %d (log: %s)\n",
                st->nsubjects, rc, d.errlog);
    return 0;
}

/* ---------------------------------------------------------------- main --- */

static solver_subject *load_model(const char *path)
{
    FILE *f = fopen(path, "rb");
    if (!f)
        return NULL;
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    char *buf = n > 0 ? malloc((size_t)n) : NULL;
    solver_subject *s = NULL;
    if (buf && fread(buf, 1, (size_t)n, f) == (size_t)n)
        solver_subject_parse(buf, (size_t)n, path, &s, NULL);
    free(buf);
    fclose(f);
    return s;
}

int main(void)
{
    signal(SIGPIPE, SIG_IGN);
    setvbuf(stdout, NULL, _IOLBF, 0);
    if (access(DAEMON, X_OK) != 0) {
        fprintf(stderr, "bench_e2e: %s must be built first (make all)\n", DAEMON);
        return 1;
    }
    const char *model_path = getenv("BONECAP_MODEL");
    if (!model_path || !*model_path)
        model_path = DEFAULT_MODEL;
    double soak_s = env_num("BONECAP_SOAK_S", 0);
    bool soak = soak_s > 0;
    double steady_s = soak ? soak_s : env_num("BONECAP_E2E_STEADY_S", 30);
    double warm_s = 5;
    double soak_max_kb = env_num("BONECAP_SOAK_MAX_KB", 512);
    cap_timeout_ms = env_num("BONECAP_E2E_CAP_TIMEOUT_MS", 500);
    const char *wq = getenv("BONECAP_E2E_WS_QUERY");
    if (wq)
        snprintf(ws_target, sizeof ws_target, "/stream?%s", wq);

    /* BONECAP_E2E_MODE: the subjects' solver mode ("local" or "global";
     * default the model's own); the BENCH names of a global run end in
     * "_global". */
    const char *mode = getenv("BONECAP_E2E_MODE");
    if (mode && !*mode)
        mode = NULL;
    if (mode && strcmp(mode, "local") != 0 && strcmp(mode, "global") != 0) {
        fprintf(stderr, "bench_e2e: BONECAP_E2E_MODE must be local or global, not %s\n", mode);
        return 1;
    }
    solver_subject *model = load_model(model_path);
    if (!model) {
        fprintf(stderr, "bench_e2e: cannot load subject %s\n", model_path);
        return 1;
    }
    if (mode)
        snprintf(model->mode, sizeof model->mode, "%s", mode);
    const char *sfx = strcmp(model->mode, "global") == 0 ? "_global" : "";
    char dir[] = "/tmp/bonecap-bench-e2e-XXXXXX";
    if (!mkdtemp(dir) || write_subjects(dir, model_path, MAX_SUBJECTS, mode) != 0) {
        fprintf(stderr, "bench_e2e: cannot write subjects into a temporary directory\n");
        return 1;
    }
    alloc_counter ac;
    if (alloc_counter_init(&ac, dir) != 0) {
        fprintf(stderr,
                "bench_e2e: cannot build the allocation counter; allocations not counted\n");
        ac.ctr = NULL;
    }
    long ncpu = sysconf(_SC_NPROCESSORS_ONLN);
    double la[3] = {0};
    getloadavg(la, 3);
    printf("bonecapd end-to-end benchmark: %ld CPUs, load average %.2f before start\n", ncpu,
           la[0]);
    printf("phase 1: 4 subjects (%s, %zu markers, %zu bones, mode %s), 250 Hz, %d WebSocket "
           "(%s) + %d UDP (format=binary&units=mm) subscribers, %.0f s warm-up, %.0f s window\n",
           model->name, model->nmarkers, model->nbones, model->mode, MAX_WS, ws_target, MAX_UDP,
           warm_s, steady_s);

    latency_result lr;
    if (phase_latency(dir, model, ac.ctr ? &ac : NULL, warm_s, steady_s, soak, &lr) != 0) {
        fprintf(stderr, "bench_e2e: latency phase failed (logs in %s)\n", dir);
        return 1;
    }
    long rss_growth = lr.rss_end - lr.rss_start;

    printf("\n| latency (send -> read), us | p50 | p99 | p99.9 | max | mean | frames |\n");
    printf("| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    printf("| all 40 subscribers | %.1f | %.1f | %.1f | %.0f | %.1f | %llu |\n", lr.p50, lr.p99,
           lr.p999, lr.max, lr.mean, (unsigned long long)lr.samples);
    printf("| 32 WebSocket | %.1f | %.1f | | %.0f | | |\n", lr.ws_p50, lr.ws_p99, lr.ws_max);
    printf("| 8 UDP (binary) | %.1f | %.1f | | %.0f | | |\n", lr.udp_p50, lr.udp_p99, lr.udp_max);
    printf("\n| stage (WebSocket frames, live fields), us | p50 | p99 |\n| --- | ---: | ---: |\n");
    printf("| capture_ns -> recv_ns (bench encode + sendto, loopback, daemon wake-up) | %.1f | "
           "%.1f |\n",
           lr.st_recv[0], lr.st_recv[1]);
    printf("| recv_ns -> solved_ns (rings, worker solve of 4 subjects) | %.1f | %.1f |\n",
           lr.st_solve[0], lr.st_solve[1]);
    printf("| solved_ns -> publish_ns (result back to the loop) | %.1f | %.1f |\n", lr.st_pub[0],
           lr.st_pub[1]);
    printf("| publish_ns -> read (encode, fan-out to 40, loopback, bench read) | %.1f | %.1f |\n",
           lr.st_read[0], lr.st_read[1]);
    printf("| daemon's own receive -> publish histogram (/health, whole run) | %.1f | %.1f |\n",
           lr.h1.p50_us, lr.h1.p99_us);
    printf("\n| window | value |\n| --- | ---: |\n");
    printf("| frames sent in window | %u (%.1f s) |\n", lr.window_frames, lr.window_s);
    printf("| frames missing, WebSocket (sum over 32) | %llu |\n",
           (unsigned long long)lr.missing_ws);
    printf("| frames missing, UDP (sum over 8) | %llu |\n", (unsigned long long)lr.missing_udp);
    printf("| subscribers missing any / worst one | %d / %llu |\n", lr.subs_missing,
           (unsigned long long)lr.worst_missing);
    printf("| daemon dropped / incomplete / subscriber drops (whole run) | %lld / %lld / %lld |\n",
           lr.h1.dropped, lr.h1.incomplete, lr.h1.sub_dropped);
    printf("| daemon CPU, %% of one core | %.1f |\n", lr.daemon_cpu_pct);
    printf("| bench process CPU (sender + 40 subscribers), %% of one core | %.1f |\n",
           lr.bench_cpu_pct);
    printf("| load average at the end of the window (1 min) | %.2f |\n", lr.loadavg[0]);
    printf(
        "| sender in window: late ticks / worst lateness us / send errors | %llu / %.0f / %llu |\n",
        (unsigned long long)lr.late, lr.max_late_us, (unsigned long long)lr.send_errors);
    printf(
        "| sender wake-up lateness (clock_nanosleep TIMER_ABSTIME) p50 / p99 / p99.9 / max, us | "
        "%.1f / %.1f / %.1f / %.0f |\n",
        lr.wake_p50, lr.wake_p99, lr.wake_p999, lr.max_late_us);
    printf("| daemon VmRSS after warm-up / end / max, kB | %ld / %ld / %ld |\n", lr.rss_start,
           lr.rss_end, lr.rss_max);
    if (ac.ctr)
        printf("| daemon heap allocations in window (%s) | %llu = %.4f per frame |\n",
               lr.allocs_live ? "interposer live" : "INTERPOSER NOT SEEN",
               (unsigned long long)lr.allocs, lr.allocs_per_frame);

    cap_step steps[8];
    int nsteps = 0, capacity = 0;
    bool prefix_ok = true;
    if (!soak && env_num("BONECAP_E2E_CAPACITY", 1) != 0) {
        printf("\nphase 2: capacity at 250 Hz, 1 WebSocket subscriber, daemon restarted per step, "
               "2 s warm-up + 5 s window, pipeline.frame_timeout_ms %g\n",
               cap_timeout_ms);
        int fails = 0;
        for (int n = 4; n <= MAX_SUBJECTS && fails < 2; n += 4) {
            cap_step *st = &steps[nsteps++];
            memset(st, 0, sizeof *st);
            st->nsubjects = n;
            if (phase_capacity_step(dir, model, st) != 0) {
                fprintf(stderr, "bench_e2e: capacity step %d failed to run\n", n);
                st->ran = false;
            }
            fails = st->pass ? 0 : fails + 1;
            if (st->pass && prefix_ok)
                capacity = n;
            else
                prefix_ok = false;
        }
        printf("\n| subjects | dropped | incomplete | missing at subscriber | daemon CPU %% | "
               "p50 us | p99 us | max us | recv->solved p99 us | result |\n");
        printf("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n");
        for (int i = 0; i < nsteps; i++) {
            cap_step *st = &steps[i];
            printf("| %d | %lld | %lld | %llu of %llu | %.1f | %.1f | %.1f | %.0f | %.1f | %s |\n",
                   st->nsubjects, st->dropped, st->incomplete, (unsigned long long)st->missing,
                   (unsigned long long)st->window, st->cpu_pct, st->p50, st->p99, st->max,
                   st->solve_p99,
                   !st->ran   ? "did not run"
                   : st->pass ? "pass"
                              : "FAIL");
        }
    }

    printf("\n");
    printf("BENCH e2e_us_p50%s %.1f us\n", sfx, lr.p50);
    printf("BENCH e2e_us_p99%s %.1f us\n", sfx, lr.p99);
    printf("BENCH e2e_us_max%s %.0f us\n", sfx, lr.max);
    printf("BENCH e2e_ws_us_p99%s %.1f us\n", sfx, lr.ws_p99);
    printf("BENCH e2e_udp_us_p99%s %.1f us\n", sfx, lr.udp_p99);
    printf("BENCH e2e_frames_missing%s %llu frames\n", sfx,
           (unsigned long long)(lr.missing_ws + lr.missing_udp));
    printf("BENCH daemon_cpu_pct%s %.1f %%\n", sfx, lr.daemon_cpu_pct);
    if (nsteps)
        printf("BENCH capacity_subjects_250hz%s %d subjects\n", sfx, capacity);
    printf("BENCH rss_growth_kb%s %ld kB\n", sfx, rss_growth);
    if (ac.ctr && lr.allocs_live)
        printf("BENCH allocs_per_frame%s %.4f allocs\n", sfx, lr.allocs_per_frame);
    else
        printf("BENCH allocs_per_frame%s nan allocs\n", sfx);
    printf("\ngoals: p99 <= 250 us: %s; >= 20 subjects at 250 Hz: %s; RSS flat: %s; "
           "0 allocs per frame: %s\n",
           lr.p99 <= 250 ? "met" : "missed",
           !nsteps          ? "not measured"
           : capacity >= 20 ? "met"
                            : "missed",
           rss_growth <= 0 ? "met" : "grew", lr.allocs == 0 ? "met" : "missed");
    solver_subject_free(model);
    char cmd[256];
    snprintf(cmd, sizeof cmd, "rm -rf %s", dir);
    if (system(cmd) != 0)
        fprintf(stderr, "bench_e2e: could not remove %s\n", dir);
    if (soak && rss_growth > soak_max_kb) {
        fprintf(stderr, "bench_e2e: soak: RSS grew by %ld kB (> %.0f)\n", rss_growth, soak_max_kb);
        return 1;
    }
    return 0;
}
