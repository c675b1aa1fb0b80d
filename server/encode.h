/* encode.h - the outputs' shared encoding machinery: a refcounted buffer
 * pool sized at startup, per-subscriber formats (srv_fmt), and the
 * per-frame encoding cache that makes each frame encoded once per distinct
 * format key and shared by every subscriber using it (and by the UDP
 * output, which fragments the WebSocket output's messages into its own
 * datagram sets).
 *
 * DESIGN. An srv_enc owns a slab of nbufs buffers of buf_size bytes,
 * allocated by srv_enc_new; a free list hands them out. Each output owns
 * its pool and sizes nbufs from what its subscribers can hold at once
 * (queue capacity x subscribers, plus the per-frame cache), so one output's
 * backlog can never empty another's pool. buf_size follows the skeleton:
 * srv_enc_resize (called by the outputs when the skeleton changes, never
 * per frame) swaps in a new slab sized for the largest frame of the new
 * skeleton (srv_enc_frame_size), up to max_size; the old slab is freed when
 * its last buffer comes back. A buffer is immutable once published and
 * refcounted: the cache holds one reference for the frame, every queued
 * write holds one, and the last srv_buf_release puts it back on the free
 * list. Nothing on the frame path allocates: when the pool is empty or a
 * message does not fit buf_size, the encode fails and is counted
 * (srv_enc_stats), and the subscribers lose that frame like any other drop.
 * Skeleton messages (rare: on connect and on reload) are heap buffers with
 * the same refcount rules.
 *
 * The cache is keyed by the canonical option string (srv_subopts_key) plus
 * a kind (a stream message, or the UDP datagram set built from it); the
 * subscriber's decimation and its peer are not part of the key. It is valid
 * for one srv_pub: the daemon's clear hook (srv_enc_cache_clear) drops it
 * after every output saw the frame, and a lookup for a different frame
 * clears it first.
 *
 * Filter. Subscribers with filter=oneeuro get the same frames with every
 * bone's pose One Euro filtered (solver/oneeuro.h), encoded once per format
 * key like the raw ones (the key ends in "&filter=oneeuro") and marked:
 * "filter":"oneeuro" before "subjects" in JSON, SRV_BIN_F_FILTERED in the
 * binary header's flags. The filter state (per subject position, per bone)
 * lives in the srv_enc that encodes the frame, so with the daemon's shared
 * cache it runs once per frame for every output. It runs only while someone
 * wants it: the first filtered lookup of a frame runs it, and records that
 * its subscriber expects frames up to seq + decimate; the outputs call
 * srv_enc_filter_frame at the start of every frame(), which keeps it running
 * through the frames decimation skips, and stops it (forgetting the state)
 * once a frame passes that mark with no filtered lookup. State flags,
 * residuals, markers and joint gaps are passed through unchanged; a lost bone
 * is passed through and its filter restarts when it is tracked again; a new
 * session id, a reloaded subject (model or generation changed) or a time step
 * over max_dt_s restart it too. Time is frame / rate (the source's clock; the
 * capture time when the rate is not usable). The filter's storage grows on
 * the first frame of a larger skeleton, like the encoder's scratch; nothing
 * else on the frame path allocates.
 *
 * Lifetime. The pool is referenced by its creator (srv_enc_new ->
 * srv_enc_release) and by every buffer taken from it, so buffers still
 * queued on a closing socket keep it alive; the last reference frees it.
 *
 * Threads: loop thread only.
 */
#ifndef BONECAP_SERVER_ENCODE_H
#define BONECAP_SERVER_ENCODE_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "protocol/stream.h"
#include "server/config.h"
#include "server/output.h"
#include "server/subopts.h"
#include "solver/oneeuro.h"

#define SRV_ENC_CACHE_MAX 64    /* distinct (key, kind) encodings per frame */
#define SRV_KEY_MAX 1200        /* canonical option string */
#define SRV_FMT_SUBJECTS_MAX 64 /* subjects a subset can address */
#define SRV_FMT_BONES_MAX 256   /* bones per subject a subset can address */
#define SRV_BUF_DGRAMS_MAX 64   /* datagrams in a UDP datagram set */
/* Binary frame header flag (byte 6, docs/stream.md): the poses are the
 * filtered stream's. */
#define SRV_BIN_F_FILTERED PROTO_BIN_F_FILTERED

typedef struct srv_enc srv_enc;

/* An encoded message or UDP datagram set. Read-only for holders. */
typedef struct srv_buf {
    srv_enc *enc; /* pool it returns to; NULL for a heap buffer */
    uint32_t refs;
    bool binary;   /* WebSocket opcode: binary (else text) */
    bool skeleton; /* a skeleton message (never dropped from a queue) */
    size_t len;    /* bytes used in data */
    size_t cap;
    uint8_t *data;
    /* UDP datagram sets: datagram i starts at data + i * SRV_BUF_DGRAM_STRIDE */
    uint16_t ndgrams;
    uint16_t dgram_len[SRV_BUF_DGRAMS_MAX];
    struct srv_buf *next_free; /* pool's */
    void *slab;                /* pool's: the slab holding data */
} srv_buf;

#define SRV_BUF_DGRAM_STRIDE 1200

/* Takes one more reference. */
void srv_buf_hold(srv_buf *b);
/* Drops one; the last returns it to its pool (or frees a heap buffer).
 * Accepts NULL. */
void srv_buf_release(srv_buf *b);

typedef struct srv_enc_config {
    size_t nbufs;    /* buffers in the pool, >= 1 */
    size_t buf_size; /* bytes each at start, >= 64 (UDP datagram sets need 1200 per
                           datagram) */
    size_t max_size; /* the most srv_enc_resize may give each; 0: buf_size */
} srv_enc_config;

typedef struct srv_enc_stats {
    uint64_t encodes;    /* messages encoded (cache misses) */
    uint64_t hits;       /* lookups served from the cache */
    uint64_t pool_empty; /* encodes failed: no free buffer */
    uint64_t too_big;    /* encodes failed: message over buf_size */
    uint64_t in_use;     /* buffers out of the free list now */
    uint64_t in_use_max;
    uint64_t filtered;      /* frames run through the One Euro filter */
    uint64_t filter_resets; /* subjects whose filter state started afresh */
    uint64_t filter_failed; /* frames the filter's storage could not grow for */
} srv_enc_stats;

/* Allocates the pool (the only allocation until the skeleton grows the
 * scratch arrays). Returns 0 and *out, SRV_EINVAL or SRV_ENOMEM. */
int srv_enc_new(const srv_enc_config *cfg, srv_enc **out);
/* Drops the creator's reference (the pool lives while buffers are out).
 * Clears the cache. Accepts NULL. */
void srv_enc_release(srv_enc *e);
const srv_enc_stats *srv_enc_stats_get(const srv_enc *e);
size_t srv_enc_nbufs(const srv_enc *e);
size_t srv_enc_free_count(const srv_enc *e);
size_t srv_enc_buf_size(const srv_enc *e);

/* Gives every buffer buf_size bytes (clamped to 64..max_size) from now on:
 * a new slab of nbufs buffers feeds the free list, and buffers out keep
 * theirs until released (memory for both meanwhile). Not on the frame path:
 * call when the skeleton changes. Returns 0, or SRV_ENOMEM with the pool
 * unchanged. */
int srv_enc_resize(srv_enc *e, size_t buf_size);

/* An upper bound on the bytes of one frame message of sk (borrowed for the
 * call), JSON or binary, in any units and axes, with live fields, every
 * subject and bone solved, for values below 1e40 (encode.c). sk NULL: an
 * empty frame. */
size_t srv_enc_frame_size(const srv_skeleton *sk);

/* A subscriber's format: its options, canonical key and the subset masks
 * resolved against the current skeleton. Caller storage, no allocation. */
typedef struct srv_fmt {
    srv_subopts opts;
    char key[SRV_KEY_MAX];
    size_t key_len;
    uint64_t hash;
    /* resolved by srv_fmt_skeleton */
    uint32_t skel_gen;
    size_t nsubjects;
    bool subj_mask[SRV_FMT_SUBJECTS_MAX];
    bool bone_mask[SRV_FMT_SUBJECTS_MAX][SRV_FMT_BONES_MAX];
    const bool *bone_ptr[SRV_FMT_SUBJECTS_MAX];
} srv_fmt;

/* Sets f from opts (copied). Returns 0, or SRV_EINVAL (key too long) with f
 * untouched. */
int srv_fmt_init(srv_fmt *f, const srv_subopts *opts);
/* Resolves the subset names against sk (borrowed for the call). Names
 * matching nothing select nothing. */
void srv_fmt_skeleton(srv_fmt *f, const srv_skeleton *sk);

/* The srv_enc to encode pub's frame with: pub->cache when it is an srv_enc
 * (shared across outputs; the daemon clears it), else own (the caller then
 * calls srv_enc_cache_clear(own) after its frame()). own may be NULL. */
srv_enc *srv_enc_for_pub(srv_enc *own, const srv_pub *pub);

/* The frame message for f: from the cache, or encoded now (JSON or binary,
 * subset, units, axes, live fields). Returns a new reference the caller
 * releases, or NULL (pool empty, too big: counted). */
srv_buf *srv_enc_frame(srv_enc *e, const srv_pub *pub, const srv_fmt *f);

/* Emits one UDP datagram set for msg (borrowed for the call) with the
 * given header fields into a pool buffer. The fragmenter is the caller's
 * (out_udp.c over protocol/ingest.h): it gets dst and fills data,
 * dgram_len and ndgrams and returns 0 or < 0. */
typedef int (*srv_enc_frag_cb)(const srv_buf *msg, srv_buf *dst, void *arg);
/* The UDP datagram set of f's frame from e's pool, cached in e like
 * srv_enc_frame (kind udp): built by frag(msg, dst, arg) on a miss. msg is
 * srv_enc_frame(msgs, ...) when msgs (another output's shared cache) is set
 * and gives one, else srv_enc_frame(e, ...): the set, the only buffer a
 * subscriber queues, is always e's, and a shared message is held only by
 * msgs's cache. New reference or NULL. */
srv_buf *srv_enc_frame_udp(srv_enc *e, srv_enc *msgs, const srv_pub *pub, const srv_fmt *f,
                           srv_enc_frag_cb frag, void *arg);

/* The skeleton message in f's units and axes (always JSON text), cached per
 * skeleton generation. New reference (a heap buffer) or NULL on ENOMEM. */
srv_buf *srv_enc_skeleton(srv_enc *e, const srv_skeleton *sk, const srv_fmt *f);

/* The filter's parameters from now on (checked with
 * solver_oneeuro_params_check; invalid ones are ignored). srv_enc_new starts
 * with solver_oneeuro_params_default. */
void srv_enc_filter_params(srv_enc *e, const solver_oneeuro_params *p);
const solver_oneeuro_params *srv_enc_filter_params_get(const srv_enc *e);
/* The config's "filter.oneeuro" section as parameters (defaults for cfg
 * NULL). */
void srv_enc_filter_params_from_config(const srv_config *cfg, solver_oneeuro_params *p);
/* Runs the filter over pub's frame if a filtered subscriber still expects
 * frames (see Filter above); once per frame however often it is called.
 * Outputs call it with srv_enc_for_pub(own, pub) at the start of frame().
 * e may be NULL. */
void srv_enc_filter_frame(srv_enc *e, const srv_pub *pub);
/* Whether the filter is running (a filtered subscriber is being served). */
bool srv_enc_filter_active(const srv_enc *e);

/* Drops the per-frame cache (the daemon's pub-cache clear hook; takes the
 * srv_enc as void *). */
void srv_enc_cache_clear(void *enc);

/* A pool buffer for the caller to fill (UDP control messages...), or NULL.
 * refs = 1. */
srv_buf *srv_enc_buf_get(srv_enc *e);

#endif
