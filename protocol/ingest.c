/* ingest.c - header, description, frame and subscribe codecs of the ingest
 * protocol (protocol/ingest.h, docs/protocol.md).
 *
 * DESIGN: every decoder runs its parser twice over the same bytes, first
 * with no output (which checks everything, including capacities and name
 * uniqueness) and then writing. So a failure never leaves a half-written
 * layout or frame behind, and the writing pass needs no error paths. The
 * parsers read through a cursor that knows the buffer length; nothing reads
 * a byte before checking that it exists. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/ingest.h"

/* ---- little-endian access ---- */

static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (unsigned)p[1] << 8); }
static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}
static uint64_t get64(const uint8_t *p)
{
    return (uint64_t)get32(p) | (uint64_t)get32(p + 4) << 32;
}
static void put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static void put32(uint8_t *p, uint32_t v)
{
    for (int i = 0; i < 4; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}
static void put64(uint8_t *p, uint64_t v)
{
    put32(p, (uint32_t)v);
    put32(p + 4, (uint32_t)(v >> 32));
}

static_assert(sizeof(float) == 4 && sizeof(double) == 8, "IEEE-754 binary32/binary64");

static int set_err(proto_error *err, int code, long off, const char *fmt, ...)
    __attribute__((format(printf, 4, 5)));

static int set_err(proto_error *err, int code, long off, const char *fmt, ...)
{
    if (err) {
        va_list ap;
        err->offset = off;
        err->line = 0;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof err->msg, fmt, ap);
        va_end(ap);
    }
    return code;
}

const char *proto_ingest_type_name(int type)
{
    switch (type) {
    case PROTO_INGEST_T_DESC: return "description";
    case PROTO_INGEST_T_FRAME: return "frame";
    case PROTO_INGEST_T_SUBSCRIBE: return "subscribe";
    case PROTO_INGEST_T_HEARTBEAT: return "heartbeat";
    case PROTO_INGEST_T_UNSUBSCRIBE: return "unsubscribe";
    case PROTO_INGEST_T_SKELETON_OUT: return "skeleton out";
    case PROTO_INGEST_T_FRAME_OUT: return "frame out";
    default: return "unknown";
    }
}

/* ---- text ---- */

bool proto_ingest_text_valid(const uint8_t *s, size_t len)
{
    size_t i = 0;
    while (i < len) {
        uint8_t c = s[i];
        if (c < 0x80) {
            if (c < 0x20 || c == 0x7f)
                return false;
            i++;
            continue;
        }
        size_t n;
        uint32_t cp, min;
        if ((c & 0xe0) == 0xc0) {
            n = 2, cp = c & 0x1fu, min = 0x80;
        } else if ((c & 0xf0) == 0xe0) {
            n = 3, cp = c & 0x0fu, min = 0x800;
        } else if ((c & 0xf8) == 0xf0) {
            n = 4, cp = c & 0x07u, min = 0x10000;
        } else {
            return false;
        }
        if (len - i < n)
            return false;
        for (size_t k = 1; k < n; k++) {
            if ((s[i + k] & 0xc0) != 0x80)
                return false;
            cp = cp << 6 | (s[i + k] & 0x3fu);
        }
        if (cp < min || cp > 0x10ffff || (cp >= 0xd800 && cp <= 0xdfff))
            return false;
        /* C1 controls (U+0080..U+009F) are control characters too. */
        if (cp < 0xa0)
            return false;
        i += n;
    }
    return true;
}

/* ---- header ---- */

/* Fragment size S pinned by one fragment (see ingest.h). */
static size_t frag_size(uint16_t index, uint16_t count, uint32_t offset, size_t payload_len)
{
    if (count <= 1)
        return payload_len;
    if (index < count - 1)
        return payload_len;
    return offset / (uint32_t)(count - 1);
}

int proto_ingest_hdr_decode(const uint8_t *d, size_t len, proto_ingest_hdr *out, proto_error *err)
{
    if (len >= 4 && memcmp(d, "BCAP", 4) != 0)
        return set_err(err, PROTO_EFORMAT, 0, "bad magic (not a bonecap datagram)");
    if (len < PROTO_INGEST_HDR_LEN)
        return set_err(err, PROTO_ETRUNC, (long)len,
                       "datagram of %zu bytes is shorter than the "
                       "32-byte header",
                       len);
    if (len > PROTO_INGEST_DGRAM_MAX)
        return set_err(err, PROTO_EFORMAT, PROTO_INGEST_DGRAM_MAX,
                       "datagram of %zu bytes is over the 1200-byte limit", len);
    proto_ingest_hdr h;
    h.version = d[4];
    h.type = d[5];
    h.hdr_len = get16(d + 6);
    h.session = get64(d + 8);
    h.seq = get32(d + 16);
    h.frag_index = get16(d + 20);
    h.frag_count = get16(d + 22);
    h.total_len = get32(d + 24);
    h.frag_offset = get32(d + 28);
    if (h.version != PROTO_INGEST_VERSION)
        return set_err(err, PROTO_EUNSUP, 4, "unsupported version %u", h.version);
    if (h.type == 0)
        return set_err(err, PROTO_EFORMAT, 5, "message type 0");
    if (h.type > PROTO_INGEST_T_FRAME_OUT)
        return set_err(err, PROTO_EUNSUP, 5, "unknown message type %u", h.type);
    if (h.hdr_len < PROTO_INGEST_HDR_LEN)
        return set_err(err, PROTO_EFORMAT, 6, "header length %u is under 32", h.hdr_len);
    if (h.hdr_len > len)
        return set_err(err, PROTO_ETRUNC, (long)len,
                       "header length %u is past the datagram's "
                       "%zu bytes",
                       h.hdr_len, len);
    if (h.session == 0)
        return set_err(err, PROTO_EFORMAT, 8, "session id 0");
    if (h.frag_count == 0 || h.frag_count > PROTO_INGEST_FRAGS_MAX)
        return set_err(err, PROTO_EFORMAT, 22, "fragment count %u is not in 1..64", h.frag_count);
    if (h.frag_index >= h.frag_count)
        return set_err(err, PROTO_EFORMAT, 20, "fragment index %u is not under the count %u",
                       h.frag_index, h.frag_count);
    if (h.type >= PROTO_INGEST_T_SUBSCRIBE && h.type <= PROTO_INGEST_T_UNSUBSCRIBE &&
        h.frag_count != 1)
        return set_err(err, PROTO_EFORMAT, 22, "%s message in %u fragments (must be one)",
                       proto_ingest_type_name(h.type), h.frag_count);
    if (h.total_len > PROTO_INGEST_MSG_MAX)
        return set_err(err, PROTO_EFORMAT, 24, "message length %u is over %d", h.total_len,
                       PROTO_INGEST_MSG_MAX);
    size_t pl = len - h.hdr_len;
    h.payload = d + h.hdr_len;
    h.payload_len = pl;
    size_t room = PROTO_INGEST_DGRAM_MAX - h.hdr_len;
    if (h.frag_count == 1) {
        if (h.frag_offset != 0)
            return set_err(err, PROTO_EFORMAT, 28, "unfragmented message at offset %u",
                           h.frag_offset);
        if (pl < h.total_len)
            return set_err(err, PROTO_ETRUNC, (long)len, "message of %u bytes has %zu", h.total_len,
                           pl);
        if (pl > h.total_len)
            return set_err(err, PROTO_EFORMAT, (long)(h.hdr_len + h.total_len),
                           "%zu trailing bytes after the message", pl - h.total_len);
    } else if (h.frag_index < h.frag_count - 1) {
        size_t s = pl;
        if (s == 0)
            return set_err(err, PROTO_EFORMAT, (long)len, "empty fragment");
        if (h.frag_offset != (uint64_t)h.frag_index * s)
            return set_err(err, PROTO_EFORMAT, 28,
                           "fragment %u of %zu bytes at offset %u "
                           "(want %zu)",
                           h.frag_index, s, h.frag_offset, h.frag_index * s);
        if ((uint64_t)(h.frag_count - 1) * s >= h.total_len ||
            (uint64_t)h.frag_count * s < h.total_len)
            return set_err(err, PROTO_EFORMAT, 24,
                           "message length %u does not take %u "
                           "fragments of %zu bytes",
                           h.total_len, h.frag_count, s);
    } else {
        if (pl == 0)
            return set_err(err, PROTO_ETRUNC, (long)len, "empty last fragment");
        if ((uint64_t)h.frag_offset + pl < h.total_len)
            return set_err(err, PROTO_ETRUNC, (long)len,
                           "last fragment ends at %zu, message "
                           "length %u",
                           h.frag_offset + pl, h.total_len);
        if (h.frag_offset >= h.total_len)
            return set_err(err, PROTO_EFORMAT, 28,
                           "fragment offset %u is past the message "
                           "length %u",
                           h.frag_offset, h.total_len);
        if ((uint64_t)h.frag_offset + pl > h.total_len)
            return set_err(err, PROTO_EFORMAT, (long)(h.hdr_len + (h.total_len - h.frag_offset)),
                           "last fragment runs past the message length %u", h.total_len);
        size_t s = frag_size(h.frag_index, h.frag_count, h.frag_offset, pl);
        if (h.frag_offset % (uint32_t)(h.frag_count - 1) != 0 || s == 0 || s > room || pl > s)
            return set_err(err, PROTO_EFORMAT, 28,
                           "last fragment offset %u does not follow "
                           "%u fragments of equal size",
                           h.frag_offset, h.frag_count - 1);
    }
    *out = h;
    return 0;
}

void proto_ingest_hdr_encode(const proto_ingest_hdr *h, uint8_t out[PROTO_INGEST_HDR_LEN])
{
    memcpy(out, "BCAP", 4);
    out[4] = h->version;
    out[5] = h->type;
    put16(out + 6, PROTO_INGEST_HDR_LEN);
    put64(out + 8, h->session);
    put32(out + 16, h->seq);
    put16(out + 20, h->frag_index);
    put16(out + 22, h->frag_count);
    put32(out + 24, h->total_len);
    put32(out + 28, h->frag_offset);
}

/* ---- reading cursor ---- */

typedef struct cur {
    const uint8_t *p;
    size_t len, off;
    proto_error *err;
} cur;

static int need(cur *c, size_t n, const char *what)
{
    if (c->len - c->off < n)
        return set_err(c->err, PROTO_ETRUNC, (long)c->len, "message ends inside %s", what);
    return 0;
}

#define NEED(c, n, what)                                                                           \
    do {                                                                                           \
        int need_rc_ = need((c), (n), (what));                                                     \
        if (need_rc_)                                                                              \
            return need_rc_;                                                                       \
    } while (0)

static uint8_t rd8(cur *c) { return c->p[c->off++]; }
static uint16_t rd16(cur *c)
{
    uint16_t v = get16(c->p + c->off);
    c->off += 2;
    return v;
}
static uint32_t rd32(cur *c)
{
    uint32_t v = get32(c->p + c->off);
    c->off += 4;
    return v;
}
static uint64_t rd64(cur *c)
{
    uint64_t v = get64(c->p + c->off);
    c->off += 8;
    return v;
}
static float rdf32(cur *c)
{
    uint32_t u = rd32(c);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
static double rdf64(cur *c)
{
    uint64_t u = rd64(c);
    double f;
    memcpy(&f, &u, sizeof f);
    return f;
}

/* Reads u8 length + name; sets *at to the name's offset. */
static int rd_name(cur *c, size_t *at, size_t *n, const char *what)
{
    NEED(c, 1, what);
    size_t start = c->off;
    size_t len = rd8(c);
    if (len == 0 || len > PROTO_INGEST_NAME_MAX)
        return set_err(c->err, PROTO_EFORMAT, (long)start, "%s length %zu is not in 1..63", what,
                       len);
    NEED(c, len, what);
    if (!proto_ingest_text_valid(c->p + c->off, len))
        return set_err(c->err, PROTO_EFORMAT, (long)c->off,
                       "%s is not UTF-8 text without control characters", what);
    *at = c->off;
    *n = len;
    c->off += len;
    return 0;
}

static void copy_name(proto_ingest_name dst, const uint8_t *src, size_t n)
{
    memcpy(dst, src, n);
    dst[n] = '\0';
}

static int check_end(cur *c)
{
    if (c->off != c->len)
        return set_err(c->err, PROTO_EFORMAT, (long)c->off, "%zu trailing bytes after the message",
                       c->len - c->off);
    return 0;
}

/* Reads a u16 count of `what` (bounds-checked by the caller): more than the
 * protocol's limit is PROTO_EFORMAT, more than the receiver's room
 * PROTO_EUNSUP. */
static int rd_count(cur *c, const char *what, size_t limit, size_t room, size_t *out)
{
    size_t at = c->off;
    size_t n = rd16(c);
    if (n > limit)
        return set_err(c->err, PROTO_EFORMAT, (long)at, "%zu %s (limit %zu)", n, what, limit);
    if (n > room)
        return set_err(c->err, PROTO_EUNSUP, (long)at,
                       "%zu %s, more than the %zu this receiver holds", n, what, room);
    *out = n;
    return 0;
}

/* Reads subject s's u16 marker count, given the total markers before it and
 * the receiver's max_markers. */
static int rd_marker_count(cur *c, size_t s, size_t total, size_t max_markers, size_t *out)
{
    NEED(c, 2, "a marker count");
    size_t at = c->off;
    size_t nm = rd16(c);
    if (nm > PROTO_INGEST_MARKERS_MAX)
        return set_err(c->err, PROTO_EFORMAT, (long)at, "subject %zu has %zu markers (limit %d)", s,
                       nm, PROTO_INGEST_MARKERS_MAX);
    if (nm > max_markers - total)
        return set_err(c->err, PROTO_EUNSUP, (long)at,
                       "more than the %zu markers this receiver holds", max_markers);
    *out = nm;
    return 0;
}

/* A parser reads one message from c and fills out when it is not NULL,
 * within the capacities of cap (the same object). parse_twice runs it first
 * check-only, reporting the first error to err, trailing bytes included, then
 * again to write, which cannot fail: so the output is written only on
 * success. */
typedef int (*parse_fn)(cur *c, void *out, const void *cap);

static int parse_twice(parse_fn parse, const uint8_t *buf, size_t len, void *obj, proto_error *err)
{
    cur c = {buf, len, 0, err};
    int rc = parse(&c, NULL, obj);
    if (rc == 0)
        rc = check_end(&c);
    if (rc)
        return rc;
    cur w = {buf, len, 0, NULL};
    rc = parse(&w, obj, obj);
    assert(rc == 0);
    return rc;
}

/* ---- description ---- */

void proto_ingest_layout_init(proto_ingest_layout *l, proto_ingest_subject_desc *subjects,
                              size_t max_subjects, proto_ingest_name *markers, size_t max_markers)
{
    memset(l, 0, sizeof *l);
    l->subjects = subjects;
    l->max_subjects = max_subjects;
    l->markers = markers;
    l->max_markers = max_markers;
}

proto_ingest_layout *proto_ingest_layout_new(size_t max_subjects, size_t max_markers)
{
    size_t head = sizeof(proto_ingest_layout);
    head = (head + 15) & ~(size_t)15;
    if (max_subjects > SIZE_MAX / 4 / sizeof(proto_ingest_subject_desc) ||
        max_markers > SIZE_MAX / 4 / sizeof(proto_ingest_name))
        return NULL;
    size_t subj = max_subjects * sizeof(proto_ingest_subject_desc);
    subj = (subj + 15) & ~(size_t)15;
    uint8_t *m = calloc(1, head + subj + max_markers * sizeof(proto_ingest_name) + 1);
    if (!m)
        return NULL;
    proto_ingest_layout *l = (proto_ingest_layout *)m;
    proto_ingest_layout_init(l, (proto_ingest_subject_desc *)(m + head), max_subjects,
                             (proto_ingest_name *)(m + head + subj), max_markers);
    return l;
}

void proto_ingest_layout_free(proto_ingest_layout *l) { free(l); }

long proto_ingest_layout_subject(const proto_ingest_layout *l, const char *name)
{
    for (size_t i = 0; i < l->nsubjects; i++)
        if (strcmp(l->subjects[i].name, name) == 0)
            return (long)i;
    return -1;
}

static bool span_eq(const uint8_t *p, size_t a, size_t alen, size_t b, size_t blen)
{
    return alen == blen && memcmp(p + a, p + b, alen) == 0;
}

/* A parse_fn: out is the proto_ingest_layout to fill (NULL: check only), cap
 * the one whose capacities bound it. */
static int desc_parse(cur *c, void *out, const void *cap)
{
    proto_ingest_layout *l = out;
    size_t max_subjects = ((const proto_ingest_layout *)cap)->max_subjects;
    size_t max_markers = ((const proto_ingest_layout *)cap)->max_markers;
    uint32_t subj_at[PROTO_INGEST_SUBJECTS_MAX];
    uint8_t subj_len[PROTO_INGEST_SUBJECTS_MAX];
    uint32_t mk_at[PROTO_INGEST_MARKERS_MAX];
    uint8_t mk_len[PROTO_INGEST_MARKERS_MAX];
    NEED(c, 6, "the description header");
    uint32_t layout_id = rd32(c);
    size_t nsubj;
    int rc = rd_count(c, "subjects", PROTO_INGEST_SUBJECTS_MAX, max_subjects, &nsubj);
    if (rc)
        return rc;
    size_t total = 0;
    for (size_t s = 0; s < nsubj; s++) {
        size_t at, n, nm;
        rc = rd_name(c, &at, &n, "a subject name");
        if (rc)
            return rc;
        for (size_t k = 0; k < s; k++)
            if (span_eq(c->p, subj_at[k], subj_len[k], at, n))
                return set_err(c->err, PROTO_EFORMAT, (long)at,
                               "subject %zu repeats the name of "
                               "subject %zu",
                               s, k);
        subj_at[s] = (uint32_t)at;
        subj_len[s] = (uint8_t)n;
        rc = rd_marker_count(c, s, total, max_markers, &nm);
        if (rc)
            return rc;
        if (l) {
            copy_name(l->subjects[s].name, c->p + at, n);
            l->subjects[s].nmarkers = nm;
            l->subjects[s].first_marker = total;
        }
        for (size_t m = 0; m < nm; m++) {
            rc = rd_name(c, &at, &n, "a marker name");
            if (rc)
                return rc;
            if (!l) {
                for (size_t k = 0; k < m; k++)
                    if (span_eq(c->p, mk_at[k], mk_len[k], at, n))
                        return set_err(c->err, PROTO_EFORMAT, (long)at,
                                       "subject %zu: marker %zu repeats marker %zu", s, m, k);
                mk_at[m] = (uint32_t)at;
                mk_len[m] = (uint8_t)n;
            } else {
                copy_name(l->markers[total + m], c->p + at, n);
            }
        }
        total += nm;
    }
    if (l) {
        l->layout_id = layout_id;
        l->nsubjects = nsubj;
        l->nmarkers = total;
    }
    return 0;
}

int proto_ingest_desc_decode(const uint8_t *buf, size_t len, proto_ingest_layout *l,
                             proto_error *err)
{
    if (!l || (!buf && len))
        return set_err(err, PROTO_EINVAL, -1, "no layout or buffer");
    return parse_twice(desc_parse, buf, len, l, err);
}

/* ---- writing cursor: counts always, writes what fits ---- */

typedef struct wcur {
    uint8_t *p;
    size_t size, off;
} wcur;

static void wr(wcur *w, const void *src, size_t n)
{
    if (w->p && n <= w->size && w->off <= w->size - n)
        memcpy(w->p + w->off, src, n);
    w->off += n;
}
static void wr8(wcur *w, uint8_t v) { wr(w, &v, 1); }
static void wr16(wcur *w, uint16_t v)
{
    uint8_t b[2];
    put16(b, v);
    wr(w, b, 2);
}
static void wr32(wcur *w, uint32_t v)
{
    uint8_t b[4];
    put32(b, v);
    wr(w, b, 4);
}
static void wr64(wcur *w, uint64_t v)
{
    uint8_t b[8];
    put64(b, v);
    wr(w, b, 8);
}
static void wrf32(wcur *w, float f)
{
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    wr32(w, u);
}
static void wrf64(wcur *w, double f)
{
    uint64_t u;
    memcpy(&u, &f, sizeof u);
    wr64(w, u);
}
static void wr_name(wcur *w, const char *s)
{
    size_t n = strlen(s);
    wr8(w, (uint8_t)n);
    wr(w, s, n);
}

static int wfinish(const wcur *w, uint8_t *buf, size_t size)
{
    if (w->off > PROTO_INGEST_MSG_MAX)
        return PROTO_EINVAL;
    if (buf && w->off > size)
        return PROTO_ETRUNC;
    if (!buf && size)
        return PROTO_EINVAL;
    return (int)w->off;
}

/* A name the decoder would accept. */
static bool name_ok(const char *s)
{
    size_t n = strnlen(s, PROTO_INGEST_NAME_MAX + 1);
    return n >= 1 && n <= PROTO_INGEST_NAME_MAX && proto_ingest_text_valid((const uint8_t *)s, n);
}

int proto_ingest_desc_encode(const proto_ingest_layout *l, uint8_t *buf, size_t size,
                             proto_error *err)
{
    if (!l || l->nsubjects > PROTO_INGEST_SUBJECTS_MAX || (l->nsubjects && !l->subjects))
        return set_err(err, PROTO_EINVAL, -1, "no layout, or more than %d subjects",
                       PROTO_INGEST_SUBJECTS_MAX);
    for (size_t s = 0; s < l->nsubjects; s++) {
        const proto_ingest_subject_desc *sd = &l->subjects[s];
        if (!name_ok(sd->name))
            return set_err(err, PROTO_EINVAL, -1, "subject %zu: bad name", s);
        for (size_t k = 0; k < s; k++)
            if (strcmp(l->subjects[k].name, sd->name) == 0)
                return set_err(err, PROTO_EINVAL, -1, "subject %zu repeats subject %zu", s, k);
        if (sd->nmarkers > PROTO_INGEST_MARKERS_MAX || sd->first_marker > l->nmarkers ||
            sd->nmarkers > l->nmarkers - sd->first_marker || (sd->nmarkers && !l->markers))
            return set_err(err, PROTO_EINVAL, -1, "subject %zu: marker range out of the layout", s);
        for (size_t m = 0; m < sd->nmarkers; m++) {
            const char *name = l->markers[sd->first_marker + m];
            if (!name_ok(name))
                return set_err(err, PROTO_EINVAL, -1, "subject %zu marker %zu: bad name", s, m);
            for (size_t k = 0; k < m; k++)
                if (strcmp(l->markers[sd->first_marker + k], name) == 0)
                    return set_err(err, PROTO_EINVAL, -1,
                                   "subject %zu: marker %zu repeats "
                                   "marker %zu",
                                   s, m, k);
        }
    }
    wcur w = {buf, size, 0};
    wr32(&w, l->layout_id);
    wr16(&w, (uint16_t)l->nsubjects);
    for (size_t s = 0; s < l->nsubjects; s++) {
        const proto_ingest_subject_desc *sd = &l->subjects[s];
        wr_name(&w, sd->name);
        wr16(&w, (uint16_t)sd->nmarkers);
        for (size_t m = 0; m < sd->nmarkers; m++)
            wr_name(&w, l->markers[sd->first_marker + m]);
    }
    int rc = wfinish(&w, buf, size);
    if (rc == PROTO_EINVAL)
        return set_err(err, rc, -1, buf || !size ? "message over %d bytes" : "size without buffer",
                       PROTO_INGEST_MSG_MAX);
    return rc;
}

/* ---- frame ---- */

int proto_ingest_tc_fps(int standard)
{
    static const int fps[] = {0, 24, 25, 30, 30, 50, 60, 60};
    return standard >= 0 && standard <= PROTO_TC_60 ? fps[standard] : 0;
}

/* Subframes per frame at this capture rate: ceil(rate / real fps). */
static double tc_real_fps(int standard)
{
    switch (standard) {
    case PROTO_TC_2997DF: return 30000.0 / 1001.0;
    case PROTO_TC_5994: return 60000.0 / 1001.0;
    default: return proto_ingest_tc_fps(standard);
    }
}

static bool rate_ok(double r) { return isfinite(r) && r > 0 && r <= PROTO_INGEST_RATE_MAX; }

int proto_ingest_timecode_check(const proto_ingest_timecode *tc, double rate)
{
    if (tc->standard == PROTO_TC_NONE)
        return tc->hours || tc->minutes || tc->seconds || tc->frames || tc->subframe ? PROTO_EFORMAT
                                                                                     : 0;
    int fps = proto_ingest_tc_fps(tc->standard);
    if (fps == 0 || tc->hours > 23 || tc->minutes > 59 || tc->seconds > 59 || tc->frames >= fps)
        return PROTO_EFORMAT;
    if (tc->standard == PROTO_TC_2997DF && tc->seconds == 0 && tc->minutes % 10 != 0 &&
        tc->frames < 2)
        return PROTO_EFORMAT;
    if (!rate_ok(rate))
        return PROTO_EFORMAT;
    double per = ceil(rate / tc_real_fps(tc->standard) - 1e-9);
    if (per < 1)
        per = 1;
    return tc->subframe >= per ? PROTO_EFORMAT : 0;
}

static bool coord_ok(float v) { return isfinite(v) && fabsf(v) <= PROTO_INGEST_COORD_MAX; }

static int rd_xyz(cur *c, float xyz[3], const char *what)
{
    for (int k = 0; k < 3; k++) {
        size_t at = c->off;
        xyz[k] = rdf32(c);
        if (!coord_ok(xyz[k]))
            return set_err(c->err, PROTO_EFORMAT, (long)at, "%s: coordinate %c is %s", what,
                           "xyz"[k], isfinite(xyz[k]) ? "over 1e6 mm" : "not finite");
    }
    return 0;
}

/* A parse_fn: out is the proto_ingest_frame to fill (NULL: check only), cap
 * the one whose capacities bound it. */
static int frame_parse(cur *c, void *out, const void *cap)
{
    proto_ingest_frame *f = out;
    const proto_ingest_frame *fc = cap;
    NEED(c, 4 + 4 + 8 + 8 + 8 + 1, "the frame header");
    uint32_t layout_id = rd32(c);
    uint32_t frame_number = rd32(c);
    size_t rate_at = c->off;
    double rate = rdf64(c);
    if (!rate_ok(rate))
        return set_err(c->err, PROTO_EFORMAT, (long)rate_at, "frame rate is not in (0, 10000] Hz");
    size_t tc_at = c->off;
    proto_ingest_timecode tc;
    memset(&tc, 0, sizeof tc); /* padding too: callers may compare with memcmp */
    tc.hours = rd8(c);
    tc.minutes = rd8(c);
    tc.seconds = rd8(c);
    tc.frames = rd8(c);
    tc.subframe = rd16(c);
    tc.standard = rd8(c);
    uint8_t reserved = rd8(c);
    if (tc.standard > PROTO_TC_60)
        return set_err(c->err, PROTO_EFORMAT, (long)tc_at + 6, "timecode standard %u", tc.standard);
    if (reserved)
        return set_err(c->err, PROTO_EFORMAT, (long)tc_at + 7, "timecode reserved byte is not 0");
    if (proto_ingest_timecode_check(&tc, rate))
        return set_err(c->err, PROTO_EFORMAT, (long)tc_at,
                       "timecode %02u:%02u:%02u:%02u.%u is out of range for its standard", tc.hours,
                       tc.minutes, tc.seconds, tc.frames, tc.subframe);
    uint64_t capture_ns = rd64(c);
    size_t stages_at = c->off;
    size_t nstages = rd8(c);
    if (nstages > PROTO_INGEST_STAGES_MAX)
        return set_err(c->err, PROTO_EFORMAT, (long)stages_at, "%zu latency stages (limit %d)",
                       nstages, PROTO_INGEST_STAGES_MAX);
    for (size_t i = 0; i < nstages; i++) {
        size_t at, n;
        int rc = rd_name(c, &at, &n, "a latency stage name");
        if (rc)
            return rc;
        NEED(c, 4, "a latency stage");
        uint32_t us = rd32(c);
        if (f) {
            copy_name(f->stages[i].name, c->p + at, n);
            f->stages[i].us = us;
        }
    }
    NEED(c, 2, "the subject count");
    size_t nsubj;
    int rc = rd_count(c, "subjects", PROTO_INGEST_SUBJECTS_MAX, fc->max_subjects, &nsubj);
    if (rc)
        return rc;
    size_t total = 0;
    for (size_t s = 0; s < nsubj; s++) {
        size_t nm;
        rc = rd_marker_count(c, s, total, fc->max_markers, &nm);
        if (rc)
            return rc;
        NEED(c, nm * 13, "a subject's markers");
        if (f) {
            f->subjects[s].nmarkers = nm;
            f->subjects[s].first_marker = total;
        }
        for (size_t m = 0; m < nm; m++) {
            size_t at = c->off;
            float xyz[3];
            for (int k = 0; k < 3; k++)
                xyz[k] = rdf32(c);
            size_t flags_at = c->off;
            uint8_t flags = rd8(c);
            if (flags & ~PROTO_MARKER_OCCLUDED)
                return set_err(c->err, PROTO_EFORMAT, (long)flags_at,
                               "subject %zu marker %zu: reserved flag bits 0x%02x", s, m,
                               flags & ~PROTO_MARKER_OCCLUDED);
            if (flags & PROTO_MARKER_OCCLUDED) {
                xyz[0] = xyz[1] = xyz[2] = 0.0f;
            } else {
                for (int k = 0; k < 3; k++)
                    if (!coord_ok(xyz[k]))
                        return set_err(c->err, PROTO_EFORMAT, (long)(at + 4 * (size_t)k),
                                       "subject %zu marker %zu: coordinate %c is %s", s, m,
                                       "xyz"[k], isfinite(xyz[k]) ? "over 1e6 mm" : "not finite");
            }
            if (f) {
                proto_ingest_marker *mk = &f->markers[total + m];
                mk->x = xyz[0];
                mk->y = xyz[1];
                mk->z = xyz[2];
                mk->flags = flags;
            }
        }
        total += nm;
    }
    NEED(c, 2, "the unlabelled count");
    size_t nu;
    rc = rd_count(c, "unlabelled markers", PROTO_INGEST_UNLABELLED_MAX, fc->max_unlabelled, &nu);
    if (rc)
        return rc;
    NEED(c, nu * 12, "the unlabelled markers");
    for (size_t i = 0; i < nu; i++) {
        float xyz[3];
        rc = rd_xyz(c, xyz, "unlabelled marker");
        if (rc)
            return rc;
        if (f) {
            f->unlabelled[i].x = xyz[0];
            f->unlabelled[i].y = xyz[1];
            f->unlabelled[i].z = xyz[2];
        }
    }
    if (f) {
        f->layout_id = layout_id;
        f->frame_number = frame_number;
        f->rate = rate;
        f->tc = tc;
        f->capture_ns = capture_ns;
        f->nstages = nstages;
        f->nsubjects = nsubj;
        f->nmarkers = total;
        f->nunlabelled = nu;
    }
    return 0;
}

int proto_ingest_frame_decode(const uint8_t *buf, size_t len, proto_ingest_frame *f,
                              proto_error *err)
{
    if (!f || (!buf && len))
        return set_err(err, PROTO_EINVAL, -1, "no frame or buffer");
    return parse_twice(frame_parse, buf, len, f, err);
}

void proto_ingest_frame_init(proto_ingest_frame *f, proto_ingest_subject_frame *subjects,
                             size_t max_subjects, proto_ingest_marker *markers, size_t max_markers,
                             proto_ingest_point *unlabelled, size_t max_unlabelled)
{
    memset(f, 0, sizeof *f);
    f->subjects = subjects;
    f->max_subjects = max_subjects;
    f->markers = markers;
    f->max_markers = max_markers;
    f->unlabelled = unlabelled;
    f->max_unlabelled = max_unlabelled;
}

proto_ingest_frame *proto_ingest_frame_new(size_t max_subjects, size_t max_markers,
                                           size_t max_unlabelled)
{
    const size_t a = 16;
    size_t lim = SIZE_MAX / 8 / sizeof(proto_ingest_marker);
    if (max_subjects > lim || max_markers > lim || max_unlabelled > lim)
        return NULL;
    size_t head = (sizeof(proto_ingest_frame) + a - 1) & ~(a - 1);
    size_t subj = (max_subjects * sizeof(proto_ingest_subject_frame) + a - 1) & ~(a - 1);
    size_t mk = (max_markers * sizeof(proto_ingest_marker) + a - 1) & ~(a - 1);
    size_t un = max_unlabelled * sizeof(proto_ingest_point);
    uint8_t *m = calloc(1, head + subj + mk + un + 1);
    if (!m)
        return NULL;
    proto_ingest_frame *f = (proto_ingest_frame *)m;
    proto_ingest_frame_init(f, (proto_ingest_subject_frame *)(m + head), max_subjects,
                            (proto_ingest_marker *)(m + head + subj), max_markers,
                            (proto_ingest_point *)(m + head + subj + mk), max_unlabelled);
    return f;
}

void proto_ingest_frame_free(proto_ingest_frame *f) { free(f); }

int proto_ingest_frame_encode(const proto_ingest_frame *f, uint8_t *buf, size_t size,
                              proto_error *err)
{
    if (!f)
        return set_err(err, PROTO_EINVAL, -1, "no frame");
    if (!rate_ok(f->rate))
        return set_err(err, PROTO_EINVAL, -1, "frame rate is not in (0, 10000] Hz");
    if (proto_ingest_timecode_check(&f->tc, f->rate))
        return set_err(err, PROTO_EINVAL, -1, "timecode out of range for its standard");
    if (f->nstages > PROTO_INGEST_STAGES_MAX)
        return set_err(err, PROTO_EINVAL, -1, "more than %d latency stages",
                       PROTO_INGEST_STAGES_MAX);
    for (size_t i = 0; i < f->nstages; i++)
        if (!name_ok(f->stages[i].name))
            return set_err(err, PROTO_EINVAL, -1, "latency stage %zu: bad name", i);
    if (f->nsubjects > PROTO_INGEST_SUBJECTS_MAX || (f->nsubjects && !f->subjects))
        return set_err(err, PROTO_EINVAL, -1, "more than %d subjects", PROTO_INGEST_SUBJECTS_MAX);
    for (size_t s = 0; s < f->nsubjects; s++) {
        const proto_ingest_subject_frame *sf = &f->subjects[s];
        if (sf->nmarkers > PROTO_INGEST_MARKERS_MAX || sf->first_marker > f->nmarkers ||
            sf->nmarkers > f->nmarkers - sf->first_marker || (sf->nmarkers && !f->markers))
            return set_err(err, PROTO_EINVAL, -1, "subject %zu: marker range out of the frame", s);
        for (size_t m = 0; m < sf->nmarkers; m++) {
            const proto_ingest_marker *mk = &f->markers[sf->first_marker + m];
            if (mk->flags & ~PROTO_MARKER_OCCLUDED)
                return set_err(err, PROTO_EINVAL, -1, "subject %zu marker %zu: unknown flags", s,
                               m);
            if (!(mk->flags & PROTO_MARKER_OCCLUDED) &&
                !(coord_ok(mk->x) && coord_ok(mk->y) && coord_ok(mk->z)))
                return set_err(err, PROTO_EINVAL, -1,
                               "subject %zu marker %zu: coordinate not "
                               "finite or over 1e6 mm (send it occluded)",
                               s, m);
        }
    }
    if (f->nunlabelled > PROTO_INGEST_UNLABELLED_MAX || (f->nunlabelled && !f->unlabelled))
        return set_err(err, PROTO_EINVAL, -1, "more than %d unlabelled markers",
                       PROTO_INGEST_UNLABELLED_MAX);
    for (size_t i = 0; i < f->nunlabelled; i++) {
        const proto_ingest_point *p = &f->unlabelled[i];
        if (!(coord_ok(p->x) && coord_ok(p->y) && coord_ok(p->z)))
            return set_err(err, PROTO_EINVAL, -1,
                           "unlabelled marker %zu: coordinate not finite "
                           "or over 1e6 mm",
                           i);
    }
    wcur w = {buf, size, 0};
    wr32(&w, f->layout_id);
    wr32(&w, f->frame_number);
    wrf64(&w, f->rate);
    wr8(&w, f->tc.hours);
    wr8(&w, f->tc.minutes);
    wr8(&w, f->tc.seconds);
    wr8(&w, f->tc.frames);
    wr16(&w, f->tc.subframe);
    wr8(&w, f->tc.standard);
    wr8(&w, 0);
    wr64(&w, f->capture_ns);
    wr8(&w, (uint8_t)f->nstages);
    for (size_t i = 0; i < f->nstages; i++) {
        wr_name(&w, f->stages[i].name);
        wr32(&w, f->stages[i].us);
    }
    wr16(&w, (uint16_t)f->nsubjects);
    for (size_t s = 0; s < f->nsubjects; s++) {
        const proto_ingest_subject_frame *sf = &f->subjects[s];
        wr16(&w, (uint16_t)sf->nmarkers);
        for (size_t m = 0; m < sf->nmarkers; m++) {
            const proto_ingest_marker *mk = &f->markers[sf->first_marker + m];
            bool occ = mk->flags & PROTO_MARKER_OCCLUDED;
            wrf32(&w, occ ? 0.0f : mk->x);
            wrf32(&w, occ ? 0.0f : mk->y);
            wrf32(&w, occ ? 0.0f : mk->z);
            wr8(&w, mk->flags);
        }
    }
    wr16(&w, (uint16_t)f->nunlabelled);
    for (size_t i = 0; i < f->nunlabelled; i++) {
        wrf32(&w, f->unlabelled[i].x);
        wrf32(&w, f->unlabelled[i].y);
        wrf32(&w, f->unlabelled[i].z);
    }
    int rc = wfinish(&w, buf, size);
    if (rc == PROTO_EINVAL)
        return set_err(err, rc, -1, buf || !size ? "message over %d bytes" : "size without buffer",
                       PROTO_INGEST_MSG_MAX);
    return rc;
}

int proto_ingest_frame_matches(const proto_ingest_frame *f, const proto_ingest_layout *l,
                               proto_error *err)
{
    if (f->layout_id != l->layout_id)
        return set_err(err, PROTO_EFORMAT, -1,
                       "frame follows layout %u, the description is "
                       "layout %u",
                       f->layout_id, l->layout_id);
    if (f->nsubjects != l->nsubjects)
        return set_err(err, PROTO_EFORMAT, -1, "frame has %zu subjects, the description %zu",
                       f->nsubjects, l->nsubjects);
    for (size_t s = 0; s < f->nsubjects; s++)
        if (f->subjects[s].nmarkers != l->subjects[s].nmarkers)
            return set_err(err, PROTO_EFORMAT, -1,
                           "subject %s: frame has %zu markers, the "
                           "description %zu",
                           l->subjects[s].name, f->subjects[s].nmarkers, l->subjects[s].nmarkers);
    return 0;
}

/* ---- subscribe ---- */

int proto_ingest_subscribe_decode(const uint8_t *buf, size_t len, proto_ingest_subscribe *s,
                                  proto_error *err)
{
    if (!s || (!buf && len))
        return set_err(err, PROTO_EINVAL, -1, "no subscription or buffer");
    cur c = {buf, len, 0, err};
    NEED(&c, 6, "the subscribe header");
    uint32_t lease = rd32(&c);
    size_t qat = c.off;
    size_t qn = rd16(&c);
    if (qn > PROTO_INGEST_QUERY_MAX)
        return set_err(err, PROTO_EFORMAT, (long)qat, "query of %zu bytes (limit %d)", qn,
                       PROTO_INGEST_QUERY_MAX);
    NEED(&c, qn, "the query string");
    if (!proto_ingest_text_valid(buf + c.off, qn))
        return set_err(err, PROTO_EFORMAT, (long)c.off,
                       "query is not UTF-8 text without control characters");
    const uint8_t *q = buf + c.off;
    c.off += qn;
    /* the optional flags: exactly 4 more bytes; any other tail is garbage */
    uint32_t flags = 0;
    if (c.len - c.off == 4) {
        size_t fat = c.off;
        flags = rd32(&c);
        if (flags & ~PROTO_INGEST_SUB_F_KNOWN)
            return set_err(err, PROTO_EUNSUP, (long)fat, "unknown subscribe flags 0x%08x",
                           (unsigned)(flags & ~PROTO_INGEST_SUB_F_KNOWN));
    }
    int rc = check_end(&c);
    if (rc)
        return rc;
    s->lease_ms = lease;
    s->flags = flags;
    s->query_len = qn;
    if (qn)
        memcpy(s->query, q, qn);
    s->query[qn] = '\0';
    return 0;
}

int proto_ingest_subscribe_encode(const proto_ingest_subscribe *s, uint8_t *buf, size_t size)
{
    if (!s || s->query_len > PROTO_INGEST_QUERY_MAX ||
        !proto_ingest_text_valid((const uint8_t *)s->query, s->query_len) ||
        (s->flags & ~PROTO_INGEST_SUB_F_KNOWN))
        return PROTO_EINVAL;
    wcur w = {buf, size, 0};
    wr32(&w, s->lease_ms);
    wr16(&w, (uint16_t)s->query_len);
    wr(&w, s->query, s->query_len);
    if (s->flags) /* 0: the message of subscribers before the flags */
        wr32(&w, s->flags);
    return wfinish(&w, buf, size);
}

int proto_query_next(const char *q, size_t len, size_t *pos, proto_query_kv *kv)
{
    while (*pos < len) {
        size_t start = *pos, end = start;
        while (end < len && q[end] != '&')
            end++;
        *pos = end < len ? end + 1 : end;
        if (end == start)
            continue;
        size_t eq = start;
        while (eq < end && q[eq] != '=')
            eq++;
        kv->key = q + start;
        kv->key_len = eq - start;
        kv->val = eq < end ? q + eq + 1 : q + end;
        kv->val_len = eq < end ? end - eq - 1 : 0;
        return 1;
    }
    return 0;
}
