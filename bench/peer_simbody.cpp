/* peer_simbody.cpp - bonecap's whole-body solver against the peer, Simbody's
 * Assembler with a Markers goal, on the same skeleton and the same frames.
 *
 * DESIGN. For each (name, subject, trial) triple on the command line:
 *   - the subject JSON is loaded with solver_subject_parse(); the joint of
 *     each bone ("joint": {"type", "axes", "range_deg"}, defaults: root
 *     free, others ball) is read from the same JSON text;
 *   - a Simbody MultibodySystem gets one MobilizedBody per bone: Free for a
 *     free joint, Ball, Pin (hinge about the bone-local axis), Universal (two
 *     bone-local axes), Weld (fixed). The inboard frame sits in the parent at
 *     joint_in_parent rotated by rest_q_rel, so q = 0 is the rest pose;
 *     hinge and universal ranges become Assembler::restrictQ bounds;
 *   - one SimTK::Markers marker per subject marker, same bone, same
 *     bone-local position, same weight (Simbody works in metres);
 *   - the trial's labelled markers are mapped by name onto the subject's;
 *     a missing sample is NaN on both sides (Markers ignores NaN
 *     observations);
 *   - frame 0 is solved cold on both sides (Assembler::assemble(); the
 *     bonecap solver from rest) and not timed; every later frame is timed
 *     alone with clock_gettime(CLOCK_MONOTONIC): for the peer
 *     moveAllObservations + track() + updateFromInternalState(), warm-started
 *     from the previous frame's solution; for bonecap one
 *     solver_global_solve() (solver_solve() in local mode while
 *     solver/global.h does not exist, see PEER_HAVE_GLOBAL);
 *   - the marker residual is the RMS over every observed marker sample of
 *     the distance between the observation and where the solved skeleton
 *     puts that marker, computed the same way for both.
 * One thread, pinned to the CPU it starts on, OpenBLAS at one thread.
 * Prints a table and "BENCH name value unit" lines.
 *
 * Built by `make bench-peer` without -DNDEBUG (Debian's Simbody crashes
 * when its headers see NDEBUG).
 */
#ifdef NDEBUG
#error "build peer_simbody without -DNDEBUG (Debian's libsimbody-dev crashes otherwise)"
#endif

#include <dlfcn.h>
#include <sched.h>
#include <sys/stat.h>
#include <time.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include <jansson.h>

#include "Simbody.h"

extern "C" {
#include "protocol/trial.h"
#include "solver/solve.h"
#include "solver/subject.h"
#ifdef PEER_HAVE_GLOBAL
#include "solver/global.h"
#endif
}

using namespace SimTK;

#ifdef PEER_HAVE_GLOBAL
static const char *const bonecap_mode = "global";
#else
static const char *const bonecap_mode = "local";
#endif

/* ------------------------------------------------------------ helpers --- */

static double now_ns()
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static bool read_file(const char *path, std::string &out)
{
    FILE *f = fopen(path, "rb");
    if (!f)
        return false;
    struct stat st;
    if (fstat(fileno(f), &st) != 0 || !S_ISREG(st.st_mode)) {
        fclose(f);
        errno = EINVAL;
        return false;
    }
    out.resize((size_t)st.st_size);
    bool ok = out.empty() || fread(&out[0], 1, out.size(), f) == out.size();
    fclose(f);
    return ok;
}

/* One core: pin to the CPU we start on, OpenBLAS single-threaded. */
static std::string single_core()
{
    void *set = dlsym(RTLD_DEFAULT, "openblas_set_num_threads");
    void *get = dlsym(RTLD_DEFAULT, "openblas_get_num_threads");
    if (set)
        reinterpret_cast<void (*)(int)>(set)(1);
    int cpu = sched_getcpu();
    bool pinned = false;
    if (cpu >= 0) {
        cpu_set_t cs;
        CPU_ZERO(&cs);
        CPU_SET(cpu, &cs);
        pinned = sched_setaffinity(0, sizeof cs, &cs) == 0;
    }
    char buf[128];
    snprintf(buf, sizeof buf, "%s CPU %d, OpenBLAS threads %d",
             pinned ? "pinned to" : "not pinned, on", cpu,
             get ? reinterpret_cast<int (*)(void)>(get)() : -1);
    return buf;
}

/* World position of bone-local point a under pose (p, q = x,y,z,w). */
static void pose_apply(const double p[3], const double q[4], const double a[3], double out[3])
{
    double x = q[0], y = q[1], z = q[2], w = q[3];
    /* t = 2 q_v x a; out = a + w t + q_v x t + p */
    double tx = 2 * (y * a[2] - z * a[1]), ty = 2 * (z * a[0] - x * a[2]),
           tz = 2 * (x * a[1] - y * a[0]);
    out[0] = a[0] + w * tx + (y * tz - z * ty) + p[0];
    out[1] = a[1] + w * ty + (z * tx - x * tz) + p[1];
    out[2] = a[2] + w * tz + (x * ty - y * tx) + p[2];
}

static Rotation rot_of(const double q[4]) { return Rotation(Quaternion(q[3], q[0], q[1], q[2])); }

/* ------------------------------------------------------------- joints --- */

enum joint_type { J_FREE, J_BALL, J_HINGE, J_UNIVERSAL, J_FIXED };
static const char *const joint_names[] = {"free", "ball", "hinge", "universal", "fixed"};

struct joint_spec {
    joint_type type;
    int naxes;
    double axes[2][3];
    int nrange;
    double range_deg[3][2];
};

static bool read_vec(json_t *a, double *v, size_t n)
{
    if (!json_is_array(a) || json_array_size(a) != n)
        return false;
    for (size_t i = 0; i < n; i++) {
        json_t *x = json_array_get(a, i);
        if (!json_is_number(x))
            return false;
        v[i] = json_number_value(x);
    }
    return true;
}

/* Fills j[b] for every bone of s from the "joint" members of the subject
 * JSON text (bones matched by name). Returns false with why filled. */
static bool parse_joints(const std::string &text, const solver_subject *s,
                         std::vector<joint_spec> &j, std::string &why)
{
    j.assign(s->nbones, joint_spec());
    for (size_t b = 0; b < s->nbones; b++)
        j[b].type = s->bones[b].parent < 0 ? J_FREE : J_BALL;
    json_error_t jerr;
    json_t *root = json_loadb(text.data(), text.size(), 0, &jerr);
    json_t *bones = root ? json_object_get(root, "bones") : NULL;
    bool ok = json_is_array(bones);
    char msg[256] = "";
    if (!ok)
        snprintf(msg, sizeof msg, "$.bones: not an array");
    for (size_t i = 0; ok && i < json_array_size(bones); i++) {
        json_t *bj = json_array_get(bones, i);
        json_t *jt = json_object_get(bj, "joint");
        if (!jt)
            continue;
        int b = solver_subject_bone_find(s, json_string_value(json_object_get(bj, "name")));
        const char *type = json_string_value(json_object_get(jt, "type"));
        int t = -1;
        for (int k = 0; type && k < 5; k++)
            if (!strcmp(type, joint_names[k]))
                t = k;
        if (b < 0 || t < 0) {
            snprintf(msg, sizeof msg, "$.bones[%zu].joint.type: unknown bone or joint type", i);
            ok = false;
            break;
        }
        joint_spec &js = j[(size_t)b];
        js.type = (joint_type)t;
        json_t *axes = json_object_get(jt, "axes");
        for (size_t k = 0; json_is_array(axes) && k < json_array_size(axes) && k < 2; k++)
            if (read_vec(json_array_get(axes, k), js.axes[k], 3))
                js.naxes = (int)k + 1;
        json_t *rg = json_object_get(jt, "range_deg");
        for (size_t k = 0; json_is_array(rg) && k < json_array_size(rg) && k < 3; k++)
            if (read_vec(json_array_get(rg, k), js.range_deg[k], 2))
                js.nrange = (int)k + 1;
        int need = js.type == J_HINGE ? 1 : js.type == J_UNIVERSAL ? 2 : 0;
        if (js.naxes < need) {
            snprintf(msg, sizeof msg, "$.bones[%zu].joint.axes: %s needs %d axes", i, type, need);
            ok = false;
        }
    }
    if (!root)
        snprintf(msg, sizeof msg, "line %d: %s", jerr.line, jerr.text);
    json_decref(root);
    if (!ok)
        why = msg;
    return ok;
}

/* ------------------------------------------------------------- trials --- */

struct trial {
    std::string name, subject_path, trial_path;
    solver_subject *subj = nullptr;
    std::vector<joint_spec> joints;
    size_t nframes = 0;
    double rate = 0;
    std::vector<double> xyz; /* [nframes][nmarkers][3] mm, NaN missing */
    size_t mapped = 0, observed = 0;
};

static bool load_subject(trial &tr, std::string &why)
{
    std::string text;
    if (!read_file(tr.subject_path.c_str(), text)) {
        why = tr.subject_path + ": " + strerror(errno);
        return false;
    }
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc =
        solver_subject_parse(text.data(), text.size(), tr.subject_path.c_str(), &tr.subj, &err);
    if (rc != 0) {
        char buf[512];
        snprintf(buf, sizeof buf, "%s:%d:%d: %s: %s", tr.subject_path.c_str(), err.line, err.column,
                 err.path, err.msg[0] ? err.msg : solver_strerror(rc));
        why = buf;
        return false;
    }
    if (!parse_joints(text, tr.subj, tr.joints, why)) {
        why = tr.subject_path + ": " + why;
        return false;
    }
    return true;
}

static bool load_trial(trial &tr, std::string &why)
{
    std::string buf;
    if (!read_file(tr.trial_path.c_str(), buf)) {
        why = tr.trial_path + ": " + strerror(errno);
        return false;
    }
    proto_trial *t = NULL;
    proto_error err;
    memset(&err, 0, sizeof err);
    if (proto_trial_read((const uint8_t *)buf.data(), buf.size(), 0, &t, &err) != 0) {
        char m[512];
        snprintf(m, sizeof m, "%s: byte %ld: %s", tr.trial_path.c_str(), (long)err.offset, err.msg);
        why = m;
        return false;
    }
    const solver_subject *s = tr.subj;
    /* Labels restricted to the subject's prefix only when prefixes carry it. */
    const char *prefix = NULL;
    for (size_t i = 0; i < t->npoints; i++)
        if (t->subjects[i] && !strcmp(t->subjects[i], s->name))
            prefix = s->name;
    size_t nm = s->nmarkers;
    std::vector<long> map(nm);
    for (size_t m = 0; m < nm; m++) {
        map[m] = proto_trial_point_find(t, prefix, s->markers[m].name);
        tr.mapped += map[m] >= 0;
    }
    tr.nframes = t->nframes;
    tr.rate = t->rate;
    tr.xyz.assign(tr.nframes * nm * 3, NAN);
    for (size_t f = 0; f < tr.nframes; f++)
        for (size_t m = 0; m < nm; m++) {
            if (map[m] < 0)
                continue;
            const float *p = proto_trial_xyz(t, f, (size_t)map[m]);
            if (!std::isfinite(p[0]) || !std::isfinite(p[1]) || !std::isfinite(p[2]))
                continue;
            double *d = &tr.xyz[(f * nm + m) * 3];
            d[0] = p[0], d[1] = p[1], d[2] = p[2];
            tr.observed++;
        }
    proto_trial_free(t);
    if (tr.nframes < 2 || tr.mapped == 0) {
        why = tr.trial_path + ": fewer than 2 frames or no marker of the subject";
        return false;
    }
    return true;
}

/* -------------------------------------------------------------- stats --- */

struct run_result {
    std::vector<double> us; /* per timed frame */
    double sq = 0;          /* sum of squared marker residuals, mm^2 */
    size_t samples = 0;     /* observed marker samples in the residual */
    size_t bad = 0;         /* observed samples without a finite model marker */
    size_t failures = 0;    /* peer: track() threw and assemble() took over */
    double mean = 0, p50 = 0, p99 = 0, max = 0, rms_mm = 0;
    long steps = 0;                  /* peer: assembly steps over all frames */
    int nq = 0;                      /* peer: generalised coordinates */
    size_t range_frames = 0;         /* peer: frames whose solution leaves a range of motion */
    std::vector<size_t> range_bones; /* peer: those frames per bone */
};

static void finish(run_result &r)
{
    std::vector<double> v = r.us;
    std::sort(v.begin(), v.end());
    double sum = 0;
    for (double x : v)
        sum += x;
    size_t n = v.size();
    r.mean = sum / (double)n;
    r.p50 = n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
    r.p99 = v[(size_t)std::ceil(0.99 * (double)n) - 1];
    r.max = v[n - 1];
    r.rms_mm = std::sqrt(r.sq / (double)r.samples);
}

static void add_residual(run_result &r, const double obs[3], const double model[3])
{
    if (!std::isfinite(model[0]) || !std::isfinite(model[1]) || !std::isfinite(model[2])) {
        r.bad++;
        return;
    }
    double dx = obs[0] - model[0], dy = obs[1] - model[1], dz = obs[2] - model[2];
    r.sq += dx * dx + dy * dy + dz * dz;
    r.samples++;
}

/* --------------------------------------------------------------- peer --- */

struct peer_model {
    MultibodySystem sys;
    SimbodyMatterSubsystem matter;
    std::vector<MobilizedBody> mob;
    Markers *markers = nullptr; /* owned by the Assembler once adopted */
    size_t restricted = 0;      /* q's with range bounds */
    peer_model() : matter(sys) {}
};

/* Frame whose z (hinge) or x, y (universal) are the joint's bone-local axes. */
static Rotation axis_frame(const joint_spec &j)
{
    if (j.type == J_HINGE)
        return Rotation(UnitVec3(Vec3(j.axes[0][0], j.axes[0][1], j.axes[0][2])), ZAxis);
    if (j.type == J_UNIVERSAL)
        return Rotation(UnitVec3(Vec3(j.axes[0][0], j.axes[0][1], j.axes[0][2])), XAxis,
                        Vec3(j.axes[1][0], j.axes[1][1], j.axes[1][2]), YAxis);
    return Rotation(0.0, XAxis); /* identity (the default constructor trips GCC's -Warray-bounds) */
}

static void build_peer(const solver_subject *s, const std::vector<joint_spec> &joints,
                       peer_model &pm, State &state)
{
    Body::Rigid body(MassProperties(1, Vec3(0), UnitInertia(0.01)));
    pm.mob.clear();
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone &bn = s->bones[b];
        const joint_spec &j = joints[b];
        MobilizedBody &parent = bn.parent < 0 ? pm.matter.updGround() : pm.mob[(size_t)bn.parent];
        Rotation ra = axis_frame(j);
        /* the root's inboard frame is its rest pose in the lab */
        const double *q = bn.parent < 0 ? bn.rest_q : bn.rest_q_rel;
        const double *p = bn.parent < 0 ? bn.rest_p : bn.joint_in_parent;
        Transform x_pf(rot_of(q) * ra, Vec3(p[0], p[1], p[2]) / 1000), x_bm(ra, Vec3(0));
        switch (j.type) {
        case J_FREE: pm.mob.push_back(MobilizedBody::Free(parent, x_pf, body, x_bm)); break;
        case J_BALL: pm.mob.push_back(MobilizedBody::Ball(parent, x_pf, body, x_bm)); break;
        case J_HINGE: pm.mob.push_back(MobilizedBody::Pin(parent, x_pf, body, x_bm)); break;
        case J_UNIVERSAL:
            pm.mob.push_back(MobilizedBody::Universal(parent, x_pf, body, x_bm));
            break;
        case J_FIXED: pm.mob.push_back(MobilizedBody::Weld(parent, x_pf, body, x_bm)); break;
        }
    }
    pm.markers = new Markers();
    Array_<Markers::MarkerIx> order;
    for (size_t m = 0; m < s->nmarkers; m++) {
        const solver_marker &mk = s->markers[m];
        order.push_back(
            pm.markers->addMarker(mk.name, pm.mob[(size_t)mk.bone].getMobilizedBodyIndex(),
                                  Vec3(mk.pos[0], mk.pos[1], mk.pos[2]) / 1000, mk.weight));
    }
    pm.markers->defineObservationOrder(order);
    state = pm.sys.realizeTopology();
    /* Euler angles in the caller's state too, so reading the Assembler's
     * solution back is a copy, not a conversion. */
    pm.matter.setUseEulerAngles(state, true);
    pm.sys.realizeModel(state);
}

static void restrict_ranges(const solver_subject *s, const std::vector<joint_spec> &joints,
                            peer_model &pm, Assembler &ik)
{
    for (size_t b = 0; b < s->nbones; b++) {
        const joint_spec &j = joints[b];
        int nq = j.type == J_HINGE ? 1 : j.type == J_UNIVERSAL ? 2 : 0;
        for (int k = 0; k < nq && k < j.nrange; k++) {
            ik.restrictQ(pm.mob[b].getMobilizedBodyIndex(), MobilizerQIndex(k),
                         j.range_deg[k][0] * Pi / 180, j.range_deg[k][1] * Pi / 180);
            pm.restricted++;
        }
    }
}

static void set_observations(const trial &tr, size_t f, Markers &mk, Array_<Vec3> &obs)
{
    size_t nm = tr.subj->nmarkers;
    for (size_t m = 0; m < nm; m++) {
        const double *d = &tr.xyz[(f * nm + m) * 3];
        obs[(unsigned)m] = std::isnan(d[0]) ? Vec3(NaN) : Vec3(d[0], d[1], d[2]) / 1000;
    }
    mk.moveAllObservations(obs);
}

static void peer_residual(const trial &tr, size_t f, const Markers &mk, run_result &r)
{
    size_t nm = tr.subj->nmarkers;
    for (size_t m = 0; m < nm; m++) {
        const double *d = &tr.xyz[(f * nm + m) * 3];
        if (std::isnan(d[0]))
            continue;
        Vec3 p = mk.findCurrentMarkerLocation(Markers::MarkerIx((int)m)) * 1000;
        double model[3] = {p[0], p[1], p[2]};
        add_residual(r, d, model);
    }
}

/* True when the solution in state leaves a joint's range of motion (as
 * bonecap reads it: hinge / universal angles, ball rotation-vector
 * components in the bone frame) by more than 0.01 degree. */
static bool out_of_range(const trial &tr, const peer_model &pm, const State &state,
                         std::vector<size_t> &per_bone)
{
    bool out = false;
    const double tol = 0.01 * Pi / 180;
    for (size_t b = 0; b < tr.subj->nbones; b++) {
        const joint_spec &j = tr.joints[b];
        double c[3];
        int n = 0;
        if (j.type == J_HINGE || j.type == J_UNIVERSAL) {
            n = j.type == J_HINGE ? 1 : 2;
            for (int k = 0; k < n; k++)
                c[k] = pm.mob[b].getOneQ(state, k);
        } else if (j.type == J_BALL) {
            Vec4 aa = pm.mob[b].getMobilizerTransform(state).R().convertRotationToAngleAxis();
            n = 3;
            for (int k = 0; k < 3; k++)
                c[k] = aa[0] * aa[k + 1];
        }
        for (int k = 0; k < n && k < j.nrange; k++)
            if (c[k] < j.range_deg[k][0] * Pi / 180 - tol ||
                c[k] > j.range_deg[k][1] * Pi / 180 + tol) {
                per_bone[b]++;
                out = true;
                break;
            }
    }
    return out;
}

static bool run_peer(const trial &tr, double accuracy, bool ranges, run_result &r, std::string &why)
{
    peer_model pm;
    State state;
    try {
        build_peer(tr.subj, tr.joints, pm, state);
        r.nq = state.getNQ();
        r.range_bones.assign(tr.subj->nbones, 0);
        Assembler ik(pm.sys);
        ik.setAccuracy(accuracy);
        ik.adoptAssemblyGoal(pm.markers);
        if (ranges)
            restrict_ranges(tr.subj, tr.joints, pm, ik);
        ik.initialize(state);
        Array_<Vec3> obs(tr.subj->nmarkers);
        set_observations(tr, 0, *pm.markers, obs);
        ik.assemble();
        ik.updateFromInternalState(state);
        peer_residual(tr, 0, *pm.markers, r);
        long steps0 = ik.getNumAssemblySteps();
        r.us.reserve(tr.nframes);
        for (size_t f = 1; f < tr.nframes; f++) {
            double t0 = now_ns();
            set_observations(tr, f, *pm.markers, obs);
            try {
                ik.track((double)f / tr.rate);
            } catch (const std::exception &) {
                /* a failed tracking step: start over from the last solution */
                r.failures++;
                ik.assemble();
            }
            ik.updateFromInternalState(state);
            double t1 = now_ns();
            r.us.push_back((t1 - t0) * 1e-3);
            peer_residual(tr, f, *pm.markers, r);
            pm.sys.realize(state, Stage::Position); /* untimed: for the range check */
            r.range_frames += out_of_range(tr, pm, state, r.range_bones);
        }
        r.steps = ik.getNumAssemblySteps() - steps0;
    } catch (const std::exception &e) {
        why = std::string("Simbody: ") + e.what();
        return false;
    }
    return true;
}

/* ------------------------------------------------------------ bonecap --- */

static void bonecap_residual(const trial &tr, size_t f, const solver_pose *poses, run_result &r)
{
    const solver_subject *s = tr.subj;
    size_t nm = s->nmarkers;
    for (size_t m = 0; m < nm; m++) {
        const double *d = &tr.xyz[(f * nm + m) * 3];
        if (std::isnan(d[0]))
            continue;
        const solver_pose &p = poses[s->markers[m].bone];
        double model[3];
        pose_apply(p.p, p.q, s->markers[m].pos, model);
        add_residual(r, d, model);
    }
}

static bool run_bonecap(const trial &tr, run_result &r, std::string &why)
{
    const solver_subject *s = tr.subj;
    size_t nm = s->nmarkers;
    std::vector<solver_pose> poses(s->nbones);
    std::vector<double> gaps(s->nbones);
#ifdef PEER_HAVE_GLOBAL
    solver_global_opts o;
    solver_global_opts_init(&o);
    solver_global *g = NULL;
    int rc = solver_global_new(s, &o, &g);
    solver_global_stats st;
#define PEER_SOLVE(f)                                                                              \
    solver_global_solve(g, &tr.xyz[(f)*nm * 3], (double)(f) / tr.rate, poses.data(), gaps.data(),  \
                        &st)
#else
    solver *g = NULL;
    int rc = solver_new(s, &g);
#define PEER_SOLVE(f)                                                                              \
    solver_solve(g, &tr.xyz[(f)*nm * 3], (double)(f) / tr.rate, poses.data(), gaps.data())
#endif
    if (rc != 0) {
        why = std::string("bonecap solver setup: ") + solver_strerror(rc);
        return false;
    }
    int bad = PEER_SOLVE(0) != 0;
    bonecap_residual(tr, 0, poses.data(), r);
    r.us.reserve(tr.nframes);
    for (size_t f = 1; f < tr.nframes; f++) {
        double t0 = now_ns();
        bad |= PEER_SOLVE(f) != 0;
        double t1 = now_ns();
        r.us.push_back((t1 - t0) * 1e-3);
        bonecap_residual(tr, f, poses.data(), r);
    }
#undef PEER_SOLVE
#ifdef PEER_HAVE_GLOBAL
    solver_global_free(g);
#else
    solver_free(g);
#endif
    if (bad)
        why = "bonecap solver returned an error";
    return !bad;
}

/* --------------------------------------------------------------- main --- */

static int usage(int rc)
{
    fprintf(rc ? stderr : stdout,
            "usage: peer_simbody [--accuracy A] NAME SUBJECT.json TRIAL.c3d "
            "[NAME SUBJECT.json TRIAL.c3d ...]\n"
            "  Solves every frame of each trial with Simbody's Assembler (Markers goal,\n"
            "  warm-started; once without and once with hinge/universal range bounds)\n"
            "  and with bonecap's solver; prints a table and BENCH lines.\n"
            "  --accuracy A   Assembler::setAccuracy (default 1e-5)\n");
    return rc;
}

static void describe_joints(const trial &tr, char *buf, size_t size)
{
    int n[5] = {0, 0, 0, 0, 0};
    for (const joint_spec &j : tr.joints)
        n[j.type]++;
    snprintf(buf, size, "%d free, %d ball, %d hinge, %d universal, %d fixed", n[0], n[1], n[2],
             n[3], n[4]);
}

/* One row of the table. */
static void print_row(const char *trial_name, const char *solver_name, const run_result &r)
{
    printf("%-10s %-11s %7zu %10.2f %10.2f %10.2f %10.2f %10.4f %9zu\n", trial_name, solver_name,
           r.us.size(), r.mean, r.p50, r.p99, r.max, r.rms_mm, r.range_frames);
}

static void print_bench(const char *prefix, const char *bm, const run_result &peer,
                        const run_result &bc)
{
    printf("BENCH peer%s_us_mean %.2f us\n", prefix, peer.mean);
    printf("BENCH peer%s_us_p99 %.2f us\n", prefix, peer.p99);
    printf("BENCH peer%s_us_max %.2f us\n", prefix, peer.max);
    printf("BENCH peer%s_resid_mm %.4f mm\n", prefix, peer.rms_mm);
    printf("BENCH %s%s_us_mean %.2f us\n", bm, prefix, bc.mean);
    printf("BENCH %s%s_us_p99 %.2f us\n", bm, prefix, bc.p99);
    printf("BENCH %s%s_us_max %.2f us\n", bm, prefix, bc.max);
    printf("BENCH %s%s_resid_mm %.4f mm\n", bm, prefix, bc.rms_mm);
    printf("BENCH peer%s_speed_ratio %.2f x\n", prefix, peer.mean / bc.mean);
    printf("BENCH peer%s_residual_ratio %.4f ratio\n", prefix, bc.rms_mm / peer.rms_mm);
}

int main(int argc, char **argv)
{
    double accuracy = 1e-5;
    std::vector<trial> trials;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--help") || !strcmp(argv[i], "-h"))
            return usage(0);
        if (!strcmp(argv[i], "--accuracy") && i + 1 < argc) {
            char *end;
            accuracy = strtod(argv[++i], &end);
            if (*end || !(accuracy > 0 && accuracy < 1)) {
                fprintf(stderr, "peer_simbody: --accuracy: expected a number in (0, 1), got '%s'\n",
                        argv[i]);
                return 2;
            }
        } else if (argv[i][0] == '-') {
            fprintf(stderr, "peer_simbody: unknown option '%s'\n", argv[i]);
            return usage(2);
        } else {
            if (i + 2 >= argc)
                return usage(2);
            trial t;
            t.name = argv[i];
            t.subject_path = argv[i + 1];
            t.trial_path = argv[i + 2];
            trials.push_back(t);
            i += 2;
        }
    }
    if (trials.empty())
        return usage(2);

    std::string core = single_core();
    int vmaj = 0, vmin = 0, vbuild = 0;
    SimTK_version_simbody(&vmaj, &vmin, &vbuild);
    printf("peer benchmark: Simbody %d.%d Assembler (Markers, track(), accuracy %g) vs bonecap %s "
           "mode; one thread (%s)\n",
           vmaj, vmin, accuracy, bonecap_mode, core.c_str());
    size_t n = trials.size();
    std::vector<run_result> peer(n), peer_rom(n), bc(n);
    int rc = 0;
    for (size_t i = 0; i < n && rc == 0; i++) {
        trial &t = trials[i];
        std::string why;
        if (!load_subject(t, why) || !load_trial(t, why) ||
            !run_peer(t, accuracy, false, peer[i], why) ||
            !run_peer(t, accuracy, true, peer_rom[i], why) || !run_bonecap(t, bc[i], why)) {
            fprintf(stderr, "peer_simbody: %s: %s\n", t.name.c_str(), why.c_str());
            rc = 1;
            break;
        }
        finish(peer[i]);
        finish(peer_rom[i]);
        finish(bc[i]);
        char jd[128];
        describe_joints(t, jd, sizeof jd);
        printf("  %-10s %s: %zu frames at %g Hz, %zu/%zu markers mapped, %.1f%% samples observed\n",
               t.name.c_str(), t.trial_path.c_str(), t.nframes, t.rate, t.mapped, t.subj->nmarkers,
               100.0 * (double)t.observed / (double)(t.nframes * t.subj->nmarkers));
        printf("  %-10s subject %s: %zu bones (%s), %zu markers; peer: %d q, %zu+%zu track "
               "failures\n",
               "", t.subject_path.c_str(), t.subj->nbones, jd, t.subj->nmarkers, peer[i].nq,
               peer[i].failures, peer_rom[i].failures);
    }
    for (size_t i = 0; i < n && rc == 0; i++) {
        if (peer[i].range_frames == 0)
            continue;
        printf("  %-10s simbody leaves a range of motion at (bone: frames):",
               trials[i].name.c_str());
        for (size_t b = 0; b < trials[i].subj->nbones; b++)
            if (peer[i].range_bones[b])
                printf(" %s %zu", trials[i].subj->bones[b].name, peer[i].range_bones[b]);
        printf("\n");
    }
    if (rc != 0) {
        for (trial &t : trials)
            solver_subject_free(t.subj);
        return rc;
    }

    printf("\n%-10s %-11s %7s %10s %10s %10s %10s %10s %9s\n", "trial", "solver", "frames",
           "mean_us", "p50_us", "p99_us", "max_us", "resid_mm", "off_range");
    for (size_t i = 0; i < n; i++) {
        const char *tn = trials[i].name.c_str();
        print_row(tn, "simbody", peer[i]);
        print_row(tn, "simbody_rom", peer_rom[i]);
        print_row(tn, bonecap_mode, bc[i]);
        printf("%-10s %-11s speed x%.1f (simbody mean / %s mean), residual ratio %.3f (%s / "
               "simbody)\n",
               tn, "ratio", peer[i].mean / bc[i].mean, bonecap_mode, bc[i].rms_mm / peer[i].rms_mm,
               bonecap_mode);
        if (bc[i].bad || peer[i].bad || peer_rom[i].bad)
            printf("%-10s (observed samples without a finite model marker: simbody %zu, "
                   "simbody_rom %zu, bonecap %zu)\n",
                   tn, peer[i].bad, peer_rom[i].bad, bc[i].bad);
    }
    printf("(frame 0, the cold start, is solved but not timed; resid_mm: RMS over all observed\n"
           " marker samples; simbody: no range bounds; simbody_rom: hinge/universal ranges as\n"
           " Assembler::restrictQ; off_range: frames whose peer solution leaves a range of "
           "motion)\n\n");

    /* Headline: the first trial (make bench-peer puts the real one first)
     * against the unbounded peer, which converges best. */
    print_bench("", bonecap_mode, peer[0], bc[0]);
    for (size_t i = 0; i < n; i++) {
        std::string pre = "_" + trials[i].name;
        print_bench(pre.c_str(), bonecap_mode, peer[i], bc[i]);
        printf("BENCH peer_rom_%s_us_mean %.2f us\n", trials[i].name.c_str(), peer_rom[i].mean);
        printf("BENCH peer_rom_%s_resid_mm %.4f mm\n", trials[i].name.c_str(), peer_rom[i].rms_mm);
    }
    for (trial &t : trials)
        solver_subject_free(t.subj);
    return 0;
}
