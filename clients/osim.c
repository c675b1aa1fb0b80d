/* osim.c - the generic skeleton of an OpenSim 4 model (see osim.h).
 *
 * DESIGN: expat streams the file; a stack of open element names tells where
 * each text run belongs (a <scale_factors> counts only directly inside a
 * <Mesh>, never in a FrameGeometry; a <translation> only directly inside a
 * joint's PhysicalOffsetFrame). Joints are gathered raw (frame names, frame
 * records, coordinates, transform axes) and resolved once the whole file is
 * read, because a coordinate's default may live in another joint and the
 * frames refer to bodies by path. */
#include "clients/osim.h"

#include <expat.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "solver/vecmath.h"

#define STACK_MAX 64
#define EL_MAX 48
#define FRAMES_MAX 8
#define COORDS_MAX 8

typedef struct raw_frame {
    char name[OSIM_NAME_MAX];
    char parent[OSIM_NAME_MAX + 16]; /* "/bodyset/femur_r" */
    double t[3], o[3];
} raw_frame;

typedef struct raw_coord {
    char name[OSIM_NAME_MAX];
    double def;
} raw_coord;

typedef struct raw_joint {
    char pframe[OSIM_NAME_MAX], cframe[OSIM_NAME_MAX];
    size_t nframes, ncoords;
    raw_frame frames[FRAMES_MAX];
    raw_coord coords[COORDS_MAX];
    osim_axis axes[6]; /* rotation1..3, translation1..3 */
    bool has_st;
} raw_joint;

typedef struct pctx {
    XML_Parser parser;
    osim_model *m;
    raw_joint *raw; /* parallel to m->joints */
    size_t cap_bodies, cap_joints, cap_meshes;
    char stack[STACK_MAX][EL_MAX];
    int depth; /* open elements */
    char *text;
    size_t ntext, cap_text;
    int body_depth, mesh_depth, joint_depth, frame_depth, coord_depth, axis_depth;
    int axis; /* index into axes, -1 outside */
    bool saw_bodyset, saw_length_units;
    char err[200];
} pctx;

static void fail(pctx *c, const char *fmt, ...)
{
    if (!c->err[0]) {
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(c->err, sizeof c->err, fmt, ap);
        va_end(ap);
    }
    XML_StopParser(c->parser, XML_FALSE);
}

static const char *attr_get(const XML_Char **attr, const char *key)
{
    for (size_t i = 0; attr[i]; i += 2)
        if (!strcmp(attr[i], key))
            return attr[i + 1];
    return NULL;
}

/* Grows an array of n used elements to hold one more; returns 0 or -1. */
static int grow(void **arr, size_t *cap, size_t n, size_t size)
{
    if (n < *cap)
        return 0;
    size_t nc = *cap ? 2 * *cap : 16;
    void *p = realloc(*arr, nc * size);
    if (!p)
        return -1;
    *arr = p;
    *cap = nc;
    return 0;
}

static const char *up(const pctx *c, int k) /* k-th ancestor of the element at depth-1 */
{
    int i = c->depth - 1 - k;
    return i >= 0 ? c->stack[i] : "";
}

/* Parses up to max numbers from s; returns how many. */
static size_t parse_nums(const char *s, double *out, size_t max)
{
    size_t n = 0;
    char *end;
    while (n < max) {
        double v = strtod(s, &end);
        if (end == s)
            break;
        out[n++] = v;
        s = end;
    }
    while (*s == ' ' || *s == '\t' || *s == '\n' || *s == '\r')
        s++;
    return *s ? (size_t)-1 : n; /* trailing garbage or too many values */
}

static void trimmed(const pctx *c, char *out, size_t size)
{
    const char *s = c->text ? c->text : "";
    while (*s == ' ' || *s == '\t' || *s == '\n' || *s == '\r')
        s++;
    size_t n = strlen(s);
    while (n && strchr(" \t\r\n", s[n - 1]))
        n--;
    snprintf(out, size, "%.*s", (int)n, s);
}

static void nums3(pctx *c, const char *what, double out[3])
{
    double v[3];
    if (parse_nums(c->text ? c->text : "", v, 3) != 3) {
        fail(c, "line %lu: <%s> needs 3 numbers",
             (unsigned long)XML_GetCurrentLineNumber(c->parser), what);
        return;
    }
    vm_copy(out, v);
}

static raw_joint *cur_raw(pctx *c) { return &c->raw[c->m->njoints - 1]; }

static void start_body(pctx *c, const XML_Char **attr)
{
    osim_model *m = c->m;
    if (grow((void **)&m->bodies, &c->cap_bodies, m->nbodies, sizeof *m->bodies) != 0) {
        fail(c, "out of memory");
        return;
    }
    osim_body *b = &m->bodies[m->nbodies++];
    memset(b, 0, sizeof *b);
    const char *name = attr_get(attr, "name");
    snprintf(b->name, sizeof b->name, "%s", name ? name : "");
    c->cap_meshes = 0;
    c->body_depth = c->depth;
}

static void start_mesh(pctx *c)
{
    osim_body *b = &c->m->bodies[c->m->nbodies - 1];
    if (grow((void **)&b->meshes, &c->cap_meshes, b->nmeshes, sizeof *b->meshes) != 0) {
        fail(c, "out of memory");
        return;
    }
    osim_mesh *me = &b->meshes[b->nmeshes++];
    memset(me, 0, sizeof *me);
    vm_set(me->scale, 1, 1, 1);
    c->mesh_depth = c->depth;
}

static void start_joint(pctx *c, const XML_Char *el, const XML_Char **attr)
{
    osim_model *m = c->m;
    size_t cap = c->cap_joints;
    if (grow((void **)&m->joints, &c->cap_joints, m->njoints, sizeof *m->joints) != 0) {
        fail(c, "out of memory");
        return;
    }
    if (cap != c->cap_joints) {
        raw_joint *r = realloc(c->raw, c->cap_joints * sizeof *r);
        if (!r) {
            c->cap_joints = cap; /* keep the two arrays' capacity in step */
            fail(c, "out of memory");
            return;
        }
        c->raw = r;
    }
    osim_joint *j = &m->joints[m->njoints];
    memset(j, 0, sizeof *j);
    memset(&c->raw[m->njoints], 0, sizeof c->raw[0]);
    m->njoints++;
    const char *name = attr_get(attr, "name");
    snprintf(j->name, sizeof j->name, "%s", name ? name : "");
    snprintf(j->type, sizeof j->type, "%s", el);
    c->joint_depth = c->depth;
}

static int axis_index(const char *name)
{
    static const char *const names[6] = {"rotation1",    "rotation2",    "rotation3",
                                         "translation1", "translation2", "translation3"};
    for (int i = 0; name && i < 6; i++)
        if (!strcmp(name, names[i]))
            return i;
    return -1;
}

static void start_in_joint(pctx *c, const XML_Char *el, const XML_Char **attr)
{
    raw_joint *r = cur_raw(c);
    const char *parent = up(c, 0);
    if (!strcmp(el, "PhysicalOffsetFrame") && !strcmp(parent, "frames") &&
        c->depth == c->joint_depth + 2) {
        if (r->nframes == FRAMES_MAX) {
            fail(c, "joint %s: more than %d frames", c->m->joints[c->m->njoints - 1].name,
                 FRAMES_MAX);
            return;
        }
        raw_frame *f = &r->frames[r->nframes++];
        memset(f, 0, sizeof *f);
        const char *name = attr_get(attr, "name");
        snprintf(f->name, sizeof f->name, "%s", name ? name : "");
        c->frame_depth = c->depth;
    } else if (!strcmp(el, "Coordinate") && !strcmp(parent, "coordinates") &&
               c->depth == c->joint_depth + 2) {
        if (r->ncoords == COORDS_MAX) {
            fail(c, "joint %s: more than %d coordinates", c->m->joints[c->m->njoints - 1].name,
                 COORDS_MAX);
            return;
        }
        raw_coord *k = &r->coords[r->ncoords++];
        memset(k, 0, sizeof *k);
        const char *name = attr_get(attr, "name");
        snprintf(k->name, sizeof k->name, "%s", name ? name : "");
        c->coord_depth = c->depth;
    } else if (!strcmp(el, "SpatialTransform")) {
        r->has_st = true;
    } else if (!strcmp(el, "TransformAxis") && !strcmp(parent, "SpatialTransform")) {
        c->axis = axis_index(attr_get(attr, "name"));
        c->axis_depth = c->depth;
    } else if (c->axis >= 0 && c->depth == c->axis_depth + 1 && strcmp(el, "coordinates") &&
               strcmp(el, "axis")) {
        osim_func *f = &r->axes[c->axis].fn;
        f->kind = !strcmp(el, "Constant")                  ? OSIM_FN_CONSTANT
                  : !strcmp(el, "LinearFunction")          ? OSIM_FN_LINEAR
                  : !strcmp(el, "SimmSpline")              ? OSIM_FN_SPLINE
                  : !strcmp(el, "NaturalCubicSpline")      ? OSIM_FN_SPLINE
                  : !strcmp(el, "PiecewiseLinearFunction") ? OSIM_FN_PIECEWISE
                                                           : OSIM_FN_OTHER;
    }
}

static void start_cb(void *arg, const XML_Char *el, const XML_Char **attr)
{
    pctx *c = arg;
    if (c->err[0])
        return;
    if (c->depth == STACK_MAX) {
        fail(c, "line %lu: elements nested deeper than %d",
             (unsigned long)XML_GetCurrentLineNumber(c->parser), STACK_MAX);
        return;
    }
    const char *parent = up(c, 0), *grand = up(c, 1);
    if (!strcmp(el, "BodySet"))
        c->saw_bodyset = true;
    if (!strcmp(el, "Body") && !strcmp(parent, "objects") && !strcmp(grand, "BodySet"))
        start_body(c, attr);
    else if (c->body_depth >= 0 && !strcmp(el, "Mesh"))
        start_mesh(c);
    else if (!strcmp(parent, "objects") && !strcmp(grand, "JointSet"))
        start_joint(c, el, attr);
    else if (c->joint_depth >= 0)
        start_in_joint(c, el, attr);
    snprintf(c->stack[c->depth], EL_MAX, "%s", el);
    c->depth++;
    c->ntext = 0;
    if (c->text)
        c->text[0] = 0;
}

static void text_cb(void *arg, const XML_Char *s, int len)
{
    pctx *c = arg;
    if (c->err[0] || len <= 0)
        return;
    if (c->ntext + (size_t)len + 1 > c->cap_text) {
        size_t nc = (c->ntext + (size_t)len + 1) * 2;
        char *t = realloc(c->text, nc);
        if (!t) {
            fail(c, "out of memory");
            return;
        }
        c->text = t;
        c->cap_text = nc;
    }
    memcpy(c->text + c->ntext, s, (size_t)len);
    c->ntext += (size_t)len;
    c->text[c->ntext] = 0;
}

static void end_func_value(pctx *c, osim_func *f, const char *el, const char *parent)
{
    const char *t = c->text ? c->text : "";
    unsigned long line = (unsigned long)XML_GetCurrentLineNumber(c->parser);
    if (!strcmp(el, "value") && !strcmp(parent, "Constant")) {
        if (parse_nums(t, &f->value, 1) != 1)
            fail(c, "line %lu: <value> needs a number", line);
    } else if (!strcmp(el, "coefficients") && !strcmp(parent, "LinearFunction")) {
        if (parse_nums(t, f->coefs, 2) != 2)
            fail(c, "line %lu: <coefficients> needs 2 numbers", line);
    } else if ((!strcmp(el, "x") || !strcmp(el, "y")) &&
               (f->kind == OSIM_FN_SPLINE || f->kind == OSIM_FN_PIECEWISE)) {
        double *dst = el[0] == 'x' ? f->x : f->y;
        size_t n = parse_nums(t, dst, OSIM_SPLINE_MAX);
        if (n == (size_t)-1 || n == 0)
            fail(c, "line %lu: <%s> needs 1 to %d numbers", line, el, OSIM_SPLINE_MAX);
        else if (el[0] == 'x')
            f->npts = n;
        else if (n != f->npts)
            fail(c, "line %lu: <y> has %zu values for %zu <x>", line, n, f->npts);
    }
}

static void end_in_joint(pctx *c, const XML_Char *el)
{
    raw_joint *r = cur_raw(c);
    int d = c->depth - 1; /* depth of the element being closed */
    const char *parent = up(c, 1);
    if (d == c->joint_depth + 1 && !strcmp(el, "socket_parent_frame"))
        trimmed(c, r->pframe, sizeof r->pframe);
    else if (d == c->joint_depth + 1 && !strcmp(el, "socket_child_frame"))
        trimmed(c, r->cframe, sizeof r->cframe);
    else if (c->frame_depth >= 0 && d == c->frame_depth + 1) {
        raw_frame *f = &r->frames[r->nframes - 1];
        if (!strcmp(el, "socket_parent"))
            trimmed(c, f->parent, sizeof f->parent);
        else if (!strcmp(el, "translation"))
            nums3(c, el, f->t);
        else if (!strcmp(el, "orientation"))
            nums3(c, el, f->o);
    } else if (d == c->frame_depth) {
        c->frame_depth = -1;
    } else if (c->coord_depth >= 0 && d == c->coord_depth + 1 && !strcmp(el, "default_value")) {
        if (parse_nums(c->text ? c->text : "", &r->coords[r->ncoords - 1].def, 1) != 1)
            fail(c, "line %lu: <default_value> needs a number",
                 (unsigned long)XML_GetCurrentLineNumber(c->parser));
    } else if (d == c->coord_depth) {
        c->coord_depth = -1;
    } else if (c->axis >= 0 && d == c->axis_depth + 1 && !strcmp(el, "coordinates")) {
        trimmed(c, r->axes[c->axis].coord, sizeof r->axes[c->axis].coord);
    } else if (c->axis >= 0 && d == c->axis_depth + 1 && !strcmp(el, "axis")) {
        nums3(c, el, r->axes[c->axis].axis);
    } else if (c->axis >= 0 && d == c->axis_depth + 2) {
        end_func_value(c, &r->axes[c->axis].fn, el, parent);
    } else if (d == c->axis_depth && !strcmp(el, "TransformAxis")) {
        c->axis = -1;
        c->axis_depth = -1;
    }
}

static void end_cb(void *arg, const XML_Char *el)
{
    pctx *c = arg;
    if (c->err[0] || c->depth == 0)
        return;
    int d = c->depth - 1;
    const char *parent = up(c, 1);
    if (!strcmp(el, "length_units") && !strcmp(parent, "Model")) {
        char u[32];
        trimmed(c, u, sizeof u);
        c->saw_length_units = true;
        if (!strcmp(u, "meters") || !strcmp(u, "m"))
            c->m->length_scale = 1000;
        else if (!strcmp(u, "millimeters") || !strcmp(u, "mm"))
            c->m->length_scale = 1;
        else if (!strcmp(u, "centimeters") || !strcmp(u, "cm"))
            c->m->length_scale = 10;
        else
            fail(c, "line %lu: unknown <length_units> '%s'",
                 (unsigned long)XML_GetCurrentLineNumber(c->parser), u);
    } else if (c->mesh_depth >= 0 && d == c->mesh_depth + 1) {
        osim_body *b = &c->m->bodies[c->m->nbodies - 1];
        osim_mesh *me = &b->meshes[b->nmeshes - 1];
        if (!strcmp(el, "mesh_file"))
            trimmed(c, me->file, sizeof me->file);
        else if (!strcmp(el, "scale_factors"))
            nums3(c, el, me->scale);
    } else if (d == c->mesh_depth) {
        c->mesh_depth = -1;
    } else if (d == c->body_depth) {
        c->body_depth = -1;
    } else if (d == c->joint_depth) {
        c->joint_depth = -1;
    } else if (c->joint_depth >= 0) {
        end_in_joint(c, el);
    }
    c->depth--;
    c->ntext = 0;
    if (c->text)
        c->text[0] = 0;
}

/* ---- resolving and evaluating ---- */

static double eval_piecewise(const osim_func *f, double x)
{
    size_t n = f->npts;
    if (n == 1)
        return f->y[0];
    size_t k = 0;
    while (k + 2 < n && x > f->x[k + 1])
        k++;
    double dx = f->x[k + 1] - f->x[k];
    return dx != 0 ? f->y[k] + (f->y[k + 1] - f->y[k]) * (x - f->x[k]) / dx : f->y[k];
}

/* Natural cubic spline through the points (second derivative 0 at both
 * ends), extrapolated linearly beyond them. Returns NAN for unsorted x. */
static double eval_spline(const osim_func *f, double x)
{
    size_t n = f->npts;
    if (n < 3)
        return eval_piecewise(f, x);
    double m[OSIM_SPLINE_MAX] = {0}, cp[OSIM_SPLINE_MAX] = {0}, dp[OSIM_SPLINE_MAX] = {0};
    for (size_t i = 0; i + 1 < n; i++)
        if (!(f->x[i + 1] > f->x[i]))
            return NAN;
    /* Tridiagonal system for the interior second derivatives m[1..n-2]. */
    for (size_t i = 1; i + 1 < n; i++) {
        double h0 = f->x[i] - f->x[i - 1], h1 = f->x[i + 1] - f->x[i];
        double a = h0, b = 2 * (h0 + h1), cc = h1;
        double r = 6 * ((f->y[i + 1] - f->y[i]) / h1 - (f->y[i] - f->y[i - 1]) / h0);
        double den = b - a * cp[i - 1];
        cp[i] = cc / den;
        dp[i] = (r - a * dp[i - 1]) / den;
    }
    for (size_t i = n - 2; i >= 1; i--)
        m[i] = dp[i] - cp[i] * m[i + 1];
    size_t k = 0;
    while (k + 2 < n && x > f->x[k + 1])
        k++;
    double h = f->x[k + 1] - f->x[k];
    if (x < f->x[0] || x > f->x[n - 1]) {
        /* End slope of the cubic at the nearer end. */
        bool lo = x < f->x[0];
        size_t i = lo ? 0 : n - 2;
        double hh = f->x[i + 1] - f->x[i];
        double slope = (f->y[i + 1] - f->y[i]) / hh +
                       (lo ? -hh * (2 * m[i] + m[i + 1]) / 6 : hh * (m[i] + 2 * m[i + 1]) / 6);
        return lo ? f->y[0] + slope * (x - f->x[0]) : f->y[n - 1] + slope * (x - f->x[n - 1]);
    }
    double a = (f->x[k + 1] - x) / h, b = (x - f->x[k]) / h;
    return a * f->y[k] + b * f->y[k + 1] +
           ((a * a * a - a) * m[k] + (b * b * b - b) * m[k + 1]) * h * h / 6;
}

static double eval_func(const osim_func *f, double x)
{
    switch (f->kind) {
    case OSIM_FN_NONE: return 0;
    case OSIM_FN_CONSTANT: return f->value;
    case OSIM_FN_LINEAR: return f->coefs[0] * x + f->coefs[1];
    case OSIM_FN_SPLINE: return eval_spline(f, x);
    case OSIM_FN_PIECEWISE: return eval_piecewise(f, x);
    default: return NAN;
    }
}

/* Rotation about a unit axis by angle (row-major). */
static void axis_rot(double R[9], const double axis[3], double ang)
{
    double q[4], a[3];
    vm_copy(a, axis);
    if (vm_normalize(a) == 0) {
        vm_mat_identity(R);
        return;
    }
    vm_quat_axis_angle(q, a, ang);
    vm_quat_to_mat(R, q);
}

/* x-y-z body-fixed: R = Rx(o0) Ry(o1) Rz(o2). */
static void xyz_rot(double R[9], const double o[3])
{
    static const double ex[3] = {1, 0, 0}, ey[3] = {0, 1, 0}, ez[3] = {0, 0, 1};
    double a[9], b[9], cc[9], t[9];
    axis_rot(a, ex, o[0]);
    axis_rot(b, ey, o[1]);
    axis_rot(cc, ez, o[2]);
    vm_mat_mul(t, a, b);
    vm_mat_mul(R, t, cc);
}

static bool coord_default(const pctx *c, const char *name, double *v)
{
    for (size_t i = 0; i < c->m->njoints; i++)
        for (size_t k = 0; k < c->raw[i].ncoords; k++)
            if (!strcmp(c->raw[i].coords[k].name, name)) {
                *v = c->raw[i].coords[k].def;
                return true;
            }
    return false;
}

/* The default-pose motion of the child offset frame in the parent offset frame. */
static void joint_motion(const pctx *c, size_t ji)
{
    osim_joint *j = &c->m->joints[ji];
    const raw_joint *r = &c->raw[ji];
    vm_mat_identity(j->R_default);
    vm_set(j->t_default, 0, 0, 0);
    double q0 = r->ncoords ? r->coords[0].def : 0;
    static const double ex[3] = {1, 0, 0}, ez[3] = {0, 0, 1};
    if (!strcmp(j->type, "PinJoint")) {
        axis_rot(j->R_default, ez, q0);
        return;
    }
    if (!strcmp(j->type, "SliderJoint")) {
        vm_scale(j->t_default, ex, q0);
        return;
    }
    if (!r->has_st)
        return;
    for (int i = 0; i < 6; i++) {
        const osim_axis *ax = &r->axes[i];
        double x = 0;
        if (ax->coord[0] && !coord_default(c, ax->coord, &x))
            x = 0; /* an unknown coordinate sits at 0 */
        double v = eval_func(&ax->fn, x);
        if (!isfinite(v)) {
            j->unsupported = true;
            continue;
        }
        if (i < 3) {
            double Ri[9], t[9];
            axis_rot(Ri, ax->axis, v);
            vm_mat_mul(t, j->R_default, Ri);
            memcpy(j->R_default, t, sizeof t);
        } else {
            vm_axpy(j->t_default, j->t_default, v, ax->axis);
        }
    }
}

static int find_frame(const raw_joint *r, const char *name)
{
    for (size_t i = 0; i < r->nframes; i++)
        if (!strcmp(r->frames[i].name, name))
            return (int)i;
    return -1;
}

/* "/bodyset/femur_r" -> body index; "/ground" -> -1; else -2. */
static int frame_body(const osim_model *m, const char *path)
{
    const char *s = path;
    while (*s == '.' || *s == '/')
        s++; /* "../femur_r" and "/bodyset/femur_r" alike */
    if (!strcmp(s, "ground"))
        return -1;
    if (!strncmp(s, "bodyset/", 8))
        s += 8;
    int b = osim_body_find(m, s);
    return b >= 0 ? b : -2;
}

static int resolve(pctx *c)
{
    osim_model *m = c->m;
    for (size_t i = 0; i < m->njoints; i++) {
        osim_joint *j = &m->joints[i];
        const raw_joint *r = &c->raw[i];
        int pf = find_frame(r, r->pframe), cf = find_frame(r, r->cframe);
        if (pf < 0 || cf < 0) {
            snprintf(c->err, sizeof c->err, "joint %s: %s frame '%s' not found in its <frames>",
                     j->name, pf < 0 ? "parent" : "child", pf < 0 ? r->pframe : r->cframe);
            return -1;
        }
        j->parent = frame_body(m, r->frames[pf].parent);
        j->child = frame_body(m, r->frames[cf].parent);
        if (j->parent == -2 || j->child < 0) {
            snprintf(c->err, sizeof c->err, "joint %.60s: frame '%s' is on unknown body '%s'",
                     j->name, j->parent == -2 ? r->pframe : r->cframe,
                     j->parent == -2 ? r->frames[pf].parent : r->frames[cf].parent);
            return -1;
        }
        vm_copy(j->offset_parent, r->frames[pf].t);
        vm_copy(j->orient_parent, r->frames[pf].o);
        vm_copy(j->loc_child, r->frames[cf].t);
        vm_copy(j->orient_child, r->frames[cf].o);
        joint_motion(c, i);
        double RF[9], tt[3];
        xyz_rot(RF, j->orient_parent);
        vm_mat_mulv(tt, RF, j->t_default);
        vm_add(j->loc_parent, j->offset_parent, tt);
    }
    for (size_t i = 0; i < m->njoints; i++)
        for (size_t k = i + 1; k < m->njoints; k++)
            if (m->joints[i].child == m->joints[k].child) {
                snprintf(c->err, sizeof c->err, "body %.40s is the child of joints %.40s and %.40s",
                         m->bodies[m->joints[i].child].name, m->joints[i].name, m->joints[k].name);
                return -1;
            }
    return 0;
}

int osim_parse(const char *buf, size_t len, osim_model **out, char *err, size_t errlen)
{
    pctx c;
    memset(&c, 0, sizeof c);
    c.body_depth = c.mesh_depth = c.joint_depth = c.frame_depth = c.coord_depth = -1;
    c.axis = c.axis_depth = -1;
    c.m = calloc(1, sizeof *c.m);
    c.parser = XML_ParserCreate(NULL);
    if (!c.m || !c.parser) {
        snprintf(c.err, sizeof c.err, "out of memory");
        goto fail;
    }
    c.m->length_scale = 1000; /* OpenSim's default unit is the metre */
    XML_SetUserData(c.parser, &c);
    XML_SetElementHandler(c.parser, start_cb, end_cb);
    XML_SetCharacterDataHandler(c.parser, text_cb);
    size_t off = 0;
    do {
        size_t n = len - off > (1u << 30) ? (1u << 30) : len - off;
        bool last = off + n == len;
        if (XML_Parse(c.parser, buf + off, (int)n, last) == XML_STATUS_ERROR) {
            if (!c.err[0])
                snprintf(c.err, sizeof c.err, "line %lu: %s",
                         (unsigned long)XML_GetCurrentLineNumber(c.parser),
                         XML_ErrorString(XML_GetErrorCode(c.parser)));
            goto fail;
        }
        off += n;
    } while (off < len);
    if (!c.saw_bodyset || c.m->nbodies == 0) {
        snprintf(c.err, sizeof c.err, "no <BodySet> with bodies (not an OpenSim 4 model)");
        goto fail;
    }
    if (resolve(&c) != 0)
        goto fail;
    XML_ParserFree(c.parser);
    free(c.raw);
    free(c.text);
    *out = c.m;
    return 0;
fail:
    if (err && errlen)
        snprintf(err, errlen, "%s", c.err);
    if (c.parser)
        XML_ParserFree(c.parser);
    free(c.raw);
    free(c.text);
    osim_free(c.m);
    return -1;
}

void osim_free(osim_model *m)
{
    if (!m)
        return;
    for (size_t i = 0; i < m->nbodies; i++)
        free(m->bodies[i].meshes);
    free(m->bodies);
    free(m->joints);
    free(m);
}

int osim_body_find(const osim_model *m, const char *name)
{
    for (size_t i = 0; m && name && i < m->nbodies; i++)
        if (!strcmp(m->bodies[i].name, name))
            return (int)i;
    return -1;
}

const osim_joint *osim_parent_joint(const osim_model *m, int body)
{
    for (size_t i = 0; m && i < m->njoints; i++)
        if (m->joints[i].child == body)
            return &m->joints[i];
    return NULL;
}

/* The child body's frame in the parent body's frame at the default pose. */
static void joint_xform(const osim_joint *j, double R[9], double t[3])
{
    double RF[9], RC[9], RM[9], tmp[3];
    xyz_rot(RF, j->orient_parent);
    xyz_rot(RC, j->orient_child);
    vm_mat_mul(RM, RF, j->R_default); /* child offset frame in the parent body */
    double RMt[9];
    vm_mat_transpose(RMt, RC);
    vm_mat_mul(R, RM, RMt); /* child body = child offset * inverse(child offset in child) */
    vm_mat_mulv(tmp, R, j->loc_child);
    vm_sub(t, j->loc_parent, tmp);
}

int osim_body_in(const osim_model *m, int a, int b, double R[9], double t[3])
{
    double Rc[9], tc[3];
    vm_mat_identity(Rc);
    vm_set(tc, 0, 0, 0);
    int cur = b;
    for (size_t guard = 0; cur != a; guard++) {
        const osim_joint *j = osim_parent_joint(m, cur);
        if (!j || j->parent < 0 || j->unsupported || guard > m->njoints)
            return -1;
        double Rj[9], tj[3], Rn[9], tn[3];
        joint_xform(j, Rj, tj);
        vm_mat_mul(Rn, Rj, Rc); /* x_parent = Rj (Rc x_b + tc) + tj */
        vm_mat_mulv(tn, Rj, tc);
        vm_add(tn, tn, tj);
        memcpy(Rc, Rn, sizeof Rn);
        vm_copy(tc, tn);
        cur = j->parent;
    }
    memcpy(R, Rc, sizeof Rc);
    vm_copy(t, tc);
    return 0;
}

int osim_distal(const osim_model *m, int b, double p[3], int *child)
{
    static const struct {
        const char *body, *child;
    } chain[] = {{"pelvis", "torso"}, {"femur", "tibia"}, {"tibia", "talus"}, {"talus", "toes"},
                 {"humerus", "ulna"}, {"ulna", "hand"},   {"radius", "hand"}};
    if (!m || b < 0 || (size_t)b >= m->nbodies)
        return -1;
    const char *name = m->bodies[b].name;
    size_t n = strlen(name);
    const char *side = n > 2 && name[n - 2] == '_' ? name + n - 2 : "";
    size_t base = n - strlen(side);
    int target = -1;
    for (size_t i = 0; i < sizeof chain / sizeof *chain; i++) {
        if (strlen(chain[i].body) == base && !strncmp(name, chain[i].body, base)) {
            char want[OSIM_NAME_MAX];
            snprintf(want, sizeof want, "%s%s", chain[i].child, side);
            target = osim_body_find(m, want);
            break;
        }
    }
    if (target < 0) {
        int count = 0;
        for (size_t i = 0; i < m->njoints; i++)
            if (m->joints[i].parent == b) {
                target = m->joints[i].child;
                count++;
            }
        if (count != 1)
            return -1;
    }
    double R[9], t[3];
    if (osim_body_in(m, b, target, R, t) != 0)
        return -1;
    vm_copy(p, t);
    if (child)
        *child = target;
    return 0;
}
