/* log.h - one line per event, with a level, to stderr:
 *     2026-12-12T17:16:18.123Z info  ingest: listening on 127.0.0.1:51001
 * Any thread may log; each line is written with one write(2) so lines from
 * different threads never interleave. Not for the per-frame path except
 * rate-limited warnings (srv_log_every). The level is process-wide: set it
 * once at start and on SIGHUP from the loop thread (an atomic). */
#ifndef BONECAP_SERVER_LOG_H
#define BONECAP_SERVER_LOG_H

#include <stdint.h>

#include "server/config.h"

void srv_log_set_level(srv_log_level l);
srv_log_level srv_log_get_level(void);

/* Writes one line if l >= the level. mod names the module ("ingest",
 * "pipeline", "http"...). The text is truncated at 1 KiB. */
void srv_log(srv_log_level l, const char *mod, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));

#define srv_log_debug(...) srv_log(SRV_LOG_DEBUG, __VA_ARGS__)
#define srv_log_info(...) srv_log(SRV_LOG_INFO, __VA_ARGS__)
#define srv_log_warn(...) srv_log(SRV_LOG_WARN, __VA_ARGS__)
#define srv_log_error(...) srv_log(SRV_LOG_ERROR, __VA_ARGS__)

/* Rate limiter for warnings on the frame path: returns true at most once
 * per interval_ns for *last (the caller's, one thread), updating it. */
int srv_log_every(uint64_t *last, uint64_t interval_ns);

/* CLOCK_REALTIME and CLOCK_MONOTONIC in ns. Any thread. */
uint64_t srv_now_ns(void);
uint64_t srv_mono_ns(void);

#endif
