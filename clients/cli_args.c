/* cli_args.c - the table-driven option parser (clients/cli_args.h). */
#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"

int cli_parse_double(const char *s, double *out)
{
    char *end;
    errno = 0;
    double v = strtod(s, &end);
    if (end == s || *end || errno || !isfinite(v))
        return -1;
    *out = v;
    return 0;
}

static int parse_long(const char *s, long *out)
{
    char *end;
    errno = 0;
    long v = strtol(s, &end, 10);
    if (!*s || *end || errno)
        return -1;
    *out = v;
    return 0;
}

/* Prints "PROG: OPT: " and the formatted message, then a newline. */
static void opt_error(const cli_cmd *cmd, const cli_opt *o, const char *fmt, ...)
{
    va_list ap;
    fprintf(stderr, "%s: %s: ", cmd->prog, o->name);
    va_start(ap, fmt);
    vfprintf(stderr, fmt, ap);
    va_end(ap);
    fputc('\n', stderr);
}

static void choice_error(const cli_cmd *cmd, const cli_opt *o, const char *v)
{
    fprintf(stderr, "%s: %s: expected ", cmd->prog, o->name);
    for (size_t i = 0; o->choices[i]; i++)
        fprintf(stderr, "%s%s", i == 0 ? "" : o->choices[i + 1] ? ", " : " or ", o->choices[i]);
    fprintf(stderr, ", got '%s'\n", v);
}

static bool in_range(const cli_opt *o, double x)
{
    return (o->lo_open ? x > o->lo : x >= o->lo) && (o->hi_open ? x < o->hi : x <= o->hi);
}

/* Stores value v of option o. Returns 0 or CLI_EUSAGE after the message. */
static int take_value(const cli_cmd *cmd, const cli_opt *o, const char *v)
{
    const char *range = o->bad_range ? o->bad_range : o->bad;
    switch (o->kind) {
    case CLI_FLAG: *(bool *)o->dst = true; break;
    case CLI_STRING: *(const char **)o->dst = v; break;
    case CLI_LIST:
        if (*o->count == o->max_count) {
            opt_error(cmd, o, "at most %zu", o->max_count);
            return CLI_EUSAGE;
        }
        ((const char **)o->dst)[(*o->count)++] = v;
        break;
    case CLI_DOUBLE: {
        double x;
        if (cli_parse_double(v, &x) != 0) {
            opt_error(cmd, o, o->bad, v);
            return CLI_EUSAGE;
        }
        if (!in_range(o, x)) {
            opt_error(cmd, o, range, v);
            return CLI_EUSAGE;
        }
        *(double *)o->dst = x;
        break;
    }
    case CLI_LONG: {
        long x;
        if (parse_long(v, &x) != 0) {
            opt_error(cmd, o, o->bad, v);
            return CLI_EUSAGE;
        }
        if (x < o->min || x > o->max) {
            opt_error(cmd, o, range, v);
            return CLI_EUSAGE;
        }
        *(long *)o->dst = x;
        break;
    }
    case CLI_FRAMES: {
        long *ab = o->dst, a = ab[0], b = ab[1];
        if (cli_parse_range(v, &a, &b) != 0) {
            opt_error(cmd, o, o->bad ? o->bad : "expected A:B, got '%s'", v);
            return CLI_EUSAGE;
        }
        ab[0] = a;
        ab[1] = b;
        break;
    }
    case CLI_CHOICE: {
        size_t i = 0;
        while (o->choices[i] && strcmp(o->choices[i], v))
            i++;
        if (!o->choices[i]) {
            if (o->bad)
                opt_error(cmd, o, o->bad, v);
            else
                choice_error(cmd, o, v);
            return CLI_EUSAGE;
        }
        *(int *)o->dst = (int)i;
        break;
    }
    case CLI_CUSTOM:
        if (o->parse(v, o->dst) != 0) {
            opt_error(cmd, o, o->bad, v);
            return CLI_EUSAGE;
        }
        break;
    }
    if (o->seen)
        *o->seen = true;
    return 0;
}

int cli_parse(const cli_cmd *cmd, int argc, char **argv)
{
    size_t npos = 0;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (!strcmp(a, "--help") || !strcmp(a, "-h")) {
            cli_usage(cmd, stdout);
            return CLI_HELP;
        }
        if (a[0] != '-' || !a[1]) {
            if (!cmd->pos[npos]) {
                fprintf(stderr, "%s: unexpected argument '%s'\n", cmd->prog, a);
                return CLI_EUSAGE;
            }
            *cmd->pos[npos++] = a;
            continue;
        }
        const cli_opt *o = NULL;
        for (size_t k = 0; k < cmd->nopts && !o; k++)
            if (!strcmp(cmd->opts[k].name, a))
                o = &cmd->opts[k];
        if (!o) {
            fprintf(stderr, "%s: unknown option %s\n", cmd->prog, a);
            return CLI_EUNKNOWN;
        }
        const char *v = NULL;
        if (o->kind != CLI_FLAG) {
            if (i + 1 >= argc) {
                fprintf(stderr, "%s: %s needs a value\n", cmd->prog, a);
                return CLI_EUSAGE;
            }
            v = argv[++i];
        }
        int rc = take_value(cmd, o, v);
        if (rc != 0)
            return rc;
    }
    return 0;
}

void cli_usage(const cli_cmd *cmd, FILE *f)
{
    int col = cmd->col ? cmd->col : 21;
    fputs(cmd->header, f);
    for (size_t k = 0; k < cmd->nopts; k++) {
        const cli_opt *o = &cmd->opts[k];
        if (!o->help)
            continue;
        int n = fprintf(f, "  %s%s%s", o->name, o->arg ? " " : "", o->arg ? o->arg : "");
        /* at least two spaces when the option is as wide as the column */
        fprintf(f, "%*s", n + 2 <= col ? col - n : 2, "");
        for (const char *h = o->help; *h; h++) {
            fputc(*h, f);
            if (*h == '\n')
                fprintf(f, "%*s", col, "");
        }
        fputc('\n', f);
    }
    if (cmd->footer)
        fputs(cmd->footer, f);
}
