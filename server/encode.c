/* encode.c - buffer pool, subscriber formats and the per-frame encoding
 * cache (encode.h has the design). */
#include <assert.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "server/config.h"
#include "server/encode.h"
#include "solver/solve.h"

#define ENC_MAGIC 0x42434e45u /* "ENCB" */
#define SKEL_CACHE_MAX 16

typedef struct cache_entry {
    uint64_t hash;
    int kind; /* 0 message, 1 UDP datagram set */
    size_t key_len;
    char key[SRV_KEY_MAX];
    srv_buf *buf; /* one reference */
} cache_entry;

typedef struct full_frame {
    bool built;
    proto_frame f;
    proto_subject_frame *subjects;
    proto_bone_frame *bones;
    const char **gap_names;
    double *gaps;
} full_frame;

/* Which subject the filter state of a position belongs to. */
typedef struct filt_subject {
    const solver_subject *model;
    uint32_t generation;
} filt_subject;

typedef struct skel_entry {
    uint32_t gen;
    proto_units units;
    proto_axes axes;
    srv_buf *buf;
} skel_entry;

/* nbufs buffers of buf_size bytes. The pool's current slab feeds the free
 * list; a slab replaced by srv_enc_resize is retired and freed when its
 * last buffer comes back. */
typedef struct enc_slab {
    size_t nbufs, buf_size;
    size_t out; /* buffers taken and not yet returned */
    uint8_t *data;
    srv_buf *hdrs;
    struct enc_slab *next; /* the retired list */
} enc_slab;

struct srv_enc {
    uint32_t magic;
    size_t refs; /* creator + buffers out */
    bool released;
    size_t nbufs, buf_size, max_size;
    enc_slab *cur;
    enc_slab *retired;
    size_t nout;        /* buffers out, every slab */
    srv_buf *free_list; /* of cur */
    size_t nfree;
    srv_enc_stats stats;

    /* per-frame cache */
    bool frame_valid;
    uint32_t frame_seq;
    uint64_t frame_ns;
    size_t ncache;
    cache_entry cache[SRV_ENC_CACHE_MAX];

    /* the whole frame as proto_ structures, built once per frame: [0] the
     * solver's poses, [1] the filtered ones */
    full_frame full[2];
    proto_live live;

    /* scratch, grown when a larger skeleton appears (not per frame) */
    size_t cap_subjects, cap_bones;
    bool *subj_tmp;
    proto_frame_store store;

    /* the One Euro filter of the filtered stream (encode.h, "Filter") */
    solver_oneeuro_params fparams;
    bool fwant;           /* a filtered subscriber asked recently */
    uint32_t fwant_until; /* ... and expects frames up to this seq */
    bool fdone;           /* the filter ran for (fseq, fns) */
    uint32_t fseq;
    uint64_t fns;
    uint64_t fsession;
    size_t fcap_subjects, fcap_bones;
    filt_subject *fsubj;        /* [fcap_subjects] */
    solver_oneeuro_bone *fbone; /* [fcap_bones] */
    solver_pose *fpose;         /* [fcap_bones]: the filtered poses */
    srv_pub_subject *fpub;      /* [fcap_subjects]: pub's subjects over fpose */

    size_t nskel;
    skel_entry skel[SKEL_CACHE_MAX];
};

static void slab_free(enc_slab *sl)
{
    if (!sl)
        return;
    free(sl->data);
    free(sl->hdrs);
    free(sl);
}

static enc_slab *slab_new(srv_enc *e, size_t nbufs, size_t buf_size)
{
    enc_slab *sl = calloc(1, sizeof *sl);
    if (!sl)
        return NULL;
    sl->nbufs = nbufs;
    sl->buf_size = buf_size;
    sl->data = malloc(nbufs * buf_size);
    sl->hdrs = calloc(nbufs, sizeof *sl->hdrs);
    if (!sl->data || !sl->hdrs) {
        slab_free(sl);
        return NULL;
    }
    for (size_t i = 0; i < nbufs; i++) {
        srv_buf *b = &sl->hdrs[i];
        b->enc = e;
        b->slab = sl;
        b->cap = buf_size;
        b->data = sl->data + i * buf_size;
    }
    return sl;
}

/* Makes sl the slab the free list hands out. */
static void slab_use(srv_enc *e, enc_slab *sl)
{
    e->cur = sl;
    e->buf_size = sl->buf_size;
    e->free_list = NULL;
    /* the free list is LIFO so a steady state touches the same few pages */
    for (size_t i = sl->nbufs; i-- > 0;) {
        sl->hdrs[i].next_free = e->free_list;
        e->free_list = &sl->hdrs[i];
    }
    e->nfree = sl->nbufs;
}

static void enc_free(srv_enc *e)
{
    slab_free(e->cur);
    while (e->retired) {
        enc_slab *n = e->retired->next;
        slab_free(e->retired);
        e->retired = n;
    }
    for (int k = 0; k < 2; k++) {
        free(e->full[k].subjects);
        free(e->full[k].bones);
        free(e->full[k].gap_names);
        free(e->full[k].gaps);
    }
    free(e->fsubj);
    free(e->fbone);
    free(e->fpose);
    free(e->fpub);
    free(e->subj_tmp);
    free(e->store.subjects);
    free(e->store.subject_index);
    free(e->store.bones);
    free(e->store.bone_index);
    free(e->store.gap_names);
    free(e->store.gaps);
    e->magic = 0;
    free(e);
}

static void enc_unref(srv_enc *e)
{
    if (--e->refs == 0)
        enc_free(e);
}

int srv_enc_new(const srv_enc_config *cfg, srv_enc **out)
{
    if (!cfg || !out || cfg->nbufs == 0 || cfg->buf_size < 64 || cfg->nbufs > ((size_t)1 << 20) ||
        cfg->buf_size > ((size_t)1 << 30) || cfg->max_size > ((size_t)1 << 30) ||
        cfg->nbufs * cfg->buf_size > ((size_t)1 << 34))
        return SRV_EINVAL;
    srv_enc *e = calloc(1, sizeof *e);
    if (!e)
        return SRV_ENOMEM;
    e->magic = ENC_MAGIC;
    e->refs = 1;
    e->nbufs = cfg->nbufs;
    e->max_size = cfg->max_size > cfg->buf_size ? cfg->max_size : cfg->buf_size;
    solver_oneeuro_params_default(&e->fparams);
    enc_slab *sl = slab_new(e, cfg->nbufs, cfg->buf_size);
    if (!sl) {
        enc_free(e);
        return SRV_ENOMEM;
    }
    slab_use(e, sl);
    *out = e;
    return 0;
}

int srv_enc_resize(srv_enc *e, size_t buf_size)
{
    if (buf_size < 64)
        buf_size = 64;
    if (buf_size > e->max_size)
        buf_size = e->max_size;
    if (buf_size == e->buf_size)
        return 0;
    enc_slab *sl = slab_new(e, e->nbufs, buf_size);
    if (!sl)
        return SRV_ENOMEM;
    enc_slab *old = e->cur;
    if (old->out == 0) {
        slab_free(old);
    } else {
        old->next = e->retired;
        e->retired = old;
    }
    slab_use(e, sl);
    return 0;
}

size_t srv_enc_buf_size(const srv_enc *e) { return e->buf_size; }

/* Largest JSON text of one number as the frame writer prints it ("%.3f" of
 * mm, "%.6f" of m) for magnitudes below 1e40: float32 markers (at most
 * 3.4e38) cannot give more. A frame with a larger value does not fit and
 * is counted as too big. */
#define ENC_NUM_MAX 48
#define ENC_QNUM_MAX 12 /* a quaternion component, "%.7f" of [-1, 1] */

/* Bytes of s as a JSON string, quotes and escapes included. */
static size_t json_str_max(const char *s)
{
    size_t n = 2;
    for (const unsigned char *p = (const unsigned char *)s; *p; p++)
        n += (*p == '"' || *p == '\\') ? 2 : *p < 0x20 ? 6 : 1;
    return n;
}

size_t srv_enc_frame_size(const srv_skeleton *sk)
{
    /* {"type":"frame","frame":..,"rate":..,"timecode":..,"units":..,
     * the live fields, "subjects":[ ... ]}\n: under 512 bytes */
    size_t n = 512 + 32; /* + ,"filter":"oneeuro" of the filtered stream */
    size_t nb_all = 0;
    for (size_t i = 0; sk && i < sk->nsubjects; i++) {
        const solver_subject *m = sk->subjects[i].model;
        /* {"name":..,"bones":[],"joint_gaps_mm":{}}, */
        n += 48 + json_str_max(sk->subjects[i].name);
        for (size_t b = 0; b < m->nbones; b++) {
            /* {"name":..,"p":[3],"q":[4],"state":"predicted","err_mm":..,
             * "markers":%d}, and its gap "name":..,  */
            n += 136 + 2 * json_str_max(m->bones[b].name) + 5 * ENC_NUM_MAX + 4 * ENC_QNUM_MAX;
        }
        nb_all += m->nbones;
    }
    size_t bin = PROTO_BIN_HDR_LEN + PROTO_BIN_SUBJ_LEN * (sk ? sk->nsubjects : 0) +
                 PROTO_BIN_BONE_LEN * nb_all;
    return n > bin ? n : bin;
}

static void skel_cache_drop(srv_enc *e)
{
    for (size_t i = 0; i < e->nskel; i++)
        srv_buf_release(e->skel[i].buf);
    e->nskel = 0;
}

void srv_enc_release(srv_enc *e)
{
    if (!e)
        return;
    srv_enc_cache_clear(e);
    skel_cache_drop(e);
    e->released = true;
    enc_unref(e);
}

const srv_enc_stats *srv_enc_stats_get(const srv_enc *e) { return &e->stats; }
size_t srv_enc_nbufs(const srv_enc *e) { return e->nbufs; }
size_t srv_enc_free_count(const srv_enc *e) { return e->nfree; }

srv_buf *srv_enc_buf_get(srv_enc *e)
{
    srv_buf *b = e->free_list;
    if (!b) {
        e->stats.pool_empty++;
        return NULL;
    }
    e->free_list = b->next_free;
    e->nfree--;
    b->next_free = NULL;
    b->refs = 1;
    b->len = 0;
    b->ndgrams = 0;
    b->binary = b->skeleton = false;
    e->refs++;
    e->cur->out++;
    e->stats.in_use = ++e->nout;
    if (e->stats.in_use > e->stats.in_use_max)
        e->stats.in_use_max = e->stats.in_use;
    return b;
}

void srv_buf_hold(srv_buf *b) { b->refs++; }

void srv_buf_release(srv_buf *b)
{
    if (!b)
        return;
    if (--b->refs)
        return;
    srv_enc *e = b->enc;
    if (!e) {
        free(b);
        return;
    }
    enc_slab *sl = b->slab;
    sl->out--;
    e->stats.in_use = --e->nout;
    if (sl == e->cur) {
        b->next_free = e->free_list;
        e->free_list = b;
        e->nfree++;
    } else if (sl->out == 0) {
        /* the last buffer of a retired slab */
        for (enc_slab **pp = &e->retired; *pp; pp = &(*pp)->next)
            if (*pp == sl) {
                *pp = sl->next;
                break;
            }
        slab_free(sl);
    }
    enc_unref(e);
}

/* A heap buffer of size bytes (skeleton messages). */
static srv_buf *heap_buf(size_t size)
{
    srv_buf *b = calloc(1, sizeof *b + size);
    if (!b)
        return NULL;
    b->refs = 1;
    b->cap = size;
    b->data = (uint8_t *)(b + 1);
    return b;
}

/* ---- formats ---- */

static uint64_t fnv1a(const char *s, size_t n)
{
    uint64_t h = 1469598103934665603ull;
    for (size_t i = 0; i < n; i++) {
        h ^= (unsigned char)s[i];
        h *= 1099511628211ull;
    }
    return h;
}

/* The longest canonical key: the fixed keys with their longest values,
 * then every name byte (NULs become commas). */
static_assert(sizeof "format=binary&units=mm&axes=yup-left&subjects=&bones=&filter=oneeuro" +
                      SRV_SUBOPTS_TEXT_MAX <=
                  SRV_KEY_MAX,
              "SRV_KEY_MAX holds every canonical option string");

int srv_fmt_init(srv_fmt *f, const srv_subopts *opts)
{
    char key[SRV_KEY_MAX];
    int n = srv_subopts_key(opts, key, sizeof key);
    if (n < 0)
        return SRV_EINVAL; /* f untouched */
    memset(f, 0, sizeof *f);
    srv_subopts_copy(&f->opts, opts);
    memcpy(f->key, key, (size_t)n + 1);
    f->key_len = (size_t)n;
    f->hash = fnv1a(f->key, f->key_len);
    return 0;
}

static bool in_list(const char *name, const char *const *list, size_t n)
{
    for (size_t i = 0; i < n; i++)
        if (strcmp(name, list[i]) == 0)
            return true;
    return false;
}

void srv_fmt_skeleton(srv_fmt *f, const srv_skeleton *sk)
{
    f->skel_gen = sk ? sk->generation : 0;
    f->nsubjects = sk ? sk->nsubjects : 0;
    if (f->nsubjects > SRV_FMT_SUBJECTS_MAX)
        f->nsubjects = SRV_FMT_SUBJECTS_MAX;
    for (size_t i = 0; i < f->nsubjects; i++) {
        const solver_subject *m = sk->subjects[i].model;
        f->subj_mask[i] = f->opts.nsubjects == 0 ||
                          in_list(sk->subjects[i].name, f->opts.subjects, f->opts.nsubjects);
        if (f->opts.nbones == 0) {
            f->bone_ptr[i] = NULL;
            continue;
        }
        for (size_t b = 0; b < SRV_FMT_BONES_MAX; b++)
            f->bone_mask[i][b] =
                b < m->nbones && in_list(m->bones[b].name, f->opts.bones, f->opts.nbones);
        f->bone_ptr[i] = f->bone_mask[i];
    }
}

/* ---- per-frame cache ---- */

void srv_enc_cache_clear(void *arg)
{
    srv_enc *e = arg;
    if (!e)
        return;
    for (size_t i = 0; i < e->ncache; i++)
        srv_buf_release(e->cache[i].buf);
    e->ncache = 0;
    e->frame_valid = false;
    e->full[0].built = e->full[1].built = false;
}

srv_enc *srv_enc_for_pub(srv_enc *own, const srv_pub *pub)
{
    srv_enc *c = pub ? pub->cache : NULL;
    if (c && c->magic == ENC_MAGIC && !c->released)
        return c;
    return own;
}

static void frame_begin(srv_enc *e, const srv_pub *pub)
{
    if (e->frame_valid && e->frame_seq == pub->seq && e->frame_ns == pub->publish_ns)
        return;
    srv_enc_cache_clear(e);
    e->frame_valid = true;
    e->frame_seq = pub->seq;
    e->frame_ns = pub->publish_ns;
}

static int grow(void **p, size_t n, size_t size)
{
    void *q = realloc(*p, n * size);
    if (!q)
        return -1;
    *p = q;
    return 0;
}

static int ensure_scratch(srv_enc *e, size_t ns, size_t nb)
{
    if (ns <= e->cap_subjects && nb <= e->cap_bones)
        return 0;
    if (ns < e->cap_subjects)
        ns = e->cap_subjects;
    if (nb < e->cap_bones)
        nb = e->cap_bones;
    ns = ns ? ns : 1;
    nb = nb ? nb : 1;
    for (int k = 0; k < 2; k++)
        if (grow((void **)&e->full[k].subjects, ns, sizeof *e->full[k].subjects) ||
            grow((void **)&e->full[k].bones, nb, sizeof *e->full[k].bones) ||
            grow((void **)&e->full[k].gap_names, nb, sizeof *e->full[k].gap_names) ||
            grow((void **)&e->full[k].gaps, nb, sizeof *e->full[k].gaps))
            return -1;
    if (grow((void **)&e->subj_tmp, ns, sizeof *e->subj_tmp) ||
        grow((void **)&e->store.subjects, ns, sizeof *e->store.subjects) ||
        grow((void **)&e->store.subject_index, ns, sizeof *e->store.subject_index) ||
        grow((void **)&e->store.bones, nb, sizeof *e->store.bones) ||
        grow((void **)&e->store.bone_index, nb, sizeof *e->store.bone_index) ||
        grow((void **)&e->store.gap_names, nb, sizeof *e->store.gap_names) ||
        grow((void **)&e->store.gaps, nb, sizeof *e->store.gaps))
        return -1;
    e->cap_subjects = e->store.max_subjects = ns;
    e->cap_bones = e->store.max_bones = nb;
    return 0;
}

/* The whole frame (every subject, unsolved ones with no bones) in proto_
 * form, in mm and the lab axes, from subjects (pub's, or the filtered ones)
 * into full[k]. */
static int build_full(srv_enc *e, const srv_pub *pub, const srv_pub_subject *subjects, int k)
{
    full_frame *ff = &e->full[k];
    if (ff->built)
        return 0;
    size_t nb = 0;
    for (size_t i = 0; i < pub->nsubjects; i++)
        nb += subjects[i].subject->model->nbones;
    if (ensure_scratch(e, pub->nsubjects, nb) < 0)
        return -1;
    nb = 0;
    for (size_t i = 0; i < pub->nsubjects; i++) {
        const srv_pub_subject *ps = &subjects[i];
        const solver_subject *m = ps->subject->model;
        proto_subject_frame *s = &ff->subjects[i];
        s->name = ps->subject->name;
        s->bones = &ff->bones[nb];
        s->gap_names = &ff->gap_names[nb];
        s->gaps_mm = &ff->gaps[nb];
        s->nbones = s->ngaps = 0;
        if (!ps->solved || !ps->poses)
            continue;
        s->nbones = m->nbones;
        size_t g = 0;
        for (size_t b = 0; b < m->nbones; b++) {
            const solver_pose *p = &ps->poses[b];
            proto_bone_frame *o = &ff->bones[nb + b];
            o->name = m->bones[b].name;
            memcpy(o->p, p->p, sizeof o->p);
            memcpy(o->q, p->q, sizeof o->q);
            o->state = solver_state_name(p->state);
            o->err_mm = p->err_mm;
            o->markers = p->markers;
            if (m->bones[b].parent >= 0 && ps->gaps) {
                ff->gap_names[nb + g] = m->bones[b].name;
                ff->gaps[nb + g] = ps->gaps[b];
                g++;
            }
        }
        s->ngaps = g;
        nb += m->nbones;
    }
    ff->f.frame = (long)pub->frame;
    ff->f.rate = pub->rate;
    ff->f.timecode = pub->timecode;
    ff->f.nsubjects = pub->nsubjects;
    ff->f.subjects = ff->subjects;
    e->live.session = pub->session_id;
    e->live.seq = pub->seq;
    e->live.capture_ns = pub->capture_ns;
    e->live.recv_ns = pub->recv_ns;
    e->live.solved_ns = pub->solved_ns;
    e->live.publish_ns = pub->publish_ns;
    ff->built = true;
    return 0;
}

/* ---- the filter ---- */

void srv_enc_filter_params(srv_enc *e, const solver_oneeuro_params *p)
{
    if (solver_oneeuro_params_check(p, NULL) == SOLVER_OK)
        e->fparams = *p;
}

void srv_enc_filter_params_from_config(const srv_config *cfg, solver_oneeuro_params *p)
{
    solver_oneeuro_params_default(p);
    if (!cfg)
        return;
    p->min_cutoff_hz = cfg->filter_min_cutoff_hz;
    p->beta = cfg->filter_beta;
    p->d_cutoff_hz = cfg->filter_d_cutoff_hz;
    p->rot_min_cutoff_hz = cfg->filter_rot_min_cutoff_hz;
    p->rot_beta = cfg->filter_rot_beta;
    p->max_dt_s = cfg->filter_max_dt_s;
}

const solver_oneeuro_params *srv_enc_filter_params_get(const srv_enc *e) { return &e->fparams; }

/* Storage for the filter of pub's subjects: grown when a larger skeleton
 * appears (the first frame after it), never in the steady state. */
static int filter_storage(srv_enc *e, size_t ns, size_t nb)
{
    if (ns <= e->fcap_subjects && nb <= e->fcap_bones)
        return 0;
    ns = ns > e->fcap_subjects ? ns : e->fcap_subjects;
    nb = nb > e->fcap_bones ? nb : e->fcap_bones;
    ns = ns ? ns : 1;
    nb = nb ? nb : 1;
    if (grow((void **)&e->fsubj, ns, sizeof *e->fsubj) ||
        grow((void **)&e->fpub, ns, sizeof *e->fpub) ||
        grow((void **)&e->fbone, nb, sizeof *e->fbone) ||
        grow((void **)&e->fpose, nb, sizeof *e->fpose))
        return -1;
    /* new slots belong to no subject: their first frame resets them */
    for (size_t i = e->fcap_subjects; i < ns; i++)
        e->fsubj[i] = (filt_subject){NULL, 0};
    e->fcap_subjects = ns;
    e->fcap_bones = nb;
    return 0;
}

static void filter_forget(srv_enc *e)
{
    for (size_t i = 0; i < e->fcap_subjects; i++)
        e->fsubj[i] = (filt_subject){NULL, 0};
    e->fdone = false;
}

/* Time of pub's frame, s: its number over its rate (the source's own
 * clock), or the capture time when the rate is unusable. */
static double frame_time(const srv_pub *pub)
{
    if (isfinite(pub->rate) && pub->rate > 0)
        return (double)pub->frame / pub->rate;
    return (double)pub->capture_ns * 1e-9;
}

/* Runs the filter over pub once (later calls for the same frame return at
 * once). Returns 0, or -1 when its storage could not grow (counted). */
static int filter_run(srv_enc *e, const srv_pub *pub)
{
    if (e->fdone && e->fseq == pub->seq && e->fns == pub->publish_ns)
        return 0;
    size_t nb = 0;
    for (size_t i = 0; i < pub->nsubjects; i++)
        nb += pub->subjects[i].subject->model->nbones;
    if (filter_storage(e, pub->nsubjects, nb) < 0) {
        e->stats.filter_failed++;
        return -1;
    }
    if (pub->session_id != e->fsession)
        filter_forget(e); /* the sender restarted: its frame numbers too */
    e->fsession = pub->session_id;
    double t = frame_time(pub);
    nb = 0;
    for (size_t i = 0; i < pub->nsubjects; i++) {
        const srv_pub_subject *ps = &pub->subjects[i];
        const solver_subject *m = ps->subject->model;
        filt_subject *fs = &e->fsubj[i];
        solver_oneeuro_bone *fb = &e->fbone[nb];
        solver_pose *fp = &e->fpose[nb];
        nb += m->nbones;
        e->fpub[i] = *ps;
        if (fs->model != m || fs->generation != ps->subject->generation) {
            /* another subject at this position (reload): start afresh */
            solver_oneeuro_reset(fb, m->nbones);
            fs->model = m;
            fs->generation = ps->subject->generation;
            e->stats.filter_resets++;
        }
        if (!ps->solved || !ps->poses)
            continue; /* state kept; a long absence resets by max_dt_s */
        for (size_t b = 0; b < m->nbones; b++) {
            const solver_pose *in = &ps->poses[b];
            fp[b] = *in; /* state, residual, markers and q_rel as solved */
            solver_oneeuro_step(&fb[b], &e->fparams, t, in->p, in->q, in->state == SOLVER_LOST,
                                fp[b].p, fp[b].q);
        }
        e->fpub[i].poses = fp;
    }
    e->fdone = true;
    e->fseq = pub->seq;
    e->fns = pub->publish_ns;
    e->stats.filtered++;
    return 0;
}

void srv_enc_filter_frame(srv_enc *e, const srv_pub *pub)
{
    if (!e || !e->fwant)
        return;
    if ((int32_t)(e->fwant_until - pub->seq) < 0) {
        /* nobody asked for a filtered frame for longer than they decimate:
         * stop, and start afresh when someone asks again */
        e->fwant = false;
        filter_forget(e);
        return;
    }
    filter_run(e, pub);
}

bool srv_enc_filter_active(const srv_enc *e) { return e && e->fwant; }

/* Marks a frame message as filtered: "filter":"oneeuro" before "subjects"
 * in JSON, SRV_BIN_F_FILTERED in the binary header's flags. Returns the new
 * length or -1 (no room). */
static int mark_filtered(uint8_t *buf, size_t len, size_t cap, bool binary)
{
    if (binary) {
        if (len < PROTO_BIN_HDR_LEN)
            return -1;
        buf[6] |= SRV_BIN_F_FILTERED;
        return (int)len;
    }
    static const char key[] = ",\"subjects\":[";
    static const char add[] = ",\"filter\":\"oneeuro\"";
    size_t klen = sizeof key - 1, alen = sizeof add - 1;
    /* the first occurrence is the key: names and strings come after it */
    for (size_t i = 0; i + klen <= len; i++) {
        if (memcmp(buf + i, key, klen) != 0)
            continue;
        if (len + alen > cap)
            return -1;
        memmove(buf + i + alen, buf + i, len - i);
        memcpy(buf + i, add, alen);
        return (int)(len + alen);
    }
    return -1;
}

static cache_entry *cache_find(srv_enc *e, const srv_fmt *f, int kind)
{
    for (size_t i = 0; i < e->ncache; i++) {
        cache_entry *c = &e->cache[i];
        if (c->hash == f->hash && c->kind == kind && c->key_len == f->key_len &&
            memcmp(c->key, f->key, f->key_len) == 0)
            return c;
    }
    return NULL;
}

/* Stores b (taking the caller's reference for the cache) and returns b
 * with one more reference for the caller. */
static srv_buf *cache_put(srv_enc *e, const srv_fmt *f, int kind, srv_buf *b)
{
    if (e->ncache < SRV_ENC_CACHE_MAX) {
        cache_entry *c = &e->cache[e->ncache++];
        c->hash = f->hash;
        c->kind = kind;
        c->key_len = f->key_len;
        memcpy(c->key, f->key, f->key_len);
        c->buf = b;
        srv_buf_hold(b);
    }
    /* a full cache only costs a re-encode for the next subscriber */
    return b;
}

srv_buf *srv_enc_frame(srv_enc *e, const srv_pub *pub, const srv_fmt *f)
{
    frame_begin(e, pub);
    cache_entry *c = cache_find(e, f, 0);
    if (c) {
        e->stats.hits++;
        srv_buf_hold(c->buf);
        return c->buf;
    }
    int k = f->opts.filter == SRV_FILTER_ONEEURO ? 1 : 0;
    const srv_pub_subject *subjects = pub->subjects;
    if (k) {
        /* this subscriber expects frames until its next decimated one */
        uint32_t until = pub->seq + f->opts.decimate;
        if (!e->fwant || (int32_t)(until - e->fwant_until) > 0)
            e->fwant_until = until;
        e->fwant = true;
        if (filter_run(e, pub) < 0)
            return NULL;
        subjects = e->fpub;
    }
    if (build_full(e, pub, subjects, k) < 0)
        return NULL;
    /* the subscriber's subset, minus the subjects this frame did not solve */
    for (size_t i = 0; i < pub->nsubjects; i++)
        e->subj_tmp[i] =
            pub->subjects[i].solved && (i >= f->nsubjects || f->skel_gen == 0 || f->subj_mask[i]);
    const bool *bones[SRV_FMT_SUBJECTS_MAX];
    size_t nmask = pub->nsubjects < SRV_FMT_SUBJECTS_MAX ? pub->nsubjects : SRV_FMT_SUBJECTS_MAX;
    for (size_t i = 0; i < nmask; i++)
        bones[i] = i < f->nsubjects ? f->bone_ptr[i] : NULL;
    /* subjects past SRV_FMT_SUBJECTS_MAX cannot be addressed by a subset */
    for (size_t i = nmask; i < pub->nsubjects; i++)
        e->subj_tmp[i] = e->subj_tmp[i] && f->opts.nsubjects == 0 && f->opts.nbones == 0;
    proto_view v = {f->opts.axes, e->subj_tmp,
                    pub->nsubjects <= SRV_FMT_SUBJECTS_MAX ? bones : NULL};
    proto_frame sel;
    proto_frame_extra x = {&e->live, NULL, NULL};
    e->live.axes = f->opts.axes;
    e->live.skeleton = f->skel_gen;
    if (proto_frame_select(&e->full[k].f, &v, &e->store, &sel, &x) < 0)
        return NULL;
    srv_buf *b = srv_enc_buf_get(e);
    if (!b)
        return NULL;
    int n;
    if (f->opts.format == SRV_FORMAT_BINARY) {
        n = proto_frame_bin_encode(&sel, &x, f->opts.units, b->data, b->cap);
        b->binary = true;
    } else {
        n = proto_frame_json_ex(&sel, &x, f->opts.units, (char *)b->data, b->cap);
        if (n > 0 && b->data[n - 1] == '\n')
            n--; /* one message per WebSocket frame: no line terminator */
    }
    if (n >= 0 && k)
        n = mark_filtered(b->data, (size_t)n, b->cap, b->binary);
    if (n < 0) {
        e->stats.too_big++;
        srv_buf_release(b);
        return NULL;
    }
    b->len = (size_t)n;
    e->stats.encodes++;
    return cache_put(e, f, 0, b);
}

srv_buf *srv_enc_frame_udp(srv_enc *e, srv_enc *msgs, const srv_pub *pub, const srv_fmt *f,
                           srv_enc_frag_cb frag, void *arg)
{
    frame_begin(e, pub);
    cache_entry *c = cache_find(e, f, 1);
    if (c) {
        e->stats.hits++;
        srv_buf_hold(c->buf);
        return c->buf;
    }
    /* The message is only read while fragmenting, so a shared one costs
     * its pool nothing past this frame's cache. */
    srv_buf *msg = msgs && msgs != e ? srv_enc_frame(msgs, pub, f) : NULL;
    if (!msg)
        msg = srv_enc_frame(e, pub, f);
    if (!msg)
        return NULL;
    srv_buf *d = srv_enc_buf_get(e);
    if (!d) {
        srv_buf_release(msg);
        return NULL;
    }
    d->binary = msg->binary;
    int r = frag(msg, d, arg);
    srv_buf_release(msg);
    if (r < 0) {
        e->stats.too_big++;
        srv_buf_release(d);
        return NULL;
    }
    e->stats.encodes++;
    return cache_put(e, f, 1, d);
}

/* ---- skeleton ---- */

srv_buf *srv_enc_skeleton(srv_enc *e, const srv_skeleton *sk, const srv_fmt *f)
{
    proto_units u = f->opts.units;
    proto_axes a = f->opts.axes;
    for (size_t i = 0; i < e->nskel; i++) {
        skel_entry *s = &e->skel[i];
        if (s->gen == sk->generation && s->units == u && s->axes == a) {
            srv_buf_hold(s->buf);
            return s->buf;
        }
    }
    /* a new generation makes the old entries useless */
    size_t keep = 0;
    for (size_t i = 0; i < e->nskel; i++) {
        if (e->skel[i].gen == sk->generation)
            e->skel[keep++] = e->skel[i];
        else
            srv_buf_release(e->skel[i].buf);
    }
    e->nskel = keep;

    size_t nb = 0;
    for (size_t i = 0; i < sk->nsubjects; i++)
        nb += sk->subjects[i].model->nbones;
    proto_skel_subject *ss = calloc(sk->nsubjects ? sk->nsubjects : 1, sizeof *ss);
    proto_skel_bone *bs = calloc(nb ? nb : 1, sizeof *bs);
    srv_buf *b = NULL;
    if (!ss || !bs)
        goto done;
    nb = 0;
    for (size_t i = 0; i < sk->nsubjects; i++) {
        const solver_subject *m = sk->subjects[i].model;
        ss[i].name = sk->subjects[i].name;
        ss[i].generation = sk->subjects[i].generation;
        ss[i].nbones = m->nbones;
        ss[i].bones = &bs[nb];
        for (size_t k = 0; k < m->nbones; k++) {
            const solver_bone *sb = &m->bones[k];
            proto_skel_bone *o = &bs[nb + k];
            o->name = sb->name;
            o->parent = sb->parent;
            memcpy(o->rest_p, sb->rest_p, sizeof o->rest_p);
            memcpy(o->rest_q, sb->rest_q, sizeof o->rest_q);
            memcpy(o->distal, sb->distal, sizeof o->distal);
            o->length = sb->length;
            o->unity = sb->unity;
        }
        nb += m->nbones;
    }
    proto_skeleton psk = {sk->generation, sk->nsubjects, ss};
    for (size_t size = 1024 + 512 * nb; size <= ((size_t)64 << 20); size *= 2) {
        b = heap_buf(size);
        if (!b)
            break;
        int n = proto_skeleton_json(&psk, u, a, (char *)b->data, size);
        if (n > 0) {
            b->len = (size_t)n - 1; /* without the '\n' */
            b->skeleton = true;
            break;
        }
        srv_buf_release(b);
        b = NULL;
    }
    if (b && e->nskel < SKEL_CACHE_MAX) {
        e->skel[e->nskel++] = (skel_entry){sk->generation, u, a, b};
        srv_buf_hold(b);
    }
done:
    free(ss);
    free(bs);
    return b;
}
