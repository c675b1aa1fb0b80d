/* oneeuro.c - One Euro filter for bone poses (oneeuro.h has the design). */
#include <math.h>
#include <string.h>

#include "solver/oneeuro.h"
#include "solver/subject.h" /* SOLVER_OK, SOLVER_EINVAL */

#define OE_PI 3.14159265358979323846

void solver_oneeuro_params_default(solver_oneeuro_params *p)
{
    p->min_cutoff_hz = 1.0;
    p->beta = 0.007;
    p->d_cutoff_hz = 1.0;
    p->rot_min_cutoff_hz = 1.0;
    p->rot_beta = 0.02;
    p->max_dt_s = 0.25;
}

static bool in_range(double v, double lo_excl, double hi, bool lo_incl)
{
    if (!isfinite(v) || v > hi)
        return false;
    return lo_incl ? v >= lo_excl : v > lo_excl;
}

int solver_oneeuro_params_check(const solver_oneeuro_params *p, const char **why)
{
    const char *bad = NULL;
    if (!p)
        bad = "params";
    else if (!in_range(p->min_cutoff_hz, 0, 1e6, false))
        bad = "min_cutoff_hz";
    else if (!in_range(p->beta, 0, 1e6, true))
        bad = "beta";
    else if (!in_range(p->d_cutoff_hz, 0, 1e6, false))
        bad = "d_cutoff_hz";
    else if (!in_range(p->rot_min_cutoff_hz, 0, 1e6, false))
        bad = "rot_min_cutoff_hz";
    else if (!in_range(p->rot_beta, 0, 1e6, true))
        bad = "rot_beta";
    else if (!in_range(p->max_dt_s, 0, 3600, false))
        bad = "max_dt_s";
    if (!bad)
        return SOLVER_OK;
    if (why)
        *why = bad;
    return SOLVER_EINVAL;
}

void solver_oneeuro_reset(solver_oneeuro_bone *s, size_t n)
{
    for (size_t i = 0; i < n; i++)
        s[i].primed = false;
}

/* Smoothing factor of a first-order low-pass with cut-off fc at step dt. */
static double alpha(double fc, double dt)
{
    double tau = 1.0 / (2.0 * OE_PI * fc);
    return 1.0 / (1.0 + tau / dt);
}

static double norm3(const double v[3]) { return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }

/* a * b, Hamilton product, (x, y, z, w). o may alias neither. */
static void qmul(double o[4], const double a[4], const double b[4])
{
    o[0] = a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1];
    o[1] = a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0];
    o[2] = a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3];
    o[3] = a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2];
}

/* q / |q| with w >= 0 into o; false when |q| is 0 or not finite. */
static bool qcanon(double o[4], const double q[4])
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!(n > 0) || !isfinite(n))
        return false;
    double s = (q[3] < 0 ? -1.0 : 1.0) / n;
    for (int i = 0; i < 4; i++)
        o[i] = q[i] * s;
    return true;
}

/* Rotation vector (rad) of the unit quaternion d with w >= 0: 2 log(d). */
static void qlog2(double v[3], const double d[4])
{
    double s = norm3(d);
    double ang = 2.0 * atan2(s, d[3]); /* in [0, pi] since w >= 0 */
    /* ang / s -> 2 as s -> 0 (first order), which keeps tiny steps exact */
    double k = s > 1e-12 ? ang / s : 2.0;
    for (int i = 0; i < 3; i++)
        v[i] = d[i] * k;
}

/* exp(v / 2) for a rotation vector v (rad): the unit quaternion. */
static void qexp2(double d[4], const double v[3])
{
    double ang = norm3(v);
    double h = 0.5 * ang;
    double k = ang > 1e-12 ? sin(h) / ang : 0.5;
    for (int i = 0; i < 3; i++)
        d[i] = v[i] * k;
    d[3] = cos(h);
}

static bool finite3(const double v[3])
{
    return isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2]);
}

/* Starts the bone at the sample (p, qc: canonical). */
static void prime(solver_oneeuro_bone *s, double t, const double p[3], const double qc[4])
{
    s->primed = true;
    s->t = t;
    memcpy(s->p, p, sizeof s->p);
    memcpy(s->q, qc, sizeof s->q);
    memset(s->v, 0, sizeof s->v);
    memset(s->w, 0, sizeof s->w);
}

static void filter_position(solver_oneeuro_bone *s, const solver_oneeuro_params *prm, double dt,
                            const double p[3])
{
    double ad = alpha(prm->d_cutoff_hz, dt);
    for (int i = 0; i < 3; i++) {
        double raw = (p[i] - s->p[i]) / dt;
        s->v[i] += ad * (raw - s->v[i]);
    }
    double a = alpha(prm->min_cutoff_hz + prm->beta * norm3(s->v), dt);
    for (int i = 0; i < 3; i++)
        s->p[i] += a * (p[i] - s->p[i]);
}

static void filter_rotation(solver_oneeuro_bone *s, const solver_oneeuro_params *prm, double dt,
                            const double qc[4])
{
    /* the step from the last output to the sample, in the short hemisphere */
    double inv[4] = {-s->q[0], -s->q[1], -s->q[2], s->q[3]}, d[4], v[3];
    qmul(d, qc, inv);
    if (d[3] < 0)
        for (int i = 0; i < 4; i++)
            d[i] = -d[i];
    qlog2(v, d);
    double ad = alpha(prm->d_cutoff_hz, dt);
    for (int i = 0; i < 3; i++)
        s->w[i] += ad * (v[i] / dt - s->w[i]);
    double deg_s = norm3(s->w) * (180.0 / OE_PI);
    double a = alpha(prm->rot_min_cutoff_hz + prm->rot_beta * deg_s, dt);
    double part[3] = {v[0] * a, v[1] * a, v[2] * a}, e[4], out[4];
    qexp2(e, part);
    qmul(out, e, s->q);
    if (!qcanon(s->q, out)) /* cannot happen for unit inputs; keep the last */
        return;
}

bool solver_oneeuro_step(solver_oneeuro_bone *s, const solver_oneeuro_params *prm, double t_s,
                         const double p[3], const double q[4], bool lost, double p_out[3],
                         double q_out[4])
{
    double pc[3] = {p[0], p[1], p[2]}, qc[4];
    bool good = qcanon(qc, q) && finite3(pc) && isfinite(t_s);
    if (!good)
        memcpy(qc, q, sizeof qc);
    if (lost || !good) {
        s->primed = false;
        memcpy(p_out, pc, sizeof pc);
        memcpy(q_out, qc, sizeof qc);
        return false;
    }
    double dt = t_s - s->t;
    if (!s->primed || !(dt > 0) || dt > prm->max_dt_s) {
        prime(s, t_s, pc, qc);
        memcpy(p_out, pc, sizeof pc);
        memcpy(q_out, qc, sizeof qc);
        return false;
    }
    s->t = t_s;
    filter_position(s, prm, dt, pc);
    filter_rotation(s, prm, dt, qc);
    memcpy(p_out, s->p, sizeof s->p);
    memcpy(q_out, s->q, sizeof s->q);
    return true;
}
