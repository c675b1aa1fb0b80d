/* cmd_solve.c - `bonecap solve`: bone poses for every frame of a recording. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "protocol/stream.h"
#include "solver/solve.h"

typedef struct solve_opts {
    const char *trial, *subject, *out;
    long frames[2];
    int units, format; /* indices into units_names[], format_names[] */
    bool quiet;
} solve_opts;

static const char *const units_names[] = {"mm", "m", NULL};
static const proto_units units_values[] = {PROTO_UNITS_MM, PROTO_UNITS_M};
static const char *const format_names[] = {"ndjson", "csv", NULL};
enum { FORMAT_NDJSON, FORMAT_CSV };

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message printed). */
static int parse_args(int argc, char **argv, solve_opts *o)
{
    memset(o, 0, sizeof *o);
    o->frames[0] = -(1L << 40);
    o->frames[1] = 1L << 40;
    const cli_opt opts[] = {
        {"--subject", "FILE", CLI_STRING, &o->subject,
         .help = "calibrated subject (bonecap calibrate) or a model"},
        {"--frames", "A:B", CLI_FRAMES, o->frames,
         .help = "file frame numbers to solve (default all)"},
        {"--units", "mm|m", CLI_CHOICE, &o->units, .choices = units_names,
         .help = "position units of the output (default mm)"},
        {"--format", "ndjson|csv", CLI_CHOICE, &o->format, .choices = format_names,
         .help = "one JSON frame object per line (docs/stream.md) or CSV"},
        {"-o", "FILE", CLI_STRING, &o->out, .help = "output file (default stdout)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no progress or summary on stderr"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap solve",
        .header = "usage: bonecap solve TRIAL.c3d|TRIAL.trc --subject S.json [options]\n",
        CLI_OPTS(opts),
        .pos = {&o->trial},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    if (!o->trial || !o->subject) {
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    return 0;
}

/* Which label prefix in the trial belongs to this subject: its own name when
 * some label carries it ("Test:LASI"), else none (match any label). Files
 * that name their one subject in SUBJECTS:NAMES but do not prefix labels
 * (Nexus with USES_PREFIXES 0, bonecap synth) match without a prefix. */
static const char *trial_subject(const proto_trial *t, const solver_subject *s)
{
    for (size_t p = 0; p < t->npoints; p++)
        if (t->subjects[p][0] && !strcmp(t->subjects[p], s->name))
            return t->subjects[p];
    return NULL;
}

static void csv_header(FILE *f, const solver_subject *s)
{
    fprintf(f, "frame,timecode");
    for (size_t i = 0; i < s->nbones; i++) {
        const char *n = s->bones[i].name;
        fprintf(f, ",%s_px,%s_py,%s_pz,%s_qx,%s_qy,%s_qz,%s_qw,%s_state,%s_err_mm,%s_markers", n, n,
                n, n, n, n, n, n, n, n);
    }
    fprintf(f, "\n");
}

static void csv_row(FILE *f, long frame, const char *tc, const solver_subject *s,
                    const solver_pose *poses, double scale)
{
    fprintf(f, "%ld,%s", frame, tc);
    for (size_t i = 0; i < s->nbones; i++) {
        const solver_pose *p = &poses[i];
        fprintf(f, ",%.6g,%.6g,%.6g,%.7f,%.7f,%.7f,%.7f,%s,%.3f,%d", p->p[0] * scale,
                p->p[1] * scale, p->p[2] * scale, p->q[0], p->q[1], p->q[2], p->q[3],
                solver_state_name(p->state), p->err_mm, p->markers);
    }
    fprintf(f, "\n");
}

int cmd_solve(int argc, char **argv)
{
    solve_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;

    int rc = 1;
    solver_subject *subj = NULL;
    proto_trial *t = NULL;
    solver *sv = NULL;
    long *map = NULL;
    double *xyz = NULL, *gaps = NULL, *gaps_out = NULL;
    solver_pose *poses = NULL;
    proto_bone_frame *bf = NULL;
    const char **gap_names = NULL;
    char *line = NULL;
    size_t *tracked = NULL;
    FILE *out = stdout;

    if (cli_load_subject(o.subject, &subj) != 0 || cli_load_trial(o.trial, 0, &t) != 0)
        goto fail;
    size_t i0, i1;
    if (cli_frame_indices(t, o.frames[0], o.frames[1], &i0, &i1) != 0)
        goto fail;

    size_t nm = subj->nmarkers, nb = subj->nbones;
    map = calloc(nm ? nm : 1, sizeof *map);
    xyz = calloc(nm * 3 + 1, sizeof *xyz);
    poses = calloc(nb + 1, sizeof *poses);
    gaps = calloc(nb + 1, sizeof *gaps);
    gaps_out = calloc(nb + 1, sizeof *gaps_out);
    bf = calloc(nb + 1, sizeof *bf);
    gap_names = calloc(nb + 1, sizeof *gap_names);
    tracked = calloc(nb + 1, sizeof *tracked);
    size_t line_size = 256 + nb * 256;
    line = malloc(line_size);
    if (!map || !xyz || !poses || !gaps || !gaps_out || !bf || !gap_names || !tracked || !line) {
        fprintf(stderr, "bonecap solve: out of memory\n");
        goto fail;
    }

    /* Map subject markers to trial points once: no name lookups per frame. */
    const char *prefix = trial_subject(t, subj);
    size_t found = 0;
    for (size_t m = 0; m < nm; m++) {
        map[m] = proto_trial_point_find(t, prefix, subj->markers[m].name);
        if (map[m] >= 0)
            found++;
        else if (!o.quiet)
            fprintf(stderr,
                    "bonecap solve: %s: subject marker %s not in the trial (treated as missing)\n",
                    o.trial, subj->markers[m].name);
    }
    if (found == 0) {
        fprintf(stderr,
                "bonecap solve: %s: none of the %zu markers of subject %s (%s) is in the trial\n",
                o.trial, nm, subj->name, o.subject);
        goto fail;
    }

    if (solver_new(subj, &sv) != 0) {
        fprintf(stderr, "bonecap solve: cannot set up the solver for %s\n", o.subject);
        goto fail;
    }
    if (o.out && !(out = fopen(o.out, "w"))) {
        perror(o.out);
        out = stdout;
        goto fail;
    }

    size_t ngaps = 0;
    for (size_t b = 0; b < nb; b++) {
        bf[b].name = subj->bones[b].name;
        if (subj->bones[b].parent >= 0)
            gap_names[ngaps++] = subj->bones[b].name;
    }
    if (o.format == FORMAT_CSV)
        csv_header(out, subj);

    double scale = units_values[o.units] == PROTO_UNITS_M ? 0.001 : 1.0;
    double solve_time = 0, last_progress = cli_now_s();
    size_t n = i1 - i0 + 1;
    for (size_t f = i0; f <= i1; f++) {
        for (size_t m = 0; m < nm; m++) {
            double *d = xyz + 3 * m;
            if (map[m] < 0) {
                d[0] = d[1] = d[2] = NAN;
                continue;
            }
            const float *s = proto_trial_xyz(t, f, (size_t)map[m]);
            d[0] = s[0];
            d[1] = s[1];
            d[2] = s[2];
        }
        long frame = t->first_frame + (long)f;
        /* the live server uses the same clock: the source frame number over
         * its rate, so both solve a recording identically */
        double ts = (double)frame / t->rate;
        double t0 = cli_now_s();
        solver_solve(sv, xyz, ts, poses, gaps);
        solve_time += cli_now_s() - t0;

        char tc[16];
        proto_timecode(frame, t->first_frame, t->rate, tc);
        for (size_t b = 0; b < nb; b++)
            if (poses[b].state == SOLVER_TRACKED)
                tracked[b]++;
        if (o.format == FORMAT_CSV) {
            csv_row(out, frame, tc, subj, poses, scale);
        } else {
            size_t k = 0;
            for (size_t b = 0; b < nb; b++) {
                memcpy(bf[b].p, poses[b].p, sizeof bf[b].p);
                memcpy(bf[b].q, poses[b].q, sizeof bf[b].q);
                bf[b].state = solver_state_name(poses[b].state);
                bf[b].err_mm = poses[b].err_mm;
                bf[b].markers = poses[b].markers;
                if (subj->bones[b].parent >= 0)
                    gaps_out[k++] = gaps[b];
            }
            proto_subject_frame sf = {subj->name, nb, bf, ngaps, gap_names, gaps_out};
            proto_frame fr = {frame, t->rate, tc, 1, &sf};
            int len = proto_frame_json(&fr, units_values[o.units], line, line_size);
            if (len < 0) {
                fprintf(stderr, "bonecap solve: frame %ld: output line exceeds %zu bytes\n", frame,
                        line_size);
                goto fail;
            }
            fwrite(line, 1, (size_t)len, out);
        }
        if (!o.quiet && n > 2000 && cli_now_s() - last_progress > 1.0) {
            fprintf(stderr, "bonecap solve: frame %ld (%zu/%zu)\r", frame, f - i0 + 1, n);
            last_progress = cli_now_s();
        }
    }
    if (fflush(out) != 0 || ferror(out)) {
        fprintf(stderr, "bonecap solve: write error on %s\n", o.out ? o.out : "stdout");
        goto fail;
    }
    if (!o.quiet) {
        fprintf(stderr, "bonecap solve: %zu frames of %s, subject %s: %.2f us/frame solve time\n",
                n, o.trial, subj->name, 1e6 * solve_time / (double)n);
        fprintf(stderr, "  tracked:");
        for (size_t b = 0; b < nb; b++)
            fprintf(stderr, " %s %.0f%%", subj->bones[b].name,
                    100.0 * (double)tracked[b] / (double)n);
        fprintf(stderr, "\n");
    }
    rc = 0;

fail:
    if (out && out != stdout)
        fclose(out);
    free(line);
    free(tracked);
    free(gap_names);
    free(bf);
    free(gaps_out);
    free(gaps);
    free(poses);
    free(xyz);
    free(map);
    solver_free(sv);
    proto_trial_free(t);
    solver_subject_free(subj);
    return rc;
}
