/* out_udp.c - the UDP output: static targets and leased dynamic
 * subscribers on the subscription port (http.h has the contract). */
#define _GNU_SOURCE /* sendmmsg */
#include <errno.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>

#include "protocol/ingest.h"
#include "server/daemon.h"
#include "server/http.h"
#include "server/log.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

/* A datagram set is at most PROTO_INGEST_FRAGS_MAX datagrams; buffers are
 * sized for the skeleton's largest frame (udp_skeleton). */
#define UDP_BUF_MAX ((size_t)PROTO_INGEST_FRAGS_MAX * SRV_BUF_DGRAM_STRIDE)
#define UDP_BUF_START ((size_t)4 * SRV_BUF_DGRAM_STRIDE)
/* Datagrams handed to the kernel by one sendmmsg() when a frame fans out to
 * every subscriber (udp_flush). */
#define UDP_BATCH 256

typedef struct udp_sub {
    bool used, is_static, removing;
    uint64_t id;
    struct sockaddr_storage addr;
    char peer[64];
    uint64_t session;    /* the subscriber's, from its datagrams */
    uint64_t expires_ms; /* uv_now; 0 for static targets */
    uint64_t lease_ms;
    srv_fmt fmt;
    uint64_t nframes;
    srv_buf **q; /* [cap] datagram sets */
    size_t cap, head, count;
    size_t next_dgram; /* of q[head] */
    bool sending;
    uv_udp_send_t req;
    struct out_udp *o;
    uint64_t sent, dropped, errors;
} udp_sub;

typedef struct out_udp {
    srv_output base;
    uv_loop_t *loop;
    srv_udp_out_config cfg;
    uv_udp_t sock;
    uv_timer_t timer;
    int handles;
    bool closing;
    srv_enc *enc;
    srv_daemon *d;
    size_t nsubs; /* slots: targets + dynamic */
    udp_sub *subs;
    srv_buf **qmem;
    uint8_t rbuf[PROTO_INGEST_DGRAM_MAX + 64];
    bool rbuf_busy;
    const srv_skeleton *sk;
    uint64_t session;
    uint32_t seq;
    uint64_t next_id;
    int port;
    srv_udp_out_stats stats;
    void (*done)(srv_output *o);
    /* one frame's fan-out: datagram i goes to batch_sub[i] */
    struct mmsghdr batch[UDP_BATCH];
    struct iovec batch_iov[UDP_BATCH];
    udp_sub *batch_sub[UDP_BATCH];
} out_udp;

void srv_udp_out_config_init(srv_udp_out_config *uc, const srv_config *cfg)
{
    memset(uc, 0, sizeof *uc);
    snprintf(uc->addr.host, sizeof uc->addr.host, "127.0.0.1");
    uc->addr.port = 51002;
    uc->lease_s = 10;
    uc->max_subscribers = 32;
    uc->queue_depth = 16;
    uc->sweep_ms = 250;
    if (cfg) {
        uc->addr = cfg->udp_subscribe;
        uc->lease_s = cfg->lease_s;
        if (cfg->queue_depth)
            uc->queue_depth = cfg->queue_depth;
        uc->ntargets = cfg->ntargets;
        memcpy(uc->targets, cfg->targets, sizeof uc->targets);
    }
}

/* ---- queues ---- */

static void sub_pump(udp_sub *s);

static void sub_clear(udp_sub *s)
{
    for (size_t i = 0; i < s->count; i++)
        srv_buf_release(s->q[(s->head + i) % s->cap]);
    s->count = s->head = s->next_dgram = 0;
}

static void sub_free(udp_sub *s)
{
    if (s->sending) {
        s->removing = true; /* finished in send_cb */
        return;
    }
    sub_clear(s);
    s->used = s->removing = false;
}

static void pop(udp_sub *s)
{
    srv_buf_release(s->q[s->head]);
    s->head = (s->head + 1) % s->cap;
    s->count--;
    s->next_dgram = 0;
    s->sent++;
    s->o->stats.sent++;
}

static void send_cb(uv_udp_send_t *req, int status)
{
    udp_sub *s = container_of(req, udp_sub, req);
    s->sending = false;
    if (s->removing || s->o->closing) {
        if (s->removing)
            sub_free(s);
        return;
    }
    if (status < 0) {
        s->errors++;
        s->o->stats.send_errors++;
    }
    s->next_dgram++;
    if (s->count && s->next_dgram >= s->q[s->head]->ndgrams)
        pop(s);
    sub_pump(s);
}

static void sub_pump(udp_sub *s)
{
    out_udp *o = s->o;
    while (s->count && !s->sending) {
        srv_buf *b = s->q[s->head];
        while (s->next_dgram < b->ndgrams) {
            uv_buf_t ub = uv_buf_init((char *)b->data + s->next_dgram * SRV_BUF_DGRAM_STRIDE,
                                      b->dgram_len[s->next_dgram]);
            int r = uv_udp_try_send(&o->sock, &ub, 1, (const struct sockaddr *)&s->addr);
            if (r == UV_EAGAIN || r == UV_ENOSYS) {
                if (uv_udp_send(&s->req, &o->sock, &ub, 1, (const struct sockaddr *)&s->addr,
                                send_cb) == 0) {
                    s->sending = true;
                    return;
                }
                r = UV_EIO;
            }
            if (r < 0) {
                s->errors++;
                o->stats.send_errors++;
            }
            s->next_dgram++;
        }
        pop(s);
    }
}

/* Queues a datagram set (taking a reference), dropping the oldest one not
 * started when the queue is full. */
static void sub_enqueue(udp_sub *s, srv_buf *b)
{
    if (s->count == s->cap) {
        size_t first = (s->sending || s->next_dgram) ? 1 : 0;
        while (first < s->count && s->q[(s->head + first) % s->cap]->skeleton)
            first++; /* skeletons are kept */
        if (first >= s->count) {
            s->dropped++;
            s->o->stats.dropped++;
            return;
        }
        size_t at = (s->head + first) % s->cap;
        srv_buf_release(s->q[at]);
        for (size_t j = first; j + 1 < s->count; j++)
            s->q[(s->head + j) % s->cap] = s->q[(s->head + j + 1) % s->cap];
        s->count--;
        s->dropped++;
        s->o->stats.dropped++;
    }
    srv_buf_hold(b);
    s->q[(s->head + s->count) % s->cap] = b;
    s->count++;
}

/* Queues b (sub_enqueue) and sends what the subscriber can take now. */
static void sub_push(udp_sub *s, srv_buf *b)
{
    sub_enqueue(s, b);
    sub_pump(s);
}

/* Sends the queued datagrams of every idle subscriber with as few
 * sendmmsg() calls as fit them (one per UDP_BATCH datagrams), instead of one
 * syscall per datagram per subscriber. A subscriber whose datagram the
 * socket refuses for now (EAGAIN), and all it has left, goes through
 * sub_pump, which queues the send with libuv; other errors count against
 * that datagram, as in sub_pump. */
static void udp_flush(out_udp *o)
{
    int fd = -1;
    uv_os_fd_t ufd;
    if (uv_fileno((const uv_handle_t *)&o->sock, &ufd) == 0)
        fd = (int)ufd;
    size_t i = 0;
    while (i < o->nsubs) {
        size_t n = 0;
        /* gather whole subscribers until the batch is full */
        for (; i < o->nsubs; i++) {
            udp_sub *s = &o->subs[i];
            if (!s->used || s->removing || s->sending || !s->count)
                continue;
            size_t need = 0;
            for (size_t j = 0; j < s->count; j++) {
                const srv_buf *b = s->q[(s->head + j) % s->cap];
                need += b->ndgrams - (j == 0 ? s->next_dgram : 0);
            }
            if (fd < 0 || need > UDP_BATCH) {
                sub_pump(s); /* no descriptor, or more than a batch: one by one */
                continue;
            }
            if (n + need > UDP_BATCH)
                break;
            for (size_t j = 0; j < s->count; j++) {
                srv_buf *b = s->q[(s->head + j) % s->cap];
                for (size_t d = j == 0 ? s->next_dgram : 0; d < b->ndgrams; d++, n++) {
                    o->batch_iov[n].iov_base = b->data + d * SRV_BUF_DGRAM_STRIDE;
                    o->batch_iov[n].iov_len = b->dgram_len[d];
                    struct msghdr *m = &o->batch[n].msg_hdr;
                    memset(m, 0, sizeof *m);
                    m->msg_name = &s->addr;
                    m->msg_namelen = s->addr.ss_family == AF_INET6
                                         ? (socklen_t)sizeof(struct sockaddr_in6)
                                         : (socklen_t)sizeof(struct sockaddr_in);
                    m->msg_iov = &o->batch_iov[n];
                    m->msg_iovlen = 1;
                    o->batch_sub[n] = s;
                }
            }
        }
        size_t k = 0;
        while (k < n) {
            int r = sendmmsg(fd, o->batch + k, (unsigned)(n - k), MSG_DONTWAIT);
            if (r > 0) {
                for (size_t e = k; e < k + (size_t)r; e++) {
                    udp_sub *s = o->batch_sub[e];
                    if (++s->next_dgram >= s->q[s->head]->ndgrams)
                        pop(s);
                }
                k += (size_t)r;
                continue;
            }
            if (r == 0 || errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) {
                /* the socket is full: the rest waits in libuv's send queue */
                for (size_t at = k; k < n; k++)
                    if (k == at || o->batch_sub[k] != o->batch_sub[k - 1])
                        sub_pump(o->batch_sub[k]);
                break;
            }
            udp_sub *s = o->batch_sub[k++]; /* this datagram failed: count it, go on */
            s->errors++;
            o->stats.send_errors++;
            if (++s->next_dgram >= s->q[s->head]->ndgrams)
                pop(s);
        }
    }
}

/* ---- encoding ---- */

typedef struct frag_arg {
    out_udp *o;
    uint8_t type;
    uint32_t seq;
} frag_arg;

static int frag_into(const srv_buf *msg, srv_buf *dst, void *arg)
{
    frag_arg *a = arg;
    size_t n = dst->cap / SRV_BUF_DGRAM_STRIDE;
    if (n > SRV_BUF_DGRAMS_MAX)
        n = SRV_BUF_DGRAMS_MAX;
    size_t lens[SRV_BUF_DGRAMS_MAX];
    int r = proto_ingest_fragment_into(a->type, a->o->session, a->seq, msg->data, msg->len, 0,
                                       dst->data, SRV_BUF_DGRAM_STRIDE, lens, n);
    if (r < 0)
        return r;
    dst->ndgrams = (uint16_t)r;
    for (int i = 0; i < r; i++)
        dst->dgram_len[i] = (uint16_t)lens[i];
    dst->len = (size_t)r * SRV_BUF_DGRAM_STRIDE;
    return 0;
}

static void send_skeleton(out_udp *o, udp_sub *s)
{
    if (!o->sk)
        return;
    srv_fmt_skeleton(&s->fmt, o->sk);
    srv_buf *msg = srv_enc_skeleton(o->enc, o->sk, &s->fmt);
    if (!msg)
        return;
    int nd = proto_ingest_fragment_count(msg->len, 0);
    srv_buf *d = nd > 0 ? calloc(1, sizeof *d + (size_t)nd * SRV_BUF_DGRAM_STRIDE) : NULL;
    if (d) {
        d->refs = 1;
        d->cap = (size_t)nd * SRV_BUF_DGRAM_STRIDE;
        d->data = (uint8_t *)(d + 1);
        d->skeleton = true;
        frag_arg a = {o, PROTO_INGEST_T_SKELETON_OUT, ++o->seq};
        if (frag_into(msg, d, &a) == 0)
            sub_push(s, d);
        srv_buf_release(d);
    } else {
        srv_log_warn("udp_out",
                     "skeleton of %zu bytes does not fit %d datagrams; %s gets frames only",
                     msg->len, PROTO_INGEST_FRAGS_MAX, s->peer);
    }
    srv_buf_release(msg);
}

/* ---- subscribers ---- */

static void peer_name(const struct sockaddr *sa, char *out, size_t size)
{
    char ip[64] = "?";
    int port = 0;
    if (sa->sa_family == AF_INET) {
        uv_ip4_name((const struct sockaddr_in *)sa, ip, sizeof ip);
        port = ntohs(((const struct sockaddr_in *)sa)->sin_port);
    } else if (sa->sa_family == AF_INET6) {
        uv_ip6_name((const struct sockaddr_in6 *)sa, ip, sizeof ip);
        port = ntohs(((const struct sockaddr_in6 *)sa)->sin6_port);
    }
    snprintf(out, size, "%s:%d", ip, port);
}

static bool same_addr(const struct sockaddr_storage *a, const struct sockaddr *b)
{
    if (a->ss_family != b->sa_family)
        return false;
    if (b->sa_family == AF_INET) {
        const struct sockaddr_in *x = (const void *)a, *y = (const void *)b;
        return x->sin_port == y->sin_port && x->sin_addr.s_addr == y->sin_addr.s_addr;
    }
    const struct sockaddr_in6 *x = (const void *)a, *y = (const void *)b;
    return x->sin6_port == y->sin6_port && memcmp(&x->sin6_addr, &y->sin6_addr, 16) == 0;
}

static udp_sub *find_sub(out_udp *o, const struct sockaddr *sa, uint64_t session)
{
    for (size_t i = o->cfg.ntargets; i < o->nsubs; i++) {
        udp_sub *s = &o->subs[i];
        if (s->used && !s->removing && s->session == session && same_addr(&s->addr, sa))
            return s;
    }
    return NULL;
}

static int sub_start(out_udp *o, udp_sub *s, const struct sockaddr *sa, const srv_subopts *opts)
{
    s->used = true;
    s->removing = false;
    s->id = ++o->next_id;
    memcpy(&s->addr, sa,
           sa->sa_family == AF_INET6 ? sizeof(struct sockaddr_in6) : sizeof(struct sockaddr_in));
    peer_name(sa, s->peer, sizeof s->peer);
    s->nframes = 0;
    s->sent = s->dropped = s->errors = 0;
    if (srv_fmt_init(&s->fmt, opts) < 0) {
        srv_log_warn("udp_out", "subscriber %s refused: options too long", s->peer);
        return SRV_EINVAL;
    }
    send_skeleton(o, s);
    return 0;
}

static void on_subscribe(out_udp *o, const struct sockaddr *sa, const proto_ingest_hdr *h)
{
    proto_ingest_subscribe sub;
    srv_subopts opts;
    char err[256];
    char peer[64];
    peer_name(sa, peer, sizeof peer);
    if (proto_ingest_subscribe_decode(h->payload, h->payload_len, &sub, NULL) < 0) {
        o->stats.malformed++;
        return;
    }
    if (srv_subopts_parse(sub.query, sub.query_len, &opts, err, sizeof err) < 0) {
        o->stats.bad_options++;
        srv_log_warn("udp_out", "subscribe from %s refused: %s", peer, err);
        return;
    }
    if (sub.flags & PROTO_INGEST_SUB_F_FILTERED) {
        /* the flag asks for what filter=oneeuro asks; a query naming
         * another filter contradicts it */
        if (opts.filter_given && opts.filter != SRV_FILTER_ONEEURO) {
            o->stats.bad_options++;
            srv_log_warn("udp_out",
                         "subscribe from %s refused: the filtered flag with filter=none "
                         "in the query",
                         peer);
            return;
        }
        opts.filter = SRV_FILTER_ONEEURO;
    }
    uint64_t max_ms = (uint64_t)(o->cfg.lease_s * 1000.0);
    uint64_t lease = sub.lease_ms && sub.lease_ms < max_ms ? sub.lease_ms : max_ms;
    if (lease < 100)
        lease = 100;
    udp_sub *s = find_sub(o, sa, h->session);
    if (s) {
        /* A repeated subscribe renews and may change the options. Options
         * that give no format refuse the renewal (the old ones and the old
         * lease stay); new units or axes need the skeleton again in them. */
        proto_units units = s->fmt.opts.units;
        proto_axes axes = s->fmt.opts.axes;
        if (srv_fmt_init(&s->fmt, &opts) < 0) {
            o->stats.bad_options++;
            srv_log_warn("udp_out", "renewal from %s refused: options too long", peer);
            return;
        }
        o->stats.renewals++;
        srv_fmt_skeleton(&s->fmt, o->sk);
        if (s->fmt.opts.units != units || s->fmt.opts.axes != axes)
            send_skeleton(o, s);
    } else {
        for (size_t i = o->cfg.ntargets; i < o->nsubs && !s; i++)
            if (!o->subs[i].used)
                s = &o->subs[i];
        if (!s) {
            o->stats.full++;
            srv_log_warn("udp_out", "subscribe from %s refused: %zu subscribers already", peer,
                         o->cfg.max_subscribers);
            return;
        }
        s->session = h->session;
        if (sub_start(o, s, sa, &opts) < 0) {
            s->used = false;
            o->stats.bad_options++;
            return;
        }
        o->stats.subscribes++;
        srv_log_info("udp_out", "subscriber %s (%s), lease %llu ms", peer, s->fmt.key,
                     (unsigned long long)lease);
    }
    s->lease_ms = lease;
    s->expires_ms = uv_now(o->loop) + lease;
}

static void alloc_cb(uv_handle_t *hd, size_t suggested, uv_buf_t *buf)
{
    out_udp *o = hd->data;
    if (o->rbuf_busy) {
        *buf = uv_buf_init(NULL, 0);
        return;
    }
    o->rbuf_busy = true;
    *buf = uv_buf_init((char *)o->rbuf, sizeof o->rbuf);
}

static void recv_cb(uv_udp_t *u, ssize_t nread, const uv_buf_t *buf, const struct sockaddr *sa,
                    unsigned flags)
{
    out_udp *o = u->data;
    if (buf->base == (char *)o->rbuf)
        o->rbuf_busy = false;
    if (nread <= 0 || !sa || o->closing)
        return;
    proto_ingest_hdr h;
    if ((flags & UV_UDP_PARTIAL) ||
        proto_ingest_hdr_decode((const uint8_t *)buf->base, (size_t)nread, &h, NULL) < 0 ||
        h.frag_count != 1) {
        o->stats.malformed++;
        return;
    }
    switch (h.type) {
    case PROTO_INGEST_T_SUBSCRIBE: on_subscribe(o, sa, &h); break;
    case PROTO_INGEST_T_HEARTBEAT:
    case PROTO_INGEST_T_UNSUBSCRIBE: {
        udp_sub *s = find_sub(o, sa, h.session);
        if (!s) {
            o->stats.unknown++;
            break;
        }
        if (h.type == PROTO_INGEST_T_HEARTBEAT) {
            o->stats.heartbeats++;
            s->expires_ms = uv_now(o->loop) + s->lease_ms;
        } else {
            o->stats.unsubscribes++;
            srv_log_info("udp_out", "subscriber %s unsubscribed", s->peer);
            sub_free(s);
        }
        break;
    }
    default: o->stats.malformed++; break;
    }
}

static void sweep_cb(uv_timer_t *t)
{
    out_udp *o = t->data;
    uint64_t now = uv_now(o->loop);
    for (size_t i = o->cfg.ntargets; i < o->nsubs; i++) {
        udp_sub *s = &o->subs[i];
        if (s->used && !s->removing && s->expires_ms <= now) {
            o->stats.expired++;
            srv_log_info("udp_out", "subscriber %s: lease expired", s->peer);
            sub_free(s);
        }
    }
}

/* ---- srv_output ops ---- */

static void udp_skeleton(srv_output *base, const srv_skeleton *sk)
{
    out_udp *o = container_of(base, out_udp, base);
    /* one buffer holds the datagram set of the largest frame (and so the
     * frame message it is cut from) */
    size_t need = srv_enc_frame_size(sk);
    int nd = proto_ingest_fragment_count(need, 0);
    if (nd < 0 || nd > SRV_BUF_DGRAMS_MAX) {
        srv_log_warn("udp_out",
                     "frames of this skeleton may reach %zu bytes; those over %d "
                     "datagrams are not sent",
                     need, PROTO_INGEST_FRAGS_MAX);
        nd = SRV_BUF_DGRAMS_MAX;
    }
    size_t size = (size_t)nd * SRV_BUF_DGRAM_STRIDE, old = srv_enc_buf_size(o->enc);
    if (srv_enc_resize(o->enc, size) < 0)
        srv_log_warn("udp_out", "out of memory for %zu buffers of %zu bytes; keeping %zu",
                     srv_enc_nbufs(o->enc), size, old);
    else if (srv_enc_buf_size(o->enc) != old)
        srv_log_info("udp_out", "datagram set buffers: %zu x %zu bytes (%.1f MiB)",
                     srv_enc_nbufs(o->enc), srv_enc_buf_size(o->enc),
                     (double)srv_enc_nbufs(o->enc) * (double)srv_enc_buf_size(o->enc) / 1048576.0);
    o->sk = sk;
    for (size_t i = 0; i < o->nsubs; i++)
        if (o->subs[i].used && !o->subs[i].removing)
            send_skeleton(o, &o->subs[i]);
}

static void udp_frame(srv_output *base, const srv_pub *pub)
{
    out_udp *o = container_of(base, out_udp, base);
    /* Messages may come from the shared cache (encoded once for both
     * outputs), but every datagram set, the buffers our queues hold, is
     * from our own pool: a backed-up UDP subscriber never takes buffers the
     * WebSocket output needs. */
    srv_enc *shared = srv_enc_for_pub(NULL, pub);
    /* the filtered stream's filter runs where the messages are encoded */
    srv_enc_filter_frame(shared ? shared : o->enc, pub);
    frag_arg a = {o, PROTO_INGEST_T_FRAME_OUT, ++o->seq};
    for (size_t i = 0; i < o->nsubs; i++) {
        udp_sub *s = &o->subs[i];
        if (!s->used || s->removing || s->nframes++ % s->fmt.opts.decimate)
            continue;
        srv_buf *b = srv_enc_frame_udp(o->enc, shared, pub, &s->fmt, frag_into, &a);
        if (!b) {
            o->stats.encode_failed++;
            continue;
        }
        sub_enqueue(s, b);
        srv_buf_release(b);
    }
    udp_flush(o);
    srv_enc_cache_clear(o->enc);
}

static void udp_health(srv_output *base, json_t *subs)
{
    out_udp *o = container_of(base, out_udp, base);
    uint64_t now = uv_now(o->loop);
    for (size_t i = 0; i < o->nsubs; i++) {
        udp_sub *s = &o->subs[i];
        if (!s->used || s->removing)
            continue;
        json_t *j = json_pack(
            "{s:s,s:I,s:s,s:b,s:s,s:I,s:I,s:I,s:I}", "kind", "udp", "id", (json_int_t)s->id, "peer",
            s->peer, "static", s->is_static, "options", s->fmt.key, "queued", (json_int_t)s->count,
            "sent", (json_int_t)s->sent, "dropped", (json_int_t)s->dropped, "lease_left_ms",
            (json_int_t)(s->is_static ? -1 : (int64_t)(s->expires_ms - now)));
        if (j)
            json_array_append_new(subs, j);
    }
}

static void udp_metrics(srv_output *base, srv_text *out)
{
    out_udp *o = container_of(base, out_udp, base);
    const srv_udp_out_stats *s = &o->stats;
    srv_text_printf(
        out, "# HELP bonecap_udp_subscription_events_total UDP subscription datagrams and leases.\n"
             "# TYPE bonecap_udp_subscription_events_total counter\n");
    struct {
        const char *n;
        uint64_t v;
    } ev[] = {{"subscribe", s->subscribes},
              {"renew", s->renewals},
              {"heartbeat", s->heartbeats},
              {"unsubscribe", s->unsubscribes},
              {"expired", s->expired},
              {"unknown", s->unknown},
              {"malformed", s->malformed},
              {"bad_options", s->bad_options},
              {"full", s->full}};
    for (size_t i = 0; i < sizeof ev / sizeof ev[0]; i++)
        srv_text_printf(out, "bonecap_udp_subscription_events_total{event=\"%s\"} %llu\n", ev[i].n,
                        (unsigned long long)ev[i].v);
    srv_text_printf(
        out,
        "# HELP bonecap_udp_dropped_total Frames dropped for slow UDP subscribers.\n"
        "# TYPE bonecap_udp_dropped_total counter\nbonecap_udp_dropped_total %llu\n"
        "# HELP bonecap_udp_send_errors_total Datagrams the socket refused.\n"
        "# TYPE bonecap_udp_send_errors_total counter\nbonecap_udp_send_errors_total %llu\n"
        "# HELP bonecap_udp_subscriber_dropped_total Frames dropped per UDP subscriber.\n"
        "# TYPE bonecap_udp_subscriber_dropped_total counter\n",
        (unsigned long long)s->dropped, (unsigned long long)s->send_errors);
    for (size_t i = 0; i < o->nsubs; i++)
        if (o->subs[i].used && !o->subs[i].removing)
            srv_text_printf(out,
                            "bonecap_udp_subscriber_dropped_total{id=\"%llu\",peer=\"%s\"} %llu\n",
                            (unsigned long long)o->subs[i].id, o->subs[i].peer,
                            (unsigned long long)o->subs[i].dropped);
}

static void close_cb(uv_handle_t *hd)
{
    out_udp *o = hd->data;
    if (--o->handles)
        return;
    for (size_t i = 0; i < o->nsubs; i++)
        sub_clear(&o->subs[i]);
    srv_enc_release(o->enc);
    free(o->qmem);
    free(o->subs);
    void (*done)(srv_output *) = o->done;
    if (done)
        done(&o->base);
    free(o);
}

static void udp_close(srv_output *base, void (*done)(srv_output *o))
{
    out_udp *o = container_of(base, out_udp, base);
    o->done = done;
    o->closing = true;
    uv_close((uv_handle_t *)&o->sock, close_cb);
    uv_close((uv_handle_t *)&o->timer, close_cb);
}

static void udp_reconfig(srv_output *base, const srv_config *cfg)
{
    out_udp *o = container_of(base, out_udp, base);
    o->cfg.lease_s = cfg->lease_s; /* targets and queue depth need a restart */
    solver_oneeuro_params p;
    srv_enc_filter_params_from_config(cfg, &p);
    srv_enc_filter_params(o->enc, &p);
}

static const srv_udp_out_stats *stats_of(srv_output *base)
{
    return &container_of(base, out_udp, base)->stats;
}

const srv_udp_out_stats *srv_udp_output_stats(srv_output *o) { return stats_of(o); }

int srv_udp_output_port(srv_output *base) { return container_of(base, out_udp, base)->port; }

static const srv_output_ops udp_ops = {
    "udp", udp_skeleton, udp_frame, udp_health, udp_metrics, udp_reconfig, udp_close,
};

static int resolve(const srv_endpoint *ep, struct sockaddr_storage *ss)
{
    if (uv_ip4_addr(ep->host, ep->port, (struct sockaddr_in *)ss) == 0)
        return 0;
    return uv_ip6_addr(ep->host, ep->port, (struct sockaddr_in6 *)ss);
}

int srv_udp_output_open(uv_loop_t *loop, const srv_udp_out_config *uc, srv_output **out)
{
    if (!loop || !uc || !out || uc->queue_depth == 0 || uc->ntargets > SRV_TARGETS_MAX)
        return SRV_EINVAL;
    out_udp *o = calloc(1, sizeof *o);
    if (!o)
        return SRV_ENOMEM;
    o->loop = loop;
    o->cfg = *uc;
    o->nsubs = uc->ntargets + uc->max_subscribers;
    size_t cap = uc->queue_depth + 1;
    o->subs = calloc(o->nsubs ? o->nsubs : 1, sizeof *o->subs);
    o->qmem = calloc((o->nsubs ? o->nsubs : 1) * cap, sizeof *o->qmem);
    /* Every buffer we can be holding: each subscriber's queue of cap sets,
     * the frame's cache (sets and our own messages), and the one message
     * being fragmented when the cache is full. */
    srv_enc_config ec = {o->nsubs * cap + SRV_ENC_CACHE_MAX + 1, UDP_BUF_START, UDP_BUF_MAX};
    int r = (o->subs && o->qmem) ? srv_enc_new(&ec, &o->enc) : SRV_ENOMEM;
    if (r < 0) {
        free(o->subs);
        free(o->qmem);
        free(o);
        return r;
    }
    /* the fragment header's session: random per start, never 0 */
    uv_random(NULL, NULL, &o->session, sizeof o->session, 0, NULL);
    o->session |= 1;
    for (size_t i = 0; i < o->nsubs; i++) {
        o->subs[i].o = o;
        o->subs[i].q = &o->qmem[i * cap];
        o->subs[i].cap = cap;
    }
    struct sockaddr_storage ss;
    r = resolve(&uc->addr, &ss);
    if (r == 0)
        r = uv_udp_init(loop, &o->sock);
    if (r < 0) {
        srv_enc_release(o->enc);
        free(o->subs);
        free(o->qmem);
        free(o);
        return r;
    }
    uv_timer_init(loop, &o->timer);
    o->sock.data = o->timer.data = o;
    o->handles = 2;
    o->base.ops = &udp_ops;
    r = uv_udp_bind(&o->sock, (const struct sockaddr *)&ss, 0);
    if (r == 0)
        r = uv_udp_recv_start(&o->sock, alloc_cb, recv_cb);
    for (size_t i = 0; i < uc->ntargets && r == 0; i++) {
        struct sockaddr_storage ts;
        srv_subopts opts;
        char err[256];
        const srv_udp_target *t = &uc->targets[i];
        r = resolve(&t->addr, &ts);
        if (r == 0 &&
            srv_subopts_parse(t->options, strlen(t->options), &opts, err, sizeof err) < 0) {
            srv_log_error("udp_out", "udp_out.targets[%zu].options: %s", i, err);
            r = SRV_ECONFIG;
        }
        if (r == 0) {
            o->subs[i].is_static = true;
            if (sub_start(o, &o->subs[i], (const struct sockaddr *)&ts, &opts) < 0)
                r = SRV_ECONFIG;
        }
    }
    if (r < 0) {
        srv_log_error("udp_out", "cannot serve UDP subscribers on %s:%u: %s", uc->addr.host,
                      uc->addr.port, r == SRV_ECONFIG ? "bad target options" : uv_strerror(r));
        udp_close(&o->base, NULL);
        return r;
    }
    struct sockaddr_storage bound;
    int bl = sizeof bound;
    uv_udp_getsockname(&o->sock, (struct sockaddr *)&bound, &bl);
    o->port = ntohs(bound.ss_family == AF_INET6 ? ((struct sockaddr_in6 *)&bound)->sin6_port
                                                : ((struct sockaddr_in *)&bound)->sin_port);
    uv_timer_start(&o->timer, sweep_cb, uc->sweep_ms, uc->sweep_ms);
    srv_log_info("udp_out", "UDP subscriptions on %s:%d, %zu static targets", uc->addr.host,
                 o->port, uc->ntargets);
    *out = &o->base;
    return 0;
}

int srv_udp_output_new(srv_daemon *d, srv_output **out)
{
    srv_udp_out_config uc;
    srv_udp_out_config_init(&uc, srv_daemon_config(d));
    const srv_config *cfg = srv_daemon_config(d);
    if (cfg->max_clients)
        uc.max_subscribers = cfg->max_clients;
    int r = srv_udp_output_open(srv_daemon_loop(d), &uc, out);
    if (r == 0)
        udp_reconfig(*out, cfg);
    return r;
}
