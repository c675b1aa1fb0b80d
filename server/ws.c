/* ws.c - one WebSocket connection over wslay's frame API (ws.h has the
 * design). */
#include <stddef.h>
#include <string.h>

#include "server/config.h"
#include "server/ws.h"

#define container_of(ptr, type, member) ((type *)((char *)(ptr)-offsetof(type, member)))

static ssize_t send_cb(const uint8_t *data, size_t len, int flags, void *ud)
{
    srv_ws *w = ud;
    srv_ws_entry *e = w->cur;
    if (!e)
        return -1;
    if (len && data == w->cur_payload && e->buf) {
        /* the shared payload: referenced by the entry, never copied */
        return (ssize_t)len;
    }
    size_t room = sizeof e->inl - e->hlen - e->ilen;
    if (len > room)
        return -1;
    memcpy(e->inl + e->hlen + e->ilen, data, len);
    if (data == w->cur_payload)
        e->ilen += (uint8_t)len;
    else
        e->hlen += (uint8_t)len;
    return (ssize_t)len;
}

static ssize_t recv_cb(uint8_t *buf, size_t len, int flags, void *ud)
{
    srv_ws *w = ud;
    size_t avail = w->in_len - w->in_off;
    if (avail == 0)
        return -1; /* wslay reports WANT_READ */
    if (len > avail)
        len = avail;
    memcpy(buf, w->in + w->in_off, len);
    w->in_off += len;
    return (ssize_t)len;
}

static int genmask_cb(uint8_t *buf, size_t len, void *ud)
{
    memset(buf, 0, len); /* never called: server frames are not masked */
    return 0;
}

static const struct wslay_frame_callbacks callbacks = {send_cb, recv_cb, genmask_cb};

int srv_ws_init(srv_ws *w, uv_stream_t *stream, srv_ws_entry *q, size_t cap, size_t max_msg,
                srv_ws_close_cb on_close, void *arg)
{
    memset(w, 0, sizeof *w);
    w->stream = stream;
    w->q = q;
    w->cap = cap;
    w->max_msg = max_msg;
    w->on_close = on_close;
    w->arg = arg;
    if (!q || cap < 4)
        return SRV_EINVAL;
    if (wslay_frame_context_init(&w->fc, &callbacks, w) != 0) {
        w->fc = NULL;
        return SRV_ENOMEM;
    }
    return 0;
}

void srv_ws_fini(srv_ws *w)
{
    if (!w)
        return;
    for (size_t i = 0; i < w->count; i++) {
        srv_ws_entry *e = &w->q[(w->head + i) % w->cap];
        srv_buf_release(e->buf);
        e->buf = NULL;
    }
    w->count = 0;
    if (w->fc)
        wslay_frame_context_free(w->fc);
    w->fc = NULL;
}

size_t srv_ws_queued(const srv_ws *w) { return w->count; }

static void finish(srv_ws *w)
{
    if (w->done)
        return;
    w->done = true;
    if (w->on_close)
        w->on_close(w, w->arg);
}

static size_t entry_len(const srv_ws_entry *e)
{
    return e->hlen + e->ilen + (e->buf ? e->buf->len : 0);
}

/* Up to 2 buffers for entry e, skipping its first off bytes. */
static int entry_bufs(srv_ws_entry *e, size_t off, uv_buf_t *out)
{
    int n = 0;
    size_t il = (size_t)e->hlen + e->ilen;
    if (off < il) {
        out[n++] = uv_buf_init((char *)e->inl + off, (unsigned)(il - off));
        off = 0;
    } else {
        off -= il;
    }
    if (e->buf && off < e->buf->len)
        out[n++] = uv_buf_init((char *)e->buf->data + off, (unsigned)(e->buf->len - off));
    return n;
}

static void pop(srv_ws *w)
{
    srv_ws_entry *e = &w->q[w->head];
    srv_buf_release(e->buf);
    e->buf = NULL;
    w->head = (w->head + 1) % w->cap;
    w->count--;
    w->head_off = 0;
    w->stats.sent++;
}

static void consume(srv_ws *w, size_t n)
{
    w->stats.bytes += n;
    while (n && w->count) {
        size_t rem = entry_len(&w->q[w->head]) - w->head_off;
        if (n >= rem) {
            n -= rem;
            pop(w);
        } else {
            w->head_off += n;
            n = 0;
        }
    }
    /* entries with no bytes at all (never produced) would stall: none exist */
}

static void write_cb(uv_write_t *req, int status)
{
    srv_ws *w = container_of(req, srv_ws, wreq);
    w->writing = false;
    if (status < 0) {
        /* cancelled by close or a dead peer: srv_ws_fini releases the entries */
        w->inflight = 0;
        finish(w);
        return;
    }
    for (size_t i = 0; i < w->inflight && w->count; i++)
        pop(w);
    w->inflight = 0;
    srv_ws_flush(w);
}

void srv_ws_flush(srv_ws *w)
{
    if (w->writing || w->done || !w->stream)
        return;
    uv_buf_t bufs[SRV_WS_TRY_BUFS];
    while (w->count) {
        int n = 0;
        size_t total = 0;
        for (size_t i = 0; i < w->count && n + 2 <= SRV_WS_TRY_BUFS; i++) {
            srv_ws_entry *e = &w->q[(w->head + i) % w->cap];
            int k = entry_bufs(e, i == 0 ? w->head_off : 0, bufs + n);
            for (int j = 0; j < k; j++)
                total += bufs[n + j].len;
            n += k;
        }
        int r = uv_try_write(w->stream, bufs, (unsigned)n);
        if (r == UV_EAGAIN || r == UV_ENOSYS)
            r = 0;
        if (r < 0) {
            finish(w);
            return;
        }
        consume(w, (size_t)r);
        if ((size_t)r < total)
            break;
    }
    if (w->count) {
        /* the socket is full: hand the next entries to libuv (<= 4 buffers,
         * which it keeps inline) and continue from write_cb */
        int n = 0;
        size_t k = 0;
        for (size_t i = 0; i < w->count && n + 2 <= SRV_WS_WRITE_BUFS; i++, k++) {
            srv_ws_entry *e = &w->q[(w->head + i) % w->cap];
            n += entry_bufs(e, i == 0 ? w->head_off : 0, bufs + n);
        }
        if (uv_write(&w->wreq, w->stream, bufs, (unsigned)n, write_cb) < 0) {
            finish(w);
            return;
        }
        w->stats.bytes += 0;
        w->writing = true;
        w->inflight = k;
        return;
    }
    if (w->close_sent)
        finish(w);
}

/* Frees one queue slot by dropping the oldest droppable entry that has not
 * started to be written. */
static bool make_room(srv_ws *w)
{
    if (w->count < w->cap)
        return true;
    size_t first = w->writing ? w->inflight : (w->head_off ? 1 : 0);
    for (size_t i = first; i < w->count; i++) {
        size_t at = (w->head + i) % w->cap;
        if (!w->q[at].droppable)
            continue;
        srv_buf_release(w->q[at].buf);
        for (size_t j = i; j + 1 < w->count; j++)
            w->q[(w->head + j) % w->cap] = w->q[(w->head + j + 1) % w->cap];
        w->count--;
        w->stats.dropped++;
        return true;
    }
    return false;
}

static srv_ws_entry *slot(srv_ws *w)
{
    srv_ws_entry *e = &w->q[(w->head + w->count) % w->cap];
    e->buf = NULL;
    e->hlen = e->ilen = 0;
    e->droppable = false;
    return e;
}

int srv_ws_send_raw(srv_ws *w, srv_buf *b)
{
    if (w->done || w->close_sent || !make_room(w))
        return SRV_EINVAL;
    srv_ws_entry *e = slot(w);
    e->buf = b;
    srv_buf_hold(b);
    w->count++;
    srv_ws_flush(w);
    return 0;
}

int srv_ws_send(srv_ws *w, srv_buf *b, bool droppable)
{
    if (w->done || w->close_sent || !w->fc || !make_room(w))
        return SRV_EINVAL;
    srv_ws_entry *e = slot(w);
    e->buf = b;
    e->droppable = droppable;
    w->cur = e;
    w->cur_payload = b->data;
    struct wslay_frame_iocb io = {
        1, 0, b->binary ? WSLAY_BINARY_FRAME : WSLAY_TEXT_FRAME, b->len, 0, b->data, b->len};
    ssize_t r = wslay_frame_send(w->fc, &io);
    w->cur = NULL;
    if (r < 0 || (size_t)r != b->len) {
        e->buf = NULL;
        return SRV_EINVAL;
    }
    srv_buf_hold(b);
    w->count++;
    w->stats.queued++;
    srv_ws_flush(w);
    return 0;
}

/* Queues a control frame (ping answers, close) with an inline payload. */
static int send_ctrl(srv_ws *w, uint8_t opcode, const uint8_t *data, size_t len)
{
    if (len > SRV_WS_CTRL_MAX || !w->fc || !make_room(w))
        return SRV_EINVAL;
    srv_ws_entry *e = slot(w);
    w->cur = e;
    w->cur_payload = data;
    struct wslay_frame_iocb io = {1, 0, opcode, len, 0, data, len};
    ssize_t r = wslay_frame_send(w->fc, &io);
    w->cur = NULL;
    if (r < 0 || (size_t)r != len)
        return SRV_EINVAL;
    w->count++;
    return 0;
}

void srv_ws_close(srv_ws *w, uint16_t status)
{
    if (w->close_sent || w->done)
        return;
    uint8_t p[2] = {(uint8_t)(status >> 8), (uint8_t)status};
    if (send_ctrl(w, WSLAY_CONNECTION_CLOSE, p, 2) < 0) {
        finish(w);
        return;
    }
    w->close_sent = true;
    srv_ws_flush(w);
}

static void ws_fail(srv_ws *w, uint16_t status)
{
    w->stats.proto_errors++;
    srv_ws_close(w, status);
}

/* One piece of a received frame (wslay_frame_recv's result). */
static void on_chunk(srv_ws *w, const struct wslay_frame_iocb *io)
{
    if (!w->rx_in_frame) {
        uint8_t op = io->opcode;
        w->stats.rx_frames++;
        if (!io->mask) {
            w->stats.unmasked++;
            ws_fail(w, 1002);
            return;
        }
        if (io->rsv) {
            ws_fail(w, 1002);
            return;
        }
        if (wslay_is_ctrl_frame(op)) {
            if ((op != WSLAY_CONNECTION_CLOSE && op != WSLAY_PING && op != WSLAY_PONG) ||
                !io->fin || io->payload_length > SRV_WS_CTRL_MAX) {
                ws_fail(w, 1002);
                return;
            }
        } else {
            if (op == WSLAY_CONTINUATION_FRAME) {
                if (!w->rx_in_msg) {
                    ws_fail(w, 1002);
                    return;
                }
            } else if (op == WSLAY_TEXT_FRAME || op == WSLAY_BINARY_FRAME) {
                if (w->rx_in_msg) {
                    ws_fail(w, 1002);
                    return;
                }
                w->rx_msg_len = 0;
            } else {
                ws_fail(w, 1002);
                return;
            }
            if (io->payload_length > w->max_msg ||
                w->rx_msg_len + io->payload_length > w->max_msg) {
                w->stats.proto_errors++;
                w->stats.too_big++;
                srv_ws_close(w, 1009);
                return;
            }
            w->rx_msg_len += io->payload_length;
            w->rx_in_msg = !io->fin;
        }
        w->rx_in_frame = true;
        w->rx_opcode = op;
        w->rx_len = io->payload_length;
        w->rx_got = 0;
    }
    if (wslay_is_ctrl_frame(w->rx_opcode) && w->rx_got + io->data_length <= SRV_WS_CTRL_MAX)
        memcpy(w->ctrl + w->rx_got, io->data, io->data_length);
    w->rx_got += io->data_length;
    if (w->rx_got < w->rx_len)
        return;
    w->rx_in_frame = false;
    switch (w->rx_opcode) {
    case WSLAY_PING:
        w->stats.pings++;
        if (!w->close_sent && send_ctrl(w, WSLAY_PONG, w->ctrl, (size_t)w->rx_len) < 0)
            finish(w);
        break;
    case WSLAY_CONNECTION_CLOSE: {
        w->close_received = true;
        uint16_t status = 1000;
        if (w->rx_len == 1) {
            ws_fail(w, 1002);
            break;
        }
        if (w->rx_len >= 2)
            status = (uint16_t)(w->ctrl[0] << 8 | w->ctrl[1]);
        if (status < 1000 || status == 1004 || status == 1005 || status == 1006 ||
            (status > 1011 && status < 3000) || status > 4999)
            status = 1002;
        srv_ws_close(w, status);
        break;
    }
    case WSLAY_PONG: break;
    default:
        if (!w->rx_in_msg)
            w->stats.rx_msgs++;
        break;
    }
}

void srv_ws_on_read(srv_ws *w, const uint8_t *data, size_t len)
{
    w->in = data;
    w->in_len = len;
    w->in_off = 0;
    while (!w->done && !w->close_sent && w->fc) {
        struct wslay_frame_iocb io;
        memset(&io, 0, sizeof io);
        ssize_t r = wslay_frame_recv(w->fc, &io);
        if (r == WSLAY_ERR_WANT_READ)
            break;
        if (r < 0) {
            ws_fail(w, 1002);
            break;
        }
        on_chunk(w, &io);
    }
    w->in = NULL;
    w->in_len = w->in_off = 0;
    srv_ws_flush(w);
}
