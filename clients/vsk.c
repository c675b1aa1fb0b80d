/* vsk.c - reads the subject parameters of a Vicon .vsk file with expat. */
#include "clients/vsk.h"

#include <expat.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

typedef struct vsk_ctx {
    XML_Parser parser;
    vsk_file *v;
    size_t cap;
    bool nomem;
} vsk_ctx;

static bool ends_with(const char *s, const char *suffix)
{
    size_t n = strlen(s), m = strlen(suffix);
    return n >= m && !strcmp(s + n - m, suffix);
}

static void start_cb(void *arg, const XML_Char *el, const XML_Char **attr)
{
    vsk_ctx *c = arg;
    if (c->nomem)
        return;
    if (!strcmp(el, "KinematicModel")) {
        for (size_t i = 0; attr[i]; i += 2)
            if (!strcmp(attr[i], "MODEL"))
                snprintf(c->v->model, sizeof c->v->model, "%s", attr[i + 1]);
        return;
    }
    if (!ends_with(el, "Parameter"))
        return;
    const char *name = NULL, *value = NULL;
    for (size_t i = 0; attr[i]; i += 2) {
        if (!strcmp(attr[i], "NAME"))
            name = attr[i + 1];
        else if (!strcmp(attr[i], "VALUE"))
            value = attr[i + 1];
    }
    if (!name || !name[0])
        return;
    if (c->v->nparams == c->cap) {
        size_t cap = c->cap ? 2 * c->cap : 64;
        vsk_param *p = realloc(c->v->params, cap * sizeof *p);
        if (!p) {
            c->nomem = true;
            XML_StopParser(c->parser, XML_FALSE);
            return;
        }
        c->v->params = p;
        c->cap = cap;
    }
    vsk_param *p = &c->v->params[c->v->nparams++];
    memset(p, 0, sizeof *p);
    snprintf(p->name, sizeof p->name, "%s", name);
    p->value = NAN;
    if (value && value[0]) {
        char *end;
        double d = strtod(value, &end);
        if (end != value && *end == 0 && isfinite(d)) {
            p->value = d;
            p->has_value = true;
        }
    }
}

int vsk_parse(const char *buf, size_t len, vsk_file **out, char *err, size_t size)
{
    vsk_ctx c;
    memset(&c, 0, sizeof c);
    c.v = calloc(1, sizeof *c.v);
    c.parser = XML_ParserCreate(NULL);
    if (!c.v || !c.parser) {
        if (err)
            snprintf(err, size, "out of memory");
        goto fail;
    }
    XML_SetUserData(c.parser, &c);
    XML_SetStartElementHandler(c.parser, start_cb);
    /* Feed in chunks: XML_Parse takes an int length. */
    size_t off = 0;
    do {
        size_t n = len - off > (1u << 30) ? (1u << 30) : len - off;
        bool last = off + n == len;
        if (XML_Parse(c.parser, buf + off, (int)n, last) == XML_STATUS_ERROR) {
            if (err) {
                if (c.nomem)
                    snprintf(err, size, "out of memory");
                else
                    snprintf(err, size, "line %lu: %s",
                             (unsigned long)XML_GetCurrentLineNumber(c.parser),
                             XML_ErrorString(XML_GetErrorCode(c.parser)));
            }
            goto fail;
        }
        off += n;
    } while (off < len);
    XML_ParserFree(c.parser);
    *out = c.v;
    return 0;
fail:
    if (c.parser)
        XML_ParserFree(c.parser);
    vsk_free(c.v);
    return -1;
}

void vsk_free(vsk_file *v)
{
    if (!v)
        return;
    free(v->params);
    free(v);
}

const vsk_param *vsk_find(const vsk_file *v, const char *name)
{
    const vsk_param *found = NULL;
    for (size_t i = 0; v && i < v->nparams; i++)
        if (!strcasecmp(v->params[i].name, name))
            found = &v->params[i];
    return found;
}
