/* oneeuro.h - the One Euro filter (Casiez, Roussel and Vogel, CHI 2012)
 * for bone poses: a position and a rotation per bone, each smoothed by a
 * first-order low-pass whose cut-off rises with the speed, so a bone at rest
 * is smoothed hard (jitter removed) and a moving bone follows with little
 * lag.
 *
 * DESIGN. For a sample x at time t, dt after the previous one:
 *
 *   alpha(fc) = 1 / (1 + 1 / (2 pi fc dt))     smoothing factor of cut-off fc
 *   dx        = (x - x_prev_out) / dt          raw speed
 *   dx_out    = dx_prev_out + alpha(d_cutoff) (dx - dx_prev_out)
 *   fc        = min_cutoff + beta |dx_out|
 *   x_out     = x_prev_out + alpha(fc) (x - x_prev_out)
 *
 * The position p (mm) uses the speed vector's norm (mm/s) for the cut-off,
 * the same alpha for the three components. The rotation q is filtered on
 * the sphere through the log map relative to the previous output: the step
 * d = q * conj(q_prev_out) is taken in the hemisphere w >= 0 (so q and -q
 * are the same input and the output never flips), its rotation vector
 * v = 2 log(d) (rad) divided by dt is the raw angular velocity (world
 * frame) that is low-passed with d_cutoff like dx, its norm in deg/s drives
 * fc = rot_min_cutoff + rot_beta |w_out|, and the output is
 * exp(alpha v / 2) * q_prev_out (the slerp from the previous output towards
 * the sample by alpha), renormalised and returned with w >= 0.
 *
 * Gaps. The first sample, a sample marked lost, a time step <= 0, not
 * finite or over max_dt_s, and a non-finite sample reset the bone: a lost
 * sample is passed through unchanged and leaves the bone unprimed, and the
 * next good sample starts the filter afresh at its own value (so a bone is
 * never smoothed across a loss). Predicted samples (the solver's gap
 * filling) are filtered like tracked ones; the caller keeps the state flag.
 *
 * Pure: caller storage, no allocation, no globals; any thread on its own
 * state. The same inputs give the same bits.
 */
#ifndef BONECAP_SOLVER_ONEEURO_H
#define BONECAP_SOLVER_ONEEURO_H

#include <stdbool.h>
#include <stddef.h>

typedef struct solver_oneeuro_params {
    double min_cutoff_hz;     /* position cut-off at rest, Hz, > 0 */
    double beta;              /* position: Hz added per mm/s of speed, >= 0 */
    double d_cutoff_hz;       /* cut-off of both speed estimates, Hz, > 0 */
    double rot_min_cutoff_hz; /* rotation cut-off at rest, Hz, > 0 */
    double rot_beta;          /* rotation: Hz added per deg/s, >= 0 */
    double max_dt_s;          /* a longer step between samples resets, > 0 */
} solver_oneeuro_params;

/* The documented defaults: min_cutoff_hz 1.0, beta 0.007, d_cutoff_hz 1.0,
 * rot_min_cutoff_hz 1.0, rot_beta 0.02, max_dt_s 0.25. */
void solver_oneeuro_params_default(solver_oneeuro_params *p);

/* SOLVER_OK, or SOLVER_EINVAL when a value is out of its range (not finite,
 * a cut-off <= 0 or over 1e6 Hz, a beta < 0 or over 1e6, max_dt_s <= 0 or
 * over 3600). why (optional) gets the field's name. */
int solver_oneeuro_params_check(const solver_oneeuro_params *p, const char **why);

/* One bone's state. Open so callers can preallocate arrays of it; treat
 * the fields as private. */
typedef struct solver_oneeuro_bone {
    bool primed; /* false: the next sample starts the filter */
    double t;    /* time of the last sample, s */
    double p[3]; /* last output position */
    double v[3]; /* filtered velocity, mm/s */
    double q[4]; /* last output rotation (x, y, z, w), unit */
    double w[3]; /* filtered angular velocity, rad/s, world frame */
} solver_oneeuro_bone;

/* Unprimes n bones (the next sample of each starts afresh). */
void solver_oneeuro_reset(solver_oneeuro_bone *s, size_t n);

/* Filters one sample taken at t_s (seconds, increasing): position p (mm)
 * and rotation q (x, y, z, w; any norm > 0, either sign) into p_out and
 * q_out (unit, w >= 0). lost: the sample is passed through (q normalised)
 * and the bone is reset. p_out/q_out may alias p/q. Never allocates.
 * Returns true when the output is filtered, false when it is the sample
 * itself (first sample, reset, lost). */
bool solver_oneeuro_step(solver_oneeuro_bone *s, const solver_oneeuro_params *prm, double t_s,
                         const double p[3], const double q[4], bool lost, double p_out[3],
                         double q_out[4]);

#endif
