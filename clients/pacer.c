/* pacer.c - absolute deadlines on CLOCK_MONOTONIC and a jitter histogram. */
#include <errno.h>
#include <math.h>
#include <string.h>
#include <sys/prctl.h>
#include <time.h>

#include "clients/pacer.h"

int64_t cli_mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

int64_t cli_real_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

int cli_pacer_init(cli_pacer *p, double hz, int64_t lead_ns)
{
    if (!isfinite(hz) || hz <= 0 || hz > 1e6)
        return -1;
    memset(p, 0, sizeof *p);
    p->period_ns = 1e9 / hz;
    /* The default 50 us timer slack would be added to every wake-up. */
    prctl(PR_SET_TIMERSLACK, 1UL, 0UL, 0UL, 0UL);
    p->start_ns = cli_mono_ns() + (lead_ns > 0 ? lead_ns : 0);
    return 0;
}

int64_t cli_pacer_deadline(const cli_pacer *p, uint64_t k)
{
    /* From k every time: a long replay at 250 Hz stays within a nanosecond
     * of start + k / hz instead of drifting by the period's rounding. */
    return p->start_ns + (int64_t)llround((double)k * p->period_ns);
}

int64_t cli_pacer_wait(cli_pacer *p, bool *interrupted)
{
    int64_t d = cli_pacer_deadline(p, p->tick);
    *interrupted = false;
    if (cli_mono_ns() >= d) {
        p->late++;
    } else {
        struct timespec ts = {(time_t)(d / 1000000000), (long)(d % 1000000000)};
        int rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        if (rc == EINTR) {
            *interrupted = true;
            return d;
        }
    }
    p->tick++;
    return d;
}

static size_t bin_of(int64_t us)
{
    if (us < CLI_PACER_FINE_US)
        return (size_t)us;
    int64_t c = (us - CLI_PACER_FINE_US) / 64;
    if (c >= CLI_PACER_COARSE_BINS)
        c = CLI_PACER_COARSE_BINS - 1;
    return CLI_PACER_FINE_US + (size_t)c;
}

static double bin_low_us(size_t b)
{
    if (b < CLI_PACER_FINE_US)
        return (double)b;
    return CLI_PACER_FINE_US + 64.0 * (double)(b - CLI_PACER_FINE_US);
}

void cli_pacer_record(cli_pacer *p, int64_t deadline_ns, int64_t sent_ns)
{
    int64_t j = sent_ns - deadline_ns;
    if (j < 0) /* a sleep never returns early, but the clock read may round */
        j = 0;
    p->n++;
    p->sum_us += (double)j / 1e3;
    if (j > p->max_ns)
        p->max_ns = j;
    p->hist[bin_of(j / 1000)]++;
}

static double percentile(const cli_pacer *p, double q)
{
    if (p->n == 0)
        return 0;
    uint64_t want = (uint64_t)ceil(q * (double)p->n);
    if (want == 0)
        want = 1;
    uint64_t acc = 0;
    for (size_t b = 0; b < CLI_PACER_BINS; b++) {
        acc += p->hist[b];
        if (acc >= want)
            return bin_low_us(b);
    }
    return bin_low_us(CLI_PACER_BINS - 1);
}

void cli_pacer_stats_get(const cli_pacer *p, cli_pacer_stats *s)
{
    s->n = p->n;
    s->late = p->late;
    s->mean_us = p->n ? p->sum_us / (double)p->n : 0;
    s->p50_us = percentile(p, 0.50);
    s->p99_us = percentile(p, 0.99);
    s->max_us = (double)p->max_ns / 1e3;
}
