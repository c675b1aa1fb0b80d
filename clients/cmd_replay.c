/* cmd_replay.c - `bonecap replay`: a recorded C3D/TRC session sent as a live
 * UDP marker feed in the ingest protocol (protocol/ingest.h).
 *
 * DESIGN. Everything that can be prepared is prepared before the first
 * deadline: the layout (subjects from label prefixes, labelled markers
 * only), the description datagrams, one frame structure and one encode
 * buffer. The loop then only copies coordinates, encodes, fragments and
 * sends. Frames are paced to absolute deadlines (clients/pacer.h) at the
 * rate x speed; a frame whose deadline has passed is sent at once and
 * counted late, never skipped, so a receiver sees every recorded frame. The
 * description goes first, again every second and whenever the layout
 * changes; the sequence number counts every message, description or frame,
 * as the protocol asks. */
#include <errno.h>
#include <math.h>
#include <netdb.h>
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
#include "protocol/ingest.h"

#define MAX_SEL 16

typedef struct replay_opts {
    const char *trial, *to;
    char host[256], port[16];
    double speed, rate;
    bool loop, quiet;
    const char *subjects[MAX_SEL];
    size_t nsel;
    long start, end;
    uint64_t session;
    long mtu;
} replay_opts;

static volatile sig_atomic_t stop_flag;

static void on_signal(int sig)
{
    (void)sig;
    stop_flag = 1;
}

/* Splits "HOST:PORT", "[v6]:PORT" or "HOST" (default port). */
static int split_hostport(const char *s, char *host, size_t hsize, char *port, size_t psize,
                          const char *defport)
{
    const char *h = s, *he, *p = NULL;
    if (*s == '[') {
        h = s + 1;
        he = strchr(h, ']');
        if (!he || (he[1] && he[1] != ':'))
            return -1;
        if (he[1] == ':')
            p = he + 2;
    } else {
        he = strrchr(s, ':');
        if (he && strchr(s, ':') != he) /* bare IPv6 without brackets */
            return -1;
        if (he)
            p = he + 1;
        else
            he = s + strlen(s);
    }
    size_t hl = (size_t)(he - h);
    if (hl == 0 || hl >= hsize)
        return -1;
    memcpy(host, h, hl);
    host[hl] = 0;
    if (!p)
        p = defport;
    char *end;
    long v = strtol(p, &end, 10);
    if (!*p || *end || v < 1 || v > 65535 || strlen(p) >= psize)
        return -1;
    snprintf(port, psize, "%ld", v);
    return 0;
}

static int parse_to(const char *v, void *dst)
{
    replay_opts *o = dst;
    o->to = v;
    return split_hostport(v, o->host, sizeof o->host, o->port, sizeof o->port, "51001");
}

static int parse_session(const char *v, void *dst)
{
    char *end;
    errno = 0;
    unsigned long long s = strtoull(v, &end, 0);
    if (!*v || *end || errno || s == 0 || v[0] == '-')
        return -1;
    *(uint64_t *)dst = (uint64_t)s;
    return 0;
}

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message printed). */
static int parse_args(int argc, char **argv, replay_opts *o)
{
    memset(o, 0, sizeof *o);
    o->speed = 1;
    o->start = -(1L << 40);
    o->end = 1L << 40;
    o->mtu = PROTO_INGEST_DGRAM_MAX;
    char bad_rate[64], bad_mtu[64];
    snprintf(bad_rate, sizeof bad_rate, "expected a rate in (0, %.0f] Hz, got '%%s'",
             PROTO_INGEST_RATE_MAX);
    snprintf(bad_mtu, sizeof bad_mtu, "expected 64..%d, got '%%s'", PROTO_INGEST_DGRAM_MAX);
    const char *bad_frame = "expected a frame number, got '%s'";
    const cli_opt opts[] = {
        {"--to", "HOST:PORT", CLI_CUSTOM, o, .parse = parse_to,
         .bad = "expected HOST:PORT, got '%s'",
         .help = "where bonecapd ingests (default port 51001)"},
        {"--speed", "X", CLI_DOUBLE, &o->speed, .lo = 0, .lo_open = true, .hi = 1000,
         .bad = "expected a number in (0, 1000], got '%s'",
         .help = "playback speed factor (default 1; 0 < X <= 1000)"},
        {"--loop", NULL, CLI_FLAG, &o->loop,
         .help = "start again after the last frame until Ctrl-C"},
        {"--subject", "NAME", CLI_LIST, o->subjects, .count = &o->nsel, .max_count = MAX_SEL,
         .help = "only this subject (repeatable; default every subject)"},
        {"--start", "F", CLI_LONG, &o->start, .min = 0, .max = (long)UINT32_MAX, .bad = bad_frame,
         .help = "first file frame number to send (default the file's first)"},
        {"--end", "F", CLI_LONG, &o->end, .min = 0, .max = (long)UINT32_MAX, .bad = bad_frame,
         .help = "last file frame number to send (default the file's last)"},
        {"--rate-hz", "R", CLI_DOUBLE, &o->rate, .lo = 0, .lo_open = true,
         .hi = PROTO_INGEST_RATE_MAX, .bad = bad_rate,
         .help = "override the recorded frame rate (Hz)"},
        {"--session", "ID", CLI_CUSTOM, &o->session, .parse = parse_session,
         .bad = "expected a nonzero 64-bit number, got '%s'",
         .help = "session id (decimal or 0x hex, nonzero; default random)"},
        {"--mtu", "N", CLI_LONG, &o->mtu, .min = 64, .max = PROTO_INGEST_DGRAM_MAX, .bad = bad_mtu,
         .help = "largest datagram, 64..1200 bytes (default 1200)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet,
         .help = "no progress lines (the summary is still printed)"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap replay",
        .header = "usage: bonecap replay TRIAL.c3d|TRIAL.trc --to HOST:PORT [options]\n",
        CLI_OPTS(opts),
        .pos = {&o->trial},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->trial || !o->to) {
        if (!o->trial)
            fprintf(stderr, "bonecap replay: no recording given\n");
        else
            fprintf(stderr, "bonecap replay: --to HOST:PORT is required\n");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    if (o->start > o->end) {
        fprintf(stderr, "bonecap replay: --start %ld is after --end %ld\n", o->start, o->end);
        return CLI_EUSAGE;
    }
    return 0;
}

/* ---- layout: which trial points go out, grouped by subject ---- */

typedef struct replay_subject {
    char name[PROTO_INGEST_NAME_MAX + 1];
    const char *prefix; /* trial->subjects[] value these points carry */
    size_t first, n;    /* into the point map */
} replay_subject;

typedef struct replay_layout {
    size_t nsubjects;
    replay_subject *subjects;
    size_t nmarkers;
    size_t *points; /* trial point index of each sent marker, subject by subject */
    size_t nunlabelled;
    size_t *unlabelled; /* trial point index of each "*NN" point */
} replay_layout;

static void layout_fini(replay_layout *l)
{
    free(l->subjects);
    free(l->points);
    free(l->unlabelled);
    memset(l, 0, sizeof *l);
}

/* Name for the points without a label prefix: the one SUBJECTS:NAMES entry
 * that is not also a prefix (Nexus without prefixes, bonecap synth), else
 * the file name without directory and extension. */
static void unprefixed_name(const proto_trial *t, const char *path, char *out, size_t size)
{
    for (size_t s = 0; s < t->nsubjects; s++) {
        bool used = false;
        for (size_t p = 0; p < t->npoints && !used; p++)
            used = !strcmp(t->subjects[p], t->subject_names[s]);
        if (!used && t->subject_names[s][0]) {
            snprintf(out, size, "%s", t->subject_names[s]);
            return;
        }
    }
    const char *b = strrchr(path, '/');
    b = b ? b + 1 : path;
    size_t n = strcspn(b, ".");
    if (n == 0) {
        snprintf(out, size, "subject");
        return;
    }
    if (n >= size)
        n = size - 1;
    memcpy(out, b, n);
    out[n] = 0;
}

static bool is_unlabelled(const proto_trial *t, size_t p)
{
    return t->kinds[p] == PROTO_POINT_OTHER && t->names[p][0] == '*';
}

static bool name_ok(const char *s)
{
    size_t n = strlen(s);
    return n >= 1 && n <= PROTO_INGEST_NAME_MAX && proto_ingest_text_valid((const uint8_t *)s, n);
}

static int layout_build(const proto_trial *t, const replay_opts *o, replay_layout *l)
{
    memset(l, 0, sizeof *l);
    size_t np = t->npoints;
    l->subjects = calloc(np + 1, sizeof *l->subjects);
    l->points = calloc(np + 1, sizeof *l->points);
    l->unlabelled = calloc(np + 1, sizeof *l->unlabelled);
    if (!l->subjects || !l->points || !l->unlabelled) {
        fprintf(stderr, "bonecap replay: out of memory\n");
        goto fail;
    }
    /* Subjects in order of first appearance of their prefix. */
    for (size_t p = 0; p < np; p++) {
        if (is_unlabelled(t, p)) {
            l->unlabelled[l->nunlabelled++] = p;
            continue;
        }
        if (t->kinds[p] != PROTO_POINT_MARKER)
            continue;
        size_t s;
        for (s = 0; s < l->nsubjects; s++)
            if (!strcmp(l->subjects[s].prefix, t->subjects[p]))
                break;
        if (s == l->nsubjects) {
            replay_subject *rs = &l->subjects[l->nsubjects++];
            rs->prefix = t->subjects[p];
            if (rs->prefix[0])
                snprintf(rs->name, sizeof rs->name, "%s", rs->prefix);
            else
                unprefixed_name(t, o->trial, rs->name, sizeof rs->name);
        }
    }
    /* Keep the selected ones, then list each one's markers. */
    if (o->nsel) {
        for (size_t k = 0; k < o->nsel; k++) {
            bool found = false;
            for (size_t s = 0; s < l->nsubjects && !found; s++)
                found = !strcmp(l->subjects[s].name, o->subjects[k]);
            if (!found) {
                fprintf(stderr, "bonecap replay: %s: no subject '%s' (the file has:", o->trial,
                        o->subjects[k]);
                for (size_t s = 0; s < l->nsubjects; s++)
                    fprintf(stderr, " %s", l->subjects[s].name);
                fprintf(stderr, "%s)\n", l->nsubjects ? "" : " none");
                goto fail;
            }
        }
        size_t w = 0;
        for (size_t s = 0; s < l->nsubjects; s++) {
            bool keep = false;
            for (size_t k = 0; k < o->nsel && !keep; k++)
                keep = !strcmp(l->subjects[s].name, o->subjects[k]);
            if (keep)
                l->subjects[w++] = l->subjects[s];
        }
        l->nsubjects = w;
        l->nunlabelled = 0; /* unlabelled markers belong to no chosen subject */
    }
    for (size_t s = 0; s < l->nsubjects; s++) {
        replay_subject *rs = &l->subjects[s];
        if (!name_ok(rs->name)) {
            fprintf(stderr,
                    "bonecap replay: %s: subject name '%s' cannot be sent (1..%d bytes of text)\n",
                    o->trial, rs->name, PROTO_INGEST_NAME_MAX);
            goto fail;
        }
        rs->first = l->nmarkers;
        for (size_t p = 0; p < np; p++) {
            if (t->kinds[p] != PROTO_POINT_MARKER || is_unlabelled(t, p) ||
                strcmp(t->subjects[p], rs->prefix))
                continue;
            if (!name_ok(t->names[p])) {
                fprintf(
                    stderr,
                    "bonecap replay: %s: marker label '%s' cannot be sent (1..%d bytes of text)\n",
                    o->trial, t->labels[p], PROTO_INGEST_NAME_MAX);
                goto fail;
            }
            bool dup = false;
            for (size_t q = rs->first; q < l->nmarkers && !dup; q++)
                dup = !strcmp(t->names[l->points[q]], t->names[p]);
            if (dup) /* the protocol wants unique names; the first one wins */
                continue;
            l->points[l->nmarkers++] = p;
        }
        rs->n = l->nmarkers - rs->first;
        if (rs->n > PROTO_INGEST_MARKERS_MAX) {
            fprintf(stderr,
                    "bonecap replay: %s: subject %s has %zu markers, the protocol carries %d\n",
                    o->trial, rs->name, rs->n, PROTO_INGEST_MARKERS_MAX);
            goto fail;
        }
    }
    if (l->nsubjects > PROTO_INGEST_SUBJECTS_MAX) {
        fprintf(stderr, "bonecap replay: %s: %zu subjects, the protocol carries %d\n", o->trial,
                l->nsubjects, PROTO_INGEST_SUBJECTS_MAX);
        goto fail;
    }
    if (l->nunlabelled > PROTO_INGEST_UNLABELLED_MAX)
        l->nunlabelled = PROTO_INGEST_UNLABELLED_MAX;
    if (l->nmarkers == 0) {
        fprintf(stderr, "bonecap replay: %s: no labelled markers to send\n", o->trial);
        goto fail;
    }
    return 0;
fail:
    layout_fini(l);
    return -1;
}

/* FNV-1a over every subject and marker name: the same file and selection
 * give the same layout id, a different one (almost surely) another. */
static uint32_t layout_id(const proto_ingest_layout *d)
{
    uint32_t h = 2166136261u;
    for (size_t i = 0; i < d->nsubjects; i++) {
        for (const char *c = d->subjects[i].name; *c; c++)
            h = (h ^ (uint8_t)*c) * 16777619u;
        h = (h ^ 0xffu) * 16777619u;
        for (size_t m = 0; m < d->subjects[i].nmarkers; m++) {
            for (const char *c = d->markers[d->subjects[i].first_marker + m]; *c; c++)
                h = (h ^ (uint8_t)*c) * 16777619u;
            h = (h ^ 0xfeu) * 16777619u;
        }
    }
    return h ? h : 1;
}

/* ---- timecode ---- */

/* The timecode standard a capture rate is counted in: 30 fps when the rate
 * is a multiple of 30 (60, 120, 240 Hz), 25 for multiples of 25 (50, 100,
 * 200, 250 Hz), 24 for multiples of 24, else 30 (frames then carry
 * subframes at the nearest count). */
static int tc_standard(double rate)
{
    double r = round(rate);
    if (fabs(rate - r) < 1e-6 && r >= 1) {
        long ir = (long)r;
        if (ir % 30 == 0)
            return PROTO_TC_30;
        if (ir % 25 == 0)
            return PROTO_TC_25;
        if (ir % 24 == 0)
            return PROTO_TC_24;
    }
    return PROTO_TC_30;
}

/* Timecode of the frame n frames after the file's first frame (time 0), at
 * the capture rate: hh:mm:ss:ff of fps-frames plus the capture frame's index
 * within its timecode frame as subframe. Hours wrap at 24. */
static void make_timecode(long n, double rate, int standard, proto_ingest_timecode *tc)
{
    int fps = proto_ingest_tc_fps(standard);
    memset(tc, 0, sizeof *tc);
    if (fps <= 0 || n < 0)
        return;
    double t_frames = (double)n * fps / rate; /* timecode frames since 0 */
    long tcf = (long)floor(t_frames + 1e-9);
    long sub = 0;
    long maxsub = rate > fps ? (long)ceil(rate / fps - 1e-9) - 1 : 0;
    if (rate > fps) {
        /* capture frames before this timecode frame began */
        long first_in = (long)ceil((double)tcf * rate / fps - 1e-9);
        sub = n - first_in;
        if (sub < 0)
            sub = 0;
        if (sub > maxsub)
            sub = maxsub;
    }
    long secs = tcf / fps;
    tc->frames = (uint8_t)(tcf % fps);
    tc->seconds = (uint8_t)(secs % 60);
    tc->minutes = (uint8_t)((secs / 60) % 60);
    tc->hours = (uint8_t)((secs / 3600) % 24);
    tc->subframe = (uint16_t)sub;
    tc->standard = (uint8_t)standard;
}

/* ---- sending ---- */

typedef struct replay_tx {
    int fd;
    uint64_t datagrams, bytes, errors;
    int first_errno;
} replay_tx;

static int emit_cb(const uint8_t *dgram, size_t len, void *arg)
{
    replay_tx *tx = arg;
    ssize_t r;
    do
        r = send(tx->fd, dgram, len, 0);
    while (r < 0 && errno == EINTR);
    if (r < 0) {
        /* A receiver that is not up yet (ICMP port unreachable comes back as
         * ECONNREFUSED) or a full socket buffer must not stop a live feed:
         * count it and go on, as a mocap system would. */
        if (!tx->errors)
            tx->first_errno = errno;
        tx->errors++;
        return 0;
    }
    tx->datagrams++;
    tx->bytes += len;
    return 0;
}

static int udp_open(const replay_opts *o)
{
    struct addrinfo hints, *res = NULL;
    memset(&hints, 0, sizeof hints);
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_DGRAM;
    int g = getaddrinfo(o->host, o->port, &hints, &res);
    if (g != 0) {
        fprintf(stderr, "bonecap replay: --to %s: %s\n", o->to, gai_strerror(g));
        return -1;
    }
    int fd = -1, e = 0;
    for (struct addrinfo *ai = res; ai && fd < 0; ai = ai->ai_next) {
        fd = socket(ai->ai_family, ai->ai_socktype | SOCK_CLOEXEC, ai->ai_protocol);
        if (fd >= 0 && connect(fd, ai->ai_addr, ai->ai_addrlen) != 0) {
            e = errno;
            close(fd);
            fd = -1;
        } else if (fd < 0) {
            e = errno;
        }
    }
    freeaddrinfo(res);
    if (fd < 0)
        fprintf(stderr, "bonecap replay: --to %s: %s\n", o->to, strerror(e));
    return fd;
}

static uint64_t random_session(void)
{
    uint64_t s = 0;
    while (s == 0)
        if (getentropy(&s, sizeof s) != 0)
            s = (uint64_t)cli_real_ns() ^ ((uint64_t)getpid() << 32);
    return s;
}

int cmd_replay(int argc, char **argv)
{
    replay_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;

    int rc = 1, fd = -1;
    proto_trial *t = NULL;
    replay_layout rl;
    memset(&rl, 0, sizeof rl);
    proto_ingest_layout *desc = NULL;
    proto_ingest_frame *fr = NULL;
    uint8_t *dbuf = NULL, *fbuf = NULL;
    cli_pacer *pacer = NULL;
    struct sigaction old_int, old_term;
    bool handlers = false;

    if (cli_load_trial(o.trial, 0, &t) != 0)
        goto fail;
    double rate = o.rate > 0 ? o.rate : t->rate;
    if (!isfinite(rate) || rate <= 0 || rate > PROTO_INGEST_RATE_MAX) {
        fprintf(stderr, "bonecap replay: %s: frame rate %g Hz cannot be replayed (use --rate-hz)\n",
                o.trial, rate);
        goto fail;
    }
    long first = t->first_frame, last = first + (long)t->nframes - 1;
    if (t->nframes == 0) {
        fprintf(stderr, "bonecap replay: %s: no frames\n", o.trial);
        goto fail;
    }
    if (first < 0 || last > (long)UINT32_MAX) {
        fprintf(stderr,
                "bonecap replay: %s: frame numbers %ld:%ld do not fit the protocol's 32 bits\n",
                o.trial, first, last);
        goto fail;
    }
    if (o.start > last || o.end < first) {
        fprintf(stderr, "bonecap replay: %s: frames %ld:%ld are outside the file's %ld:%ld\n",
                o.trial, o.start < first ? first : o.start, o.end > last ? last : o.end, first,
                last);
        goto fail;
    }
    size_t i0, i1;
    if (cli_frame_indices(t, o.start, o.end, &i0, &i1) != 0)
        goto fail;
    if (layout_build(t, &o, &rl) != 0)
        goto fail;

    /* Description and frame structures, sized once. */
    desc = proto_ingest_layout_new(rl.nsubjects, rl.nmarkers);
    fr = proto_ingest_frame_new(rl.nsubjects, rl.nmarkers, rl.nunlabelled);
    pacer = malloc(sizeof *pacer);
    if (!desc || !fr || !pacer) {
        fprintf(stderr, "bonecap replay: out of memory\n");
        goto fail;
    }
    for (size_t s = 0; s < rl.nsubjects; s++) {
        proto_ingest_subject_desc *sd = &desc->subjects[s];
        snprintf(sd->name, sizeof sd->name, "%s", rl.subjects[s].name);
        sd->first_marker = rl.subjects[s].first;
        sd->nmarkers = rl.subjects[s].n;
        for (size_t m = 0; m < rl.subjects[s].n; m++)
            snprintf(desc->markers[sd->first_marker + m], sizeof desc->markers[0], "%s",
                     t->names[rl.points[sd->first_marker + m]]);
    }
    desc->nsubjects = rl.nsubjects;
    desc->nmarkers = rl.nmarkers;
    desc->layout_id = layout_id(desc);

    proto_error perr;
    memset(&perr, 0, sizeof perr);
    int dlen = proto_ingest_desc_encode(desc, NULL, 0, &perr);
    if (dlen < 0 || !(dbuf = malloc((size_t)dlen + 1)) ||
        proto_ingest_desc_encode(desc, dbuf, (size_t)dlen, &perr) != dlen) {
        fprintf(stderr, "bonecap replay: %s: cannot encode the description: %s\n", o.trial,
                perr.msg[0] ? perr.msg : proto_strerror(dlen < 0 ? dlen : PROTO_ENOMEM));
        goto fail;
    }
    if ((size_t)dlen > PROTO_INGEST_MSG_MAX) {
        fprintf(stderr, "bonecap replay: %s: description is %d bytes, over the protocol's %d\n",
                o.trial, dlen, PROTO_INGEST_MSG_MAX);
        goto fail;
    }

    fr->layout_id = desc->layout_id;
    fr->rate = rate;
    fr->nstages = 0;
    fr->nsubjects = rl.nsubjects;
    for (size_t s = 0; s < rl.nsubjects; s++) {
        fr->subjects[s].first_marker = rl.subjects[s].first;
        fr->subjects[s].nmarkers = rl.subjects[s].n;
    }
    fr->nmarkers = rl.nmarkers;
    /* Largest frame: every unlabelled point visible. Coordinates of 0 are
     * valid, so encoding the empty frame at full counts gives the size. */
    fr->nunlabelled = rl.nunlabelled;
    for (size_t m = 0; m < rl.nmarkers; m++)
        fr->markers[m] = (proto_ingest_marker){0, 0, 0, 0};
    for (size_t u = 0; u < rl.nunlabelled; u++)
        fr->unlabelled[u] = (proto_ingest_point){0, 0, 0};
    int tcstd = tc_standard(rate);
    make_timecode(0, rate, tcstd, &fr->tc);
    fr->frame_number = (uint32_t)first;
    fr->capture_ns = 1;
    int fmax = proto_ingest_frame_encode(fr, NULL, 0, &perr);
    if (fmax < 0 || !(fbuf = malloc((size_t)fmax + 1))) {
        fprintf(stderr, "bonecap replay: %s: cannot encode frames: %s\n", o.trial,
                perr.msg[0] ? perr.msg : proto_strerror(fmax < 0 ? fmax : PROTO_ENOMEM));
        goto fail;
    }
    if ((size_t)fmax > PROTO_INGEST_MSG_MAX) {
        fprintf(stderr,
                "bonecap replay: %s: a frame is %d bytes, over the protocol's %d (use --subject)\n",
                o.trial, fmax, PROTO_INGEST_MSG_MAX);
        goto fail;
    }

    if ((fd = udp_open(&o)) < 0)
        goto fail;
    uint64_t session = o.session ? o.session : random_session();
    double hz = rate * o.speed;
    /* 20 ms lead: the first deadline is not already behind us. */
    if (cli_pacer_init(pacer, hz, 20000000) != 0) {
        fprintf(stderr, "bonecap replay: cannot pace at %g Hz\n", hz);
        goto fail;
    }

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    stop_flag = 0;
    sigaction(SIGINT, &sa, &old_int);
    sigaction(SIGTERM, &sa, &old_term);
    handlers = true;

    size_t n = i1 - i0 + 1;
    if (!o.quiet) {
        fprintf(stderr, "bonecap replay: %s: %zu frames (%ld:%ld) at %g Hz x %g, subject%s",
                o.trial, n, first + (long)i0, first + (long)i1, rate, o.speed,
                rl.nsubjects == 1 ? "" : "s");
        for (size_t s = 0; s < rl.nsubjects; s++)
            fprintf(stderr, "%s %s (%zu)", s ? "," : "", rl.subjects[s].name, rl.subjects[s].n);
        fprintf(stderr, ", %zu unlabelled, session %016llx -> %s\n", rl.nunlabelled,
                (unsigned long long)session, o.to);
    }

    replay_tx tx = {fd, 0, 0, 0, 0};
    uint32_t seq = 0;
    uint64_t sent = 0, loops = 0, desc_sent = 0, fragmented = 0;
    int64_t last_desc = INT64_MIN / 2, t_start = 0, last_report = 0;
    uint64_t sent_at_report = 0;
    bool send_failed = false;

    for (;;) {
        for (size_t f = i0; f <= i1 && !stop_flag; f++) {
            /* Fill and encode before sleeping: the deadline then costs only
             * the capture stamp and the send. */
            for (size_t m = 0; m < rl.nmarkers; m++) {
                const float *c = proto_trial_xyz(t, f, rl.points[m]);
                proto_ingest_marker *mk = &fr->markers[m];
                if (isnan(c[0]) || isnan(c[1]) || isnan(c[2]) ||
                    fabsf(c[0]) > PROTO_INGEST_COORD_MAX || fabsf(c[1]) > PROTO_INGEST_COORD_MAX ||
                    fabsf(c[2]) > PROTO_INGEST_COORD_MAX) {
                    *mk = (proto_ingest_marker){0, 0, 0, PROTO_MARKER_OCCLUDED};
                } else {
                    *mk = (proto_ingest_marker){c[0], c[1], c[2], 0};
                }
            }
            size_t nu = 0;
            for (size_t u = 0; u < rl.nunlabelled; u++) {
                const float *c = proto_trial_xyz(t, f, rl.unlabelled[u]);
                if (isfinite(c[0]) && isfinite(c[1]) && isfinite(c[2]) &&
                    fabsf(c[0]) <= PROTO_INGEST_COORD_MAX &&
                    fabsf(c[1]) <= PROTO_INGEST_COORD_MAX && fabsf(c[2]) <= PROTO_INGEST_COORD_MAX)
                    fr->unlabelled[nu++] = (proto_ingest_point){c[0], c[1], c[2]};
            }
            fr->nunlabelled = nu;
            long num = first + (long)f;
            fr->frame_number = (uint32_t)num;
            make_timecode(num - first, rate, tcstd, &fr->tc);

            bool intr;
            int64_t deadline;
            do
                deadline = cli_pacer_wait(pacer, &intr);
            while (intr && !stop_flag);
            if (stop_flag)
                break;

            int64_t now = cli_mono_ns();
            if (sent == 0) {
                t_start = deadline; /* the rate is measured from the first deadline */
                last_report = now;
            }
            if (now - last_desc >= 1000000000) {
                int r = proto_ingest_fragment(PROTO_INGEST_T_DESC, session, seq++, dbuf,
                                              (size_t)dlen, (size_t)o.mtu, emit_cb, &tx);
                if (r < 0) {
                    fprintf(stderr, "bonecap replay: cannot fragment the description: %s\n",
                            proto_strerror(r));
                    send_failed = true;
                    break;
                }
                desc_sent++;
                last_desc = now;
            }
            fr->capture_ns = (uint64_t)cli_real_ns();
            int len = proto_ingest_frame_encode(fr, fbuf, (size_t)fmax, &perr);
            if (len < 0) {
                fprintf(stderr, "bonecap replay: frame %ld: cannot encode: %s\n", num,
                        perr.msg[0] ? perr.msg : proto_strerror(len));
                send_failed = true;
                break;
            }
            int64_t t_send = cli_mono_ns();
            int r = proto_ingest_fragment(PROTO_INGEST_T_FRAME, session, seq++, fbuf, (size_t)len,
                                          (size_t)o.mtu, emit_cb, &tx);
            if (r < 0) {
                fprintf(stderr, "bonecap replay: frame %ld: cannot fragment: %s\n", num,
                        proto_strerror(r));
                send_failed = true;
                break;
            }
            if (r > 1)
                fragmented++;
            cli_pacer_record(pacer, deadline, t_send);
            sent++;

            if (!o.quiet && t_send - last_report >= 1000000000) {
                double dt = (double)(t_send - last_report) / 1e9;
                fprintf(stderr,
                        "bonecap replay: frame %ld, %llu sent (loop %llu), %.1f fr/s (target "
                        "%.1f), late %llu%s\n",
                        num, (unsigned long long)sent, (unsigned long long)loops + 1,
                        (double)(sent - sent_at_report) / dt, hz, (unsigned long long)pacer->late,
                        tx.errors ? ", send errors" : "");
                last_report = t_send;
                sent_at_report = sent;
            }
        }
        if (stop_flag || send_failed)
            break;
        loops++;
        if (!o.loop)
            break;
    }
    int64_t t_end = cli_mono_ns();

    double secs = sent > 1 ? (double)(t_end - t_start) / 1e9 : 0;
    double achieved = sent > 1 ? (double)(sent - 1) * 1e9 / (double)(t_end - t_start) : 0;
    cli_pacer_stats st;
    cli_pacer_stats_get(pacer, &st);
    fprintf(
        stderr,
        "bonecap replay: %llu frames (%llu full loop%s) to %s in %.3f s: %.2f fr/s (target %.2f),"
        " %llu datagrams, %llu descriptions, %llu fragmented frames, %llu late\n",
        (unsigned long long)sent, (unsigned long long)loops, loops == 1 ? "" : "s", o.to, secs,
        achieved, hz, (unsigned long long)tx.datagrams, (unsigned long long)desc_sent,
        (unsigned long long)fragmented, (unsigned long long)st.late);
    fprintf(
        stderr,
        "bonecap replay: pacing jitter (send - deadline): mean %.1f us, p50 %.0f us, p99 %.0f us,"
        " max %.1f us\n",
        st.mean_us, st.p50_us, st.p99_us, st.max_us);
    if (tx.errors)
        fprintf(stderr, "bonecap replay: %llu datagrams not sent to %s (first error: %s)\n",
                (unsigned long long)tx.errors, o.to, strerror(tx.first_errno));
    printf("BENCH replay_frames %llu frames\n", (unsigned long long)sent);
    printf("BENCH replay_rate_hz %.3f Hz\n", achieved);
    printf("BENCH replay_jitter_us_mean %.1f us\n", st.mean_us);
    printf("BENCH replay_jitter_us_p50 %.0f us\n", st.p50_us);
    printf("BENCH replay_jitter_us_p99 %.0f us\n", st.p99_us);
    printf("BENCH replay_jitter_us_max %.1f us\n", st.max_us);
    printf("BENCH replay_late_frames %llu frames\n", (unsigned long long)st.late);
    if (fflush(stdout) != 0) {
        fprintf(stderr, "bonecap replay: write error on stdout\n");
        goto fail;
    }
    rc = send_failed ? 1 : 0;

fail:
    if (handlers) {
        sigaction(SIGINT, &old_int, NULL);
        sigaction(SIGTERM, &old_term, NULL);
    }
    if (fd >= 0)
        close(fd);
    free(pacer);
    free(fbuf);
    free(dbuf);
    proto_ingest_frame_free(fr);
    proto_ingest_layout_free(desc);
    layout_fini(&rl);
    proto_trial_free(t);
    return rc;
}
