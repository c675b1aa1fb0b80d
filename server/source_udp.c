/* source_udp.c - UDP ingest (protocol/ingest.h datagrams).
 *
 * DESIGN. One uv_udp_t opened with UV_UDP_RECVMMSG receives in batches: the
 * alloc_cb lends one buffer of batch x 64 KiB (libuv's recvmmsg chunk) from
 * a pool sized at startup; recv_cb is called once per datagram with
 * UV_UDP_MMSG_CHUNK and finally with UV_UDP_MMSG_FREE (or nread == 0 and
 * no address) to hand the buffer back. Each datagram is decoded at once on
 * the loop thread, so buffers return within the batch.
 *
 * Per sender address (a small table) the source keeps a reassembler, a sequence tracker and the last description,
 * with index maps from description markers to (subject, marker) of the
 * served skeleton computed when a description or the skeleton changes. A
 * frame then costs one pass over its markers writing into the slot; no
 * names are looked up and nothing is allocated.
 *
 * A new address takes a free entry, or the entry of the sender quiet the
 * longest if that one has been quiet for UDP_SENDER_IDLE_NS. Otherwise its
 * datagram is dropped and counted (senders_refused): datagrams from many
 * (possibly spoofed) addresses must not reset the reassembly and layout of
 * a sender that is still streaming.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/ingest.h"
#include "protocol/stream.h"
#include "server/log.h"
#include "server/source.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

#define UDP_CHUNK (64 * 1024) /* libuv's recvmmsg chunk size */
#define UDP_SENDERS 4
#define UDP_SENDER_IDLE_NS 2000000000ull /* quiet this long before a new address may evict */
#define UDP_MAX_SUBJECTS 64
#define UDP_MAX_MARKERS 4096
#define UDP_MAX_UNLAB 4096

typedef struct udp_sender {
    bool used;
    struct sockaddr_storage addr;
    uint64_t last_seen; /* CLOCK_MONOTONIC ns */
    proto_reasm *reasm;
    proto_seqtrack seq;
    proto_ingest_layout *layout;
    bool have_layout;
    uint64_t layout_session;
    int32_t *marker_map; /* [UDP_MAX_MARKERS]: (subject << 16 | marker) or -1 */
    int32_t subject_map[UDP_MAX_SUBJECTS];
    bool have_first;
    uint32_t first_frame;
    uint64_t session;
} udp_sender;

typedef struct udp_source {
    srv_source base;
    uv_udp_t udp;
    bool udp_init;
    size_t nbuf, buf_len;
    char **bufs; /* pool [nbuf] */
    char **free_bufs;
    size_t nfree;
    udp_sender senders[UDP_SENDERS];
    proto_ingest_layout *scratch; /* a description being decoded */
    proto_ingest_frame *frame;    /* the frame being decoded */
    const srv_skeleton *sk;
    char addr_text[80];
    uint64_t descriptions, frames, late_log, err_log, refused_log;
    uint64_t senders_refused; /* datagrams from a new address with the table busy */
    void (*done)(srv_source *s);
} udp_source;

static void free_all(udp_source *us)
{
    for (size_t i = 0; i < UDP_SENDERS; i++) {
        proto_reasm_free(us->senders[i].reasm);
        proto_ingest_layout_free(us->senders[i].layout);
        free(us->senders[i].marker_map);
    }
    for (size_t i = 0; i < us->nbuf; i++)
        free(us->bufs[i]);
    free(us->bufs);
    free(us->free_bufs);
    proto_ingest_layout_free(us->scratch);
    proto_ingest_frame_free(us->frame);
    free(us);
}

/* Index maps of one sender against the current skeleton. Not per frame. */
static void remap(udp_source *us, udp_sender *snd)
{
    const proto_ingest_layout *l = snd->layout;
    for (size_t i = 0; i < UDP_MAX_SUBJECTS; i++)
        snd->subject_map[i] = -1;
    if (!snd->have_layout || !us->sk)
        return;
    for (size_t ls = 0; ls < l->nsubjects; ls++) {
        const proto_ingest_subject_desc *sd = &l->subjects[ls];
        int32_t s = -1;
        for (size_t k = 0; k < us->sk->nsubjects; k++)
            if (!strcmp(us->sk->subjects[k].name, sd->name))
                s = (int32_t)k;
        snd->subject_map[ls] = s;
        for (size_t m = 0; m < sd->nmarkers; m++) {
            size_t gi = sd->first_marker + m;
            snd->marker_map[gi] = -1;
            if (s < 0)
                continue;
            const solver_subject *model = us->sk->subjects[s].model;
            const char *name = l->markers[gi];
            int idx = solver_subject_marker_find(model, name);
            const char *colon = strchr(name, ':');
            if (idx < 0 && colon)
                idx = solver_subject_marker_find(model, colon + 1);
            if (idx >= 0 && idx < 0xffff)
                snd->marker_map[gi] = (s << 16) | idx;
        }
    }
}

static void udp_skeleton(srv_source *s, const srv_skeleton *sk)
{
    udp_source *us = (udp_source *)s;
    us->sk = sk;
    for (size_t i = 0; i < UDP_SENDERS; i++)
        if (us->senders[i].used)
            remap(us, &us->senders[i]);
}

static bool same_addr(const struct sockaddr *a, const struct sockaddr_storage *b)
{
    if (a->sa_family != b->ss_family)
        return false;
    if (a->sa_family == AF_INET)
        return !memcmp(a, b, sizeof(struct sockaddr_in));
    return !memcmp(a, b, sizeof(struct sockaddr_in6));
}

/* The entry of addr: its own, a free one, or that of a sender quiet for
 * UDP_SENDER_IDLE_NS. NULL when every entry belongs to a recent sender. */
static udp_sender *sender_for(udp_source *us, const struct sockaddr *addr, uint64_t now_mono)
{
    udp_sender *lru = &us->senders[0];
    for (size_t i = 0; i < UDP_SENDERS; i++) {
        udp_sender *s = &us->senders[i];
        if (s->used && same_addr(addr, &s->addr))
            return s;
        if (!s->used || (lru->used && s->last_seen < lru->last_seen))
            lru = s;
    }
    if (lru->used && now_mono - lru->last_seen < UDP_SENDER_IDLE_NS)
        return NULL;
    lru->used = true;
    memset(&lru->addr, 0, sizeof lru->addr);
    memcpy(&lru->addr, addr,
           addr->sa_family == AF_INET ? sizeof(struct sockaddr_in) : sizeof(struct sockaddr_in6));
    proto_reasm_reset(lru->reasm);
    proto_seqtrack_init(&lru->seq);
    lru->have_layout = false;
    lru->have_first = false;
    return lru;
}

static uint8_t tc_std(uint8_t p)
{
    switch (p) {
    case PROTO_TC_NONE: return SRV_TC_NONE;
    case PROTO_TC_24: return SRV_TC_24;
    case PROTO_TC_25: return SRV_TC_25;
    case PROTO_TC_2997DF: return SRV_TC_30DF;
    case PROTO_TC_30: return SRV_TC_30;
    default: return SRV_TC_OTHER;
    }
}

static void on_frame(udp_source *us, udp_sender *snd, const proto_ingest_msg *msg, uint64_t now,
                     uint64_t now_mono)
{
    srv_daemon *d = us->base.daemon;
    srv_source_stats *st = srv_daemon_source_stats(d);
    proto_ingest_frame *fr = us->frame;
    proto_error err;
    if (proto_ingest_frame_decode(msg->payload, msg->len, fr, &err)) {
        srv_counter_add(&st->malformed, 1);
        if (srv_log_every(&us->err_log, 1000000000u))
            srv_log_warn("ingest", "frame rejected at byte %ld: %s", (long)err.offset, err.msg);
        return;
    }
    srv_counter_add(&st->frames_received, 1);
    us->frames++;
    if (!snd->have_layout || snd->layout_session != msg->session ||
        proto_ingest_frame_matches(fr, snd->layout, NULL)) {
        srv_counter_add(&st->no_layout, 1);
        return;
    }
    srv_frame *f = srv_daemon_frame_acquire(d);
    if (!f)
        return;
    if (!snd->have_first || snd->session != msg->session) {
        snd->have_first = true;
        snd->first_frame = fr->frame_number;
        snd->session = msg->session;
    }
    srv_frame_hdr *h = srv_frame_header(f);
    h->session_id = msg->session;
    h->frame = fr->frame_number;
    h->rate = fr->rate;
    h->tc_h = fr->tc.hours;
    h->tc_m = fr->tc.minutes;
    h->tc_s = fr->tc.seconds;
    h->tc_f = fr->tc.frames;
    h->tc_sub = fr->tc.subframe;
    h->tc_std = tc_std(fr->tc.standard);
    if (fr->tc.standard != PROTO_TC_NONE) {
        /* The sender's SMPTE timecode; ';' before the frames marks
         * drop-frame, and ".s" the capture within the timecode frame when
         * the capture rate is above the timecode rate (docs/stream.md). */
        char sep = fr->tc.standard == PROTO_TC_2997DF ? ';' : ':';
        int fps = proto_ingest_tc_fps(fr->tc.standard);
        if (fps > 0 && fr->rate > fps + 0.5)
            snprintf(h->timecode, sizeof h->timecode, "%02u:%02u:%02u%c%02u.%u",
                     fr->tc.hours % 100u, fr->tc.minutes % 100u, fr->tc.seconds % 100u, sep,
                     fr->tc.frames % 100u, fr->tc.subframe % 1000u);
        else
            snprintf(h->timecode, sizeof h->timecode, "%02u:%02u:%02u%c%02u", fr->tc.hours % 100u,
                     fr->tc.minutes % 100u, fr->tc.seconds % 100u, sep, fr->tc.frames % 100u);
    } else
        proto_timecode((long)fr->frame_number, (long)snd->first_frame, fr->rate, h->timecode);
    h->capture_ns = fr->capture_ns ? fr->capture_ns : now;
    h->recv_ns = now;
    h->recv_mono = now_mono;
    for (size_t ls = 0; ls < fr->nsubjects && ls < UDP_MAX_SUBJECTS; ls++) {
        int32_t s = snd->subject_map[ls];
        if (s < 0)
            continue;
        srv_frame_set_present(f, (size_t)s, true);
        double *xyz = srv_frame_markers(f, (size_t)s);
        const proto_ingest_subject_frame *sf = &fr->subjects[ls];
        size_t first_desc = snd->layout->subjects[ls].first_marker;
        for (size_t m = 0; m < sf->nmarkers; m++) {
            int32_t code = snd->marker_map[first_desc + m];
            const proto_ingest_marker *mk = &fr->markers[sf->first_marker + m];
            if (code < 0 || (mk->flags & PROTO_MARKER_OCCLUDED))
                continue;
            double *o = xyz + 3 * (size_t)(code & 0xffff);
            o[0] = mk->x;
            o[1] = mk->y;
            o[2] = mk->z;
        }
    }
    srv_daemon_frame_submit(d, f);
}

static void on_desc(udp_source *us, udp_sender *snd, const proto_ingest_msg *msg)
{
    proto_error err;
    srv_source_stats *st = srv_daemon_source_stats(us->base.daemon);
    if (proto_ingest_desc_decode(msg->payload, msg->len, us->scratch, &err)) {
        srv_counter_add(&st->malformed, 1);
        if (srv_log_every(&us->err_log, 1000000000u))
            srv_log_warn("ingest", "description rejected at byte %ld: %s", (long)err.offset,
                         err.msg);
        return;
    }
    us->descriptions++;
    if (snd->have_layout && snd->layout_session == msg->session &&
        snd->layout->layout_id == us->scratch->layout_id)
        return; /* the periodic re-send of the layout in use */
    proto_ingest_layout *t = snd->layout;
    snd->layout = us->scratch;
    us->scratch = t;
    snd->have_layout = true;
    snd->layout_session = msg->session;
    remap(us, snd);
    size_t matched = 0;
    for (size_t i = 0; i < snd->layout->nsubjects && i < UDP_MAX_SUBJECTS; i++)
        matched += snd->subject_map[i] >= 0;
    srv_log_info("ingest", "description %u: %zu subject(s), %zu served, %zu markers",
                 snd->layout->layout_id, snd->layout->nsubjects, matched, snd->layout->nmarkers);
}

static void on_datagram(udp_source *us, const uint8_t *p, size_t len, const struct sockaddr *addr)
{
    srv_source_stats *st = srv_daemon_source_stats(us->base.daemon);
    uint64_t now = srv_now_ns(), now_mono = srv_mono_ns();
    srv_counter_add(&st->datagrams, 1);
    udp_sender *snd = sender_for(us, addr, now_mono);
    if (!snd) {
        us->senders_refused++;
        if (srv_log_every(&us->refused_log, 1000000000u))
            srv_log_warn("ingest",
                         "datagram from a new sender dropped: %d senders active "
                         "(%llu so far)",
                         UDP_SENDERS, (unsigned long long)us->senders_refused);
        return;
    }
    snd->last_seen = now_mono;
    proto_ingest_msg msg;
    proto_error err;
    int rc = proto_reasm_push(snd->reasm, p, len, &msg, &err);
    if (rc < 0) {
        srv_counter_add(&st->malformed, 1);
        if (srv_log_every(&us->err_log, 1000000000u))
            srv_log_warn("ingest", "datagram rejected at byte %ld: %s", (long)err.offset, err.msg);
        return;
    }
    if (rc == 0)
        return;
    proto_seqtrack_push(&snd->seq, msg.session, msg.seq);
    if (msg.type == PROTO_INGEST_T_DESC)
        on_desc(us, snd, &msg);
    else if (msg.type == PROTO_INGEST_T_FRAME)
        on_frame(us, snd, &msg, now, now_mono);
    else
        srv_counter_add(&st->malformed, 1); /* not for the ingest port */
}

static void alloc_cb(uv_handle_t *h, size_t suggested, uv_buf_t *buf)
{
    udp_source *us = container_of((uv_udp_t *)h, udp_source, udp);
    (void)suggested;
    if (us->nfree == 0) {
        *buf = uv_buf_init(NULL, 0);
        return;
    }
    *buf = uv_buf_init(us->free_bufs[--us->nfree], (unsigned)us->buf_len);
}

static void buf_return(udp_source *us, char *base)
{
    if (base)
        us->free_bufs[us->nfree++] = base;
}

static void recv_cb(uv_udp_t *h, ssize_t nread, const uv_buf_t *buf, const struct sockaddr *addr,
                    unsigned flags)
{
    udp_source *us = container_of(h, udp_source, udp);
    if (flags & UV_UDP_MMSG_CHUNK) {
        /* One datagram of a batch; the buffer comes back with MMSG_FREE. */
        if (nread > 0 && addr)
            on_datagram(us, (const uint8_t *)buf->base, (size_t)nread, addr);
        return;
    }
    if (flags & UV_UDP_MMSG_FREE) {
        buf_return(us, buf->base);
        return;
    }
    if (nread == UV_ENOBUFS) {
        srv_counter_add(&srv_daemon_source_stats(us->base.daemon)->no_buffer, 1);
        return;
    }
    if (nread < 0) {
        if (srv_log_every(&us->err_log, 1000000000u))
            srv_log_warn("ingest", "receive: %s", uv_strerror((int)nread));
    } else if (nread > 0 && addr) {
        on_datagram(us, (const uint8_t *)buf->base, (size_t)nread, addr);
    }
    /* nread == 0 with no address: nothing read, the buffer only comes back. */
    buf_return(us, buf->base);
}

static int udp_start(srv_source *s)
{
    udp_source *us = (udp_source *)s;
    const srv_config *cfg = srv_daemon_config(s->daemon);
    struct sockaddr_storage ss;
    int rc;
    bool v6 = strchr(cfg->ingest.host, ':') != NULL;
    if (v6)
        rc = uv_ip6_addr(cfg->ingest.host, cfg->ingest.port, (struct sockaddr_in6 *)&ss);
    else
        rc = uv_ip4_addr(cfg->ingest.host, cfg->ingest.port, (struct sockaddr_in *)&ss);
    if (rc)
        return rc;
    if ((rc = uv_udp_init_ex(srv_daemon_loop(s->daemon), &us->udp,
                             (v6 ? AF_INET6 : AF_INET) | UV_UDP_RECVMMSG)))
        return rc;
    us->udp_init = true;
    /* No SO_REUSEADDR: a second daemon on the same port must fail, not
     * share (and split) the stream. */
    if ((rc = uv_udp_bind(&us->udp, (const struct sockaddr *)&ss, 0))) {
        srv_log_error("ingest", "bind %s:%u: %s", cfg->ingest.host, cfg->ingest.port,
                      uv_strerror(rc));
        return rc;
    }
    int rcvbuf = 4 << 20;
    uv_recv_buffer_size((uv_handle_t *)&us->udp, &rcvbuf);
    if ((rc = uv_udp_recv_start(&us->udp, alloc_cb, recv_cb)))
        return rc;
    snprintf(us->addr_text, sizeof us->addr_text, "%s:%u", cfg->ingest.host, cfg->ingest.port);
    srv_log_info("ingest", "listening on udp %s (recvmmsg %s, batch %zu)", us->addr_text,
                 uv_udp_using_recvmmsg(&us->udp) ? "on" : "off", cfg->ingest_batch);
    return 0;
}

static void udp_health(srv_source *s, json_t *obj)
{
    udp_source *us = (udp_source *)s;
    json_object_set_new(obj, "kind", json_string("udp"));
    json_object_set_new(obj, "addr", json_string(us->addr_text));
    json_object_set_new(obj, "state", json_string(us->frames ? "receiving" : "listening"));
    json_object_set_new(obj, "frames", json_integer((json_int_t)us->frames));
    json_object_set_new(obj, "descriptions", json_integer((json_int_t)us->descriptions));
    json_object_set_new(obj, "senders_refused", json_integer((json_int_t)us->senders_refused));
    json_t *arr = json_array();
    for (size_t i = 0; i < UDP_SENDERS; i++) {
        udp_sender *snd = &us->senders[i];
        if (!snd->used)
            continue;
        char host[64] = "";
        int port = 0;
        if (snd->addr.ss_family == AF_INET) {
            uv_ip4_name((struct sockaddr_in *)&snd->addr, host, sizeof host);
            port = ntohs(((struct sockaddr_in *)&snd->addr)->sin_port);
        } else {
            uv_ip6_name((struct sockaddr_in6 *)&snd->addr, host, sizeof host);
            port = ntohs(((struct sockaddr_in6 *)&snd->addr)->sin6_port);
        }
        const proto_reasm_stats *rs = proto_reasm_stats_get(snd->reasm);
        json_t *o = json_object();
        char peer[96];
        snprintf(peer, sizeof peer, "%s:%d", host, port);
        json_object_set_new(o, "peer", json_string(peer));
        char sess[24];
        snprintf(sess, sizeof sess, "%016llx", (unsigned long long)snd->seq.session);
        json_object_set_new(o, "session", json_string(sess));
        json_object_set_new(o, "layout",
                            snd->have_layout ? json_integer(snd->layout->layout_id) : json_null());
        json_object_set_new(o, "messages", json_integer((json_int_t)rs->messages));
        json_object_set_new(o, "lost", json_integer((json_int_t)snd->seq.lost));
        json_object_set_new(o, "reordered", json_integer((json_int_t)snd->seq.reordered));
        json_object_set_new(o, "duplicates",
                            json_integer((json_int_t)(snd->seq.duplicates + rs->duplicates)));
        json_object_set_new(o, "malformed", json_integer((json_int_t)rs->malformed));
        json_object_set_new(o, "incomplete", json_integer((json_int_t)rs->dropped));
        json_array_append_new(arr, o);
    }
    json_object_set_new(obj, "senders", arr);
}

static void udp_metrics(srv_source *s, srv_text *out)
{
    udp_source *us = (udp_source *)s;
    uint64_t lost = 0, reord = 0, dup = 0, incomplete = 0;
    for (size_t i = 0; i < UDP_SENDERS; i++) {
        udp_sender *snd = &us->senders[i];
        if (!snd->used)
            continue;
        const proto_reasm_stats *rs = proto_reasm_stats_get(snd->reasm);
        lost += snd->seq.lost;
        reord += snd->seq.reordered;
        dup += snd->seq.duplicates + rs->duplicates;
        incomplete += rs->dropped;
    }
    srv_text_printf(
        out,
        "# HELP bonecap_ingest_messages_lost_total Messages missing from the sequence\n"
        "# TYPE bonecap_ingest_messages_lost_total counter\n"
        "bonecap_ingest_messages_lost_total %llu\n"
        "# HELP bonecap_ingest_messages_reordered_total Messages arriving out of order\n"
        "# TYPE bonecap_ingest_messages_reordered_total counter\n"
        "bonecap_ingest_messages_reordered_total %llu\n"
        "# HELP bonecap_ingest_duplicates_total Duplicate datagrams or messages ignored\n"
        "# TYPE bonecap_ingest_duplicates_total counter\n"
        "bonecap_ingest_duplicates_total %llu\n"
        "# HELP bonecap_ingest_incomplete_total Fragmented messages never completed\n"
        "# TYPE bonecap_ingest_incomplete_total counter\n"
        "bonecap_ingest_incomplete_total %llu\n"
        "# HELP bonecap_ingest_senders_refused_total Datagrams dropped from a new "
        "sender while every sender entry was in recent use\n"
        "# TYPE bonecap_ingest_senders_refused_total counter\n"
        "bonecap_ingest_senders_refused_total %llu\n",
        (unsigned long long)lost, (unsigned long long)reord, (unsigned long long)dup,
        (unsigned long long)incomplete, (unsigned long long)us->senders_refused);
}

static void udp_close_cb(uv_handle_t *h)
{
    udp_source *us = container_of((uv_udp_t *)h, udp_source, udp);
    void (*done)(srv_source *) = us->done;
    done(&us->base);
    free_all(us);
}

static void udp_close(srv_source *s, void (*done)(srv_source *s))
{
    udp_source *us = (udp_source *)s;
    us->done = done;
    if (us->udp_init) {
        uv_close((uv_handle_t *)&us->udp, udp_close_cb);
        return;
    }
    done(s);
    free_all(us);
}

static const srv_source_ops udp_ops = {
    .kind = "udp",
    .start = udp_start,
    .skeleton = udp_skeleton,
    .health = udp_health,
    .metrics = udp_metrics,
    .close = udp_close,
};

int srv_source_udp_new(srv_daemon *d, srv_source **out)
{
    const srv_config *cfg = srv_daemon_config(d);
    udp_source *us = calloc(1, sizeof *us);
    if (!us)
        return SRV_ENOMEM;
    us->base.ops = &udp_ops;
    us->base.daemon = d;
    us->nbuf = cfg->ingest_buffers;
    us->buf_len = cfg->ingest_batch * UDP_CHUNK;
    us->bufs = calloc(us->nbuf, sizeof *us->bufs);
    us->free_bufs = calloc(us->nbuf, sizeof *us->free_bufs);
    us->scratch = proto_ingest_layout_new(UDP_MAX_SUBJECTS, UDP_MAX_MARKERS);
    us->frame = proto_ingest_frame_new(UDP_MAX_SUBJECTS, UDP_MAX_MARKERS, UDP_MAX_UNLAB);
    if (!us->bufs || !us->free_bufs || !us->scratch || !us->frame)
        goto fail;
    for (size_t i = 0; i < us->nbuf; i++) {
        if (!(us->bufs[i] = malloc(us->buf_len)))
            goto fail;
        us->free_bufs[us->nfree++] = us->bufs[i];
    }
    proto_reasm_config rc = {.slots = 8, .max_msg = PROTO_INGEST_MSG_MAX, .max_age = 16};
    for (size_t i = 0; i < UDP_SENDERS; i++) {
        udp_sender *snd = &us->senders[i];
        snd->layout = proto_ingest_layout_new(UDP_MAX_SUBJECTS, UDP_MAX_MARKERS);
        snd->marker_map = malloc(UDP_MAX_MARKERS * sizeof *snd->marker_map);
        if (!snd->layout || !snd->marker_map || proto_reasm_new(&rc, &snd->reasm))
            goto fail;
        proto_seqtrack_init(&snd->seq);
    }
    *out = &us->base;
    return 0;
fail:
    free_all(us);
    return SRV_ENOMEM;
}
