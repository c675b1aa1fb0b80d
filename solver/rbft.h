/* rbft.h - fitting a generic bone to a subject's bone by a 3-D radial basis
 * function transform (the study's section 6), and the similarity (Umeyama)
 * alignment it starts from.
 *
 * W(p) = M p + b + sum_i a_i g(|p - p_i|),  g(r) = exp(-r^2 / (2 sigma^2)),
 * with W(p_i) = p'_i at the n feature points (exactly when lambda = 0, as a
 * smoothing fit when lambda > 0) and the side conditions sum_i a_i = 0 and
 * sum_i a_i p_i^T = 0, which make the affine part M, b exactly the best
 * affine map and the system [G + lambda I, P; P^T, 0] [a; c] = [p'; 0]
 * (G_ij = g(|p_i - p_j|), P = [p_i^T 1]) solvable whenever the p_i are
 * distinct and not coplanar. docs/mri.md has the maths and options.
 *
 * Units: any length unit, the same for every input (bonecap uses mm); sigma
 * is in that unit. Pure: no I/O, no globals, no threads; the same input gives
 * the same bits. Fitting allocates (it is not per frame); a fitted
 * solver_rbf is immutable, so any thread may apply it. */
#ifndef BONECAP_SOLVER_RBFT_H
#define BONECAP_SOLVER_RBFT_H

#include <stddef.h>

#include "solver/meshdist.h"
#include "solver/subject.h" /* solver_error */

typedef struct solver_rbf solver_rbf; /* the fitted W */

/* Fits W with W(src_i) = dst_i. Borrows src and dst (n x 3, row-major);
 * sigma > 0, lambda >= 0 (0: exact interpolation). Writes *out (free with
 * solver_rbf_free) only on success; err (may be NULL) gets the first error.
 * Returns SOLVER_OK; SOLVER_EINVAL (n < 4, a non-finite coordinate, sigma
 * <= 0, lambda < 0); SOLVER_ESINGULAR (two feature points coincide, all
 * lie in one plane or on one line so the affine part is undetermined, or the
 * system is numerically singular: sigma far larger than the point spacing
 * with lambda = 0); SOLVER_ENOMEM. */
int solver_rbf_fit(const double *src, const double *dst, size_t n, double sigma, double lambda,
                   solver_rbf **out, solver_error *err);

/* out = W(p). out may alias p. Centres farther than a cut-off radius are
 * skipped; the cut-off is chosen per fit so that skipping changes W by less
 * than 1e-9 length units. */
void solver_rbf_apply(const solver_rbf *w, const double p[3], double out[3]);

/* Applies W to every vertex of m in place. */
void solver_rbf_apply_mesh(const solver_rbf *w, solver_mesh *m);

void solver_rbf_free(solver_rbf *w); /* accepts NULL */

/* Accessors of a fitted W: the number of centres, sigma, and the affine
 * part (M row-major, b) in the caller's coordinates. */
size_t solver_rbf_count(const solver_rbf *w);
double solver_rbf_sigma(const solver_rbf *w);
void solver_rbf_affine(const solver_rbf *w, double M[9], double b[3]);

/* Similarity (Umeyama): dst ~ s R src + t in the weighted least-squares
 * sense, weights w optional (NULL = 1, else >= 0 with a positive sum); the
 * scale is fixed to 1 when with_scale is 0. R is a proper rotation
 * (row-major). Borrows src, dst, w (n x 3 / n); writes R, s, t only on
 * success. Returns SOLVER_OK, SOLVER_EINVAL (n < 3, a NULL pointer, bad
 * weights or coordinates) or SOLVER_ESINGULAR (the weighted points are
 * coincident or collinear, so the rotation about their line is free). */
int solver_similarity(const double *src, const double *dst, const double *w, size_t n,
                      int with_scale, double R[9], double *s, double t[3]);

typedef struct solver_rbft_opts {
    double sigma;      /* Gaussian width; <= 0: automatic, 2.5 times the mean
                       nearest-neighbour spacing of the feature points, and at
                       least 8% of the generic's bounding-box diagonal, both in
                       the generic's coordinates (where the Gaussians live) */
    double lambda;     /* regularisation (0 = exact interpolation); < 0:
                       automatic, 0 with landmarks, 0.001 for the automatic
                       pairing (closest-point pairs are noisy) */
    size_t npoints;    /* feature points for the automatic pairing (default 500) */
    int iterations;    /* pairing/fit rounds (default 10) */
    int with_scale;    /* similarity with scale in the initial alignment (default 1) */
    int use_prior;     /* 1: start the alignment from prior_R instead of the
                       principal-axis sign flips (default 0) */
    double prior_R[9]; /* orientation prior, generic -> target, row-major
                          proper rotation (read when use_prior) */
    double prior_tol;  /* with the prior: fits whose symmetric ICP distance
                          is within this fraction of the best one count as
                          good, and the good one closest to the prior wins
                          (default 0.1) */
} solver_rbft_opts;

/* Defaults: sigma 0 (automatic), lambda -1 (automatic), npoints 500,
 * iterations 10, with_scale 1, use_prior 0, prior_R identity, prior_tol 0.1. */
void solver_rbft_opts_init(solver_rbft_opts *o);

typedef struct solver_rbft_report {
    double R[9], scale, t[3];        /* initial similarity, generic -> target */
    double feature_rms, feature_max; /* |W(p_i) - p'_i| at the feature points */
    solver_dist_stats before, after; /* generic (aligned) / warped vertices -> target surface */
    solver_dist_stats before_back, after_back; /* target vertices -> aligned / warped generic */
    double sym_mean;                           /* (after.mean + after_back.mean) / 2 */
    double sym_max;       /* max(after.max, after_back.max): the Hausdorff distance */
    double prior_deg;     /* angle of R from prior_R (with use_prior; else 0) */
    int iterations;       /* pairing/fit rounds run (0 with landmarks) */
    double sigma, lambda; /* the values used (after the automatic rules) */
    size_t nfeatures;     /* feature points of the final fit */
} solver_rbft_report;

/* Fits the generic bone to the target surface.
 *
 * landmarks: optional nlm x 3 generic / target pairs (NULL, 0 = automatic).
 * With landmarks, W is fitted on them (exact unless lambda > 0) and the
 * reported similarity is the landmarks' Umeyama fit (the prior is unused).
 * Without, first the alignment: principal axes and ICP with scale, trying the
 * four proper sign flips of the principal axes and keeping the best; or, with
 * o->use_prior, from o->prior_R: the generic's centroid on the target's, the
 * scale from the variances, ICP from the prior and from the prior turned by
 * 30 degrees either way about each of its axes, keeping, among the starts
 * that end within prior_tol of the best distance, the one whose rotation is
 * closest to the prior. Then for o->iterations rounds: sample npoints feature
 * points spread over the generic (farthest-point sampling), pair each with
 * the closest point of the target surface and, symmetrically, each of npoints
 * target samples with the closest point of the warped generic (its
 * displacement is credited to the nearest feature point, so thin parts of the
 * target are not missed), and fit W on the averaged pairs.
 *
 * W maps ORIGINAL generic coordinates to target coordinates (it includes the
 * similarity), so callers can warp other points of the generic bone (joint
 * centres, its origin) with solver_rbf_apply(). Borrows generic, target, the
 * landmarks and o (NULL = defaults). The report measures both ways: the
 * generic's vertices to the target (before, after) and the target's vertices
 * to the generic (before_back, after_back), since a warped bone covering only
 * part of the target has a small one-sided figure. Writes, only on success: *w (may be
 * NULL: not returned), *warped (may be NULL; a new copy of generic with W
 * applied to every vertex, free with solver_mesh_free), *rep (may be NULL).
 * Returns SOLVER_OK, SOLVER_EINVAL (a mesh without triangles or with fewer
 * than 4 vertices, bad options, bad landmarks), SOLVER_ESINGULAR (see
 * solver_rbf_fit; degenerate meshes), SOLVER_ENOMEM; err names the cause. */
int solver_rbft(const solver_mesh *generic, const solver_mesh *target, const double *lm_generic,
                const double *lm_target, size_t nlm, const solver_rbft_opts *o, solver_rbf **w,
                solver_mesh **warped, solver_rbft_report *rep, solver_error *err);

#endif
