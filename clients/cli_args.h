/* cli_args.h - the table-driven option parser of the bonecap subcommands.
 *
 * A subcommand describes its options once, in a cli_opt table: the name, the
 * kind of value, where the value goes, the line of --help and the message for
 * a bad value. cli_parse() walks argv with it and cli_usage() prints the help
 * from it, so the two cannot disagree. Every message goes to stderr as
 * "PROG: OPT: message" (PROG is the cli_cmd's prog, "bonecap solve"):
 *
 *   "PROG: unknown option OPT"          an option the table does not have
 *   "PROG: OPT needs a value"           a valued option at the end of argv
 *   "PROG: OPT: <bad>"                  a value that does not parse or fit
 *   "PROG: OPT: at most N"              a CLI_LIST given more than max times
 *   "PROG: unexpected argument 'ARG'"   more arguments than positional slots
 *
 * An argument is an option when it starts with '-' and is not "-" alone;
 * "--help" and "-h" are always recognised. Checks that involve more than one
 * option (required options, --start after --end) stay with the caller.
 * Single-threaded: call from main's thread. */
#ifndef BONECAP_CLIENTS_CLI_ARGS_H
#define BONECAP_CLIENTS_CLI_ARGS_H

#include <stdbool.h>
#include <stddef.h>
#include <stdio.h>

typedef enum cli_kind {
    CLI_FLAG,   /* no value; sets the bool at dst */
    CLI_STRING, /* const char * at dst, borrowed from argv */
    CLI_LIST,   /* appends to const char *dst[max], count in *count (repeatable) */
    CLI_DOUBLE, /* a finite number in [lo, hi] (open ends by lo_open/hi_open) into double */
    CLI_LONG,   /* a decimal integer in [min, max] into long */
    CLI_FRAMES, /* "A:B", either side may be empty (cli_parse_range), into long[2] */
    CLI_CHOICE, /* one of choices[], its index into int */
    CLI_CUSTOM, /* parse(value, dst) returns 0 or -1 */
} cli_kind;

typedef struct cli_opt {
    const char *name; /* as typed: "--speed", "-o" */
    const char *arg;  /* value name in the help ("X"); NULL for CLI_FLAG */
    cli_kind kind;
    void *dst;        /* borrowed; written only when the value is good */
    const char *help; /* help text; '\n' continues at the help column; NULL: not listed */
    /* printf format with one %s (the value) for a value that does not parse,
     * and for one out of range unless bad_range is set. Required for
     * CLI_DOUBLE, CLI_LONG and CLI_CUSTOM; when NULL, CLI_FRAMES says
     * "expected A:B, got 'V'" and CLI_CHOICE "expected A, B or C, got 'V'". */
    const char *bad;
    const char *bad_range;
    double lo, hi;                          /* CLI_DOUBLE */
    bool lo_open, hi_open;                  /* CLI_DOUBLE: exclude lo / hi */
    long min, max;                          /* CLI_LONG */
    size_t *count;                          /* CLI_LIST: entries in dst so far */
    size_t max_count;                       /* CLI_LIST: capacity of dst */
    const char *const *choices;             /* CLI_CHOICE: NULL-terminated */
    int (*parse)(const char *v, void *dst); /* CLI_CUSTOM; borrows v for as long as argv lives */
    bool *seen; /* when set, becomes true once the option was given well */
} cli_opt;

typedef struct cli_cmd {
    const char *prog;    /* message prefix: "bonecap solve" */
    const char *header;  /* help text before the option list (usage lines) */
    const char *footer;  /* help text after it, or NULL */
    int col;             /* 0-based column where option help starts (0: 21); an
                           * option at least col - 2 wide gets two spaces instead */
    const cli_opt *opts; /* set both with CLI_OPTS(array) */
    size_t nopts;
    const char **pos[3]; /* positional arguments in order, NULL-terminated */
} cli_cmd;

#define CLI_OPTS(a) .opts = (a), .nopts = sizeof(a) / sizeof(a)[0]

#define CLI_HELP 1        /* --help was printed to stdout: exit 0 */
#define CLI_EUSAGE (-1)   /* misuse, message printed: exit 2 */
#define CLI_EUNKNOWN (-2) /* an unknown option, message printed: exit 2 */

/* Parses argv[1..argc) into the tables' destinations. Stops at the first
 * error. Returns 0, CLI_HELP, CLI_EUSAGE or CLI_EUNKNOWN. */
int cli_parse(const cli_cmd *cmd, int argc, char **argv);

/* Prints the help: header, one line per listed option, footer. */
void cli_usage(const cli_cmd *cmd, FILE *f);

/* Parses a whole finite number (strtod). Returns 0 and writes *out, or -1. */
int cli_parse_double(const char *s, double *out);

#endif
