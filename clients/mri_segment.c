/* mri_segment.c - `bonecap mri segment`: bone and skin labels from an MRI
 * volume (solver/segment.h), a labels.json sidecar and, with --png, overlay
 * pictures of sampled slices. Documented in docs/mri.md. */
#include <errno.h>
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "clients/png_write.h"
#include "solver/segment.h"

#define PROG "bonecap mri segment"
#define PNG_MAX_SIDE 2048
#define PNG_MIN_SIDE 384 /* pixels: smaller pictures are enlarged */

/* A seed as given: world mm or voxel coordinates. */
typedef struct seed_arg {
    char name[SOLVER_NAME_MAX];
    double p[3];
    int voxel; /* p is (i, j, k), else world mm */
    solver_seg_method method;
} seed_arg;

typedef struct seg_cfg {
    const char *vol, *out, *png, *seeds;
    const char *bone[SOLVER_SEG_MAX_BONES];
    size_t nbone;
    const char *method[SOLVER_SEG_MAX_BONES];
    size_t nmethod;
    bool skin, quiet;
    int axis;
    long png_every;
} seg_cfg;

static const char *const axis_names[] = {"i", "j", "k", NULL};
static const char *const method_names[] = {"auto", "shell", "threshold", NULL};

static int parse_args(int argc, char **argv, seg_cfg *c)
{
    memset(c, 0, sizeof *c);
    c->axis = 2;
    c->png_every = 10;
    const cli_opt opts[] = {
        {"--bone", "NAME=X,Y,Z", CLI_LIST, c->bone, .count = &c->nbone,
         .max_count = SOLVER_SEG_MAX_BONES,
         .help = "a bone and its seed in world mm, or NAME=vox:I,J,K in voxels;\n"
                 "repeat per bone: labels 1..N in this order; a name\n"
                 "repeated adds another seed to that bone"},
        {"--seeds", "FILE", CLI_STRING, &c->seeds,
         .help = "seeds from JSON {\"units\":\"mm\",\"seeds\":[{\"name\":..,\"p\":[x,y,z]}]}\n"
                 "(\"voxel\":[i,j,k] instead of \"p\"); after the --bone seeds; a name\n"
                 "repeated adds another seed to that bone"},
        {"--method", "NAME=M", CLI_LIST, c->method, .count = &c->nmethod,
         .max_count = SOLVER_SEG_MAX_BONES,
         .help = "auto (default), shell (cortical ring) or threshold (complex bone)"},
        {"--skin", NULL, CLI_FLAG, &c->skin, .help = "also label the body outline (label N+1)"},
        {"--slice-axis", "i|j|k", CLI_CHOICE, &c->axis, .choices = axis_names,
         .help = "the voxel axis slices are taken across (default k)"},
        {"-o", "FILE", CLI_STRING, &c->out,
         .help = "label volume, uint8 .nii or .nii.gz; FILE.json is the sidecar"},
        {"--png", "DIR", CLI_STRING, &c->png, .help = "overlay pictures of sampled slices"},
        {"--png-every", "N", CLI_LONG, &c->png_every, .min = 1, .max = 100000,
         .bad = "expected a slice count >= 1, got '%s'",
         .help = "picture every N-th slice with bone, plus the seed slices (default 10)"},
        {"--quiet", NULL, CLI_FLAG, &c->quiet, .help = "no progress or summary on stderr"},
    };
    const cli_cmd cmd = {
        .prog = PROG,
        .header = "usage: bonecap mri segment VOL --bone NAME=X,Y,Z ... -o labels.nii.gz\n"
                  "                           [--skin] [--png DIR] [options]\n"
                  "\n"
                  "Segments each bone slice by slice from its seed (docs/mri.md).\n",
        CLI_OPTS(opts),
        .pos = {&c->vol},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!c->vol || !c->out || (!c->nbone && !c->seeds)) {
        fprintf(stderr, PROG ": %s\n",
                !c->vol   ? "no VOL given"
                : !c->out ? "-o FILE is required"
                          : "no --bone or --seeds");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

static int method_from(const char *s, solver_seg_method *m)
{
    for (int i = 0; method_names[i]; i++)
        if (!strcmp(s, method_names[i])) {
            *m = (solver_seg_method)i;
            return 0;
        }
    return -1;
}

static int set_name(seed_arg *a, const char *name, size_t len, const char *what)
{
    if (len == 0 || len >= SOLVER_NAME_MAX) {
        fprintf(stderr, PROG ": %s: a bone name of 1 to %d characters is needed\n", what,
                SOLVER_NAME_MAX - 1);
        return -1;
    }
    memcpy(a->name, name, len);
    a->name[len] = 0;
    return 0;
}

/* "NAME=X,Y,Z" or "NAME=vox:I,J,K". */
static int parse_bone(const char *s, seed_arg *a)
{
    memset(a, 0, sizeof *a);
    const char *eq = strchr(s, '=');
    if (!eq) {
        fprintf(stderr, PROG ": --bone: expected NAME=X,Y,Z, got '%s'\n", s);
        return -1;
    }
    if (set_name(a, s, (size_t)(eq - s), "--bone") != 0)
        return -1;
    const char *v = eq + 1;
    if (!strncmp(v, "vox:", 4)) {
        a->voxel = 1;
        v += 4;
    }
    char buf[256];
    snprintf(buf, sizeof buf, "%s", v);
    char *save = NULL, *tok = strtok_r(buf, ",", &save);
    int n = 0;
    while (tok && n < 3) {
        if (cli_parse_double(tok, &a->p[n]) != 0)
            break;
        n++;
        tok = strtok_r(NULL, ",", &save);
    }
    if (n != 3 || tok) {
        fprintf(stderr, PROG ": --bone %s: expected three numbers X,Y,Z (or vox:I,J,K)\n", s);
        return -1;
    }
    return 0;
}

static int json_vec3(json_t *a, double p[3])
{
    if (!json_is_array(a) || json_array_size(a) != 3)
        return -1;
    for (size_t i = 0; i < 3; i++) {
        json_t *x = json_array_get(a, i);
        if (!json_is_number(x) || !isfinite(json_number_value(x)))
            return -1;
        p[i] = json_number_value(x);
    }
    return 0;
}

/* Appends the seeds of a --seeds file to a[*n]. */
static int load_seeds(const char *path, seed_arg *a, size_t *n)
{
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    if (!root) {
        fprintf(stderr, PROG ": %s:%d:%d: %s\n", path, je.line, je.column, je.text);
        return -1;
    }
    int rc = -1;
    json_t *units = json_object_get(root, "units");
    int unit_voxel = 0;
    if (units) {
        const char *u = json_string_value(units);
        if (!u || (strcmp(u, "mm") && strcmp(u, "voxel"))) {
            fprintf(stderr, PROG ": %s: $.units: expected \"mm\" or \"voxel\"\n", path);
            goto fail;
        }
        unit_voxel = !strcmp(u, "voxel");
    }
    json_t *seeds = json_object_get(root, "seeds");
    if (!json_is_array(seeds) || json_array_size(seeds) == 0) {
        fprintf(stderr, PROG ": %s: $.seeds: expected a non-empty array\n", path);
        goto fail;
    }
    for (size_t i = 0; i < json_array_size(seeds); i++) {
        json_t *e = json_array_get(seeds, i);
        if (*n >= SOLVER_SEG_MAX_BONES) {
            fprintf(stderr, PROG ": %s: $.seeds[%zu]: more than %d bones\n", path, i,
                    SOLVER_SEG_MAX_BONES);
            goto fail;
        }
        seed_arg *s = &a[*n];
        memset(s, 0, sizeof *s);
        const char *name = json_string_value(json_object_get(e, "name"));
        char where[64];
        snprintf(where, sizeof where, "%s: $.seeds[%zu].name", path, i);
        if (!name || set_name(s, name, strlen(name), where) != 0) {
            if (!name)
                fprintf(stderr, PROG ": %s: expected a string\n", where);
            goto fail;
        }
        json_t *vox = json_object_get(e, "voxel"), *p = json_object_get(e, "p");
        if (vox ? json_vec3(vox, s->p) : p ? json_vec3(p, s->p) : -1) {
            fprintf(stderr, PROG ": %s: $.seeds[%zu]: expected \"p\" or \"voxel\": [x, y, z]\n",
                    path, i);
            goto fail;
        }
        s->voxel = vox ? 1 : unit_voxel;
        json_t *m = json_object_get(e, "method");
        if (m && (!json_is_string(m) || method_from(json_string_value(m), &s->method) != 0)) {
            fprintf(stderr, PROG ": %s: $.seeds[%zu].method: expected auto, shell or threshold\n",
                    path, i);
            goto fail;
        }
        (*n)++;
    }
    rc = 0;
fail:
    json_decref(root);
    return rc;
}

/* Applies --method NAME=M to the seeds. */
static int apply_methods(const seg_cfg *c, seed_arg *a, size_t n)
{
    for (size_t i = 0; i < c->nmethod; i++) {
        const char *s = c->method[i], *eq = strchr(s, '=');
        solver_seg_method m;
        if (!eq || method_from(eq + 1, &m) != 0) {
            fprintf(stderr, PROG ": --method: expected NAME=auto|shell|threshold, got '%s'\n", s);
            return -1;
        }
        size_t len = (size_t)(eq - s), hit = 0;
        for (size_t b = 0; b < n; b++)
            if (strlen(a[b].name) == len && !strncmp(a[b].name, s, len)) {
                a[b].method = m;
                hit++;
            }
        if (!hit) {
            fprintf(stderr, PROG ": --method %s: no bone named %.*s\n", s, (int)len, s);
            return -1;
        }
    }
    return 0;
}

/* ---- progress ---- */

/* arg is an int: 1 while a progress line is open on stderr. */
static void progress_cb(double done, void *arg)
{
    int *open = arg;
    fprintf(stderr, "\r" PROG ": %3.0f%%", 100 * done);
    *open = done < 1;
    if (done >= 1)
        fprintf(stderr, "\n");
    fflush(stderr);
}

/* ---- sidecar ---- */

/* labels.nii.gz -> labels.json, labels.nii -> labels.json, else FILE.json. */
static void sidecar_path(const char *out, char *buf, size_t size)
{
    size_t n = strlen(out);
    if (n > 7 && !strcmp(out + n - 7, ".nii.gz"))
        n -= 7;
    else if (n > 4 && !strcmp(out + n - 4, ".nii"))
        n -= 4;
    snprintf(buf, size, "%.*s.json", (int)n, out);
}

/* The seeds of label l (label_of[0..nseed)) as [[i, j, k], ...]. */
static json_t *seed_list(const solver_seg_bone *bones, const size_t *label_of, size_t nseed,
                         size_t l)
{
    json_t *a = json_array();
    for (size_t b = 0; a && b < nseed; b++)
        if (label_of[b] == l &&
            json_array_append_new(
                a, json_pack("[fff]", bones[b].seed[0], bones[b].seed[1], bones[b].seed[2])) != 0) {
            json_decref(a);
            return NULL;
        }
    return a;
}

/* Index of the first seed of label l. */
static size_t first_seed(const size_t *label_of, size_t nseed, size_t l)
{
    size_t b = 0;
    while (b + 1 < nseed && label_of[b] != l)
        b++;
    return b;
}

/* labels.json: each bone once (label 1..nb), with all its seeds; bones has
 * nseed entries, label_of maps them to labels. */
static int write_sidecar(const char *path, const char *vol, const solver_seg_bone *bones,
                         const size_t *label_of, size_t nseed, size_t nb, int skin,
                         const solver_seg_report *rep, const char *axis)
{
    json_t *root = json_object(), *labs = json_array();
    int rc = -1;
    if (!root || !labs)
        goto fail;
    json_object_set_new(root, "source", json_string(vol));
    json_object_set_new(root, "slice_axis", json_string(axis));
    for (size_t b = 0; b <= nb; b++) {
        if (b == nb && !skin)
            break;
        size_t l = b + 1;
        json_t *e = json_object();
        if (!e)
            goto fail;
        json_object_set_new(e, "value", json_integer((json_int_t)l));
        size_t f = first_seed(label_of, nseed, l);
        json_object_set_new(e, "name", json_string(b < nb ? bones[f].name : "skin"));
        if (b < nb) {
            json_object_set_new(e, "method", json_string(solver_seg_method_name(rep->used[l])));
            if (rep->dark[l])
                json_object_set_new(e, "dark", json_true());
        }
        json_object_set_new(e, "voxels", json_integer((json_int_t)rep->voxels[l]));
        json_object_set_new(e, "volume_ml", json_real(rep->volume_mm3[l] / 1000.0));
        if (b < nb) {
            json_t *sl =
                json_pack("[II]", (json_int_t)rep->first_slice[l], (json_int_t)rep->last_slice[l]);
            json_t *sd = json_pack("[fff]", bones[f].seed[0], bones[f].seed[1], bones[f].seed[2]);
            json_t *all = seed_list(bones, label_of, nseed, l);
            if (!sl || !sd || !all) {
                json_decref(sl);
                json_decref(sd);
                json_decref(all);
                json_decref(e);
                goto fail;
            }
            json_object_set_new(e, "slices", sl);
            json_object_set_new(e, "seed_voxel", sd);
            json_object_set_new(e, "seeds_voxel", all);
        }
        json_array_append_new(labs, e);
    }
    json_object_set_new(root, "labels", labs);
    labs = NULL;
    if (json_dump_file(root, path, JSON_INDENT(2) | JSON_REAL_PRECISION(8)) != 0) {
        fprintf(stderr, PROG ": %s: cannot write: %s\n", path, strerror(errno));
        goto fail;
    }
    rc = 0;
fail:
    if (rc != 0 && !root)
        fprintf(stderr, PROG ": out of memory\n");
    json_decref(labs);
    json_decref(root);
    return rc;
}

/* ---- overlay pictures ---- */

static const uint8_t palette[][3] = {
    {255, 60, 60},  {60, 160, 255}, {255, 200, 0},   {200, 80, 255},  {0, 220, 200}, {255, 120, 0},
    {255, 90, 200}, {150, 255, 60}, {120, 120, 255}, {255, 255, 140}, {0, 255, 255}, {200, 160, 90},
};
static const uint8_t skin_rgb[3] = {60, 220, 60};

typedef struct plane_geo {
    size_t W, H, ns, su, sv, ss;
    double du, dv;
} plane_geo;

static plane_geo plane_of(const solver_volume *v, int axis)
{
    size_t n[3] = {v->nx, v->ny, v->nz}, st[3] = {1, v->nx, v->nx * v->ny};
    int a_u = axis == 0 ? 1 : 0, a_v = axis == 2 ? 1 : 2;
    plane_geo g = {n[a_u],  n[a_v],   n[axis],         st[a_u],
                   st[a_v], st[axis], v->spacing[a_u], v->spacing[a_v]};
    if (!(g.du > 0))
        g.du = 1;
    if (!(g.dv > 0))
        g.dv = 1;
    return g;
}

/* The seeds (nseed entries, label_of their labels) and the number of bones
 * nb (labels 1..nb; the skin nb + 1). */
typedef struct seed_set {
    const solver_seg_bone *bones;
    const size_t *label_of;
    size_t nseed, nb;
} seed_set;

/* One overlay: slice s, pixels square (nearest neighbour), contours of every
 * label in its colour, seeds in this slice as crosses in their bone's colour. */
static int write_overlay(const char *dir, const solver_volume *img, const solver_volume *lab,
                         int axis, size_t s, double lo, double hi, const seed_set *ss, int skin)
{
    plane_geo g = plane_of(img, axis);
    double d = fmin(g.du, g.dv);
    size_t ow = (size_t)lround((double)g.W * g.du / d), oh = (size_t)lround((double)g.H * g.dv / d);
    double shrink = fmax(1.0, (double)(ow > oh ? ow : oh) / PNG_MAX_SIDE);
    ow = (size_t)((double)ow / shrink);
    oh = (size_t)((double)oh / shrink);
    if (ow < 1)
        ow = 1;
    if (oh < 1)
        oh = 1;
    /* small slices (a 160-voxel phantom, a coarse scan) are enlarged by a
     * whole factor so the contours can be seen */
    size_t side = ow > oh ? ow : oh, grow = side < PNG_MIN_SIDE ? PNG_MIN_SIDE / side : 1;
    if (grow > 1) {
        ow *= grow;
        oh *= grow;
    }
    const solver_seg_bone *bones = ss->bones;
    size_t nb = ss->nb;
    uint8_t *px = malloc(ow * oh * 3);
    if (!px) {
        fprintf(stderr, PROG ": out of memory for a picture\n");
        return -1;
    }
    double span = hi > lo ? hi - lo : 1;
    for (size_t y = 0; y < oh; y++) {
        size_t v = (size_t)(((double)y + 0.5) * (double)g.H / (double)oh);
        for (size_t x = 0; x < ow; x++) {
            size_t u = (size_t)(((double)x + 0.5) * (double)g.W / (double)ow);
            size_t p = s * g.ss + v * g.sv + u * g.su;
            double t = (img->data[p] - lo) / span;
            uint8_t grey = (uint8_t)(t <= 0 ? 0 : t >= 1 ? 255 : lround(255 * t));
            uint8_t *o = px + (y * ow + x) * 3;
            o[0] = o[1] = o[2] = grey;
            /* a contour pixel: a neighbour in the output grid has another label */
            float l = lab->data[p];
            if (l == 0)
                continue;
            int edge = 0;
            const long dx[4] = {-1, 1, 0, 0}, dy[4] = {0, 0, -1, 1};
            for (int k = 0; k < 4 && !edge; k++) {
                long xx = (long)x + dx[k], yy = (long)y + dy[k];
                if (xx < 0 || yy < 0 || (size_t)xx >= ow || (size_t)yy >= oh) {
                    edge = 1;
                    break;
                }
                size_t uu = (size_t)(((double)xx + 0.5) * (double)g.W / (double)ow);
                size_t vv = (size_t)(((double)yy + 0.5) * (double)g.H / (double)oh);
                edge = lab->data[s * g.ss + vv * g.sv + uu * g.su] != l;
            }
            if (!edge)
                continue;
            size_t li = (size_t)l;
            const uint8_t *col = (skin && li == nb + 1)
                                     ? skin_rgb
                                     : palette[(li - 1) % (sizeof palette / sizeof palette[0])];
            memcpy(o, col, 3);
        }
    }
    int a_u = axis == 0 ? 1 : 0, a_v = axis == 2 ? 1 : 2;
    for (size_t b = 0; b < ss->nseed; b++) {
        if (lround(bones[b].seed[axis]) != (long)s)
            continue;
        double cx = (bones[b].seed[a_u] + 0.5) * (double)ow / (double)g.W;
        double cy = (bones[b].seed[a_v] + 0.5) * (double)oh / (double)g.H;
        const uint8_t *col = palette[(ss->label_of[b] - 1) % (sizeof palette / sizeof palette[0])];
        for (long k = -6; k <= 6; k++) {
            long pts[2][2] = {{lround(cx) + k, lround(cy)}, {lround(cx), lround(cy) + k}};
            for (int q = 0; q < 2; q++) {
                long x = pts[q][0], y = pts[q][1];
                if (x >= 0 && y >= 0 && (size_t)x < ow && (size_t)y < oh) {
                    uint8_t *o = px + ((size_t)y * ow + (size_t)x) * 3;
                    int white = labs(k) <= 1;
                    o[0] = white ? 255 : col[0];
                    o[1] = white ? 255 : col[1];
                    o[2] = white ? 255 : col[2];
                }
            }
        }
    }
    char path[1024], err[1200];
    snprintf(path, sizeof path, "%s/slice_%s%04zu.png", dir, axis_names[axis], s);
    int rc = cli_png_write(path, px, ow, oh, CLI_PNG_RGB, err, sizeof err);
    if (rc != 0)
        fprintf(stderr, PROG ": %s\n", err);
    free(px);
    return rc;
}

/* Pictures every png_every-th slice holding a bone, and every seed slice.
 * Returns the number written, or -1. */
static long write_overlays(const seg_cfg *c, const solver_volume *img, const solver_volume *lab,
                           const seed_set *ss)
{
    if (cli_make_dirs(PROG, c->png) != 0)
        return -1;
    cli_volume_stats st;
    if (cli_volume_stats_compute(img, &st) != 0) {
        fprintf(stderr, PROG ": out of memory for the picture window\n");
        return -1;
    }
    plane_geo g = plane_of(img, c->axis);
    long written = 0;
    for (size_t s = 0; s < g.ns; s++) {
        int seed = 0, bone = 0;
        for (size_t b = 0; b < ss->nseed; b++)
            seed |= lround(ss->bones[b].seed[c->axis]) == (long)s;
        if (!seed && s % (size_t)c->png_every == 0)
            for (size_t v = 0; v < g.H && !bone; v++)
                for (size_t u = 0; u < g.W && !bone; u++) {
                    float l = lab->data[s * g.ss + v * g.sv + u * g.su];
                    bone = l >= 1 && l <= (float)ss->nb;
                }
        if (!seed && !bone)
            continue;
        if (write_overlay(c->png, img, lab, c->axis, s, st.p1, st.p99, ss, c->skin) != 0)
            return -1;
        written++;
    }
    return written;
}

/* ---- main ---- */

int mri_segment_main(int argc, char **argv)
{
    seg_cfg c;
    int pa = parse_args(argc, argv, &c);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;

    int rc = 1;
    solver_volume *img = NULL, *lab = NULL;
    seed_arg args[SOLVER_SEG_MAX_BONES];
    solver_seg_bone bones[SOLVER_SEG_MAX_BONES];
    size_t nb = 0;
    for (size_t i = 0; i < c.nbone; i++)
        if (parse_bone(c.bone[i], &args[nb++]) != 0)
            return 2;
    if (c.seeds && load_seeds(c.seeds, args, &nb) != 0)
        return 1;
    if (apply_methods(&c, args, nb) != 0)
        return 2;

    if (cli_load_volume(c.vol, &img) != 0)
        goto fail;
    for (size_t b = 0; b < nb; b++) {
        memset(&bones[b], 0, sizeof bones[b]);
        memcpy(bones[b].name, args[b].name, sizeof bones[b].name);
        bones[b].method = args[b].method;
        if (args[b].voxel) {
            memcpy(bones[b].seed, args[b].p, sizeof bones[b].seed);
        } else if (solver_volume_to_voxel(img, args[b].p, bones[b].seed) != 0) {
            fprintf(stderr, PROG ": %s: the voxel-to-world transform is singular\n", c.vol);
            goto fail;
        }
    }

    solver_seg_opts o;
    solver_seg_opts_init(&o);
    o.skin = c.skin;
    o.slice_axis = c.axis;
    int line_open = 0;
    if (!c.quiet) {
        o.progress_cb = progress_cb;
        o.arg = &line_open;
    }
    solver_seg_report rep;
    solver_error err;
    memset(&err, 0, sizeof err);
    double t0 = cli_now_s();
    int src = solver_segment(img, bones, nb, &o, &lab, &rep, &err);
    if (src != SOLVER_OK) {
        if (line_open)
            fprintf(stderr, "\n");
        fprintf(stderr, PROG ": %s: %s\n", c.vol, err.msg[0] ? err.msg : solver_strerror(src));
        goto fail;
    }
    double dt = cli_now_s() - t0;

    char msg[512];
    if (cli_make_parent_dirs(PROG, c.out) != 0)
        goto fail;
    if (cli_volume_write(c.out, lab, CLI_NIFTI_UINT8, msg, sizeof msg) != 0) {
        fprintf(stderr, PROG ": %s\n", msg);
        goto fail;
    }
    char side[1024];
    sidecar_path(c.out, side, sizeof side);
    size_t label_of[SOLVER_SEG_MAX_BONES];
    size_t nlab = solver_seg_labels(bones, nb, label_of);
    if (write_sidecar(side, c.vol, bones, label_of, nb, nlab, c.skin, &rep, axis_names[c.axis]) !=
        0)
        goto fail;
    long pics = 0;
    seed_set ss = {bones, label_of, nb, nlab};
    if (c.png && (pics = write_overlays(&c, img, lab, &ss)) < 0)
        goto fail;

    printf("%-6s %-20s %-10s %10s %10s  slices   seeds\n", "label", "name", "method", "voxels",
           "ml");
    for (size_t l = 1; l <= nlab; l++) {
        size_t f = first_seed(label_of, nb, l), n = 0;
        for (size_t b = 0; b < nb; b++)
            n += label_of[b] == l;
        printf("%-6zu %-20s %-10s %10zu %10.2f  %zu..%zu  %zu\n", l, bones[f].name,
               solver_seg_method_name(rep.used[l]), rep.voxels[l], rep.volume_mm3[l] / 1000,
               rep.first_slice[l], rep.last_slice[l], n);
    }
    if (c.skin)
        printf("%-6zu %-20s %-10s %10zu %10.2f\n", nlab + 1, "skin", "outline",
               rep.voxels[nlab + 1], rep.volume_mm3[nlab + 1] / 1000);
    if (!c.quiet) {
        fprintf(stderr, PROG ": %.2f s; wrote %s and %s", dt, c.out, side);
        if (c.png)
            fprintf(stderr, ", %ld pictures in %s", pics, c.png);
        fprintf(stderr, "\n");
    }
    rc = 0;
fail:
    solver_volume_free(lab);
    solver_volume_free(img);
    return rc;
}
