/* cmd_tail.c - `bonecap tail`: subscribes to a bonecapd stream (WebSocket or
 * UDP) and prints its frames, with the measured rate, drops and latency.
 *
 * DESIGN. One thread, one wait: every pass waits for the next message with a
 * timeout that ends at the next of the once-a-second report, the heartbeat
 * (UDP) and the --seconds limit, so Ctrl-C, --count and --seconds all end
 * the same loop and the unsubscribe / close handshake always runs. Messages
 * are JSON text (skeleton and frame objects of docs/stream.md) or compact
 * binary frames ("BCF1", protocol/stream.h); both are recognised by their
 * first bytes, on either transport. Bone names of binary frames come from
 * the last skeleton message. Drops are gaps in the daemon's publish counter
 * ("seq") when frames carry it, else in frame numbers, taking the
 * subscription's decimate=N step into account. */
#include <errno.h>
#include <jansson.h>
#include <limits.h>
#include <math.h>
#include <netdb.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <unistd.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/pacer.h"
#include "clients/ws_client.h"
#include "protocol/ingest.h"
#include "protocol/stream.h"

typedef struct tail_opts {
    const char *url;
    bool udp, json, quiet;
    char host[300], port[16];
    char target[2048]; /* path and query, WebSocket */
    char query[PROTO_INGEST_QUERY_MAX + 1];
    long count;
    double seconds;
    long decimate;
} tail_opts;

static volatile sig_atomic_t stop_flag;

static void on_signal(int sig)
{
    (void)sig;
    stop_flag = 1;
}

/* ---- URL ---- */

static int parse_url(const char *url, tail_opts *o)
{
    const char *rest;
    if (!strncmp(url, "ws://", 5)) {
        rest = url + 5;
        o->udp = false;
    } else if (!strncmp(url, "udp://", 6)) {
        rest = url + 6;
        o->udp = true;
    } else {
        fprintf(stderr, "bonecap tail: %s: expected ws://HOST:PORT/PATH or udp://HOST:PORT\n", url);
        return -1;
    }
    size_t hl = strcspn(rest, "/?");
    const char *after = rest + hl;
    char hp[300];
    if (hl == 0 || hl >= sizeof hp) {
        fprintf(stderr, "bonecap tail: %s: no host\n", url);
        return -1;
    }
    memcpy(hp, rest, hl);
    hp[hl] = 0;
    const char *host = hp, *port = o->udp ? "51002" : "8080";
    char *colon;
    if (hp[0] == '[') {
        char *rb = strchr(hp, ']');
        if (!rb || (rb[1] && rb[1] != ':')) {
            fprintf(stderr, "bonecap tail: %s: bad IPv6 host\n", url);
            return -1;
        }
        *rb = 0;
        host = hp + 1;
        if (rb[1] == ':')
            port = rb + 2;
    } else if ((colon = strrchr(hp, ':'))) {
        *colon = 0;
        port = colon + 1;
    }
    char *end;
    long pv = strtol(port, &end, 10);
    if (!*host || !*port || *end || pv < 1 || pv > 65535) {
        fprintf(stderr, "bonecap tail: %s: bad port '%s'\n", url, port);
        return -1;
    }
    snprintf(o->host, sizeof o->host, "%s", host);
    snprintf(o->port, sizeof o->port, "%ld", pv);
    const char *q = strchr(after, '?');
    size_t pathlen = q ? (size_t)(q - after) : strlen(after);
    if (o->udp && pathlen > 0 && !(pathlen == 1 && after[0] == '/')) {
        fprintf(stderr, "bonecap tail: %s: a udp:// URL has no path (options go after '?')\n", url);
        return -1;
    }
    const char *qs = q ? q + 1 : "";
    if (strlen(qs) > PROTO_INGEST_QUERY_MAX) {
        fprintf(stderr, "bonecap tail: %s: query longer than %d bytes\n", url,
                PROTO_INGEST_QUERY_MAX);
        return -1;
    }
    snprintf(o->query, sizeof o->query, "%s", qs);
    int n = snprintf(o->target, sizeof o->target, "%.*s%s%s", (int)pathlen,
                     pathlen ? after : "/stream", *qs ? "?" : "", qs);
    if (n < 0 || (size_t)n >= sizeof o->target) {
        fprintf(stderr, "bonecap tail: %s: URL too long\n", url);
        return -1;
    }
    /* The options tail itself needs: the decimation step for drop counting. */
    size_t pos = 0;
    proto_query_kv kv;
    o->decimate = 1;
    while (proto_query_next(o->query, strlen(o->query), &pos, &kv) == 1) {
        if (kv.key_len == 8 && !memcmp(kv.key, "decimate", 8)) {
            char v[16];
            if (kv.val_len == 0 || kv.val_len >= sizeof v) {
                fprintf(stderr, "bonecap tail: %s: decimate needs a number\n", url);
                return -1;
            }
            memcpy(v, kv.val, kv.val_len);
            v[kv.val_len] = 0;
            long d = strtol(v, &end, 10);
            if (*end || d < 1 || d > 1000000) {
                fprintf(stderr, "bonecap tail: %s: decimate=%s is not a positive count\n", url, v);
                return -1;
            }
            o->decimate = d;
        }
    }
    return 0;
}

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message printed). */
static int parse_args(int argc, char **argv, tail_opts *o)
{
    memset(o, 0, sizeof *o);
    o->count = -1;
    o->seconds = -1;
    const char *bad_positive = "expected a positive number, got '%s'";
    const cli_opt opts[] = {
        {"--json", NULL, CLI_FLAG, &o->json, .help = "print every message verbatim, one per line"},
        {"--count", "N", CLI_LONG, &o->count, .min = 1, .max = LONG_MAX, .bad = bad_positive,
         .help = "stop after N frames"},
        {"--seconds", "S", CLI_DOUBLE, &o->seconds, .lo = 0, .lo_open = true, .hi = HUGE_VAL,
         .bad = bad_positive, .help = "stop after S seconds"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no per-second statistics on stderr"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap tail",
        .header =
            "usage: bonecap tail [URL] [options]\n"
            "  URL                ws://HOST:PORT/stream[?options] (default "
            "ws://127.0.0.1:8080/stream)\n"
            "                     or udp://HOST:PORT[?options] (the daemon's subscription port, "
            "51002)\n"
            "                     options: format=json|binary, units=m|mm, axes=zup|yup|yup-left,\n"
            "                     subjects=A,B, bones=a,b, decimate=N\n",
        CLI_OPTS(opts),
        .pos = {&o->url},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->url)
        o->url = "ws://127.0.0.1:8080/stream";
    return parse_url(o->url, o) == 0 ? 0 : CLI_EUSAGE;
}

/* ---- statistics ---- */

#define LAT_SAMPLES 8192

typedef struct tail_stats {
    uint64_t frames, skeletons, others, bad; /* totals */
    uint64_t drops, restarts;
    bool have_last, last_by_seq;
    uint64_t last_session;
    int64_t last_num;
    /* the current one-second window */
    uint64_t w_frames, w_drops;
    size_t w_nlat, w_npub;
    double w_lat[LAT_SAMPLES], w_pub[LAT_SAMPLES]; /* ms */
    int64_t w_start;
} tail_stats;

/* Drop counting on the frame's counter: the publish seq when there is one
 * (per-subscriber losses show as gaps in it), else the frame number. */
static void count_frame(tail_stats *s, long step, bool has_seq, uint64_t session, int64_t seq,
                        int64_t frame)
{
    int64_t num = has_seq ? seq : frame;
    s->frames++;
    s->w_frames++;
    if (s->have_last && s->last_by_seq == has_seq && s->last_session == session) {
        int64_t d = num - s->last_num;
        if (has_seq && d < 0 && d < -(int64_t)2147483648LL)
            d += 4294967296LL; /* seq is a u32 that wrapped */
        if (d > step) {
            uint64_t lost = (uint64_t)((d + step - 1) / step) - 1;
            s->drops += lost;
            s->w_drops += lost;
        }
        /* d <= 0: a replay loop went back to its first frame, or a
         * reordered datagram; neither is a loss. */
    } else if (s->have_last && s->last_session != session) {
        s->restarts++;
    }
    s->have_last = true;
    s->last_by_seq = has_seq;
    s->last_session = session;
    s->last_num = num;
}

static void add_latency(tail_stats *s, uint64_t capture_ns, uint64_t publish_ns)
{
    if (!capture_ns)
        return;
    double now = (double)cli_real_ns();
    if (s->w_nlat < LAT_SAMPLES)
        s->w_lat[s->w_nlat++] = (now - (double)capture_ns) / 1e6;
    if (publish_ns && s->w_npub < LAT_SAMPLES)
        s->w_pub[s->w_npub++] = ((double)publish_ns - (double)capture_ns) / 1e6;
}

static int cmp_double(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

static void lat_summary(double *v, size_t n, char *out, size_t size)
{
    if (n == 0) {
        snprintf(out, size, "n/a");
        return;
    }
    qsort(v, n, sizeof *v, cmp_double);
    double sum = 0;
    for (size_t i = 0; i < n; i++)
        sum += v[i];
    snprintf(out, size, "mean %.3f p50 %.3f max %.3f ms", sum / (double)n, v[n / 2], v[n - 1]);
}

static void report(tail_stats *s, const tail_opts *o, int64_t now)
{
    double dt = (double)(now - s->w_start) / 1e9;
    if (dt <= 0)
        return;
    if (!o->quiet) {
        char lat[96], pub[96];
        lat_summary(s->w_lat, s->w_nlat, lat, sizeof lat);
        lat_summary(s->w_pub, s->w_npub, pub, sizeof pub);
        fprintf(stderr,
                "bonecap tail: %.1f fr/s, drops %llu (total %llu), latency now-capture %s,"
                " publish-capture %s\n",
                (double)s->w_frames / dt, (unsigned long long)s->w_drops,
                (unsigned long long)s->drops, lat, pub);
    }
    s->w_frames = s->w_drops = 0;
    s->w_nlat = s->w_npub = 0;
    s->w_start = now;
}

/* ---- messages ---- */

typedef struct tail_ctx {
    const tail_opts *o;
    tail_stats *st;
    json_t *skeleton;    /* last skeleton message, owned */
    proto_bin_frame bin; /* decode storage for binary frames */
    proto_bin_subject *bin_subjects;
    proto_bin_bone *bin_bones;
} tail_ctx;

#define BIN_MAX_SUBJECTS 256
#define BIN_MAX_BONES 8192

static const char *skel_subject_name(const tail_ctx *c, size_t si)
{
    json_t *s = json_array_get(json_object_get(c->skeleton, "subjects"), si);
    const char *n = json_string_value(json_object_get(s, "name"));
    return n ? n : NULL;
}

static const char *skel_bone_name(const tail_ctx *c, size_t si, size_t bi)
{
    json_t *s = json_array_get(json_object_get(c->skeleton, "subjects"), si);
    json_t *b = json_array_get(json_object_get(s, "bones"), bi);
    const char *n = json_string_value(json_object_get(b, "name"));
    return n ? n : NULL;
}

static const char *or_str(const char *s, const char *dflt) { return s ? s : dflt; }

static uint64_t json_u64(json_t *v)
{
    if (json_is_integer(v))
        return (uint64_t)json_integer_value(v);
    if (json_is_real(v))
        return (uint64_t)json_real_value(v);
    return 0;
}

static void print_frame_json_line(tail_ctx *c, json_t *fr)
{
    long frame = (long)json_integer_value(json_object_get(fr, "frame"));
    const char *tc = json_string_value(json_object_get(fr, "timecode"));
    const char *units = json_string_value(json_object_get(fr, "units"));
    printf("frame %ld %s", frame, tc ? tc : "--:--:--:--");
    json_t *seq = json_object_get(fr, "seq");
    if (json_is_integer(seq))
        printf(" seq %lld", (long long)json_integer_value(seq));
    size_t si;
    json_t *s;
    json_array_foreach(json_object_get(fr, "subjects"), si, s)
    {
        const char *name = json_string_value(json_object_get(s, "name"));
        json_t *bones = json_object_get(s, "bones");
        size_t nb = json_array_size(bones), tracked = 0, bi;
        double err = 0;
        json_t *b;
        json_array_foreach(bones, bi, b)
        {
            const char *stt = json_string_value(json_object_get(b, "state"));
            if (stt && !strcmp(stt, "tracked")) {
                tracked++;
                err += json_number_value(json_object_get(b, "err_mm"));
            }
        }
        printf(" | %s %zu/%zu tracked", name ? name : "?", tracked, nb);
        if (tracked)
            printf(" err %.2f mm", err / (double)tracked);
        for (size_t k = 0; k < nb && k < 2; k++) {
            b = json_array_get(bones, k);
            json_t *p = json_object_get(b, "p");
            const char *bn = json_string_value(json_object_get(b, "name"));
            if (json_array_size(p) == 3 && json_is_number(json_array_get(p, 0)))
                printf(" %s (%.4g, %.4g, %.4g)", bn ? bn : "?",
                       json_number_value(json_array_get(p, 0)),
                       json_number_value(json_array_get(p, 1)),
                       json_number_value(json_array_get(p, 2)));
            else
                printf(" %s (-)", bn ? bn : "?");
        }
    }
    printf("%s%s\n", units ? " " : "", units ? units : "");
}

static void handle_json(tail_ctx *c, const uint8_t *data, size_t len)
{
    json_error_t jerr;
    json_t *m = json_loadb((const char *)data, len, 0, &jerr);
    const char *type = m ? json_string_value(json_object_get(m, "type")) : NULL;
    if (c->o->json) {
        size_t n = len;
        while (n && (data[n - 1] == '\n' || data[n - 1] == '\r'))
            n--;
        fwrite(data, 1, n, stdout);
        fputc('\n', stdout);
    }
    if (!m || !type) {
        c->st->bad++;
        if (!c->o->json)
            fprintf(stderr, "bonecap tail: %s: unreadable message (%zu bytes): %s\n", c->o->url,
                    len, m ? "no \"type\"" : jerr.text);
        json_decref(m);
        return;
    }
    if (!strcmp(type, "skeleton")) {
        c->st->skeletons++;
        json_decref(c->skeleton);
        c->skeleton = json_incref(m);
        if (!c->o->json) {
            printf("skeleton %lld:", (long long)json_integer_value(json_object_get(m, "skeleton")));
            size_t si;
            json_t *s;
            json_array_foreach(json_object_get(m, "subjects"), si, s)
                printf("%s %s (%zu bones)", si ? "," : "",
                       or_str(json_string_value(json_object_get(s, "name")), "?"),
                       json_array_size(json_object_get(s, "bones")));
            printf("\n");
        }
    } else if (!strcmp(type, "frame")) {
        json_t *seq = json_object_get(m, "seq");
        const char *sess = json_string_value(json_object_get(m, "session"));
        uint64_t session = sess ? strtoull(sess, NULL, 16) : 0;
        count_frame(c->st, c->o->decimate, json_is_integer(seq), session,
                    json_is_integer(seq) ? json_integer_value(seq) : 0,
                    json_integer_value(json_object_get(m, "frame")));
        add_latency(c->st, json_u64(json_object_get(m, "capture_ns")),
                    json_u64(json_object_get(m, "publish_ns")));
        if (!c->o->json)
            print_frame_json_line(c, m);
    } else {
        c->st->others++;
        if (!c->o->json)
            printf("message %s (%zu bytes)\n", type, len);
    }
    json_decref(m);
}

static const char *bin_state(uint8_t s)
{
    return s == 0 ? "tracked" : s == 1 ? "predicted" : "lost";
}

/* A binary frame as the JSON frame object (bone names from the skeleton). */
static void print_bin_json(tail_ctx *c, const proto_bin_frame *f)
{
    printf("{\"type\":\"frame\",\"frame\":%lld,\"rate\":%.6g,\"timecode\":\"%s\",\"units\":\"%s\"",
           (long long)f->frame, f->rate, f->timecode, f->units == PROTO_UNITS_M ? "m" : "mm");
    if (f->flags & PROTO_BIN_F_LIVE)
        printf(",\"axes\":\"%s\",\"session\":\"%016llx\",\"seq\":%lu,\"skeleton\":%lu,"
               "\"capture_ns\":%llu,\"recv_ns\":%llu,\"solved_ns\":%llu,\"publish_ns\":%llu",
               proto_axes_name(f->axes), (unsigned long long)f->session, (unsigned long)f->seq,
               (unsigned long)f->skeleton, (unsigned long long)f->capture_ns,
               (unsigned long long)f->recv_ns, (unsigned long long)f->solved_ns,
               (unsigned long long)f->publish_ns);
    printf(",\"subjects\":[");
    for (size_t i = 0; i < f->nsubjects; i++) {
        const proto_bin_subject *s = &f->subjects[i];
        json_t *name = json_string(or_str(skel_subject_name(c, s->index), ""));
        char *ns = json_dumps(name, JSON_ENCODE_ANY);
        printf("%s{\"name\":%s,\"index\":%u,\"bones\":[", i ? "," : "", ns ? ns : "\"\"",
               (unsigned)s->index);
        free(ns);
        json_decref(name);
        for (size_t k = 0; k < s->nbones; k++) {
            const proto_bin_bone *b = &f->bones[s->first_bone + k];
            json_t *bn = json_string(or_str(skel_bone_name(c, s->index, b->index), ""));
            char *bs = json_dumps(bn, JSON_ENCODE_ANY);
            printf("%s{\"name\":%s,\"index\":%u,\"p\":[%.9g,%.9g,%.9g],\"q\":[%.9g,%.9g,%.9g,%.9g],"
                   "\"state\":\"%s\",\"err_mm\":%.9g,\"markers\":%u",
                   k ? "," : "", bs ? bs : "\"\"", (unsigned)b->index, b->p[0], b->p[1], b->p[2],
                   b->q[0], b->q[1], b->q[2], b->q[3], bin_state(b->state), b->err_mm,
                   (unsigned)b->markers);
            if (isfinite(b->gap_mm))
                printf(",\"gap_mm\":%.9g", b->gap_mm);
            printf("}");
            free(bs);
            json_decref(bn);
        }
        printf("]}");
    }
    printf("]}\n");
}

static void handle_binary(tail_ctx *c, const uint8_t *data, size_t len)
{
    proto_bin_frame *f = &c->bin;
    memset(f, 0, sizeof *f);
    f->subjects = c->bin_subjects;
    f->max_subjects = BIN_MAX_SUBJECTS;
    f->bones = c->bin_bones;
    f->max_bones = BIN_MAX_BONES;
    proto_error err;
    memset(&err, 0, sizeof err);
    int rc = proto_frame_bin_decode(data, len, f, &err);
    if (rc != 0) {
        c->st->bad++;
        fprintf(stderr, "bonecap tail: %s: bad binary frame (%zu bytes): byte %ld: %s\n", c->o->url,
                len, err.offset, err.msg[0] ? err.msg : proto_strerror(rc));
        return;
    }
    bool live = (f->flags & PROTO_BIN_F_LIVE) != 0;
    count_frame(c->st, c->o->decimate, live, live ? f->session : 0, live ? (int64_t)f->seq : 0,
                f->frame);
    if (live)
        add_latency(c->st, f->capture_ns, f->publish_ns);
    if (c->o->json) {
        print_bin_json(c, f);
        return;
    }
    printf("frame %lld %s", (long long)f->frame, f->timecode);
    if (live)
        printf(" seq %lu", (unsigned long)f->seq);
    for (size_t i = 0; i < f->nsubjects; i++) {
        const proto_bin_subject *s = &f->subjects[i];
        size_t tracked = 0;
        double err_sum = 0;
        for (size_t k = 0; k < s->nbones; k++) {
            const proto_bin_bone *b = &f->bones[s->first_bone + k];
            if (b->state == 0) {
                tracked++;
                err_sum += b->err_mm;
            }
        }
        const char *sn = skel_subject_name(c, s->index);
        printf(" | %s %zu/%zu tracked", sn ? sn : "?", tracked, s->nbones);
        if (tracked)
            printf(" err %.2f mm", err_sum / (double)tracked);
        for (size_t k = 0; k < s->nbones && k < 2; k++) {
            const proto_bin_bone *b = &f->bones[s->first_bone + k];
            const char *bn = skel_bone_name(c, s->index, b->index);
            char idx[16];
            snprintf(idx, sizeof idx, "#%u", (unsigned)b->index);
            printf(" %s (%.4g, %.4g, %.4g)", bn ? bn : idx, b->p[0], b->p[1], b->p[2]);
        }
    }
    printf(" %s\n", f->units == PROTO_UNITS_M ? "m" : "mm");
}

static void handle_message(tail_ctx *c, const uint8_t *data, size_t len)
{
    if (len >= 4 && !memcmp(data, PROTO_BIN_MAGIC, 4)) {
        handle_binary(c, data, len);
        return;
    }
    handle_json(c, data, len);
}

static bool done(const tail_ctx *c)
{
    return stop_flag || (c->o->count > 0 && c->st->frames >= (uint64_t)c->o->count);
}

/* ---- transports ---- */

/* Waits until the next stop, report or heartbeat instant; ms, >= 0. */
static int wait_ms(int64_t now, int64_t next_report, int64_t end, int64_t next_beat)
{
    int64_t t = next_report;
    if (end > 0 && end < t)
        t = end;
    if (next_beat > 0 && next_beat < t)
        t = next_beat;
    int64_t d = (t - now + 999999) / 1000000;
    return d < 0 ? 0 : (int)d;
}

static int run_ws(tail_ctx *c)
{
    const tail_opts *o = c->o;
    char err[512];
    cli_ws *ws = NULL;
    int rc = cli_ws_connect(o->host, o->port, o->target, 5000, &ws, err, sizeof err);
    if (rc != 0) {
        fprintf(stderr, "bonecap tail: %s: %s\n", o->url, err);
        return 1;
    }
    int64_t t0 = cli_mono_ns();
    int64_t end = o->seconds > 0 ? t0 + (int64_t)(o->seconds * 1e9) : 0;
    int64_t next_report = t0 + 1000000000;
    c->st->w_start = t0;
    int status = 0;
    while (!done(c)) {
        int64_t now = cli_mono_ns();
        if (end && now >= end)
            break;
        if (now >= next_report) {
            report(c->st, o, now);
            next_report += 1000000000;
            if (next_report <= now)
                next_report = now + 1000000000;
        }
        cli_ws_msg m;
        int r = cli_ws_recv(ws, wait_ms(now, next_report, end, 0), &m, err, sizeof err);
        if (r == 1) {
            handle_message(c, m.data, m.len);
            if (fflush(stdout) != 0) {
                fprintf(stderr, "bonecap tail: write error on stdout\n");
                status = 1;
                break;
            }
        } else if (r == CLI_WS_EINTR || r == 0) {
            continue;
        } else if (r == CLI_WS_ECLOSED) {
            fprintf(stderr, "bonecap tail: %s: %s\n", o->url, err);
            break;
        } else {
            fprintf(stderr, "bonecap tail: %s: %s\n", o->url, err);
            status = 1;
            break;
        }
    }
    cli_ws_free(ws, 500);
    return status;
}

typedef struct udp_peer {
    int fd;
    struct sockaddr_storage addr;
    socklen_t addrlen;
    uint64_t session;
    uint32_t seq;
} udp_peer;

static int udp_control(udp_peer *p, uint8_t type, const uint8_t *msg, size_t len)
{
    uint8_t d[PROTO_INGEST_DGRAM_MAX];
    size_t dl;
    int n =
        proto_ingest_fragment_into(type, p->session, p->seq++, msg, len, 0, d, sizeof d, &dl, 1);
    if (n != 1)
        return -1;
    ssize_t r = sendto(p->fd, d, dl, 0, (struct sockaddr *)&p->addr, p->addrlen);
    return r == (ssize_t)dl ? 0 : -1;
}

static int udp_subscribe(udp_peer *p, const tail_opts *o)
{
    proto_ingest_subscribe s;
    memset(&s, 0, sizeof s);
    s.lease_ms = 0;
    s.query_len = strlen(o->query);
    memcpy(s.query, o->query, s.query_len + 1);
    uint8_t buf[PROTO_INGEST_QUERY_MAX + 16];
    int n = proto_ingest_subscribe_encode(&s, buf, sizeof buf);
    if (n < 0)
        return -1;
    return udp_control(p, PROTO_INGEST_T_SUBSCRIBE, buf, (size_t)n);
}

static int run_udp(tail_ctx *c)
{
    const tail_opts *o = c->o;
    struct addrinfo hints, *res = NULL;
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_DGRAM;
    int g = getaddrinfo(o->host, o->port, &hints, &res);
    if (g != 0) {
        fprintf(stderr, "bonecap tail: %s: cannot resolve %s: %s\n", o->url, o->host,
                gai_strerror(g));
        return 1;
    }
    udp_peer p;
    memset(&p, 0, sizeof p);
    p.fd = socket(res->ai_family, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (p.fd < 0) {
        fprintf(stderr, "bonecap tail: %s: socket: %s\n", o->url, strerror(errno));
        freeaddrinfo(res);
        return 1;
    }
    memcpy(&p.addr, res->ai_addr, res->ai_addrlen);
    p.addrlen = res->ai_addrlen;
    freeaddrinfo(res);
    int big = 4 << 20;
    setsockopt(p.fd, SOL_SOCKET, SO_RCVBUF, &big, sizeof big);
    while (p.session == 0)
        if (getentropy(&p.session, sizeof p.session) != 0)
            p.session = (uint64_t)cli_real_ns();

    int status = 1;
    proto_reasm *ra = NULL;
    proto_reasm_config rcfg = {16, PROTO_INGEST_MSG_MAX, 32};
    if (proto_reasm_new(&rcfg, &ra) != 0) {
        fprintf(stderr, "bonecap tail: out of memory\n");
        goto out;
    }
    if (udp_subscribe(&p, o) != 0) {
        fprintf(stderr, "bonecap tail: %s: cannot send the subscription: %s\n", o->url,
                strerror(errno));
        goto out;
    }
    proto_seqtrack seqt;
    proto_seqtrack_init(&seqt);
    int64_t t0 = cli_mono_ns();
    int64_t end = o->seconds > 0 ? t0 + (int64_t)(o->seconds * 1e9) : 0;
    int64_t next_report = t0 + 1000000000, next_beat = t0 + 1000000000, last_rx = 0;
    c->st->w_start = t0;
    status = 0;
    uint8_t dgram[PROTO_INGEST_DGRAM_MAX + 1];
    while (!done(c)) {
        int64_t now = cli_mono_ns();
        if (end && now >= end)
            break;
        if (now >= next_report) {
            report(c->st, o, now);
            if (!o->quiet && !last_rx)
                fprintf(stderr, "bonecap tail: %s: nothing received yet (is bonecapd running?)\n",
                        o->url);
            next_report += 1000000000;
            if (next_report <= now)
                next_report = now + 1000000000;
        }
        if (now >= next_beat) {
            /* Heartbeat renews the lease; with nothing heard for 3 s the
             * daemon may have restarted and forgotten us: subscribe again. */
            if (!last_rx || now - last_rx > 3000000000LL)
                udp_subscribe(&p, o);
            else
                udp_control(&p, PROTO_INGEST_T_HEARTBEAT, NULL, 0);
            next_beat += 1000000000;
            if (next_beat <= now)
                next_beat = now + 1000000000;
        }
        struct pollfd pf = {p.fd, POLLIN, 0};
        int pr = poll(&pf, 1, wait_ms(now, next_report, end, next_beat));
        if (pr <= 0)
            continue; /* timeout or EINTR: the loop head checks the flags */
        ssize_t n = recv(p.fd, dgram, sizeof dgram, MSG_DONTWAIT);
        if (n < 0)
            continue;
        last_rx = cli_mono_ns();
        proto_ingest_msg m;
        proto_error err;
        memset(&err, 0, sizeof err);
        int r = proto_reasm_push(ra, dgram, (size_t)n, &m, &err);
        if (r < 0) {
            c->st->bad++;
            if (c->st->bad <= 10)
                fprintf(stderr, "bonecap tail: %s: bad datagram (%zd bytes): byte %ld: %s\n",
                        o->url, n, err.offset, err.msg[0] ? err.msg : proto_strerror(r));
            continue;
        }
        if (r == 0)
            continue;
        proto_seqtrack_push(&seqt, m.session, m.seq);
        if (m.type == PROTO_INGEST_T_SKELETON_OUT || m.type == PROTO_INGEST_T_FRAME_OUT)
            handle_message(c, m.payload, m.len);
        else
            c->st->others++;
        if (fflush(stdout) != 0) {
            fprintf(stderr, "bonecap tail: write error on stdout\n");
            status = 1;
            break;
        }
    }
    udp_control(&p, PROTO_INGEST_T_UNSUBSCRIBE, NULL, 0);
    if (!o->quiet) {
        const proto_reasm_stats *rs = proto_reasm_stats_get(ra);
        fprintf(stderr,
                "bonecap tail: udp: %llu datagrams, %llu messages, %llu lost, %llu reordered,"
                " %llu incomplete, %llu malformed\n",
                (unsigned long long)rs->datagrams, (unsigned long long)rs->messages,
                (unsigned long long)seqt.lost, (unsigned long long)seqt.reordered,
                (unsigned long long)rs->dropped, (unsigned long long)rs->malformed);
    }
out:
    proto_reasm_free(ra);
    close(p.fd);
    return status;
}

int cmd_tail(int argc, char **argv)
{
    tail_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;

    int rc = 1;
    tail_stats *st = calloc(1, sizeof *st);
    tail_ctx c;
    memset(&c, 0, sizeof c);
    c.o = &o;
    c.st = st;
    c.bin_subjects = calloc(BIN_MAX_SUBJECTS, sizeof *c.bin_subjects);
    c.bin_bones = calloc(BIN_MAX_BONES, sizeof *c.bin_bones);
    bool ok = c.bin_subjects && c.bin_bones;
    if (!st || !ok) {
        fprintf(stderr, "bonecap tail: out of memory\n");
        goto out;
    }

    /* No SA_RESTART: Ctrl-C must interrupt poll() so the loop can close the
     * subscription properly. */
    struct sigaction sa, old_int, old_term;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    stop_flag = 0;
    sigaction(SIGINT, &sa, &old_int);
    sigaction(SIGTERM, &sa, &old_term);

    int64_t t0 = cli_mono_ns();
    rc = o.udp ? run_udp(&c) : run_ws(&c);
    double secs = (double)(cli_mono_ns() - t0) / 1e9;

    sigaction(SIGINT, &old_int, NULL);
    sigaction(SIGTERM, &old_term, NULL);
    if (fflush(stdout) != 0 && rc == 0) {
        fprintf(stderr, "bonecap tail: write error on stdout\n");
        rc = 1;
    }
    if (!o.quiet && rc == 0)
        fprintf(stderr,
                "bonecap tail: %llu frames in %.1f s (%.1f fr/s), %llu skeletons, drops %llu,"
                " session restarts %llu, unreadable %llu\n",
                (unsigned long long)st->frames, secs, secs > 0 ? (double)st->frames / secs : 0,
                (unsigned long long)st->skeletons, (unsigned long long)st->drops,
                (unsigned long long)st->restarts, (unsigned long long)st->bad);

out:
    json_decref(c.skeleton);
    free(c.bin_bones);
    free(c.bin_subjects);
    free(st);
    return rc;
}
