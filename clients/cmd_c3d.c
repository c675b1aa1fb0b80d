/* cmd_c3d.c - `bonecap c3d info|dump`: inspect a C3D or TRC recording.
 *
 * info prints a human summary: format, storage, timing, units, point kinds,
 * marker labels, subjects, analog, events, software and model outputs.
 * dump prints one JSON object per frame with the labelled markers in mm. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"

typedef struct c3d_cfg {
    const char *verb; /* "info" or "dump" */
    const char *path;
    const char *frames;  /* "A:B" or NULL */
    const char *subject; /* NULL = all */
} c3d_cfg;

/* The checks that involve more than one argument; rc is cli_parse's. */
static int check_args(int rc, const c3d_cfg *cfg)
{
    if (rc != 0)
        return rc;
    if (!cfg->verb || (strcmp(cfg->verb, "info") && strcmp(cfg->verb, "dump"))) {
        fprintf(stderr, "bonecap c3d: expected 'info' or 'dump'\n");
        return CLI_EUSAGE;
    }
    if (!cfg->path) {
        fprintf(stderr, "bonecap c3d: no FILE given\n");
        return CLI_EUSAGE;
    }
    if (!strcmp(cfg->verb, "info") && (cfg->frames || cfg->subject)) {
        fprintf(stderr, "bonecap c3d: --frames and --subject apply to dump only\n");
        return CLI_EUSAGE;
    }
    return 0;
}

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message
 * and the help printed). */
static int parse_args(int argc, char **argv, c3d_cfg *cfg)
{
    memset(cfg, 0, sizeof *cfg);
    const cli_opt opts[] = {
        {"--frames", "A:B", CLI_STRING, &cfg->frames,
         .help = "file frame numbers, either side may be empty"},
        {"--subject", "NAME", CLI_STRING, &cfg->subject,
         .help = "only that subject's markers (prefix NAME: or SUBJECTS:NAMES)"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap c3d",
        .header = "usage: bonecap c3d info FILE\n"
                  "       bonecap c3d dump FILE [--frames A:B] [--subject NAME]\n"
                  "\n"
                  "FILE is a C3D (any processor, float or integer) or OpenSim TRC file.\n"
                  "  info               summary: format, rate, frames, units, points by kind,\n"
                  "                     marker labels, subjects, analog, events, model outputs\n"
                  "  dump               one JSON line per frame:\n"
                  "                     {\"frame\":N,\"markers\":{\"LASI\":[x,y,z] or null,...}}\n"
                  "                     N is the file's frame number, coordinates in mm; only\n"
                  "                     labelled markers (no model outputs, no unlabelled *NN)\n",
        CLI_OPTS(opts),
        .pos = {&cfg->verb, &cfg->path},
    };
    int rc = check_args(cli_parse(&cmd, argc, argv), cfg);
    if (rc < 0)
        cli_usage(&cmd, stderr);
    return rc;
}

/* ---- info ---- */

static const char *proc_name(int p)
{
    return p == 84 ? "Intel" : p == 85 ? "DEC (VAX)" : p == 86 ? "MIPS (big-endian)" : "?";
}

static const char *const kind_names[] = {"markers", "model positions", "angles", "forces",
                                         "moments", "powers",          "other"};

/* Prints words after a label, wrapping at about 100 columns. */
static void print_wrapped(const char *head, const char *const *words, size_t n)
{
    size_t col = (size_t)printf("%-16s", head);
    for (size_t i = 0; i < n; i++) {
        size_t w = strlen(words[i]) + 1;
        if (col + w > 100 && col > 16) {
            printf("\n%16s", "");
            col = 16;
        }
        col += (size_t)printf(" %s", words[i]);
    }
    printf("\n");
}

static bool is_pig_segment_point(const char *name)
{
    static const char segs[] = "PELLFERFELTIRTILFORFOLTORTOHEDTRXLCLRCLLHURHULRARRALHNRHN";
    if (strlen(name) != 4 || !strchr("OALP", name[3]))
        return false;
    for (size_t i = 0; i + 3 <= sizeof segs - 1; i += 3)
        if (!strncmp(name, segs + i, 3))
            return true;
    return false;
}

static void print_model_outputs(const proto_trial *t, const size_t *nkind)
{
    size_t npig = 0;
    for (size_t i = 0; i < t->npoints; i++)
        if (t->kinds[i] == PROTO_POINT_MODELED && is_pig_segment_point(t->names[i]))
            npig++;
    if (!nkind[PROTO_POINT_MODELED] && !nkind[PROTO_POINT_ANGLE] && !nkind[PROTO_POINT_FORCE] &&
        !nkind[PROTO_POINT_MOMENT] && !nkind[PROTO_POINT_POWER]) {
        printf("%-16s none\n", "model outputs:");
        return;
    }
    printf("%-16s", "model outputs:");
    const char *sep = " ";
    if (npig) {
        /* Segment origins are the joint centres users look for. */
        printf("%sPiG virtual points %zu (", sep, npig);
        bool firstw = true;
        for (size_t i = 0; i < t->npoints; i++)
            if (t->kinds[i] == PROTO_POINT_MODELED && is_pig_segment_point(t->names[i]) &&
                t->names[i][3] == 'O') {
                printf("%s%s", firstw ? "" : " ", t->names[i]);
                firstw = false;
            }
        printf(" + A/L/P axis points)");
        sep = ", ";
    }
    if (nkind[PROTO_POINT_MODELED] > npig) {
        printf("%sother modelled points (", sep);
        bool firstw = true;
        for (size_t i = 0; i < t->npoints; i++)
            if (t->kinds[i] == PROTO_POINT_MODELED && !is_pig_segment_point(t->names[i])) {
                printf("%s%s", firstw ? "" : " ", t->names[i]);
                firstw = false;
            }
        printf(")");
        sep = ", ";
    }
    for (int k = PROTO_POINT_ANGLE; k <= PROTO_POINT_POWER; k++)
        if (nkind[k]) {
            printf("%s%s %zu", sep, kind_names[k], nkind[k]);
            sep = ", ";
        }
    printf("\n");
}

static int cmd_info(const char *path, const proto_trial *t)
{
    bool c3d = !strcmp(t->format, "c3d");
    printf("%-16s %s\n", "file:", path);
    if (c3d)
        printf("%-16s C3D, processor %d %s, %s storage (POINT:SCALE %g)\n", "format:", t->processor,
               proc_name(t->processor), t->is_float ? "float" : "int16", t->point_scale);
    else
        printf("%-16s OpenSim TRC (text)\n", "format:");
    printf("%-16s %g Hz\n", "rate:", t->rate);
    long last = t->first_frame + (long)t->nframes - 1;
    printf("%-16s %zu (%ld..%ld), %.3f s\n", "frames:", t->nframes, t->first_frame,
           t->nframes ? last : t->first_frame, t->rate > 0 ? (double)t->nframes / t->rate : 0.0);
    if (t->unit_to_mm != 1.0)
        printf("%-16s %s (positions converted to mm, x%g)\n", "units:", t->units, t->unit_to_mm);
    else
        printf("%-16s %s\n", "units:", t->units[0] ? t->units : "mm (assumed)");

    size_t nkind[7] = {0};
    for (size_t i = 0; i < t->npoints; i++)
        if ((unsigned)t->kinds[i] < 7)
            nkind[t->kinds[i]]++;
    printf("%-16s %zu:", "points:", t->npoints);
    const char *sep = " ";
    for (int k = 0; k < 7; k++)
        if (nkind[k]) {
            printf("%s%zu %s", sep, nkind[k], kind_names[k]);
            sep = ", ";
        }
    printf("\n");

    /* Marker names, one list per subject prefix so prefixes print once. */
    const char **v = malloc((t->npoints ? t->npoints : 1) * sizeof *v);
    if (!v) {
        fprintf(stderr, "bonecap: out of memory\n");
        return 1;
    }
    bool printed = false;
    for (size_t i = 0; i < t->npoints; i++) {
        if (t->kinds[i] != PROTO_POINT_MARKER)
            continue;
        size_t j = 0;
        while (j < i &&
               (t->kinds[j] != PROTO_POINT_MARKER || strcmp(t->subjects[j], t->subjects[i])))
            j++;
        if (j < i)
            continue; /* this prefix was listed already */
        size_t n = 0;
        for (size_t k = i; k < t->npoints; k++)
            if (t->kinds[k] == PROTO_POINT_MARKER && !strcmp(t->subjects[k], t->subjects[i]))
                v[n++] = t->names[k];
        char head[80];
        if (t->subjects[i][0])
            snprintf(head, sizeof head, "markers %.40s:", t->subjects[i]);
        else
            snprintf(head, sizeof head, "markers:");
        printf("%-16s %zu\n", head, n);
        print_wrapped("", v, n);
        printed = true;
    }
    if (!printed)
        printf("%-16s none\n", "markers:");
    free(v);
    if (t->nsubjects) {
        printf("%-16s", "subjects:");
        for (size_t s = 0; s < t->nsubjects; s++) {
            size_t np = 0;
            for (size_t i = 0; i < t->npoints; i++)
                np += !strcmp(t->subjects[i], t->subject_names[s]);
            if (np)
                printf(" %s (prefix \"%s:\" on %zu labels)", t->subject_names[s],
                       t->subject_names[s], np);
            else
                printf(" %s (labels unprefixed)", t->subject_names[s]);
        }
        printf("\n");
    }
    if (t->analog_channels)
        printf("%-16s %zu channels at %g Hz (%zu samples per frame)\n",
               "analog:", t->analog_channels, t->analog_rate, t->analog_per_frame);
    else
        printf("%-16s none\n", "analog:");
    printf("%-16s %zu\n", "events:", t->nevents);
    for (size_t i = 0; i < t->nevents; i++) {
        const proto_event *e = &t->events[i];
        printf("  %9.3f s  %-8s %s%s\n", e->time_s, e->context[0] ? e->context : "-",
               e->label[0] ? e->label : "(no label)", e->from_header ? "  [header]" : "");
    }
    if (t->software[0])
        printf("%-16s %s\n", "software:", t->software);
    print_model_outputs(t, nkind);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "bonecap: write error on standard output\n");
        return 1;
    }
    return 0;
}

/* ---- dump ---- */

static void json_str(FILE *f, const char *s)
{
    fputc('"', f);
    for (; *s; s++) {
        unsigned char c = (unsigned char)*s;
        if (c == '"' || c == '\\')
            fprintf(f, "\\%c", c);
        else if (c < 0x20)
            fprintf(f, "\\u%04x", c);
        else
            fputc(c, f);
    }
    fputc('"', f);
}

static bool subject_known(const proto_trial *t, const char *name)
{
    for (size_t s = 0; s < t->nsubjects; s++)
        if (!strcmp(t->subject_names[s], name))
            return true;
    return false;
}

/* Picks the points to dump and the key each is printed under. keys[i] is
 * NULL for points left out. Returns 0 or -1 (message printed). */
static int dump_select(const proto_trial *t, const char *path, const char *subject,
                       const char **keys)
{
    bool any_prefixed = false;
    for (size_t i = 0; i < t->npoints; i++)
        any_prefixed |= t->subjects[i][0] != '\0';
    size_t nsel = 0;
    for (size_t i = 0; i < t->npoints; i++) {
        keys[i] = NULL;
        if (t->kinds[i] != PROTO_POINT_MARKER)
            continue;
        /* Unprefixed labels belong to the one subject SUBJECTS:NAMES names. */
        if (subject && strcmp(t->subjects[i], subject) &&
            (any_prefixed || !subject_known(t, subject)))
            continue;
        keys[i] = t->names[i];
        nsel++;
    }
    if (subject && nsel == 0) {
        fprintf(stderr, "bonecap: %s: no markers for subject '%s'", path, subject);
        for (size_t s = 0; s < t->nsubjects; s++)
            fprintf(stderr, "%s%s", s ? ", " : " (subjects: ", t->subject_names[s]);
        fprintf(stderr, "%s\n", t->nsubjects ? ")" : "");
        return -1;
    }
    /* A stripped name shared by two points (two subjects) keeps its prefix. */
    for (size_t i = 0; i < t->npoints; i++)
        for (size_t j = i + 1; keys[i] && j < t->npoints; j++)
            if (keys[j] && keys[j] != t->labels[j] && !strcmp(t->names[i], t->names[j])) {
                keys[i] = t->labels[i];
                keys[j] = t->labels[j];
            }
    return 0;
}

static int cmd_dump(const c3d_cfg *cfg, const proto_trial *t)
{
    long a = t->first_frame, b = t->first_frame + (long)t->nframes - 1;
    if (cfg->frames && cli_parse_range(cfg->frames, &a, &b) != 0) {
        fprintf(stderr, "bonecap c3d: bad --frames '%s' (expected A:B)\n", cfg->frames);
        return 2;
    }
    size_t i0, i1;
    if (cli_frame_indices(t, a, b, &i0, &i1) != 0)
        return 1;
    const char **keys = malloc((t->npoints ? t->npoints : 1) * sizeof *keys);
    if (!keys) {
        fprintf(stderr, "bonecap: out of memory\n");
        return 1;
    }
    if (dump_select(t, cfg->path, cfg->subject, keys) != 0) {
        free(keys);
        return 1;
    }
    for (size_t f = i0; f <= i1; f++) {
        printf("{\"frame\":%ld,\"markers\":{", t->first_frame + (long)f);
        bool firstp = true;
        for (size_t p = 0; p < t->npoints; p++) {
            if (!keys[p])
                continue;
            if (!firstp)
                fputc(',', stdout);
            firstp = false;
            json_str(stdout, keys[p]);
            const float *x = proto_trial_xyz(t, f, p);
            if (isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2]))
                printf(":[%.3f,%.3f,%.3f]", x[0], x[1], x[2]);
            else
                fputs(":null", stdout);
        }
        fputs("}}\n", stdout);
    }
    free(keys);
    if (fflush(stdout) != 0 || ferror(stdout)) {
        fprintf(stderr, "bonecap: write error on standard output\n");
        return 1;
    }
    return 0;
}

int cmd_c3d(int argc, char **argv)
{
    c3d_cfg cfg;
    int rc = parse_args(argc, argv, &cfg);
    if (rc != 0)
        return rc == CLI_HELP ? 0 : 2;
    proto_trial *t;
    if (cli_load_trial(cfg.path, 0, &t) != 0)
        return 1;
    rc = !strcmp(cfg.verb, "info") ? cmd_info(cfg.path, t) : cmd_dump(&cfg, t);
    proto_trial_free(t);
    return rc;
}
