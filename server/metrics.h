/* metrics.h - counters, fixed-bucket latency histograms and the text buffer
 * the Prometheus exposition is written into.
 *
 * DESIGN. Every counter and histogram has a single writer thread (the loop
 * thread, or the one worker that owns it), so updates are relaxed atomic
 * stores of the writer's own value: no locks, no read-modify-write cycles
 * contended across cores. Readers (the loop thread serving GET /metrics)
 * load with relaxed order; a scrape may see a histogram mid-update by one
 * observation, which Prometheus tolerates. Buckets are fixed at compile
 * time so an observation is a short search and two stores, with no
 * allocation.
 */
#ifndef BONECAP_SERVER_METRICS_H
#define BONECAP_SERVER_METRICS_H

#include <stdarg.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>

/* ---- srv_text: a growable NUL-terminated text buffer (not for the frame path) ---- */

typedef struct srv_text {
    char *buf;  /* NUL-terminated when len > 0 or after any append; owned */
    size_t len; /* bytes used, excluding the NUL */
    size_t cap; /* bytes allocated */
    int err;    /* SRV_ENOMEM once an append failed; later appends do nothing */
} srv_text;

/* Caller storage. _init allocates nothing; _fini frees buf (accepts a
 * zeroed or half-used srv_text). */
void srv_text_init(srv_text *t);
void srv_text_fini(srv_text *t);
/* Appends formatted text. Returns 0, or SRV_ENOMEM (also left in t->err). */
int srv_text_printf(srv_text *t, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
int srv_text_vprintf(srv_text *t, const char *fmt, va_list ap);
/* Appends len raw bytes. */
int srv_text_append(srv_text *t, const char *s, size_t len);

/* ---- counters ---- */

/* A monotonically increasing count with one writer thread. */
typedef struct srv_counter {
    _Atomic uint64_t v;
} srv_counter;

/* Writer thread only. */
static inline void srv_counter_add(srv_counter *c, uint64_t n)
{
    atomic_store_explicit(&c->v, atomic_load_explicit(&c->v, memory_order_relaxed) + n,
                          memory_order_relaxed);
}
/* Any thread. */
static inline uint64_t srv_counter_get(const srv_counter *c)
{
    return atomic_load_explicit(&((srv_counter *)c)->v, memory_order_relaxed);
}

/* ---- latency histograms ---- */

/* Upper bounds of the buckets in microseconds (Prometheus "le"); the last
 * bucket (+Inf) is implicit. */
#define SRV_HIST_NBUCKETS 16
extern const double srv_hist_bounds_us[SRV_HIST_NBUCKETS];

/* Cumulative counts are computed when written out; each bucket here counts
 * observations falling into it alone. One writer thread. */
typedef struct srv_hist {
    _Atomic uint64_t bucket[SRV_HIST_NBUCKETS + 1];
    _Atomic uint64_t count;
    _Atomic uint64_t sum_ns;
} srv_hist;

/* Records one duration in nanoseconds (negative durations, from a clock
 * step, count as 0). Writer thread only. */
void srv_hist_observe(srv_hist *h, int64_t ns);

/* Appends the Prometheus lines (# HELP, # TYPE histogram, cumulative
 * _bucket{le=...}, _sum, _count) of a histogram named name, in seconds
 * (the name carries the unit, e.g. "bonecap_receive_to_publish_seconds").
 * Any thread. */
void srv_hist_write(const srv_hist *h, const char *name, const char *help, srv_text *out);

/* Appends "# HELP", "# TYPE name counter" and the value. Any thread. */
void srv_counter_write(const srv_counter *c, const char *name, const char *help, srv_text *out);

/* Approximate quantile q in [0, 1] of the histogram, microseconds (the upper
 * bound of the bucket holding it; +Inf bucket reports the last bound). 0
 * when empty. For logs and benchmarks. */
double srv_hist_quantile_us(const srv_hist *h, double q);

#endif
