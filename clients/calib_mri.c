/* calib_mri.c - `bonecap calibrate mri`: a subject from one MRI volume.
 *
 *   bonecap calibrate mri --volume VOL --seeds seeds.json --markers markers.json
 *       [--model MODEL.json] [--generic FILE.osim] [--snap] [--sigma MM]
 *       [--max-triangles N] [--smooth N] [--name NAME] [--quiet] -o subject.json
 *
 * DESIGN. The whole workflow of the study in one pass, each step a module of
 * its own: segment the volume (solver/segment.h: one label per bone, the skin
 * too; seeds with the same name are several seeds of one bone) -> per bone,
 * the isosurface of its label, largest piece, Taubin smoothing, decimation
 * (solver/isosurf.h, meshops.h), written as OUTDIR/meshes/<bone>_mri.stl,
 * the subject's own surface -> the generic bone of the OpenSim model
 * (clients/osim.h; metres -> mm) fitted to it by the 3-D RBF transform
 * (solver/rbft.h), the warped generic written as
 * OUTDIR/meshes/<bone>.stl -> the bone's pose in MRI world from the warp W:
 * origin = W(generic origin), distal joint = W(generic distal joint), y
 * axis along the joint line (distal -> proximal, bonecap's convention), x
 * from the rotation of the similarity closest to W over the whole generic
 * bone (W's Jacobian at the origin, which can sit off the bone in a joint
 * notch, only when that fails) made orthogonal to y, z = x cross y -> markers (MRI world, optionally snapped to the skin)
 * assigned to bones by the model's marker table, else to the nearest fitted
 * bone surface -> a solver_subject written with cli_save_subject. OUTDIR is
 * the folder of the subject file; mesh fields are relative to it.
 *
 * calib_mri_main() is the entry point of the CLI and of the end-to-end test
 * alike (tests/test_calib_mri.c), so the test runs exactly this code.
 */
#include <errno.h>
#include <jansson.h>
#include <lapacke.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/markers_json.h"
#include "clients/mesh_io.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "clients/osim.h"
#include "solver/capsule.h"
#include "solver/isosurf.h"
#include "solver/meshdist.h"
#include "solver/meshops.h"
#include "solver/rbft.h"
#include "solver/segment.h"
#include "solver/vecmath.h"

#define DEFAULT_MODEL "configs/models/pig_fullbody.json"
#define GENERIC_REL "bones/opensim_hamner/FullBodyModel_Hamner2010_v2_0.osim"
#define PROG "bonecap calibrate mri"
#define DEFAULT_ORIENTATION "+y,+z,+x"
/* A fit up to this fraction worse than the best start, but closest to the
 * anatomical prior, wins: the phantom's ulna fits rolled 105 degrees 10 %
 * better than near the prior (docs/mri.md). */
#define PRIOR_TOL 0.5

typedef struct mri_opts {
    const char *labels;
    const char *volume, *seeds, *model, *markers, *generic, *out, *name;
    const char *orientation;
    bool snap, quiet;
    bool use_prior;    /* false: --orientation auto */
    double prior_R[9]; /* generic body frame -> MRI world */
    double sigma;
    long max_tris, smooth;
} mri_opts;

/* What the pipeline learnt about one bone. */
typedef struct mri_bone {
    char name[SOLVER_NAME_MAX];
    int body;                   /* osim body index */
    int sub;                    /* index in the subject, -1 before it is built */
    solver_mesh *mri;           /* the subject's own surface */
    solver_mesh *fitted;        /* the warped generic bone */
    solver_mesh_index *ix;      /* over fitted, for marker assignment */
    double origin[3], R[9];     /* pose in MRI world */
    double distal_local[3];     /* bone-local distal joint */
    bool distal_from_joint;     /* false: the generic mesh's extent along -y */
    double axes_vs_sim_deg;     /* angle between the Jacobian's rotation and the similarity's */
    double g_R[9], g_s, g_t[3]; /* the similarity closest to W over the whole generic bone */
    double g_origin[3], g_distal[3];
    double prescale; /* generic -> target length ratio applied before the fit */
    size_t voxels;
    double volume_ml;
    solver_seg_method used;
    solver_mesh_topo topo;
    size_t generic_nv;
    solver_rbft_report rep;
} mri_bone;

typedef struct mri_mark {
    cli_marker m;
    int bone;          /* index into mri_bone[] */
    bool by_model;     /* assigned by the model's table (else nearest surface) */
    double surface_mm; /* distance to its bone's fitted surface */
    double snapped_mm; /* how far --snap moved it */
} mri_mark;

typedef struct mri_run {
    const mri_opts *o;
    char outdir[512];
    solver_volume *img, *labels;
    solver_subject *model, *s;
    osim_model *osim;
    char geomdir[512];
    cli_seed *seeds;
    size_t nseeds;
    mri_bone *bones; /* one per distinct seed name, in order of first appearance */
    size_t nbones;   /* bones[b] is label b + 1 */
    cli_marker *markers;
    size_t nmarkers;
    mri_mark *marks;
    double last_progress;
} mri_run;

/* ---- options ---- */

/* "+y,+z,+x": the world axes of the generic body frame's x (anterior),
 * y (superior) and z (right), as the columns of o->prior_R; "auto": none. */
static int parse_orientation(const char *txt, mri_opts *o)
{
    o->use_prior = strcmp(txt, "auto") != 0;
    if (!o->use_prior)
        return 0;
    double c[3][3];
    const char *p = txt;
    for (int k = 0; k < 3; k++) {
        if ((p[0] != '+' && p[0] != '-') || p[1] < 'x' || p[1] > 'z' ||
            p[2] != (k < 2 ? ',' : '\0'))
            goto bad;
        vm_set(c[k], 0, 0, 0);
        c[k][p[1] - 'x'] = p[0] == '+' ? 1 : -1;
        p += 3;
    }
    vm_mat_from_axes(o->prior_R, c[0], c[1], c[2]);
    if (vm_mat_det(o->prior_R) > 0.5)
        return 0;
    fprintf(stderr, PROG ": --orientation '%s': the three axes must be distinct and right-handed\n",
            txt);
    return -1;
bad:
    fprintf(stderr,
            PROG
            ": --orientation: expected A,S,R as three of +x -x +y -y +z -z, or auto, got '%s'\n",
            txt);
    return -1;
}

static int parse_args(int argc, char **argv, mri_opts *o)
{
    memset(o, 0, sizeof *o);
    o->max_tris = 10000;
    o->smooth = 10;
    const cli_opt opts[] = {
        {"--volume", "VOL", CLI_STRING, &o->volume,
         .help = "the MRI volume (.nii, .nii.gz or a DICOM folder)"},
        {"--seeds", "FILE", CLI_STRING, &o->seeds,
         .help = "seeds.json: one seed per bone (world mm or voxel)"},
        {"--markers", "FILE", CLI_STRING, &o->markers,
         .help = "markers.json: marker centres in MRI world"},
        {"--model", "FILE", CLI_STRING, &o->model,
         .help = "generic model for hierarchy and marker table\n(default " DEFAULT_MODEL
                 " when present)"},
        {"--generic", "FILE", CLI_STRING, &o->generic,
         .help = "OpenSim model with the generic bone meshes\n(default "
                 "$BONECAP_DATA/" GENERIC_REL ")"},
        {"--labels", "FILE", CLI_STRING, &o->labels,
         .help = "use this label volume (1..N in seed order) instead of\nsegmenting"},
        {"--orientation", "A,S,R", CLI_STRING, &o->orientation,
         .help = "world axes of the generic's anterior, superior and right\n"
                 "axes, each +x -x +y -y +z -z (default +y,+z,+x: NIfTI's\n"
                 "RAS world, subject in the anatomical pose), or auto\n"
                 "(principal axes, no prior)"},
        {"--snap", NULL, CLI_FLAG, &o->snap, .help = "move each marker onto the skin surface"},
        {"--sigma", "MM", CLI_DOUBLE, &o->sigma, .lo = 0, .lo_open = true, .hi = 1000,
         .bad = "expected a width in (0, 1000] mm, got '%s'",
         .help = "RBF width (default automatic)"},
        {"--max-triangles", "N", CLI_LONG, &o->max_tris, .min = 100, .max = 10000000,
         .bad = "expected 100..10000000, got '%s'",
         .help = "decimate each MRI bone surface to N triangles (default 10000)"},
        {"--smooth", "N", CLI_LONG, &o->smooth, .min = 0, .max = 1000,
         .bad = "expected 0..1000 iterations, got '%s'",
         .help = "Taubin smoothing iterations (default 10)"},
        {"--name", "NAME", CLI_STRING, &o->name, .help = "subject name (default: the volume's)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no progress or table on stderr"},
        {"-o", "FILE", CLI_STRING, &o->out,
         .help = "subject JSON to write; meshes go to its folder's meshes/"},
    };
    const cli_cmd cmd = {
        .prog = PROG,
        .header = "usage: bonecap calibrate mri --volume VOL --seeds seeds.json --markers "
                  "markers.json\n"
                  "           [options] -o SUBJECT.json\n"
                  "\n"
                  "segment the bones and skin, fit the generic OpenSim bones to them (3-D RBF\n"
                  "transform), place the markers on the fitted bones\n",
        .col = 24,
        CLI_OPTS(opts),
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc == CLI_EUNKNOWN)
        cli_usage(&cmd, stderr);
    if (rc != 0)
        return rc;
    const char *need = !o->volume    ? "--volume VOL"
                       : !o->seeds   ? "--seeds FILE"
                       : !o->markers ? "--markers FILE"
                       : !o->out     ? "-o FILE"
                                     : NULL;
    if (need) {
        fprintf(stderr, PROG ": %s is required\n", need);
        return CLI_EUSAGE;
    }
    if (parse_orientation(o->orientation ? o->orientation : DEFAULT_ORIENTATION, o) != 0)
        return CLI_EUSAGE;
    return 0;
}

/* ---- small helpers ---- */

static void dir_of(const char *path, char *out, size_t size)
{
    const char *s = strrchr(path, '/');
    if (!s)
        snprintf(out, size, ".");
    else if (s == path)
        snprintf(out, size, "/");
    else
        snprintf(out, size, "%.*s", (int)(s - path), path);
}

static const char *base_name(const char *path)
{
    const char *s = strrchr(path, '/');
    return s ? s + 1 : path;
}

static void progress_cb(double done, void *arg)
{
    mri_run *r = arg;
    double now = cli_now_s();
    if (now - r->last_progress > 1.0 || done >= 1) {
        fprintf(stderr, PROG ": segmenting %3.0f%%%s", 100 * done, done >= 1 ? "\n" : "\r");
        r->last_progress = now;
    }
}

static void say(const mri_run *r, const char *fmt, ...) __attribute__((format(printf, 2, 3)));
static void say(const mri_run *r, const char *fmt, ...)
{
    if (r->o->quiet)
        return;
    va_list ap;
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
}

static void print_solver_err(const char *what, const solver_error *e, int rc)
{
    fprintf(stderr, PROG ": %s: %s%s%s\n", what, e->path[0] ? e->path : "", e->path[0] ? ": " : "",
            e->msg[0] ? e->msg : solver_strerror(rc));
}

/* ---- inputs ---- */

static int load_model(mri_run *r)
{
    const char *path = r->o->model ? r->o->model : DEFAULT_MODEL;
    struct stat st;
    if (!r->o->model && stat(path, &st) != 0)
        return 0; /* no model: hierarchy from the OpenSim joints, markers by proximity */
    return cli_load_subject(path, &r->model);
}

static int load_generic(mri_run *r)
{
    char def[512];
    const char *path = r->o->generic;
    if (!path) {
        const char *d = getenv("BONECAP_DATA");
        snprintf(def, sizeof def, "%s/%s", d && *d ? d : "../shared/data", GENERIC_REL);
        path = def;
    }
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    char err[200];
    int rc = osim_parse((const char *)buf, len, &r->osim, err, sizeof err);
    free(buf);
    if (rc != 0) {
        fprintf(stderr, "bonecap: %s: %s\n", path, err);
        return -1;
    }
    char dir[480];
    dir_of(path, dir, sizeof dir);
    snprintf(r->geomdir, sizeof r->geomdir, "%s/Geometry", dir);
    return 0;
}

static solver_seg_method seg_method(const char *m)
{
    return !strcmp(m, "shell")       ? SOLVER_SEG_SHELL
           : !strcmp(m, "threshold") ? SOLVER_SEG_THRESHOLD
                                     : SOLVER_SEG_AUTO;
}

/* Seeds -> segmenter bones (voxel coordinates); checks every seed has a
 * generic body; one mri_bone per distinct name, at its label - 1. */
static int seg_bones(mri_run *r, solver_seg_bone *sb)
{
    size_t *label_of = calloc(r->nseeds, sizeof *label_of);
    if (!label_of) {
        fprintf(stderr, PROG ": out of memory\n");
        return -1;
    }
    for (size_t i = 0; i < r->nseeds; i++) {
        const cli_seed *s = &r->seeds[i];
        memset(&sb[i], 0, sizeof sb[i]);
        snprintf(sb[i].name, sizeof sb[i].name, "%s", s->name);
        sb[i].method = seg_method(s->method);
        if (s->has_voxel)
            vm_copy(sb[i].seed, s->voxel);
        else if (solver_volume_to_voxel(r->img, s->p, sb[i].seed) != 0) {
            fprintf(stderr, PROG ": %s: the volume's voxel-to-world matrix is singular\n",
                    r->o->volume);
            free(label_of);
            return -1;
        }
        int body = osim_body_find(r->osim, s->name);
        if (body < 0) {
            fprintf(stderr,
                    PROG ": %s: $.seeds[%zu].name: '%s' is not a body of the generic model "
                         "(femur_r, tibia_r, humerus_r, ulna_r, radius_r, ...)\n",
                    r->o->seeds, i, s->name);
            free(label_of);
            return -1;
        }
    }
    r->nbones = solver_seg_labels(sb, r->nseeds, label_of);
    for (size_t i = 0; i < r->nseeds; i++) {
        mri_bone *b = &r->bones[label_of[i] - 1];
        if (b->name[0])
            continue; /* another seed of a bone already set up */
        snprintf(b->name, sizeof b->name, "%s", r->seeds[i].name);
        b->body = osim_body_find(r->osim, r->seeds[i].name);
        b->sub = -1;
    }
    free(label_of);
    return 0;
}

/* --labels: a label volume made elsewhere (bonecap mri segment, a manual
 * tool), on the volume's grid. */
static int given_labels(mri_run *r)
{
    if (cli_load_volume(r->o->labels, &r->labels) != 0)
        return -1;
    const solver_volume *a = r->img, *l = r->labels;
    if (a->nx != l->nx || a->ny != l->ny || a->nz != l->nz) {
        fprintf(stderr, PROG ": %s: %zux%zux%zu voxels, the volume has %zux%zux%zu\n", r->o->labels,
                l->nx, l->ny, l->nz, a->nx, a->ny, a->nz);
        return -1;
    }
    double vox = a->spacing[0] * a->spacing[1] * a->spacing[2];
    size_t n = a->nx * a->ny * a->nz;
    for (size_t i = 0; i < n; i++) {
        float v = l->data[i];
        if (v >= 1 && v <= (float)r->nbones && v == floorf(v))
            r->bones[(size_t)v - 1].voxels++;
    }
    for (size_t b = 0; b < r->nbones; b++) {
        r->bones[b].volume_ml = (double)r->bones[b].voxels * vox / 1000;
        r->bones[b].used = SOLVER_SEG_AUTO; /* not segmented here */
        if (r->bones[b].voxels == 0) {
            fprintf(stderr, PROG ": %s: no voxel has label %zu (%s)\n", r->o->labels, b + 1,
                    r->bones[b].name);
            return -1;
        }
    }
    return 0;
}

static int segment(mri_run *r)
{
    if (r->nseeds == 0 || r->nseeds > SOLVER_SEG_MAX_BONES) {
        fprintf(stderr, PROG ": %s: expected 1 to %d seeds, got %zu\n", r->o->seeds,
                SOLVER_SEG_MAX_BONES, r->nseeds);
        return -1;
    }
    solver_seg_bone *sb = calloc(r->nseeds, sizeof *sb);
    solver_seg_report *rep = calloc(1, sizeof *rep);
    int rc = -1;
    if (!sb || !rep) {
        fprintf(stderr, PROG ": out of memory\n");
        goto done;
    }
    if (seg_bones(r, sb) != 0)
        goto done;
    if (r->o->labels) {
        rc = given_labels(r);
        goto done;
    }
    solver_seg_opts so;
    solver_seg_opts_init(&so);
    so.skin = 1;
    if (!r->o->quiet) {
        so.progress_cb = progress_cb;
        so.arg = r;
    }
    solver_error e;
    memset(&e, 0, sizeof e);
    int src = solver_segment(r->img, sb, r->nseeds, &so, &r->labels, rep, &e);
    if (src != 0) {
        print_solver_err(r->o->volume, &e, src);
        goto done;
    }
    for (size_t i = 0; i < r->nbones; i++) {
        r->bones[i].voxels = rep->voxels[i + 1];
        r->bones[i].volume_ml = rep->volume_mm3[i + 1] / 1000;
        r->bones[i].used = rep->used[i + 1];
    }
    rc = 0;
done:
    free(rep);
    free(sb);
    return rc;
}

static const char *seg_name(const mri_run *r, const mri_bone *b)
{
    return r->o->labels ? "given" : solver_seg_method_name(b->used);
}

/* ---- meshes ---- */

static int write_mesh(const mri_run *r, const char *bone, const char *suffix, const solver_mesh *m)
{
    char path[800];
    snprintf(path, sizeof path, "%s/meshes/%s%s.stl", r->outdir, bone, suffix);
    proto_error pe;
    memset(&pe, 0, sizeof pe);
    if (cli_mesh_write(path, m, &pe) != 0) {
        fprintf(stderr, "bonecap: %s: %s\n", path, pe.msg[0] ? pe.msg : "write failed");
        return -1;
    }
    return 0;
}

/* The subject's own bone surface from label lab. */
static int mri_surface(mri_run *r, mri_bone *b, float lab)
{
    solver_error e;
    memset(&e, 0, sizeof e);
    int rc = solver_isosurface(r->labels, lab, &b->mri, &e);
    if (rc == 0 && solver_mesh_keep_largest(b->mri) < 0)
        rc = SOLVER_ENOMEM;
    if (rc == 0 && r->o->smooth > 0)
        rc = solver_mesh_smooth(b->mri, (int)r->o->smooth, &e);
    if (rc == 0 && b->mri->nt > (size_t)r->o->max_tris)
        rc = solver_mesh_decimate(b->mri, (size_t)r->o->max_tris, &e);
    if (rc == 0)
        rc = solver_mesh_topology(b->mri, &b->topo);
    if (rc != 0) {
        char what[96];
        snprintf(what, sizeof what, "%s surface", b->name);
        print_solver_err(what, &e, rc);
        return -1;
    }
    return write_mesh(r, b->name, "_mri", b->mri);
}

/* Appends src to dst, scaling every vertex by s[] (per axis) and k. */
static int mesh_append(solver_mesh *dst, const solver_mesh *src, const double s[3], double k)
{
    size_t base = dst->nv;
    for (size_t i = 0; i < src->nv; i++) {
        double p[3] = {src->v[3 * i] * s[0] * k, src->v[3 * i + 1] * s[1] * k,
                       src->v[3 * i + 2] * s[2] * k};
        if (solver_mesh_add_vertex(dst, p) < 0)
            return -1;
    }
    for (size_t i = 0; i < src->nt; i++)
        if (solver_mesh_add_tri(dst, (uint32_t)(base + src->t[3 * i]),
                                (uint32_t)(base + src->t[3 * i + 1]),
                                (uint32_t)(base + src->t[3 * i + 2])) < 0)
            return -1;
    return 0;
}

/* Does mesh file f belong to the bone itself (tibia_r.vtp, humerus_rv.vtp),
 * rather than to a bone sharing its body (fibula_r.vtp on the tibia)? */
static bool own_mesh(const char *f, const char *body)
{
    size_t n = strlen(body);
    size_t base = n > 2 && body[n - 2] == '_' ? n - 2 : n;
    return !strncmp(f, body, base);
}

/* The generic bone of body b in mm, in its body frame. */
static int generic_mesh(const mri_run *r, int b, solver_mesh **out)
{
    const osim_body *body = &r->osim->bodies[b];
    bool any_own = false;
    for (size_t i = 0; i < body->nmeshes; i++)
        any_own |= own_mesh(body->meshes[i].file, body->name);
    solver_mesh *g = solver_mesh_new(0, 0);
    if (!g)
        return -1;
    for (size_t i = 0; i < body->nmeshes; i++) {
        if (any_own && !own_mesh(body->meshes[i].file, body->name))
            continue;
        char path[800];
        snprintf(path, sizeof path, "%s/%s", r->geomdir, body->meshes[i].file);
        solver_mesh *m;
        if (cli_load_mesh(path, &m) != 0)
            goto fail;
        int rc = mesh_append(g, m, body->meshes[i].scale, r->osim->length_scale);
        solver_mesh_free(m);
        if (rc != 0)
            goto fail;
    }
    if (g->nt == 0) {
        fprintf(stderr, PROG ": the generic model has no mesh for %s\n", body->name);
        goto fail;
    }
    *out = g;
    return 0;
fail:
    solver_mesh_free(g);
    return -1;
}

/* Extent of m's vertices along their principal axis (largest variance). */
static double major_extent(const solver_mesh *m)
{
    double c[3] = {0, 0, 0}, C[9] = {0}, w[3];
    for (size_t i = 0; i < m->nv; i++)
        vm_add(c, c, &m->v[3 * i]);
    vm_scale(c, c, 1.0 / (double)m->nv);
    for (size_t i = 0; i < m->nv; i++) {
        double d[3];
        vm_sub(d, &m->v[3 * i], c);
        for (int a = 0; a < 3; a++)
            for (int b = 0; b < 3; b++)
                C[a * 3 + b] += d[a] * d[b];
    }
    if (LAPACKE_dsyev(LAPACK_ROW_MAJOR, 'V', 'U', 3, C, 3, w) != 0)
        return 0;
    double ax[3] = {C[2], C[5], C[8]}, lo = INFINITY, hi = -INFINITY; /* largest eigenvalue last */
    for (size_t i = 0; i < m->nv; i++) {
        double t = vm_dot(&m->v[3 * i], ax);
        lo = fmin(lo, t);
        hi = fmax(hi, t);
    }
    return hi - lo;
}

/* R = U V^T of J = U S V^T, a proper rotation. Returns 0 or -1. */
static int polar_rotation(const double J[9], double R[9])
{
    double a[9], s[3], u[9], vt[9], superb[2];
    memcpy(a, J, sizeof a);
    if (LAPACKE_dgesvd(LAPACK_ROW_MAJOR, 'A', 'A', 3, 3, a, 3, s, u, 3, vt, 3, superb) != 0 ||
        !(s[2] > 1e-9 * s[0]))
        return -1;
    vm_mat_mul(R, u, vt);
    if (vm_mat_det(R) < 0) {
        for (int i = 0; i < 3; i++)
            u[i * 3 + 2] = -u[i * 3 + 2];
        vm_mat_mul(R, u, vt);
    }
    return 0;
}

static double rot_angle_deg(const double A[9], const double B[9])
{
    double t[9];
    vm_mat_tmul(t, A, B); /* A^T B */
    double c = (t[0] + t[4] + t[8] - 1) / 2;
    return acos(c > 1 ? 1 : c < -1 ? -1 : c) * 180 / M_PI;
}

/* Pose of the fitted bone from W: origin, axes (polar decomposition of the
 * Jacobian at the generic origin, central differences over 1 mm) and the
 * distal joint. */
static int bone_pose(mri_run *r, mri_bone *b, const solver_rbf *w, const solver_mesh *generic)
{
    static const double zero[3] = {0, 0, 0};
    const double h = 1.0;
    double J[9];
    solver_rbf_apply(w, zero, b->origin);
    for (int c = 0; c < 3; c++) {
        double p[3] = {0, 0, 0}, q[3] = {0, 0, 0}, wp[3], wq[3];
        p[c] = h;
        q[c] = -h;
        solver_rbf_apply(w, p, wp);
        solver_rbf_apply(w, q, wq);
        for (int k = 0; k < 3; k++)
            J[k * 3 + c] = (wp[k] - wq[k]) / (2 * h);
    }
    if (polar_rotation(J, b->R) != 0) {
        fprintf(stderr, PROG ": %s: the fitted transform is degenerate at the bone's origin\n",
                b->name);
        return -1;
    }
    b->axes_vs_sim_deg = rot_angle_deg(b->R, b->rep.R);
    double d[3], wd[3], rel[3];
    if (osim_distal(r->osim, b->body, d, NULL) == 0) {
        vm_scale(d, d, r->osim->length_scale * b->prescale); /* in the pre-scaled generic */
        b->distal_from_joint = true;
    } else {
        /* No child joint (a hand): the generic bone's far end along -y. */
        double lo[3], hi[3];
        solver_mesh_bounds(generic, lo, hi);
        vm_set(d, 0, lo[1], 0);
    }
    solver_rbf_apply(w, d, wd);
    if (solver_similarity(generic->v, b->fitted->v, NULL, generic->nv, 1, b->g_R, &b->g_s,
                          b->g_t) == 0) {
        vm_copy(b->g_origin, b->g_t);
        double sd[3];
        vm_mat_mulv(sd, b->g_R, d);
        vm_axpy(b->g_distal, b->g_t, b->g_s, sd);
    }
    /* bonecap's y runs along the bone, distal -> proximal joint
     * (solver/subject.h); OpenSim's body y is only roughly that (the radius
     * and ulna shafts lean several degrees). Keep the whole bone's x as far
     * as it is orthogonal to the joint line: W's local rotation at the
     * origin (in the ulna's trochlear notch, off the bone) turned the
     * phantom ulna's x by 60-150 degrees, the global similarity by 4. */
    double y[3], x[3], z[3];
    vm_sub(y, b->origin, wd);
    if (vm_normalize(y) > 0) {
        vm_mat_col(x, b->g_s > 0 ? b->g_R : b->R, 0);
        vm_axpy(x, x, -vm_dot(x, y), y);
        if (vm_normalize(x) > 0) {
            vm_cross(z, x, y);
            vm_mat_from_axes(b->R, x, y, z);
        }
    }
    vm_sub(rel, wd, b->origin);
    vm_mat_tmulv(b->distal_local, b->R, rel);
    return 0;
}

static int fit_bone(mri_run *r, mri_bone *b)
{
    solver_mesh *g = NULL;
    solver_rbf *w = NULL;
    int rc = -1;
    if (generic_mesh(r, b->body, &g) != 0)
        goto done;
    b->generic_nv = g->nv;
    /* Start the fit at the right size: the generic is scaled by the ratio of
     * the two bones' lengths along their principal axes before the RBFT, so
     * its similarity-with-scale ICP starts near scale 1. W below is then
     * the fit's warp composed with this scaling (the origin is unchanged). */
    double ge = major_extent(g), te = major_extent(b->mri);
    b->prescale = ge > 0 && te > 0 ? te / ge : 1;
    solver_mesh_transform(g, NULL, b->prescale, (double[3]){0, 0, 0});
    solver_rbft_opts ro;
    solver_rbft_opts_init(&ro);
    if (r->o->sigma > 0)
        ro.sigma = r->o->sigma;
    ro.use_prior = r->o->use_prior;
    memcpy(ro.prior_R, r->o->prior_R, sizeof ro.prior_R);
    ro.prior_tol = PRIOR_TOL;
    solver_error e;
    memset(&e, 0, sizeof e);
    int src = solver_rbft(g, b->mri, NULL, NULL, 0, &ro, &w, &b->fitted, &b->rep, &e);
    if (src != 0) {
        char what[96];
        snprintf(what, sizeof what, "fitting the generic %s", b->name);
        print_solver_err(what, &e, src);
        goto done;
    }
    if (bone_pose(r, b, w, g) != 0 || write_mesh(r, b->name, "", b->fitted) != 0)
        goto done;
    if (solver_mesh_index_new(b->fitted, &b->ix) != 0) {
        fprintf(stderr, PROG ": %s: cannot index the fitted surface\n", b->name);
        goto done;
    }
    rc = 0;
done:
    solver_rbf_free(w);
    solver_mesh_free(g);
    return rc;
}

/* ---- markers ---- */

static int bone_by_name(const mri_run *r, const char *name)
{
    for (size_t i = 0; i < r->nbones; i++)
        if (!strcmp(r->bones[i].name, name))
            return (int)i;
    return -1;
}

/* The model's bone for a marker name (its marker list, then its assign map), or NULL. */
static const char *model_bone_of(const solver_subject *m, const char *marker)
{
    if (!m)
        return NULL;
    int k = solver_subject_marker_find(m, marker);
    if (k >= 0)
        return m->bones[m->markers[k].bone].name;
    for (size_t i = 0; i < m->nassign; i++)
        if (!strcmp(m->assign[i].marker, marker) && m->assign[i].bone >= 0)
            return m->bones[m->assign[i].bone].name;
    return NULL;
}

static int place_markers(mri_run *r)
{
    r->marks = calloc(r->nmarkers ? r->nmarkers : 1, sizeof *r->marks);
    if (!r->marks) {
        fprintf(stderr, PROG ": out of memory\n");
        return -1;
    }
    for (size_t i = 0; i < r->nmarkers; i++) {
        mri_mark *k = &r->marks[i];
        k->m = r->markers[i];
        if (r->o->snap) {
            double p[3];
            vm_copy(p, k->m.p);
            if (solver_snap_to_skin(r->img, r->labels, p) == 0) {
                k->snapped_mm = vm_dist(p, k->m.p);
                vm_copy(k->m.p, p);
            } else {
                fprintf(stderr, PROG ": marker %s: no skin surface near it to snap to\n",
                        k->m.name);
                return -1;
            }
        }
        const char *mb = model_bone_of(r->model, k->m.name);
        k->bone = mb ? bone_by_name(r, mb) : -1;
        k->by_model = k->bone >= 0;
        double best = INFINITY;
        for (size_t b = 0; b < r->nbones; b++) {
            double d = solver_mesh_closest(r->bones[b].ix, k->m.p, NULL, NULL);
            if (k->by_model && (int)b == k->bone)
                k->surface_mm = d;
            if (!k->by_model && d < best) {
                best = d;
                k->bone = (int)b;
                k->surface_mm = d;
            }
        }
    }
    return 0;
}

/* ---- the subject ---- */

/* Subject order: the model's bones (parents first) that were seeded, then
 * the other seeded bones in seed order. */
static size_t bone_order(const mri_run *r, int *order)
{
    size_t n = 0;
    bool *taken = calloc(r->nbones ? r->nbones : 1, sizeof *taken);
    if (!taken)
        return 0;
    for (size_t i = 0; r->model && i < r->model->nbones; i++) {
        int b = bone_by_name(r, r->model->bones[i].name);
        if (b >= 0 && !taken[b]) {
            order[n++] = b;
            taken[b] = true;
        }
    }
    for (size_t b = 0; b < r->nbones; b++)
        if (!taken[b])
            order[n++] = (int)b;
    free(taken);
    return n;
}

/* Subject index of bone b's parent: the model's parent when it was seeded;
 * without a model, the nearest seeded ancestor in the OpenSim tree; else -1. */
static int parent_of(const mri_run *r, const mri_bone *b)
{
    if (r->model) {
        int mb = solver_subject_bone_find(r->model, b->name);
        if (mb < 0 || r->model->bones[mb].parent < 0)
            return -1;
        int pb = bone_by_name(r, r->model->bones[r->model->bones[mb].parent].name);
        return pb >= 0 ? r->bones[pb].sub : -1;
    }
    const osim_joint *j = osim_parent_joint(r->osim, b->body);
    for (size_t guard = 0; j && j->parent >= 0 && guard < r->osim->njoints; guard++) {
        int pb = bone_by_name(r, r->osim->bodies[j->parent].name);
        if (pb >= 0)
            return r->bones[pb].sub;
        j = osim_parent_joint(r->osim, j->parent);
    }
    return -1;
}

static void fill_bone(const mri_run *r, mri_bone *b, solver_bone *sb)
{
    snprintf(sb->name, sizeof sb->name, "%s", b->name);
    sb->parent = parent_of(r, b);
    vm_copy(sb->rest_p, b->origin);
    vm_mat_to_quat(sb->rest_q, b->R);
    vm_quat_canon(sb->rest_q);
    vm_set(sb->proximal, 0, 0, 0);
    vm_copy(sb->distal, b->distal_local);
    snprintf(sb->mesh, sizeof sb->mesh, "meshes/%s.stl", b->name);
    int mb = r->model ? solver_subject_bone_find(r->model, b->name) : -1;
    if (mb >= 0) {
        snprintf(sb->unity, sizeof sb->unity, "%s", r->model->bones[mb].unity);
        sb->joint_weight = r->model->bones[mb].joint_weight;
    }
}

/* roll_ref and anchor_marker of the model, by name, where the markers exist
 * (and, for the anchor, ride this bone's parent). */
static void model_marker_refs(const mri_run *r, solver_subject *s)
{
    for (size_t i = 0; r->model && i < s->nbones; i++) {
        int mb = solver_subject_bone_find(r->model, s->bones[i].name);
        if (mb < 0)
            continue;
        const solver_bone *m = &r->model->bones[mb];
        if (m->roll_ref >= 0)
            s->bones[i].roll_ref =
                solver_subject_marker_find(s, r->model->markers[m->roll_ref].name);
        if (m->anchor_marker >= 0) {
            int k = solver_subject_marker_find(s, r->model->markers[m->anchor_marker].name);
            if (k >= 0 && s->bones[i].parent >= 0 && s->markers[k].bone == s->bones[i].parent)
                s->bones[i].anchor_marker = k;
        }
    }
}

static json_t *dist_json(const solver_dist_stats *d)
{
    return json_pack("{s:f,s:f,s:f,s:f}", "mean", d->mean, "rms", d->rms, "p95", d->p95, "max",
                     d->max);
}

static json_t *calibration_json(const mri_run *r, const solver_subject *s)
{
    json_t *bones = json_object(), *marks = json_object();
    json_t *root = json_pack("{s:s,s:s,s:s,s:s,s:s,s:b,s:o,s:o}", "method", "mri", "volume",
                             r->o->volume, "seeds", r->o->seeds, "markers", r->o->markers, "model",
                             r->model ? r->model->model : "", "snap", r->o->snap, "bones", bones,
                             "marker_fit", marks);
    if (!root)
        return NULL;
    for (size_t i = 0; i < r->nbones; i++) {
        const mri_bone *b = &r->bones[i];
        json_t *rb = json_pack("{s:f,s:f,s:o,s:o,s:o,s:o,s:f,s:f,s:f,s:f,s:i}", "feature_rms_mm",
                               b->rep.feature_rms, "sigma_mm", b->rep.sigma, "before",
                               dist_json(&b->rep.before), "after", dist_json(&b->rep.after),
                               "before_back", dist_json(&b->rep.before_back), "after_back",
                               dist_json(&b->rep.after_back), "symmetric_mean_mm", b->rep.sym_mean,
                               "symmetric_max_mm", b->rep.sym_max, "scale", b->rep.scale, "lambda",
                               b->rep.lambda, "iterations", b->rep.iterations);
        if (rb && r->o->use_prior)
            json_object_set_new(rb, "prior_deg", json_real(b->rep.prior_deg));
        char mesh[96];
        snprintf(mesh, sizeof mesh, "meshes/%s_mri.stl", b->name);
        json_t *e =
            json_pack("{s:I,s:f,s:s,s:s,s:I,s:b,s:o,s:f,s:s}", "voxels", (json_int_t)b->voxels,
                      "volume_ml", b->volume_ml, "segment_method", seg_name(r, b), "mri_mesh", mesh,
                      "mri_mesh_triangles", (json_int_t)b->mri->nt, "mri_mesh_closed",
                      b->topo.closed && b->topo.manifold && b->topo.oriented, "rbft", rb,
                      "axes_vs_similarity_deg", b->axes_vs_sim_deg, "distal_from",
                      b->distal_from_joint ? "generic joint" : "generic mesh extent");
        if (!e || json_object_set_new(bones, b->name, e) != 0)
            goto fail;
        json_object_set_new(e, "global_similarity",
                            json_pack("{s:[f,f,f],s:[f,f,f],s:f}", "origin", b->g_origin[0],
                                      b->g_origin[1], b->g_origin[2], "distal", b->g_distal[0],
                                      b->g_distal[1], b->g_distal[2], "scale", b->g_s));
    }
    for (size_t i = 0; i < r->nmarkers; i++) {
        const mri_mark *k = &r->marks[i];
        json_t *e =
            json_pack("{s:s,s:s,s:f}", "bone", s->bones[r->bones[k->bone].sub].name, "assigned_by",
                      k->by_model ? "model" : "nearest surface", "surface_mm", k->surface_mm);
        if (e && r->o->snap)
            json_object_set_new(e, "snapped_mm", json_real(k->snapped_mm));
        if (e && isfinite(k->m.fit_rms_mm))
            json_object_set_new(e, "fit_rms_mm", json_real(k->m.fit_rms_mm));
        if (!e || json_object_set_new(marks, k->m.name, e) != 0)
            goto fail;
    }
    return root;
fail:
    json_decref(root);
    return NULL;
}

static double marker_diameter(const mri_run *r)
{
    double sum = 0;
    size_t n = 0;
    for (size_t i = 0; i < r->nmarkers; i++)
        if (isfinite(r->markers[i].diameter_mm) && r->markers[i].diameter_mm > 0) {
            sum += r->markers[i].diameter_mm;
            n++;
        }
    if (n)
        return sum / (double)n;
    return r->model ? r->model->marker_diameter : 14.0;
}

static int build_subject(mri_run *r)
{
    int *order = calloc(r->nbones ? r->nbones : 1, sizeof *order);
    solver_subject *s = solver_subject_new(r->nbones, r->nmarkers);
    json_t *cal = NULL;
    if (!order || !s)
        goto nomem;
    size_t n = bone_order(r, order);
    for (size_t i = 0; i < n; i++) {
        mri_bone *b = &r->bones[order[i]];
        b->sub = (int)i;
        fill_bone(r, b, &s->bones[i]);
    }
    s->nbones = n;
    for (size_t i = 0; i < r->nmarkers; i++) {
        const mri_mark *k = &r->marks[i];
        const mri_bone *b = &r->bones[k->bone];
        solver_marker *m = &s->markers[i];
        snprintf(m->name, sizeof m->name, "%s", k->m.name);
        m->bone = b->sub;
        double rel[3];
        vm_sub(rel, k->m.p, b->origin);
        vm_mat_tmulv(m->pos, b->R, rel);
        m->weight = 1;
    }
    s->nmarkers = r->nmarkers;
    model_marker_refs(r, s);
    if (r->o->name)
        snprintf(s->name, sizeof s->name, "%s", r->o->name);
    else
        snprintf(s->name, sizeof s->name, "%.*s", (int)strcspn(base_name(r->o->volume), "."),
                 base_name(r->o->volume));
    if (r->model)
        snprintf(s->model, sizeof s->model, "%s", r->model->model);
    s->marker_diameter = marker_diameter(r);
    cal = calibration_json(r, s);
    if (!cal || !(s->calibration_json =
                      json_dumps(cal, JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(6))))
        goto nomem;
    json_decref(cal);
    cal = NULL;
    solver_error e;
    memset(&e, 0, sizeof e);
    int rc = solver_subject_finish(s, &e);
    if (rc != 0) {
        print_solver_err("the subject", &e, rc);
        goto fail;
    }
    free(order);
    r->s = s;
    return 0;
nomem:
    fprintf(stderr, PROG ": out of memory\n");
fail:
    json_decref(cal);
    solver_subject_free(s);
    free(order);
    return -1;
}

static void print_table(const mri_run *r)
{
    if (r->o->quiet)
        return;
    fprintf(stderr, "%-10s %8s %8s %-9s %6s %8s %9s %9s %8s %8s %8s %8s %7s %s\n", "bone", "voxels",
            "ml", "method", "tris", "feat_rms", "before_mm", "after_mm", "back_mm", "sym_mm",
            "sym_max", "prior_d", "len_mm", "parent");
    for (size_t i = 0; i < r->s->nbones; i++) {
        const solver_bone *sb = &r->s->bones[i];
        const mri_bone *b = &r->bones[bone_by_name(r, sb->name)];
        fprintf(stderr,
                "%-10s %8zu %8.1f %-9s %6zu %8.2f %9.2f %9.2f %8.2f %8.2f %8.2f %8.1f %7.1f %s\n",
                b->name, b->voxels, b->volume_ml, seg_name(r, b), b->mri->nt, b->rep.feature_rms,
                b->rep.before.mean, b->rep.after.mean, b->rep.after_back.mean, b->rep.sym_mean,
                b->rep.sym_max, b->rep.prior_deg, sb->length,
                sb->parent >= 0 ? r->s->bones[sb->parent].name : "-");
    }
    fprintf(stderr, "%-8s %-10s %-16s %10s\n", "marker", "bone", "by", "surface_mm");
    for (size_t i = 0; i < r->nmarkers; i++) {
        const mri_mark *k = &r->marks[i];
        fprintf(stderr, "%-8s %-10s %-16s %10.1f\n", k->m.name, r->bones[k->bone].name,
                k->by_model ? "model" : "nearest surface", k->surface_mm);
    }
}

static void run_fini(mri_run *r)
{
    for (size_t i = 0; r->bones && i < r->nbones; i++) {
        solver_mesh_index_free(r->bones[i].ix);
        solver_mesh_free(r->bones[i].fitted);
        solver_mesh_free(r->bones[i].mri);
    }
    free(r->bones);
    free(r->marks);
    free(r->markers);
    free(r->seeds);
    osim_free(r->osim);
    solver_subject_free(r->s);
    solver_subject_free(r->model);
    solver_volume_free(r->labels);
    solver_volume_free(r->img);
}

static int run(const mri_opts *o)
{
    mri_run r;
    memset(&r, 0, sizeof r);
    r.o = o;
    int status = 1;
    double t0 = cli_now_s();
    dir_of(o->out, r.outdir, sizeof r.outdir);
    char meshdir[600];
    snprintf(meshdir, sizeof meshdir, "%s/meshes", r.outdir);
    if (cli_seeds_read(o->seeds, &r.seeds, &r.nseeds) != 0 ||
        cli_markers_read(o->markers, &r.markers, &r.nmarkers) != 0 || load_model(&r) != 0 ||
        load_generic(&r) != 0 || cli_load_volume(o->volume, &r.img) != 0 ||
        cli_make_dirs("bonecap calibrate mri", meshdir) != 0)
        goto done;
    r.bones = calloc(r.nseeds ? r.nseeds : 1, sizeof *r.bones);
    if (!r.bones) {
        fprintf(stderr, PROG ": out of memory\n");
        goto done;
    }
    say(&r, PROG ": %s: %zux%zux%zu voxels, %zu seeds, %zu markers\n", o->volume, r.img->nx,
        r.img->ny, r.img->nz, r.nseeds, r.nmarkers);
    if (segment(&r) != 0)
        goto done;
    for (size_t i = 0; i < r.nbones; i++) {
        mri_bone *b = &r.bones[i];
        say(&r, PROG ": %s: surface and fit of the generic bone (%.1f s)\n", b->name,
            cli_now_s() - t0);
        if (mri_surface(&r, b, (float)(i + 1)) != 0 || fit_bone(&r, b) != 0)
            goto done;
    }
    if (place_markers(&r) != 0 || build_subject(&r) != 0)
        goto done;
    print_table(&r);
    if (cli_save_subject(o->out, r.s) != 0)
        goto done;
    say(&r, PROG ": wrote %s and %s/ (%.1f s)\n", o->out, meshdir, cli_now_s() - t0);
    status = 0;
done:
    run_fini(&r);
    return status;
}

int calib_mri_main(int argc, char **argv)
{
    mri_opts o;
    int rc = parse_args(argc, argv, &o);
    if (rc != 0)
        return rc == CLI_HELP ? 0 : 2;
    return run(&o);
}
