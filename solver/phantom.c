/* phantom.c - a synthetic right-arm MRI with ground truth (see phantom.h).
 *
 * DESIGN. Every tissue is an analytic function of a world point, so the
 * volume, the labels and the capsule placement all agree exactly. A bone is
 * a curved, tapering shaft in its own frame (y along the bone, proximal up):
 * knots along s = distance from the origin / length give the section's
 * centre offset, an ellipse (semi-axes along local x and z, rotated), one
 * Gaussian bump (a ridge, a tuberosity, a styloid, an epicondyle) and the
 * cortical thickness; the ends are rounded caps, and the humerus has a
 * spherical head. A point's depth inside a bone is measured along its
 * section's radial ray, which is exact on the boundary and close enough
 * inside for a shell of 1-3 mm. The body is an elliptical section per z
 * (knots along z) evaluated in "tissue coordinates" that twist about the
 * pronation axis by w(z) * pose, w = 0 at the elbow and 1 from the wrist
 * down; the forearm bones are always wrapped in at least ENV_MM of tissue so
 * that twisting bones never break the skin. Capsules are pushed out from a
 * bone-fixed anchor along a bone-fixed direction until they sit on that body
 * surface, so they ride their bone and stay on the skin at every pose.
 * Filling evaluates only the bones whose per-slice bounding box holds the
 * voxel, which keeps the default grid well under a second. */
#include "solver/phantom.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "solver/vecmath.h"

#define DEG (M_PI / 180.0)
#define ENV_MM 3.0      /* tissue kept around the forearm bones */
#define GAP_MM 0.5      /* tape between a capsule and the skin */
#define EXTENT_XY 160.0 /* default grid: 160 x 160 x 256 voxels of 1 x 1 x 2 mm */
#define EXTENT_Z 512.0
#define ORIGIN_Z (-250.0)
#define I_FAT 0.8
#define I_MUSCLE 0.45
#define I_CORTEX 0.05
#define I_MARROW 0.9
#define I_CAPSULE 1.0

typedef struct knot {
    double s;      /* along the bone, 0 = origin, 1 = distal joint centre */
    double cx, cz; /* section centre offset, local x / z, mm */
    double ax, az; /* semi-axes along local x / z before rotation, mm */
    double rot;    /* ellipse rotation about local y, rad */
    double bh, ba; /* bump height mm and polar angle (deg, atan2(z, x)) */
    double tc;     /* cortical thickness, mm */
} knot;

typedef struct bonedef {
    const char *name;
    int label;
    double p0[3], d0[3]; /* proximal and distal joint centres, pose 0, world */
    const knot *k;
    size_t nk;
    double cap_lo, cap_hi;               /* rounded end lengths, mm */
    double head_r;                       /* head sphere radius at the origin, 0 = none */
    double proc_a[3], proc_b[3], proc_r; /* a process (the olecranon): the points within
                                            proc_r of segment a-b, bone-local mm; 0 = none */
} bonedef;

/* clang-format off */
/* The humerus' frame runs from the head centre to the trochlea centre (the
 * ulna's origin), 12 mm medial of the shaft's distal end, so the sections
 * sit lateral of the frame's y axis by 12 s mm (and 3 s mm anterior). The
 * head is medial of the shaft: the shaft's top and the greater tubercle
 * (the lateral bump) stand 7-9 mm lateral of the head centre. */
static const knot humerus_k[] = {
    {0.00, 0, 9, 15, 16, 0.0, 4.0, 70, 1.2},
    {0.10, 0.3, 7, 14, 15, 0.0, 3.0, 80, 1.5},
    {0.20, 1.6, 3.4, 11, 12, 0.1, 2.0, 60, 2.5},
    {0.40, 3.2, 4.8, 10, 11.5, 0.2, 3.5, 70, 2.8},
    {0.60, 3.8, 7.2, 9.5, 11, 0.3, 1.0, 70, 2.8},
    {0.78, 3.3, 9.4, 9, 14, 0.1, 2.0, 180, 2.5},
    {0.90, 2.7, 10.8, 10, 24, 0.0, 3.0, -90, 1.5},
    {0.97, 2.9, 11.6, 11, 30, 0.0, 5.0, -90, 1.2},
    {1.00, 3, 12, 10, 27, 0.0, 3.0, -90, 1.2},
};
static const knot ulna_k[] = {
    {0.075, -4, 0, 13, 11, 0.0, 0, 0, 1.2},
    {0.12, -2, 0, 12, 9, 0.0, 3.0, 0, 1.5},
    {0.22, 0, 0, 9, 7, 0.3, 2.5, 90, 2.2},
    {0.50, 0, 0, 7, 6, 0.5, 2.5, 90, 2.5},
    {0.80, 0, 0, 5.5, 5, 0.6, 1.5, 90, 2.0},
    {0.93, 0, 0, 6, 6, 0.0, 0, 0, 1.5},
    {1.00, 0, 0, 8, 8, 0.0, 3.0, -135, 1.2},
};
static const knot radius_k[] = {
    {-0.02, 0, 0, 11, 11, 0.0, 0, 0, 1.0},
    {0.03, 0, 0, 11, 11, 0.0, 0, 0, 1.0},
    {0.06, 0, 0, 7, 7, 0.0, 0, 0, 1.5},
    {0.12, -1, 1.5, 8, 7.5, 0.0, 3.0, -60, 2.0},
    {0.35, -6, 5, 6.5, 7, 0.4, 2.5, -90, 2.5},
    {0.50, -10, 8, 6.5, 7.5, 0.4, 2.5, -90, 2.5},
    {0.65, -7, 6, 7, 8.5, 0.3, 2.0, -90, 2.5},
    {0.85, -2, 2, 8.5, 12, 0.1, 0, 0, 2.0},
    {0.97, 0, 0, 10, 16, 0.0, 5.0, 100, 1.2},
    {1.00, 0, 0, 10, 15.5, 0.0, 4.0, 100, 1.2},
};
static const bonedef bone_defs[3] = {
    {"humerus_r", 1, {0, 0, 250}, {-3, 12, 0}, humerus_k, 9, 0, 8, 23, {0}, {0}, 0},
    /* the olecranon: behind the trochlea, its tip 19 mm above the joint centre */
    {"ulna_r", 2, {-3, 12, 0}, {-4, 12, -228}, ulna_k, 7, 4, 6, 0, {-16, -16, 0}, {-19, 12, 0}, 7},
    {"radius_r", 3, {1, -12, -18}, {2, -15, -226}, radius_k, 10, 1, 4, 0, {0}, {0}, 0},
};

/* body section: world z, centre, semi-axes along x and y, fat layer */
typedef struct skin_knot {
    double z, cx, cy, ax, ay, fat;
} skin_knot;
static const skin_knot skin_k[] = {
    {-262, 2, -8, 15, 40, 3.0},  {-235, 0, -4, 17, 33, 2.5}, {-215, -1, -2, 18, 29, 2.5},
    {-150, 0, -4, 27, 34, 3.5},  {-60, 2, -4, 36, 42, 4.0},  {-10, -2, 2, 38, 46, 4.0},
    {30, 0, 2, 38, 44, 4.0},     {120, 2, 0, 46, 42, 5.0},   {270, 0, 0, 44, 42, 5.0},
};
#define NSKIN (sizeof skin_k / sizeof skin_k[0])

/* capsule: bone, anchor (pose 0 world), direction (pose 0 world) */
typedef struct capsule_def {
    const char *name;
    int bone;
    double anchor[3], dir[3];
} capsule_def;
enum { M_RUPA, M_RUPB, M_RELB, M_RELM, M_RFRM, M_RWRA, M_RWRB, NMARK };
static const capsule_def capsule_defs[NMARK] = {
    {"RUPA", 0, {0, 0, 160}, {0.2, -1, 0}},
    {"RUPB", 0, {0, 0, 95}, {-1, -0.4, 0}},
    {"RELB", 0, {0, 3, 7}, {0, -1, 0}}, /* direction set from the wrist line */
    {"RELM", 0, {0, 3, 7}, {0, 1, 0}},
    {"RFRM", 2, {1, -14, -130}, {-0.5, -1, 0}},
    {"RWRA", 2, {2, -15, -218}, {0, -1, 0}},
    {"RWRB", 1, {-4, 12, -222}, {-1, 0.15, 0}},
};
/* clang-format on */

/* A bone at one pose: world = R local + p. */
typedef struct bone_pose {
    double R[9], p[3];
    double len;
} bone_pose;

typedef struct model {
    double pose;                /* rad */
    double axis_pt[3], axis[3]; /* pronation axis: a point and the unit direction, upward */
    bone_pose bp[3];
} model;

static double clamp01(double x) { return x < 0 ? 0 : x > 1 ? 1 : x; }

/* The model is built in the lab frame of solver/subject.h (x anterior, y
 * left, z up); the output world is NIfTI's RAS (x right, y anterior, z up):
 * RAS = model_to_ras * model. */
static const double model_to_ras[9] = {0, -1, 0, 1, 0, 0, 0, 0, 1};

static void to_ras(double o[3], const double m[3])
{
    double t[3] = {-m[1], m[0], m[2]};
    vm_copy(o, t);
}

/* Rotation matrix by angle about a unit axis (Rodrigues). */
static void rot_axis(double m[9], const double a[3], double ang)
{
    double q[4];
    vm_quat_axis_angle(q, a, ang);
    vm_quat_to_mat(m, q);
}

/* Pose-0 bone frame: y from distal to proximal, x anterior, z = x cross y. */
static void bone_frame0(const bonedef *d, double R[9])
{
    double y[3], x[3] = {1, 0, 0}, z[3];
    vm_sub(y, d->p0, d->d0);
    vm_normalize(y);
    vm_axpy(x, x, -vm_dot(x, y), y);
    vm_normalize(x);
    vm_cross(z, x, y);
    vm_mat_from_axes(R, x, y, z);
}

/* Rigid motion of a pose-0 frame: R <- M R, p <- M (p - c) + c. */
static void move_pose(bone_pose *b, const double M[9], const double c[3])
{
    double R[9], d[3], t[3];
    vm_mat_mul(R, M, b->R);
    memcpy(b->R, R, sizeof R);
    vm_sub(d, b->p, c);
    vm_mat_mulv(t, M, d);
    vm_add(b->p, t, c);
}

/* The ulna's few degrees: a sway of its distal end (posterior, about the
 * medio-lateral axis through its origin) and a small twist, both smooth in
 * pose. */
static double ulna_sway(double pose) { return 3.0 * DEG * 0.5 * (1 - cos(pose)); }
static double ulna_twist(double pose) { return 0.03 * pose; }

static void model_init(model *m, double pose)
{
    memset(m, 0, sizeof *m);
    m->pose = pose;
    const bonedef *ul = &bone_defs[1], *ra = &bone_defs[2];
    vm_copy(m->axis_pt, ul->d0);
    vm_sub(m->axis, ra->p0, ul->d0); /* ulnar head -> radial head: up */
    vm_normalize(m->axis);
    for (int b = 0; b < 3; b++) {
        bone_frame0(&bone_defs[b], m->bp[b].R);
        vm_copy(m->bp[b].p, bone_defs[b].p0);
        m->bp[b].len = vm_dist(bone_defs[b].p0, bone_defs[b].d0);
    }
    double M[9];
    /* radius: about the pronation axis, counter-clockwise seen from above */
    rot_axis(M, m->axis, pose);
    move_pose(&m->bp[2], M, m->axis_pt);
    /* ulna: sway about world y through its origin (distal end backwards), then twist */
    double ml[3] = {0, 1, 0}, S[9], T[9], ST[9];
    rot_axis(S, ml, ulna_sway(pose));
    rot_axis(T, m->axis, ulna_twist(pose));
    vm_mat_mul(ST, T, S);
    move_pose(&m->bp[1], ST, bone_defs[1].p0);
}

/* Interpolated knot at s (clamped to the knot range). */
static void knot_at(const bonedef *d, double s, knot *o)
{
    const knot *k = d->k;
    if (s <= k[0].s) {
        *o = k[0];
        return;
    }
    for (size_t i = 1; i < d->nk; i++) {
        if (s <= k[i].s) {
            double t = (s - k[i - 1].s) / (k[i].s - k[i - 1].s);
            const knot *a = &k[i - 1], *b = &k[i];
#define LERP(f) o->f = a->f + t * (b->f - a->f)
            LERP(s);
            LERP(cx);
            LERP(cz);
            LERP(ax);
            LERP(az);
            LERP(rot);
            LERP(bh);
            LERP(ba);
            LERP(tc);
            return;
        }
    }
    *o = k[d->nk - 1];
}

/* Depth (mm, > 0 inside) of world point w in bone b at model m; *tc gets the
 * local cortical thickness. */
static double bone_depth(const model *m, int b, const double w[3], double *tc)
{
    const bonedef *d = &bone_defs[b];
    const bone_pose *bp = &m->bp[b];
    double r[3], l[3];
    vm_sub(r, w, bp->p);
    vm_mat_tmulv(l, bp->R, r);
    double s = -l[1] / bp->len;
    double s_lo = d->k[0].s, s_hi = d->k[d->nk - 1].s;
    double depth_head = -1e9;
    if (d->head_r > 0)
        depth_head = d->head_r - vm_norm(l);
    double beyond = 0, cap = 1;
    if (s < s_lo) {
        beyond = (s_lo - s) * bp->len;
        cap = d->cap_lo;
    } else if (s > s_hi) {
        beyond = (s - s_hi) * bp->len;
        cap = d->cap_hi;
    }
    knot k;
    knot_at(d, s, &k);
    if (tc)
        *tc = k.tc;
    double u = l[0] - k.cx, v = l[2] - k.cz;
    double cr = cos(k.rot), sr = sin(k.rot);
    double uu = cr * u + sr * v, vv = -sr * u + cr * v;
    double rho = hypot(uu, vv);
    double ang = atan2(vv, uu);
    double ca = cos(ang), sa = sin(ang);
    double rb = k.ax * k.az / sqrt(k.az * k.az * ca * ca + k.ax * k.ax * sa * sa);
    if (k.bh > 0) {
        /* the bump sits at a fixed polar angle of the unrotated section */
        double da = atan2(v, u) - k.ba * DEG;
        da = remainder(da, 2 * M_PI);
        rb += k.bh * exp(-(da * da) / (0.5 * 0.5));
    }
    double q2 = (rho / rb) * (rho / rb);
    if (beyond > 0) {
        if (cap <= 0)
            return depth_head;
        q2 += (beyond / cap) * (beyond / cap);
    }
    double depth = (1 - sqrt(q2)) * rb;
    if (d->proc_r > 0) {
        double ab[3], al[3], c[3];
        vm_sub(ab, d->proc_b, d->proc_a);
        vm_sub(al, l, d->proc_a);
        double t = clamp01(vm_dot(al, ab) / vm_dot(ab, ab));
        vm_axpy(c, d->proc_a, t, ab);
        double dp = d->proc_r - vm_dist(l, c);
        if (dp > depth) {
            depth = dp;
            if (tc)
                *tc = 1.2;
        }
    }
    return depth > depth_head ? depth : depth_head;
}

/* Soft-tissue twist weight: 0 at the elbow, 1 from the wrist down. */
static double twist_weight(double z)
{
    double t = clamp01((-40.0 - z) / 160.0);
    return t * t * (3 - 2 * t);
}

static void skin_at(double z, skin_knot *o)
{
    if (z <= skin_k[0].z) {
        *o = skin_k[0];
        return;
    }
    for (size_t i = 1; i < NSKIN; i++) {
        if (z <= skin_k[i].z) {
            double t = (z - skin_k[i - 1].z) / (skin_k[i].z - skin_k[i - 1].z);
            const skin_knot *a = &skin_k[i - 1], *b = &skin_k[i];
            LERP(z);
            LERP(cx);
            LERP(cy);
            LERP(ax);
            LERP(ay);
            LERP(fat);
#undef LERP
            return;
        }
    }
    *o = skin_k[NSKIN - 1];
}

/* Per-slice bounding box (world x, y) of a posed bone, from its centreline
 * sampled along s; empty (lo > hi) when the slice misses it. */
typedef struct bbox {
    double lo[2], hi[2];
} bbox;

/* What body_depth needs per slice: the tissue twist and the section. */
typedef struct slice_ctx {
    double M[9]; /* world -> tissue coordinates about the pronation axis */
    int twisted;
    skin_knot k;
} slice_ctx;

static void slice_init(const model *m, double z, slice_ctx *c)
{
    double ang = twist_weight(z) * m->pose;
    c->twisted = ang != 0;
    if (c->twisted)
        rot_axis(c->M, m->axis, -ang);
    skin_at(z, &c->k);
}

/* Depth of w below the skin (mm, > 0 inside the body) for w in the slice of
 * c; *fat gets the local fat-layer thickness. boxes (optional) skip the bone
 * envelopes that cannot reach w. Bones are not subtracted. */
static double body_depth_c(const model *m, const slice_ctx *c, const double w[3],
                           const bbox *const *boxes, double *fat)
{
    double p[3];
    if (c->twisted) {
        double d[3];
        vm_sub(d, w, m->axis_pt);
        vm_mat_mulv(p, c->M, d);
        vm_add(p, p, m->axis_pt);
    } else {
        vm_copy(p, w);
    }
    const skin_knot *k = &c->k;
    if (fat)
        *fat = k->fat;
    double dx = p[0] - k->cx, dy = p[1] - k->cy;
    double rho = hypot(dx, dy);
    double r = sqrt((dx / k->ax) * (dx / k->ax) + (dy / k->ay) * (dy / k->ay));
    double depth = r > 1e-9 ? rho * (1 / r - 1) : (k->ax < k->ay ? k->ax : k->ay);
    if (w[2] < 20) {
        for (int b = 1; b < 3; b++) {
            if (boxes) {
                const bbox *x = boxes[b];
                if (w[0] < x->lo[0] || w[0] > x->hi[0] || w[1] < x->lo[1] || w[1] > x->hi[1])
                    continue;
            }
            double db = bone_depth(m, b, w, NULL) + ENV_MM;
            if (db > depth)
                depth = db;
        }
    }
    return depth;
}

static double body_depth(const model *m, const double w[3])
{
    slice_ctx c;
    slice_init(m, w[2], &c);
    return body_depth_c(m, &c, w, NULL, NULL);
}

/* Capsule centre: from the posed anchor along the posed direction to the
 * body surface, then radius + gap further out. */
static void capsule_place(const model *m, const double anchor0[3], const double dir0[3], int b,
                          double radius, double c[3])
{
    const bonedef *d = &bone_defs[b];
    double R0[9], l_a[3], l_d[3], t[3], a[3], u[3];
    bone_frame0(d, R0);
    vm_sub(t, anchor0, d->p0);
    vm_mat_tmulv(l_a, R0, t);
    double dn[3];
    vm_copy(dn, dir0);
    vm_normalize(dn);
    vm_mat_tmulv(l_d, R0, dn);
    vm_mat_mulv(a, m->bp[b].R, l_a);
    vm_add(a, a, m->bp[b].p);
    vm_mat_mulv(u, m->bp[b].R, l_d);
    double lo = 0, hi = 0, x[3];
    for (hi = 0.5; hi < 200; hi += 0.5) {
        vm_axpy(x, a, hi, u);
        if (body_depth(m, x) < 0)
            break;
        lo = hi;
    }
    for (int it = 0; it < 40; it++) {
        double mid = 0.5 * (lo + hi);
        vm_axpy(x, a, mid, u);
        if (body_depth(m, x) < 0)
            hi = mid;
        else
            lo = mid;
    }
    vm_axpy(c, a, 0.5 * (lo + hi) + radius + GAP_MM, u);
}

/* Projection of v on the plane normal to unit n. */
static void project(double o[3], const double v[3], const double n[3])
{
    vm_axpy(o, v, -vm_dot(v, n), n);
}

static double signed_angle(const double a[3], const double b[3], const double n[3])
{
    double pa[3], pb[3], c[3];
    project(pa, a, n);
    project(pb, b, n);
    vm_cross(c, pa, pb);
    return atan2(vm_dot(c, n), vm_dot(pa, pb));
}

/* Places every capsule at model m; the elbow pair lies along the pose-0
 * wrist line so that theta(0) = 0. */
static void capsules_all(const model *m, double radius, double c[NMARK][3])
{
    model m0;
    model_init(&m0, 0);
    double a0[3], b0[3], dl[3];
    capsule_place(&m0, capsule_defs[M_RWRA].anchor, capsule_defs[M_RWRA].dir, 2, radius, a0);
    capsule_place(&m0, capsule_defs[M_RWRB].anchor, capsule_defs[M_RWRB].dir, 1, radius, b0);
    vm_sub(dl, a0, b0); /* ulnar -> radial: lateral-ish */
    project(dl, dl, m0.axis);
    vm_normalize(dl);
    for (int i = 0; i < NMARK; i++) {
        const capsule_def *cd = &capsule_defs[i];
        double dir[3];
        vm_copy(dir, cd->dir);
        if (i == M_RELB)
            vm_copy(dir, dl);
        else if (i == M_RELM)
            vm_scale(dir, dl, -1);
        capsule_place(m, cd->anchor, dir, cd->bone, radius, c[i]);
    }
}

/* Twist angle of a rotation M about unit axis n (swing-twist), rad. */
static double twist_about(const double M[9], const double n[3])
{
    double q[4];
    vm_mat_to_quat(q, M);
    return 2 * atan2(q[0] * n[0] + q[1] * n[1] + q[2] * n[2], q[3]);
}

static int check_opts(const solver_phantom_opts *o, solver_error *err)
{
    const char *bad = NULL;
    for (int a = 0; a < 3; a++)
        if (!(o->voxel_mm[a] >= 0.25 && o->voxel_mm[a] <= 10))
            bad = "voxel_mm: each size must be in [0.25, 10] mm";
    if (!(o->capsule_mm >= 2 && o->capsule_mm <= 30))
        bad = "capsule_mm: must be in [2, 30] mm";
    if (!(o->noise >= 0 && o->noise <= 2))
        bad = "noise: must be in [0, 2]";
    if (!(o->bias >= 0 && o->bias <= 0.9))
        bad = "bias: must be in [0, 0.9]";
    if (!(fabs(o->pose_deg) <= 360))
        bad = "pose_deg: must be a number in [-360, 360]";
    if (!bad)
        return SOLVER_OK;
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->msg, sizeof err->msg, "phantom: %s", bad);
    }
    return SOLVER_EINVAL;
}

void solver_phantom_opts_init(solver_phantom_opts *o)
{
    memset(o, 0, sizeof *o);
    o->noise = 0.05;
    o->bias = 0.15;
    o->voxel_mm[0] = o->voxel_mm[1] = 1;
    o->voxel_mm[2] = 2;
    o->capsule_mm = 8;
    o->seed = 1;
}

void solver_phantom_truth_fini(solver_phantom_truth *t)
{
    if (!t)
        return;
    solver_volume_free(t->labels);
    memset(t, 0, sizeof *t);
}

/* Grows the slice boxes by the ball of radius rad at world w. */
static void box_add(bbox *boxes, size_t nz, double z0, double dz, const double w[3], double rad)
{
    long k0 = (long)floor((w[2] - rad - z0) / dz), k1 = (long)ceil((w[2] + rad - z0) / dz);
    for (long kk = k0 < 0 ? 0 : k0; kk <= k1 && kk < (long)nz; kk++) {
        bbox *x = &boxes[kk];
        for (int a = 0; a < 2; a++) {
            x->lo[a] = fmin(x->lo[a], w[a] - rad);
            x->hi[a] = fmax(x->hi[a], w[a] + rad);
        }
    }
}

static void bone_slice_boxes(const model *m, int b, double z0, double dz, size_t nz, bbox *boxes)
{
    const bonedef *d = &bone_defs[b];
    const bone_pose *bp = &m->bp[b];
    for (size_t k = 0; k < nz; k++) {
        boxes[k].lo[0] = boxes[k].lo[1] = 1e9;
        boxes[k].hi[0] = boxes[k].hi[1] = -1e9;
    }
    double s_lo = d->k[0].s - (d->cap_lo + d->head_r) / bp->len;
    double s_hi = d->k[d->nk - 1].s + d->cap_hi / bp->len;
    for (double s = s_lo; s <= s_hi + 1e-9; s += 0.5 / bp->len) {
        knot k;
        knot_at(d, s, &k);
        double rad = (k.ax > k.az ? k.ax : k.az) + k.bh + ENV_MM + 2;
        if (d->head_r > 0 && s < 0.15)
            rad = fmax(rad, d->head_r + ENV_MM + 2);
        double l[3] = {k.cx, -s * bp->len, k.cz}, w[3];
        vm_mat_mulv(w, bp->R, l);
        vm_add(w, w, bp->p);
        box_add(boxes, nz, z0, dz, w, rad);
    }
    for (double t = 0; d->proc_r > 0 && t <= 1 + 1e-9; t += 0.05) {
        double l[3], w[3];
        vm_sub(l, d->proc_b, d->proc_a);
        vm_axpy(l, d->proc_a, t, l);
        vm_mat_mulv(w, bp->R, l);
        vm_add(w, w, bp->p);
        box_add(boxes, nz, z0, dz, w, d->proc_r + ENV_MM + 2);
    }
}

/* splitmix64: a small deterministic generator for the noise. */
static uint64_t rng_next(uint64_t *s)
{
    uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static double rng_unit(uint64_t *s)
{
    return ((rng_next(s) >> 11) + 0.5) * (1.0 / 9007199254740992.0);
}

/* Two independent standard normals (Box-Muller). */
static void rng_normal2(uint64_t *s, double *a, double *b)
{
    double r = sqrt(-2 * log(rng_unit(s))), t = 2 * M_PI * rng_unit(s);
    *a = r * cos(t);
    *b = r * sin(t);
}

/* Smooth bias in [-1, 1]: a sum of one slow sine per axis. */
static double bias_axis(int a, double x)
{
    static const double period[3] = {300, 260, 900}, phase[3] = {0.7, 1.9, 0.4};
    return sin(2 * M_PI * x / period[a] + phase[a]) / 3;
}

/* Tissue and label at world w (capsules handled by the caller). */
static float tissue_at(const model *m, const slice_ctx *c, const double w[3],
                       const bbox *const *boxes, float *label)
{
    for (int b = 0; b < 3; b++) {
        const bbox *x = boxes[b];
        if (w[0] < x->lo[0] || w[0] > x->hi[0] || w[1] < x->lo[1] || w[1] > x->hi[1])
            continue;
        double tc;
        double d = bone_depth(m, b, w, &tc);
        if (d >= 0) {
            *label = (float)bone_defs[b].label;
            return d < tc ? (float)I_CORTEX : (float)I_MARROW;
        }
    }
    double fat;
    double d = body_depth_c(m, c, w, boxes, &fat);
    if (d >= 0) {
        *label = 4;
        return d < fat ? (float)I_FAT : (float)I_MUSCLE;
    }
    *label = 0;
    return 0;
}

static void fill(const model *m, const solver_phantom_opts *o, double cap[NMARK][3],
                 solver_volume *img, solver_volume *lab, bbox *boxes)
{
    const double *A = img->vox2world;
    size_t nz = img->nz;
    double rc = 0.5 * o->capsule_mm;
    uint64_t rs = 0x5EEDull ^ ((uint64_t)o->seed * 0x9E3779B97F4A7C15ull);
    double sigma = o->noise * I_MUSCLE;
    for (size_t k = 0; k < nz; k++) {
        double z = A[11] + A[10] * (double)k;
        const bbox *bx[3] = {&boxes[k], &boxes[nz + k], &boxes[2 * nz + k]};
        slice_ctx sc;
        slice_init(m, z, &sc);
        int near[NMARK], nn = 0;
        for (int c = 0; c < NMARK; c++)
            if (fabs(cap[c][2] - z) < rc)
                near[nn++] = c;
        double bz = bias_axis(2, z);
        for (size_t j = 0; j < img->ny; j++) {
            double y = A[7] + A[5] * (double)j; /* RAS y: anterior = model x */
            double by = bias_axis(1, y);
            for (size_t i = 0; i < img->nx; i++) {
                double xr = A[3] + A[0] * (double)i; /* RAS x: right = model -y */
                double w[3] = {y, -xr, z};
                float label = 0, v = -1;
                for (int c = 0; c < nn; c++)
                    if (vm_dist(w, cap[near[c]]) <= rc)
                        v = (float)I_CAPSULE;
                if (v < 0)
                    v = tissue_at(m, &sc, w, bx, &label);
                double s = v * (1 + o->bias * (bias_axis(0, xr) + by + bz));
                if (sigma > 0) {
                    double n1, n2;
                    rng_normal2(&rs, &n1, &n2);
                    s = sqrt((s + sigma * n1) * (s + sigma * n1) + sigma * n2 * sigma * n2);
                }
                size_t idx = solver_volume_index(img, i, j, k);
                img->data[idx] = (float)s;
                lab->data[idx] = label;
            }
        }
    }
}

static void truth_bones(const model *m, const model *m0, solver_phantom_truth *t)
{
    t->nbones = 3;
    for (int b = 0; b < 3; b++) {
        const bonedef *d = &bone_defs[b];
        const bone_pose *bp = &m->bp[b];
        solver_phantom_bone *o = &t->bones[b];
        snprintf(o->name, sizeof o->name, "%s", d->name);
        o->label = d->label;
        double QR[9];
        to_ras(o->p, bp->p);
        vm_mat_mul(QR, model_to_ras, bp->R);
        vm_mat_to_quat(o->q, QR);
        double l[3] = {0, -bp->len, 0}, w[3];
        vm_mat_mulv(w, bp->R, l);
        vm_add(w, w, bp->p);
        to_ras(o->distal, w);
        knot k;
        knot_at(d, 0.5, &k);
        double ls[3] = {k.cx, -0.5 * bp->len, k.cz};
        vm_mat_mulv(w, bp->R, ls);
        vm_add(w, w, bp->p);
        to_ras(o->seed, w);
        double Rrel[9];
        vm_mat_transpose(Rrel, m0->bp[b].R);
        double M[9];
        vm_mat_mul(M, bp->R, Rrel);
        double n[3];
        if (b == 0)
            vm_mat_col(n, bp->R, 1);
        else
            vm_copy(n, m->axis);
        t->phi_deg[b] = twist_about(M, n) / DEG;
    }
}

int solver_phantom_forearm(const solver_phantom_opts *o, solver_volume **img,
                           solver_phantom_truth *truth, solver_error *err)
{
    solver_phantom_opts def;
    if (!o) {
        solver_phantom_opts_init(&def);
        o = &def;
    }
    if (!img || !truth)
        return SOLVER_EINVAL;
    int rc = check_opts(o, err);
    if (rc != SOLVER_OK)
        return rc;
    size_t n[3];
    double ext[3] = {EXTENT_XY, EXTENT_XY, EXTENT_Z};
    for (int a = 0; a < 3; a++)
        n[a] = (size_t)ceil(ext[a] / o->voxel_mm[a]);
    double origin[3] = {-0.5 * (double)(n[0] - 1) * o->voxel_mm[0],
                        -0.5 * (double)(n[1] - 1) * o->voxel_mm[1], ORIGIN_Z};
    solver_volume *v = solver_volume_new(n[0], n[1], n[2]);
    solver_volume *lab = solver_volume_new(n[0], n[1], n[2]);
    bbox *boxes = calloc(3 * n[2], sizeof *boxes);
    rc = SOLVER_ENOMEM;
    if (!v || !lab || !boxes) {
        if (err) {
            memset(err, 0, sizeof *err);
            snprintf(err->msg, sizeof err->msg, "phantom: out of memory for %zux%zux%zu voxels",
                     n[0], n[1], n[2]);
        }
        goto fail;
    }
    solver_volume_set_grid(v, o->voxel_mm, origin);
    solver_volume_set_grid(lab, o->voxel_mm, origin);

    model m, m0;
    model_init(&m, o->pose_deg * DEG);
    model_init(&m0, 0);
    double cap[NMARK][3];
    capsules_all(&m, 0.5 * o->capsule_mm, cap);
    for (int b = 0; b < 3; b++)
        bone_slice_boxes(&m, b, origin[2], o->voxel_mm[2], n[2], boxes + (size_t)b * n[2]);
    fill(&m, o, cap, v, lab, boxes);

    solver_phantom_truth t;
    memset(&t, 0, sizeof t);
    t.labels = lab;
    truth_bones(&m, &m0, &t);
    t.nmarkers = NMARK;
    for (int i = 0; i < NMARK; i++) {
        snprintf(t.marker_names[i], sizeof t.marker_names[i], "%s", capsule_defs[i].name);
        to_ras(t.markers[i], cap[i]);
        t.marker_bone[i] = capsule_defs[i].bone;
    }
    double le[3], lw[3];
    vm_sub(le, cap[M_RELB], cap[M_RELM]);
    vm_sub(lw, cap[M_RWRA], cap[M_RWRB]);
    double th = signed_angle(le, lw, m.axis) / DEG;
    t.theta_deg = th <= -90 ? th + 360 : th;
    free(boxes);
    *img = v;
    *truth = t;
    return SOLVER_OK;

fail:
    free(boxes);
    solver_volume_free(lab);
    solver_volume_free(v);
    return rc;
}
