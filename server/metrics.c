/* metrics.c - see metrics.h. */
#include "server/metrics.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "server/config.h"

/* ---- srv_text ---- */

void srv_text_init(srv_text *t) { memset(t, 0, sizeof *t); }

void srv_text_fini(srv_text *t)
{
    if (!t)
        return;
    free(t->buf);
    memset(t, 0, sizeof *t);
}

static int text_reserve(srv_text *t, size_t extra)
{
    if (t->err)
        return t->err;
    if (t->len + extra + 1 <= t->cap)
        return 0;
    size_t cap = t->cap ? t->cap : 256;
    while (cap < t->len + extra + 1)
        cap *= 2;
    char *b = realloc(t->buf, cap);
    if (!b) {
        t->err = SRV_ENOMEM;
        return t->err;
    }
    t->buf = b;
    t->cap = cap;
    return 0;
}

int srv_text_append(srv_text *t, const char *s, size_t len)
{
    if (text_reserve(t, len))
        return t->err;
    memcpy(t->buf + t->len, s, len);
    t->len += len;
    t->buf[t->len] = 0;
    return 0;
}

int srv_text_vprintf(srv_text *t, const char *fmt, va_list ap)
{
    va_list ap2;
    va_copy(ap2, ap);
    int n = vsnprintf(NULL, 0, fmt, ap2);
    va_end(ap2);
    if (n < 0)
        return SRV_EINVAL;
    if (text_reserve(t, (size_t)n))
        return t->err;
    vsnprintf(t->buf + t->len, (size_t)n + 1, fmt, ap);
    t->len += (size_t)n;
    return 0;
}

int srv_text_printf(srv_text *t, const char *fmt, ...)
{
    va_list ap;
    va_start(ap, fmt);
    int rc = srv_text_vprintf(t, fmt, ap);
    va_end(ap);
    return rc;
}

/* ---- histograms ---- */

/* From 10 us to 100 ms: the added latency goal is 250 us, so the buckets
 * are dense below a millisecond. */
const double srv_hist_bounds_us[SRV_HIST_NBUCKETS] = {
    10, 25, 50, 75, 100, 150, 200, 250, 350, 500, 750, 1000, 2500, 5000, 10000, 100000,
};

static inline void bump(_Atomic uint64_t *v, uint64_t n)
{
    atomic_store_explicit(v, atomic_load_explicit(v, memory_order_relaxed) + n,
                          memory_order_relaxed);
}

void srv_hist_observe(srv_hist *h, int64_t ns)
{
    if (ns < 0)
        ns = 0;
    double us = (double)ns / 1e3;
    size_t i = 0;
    while (i < SRV_HIST_NBUCKETS && us > srv_hist_bounds_us[i])
        i++;
    bump(&h->bucket[i], 1);
    bump(&h->sum_ns, (uint64_t)ns);
    bump(&h->count, 1);
}

static uint64_t ld(const _Atomic uint64_t *v)
{
    return atomic_load_explicit((_Atomic uint64_t *)v, memory_order_relaxed);
}

void srv_hist_write(const srv_hist *h, const char *name, const char *help, srv_text *out)
{
    srv_text_printf(out, "# HELP %s %s\n# TYPE %s histogram\n", name, help, name);
    uint64_t cum = 0;
    for (size_t i = 0; i < SRV_HIST_NBUCKETS; i++) {
        cum += ld(&h->bucket[i]);
        srv_text_printf(out, "%s_bucket{le=\"%g\"} %llu\n", name, srv_hist_bounds_us[i] / 1e6,
                        (unsigned long long)cum);
    }
    cum += ld(&h->bucket[SRV_HIST_NBUCKETS]);
    srv_text_printf(out, "%s_bucket{le=\"+Inf\"} %llu\n", name, (unsigned long long)cum);
    srv_text_printf(out, "%s_sum %.9f\n%s_count %llu\n", name, (double)ld(&h->sum_ns) / 1e9, name,
                    (unsigned long long)cum);
}

void srv_counter_write(const srv_counter *c, const char *name, const char *help, srv_text *out)
{
    srv_text_printf(out, "# HELP %s %s\n# TYPE %s counter\n%s %llu\n", name, help, name, name,
                    (unsigned long long)srv_counter_get(c));
}

double srv_hist_quantile_us(const srv_hist *h, double q)
{
    uint64_t n = 0, b[SRV_HIST_NBUCKETS + 1];
    for (size_t i = 0; i <= SRV_HIST_NBUCKETS; i++)
        n += b[i] = ld(&h->bucket[i]);
    if (n == 0)
        return 0;
    double want = q * (double)n;
    uint64_t cum = 0;
    for (size_t i = 0; i < SRV_HIST_NBUCKETS; i++) {
        cum += b[i];
        if ((double)cum >= want)
            return srv_hist_bounds_us[i];
    }
    return srv_hist_bounds_us[SRV_HIST_NBUCKETS - 1];
}
