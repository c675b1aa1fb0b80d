/* markers_json.c - markers.json and seeds.json (see markers_json.h).
 *
 * Jansson builds the tree and reports syntax errors with line:column. It
 * keeps no positions for values, so a schema error is located afterwards:
 * the path of the offending value (kept as a stack of keys and indices
 * while walking the tree) is followed through the original text by a small
 * scanner that skips values without building them. */
#include "clients/markers_json.h"

#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cmd.h"

#define MAX_DEPTH 8

typedef struct step {
    const char *key; /* object member, or NULL for an array index */
    size_t index;
} step;

typedef struct pctx {
    const char *buf;
    size_t len;
    solver_error *err;
    step path[MAX_DEPTH];
    int depth;
    double scale; /* to mm */
} pctx;

/* ---- locating a path in the text ---- */

static size_t skip_ws(const char *b, size_t n, size_t i)
{
    while (i < n && (b[i] == ' ' || b[i] == '\t' || b[i] == '\n' || b[i] == '\r'))
        i++;
    return i;
}

/* Index just past the string starting at b[i] == '"', or n. */
static size_t skip_string(const char *b, size_t n, size_t i)
{
    for (i++; i < n; i++) {
        if (b[i] == '\\')
            i++;
        else if (b[i] == '"')
            return i + 1;
    }
    return n;
}

/* Index just past the value starting at b[i], or n. */
static size_t skip_value(const char *b, size_t n, size_t i)
{
    if (i >= n)
        return n;
    if (b[i] == '"')
        return skip_string(b, n, i);
    if (b[i] != '{' && b[i] != '[') {
        while (i < n && !strchr(",]} \t\r\n", b[i]))
            i++;
        return i;
    }
    size_t depth = 0;
    for (; i < n; i++) {
        if (b[i] == '"') {
            i = skip_string(b, n, i) - 1;
        } else if (b[i] == '{' || b[i] == '[') {
            depth++;
        } else if (b[i] == '}' || b[i] == ']') {
            if (--depth == 0)
                return i + 1;
        }
    }
    return n;
}

/* From the container at b[i], the start of its member s; returns n when absent. */
static size_t descend(const char *b, size_t n, size_t i, const step *s)
{
    char open = s->key ? '{' : '[';
    if (i >= n || b[i] != open)
        return n;
    size_t klen = s->key ? strlen(s->key) : 0;
    for (size_t idx = 0;; idx++) {
        i = skip_ws(b, n, i + 1);
        if (i >= n || b[i] == '}' || b[i] == ']')
            return n;
        bool match;
        if (s->key) {
            size_t k0 = i;
            i = skip_string(b, n, i);
            match = i - k0 == klen + 2 && !memcmp(b + k0 + 1, s->key, klen);
            i = skip_ws(b, n, i);
            if (i >= n || b[i] != ':')
                return n;
            i = skip_ws(b, n, i + 1);
        } else {
            match = idx == s->index;
        }
        if (match)
            return i;
        i = skip_ws(b, n, skip_value(b, n, i));
        if (i >= n || b[i] != ',')
            return n;
    }
}

static void locate(const pctx *c, int *line, int *col)
{
    size_t i = skip_ws(c->buf, c->len, 0), at = i;
    for (int d = 0; d < c->depth && i < c->len; d++) {
        i = descend(c->buf, c->len, i, &c->path[d]);
        if (i < c->len)
            at = i;
    }
    int l = 1, cc = 1;
    for (size_t k = 0; k < at && k < c->len; k++) {
        if (c->buf[k] == '\n') {
            l++;
            cc = 1;
        } else {
            cc++;
        }
    }
    *line = l;
    *col = cc;
}

static void path_text(const pctx *c, char *out, size_t size)
{
    size_t o = (size_t)snprintf(out, size, "$");
    for (int d = 0; d < c->depth && o < size; d++) {
        if (c->path[d].key)
            o += (size_t)snprintf(out + o, size - o, ".%s", c->path[d].key);
        else
            o += (size_t)snprintf(out + o, size - o, "[%zu]", c->path[d].index);
    }
}

/* Records a schema error at the current path (the first one wins). */
static int fail_at(pctx *c, const char *fmt, ...)
{
    solver_error *e = c->err;
    if (e->msg[0])
        return SOLVER_ESCHEMA;
    locate(c, &e->line, &e->column);
    path_text(c, e->path, sizeof e->path);
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(e->msg, sizeof e->msg, fmt, ap);
    va_end(ap);
    return SOLVER_ESCHEMA;
}

static void push_key(pctx *c, const char *key)
{
    if (c->depth < MAX_DEPTH)
        c->path[c->depth] = (step){key, 0};
    c->depth++;
}

static void push_index(pctx *c, size_t i)
{
    if (c->depth < MAX_DEPTH)
        c->path[c->depth] = (step){NULL, i};
    c->depth++;
}

static void pop(pctx *c) { c->depth--; }

/* ---- values ---- */

/* obj[key] as a 3-vector scaled by scale; *present says whether it was there. */
static int get_vec3(pctx *c, json_t *obj, const char *key, double scale, double out[3],
                    bool *present)
{
    json_t *a = json_object_get(obj, key);
    *present = a != NULL;
    if (!a)
        return 0;
    push_key(c, key);
    int rc = 0;
    if (!json_is_array(a) || json_array_size(a) != 3) {
        rc = fail_at(c, "expected an array of 3 numbers");
        goto done;
    }
    for (size_t i = 0; i < 3; i++) {
        json_t *v = json_array_get(a, i);
        double d = json_is_number(v) ? json_number_value(v) : NAN;
        if (!isfinite(d)) {
            push_index(c, i);
            rc = fail_at(c, "expected a finite number");
            pop(c);
            goto done;
        }
        out[i] = d * scale;
    }
done:
    pop(c);
    return rc;
}

/* Optional positive number (NAN when absent). */
static int get_opt_pos(pctx *c, json_t *obj, const char *key, double *out)
{
    json_t *v = json_object_get(obj, key);
    *out = NAN;
    if (!v)
        return 0;
    push_key(c, key);
    int rc = 0;
    if (!json_is_number(v) || !(json_number_value(v) >= 0) || !isfinite(json_number_value(v)))
        rc = fail_at(c, "expected a number >= 0");
    else
        *out = json_number_value(v);
    pop(c);
    return rc;
}

static int get_name(pctx *c, json_t *obj, char name[SOLVER_NAME_MAX])
{
    json_t *v = json_object_get(obj, "name");
    if (!v)
        return fail_at(c, "missing \"name\"");
    push_key(c, "name");
    int rc = 0;
    const char *s = json_string_value(v);
    if (!s)
        rc = fail_at(c, "expected a string");
    else if (!s[0])
        rc = fail_at(c, "empty name");
    else if (strlen(s) >= SOLVER_NAME_MAX)
        rc = fail_at(c, "name longer than %d bytes", SOLVER_NAME_MAX - 1);
    else
        snprintf(name, SOLVER_NAME_MAX, "%s", s);
    pop(c);
    return rc;
}

/* Checks the root and "units", returns the list under key (or fails). */
static int get_root(pctx *c, json_t *root, const char *key, json_t **list)
{
    if (!json_is_object(root))
        return fail_at(c, "expected an object with \"%s\"", key);
    c->scale = 1;
    json_t *u = json_object_get(root, "units");
    if (u) {
        push_key(c, "units");
        const char *s = json_string_value(u);
        int rc = 0;
        if (s && !strcmp(s, "m"))
            c->scale = 1000;
        else if (!s || strcmp(s, "mm"))
            rc = fail_at(c, "expected \"mm\" or \"m\"");
        pop(c);
        if (rc)
            return rc;
    }
    *list = json_object_get(root, key);
    if (!*list)
        return fail_at(c, "missing \"%s\"", key);
    if (!json_is_array(*list)) {
        push_key(c, key);
        int rc = fail_at(c, "expected an array");
        pop(c);
        return rc;
    }
    return 0;
}

/* name of entry i duplicates an earlier one? */
static bool dup_name(const char *names, size_t stride, size_t i)
{
    for (size_t k = 0; k < i; k++)
        if (!strcmp(names + k * stride, names + i * stride))
            return true;
    return false;
}

static int parse_marker(pctx *c, json_t *e, cli_marker *m)
{
    if (!json_is_object(e))
        return fail_at(c, "expected an object");
    bool present;
    int rc;
    if ((rc = get_name(c, e, m->name)) != 0 || (rc = get_vec3(c, e, "p", c->scale, m->p, &present)))
        return rc;
    if (!present)
        return fail_at(c, "missing \"p\"");
    if ((rc = get_opt_pos(c, e, "diameter_mm", &m->diameter_mm)) != 0)
        return rc;
    return get_opt_pos(c, e, "fit_rms_mm", &m->fit_rms_mm);
}

static int parse_seed(pctx *c, json_t *e, cli_seed *s)
{
    if (!json_is_object(e))
        return fail_at(c, "expected an object");
    bool has_p, has_v;
    int rc;
    if ((rc = get_name(c, e, s->name)) != 0 || (rc = get_vec3(c, e, "p", c->scale, s->p, &has_p)) ||
        (rc = get_vec3(c, e, "voxel", 1.0, s->voxel, &has_v)))
        return rc;
    if (has_p == has_v)
        return fail_at(c, "give exactly one of \"p\" (world) and \"voxel\"");
    s->has_voxel = has_v;
    snprintf(s->method, sizeof s->method, "auto");
    json_t *m = json_object_get(e, "method");
    if (m) {
        push_key(c, "method");
        const char *t = json_string_value(m);
        if (!t || (strcmp(t, "auto") && strcmp(t, "shell") && strcmp(t, "threshold")))
            rc = fail_at(c, "expected \"auto\", \"shell\" or \"threshold\"");
        else
            snprintf(s->method, sizeof s->method, "%s", t);
        pop(c);
    }
    return rc;
}

typedef int (*entry_fn)(pctx *c, json_t *e, void *dst);

static int entry_marker(pctx *c, json_t *e, void *dst) { return parse_marker(c, e, dst); }
static int entry_seed(pctx *c, json_t *e, void *dst) { return parse_seed(c, e, dst); }

/* The shared walk: root, units, the list, one entry at a time, names unique
 * when unique is set. Each entry starts with its name[SOLVER_NAME_MAX]. */
static int parse_list(const char *buf, size_t len, const char *source, const char *key, size_t size,
                      entry_fn fn, bool unique, void **out, size_t *n, solver_error *err)
{
    solver_error dummy;
    if (!err)
        err = &dummy;
    memset(err, 0, sizeof *err);
    snprintf(err->source, sizeof err->source, "%s", source ? source : "");
    if (!buf || !out || !n) {
        snprintf(err->msg, sizeof err->msg, "no input");
        return SOLVER_EINVAL;
    }
    json_error_t je;
    json_t *root = json_loadb(buf, len, JSON_REJECT_DUPLICATES, &je);
    if (!root) {
        err->line = je.line > 0 ? je.line : 0;
        err->column = je.column > 0 ? je.column : 0;
        snprintf(err->path, sizeof err->path, "$");
        snprintf(err->msg, sizeof err->msg, "%s", je.text[0] ? je.text : "invalid JSON");
        return SOLVER_EPARSE;
    }
    pctx c = {.buf = buf, .len = len, .err = err};
    json_t *list = NULL;
    char *arr = NULL;
    int rc = get_root(&c, root, key, &list);
    if (rc)
        goto fail;
    size_t count = json_array_size(list);
    if (count) {
        arr = calloc(count, size);
        if (!arr) {
            rc = SOLVER_ENOMEM;
            snprintf(err->msg, sizeof err->msg, "out of memory");
            goto fail;
        }
    }
    push_key(&c, key);
    for (size_t i = 0; i < count; i++) {
        push_index(&c, i);
        rc = fn(&c, json_array_get(list, i), arr + i * size);
        if (!rc && unique && dup_name(arr, size, i)) {
            push_key(&c, "name");
            rc = fail_at(&c, "duplicate name \"%s\"", arr + i * size);
            pop(&c);
        }
        pop(&c);
        if (rc)
            goto fail;
    }
    json_decref(root);
    *out = arr;
    *n = count;
    return 0;
fail:
    free(arr);
    json_decref(root);
    return rc;
}

int cli_markers_parse(const char *buf, size_t len, const char *source, cli_marker **out, size_t *n,
                      solver_error *err)
{
    void *p;
    size_t cnt;
    int rc = parse_list(buf, len, source, "markers", sizeof(cli_marker), entry_marker, true, &p,
                        &cnt, err);
    if (rc == 0) {
        *out = p;
        *n = cnt;
    }
    return rc;
}

int cli_seeds_parse(const char *buf, size_t len, const char *source, cli_seed **out, size_t *n,
                    solver_error *err)
{
    void *p;
    size_t cnt;
    /* A repeated name is another seed of the same bone (solver/segment.h). */
    int rc =
        parse_list(buf, len, source, "seeds", sizeof(cli_seed), entry_seed, false, &p, &cnt, err);
    if (rc == 0) {
        *out = p;
        *n = cnt;
    }
    return rc;
}

/* ---- files ---- */

static void print_err(const char *path, const solver_error *e, int rc)
{
    fprintf(stderr, "bonecap: %s:%d:%d: %s%s%s\n", path, e->line, e->column, e->path,
            e->path[0] ? ": " : "", e->msg[0] ? e->msg : solver_strerror(rc));
}

int cli_markers_read(const char *path, cli_marker **out, size_t *n)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    solver_error e;
    int rc = cli_markers_parse((const char *)buf, len, path, out, n, &e);
    free(buf);
    if (rc != 0)
        print_err(path, &e, rc);
    return rc == 0 ? 0 : -1;
}

int cli_seeds_read(const char *path, cli_seed **out, size_t *n)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    solver_error e;
    int rc = cli_seeds_parse((const char *)buf, len, path, out, n, &e);
    free(buf);
    if (rc != 0)
        print_err(path, &e, rc);
    return rc == 0 ? 0 : -1;
}

static json_t *vec3(const double p[3]) { return json_pack("[f,f,f]", p[0], p[1], p[2]); }

/* Adds the entry to the list; takes e (NULL means out of memory). */
static int add_entry(json_t *list, json_t *e) { return e ? json_array_append_new(list, e) : -1; }

static char *dump_root(json_t *root)
{
    if (!root)
        return NULL;
    char *txt = json_dumps(root, JSON_INDENT(2) | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10));
    json_decref(root);
    if (!txt)
        return NULL;
    size_t n = strlen(txt);
    char *t = realloc(txt, n + 2);
    if (!t) {
        free(txt);
        return NULL;
    }
    t[n] = '\n';
    t[n + 1] = 0;
    return t;
}

char *cli_markers_dump(const cli_marker *m, size_t n)
{
    json_t *list = json_array();
    json_t *root = json_pack("{s:s,s:o}", "units", "mm", "markers", list);
    if (!root)
        return NULL;
    for (size_t i = 0; i < n; i++) {
        if (!m[i].name[0])
            goto fail;
        json_t *e = json_pack("{s:s,s:o}", "name", m[i].name, "p", vec3(m[i].p));
        if (e && isfinite(m[i].diameter_mm))
            json_object_set_new(e, "diameter_mm", json_real(m[i].diameter_mm));
        if (e && isfinite(m[i].fit_rms_mm))
            json_object_set_new(e, "fit_rms_mm", json_real(m[i].fit_rms_mm));
        if (add_entry(list, e) != 0)
            goto fail;
    }
    return dump_root(root);
fail:
    json_decref(root);
    return NULL;
}

char *cli_seeds_dump(const cli_seed *s, size_t n)
{
    json_t *list = json_array();
    json_t *root = json_pack("{s:s,s:o}", "units", "mm", "seeds", list);
    if (!root)
        return NULL;
    for (size_t i = 0; i < n; i++) {
        if (!s[i].name[0])
            goto fail;
        json_t *e = json_pack("{s:s,s:o}", "name", s[i].name, s[i].has_voxel ? "voxel" : "p",
                              vec3(s[i].has_voxel ? s[i].voxel : s[i].p));
        if (e && s[i].method[0] && strcmp(s[i].method, "auto"))
            json_object_set_new(e, "method", json_string(s[i].method));
        if (add_entry(list, e) != 0)
            goto fail;
    }
    return dump_root(root);
fail:
    json_decref(root);
    return NULL;
}

int cli_write_text_atomic(const char *path, const char *txt)
{
    size_t n = strlen(path) + 8;
    char *tmp = malloc(n);
    if (!tmp) {
        fprintf(stderr, "bonecap: %s: out of memory\n", path);
        return -1;
    }
    snprintf(tmp, n, "%s.tmp", path);
    int rc = -1;
    FILE *f = fopen(tmp, "w");
    if (!f) {
        fprintf(stderr, "bonecap: %s: %s\n", tmp, strerror(errno));
        goto done;
    }
    size_t len = strlen(txt);
    bool ok = fwrite(txt, 1, len, f) == len;
    ok = fclose(f) == 0 && ok;
    if (!ok)
        fprintf(stderr, "bonecap: %s: write error\n", tmp);
    else if (rename(tmp, path) != 0)
        fprintf(stderr, "bonecap: %s: %s\n", path, strerror(errno));
    else
        rc = 0;
    if (rc != 0)
        remove(tmp);
done:
    free(tmp);
    return rc;
}

int cli_markers_write(const char *path, const cli_marker *m, size_t n)
{
    char *txt = cli_markers_dump(m, n);
    if (!txt) {
        fprintf(stderr, "bonecap: %s: out of memory or an unnamed marker\n", path);
        return -1;
    }
    int rc = cli_write_text_atomic(path, txt);
    free(txt);
    return rc;
}

int cli_seeds_write(const char *path, const cli_seed *s, size_t n)
{
    char *txt = cli_seeds_dump(s, n);
    if (!txt) {
        fprintf(stderr, "bonecap: %s: out of memory or an unnamed seed\n", path);
        return -1;
    }
    int rc = cli_write_text_atomic(path, txt);
    free(txt);
    return rc;
}
