/* mri_mesh.c - `bonecap mri mesh`: one closed surface per label of a label volume
 * (solver/isosurf.h), optionally smoothed and decimated (solver/meshops.h), written as STL, OBJ
 * and/or PLY into a folder with a meshes.json index, and a table of what was made. */
#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/mesh_io.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "solver/isosurf.h"
#include "solver/meshops.h"

#define MAX_FORMATS 3
#define MAX_LABELS 256  /* names given with --label */
#define MAX_VALUES 1000 /* distinct values meshed from one volume */

static const char *const format_names[] = {"stl", "obj", "ply", NULL};

typedef struct mesh_opts {
    const char *labels, *outdir;
    const char *formats[MAX_FORMATS];
    size_t nformats;
    const char *only[MAX_LABELS];
    size_t nonly;
    long smooth, max_tri;
    double decimate;
    bool have_max, have_dec, largest, quiet;
} mesh_opts;

typedef struct mesh_label {
    float value;
    char name[SOLVER_NAME_MAX];
    bool skin;
} mesh_label;

static const char prog[] = "bonecap mri mesh";

static int parse_args(int argc, char **argv, mesh_opts *o)
{
    memset(o, 0, sizeof *o);
    const cli_opt opts[] = {
        {"-o", "DIR", CLI_STRING, &o->outdir,
         .help = "output folder (created): DIR/NAME.EXT per label, DIR/meshes.json"},
        {"--format", "stl|obj|ply", CLI_LIST, o->formats, .count = &o->nformats,
         .max_count = MAX_FORMATS, .help = "file format (repeatable; default stl)"},
        {"--smooth", "N", CLI_LONG, &o->smooth, .min = 0, .max = 1000,
         .bad = "expected 0..1000 rounds, got '%s'",
         .help = "Taubin smoothing rounds, no shrinkage (default 0)"},
        {"--max-triangles", "N", CLI_LONG, &o->max_tri, .min = 4, .max = 1L << 31,
         .seen = &o->have_max, .bad = "expected a triangle count >= 4, got '%s'",
         .help = "decimate each surface to at most N triangles"},
        {"--decimate", "FRACTION", CLI_DOUBLE, &o->decimate, .lo = 0, .lo_open = true, .hi = 1,
         .seen = &o->have_dec, .bad = "expected a fraction in (0, 1], got '%s'",
         .help = "decimate each surface to FRACTION of its triangles"},
        {"--label", "NAME", CLI_LIST, o->only, .count = &o->nonly, .max_count = MAX_LABELS,
         .help = "mesh only this label, by name or value (repeatable)"},
        {"--largest", NULL, CLI_FLAG, &o->largest,
         .help = "keep only the largest connected piece of each surface"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no progress on stderr"},
    };
    const cli_cmd cmd = {
        .prog = prog,
        .header = "usage: bonecap mri mesh labels.nii.gz -o DIR [--format stl|obj|ply]...\n"
                  "           [--smooth N] [--max-triangles N | --decimate FRACTION]\n"
                  "           [--label NAME]... [--largest]\n"
                  "Closed, outward-oriented surfaces (mm, world coordinates) of every label named\n"
                  "in the sidecar labels.json (written by `bonecap mri segment`), or of every\n"
                  "distinct nonzero value (label_<v>) without one. The skin label is the body\n"
                  "outline: the union of all nonzero labels with cavities filled.\n",
        .col = 24,
        CLI_OPTS(opts),
        .pos = {&o->labels},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->labels || !o->outdir) {
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    if (o->have_max && o->have_dec) {
        fprintf(stderr, "%s: give --max-triangles or --decimate, not both\n", prog);
        return CLI_EUSAGE;
    }
    for (size_t i = 0; i < o->nformats; i++) {
        size_t k = 0;
        while (format_names[k] && strcmp(format_names[k], o->formats[i]))
            k++;
        if (!format_names[k]) {
            fprintf(stderr, "%s: --format: expected stl, obj or ply, got '%s'\n", prog,
                    o->formats[i]);
            return CLI_EUSAGE;
        }
    }
    if (o->nformats == 0)
        o->formats[o->nformats++] = "stl";
    return 0;
}

/* ---- labels: the sidecar, or the distinct values ---- */

/* labels.nii.gz -> labels.json, labels.nii -> labels.json, else FILE.json. */
static void sidecar_path(const char *vol, char *buf, size_t size)
{
    size_t n = strlen(vol);
    if (n > 7 && !strcmp(vol + n - 7, ".nii.gz"))
        n -= 7;
    else if (n > 4 && !strcmp(vol + n - 4, ".nii"))
        n -= 4;
    snprintf(buf, size, "%.*s.json", (int)n, vol);
}

static int is_skin_name(const char *s) { return !strcmp(s, "skin") || !strcmp(s, "body"); }

/* Reads the sidecar. Returns the number of labels (0: no sidecar file) or -1 after printing
 * what is wrong, naming the JSON path. */
static long read_sidecar(const char *path, mesh_label *labs, size_t cap)
{
    struct stat st;
    if (stat(path, &st) != 0 && errno == ENOENT)
        return 0;
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    if (!root) {
        fprintf(stderr, "%s: %s:%d:%d: %s\n", prog, path, je.line, je.column, je.text);
        return -1;
    }
    long n = -1;
    json_t *arr = json_object_get(root, "labels");
    if (!json_is_array(arr)) {
        fprintf(stderr, "%s: %s: $.labels: expected an array of {\"value\", \"name\"}\n", prog,
                path);
        goto fail;
    }
    if (json_array_size(arr) > cap) {
        fprintf(stderr, "%s: %s: $.labels: %zu labels, at most %zu\n", prog, path,
                json_array_size(arr), cap);
        goto fail;
    }
    for (size_t i = 0; i < json_array_size(arr); i++) {
        json_t *e = json_array_get(arr, i), *v = json_object_get(e, "value");
        const char *name = json_string_value(json_object_get(e, "name"));
        if (!json_is_number(v) || !isfinite(json_number_value(v)) || json_number_value(v) == 0) {
            fprintf(stderr, "%s: %s: $.labels[%zu].value: expected a nonzero number\n", prog, path,
                    i);
            goto fail;
        }
        if (!name || !*name || strlen(name) >= SOLVER_NAME_MAX || strchr(name, '/')) {
            fprintf(stderr,
                    "%s: %s: $.labels[%zu].name: expected a file-name-safe string of 1..%d "
                    "characters\n",
                    prog, path, i, SOLVER_NAME_MAX - 1);
            goto fail;
        }
        labs[i].value = (float)json_number_value(v);
        snprintf(labs[i].name, sizeof labs[i].name, "%s", name);
        labs[i].skin = is_skin_name(name);
        for (size_t j = 0; j < i; j++)
            if (!strcmp(labs[j].name, name) || labs[j].value == labs[i].value) {
                fprintf(stderr, "%s: %s: $.labels[%zu]: same %s as $.labels[%zu]\n", prog, path, i,
                        strcmp(labs[j].name, name) ? "value" : "name", j);
                goto fail;
            }
    }
    n = (long)json_array_size(arr);
fail:
    json_decref(root);
    return n;
}

static int cmp_float(const void *a, const void *b)
{
    float x = *(const float *)a, y = *(const float *)b;
    return (x > y) - (x < y);
}

/* Every distinct finite nonzero value as label_<v>. Returns the count or -1 (printed). */
static long distinct_labels(const solver_volume *v, mesh_label *labs, size_t cap)
{
    float *seen = malloc(cap * sizeof *seen);
    if (!seen) {
        fprintf(stderr, "%s: out of memory\n", prog);
        return -1;
    }
    size_t n = 0, nvox = v->nx * v->ny * v->nz;
    for (size_t i = 0; i < nvox; i++) {
        float x = v->data[i];
        if (x == 0 || !isfinite(x) || (n && x == seen[n - 1]))
            continue;
        size_t j = 0;
        while (j < n && seen[j] != x)
            j++;
        if (j < n)
            continue;
        if (n == cap) {
            fprintf(stderr, "%s: %s: more than %zu distinct values: not a label volume\n", prog,
                    v->source, cap);
            free(seen);
            return -1;
        }
        seen[n++] = x;
    }
    qsort(seen, n, sizeof *seen, cmp_float);
    for (size_t i = 0; i < n; i++) {
        labs[i].value = seen[i];
        snprintf(labs[i].name, sizeof labs[i].name, "label_%g", (double)seen[i]);
        labs[i].skin = false;
    }
    free(seen);
    return (long)n;
}

/* Whether --label selected this label (all when none was given). */
static bool selected(const mesh_opts *o, const mesh_label *l, bool *used)
{
    if (o->nonly == 0)
        return true;
    for (size_t i = 0; i < o->nonly; i++) {
        double x;
        if (!strcmp(o->only[i], l->name) ||
            (cli_parse_double(o->only[i], &x) == 0 && (float)x == l->value)) {
            used[i] = true;
            return true;
        }
    }
    return false;
}

/* ---- output ---- */

typedef struct mesh_result {
    size_t nt, nv;
    solver_mesh_topo topo;
    double volume_mm3, area_mm2, seconds;
} mesh_result;

/* Meshes, cleans and writes one label. Returns 0, 1 when the label has no voxel (warned), or
 * -1 on failure (printed). */
static int mesh_one(const mesh_opts *o, const solver_volume *v, const mesh_label *l,
                    mesh_result *res, json_t *index)
{
    double t0 = cli_now_s();
    solver_mesh *m = NULL;
    solver_error e;
    memset(&e, 0, sizeof e);
    int rc =
        l->skin ? solver_isosurface_outline(v, &m, &e) : solver_isosurface(v, l->value, &m, &e);
    if (rc == SOLVER_EMISSING) {
        fprintf(stderr, "%s: %s: %s: %s (skipped)\n", prog, v->source, l->name, e.msg);
        return 1;
    }
    if (rc != SOLVER_OK) {
        fprintf(stderr, "%s: %s: %s: %s\n", prog, v->source, l->name, e.msg);
        return -1;
    }
    int ret = -1;
    size_t raw = m->nt;
    if (o->largest && solver_mesh_keep_largest(m) < 0)
        goto oom;
    if (o->smooth > 0 && solver_mesh_smooth(m, (int)o->smooth, &e) != SOLVER_OK)
        goto oom;
    size_t target = o->have_max   ? (size_t)o->max_tri
                    : o->have_dec ? (size_t)ceil(o->decimate * (double)m->nt)
                                  : m->nt;
    if (target < m->nt && solver_mesh_decimate(m, target, &e) != SOLVER_OK)
        goto oom;
    if (solver_mesh_topology(m, &res->topo) != SOLVER_OK)
        goto oom;
    res->nt = m->nt;
    res->nv = m->nv;
    res->volume_mm3 = solver_mesh_volume(m);
    res->area_mm2 = solver_mesh_area(m);
    json_t *files = json_array();
    for (size_t f = 0; f < o->nformats; f++) {
        char path[1200], name[SOLVER_NAME_MAX + 8];
        snprintf(name, sizeof name, "%s.%s", l->name, o->formats[f]);
        snprintf(path, sizeof path, "%s/%s", o->outdir, name);
        proto_error pe = {.offset = -1};
        if (cli_mesh_write(path, m, &pe) != 0) {
            fprintf(stderr, "%s: %s: %s\n", prog, path, pe.msg);
            json_decref(files);
            goto fail;
        }
        json_array_append_new(files, json_string(name));
    }
    res->seconds = cli_now_s() - t0;
    if (!o->quiet)
        fprintf(stderr, "%s: %s: %zu triangles meshed, %zu written (%.2f s)\n", prog, l->name, raw,
                res->nt, res->seconds);
    json_t *e2 = json_object();
    json_object_set_new(e2, "name", json_string(l->name));
    json_object_set_new(e2, "value", json_real(l->value));
    json_object_set_new(e2, "skin", json_boolean(l->skin));
    json_object_set_new(e2, "files", files);
    json_object_set_new(e2, "triangles", json_integer((json_int_t)res->nt));
    json_object_set_new(e2, "vertices", json_integer((json_int_t)res->nv));
    json_object_set_new(e2, "closed", json_boolean(res->topo.closed));
    json_object_set_new(e2, "manifold", json_boolean(res->topo.manifold));
    json_object_set_new(e2, "oriented", json_boolean(res->topo.oriented));
    json_object_set_new(e2, "components", json_integer((json_int_t)res->topo.components));
    json_object_set_new(e2, "euler", json_integer(res->topo.euler));
    json_object_set_new(e2, "volume_mm3", json_real(res->volume_mm3));
    json_object_set_new(e2, "area_mm2", json_real(res->area_mm2));
    json_array_append_new(index, e2);
    ret = 0;
    goto fail;
oom:
    fprintf(stderr, "%s: %s: %s\n", prog, l->name, e.msg[0] ? e.msg : "out of memory");
fail:
    solver_mesh_free(m);
    return ret;
}

static int write_index(const mesh_opts *o, const solver_volume *v, json_t *meshes)
{
    char path[1200], tmp[1300];
    snprintf(path, sizeof path, "%s/meshes.json", o->outdir);
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    json_t *root = json_object();
    json_object_set_new(root, "source", json_string(v->source));
    json_object_set_new(root, "units", json_string("mm"));
    json_object_set_new(root, "smooth", json_integer(o->smooth));
    json_object_set(root, "meshes", meshes);
    int rc = json_dump_file(root, tmp, JSON_INDENT(2) | JSON_REAL_PRECISION(10));
    json_decref(root);
    if (rc != 0 || rename(tmp, path) != 0) {
        fprintf(stderr, "%s: %s: cannot write: %s\n", prog, path, strerror(errno));
        remove(tmp);
        return -1;
    }
    return 0;
}

int mri_mesh_main(int argc, char **argv)
{
    mesh_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    int rc = 1;
    solver_volume *v = NULL;
    mesh_label *labs = calloc(MAX_VALUES, sizeof *labs);
    json_t *index = json_array();
    bool used[MAX_LABELS] = {false};
    if (!labs || !index) {
        fprintf(stderr, "%s: out of memory\n", prog);
        goto fail;
    }
    char side[1100];
    sidecar_path(o.labels, side, sizeof side);
    long nl = read_sidecar(side, labs, MAX_VALUES);
    if (nl < 0 || cli_load_volume(o.labels, &v) != 0)
        goto fail;
    if (nl == 0 && (nl = distinct_labels(v, labs, MAX_VALUES)) <= 0) {
        if (nl == 0)
            fprintf(stderr, "%s: %s: every voxel is 0: nothing to mesh\n", prog, o.labels);
        goto fail;
    }
    if (cli_make_dirs(prog, o.outdir) != 0)
        goto fail;
    if (!o.quiet)
        fprintf(stderr, "%s: %s: %zux%zux%zu voxels of %.3gx%.3gx%.3g mm, %ld labels\n", prog,
                o.labels, v->nx, v->ny, v->nz, v->spacing[0], v->spacing[1], v->spacing[2], nl);
    printf("%-20s %6s %10s %9s %6s %10s %9s\n", "label", "value", "triangles", "vertices", "closed",
           "volume_ml", "area_cm2");
    size_t made = 0, failed = 0;
    for (long i = 0; i < nl; i++) {
        if (!selected(&o, &labs[i], used))
            continue;
        mesh_result res;
        int r = mesh_one(&o, v, &labs[i], &res, index);
        if (r < 0) {
            failed++;
            continue;
        }
        if (r > 0)
            continue;
        made++;
        printf("%-20s %6g %10zu %9zu %6s %10.2f %9.2f\n", labs[i].name, (double)labs[i].value,
               res.nt, res.nv,
               res.topo.closed && res.topo.manifold && res.topo.oriented ? "yes" : "no",
               res.volume_mm3 / 1000, res.area_mm2 / 100);
        fflush(stdout);
    }
    for (size_t i = 0; i < o.nonly; i++)
        if (!used[i]) {
            fprintf(stderr, "%s: --label %s: no such label in %s\n", prog, o.only[i], o.labels);
            failed++;
        }
    if (write_index(&o, v, index) != 0)
        goto fail;
    if (made == 0)
        fprintf(stderr, "%s: %s: no surface written\n", prog, o.labels);
    rc = made > 0 && failed == 0 ? 0 : 1;
fail:
    json_decref(index);
    solver_volume_free(v);
    free(labs);
    return rc;
}
