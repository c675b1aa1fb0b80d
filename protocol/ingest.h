/* ingest.h - the bonecap UDP datagram protocol (docs/protocol.md): marker
 * frames and their descriptions in from a mocap system or `bonecap replay`,
 * and the subscribe/heartbeat/unsubscribe control messages of the UDP
 * publishing side, all behind one fragment header.
 *
 * Pure codec: every function works on caller-supplied byte buffers and
 * caller-supplied, preallocated structures; nothing here does I/O, prints,
 * logs or reads a clock. The only allocations are proto_reasm_new() and
 * proto_ingest_layout_new()/proto_ingest_frame_new() (startup helpers); every
 * per-datagram function allocates nothing.
 *
 * Threads: no globals. A proto_reasm or proto_seqtrack is owned by one thread
 * at a time (the daemon's loop thread); everything else is reentrant.
 *
 * Errors: 0 is success, a positive value is a length or count, a negative
 * PROTO_* code (protocol/trial.h) is failure:
 *   PROTO_ETRUNC   the input ends before a field it announces, or an output
 *                  buffer is too small
 *   PROTO_EFORMAT  a field holds an impossible value (bad magic, NaN, invalid
 *                  UTF-8, a count over a protocol limit, trailing bytes, ...)
 *   PROTO_EUNSUP   well formed but not supported here: a newer version or
 *                  unknown message type, or a count over the capacity the
 *                  caller gave (max_subjects, max_markers, ...)
 *   PROTO_EINVAL   the caller passed bad arguments (encoders: a value the
 *                  decoder would reject)
 * Decoders fill the optional proto_error with the first error: the byte
 * offset (into the datagram for proto_ingest_hdr_decode/proto_reasm_push,
 * into the message payload for the message decoders) and a static message.
 * Out-parameters are written only on success.
 *
 * ---- Wire format (all integers little-endian, floats IEEE-754 LE) ----
 *
 * Every datagram is at most PROTO_INGEST_DGRAM_MAX (1200) bytes: a header,
 * then one fragment of one message.
 *
 *   off size field
 *    0   4   magic        'B' 'C' 'A' 'P'
 *    4   1   version      1 (other values: PROTO_EUNSUP)
 *    5   1   type         PROTO_INGEST_T_* (1..7; others PROTO_EUNSUP)
 *    6   2   hdr_len      32; a larger value from a newer sender is skipped
 *                         over (the fragment starts at hdr_len)
 *    8   8   session      random per sender start, never 0; a change means
 *                         the sender restarted
 *   16   4   seq          message sequence, +1 per message (wraps); all
 *                         fragments of one message share it
 *   20   2   frag_index   0 .. frag_count-1
 *   22   2   frag_count   1 (not fragmented) .. PROTO_INGEST_FRAGS_MAX (64)
 *   24   4   total_len    message length, 0 .. PROTO_INGEST_MSG_MAX
 *   28   4   frag_offset  where this fragment's bytes go in the message
 *   32   -   fragment     datagram length - hdr_len bytes
 *
 * Fragmentation: a message of total_len bytes is cut into frag_count pieces
 * of S bytes each except the last, which holds 1..S bytes; fragment i starts
 * at i*S. S is the sender's choice (at most 1200 - hdr_len; the encoder uses
 * the largest that fits its mtu) and the same for every fragment of a
 * message. So each fragment pins S by itself (a non-last fragment: S is its
 * length; the last: S = frag_offset / (frag_count-1)) and a receiver checks
 * every fragment against the others. frag_count == 1: offset 0, length ==
 * total_len (which may be 0).
 *
 * Message type 1, description (re-sent every second and whenever it changes):
 *   u32 layout_id          new value whenever names or counts change
 *   u16 subject_count      0 .. PROTO_INGEST_SUBJECTS_MAX
 *   per subject:
 *     u8  name_len         1 .. 63, then name_len bytes of UTF-8 (no NUL,
 *                          no control characters); unique in the layout
 *     u16 marker_count     0 .. PROTO_INGEST_MARKERS_MAX
 *     per marker: u8 name_len (1..63) + name, unique within the subject
 *   The marker order defines the order of that subject's markers in frames.
 *
 * Message type 2, frame:
 *   u32 layout_id          the description these markers follow
 *   u32 frame_number       the source's own frame number
 *   f64 rate               Hz, finite, 0 < rate <= 10000
 *   timecode (8 bytes):
 *     u8 hours 0..23, u8 minutes 0..59, u8 seconds 0..59,
 *     u8 frames 0..fps-1 (29.97 drop-frame: 0 and 1 do not exist at second
 *        0 of minutes not divisible by 10),
 *     u16 subframe         0 .. ceil(rate/fps)-1 (0 when rate <= fps)
 *     u8 standard          PROTO_TC_* (0 none: all timecode bytes 0)
 *     u8 reserved          0
 *   u64 capture_ns         sender's CLOCK_REALTIME at capture, 0 = unknown
 *   u8  stage_count        0 .. PROTO_INGEST_STAGES_MAX
 *   per stage: u8 name_len (1..63) + name, u32 microseconds
 *   u16 subject_count      0 .. PROTO_INGEST_SUBJECTS_MAX
 *   per subject (in description order):
 *     u16 marker_count     0 .. PROTO_INGEST_MARKERS_MAX
 *     per marker: f32 x, f32 y, f32 z (mm), u8 flags
 *       flags bit 0 PROTO_MARKER_OCCLUDED; bits 1..7 must be 0. Coordinates
 *       of a visible marker are finite with |c| <= 1e6; those of an occluded
 *       marker are ignored (encoders write 0, decoders return 0).
 *   u16 unlabelled_count   0 .. PROTO_INGEST_UNLABELLED_MAX
 *   per unlabelled marker: f32 x, f32 y, f32 z (mm), same limits.
 *   Unlabelled markers belong to the frame, not to a subject, as in Vicon
 *   DataStream (they are by definition not attached to any subject).
 *
 * Message type 3, subscribe (publishing side, to the UDP subscription port):
 *   u32 lease_ms           requested lease, 0 = the server's default; the
 *                          server may clamp it
 *   u16 query_len          0 .. PROTO_INGEST_QUERY_MAX
 *   query_len bytes        UTF-8 query string without '?', no NUL or control
 *                          characters, e.g. "subjects=A,B&bones=femur_l&
 *                          decimate=2&units=mm&axes=yup-left&format=json&
 *                          filter=none" (the WebSocket query options)
 *   u32 flags              optional (absent = 0, as older subscribers send):
 *                          bit 0 PROTO_INGEST_SUB_F_FILTERED, the filtered
 *                          stream (as filter=oneeuro in the query); other
 *                          bits 0 (a set one is PROTO_EUNSUP)
 * Message type 4, heartbeat: empty payload; renews the lease of the
 *   subscription named by (source address, session).
 * Message type 5, unsubscribe: empty payload; ends that subscription.
 * Message type 6, skeleton out, and 7, frame out: the publishing side's
 *   messages to UDP subscribers; the payload is the skeleton/frame in the
 *   subscriber's format (docs/stream.md), opaque to this module.
 * Control messages (3..5) must fit one datagram (frag_count 1).
 */
#ifndef BONECAP_PROTO_INGEST_H
#define BONECAP_PROTO_INGEST_H

#include <assert.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#include "protocol/trial.h" /* proto_error, PROTO_* codes, proto_strerror */

/* ---- limits (each checked by the code) ---- */
#define PROTO_INGEST_VERSION 1
#define PROTO_INGEST_HDR_LEN 32
#define PROTO_INGEST_DGRAM_MAX 1200
#define PROTO_INGEST_FRAG_PAYLOAD (PROTO_INGEST_DGRAM_MAX - PROTO_INGEST_HDR_LEN) /* 1168 */
#define PROTO_INGEST_FRAGS_MAX 64
#define PROTO_INGEST_MSG_MAX (PROTO_INGEST_FRAGS_MAX * PROTO_INGEST_FRAG_PAYLOAD) /* 74752 */
#define PROTO_INGEST_NAME_MAX 63 /* bytes of a subject, marker or stage name */
#define PROTO_INGEST_SUBJECTS_MAX 256
#define PROTO_INGEST_MARKERS_MAX 1024 /* labelled markers per subject */
#define PROTO_INGEST_UNLABELLED_MAX 4096
#define PROTO_INGEST_STAGES_MAX 16
#define PROTO_INGEST_QUERY_MAX 1024
#define PROTO_INGEST_COORD_MAX 1e6 /* mm */
#define PROTO_INGEST_RATE_MAX 10000.0

static_assert(PROTO_INGEST_FRAG_PAYLOAD == 1168, "header is 32 bytes");
static_assert(PROTO_INGEST_MSG_MAX == 74752, "64 fragments of 1168 bytes");

/* Message types (header byte 5). */
#define PROTO_INGEST_T_DESC 1
#define PROTO_INGEST_T_FRAME 2
#define PROTO_INGEST_T_SUBSCRIBE 3
#define PROTO_INGEST_T_HEARTBEAT 4
#define PROTO_INGEST_T_UNSUBSCRIBE 5
#define PROTO_INGEST_T_SKELETON_OUT 6
#define PROTO_INGEST_T_FRAME_OUT 7

/* Timecode standards (timecode byte 6). */
#define PROTO_TC_NONE 0
#define PROTO_TC_24 1
#define PROTO_TC_25 2
#define PROTO_TC_2997DF 3 /* 29.97 drop-frame, frames 0..29 */
#define PROTO_TC_30 4
#define PROTO_TC_50 5
#define PROTO_TC_5994 6 /* 59.94 counted like 60 (no drop-frame), frames 0..59 */
#define PROTO_TC_60 7

#define PROTO_MARKER_OCCLUDED 0x01u

/* Returns "message type" names ("description", "frame", ...) or "unknown". */
const char *proto_ingest_type_name(int type);

/* ---- header ---- */

typedef struct proto_ingest_hdr {
    uint8_t version;
    uint8_t type;
    uint16_t hdr_len;
    uint64_t session;
    uint32_t seq;
    uint16_t frag_index;
    uint16_t frag_count;
    uint32_t total_len;
    uint32_t frag_offset;
    const uint8_t *payload; /* decode: borrowed pointer into the datagram */
    size_t payload_len;     /* fragment bytes (datagram length - hdr_len) */
} proto_ingest_hdr;

/* Decodes and checks one datagram's header and fragment geometry (every rule
 * above that one datagram can show: magic, version, type, hdr_len, session
 * != 0, frag_index < frag_count <= 64, total_len <= PROTO_INGEST_MSG_MAX,
 * offset/length consistent with one fragment size S, datagram <= 1200).
 * Borrows dgram; h->payload points into it. Returns 0 or PROTO_ETRUNC,
 * PROTO_EFORMAT, PROTO_EUNSUP; on failure *h is untouched. */
int proto_ingest_hdr_decode(const uint8_t *dgram, size_t len, proto_ingest_hdr *h,
                            proto_error *err);

/* Writes the 32-byte header (hdr_len is written as 32 whatever h says;
 * payload fields are ignored). */
void proto_ingest_hdr_encode(const proto_ingest_hdr *h, uint8_t out[PROTO_INGEST_HDR_LEN]);

/* ---- fragmenter (senders and the publishing side) ---- */

/* Called once per datagram, in fragment order. dgram is borrowed for the
 * call. A nonzero return stops fragmenting and is returned by
 * proto_ingest_fragment. */
typedef int (*proto_ingest_emit_cb)(const uint8_t *dgram, size_t len, void *arg);

/* Cuts message msg[0..len) of the given type into datagrams of at most mtu
 * bytes (PROTO_INGEST_HDR_LEN+1 .. PROTO_INGEST_DGRAM_MAX; 0 means 1200)
 * and hands each to cb, built in a stack buffer. Borrows msg. Returns the
 * number of datagrams (>= 1; an empty message is one 32-byte datagram),
 * PROTO_EINVAL (session 0, bad type or mtu, more than 64 fragments needed,
 * control message over one datagram), or cb's nonzero return. */
int proto_ingest_fragment(uint8_t type, uint64_t session, uint32_t seq, const uint8_t *msg,
                          size_t len, size_t mtu, proto_ingest_emit_cb cb, void *arg);

/* The same into caller buffers: datagram i is written at bufs + i*stride
 * (stride >= mtu, or >= 1200 when mtu is 0) and its length into lens[i], for
 * at most nbufs datagrams. Returns the count, PROTO_EINVAL, or PROTO_ETRUNC
 * when nbufs is too small (buffers then undefined). */
int proto_ingest_fragment_into(uint8_t type, uint64_t session, uint32_t seq, const uint8_t *msg,
                               size_t len, size_t mtu, uint8_t *bufs, size_t stride, size_t *lens,
                               size_t nbufs);

/* Number of datagrams a message of len bytes takes at this mtu (0 = 1200),
 * or PROTO_EINVAL. */
int proto_ingest_fragment_count(size_t len, size_t mtu);

/* ---- description (type 1) ---- */

typedef char proto_ingest_name[PROTO_INGEST_NAME_MAX + 1]; /* NUL terminated */

typedef struct proto_ingest_subject_desc {
    proto_ingest_name name;
    size_t nmarkers;
    size_t first_marker; /* index of its first name in layout->markers */
} proto_ingest_subject_desc;

/* A description. Caller storage: subjects[max_subjects], markers[max_markers]
 * (markers of all subjects, subject by subject). Decoding fills layout_id,
 * nsubjects, nmarkers and the arrays; encoding reads the same fields. */
typedef struct proto_ingest_layout {
    uint32_t layout_id;
    size_t nsubjects;
    size_t nmarkers; /* total over subjects */
    size_t max_subjects;
    size_t max_markers;
    proto_ingest_subject_desc *subjects; /* borrowed [max_subjects] */
    proto_ingest_name *markers;          /* borrowed [max_markers] */
} proto_ingest_layout;

/* Points l at caller arrays (borrowed for l's life) and empties it. */
void proto_ingest_layout_init(proto_ingest_layout *l, proto_ingest_subject_desc *subjects,
                              size_t max_subjects, proto_ingest_name *markers, size_t max_markers);
/* Startup helper: a heap layout with those capacities (one allocation), or
 * NULL. Free with proto_ingest_layout_free (accepts NULL). */
proto_ingest_layout *proto_ingest_layout_new(size_t max_subjects, size_t max_markers);
void proto_ingest_layout_free(proto_ingest_layout *l);

/* Index of the subject called name, or -1. */
long proto_ingest_layout_subject(const proto_ingest_layout *l, const char *name);

/* Decodes a description payload (the reassembled message). Borrows buf.
 * Returns 0, PROTO_ETRUNC, PROTO_EFORMAT, or PROTO_EUNSUP when it holds
 * more subjects or markers than l's capacities. l is untouched on failure. */
int proto_ingest_desc_decode(const uint8_t *buf, size_t len, proto_ingest_layout *l,
                             proto_error *err);

/* Encodes l into buf[0..size). buf may be NULL with size 0 to ask for the
 * length. Returns the length, PROTO_ETRUNC (size too small), or PROTO_EINVAL
 * (a name or count the decoder would reject; err says which). */
int proto_ingest_desc_encode(const proto_ingest_layout *l, uint8_t *buf, size_t size,
                             proto_error *err);

/* ---- frame (type 2) ---- */

typedef struct proto_ingest_timecode {
    uint8_t hours, minutes, seconds, frames;
    uint16_t subframe;
    uint8_t standard; /* PROTO_TC_* */
} proto_ingest_timecode;

typedef struct proto_ingest_stage {
    proto_ingest_name name; /* e.g. "camera", "reconstruct", "label" */
    uint32_t us;
} proto_ingest_stage;

typedef struct proto_ingest_marker {
    float x, y, z; /* mm; 0 when occluded */
    uint8_t flags; /* PROTO_MARKER_OCCLUDED */
} proto_ingest_marker;

typedef struct proto_ingest_point {
    float x, y, z; /* mm */
} proto_ingest_point;

typedef struct proto_ingest_subject_frame {
    size_t nmarkers;
    size_t first_marker; /* index of its first marker in frame->markers */
} proto_ingest_subject_frame;

/* A frame. Caller storage for subjects, markers (all subjects', subject by
 * subject) and unlabelled points; stages are inline. */
typedef struct proto_ingest_frame {
    uint32_t layout_id;
    uint32_t frame_number;
    double rate;
    proto_ingest_timecode tc;
    uint64_t capture_ns;
    size_t nstages;
    proto_ingest_stage stages[PROTO_INGEST_STAGES_MAX];
    size_t nsubjects, max_subjects;
    proto_ingest_subject_frame *subjects; /* borrowed [max_subjects] */
    size_t nmarkers, max_markers;         /* labelled, total over subjects */
    proto_ingest_marker *markers;         /* borrowed [max_markers] */
    size_t nunlabelled, max_unlabelled;
    proto_ingest_point *unlabelled; /* borrowed [max_unlabelled] */
} proto_ingest_frame;

/* Points f at caller arrays (borrowed for f's life) and empties it. */
void proto_ingest_frame_init(proto_ingest_frame *f, proto_ingest_subject_frame *subjects,
                             size_t max_subjects, proto_ingest_marker *markers, size_t max_markers,
                             proto_ingest_point *unlabelled, size_t max_unlabelled);
/* Startup helper: one allocation holding the frame and its arrays, or NULL.
 * Free with proto_ingest_frame_free (accepts NULL). */
proto_ingest_frame *proto_ingest_frame_new(size_t max_subjects, size_t max_markers,
                                           size_t max_unlabelled);
void proto_ingest_frame_free(proto_ingest_frame *f);

/* Decodes a frame payload. Borrows buf. Returns 0, PROTO_ETRUNC,
 * PROTO_EFORMAT, or PROTO_EUNSUP (over f's capacities). f is untouched on
 * failure. It does not check the frame against a description: see
 * proto_ingest_frame_matches. */
int proto_ingest_frame_decode(const uint8_t *buf, size_t len, proto_ingest_frame *f,
                              proto_error *err);

/* Encodes f (buf NULL with size 0 asks for the length). Occluded markers are
 * written with zero coordinates. Returns the length, PROTO_ETRUNC or
 * PROTO_EINVAL (a value the decoder would reject; err says which). */
int proto_ingest_frame_encode(const proto_ingest_frame *f, uint8_t *buf, size_t size,
                              proto_error *err);

/* 0 when f follows l (same layout id, subject count and per-subject marker
 * counts), else PROTO_EFORMAT with err->offset -1 and a message naming the
 * first difference. */
int proto_ingest_frame_matches(const proto_ingest_frame *f, const proto_ingest_layout *l,
                               proto_error *err);

/* Checks a timecode against its standard and the capture rate (the decoder's
 * rules). Returns 0 or PROTO_EFORMAT. */
int proto_ingest_timecode_check(const proto_ingest_timecode *tc, double rate);

/* Nominal frames per second of a PROTO_TC_* standard (24, 25, 30, 30, 50,
 * 60, 60), 0 for PROTO_TC_NONE or unknown. */
int proto_ingest_tc_fps(int standard);

/* ---- subscribe (type 3); heartbeat (4) and unsubscribe (5) are empty ---- */

#define PROTO_INGEST_SUB_F_FILTERED 0x1u /* the One Euro filtered stream */
#define PROTO_INGEST_SUB_F_KNOWN 0x1u

typedef struct proto_ingest_subscribe {
    uint32_t lease_ms; /* 0 = server default */
    size_t query_len;
    char query[PROTO_INGEST_QUERY_MAX + 1]; /* NUL terminated */
    uint32_t flags; /* PROTO_INGEST_SUB_F_*; 0 is encoded as no flags field */
} proto_ingest_subscribe;

/* Returns 0, PROTO_ETRUNC, PROTO_EFORMAT (bad query, trailing bytes other
 * than the 4 of the flags) or PROTO_EUNSUP (unknown flag bits); s untouched
 * on failure. */
int proto_ingest_subscribe_decode(const uint8_t *buf, size_t len, proto_ingest_subscribe *s,
                                  proto_error *err);
/* Returns the length, PROTO_ETRUNC or PROTO_EINVAL (bad query, unknown
 * flags). The flags field is written only when flags != 0. buf NULL/size 0
 * asks. */
int proto_ingest_subscribe_encode(const proto_ingest_subscribe *s, uint8_t *buf, size_t size);

/* Iterates key=value pairs of a query string ('&' separated; a pair
 * without '=' has an empty value; empty pairs are skipped). *pos starts at
 * 0. On each pair sets borrowed spans into q and returns 1; returns 0 at the
 * end. No percent-decoding. */
typedef struct proto_query_kv {
    const char *key;
    size_t key_len;
    const char *val;
    size_t val_len;
} proto_query_kv;
int proto_query_next(const char *q, size_t len, size_t *pos, proto_query_kv *kv);

/* ---- string check shared by all decoders ---- */

/* true when s[0..len) is valid UTF-8 (no overlongs, surrogates or values
 * above U+10FFFF) without NUL or other control characters (< 0x20, 0x7f). */
bool proto_ingest_text_valid(const uint8_t *s, size_t len);

/* ---- reassembler (one per sender address) ----
 *
 * Turns datagrams into complete messages: fragments in any order, duplicate
 * fragments ignored, incomplete messages evicted when slots run out or when
 * a message max_age sequence numbers newer has started, and a new session id
 * resets everything (datagrams of the session just replaced are ignored as
 * stale, so a late datagram cannot flip the sender back). Fragments of a
 * message already completed or dropped in the last 64 sequence numbers are
 * counted (duplicate or late) and ignored, so a duplicated unfragmented
 * datagram is delivered once; an unfragmented message up to 63 sequence
 * numbers old that was not seen is still delivered. Every datagram lands in
 * exactly one of fragments, duplicates, late, malformed, too_big and
 * stale_session (so datagrams is their sum); messages, fragmented, dropped
 * and sessions count events on top. */

typedef struct proto_reasm proto_reasm; /* opaque */

typedef struct proto_reasm_config {
    size_t slots;     /* in-progress messages held at once, 1..64 */
    size_t max_msg;   /* largest message accepted, <= PROTO_INGEST_MSG_MAX */
    uint32_t max_age; /* 1..64: evict an incomplete message once one this
                            many sequence numbers newer has started */
} proto_reasm_config;

typedef struct proto_reasm_stats {
    uint64_t datagrams;     /* every push */
    uint64_t fragments;     /* fragments accepted (stored or delivered) */
    uint64_t messages;      /* complete messages delivered */
    uint64_t fragmented;    /* ... of which had more than one fragment */
    uint64_t duplicates;    /* duplicate fragments ignored */
    uint64_t late;          /* fragments of dropped/too-old messages ignored */
    uint64_t dropped;       /* incomplete messages evicted (not delivered) */
    uint64_t malformed;     /* datagrams rejected (header or inconsistency) */
    uint64_t too_big;       /* well formed, total_len > max_msg */
    uint64_t sessions;      /* sessions seen (1 after the first datagram) */
    uint64_t stale_session; /* datagrams of the previous session ignored */
} proto_reasm_stats;

/* A complete message. payload is borrowed: it points into the datagram just
 * pushed (unfragmented) or into the reassembler (fragmented), valid until
 * the next push, reset or free. */
typedef struct proto_ingest_msg {
    uint8_t type;
    uint64_t session;
    uint32_t seq;
    uint16_t frag_count;
    const uint8_t *payload;
    size_t len;
} proto_ingest_msg;

/* Bytes of caller memory proto_reasm_init needs for cfg, 0 if cfg is bad. */
size_t proto_reasm_size(const proto_reasm_config *cfg);
/* Builds a reassembler in mem[0..size) (max_align_t aligned, borrowed for
 * its life; nothing to free). Returns 0 and *out, or PROTO_EINVAL. */
int proto_reasm_init(void *mem, size_t size, const proto_reasm_config *cfg, proto_reasm **out);
/* The same on the heap (the one allocation). Returns 0, PROTO_EINVAL or
 * PROTO_ENOMEM. Free with proto_reasm_free (accepts NULL). */
int proto_reasm_new(const proto_reasm_config *cfg, proto_reasm **out);
void proto_reasm_free(proto_reasm *r);

/* Feeds one datagram (borrowed). Returns 1 and fills *msg when it completes
 * a message; 0 when it was stored, or ignored as a duplicate, late or stale
 * (see stats); PROTO_ETRUNC/PROTO_EFORMAT/PROTO_EUNSUP when it was rejected
 * (err says where: offsets into the datagram). Never allocates. */
int proto_reasm_push(proto_reasm *r, const uint8_t *dgram, size_t len, proto_ingest_msg *msg,
                     proto_error *err);

/* Drops every in-progress message (counted in dropped) and forgets the
 * session. */
void proto_reasm_reset(proto_reasm *r);
/* Messages currently incomplete. */
size_t proto_reasm_pending(const proto_reasm *r);
const proto_reasm_stats *proto_reasm_stats_get(const proto_reasm *r);

/* ---- sequence tracker (per sender, over complete messages) ---- */

typedef enum proto_seq_event {
    PROTO_SEQ_FIRST = 0, /* first message of a session (or after init) */
    PROTO_SEQ_NEXT,      /* exactly the next sequence number */
    PROTO_SEQ_GAP,       /* newer than the next: seq - next counted lost */
    PROTO_SEQ_REORDERED, /* older, not seen yet, within 64: one lost undone */
    PROTO_SEQ_DUPLICATE, /* older and already seen within 64 */
    PROTO_SEQ_LATE,      /* older than the 64-message window */
    PROTO_SEQ_RESTART    /* new session id: counters keep running */
} proto_seq_event;

/* Open struct; fields are read-only to callers. */
typedef struct proto_seqtrack {
    bool started;
    uint64_t session;
    uint32_t highest;  /* highest sequence number seen */
    uint64_t seen;     /* bit k: highest - k was seen */
    uint64_t received; /* every push */
    uint64_t in_order; /* NEXT */
    uint64_t lost;     /* gaps not (yet) filled by reordered messages */
    uint64_t reordered;
    uint64_t duplicates;
    uint64_t late;
    uint64_t restarts; /* session changes after the first session */
} proto_seqtrack;

void proto_seqtrack_init(proto_seqtrack *t);
/* Classifies one complete message and counts it. Sequence numbers compare
 * modulo 2^32 (serial arithmetic). */
proto_seq_event proto_seqtrack_push(proto_seqtrack *t, uint64_t session, uint32_t seq);

#endif
