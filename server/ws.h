/* ws.h - the WebSocket side of one connection (RFC 6455, server role):
 * frames are built and parsed by wslay's frame-level API
 * (wslay_frame_send/wslay_frame_recv) over our own callbacks, so that
 * sending a message to a subscriber copies and allocates nothing.
 *
 * DESIGN. Outgoing data is a bounded queue of entries. Each entry holds the
 * frame header wslay produced (<= 14 bytes, copied) and either a reference
 * to an immutable srv_buf (the shared payload, never copied) or a small
 * inline payload (control frames, <= 125 bytes). srv_ws_flush writes as
 * many queued entries as the socket takes with one uv_try_write (writev),
 * and the remainder, if any, with one uv_write of at most 4 buffers (libuv
 * allocates above 4); its callback releases the references and flushes
 * again. While a write is in flight new entries wait in the queue, so
 * messages arriving meanwhile go out together (batched). When the queue is
 * full the oldest droppable entry that has not started to be written is
 * dropped and counted (frames are droppable; skeletons, the handshake and
 * control frames are not).
 *
 * Incoming bytes are fed to wslay_frame_recv through a recv callback over
 * the bytes just read; client frames must be masked, reserved bits zero,
 * opcodes known, control frames final and <= 125 bytes, and a message at
 * most max_msg bytes: a violation queues a close frame (1002, 1009) and
 * counts. Pings are answered with pongs, a close with a close.
 *
 * Threads: loop thread only. Ownership: a srv_ws lives inside its
 * connection (caller storage); srv_ws_init allocates the wslay context,
 * srv_ws_fini (from the connection's close_cb) frees it and releases every
 * queued reference.
 */
#ifndef BONECAP_SERVER_WS_H
#define BONECAP_SERVER_WS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include <uv.h>
#include <wslay/wslay.h>

#include "server/encode.h"

#define SRV_WS_CTRL_MAX 125
#define SRV_WS_TRY_BUFS 64  /* buffers per uv_try_write */
#define SRV_WS_WRITE_BUFS 4 /* buffers per uv_write (libuv's inline array) */

/* One queued outgoing frame (or raw bytes: the handshake response). */
typedef struct srv_ws_entry {
    srv_buf *buf; /* payload reference, or NULL (inline) */
    bool droppable;
    uint8_t hlen; /* header bytes in inl */
    uint8_t ilen; /* inline payload bytes after the header */
    uint8_t inl[14 + SRV_WS_CTRL_MAX];
} srv_ws_entry;

typedef struct srv_ws_stats {
    uint64_t queued;       /* messages accepted into the queue */
    uint64_t sent;         /* messages fully written */
    uint64_t dropped;      /* messages dropped (queue full, oldest first) */
    uint64_t bytes;        /* bytes written */
    uint64_t rx_frames;    /* frames received */
    uint64_t rx_msgs;      /* data messages received (ignored) */
    uint64_t pings;        /* pings answered */
    uint64_t proto_errors; /* bad frames (incl. unmasked and too big) */
    uint64_t unmasked;     /* ... of which unmasked */
    uint64_t too_big;      /* ... of which over max_msg */
} srv_ws_stats;

typedef struct srv_ws srv_ws;

/* The connection's side: called when the WebSocket is done (close
 * handshake finished, peer gone, write error) and the connection should be
 * closed. May be called from inside srv_ws_* calls; the srv_ws stays valid
 * until srv_ws_fini. */
typedef void (*srv_ws_close_cb)(srv_ws *w, void *arg);

struct srv_ws {
    uv_stream_t *stream; /* borrowed: the connection's TCP handle */
    wslay_frame_context_ptr fc;
    size_t max_msg;
    srv_ws_close_cb on_close;
    void *arg;

    /* outgoing queue (ring of cap entries) */
    srv_ws_entry *q; /* caller storage [cap] */
    size_t cap, head, count;
    size_t head_off; /* bytes of q[head] already written */
    size_t inflight; /* entries covered by the uv_write in flight */
    bool writing;
    uv_write_t wreq;
    srv_ws_entry *cur; /* entry wslay's send callback fills */
    const uint8_t *cur_payload;

    /* incoming */
    const uint8_t *in;
    size_t in_len, in_off;
    bool rx_in_frame;
    uint8_t rx_opcode;
    uint64_t rx_len, rx_got;
    bool rx_in_msg; /* a fragmented data message is open */
    uint64_t rx_msg_len;
    uint8_t ctrl[SRV_WS_CTRL_MAX];

    bool close_sent, close_received, done;
    srv_ws_stats stats;
};

/* Sets up w over stream with the caller's queue storage q[cap] (cap >= 4).
 * Returns 0 or SRV_ENOMEM (wslay context); w is safe to srv_ws_fini either
 * way. */
int srv_ws_init(srv_ws *w, uv_stream_t *stream, srv_ws_entry *q, size_t cap, size_t max_msg,
                srv_ws_close_cb on_close, void *arg);
/* Releases every queued reference and the wslay context. Call from the
 * connection's close_cb (after libuv cancelled any write in flight).
 * Accepts a zeroed or half-initialised w. */
void srv_ws_fini(srv_ws *w);

/* Queues raw bytes (the 101 response), taking a reference to b. Not
 * droppable. Returns 0 or SRV_EINVAL (queue full). */
int srv_ws_send_raw(srv_ws *w, srv_buf *b);
/* Queues b as one text or binary message (b->binary), taking a reference.
 * droppable: may be dropped under back-pressure (frames); skeletons are
 * not. Returns 0, or SRV_EINVAL when nothing could be dropped to make room
 * or the connection is closing (b not taken). Flushes. */
int srv_ws_send(srv_ws *w, srv_buf *b, bool droppable);
/* Queues a close frame with status (1000, 1001, 1002, 1009...) and stops
 * accepting messages; the close callback follows once it is written. */
void srv_ws_close(srv_ws *w, uint16_t status);

/* Feeds bytes read from the socket (borrowed for the call). */
void srv_ws_on_read(srv_ws *w, const uint8_t *data, size_t len);

/* Writes what the socket takes now (see DESIGN). */
void srv_ws_flush(srv_ws *w);

size_t srv_ws_queued(const srv_ws *w);

#endif
