/* static_input.c - a static trial reduced to the input of calib_static(). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <strings.h>

#include "clients/static_input.h"

bool cli_is_output_name(const char *n)
{
    static const char *const seg[] = {"PEL", "LFE", "RFE", "LTI", "RTI", "LFO", "RFO",
                                      "LTO", "RTO", "HED", "TRX", "LCL", "RCL", "LHU",
                                      "RHU", "LRA", "RRA", "LHN", "RHN"};
    if (strlen(n) == 4 && strchr("OALP", n[3]))
        for (size_t i = 0; i < sizeof seg / sizeof *seg; i++)
            if (!strncmp(n, seg[i], 3))
                return true;
    if (n[0] == '*' || n[0] == '#' || !n[0])
        return true;
    static const char *const words[] = {"Angle",        "Force",  "Moment", "Power",
                                        "CentreOfMass", "Center", "Centre", "GRF"};
    for (size_t i = 0; i < sizeof words / sizeof *words; i++)
        if (strstr(n, words[i]))
            return true;
    size_t len = strlen(n);
    if (len >= 3 && !strcmp(n + len - 2, "JC"))
        return true; /* LHJC, RKJC ... */
    return false;
}

/* Subject whose points are used: opt, SUBJECTS:NAMES, else a label prefix. */
static void pick_subject(const proto_trial *t, const char *opt, char *name, size_t size,
                         char *prefix, size_t psize)
{
    name[0] = prefix[0] = 0;
    const proto_param *p = proto_trial_param(t, "SUBJECTS", "NAMES");
    if (p)
        proto_param_string(p, 0, name, size);
    for (size_t i = 0; i < t->npoints && !prefix[0]; i++)
        if (t->subjects[i][0] && (!name[0] || !strcmp(t->subjects[i], name)))
            snprintf(prefix, psize, "%s", t->subjects[i]);
    if (!name[0] && prefix[0])
        snprintf(name, size, "%s", prefix);
    if (opt)
        snprintf(name, size, "%s", opt);
}

static void mean_point(const proto_trial *t, size_t p, size_t i0, size_t i1, double out[3])
{
    double s[3] = {0, 0, 0};
    size_t n = 0;
    for (size_t f = i0; f <= i1 && f < t->nframes; f++) {
        const float *x = proto_trial_xyz(t, f, p);
        if (isfinite(x[0]) && isfinite(x[1]) && isfinite(x[2])) {
            s[0] += x[0];
            s[1] += x[1];
            s[2] += x[2];
            n++;
        }
    }
    for (int k = 0; k < 3; k++)
        out[k] = n ? s[k] / (double)n : NAN;
}

/* Measurements from the C3D PROCESSING group (zeros are absent). */
static void meas_from_trial(const proto_trial *t, calib_meas *m)
{
    for (size_t i = 0; i < t->nparams; i++) {
        const proto_param *p = &t->params[i];
        if (strcasecmp(p->group, "PROCESSING") || p->type == PROTO_PARAM_CHAR)
            continue;
        int id = calib_meas_find(p->name);
        double v;
        if (id < 0 || proto_param_double(p, 0, &v) != 0 || !isfinite(v) || v == 0)
            continue;
        m[id].value = v;
        snprintf(m[id].source, sizeof m[id].source, "c3d PROCESSING:%s", p->name);
    }
}

int cli_static_input_init(cli_static_input *si, const proto_trial *t, size_t i0, size_t i1,
                          const char *name, bool use_outputs)
{
    memset(si, 0, sizeof *si);
    calib_input_init(&si->in);
    pick_subject(t, name, si->name, sizeof si->name, si->prefix, sizeof si->prefix);
    si->markers = calloc(t->npoints ? t->npoints : 1, sizeof *si->markers);
    si->outputs = calloc(t->npoints ? t->npoints : 1, sizeof *si->outputs);
    if (!si->markers || !si->outputs)
        return -1;
    calib_point *pts = si->markers, *outs = si->outputs;
    size_t npts = 0, nouts = 0;
    for (size_t p = 0; p < t->npoints; p++) {
        if (si->prefix[0] && strcmp(t->subjects[p], si->prefix))
            continue; /* another subject's point */
        const char *n = t->names[p];
        proto_point_kind k = t->kinds[p];
        if (k == PROTO_POINT_MODELED || (k == PROTO_POINT_MARKER && cli_is_output_name(n))) {
            snprintf(outs[nouts].name, sizeof outs[nouts].name, "%s", n);
            mean_point(t, p, i0, i1, outs[nouts].p);
            nouts++;
        } else if (k == PROTO_POINT_MARKER) {
            bool dup = false;
            for (size_t q = 0; q < npts; q++)
                dup |= !strcasecmp(pts[q].name, n);
            if (dup || strlen(n) >= SOLVER_NAME_MAX)
                continue;
            snprintf(pts[npts].name, sizeof pts[npts].name, "%s", n);
            mean_point(t, p, i0, i1, pts[npts].p);
            npts++;
        }
    }
    si->in.markers = pts;
    si->in.nmarkers = npts;
    si->in.outputs = outs;
    si->in.noutputs = nouts;
    si->in.name = si->name;
    si->in.use_model_outputs = use_outputs;
    meas_from_trial(t, si->in.meas);
    return 0;
}

void cli_static_input_fini(cli_static_input *si)
{
    if (!si)
        return;
    free(si->markers);
    free(si->outputs);
    si->markers = si->outputs = NULL;
    si->in.markers = si->in.outputs = NULL;
    si->in.nmarkers = si->in.noutputs = 0;
}
