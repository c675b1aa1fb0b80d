/* cmd_calibrate.c - `bonecap calibrate`: a subject from a static trial.
 *
 *   bonecap calibrate static TRIAL.c3d [options] -o subject.json
 *   bonecap calibrate generic [--height MM] [--marker-diameter MM] -o model.json
 *
 * The static command reduces the trial to one mean position per marker over
 * the chosen frames, gathers the subject measurements (C3D PROCESSING group,
 * then a .vsk, then --set), runs calib_static() and writes the subject. The
 * generic command builds the shipped model from virtual markers of an average
 * adult (calib_generic_markers) through the same calibration.
 */
#include <ctype.h>
#include <jansson.h>
#include <math.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cli_args.h"
#include "clients/calib_rom.h"
#include "clients/cmd.h"
#include "clients/mri_cmds.h"
#include "clients/static_input.h"
#include "clients/vsk.h"
#include "solver/calib.h"

#define DEFAULT_MODEL "configs/models/pig_fullbody.json"
#define MAX_SETS 32

typedef struct cal_opts {
    const char *verb, *trial, *model, *vsk, *out, *name;
    long frames[2];
    double diameter, height;
    bool use_outputs, quiet;
    size_t nsets;
    const char *sets[MAX_SETS];
} cal_opts;

/* Returns 0 to run, CLI_HELP after --help, or CLI_EUSAGE on misuse (message printed). */
static int parse_args(int argc, char **argv, cal_opts *o)
{
    memset(o, 0, sizeof *o);
    o->frames[0] = -(1L << 40);
    o->frames[1] = 1L << 40;
    o->height = 1750;
    const cli_opt opts[] = {
        {"--frames", "A:B", CLI_FRAMES, o->frames,
         .help = "file frame numbers to average (default all)"},
        {"--model", "FILE", CLI_STRING, &o->model,
         .help = "generic model (default " DEFAULT_MODEL ",\n"
                 "the built-in Plug-in Gait model when that file is absent)"},
        {"--vsk", "FILE", CLI_STRING, &o->vsk, .help = "Vicon subject file with the measurements"},
        {"--set", "NAME=VALUE", CLI_LIST, o->sets, .count = &o->nsets, .max_count = MAX_SETS,
         .help = "a measurement by its Vicon name (LeftKneeWidth=105)"},
        {"--use-model-outputs", NULL, CLI_FLAG, &o->use_outputs,
         .help = "take the joint centres Vicon stored in the trial"},
        {"--marker-diameter", "MM", CLI_DOUBLE, &o->diameter, .lo = 0, .lo_open = true, .hi = 50,
         .bad = "expected a number in (0, 50] mm, got '%s'",
         .help = "marker diameter (default PROCESSING:MARKER DIAMETER, else 14)"},
        {"--height", "MM", CLI_DOUBLE, &o->height, .lo = 1000, .hi = 2500,
         .bad = "expected 1000..2500 mm, got '%s'"}, /* generic only: in the usage line */
        {"--name", "NAME", CLI_STRING, &o->name,
         .help = "subject name (default SUBJECTS:NAMES or the label prefix)"},
        {"--quiet", NULL, CLI_FLAG, &o->quiet, .help = "no report on stderr"},
        {"-o", "FILE", CLI_STRING, &o->out, .help = "subject JSON to write"},
    };
    const cli_cmd cmd = {
        .prog = "bonecap calibrate",
        .header =
            "usage: bonecap calibrate static TRIAL.c3d|TRIAL.trc [options] -o SUBJECT.json\n"
            "       bonecap calibrate generic [--height MM] [--marker-diameter MM] -o MODEL.json\n"
            "\n"
            "static: joint centres by the Plug-in Gait rules from the mean static pose\n",
        .footer = "generic: the generic model of an average adult (default height 1750 mm)\n",
        .col = 24,
        CLI_OPTS(opts),
        .pos = {&o->verb, &o->trial},
    };
    int rc = cli_parse(&cmd, argc, argv);
    if (rc == CLI_EUNKNOWN)
        cli_usage(&cmd, stderr);
    if (rc != 0)
        return rc;
    if (!o->verb || (strcmp(o->verb, "static") && strcmp(o->verb, "generic"))) {
        fprintf(stderr,
                "bonecap calibrate: expected 'static', 'generic', 'rom', 'mri' or 'twist'\n");
        cli_usage(&cmd, stderr);
        return CLI_EUSAGE;
    }
    if (!strcmp(o->verb, "static") && !o->trial) {
        fprintf(stderr, "bonecap calibrate static: no trial given\n");
        return CLI_EUSAGE;
    }
    if (!o->out) {
        fprintf(stderr, "bonecap calibrate: -o FILE is required\n");
        return CLI_EUSAGE;
    }
    return 0;
}

static const char *base_name(const char *path)
{
    const char *s = strrchr(path, '/');
    return s ? s + 1 : path;
}

static int meas_from_vsk(const char *path, calib_meas *m)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    vsk_file *v;
    char err[160];
    int rc = vsk_parse((const char *)buf, len, &v, err, sizeof err);
    free(buf);
    if (rc != 0) {
        fprintf(stderr, "bonecap: %s: %s\n", path, err);
        return -1;
    }
    for (size_t i = 0; i < v->nparams; i++) {
        int id = calib_meas_find(v->params[i].name);
        if (id < 0 || !v->params[i].has_value || v->params[i].value == 0)
            continue;
        m[id].value = v->params[i].value;
        snprintf(m[id].source, sizeof m[id].source, "vsk %s", base_name(path));
    }
    vsk_free(v);
    return 0;
}

static int meas_from_sets(const cal_opts *o, calib_meas *m)
{
    for (size_t i = 0; i < o->nsets; i++) {
        char name[64];
        const char *eq = strchr(o->sets[i], '=');
        size_t n = eq ? (size_t)(eq - o->sets[i]) : 0;
        double v;
        int id = -1;
        if (eq && n < sizeof name) {
            memcpy(name, o->sets[i], n);
            name[n] = 0;
            id = calib_meas_find(name);
        }
        if (id < 0 || cli_parse_double(eq + 1, &v) || !(v > 0)) {
            fprintf(stderr,
                    "bonecap calibrate: --set '%s': expected NAME=VALUE with a Vicon "
                    "measurement name (e.g. LeftKneeWidth=105) and a positive value\n",
                    o->sets[i]);
            return -1;
        }
        m[id].value = v;
        snprintf(m[id].source, sizeof m[id].source, "option --set");
    }
    return 0;
}

/* Adds trial-level facts to the subject's calibration record. */
static int annotate(solver_subject *s, const char *key1, json_t *v1, const char *key2, json_t *v2)
{
    json_t *root = NULL;
    if (s->calibration_json)
        root = json_loads(s->calibration_json, 0, NULL);
    if (!root)
        root = json_object();
    if (!root) {
        json_decref(v1);
        json_decref(v2);
        return -1;
    }
    if (key1)
        json_object_set_new(root, key1, v1);
    if (key2)
        json_object_set_new(root, key2, v2);
    char *txt = json_dumps(root, JSON_COMPACT | JSON_PRESERVE_ORDER | JSON_REAL_PRECISION(10));
    json_decref(root);
    if (!txt)
        return -1;
    free(s->calibration_json);
    s->calibration_json = txt;
    return 0;
}

static void print_report(const solver_subject *s, const calib_report *r, double diameter)
{
    fprintf(stderr, "subject %s (model %s), marker diameter %.1f mm; parts: lower body%s%s%s\n",
            s->name[0] ? s->name : "\"\"", s->model, diameter, r->upper_body ? ", upper body" : "",
            r->head ? ", head" : "", r->hands ? ", hands" : "");
    fprintf(stderr, "measurements:\n");
    for (int i = 0; i < CALIB_NMEAS; i++)
        if (isfinite(r->meas[i].value))
            fprintf(stderr, "  %-27s %8.2f  %s\n", calib_meas_name((calib_meas_id)i),
                    r->meas[i].value, r->meas[i].source);
    fprintf(stderr, "joint centres (world mm):\n");
    for (size_t i = 0; i < r->njoints; i++)
        fprintf(stderr, "  %-11s %9.2f %9.2f %9.2f%s%s%s\n", r->joints[i].name, r->joints[i].p[0],
                r->joints[i].p[1], r->joints[i].p[2], r->joints[i].vicon[0] ? "  (Vicon " : "",
                r->joints[i].vicon,
                r->joints[i].vicon[0] ? (r->joints[i].from_outputs ? ", taken)" : ")") : "");
    fprintf(stderr, "markers per bone:\n");
    for (size_t b = 0; b < s->nbones; b++) {
        int n = 0;
        for (size_t m = 0; m < s->nmarkers; m++)
            n += s->markers[m].bone == (int)b;
        fprintf(stderr, "  %-10s %d%s%s (length %.1f mm)\n", s->bones[b].name, n,
                s->bones[b].roll_ref >= 0 ? ", roll_ref " : "",
                s->bones[b].roll_ref >= 0 ? s->markers[s->bones[b].roll_ref].name : "",
                s->bones[b].length);
    }
    if (r->nextra) {
        fprintf(stderr, "extra markers:\n");
        for (size_t i = 0; i < r->nextra; i++) {
            if (r->extra[i].bone[0])
                fprintf(stderr, "  %-10s -> %s (%.1f mm from its segment%s)\n", r->extra[i].marker,
                        r->extra[i].bone, r->extra[i].dist,
                        r->extra[i].by_assign ? ", model's assign map" : "");
            else
                fprintf(stderr, "  %-10s left out (%.0f mm from the nearest bone, limit %.0f)\n",
                        r->extra[i].marker, r->extra[i].dist, CALIB_EXTRA_MAX_DIST);
        }
    }
    if (r->ndropped) {
        fprintf(stderr, "optional markers absent or never seen:");
        for (size_t i = 0; i < r->ndropped; i++)
            fprintf(stderr, " %s", r->dropped[i]);
        fprintf(stderr, "\n");
    }
}

static int load_model(const cal_opts *o, solver_subject **model)
{
    *model = NULL;
    const char *path = o->model ? o->model : DEFAULT_MODEL;
    struct stat st;
    if (!o->model && stat(path, &st) != 0)
        return 0; /* built-in model */
    return cli_load_subject(path, model) == 0 ? 0 : -1;
}

static int run_static(const cal_opts *o)
{
    int status = 1;
    proto_trial *t = NULL;
    solver_subject *model = NULL, *s = NULL;
    cli_static_input si;
    memset(&si, 0, sizeof si);
    calib_report *rep = calloc(1, sizeof *rep);
    if (!rep)
        return 1;
    if (cli_load_trial(o->trial, 0, &t) != 0)
        goto done;
    if (load_model(o, &model) != 0)
        goto done;
    size_t i0, i1;
    if (cli_frame_indices(t, o->frames[0], o->frames[1], &i0, &i1) != 0)
        goto done;
    long fa = t->first_frame + (long)i0, fb = t->first_frame + (long)i1;

    if (cli_static_input_init(&si, t, i0, i1, o->name, o->use_outputs) != 0) {
        fprintf(stderr, "bonecap: out of memory\n");
        goto done;
    }
    calib_input *in = &si.in;
    in->model = model;
    if (o->vsk && meas_from_vsk(o->vsk, in->meas) != 0)
        goto done;
    if (meas_from_sets(o, in->meas) != 0) {
        status = 2;
        goto done;
    }
    const char *dsrc = "default";
    double d = 14.0;
    const proto_param *pd = proto_trial_param(t, "PROCESSING", "MARKER DIAMETER");
    double v;
    if (pd && proto_param_double(pd, 0, &v) == 0 && v > 0 && v <= 50) {
        d = v;
        dsrc = "c3d PROCESSING:MARKER DIAMETER";
    }
    if (o->diameter > 0) {
        d = o->diameter;
        dsrc = "option --marker-diameter";
    }
    in->marker_diameter = d;

    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = calib_static(in, &s, rep, &err);
    if (rc == SOLVER_EMISSING && rep->missing[0]) {
        bool output = o->use_outputs && cli_is_output_name(rep->missing);
        const char *what = output ? "Vicon output" : "marker";
        if (rep->missing_empty)
            fprintf(stderr, "bonecap: %s %s missing from every frame of %s %ld:%ld\n", what,
                    rep->missing, base_name(o->trial), fa, fb);
        else
            fprintf(stderr, "bonecap: %s %s is not in %s%s\n", what, rep->missing,
                    base_name(o->trial), output ? " (needed by --use-model-outputs)" : "");
        goto done;
    }
    if (rc != 0) {
        fprintf(stderr, "bonecap: %s: calibration failed: %s%s%s\n", o->trial,
                err.path[0] ? err.path : "", err.path[0] ? ": " : "",
                err.msg[0] ? err.msg : solver_strerror(rc));
        goto done;
    }
    json_t *frames = json_pack("[I,I]", (json_int_t)fa, (json_int_t)fb);
    if (annotate(s, "trial", json_string(base_name(o->trial)), "frames", frames) != 0 ||
        annotate(s, "marker_diameter_source", json_string(dsrc), NULL, NULL) != 0) {
        fprintf(stderr, "bonecap: out of memory\n");
        goto done;
    }
    if (!o->quiet) {
        fprintf(stderr, "%s frames %ld:%ld (%zu averaged)\n", base_name(o->trial), fa, fb,
                i1 - i0 + 1);
        print_report(s, rep, d);
    }
    if (cli_save_subject(o->out, s) != 0)
        goto done;
    if (!o->quiet)
        fprintf(stderr, "wrote %s\n", o->out);
    status = 0;
done:
    solver_subject_free(s);
    solver_subject_free(model);
    cli_static_input_fini(&si);
    proto_trial_free(t);
    free(rep);
    return status;
}

/* Medial markers that the generic model assigns without looking. */
static const struct {
    const char *marker, *bone;
} generic_assign[] = {
    {"LKNEin", "femur_l"}, {"RKNEin", "femur_r"}, {"LMKNE", "femur_l"}, {"RMKNE", "femur_r"},
    {"LANKin", "tibia_l"}, {"RANKin", "tibia_r"}, {"LMMAL", "tibia_l"}, {"RMMAL", "tibia_r"},
};

static int run_generic(const cal_opts *o)
{
    enum { CAP = 64 };
    calib_point pts[CAP];
    calib_input in;
    calib_input_init(&in);
    double d = o->diameter > 0 ? o->diameter : 14.0;
    int n = calib_generic_markers(o->height, d, pts, CAP, in.meas);
    if (n < 0) {
        fprintf(stderr, "bonecap: generic markers: %s\n", solver_strerror(n));
        return 1;
    }
    in.markers = pts;
    in.nmarkers = (size_t)n;
    in.marker_diameter = d;
    in.name = "generic adult";
    solver_subject *s = NULL;
    calib_report *rep = calloc(1, sizeof *rep);
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = rep ? calib_static(&in, &s, rep, &err) : SOLVER_ENOMEM;
    if (rc != 0) {
        fprintf(stderr, "bonecap: generic model: %s\n", err.msg[0] ? err.msg : solver_strerror(rc));
        free(rep);
        return 1;
    }
    size_t na = sizeof generic_assign / sizeof *generic_assign;
    s->assign = calloc(na, sizeof *s->assign);
    int status = 1;
    if (!s->assign)
        goto done;
    for (size_t i = 0; i < na; i++) {
        snprintf(s->assign[i].marker, sizeof s->assign[i].marker, "%s", generic_assign[i].marker);
        s->assign[i].bone = solver_subject_bone_find(s, generic_assign[i].bone);
    }
    s->nassign = na;
    char cmd[128];
    snprintf(cmd, sizeof cmd, "bonecap calibrate generic --height %.0f --marker-diameter %.3g",
             o->height, d);
    if (annotate(s, "generator", json_string(cmd), "height", json_real(o->height)) != 0 ||
        solver_subject_finish(s, &err) != 0)
        goto done;
    if (!o->quiet)
        print_report(s, rep, d);
    if (cli_save_subject(o->out, s) != 0)
        goto done;
    status = 0;
done:
    solver_subject_free(s);
    free(rep);
    return status;
}

int cmd_calibrate(int argc, char **argv)
{
    /* The MRI workflow's verbs have options of their own. */
    if (argc >= 2 && !strcmp(argv[1], "mri"))
        return calib_mri_main(argc - 1, argv + 1);
    if (argc >= 2 && !strcmp(argv[1], "twist"))
        return calib_twist_main(argc - 1, argv + 1);
    if (argc >= 2 && !strcmp(argv[1], "rom"))
        return calib_rom_main(argc - 1, argv + 1);
    cal_opts o;
    int rc = parse_args(argc, argv, &o);
    if (rc != 0)
        return rc == CLI_HELP ? 0 : 2;
    return !strcmp(o.verb, "generic") ? run_generic(&o) : run_static(&o);
}
