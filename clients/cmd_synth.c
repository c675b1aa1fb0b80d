/* cmd_synth.c - `bonecap synth`: a synthetic session with ground truth.
 *
 * Drives a subject or model through a scripted motion (solver/synth.h) and
 * writes DIR/<motion>.c3d (the markers, labelled with the subject's marker
 * names, first frame 1) and DIR/<motion>_truth.ndjson (the exact bone poses,
 * one frame object per line in the stream schema of docs/stream.md, mm). */
#include <errno.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/cmd.h"
#include "clients/mri_cmds.h"
#include "protocol/stream.h"
#include "solver/solve.h"
#include "solver/synth.h"

/* Largest session held in memory: frames x markers samples (12 bytes each). */
#define SYNTH_MAX_SAMPLES 50000000.0

typedef struct synth_opts {
    const char *model, *dir;
    double seconds;
    bool have_motion, have_seconds, have_rate, quiet;
    solver_synth_config cfg;
} synth_opts;

static int parse_motion(const char *v, void *dst)
{
    return solver_synth_motion_parse(v, dst) == 0 ? 0 : -1;
}

static int parse_seed(const char *v, void *dst)
{
    char *end;
    errno = 0;
    unsigned long long s = strtoull(v, &end, 10);
    if (end == v || *end || errno == ERANGE || v[0] == '-')
        return -1;
    *(uint64_t *)dst = (uint64_t)s;
    return 0;
}

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message printed). */
static int parse_args(int argc, char **argv, synth_opts *o)
{
    memset(o, 0, sizeof *o);
    solver_synth_config_init(&o->cfg);
    const char *nan_msg = "expected a number, got '%s'";
    const cli_opt opts[] = {
        {"--model", "FILE", CLI_STRING, &o->model,
         .help = "subject or generic model JSON (e.g. configs/models/pig_fullbody.json)"},
        {"--motion", "NAME", CLI_CUSTOM, &o->cfg.motion, .parse = parse_motion,
         .seen = &o->have_motion, .bad = "expected walk, twist, rom or run, got '%s'",
         .help = "walk (1.3 m/s gait), twist (forearm pronation/supination),\n"
                 "rom (range of motion), run (3.5 m/s)"},
        {"--seconds", "S", CLI_DOUBLE, &o->seconds, .lo = 0, .lo_open = true, .hi = 3600,
         .seen = &o->have_seconds, .bad = nan_msg, .bad_range = "must be in (0, 3600] s, got %s",
         .help = "duration, (0, 3600]"},
        {"--rate", "HZ", CLI_DOUBLE, &o->cfg.rate, .lo = 0, .lo_open = true, .hi = 2000,
         .seen = &o->have_rate, .bad = nan_msg, .bad_range = "must be in (0, 2000] Hz, got %s",
         .help = "frame rate, (0, 2000]"},
        {"--noise-mm", "X", CLI_DOUBLE, &o->cfg.noise_mm, .lo = 0, .hi = 100, .bad = nan_msg,
         .bad_range = "must be in [0, 100] mm, got %s",
         .help = "Gaussian noise sigma per coordinate (default 0)"},
        {"--skid-mm", "Y", CLI_DOUBLE, &o->cfg.skid_mm, .lo = 0, .hi = 200, .bad = nan_msg,
         .bad_range = "must be in [0, 200] mm, got %s",
         .help = "largest soft-tissue marker displacement (default 0)"},
        {"--skid-min-mm", "Y", CLI_DOUBLE, &o->cfg.skid_min_mm, .lo = 0, .hi = 200, .bad = nan_msg,
         .bad_range = "must be in [0, 200] mm, got %s",
         .help = "smallest per-segment skid, <= --skid-mm (default 0: the role\n"
                 "factors alone; 5 with --skid-mm 15 gives 5-15 mm, thigh largest)"},
        {"--mislabel", "F", CLI_DOUBLE, &o->cfg.mislabel, .lo = 0, .hi = 0.5, .bad = nan_msg,
         .bad_range = "must be a fraction in [0, 0.5], got %s",
         .help = "fraction of visible samples swapped with the nearest other\n"
                 "marker of the frame (default 0)"},
        {"--occlude", "P", CLI_DOUBLE, &o->cfg.occlude, .lo = 0, .hi = 1, .hi_open = true,
         .bad = nan_msg, .bad_range = "must be a probability in [0, 1), got %s",
         .help = "probability that a marker sample is missing, [0, 1) (default 0)"},
        {"--occlude-run", "N", CLI_DOUBLE, &o->cfg.occlude_run, .lo = 0, .hi = 1e6, .bad = nan_msg,
         .bad_range = "must be in [0, 1e6] frames, got %s",
         .help = "mean length of a missing run in frames (default 0: independent)"},
        {"--seed", "N", CLI_CUSTOM, &o->cfg.seed, .parse = parse_seed,
         .bad = "expected an integer 0..2^64-1, got '%s'",
         .help = "PRNG seed, 0..2^64-1 (default 1)"},
        {"-o", "DIR", CLI_STRING, &o->dir,
         .help = "output folder, created when missing: writes DIR/<motion>.c3d\n"
                 "and DIR/<motion>_truth.ndjson"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no progress or summary on stderr"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap synth",
        .header =
            "usage: bonecap synth --model FILE --motion walk|twist|rom|run --seconds S --rate HZ\n"
            "                     [options] -o DIR\n",
        CLI_OPTS(opts),
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc != 0)
        return rc;
    const char *missing = !o->model          ? "--model"
                          : !o->have_motion  ? "--motion"
                          : !o->have_seconds ? "--seconds"
                          : !o->have_rate    ? "--rate"
                          : !o->dir          ? "-o"
                                             : NULL;
    if (missing) {
        fprintf(stderr, "bonecap synth: %s is required\n", missing);
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    if (o->cfg.skid_min_mm > o->cfg.skid_mm) {
        fprintf(stderr, "bonecap synth: --skid-min-mm %g exceeds --skid-mm %g\n",
                o->cfg.skid_min_mm, o->cfg.skid_mm);
        return CLI_EUSAGE;
    }
    return 0;
}

static char *path_join(const char *dir, const char *name, const char *suffix)
{
    size_t n = strlen(dir) + strlen(name) + strlen(suffix) + 2;
    char *p = malloc(n);
    if (p)
        snprintf(p, n, "%s/%s%s", dir, name, suffix);
    return p;
}

int cmd_synth(int argc, char **argv)
{
    if (argc >= 2 && !strcmp(argv[1], "mri"))
        return synth_mri_main(argc - 1, argv + 1);
    synth_opts o;
    int pa = parse_args(argc, argv, &o);
    if (pa != 0)
        return pa == CLI_HELP ? 0 : 2;

    int rc = 1;
    solver_subject *subj = NULL;
    solver_synth *sy = NULL;
    double *xyz = NULL;
    float *all = NULL;
    solver_pose *truth = NULL;
    proto_bone_frame *bf = NULL;
    const char **labels = NULL;
    char *line = NULL, *c3d_path = NULL, *truth_path = NULL;
    uint8_t *c3d = NULL;
    FILE *tf = NULL;
    const char *motion = solver_synth_motion_name(o.cfg.motion);

    if (cli_load_subject(o.model, &subj) != 0)
        goto fail;
    size_t nm = subj->nmarkers, nb = subj->nbones;
    if (nm == 0) {
        fprintf(stderr, "bonecap synth: %s: the model has no markers\n", o.model);
        goto fail;
    }
    double frames_d = floor(o.seconds * o.cfg.rate + 0.5);
    if (frames_d < 1) {
        fprintf(stderr, "bonecap synth: --seconds %g at --rate %g gives no frame\n", o.seconds,
                o.cfg.rate);
        rc = 2;
        goto fail;
    }
    if (frames_d * (double)nm > SYNTH_MAX_SAMPLES) {
        fprintf(stderr,
                "bonecap synth: %.0f frames x %zu markers is more than %.0f samples; "
                "shorten --seconds or lower --rate\n",
                frames_d, nm, SYNTH_MAX_SAMPLES);
        rc = 2;
        goto fail;
    }
    size_t nframes = (size_t)frames_d;

    int e = solver_synth_new(subj, &o.cfg, &sy);
    if (e != 0) {
        fprintf(stderr, "bonecap synth: %s: cannot set up the generator: %s\n", o.model,
                solver_strerror(e));
        goto fail;
    }
    xyz = malloc(nm * 3 * sizeof *xyz);
    all = malloc(nframes * nm * 3 * sizeof *all);
    truth = calloc(nb, sizeof *truth);
    bf = calloc(nb, sizeof *bf);
    labels = calloc(nm, sizeof *labels);
    size_t line_size = 256 + nb * 256;
    line = malloc(line_size);
    c3d_path = path_join(o.dir, motion, ".c3d");
    truth_path = path_join(o.dir, motion, "_truth.ndjson");
    if (!xyz || !all || !truth || !bf || !labels || !line || !c3d_path || !truth_path) {
        fprintf(stderr, "bonecap synth: out of memory (%zu frames x %zu markers)\n", nframes, nm);
        goto fail;
    }
    if (cli_make_dirs("bonecap synth", o.dir) != 0)
        goto fail;
    if (!(tf = fopen(truth_path, "w"))) {
        fprintf(stderr, "bonecap synth: %s: %s\n", truth_path, strerror(errno));
        goto fail;
    }
    for (size_t b = 0; b < nb; b++)
        bf[b].name = subj->bones[b].name;
    for (size_t m = 0; m < nm; m++)
        labels[m] = subj->markers[m].name;

    size_t missing = 0;
    double last_progress = cli_now_s();
    for (size_t f = 0; f < nframes; f++) {
        solver_synth_next(sy, xyz, truth);
        float *dst = all + f * nm * 3;
        for (size_t k = 0; k < nm * 3; k++)
            dst[k] = (float)xyz[k];
        for (size_t m = 0; m < nm; m++)
            missing += isnan(xyz[3 * m]);

        long frame = 1 + (long)f;
        char tc[16];
        proto_timecode(frame, 1, o.cfg.rate, tc);
        for (size_t b = 0; b < nb; b++) {
            memcpy(bf[b].p, truth[b].p, sizeof bf[b].p);
            memcpy(bf[b].q, truth[b].q, sizeof bf[b].q);
            bf[b].state = "tracked";
            bf[b].err_mm = 0;
            bf[b].markers = truth[b].markers;
        }
        proto_subject_frame sf = {subj->name, nb, bf, 0, NULL, NULL};
        proto_frame fr = {frame, o.cfg.rate, tc, 1, &sf};
        int len = proto_frame_json(&fr, PROTO_UNITS_MM, line, line_size);
        if (len < 0) {
            fprintf(stderr, "bonecap synth: frame %ld: truth line exceeds %zu bytes\n", frame,
                    line_size);
            goto fail;
        }
        if (fwrite(line, 1, (size_t)len, tf) != (size_t)len) {
            fprintf(stderr, "bonecap synth: %s: write error\n", truth_path);
            goto fail;
        }
        if (!o.quiet && nframes > 5000 && cli_now_s() - last_progress > 1.0) {
            fprintf(stderr, "bonecap synth: frame %zu/%zu\r", f + 1, nframes);
            last_progress = cli_now_s();
        }
    }
    int close_rc = fclose(tf);
    tf = NULL;
    if (close_rc != 0) {
        fprintf(stderr, "bonecap synth: %s: write error\n", truth_path);
        goto fail;
    }

    proto_c3d_spec spec;
    memset(&spec, 0, sizeof spec);
    spec.rate = o.cfg.rate;
    spec.first_frame = 1;
    spec.nframes = nframes;
    spec.npoints = nm;
    spec.labels = labels;
    spec.xyz = all;
    spec.subject = subj->name[0] ? subj->name : NULL;
    size_t c3d_len = 0;
    proto_error perr;
    memset(&perr, 0, sizeof perr);
    e = proto_c3d_write(&spec, &c3d, &c3d_len, &perr);
    if (e != 0) {
        fprintf(stderr, "bonecap synth: %s: cannot encode: %s\n", c3d_path,
                perr.msg[0] ? perr.msg : proto_strerror(e));
        goto fail;
    }
    FILE *cf = fopen(c3d_path, "wb");
    if (!cf) {
        fprintf(stderr, "bonecap synth: %s: %s\n", c3d_path, strerror(errno));
        goto fail;
    }
    bool ok = fwrite(c3d, 1, c3d_len, cf) == c3d_len;
    ok = fclose(cf) == 0 && ok;
    if (!ok) {
        fprintf(stderr, "bonecap synth: %s: write error\n", c3d_path);
        goto fail;
    }
    if (!o.quiet)
        fprintf(stderr,
                "bonecap synth: %s: %zu frames at %g Hz, %zu markers (%.1f%% samples missing), "
                "%zu bones -> %s, %s\n",
                motion, nframes, o.cfg.rate, nm, 100.0 * (double)missing / (double)(nframes * nm),
                nb, c3d_path, truth_path);
    rc = 0;

fail:
    if (tf)
        fclose(tf);
    free(c3d);
    free(truth_path);
    free(c3d_path);
    free(line);
    free(labels);
    free(bf);
    free(truth);
    free(all);
    free(xyz);
    solver_synth_free(sy);
    solver_subject_free(subj);
    return rc;
}
