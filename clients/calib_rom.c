/* calib_rom.c - bonecap calibrate rom: functional joint calibration from a
 * range-of-motion trial (docs/functional.md).
 *
 *   bonecap calibrate rom ROM.c3d --subject S.json [--joints hip_l,knee_l,...]
 *                         [--frames A:B] [--skid] [--min-rom2-deg DEG] -o S.json
 *
 * Two passes over the trial with the local solver. Ball joints first (hips,
 * shoulders): the parent posed by the solver, the child by its own rigid
 * fit when it has three or more markers (SCoRE) or seen through its markers
 * (sphere fit). The subject is updated and solved again for the hinges
 * (knees, elbows): SARA or the circle fit, the point on the axis nearest the
 * previous centre. A joint's update moves the child's origin (and a child
 * sharing that origin, the radius under the ulna) to the functional centre,
 * re-expresses their markers and distal points, moves the parent's distal
 * point when it was that joint, and for hinges writes the axis into the
 * bone's joint model (type hinge). Each bone gets models.functional with the
 * figures. With --skid the skid laws are then fitted from a third pass. */
#include <jansson.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/calib_rom.h"
#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "solver/functional.h"
#include "solver/skid.h"
#include "solver/solve.h"
#include "solver/vecmath.h"

#define ROM_DEG (M_PI / 180.0)
#define ROM_MAX_JOINTS 16

typedef struct rom_opts {
    const char *trial, *subject, *out, *joints;
    long frames[2];
    double min_rom2_deg;
    bool skid, quiet;
} rom_opts;

typedef struct rom_joint {
    const char *name, *bone;
    bool hinge;
} rom_joint;

static const rom_joint known[] = {
    {"hip_l", "femur_l", false},        {"hip_r", "femur_r", false},
    {"shoulder_l", "humerus_l", false}, {"shoulder_r", "humerus_r", false},
    {"knee_l", "tibia_l", true},        {"knee_r", "tibia_r", true},
    {"elbow_l", "ulna_l", true},        {"elbow_r", "ulna_r", true},
};
#define NKNOWN (sizeof known / sizeof known[0])

static int parse_args(int argc, char **argv, rom_opts *o)
{
    memset(o, 0, sizeof *o);
    o->frames[0] = -(1L << 40);
    o->frames[1] = 1L << 40;
    o->min_rom2_deg = SOLVER_FUNC_MIN_ROM2_DEG;
    const cli_opt opts[] = {
        {"--subject", "FILE", CLI_STRING, &o->subject, .help = "the subject to refine"},
        {"--joints", "LIST", CLI_STRING, &o->joints,
         .help = "comma-separated, of hip_l hip_r shoulder_l shoulder_r\n"
                 "knee_l knee_r elbow_l elbow_r (default: all the\n"
                 "subject has bones and markers for)"},
        {"--frames", "A:B", CLI_FRAMES, o->frames, .help = "file frame numbers (default all)"},
        {"--skid", NULL, CLI_FLAG, &o->skid, .help = "also fit the skin-skid laws"},
        {"--min-rom2-deg", "DEG", CLI_DOUBLE, &o->min_rom2_deg, .lo = 0, .hi = 180,
         .bad = "--min-rom2-deg: expected degrees in [0, 180], got '%s'",
         .help = "SCoRE: motion about a second axis needed (default 30;\n"
                 "lower only to see what a one-axis trial gives)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no report on stderr"},
        {"-o", "FILE", CLI_STRING, &o->out, .help = "subject JSON to write"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap calibrate rom",
        .header = "usage: bonecap calibrate rom ROM.c3d|ROM.trc --subject S.json [options] -o "
                  "S.json\n\n"
                  "functional joint centres (SCoRE) and hinge axes (SARA) from a range-of-motion "
                  "trial\n",
        .col = 20,
        CLI_OPTS(opts),
        .pos = {&o->trial},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc == CLI_EUNKNOWN)
        cli_usage(&cmd, stderr);
    if (rc != 0)
        return rc;
    if (!o->trial || !o->subject || !o->out) {
        fprintf(stderr,
                "bonecap calibrate rom: a trial, --subject FILE and -o FILE are required\n");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

/* Which known joints to calibrate: sel[k] true. */
static int select_joints(const rom_opts *o, const solver_subject *s, bool *sel)
{
    for (size_t k = 0; k < NKNOWN; k++) {
        int b = solver_subject_bone_find(s, known[k].bone);
        sel[k] = !o->joints && b > 0 && s->bones[b].parent >= 0;
    }
    if (!o->joints)
        return 0;
    const char *p = o->joints;
    while (*p) {
        size_t n = strcspn(p, ",");
        size_t k = 0;
        while (k < NKNOWN && !(strlen(known[k].name) == n && !strncmp(known[k].name, p, n)))
            k++;
        if (k == NKNOWN) {
            fprintf(stderr,
                    "bonecap calibrate rom: --joints: unknown joint '%.*s' (known: hip_l, "
                    "hip_r, shoulder_l, shoulder_r, knee_l, knee_r, elbow_l, elbow_r)\n",
                    (int)n, p);
            return -1;
        }
        int b = solver_subject_bone_find(s, known[k].bone);
        if (b <= 0 || s->bones[b].parent < 0) {
            fprintf(stderr, "bonecap calibrate rom: --joints %s: the subject has no bone %s\n",
                    known[k].name, known[k].bone);
            return -1;
        }
        sel[k] = true;
        p += n;
        if (*p == ',')
            p++;
    }
    return 0;
}

/* The trial's markers in subject order, [n][nm][3]. */
static double *trial_markers(const proto_trial *t, const solver_subject *s, size_t i0, size_t n,
                             bool quiet)
{
    size_t nm = s->nmarkers;
    double *xyz = malloc((n * nm * 3 + 1) * sizeof *xyz);
    long *map = calloc(nm + 1, sizeof *map);
    if (!xyz || !map) {
        free(xyz);
        free(map);
        fprintf(stderr, "bonecap calibrate rom: out of memory\n");
        return NULL;
    }
    const char *prefix = NULL;
    for (size_t p = 0; p < t->npoints; p++)
        if (t->subjects[p][0] && !strcmp(t->subjects[p], s->name))
            prefix = t->subjects[p];
    for (size_t m = 0; m < nm; m++) {
        map[m] = proto_trial_point_find(t, prefix, s->markers[m].name);
        if (map[m] < 0 && !quiet)
            fprintf(stderr, "bonecap calibrate rom: subject marker %s not in the trial\n",
                    s->markers[m].name);
    }
    for (size_t i = 0; i < n; i++)
        for (size_t m = 0; m < nm; m++) {
            double *d = xyz + 3 * (i * nm + m);
            if (map[m] < 0) {
                d[0] = d[1] = d[2] = NAN;
                continue;
            }
            const float *f = proto_trial_xyz(t, i0 + i, (size_t)map[m]);
            vm_set(d, f[0], f[1], f[2]);
        }
    free(map);
    return xyz;
}

/* Solves every frame with the local solver: poses [n][nb]. */
static solver_pose *solve_all(const solver_subject *s, const double *xyz, size_t n, double rate)
{
    solver *sv = NULL;
    solver_pose *poses = malloc((n * s->nbones + 1) * sizeof *poses);
    if (!poses || solver_new(s, &sv) != 0) {
        free(poses);
        fprintf(stderr, "bonecap calibrate rom: cannot set up the solver\n");
        return NULL;
    }
    for (size_t i = 0; i < n; i++)
        solver_solve(sv, xyz + 3 * i * s->nmarkers, (double)i / rate, poses + i * s->nbones, NULL);
    solver_free(sv);
    return poses;
}

/* Poses of bone b [n][9], [n][3]; NaN where not tracked or (own_only) fewer
 * than three own markers were used. */
static void bone_poses(const solver_subject *s, const solver_pose *poses, size_t n, int b,
                       bool own_only, double *R, double *t)
{
    for (size_t i = 0; i < n; i++) {
        const solver_pose *p = &poses[i * s->nbones + (size_t)b];
        if (p->state != SOLVER_TRACKED || (own_only && p->markers < 3)) {
            for (int k = 0; k < 9; k++)
                R[9 * i + k] = NAN;
            t[3 * i] = t[3 * i + 1] = t[3 * i + 2] = NAN;
            continue;
        }
        vm_quat_to_mat(R + 9 * i, p->q);
        vm_copy(t + 3 * i, p->p);
    }
}

static size_t own_markers(const solver_subject *s, int b)
{
    size_t k = 0;
    for (size_t m = 0; m < s->nmarkers; m++)
        k += s->markers[m].bone == b;
    return k;
}

/* Moves bone b's origin to the world point cw (rest pose), keeping its
 * markers and distal point where they were in the world. */
static void move_origin(solver_subject *s, int b, const double cw[3])
{
    solver_bone *bn = &s->bones[b];
    double dw[3], dl[3];
    vm_sub(dw, cw, bn->rest_p);
    double qc[4];
    vm_quat_conj(qc, bn->rest_q);
    vm_quat_rotate(dl, qc, dw);
    vm_copy(bn->rest_p, cw);
    vm_sub(bn->distal, bn->distal, dl);
    for (size_t m = 0; m < s->nmarkers; m++)
        if (s->markers[m].bone == b)
            vm_sub(s->markers[m].pos, s->markers[m].pos, dl);
}

/* Records the figures in bone b's models.functional. */
static int record(solver_bone *bn, const char *method, const char *trial,
                  const solver_func_result *r, double moved_mm, double turned_deg)
{
    json_t *models = bn->models_json ? json_loads(bn->models_json, 0, NULL) : json_object();
    if (!models)
        return -1;
    json_t *f = json_pack("{s:s,s:s,s:I,s:f,s:f,s:f,s:f}", "method", method, "trial", trial,
                          "frames", (json_int_t)r->nframes, "rms_mm", r->rms_mm, "rom_deg",
                          r->rom_deg, "cond", r->cond, "moved_mm", moved_mm);
    if (f && isfinite(turned_deg))
        json_object_set_new(f, "axis_change_deg", json_real(turned_deg));
    if (f && isfinite(r->rom2_deg))
        json_object_set_new(f, "rom2_deg", json_real(r->rom2_deg));
    if (!f || json_object_set_new(models, "functional", f) != 0) {
        json_decref(models);
        return -1;
    }
    char *txt = json_dumps(models, JSON_COMPACT);
    json_decref(models);
    if (!txt)
        return -1;
    free(bn->models_json);
    bn->models_json = txt;
    return 0;
}

/* One joint: fit, report, update the subject. Returns 0, 1 when the fit was
 * refused (reported), -1 on a hard error. */
static int do_joint(solver_subject *s, const rom_joint *j, const solver_pose *poses,
                    const double *xyz, size_t n, const rom_opts *o)
{
    int b = solver_subject_bone_find(s, j->bone);
    int pb = s->bones[b].parent;
    size_t nm = s->nmarkers, mk = own_markers(s, b);
    double *Rp = malloc(n * 9 * sizeof *Rp), *tp = malloc(n * 3 * sizeof *tp);
    double *Rc = malloc(n * 9 * sizeof *Rc), *tc = malloc(n * 3 * sizeof *tc);
    double *mx = malloc((n * (mk ? mk : 1) * 3) * sizeof *mx);
    int rc = -1;
    if (!Rp || !tp || !Rc || !tc || !mx) {
        fprintf(stderr, "bonecap calibrate rom: out of memory\n");
        goto fail;
    }
    bone_poses(s, poses, n, pb, false, Rp, tp);
    const char *method;
    solver_func_result r;
    solver_error err;
    int fr;
    double ref[3];
    vm_copy(ref, s->bones[b].joint_in_parent);
    solver_func_limits lim;
    solver_func_limits_init(&lim);
    lim.min_rom2_deg = o->min_rom2_deg;
    if (mk >= 3) {
        bone_poses(s, poses, n, b, true, Rc, tc);
        method = j->hinge ? "sara" : "score";
        fr = j->hinge ? solver_sara(Rp, tp, Rc, tc, n, ref, &r, &err)
                      : solver_score_limits(Rp, tp, Rc, tc, n, &lim, &r, &err);
    } else if (mk >= 1) {
        size_t k = 0;
        for (size_t m = 0; m < nm; m++) {
            if (s->markers[m].bone != b)
                continue;
            for (size_t i = 0; i < n; i++)
                vm_copy(mx + 3 * (i * mk + k), xyz + 3 * (i * nm + m));
            k++;
        }
        method = j->hinge ? "circle" : "sphere";
        fr = j->hinge ? solver_circle_axis(Rp, tp, mx, n, mk, ref, &r, &err)
                      : solver_sphere_centre(Rp, tp, mx, n, mk, &r, &err);
    } else {
        fprintf(stderr, "bonecap calibrate rom: %s: bone %s has no markers, skipped\n", j->name,
                j->bone);
        rc = 1;
        goto fail;
    }
    if (fr == SOLVER_ENOMEM || fr == SOLVER_EINVAL) {
        fprintf(stderr, "bonecap calibrate rom: %s: %s\n", j->name, err.msg);
        goto fail;
    }
    if (fr != 0) {
        fprintf(stderr, "bonecap calibrate rom: %s (%s, %s): refused: %s\n", j->name, j->bone,
                method, err.msg);
        rc = 1;
        goto fail;
    }
    solver_bone *pbn = &s->bones[pb], *bn = &s->bones[b];
    double moved = vm_dist(r.c_parent, ref), turned = NAN;
    double cw[3];
    vm_quat_rotate(cw, pbn->rest_q, r.c_parent);
    vm_add(cw, cw, pbn->rest_p);
    double ac[3] = {0, 0, 1};
    if (j->hinge) {
        if (vm_isfinite3(r.axis_child)) {
            vm_copy(ac, r.axis_child);
        } else {
            double qc[4];
            vm_quat_conj(qc, bn->rest_q_rel);
            vm_quat_rotate(ac, qc, r.axis_parent);
        }
        if (ac[2] < 0)
            vm_scale(ac, ac, -1);
        const double *old =
            bn->joint.type == SOLVER_JOINT_HINGE ? bn->joint.axes[0] : (const double[3]){0, 0, 1};
        double c = fabs(vm_dot(old, ac)) / (vm_norm(old) * vm_norm(ac));
        turned = acos(c > 1 ? 1 : c) / ROM_DEG;
    }
    if (!o->quiet)
        fprintf(stderr,
                "%-10s %-6s %5zu frames  rms %6.2f mm  rom %6.1f deg  cond %5.1f  centre moved "
                "%6.1f mm",
                j->name, method, r.nframes, r.rms_mm, r.rom_deg, r.cond, moved);
    if (!o->quiet && isfinite(r.rom2_deg))
        fprintf(stderr, "  second axis %.1f deg", r.rom2_deg);
    if (!j->hinge && !o->quiet)
        fputc('\n', stderr);
    if (j->hinge && !o->quiet)
        fprintf(stderr, "  axis [%.3f %.3f %.3f] %.1f deg from the previous\n", ac[0], ac[1], ac[2],
                turned);
    /* parent's distal point when it was this joint */
    if (vm_dist(pbn->distal, ref) < 1.0)
        vm_copy(pbn->distal, r.c_parent);
    /* children sharing the origin (the radius on the ulna) move with it */
    for (size_t c = 0; c < s->nbones; c++)
        if (s->bones[c].parent == b && vm_norm(s->bones[c].joint_in_parent) < 1.0)
            move_origin(s, (int)c, cw);
    move_origin(s, b, cw);
    if (j->hinge) {
        if (bn->joint.type != SOLVER_JOINT_HINGE)
            bn->joint.nranges = 0;
        bn->joint.type = SOLVER_JOINT_HINGE;
        bn->joint.given = true;
        vm_copy(bn->joint.axes[0], ac);
    }
    if (record(bn, method, o->trial, &r, moved, turned) != 0) {
        fprintf(stderr, "bonecap calibrate rom: out of memory\n");
        goto fail;
    }
    solver_error ferr;
    if (solver_subject_finish(s, &ferr) != 0) {
        fprintf(stderr, "bonecap calibrate rom: %s: the updated subject is invalid: %s: %s\n",
                j->name, ferr.path, ferr.msg);
        goto fail;
    }
    rc = 0;
fail:
    free(Rp);
    free(tp);
    free(Rc);
    free(tc);
    free(mx);
    return rc;
}

static int fit_skid(solver_subject *s, const double *xyz, size_t n, double rate, bool quiet)
{
    solver_pose *poses = solve_all(s, xyz, n, rate);
    solver_skid_fit_stat *st = calloc(s->nmarkers + 1, sizeof *st);
    int rc = -1;
    if (!poses || !st) {
        fprintf(stderr, "bonecap calibrate rom: out of memory\n");
        goto fail;
    }
    solver_skid_fit_config cfg;
    solver_skid_fit_config_init(&cfg);
    solver_error err;
    if (solver_skid_fit(s, n, poses, xyz, &cfg, st, &err) != 0) {
        fprintf(stderr, "bonecap calibrate rom: skid laws: %s: %s\n", err.path, err.msg);
        goto fail;
    }
    for (size_t m = 0; m < s->nmarkers && !quiet; m++)
        if (st[m].frames)
            fprintf(stderr, "skid %-8s %5zu frames %2zu terms  %6.2f -> %6.2f mm RMS\n",
                    s->markers[m].name, st[m].frames, st[m].terms, st[m].rms_before,
                    st[m].rms_after);
    rc = 0;
fail:
    free(poses);
    free(st);
    return rc;
}

int calib_rom_main(int argc, char **argv)
{
    rom_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    int rc = 1;
    solver_subject *s = NULL;
    proto_trial *t = NULL;
    double *xyz = NULL;
    solver_pose *poses = NULL;
    bool sel[NKNOWN];
    if (cli_load_subject(o.subject, &s) != 0 || cli_load_trial(o.trial, 0, &t) != 0)
        goto fail;
    if (select_joints(&o, s, sel) != 0) {
        rc = 2;
        goto fail;
    }
    size_t i0, i1;
    if (cli_frame_indices(t, o.frames[0], o.frames[1], &i0, &i1) != 0)
        goto fail;
    size_t n = i1 - i0 + 1;
    if (!(xyz = trial_markers(t, s, i0, n, o.quiet)))
        goto fail;
    int done = 0, refused = 0;
    for (int pass = 0; pass < 2; pass++) {
        bool hinge = pass == 1;
        free(poses);
        if (!(poses = solve_all(s, xyz, n, t->rate)))
            goto fail;
        for (size_t k = 0; k < NKNOWN; k++) {
            if (!sel[k] || known[k].hinge != hinge)
                continue;
            int jr = do_joint(s, &known[k], poses, xyz, n, &o);
            if (jr < 0)
                goto fail;
            done += jr == 0;
            refused += jr == 1;
        }
    }
    if (o.skid && fit_skid(s, xyz, n, t->rate, o.quiet) != 0)
        goto fail;
    if (done == 0 && !o.skid) {
        fprintf(stderr, "bonecap calibrate rom: %s: no joint could be calibrated\n", o.trial);
        goto fail;
    }
    if (cli_save_subject(o.out, s) != 0)
        goto fail;
    if (!o.quiet)
        fprintf(stderr, "bonecap calibrate rom: %d joint(s) calibrated, %d refused; wrote %s\n",
                done, refused, o.out);
    rc = 0;
fail:
    free(poses);
    free(xyz);
    proto_trial_free(t);
    solver_subject_free(s);
    return rc;
}
