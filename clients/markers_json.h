/* markers_json.h - the markers.json and seeds.json files of the MRI workflow.
 *
 * The one reader and writer of both formats (docs/mri.md):
 *
 *   markers.json  {"units": "mm", "markers": [{"name": "RELB", "p": [x, y, z],
 *                  "diameter_mm": 8, "fit_rms_mm": 0.3}, ...]}
 *   seeds.json    {"units": "mm", "seeds": [{"name": "femur_r", "p": [x, y, z]},
 *                  {"name": "tibia_r", "voxel": [i, j, k], "method": "shell"}, ...]}
 *
 * Positions are world (scanner) coordinates; "units" is "mm" (the default
 * when absent) or "m", and metres are converted to millimetres on reading.
 * Voxel coordinates are indices (fractions allowed) and never converted.
 * "diameter_mm" and "fit_rms_mm" are optional; "method" is optional and one
 * of "auto" (the default), "shell" or "threshold". Names are non-empty and
 * shorter than SOLVER_NAME_MAX; marker names are unique within the file,
 * seed names may repeat: entries with the same name are several seeds of one
 * bone (solver/segment.h), kept in file order. Keys the format
 * does not know are ignored, so producers may add their own (a "bone" from a
 * phantom's truth, a "source"), but every known key must have its type.
 *
 * Parse errors carry the 1-based line and column of the offending value and
 * its JSON path ("$.markers[2].p[1]") in a solver_error, like the subject
 * loader. The parse functions do no I/O; the _read and _write functions are
 * the CLI's: they print "bonecap: PATH:LINE:COL: $.path: message" once.
 * Single-threaded use; no globals.
 */
#ifndef BONECAP_CLIENTS_MARKERS_JSON_H
#define BONECAP_CLIENTS_MARKERS_JSON_H

#include <stdbool.h>
#include <stddef.h>

#include "solver/subject.h"

typedef struct cli_marker {
    char name[SOLVER_NAME_MAX];
    double p[3];        /* world mm */
    double diameter_mm; /* NAN when absent */
    double fit_rms_mm;  /* NAN when absent */
} cli_marker;

typedef struct cli_seed {
    char name[SOLVER_NAME_MAX];
    bool has_voxel;  /* the seed was given as "voxel" (else "p") */
    double p[3];     /* world mm, valid when !has_voxel */
    double voxel[3]; /* voxel coordinates (i, j, k), valid when has_voxel */
    char method[16]; /* "auto", "shell" or "threshold" */
} cli_seed;

/* Parse buf[0..len) (need not be NUL-terminated). source names the input
 * in err. On success returns 0, *out is a new array of *n entries (free with
 * free(); NULL when *n is 0). On failure returns SOLVER_EPARSE (not JSON),
 * SOLVER_ESCHEMA (JSON, not this format) or SOLVER_ENOMEM, fills err
 * (optional) and leaves *out and *n untouched. */
int cli_markers_parse(const char *buf, size_t len, const char *source, cli_marker **out, size_t *n,
                      solver_error *err);
int cli_seeds_parse(const char *buf, size_t len, const char *source, cli_seed **out, size_t *n,
                    solver_error *err);

/* Read and parse a file; on failure print the error and return -1. */
int cli_markers_read(const char *path, cli_marker **out, size_t *n);
int cli_seeds_read(const char *path, cli_seed **out, size_t *n);

/* Serialise to indented JSON in mm, newline-terminated; NAN optional
 * fields are left out. Returns a malloc'd string (free()) or NULL when out of
 * memory or a name is empty. */
char *cli_markers_dump(const cli_marker *m, size_t n);
char *cli_seeds_dump(const cli_seed *s, size_t n);

/* Write the file atomically (temp + rename); print and return -1 on failure. */
int cli_markers_write(const char *path, const cli_marker *m, size_t n);
int cli_seeds_write(const char *path, const cli_seed *s, size_t n);

/* Write a text buffer to path atomically (path.tmp, then rename). Prints
 * "bonecap: PATH: reason" and returns -1 on failure. */
int cli_write_text_atomic(const char *path, const char *txt);

#endif
