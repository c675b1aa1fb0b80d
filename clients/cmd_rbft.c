/* cmd_rbft.c - `bonecap rbft`: fit a generic bone mesh to a subject's bone
 * surface by a 3-D radial basis function transform (solver/rbft.h), write
 * the warped generic bone and report the fit (docs/mri.md). */
#include <jansson.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/mesh_io.h"
#include "solver/rbft.h"
#include "solver/vecmath.h"

#define PROG "bonecap rbft"
#define AUTO_M_DIAG 5.0 /* auto units: a bounding-box diagonal under this is metres */

static const char *const units_names[] = {"auto", "mm", "m", NULL};
enum { UNITS_AUTO, UNITS_MM, UNITS_M };

typedef struct rbft_args {
    const char *generic, *target, *landmarks, *out;
    double sigma, lambda;
    long points, iterations;
    int gunits, tunits;
    bool json, no_scale;
} rbft_args;

static int parse_args(int argc, char **argv, rbft_args *a)
{
    memset(a, 0, sizeof *a);
    a->lambda = -1;
    a->points = 500;
    a->iterations = 10;
    const cli_opt opts[] = {
        {"--generic", "FILE", CLI_STRING, &a->generic,
         .help = "generic bone mesh (.vtp .obj .stl .ply)"},
        {"--target", "FILE", CLI_STRING, &a->target, .help = "the subject's bone surface"},
        {"--landmarks", "FILE", CLI_STRING, &a->landmarks,
         .help = "feature-point pairs (JSON); without: automatic pairing"},
        {"--sigma", "MM", CLI_DOUBLE, &a->sigma, .help = "Gaussian width (default automatic)",
         .bad = "expected a width in mm, got '%s'", .lo = 0, .hi = 1e6, .lo_open = true},
        {"--lambda", "L", CLI_DOUBLE, &a->lambda,
         .help = "regularisation, 0 = exact (default 0 with landmarks,\n0.001 automatic)",
         .bad = "expected a number >= 0, got '%s'", .lo = 0, .hi = 1e6},
        {"--points", "N", CLI_LONG, &a->points,
         .help = "feature points of the automatic pairing (default 500)",
         .bad = "expected a count from 4 to 5000, got '%s'", .min = 4, .max = 5000},
        {"--iterations", "N", CLI_LONG, &a->iterations, .help = "pairing/fit rounds (default 10)",
         .bad = "expected a count from 1 to 100, got '%s'", .min = 1, .max = 100},
        {"--generic-units", "m|mm|auto", CLI_CHOICE, &a->gunits, .choices = units_names,
         .help = "units of the generic mesh (default auto: a bounding-box\ndiagonal under 5 "
                 "is metres)"},
        {"--target-units", "m|mm|auto", CLI_CHOICE, &a->tunits, .choices = units_names,
         .help = "units of the target mesh (default auto)"},
        {"--no-scale", NULL, CLI_FLAG, &a->no_scale, .help = "rigid initial alignment (no scale)"},
        {"-o", "OUT", CLI_STRING, &a->out,
         .help = "warped generic bone (.stl .obj .ply), in the target's units"},
        {"--json", NULL, CLI_FLAG, &a->json, .help = "the report as JSON on stdout"},
    };
    const cli_cmd cmd = {
        .prog = PROG,
        .header = "usage: bonecap rbft --generic FILE --target FILE [--landmarks FILE] "
                  "[options] -o OUT\n",
        .col = 24,
        CLI_OPTS(opts),
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!a->generic || !a->target || !a->out) {
        fprintf(stderr, PROG ": --generic, --target and -o are required\n");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

/* Millimetres per unit of a mesh, deciding "auto" from its size. */
static double mesh_mm(const solver_mesh *m, int units)
{
    if (units == UNITS_MM)
        return 1;
    if (units == UNITS_M)
        return 1000;
    double lo[3], hi[3];
    solver_mesh_bounds(m, lo, hi);
    return vm_dist(lo, hi) < AUTO_M_DIAG ? 1000 : 1;
}

static int read_point(json_t *a, double s, double out[3])
{
    if (!json_is_array(a) || json_array_size(a) != 3)
        return -1;
    for (size_t k = 0; k < 3; k++) {
        json_t *v = json_array_get(a, k);
        if (!json_is_number(v) || !isfinite(json_number_value(v)))
            return -1;
        out[k] = json_number_value(v) * s;
    }
    return 0;
}

/* Reads the landmarks file into mm: *lg, *lt (n x 3, malloc'd), *n. */
static int load_landmarks(const char *path, double **lg, double **lt, size_t *n)
{
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    double *g = NULL, *t = NULL;
    if (!root) {
        fprintf(stderr, PROG ": %s:%d:%d: %s\n", path, je.line, je.column, je.text);
        return -1;
    }
    double s = 1;
    json_t *u = json_object_get(root, "units"), *pairs = json_object_get(root, "pairs");
    if (u && (!json_is_string(u) ||
              (strcmp(json_string_value(u), "mm") && strcmp(json_string_value(u), "m")))) {
        fprintf(stderr, PROG ": %s: $.units: expected \"mm\" or \"m\"\n", path);
        goto fail;
    }
    if (u && !strcmp(json_string_value(u), "m"))
        s = 1000;
    if (!json_is_array(pairs) || json_array_size(pairs) == 0) {
        fprintf(stderr, PROG ": %s: $.pairs: expected a non-empty array\n", path);
        goto fail;
    }
    size_t np = json_array_size(pairs);
    g = malloc(3 * np * sizeof *g);
    t = malloc(3 * np * sizeof *t);
    if (!g || !t) {
        fprintf(stderr, PROG ": out of memory\n");
        goto fail;
    }
    for (size_t i = 0; i < np; i++) {
        json_t *p = json_array_get(pairs, i);
        if (read_point(json_object_get(p, "generic"), s, g + 3 * i) != 0) {
            fprintf(stderr, PROG ": %s: $.pairs[%zu].generic: expected [x, y, z]\n", path, i);
            goto fail;
        }
        if (read_point(json_object_get(p, "target"), s, t + 3 * i) != 0) {
            fprintf(stderr, PROG ": %s: $.pairs[%zu].target: expected [x, y, z]\n", path, i);
            goto fail;
        }
    }
    json_decref(root);
    *lg = g;
    *lt = t;
    *n = np;
    return 0;
fail:
    free(g);
    free(t);
    json_decref(root);
    return -1;
}

static void axis_angle(const double R[9], double axis[3], double *deg)
{
    double q[4];
    vm_mat_to_quat(q, R);
    vm_quat_canon(q);
    double sn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    *deg = 2 * atan2(sn, q[3]) * 180 / M_PI;
    if (sn > 0)
        vm_set(axis, q[0] / sn, q[1] / sn, q[2] / sn);
    else
        vm_set(axis, 1, 0, 0);
}

static json_t *stats_json(const solver_dist_stats *s)
{
    return json_pack("{s:f,s:f,s:f,s:f,s:I}", "mean_mm", s->mean, "rms_mm", s->rms, "p95_mm",
                     s->p95, "max_mm", s->max, "n", (json_int_t)s->n);
}

static void print_json(const rbft_args *a, const solver_rbft_report *r, size_t nlm, double seconds)
{
    json_t *R = json_array();
    for (int k = 0; k < 9; k++)
        json_array_append_new(R, json_real(r->R[k]));
    json_t *o =
        json_pack("{s:s,s:s,s:s,s:s,s:{s:o,s:f,s:[f,f,f]},s:f,s:f,s:I,s:i,s:{s:f,s:f},s:o,s:o,s:f}",
                  "generic", a->generic, "target", a->target, "output", a->out, "pairing",
                  nlm ? "landmarks" : "automatic", "alignment", "R", R, "scale", r->scale, "t_mm",
                  r->t[0], r->t[1], r->t[2], "sigma_mm", r->sigma, "lambda", r->lambda, "features",
                  (json_int_t)r->nfeatures, "iterations", r->iterations, "feature_residual",
                  "rms_mm", r->feature_rms, "max_mm", r->feature_max, "before",
                  stats_json(&r->before), "after", stats_json(&r->after), "seconds", seconds);
    if (o) {
        json_dumpf(o, stdout, JSON_INDENT(2) | JSON_REAL_PRECISION(9));
        fputc('\n', stdout);
    }
    json_decref(o);
}

static void print_text(const solver_rbft_report *r, size_t nlm, double gmm, double tmm,
                       double seconds)
{
    double axis[3], deg;
    axis_angle(r->R, axis, &deg);
    printf("units          generic %s, target %s\n", gmm == 1000 ? "m" : "mm",
           tmm == 1000 ? "m" : "mm");
    printf("pairing        %s, %zu feature points, %d rounds, sigma %.2f mm, lambda %g\n",
           nlm ? "landmarks" : "automatic", r->nfeatures, r->iterations, r->sigma, r->lambda);
    printf("alignment      scale %.4f, rotation %.2f deg about (%.3f %.3f %.3f), "
           "t (%.2f %.2f %.2f) mm\n",
           r->scale, deg, axis[0], axis[1], axis[2], r->t[0], r->t[1], r->t[2]);
    printf("features       residual rms %.4f mm, max %.4f mm\n", r->feature_rms, r->feature_max);
    printf("distance       %8s %8s %8s   (generic vertices to the target surface, mm)\n", "mean",
           "p95", "max");
    printf("  similarity   %8.3f %8.3f %8.3f\n", r->before.mean, r->before.p95, r->before.max);
    printf("  rbft         %8.3f %8.3f %8.3f\n", r->after.mean, r->after.p95, r->after.max);
    printf("time           %.1f ms\n", seconds * 1000);
}

int cmd_rbft(int argc, char **argv)
{
    rbft_args a;
    int pa = parse_args(argc, argv, &a);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    int rc = 1;
    solver_mesh *g = NULL, *t = NULL, *warped = NULL;
    double *lg = NULL, *lt = NULL;
    size_t nlm = 0;
    if (cli_load_mesh(a.generic, &g) != 0 || cli_load_mesh(a.target, &t) != 0)
        goto fail;
    if (a.landmarks && load_landmarks(a.landmarks, &lg, &lt, &nlm) != 0)
        goto fail;
    double gmm = mesh_mm(g, a.gunits), tmm = mesh_mm(t, a.tunits);
    solver_mesh_transform(g, NULL, gmm, NULL);
    solver_mesh_transform(t, NULL, tmm, NULL);

    solver_rbft_opts o;
    solver_rbft_opts_init(&o);
    o.sigma = a.sigma;
    o.lambda = a.lambda;
    o.npoints = (size_t)a.points;
    o.iterations = (int)a.iterations;
    o.with_scale = !a.no_scale;
    solver_rbft_report r;
    solver_error err;
    double t0 = cli_now_s();
    int src = solver_rbft(g, t, lg, lt, nlm, &o, NULL, &warped, &r, &err);
    double seconds = cli_now_s() - t0;
    if (src != SOLVER_OK) {
        fprintf(stderr, PROG ": %s -> %s: %s\n", a.generic, a.target, err.msg);
        goto fail;
    }
    solver_mesh_transform(warped, NULL, 1.0 / tmm, NULL);
    proto_error perr;
    if (cli_mesh_write(a.out, warped, &perr) != 0) {
        fprintf(stderr, PROG ": %s: %s\n", a.out, perr.msg);
        goto fail;
    }
    if (a.json)
        print_json(&a, &r, nlm, seconds);
    else
        print_text(&r, nlm, gmm, tmm, seconds);
    rc = 0;
fail:
    free(lg);
    free(lt);
    solver_mesh_free(warped);
    solver_mesh_free(g);
    solver_mesh_free(t);
    return rc;
}
