/* log.c - see log.h. */
#include "server/log.h"

#include <stdarg.h>
#include <stdatomic.h>
#include <stdio.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

static _Atomic int log_level = SRV_LOG_INFO;

void srv_log_set_level(srv_log_level l) { atomic_store(&log_level, (int)l); }

srv_log_level srv_log_get_level(void) { return (srv_log_level)atomic_load(&log_level); }

uint64_t srv_now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

uint64_t srv_mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

int srv_log_every(uint64_t *last, uint64_t interval_ns)
{
    uint64_t now = srv_mono_ns();
    if (*last && now - *last < interval_ns)
        return 0;
    *last = now;
    return 1;
}

void srv_log(srv_log_level l, const char *mod, const char *fmt, ...)
{
    if ((int)l < atomic_load_explicit(&log_level, memory_order_relaxed))
        return;
    char line[1200];
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    struct tm tm;
    gmtime_r(&ts.tv_sec, &tm);
    int n = snprintf(line, sizeof line,
                     "%04d-%02d-%02dT%02d:%02d:%02d.%03ldZ %-5s %s: ", tm.tm_year + 1900,
                     tm.tm_mon + 1, tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec,
                     ts.tv_nsec / 1000000, srv_log_level_name(l), mod ? mod : "-");
    if (n < 0)
        return;
    va_list ap;
    va_start(ap, fmt);
    size_t room = sizeof line - (size_t)n - 1;
    int m = vsnprintf(line + n, room > 1024 ? 1025 : room, fmt, ap);
    va_end(ap);
    if (m < 0)
        m = 0;
    size_t len = (size_t)n + ((size_t)m < room && m <= 1024 ? (size_t)m : strlen(line + n));
    line[len++] = '\n';
    ssize_t w = write(2, line, len);
    (void)w;
}
