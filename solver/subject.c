/* subject.c - the subject model: construction, structural checks, derived
 * fields, and (below) the JSON reader and writer.
 *
 * DESIGN. A subject is plain data (see subject.h). solver_subject_new()
 * pre-fills every bone and marker slot with defaults so that code building a
 * subject by hand only sets what it knows, then calls solver_subject_finish(),
 * which validates the structure and computes the derived fields. The JSON
 * parser builds the same structure and ends with the same call, so a subject
 * built in code and one read from a file obey exactly the same rules.
 */
#include "solver/subject.h"
#include "solver/vecmath.h"

#include <jansson.h>

#include <assert.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <stddef.h>
#include <string.h>

#define SUBJECT_QUAT_TOL 1e-3 /* allowed | |q| - 1 | before normalising */
#define SUBJECT_POS_MAX 1e5   /* mm; any coordinate beyond is an error */

const char *solver_strerror(int code)
{
    switch (code) {
    case SOLVER_OK: return "success";
    case SOLVER_EINVAL: return "invalid argument";
    case SOLVER_ESINGULAR: return "singular or degenerate geometry";
    case SOLVER_ENOMEM: return "out of memory";
    case SOLVER_EPARSE: return "invalid JSON";
    case SOLVER_ESCHEMA: return "invalid subject";
    case SOLVER_EMISSING: return "required marker or measurement missing";
    default: return "unknown error";
    }
}

/* Fills err (if any) unless it already holds an error: the first one wins. */
static void err_set(solver_error *err, int line, int column, const char *path, const char *fmt, ...)
{
    if (!err || err->msg[0])
        return;
    err->line = line;
    err->column = column;
    snprintf(err->path, sizeof err->path, "%s", path ? path : "");
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(err->msg, sizeof err->msg, fmt, ap);
    va_end(ap);
}

static void bone_defaults(solver_bone *b)
{
    memset(b, 0, sizeof *b);
    b->parent = -1;
    vm_quat_identity(b->rest_q);
    vm_quat_identity(b->rest_q_rel);
    b->roll_ref = -1;
    b->anchor_marker = -1;
    b->joint_weight = 10.0;
    b->joint.type = SOLVER_JOINT_BALL;
    vm_set(b->joint.axes[0], 0, 0, 1);
    vm_set(b->joint.axes[1], 1, 0, 0);
}

const char *solver_joint_type_name(solver_joint_type t)
{
    switch (t) {
    case SOLVER_JOINT_FREE: return "free";
    case SOLVER_JOINT_BALL: return "ball";
    case SOLVER_JOINT_HINGE: return "hinge";
    case SOLVER_JOINT_UNIVERSAL: return "universal";
    case SOLVER_JOINT_FIXED: return "fixed";
    default: return "?";
    }
}

int solver_joint_ncoords(solver_joint_type t)
{
    switch (t) {
    case SOLVER_JOINT_FREE: return 6;
    case SOLVER_JOINT_BALL: return 3;
    case SOLVER_JOINT_HINGE: return 1;
    case SOLVER_JOINT_UNIVERSAL: return 2;
    default: return 0;
    }
}

int solver_joint_nrot(solver_joint_type t)
{
    return t == SOLVER_JOINT_FREE ? 3 : solver_joint_ncoords(t);
}

/* Number of axes a joint type reads from "axes". */
static int joint_naxes(solver_joint_type t)
{
    return t == SOLVER_JOINT_HINGE ? 1 : t == SOLVER_JOINT_UNIVERSAL ? 2 : 0;
}

/* Default joint of a bone that has none given; checks (and normalises the
 * axes of) one that has. Returns 0 or a static message. */
static const char *joint_check(solver_joint *j, bool root)
{
    if (!j->given) {
        j->type = root ? SOLVER_JOINT_FREE : SOLVER_JOINT_BALL;
        j->nranges = 0;
        return NULL;
    }
    if (j->type < SOLVER_JOINT_FREE || j->type > SOLVER_JOINT_FIXED)
        return "unknown joint type";
    if (root && j->type != SOLVER_JOINT_FREE && j->type != SOLVER_JOINT_FIXED)
        return "the root's joint must be \"free\" or \"fixed\"";
    if (!root && j->type == SOLVER_JOINT_FREE)
        return "only the root may have a \"free\" joint";
    for (int k = 0; k < joint_naxes(j->type); k++) {
        double n = vm_norm(j->axes[k]);
        if (!vm_isfinite3(j->axes[k]) || !(fabs(n - 1.0) <= SUBJECT_QUAT_TOL))
            return "joint axis not a finite unit vector";
        vm_scale(j->axes[k], j->axes[k], 1.0 / n);
    }
    if (j->type == SOLVER_JOINT_UNIVERSAL && fabs(vm_dot(j->axes[0], j->axes[1])) > 0.99)
        return "universal joint axes (nearly) parallel";
    if (j->nranges != 0 && j->nranges != solver_joint_nrot(j->type))
        return "joint range_deg needs one [lo, hi] per rotational coordinate";
    if (j->type == SOLVER_JOINT_FREE && j->nranges)
        return "a free joint takes no range_deg";
    for (int k = 0; k < j->nranges; k++) {
        double lo = j->range_deg[k][0], hi = j->range_deg[k][1];
        if (!(lo >= -360 && hi <= 360 && lo <= hi))
            return "joint range_deg needs -360 <= lo <= hi <= 360";
    }
    return NULL;
}

static void marker_defaults(solver_marker *m)
{
    memset(m, 0, sizeof *m);
    m->weight = 1.0;
}

solver_subject *solver_subject_new(size_t nbones, size_t nmarkers)
{
    solver_subject *s = calloc(1, sizeof *s);
    if (!s)
        return NULL;
    snprintf(s->mode, sizeof s->mode, "local");
    s->marker_diameter = 14.0;
    s->predict_max_s = 0.1;
    /* calloc(0) may return NULL; allocate at least one slot so NULL always
     * means failure. */
    s->bones = calloc(nbones ? nbones : 1, sizeof *s->bones);
    s->markers = calloc(nmarkers ? nmarkers : 1, sizeof *s->markers);
    if (!s->bones || !s->markers)
        goto fail;
    for (size_t i = 0; i < nbones; i++)
        bone_defaults(&s->bones[i]);
    for (size_t i = 0; i < nmarkers; i++)
        marker_defaults(&s->markers[i]);
    return s;
fail:
    solver_subject_free(s);
    return NULL;
}

void solver_subject_free(solver_subject *s)
{
    if (!s)
        return;
    if (s->bones)
        for (size_t i = 0; i < s->nbones; i++)
            free(s->bones[i].models_json);
    free(s->bones);
    free(s->markers);
    free(s->assign);
    free(s->calibration_json);
    free(s);
}

int solver_subject_bone_find(const solver_subject *s, const char *name)
{
    if (!s || !name)
        return -1;
    for (size_t i = 0; i < s->nbones; i++)
        if (strcmp(s->bones[i].name, name) == 0)
            return (int)i;
    return -1;
}

int solver_subject_marker_find(const solver_subject *s, const char *name)
{
    if (!s || !name)
        return -1;
    for (size_t i = 0; i < s->nmarkers; i++)
        if (strcmp(s->markers[i].name, name) == 0)
            return (int)i;
    return -1;
}

static bool vec_ok(const double v[3])
{
    return vm_isfinite3(v) && fabs(v[0]) < SUBJECT_POS_MAX && fabs(v[1]) < SUBJECT_POS_MAX &&
           fabs(v[2]) < SUBJECT_POS_MAX;
}

/* Checks |q| = 1 within tolerance and normalises (w >= 0). */
static bool quat_fix(double q[4])
{
    for (int k = 0; k < 4; k++)
        if (!isfinite(q[k]))
            return false;
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!(fabs(n - 1.0) <= SUBJECT_QUAT_TOL))
        return false;
    vm_quat_canon(q);
    return true;
}

/* Item i of an array of bones or markers (both start with their name, a
 * char[SOLVER_NAME_MAX]; stride is the element size): its name must be set,
 * NUL-terminated and unlike every earlier one. */
_Static_assert(offsetof(solver_bone, name) == 0 && offsetof(solver_marker, name) == 0,
               "check_name reads the name at the start of each element");
static int check_name(const void *items, size_t stride, size_t i, const char *kind,
                      const char *path, solver_error *err)
{
    const char *name = (const char *)items + i * stride;
    if (!name[0] || memchr(name, 0, SOLVER_NAME_MAX) == NULL) {
        err_set(err, 0, 0, path, "%s name empty or too long", kind);
        return -1;
    }
    for (size_t j = 0; j < i; j++)
        if (strcmp((const char *)items + j * stride, name) == 0) {
            err_set(err, 0, 0, path, "duplicate %s name '%s'", kind, name);
            return -1;
        }
    return 0;
}

/* Structural checks shared by code-built and parsed subjects. Positions in
 * errors are 0:0: the subject no longer knows where its values came from. */
static int subject_check(solver_subject *s, solver_error *err)
{
    char path[128];
    if (!s || !s->bones || !s->markers) {
        err_set(err, 0, 0, "$", "no subject");
        return SOLVER_EINVAL;
    }
    if (s->nbones == 0) {
        err_set(err, 0, 0, "$.bones", "a subject needs at least one bone");
        return SOLVER_ESCHEMA;
    }
    if (!(s->marker_diameter > 0 && s->marker_diameter <= 50)) {
        err_set(err, 0, 0, "$.marker_diameter", "must be in (0, 50] mm");
        return SOLVER_ESCHEMA;
    }
    if (!(s->predict_max_s >= 0 && s->predict_max_s <= 10)) {
        err_set(err, 0, 0, "$.predict_max_s", "must be in [0, 10] s");
        return SOLVER_ESCHEMA;
    }
    if (strcmp(s->mode, "local") != 0 && strcmp(s->mode, "global") != 0) {
        err_set(err, 0, 0, "$.mode", "unsupported mode '%.15s' (allowed: \"local\", \"global\")",
                s->mode);
        return SOLVER_ESCHEMA;
    }
    for (size_t i = 0; i < s->nbones; i++) {
        solver_bone *b = &s->bones[i];
        snprintf(path, sizeof path, "$.bones[%zu]", i);
        if (check_name(s->bones, sizeof *s->bones, i, "bone", path, err) != 0)
            return SOLVER_ESCHEMA;
        if (b->parent >= (int)i || b->parent < -1) {
            err_set(err, 0, 0, path, "bone '%s': parent index %d does not come before it", b->name,
                    b->parent);
            return SOLVER_ESCHEMA;
        }
        if (!quat_fix(b->rest_q)) {
            err_set(err, 0, 0, path, "bone '%s': rest quaternion not finite and unit", b->name);
            return SOLVER_ESCHEMA;
        }
        if (!vec_ok(b->rest_p) || !vec_ok(b->proximal) || !vec_ok(b->distal)) {
            err_set(err, 0, 0, path, "bone '%s': position not finite or beyond 1e5 mm", b->name);
            return SOLVER_ESCHEMA;
        }
        if (!(b->joint_weight > 0) || !isfinite(b->joint_weight)) {
            err_set(err, 0, 0, path, "bone '%s': joint_weight must be > 0", b->name);
            return SOLVER_ESCHEMA;
        }
        if (b->roll_ref < -1 || b->roll_ref >= (int)s->nmarkers) {
            err_set(err, 0, 0, path, "bone '%s': roll_ref index %d out of range", b->name,
                    b->roll_ref);
            return SOLVER_ESCHEMA;
        }
        if (b->anchor_marker < -1 || b->anchor_marker >= (int)s->nmarkers) {
            err_set(err, 0, 0, path, "bone '%s': anchor_marker index %d out of range", b->name,
                    b->anchor_marker);
            return SOLVER_ESCHEMA;
        }
        if (b->anchor_marker >= 0 &&
            (b->parent < 0 || s->markers[b->anchor_marker].bone != b->parent)) {
            err_set(err, 0, 0, path, "bone '%s': anchor_marker '%s' must ride the parent bone",
                    b->name, s->markers[b->anchor_marker].name);
            return SOLVER_ESCHEMA;
        }
        const char *jmsg = joint_check(&b->joint, b->parent < 0);
        if (jmsg) {
            err_set(err, 0, 0, path, "bone '%s': %s", b->name, jmsg);
            return SOLVER_ESCHEMA;
        }
        b->length = vm_dist(b->distal, b->proximal);

        /* Derived: the parent frame of the root is the world. */
        if (b->parent < 0) {
            vm_copy(b->joint_in_parent, b->rest_p);
            memcpy(b->rest_q_rel, b->rest_q, sizeof b->rest_q_rel);
        } else {
            const solver_bone *p = &s->bones[b->parent];
            double d[3], m[9], qc[4];
            vm_sub(d, b->rest_p, p->rest_p);
            vm_quat_to_mat(m, p->rest_q);
            vm_mat_tmulv(b->joint_in_parent, m, d);
            vm_quat_conj(qc, p->rest_q);
            vm_quat_mul(b->rest_q_rel, qc, b->rest_q);
            vm_quat_canon(b->rest_q_rel);
        }
    }
    for (size_t i = 0; i < s->nmarkers; i++) {
        solver_marker *m = &s->markers[i];
        snprintf(path, sizeof path, "$.markers[%zu]", i);
        if (check_name(s->markers, sizeof *s->markers, i, "marker", path, err) != 0)
            return SOLVER_ESCHEMA;
        if (m->bone < 0 || m->bone >= (int)s->nbones) {
            err_set(err, 0, 0, path, "marker '%s': bone index %d out of range", m->name, m->bone);
            return SOLVER_ESCHEMA;
        }
        if (!vec_ok(m->pos)) {
            err_set(err, 0, 0, path, "marker '%s': position not finite or beyond 1e5 mm", m->name);
            return SOLVER_ESCHEMA;
        }
        if (!(m->weight > 0) || !isfinite(m->weight)) {
            err_set(err, 0, 0, path, "marker '%s': weight must be > 0", m->name);
            return SOLVER_ESCHEMA;
        }
    }
    for (size_t i = 0; i < s->nassign; i++) {
        solver_assign *a = &s->assign[i];
        snprintf(path, sizeof path, "$.assign[%zu]", i);
        if (!a->marker[0] || memchr(a->marker, 0, sizeof a->marker) == NULL || a->bone < 0 ||
            a->bone >= (int)s->nbones) {
            err_set(err, 0, 0, path, "assignment with empty name or bad bone index");
            return SOLVER_ESCHEMA;
        }
    }
    return SOLVER_OK;
}

int solver_subject_finish(solver_subject *s, solver_error *err)
{
    if (err)
        memset(err, 0, sizeof *err);
    return subject_check(s, err);
}

/* ------------------------------------------------------------------------
 * JSON reader.
 *
 * Jansson builds the tree and reports syntax errors with line:column; it does
 * not remember where values were. For schema errors we keep the JSON path of
 * the value being checked as a small stack of steps and, only when an error
 * is reported, walk the raw text along that path with a tiny tokenizer to
 * find the offending key or value. Jansson has accepted the text by then,
 * but the tokenizer still checks every bound and gives up (line 0) rather
 * than guess.
 */

#define SUBJECT_MAX_BONES 512
#define SUBJECT_MAX_MARKERS 4096
#define SUBJECT_MAX_DEPTH 8

typedef struct pstep {
    const char *key; /* object member (borrowed from the tree), or NULL for an array element */
    size_t index;
} pstep;

typedef struct pctx {
    const char *buf;
    size_t len;
    solver_error *err;
    pstep st[SUBJECT_MAX_DEPTH];
    int depth;
    double scale; /* file units -> mm */
} pctx;

enum { AT_VALUE, AT_KEY };

static void push_key(pctx *c, const char *key)
{
    if (c->depth < SUBJECT_MAX_DEPTH) {
        c->st[c->depth].key = key;
        c->st[c->depth].index = 0;
    }
    c->depth++;
}

static void push_index(pctx *c, size_t index)
{
    if (c->depth < SUBJECT_MAX_DEPTH) {
        c->st[c->depth].key = NULL;
        c->st[c->depth].index = index;
    }
    c->depth++;
}

static void pop(pctx *c) { c->depth--; }

static int depth_used(const pctx *c)
{
    return c->depth < SUBJECT_MAX_DEPTH ? c->depth : SUBJECT_MAX_DEPTH;
}

static void path_format(const pctx *c, char *out, size_t size)
{
    size_t n = (size_t)snprintf(out, size, "$");
    for (int i = 0; i < depth_used(c) && n < size; i++) {
        if (c->st[i].key)
            n += (size_t)snprintf(out + n, size - n, ".%.40s", c->st[i].key);
        else
            n += (size_t)snprintf(out + n, size - n, "[%zu]", c->st[i].index);
    }
}

/* --- tiny tokenizer over the raw text --- */

static size_t tk_ws(const char *b, size_t n, size_t i)
{
    while (i < n && (b[i] == ' ' || b[i] == '\t' || b[i] == '\n' || b[i] == '\r'))
        i++;
    return i;
}

/* i at the opening quote; returns the index after the closing quote, or n. */
static size_t tk_string(const char *b, size_t n, size_t i)
{
    for (i++; i < n; i++) {
        if (b[i] == '\\')
            i++;
        else if (b[i] == '"')
            return i + 1;
    }
    return n;
}

/* i at the start of any value; returns the index just after it, or n. */
static size_t tk_value(const char *b, size_t n, size_t i)
{
    if (i >= n)
        return n;
    if (b[i] == '"')
        return tk_string(b, n, i);
    if (b[i] == '{' || b[i] == '[') {
        size_t depth = 0;
        while (i < n) {
            char ch = b[i];
            if (ch == '"') {
                i = tk_string(b, n, i);
                continue;
            }
            if (ch == '{' || ch == '[')
                depth++;
            else if ((ch == '}' || ch == ']') && --depth == 0)
                return i + 1;
            i++;
        }
        return n;
    }
    /* number or literal */
    while (i < n && b[i] != ',' && b[i] != '}' && b[i] != ']' && b[i] != ' ' && b[i] != '\t' &&
           b[i] != '\n' && b[i] != '\r')
        i++;
    return i;
}

static int hexval(char ch)
{
    if (ch >= '0' && ch <= '9')
        return ch - '0';
    if (ch >= 'a' && ch <= 'f')
        return ch - 'a' + 10;
    if (ch >= 'A' && ch <= 'F')
        return ch - 'A' + 10;
    return -1;
}

/* Does the string token b[i..end) (quotes included) decode to key? Escapes
 * are decoded for ASCII; anything fancier simply fails to match. */
static bool tk_key_equals(const char *b, size_t i, size_t end, const char *key)
{
    size_t k = 0;
    if (end < i + 2)
        return false;
    for (i++, end--; i < end; i++) {
        char ch = b[i];
        if (ch == '\\') {
            if (++i >= end)
                return false;
            switch (b[i]) {
            case 'n': ch = '\n'; break;
            case 't': ch = '\t'; break;
            case 'r': ch = '\r'; break;
            case 'b': ch = '\b'; break;
            case 'f': ch = '\f'; break;
            case 'u': {
                int v = 0;
                if (i + 4 >= end + 1)
                    return false;
                for (int h = 1; h <= 4; h++) {
                    int x = hexval(b[i + h]);
                    if (x < 0)
                        return false;
                    v = v * 16 + x;
                }
                if (v == 0 || v > 0x7f)
                    return false;
                ch = (char)v;
                i += 4;
                break;
            }
            default: ch = b[i]; break; /* \" \\ \/ */
            }
        }
        if (key[k] != ch)
            return false;
        k++;
    }
    return key[k] == '\0';
}

/* Walks the text along the path; *off is the key or value when found, else
 * the deepest container reached. Returns false if the text is not what the
 * path expects at all. */
static bool tk_locate(const pctx *c, int want, size_t *off)
{
    const char *b = c->buf;
    size_t n = c->len, i = tk_ws(b, n, 0);
    int d = depth_used(c);
    for (int s = 0; s < d; s++) {
        const pstep *st = &c->st[s];
        size_t start = i, count = 0;
        bool found = false;
        if (i >= n || b[i] != (st->key ? '{' : '['))
            return false;
        i = tk_ws(b, n, i + 1);
        while (i < n && b[i] != (st->key ? '}' : ']')) {
            if (st->key) {
                size_t ks = i, ke;
                if (b[i] != '"')
                    return false;
                ke = tk_string(b, n, i);
                i = tk_ws(b, n, ke);
                if (i >= n || b[i] != ':')
                    return false;
                i = tk_ws(b, n, i + 1);
                if (tk_key_equals(b, ks, ke, st->key)) {
                    if (s == d - 1 && want == AT_KEY)
                        i = ks;
                    found = true;
                    break;
                }
            } else if (count++ == st->index) {
                found = true;
                break;
            }
            i = tk_ws(b, n, tk_value(b, n, i));
            if (i < n && b[i] == ',')
                i = tk_ws(b, n, i + 1);
        }
        if (!found) {
            *off = start;
            return true;
        }
    }
    *off = i < n ? i : n;
    return true;
}

static void offset_to_linecol(const char *b, size_t n, size_t off, int *line, int *col)
{
    int l = 1, cc = 1;
    for (size_t i = 0; i < off && i < n; i++) {
        unsigned char ch = (unsigned char)b[i];
        if (ch == '\n') {
            l++;
            cc = 1;
        } else if ((ch & 0xC0) != 0x80) {
            cc++; /* count characters, as Jansson does, not UTF-8 bytes */
        }
    }
    *line = l;
    *col = cc;
}

/* Records a schema error at the current path; returns SOLVER_ESCHEMA. */
static int perr(pctx *c, int want, const char *fmt, ...)
{
    solver_error *e = c->err;
    if (!e || e->msg[0])
        return SOLVER_ESCHEMA;
    size_t off;
    e->line = e->column = 0;
    if (tk_locate(c, want, &off))
        offset_to_linecol(c->buf, c->len, off, &e->line, &e->column);
    path_format(c, e->path, sizeof e->path);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(e->msg, sizeof e->msg, fmt, ap);
    va_end(ap);
    if (!e->msg[0])
        snprintf(e->msg, sizeof e->msg, "invalid value");
    return SOLVER_ESCHEMA;
}

static const char *type_name(const json_t *v)
{
    switch (json_typeof(v)) {
    case JSON_OBJECT: return "an object";
    case JSON_ARRAY: return "an array";
    case JSON_STRING: return "a string";
    case JSON_INTEGER: return "an integer";
    case JSON_REAL: return "a number";
    case JSON_TRUE: return "true";
    case JSON_FALSE: return "false";
    case JSON_NULL: return "null";
    }
    return "?";
}

/* --- typed readers: each checks the value at the top of the path --- */

#define TRY(x)                                                                                     \
    do {                                                                                           \
        int rc_ = (x);                                                                             \
        if (rc_ < 0)                                                                               \
            return rc_;                                                                            \
    } while (0)

static size_t edit_distance(const char *a, const char *b)
{
    size_t la = strlen(a), lb = strlen(b), row[64];
    if (la >= 63 || lb >= 63)
        return 99;
    for (size_t j = 0; j <= lb; j++)
        row[j] = j;
    for (size_t i = 1; i <= la; i++) {
        size_t diag = row[0];
        row[0] = i;
        for (size_t j = 1; j <= lb; j++) {
            size_t up = row[j];
            size_t best = diag + (a[i - 1] != b[j - 1]);
            if (up + 1 < best)
                best = up + 1;
            if (row[j - 1] + 1 < best)
                best = row[j - 1] + 1;
            row[j] = best;
            diag = up;
        }
    }
    return row[lb];
}

/* Every key of obj must be in allowed (NULL-terminated). */
static int check_keys(pctx *c, json_t *obj, const char *const *allowed)
{
    const char *key;
    json_t *v;
    json_object_foreach(obj, key, v)
    {
        const char *close = NULL;
        bool ok = false;
        for (const char *const *a = allowed; *a; a++) {
            if (strcmp(key, *a) == 0) {
                ok = true;
                break;
            }
            if (!close && edit_distance(key, *a) <= 2)
                close = *a;
        }
        if (!ok) {
            push_key(c, key);
            if (close)
                return perr(c, AT_KEY, "unknown key '%.40s' (did you mean '%s'?)", key, close);
            return perr(c, AT_KEY, "unknown key '%.40s'", key);
        }
    }
    return 0;
}

static int want_type(pctx *c, json_t *v, json_type t, const char *what)
{
    if (json_typeof(v) != t)
        return perr(c, AT_VALUE, "expected %s, got %s", what, type_name(v));
    return 0;
}

static int rd_number(pctx *c, json_t *v, double *out)
{
    if (!json_is_number(v))
        return perr(c, AT_VALUE, "expected a number, got %s", type_name(v));
    double x = json_number_value(v);
    if (!isfinite(x))
        return perr(c, AT_VALUE, "number is not finite");
    *out = x;
    return 0;
}

static int rd_string(pctx *c, json_t *v, char *dst, size_t cap)
{
    TRY(want_type(c, v, JSON_STRING, "a string"));
    size_t n = json_string_length(v);
    if (n == 0)
        return perr(c, AT_VALUE, "must not be empty");
    if (n >= cap)
        return perr(c, AT_VALUE, "longer than %zu bytes", cap - 1);
    if (memchr(json_string_value(v), 0, n))
        return perr(c, AT_VALUE, "contains a NUL character");
    memcpy(dst, json_string_value(v), n + 1);
    return 0;
}

/* An array of exactly n finite numbers. */
static int rd_numbers(pctx *c, json_t *v, double *out, size_t n)
{
    TRY(want_type(c, v, JSON_ARRAY, "an array"));
    if (json_array_size(v) != n)
        return perr(c, AT_VALUE, "expected %zu numbers, got %zu", n, json_array_size(v));
    for (size_t i = 0; i < n; i++) {
        push_index(c, i);
        TRY(rd_number(c, json_array_get(v, i), &out[i]));
        pop(c);
    }
    return 0;
}

/* A position in file units, stored in mm. */
static int rd_pos(pctx *c, json_t *v, double out[3])
{
    double p[3];
    TRY(rd_numbers(c, v, p, 3));
    vm_scale(p, p, c->scale);
    for (size_t i = 0; i < 3; i++)
        if (!(fabs(p[i]) < SUBJECT_POS_MAX)) {
            push_index(c, i);
            return perr(c, AT_VALUE, "coordinate %g mm out of range (|x| < 1e5 mm)", p[i]);
        }
    vm_copy(out, p);
    return 0;
}

static int rd_quat(pctx *c, json_t *v, double out[4])
{
    double q[4];
    TRY(rd_numbers(c, v, q, 4));
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!(fabs(n - 1.0) <= SUBJECT_QUAT_TOL))
        return perr(c, AT_VALUE, "not a unit quaternion (|q| = %.6g, tolerance 1e-3)", n);
    memcpy(out, q, sizeof q);
    return 0;
}

/* A number in [lo, hi] (lo_open: (lo, hi]). */
static int rd_range(pctx *c, json_t *v, double *out, double lo, bool lo_open, double hi,
                    const char *unit)
{
    double x;
    TRY(rd_number(c, v, &x));
    if (!(lo_open ? x > lo : x >= lo) || !(x <= hi))
        return perr(c, AT_VALUE, "%g%s out of range %c%g, %g]", x, unit, lo_open ? '(' : '[', lo,
                    hi);
    *out = x;
    return 0;
}

static int rd_positive(pctx *c, json_t *v, double *out)
{
    double x;
    TRY(rd_number(c, v, &x));
    if (!(x > 0))
        return perr(c, AT_VALUE, "must be > 0 (got %g)", x);
    if (!(x < 1e9))
        return perr(c, AT_VALUE, "must be < 1e9 (got %g)", x);
    *out = x;
    return 0;
}

/* Compact JSON text of v in a buffer we own (free()), whatever allocator
 * Jansson was given. */
static char *dump_compact(const json_t *v)
{
    size_t flags = JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(17) | JSON_ENCODE_ANY;
    size_t n = json_dumpb(v, NULL, 0, flags);
    if (n == 0)
        return NULL;
    char *s = malloc(n + 1);
    if (!s)
        return NULL;
    if (json_dumpb(v, s, n, flags) != n) {
        free(s);
        return NULL;
    }
    s[n] = '\0';
    return s;
}

static int rd_verbatim(pctx *c, json_t *v, char **out)
{
    TRY(want_type(c, v, JSON_OBJECT, "an object"));
    *out = dump_compact(v);
    return *out ? 0 : SOLVER_ENOMEM;
}

/* Checks v as a name rd_string would take and points *out at it (borrowed
 * from the tree), for names resolved once every bone and marker is read. */
static int rd_name_ref(pctx *c, json_t *v, const char **out)
{
    char tmp[SOLVER_NAME_MAX];
    TRY(rd_string(c, v, tmp, sizeof tmp));
    *out = json_string_value(v);
    return 0;
}

/* Pushes key onto the path and returns obj's value for it, NULL when absent.
 * The caller pops the key once the value is read. */
static json_t *key_get(pctx *c, json_t *obj, const char *key)
{
    push_key(c, key);
    return json_object_get(obj, key);
}

/* key_get for a required key: a missing one is an error "missing required
 * key 'KEY'" followed by hint ("" or " (what it holds)"). */
static int key_need(pctx *c, json_t *obj, const char *key, const char *hint, json_t **v)
{
    if (!(*v = key_get(c, obj, key)))
        return perr(c, AT_VALUE, "missing required key '%s'%s", key, hint);
    return 0;
}

/* Unity's HumanBodyBones names (LastBone is a count, not a bone). */
static const char *const unity_bones[] = {
    "Hips",
    "LeftUpperLeg",
    "RightUpperLeg",
    "LeftLowerLeg",
    "RightLowerLeg",
    "LeftFoot",
    "RightFoot",
    "Spine",
    "Chest",
    "UpperChest",
    "Neck",
    "Head",
    "LeftShoulder",
    "RightShoulder",
    "LeftUpperArm",
    "RightUpperArm",
    "LeftLowerArm",
    "RightLowerArm",
    "LeftHand",
    "RightHand",
    "LeftToes",
    "RightToes",
    "LeftEye",
    "RightEye",
    "Jaw",
    "LeftThumbProximal",
    "LeftThumbIntermediate",
    "LeftThumbDistal",
    "LeftIndexProximal",
    "LeftIndexIntermediate",
    "LeftIndexDistal",
    "LeftMiddleProximal",
    "LeftMiddleIntermediate",
    "LeftMiddleDistal",
    "LeftRingProximal",
    "LeftRingIntermediate",
    "LeftRingDistal",
    "LeftLittleProximal",
    "LeftLittleIntermediate",
    "LeftLittleDistal",
    "RightThumbProximal",
    "RightThumbIntermediate",
    "RightThumbDistal",
    "RightIndexProximal",
    "RightIndexIntermediate",
    "RightIndexDistal",
    "RightMiddleProximal",
    "RightMiddleIntermediate",
    "RightMiddleDistal",
    "RightRingProximal",
    "RightRingIntermediate",
    "RightRingDistal",
    "RightLittleProximal",
    "RightLittleIntermediate",
    "RightLittleDistal",
    NULL,
};

static const char *const axes_convention[3] = {"anterior", "proximal", "right"};

/* Per-bone facts that only the parser needs (names resolved later). */
typedef struct pbone {
    const char *parent;        /* borrowed from the tree, NULL for a root */
    const char *roll_ref;      /* borrowed, NULL if none */
    const char *anchor_marker; /* borrowed, NULL if none */
    int resolved;              /* parent file index, -1 for a root */
} pbone;

/* "joint": {"type": ..., "axes": [[x,y,z],...], "range_deg": [[lo,hi],...]}
 * (axes: hinge 1, universal 2, default z then x; range_deg optional). */
static int rd_joint(pctx *c, json_t *v, solver_joint *j, bool root)
{
    static const char *const keys[] = {"type", "axes", "range_deg", NULL};
    static const solver_joint_type types[] = {SOLVER_JOINT_FREE, SOLVER_JOINT_BALL,
                                              SOLVER_JOINT_HINGE, SOLVER_JOINT_UNIVERSAL,
                                              SOLVER_JOINT_FIXED};
    solver_joint t = *j;
    json_t *x;
    TRY(want_type(c, v, JSON_OBJECT,
                  "a joint object {\"type\": ..., \"axes\": ..., \"range_deg\": ...}"));
    TRY(check_keys(c, v, keys));
    TRY(key_need(c, v, "type", "", &x));
    const char *tn = json_string_value(x);
    size_t k = 0;
    for (; tn && k < sizeof types / sizeof types[0]; k++)
        if (strcmp(tn, solver_joint_type_name(types[k])) == 0)
            break;
    if (!tn || k == sizeof types / sizeof types[0])
        return perr(c, AT_VALUE,
                    "unknown joint type (allowed: \"free\", \"ball\", \"hinge\", \"universal\", "
                    "\"fixed\")");
    t.type = types[k];
    if (root && t.type != SOLVER_JOINT_FREE && t.type != SOLVER_JOINT_FIXED)
        return perr(c, AT_VALUE, "the root's joint must be \"free\" or \"fixed\"");
    if (!root && t.type == SOLVER_JOINT_FREE)
        return perr(c, AT_VALUE, "only the root may have a \"free\" joint");
    pop(c);

    int na = joint_naxes(t.type);
    if ((x = key_get(c, v, "axes"))) {
        TRY(want_type(c, x, JSON_ARRAY, "an array of unit vectors"));
        if (json_array_size(x) != (size_t)na)
            return perr(c, AT_VALUE, "a %s joint takes %d axes, got %zu", tn, na,
                        json_array_size(x));
        for (int a = 0; a < na; a++) {
            push_index(c, (size_t)a);
            TRY(rd_numbers(c, json_array_get(x, (size_t)a), t.axes[a], 3));
            double n = vm_norm(t.axes[a]);
            if (!(fabs(n - 1.0) <= SUBJECT_QUAT_TOL))
                return perr(c, AT_VALUE, "not a unit vector (|a| = %.6g, tolerance 1e-3)", n);
            pop(c);
        }
        if (na == 2 && fabs(vm_dot(t.axes[0], t.axes[1])) > 0.99)
            return perr(c, AT_VALUE, "universal joint axes (nearly) parallel");
    }
    pop(c);

    int nr = solver_joint_nrot(t.type);
    t.nranges = 0;
    if ((x = key_get(c, v, "range_deg"))) {
        TRY(want_type(c, x, JSON_ARRAY, "an array of [lo, hi] pairs"));
        if (t.type == SOLVER_JOINT_FREE || json_array_size(x) != (size_t)nr)
            return perr(c, AT_VALUE, "a %s joint takes %d ranges, got %zu", tn,
                        t.type == SOLVER_JOINT_FREE ? 0 : nr, json_array_size(x));
        for (int r = 0; r < nr; r++) {
            push_index(c, (size_t)r);
            TRY(rd_numbers(c, json_array_get(x, (size_t)r), t.range_deg[r], 2));
            if (!(t.range_deg[r][0] >= -360 && t.range_deg[r][1] <= 360 &&
                  t.range_deg[r][0] <= t.range_deg[r][1]))
                return perr(c, AT_VALUE, "need -360 <= lo <= hi <= 360");
            pop(c);
        }
        t.nranges = nr;
    }
    pop(c);
    t.given = true;
    *j = t;
    return 0;
}

static int parse_bone(pctx *c, json_t *jb, solver_bone *b, pbone *pb)
{
    static const char *const keys[] = {
        "name", "parent",   "rest",          "proximal",     "distal", "length", "axes", "unity",
        "mesh", "roll_ref", "anchor_marker", "joint_weight", "models", "joint",  NULL};
    static const char *const rest_keys[] = {"p", "q", NULL};
    json_t *v;

    TRY(want_type(c, jb, JSON_OBJECT, "a bone object"));
    TRY(check_keys(c, jb, keys));

    TRY(key_need(c, jb, "name", "", &v));
    TRY(rd_string(c, v, b->name, sizeof b->name));
    pop(c);

    TRY(key_need(c, jb, "parent", " (null for the root)", &v));
    if (json_is_null(v))
        pb->parent = NULL;
    else
        TRY(rd_name_ref(c, v, &pb->parent));
    pop(c);

    TRY(key_need(c, jb, "rest", "", &v));
    TRY(want_type(c, v, JSON_OBJECT, "an object {\"p\": [x,y,z], \"q\": [x,y,z,w]}"));
    TRY(check_keys(c, v, rest_keys));
    {
        json_t *r = v;
        TRY(key_need(c, r, "p", "", &v));
        TRY(rd_pos(c, v, b->rest_p));
        pop(c);
        TRY(key_need(c, r, "q", "", &v));
        TRY(rd_quat(c, v, b->rest_q));
        pop(c);
    }
    pop(c);

    if ((v = key_get(c, jb, "proximal")))
        TRY(rd_pos(c, v, b->proximal));
    pop(c);

    TRY(key_need(c, jb, "distal", "", &v));
    TRY(rd_pos(c, v, b->distal));
    pop(c);
    b->length = vm_dist(b->distal, b->proximal);

    if ((v = key_get(c, jb, "length"))) {
        double len;
        TRY(rd_number(c, v, &len));
        len *= c->scale;
        if (!(fabs(len - b->length) <= 1.0))
            return perr(
                c, AT_VALUE,
                "length %.6g mm does not match |distal - proximal| = %.6g mm (tolerance 1 mm)", len,
                b->length);
    }
    pop(c);

    if ((v = key_get(c, jb, "axes"))) {
        bool ok = json_is_array(v) && json_array_size(v) == 3;
        for (size_t i = 0; ok && i < 3; i++) {
            const char *a = json_string_value(json_array_get(v, i));
            ok = a && strcmp(a, axes_convention[i]) == 0;
        }
        if (!ok)
            return perr(c, AT_VALUE,
                        "unsupported axes (allowed: [\"anterior\", \"proximal\", \"right\"])");
    }
    pop(c);

    if ((v = key_get(c, jb, "unity"))) {
        const char *const *u;
        TRY(rd_string(c, v, b->unity, sizeof b->unity));
        for (u = unity_bones; *u; u++)
            if (strcmp(*u, b->unity) == 0)
                break;
        if (!*u)
            return perr(c, AT_VALUE, "'%s' is not a Unity HumanBodyBones name", b->unity);
    }
    pop(c);

    if ((v = key_get(c, jb, "mesh")))
        TRY(rd_string(c, v, b->mesh, sizeof b->mesh));
    pop(c);

    if ((v = key_get(c, jb, "roll_ref")))
        TRY(rd_name_ref(c, v, &pb->roll_ref));
    pop(c);

    if ((v = key_get(c, jb, "anchor_marker")))
        TRY(rd_name_ref(c, v, &pb->anchor_marker));
    pop(c);

    if ((v = key_get(c, jb, "joint_weight")))
        TRY(rd_positive(c, v, &b->joint_weight));
    pop(c);

    if ((v = key_get(c, jb, "models")))
        TRY(rd_verbatim(c, v, &b->models_json));
    pop(c);

    if ((v = key_get(c, jb, "joint")))
        TRY(rd_joint(c, v, &b->joint, pb->parent == NULL));
    pop(c);
    return 0;
}

static int parse_marker(pctx *c, json_t *jm, solver_marker *m, const char **bone)
{
    static const char *const keys[] = {"name", "bone", "pos", "weight", NULL};
    json_t *v;

    TRY(want_type(c, jm, JSON_OBJECT, "a marker object"));
    TRY(check_keys(c, jm, keys));

    TRY(key_need(c, jm, "name", "", &v));
    TRY(rd_string(c, v, m->name, sizeof m->name));
    pop(c);

    TRY(key_need(c, jm, "bone", "", &v));
    TRY(rd_name_ref(c, v, bone));
    pop(c);

    TRY(key_need(c, jm, "pos", "", &v));
    TRY(rd_pos(c, v, m->pos));
    pop(c);

    if ((v = key_get(c, jm, "weight")))
        TRY(rd_positive(c, v, &m->weight));
    pop(c);
    return 0;
}

/* Index of the bone named name among fb[0..n), or -1. */
static int find_bone(const solver_bone *fb, size_t n, const char *name)
{
    for (size_t i = 0; i < n; i++)
        if (strcmp(fb[i].name, name) == 0)
            return (int)i;
    return -1;
}

/* Resolves parents, rejects cycles, and writes order[] (file indices,
 * parents first: each bone keeps its file position unless an ancestor that
 * comes later in the file must be placed before it). */
static int order_bones(pctx *c, const solver_bone *fb, pbone *pb, size_t n, size_t *order,
                       int *stack)
{
    for (size_t i = 0; i < n; i++) {
        pb[i].resolved = -1;
        if (!pb[i].parent)
            continue;
        int p = find_bone(fb, n, pb[i].parent);
        if (p < 0) {
            push_index(c, i);
            push_key(c, "parent");
            return perr(c, AT_VALUE, "unknown bone '%.47s'", pb[i].parent);
        }
        pb[i].resolved = p;
    }
    for (size_t i = 0; i < n; i++) {
        /* After n steps up, a bone that has not reached a root is in (or
         * leads into) a cycle, and the walk is standing on the cycle. */
        int k = (int)i;
        for (size_t step = 0; step < n && k >= 0; step++)
            k = pb[k].resolved;
        if (k < 0)
            continue;
        int first = k;
        for (int j = pb[k].resolved; j != k; j = pb[j].resolved)
            if (j < first)
                first = j;
        char chain[160];
        size_t len = (size_t)snprintf(chain, sizeof chain, "%s", fb[first].name);
        int j = first;
        do {
            j = pb[j].resolved;
            if (len < sizeof chain)
                len += (size_t)snprintf(chain + len, sizeof chain - len, " -> %s", fb[j].name);
        } while (j != first);
        push_index(c, (size_t)first);
        push_key(c, "parent");
        return perr(c, AT_VALUE, "parent cycle: %s", chain);
    }

    bool *placed = calloc(n, sizeof *placed);
    if (!placed)
        return SOLVER_ENOMEM;
    size_t m = 0;
    for (size_t i = 0; i < n; i++) {
        int sp = 0;
        for (int k = (int)i; k >= 0 && !placed[k]; k = pb[k].resolved)
            stack[sp++] = k;
        while (sp > 0) {
            int k = stack[--sp];
            placed[k] = true;
            order[m++] = (size_t)k;
        }
    }
    free(placed);
    assert(m == n);
    return 0;
}

static int parse_root(pctx *c, json_t *root, solver_subject **out)
{
    static const char *const keys[] = {
        "bonecap_subject", "name",  "model",   "units",  "mode",        "marker_diameter",
        "predict_max_s",   "bones", "markers", "assign", "calibration", NULL};
    solver_subject *s = NULL;
    solver_bone *fb = NULL;
    pbone *pb = NULL;
    const char **mbone = NULL;
    size_t *order = NULL;
    int *newidx = NULL;
    json_t *v, *jbones, *jmarkers;
    size_t nb, nm;
    int rc;

#define CHECK(x)                                                                                   \
    do {                                                                                           \
        if ((rc = (x)) < 0)                                                                        \
            goto fail;                                                                             \
    } while (0)

    if (!json_is_object(root))
        return perr(c, AT_VALUE, "expected the subject object, got %s", type_name(root));
    TRY(check_keys(c, root, keys));

    TRY(key_need(c, root, "bonecap_subject", " (format version, 1)", &v));
    if (!json_is_integer(v) || json_integer_value(v) != 1)
        return perr(c, AT_VALUE, "unsupported format version (this build reads 1)");
    pop(c);

    TRY(key_need(c, root, "units", " (\"mm\" or \"m\")", &v));
    if (json_is_string(v) && strcmp(json_string_value(v), "mm") == 0)
        c->scale = 1.0;
    else if (json_is_string(v) && strcmp(json_string_value(v), "m") == 0)
        c->scale = 1000.0;
    else
        return perr(c, AT_VALUE, "unsupported units (allowed: \"mm\", \"m\")");
    pop(c);

    TRY(key_need(c, root, "bones", "", &jbones));
    TRY(want_type(c, jbones, JSON_ARRAY, "an array of bones"));
    nb = json_array_size(jbones);
    if (nb == 0 || nb > SUBJECT_MAX_BONES)
        return perr(c, AT_VALUE, "needs 1 to %d bones, got %zu", SUBJECT_MAX_BONES, nb);
    pop(c);

    TRY(key_need(c, root, "markers", "", &jmarkers));
    TRY(want_type(c, jmarkers, JSON_ARRAY, "an array of markers"));
    nm = json_array_size(jmarkers);
    if (nm > SUBJECT_MAX_MARKERS)
        return perr(c, AT_VALUE, "at most %d markers, got %zu", SUBJECT_MAX_MARKERS, nm);
    pop(c);

    rc = SOLVER_ENOMEM;
    s = solver_subject_new(nb, nm);
    fb = calloc(nb, sizeof *fb);
    pb = calloc(nb, sizeof *pb);
    mbone = calloc(nm ? nm : 1, sizeof *mbone);
    order = calloc(nb, sizeof *order);
    newidx = calloc(nb, sizeof *newidx);
    if (!s || !fb || !pb || !mbone || !order || !newidx)
        goto fail;

    CHECK(key_need(c, root, "name", "", &v));
    /* May be empty: a subject built in code without a name still dumps to
     * a file that parses back. */
    if (json_is_string(v) && json_string_length(v) == 0)
        s->name[0] = '\0';
    else
        CHECK(rd_string(c, v, s->name, sizeof s->name));
    pop(c);

    if ((v = key_get(c, root, "model")))
        CHECK(rd_string(c, v, s->model, sizeof s->model));
    pop(c);

    if ((v = key_get(c, root, "mode"))) {
        const char *mv = json_string_value(v);
        if (!mv || (strcmp(mv, "local") != 0 && strcmp(mv, "global") != 0)) {
            rc = perr(c, AT_VALUE, "unsupported mode (allowed: \"local\", \"global\")");
            goto fail;
        }
        snprintf(s->mode, sizeof s->mode, "%s", mv);
    }
    pop(c);

    if ((v = key_get(c, root, "marker_diameter"))) {
        double d;
        CHECK(rd_number(c, v, &d));
        d *= c->scale;
        if (!(d > 0 && d <= 50)) {
            rc = perr(c, AT_VALUE, "%g mm out of range (0, 50]", d);
            goto fail;
        }
        s->marker_diameter = d;
    }
    pop(c);

    if ((v = key_get(c, root, "predict_max_s")))
        CHECK(rd_range(c, v, &s->predict_max_s, 0, false, 10, " s"));
    pop(c);

    /* Bones in file order; unique names and Unity bones. */
    push_key(c, "bones");
    for (size_t i = 0; i < nb; i++) {
        bone_defaults(&fb[i]);
        push_index(c, i);
        CHECK(parse_bone(c, json_array_get(jbones, i), &fb[i], &pb[i]));
        for (size_t j = 0; j < i; j++) {
            if (strcmp(fb[j].name, fb[i].name) == 0) {
                push_key(c, "name");
                rc = perr(c, AT_VALUE, "duplicate bone name '%s' (also $.bones[%zu])", fb[i].name,
                          j);
                goto fail;
            }
            if (fb[i].unity[0] && strcmp(fb[j].unity, fb[i].unity) == 0) {
                push_key(c, "unity");
                rc = perr(c, AT_VALUE, "Unity bone '%s' already used by bone '%s'", fb[i].unity,
                          fb[j].name);
                goto fail;
            }
        }
        pop(c);
    }
    pop(c);

    push_key(c, "markers");
    for (size_t i = 0; i < nm; i++) {
        solver_marker *m = &s->markers[i];
        push_index(c, i);
        CHECK(parse_marker(c, json_array_get(jmarkers, i), m, &mbone[i]));
        for (size_t j = 0; j < i; j++)
            if (strcmp(s->markers[j].name, m->name) == 0) {
                push_key(c, "name");
                rc = perr(c, AT_VALUE, "duplicate marker name '%s' (also $.markers[%zu])", m->name,
                          j);
                goto fail;
            }
        m->bone = find_bone(fb, nb, mbone[i]);
        if (m->bone < 0) {
            push_key(c, "bone");
            rc = perr(c, AT_VALUE, "unknown bone '%.47s'", mbone[i]);
            goto fail;
        }
        pop(c);
    }
    s->nmarkers = nm;
    pop(c);

    push_key(c, "bones");
    for (size_t i = 0; i < nb; i++) {
        fb[i].roll_ref = -1;
        fb[i].anchor_marker = -1;
        if (pb[i].anchor_marker) {
            fb[i].anchor_marker = solver_subject_marker_find(s, pb[i].anchor_marker);
            if (fb[i].anchor_marker < 0) {
                push_index(c, i);
                push_key(c, "anchor_marker");
                rc = perr(c, AT_VALUE, "unknown marker '%.47s'", pb[i].anchor_marker);
                goto fail;
            }
        }
        if (!pb[i].roll_ref)
            continue;
        fb[i].roll_ref = solver_subject_marker_find(s, pb[i].roll_ref);
        if (fb[i].roll_ref < 0) {
            push_index(c, i);
            push_key(c, "roll_ref");
            rc = perr(c, AT_VALUE, "unknown marker '%.47s'", pb[i].roll_ref);
            goto fail;
        }
    }
    pop(c);

    /* Stored parents first; fb's owned strings move into s. */
    push_key(c, "bones");
    /* newidx doubles as order_bones' ancestor stack before it is filled. */
    CHECK(order_bones(c, fb, pb, nb, order, newidx));
    pop(c);
    for (size_t k = 0; k < nb; k++)
        newidx[order[k]] = (int)k;
    for (size_t k = 0; k < nb; k++) {
        s->bones[k] = fb[order[k]];
        s->bones[k].parent = pb[order[k]].resolved < 0 ? -1 : newidx[pb[order[k]].resolved];
        fb[order[k]].models_json = NULL;
    }
    s->nbones = nb;
    for (size_t i = 0; i < nm; i++)
        s->markers[i].bone = newidx[s->markers[i].bone];

    if ((v = key_get(c, root, "assign"))) {
        const char *key;
        json_t *jv;
        CHECK(want_type(c, v, JSON_OBJECT, "an object {\"marker\": \"bone\"}"));
        size_t na = json_object_size(v);
        if (na > SUBJECT_MAX_MARKERS) {
            rc = perr(c, AT_VALUE, "at most %d assignments", SUBJECT_MAX_MARKERS);
            goto fail;
        }
        rc = SOLVER_ENOMEM;
        if (na && !(s->assign = calloc(na, sizeof *s->assign)))
            goto fail;
        json_object_foreach(v, key, jv)
        {
            solver_assign *a = &s->assign[s->nassign];
            char tmp[SOLVER_NAME_MAX];
            push_key(c, key);
            if (strlen(key) == 0 || strlen(key) >= sizeof a->marker) {
                rc = perr(c, AT_KEY, "marker name empty or longer than %zu bytes",
                          sizeof a->marker - 1);
                goto fail;
            }
            if (solver_subject_marker_find(s, key) >= 0) {
                rc = perr(c, AT_KEY, "marker '%s' is already defined in $.markers", key);
                goto fail;
            }
            CHECK(rd_string(c, jv, tmp, sizeof tmp));
            a->bone = solver_subject_bone_find(s, tmp);
            if (a->bone < 0) {
                rc = perr(c, AT_VALUE, "unknown bone '%s'", tmp);
                goto fail;
            }
            memcpy(a->marker, key, strlen(key) + 1);
            s->nassign++;
            pop(c);
        }
    }
    pop(c);

    if ((v = key_get(c, root, "calibration")))
        CHECK(rd_verbatim(c, v, &s->calibration_json));
    pop(c);

    /* Everything checkable by path has been checked; this computes the
     * derived fields (and would only fail on a bug of ours). */
    CHECK(subject_check(s, c->err));

    free(fb);
    free(pb);
    free(mbone);
    free(order);
    free(newidx);
    *out = s;
    return 0;
fail:
    if (fb)
        for (size_t i = 0; i < nb; i++)
            free(fb[i].models_json);
    free(newidx);
    free(order);
    free(mbone);
    free(pb);
    free(fb);
    solver_subject_free(s);
    return rc;
#undef CHECK
}

/* JSON path of the innermost value being read at byte offset pos of text
 * that may be invalid from somewhere before pos on: used to name where a
 * syntax error happened. Tracks, per open container, the last key or the
 * element index; strings are skipped whole so brackets in them don't count. */
static void syntax_path(const char *b, size_t n, size_t pos, char *out, size_t size)
{
    struct {
        bool obj;
        size_t index, ks, kl; /* element index, or key start and length */
    } st[SUBJECT_MAX_DEPTH];
    int depth = 0;
    bool expect_key = false;

    if (pos > n)
        pos = n;
    for (size_t i = 0; i < pos; i++) {
        char ch = b[i];
        if (ch == '"') {
            size_t e = tk_string(b, n, i);
            if (expect_key && depth > 0 && depth <= SUBJECT_MAX_DEPTH) {
                st[depth - 1].ks = i + 1;
                st[depth - 1].kl = e > i + 1 ? e - i - 2 : 0;
            }
            expect_key = false;
            i = e - 1;
        } else if (ch == '{' || ch == '[') {
            if (depth < SUBJECT_MAX_DEPTH) {
                st[depth].obj = ch == '{';
                st[depth].index = 0;
                st[depth].kl = 0;
                st[depth].ks = 0;
            }
            depth++;
            expect_key = ch == '{';
        } else if (ch == '}' || ch == ']') {
            if (depth > 0)
                depth--;
            expect_key = false;
        } else if (ch == ',' && depth > 0 && depth <= SUBJECT_MAX_DEPTH) {
            if (st[depth - 1].obj) {
                expect_key = true;
                st[depth - 1].kl = 0;
            } else {
                st[depth - 1].index++;
            }
        }
    }
    size_t w = (size_t)snprintf(out, size, "$");
    for (int d = 0; d < depth && d < SUBJECT_MAX_DEPTH && w < size; d++) {
        if (!st[d].obj)
            w += (size_t)snprintf(out + w, size - w, "[%zu]", st[d].index);
        else if (st[d].kl > 0)
            w += (size_t)snprintf(out + w, size - w, ".%.*s", (int)(st[d].kl > 40 ? 40 : st[d].kl),
                                  b + st[d].ks);
    }
}

int solver_subject_parse(const char *buf, size_t len, const char *source, solver_subject **out,
                         solver_error *err)
{
    solver_error dummy;
    json_error_t je;
    pctx c;
    int rc;

    if (!err)
        err = &dummy;
    memset(err, 0, sizeof *err);
    snprintf(err->source, sizeof err->source, "%s", source ? source : "");
    if (!buf || !out) {
        err_set(err, 0, 0, "$", "no input");
        return SOLVER_EINVAL;
    }
    json_t *root = json_loadb(buf, len, JSON_REJECT_DUPLICATES, &je);
    if (!root) {
        /* Jansson's line/column are 1-based, -1 when unknown. */
        char path[128];
        /* Jansson's position is just past the offending token; stop before
         * its last byte so a stray ']' or '}' does not close its container. */
        syntax_path(buf, len, je.position > 1 ? (size_t)je.position - 1 : 0, path, sizeof path);
        err_set(err, je.line > 0 ? je.line : 0, je.column > 0 ? je.column : 0, path, "%s",
                je.text[0] ? je.text : "invalid JSON");
        return SOLVER_EPARSE;
    }
    memset(&c, 0, sizeof c);
    c.buf = buf;
    c.len = len;
    c.err = err;
    c.scale = 1.0;
    rc = parse_root(&c, root, out);
    json_decref(root);
    if (rc < 0 && !err->msg[0])
        err_set(err, 0, 0, "$", "%s", solver_strerror(rc));
    return rc;
}

/* ------------------------------------------------------------------------
 * JSON writer. Builds a tree in the reader's key order and lets Jansson
 * format it; any failed allocation (or a non-finite number, which Jansson
 * refuses) makes the whole dump fail.
 */

typedef struct dctx {
    bool failed;
} dctx;

/* Takes v (may be NULL) even on failure, as Jansson's _new calls do: when
 * obj could not be made (allocation failed) v is released here. */
static void dset(dctx *d, json_t *obj, const char *key, json_t *v)
{
    if (!v || !obj) {
        json_decref(v);
        d->failed = true;
    } else if (json_object_set_new(obj, key, v) != 0) {
        d->failed = true;
    }
}

static void dpush(dctx *d, json_t *arr, json_t *v)
{
    if (!v || !arr) {
        json_decref(v);
        d->failed = true;
    } else if (json_array_append_new(arr, v) != 0) {
        d->failed = true;
    }
}

static json_t *dnums(dctx *d, const double *x, size_t n)
{
    json_t *a = json_array();
    for (size_t i = 0; i < n; i++)
        dpush(d, a, json_real(x[i]));
    return a;
}

/* Parses verbatim text kept by the reader (or set by code). */
static json_t *dverbatim(dctx *d, const char *text)
{
    json_t *v = json_loads(text, JSON_DECODE_ANY, NULL);
    if (!v)
        d->failed = true;
    return v;
}

static json_t *djoint(dctx *d, const solver_joint *j)
{
    json_t *o = json_object();
    dset(d, o, "type", json_string(solver_joint_type_name(j->type)));
    int na = joint_naxes(j->type);
    if (na) {
        json_t *a = json_array();
        for (int k = 0; k < na; k++)
            dpush(d, a, dnums(d, j->axes[k], 3));
        dset(d, o, "axes", a);
    }
    if (j->nranges) {
        json_t *r = json_array();
        for (int k = 0; k < j->nranges && k < SOLVER_JOINT_MAX_RANGES; k++)
            dpush(d, r, dnums(d, j->range_deg[k], 2));
        dset(d, o, "range_deg", r);
    }
    return o;
}

/* Jansson's indented output puts every number on its own line; rewrite
 * arrays that hold only scalars onto one line ("[0.0, 0.0, 950.0]") so a
 * subject file stays readable. In place: it only removes whitespace, and
 * the one space it adds after a comma replaces at least a newline. */
static void collapse_scalar_arrays(char *t)
{
    size_t r = 0, w = 0;
    while (t[r]) {
        if (t[r] == '"') {
            size_t end = r + 1;
            while (t[end] && t[end] != '"')
                end += t[end] == '\\' && t[end + 1] ? 2 : 1;
            if (t[end])
                end++;
            memmove(t + w, t + r, end - r);
            w += end - r;
            r = end;
            continue;
        }
        if (t[r] != '[') {
            t[w++] = t[r++];
            continue;
        }
        /* Scalars only up to the matching ']'? */
        size_t k = r + 1;
        bool flat = false;
        while (t[k]) {
            if (t[k] == '"') {
                k++;
                while (t[k] && t[k] != '"')
                    k += t[k] == '\\' && t[k + 1] ? 2 : 1;
                if (t[k])
                    k++;
                continue;
            }
            if (t[k] == '[' || t[k] == '{')
                break;
            if (t[k] == ']') {
                flat = true;
                break;
            }
            k++;
        }
        if (!flat) {
            t[w++] = t[r++];
            continue;
        }
        /* Copy [r, k] dropping whitespace outside strings. */
        while (r <= k) {
            char ch = t[r];
            if (ch == '"') {
                size_t end = r + 1;
                while (t[end] && t[end] != '"')
                    end += t[end] == '\\' && t[end + 1] ? 2 : 1;
                if (t[end])
                    end++;
                memmove(t + w, t + r, end - r);
                w += end - r;
                r = end;
                continue;
            }
            r++;
            if (ch == ' ' || ch == '\n' || ch == '\t' || ch == '\r')
                continue;
            t[w++] = ch;
            if (ch == ',')
                t[w++] = ' ';
        }
    }
    t[w] = '\0';
}

char *solver_subject_dump(const solver_subject *s)
{
    dctx d = {false};
    char *text = NULL;
    json_t *root, *bones, *markers;

    if (!s || (s->nbones && !s->bones) || (s->nmarkers && !s->markers) ||
        (s->nassign && !s->assign))
        return NULL;
    root = json_object();
    dset(&d, root, "bonecap_subject", json_integer(1));
    dset(&d, root, "name", json_string(s->name));
    if (s->model[0])
        dset(&d, root, "model", json_string(s->model));
    dset(&d, root, "units", json_string("mm"));
    dset(&d, root, "mode", json_string(s->mode));
    dset(&d, root, "marker_diameter", json_real(s->marker_diameter));
    dset(&d, root, "predict_max_s", json_real(s->predict_max_s));

    bones = json_array();
    for (size_t i = 0; i < s->nbones && !d.failed; i++) {
        const solver_bone *b = &s->bones[i];
        json_t *jb = json_object(), *rest = json_object(), *axes = json_array();
        dset(&d, jb, "name", json_string(b->name));
        if (b->parent >= 0 && (size_t)b->parent < s->nbones)
            dset(&d, jb, "parent", json_string(s->bones[b->parent].name));
        else if (b->parent == -1)
            dset(&d, jb, "parent", json_null());
        else
            d.failed = true;
        dset(&d, rest, "p", dnums(&d, b->rest_p, 3));
        dset(&d, rest, "q", dnums(&d, b->rest_q, 4));
        dset(&d, jb, "rest", rest);
        dset(&d, jb, "proximal", dnums(&d, b->proximal, 3));
        dset(&d, jb, "distal", dnums(&d, b->distal, 3));
        dset(&d, jb, "length", json_real(vm_dist(b->distal, b->proximal)));
        for (int k = 0; k < 3; k++)
            dpush(&d, axes, json_string(axes_convention[k]));
        dset(&d, jb, "axes", axes);
        if (b->unity[0])
            dset(&d, jb, "unity", json_string(b->unity));
        if (b->mesh[0])
            dset(&d, jb, "mesh", json_string(b->mesh));
        if (b->roll_ref >= 0 && (size_t)b->roll_ref < s->nmarkers)
            dset(&d, jb, "roll_ref", json_string(s->markers[b->roll_ref].name));
        else if (b->roll_ref != -1)
            d.failed = true;
        if (b->anchor_marker >= 0 && (size_t)b->anchor_marker < s->nmarkers)
            dset(&d, jb, "anchor_marker", json_string(s->markers[b->anchor_marker].name));
        else if (b->anchor_marker != -1)
            d.failed = true;
        dset(&d, jb, "joint_weight", json_real(b->joint_weight));
        if (b->models_json)
            dset(&d, jb, "models", dverbatim(&d, b->models_json));
        if (b->joint.given)
            dset(&d, jb, "joint", djoint(&d, &b->joint));
        dpush(&d, bones, jb);
    }
    dset(&d, root, "bones", bones);

    markers = json_array();
    for (size_t i = 0; i < s->nmarkers && !d.failed; i++) {
        const solver_marker *m = &s->markers[i];
        json_t *jm = json_object();
        dset(&d, jm, "name", json_string(m->name));
        if (m->bone >= 0 && (size_t)m->bone < s->nbones)
            dset(&d, jm, "bone", json_string(s->bones[m->bone].name));
        else
            d.failed = true;
        dset(&d, jm, "pos", dnums(&d, m->pos, 3));
        dset(&d, jm, "weight", json_real(m->weight));
        dpush(&d, markers, jm);
    }
    dset(&d, root, "markers", markers);

    if (s->nassign) {
        json_t *ja = json_object();
        for (size_t i = 0; i < s->nassign && !d.failed; i++) {
            const solver_assign *a = &s->assign[i];
            if (a->bone >= 0 && (size_t)a->bone < s->nbones)
                dset(&d, ja, a->marker, json_string(s->bones[a->bone].name));
            else
                d.failed = true;
        }
        dset(&d, root, "assign", ja);
    }
    if (s->calibration_json)
        dset(&d, root, "calibration", dverbatim(&d, s->calibration_json));

    if (!d.failed) {
        size_t flags = JSON_INDENT(2) | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10);
        size_t n = json_dumpb(root, NULL, 0, flags);
        if (n > 0 && (text = malloc(n + 2))) {
            if (json_dumpb(root, text, n, flags) == n) {
                text[n] = '\0';
                collapse_scalar_arrays(text);
                strcat(text, "\n");
            } else {
                free(text);
                text = NULL;
            }
        }
    }
    json_decref(root);
    return text;
}
