/* pacer.h - absolute-deadline pacing for `bonecap replay`, and the
 * statistics of how close to its deadlines it sent.
 *
 * Tick k is due at start + k * period, computed from k each time (never by
 * adding periods), so rounding and late wake-ups never accumulate into
 * drift. A tick whose deadline has already passed is not skipped: the
 * caller sends it at once and it is counted as late. One thread per pacer. */
#ifndef BONECAP_CLIENTS_PACER_H
#define BONECAP_CLIENTS_PACER_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

/* Jitter histogram: 1 us bins below CLI_PACER_FINE_US, then 64 us bins up to
 * CLI_PACER_FINE_US + 64 * CLI_PACER_COARSE_BINS; slower sends land in the
 * last bin (the exact maximum is kept separately). */
#define CLI_PACER_FINE_US 4096
#define CLI_PACER_COARSE_BINS 1536
#define CLI_PACER_BINS (CLI_PACER_FINE_US + CLI_PACER_COARSE_BINS)

/* Caller storage (about 23 KB: keep it off small stacks). Fields are
 * read-only to callers. */
typedef struct cli_pacer {
    int64_t start_ns; /* CLOCK_MONOTONIC of tick 0 */
    double period_ns;
    uint64_t tick; /* next tick to wait for */
    uint64_t late; /* ticks whose deadline had passed before waiting */
    uint64_t n;    /* recorded sends */
    double sum_us;
    int64_t max_ns;
    uint32_t hist[CLI_PACER_BINS];
} cli_pacer;

typedef struct cli_pacer_stats {
    uint64_t n, late;
    double mean_us, p50_us, p99_us, max_us;
} cli_pacer_stats;

/* CLOCK_MONOTONIC / CLOCK_REALTIME now, in nanoseconds. */
int64_t cli_mono_ns(void);
int64_t cli_real_ns(void);

/* Starts a pacer at hz ticks per second (finite, > 0) with tick 0 due
 * lead_ns from now. Returns 0 or -1 for a bad rate. */
int cli_pacer_init(cli_pacer *p, double hz, int64_t lead_ns);

/* Deadline of tick k, CLOCK_MONOTONIC ns. */
int64_t cli_pacer_deadline(const cli_pacer *p, uint64_t k);

/* Sleeps until the next tick's deadline (clock_nanosleep TIMER_ABSTIME on
 * CLOCK_MONOTONIC), advances the tick and returns its deadline. Returns at
 * once when the deadline has passed (counted in p->late), and early when a
 * signal interrupts the sleep: *interrupted is then true and the tick is
 * not consumed. */
int64_t cli_pacer_wait(cli_pacer *p, bool *interrupted);

/* Records one send at sent_ns for a tick due at deadline_ns. */
void cli_pacer_record(cli_pacer *p, int64_t deadline_ns, int64_t sent_ns);

/* Summary of what was recorded (percentiles at the histogram's bin
 * resolution, rounded down to the bin's lower edge). */
void cli_pacer_stats_get(const cli_pacer *p, cli_pacer_stats *s);

#endif
