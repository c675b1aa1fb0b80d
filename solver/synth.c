/* synth.c - synthetic marker sessions with ground truth (see synth.h). */
#include <ctype.h>
#include <math.h>
#include <stdbool.h>
#include <stdlib.h>
#include <string.h>

#include "synth.h"
#include "vecmath.h"

#define DEG (M_PI / 180.0)
#define SKID_MAX_JOINTS 6       /* joints kept per marker for the skid law */
#define SKID_JOINT_SOFT_MM 50.0 /* softening of the 1/d joint weights */
#define SKID_ANGLE_SCALE 0.5    /* rad: tanh scale of the skid law */

typedef enum role {
    ROLE_OTHER = 0,
    ROLE_PELVIS,
    ROLE_TRUNK,
    ROLE_NECK,
    ROLE_HEAD,
    ROLE_CLAVICLE,
    ROLE_HUMERUS,
    ROLE_ULNA,
    ROLE_RADIUS, /* also a single forearm bone */
    ROLE_HAND,
    ROLE_FEMUR,
    ROLE_TIBIA,
    ROLE_FOOT,
    ROLE_TOES,
    ROLE_COUNT
} role;

static const char *const role_names[ROLE_COUNT] = {
    "other", "pelvis", "trunk", "neck",  "head",  "clavicle", "humerus",
    "ulna",  "radius", "hand",  "femur", "tibia", "foot",     "toes",
};

/* Skin mobility per role: the k_role factor of the skid law (synth.h). */
static const double role_skid[ROLE_COUNT] = {
    [ROLE_OTHER] = 0.5,  [ROLE_PELVIS] = 0.5,   [ROLE_TRUNK] = 0.5,   [ROLE_NECK] = 0.2,
    [ROLE_HEAD] = 0.2,   [ROLE_CLAVICLE] = 0.3, [ROLE_HUMERUS] = 0.8, [ROLE_ULNA] = 0.6,
    [ROLE_RADIUS] = 0.6, [ROLE_HAND] = 0.3,     [ROLE_FEMUR] = 1.0,   [ROLE_TIBIA] = 0.6,
    [ROLE_FOOT] = 0.3,   [ROLE_TOES] = 0.3,
};

typedef struct synth_bone {
    role role;
    int side;             /* -1 left, +1 right, 0 midline */
    double share;         /* fraction of a distributed chain angle (trunk, neck+head) */
    bool twist_only;      /* radius hanging off an ulna: it only pronates */
    double twist_axis[3]; /* bone-local axis of that pronation */
} synth_bone;

typedef struct synth_marker {
    double u[3]; /* skid direction, bone-local unit */
    double a[3]; /* skid sensitivity axis, bone-local unit */
    double k;    /* skid_mm * k_role */
    int njoints;
    int joint[SKID_MAX_JOINTS]; /* bone whose own joint moves this skin */
    double w[SKID_MAX_JOINTS];  /* normalised weights */
} synth_marker;

typedef struct rng {
    uint64_t s[4];
    bool has_spare;
    double spare;
} rng;

struct solver_synth {
    const solver_subject *subject;
    solver_synth_config cfg;
    synth_bone *bones;     /* [nbones] */
    synth_marker *markers; /* [nmarkers] */
    double fwd[3];         /* horizontal walking direction, world */
    double lat[3];         /* horizontal right, world */
    double occ_enter;      /* P(visible -> missing) per frame */
    double occ_stay;       /* P(missing -> missing) per frame */
    /* per-frame state */
    size_t frame;
    rng rng;
    rng mrng;            /* mislabel draws (a separate stream) */
    bool *missing;       /* [nmarkers] occlusion chain state */
    bool *swapped;       /* [nmarkers] mislabel scratch */
    double (*rotvec)[3]; /* [nbones] joint rotation vectors of this frame */
    solver_pose *poses;  /* [nbones] scratch when the caller passes no truth */
};

/* ---------------------------------------------------------------- PRNG --- */

/* xoshiro256** seeded through splitmix64 (public-domain algorithms by
 * Blackman and Vigna, written here from their description). */
static uint64_t splitmix64(uint64_t *x)
{
    uint64_t z = (*x += 0x9e3779b97f4a7c15ull);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ull;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebull;
    return z ^ (z >> 31);
}

static void rng_seed(rng *r, uint64_t seed)
{
    uint64_t x = seed;
    for (int i = 0; i < 4; i++)
        r->s[i] = splitmix64(&x);
    r->has_spare = false;
    r->spare = 0;
}

static inline uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

static uint64_t rng_next(rng *r)
{
    uint64_t *s = r->s;
    uint64_t out = rotl(s[1] * 5, 7) * 9;
    uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return out;
}

/* Uniform in [0, 1). */
static double rng_uniform(rng *r) { return (double)(rng_next(r) >> 11) * 0x1.0p-53; }

/* Standard normal (Box-Muller, the second value kept for the next call). */
static double rng_gauss(rng *r)
{
    if (r->has_spare) {
        r->has_spare = false;
        return r->spare;
    }
    double u1 = 1.0 - rng_uniform(r); /* (0, 1]: log() stays finite */
    double u2 = rng_uniform(r);
    double rad = sqrt(-2.0 * log(u1));
    r->spare = rad * sin(2 * M_PI * u2);
    r->has_spare = true;
    return rad * cos(2 * M_PI * u2);
}

static void rng_unit(rng *r, double v[3])
{
    double n;
    do {
        vm_set(v, rng_gauss(r), rng_gauss(r), rng_gauss(r));
        n = vm_norm(v);
    } while (n < 1e-6);
    vm_scale(v, v, 1.0 / n);
}

/* -------------------------------------------------------------- motions --- */

const char *solver_synth_motion_name(solver_synth_motion m)
{
    switch (m) {
    case SOLVER_SYNTH_WALK: return "walk";
    case SOLVER_SYNTH_TWIST: return "twist";
    case SOLVER_SYNTH_ROM: return "rom";
    case SOLVER_SYNTH_RUN: return "run";
    }
    return "?";
}

int solver_synth_motion_parse(const char *name, solver_synth_motion *out)
{
    static const solver_synth_motion all[] = {SOLVER_SYNTH_WALK, SOLVER_SYNTH_TWIST,
                                              SOLVER_SYNTH_ROM, SOLVER_SYNTH_RUN};
    if (!name || !out)
        return SOLVER_EINVAL;
    for (size_t i = 0; i < sizeof all / sizeof all[0]; i++)
        if (!strcmp(name, solver_synth_motion_name(all[i]))) {
            *out = all[i];
            return 0;
        }
    return SOLVER_EINVAL;
}

void solver_synth_config_init(solver_synth_config *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    cfg->motion = SOLVER_SYNTH_WALK;
    cfg->rate = 100;
    cfg->seed = 1;
}

int solver_synth_config_check(const solver_synth_config *cfg, const char **why)
{
    const char *msg = NULL;
    if (!cfg)
        msg = "config is NULL";
    else if (!strcmp(solver_synth_motion_name(cfg->motion), "?"))
        msg = "motion: unknown";
    else if (!(cfg->rate > 0 && cfg->rate <= 2000))
        msg = "rate: must be in (0, 2000] Hz";
    else if (!(cfg->noise_mm >= 0 && isfinite(cfg->noise_mm)))
        msg = "noise_mm: must be finite and >= 0";
    else if (!(cfg->skid_mm >= 0 && isfinite(cfg->skid_mm)))
        msg = "skid_mm: must be finite and >= 0";
    else if (!(cfg->occlude >= 0 && cfg->occlude < 1))
        msg = "occlude: must be in [0, 1)";
    else if (!(cfg->occlude_run >= 0 && isfinite(cfg->occlude_run)))
        msg = "occlude_run: must be finite and >= 0";
    else if (!(cfg->mislabel >= 0 && cfg->mislabel <= 0.5))
        msg = "mislabel: must be in [0, 0.5]";
    else if (!(cfg->skid_min_mm >= 0 && cfg->skid_min_mm <= cfg->skid_mm))
        msg = "skid_min_mm: must be in [0, skid_mm]";
    if (msg) {
        if (why)
            *why = msg;
        return SOLVER_EINVAL;
    }
    return 0;
}

/* Joint angles of one bone, bone-local, radians: flex about z, abd about x,
 * axial about y; applied as Rz(flex) Rx(abd) Ry(axial). */
typedef struct angles {
    double flex, abd, axial;
} angles;

/* Root path and orientation change. */
typedef struct root_motion {
    double fwd_mm, lat_mm, up_mm;
    angles a; /* pelvis-local: tilt about z, obliquity about x, rotation about y */
} root_motion;

static double wrap01(double x) { return x - floor(x); }

/* Gaussian bump on the gait cycle, centre c and width w (cycle fractions). */
static double bump(double phase, double c, double w)
{
    double d = wrap01(phase - c + 0.5) - 0.5;
    return exp(-0.5 * (d / w) * (d / w));
}

typedef struct gait {
    double stride_s, speed_mm_s, bob_mm, sway_mm;
    double hip_mean, hip_amp, knee_base, knee_load, knee_swing, knee_swing_c, ankle_amp;
    double shoulder_amp, elbow_mean, elbow_amp, pelvis_rot, pelvis_obl, trunk_lean;
} gait;

static const gait gait_walk = {
    .stride_s = 1.1,
    .speed_mm_s = 1300,
    .bob_mm = 12,
    .sway_mm = 20,
    .hip_mean = 5,
    .hip_amp = 22,
    .knee_base = 3,
    .knee_load = 14,
    .knee_swing = 57,
    .knee_swing_c = 0.72,
    .ankle_amp = 15,
    .shoulder_amp = 15,
    .elbow_mean = 25,
    .elbow_amp = 10,
    .pelvis_rot = 5,
    .pelvis_obl = 4,
    .trunk_lean = 3,
};

static const gait gait_run = {
    .stride_s = 0.7,
    .speed_mm_s = 3500,
    .bob_mm = 35,
    .sway_mm = 10,
    .hip_mean = 12,
    .hip_amp = 35,
    .knee_base = 10,
    .knee_load = 25,
    .knee_swing = 95,
    .knee_swing_c = 0.68,
    .ankle_amp = 20,
    .shoulder_amp = 30,
    .elbow_mean = 85,
    .elbow_amp = 12,
    .pelvis_rot = 8,
    .pelvis_obl = 5,
    .trunk_lean = 10,
};

/* Angles of a bone of role r and side s at time t in a gait (walk, run).
 * phase 0 is heel strike of that side's leg. */
static angles gait_angles(const gait *g, role r, int side, double t)
{
    angles a = {0, 0, 0};
    double phl = wrap01(t / g->stride_s);
    double ph = side > 0 ? wrap01(phl + 0.5) : phl; /* own leg */
    double pho = wrap01(ph + 0.5);                  /* opposite leg */
    double c = cos(2 * M_PI * ph), sn = sin(2 * M_PI * ph);
    double sgn = side < 0 ? 1.0 : -1.0; /* abduction of a left limb is +x */
    switch (r) {
    case ROLE_FEMUR:
        a.flex = (g->hip_mean + g->hip_amp * cos(2 * M_PI * ph + 0.3)) * DEG;
        a.abd = sgn * (2 + 4 * sn) * DEG;
        a.axial = sgn * 5 * sn * DEG;
        break;
    case ROLE_TIBIA: {
        double knee = g->knee_base + g->knee_load * bump(ph, 0.15, 0.07) +
                      g->knee_swing * bump(ph, g->knee_swing_c, 0.12);
        a.flex = -knee * DEG;
        break;
    }
    case ROLE_FOOT: a.flex = g->ankle_amp * sin(2 * M_PI * (ph - 0.1)) * DEG; break;
    case ROLE_TOES: a.flex = 20 * bump(ph, 0.6, 0.06) * DEG; break;
    case ROLE_HUMERUS: /* swings with the opposite leg */
        a.flex = g->shoulder_amp * cos(2 * M_PI * pho + 0.3) * DEG;
        a.abd = sgn * 8 * DEG;
        break;
    case ROLE_ULNA:
    case ROLE_RADIUS:
        a.flex = (g->elbow_mean + g->elbow_amp * cos(2 * M_PI * pho + 0.6)) * DEG;
        if (r == ROLE_RADIUS) /* the forearm hangs a little pronated */
            a.axial = sgn * 10 * DEG;
        break;
    case ROLE_HAND: a.flex = 5 * c * DEG; break;
    case ROLE_TRUNK:
        a.flex = -g->trunk_lean * DEG;
        a.axial = -4 * sin(2 * M_PI * phl) * DEG;
        a.abd = 2 * sin(4 * M_PI * phl) * DEG;
        break;
    case ROLE_NECK:
    case ROLE_HEAD:
        a.flex = 3 * sin(4 * M_PI * phl) * DEG;
        a.axial = 4 * sin(2 * M_PI * phl) * DEG;
        break;
    default: break;
    }
    return a;
}

static root_motion gait_root(const gait *g, double t)
{
    double phl = wrap01(t / g->stride_s);
    root_motion m;
    m.fwd_mm = g->speed_mm_s * t;
    m.lat_mm = g->sway_mm * sin(2 * M_PI * phl);
    m.up_mm = g->bob_mm * cos(4 * M_PI * (phl - 0.3));
    m.a.flex = 2 * cos(4 * M_PI * phl) * DEG;
    m.a.abd = g->pelvis_obl * sin(4 * M_PI * phl) * DEG;
    m.a.axial = g->pelvis_rot * sin(2 * M_PI * phl) * DEG;
    return m;
}

/* Slow sinusoid with period p seconds and phase offset o (rad). */
static double osc(double t, double p, double o) { return sin(2 * M_PI * t / p + o); }

static angles twist_angles(role r, int side, double t)
{
    angles a = {0, 0, 0};
    double sgn = side < 0 ? 1.0 : -1.0;
    double o = side < 0 ? 1.3 : 0; /* the two arms out of step */
    switch (r) {
    case ROLE_HUMERUS:
        a.flex = (30 + 30 * osc(t, 5.0, o)) * DEG;
        a.abd = sgn * (20 + 15 * osc(t, 3.7, o)) * DEG;
        a.axial = sgn * 20 * osc(t, 4.3, o) * DEG;
        break;
    case ROLE_ULNA:
    case ROLE_RADIUS:
        a.flex = (60 + 45 * osc(t, 3.1, o)) * DEG;
        /* pronation (+) / supination (-), +-80 deg about the forearm axis */
        if (r == ROLE_RADIUS)
            a.axial = sgn * 80 * osc(t, 2.0, o) * DEG;
        break;
    case ROLE_HAND:
        a.flex = 30 * osc(t, 1.7, o) * DEG;
        a.abd = sgn * 15 * osc(t, 2.3, o) * DEG;
        break;
    case ROLE_CLAVICLE: a.abd = sgn * 5 * osc(t, 5.0, o + 0.5) * DEG; break;
    case ROLE_TRUNK: a.axial = 5 * osc(t, 6.0, 0) * DEG; break;
    default: break;
    }
    return a;
}

static angles rom_angles(role r, int side, double t)
{
    angles a = {0, 0, 0};
    double sgn = side < 0 ? 1.0 : -1.0;
    double o = side < 0 ? 0.0 : 2.1;
    switch (r) {
    case ROLE_FEMUR: /* hip circles */
        a.flex = (25 + 35 * osc(t, 4.0, o)) * DEG;
        a.abd = sgn * (15 + 20 * osc(t, 4.0, o + M_PI / 2)) * DEG;
        a.axial = sgn * 20 * osc(t, 6.1, o) * DEG;
        break;
    case ROLE_TIBIA: /* 0..100 deg */
        a.flex = -(50 - 50 * cos(2 * M_PI * t / 3.3 + o)) * DEG;
        break;
    case ROLE_FOOT:
        a.flex = 25 * osc(t, 2.2, o) * DEG;
        a.abd = sgn * 15 * osc(t, 2.9, o) * DEG;
        break;
    case ROLE_TOES: a.flex = 20 * osc(t, 1.9, o) * DEG; break;
    case ROLE_HUMERUS: /* shoulder circles */
        a.flex = (40 + 60 * osc(t, 4.5, o)) * DEG;
        a.abd = sgn * (50 + 40 * osc(t, 4.5, o + M_PI / 2)) * DEG;
        a.axial = sgn * 30 * osc(t, 5.3, o) * DEG;
        break;
    case ROLE_ULNA:
    case ROLE_RADIUS:
        a.flex = (65 - 60 * cos(2 * M_PI * t / 2.7 + o)) * DEG;
        if (r == ROLE_RADIUS)
            a.axial = sgn * 60 * osc(t, 3.9, o) * DEG;
        break;
    case ROLE_HAND:
        a.flex = 40 * osc(t, 2.1, o) * DEG;
        a.abd = sgn * 20 * osc(t, 2.6, o) * DEG;
        break;
    case ROLE_CLAVICLE: a.abd = sgn * 10 * osc(t, 4.5, o) * DEG; break;
    case ROLE_TRUNK: /* forward bending 0..40, side bending, axial twist */
        a.flex = -(20 - 20 * cos(2 * M_PI * t / 7.0)) * DEG;
        a.abd = 20 * osc(t, 5.5, 0) * DEG;
        a.axial = 30 * osc(t, 6.5, 0) * DEG;
        break;
    case ROLE_NECK:
    case ROLE_HEAD:
        a.flex = 30 * osc(t, 3.5, 0) * DEG;
        a.axial = 45 * osc(t, 5.0, 0) * DEG;
        break;
    default: break;
    }
    return a;
}

static root_motion still_root(const solver_synth_config *cfg, double t)
{
    root_motion m = {0, 0, 0, {0, 0, 0}};
    if (cfg->motion == SOLVER_SYNTH_ROM) { /* the pelvis tilts and turns a little */
        m.a.flex = 10 * osc(t, 8.0, 0) * DEG;
        m.a.abd = 5 * osc(t, 6.0, 0) * DEG;
        m.a.axial = 10 * osc(t, 9.0, 0) * DEG;
    }
    m.up_mm = 5 * osc(t, 4.0, 0); /* sway while standing */
    m.lat_mm = 10 * osc(t, 6.0, 0.7);
    return m;
}

static void angles_quat(double q[4], const angles *a)
{
    static const double X[3] = {1, 0, 0}, Y[3] = {0, 1, 0}, Z[3] = {0, 0, 1};
    double qz[4], qx[4], qy[4];
    vm_quat_axis_angle(qz, Z, a->flex);
    vm_quat_axis_angle(qx, X, a->abd);
    vm_quat_axis_angle(qy, Y, a->axial);
    vm_quat_mul(q, qz, qx);
    vm_quat_mul(q, q, qy);
}

static void quat_rotvec(double v[3], const double q_in[4])
{
    double q[4] = {q_in[0], q_in[1], q_in[2], q_in[3]};
    vm_quat_canon(q);
    double s = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    if (s < 1e-12) {
        vm_set(v, 2 * q[0], 2 * q[1], 2 * q[2]);
        return;
    }
    double ang = 2 * atan2(s, q[3]);
    vm_set(v, q[0] / s * ang, q[1] / s * ang, q[2] / s * ang);
}

/* Joint rotation of bone b at time t (relative to rest, bone-local). */
static void joint_quat(const solver_synth *sy, size_t b, double t, double q[4])
{
    const synth_bone *sb = &sy->bones[b];
    angles a = {0, 0, 0};
    if (sy->subject->bones[b].parent < 0) {
        root_motion m = (sy->cfg.motion == SOLVER_SYNTH_WALK)  ? gait_root(&gait_walk, t)
                        : (sy->cfg.motion == SOLVER_SYNTH_RUN) ? gait_root(&gait_run, t)
                                                               : still_root(&sy->cfg, t);
        a = m.a;
    } else {
        switch (sy->cfg.motion) {
        case SOLVER_SYNTH_WALK: a = gait_angles(&gait_walk, sb->role, sb->side, t); break;
        case SOLVER_SYNTH_RUN: a = gait_angles(&gait_run, sb->role, sb->side, t); break;
        case SOLVER_SYNTH_TWIST: a = twist_angles(sb->role, sb->side, t); break;
        case SOLVER_SYNTH_ROM: a = rom_angles(sb->role, sb->side, t); break;
        }
        if (sb->twist_only) { /* a radius under its ulna: pronation only */
            vm_quat_axis_angle(q, sb->twist_axis, a.axial);
            return;
        }
        if (sb->share > 0) {
            a.flex *= sb->share;
            a.abd *= sb->share;
            a.axial *= sb->share;
        }
    }
    angles_quat(q, &a);
}

static void root_path(const solver_synth *sy, const solver_bone *root, double t, double p[3])
{
    root_motion m = (sy->cfg.motion == SOLVER_SYNTH_WALK)  ? gait_root(&gait_walk, t)
                    : (sy->cfg.motion == SOLVER_SYNTH_RUN) ? gait_root(&gait_run, t)
                                                           : still_root(&sy->cfg, t);
    const double up[3] = {0, 0, 1};
    vm_copy(p, root->rest_p);
    vm_axpy(p, p, m.fwd_mm, sy->fwd);
    vm_axpy(p, p, m.lat_mm, sy->lat);
    vm_axpy(p, p, m.up_mm, up);
}

/* Forward kinematics of every bone at time t into poses; rotvec (optional)
 * receives each bone's joint rotation vector. */
static void kinematics(const solver_synth *sy, double t, solver_pose *poses, double (*rotvec)[3])
{
    const solver_subject *s = sy->subject;
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone *bn = &s->bones[b];
        solver_pose *P = &poses[b];
        double j[4];
        joint_quat(sy, b, t, j);
        if (rotvec)
            quat_rotvec(rotvec[b], j);
        if (bn->parent < 0) {
            root_path(sy, bn, t, P->p);
            vm_quat_mul(P->q, bn->rest_q, j);
            memcpy(P->q_rel, P->q, sizeof P->q_rel);
        } else {
            const solver_pose *pp = &poses[bn->parent];
            double off[3];
            vm_quat_rotate(off, pp->q, bn->joint_in_parent);
            vm_add(P->p, pp->p, off);
            vm_quat_mul(P->q_rel, bn->rest_q_rel, j);
            vm_quat_mul(P->q, pp->q, P->q_rel);
        }
        vm_quat_canon(P->q);
        vm_quat_canon(P->q_rel);
        P->state = SOLVER_TRACKED;
        P->err_mm = 0;
        P->markers = 0;
    }
}

/* ------------------------------------------------------ classification --- */

static bool has(const char *lower, const char *word) { return strstr(lower, word) != NULL; }

static role role_from_unity(const char *u)
{
    if (!u[0])
        return ROLE_OTHER;
    const char *n = u;
    if (!strncmp(n, "Left", 4))
        n += 4;
    else if (!strncmp(n, "Right", 5))
        n += 5;
    static const struct {
        const char *name;
        role r;
    } map[] = {
        {"Hips", ROLE_PELVIS},       {"Spine", ROLE_TRUNK},      {"Chest", ROLE_TRUNK},
        {"UpperChest", ROLE_TRUNK},  {"Neck", ROLE_NECK},        {"Head", ROLE_HEAD},
        {"Shoulder", ROLE_CLAVICLE}, {"UpperArm", ROLE_HUMERUS}, {"LowerArm", ROLE_RADIUS},
        {"Hand", ROLE_HAND},         {"UpperLeg", ROLE_FEMUR},   {"LowerLeg", ROLE_TIBIA},
        {"Foot", ROLE_FOOT},         {"Toes", ROLE_TOES},
    };
    for (size_t i = 0; i < sizeof map / sizeof map[0]; i++)
        if (!strcmp(n, map[i].name))
            return map[i].r;
    return ROLE_OTHER;
}

/* Side from the name: "Left..", "l_..", "..._l", "L" + capital (PiG "LFE"). */
static int side_from_name(const char *name, const char *lower)
{
    size_t n = strlen(lower);
    if (has(lower, "left"))
        return -1;
    if (has(lower, "right"))
        return 1;
    if (n >= 2 && (lower[0] == 'l' || lower[0] == 'r') &&
        (lower[1] == '_' || lower[1] == '.' || lower[1] == '-' || lower[1] == ' '))
        return lower[0] == 'l' ? -1 : 1;
    if (n >= 2 && (lower[n - 1] == 'l' || lower[n - 1] == 'r') &&
        (lower[n - 2] == '_' || lower[n - 2] == '.' || lower[n - 2] == '-' || lower[n - 2] == ' '))
        return lower[n - 1] == 'l' ? -1 : 1;
    if (n >= 2 && (name[0] == 'L' || name[0] == 'R') && isupper((unsigned char)name[1]))
        return name[0] == 'L' ? -1 : 1;
    return 0;
}

static role role_from_name(const char *lower)
{
    static const struct {
        const char *word;
        role r;
    } words[] = {
        /* order matters: "forearm" before "arm", "toe" before "foot" */
        {"radius", ROLE_RADIUS},    {"ulna", ROLE_ULNA},         {"forearm", ROLE_RADIUS},
        {"lowerarm", ROLE_RADIUS},  {"lower_arm", ROLE_RADIUS},  {"humer", ROLE_HUMERUS},
        {"upperarm", ROLE_HUMERUS}, {"upper_arm", ROLE_HUMERUS}, {"clavic", ROLE_CLAVICLE},
        {"scapul", ROLE_CLAVICLE},  {"shoulder", ROLE_CLAVICLE}, {"hand", ROLE_HAND},
        {"carp", ROLE_HAND},        {"finger", ROLE_HAND},       {"femur", ROLE_FEMUR},
        {"thigh", ROLE_FEMUR},      {"upperleg", ROLE_FEMUR},    {"upper_leg", ROLE_FEMUR},
        {"tibia", ROLE_TIBIA},      {"fibula", ROLE_TIBIA},      {"shank", ROLE_TIBIA},
        {"shin", ROLE_TIBIA},       {"lowerleg", ROLE_TIBIA},    {"lower_leg", ROLE_TIBIA},
        {"toe", ROLE_TOES},         {"phalan", ROLE_TOES},       {"foot", ROLE_FOOT},
        {"calcan", ROLE_FOOT},      {"talus", ROLE_FOOT},        {"pelvis", ROLE_PELVIS},
        {"sacrum", ROLE_PELVIS},    {"hips", ROLE_PELVIS},       {"thorax", ROLE_TRUNK},
        {"chest", ROLE_TRUNK},      {"spine", ROLE_TRUNK},       {"torso", ROLE_TRUNK},
        {"trunk", ROLE_TRUNK},      {"lumbar", ROLE_TRUNK},      {"abdomen", ROLE_TRUNK},
        {"neck", ROLE_NECK},        {"cervic", ROLE_NECK},       {"head", ROLE_HEAD},
        {"skull", ROLE_HEAD},       {"arm", ROLE_HUMERUS},       {"leg", ROLE_FEMUR},
    };
    for (size_t i = 0; i < sizeof words / sizeof words[0]; i++)
        if (has(lower, words[i].word))
            return words[i].r;
    /* Plug-in Gait segment codes, side letter stripped */
    static const struct {
        const char *code;
        role r;
    } codes[] = {
        {"pel", ROLE_PELVIS}, {"trx", ROLE_TRUNK}, {"hed", ROLE_HEAD}, {"cl", ROLE_CLAVICLE},
        {"hu", ROLE_HUMERUS}, {"ra", ROLE_RADIUS}, {"hn", ROLE_HAND},  {"fe", ROLE_FEMUR},
        {"ti", ROLE_TIBIA},   {"fo", ROLE_FOOT},   {"to", ROLE_TOES},
    };
    const char *c = lower;
    if ((c[0] == 'l' || c[0] == 'r') && c[1])
        c++;
    for (size_t i = 0; i < sizeof codes / sizeof codes[0]; i++)
        if (!strcmp(c, codes[i].code) || !strcmp(lower, codes[i].code))
            return codes[i].r;
    return ROLE_OTHER;
}

/* The forearm pronates about the line from the radial head (the radius
 * origin, at the elbow) to the ulnar head: use the ulna's marker farthest
 * from the elbow (the ulnar styloid) at rest, in the radius frame; the radius
 * long axis when the ulna has no marker. */
static void twist_axis(const solver_subject *s, size_t rad, int ulna, double axis[3])
{
    const solver_bone *r = &s->bones[rad], *u = &s->bones[ulna];
    double Rr[9], Ru[9], best = 0;
    vm_set(axis, 0, 1, 0);
    vm_quat_to_mat(Rr, r->rest_q);
    vm_quat_to_mat(Ru, u->rest_q);
    for (size_t m = 0; m < s->nmarkers; m++) {
        if (s->markers[m].bone != ulna)
            continue;
        double w[3], d[3], l[3];
        vm_mat_mulv(w, Ru, s->markers[m].pos);
        vm_add(w, w, u->rest_p);
        vm_sub(d, w, r->rest_p);
        double n = vm_norm(d);
        if (n > best) {
            best = n;
            vm_mat_tmulv(l, Rr, d);
            vm_scale(axis, l, 1.0 / n);
        }
    }
}

static void classify(solver_synth *sy)
{
    const solver_subject *s = sy->subject;
    const solver_bone *root = &s->bones[0];
    double right[3];
    const double Z[3] = {0, 0, 1};
    vm_quat_rotate(right, root->rest_q, Z);

    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone *bn = &s->bones[b];
        synth_bone *sb = &sy->bones[b];
        char lower[SOLVER_NAME_MAX];
        size_t i;
        for (i = 0; bn->name[i] && i + 1 < sizeof lower; i++)
            lower[i] = (char)tolower((unsigned char)bn->name[i]);
        lower[i] = 0;

        role r = ROLE_OTHER;
        if (has(lower, "radius") || has(lower, "ulna"))
            r = role_from_name(lower);
        if (r == ROLE_OTHER)
            r = role_from_unity(bn->unity);
        if (r == ROLE_OTHER)
            r = role_from_name(lower);
        if (bn->parent < 0)
            r = ROLE_PELVIS;
        sb->role = r;

        int side = 0;
        if (!strncmp(bn->unity, "Left", 4))
            side = -1;
        else if (!strncmp(bn->unity, "Right", 5))
            side = 1;
        else
            side = side_from_name(bn->name, lower);
        if (side == 0 && r != ROLE_PELVIS && r != ROLE_TRUNK && r != ROLE_NECK && r != ROLE_HEAD &&
            r != ROLE_OTHER) {
            /* limb bone with a neutral name: where does it lie? */
            double mid[3], d[3];
            vm_quat_rotate(mid, bn->rest_q, bn->distal);
            vm_axpy(mid, bn->rest_p, 0.5, mid);
            vm_sub(d, mid, root->rest_p);
            double lat = vm_dot(d, right);
            if (fabs(lat) > 20)
                side = lat > 0 ? 1 : -1;
        }
        sb->side = side;
        sb->share = 0;
        sb->twist_only = false;
    }

    /* Chains sharing one angle: the trunk bones, and neck + head. */
    size_t ntrunk = 0, nhead = 0;
    for (size_t b = 0; b < s->nbones; b++) {
        ntrunk += sy->bones[b].role == ROLE_TRUNK;
        nhead += sy->bones[b].role == ROLE_NECK || sy->bones[b].role == ROLE_HEAD;
    }
    for (size_t b = 0; b < s->nbones; b++) {
        synth_bone *sb = &sy->bones[b];
        if (sb->role == ROLE_TRUNK && ntrunk > 1)
            sb->share = 1.0 / (double)ntrunk;
        if ((sb->role == ROLE_NECK || sb->role == ROLE_HEAD) && nhead > 1)
            sb->share = 1.0 / (double)nhead;
    }

    /* A radius whose parent is the ulna only pronates (the ulna carries the
     * elbow); a radius beside the ulna, or a single forearm bone, does both. */
    for (size_t b = 0; b < s->nbones; b++) {
        int par = s->bones[b].parent;
        sy->bones[b].twist_only =
            sy->bones[b].role == ROLE_RADIUS && par >= 0 && sy->bones[par].role == ROLE_ULNA;
        if (sy->bones[b].twist_only)
            twist_axis(s, b, par, sy->bones[b].twist_axis);
    }
}

/* ------------------------------------------------------------------ skid --- */

static void setup_skid(solver_synth *sy)
{
    const solver_subject *s = sy->subject;
    rng r;
    rng_seed(&r, sy->cfg.seed ^ 0x5eed5eed5eed5eedull);
    for (size_t m = 0; m < s->nmarkers; m++) {
        const solver_marker *mk = &s->markers[m];
        synth_marker *sm = &sy->markers[m];
        size_t b = (size_t)mk->bone;
        rng_unit(&r, sm->u);
        rng_unit(&r, sm->a);
        sm->k = sy->cfg.skid_mm * role_skid[sy->bones[b].role];
        if (sm->k < sy->cfg.skid_min_mm)
            sm->k = sy->cfg.skid_min_mm;
        sm->njoints = 0;
        double wsum = 0;
        /* candidate joints: own (not for the root) and the children's, each
         * at its centre in this bone's frame */
        for (size_t c = 0; c < s->nbones; c++) {
            double centre[3];
            if (c == b && s->bones[b].parent >= 0)
                vm_set(centre, 0, 0, 0);
            else if (s->bones[c].parent == (int)b)
                vm_copy(centre, s->bones[c].joint_in_parent);
            else
                continue;
            double w = 1.0 / (vm_dist(centre, mk->pos) + SKID_JOINT_SOFT_MM);
            int slot = sm->njoints;
            if (slot == SKID_MAX_JOINTS) { /* keep the strongest */
                slot = 0;
                for (int k = 1; k < SKID_MAX_JOINTS; k++)
                    if (sm->w[k] < sm->w[slot])
                        slot = k;
                if (sm->w[slot] >= w)
                    continue;
            } else {
                sm->njoints++;
            }
            sm->joint[slot] = (int)c;
            sm->w[slot] = w;
        }
        for (int k = 0; k < sm->njoints; k++)
            wsum += sm->w[k];
        for (int k = 0; k < sm->njoints; k++)
            sm->w[k] /= wsum;
    }
}

static void skid_offset(const solver_synth *sy, size_t m, double d[3])
{
    const synth_marker *sm = &sy->markers[m];
    double s = 0;
    for (int k = 0; k < sm->njoints; k++)
        s += sm->w[k] * tanh(vm_dot(sm->a, sy->rotvec[sm->joint[k]]) / SKID_ANGLE_SCALE);
    vm_scale(d, sm->u, sm->k * s);
}

/* ------------------------------------------------------------------- API --- */

void solver_synth_free(solver_synth *sy)
{
    if (!sy)
        return;
    free(sy->bones);
    free(sy->markers);
    free(sy->missing);
    free(sy->swapped);
    free(sy->rotvec);
    free(sy->poses);
    free(sy);
}

void solver_synth_reset(solver_synth *sy)
{
    if (!sy)
        return;
    sy->frame = 0;
    rng_seed(&sy->rng, sy->cfg.seed);
    rng_seed(&sy->mrng, sy->cfg.seed ^ 0x6d69736c6162656cull);
    /* start each occlusion chain in its stationary distribution */
    for (size_t m = 0; m < sy->subject->nmarkers; m++) {
        double u = rng_uniform(&sy->rng); /* drawn even when unused: see next() */
        sy->missing[m] = sy->cfg.occlude > 0 && u < sy->cfg.occlude;
    }
}

int solver_synth_new(const solver_subject *subject, const solver_synth_config *cfg,
                     solver_synth **out)
{
    if (!subject || !out || subject->nbones == 0 || solver_synth_config_check(cfg, NULL) != 0)
        return SOLVER_EINVAL;
    for (size_t m = 0; m < subject->nmarkers; m++)
        if (subject->markers[m].bone < 0 || (size_t)subject->markers[m].bone >= subject->nbones)
            return SOLVER_EINVAL;
    if (subject->bones[0].parent >= 0)
        return SOLVER_EINVAL;

    solver_synth *sy = calloc(1, sizeof *sy);
    if (!sy)
        return SOLVER_ENOMEM;
    size_t nb = subject->nbones, nm = subject->nmarkers;
    sy->subject = subject;
    sy->cfg = *cfg;
    sy->bones = calloc(nb, sizeof *sy->bones);
    sy->markers = calloc(nm ? nm : 1, sizeof *sy->markers);
    sy->missing = calloc(nm ? nm : 1, sizeof *sy->missing);
    sy->swapped = calloc(nm ? nm : 1, sizeof *sy->swapped);
    sy->rotvec = calloc(nb, sizeof *sy->rotvec);
    sy->poses = calloc(nb, sizeof *sy->poses);
    if (!sy->bones || !sy->markers || !sy->missing || !sy->swapped || !sy->rotvec || !sy->poses)
        goto fail;

    /* walking direction: the root's anterior axis made horizontal */
    const double X[3] = {1, 0, 0}, up[3] = {0, 0, 1};
    vm_quat_rotate(sy->fwd, subject->bones[0].rest_q, X);
    sy->fwd[2] = 0;
    if (vm_normalize(sy->fwd) < 1e-6)
        vm_set(sy->fwd, 1, 0, 0);
    vm_cross(sy->lat, sy->fwd, up);

    double p = cfg->occlude, run = cfg->occlude_run;
    if (p > 0 && run > 1.0 / (1.0 - p)) {
        double leave = 1.0 / run;
        sy->occ_stay = 1.0 - leave;
        sy->occ_enter = p * leave / (1.0 - p);
    } else {
        sy->occ_stay = p;
        sy->occ_enter = p;
    }

    classify(sy);
    setup_skid(sy);
    solver_synth_reset(sy);
    *out = sy;
    return 0;
fail:
    solver_synth_free(sy);
    return SOLVER_ENOMEM;
}

size_t solver_synth_frame(const solver_synth *sy) { return sy ? sy->frame : 0; }

const char *solver_synth_bone_role(const solver_synth *sy, size_t b, int *side)
{
    if (!sy || b >= sy->subject->nbones)
        return NULL;
    if (side)
        *side = sy->bones[b].side;
    return role_names[sy->bones[b].role];
}

int solver_synth_pose_at(const solver_synth *sy, double t_s, solver_pose *truth)
{
    if (!sy || !truth || !isfinite(t_s))
        return SOLVER_EINVAL;
    kinematics(sy, t_s, truth, NULL);
    const solver_subject *s = sy->subject;
    for (size_t m = 0; m < s->nmarkers; m++)
        truth[s->markers[m].bone].markers++;
    return 0;
}

/* Swaps about a fraction cfg.mislabel of the visible samples in pairs of
 * nearest neighbours (synth.h). One draw per marker, whatever happens. */
static void mislabel(solver_synth *sy, double *xyz)
{
    size_t nm = sy->subject->nmarkers;
    memset(sy->swapped, 0, nm * sizeof *sy->swapped);
    for (size_t m = 0; m < nm; m++) {
        double u = rng_uniform(&sy->mrng);
        if (sy->swapped[m] || !isfinite(xyz[3 * m]) || !(u < sy->cfg.mislabel / 2))
            continue;
        size_t best = nm;
        double bd = INFINITY;
        for (size_t n = 0; n < nm; n++) {
            if (n == m || sy->swapped[n] || !isfinite(xyz[3 * n]))
                continue;
            double d = vm_dist(xyz + 3 * m, xyz + 3 * n);
            if (d < bd) {
                bd = d;
                best = n;
            }
        }
        if (best == nm)
            continue;
        for (int k = 0; k < 3; k++) {
            double t = xyz[3 * m + k];
            xyz[3 * m + k] = xyz[3 * best + k];
            xyz[3 * best + k] = t;
        }
        sy->swapped[m] = sy->swapped[best] = true;
    }
}

int solver_synth_next(solver_synth *sy, double *xyz, solver_pose *truth)
{
    if (!sy || !xyz)
        return SOLVER_EINVAL;
    const solver_subject *s = sy->subject;
    solver_pose *poses = truth ? truth : sy->poses;
    double t = (double)sy->frame / sy->cfg.rate;
    kinematics(sy, t, poses, sy->rotvec);

    for (size_t m = 0; m < s->nmarkers; m++) {
        const solver_marker *mk = &s->markers[m];
        double *o = xyz + 3 * m;
        /* The draws happen in a fixed order whatever the outcome, so noise
         * and occlusion stay independent of each other and of skid. */
        double u = rng_uniform(&sy->rng);
        double n0 = rng_gauss(&sy->rng), n1 = rng_gauss(&sy->rng), n2 = rng_gauss(&sy->rng);
        bool was = sy->missing[m];
        bool miss = sy->cfg.occlude > 0 && u < (was ? sy->occ_stay : sy->occ_enter);
        sy->missing[m] = miss;
        if (miss) {
            o[0] = o[1] = o[2] = NAN;
            continue;
        }
        const solver_pose *P = &poses[mk->bone];
        double local[3], w[3];
        if (sy->cfg.skid_mm > 0) {
            skid_offset(sy, m, local);
            vm_add(local, local, mk->pos);
        } else {
            vm_copy(local, mk->pos);
        }
        vm_quat_rotate(w, P->q, local);
        vm_add(o, w, P->p);
        double sd = sy->cfg.noise_mm;
        o[0] += sd * n0;
        o[1] += sd * n1;
        o[2] += sd * n2;
        poses[mk->bone].markers++;
    }
    if (sy->cfg.mislabel > 0)
        mislabel(sy, xyz);
    sy->frame++;
    return 0;
}
