/* cmd.h - subcommands of the bonecap CLI and the helpers they share.
 * Each cmd_* takes the arguments after its own name (argv[0] is the
 * subcommand name) and returns a process exit status. Errors are printed
 * once, to stderr, naming the file and the place. */
#ifndef BONECAP_CLIENTS_CMD_H
#define BONECAP_CLIENTS_CMD_H

#include <stddef.h>
#include <stdint.h>
#include <stdio.h>

#include "protocol/trial.h"
#include "solver/subject.h"

int cmd_c3d(int argc, char **argv);       /* c3d info | c3d dump */
int cmd_calibrate(int argc, char **argv); /* calibrate static */
int cmd_solve(int argc, char **argv);     /* solve */
int cmd_synth(int argc, char **argv);     /* synth */
int cmd_replay(int argc, char **argv);    /* replay: a recording as a live UDP ingest feed */
int cmd_tail(int argc, char **argv);      /* tail: print a bonecapd stream (WebSocket or UDP) */
int cmd_mri(int argc, char **argv);       /* mri info | segment | mesh | markers */
int cmd_rbft(int argc, char **argv);      /* rbft: fit a generic bone to a target surface */

/* Reads a whole file. On success *buf is malloc'd (NUL-terminated, not
 * counted in *len). On failure prints "bonecap: PATH: reason" and returns -1. */
int cli_read_file(const char *path, uint8_t **buf, size_t *len);

/* Reads a C3D or TRC trial; prints "PATH: byte N: msg" on failure. */
int cli_load_trial(const char *path, unsigned flags, proto_trial **out);

/* Reads a subject JSON file; prints "PATH:LINE:COL: $.path: msg" on failure. */
int cli_load_subject(const char *path, solver_subject **out);

/* Writes a subject JSON file atomically (temp + rename). */
int cli_save_subject(const char *path, const solver_subject *s);

/* Parses "A:B" (either side may be empty) into file frame numbers; missing
 * sides keep *a / *b. Returns 0 or -1. */
int cli_parse_range(const char *s, long *a, long *b);

/* Converts the file frame range [a, b] (file numbers) to indices into the
 * trial, clamped; prints an error and returns -1 when the range is empty. */
int cli_frame_indices(const proto_trial *t, long a, long b, size_t *i0, size_t *i1);

/* mkdir -p DIR (0777 before umask). Prints "PROG: PATH: reason" and returns
 * -1 when a component cannot be created or is not a folder. */
int cli_make_dirs(const char *prog, const char *dir);

/* cli_make_dirs() for the folder holding the file PATH (nothing when PATH
 * has no folder part). */
int cli_make_parent_dirs(const char *prog, const char *path);

/* Seconds on CLOCK_MONOTONIC, for durations and progress reports. */
double cli_now_s(void);

#endif
