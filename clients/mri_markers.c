/* mri_markers.c - `bonecap mri markers`: oil-capsule markers found in a
 * volume (solver/capsule.h; docs/mri.md).
 *
 * Detected capsules are named M1..Mn in z-then-x order, or, with --names (a
 * markers.json of approximate named positions), after the given markers:
 * the closest pairs first, one-to-one; given markers left without a capsule
 * are reported on stderr, capsules left without a name keep Mi. */
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/markers_json.h"
#include "clients/mri_cmds.h"
#include "clients/nifti_io.h"
#include "solver/capsule.h"

#define MAX_CAPSULES 256

typedef struct markers_opts {
    const char *vol, *names, *out;
    bool quiet;
    solver_capsule_opts det;
} markers_opts;

static int parse_args(int argc, char **argv, markers_opts *o)
{
    memset(o, 0, sizeof *o);
    solver_capsule_opts_init(&o->det);
    const char *nan_msg = "expected a number, got '%s'";
    const cli_opt opts[] = {
        {"--diameter", "MM", CLI_DOUBLE, &o->det.diameter_mm, .lo = 1, .hi = 100, .bad = nan_msg,
         .bad_range = "must be in [1, 100] mm, got %s",
         .help = "expected capsule diameter (default 8)"},
        {"--tolerance", "X", CLI_DOUBLE, &o->det.tolerance, .lo = 0, .hi = 0.9, .bad = nan_msg,
         .bad_range = "must be in [0, 0.9], got %s",
         .help = "accepted relative size error (default 0.35)"},
        {"--max-skin", "MM", CLI_DOUBLE, &o->det.max_skin_mm, .lo = 0, .hi = 100, .bad = nan_msg,
         .bad_range = "must be in [0, 100] mm, got %s",
         .help = "largest distance of a centre from the body surface (default 8)"},
        {"--names", "FILE", CLI_STRING, &o->names,
         .help = "markers.json of approximate named positions: name the capsules"},
        {"-o", "FILE", CLI_STRING, &o->out, .help = "output markers.json"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no table on stdout"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap mri markers",
        .header = "usage: bonecap mri markers VOL [--diameter MM] [--names markers.json] -o "
                  "markers.json\n"
                  "Finds the oil capsules on the skin (bright blobs at the body surface) and\n"
                  "fits each centre from its cross-sections across slices.\n",
        CLI_OPTS(opts),
        .pos = {&o->vol},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->vol || !o->out) {
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

static double dist3(const double a[3], const double b[3])
{
    return sqrt((a[0] - b[0]) * (a[0] - b[0]) + (a[1] - b[1]) * (a[1] - b[1]) +
                (a[2] - b[2]) * (a[2] - b[2]));
}

/* Names out[] after the given markers, closest pairs first. name_of[c] gets
 * the given index for capsule c or -1. Returns 0 or -1 (out of memory). */
static int match_names(const solver_capsule *caps, size_t nc, const cli_marker *given, size_t ng,
                       long *name_of)
{
    bool *taken = calloc(ng + 1, 1);
    if (!taken)
        return -1;
    for (size_t c = 0; c < nc; c++)
        name_of[c] = -1;
    for (;;) {
        double best = INFINITY;
        size_t bc = 0, bg = 0;
        for (size_t c = 0; c < nc; c++) {
            if (name_of[c] >= 0)
                continue;
            for (size_t g = 0; g < ng; g++) {
                if (taken[g])
                    continue;
                double d = dist3(caps[c].c, given[g].p);
                if (d < best) {
                    best = d;
                    bc = c;
                    bg = g;
                }
            }
        }
        if (!isfinite(best))
            break;
        name_of[bc] = (long)bg;
        taken[bg] = true;
    }
    free(taken);
    return 0;
}

int mri_markers_main(int argc, char **argv)
{
    markers_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;
    int rc = 1;
    solver_volume *v = NULL;
    cli_marker *given = NULL, *out = NULL;
    size_t ng = 0;
    solver_capsule *caps = calloc(MAX_CAPSULES, sizeof *caps);
    long *name_of = calloc(MAX_CAPSULES, sizeof *name_of);
    if (!caps || !name_of) {
        fprintf(stderr, "bonecap mri markers: out of memory\n");
        goto fail;
    }
    if (o.names && cli_markers_read(o.names, &given, &ng) != 0)
        goto fail;
    if (cli_load_volume(o.vol, &v) != 0)
        goto fail;
    solver_error err;
    int n = solver_capsules_detect(v, &o.det, caps, MAX_CAPSULES, &err);
    if (n < 0) {
        fprintf(stderr, "bonecap mri markers: %s: %s\n", o.vol, err.msg);
        goto fail;
    }
    size_t nc = (size_t)n < MAX_CAPSULES ? (size_t)n : MAX_CAPSULES;
    if ((size_t)n > nc)
        fprintf(stderr, "bonecap mri markers: %s: %d capsules, keeping the first %zu\n", o.vol, n,
                nc);
    if (match_names(caps, nc, given, ng, name_of) != 0 || !(out = calloc(nc + 1, sizeof *out))) {
        fprintf(stderr, "bonecap mri markers: out of memory\n");
        goto fail;
    }
    for (size_t c = 0; c < nc; c++) {
        if (name_of[c] >= 0)
            snprintf(out[c].name, sizeof out[c].name, "%s", given[name_of[c]].name);
        else
            snprintf(out[c].name, sizeof out[c].name, "M%zu", c + 1);
        memcpy(out[c].p, caps[c].c, sizeof out[c].p);
        out[c].diameter_mm = caps[c].diameter_mm;
        out[c].fit_rms_mm = caps[c].fit_rms_mm;
    }
    for (size_t g = 0; g < ng; g++) {
        bool found = false;
        for (size_t c = 0; c < nc; c++)
            found = found || name_of[c] == (long)g;
        if (!found)
            fprintf(stderr, "bonecap mri markers: warning: %s: no capsule found for %s\n", o.vol,
                    given[g].name);
    }
    if (cli_markers_write(o.out, out, nc) != 0)
        goto fail;
    if (!o.quiet) {
        printf("%-10s %9s %9s %9s %8s %7s %7s %9s\n", "name", "x_mm", "y_mm", "z_mm", "diam_mm",
               "rms_mm", "voxels", "moved_mm");
        for (size_t c = 0; c < nc; c++) {
            char moved[16] = "-";
            if (name_of[c] >= 0)
                snprintf(moved, sizeof moved, "%.2f", dist3(caps[c].c, given[name_of[c]].p));
            printf("%-10s %9.2f %9.2f %9.2f %8.2f %7.3f %7zu %9s\n", out[c].name, caps[c].c[0],
                   caps[c].c[1], caps[c].c[2], caps[c].diameter_mm, caps[c].fit_rms_mm,
                   caps[c].voxels, moved);
        }
        printf("%zu capsules -> %s\n", nc, o.out);
    }
    rc = 0;
fail:
    free(out);
    free(given);
    free(name_of);
    free(caps);
    solver_volume_free(v);
    return rc;
}
