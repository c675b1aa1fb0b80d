/* config.c - see config.h. */
#include "server/config.h"

#include <stdio.h>
#include <string.h>

const char *srv_strerror(int code)
{
    switch (code) {
    case SRV_OK: return "success";
    case SRV_EINVAL: return "invalid argument";
    case SRV_ENOMEM: return "out of memory";
    case SRV_EIO: return "cannot read file";
    case SRV_EPARSE: return "invalid JSON";
    case SRV_ECONFIG: return "invalid configuration";
    case SRV_ESUBJECT: return "subject failed to load";
    case SRV_EUV: return "libuv call failed";
    default: return "unknown error";
    }
}

const char *srv_log_level_name(srv_log_level l)
{
    switch (l) {
    case SRV_LOG_DEBUG: return "debug";
    case SRV_LOG_INFO: return "info";
    case SRV_LOG_WARN: return "warn";
    case SRV_LOG_ERROR: return "error";
    }
    return "?";
}

static void endpoint(srv_endpoint *e, const char *host, uint16_t port)
{
    snprintf(e->host, sizeof e->host, "%s", host);
    e->port = port;
}

void srv_config_init(srv_config *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    endpoint(&cfg->ingest, "127.0.0.1", 51001);
    cfg->ingest_buffers = 2;
    cfg->ingest_batch = 16;
    endpoint(&cfg->http, "127.0.0.1", 8080);
    snprintf(cfg->stream_path, sizeof cfg->stream_path, "/stream");
    cfg->max_clients = 64;
    endpoint(&cfg->udp_subscribe, "127.0.0.1", 51002);
    cfg->lease_s = 10;
    cfg->queue_depth = 64;
    cfg->workers = 0;
    cfg->ring_frames = 64;
    cfg->slots = 64;
    cfg->frame_timeout_ms = 100;
    cfg->demo_rate = 120;
    snprintf(cfg->demo_motion, sizeof cfg->demo_motion, "walk");
    cfg->demo_noise_mm = 0.5;
    cfg->demo_occlude = 0.02;
    cfg->filter_min_cutoff_hz = 1.0;
    cfg->filter_beta = 0.007;
    cfg->filter_d_cutoff_hz = 1.0;
    cfg->filter_rot_min_cutoff_hz = 1.0;
    cfg->filter_rot_beta = 0.02;
    cfg->filter_max_dt_s = 0.25;
    cfg->log_level = SRV_LOG_INFO;
    cfg->nsubjects = 1;
    snprintf(cfg->subjects[0], sizeof cfg->subjects[0], "configs/models/pig_fullbody.json");
}

/* ---- loading ---- */

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdlib.h>

#include <jansson.h>

static int cerr(srv_config_error *err, const char *path, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));

static int cerr(srv_config_error *err, const char *path, const char *fmt, ...)
{
    if (err) {
        err->line = err->column = 0;
        snprintf(err->path, sizeof err->path, "%s", path);
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof err->msg, fmt, ap);
        va_end(ap);
    }
    return SRV_ECONFIG;
}

/* Rejects keys of obj not in allowed (NULL-terminated). */
static int known_keys(json_t *obj, const char *path, const char *const *allowed,
                      srv_config_error *err)
{
    const char *k;
    json_t *v;
    json_object_foreach(obj, k, v)
    {
        bool ok = false;
        for (size_t i = 0; allowed[i]; i++)
            if (!strcmp(k, allowed[i]))
                ok = true;
        if (!ok) {
            char p[128];
            snprintf(p, sizeof p, "%s.%s", path, k);
            return cerr(err, p, "unknown key");
        }
    }
    return 0;
}

static int section(json_t *root, const char *key, json_t **out, srv_config_error *err)
{
    *out = json_object_get(root, key);
    if (*out && !json_is_object(*out)) {
        char p[128];
        snprintf(p, sizeof p, "$.%s", key);
        return cerr(err, p, "must be an object");
    }
    return 0;
}

static void join(char *p, size_t n, const char *path, const char *key)
{
    snprintf(p, n, "%s.%s", path, key);
}

static int get_uint(json_t *obj, const char *path, const char *key, uint64_t min, uint64_t max,
                    size_t *out, srv_config_error *err)
{
    json_t *v = obj ? json_object_get(obj, key) : NULL;
    if (!v)
        return 0;
    char p[128];
    join(p, sizeof p, path, key);
    if (!json_is_integer(v))
        return cerr(err, p, "must be an integer in [%llu, %llu]", (unsigned long long)min,
                    (unsigned long long)max);
    json_int_t x = json_integer_value(v);
    if (x < 0 || (uint64_t)x < min || (uint64_t)x > max)
        return cerr(err, p, "%lld is out of range [%llu, %llu]", (long long)x,
                    (unsigned long long)min, (unsigned long long)max);
    *out = (size_t)x;
    return 0;
}

/* A number in (lo, hi] when lo_open, else [lo, hi]. */
static int get_num(json_t *obj, const char *path, const char *key, double lo, bool lo_open,
                   double hi, bool hi_open, double *out, srv_config_error *err)
{
    json_t *v = obj ? json_object_get(obj, key) : NULL;
    if (!v)
        return 0;
    char p[128];
    join(p, sizeof p, path, key);
    const char *range_fmt =
        lo_open ? (hi_open ? "(%g, %g)" : "(%g, %g]") : (hi_open ? "[%g, %g)" : "[%g, %g]");
    char range[64];
    snprintf(range, sizeof range, range_fmt, lo, hi);
    if (!json_is_number(v))
        return cerr(err, p, "must be a number in %s", range);
    double x = json_number_value(v);
    if (!isfinite(x) || (lo_open ? x <= lo : x < lo) || (hi_open ? x >= hi : x > hi))
        return cerr(err, p, "%g is out of range %s", x, range);
    *out = x;
    return 0;
}

static int get_str(json_t *obj, const char *path, const char *key, char *out, size_t size,
                   bool allow_empty, srv_config_error *err)
{
    json_t *v = obj ? json_object_get(obj, key) : NULL;
    if (!v)
        return 0;
    char p[128];
    join(p, sizeof p, path, key);
    if (!json_is_string(v))
        return cerr(err, p, "must be a string");
    size_t n = json_string_length(v);
    if (n >= size)
        return cerr(err, p, "longer than %zu bytes", size - 1);
    if (!allow_empty && n == 0)
        return cerr(err, p, "must not be empty");
    if (strlen(json_string_value(v)) != n)
        return cerr(err, p, "must not contain NUL");
    memcpy(out, json_string_value(v), n + 1);
    return 0;
}

static bool numeric_host(const char *h)
{
    unsigned char buf[16];
    return inet_pton(AF_INET, h, buf) == 1 || inet_pton(AF_INET6, h, buf) == 1;
}

static int get_endpoint(json_t *obj, const char *path, srv_endpoint *e, srv_config_error *err)
{
    int rc;
    size_t port = e->port;
    srv_endpoint t = *e;
    if ((rc = get_str(obj, path, "host", t.host, sizeof t.host, false, err)))
        return rc;
    if (!numeric_host(t.host)) {
        char p[128];
        join(p, sizeof p, path, "host");
        return cerr(err, p, "\"%s\" is not a numeric IPv4 or IPv6 address", t.host);
    }
    if ((rc = get_uint(obj, path, "port", 1, 65535, &port, err)))
        return rc;
    t.port = (uint16_t)port;
    *e = t;
    return 0;
}

static int parse_log_level(const char *s, srv_log_level *out)
{
    for (int l = SRV_LOG_DEBUG; l <= SRV_LOG_ERROR; l++)
        if (!strcmp(s, srv_log_level_name((srv_log_level)l))) {
            *out = (srv_log_level)l;
            return 0;
        }
    return -1;
}

/* "filter": {"oneeuro": {"min_cutoff_hz": 1.0, "beta": 0.007, ...}} */
static int parse_filter(json_t *root, srv_config *c, srv_config_error *err)
{
    static const char *const k_filter[] = {"oneeuro", NULL};
    static const char *const k_oe[] = {
        "min_cutoff_hz", "beta", "d_cutoff_hz", "rot_min_cutoff_hz", "rot_beta", "max_dt_s", NULL};
    json_t *sec, *oe;
    int rc;
    if ((rc = section(root, "filter", &sec, err)) || !sec)
        return rc;
    if ((rc = known_keys(sec, "$.filter", k_filter, err)))
        return rc;
    oe = json_object_get(sec, "oneeuro");
    if (!oe)
        return 0;
    if (!json_is_object(oe))
        return cerr(err, "$.filter.oneeuro", "must be an object");
    const char *p = "$.filter.oneeuro";
    if ((rc = known_keys(oe, p, k_oe, err)) ||
        (rc = get_num(oe, p, "min_cutoff_hz", 0, true, 1000, false, &c->filter_min_cutoff_hz,
                      err)) ||
        (rc = get_num(oe, p, "beta", 0, false, 1000, false, &c->filter_beta, err)) ||
        (rc = get_num(oe, p, "d_cutoff_hz", 0, true, 1000, false, &c->filter_d_cutoff_hz, err)) ||
        (rc = get_num(oe, p, "rot_min_cutoff_hz", 0, true, 1000, false,
                      &c->filter_rot_min_cutoff_hz, err)) ||
        (rc = get_num(oe, p, "rot_beta", 0, false, 1000, false, &c->filter_rot_beta, err)) ||
        (rc = get_num(oe, p, "max_dt_s", 0, true, 10, false, &c->filter_max_dt_s, err)))
        return rc;
    return 0;
}

static int parse_root(json_t *root, srv_config *c, srv_config_error *err)
{
    int rc;
    json_t *sec;
    static const char *const top[] = {"ingest",   "http",     "udp_out", "subscribers",
                                      "subjects", "pipeline", "demo",    "log",
                                      "comment",  "filter",   NULL};
    if (!json_is_object(root))
        return cerr(err, "$", "the configuration must be a JSON object");
    if ((rc = known_keys(root, "$", top, err)))
        return rc;

    static const char *const k_ingest[] = {"host", "port", "buffers", "batch", NULL};
    if ((rc = section(root, "ingest", &sec, err)))
        return rc;
    if (sec && ((rc = known_keys(sec, "$.ingest", k_ingest, err)) ||
                (rc = get_endpoint(sec, "$.ingest", &c->ingest, err)) ||
                (rc = get_uint(sec, "$.ingest", "buffers", 1, 64, &c->ingest_buffers, err)) ||
                (rc = get_uint(sec, "$.ingest", "batch", 1, 20, &c->ingest_batch, err))))
        return rc;

    static const char *const k_http[] = {"host", "port", "stream_path", "max_clients", NULL};
    if ((rc = section(root, "http", &sec, err)))
        return rc;
    if (sec && ((rc = known_keys(sec, "$.http", k_http, err)) ||
                (rc = get_endpoint(sec, "$.http", &c->http, err)) ||
                (rc = get_str(sec, "$.http", "stream_path", c->stream_path, sizeof c->stream_path,
                              false, err)) ||
                (rc = get_uint(sec, "$.http", "max_clients", 1, 4096, &c->max_clients, err))))
        return rc;
    if (c->stream_path[0] != '/' || strpbrk(c->stream_path, "?# \t\r\n"))
        return cerr(err, "$.http.stream_path",
                    "must start with '/' and contain no '?', '#' or whitespace");

    static const char *const k_udp[] = {"host", "port", "lease_s", "targets", NULL};
    if ((rc = section(root, "udp_out", &sec, err)))
        return rc;
    if (sec &&
        ((rc = known_keys(sec, "$.udp_out", k_udp, err)) ||
         (rc = get_endpoint(sec, "$.udp_out", &c->udp_subscribe, err)) ||
         (rc = get_num(sec, "$.udp_out", "lease_s", 0.5, false, 3600, false, &c->lease_s, err))))
        return rc;
    json_t *targets = sec ? json_object_get(sec, "targets") : NULL;
    if (targets) {
        if (!json_is_array(targets))
            return cerr(err, "$.udp_out.targets", "must be an array");
        if (json_array_size(targets) > SRV_TARGETS_MAX)
            return cerr(err, "$.udp_out.targets", "more than %d targets", SRV_TARGETS_MAX);
        c->ntargets = 0;
        size_t i;
        json_t *t;
        json_array_foreach(targets, i, t)
        {
            char p[128];
            snprintf(p, sizeof p, "$.udp_out.targets[%zu]", i);
            static const char *const k_t[] = {"host", "port", "options", NULL};
            if (!json_is_object(t))
                return cerr(err, p, "must be an object {\"host\", \"port\", \"options\"}");
            srv_udp_target *ut = &c->targets[c->ntargets];
            memset(ut, 0, sizeof *ut);
            snprintf(ut->addr.host, sizeof ut->addr.host, "127.0.0.1");
            if (!json_object_get(t, "port")) {
                char pp[160];
                snprintf(pp, sizeof pp, "%s.port", p);
                return cerr(err, pp, "required");
            }
            if ((rc = known_keys(t, p, k_t, err)) || (rc = get_endpoint(t, p, &ut->addr, err)) ||
                (rc = get_str(t, p, "options", ut->options, sizeof ut->options, true, err)))
                return rc;
            c->ntargets++;
        }
    }

    static const char *const k_sub[] = {"queue_depth", NULL};
    if ((rc = section(root, "subscribers", &sec, err)))
        return rc;
    if (sec &&
        ((rc = known_keys(sec, "$.subscribers", k_sub, err)) ||
         (rc = get_uint(sec, "$.subscribers", "queue_depth", 1, 4096, &c->queue_depth, err))))
        return rc;

    json_t *subs = json_object_get(root, "subjects");
    if (subs) {
        if (!json_is_array(subs))
            return cerr(err, "$.subjects", "must be an array of subject file names");
        if (json_array_size(subs) == 0 || json_array_size(subs) > SRV_SUBJECTS_MAX)
            return cerr(err, "$.subjects", "must list 1 to %d subject files", SRV_SUBJECTS_MAX);
        size_t i;
        json_t *s;
        c->nsubjects = 0;
        json_array_foreach(subs, i, s)
        {
            char p[128];
            snprintf(p, sizeof p, "$.subjects[%zu]", i);
            if (!json_is_string(s) || json_string_length(s) == 0)
                return cerr(err, p, "must be a non-empty string (a subject file)");
            if (json_string_length(s) >= SRV_PATH_MAX)
                return cerr(err, p, "longer than %d bytes", SRV_PATH_MAX - 1);
            snprintf(c->subjects[c->nsubjects++], SRV_PATH_MAX, "%s", json_string_value(s));
        }
    }

    static const char *const k_pipe[] = {"workers", "ring_frames", "slots", "frame_timeout_ms",
                                         NULL};
    if ((rc = section(root, "pipeline", &sec, err)))
        return rc;
    if (sec && ((rc = known_keys(sec, "$.pipeline", k_pipe, err)) ||
                (rc = get_uint(sec, "$.pipeline", "workers", 0, 64, &c->workers, err)) ||
                (rc = get_uint(sec, "$.pipeline", "ring_frames", 2, 65536, &c->ring_frames, err)) ||
                (rc = get_uint(sec, "$.pipeline", "slots", 2, 4096, &c->slots, err)) ||
                (rc = get_num(sec, "$.pipeline", "frame_timeout_ms", 0, true, 10000, false,
                              &c->frame_timeout_ms, err))))
        return rc;
    if (c->ring_frames & (c->ring_frames - 1))
        return cerr(err, "$.pipeline.ring_frames", "%zu is not a power of two", c->ring_frames);

    static const char *const k_demo[] = {"rate", "motion", "noise_mm", "occlude", NULL};
    if ((rc = section(root, "demo", &sec, err)))
        return rc;
    if (sec &&
        ((rc = known_keys(sec, "$.demo", k_demo, err)) ||
         (rc = get_num(sec, "$.demo", "rate", 0, true, 2000, false, &c->demo_rate, err)) ||
         (rc = get_str(sec, "$.demo", "motion", c->demo_motion, sizeof c->demo_motion, false,
                       err)) ||
         (rc = get_num(sec, "$.demo", "noise_mm", 0, false, 100, false, &c->demo_noise_mm, err)) ||
         (rc = get_num(sec, "$.demo", "occlude", 0, false, 1, true, &c->demo_occlude, err))))
        return rc;

    if ((rc = parse_filter(root, c, err)))
        return rc;

    static const char *const k_log[] = {"level", NULL};
    if ((rc = section(root, "log", &sec, err)))
        return rc;
    if (sec) {
        char lv[16] = "";
        if ((rc = known_keys(sec, "$.log", k_log, err)) ||
            (rc = get_str(sec, "$.log", "level", lv, sizeof lv, false, err)))
            return rc;
        if (lv[0] && parse_log_level(lv, &c->log_level))
            return cerr(err, "$.log.level", "\"%s\" is not one of debug, info, warn, error", lv);
    }
    return srv_config_check(c, err);
}

static bool same_addr(const srv_endpoint *a, const srv_endpoint *b)
{
    return a->port == b->port && !strcmp(a->host, b->host);
}

int srv_config_check(const srv_config *c, srv_config_error *err)
{
    static const char *const motions[] = {"walk", "run", "twist", "rom"};
    bool ok = false;
    for (size_t i = 0; i < 4; i++)
        if (!strcmp(c->demo_motion, motions[i]))
            ok = true;
    if (!ok)
        return cerr(err, "$.demo.motion", "\"%s\" is not one of walk, run, twist, rom",
                    c->demo_motion);
    if (same_addr(&c->udp_subscribe, &c->ingest))
        return cerr(err, "$.udp_out.port", "%s:%u is also the ingest address ($.ingest)",
                    c->udp_subscribe.host, c->udp_subscribe.port);
    if (c->ring_frames < 2 || (c->ring_frames & (c->ring_frames - 1)))
        return cerr(err, "$.pipeline.ring_frames", "%zu is not a power of two >= 2",
                    c->ring_frames);
    if (c->slots < 2)
        return cerr(err, "$.pipeline.slots", "must be at least 2");
    if (c->nsubjects == 0)
        return cerr(err, "$.subjects", "must list 1 to %d subject files", SRV_SUBJECTS_MAX);
    return 0;
}

int srv_config_parse(const char *buf, size_t len, const char *source, srv_config *cfg,
                     srv_config_error *err)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->source, sizeof err->source, "%s", source ? source : "");
    }
    json_error_t je;
    json_t *root = json_loadb(buf, len, JSON_REJECT_DUPLICATES, &je);
    if (!root) {
        if (err) {
            err->line = je.line > 0 ? je.line : 1;
            err->column = je.column > 0 ? je.column : 1;
            snprintf(err->msg, sizeof err->msg, "%s", je.text);
        }
        return SRV_EPARSE;
    }
    srv_config c = *cfg;
    int rc = parse_root(root, &c, err);
    json_decref(root);
    if (rc == 0)
        *cfg = c;
    return rc;
}

int srv_config_load(const char *path, srv_config *cfg, srv_config_error *err)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->source, sizeof err->source, "%s", path);
    }
    FILE *f = fopen(path, "rb");
    if (!f) {
        if (err)
            snprintf(err->msg, sizeof err->msg, "%s", strerror(errno));
        return SRV_EIO;
    }
    char *buf = NULL;
    size_t len = 0, cap = 0;
    for (;;) {
        if (len + 4096 > cap) {
            size_t ncap = cap ? cap * 2 : 8192;
            char *nb = realloc(buf, ncap);
            if (!nb) {
                free(buf);
                fclose(f);
                return SRV_ENOMEM;
            }
            buf = nb;
            cap = ncap;
        }
        size_t n = fread(buf + len, 1, cap - len, f);
        len += n;
        if (n == 0)
            break;
    }
    int ferr = ferror(f);
    fclose(f);
    if (ferr) {
        free(buf);
        if (err)
            snprintf(err->msg, sizeof err->msg, "read error");
        return SRV_EIO;
    }
    int rc = srv_config_parse(buf, len, path, cfg, err);
    free(buf);
    return rc;
}

void srv_config_error_format(const srv_config_error *err, char *buf, size_t size)
{
    if (err->line)
        snprintf(buf, size, "%s:%d:%d: %s", err->source, err->line, err->column, err->msg);
    else if (err->path[0])
        snprintf(buf, size, "%s: %s: %s", err->source, err->path, err->msg);
    else
        snprintf(buf, size, "%s: %s", err->source, err->msg);
}
