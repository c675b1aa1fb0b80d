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

#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define SUBJECT_QUAT_TOL 1e-3     /* allowed | |q| - 1 | before normalising */
#define SUBJECT_POS_MAX 1e5       /* mm; any coordinate beyond is an error */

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
static void err_set(solver_error *err, int line, int column, const char *path,
                    const char *fmt, ...)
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
    b->joint_weight = 10.0;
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
    if (fabs(n - 1.0) > SUBJECT_QUAT_TOL)
        return false;
    vm_quat_canon(q);
    return true;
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
    if (strcmp(s->mode, "local") != 0) {
        err_set(err, 0, 0, "$.mode", "unsupported mode '%.15s' (allowed: \"local\")", s->mode);
        return SOLVER_ESCHEMA;
    }
    for (size_t i = 0; i < s->nbones; i++) {
        solver_bone *b = &s->bones[i];
        snprintf(path, sizeof path, "$.bones[%zu]", i);
        if (!b->name[0] || memchr(b->name, 0, sizeof b->name) == NULL) {
            err_set(err, 0, 0, path, "bone name empty or too long");
            return SOLVER_ESCHEMA;
        }
        for (size_t j = 0; j < i; j++)
            if (strcmp(s->bones[j].name, b->name) == 0) {
                err_set(err, 0, 0, path, "duplicate bone name '%s'", b->name);
                return SOLVER_ESCHEMA;
            }
        if (b->parent >= (int)i || b->parent < -1) {
            err_set(err, 0, 0, path, "bone '%s': parent index %d does not come before it",
                    b->name, b->parent);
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
        if (!m->name[0] || memchr(m->name, 0, sizeof m->name) == NULL) {
            err_set(err, 0, 0, path, "marker name empty or too long");
            return SOLVER_ESCHEMA;
        }
        for (size_t j = 0; j < i; j++)
            if (strcmp(s->markers[j].name, m->name) == 0) {
                err_set(err, 0, 0, path, "duplicate marker name '%s'", m->name);
                return SOLVER_ESCHEMA;
            }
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
        if (!a->marker[0] || memchr(a->marker, 0, sizeof a->marker) == NULL ||
            a->bone < 0 || a->bone >= (int)s->nbones) {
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

/* Placeholders until the JSON reader and writer land (next commit). */
int solver_subject_parse(const char *buf, size_t len, const char *source,
                         solver_subject **out, solver_error *err)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->source, sizeof err->source, "%s", source ? source : "");
    }
    err_set(err, 0, 0, "$", "subject parsing not implemented yet");
    return SOLVER_EINVAL;
}

char *solver_subject_dump(const solver_subject *s)
{
    return NULL;
}
