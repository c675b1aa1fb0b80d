/* synth_mri.c - `bonecap synth mri`: the synthetic arm MRI with its ground
 * truth (solver/phantom.h; docs/mri.md).
 *
 * Writes DIR/volume.nii.gz (float32), DIR/labels.nii.gz (uint8) with its
 * sidecar DIR/labels.json, DIR/markers.json (capsule centres), DIR/seeds.json
 * (one point inside each bone) and DIR/truth.json (bone poses, theta, phi). */
#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/markers_json.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "solver/phantom.h"

typedef struct synth_mri_opts {
    const char *dir;
    double voxel[3];
    long seed;
    bool quiet;
    solver_phantom_opts ph;
} synth_mri_opts;

static int parse_voxel(const char *v, void *dst)
{
    double *d = dst, x[3];
    char *end;
    const char *s = v;
    for (int a = 0; a < 3; a++) {
        errno = 0;
        x[a] = strtod(s, &end);
        if (end == s || errno == ERANGE || !(x[a] >= 0.25 && x[a] <= 10))
            return -1;
        s = end;
        if (a < 2) {
            if (*s != ',')
                return -1;
            s++;
        }
    }
    if (*s)
        return -1;
    memcpy(d, x, sizeof x);
    return 0;
}

static int parse_args(int argc, char **argv, synth_mri_opts *o)
{
    memset(o, 0, sizeof *o);
    solver_phantom_opts_init(&o->ph);
    memcpy(o->voxel, o->ph.voxel_mm, sizeof o->voxel);
    o->seed = 1;
    const char *nan_msg = "expected a number, got '%s'";
    const cli_opt opts[] = {
        {"--pose", "DEG", CLI_DOUBLE, &o->ph.pose_deg, .lo = -360, .hi = 360, .bad = nan_msg,
         .bad_range = "must be in [-360, 360] degrees, got %s",
         .help = "forearm pronation twist (default 0; 0..180 typical)"},
        {"--noise", "X", CLI_DOUBLE, &o->ph.noise, .lo = 0, .hi = 2, .bad = nan_msg,
         .bad_range = "must be in [0, 2], got %s",
         .help = "noise std as a fraction of muscle intensity (default 0.05)"},
        {"--bias", "X", CLI_DOUBLE, &o->ph.bias, .lo = 0, .hi = 0.9, .bad = nan_msg,
         .bad_range = "must be in [0, 0.9], got %s",
         .help = "amplitude of the smooth intensity bias (default 0.15)"},
        {"--voxel", "X,Y,Z", CLI_CUSTOM, o->voxel, .parse = parse_voxel,
         .bad = "expected three sizes in [0.25, 10] mm as X,Y,Z, got '%s'",
         .help = "voxel size in mm (default 1,1,2; slices along z)"},
        {"--capsule", "MM", CLI_DOUBLE, &o->ph.capsule_mm, .lo = 2, .hi = 30, .bad = nan_msg,
         .bad_range = "must be in [2, 30] mm, got %s", .help = "capsule diameter (default 8)"},
        {"--seed", "N", CLI_LONG, &o->seed, .min = 0, .max = 4294967295L,
         .bad = "expected an integer 0..4294967295, got '%s'", .help = "noise seed (default 1)"},
        {"-o", "DIR", CLI_STRING, &o->dir, .help = "output folder (created)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no summary on stderr"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap synth mri",
        .header = "usage: bonecap synth mri [--pose DEG] [--noise X] [--bias X] [--voxel X,Y,Z]\n"
                  "                         [--seed N] -o DIR\n"
                  "A right upper arm + forearm phantom (humerus, ulna, radius, skin, fat,\n"
                  "muscle, 8 mm oil capsules) with its ground truth.\n",
        CLI_OPTS(opts),
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->dir) {
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    memcpy(o->ph.voxel_mm, o->voxel, sizeof o->voxel);
    o->ph.seed = (unsigned)o->seed;
    return 0;
}

static json_t *vec(const double *v, int n)
{
    json_t *a = json_array();
    for (int i = 0; a && i < n; i++)
        if (json_array_append_new(a, json_real(v[i])) != 0) {
            json_decref(a);
            return NULL;
        }
    return a;
}

static char *truth_json(const solver_phantom_opts *o, const solver_phantom_truth *t)
{
    json_t *root = json_object(), *bones = json_array(), *mk = json_array();
    if (!root || !bones || !mk)
        goto fail;
    json_object_set_new(root, "source", json_string("synth mri"));
    json_object_set_new(root, "units", json_string("mm"));
    json_object_set_new(root, "pose_deg", json_real(o->pose_deg));
    json_object_set_new(root, "theta_deg", json_real(t->theta_deg));
    json_object_set_new(root, "noise", json_real(o->noise));
    json_object_set_new(root, "bias", json_real(o->bias));
    json_object_set_new(root, "capsule_mm", json_real(o->capsule_mm));
    json_object_set_new(root, "seed", json_integer((json_int_t)o->seed));
    for (size_t b = 0; b < t->nbones; b++) {
        const solver_phantom_bone *x = &t->bones[b];
        json_t *e = json_pack("{s:s,s:i,s:o,s:o,s:o,s:o,s:f}", "name", x->name, "label", x->label,
                              "p", vec(x->p, 3), "q", vec(x->q, 4), "distal", vec(x->distal, 3),
                              "seed", vec(x->seed, 3), "phi_deg", t->phi_deg[b]);
        if (!e || json_array_append_new(bones, e) != 0)
            goto fail;
    }
    for (size_t m = 0; m < t->nmarkers; m++) {
        json_t *e = json_pack("{s:s,s:o,s:s}", "name", t->marker_names[m], "p",
                              vec(t->markers[m], 3), "bone", t->bones[t->marker_bone[m]].name);
        if (!e || json_array_append_new(mk, e) != 0)
            goto fail;
    }
    json_object_set_new(root, "bones", bones);
    json_object_set_new(root, "markers", mk);
    char *s = json_dumps(root, JSON_INDENT(2) | JSON_REAL_PRECISION(10));
    json_decref(root);
    return s;
fail:
    json_decref(mk);
    json_decref(bones);
    json_decref(root);
    return NULL;
}

static int write_json_file(const char *dir, const char *name, char *txt)
{
    char path[1100];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    if (!txt) {
        fprintf(stderr, "bonecap synth mri: %s: out of memory\n", path);
        return -1;
    }
    size_t n = strlen(txt);
    char *t2 = malloc(n + 2);
    int rc = -1;
    if (t2) {
        memcpy(t2, txt, n);
        t2[n] = '\n';
        t2[n + 1] = 0;
        rc = cli_write_text_atomic(path, t2);
    } else {
        fprintf(stderr, "bonecap synth mri: %s: out of memory\n", path);
    }
    free(t2);
    free(txt);
    return rc;
}

static int write_outputs(const synth_mri_opts *o, const solver_volume *img,
                         const solver_phantom_truth *t)
{
    char path[1100], err[512];
    snprintf(path, sizeof path, "%s/volume.nii.gz", o->dir);
    if (cli_volume_write(path, img, CLI_NIFTI_FLOAT32, err, sizeof err) != 0) {
        fprintf(stderr, "bonecap synth mri: %s\n", err);
        return -1;
    }
    snprintf(path, sizeof path, "%s/labels.nii.gz", o->dir);
    if (cli_volume_write(path, t->labels, CLI_NIFTI_UINT8, err, sizeof err) != 0) {
        fprintf(stderr, "bonecap synth mri: %s\n", err);
        return -1;
    }
    json_t *lj =
        json_pack("{s:s,s:[{s:i,s:s},{s:i,s:s},{s:i,s:s},{s:i,s:s}]}", "source", "synth mri",
                  "labels", "value", 1, "name", "humerus_r", "value", 2, "name", "ulna_r", "value",
                  3, "name", "radius_r", "value", 4, "name", "skin");
    char *ls = lj ? json_dumps(lj, JSON_INDENT(2)) : NULL;
    json_decref(lj);
    if (write_json_file(o->dir, "labels.json", ls) != 0)
        return -1;
    cli_marker mk[SOLVER_PHANTOM_MAX_MARKERS];
    for (size_t m = 0; m < t->nmarkers; m++) {
        snprintf(mk[m].name, sizeof mk[m].name, "%s", t->marker_names[m]);
        memcpy(mk[m].p, t->markers[m], sizeof mk[m].p);
        mk[m].diameter_mm = o->ph.capsule_mm;
        mk[m].fit_rms_mm = NAN;
    }
    snprintf(path, sizeof path, "%s/markers.json", o->dir);
    if (cli_markers_write(path, mk, t->nmarkers) != 0)
        return -1;
    cli_seed sd[3];
    memset(sd, 0, sizeof sd);
    for (size_t b = 0; b < t->nbones; b++) {
        snprintf(sd[b].name, sizeof sd[b].name, "%s", t->bones[b].name);
        memcpy(sd[b].p, t->bones[b].seed, sizeof sd[b].p);
        snprintf(sd[b].method, sizeof sd[b].method, "auto");
    }
    snprintf(path, sizeof path, "%s/seeds.json", o->dir);
    if (cli_seeds_write(path, sd, t->nbones) != 0)
        return -1;
    return write_json_file(o->dir, "truth.json", truth_json(&o->ph, t));
}

int synth_mri_main(int argc, char **argv)
{
    synth_mri_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    if (cli_make_dirs("bonecap synth mri", o.dir) != 0)
        return 1;
    solver_volume *img = NULL;
    solver_phantom_truth t;
    solver_error err;
    memset(&t, 0, sizeof t);
    if (solver_phantom_forearm(&o.ph, &img, &t, &err) != SOLVER_OK) {
        fprintf(stderr, "bonecap synth mri: %s\n", err.msg);
        return 1;
    }
    int rc = write_outputs(&o, img, &t) == 0 ? 0 : 1;
    if (rc == 0 && !o.quiet)
        fprintf(stderr,
                "bonecap synth mri: %s: %zux%zux%zu voxels of %gx%gx%g mm, pose %g deg, "
                "theta %.2f deg, %zu capsules\n",
                o.dir, img->nx, img->ny, img->nz, img->spacing[0], img->spacing[1], img->spacing[2],
                o.ph.pose_deg, t.theta_deg, t.nmarkers);
    solver_volume_free(img);
    solver_phantom_truth_fini(&t);
    return rc;
}
