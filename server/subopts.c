/* subopts.c - per-subscriber query options (subopts.h). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "server/config.h"
#include "server/subopts.h"

void srv_subopts_init(srv_subopts *o)
{
    memset(o, 0, sizeof *o);
    o->format = SRV_FORMAT_JSON;
    o->units = PROTO_UNITS_M;
    o->axes = PROTO_AXES_ZUP;
    o->decimate = 1;
}

static int hexval(int c)
{
    if (c >= '0' && c <= '9')
        return c - '0';
    if (c >= 'a' && c <= 'f')
        return c - 'a' + 10;
    if (c >= 'A' && c <= 'F')
        return c - 'A' + 10;
    return -1;
}

/* Percent-decodes s[0..n) into out (NUL terminated). Returns the length,
 * -1 on a bad escape or a decoded control character, -2 when it does not
 * fit. */
static int pct_decode(const char *s, size_t n, char *out, size_t size)
{
    size_t k = 0;
    for (size_t i = 0; i < n; i++) {
        int c = (unsigned char)s[i];
        if (c == '%') {
            if (i + 2 >= n)
                return -1;
            int h = hexval((unsigned char)s[i + 1]), l = hexval((unsigned char)s[i + 2]);
            if (h < 0 || l < 0)
                return -1;
            c = h * 16 + l;
            i += 2;
        } else if (c == '+') {
            c = ' ';
        }
        if (c < 0x20 || c == 0x7f)
            return -1;
        if (k + 1 >= size)
            return -2;
        out[k++] = (char)c;
    }
    out[k] = 0;
    return (int)k;
}

static int fail(char *err, size_t errsize, const char *fmt, const char *key, const char *val)
{
    if (err && errsize)
        snprintf(err, errsize, fmt, key, val);
    return SRV_EINVAL;
}

static int cmp_str(const void *a, const void *b)
{
    return strcmp(*(const char *const *)a, *(const char *const *)b);
}

/* Splits text at ',' into names[] (in place), sorted and deduplicated. */
static int split_names(char *text, const char **names, size_t *count, const char *key, char *err,
                       size_t errsize)
{
    size_t n = 0;
    char *p = text;
    for (;;) {
        char *c = strchr(p, ',');
        if (c)
            *c = 0;
        if (!*p)
            return fail(err, errsize, "%s: empty name in the list%s", key, "");
        if (strlen(p) > 63)
            return fail(err, errsize, "%s: name '%.40s...' longer than 63 bytes", key, p);
        if (n == SRV_SUBOPTS_NAMES_MAX) {
            if (err && errsize)
                snprintf(err, errsize, "%s: more than %d names", key, SRV_SUBOPTS_NAMES_MAX);
            return SRV_EINVAL;
        }
        names[n++] = p;
        if (!c)
            break;
        p = c + 1;
    }
    qsort(names, n, sizeof *names, cmp_str);
    size_t w = 0;
    for (size_t i = 0; i < n; i++)
        if (w == 0 || strcmp(names[w - 1], names[i]) != 0)
            names[w++] = names[i];
    *count = w;
    return 0;
}

int srv_subopts_parse(const char *q, size_t len, srv_subopts *out, char *err, size_t errsize)
{
    srv_subopts o;
    srv_subopts_init(&o);
    if (err && errsize)
        err[0] = 0;
    unsigned seen = 0;
    size_t used = 0; /* bytes of o.text holding names */
    size_t pos = 0;
    while (pos < len) {
        size_t end = pos;
        while (end < len && q[end] != '&')
            end++;
        const char *kv = q + pos;
        size_t kvlen = end - pos;
        pos = end + 1;
        if (kvlen == 0)
            continue;
        const char *eq = memchr(kv, '=', kvlen);
        size_t klen = eq ? (size_t)(eq - kv) : kvlen;
        char key[32], val[SRV_SUBOPTS_TEXT_MAX];
        int kl = pct_decode(kv, klen, key, sizeof key);
        if (kl < 0) {
            char shown[40];
            snprintf(shown, sizeof shown, "%.*s", (int)(klen < 32 ? klen : 32), kv);
            return fail(err, errsize, "%s%s: unknown option", shown, "");
        }
        int vl = eq ? pct_decode(eq + 1, kvlen - klen - 1, val, sizeof val) : 0;
        if (!eq)
            val[0] = 0;
        if (vl == -1)
            return fail(err, errsize, "%s: bad percent-escape or control character%s", key, "");
        if (vl == -2)
            return fail(err, errsize, "%s: value longer than %s bytes", key, "1023");
        static const char *const keys[] = {"format",   "units", "axes",  "decimate",
                                           "subjects", "bones", "filter"};
        int k = -1;
        for (int i = 0; i < 7; i++)
            if (strcmp(key, keys[i]) == 0)
                k = i;
        if (k < 0)
            return fail(err, errsize,
                        "'%s': unknown option (format, units, axes, decimate, subjects, bones, "
                        "filter)%s",
                        key, "");
        if (seen & (1u << k))
            return fail(err, errsize, "%s: given twice%s", key, "");
        seen |= 1u << k;
        if (!val[0])
            return fail(err, errsize, "%s: empty value%s", key, "");
        switch (k) {
        case 0:
            if (strcmp(val, "json") == 0)
                o.format = SRV_FORMAT_JSON;
            else if (strcmp(val, "binary") == 0)
                o.format = SRV_FORMAT_BINARY;
            else
                return fail(err, errsize, "%s: '%s' is not json or binary", key, val);
            break;
        case 1:
            if (strcmp(val, "m") == 0)
                o.units = PROTO_UNITS_M;
            else if (strcmp(val, "mm") == 0)
                o.units = PROTO_UNITS_MM;
            else
                return fail(err, errsize, "%s: '%s' is not m or mm", key, val);
            break;
        case 2:
            if (strcmp(val, "zup") == 0)
                o.axes = PROTO_AXES_ZUP;
            else if (strcmp(val, "yup") == 0)
                o.axes = PROTO_AXES_YUP;
            else if (strcmp(val, "yup-left") == 0)
                o.axes = PROTO_AXES_YUP_LEFT;
            else
                return fail(err, errsize, "%s: '%s' is not zup, yup or yup-left", key, val);
            break;
        case 3: {
            char *e = NULL;
            long n = (val[0] >= '0' && val[0] <= '9') ? strtol(val, &e, 10) : -1;
            if (n < 1 || n > SRV_DECIMATE_MAX || !e || *e)
                return fail(err, errsize, "%s: '%s' is not an integer 1..1000", key, val);
            o.decimate = (unsigned)n;
            break;
        }
        case 4:
        case 5: {
            size_t vlen = strlen(val);
            if (used + vlen + 1 > sizeof o.text)
                return fail(err, errsize, "%s: names longer than %s bytes in all", key, "1023");
            char *dst = o.text + used;
            memcpy(dst, val, vlen + 1);
            used += vlen + 1;
            int r = k == 4 ? split_names(dst, o.subjects, &o.nsubjects, key, err, errsize)
                           : split_names(dst, o.bones, &o.nbones, key, err, errsize);
            if (r < 0)
                return r;
            break;
        }
        case 6:
            if (strcmp(val, "none") == 0)
                o.filter = SRV_FILTER_NONE;
            else if (strcmp(val, "oneeuro") == 0)
                o.filter = SRV_FILTER_ONEEURO;
            else
                return fail(err, errsize, "%s: '%s' is not none or oneeuro", key, val);
            o.filter_given = true;
            break;
        }
    }
    srv_subopts_copy(out, &o);
    return 0;
}

void srv_subopts_copy(srv_subopts *dst, const srv_subopts *src)
{
    if (dst == src)
        return;
    memcpy(dst, src, sizeof *dst);
    for (size_t i = 0; i < src->nsubjects; i++)
        dst->subjects[i] = dst->text + (src->subjects[i] - src->text);
    for (size_t i = 0; i < src->nbones; i++)
        dst->bones[i] = dst->text + (src->bones[i] - src->text);
}

int srv_subopts_key(const srv_subopts *o, char *buf, size_t size)
{
    size_t n = 0;
    int r = snprintf(buf, size, "format=%s&units=%s&axes=%s&subjects=",
                     o->format == SRV_FORMAT_BINARY ? "binary" : "json",
                     o->units == PROTO_UNITS_MM ? "mm" : "m", proto_axes_name(o->axes));
    if (r < 0 || (size_t)r >= size)
        return -1;
    n = (size_t)r;
    for (int list = 0; list < 2; list++) {
        size_t cnt = list ? o->nbones : o->nsubjects;
        const char *const *names = list ? o->bones : o->subjects;
        if (list) {
            r = snprintf(buf + n, size - n, "&bones=");
            if (r < 0 || (size_t)r >= size - n)
                return -1;
            n += (size_t)r;
        }
        for (size_t i = 0; i < cnt; i++) {
            r = snprintf(buf + n, size - n, "%s%s", i ? "," : "", names[i]);
            if (r < 0 || (size_t)r >= size - n)
                return -1;
            n += (size_t)r;
        }
    }
    if (o->filter == SRV_FILTER_ONEEURO) {
        r = snprintf(buf + n, size - n, "&filter=oneeuro");
        if (r < 0 || (size_t)r >= size - n)
            return -1;
        n += (size_t)r;
    }
    return (int)n;
}
