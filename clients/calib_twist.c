/* calib_twist.c - bonecap calibrate twist: the forearm twist model from MRI
 * scans at several twists (docs/mri.md).
 *
 * For each --pose DEG:VOLUME: the capsule markers are detected and named
 * (the reference pose, the first given: nearest to the subject's markers at
 * rest; the others: elbow capsules nearest to the reference's elbow ones,
 * the ulnar-styloid capsule nearest to the reference's, the radial one the
 * remaining capsule nearest to the reference wrist); radius and ulna are
 * segmented from seeds (--seeds DEG:FILE, else the subject's rest pose
 * carried to the pose by the forearm frames and the twist); their surface
 * points are registered to the reference and the laws fitted
 * (solver_twist_calibrate). The laws go into each bone's "models" and the
 * subject is written with solver_subject_dump. */
#include <jansson.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "solver/capsule.h"
#include "solver/segment.h"
#include "solver/solve.h"
#include "solver/twist.h"
#include "solver/vecmath.h"

#define TW_MAX_POSES SOLVER_TWIST_MAX_SCANS
#define TW_MAX_CAPS 64
#define TW_DEG (M_PI / 180.0)

typedef struct tw_opts {
    const char *pose[TW_MAX_POSES];
    size_t npose;
    const char *seeds[TW_MAX_POSES];
    size_t nseeds;
    const char *subject, *out, *bones, *markers;
    bool quiet;
} tw_opts;

typedef struct tw_pose {
    double deg;
    const char *path;
    const char *seeds; /* seed file or NULL */
    double mk[4][3];
    double theta;
    double seed[2][3]; /* world mm */
    double *pts[2];
    size_t npts[2];
} tw_pose;

static int parse_args(int argc, char **argv, tw_opts *o)
{
    memset(o, 0, sizeof *o);
    o->bones = "radius_r,ulna_r";
    o->markers = "RWRA,RWRB,RELB,RELM";
    const cli_opt opts[] = {
        {"--pose", "DEG:VOL", CLI_LIST, o->pose, .count = &o->npose, .max_count = TW_MAX_POSES,
         .help = "a forearm volume (NIfTI or DICOM folder) at nominal twist DEG;\n"
                 "three or more; the first is the reference (phi 0)"},
        {"--subject", "FILE", CLI_STRING, &o->subject,
         .help = "the subject, made from the reference volume (bonecap calibrate mri)"},
        {"-o", "FILE", CLI_STRING, &o->out, .help = "the subject with the twist models"},
        {"--seeds", "DEG:FILE", CLI_LIST, o->seeds, .count = &o->nseeds, .max_count = TW_MAX_POSES,
         .help = "seed points for that pose: {\"units\":\"mm\",\"seeds\":\n"
                 "[{\"name\":\"radius_r\",\"p\":[x,y,z]}, ...]}"},
        {"--bones", "A,B", CLI_STRING, &o->bones,
         .help = "the twisting bones (default radius_r,ulna_r)"},
        {"--markers", "WA,WB,EA,EB", CLI_STRING, &o->markers,
         .help = "wrist and elbow markers (default RWRA,RWRB,RELB,RELM)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no progress on stderr"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap calibrate twist",
        .header = "usage: bonecap calibrate twist --pose 0:V0 --pose 90:V90 --pose 180:V180\n"
                  "                               --subject S.json -o S.json [options]\n",
        CLI_OPTS(opts),
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (o->npose < 3 || !o->subject || !o->out) {
        fprintf(stderr, "bonecap calibrate twist: needs three or more --pose, --subject and -o\n");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

/* "DEG:REST" -> deg and a pointer to REST. */
static int split_deg(const char *s, double *deg, const char **rest)
{
    const char *c = strchr(s, ':');
    if (!c || c == s || !c[1])
        return -1;
    char num[64];
    size_t n = (size_t)(c - s);
    if (n >= sizeof num)
        return -1;
    memcpy(num, s, n);
    num[n] = 0;
    if (cli_parse_double(num, deg) != 0)
        return -1;
    *rest = c + 1;
    return 0;
}

/* Splits "A,B,..." into exactly n names. */
static int split_names(const char *s, char (*out)[SOLVER_NAME_MAX], int n)
{
    int k = 0;
    while (k < n) {
        const char *c = strchr(s, ',');
        size_t len = c ? (size_t)(c - s) : strlen(s);
        if (len == 0 || len >= SOLVER_NAME_MAX)
            return -1;
        memcpy(out[k], s, len);
        out[k][len] = 0;
        k++;
        if (!c)
            break;
        s = c + 1;
    }
    return k == n && !strchr(s, ',') ? 0 : -1;
}

static void world_of(const solver_subject *s, int marker, double out[3])
{
    const solver_marker *m = &s->markers[marker];
    const solver_bone *b = &s->bones[m->bone];
    double R[9];
    vm_quat_to_mat(R, b->rest_q);
    vm_mat_mulv(out, R, m->pos);
    vm_add(out, out, b->rest_p);
}

/* Index of the capsule nearest p not yet used, or -1. */
static int nearest_cap(const solver_capsule *c, int n, const bool *used, const double p[3],
                       double *dist)
{
    int best = -1;
    double bd = 1e300;
    for (int i = 0; i < n; i++) {
        if (used[i])
            continue;
        double d = vm_dist(c[i].c, p);
        if (d < bd) {
            bd = d;
            best = i;
        }
    }
    *dist = bd;
    return best;
}

/* Names the four capsules of a pose: near ref[4][3] (the subject's markers
 * for the reference pose, the reference pose's capsules otherwise). */
static int name_markers(const char *path, const solver_capsule *c, int n, const double ref[4][3],
                        bool is_ref, double mk[4][3])
{
    bool used[TW_MAX_CAPS] = {false};
    /* Elbow first, then the ulnar styloid (on the ulna, which hardly
     * turns), then the radial one: nearest to the reference wrist. */
    static const int order[4] = {SOLVER_TWIST_EA, SOLVER_TWIST_EB, SOLVER_TWIST_WB,
                                 SOLVER_TWIST_WA};
    double wmid[3];
    vm_mid(wmid, ref[SOLVER_TWIST_WA], ref[SOLVER_TWIST_WB]);
    for (int j = 0; j < 4; j++) {
        int k = order[j];
        double d;
        const double *target = (!is_ref && k == SOLVER_TWIST_WA) ? wmid : ref[k];
        int i = nearest_cap(c, n, used, target, &d);
        double lim = is_ref ? 20.0 : 120.0;
        if (i < 0 || d > lim) {
            fprintf(stderr, "bonecap: %s: no capsule within %.0f mm of marker slot %d\n", path, lim,
                    k);
            return -1;
        }
        used[i] = true;
        vm_copy(mk[k], c[i].c);
    }
    return 0;
}

/* Reads a seed file: {"units":"mm","seeds":[{"name":..., "p":[x,y,z]}]}. */
static int read_seeds(const char *path, char (*names)[SOLVER_NAME_MAX], double seed[2][3])
{
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    if (!root) {
        fprintf(stderr, "bonecap: %s:%d:%d: %s\n", path, je.line, je.column, je.text);
        return -1;
    }
    int rc = -1, found = 0;
    const json_t *u = json_object_get(root, "units"), *arr = json_object_get(root, "seeds");
    double scale = 1;
    if (u && json_is_string(u) && strcmp(json_string_value(u), "m") == 0)
        scale = 1000;
    else if (u && !(json_is_string(u) && strcmp(json_string_value(u), "mm") == 0)) {
        fprintf(stderr, "bonecap: %s: $.units: expected \"mm\" or \"m\"\n", path);
        goto done;
    }
    if (!json_is_array(arr)) {
        fprintf(stderr, "bonecap: %s: $.seeds: expected an array\n", path);
        goto done;
    }
    for (size_t i = 0; i < json_array_size(arr); i++) {
        const json_t *e = json_array_get(arr, i), *nm = json_object_get(e, "name");
        const json_t *p = json_object_get(e, "p");
        if (!json_is_string(nm) || !json_is_array(p) || json_array_size(p) != 3) {
            fprintf(stderr, "bonecap: %s: $.seeds[%zu]: expected {\"name\", \"p\": [x,y,z]}\n",
                    path, i);
            goto done;
        }
        for (int b = 0; b < 2; b++) {
            if (strcmp(json_string_value(nm), names[b]) != 0)
                continue;
            for (int c = 0; c < 3; c++) {
                const json_t *v = json_array_get(p, (size_t)c);
                if (!json_is_number(v)) {
                    fprintf(stderr, "bonecap: %s: $.seeds[%zu].p[%d]: expected a number\n", path, i,
                            c);
                    goto done;
                }
                seed[b][c] = scale * json_number_value(v);
            }
            found |= 1 << b;
        }
    }
    if (found != 3) {
        fprintf(stderr, "bonecap: %s: needs a seed for %s and %s\n", path, names[0], names[1]);
        goto done;
    }
    rc = 0;
done:
    json_decref(root);
    return rc;
}

/* The subject's rest seed of bone b (its midpoint) carried to pose k: by the
 * frame change, and for the first bone (the radius) by the twist change. */
static void carry_seed(const double rest[3], const tw_pose *ref, const tw_pose *pk, bool turns,
                       double out[3])
{
    double F0[9], o0[3], Fk[9], ok[3], l[3], v[3], z[3];
    if (solver_twist_frame(ref->mk, F0, o0) != SOLVER_OK ||
        solver_twist_frame(pk->mk, Fk, ok) != SOLVER_OK) {
        vm_copy(out, rest);
        return;
    }
    vm_sub(v, rest, o0);
    vm_mat_tmulv(l, F0, v);
    vm_mat_mulv(v, Fk, l);
    if (turns) {
        double q[4], Q[9], w[3];
        vm_mat_col(z, Fk, 2);
        vm_quat_axis_angle(q, z, (pk->theta - ref->theta) * TW_DEG);
        vm_quat_to_mat(Q, q);
        vm_mat_mulv(w, Q, v);
        vm_copy(v, w);
    }
    vm_add(out, v, ok);
}

static int load_pose(tw_pose *p, const tw_pose *ref, const solver_subject *s, const int bi[2],
                     const int mi[4], char (*bnames)[SOLVER_NAME_MAX], bool quiet)
{
    solver_volume *img = NULL, *lab = NULL;
    int rc = -1;
    if (cli_load_volume(p->path, &img) != 0)
        return -1;
    solver_error err;
    memset(&err, 0, sizeof err);
    solver_capsule caps[TW_MAX_CAPS];
    int nc = solver_capsules_detect(img, NULL, caps, TW_MAX_CAPS, &err);
    if (nc < 0) {
        fprintf(stderr, "bonecap: %s: capsules: %s\n", p->path, err.msg);
        goto fail;
    }
    double refmk[4][3];
    for (int k = 0; k < 4; k++) {
        if (ref)
            vm_copy(refmk[k], ref->mk[k]);
        else
            world_of(s, mi[k], refmk[k]);
    }
    if (name_markers(p->path, caps, nc < TW_MAX_CAPS ? nc : TW_MAX_CAPS, (const double(*)[3])refmk,
                     !ref, p->mk) != 0)
        goto fail;
    if (solver_twist_theta((const double(*)[3])p->mk, &p->theta) != SOLVER_OK) {
        fprintf(stderr, "bonecap: %s: the four markers give no twist angle\n", p->path);
        goto fail;
    }
    if (ref)
        p->theta = solver_twist_unwrap(p->theta, ref->theta + (p->deg - ref->deg));
    if (p->seeds) {
        if (read_seeds(p->seeds, bnames, p->seed) != 0)
            goto fail;
    } else {
        for (int b = 0; b < 2; b++) {
            const solver_bone *bone = &s->bones[bi[b]];
            double R[9], mid[3], h[3];
            vm_quat_to_mat(R, bone->rest_q);
            vm_scale(h, bone->distal, 0.5);
            vm_mat_mulv(mid, R, h);
            vm_add(mid, mid, bone->rest_p);
            if (ref)
                carry_seed(mid, ref, p, b == 0, p->seed[b]);
            else
                vm_copy(p->seed[b], mid);
        }
    }
    solver_seg_bone sb[2];
    memset(sb, 0, sizeof sb);
    for (int b = 0; b < 2; b++) {
        snprintf(sb[b].name, sizeof sb[b].name, "%.47s", bnames[b]);
        if (solver_volume_to_voxel(img, p->seed[b], sb[b].seed) != 0) {
            fprintf(stderr, "bonecap: %s: singular voxel-to-world transform\n", p->path);
            goto fail;
        }
        sb[b].method = SOLVER_SEG_AUTO;
    }
    if (solver_segment(img, sb, 2, NULL, &lab, NULL, &err) != SOLVER_OK) {
        fprintf(stderr, "bonecap: %s: segment: %s\n", p->path, err.msg);
        goto fail;
    }
    for (int b = 0; b < 2; b++)
        if (solver_twist_label_points(lab, b + 1, &p->pts[b], &p->npts[b]) != SOLVER_OK) {
            fprintf(stderr, "bonecap: %s: out of memory\n", p->path);
            goto fail;
        }
    for (int b = 0; b < 2; b++)
        if (p->npts[b] < 500) {
            fprintf(stderr,
                    "bonecap: %s: %s: the segmentation found only %zu surface voxels at the seed "
                    "(%.1f, %.1f, %.1f) mm; give --seeds %g:FILE\n",
                    p->path, bnames[b], p->npts[b], p->seed[b][0], p->seed[b][1], p->seed[b][2],
                    p->deg);
            goto fail;
        }
    if (!quiet)
        fprintf(stderr,
                "%s: pose %g: theta %.2f deg, %d capsules, %s %zu / %s %zu surface "
                "points\n",
                p->path, p->deg, p->theta, nc, bnames[0], p->npts[0], bnames[1], p->npts[1]);
    rc = 0;
fail:
    solver_volume_free(lab);
    solver_volume_free(img);
    return rc;
}

static void print_law(const char *name, const double c[3], const char *unit)
{
    printf("  %-8s = %.6g theta^2 %+.6g theta %+.6g %s\n", name, c[0], c[1], c[2], unit);
}

static int run(const tw_opts *o)
{
    int rc = 1;
    char bnames[2][SOLVER_NAME_MAX], mnames[4][SOLVER_NAME_MAX];
    if (split_names(o->bones, bnames, 2) != 0 || split_names(o->markers, mnames, 4) != 0) {
        fprintf(stderr, "bonecap calibrate twist: --bones needs 2 names, --markers 4\n");
        return 2;
    }
    tw_pose poses[TW_MAX_POSES];
    memset(poses, 0, sizeof poses);
    for (size_t k = 0; k < o->npose; k++)
        if (split_deg(o->pose[k], &poses[k].deg, &poses[k].path) != 0) {
            fprintf(stderr, "bonecap calibrate twist: --pose: expected DEG:VOLUME, got '%s'\n",
                    o->pose[k]);
            return 2;
        }
    for (size_t j = 0; j < o->nseeds; j++) {
        double deg;
        const char *file;
        size_t k = 0;
        if (split_deg(o->seeds[j], &deg, &file) != 0) {
            fprintf(stderr, "bonecap calibrate twist: --seeds: expected DEG:FILE, got '%s'\n",
                    o->seeds[j]);
            return 2;
        }
        while (k < o->npose && poses[k].deg != deg)
            k++;
        if (k == o->npose) {
            fprintf(stderr, "bonecap calibrate twist: --seeds %s: no --pose at %g\n", o->seeds[j],
                    deg);
            return 2;
        }
        poses[k].seeds = file;
    }
    solver_subject *s = NULL;
    solver *sv = NULL;
    if (cli_load_subject(o->subject, &s) != 0)
        return 1;
    int bi[2], mi[4];
    for (int b = 0; b < 2; b++)
        if ((bi[b] = solver_subject_bone_find(s, bnames[b])) < 0) {
            fprintf(stderr, "bonecap: %s: no bone %s\n", o->subject, bnames[b]);
            goto done;
        }
    for (int k = 0; k < 4; k++)
        if ((mi[k] = solver_subject_marker_find(s, mnames[k])) < 0) {
            fprintf(stderr, "bonecap: %s: no marker %s\n", o->subject, mnames[k]);
            goto done;
        }
    for (size_t k = 0; k < o->npose; k++)
        if (load_pose(&poses[k], k ? &poses[0] : NULL, s, bi, mi, bnames, o->quiet) != 0)
            goto done;

    const char *names[4] = {mnames[0], mnames[1], mnames[2], mnames[3]};
    for (int b = 0; b < 2; b++) {
        solver_twist_scan sc[TW_MAX_POSES];
        for (size_t k = 0; k < o->npose; k++) {
            sc[k].nominal_deg = poses[k].deg;
            memcpy(sc[k].mk, poses[k].mk, sizeof sc[k].mk);
            sc[k].pts = poses[k].pts[b];
            sc[k].npts = poses[k].npts[b];
        }
        solver_twist_model m;
        solver_twist_fit fits[TW_MAX_POSES];
        solver_error err;
        memset(&err, 0, sizeof err);
        solver_bone *bone = &s->bones[bi[b]];
        int r = solver_twist_calibrate(sc, o->npose, bone->rest_p, bone->rest_q, names, NULL, &m,
                                       fits, &err);
        if (r != SOLVER_OK) {
            fprintf(stderr, "bonecap: %s: %s\n", bnames[b], err.msg);
            goto done;
        }
        printf("%s (theta %.1f .. %.1f deg):\n", bnames[b], m.theta_lo, m.theta_hi);
        print_law("phi", m.phi, "deg");
        print_law("r_wrist", m.r_wrist, "");
        print_law("r_elbow", m.r_elbow, "");
        print_law("d_wrist", m.d_wrist, "mm");
        print_law("d_elbow", m.d_elbow, "mm");
        print_law("slide", m.slide, "mm");
        for (size_t k = 0; k < o->npose; k++)
            printf("  pose %6.1f: theta %7.2f phi %7.2f r_wrist %6.3f r_elbow %6.3f "
                   "registration %.2f mm (%zu points), rotation %.2f deg (%.2f about the "
                   "bone axis), laws %.2f deg %.2f mm\n",
                   fits[k].nominal_deg, fits[k].theta_deg, fits[k].phi_deg, fits[k].r_wrist,
                   fits[k].r_elbow, fits[k].icp_rms_mm, fits[k].icp_pairs, fits[k].rot_deg,
                   fits[k].twist_deg, fits[k].model_deg, fits[k].model_mm);
        if (solver_twist_store(bone, &m, fits, o->npose) != SOLVER_OK) {
            fprintf(stderr,
                    "bonecap: %s: %s: cannot store the model (models is not an object, "
                    "or out of memory)\n",
                    o->subject, bnames[b]);
            goto done;
        }
    }
    /* The solver must accept what we wrote. */
    int r = solver_new(s, &sv);
    if (r != SOLVER_OK) {
        fprintf(stderr, "bonecap: %s: the subject with its twist models is unusable: %s\n", o->out,
                solver_strerror(r));
        goto done;
    }
    if (cli_save_subject(o->out, s) != 0)
        goto done;
    rc = 0;
done:
    solver_free(sv);
    solver_subject_free(s);
    for (size_t k = 0; k < o->npose; k++) {
        free(poses[k].pts[0]);
        free(poses[k].pts[1]);
    }
    return rc;
}

int calib_twist_main(int argc, char **argv)
{
    tw_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    return run(&o);
}
