/* mri_info.c - `bonecap mri info VOL`: what a volume holds (NIfTI-1/2 file or DICOM folder).
 *
 * Prints the file, format, dimensions (and volumes of a 4-D file), voxel size,
 * orientation codes, the vox2world affine and where it came from, the stored
 * datatype and scaling, the intensity range (min, max, mean, 1st/99th
 * percentile) of the first volume and its world bounding box, as text or with
 * --json as one JSON object. */
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"

typedef struct info_cfg {
    const char *path;
    bool json;
} info_cfg;

/* What the command prints, gathered once. */
typedef struct info_report {
    const solver_volume *v;
    cli_volume_info fi;
    cli_volume_stats st;
    char axcodes[4];
    double bbox_lo[3], bbox_hi[3];
    int64_t volumes; /* dim[4] * ... * dim[7] */
} info_report;

static int parse_args(int argc, char **argv, info_cfg *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    const cli_opt opts[] = {
        {"--json", NULL, CLI_FLAG, &cfg->json, .help = "one JSON object instead of text"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap mri info",
        .header = "usage: bonecap mri info VOL [--json]\n"
                  "\n"
                  "VOL is a NIfTI-1/2 file (.nii, .nii.gz) or a folder of one DICOM series (read\n"
                  "through dcm2niix). Prints format, dimensions, voxel size (mm), orientation\n"
                  "(axis codes such as RAS, LPS), the voxel-to-world affine (mm) and its source\n"
                  "(sform, qform or pixdim), the datatype, the intensity range of the first\n"
                  "volume (min, max, mean, 1st and 99th percentile of the finite voxels) and\n"
                  "the world bounding box of the voxel centres.\n",
        CLI_OPTS(opts),
        .pos = {&cfg->path},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc == 0 && !cfg->path) {
        fprintf(stderr, "bonecap mri info: no VOL given\n");
        rc = CLI_EUSAGE;
    }
    if (rc < 0)
        cli_usage(&cmd, stderr);
    return rc;
}

/* The box of the eight corner voxel centres in world mm. */
static void world_bbox(const solver_volume *v, double lo[3], double hi[3])
{
    for (int c = 0; c < 8; c++) {
        double ijk[3] = {(c & 1) ? (double)v->nx - 1 : 0, (c & 2) ? (double)v->ny - 1 : 0,
                         (c & 4) ? (double)v->nz - 1 : 0};
        double w[3];
        solver_volume_to_world(v, ijk, w);
        for (int r = 0; r < 3; r++) {
            if (c == 0 || w[r] < lo[r])
                lo[r] = w[r];
            if (c == 0 || w[r] > hi[r])
                hi[r] = w[r];
        }
    }
}

static void print_text(const char *path, const info_report *r)
{
    const solver_volume *v = r->v;
    const cli_volume_info *fi = &r->fi;
    printf("%-14s %s\n", "file:", path);
    printf("%-14s %s%s%s\n", "format:", fi->format,
           fi->gz ? ", gzip" : (strcmp(fi->format, "DICOM (dcm2niix)") ? ", uncompressed" : ""),
           fi->swapped ? ", big-endian" : "");
    printf("%-14s %zu x %zu x %zu", "dims:", v->nx, v->ny, v->nz);
    if (r->volumes > 1)
        printf(" x %lld volumes (the first is read)", (long long)r->volumes);
    printf("\n");
    printf("%-14s %.6g x %.6g x %.6g mm\n", "voxel size:", v->spacing[0], v->spacing[1],
           v->spacing[2]);
    printf("%-14s %s\n", "orientation:", r->axcodes);
    printf("%-14s %s (sform_code %d, qform_code %d)\n", "xform:", v->xform, fi->sform_code,
           fi->qform_code);
    for (int row = 0; row < 4; row++) {
        printf("%-14s", row == 0 ? "affine:" : "");
        for (int c = 0; c < 4; c++)
            printf(" %12.6f", row < 3 ? v->vox2world[row * 4 + c] : (c == 3 ? 1.0 : 0.0));
        printf("\n");
    }
    if (fi->unit_to_mm != 1)
        printf("%-14s %s (converted to mm, x%g)\n", "units:", fi->units, fi->unit_to_mm);
    else
        printf("%-14s %s\n", "units:", strcmp(fi->units, "mm") ? "unknown (mm assumed)" : "mm");
    printf("%-14s %s", "datatype:", fi->datatype_name);
    if (fi->scl_slope != 1 || fi->scl_inter != 0)
        printf(" (scaled: x%g %+g)", fi->scl_slope, fi->scl_inter);
    printf("\n");
    size_t n = v->nx * v->ny * v->nz;
    printf("%-14s min %g, max %g, mean %.6g, p1 %g, p99 %g\n", "intensity:", r->st.min, r->st.max,
           r->st.mean, r->st.p1, r->st.p99);
    printf("%-14s %zu finite of %zu, %zu nonzero\n", "voxels:", r->st.finite, n, r->st.nonzero);
    printf("%-14s x %.3f .. %.3f, y %.3f .. %.3f, z %.3f .. %.3f mm (voxel centres)\n",
           "world box:", r->bbox_lo[0], r->bbox_hi[0], r->bbox_lo[1], r->bbox_hi[1], r->bbox_lo[2],
           r->bbox_hi[2]);
}

static json_t *real_array(const double *a, size_t n)
{
    json_t *arr = json_array();
    for (size_t i = 0; arr && i < n; i++)
        if (json_array_append_new(arr, json_real(a[i]))) {
            json_decref(arr);
            return NULL;
        }
    return arr;
}

static json_t *build_json(const char *path, const info_report *r)
{
    const solver_volume *v = r->v;
    const cli_volume_info *fi = &r->fi;
    json_t *affine = json_array();
    for (int row = 0; affine && row < 4; row++) {
        double last[4] = {0, 0, 0, 1};
        if (json_array_append_new(affine, real_array(row < 3 ? v->vox2world + row * 4 : last, 4)))
            goto fail;
    }
    double spacing[3] = {v->spacing[0], v->spacing[1], v->spacing[2]};
    json_t *root = json_pack(
        "{s:s, s:s, s:b, s:b, s:[I,I,I], s:I, s:[I,I,I,I,I,I,I,I], s:o, s:s, s:o, s:s, s:i, "
        "s:i, s:s, s:f, s:s, s:f, s:f}",
        "file", path, "format", fi->format, "gz", fi->gz, "big_endian", fi->swapped, "dims",
        (json_int_t)v->nx, (json_int_t)v->ny, (json_int_t)v->nz, "volumes", (json_int_t)r->volumes,
        "nifti_dim", (json_int_t)fi->dim[0], (json_int_t)fi->dim[1], (json_int_t)fi->dim[2],
        (json_int_t)fi->dim[3], (json_int_t)fi->dim[4], (json_int_t)fi->dim[5],
        (json_int_t)fi->dim[6], (json_int_t)fi->dim[7], "voxel_mm", real_array(spacing, 3),
        "orientation", r->axcodes, "affine", affine, "xform", v->xform, "sform_code",
        fi->sform_code, "qform_code", fi->qform_code, "units", fi->units, "unit_to_mm",
        fi->unit_to_mm, "datatype", fi->datatype_name, "scl_slope", fi->scl_slope, "scl_inter",
        fi->scl_inter);
    affine = NULL; /* json_pack took it, even on failure */
    if (!root)
        return NULL;
    json_t *in = json_pack("{s:f, s:f, s:f, s:f, s:f, s:I, s:I, s:I}", "min", r->st.min, "max",
                           r->st.max, "mean", r->st.mean, "p1", r->st.p1, "p99", r->st.p99,
                           "finite", (json_int_t)r->st.finite, "nonzero", (json_int_t)r->st.nonzero,
                           "voxels", (json_int_t)(v->nx * v->ny * v->nz));
    json_t *box =
        json_pack("{s:o, s:o}", "min", real_array(r->bbox_lo, 3), "max", real_array(r->bbox_hi, 3));
    if (!in || !box || json_object_set_new(root, "intensity", in) ||
        json_object_set_new(root, "world_bbox_mm", box)) {
        json_decref(root);
        return NULL;
    }
    return root;
fail:
    json_decref(affine);
    return NULL;
}

static int print_json(const char *path, const info_report *r)
{
    json_t *root = build_json(path, r);
    char *txt =
        root ? json_dumps(root, JSON_INDENT(2) | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10))
             : NULL;
    json_decref(root);
    if (!txt) {
        fprintf(stderr, "bonecap: out of memory\n");
        return 1;
    }
    printf("%s\n", txt);
    free(txt);
    return 0;
}

int mri_info_main(int argc, char **argv)
{
    info_cfg cfg;
    int rc = parse_args(argc, argv, &cfg);
    if (rc == CLI_HELP)
        return 0;
    if (rc < 0)
        return 2;
    info_report r;
    memset(&r, 0, sizeof r);
    solver_volume *v = NULL;
    char err[1024];
    if (cli_volume_read_info(cfg.path, &v, &r.fi, err, sizeof err)) {
        fprintf(stderr, "bonecap: %s\n", err);
        return 1;
    }
    r.v = v;
    if (cli_volume_stats_compute(v, &r.st)) {
        fprintf(stderr, "bonecap: %s: out of memory for the intensity statistics\n", cfg.path);
        solver_volume_free(v);
        return 1;
    }
    cli_volume_axcodes(v, r.axcodes);
    world_bbox(v, r.bbox_lo, r.bbox_hi);
    r.volumes = 1;
    for (int i = 4; i <= 7; i++)
        r.volumes *= r.fi.dim[i] > 0 ? r.fi.dim[i] : 1;
    rc = 0;
    if (cfg.json)
        rc = print_json(cfg.path, &r);
    else
        print_text(cfg.path, &r);
    solver_volume_free(v);
    if (rc == 0 && (fflush(stdout) != 0 || ferror(stdout))) {
        fprintf(stderr, "bonecap: write error on standard output\n");
        rc = 1;
    }
    return rc;
}
