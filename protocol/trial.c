/* trial.c - what C3D and TRC trials share: error strings, teardown, lookups
 * and the format dispatch. The decoders themselves live in c3d_read.c and
 * trc_read.c, the encoder in c3d_write.c. */
#include <strings.h>
#include <stdlib.h>
#include <string.h>

#include "protocol/trial.h"

const char *proto_strerror(int code)
{
    switch (code) {
    case PROTO_OK: return "success";
    case PROTO_ETRUNC: return "input truncated";
    case PROTO_EFORMAT: return "malformed input";
    case PROTO_ENOMEM: return "out of memory";
    case PROTO_EUNSUP: return "unsupported format variant";
    case PROTO_EINVAL: return "invalid argument";
    default: return "unknown error";
    }
}

static void free_strv(char **v, size_t n)
{
    if (!v)
        return;
    for (size_t i = 0; i < n; i++)
        free(v[i]);
    free(v);
}

void proto_trial_free(proto_trial *t)
{
    if (!t)
        return;
    free_strv(t->labels, t->npoints);
    free_strv(t->names, t->npoints);
    free_strv(t->subjects, t->npoints);
    free_strv(t->descriptions, t->npoints);
    free(t->kinds);
    free(t->xyz);
    free(t->residual);
    free_strv(t->analog_labels, t->analog_channels);
    free(t->analog);
    free(t->events);
    free_strv(t->subject_names, t->nsubjects);
    for (size_t i = 0; i < t->nparams; i++) {
        free(t->params[i].data);
        free(t->params[i].desc);
    }
    free(t->params);
    free(t);
}

static bool str_eq(const char *a, const char *b, bool icase)
{
    return icase ? strcasecmp(a, b) == 0 : strcmp(a, b) == 0;
}

static bool subject_ok(const proto_trial *t, size_t i, const char *subject)
{
    if (!subject)
        return true;
    const char *s = t->subjects ? t->subjects[i] : "";
    return strcmp(s ? s : "", subject) == 0;
}

long proto_trial_point_find(const proto_trial *t, const char *subject, const char *name)
{
    if (!t || !name)
        return -1;
    /* Three passes, most specific first, so "LASI" never matches "lasi" when
     * an exact "LASI" exists elsewhere in the list. */
    for (int pass = 0; pass < 3; pass++) {
        bool icase = pass == 2;
        for (size_t i = 0; i < t->npoints; i++) {
            if (!subject_ok(t, i, subject))
                continue;
            if (pass != 1 && t->names && t->names[i] && str_eq(t->names[i], name, icase))
                return (long)i;
            if (pass != 0 && t->labels && t->labels[i] && str_eq(t->labels[i], name, icase))
                return (long)i;
        }
    }
    return -1;
}

const proto_param *proto_trial_param(const proto_trial *t, const char *group, const char *name)
{
    if (!t || !group || !name)
        return NULL;
    for (size_t i = 0; i < t->nparams; i++) {
        const proto_param *p = &t->params[i];
        if (strcasecmp(p->group, group) == 0 && strcasecmp(p->name, name) == 0)
            return p;
    }
    return NULL;
}

int proto_param_double(const proto_param *p, size_t idx, double *out)
{
    if (!p || !out || !p->data || idx >= p->count)
        return PROTO_EINVAL;
    switch (p->type) {
    case PROTO_PARAM_BYTE: *out = ((const int8_t *)p->data)[idx]; return 0;
    case PROTO_PARAM_INT16: *out = ((const int16_t *)p->data)[idx]; return 0;
    case PROTO_PARAM_FLOAT: *out = ((const float *)p->data)[idx]; return 0;
    default: return PROTO_EINVAL;
    }
}

int proto_param_string(const proto_param *p, size_t idx, char *buf, size_t size)
{
    if (!p || !buf || size == 0 || p->type != PROTO_PARAM_CHAR)
        return PROTO_EINVAL;
    /* A char array's first dimension is the string width; the remaining
     * dimensions index the strings. A scalar char is a one-letter string. */
    size_t width = p->ndims > 0 ? (size_t)p->dims[0] : 1;
    size_t nstr = width ? p->count / width : 0;
    if (idx >= nstr || !p->data)
        return PROTO_EINVAL;
    const char *s = (const char *)p->data + idx * width;
    size_t n = width;
    while (n > 0 && (s[n - 1] == ' ' || s[n - 1] == '\0'))
        n--;
    /* NUL inside the field ends the string too (OptiTrack pads with NUL). */
    const char *nul = memchr(s, '\0', n);
    if (nul)
        n = (size_t)(nul - s);
    if (n >= size)
        n = size - 1;
    memcpy(buf, s, n);
    buf[n] = '\0';
    return 0;
}

int proto_trial_read(const uint8_t *buf, size_t len, unsigned flags, proto_trial **out,
                     proto_error *err)
{
    static const char trc_magic[] = "PathFileType";
    if (!buf || !out) {
        if (err) {
            err->offset = -1;
            err->line = 0;
            strcpy(err->msg, "no input buffer or output pointer");
        }
        return PROTO_EINVAL;
    }
    if (len >= sizeof trc_magic - 1 && memcmp(buf, trc_magic, sizeof trc_magic - 1) == 0)
        return proto_trc_read(buf, len, out, err);
    if (len >= 2 && buf[1] == 0x50)
        return proto_c3d_read(buf, len, flags, out, err);
    if (err) {
        err->offset = 0;
        err->line = 0;
        strcpy(err->msg, len < 2 ? "file too short to be C3D or TRC"
                                 : "neither C3D (byte 1 is not 0x50) nor TRC (no PathFileType)");
    }
    return len < 2 ? PROTO_ETRUNC : PROTO_EFORMAT;
}
