/* global.c - whole-body solver mode (global.h, docs/global.md).
 *
 * DESIGN. solver_global_new() numbers the joint coordinates bone by bone
 * (parents first, so every ancestor's coordinates come before a bone's own)
 * and stores, per bone, the list of coordinates on its path from the root:
 * a marker on bone b depends on exactly those. It allocates every buffer a
 * frame needs (state, a saved copy for rejected steps, the normal matrix,
 * residuals, history), so solver_global_solve() never allocates.
 *
 * State: per bone the joint rotation J (a quaternion for free and ball
 * joints; angles for hinge and universal joints, J rebuilt from them) and
 * the root's origin. Forward kinematics, parents first:
 *     R_b = R_parent rest_rel J_b,   p_b = p_parent + R_parent joint_in_parent
 * (the root: R = rest_R J, p = its origin), so every child origin is on its
 * parent's joint centre. Each coordinate k turns its bone (and everything
 * below) about a world axis w_k through the bone's origin o_k, or (root
 * translations) moves it along a world axis; a marker at x therefore has the
 * analytic derivative dx/dq_k = w_k x (x - o_k), or w_k. Rotations of free and
 * ball joints are parameterised by increments about the bone's current local
 * axes (J <- J exp(d)), whose world axes are the columns of R_b; a hinge
 * turns about R_b a; a universal joint's first angle about R_parent rest_rel
 * a0, its second about R_b a1.
 *
 * Each iteration re-weights the residuals r_m = x_m - y_m with the Cauchy
 * weights 1 / (1 + |r|^2/c^2) (IRLS for the loss c^2/2 log(1 + |r|^2/c^2)),
 * forms J^T W J and J^T W r over the visible markers, and solves
 * (H + lambda diag(H) + eps I) d = -g by Cholesky; the step is applied,
 * projected onto the ranges of motion, and kept only when the robust cost
 * drops (then lambda shrinks; else it grows and the step is retried).
 * Coordinates no visible marker depends on have zero columns, so the
 * damping leaves them where prediction put them.
 */
#include "solver/global.h"
#include "solver/select.h"
#include "solver/vecmath.h"

#include <stdbool.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* Largest rotation (rad) a prediction may extrapolate (as the local mode). */
#define GLOBAL_PREDICT_MAX_ANGLE (0.5 * M_PI)
/* Cold start: at least this many iterations, the first GLOBAL_COLD_PLAIN
 * unweighted (the Cauchy loss alone holds outliers: nothing is known yet
 * to reject them against). */
#define GLOBAL_COLD_ITER 40
#define GLOBAL_COLD_PLAIN 5
/* Iterations of each proximal-to-distal stage of a cold start. */
#define GLOBAL_COLD_STAGE 6
/* A marker farther than GLOBAL_REJECT robust scales from the skeleton gets
 * no weight at all (a swapped or mislabelled marker whose bone has nothing
 * else to hold it would still creep towards it under the Cauchy weight
 * alone): in a warm frame from the start (the prediction is close), after a
 * cold start from this many robust iterations on. */
#define GLOBAL_REJECT_ITER 2
#define GLOBAL_REJECT 4.0
#define GLOBAL_REJECT_MED 4.0
/* A marker rejected this many frames in a row is taken again, unweighted
 * (plain least squares) until it agrees: persistent disagreement means the
 * skeleton, not the label, is wrong, and the flat tail of the Cauchy loss
 * would pull the skeleton back too slowly. */
#define GLOBAL_READMIT 3
/* An accepted step that lowers the cost by less than this fraction ends the
 * frame's iterations. 1e-3: with the hinges bounded (active_set) the real
 * trial then stops at 6.8 iterations a frame instead of 9.5 for +0.75 mm
 * marker residual and the same accuracy (docs/global.md, fourth round);
 * without the bounded hinges the same stop cost +3.3 mm. */
#define GLOBAL_REL_GAIN 1e-3
/* Largest rotation (rad) of any coordinate in one step. */
#define GLOBAL_MAX_ROT_STEP 0.2
/* Rejected steps in a row before an iteration gives up. */
#define GLOBAL_MAX_REJECT 6
/* Re-initialisation of a warm frame: a bone whose own markers end farther
 * than GLOBAL_REINIT_C robust scales (RMS) from the skeleton is refitted
 * from its markers and the frame solved again; its joint centre weighs
 * GLOBAL_REINIT_JOINT_W markers in that fit. */
#define GLOBAL_REINIT_C 1.5
#define GLOBAL_REINIT_JOINT_W 10.0
#define GLOBAL_REINIT_PERSIST 2
/* ... and more than this many times its own running level (an exponential
 * mean over frames, weight GLOBAL_LEVEL_RATE for the newest). */
#define GLOBAL_REINIT_JUMP 2.0
#define GLOBAL_LEVEL_RATE 0.05
/* A tracked bone whose own markers end farther than this many robust
 * scales (RMS) from the skeleton gives no velocity for prediction. */
#define GLOBAL_HIST_TRUST 4.0
/* Sliding joints (a bone with an anchor marker, subject.h): the joint
 * centre may move up to GLOBAL_SLIDE_MM along each of its parent's axes,
 * held by a spring costing GLOBAL_SLIDE_K / 2 |s|^2 (marker-weight units:
 * a 10 mm slide costs as much as a marker sqrt(GLOBAL_SLIDE_K) * 10 mm off). */
#define GLOBAL_SLIDE_MM 30.0
#define GLOBAL_SLIDE_K 0.1
/* Damping bounds (relative to the diagonal). */
#define GLOBAL_LAMBDA_MIN 1e-9
#define GLOBAL_LAMBDA_MAX 1e8
/* A hinge within this of its bound (rad) is on it (active_set). */
#define GLOBAL_BOUND_EPS 1e-9

typedef struct gbone {
    solver_joint_type type;
    int c0, nc;          /* first coordinate, count */
    double a0[3], a1[3]; /* hinge / universal axes, bone-local */
    int nr;              /* ranges (rad) on the rotational coordinates */
    double lo[3], hi[3];
    bool has_markers; /* some marker of the subject lies in its subtree */
    int cs;           /* sliding joint: first of its 3 slide coordinates, else -1 */
} gbone;

typedef struct ghist {
    int n; /* tracked snapshots stored, 0..2; [1] newest */
    double t[2];
    double q[2][4]; /* joint quaternion (free, ball) */
    double a[2][2]; /* angles (hinge, universal) */
    double p[2][3]; /* root origin */
    bool stale;     /* [1] is untrusted: the next snapshot replaces it */
} ghist;

struct solver_global {
    const solver_subject *subj; /* borrowed */
    const double *mpos;         /* [nm][3] bone-local marker positions, borrowed */
    solver_global_opts o;
    size_t nb, nm, nc;
    gbone *gb;
    double *rel_R; /* [nb][9] rest rotation relative to the parent (root: rest_R) */

    /* Coordinates of bone b's path from the root: chidx[chstart[b]..+chcount[b]). */
    int *chstart, *chcount, *chidx;
    int *cbone; /* [nc] bone of coordinate k */
    int *depth; /* [nb] 0 for the root, parent's + 1 */
    /* Per coordinate i: the coordinates before it on its bone's path (anc),
     * ascending. */
    int *ancstart, *anccount, *anc;
    int maxdepth;
    int stage; /* coordinates of bones deeper than this are held (cold start) */

    /* State (current) and its saved copy (the last accepted point). */
    double *jq, *jq_s;   /* [nb][4] */
    double *ang, *ang_s; /* [nb][2] */
    double rootp[3], rootp_s[3];
    double *sl, *sl_s, *sl_w; /* [nb][3] joint slide (parent frame, mm) */
    int *anch;                /* [nm] bone whose slide marker m rides, -1 */
    bool *trans;              /* [nc] translational coordinate */
    bool *hold;               /* [nc] held this iteration (active_set) */

    /* Forward kinematics of the current state. */
    double *R, *p; /* [nb][9], [nb][3] */
    double *ax;    /* [nc][3] world axis of coordinate k */

    /* Per frame. */
    int *vis; /* visible marker indices */
    size_t nvis;
    int *subvis;            /* [nb] visible markers in bone b's subtree */
    bool *pred;             /* [nb] coordinates predicted this frame */
    bool *cut;              /* [nm] marker rejected this iteration */
    int *keep;              /* [nb] markers not rejected in bone b's subtree */
    double *e2s;            /* [nm] squared residuals, scratch for the median */
    int *ncut;              /* [nm] consecutive frames the marker ended rejected */
    double *res;            /* [nm][3] residuals of visible markers */
    double *wr;             /* [nm] robust weights */
    double *H, *A, *gv, *d; /* nc*nc, nc*nc, nc, nc */
    double *mom;            /* [nb][MOM_N] composite marker moments */
    double *sw, *sv;        /* [nc][3] motion axes of the coordinates */

    /* Per bone output and history. */
    solver_state *st;
    double *err;
    int *used;
    ghist *hist;
    bool warm; /* a previous solution exists */
    bool have_t;
    double last_t;

    /* Re-initialisation (reinit): the warm solution kept while the
     * re-initialised one is tried. */
    double *jq_w, *ang_w, rootp_w[3];
    bool *cut_w; /* [nm] */
    bool *bad;   /* [nb] bone re-initialised this frame */
    double *mw;  /* [nm] marker weights in the fit (opts weight_cap) */
    double *lvl; /* [nb] running level of the bone's own RMS residual, mm */

    /* Prior (opts prior_mm): the predicted coordinates of a warm frame. */
    double *jq_p, *ang_p; /* [nb][4], [nb][2] */
    bool prior_on;
    double kp; /* prior_mm^2 */

    double *rwork;        /* rigid fit work */
    double *pa, *pb, *pw; /* rigid fit points, nm each */
};

void solver_global_opts_init(solver_global_opts *o)
{
    if (!o)
        return;
    o->max_iter = 8;
    o->huber_mm = 10.0;
    o->lambda0 = 1e-3;
    o->tol = 1e-6;
    o->prior_mm = 3.0;
    o->weight_cap = 3;
}

size_t solver_global_ncoords(const solver_global *g) { return g ? g->nc : 0; }

void solver_global_free(solver_global *g)
{
    if (!g)
        return;
    free(g->gb);
    free(g->rel_R);
    free(g->chstart);
    free(g->chcount);
    free(g->chidx);
    free(g->cbone);
    free(g->depth);
    free(g->ancstart);
    free(g->anccount);
    free(g->anc);
    free(g->jq);
    free(g->jq_s);
    free(g->ang);
    free(g->ang_s);
    free(g->R);
    free(g->p);
    free(g->ax);
    free(g->vis);
    free(g->subvis);
    free(g->pred);
    free(g->cut);
    free(g->keep);
    free(g->e2s);
    free(g->ncut);
    free(g->res);
    free(g->wr);
    free(g->H);
    free(g->A);
    free(g->gv);
    free(g->d);
    free(g->mom);
    free(g->sw);
    free(g->sv);
    free(g->st);
    free(g->err);
    free(g->used);
    free(g->hist);
    free(g->jq_w);
    free(g->ang_w);
    free(g->cut_w);
    free(g->bad);
    free(g->lvl);
    free(g->mw);
    free(g->sl);
    free(g->sl_s);
    free(g->sl_w);
    free(g->anch);
    free(g->trans);
    free(g->hold);
    free(g->jq_p);
    free(g->ang_p);
    free(g->rwork);
    free(g->pa);
    free(g->pb);
    free(g->pw);
    free(g);
}

/* Bone-local position of marker m this frame. */
static const double *mpos_of(const solver_global *g, size_t m)
{
    return g->mpos ? g->mpos + 3 * m : g->subj->markers[m].pos;
}

void solver_global_set_marker_positions(solver_global *g, const double *mpos)
{
    if (g)
        g->mpos = mpos;
}

static double clampd(double x, double lo, double hi) { return x < lo ? lo : x > hi ? hi : x; }

/* Rotation vector of a unit quaternion (angle in [0, pi]). */
static void quat_to_rotvec(double v[3], const double q_in[4])
{
    double q[4] = {q_in[0], q_in[1], q_in[2], q_in[3]};
    vm_quat_canon(q);
    double s = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
    if (s < 1e-12) {
        vm_set(v, 2 * q[0], 2 * q[1], 2 * q[2]);
        return;
    }
    double ang = 2 * atan2(s, q[3]);
    vm_set(v, q[0] / s * ang, q[1] / s * ang, q[2] / s * ang);
}

static void rotvec_to_quat(double q[4], const double v[3])
{
    double a = vm_norm(v);
    if (a < 1e-12) {
        q[0] = 0.5 * v[0];
        q[1] = 0.5 * v[1];
        q[2] = 0.5 * v[2];
        q[3] = 1;
        vm_quat_canon(q);
        return;
    }
    double axis[3];
    vm_scale(axis, v, 1.0 / a);
    vm_quat_axis_angle(q, axis, a);
}

/* Projects bone b's joint state onto its ranges of motion. */
static void project(solver_global *g, size_t b)
{
    const gbone *j = &g->gb[b];
    if (!j->nr)
        return;
    if (j->type == SOLVER_JOINT_HINGE || j->type == SOLVER_JOINT_UNIVERSAL) {
        for (int k = 0; k < j->nr; k++)
            g->ang[2 * b + k] = clampd(g->ang[2 * b + k], j->lo[k], j->hi[k]);
        return;
    }
    if (j->type != SOLVER_JOINT_BALL)
        return;
    double v[3];
    quat_to_rotvec(v, g->jq + 4 * b);
    bool out = false;
    for (int k = 0; k < 3; k++) {
        double c = clampd(v[k], j->lo[k], j->hi[k]);
        out |= c != v[k];
        v[k] = c;
    }
    if (out)
        rotvec_to_quat(g->jq + 4 * b, v);
}

/* Joint rotation of bone b as a matrix. */
static void joint_mat(const solver_global *g, size_t b, double J[9])
{
    const gbone *j = &g->gb[b];
    double q[4];
    switch (j->type) {
    case SOLVER_JOINT_FREE:
    case SOLVER_JOINT_BALL: vm_quat_to_mat(J, g->jq + 4 * b); return;
    case SOLVER_JOINT_HINGE:
        vm_quat_axis_angle(q, j->a0, g->ang[2 * b]);
        vm_quat_to_mat(J, q);
        return;
    case SOLVER_JOINT_UNIVERSAL: {
        double q1[4];
        vm_quat_axis_angle(q, j->a0, g->ang[2 * b]);
        vm_quat_axis_angle(q1, j->a1, g->ang[2 * b + 1]);
        vm_quat_mul(q, q, q1);
        vm_quat_to_mat(J, q);
        return;
    }
    default: vm_mat_identity(J); return;
    }
}

/* Forward kinematics of bone b (its parent's done), with its coordinates'
 * world axes. */
static void fk_bone(solver_global *g, size_t b)
{
    const solver_subject *s = g->subj;
    {
        const gbone *j = &g->gb[b];
        const solver_bone *sb = &s->bones[b];
        double F[9], J[9], *R = g->R + 9 * b, *p = g->p + 3 * b;
        if (sb->parent < 0) {
            memcpy(F, g->rel_R + 9 * b, sizeof F);
            if (j->type == SOLVER_JOINT_FREE)
                vm_copy(p, g->rootp);
            else
                vm_copy(p, sb->rest_p);
        } else {
            const double *Rp = g->R + 9 * (size_t)sb->parent, *pp = g->p + 3 * (size_t)sb->parent;
            double o[3];
            double jc[3];
            vm_copy(jc, sb->joint_in_parent);
            if (j->cs >= 0) {
                vm_add(jc, jc, g->sl + 3 * b);
                for (int k = 0; k < 3; k++)
                    vm_mat_col(g->ax + 3 * (size_t)(j->cs + k), Rp, k);
            }
            vm_mat_mul(F, Rp, g->rel_R + 9 * b);
            vm_mat_mulv(o, Rp, jc);
            vm_add(p, pp, o);
        }
        joint_mat(g, b, J);
        vm_mat_mul(R, F, J);
        double *ax = g->ax + 3 * (size_t)j->c0;
        switch (j->type) {
        case SOLVER_JOINT_FREE:
            vm_set(ax, 1, 0, 0);
            vm_set(ax + 3, 0, 1, 0);
            vm_set(ax + 6, 0, 0, 1);
            for (int k = 0; k < 3; k++)
                vm_mat_col(ax + 9 + 3 * k, R, k);
            break;
        case SOLVER_JOINT_BALL:
            for (int k = 0; k < 3; k++)
                vm_mat_col(ax + 3 * k, R, k);
            break;
        case SOLVER_JOINT_HINGE: vm_mat_mulv(ax, R, j->a0); break;
        case SOLVER_JOINT_UNIVERSAL:
            vm_mat_mulv(ax, F, j->a0);
            vm_mat_mulv(ax + 3, R, j->a1);
            break;
        default: break;
        }
    }
}

/* Forward kinematics of the current state, parents first. */
static void fk(solver_global *g)
{
    for (size_t b = 0; b < g->nb; b++)
        fk_bone(g, b);
}

/* World position of marker m under the current kinematics; a sliding
 * joint's anchor marker moves with the slide. */
static void marker_world(const solver_global *g, size_t m, double x[3])
{
    size_t b = (size_t)g->subj->markers[m].bone;
    const double *R = g->R + 9 * b;
    double pos[3];
    vm_copy(pos, mpos_of(g, m));
    if (g->anch[m] >= 0)
        vm_add(pos, pos, g->sl + 3 * (size_t)g->anch[m]);
    vm_mat_mulv(x, R, pos);
    vm_add(x, x, g->p + 3 * b);
}

/* The slide springs' cost over every sliding joint; with normal, their
 * terms are added to H and g too. */
static double slide_terms(solver_global *g, bool normal)
{
    double cost = 0;
    for (size_t b = 0; b < g->nb; b++) {
        int cs = g->gb[b].cs;
        if (cs < 0)
            continue;
        for (int k = 0; k < 3; k++) {
            double e = g->sl[3 * b + (size_t)k];
            cost += 0.5 * GLOBAL_SLIDE_K * e * e;
            if (normal) {
                size_t i = (size_t)(cs + k);
                g->H[i * g->nc + i] += GLOBAL_SLIDE_K;
                g->gv[i] += GLOBAL_SLIDE_K * e;
            }
        }
    }
    return cost;
}

/* Deviation e of bone b's rotational coordinates from their predicted
 * values, in the coordinates' own units (free/ball: the rotation vector of
 * q_pred^-1 q, about the bone's axes, so that a step d moves it by about
 * d); returns how many (0..3) and sets *k0 to the first one's index. */
static int prior_dev(const solver_global *g, size_t b, double e[3], int *k0)
{
    const gbone *j = &g->gb[b];
    double qc[4], dq[4];
    switch (j->type) {
    case SOLVER_JOINT_FREE:
    case SOLVER_JOINT_BALL:
        vm_quat_conj(qc, g->jq_p + 4 * b);
        vm_quat_mul(dq, qc, g->jq + 4 * b);
        quat_to_rotvec(e, dq);
        *k0 = j->c0 + (j->type == SOLVER_JOINT_FREE ? 3 : 0);
        return 3;
    case SOLVER_JOINT_HINGE:
    case SOLVER_JOINT_UNIVERSAL:
        for (int k = 0; k < solver_joint_nrot(j->type); k++)
            e[k] = g->ang[2 * b + k] - g->ang_p[2 * b + k];
        *k0 = j->c0;
        return solver_joint_nrot(j->type);
    default: return 0;
    }
}

/* The prior's cost 0.5 kp |e|^2 over every bone; with normal, its terms
 * (kp on H's diagonal, kp e in g) are added too. */
static double prior_terms(solver_global *g, bool normal)
{
    if (!g->prior_on)
        return 0;
    double cost = 0, e[3];
    for (size_t b = 0; b < g->nb; b++) {
        int k0, n = prior_dev(g, b, e, &k0);
        for (int k = 0; k < n; k++) {
            cost += 0.5 * g->kp * e[k] * e[k];
            if (normal) {
                size_t i = (size_t)(k0 + k);
                g->H[i * g->nc + i] += g->kp;
                g->gv[i] += g->kp * e[k];
            }
        }
    }
    return cost;
}

/* Residuals of the visible markers under the current kinematics; returns
 * the (robust, when c > 0) cost over the markers not cut. reweight: refresh
 * the robust weights and, when cut, the set of rejected markers (those
 * beyond GLOBAL_REJECT c and GLOBAL_REJECT_MED times the frame's median
 * residual, except that two or more visible markers below a bone's parent
 * are never all rejected: a whole limb off its prediction is lost tracking
 * to recover from, not a labelling error). */
static double residuals(solver_global *g, const double *xyz, double c, bool reweight, bool cut)
{
    const solver_subject *s = g->subj;
    double c2 = c * c, t2 = GLOBAL_REJECT * GLOBAL_REJECT * c2;
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        double x[3], *r = g->res + 3 * m;
        marker_world(g, m, x);
        vm_sub(r, x, xyz + 3 * m);
    }
    if (reweight) {
        /* The threshold grows with the frame's median residual: when the
         * whole skeleton is off its prediction nothing is an outlier. */
        if (cut && c > 0 && g->nvis > 0) {
            for (size_t v = 0; v < g->nvis; v++) {
                const double *r = g->res + 3 * (size_t)g->vis[v];
                g->e2s[v] = vm_dot(r, r);
            }
            double med = solver_select_kth(g->e2s, g->nvis, g->nvis / 2);
            t2 = fmax(t2, GLOBAL_REJECT_MED * GLOBAL_REJECT_MED * med);
        }
        memset(g->keep, 0, g->nb * sizeof *g->keep);
        for (size_t v = 0; v < g->nvis; v++) {
            size_t m = (size_t)g->vis[v];
            double e2 = vm_dot(g->res + 3 * m, g->res + 3 * m);
            g->cut[m] = cut && c > 0 && e2 > t2 && g->ncut[m] < GLOBAL_READMIT;
            if (!g->cut[m])
                for (int b = s->markers[m].bone; b >= 0; b = s->bones[b].parent)
                    g->keep[b]++;
        }
        for (size_t v = 0; v < g->nvis; v++) {
            size_t m = (size_t)g->vis[v];
            int b = s->markers[m].bone, a = s->bones[b].parent >= 0 ? s->bones[b].parent : b;
            if (g->cut[m] && g->keep[a] == 0 && g->subvis[a] >= 2)
                g->cut[m] = false;
        }
    }
    double cost = 0;
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        double e2 = vm_dot(g->res + 3 * m, g->res + 3 * m);
        if (g->cut[m]) {
            if (reweight)
                g->wr[m] = 0;
            continue;
        }
        if (c > 0 && g->ncut[m] < GLOBAL_READMIT) {
            cost += g->mw[m] * 0.5 * c2 * log1p(e2 / c2);
            if (reweight)
                g->wr[m] = 1.0 / (1.0 + e2 / c2);
        } else {
            cost += g->mw[m] * 0.5 * e2;
            if (reweight)
                g->wr[m] = 1.0;
        }
    }
    return cost + prior_terms(g, false) + slide_terms(g, false);
}

/* H (lower triangle) and g of the current point, by composite moments (as
 * the composite-rigid-body algorithm forms a mass matrix). A coordinate k
 * moves a point x of its subtree with the velocity u_k(x) = w_k x x + v_k
 * (w_k its world axis; v_k = o_k x w_k for a rotation about o_k, w_k for a
 * translation, w_k then 0), so with the weighted marker moments of bone j's
 * subtree, W = sum w, s = sum w x, S = sum w x x^T, taken about the root's
 * origin to keep them small,
 *     sum w u_i . u_j = w_i . (tr(S) w_j - S w_j + s x v_j)
 *                       + v_i . (w_j x s + W v_j)
 * for i on j's path, and g_k = w_k . sum w x x r + v_k . sum w r: each
 * marker is touched once, each pair of coordinates costs two 3-vector dot
 * products. An anchor marker (on the parent of a sliding joint) also moves
 * with the slide: its three columns are added explicitly. */
enum {
    MOM_W,
    MOM_S = 1,
    MOM_XX = 4,
    MOM_XY,
    MOM_XZ,
    MOM_YY,
    MOM_YZ,
    MOM_ZZ,
    MOM_R = 10,
    MOM_XR = 13,
    MOM_N = 16
};

static void moments_add_marker(double *mo, double w, const double x[3], const double r[3])
{
    mo[MOM_W] += w;
    for (int k = 0; k < 3; k++) {
        mo[MOM_S + k] += w * x[k];
        mo[MOM_R + k] += w * r[k];
    }
    mo[MOM_XX] += w * x[0] * x[0];
    mo[MOM_XY] += w * x[0] * x[1];
    mo[MOM_XZ] += w * x[0] * x[2];
    mo[MOM_YY] += w * x[1] * x[1];
    mo[MOM_YZ] += w * x[1] * x[2];
    mo[MOM_ZZ] += w * x[2] * x[2];
    double xr[3];
    vm_cross(xr, x, r);
    for (int k = 0; k < 3; k++)
        mo[MOM_XR + k] += w * xr[k];
}

/* F = (sum w x x u, sum w u) of the moments mo for the motion (w, v). */
static void moments_apply(const double *mo, const double w[3], const double v[3], double fa[3],
                          double fl[3])
{
    const double *sx = mo + MOM_S;
    double tr = mo[MOM_XX] + mo[MOM_YY] + mo[MOM_ZZ];
    double sw0 = mo[MOM_XX] * w[0] + mo[MOM_XY] * w[1] + mo[MOM_XZ] * w[2];
    double sw1 = mo[MOM_XY] * w[0] + mo[MOM_YY] * w[1] + mo[MOM_YZ] * w[2];
    double sw2 = mo[MOM_XZ] * w[0] + mo[MOM_YZ] * w[1] + mo[MOM_ZZ] * w[2];
    double sv[3], ws[3];
    vm_cross(sv, sx, v);
    fa[0] = tr * w[0] - sw0 + sv[0];
    fa[1] = tr * w[1] - sw1 + sv[1];
    fa[2] = tr * w[2] - sw2 + sv[2];
    vm_cross(ws, w, sx);
    for (int k = 0; k < 3; k++)
        fl[k] = ws[k] + mo[MOM_W] * v[k];
}

static void normal_equations(solver_global *g, const double *xyz)
{
    const solver_subject *s = g->subj;
    size_t nc = g->nc, nb = g->nb;
    const double *c = g->p; /* the root's origin: the moments' reference */
    memset(g->H, 0, nc * nc * sizeof *g->H);
    memset(g->gv, 0, nc * sizeof *g->gv);
    memset(g->mom, 0, nb * MOM_N * sizeof *g->mom);
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        double w = g->mw[m] * g->wr[m];
        if (w == 0)
            continue;
        const double *r = g->res + 3 * m;
        double x[3];
        vm_add(x, r, xyz + 3 * m);
        vm_sub(x, x, c);
        moments_add_marker(g->mom + MOM_N * (size_t)s->markers[m].bone, w, x, r);
    }
    for (size_t b = nb; b-- > 1;) {
        const double *mb = g->mom + MOM_N * b;
        double *mp = g->mom + MOM_N * (size_t)s->bones[b].parent;
        for (int k = 0; k < MOM_N; k++)
            mp[k] += mb[k];
    }
    /* Motion axes (w, v) of every coordinate. */
    for (size_t k = 0; k < nc; k++) {
        double *sw = g->sw + 3 * k, *sv = g->sv + 3 * k;
        if (g->trans[k]) {
            vm_set(sw, 0, 0, 0);
            vm_copy(sv, g->ax + 3 * k);
        } else {
            double o[3];
            vm_copy(sw, g->ax + 3 * k);
            vm_sub(o, g->p + 3 * (size_t)g->cbone[k], c);
            vm_cross(sv, o, sw);
        }
    }
    for (size_t j = 0; j < nc; j++) {
        size_t bj = (size_t)g->cbone[j];
        const double *mo = g->mom + MOM_N * bj;
        if (mo[MOM_W] == 0)
            continue;
        double fa[3], fl[3];
        moments_apply(mo, g->sw + 3 * j, g->sv + 3 * j, fa, fl);
        double *Hj = g->H + j * nc;
        const int *ch = g->chidx + g->chstart[bj];
        int n = g->chcount[bj];
        for (int a = 0; a < n && ch[a] <= (int)j; a++) {
            size_t i = (size_t)ch[a];
            Hj[i] = vm_dot(g->sw + 3 * i, fa) + vm_dot(g->sv + 3 * i, fl);
        }
        g->gv[j] = vm_dot(g->sw + 3 * j, mo + MOM_XR) + vm_dot(g->sv + 3 * j, mo + MOM_R);
    }
    /* Anchor markers: the slide columns (translations along the slide
     * axes) against the coordinates of the marker's own path. */
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        if (g->anch[m] < 0)
            continue;
        double w = g->mw[m] * g->wr[m];
        if (w == 0)
            continue;
        size_t b = (size_t)s->markers[m].bone;
        const int *ch = g->chidx + g->chstart[b];
        int n = g->chcount[b], cs = g->gb[g->anch[m]].cs;
        const double *r = g->res + 3 * m;
        double x[3];
        vm_add(x, r, xyz + 3 * m);
        vm_sub(x, x, c);
        for (int i = 0; i < 3; i++) {
            size_t k = (size_t)(cs + i);
            const double *col = g->ax + 3 * k;
            g->gv[k] += w * vm_dot(col, r);
            double *Hk = g->H + k * nc;
            for (int a = 0; a < n; a++) {
                size_t q = (size_t)ch[a];
                double u[3];
                vm_cross(u, g->sw + 3 * q, x);
                vm_add(u, u, g->sv + 3 * q);
                Hk[q] += w * vm_dot(col, u);
            }
            for (int j = 0; j <= i; j++)
                Hk[cs + j] += w * vm_dot(col, g->ax + 3 * (size_t)(cs + j));
        }
    }
    prior_terms(g, true);
    slide_terms(g, true);
}

/* Solves (H + lambda diag H + eps I) d = -g with the factorisation
 * H = M^T M, M lower triangular, computed from the last coordinate up. With
 * coordinates numbered parents first, H_ij is non-zero only when one
 * coordinate's bone is an ancestor of (or is) the other's, and eliminating
 * leaves first creates no fill-in: eliminating coordinate i touches only
 * the pairs of coordinates on its path (anc lists), a few thousand products
 * for the full body instead of the dense n^3/6. The elimination is
 * right-looking over rows of M (contiguous in memory). Held coordinates (a
 * cold start stage) get identity rows. Returns false when the matrix is not
 * positive definite. */
/* Active set of the bounded LM step (gv current): a hinge angle sitting on
 * a bound of its range with its gradient pushing it further out is held
 * (step 0) this iteration and released as soon as the gradient points back
 * inside, so the other coordinates are solved knowing it does not move.
 * Projecting it afterwards instead breaks the step the others were solved
 * for: on the real trial the forearm hinges (ulna, radius) sit on their
 * bounds and their projected steps were rejected again and again (8 of 20
 * factorisations a frame). Hinges only: ball joints never bind on the
 * trials measured, and holding universal angles moved the real solutions
 * the wrong way (docs/global.md, fourth round). */
static void active_set(solver_global *g)
{
    memset(g->hold, 0, g->nc * sizeof *g->hold);
    for (size_t b = 0; b < g->nb; b++) {
        const gbone *j = &g->gb[b];
        if (j->type != SOLVER_JOINT_HINGE || !j->nr)
            continue;
        double x = g->ang[2 * b], gk = g->gv[j->c0];
        g->hold[j->c0] = (x <= j->lo[0] + GLOBAL_BOUND_EPS && gk > 0) ||
                         (x >= j->hi[0] - GLOBAL_BOUND_EPS && gk < 0);
    }
}

static bool solve_step(solver_global *g, double lambda)
{
    size_t n = g->nc;
    double dmax = 0;
    for (size_t i = 0; i < n; i++)
        if (g->H[i * n + i] > dmax)
            dmax = g->H[i * n + i];
    double eps = 1e-9 * dmax + 1e-12;
    double *M = g->A;
    for (size_t i = 0; i < n; i++) {
        bool held = g->hold[i] || g->depth[g->cbone[i]] > g->stage;
        const int *an = g->anc + g->ancstart[i];
        int na = g->anccount[i];
        double *Mi = M + i * n;
        const double *Hi = g->H + i * n;
        Mi[i] = held ? 1.0 : Hi[i] * (1 + lambda) + eps;
        for (int a = 0; a < na; a++) {
            size_t j = (size_t)an[a];
            Mi[j] = held || g->hold[j] || g->depth[g->cbone[j]] > g->stage ? 0.0 : Hi[j];
        }
    }
    for (size_t i = n; i-- > 0;) {
        const int *an = g->anc + g->ancstart[i];
        int na = g->anccount[i];
        double *Mi = M + i * n;
        if (!(Mi[i] > 0))
            return false;
        double dii = sqrt(Mi[i]), inv = 1.0 / dii;
        Mi[i] = dii;
        for (int a = 0; a < na; a++)
            Mi[an[a]] *= inv;
        for (int a = 0; a < na; a++) {
            size_t j = (size_t)an[a];
            double mj = Mi[j];
            if (mj == 0)
                continue;
            double *Mj = M + j * n;
            for (int b = 0; b <= a; b++)
                Mj[an[b]] -= mj * Mi[an[b]];
        }
    }
    /* M^T y = -g (from the last), then M d = y (from the first). */
    for (size_t i = 0; i < n; i++)
        g->d[i] = g->hold[i] || g->depth[g->cbone[i]] > g->stage ? 0.0 : -g->gv[i];
    for (size_t i = n; i-- > 0;) {
        const int *an = g->anc + g->ancstart[i];
        const double *Mi = M + i * n;
        double y = g->d[i] / Mi[i];
        g->d[i] = y;
        for (int a = 0; a < g->anccount[i]; a++)
            g->d[an[a]] -= Mi[an[a]] * y;
    }
    for (size_t i = 0; i < n; i++) {
        const int *an = g->anc + g->ancstart[i];
        const double *Mi = M + i * n;
        double sum = g->d[i];
        for (int a = 0; a < g->anccount[i]; a++)
            sum -= Mi[an[a]] * g->d[an[a]];
        g->d[i] = sum / Mi[i];
    }
    return true;
}

static int build_lists(solver_global *g);

static void save_state(solver_global *g)
{
    memcpy(g->jq_s, g->jq, 4 * g->nb * sizeof *g->jq);
    memcpy(g->ang_s, g->ang, 2 * g->nb * sizeof *g->ang);
    memcpy(g->sl_s, g->sl, 3 * g->nb * sizeof *g->sl);
    vm_copy(g->rootp_s, g->rootp);
}

static void restore_state(solver_global *g)
{
    memcpy(g->jq, g->jq_s, 4 * g->nb * sizeof *g->jq);
    memcpy(g->ang, g->ang_s, 2 * g->nb * sizeof *g->ang);
    memcpy(g->sl, g->sl_s, 3 * g->nb * sizeof *g->sl);
    vm_copy(g->rootp, g->rootp_s);
}

/* Right-multiplies the quaternion q by exp(v) (v a small rotation vector). */
static void quat_step(double q[4], const double v[3])
{
    double e[4];
    rotvec_to_quat(e, v);
    vm_quat_mul(q, q, e);
    vm_quat_canon(q);
}

/* State = saved state + d, projected. Returns max |d|. */
static double apply_step(solver_global *g)
{
    double dmax = 0, rmax = 0;
    for (size_t k = 0; k < g->nc; k++) {
        if (fabs(g->d[k]) > dmax)
            dmax = fabs(g->d[k]);
        int b = g->cbone[k];
        (void)b;
        if (!g->trans[k] && fabs(g->d[k]) > rmax)
            rmax = fabs(g->d[k]);
    }
    /* Trust region: near a singular configuration (e.g. a two-axis joint
     * under one marker) the Gauss-Newton step can leap to the other branch
     * of solutions; shorter steps stay on the branch being tracked. */
    if (rmax > GLOBAL_MAX_ROT_STEP) {
        double f = GLOBAL_MAX_ROT_STEP / rmax;
        for (size_t k = 0; k < g->nc; k++)
            g->d[k] *= f;
        dmax *= f;
    }
    restore_state(g);
    for (size_t b = 0; b < g->nb; b++) {
        const gbone *j = &g->gb[b];
        const double *d = g->d + j->c0;
        switch (j->type) {
        case SOLVER_JOINT_FREE:
            vm_add(g->rootp, g->rootp, d);
            quat_step(g->jq + 4 * b, d + 3);
            break;
        case SOLVER_JOINT_BALL: quat_step(g->jq + 4 * b, d); break;
        case SOLVER_JOINT_HINGE: g->ang[2 * b] += d[0]; break;
        case SOLVER_JOINT_UNIVERSAL:
            g->ang[2 * b] += d[0];
            g->ang[2 * b + 1] += d[1];
            break;
        default: break;
        }
        if (j->cs >= 0)
            for (int k = 0; k < 3; k++)
                g->sl[3 * b + (size_t)k] = clampd(g->sl[3 * b + (size_t)k] + g->d[j->cs + k],
                                                  -GLOBAL_SLIDE_MM, GLOBAL_SLIDE_MM);
        project(g, b);
    }
    return dmax;
}

/* Levenberg-Marquardt from the current state; returns the iterations used.
 * plain: iterations (from the first) without robust weights. Leaves the
 * residuals of the final state in res. */
static int lm(solver_global *g, const double *xyz, int iters, int plain, int cut_from,
              double *cost_out)
{
    double lambda = g->o.lambda0, c = g->o.huber_mm, cost = 0;
    fk(g);
    int it = 0;
    for (; it < iters && g->nvis > 0; it++) {
        double cw = it < plain ? 0 : c;
        bool cut = it >= cut_from;
        cost = residuals(g, xyz, cw, true, cut);
        normal_equations(g, xyz);
        active_set(g);
        save_state(g);
        bool accepted = false;
        double step = 0, gain = 0;
        for (int tries = 0; tries < GLOBAL_MAX_REJECT && !accepted; tries++) {
            if (!solve_step(g, lambda)) {
                lambda = fmin(lambda * 10 + 1e-6, GLOBAL_LAMBDA_MAX);
                continue;
            }
            step = apply_step(g);
            fk(g);
            double nc = residuals(g, xyz, cw, false, cut);
            if (nc <= cost) {
                gain = cost - nc;
                cost = nc;
                accepted = true;
                lambda = fmax(lambda * 0.3, GLOBAL_LAMBDA_MIN);
            } else {
                lambda = fmin(lambda * 10, GLOBAL_LAMBDA_MAX);
            }
        }
        if (!accepted) {
            restore_state(g);
            fk(g);
            cost = residuals(g, xyz, cw, false, cut);
            it++;
            break;
        }
        /* Converged: the step is below tol, or the cost no longer falls
         * measurably (re-weighting converges only linearly). */
        if (step < g->o.tol || gain <= GLOBAL_REL_GAIN * cost) {
            it++;
            break;
        }
    }
    if (it == 0)
        cost = residuals(g, xyz, c, true, false);
    *cost_out = cost;
    return it;
}

/* Records a tracked snapshot. An untrusted one (its bone's markers
 * disagree) is kept as the newest, without velocity, until the next
 * snapshot replaces it: a jump into or out of it is never extrapolated. */
static void hist_push(ghist *h, double t, const double q[4], const double a[2], const double p[3],
                      bool untrusted)
{
    if (untrusted || h->stale)
        h->n = 0;
    h->stale = untrusted;
    if (h->n >= 1) {
        h->t[0] = h->t[1];
        memcpy(h->q[0], h->q[1], sizeof h->q[0]);
        memcpy(h->a[0], h->a[1], sizeof h->a[0]);
        vm_copy(h->p[0], h->p[1]);
    }
    h->t[1] = t;
    memcpy(h->q[1], q, sizeof h->q[1]);
    memcpy(h->a[1], a, sizeof h->a[1]);
    vm_copy(h->p[1], p);
    if (h->n < 2)
        h->n++;
}

/* Bone b's coordinates from its history at time t; false when it has none
 * or the horizon has passed (the coordinates are then left alone). */
static bool predict(solver_global *g, size_t b, double t)
{
    const ghist *h = &g->hist[b];
    if (h->n == 0 || !(t - h->t[1] <= g->subj->predict_max_s))
        return false;
    double *q = g->jq + 4 * b, *a = g->ang + 2 * b;
    memcpy(q, h->q[1], 4 * sizeof *q);
    memcpy(a, h->a[1], 2 * sizeof *a);
    if (b == 0)
        vm_copy(g->rootp, h->p[1]);
    double span = h->n == 2 ? h->t[1] - h->t[0] : 0;
    if (span > 0) {
        double f = (t - h->t[1]) / span;
        double qc[4], dq[4], v[3];
        vm_quat_conj(qc, h->q[0]);
        vm_quat_mul(dq, qc, h->q[1]); /* local step from [0] to [1] */
        quat_to_rotvec(v, dq);
        double ang = vm_norm(v) * f;
        if (ang > GLOBAL_PREDICT_MAX_ANGLE)
            vm_scale(v, v, GLOBAL_PREDICT_MAX_ANGLE / vm_norm(v));
        else
            vm_scale(v, v, f);
        quat_step(q, v);
        for (int k = 0; k < 2; k++)
            a[k] += f * (h->a[1][k] - h->a[0][k]);
        if (b == 0)
            for (int k = 0; k < 3; k++)
                g->rootp[k] += f * (h->p[1][k] - h->p[0][k]);
    }
    project(g, b);
    return true;
}

void solver_global_reset(solver_global *g)
{
    if (!g)
        return;
    for (size_t b = 0; b < g->nb; b++) {
        vm_quat_identity(g->jq + 4 * b);
        g->ang[2 * b] = g->ang[2 * b + 1] = 0;
        project(g, b);
        g->hist[b].n = 0;
        g->hist[b].stale = false;
        vm_set(g->sl + 3 * b, 0, 0, 0);
        g->lvl[b] = -1;
        g->st[b] = SOLVER_LOST;
        g->err[b] = 0;
        g->used[b] = 0;
    }
    memset(g->ncut, 0, (g->nm ? g->nm : 1) * sizeof *g->ncut);
    memset(g->cut, 0, (g->nm ? g->nm : 1) * sizeof *g->cut);
    vm_copy(g->rootp, g->subj->bones[0].rest_p);
    g->warm = false;
    g->have_t = false;
    g->last_t = 0;
    fk(g);
}

int solver_global_new(const solver_subject *s, const solver_global_opts *o, solver_global **out)
{
    solver_global_opts def;
    solver_global_opts_init(&def);
    if (!o)
        o = &def;
    if (!s || !out || !s->bones || s->nbones == 0 || (s->nmarkers && !s->markers) ||
        o->max_iter < 1 || o->max_iter > 1000 || !(o->huber_mm > 0) || !(o->lambda0 >= 0) ||
        !(o->tol >= 0) || !(o->prior_mm >= 0) || !(o->weight_cap >= 0))
        return SOLVER_EINVAL;
    size_t nb = s->nbones, nm = s->nmarkers;
    for (size_t i = 0; i < nb; i++) {
        const solver_bone *b = &s->bones[i];
        if (b->parent < -1 || b->parent >= (int)i || (i > 0) != (b->parent >= 0))
            return SOLVER_EINVAL;
        if (b->joint.type < SOLVER_JOINT_FREE || b->joint.type > SOLVER_JOINT_FIXED ||
            (b->parent >= 0 && b->joint.type == SOLVER_JOINT_FREE) ||
            (b->parent < 0 && b->joint.type != SOLVER_JOINT_FREE &&
             b->joint.type != SOLVER_JOINT_FIXED))
            return SOLVER_EINVAL;
    }
    for (size_t k = 0; k < nm; k++)
        if (s->markers[k].bone < 0 || s->markers[k].bone >= (int)nb)
            return SOLVER_EINVAL;

    solver_global *g = calloc(1, sizeof *g);
    if (!g)
        return SOLVER_ENOMEM;
    g->subj = s;
    g->o = *o;
    g->nb = nb;
    g->nm = nm;
    int rc = SOLVER_ENOMEM;
    g->gb = calloc(nb, sizeof *g->gb);
    g->rel_R = calloc(9 * nb, sizeof *g->rel_R);
    g->chstart = calloc(nb, sizeof *g->chstart);
    g->chcount = calloc(nb, sizeof *g->chcount);
    g->depth = calloc(nb, sizeof *g->depth);
    g->jq = calloc(4 * nb, sizeof *g->jq);
    g->jq_s = calloc(4 * nb, sizeof *g->jq_s);
    g->ang = calloc(2 * nb, sizeof *g->ang);
    g->ang_s = calloc(2 * nb, sizeof *g->ang_s);
    g->R = calloc(9 * nb, sizeof *g->R);
    g->p = calloc(3 * nb, sizeof *g->p);
    g->vis = calloc(nm ? nm : 1, sizeof *g->vis);
    g->subvis = calloc(nb, sizeof *g->subvis);
    g->pred = calloc(nb, sizeof *g->pred);
    g->cut = calloc(nm ? nm : 1, sizeof *g->cut);
    g->keep = calloc(nb, sizeof *g->keep);
    g->e2s = calloc(nm ? nm : 1, sizeof *g->e2s);
    g->ncut = calloc(nm ? nm : 1, sizeof *g->ncut);
    g->res = calloc(3 * (nm ? nm : 1), sizeof *g->res);
    g->wr = calloc(nm ? nm : 1, sizeof *g->wr);
    g->st = calloc(nb, sizeof *g->st);
    g->err = calloc(nb, sizeof *g->err);
    g->used = calloc(nb, sizeof *g->used);
    g->hist = calloc(nb, sizeof *g->hist);
    g->rwork = calloc(solver_rigid_work_size(), sizeof *g->rwork);
    g->pa = calloc(3 * (nm ? nm : 1), sizeof *g->pa);
    g->pb = calloc(3 * (nm ? nm : 1), sizeof *g->pb);
    g->pw = calloc(nm ? nm : 1, sizeof *g->pw);
    g->jq_w = calloc(4 * nb, sizeof *g->jq_w);
    g->ang_w = calloc(2 * nb, sizeof *g->ang_w);
    g->cut_w = calloc(nm ? nm : 1, sizeof *g->cut_w);
    g->bad = calloc(nb, sizeof *g->bad);
    g->lvl = calloc(nb, sizeof *g->lvl);
    g->mw = calloc(nm ? nm : 1, sizeof *g->mw);
    g->sl = calloc(3 * nb, sizeof *g->sl);
    g->sl_s = calloc(3 * nb, sizeof *g->sl_s);
    g->sl_w = calloc(3 * nb, sizeof *g->sl_w);
    g->anch = calloc(nm ? nm : 1, sizeof *g->anch);
    g->jq_p = calloc(4 * nb, sizeof *g->jq_p);
    g->ang_p = calloc(2 * nb, sizeof *g->ang_p);
    g->kp = o->prior_mm * o->prior_mm;
    if (!g->jq_p || !g->ang_p || !g->lvl || !g->mw || !g->sl || !g->sl_s || !g->sl_w || !g->anch)
        goto fail;
    for (size_t k = 0; k < nm; k++)
        g->anch[k] = -1;
    for (size_t k = 0; k < nm; k++)
        g->mw[k] =
            o->weight_cap > 0 ? fmin(s->markers[k].weight, o->weight_cap) : s->markers[k].weight;
    if (!g->jq_w || !g->ang_w || !g->cut_w || !g->bad)
        goto fail;
    if (!g->gb || !g->rel_R || !g->chstart || !g->chcount || !g->depth || !g->jq || !g->jq_s ||
        !g->ang || !g->ang_s || !g->R || !g->p || !g->vis || !g->subvis || !g->pred || !g->cut ||
        !g->keep || !g->e2s || !g->ncut || !g->res || !g->wr || !g->st || !g->err || !g->used ||
        !g->hist || !g->rwork || !g->pa || !g->pb || !g->pw)
        goto fail;

    /* Coordinates, bones in order; joint tables. */
    size_t nc = 0;
    for (size_t i = 0; i < nb; i++) {
        const solver_joint *sj = &s->bones[i].joint;
        gbone *j = &g->gb[i];
        j->type = sj->type;
        j->c0 = (int)nc;
        j->nc = solver_joint_ncoords(sj->type);
        j->cs = -1;
        /* A sliding joint (its anchor marker rides the parent): three
         * slide coordinates after the rotational ones. */
        int am = s->bones[i].anchor_marker;
        if (s->bones[i].parent >= 0 && am >= 0 && (size_t)am < nm &&
            s->markers[am].bone == s->bones[i].parent && g->anch[am] < 0) {
            j->cs = j->c0 + j->nc;
            j->nc += 3;
            g->anch[am] = (int)i;
        }
        nc += (size_t)j->nc;
        vm_copy(j->a0, sj->axes[0]);
        vm_copy(j->a1, sj->axes[1]);
        j->nr = sj->nranges;
        for (int k = 0; k < j->nr && k < 3; k++) {
            j->lo[k] = sj->range_deg[k][0] * M_PI / 180;
            j->hi[k] = sj->range_deg[k][1] * M_PI / 180;
        }
        double q[4];
        memcpy(q, s->bones[i].rest_q_rel, sizeof q);
        vm_quat_canon(q);
        vm_quat_to_mat(g->rel_R + 9 * i, q);
    }
    g->nc = nc;
    for (size_t i = 1; i < nb; i++) {
        g->depth[i] = g->depth[s->bones[i].parent] + 1;
        if (g->depth[i] > g->maxdepth)
            g->maxdepth = g->depth[i];
    }
    g->stage = INT32_MAX;
    for (size_t k = 0; k < nm; k++)
        for (int b = s->markers[k].bone; b >= 0; b = s->bones[b].parent)
            g->gb[b].has_markers = true;

    /* Paths from the root. */
    size_t total = 0;
    for (size_t i = 0; i < nb; i++) {
        int n = 0;
        for (int b = (int)i; b >= 0; b = s->bones[b].parent)
            n += g->gb[b].nc;
        g->chstart[i] = (int)total;
        g->chcount[i] = n;
        total += (size_t)n;
    }
    g->chidx = calloc(total ? total : 1, sizeof *g->chidx);
    g->cbone = calloc(nc ? nc : 1, sizeof *g->cbone);
    g->ax = calloc(3 * (nc ? nc : 1), sizeof *g->ax);
    g->H = calloc(nc ? nc * nc : 1, sizeof *g->H);
    g->A = calloc(nc ? nc * nc : 1, sizeof *g->A);
    g->gv = calloc(nc ? nc : 1, sizeof *g->gv);
    g->d = calloc(nc ? nc : 1, sizeof *g->d);
    g->mom = calloc(MOM_N * nb, sizeof *g->mom);
    g->sw = calloc(3 * (nc ? nc : 1), sizeof *g->sw);
    g->sv = calloc(3 * (nc ? nc : 1), sizeof *g->sv);
    g->trans = calloc(nc ? nc : 1, sizeof *g->trans);
    g->hold = calloc(nc ? nc : 1, sizeof *g->hold);
    if (!g->hold || !g->chidx || !g->cbone || !g->ax || !g->H || !g->A || !g->gv || !g->d ||
        !g->mom || !g->sw || !g->sv || !g->trans)
        goto fail;
    for (size_t i = 0; i < nb; i++) {
        const gbone *j = &g->gb[i];
        for (int k = 0; k < 3; k++) {
            if (j->type == SOLVER_JOINT_FREE)
                g->trans[j->c0 + k] = true;
            if (j->cs >= 0)
                g->trans[j->cs + k] = true;
        }
    }
    for (size_t i = 0; i < nb; i++) {
        /* Root first: walk up, then fill from the far end. */
        int pos = g->chstart[i] + g->chcount[i];
        for (int b = (int)i; b >= 0; b = s->bones[b].parent)
            for (int k = g->gb[b].nc - 1; k >= 0; k--)
                g->chidx[--pos] = g->gb[b].c0 + k;
        for (int k = 0; k < g->gb[i].nc; k++)
            g->cbone[g->gb[i].c0 + k] = (int)i;
    }
    if (build_lists(g) != 0)
        goto fail;

    solver_global_reset(g);
    *out = g;
    return SOLVER_OK;
fail:
    solver_global_free(g);
    return rc;
}

/* The anc lists of solve_step from the paths (chidx). */
static int build_lists(solver_global *g)
{
    size_t nc = g->nc, tot = 0;
    g->ancstart = calloc(nc ? nc : 1, sizeof *g->ancstart);
    g->anccount = calloc(nc ? nc : 1, sizeof *g->anccount);
    if (!g->ancstart || !g->anccount)
        return SOLVER_ENOMEM;
    for (size_t i = 0; i < nc; i++) {
        int b = g->cbone[i];
        const int *ch = g->chidx + g->chstart[b];
        for (int k = 0; k < g->chcount[b] && ch[k] < (int)i; k++)
            g->anccount[i]++;
        g->ancstart[i] = (int)tot;
        tot += (size_t)g->anccount[i];
    }
    g->anc = calloc(tot ? tot : 1, sizeof *g->anc);
    if (!g->anc)
        return SOLVER_ENOMEM;
    for (size_t i = 0; i < nc; i++) {
        int b = g->cbone[i];
        const int *ch = g->chidx + g->chstart[b];
        for (int k = 0; k < g->anccount[i]; k++)
            g->anc[g->ancstart[i] + k] = ch[k];
    }
    return 0;
}

/* First frame (or after the root was lost): rest pose, the root placed by a
 * rigid fit of its own visible markers (or by the centroid of all visible
 * markers when it has fewer than three). */
static void cold_start(solver_global *g, const double *xyz)
{
    const solver_subject *s = g->subj;
    for (size_t b = 0; b < g->nb; b++) {
        vm_quat_identity(g->jq + 4 * b);
        g->ang[2 * b] = g->ang[2 * b + 1] = 0;
        vm_set(g->sl + 3 * b, 0, 0, 0);
        project(g, b);
    }
    vm_copy(g->rootp, s->bones[0].rest_p);
    if (g->gb[0].type != SOLVER_JOINT_FREE)
        return;
    fk(g);
    size_t n = 0;
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        if (s->markers[m].bone != 0)
            continue;
        vm_copy(g->pa + 3 * n, mpos_of(g, m));
        vm_copy(g->pb + 3 * n, xyz + 3 * m);
        g->pw[n] = g->mw[m];
        n++;
    }
    double R[9], t[3];
    if (n >= 3 && solver_rigid_fit(g->pa, g->pb, g->pw, n, R, t, g->rwork) == SOLVER_OK) {
        /* R = rest_R J  =>  J = rest_R^T R */
        double J[9];
        vm_mat_tmul(J, g->rel_R, R);
        vm_mat_to_quat(g->jq, J);
        vm_copy(g->rootp, t);
        return;
    }
    double cm[3] = {0, 0, 0}, cx[3] = {0, 0, 0};
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        const solver_marker *mk = &s->markers[m];
        double x[3];
        vm_mat_mulv(x, g->R + 9 * (size_t)mk->bone, mpos_of(g, m));
        vm_add(x, x, g->p + 3 * (size_t)mk->bone);
        vm_add(cm, cm, x);
        vm_add(cx, cx, xyz + 3 * m);
    }
    if (g->nvis) {
        double d[3];
        vm_sub(d, cx, cm);
        vm_axpy(g->rootp, g->rootp, 1.0 / (double)g->nvis, d);
    }
}

void solver_global_coords(const solver_global *g, double *q)
{
    if (!g || !q)
        return;
    for (size_t b = 0; b < g->nb; b++) {
        const gbone *j = &g->gb[b];
        double *o = q + j->c0;
        switch (j->type) {
        case SOLVER_JOINT_FREE:
            vm_copy(o, g->rootp);
            quat_to_rotvec(o + 3, g->jq + 4 * b);
            break;
        case SOLVER_JOINT_BALL: quat_to_rotvec(o, g->jq + 4 * b); break;
        case SOLVER_JOINT_HINGE: o[0] = g->ang[2 * b]; break;
        case SOLVER_JOINT_UNIVERSAL:
            o[0] = g->ang[2 * b];
            o[1] = g->ang[2 * b + 1];
            break;
        default: break;
        }
        if (j->cs >= 0)
            vm_copy(q + j->cs, g->sl + 3 * b);
    }
}

/* Visible markers and, per bone, how many lie in its subtree. */
static void gather(solver_global *g, const double *xyz)
{
    const solver_subject *s = g->subj;
    memset(g->subvis, 0, g->nb * sizeof *g->subvis);
    memset(g->cut, 0, g->nm * sizeof *g->cut);
    g->nvis = 0;
    for (size_t m = 0; m < g->nm; m++) {
        if (!vm_isfinite3(xyz + 3 * m))
            continue;
        g->vis[g->nvis++] = (int)m;
        for (int b = s->markers[m].bone; b >= 0; b = s->bones[b].parent)
            g->subvis[b]++;
    }
}

/* Per-bone residuals and states after the solve. */
static void finish_frame(solver_global *g, double t_s, solver_global_stats *st, double cost,
                         int iters)
{
    const solver_subject *s = g->subj;
    double sum = 0;
    size_t used = 0;
    memset(g->err, 0, g->nb * sizeof *g->err);
    memset(g->used, 0, g->nb * sizeof *g->used);
    /* Frames in a row each marker ended beyond the rejection threshold
     * (rejected or, once taken again, still disagreeing). */
    double t2 = GLOBAL_REJECT * GLOBAL_REJECT * g->o.huber_mm * g->o.huber_mm;
    for (size_t m = 0; m < g->nm; m++)
        if (!g->cut[m])
            g->ncut[m] = 0;
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        const double *r = g->res + 3 * m;
        if (g->cut[m] || vm_dot(r, r) > t2)
            g->ncut[m]++;
        else
            g->ncut[m] = 0;
    }
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        const double *r = g->res + 3 * m;
        double e2 = vm_dot(r, r);
        size_t b = (size_t)s->markers[m].bone;
        g->err[b] += e2;
        g->used[b]++;
        sum += e2;
        used++;
    }
    for (size_t b = 0; b < g->nb; b++) {
        g->err[b] = g->used[b] ? sqrt(g->err[b] / g->used[b]) : 0.0;
        if (g->used[b])
            g->lvl[b] =
                g->lvl[b] < 0 ? g->err[b] : g->lvl[b] + GLOBAL_LEVEL_RATE * (g->err[b] - g->lvl[b]);
        int par = s->bones[b].parent;
        if (!g->gb[b].has_markers) {
            g->st[b] = par >= 0 ? g->st[par] : SOLVER_LOST;
        } else if (g->subvis[b] > 0) {
            g->st[b] = SOLVER_TRACKED;
            /* A bone its own markers disagree with (a mislabel dragged it,
             * or it is on a wrong branch) gives no velocity to predict
             * from: one such frame between good ones would otherwise
             * extrapolate its jump into the next frames. */
            hist_push(&g->hist[b], t_s, g->jq + 4 * b, g->ang + 2 * b, g->rootp,
                      g->err[b] > GLOBAL_HIST_TRUST * g->o.huber_mm);
        } else {
            g->st[b] = g->pred[b] ? SOLVER_PREDICTED : SOLVER_LOST;
        }
        /* A bone under a lost parent cannot be placed either. */
        if (par >= 0 && g->st[par] == SOLVER_LOST)
            g->st[b] = SOLVER_LOST;
    }
    if (st) {
        st->iterations = iters;
        st->cost = cost;
        st->rms_mm = used ? sqrt(sum / (double)used) : 0.0;
        st->markers_used = used;
    }
}

/* Signed angle (rad) of the rotation J (a matrix) about the unit axis a:
 * the twist of its swing-twist decomposition. */
static double twist_angle(const double J[9], const double a[3])
{
    double q[4];
    vm_mat_to_quat(q, J);
    double t = 2 * atan2(q[0] * a[0] + q[1] * a[1] + q[2] * a[2], q[3]);
    return t > M_PI ? t - 2 * M_PI : t < -M_PI ? t + 2 * M_PI : t;
}

/* Sets bone b's joint coordinates to the nearest the joint model allows to
 * the bone rotation Rw (world), its parent's kinematics current: free and
 * ball joints exactly, a hinge its twist about the axis, a universal joint
 * its first angle from where the second axis went and its second from the
 * rest; then projected onto the ranges. */
static void set_from_rotation(solver_global *g, size_t b, const double Rw[9])
{
    const gbone *j = &g->gb[b];
    const solver_bone *sb = &g->subj->bones[b];
    double F[9], J[9];
    if (sb->parent < 0)
        memcpy(F, g->rel_R + 9 * b, sizeof F);
    else
        vm_mat_mul(F, g->R + 9 * (size_t)sb->parent, g->rel_R + 9 * b);
    vm_mat_tmul(J, F, Rw);
    switch (j->type) {
    case SOLVER_JOINT_FREE:
    case SOLVER_JOINT_BALL: vm_mat_to_quat(g->jq + 4 * b, J); break;
    case SOLVER_JOINT_HINGE: g->ang[2 * b] = twist_angle(J, j->a0); break;
    case SOLVER_JOINT_UNIVERSAL: {
        /* J = Rot(a0, u) Rot(a1, v), so J a1 = Rot(a0, u) a1. */
        double v[3], p0[3], p1[3], c[3], q[4], Q[9], K[9];
        vm_mat_mulv(v, J, j->a1);
        vm_axpy(p0, j->a1, -vm_dot(j->a1, j->a0), j->a0);
        vm_axpy(p1, v, -vm_dot(v, j->a0), j->a0);
        vm_cross(c, p0, p1);
        double u = atan2(vm_dot(c, j->a0), vm_dot(p0, p1));
        vm_quat_axis_angle(q, j->a0, -u);
        vm_quat_to_mat(Q, q);
        vm_mat_mul(K, Q, J);
        g->ang[2 * b] = u;
        g->ang[2 * b + 1] = twist_angle(K, j->a1);
        break;
    }
    default: break;
    }
    project(g, b);
}

/* Whether marker m counts in a re-initialisation: the warm solution did not
 * reject it, or it has been rejected for GLOBAL_REINIT_PERSIST frames in a
 * row (a mislabel is a frame's accident; a marker the skeleton keeps missing
 * is more likely a limb trapped on the wrong branch). */
static bool reinit_uses(const solver_global *g, size_t m)
{
    return !g->cut_w[m] || g->ncut[m] >= GLOBAL_REINIT_PERSIST;
}

/* Re-initialises the bones flagged in bad (parents first, each after its
 * parent's kinematics): a rigid fit of its own visible markers and its
 * joint centre (where the parent puts it) when that gives three or more
 * points, else the smallest rotation bringing its one marker in line with
 * the joint centre. The rest keep their coordinates. */
static void reinit_bones(solver_global *g, const double *xyz)
{
    const solver_subject *s = g->subj;
    for (size_t b = 0; b < g->nb; b++) {
        if (!g->bad[b]) {
            fk_bone(g, b);
            continue;
        }
        fk_bone(g, b); /* the origin where the parent puts it */
        size_t n = 0;
        const double *p = g->p + 3 * b;
        for (size_t v = 0; v < g->nvis; v++) {
            size_t m = (size_t)g->vis[v];
            if ((size_t)s->markers[m].bone != b || !reinit_uses(g, m))
                continue;
            vm_copy(g->pa + 3 * n, mpos_of(g, m));
            vm_copy(g->pb + 3 * n, xyz + 3 * m);
            g->pw[n] = g->mw[m];
            n++;
        }
        double R[9], t[3];
        if (s->bones[b].parent < 0) {
            if (n >= 3 && solver_rigid_fit(g->pa, g->pb, g->pw, n, R, t, g->rwork) == SOLVER_OK) {
                vm_copy(g->rootp, t);
                set_from_rotation(g, b, R);
            }
        } else if (n >= 2) {
            vm_set(g->pa + 3 * n, 0, 0, 0);
            vm_copy(g->pb + 3 * n, p);
            g->pw[n] = GLOBAL_REINIT_JOINT_W;
            if (solver_rigid_fit(g->pa, g->pb, g->pw, n + 1, R, t, g->rwork) == SOLVER_OK)
                set_from_rotation(g, b, R);
        } else if (n == 1) {
            double x[3], a[3], d[3], A[9];
            vm_mat_mulv(a, g->R + 9 * b, g->pa);
            vm_sub(d, g->pb, p);
            vm_copy(x, a);
            if (vm_normalize(x) > 1e-9 && vm_normalize(d) > 1e-9) {
                vm_mat_align(A, x, d);
                vm_mat_mul(R, A, g->R + 9 * b);
                set_from_rotation(g, b, R);
            }
        }
        fk_bone(g, b);
    }
}

/* RMS residual of bone b's own visible markers (res current); -1 if none. */
static void bone_rms(solver_global *g, double *rms)
{
    const solver_subject *s = g->subj;
    memset(g->err, 0, g->nb * sizeof *g->err);
    memset(g->used, 0, g->nb * sizeof *g->used);
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        size_t b = (size_t)s->markers[m].bone;
        if (!reinit_uses(g, m))
            continue;
        g->err[b] += vm_dot(g->res + 3 * m, g->res + 3 * m);
        g->used[b]++;
    }
    for (size_t b = 0; b < g->nb; b++)
        rms[b] = g->used[b] ? sqrt(g->err[b] / g->used[b]) : -1;
}

/* Robust cost of the current kinematics over the visible markers the warm
 * solution did not reject (cut_w), whatever the current solution rejects,
 * so that two solutions compare on the same markers; leaves res current. */
static double full_cost(solver_global *g, const double *xyz)
{
    double c2 = g->o.huber_mm * g->o.huber_mm, cost = 0;
    residuals(g, xyz, g->o.huber_mm, false, false);
    for (size_t v = 0; v < g->nvis; v++) {
        size_t m = (size_t)g->vis[v];
        double e2 = vm_dot(g->res + 3 * m, g->res + 3 * m);
        if (reinit_uses(g, m))
            cost += g->mw[m] * 0.5 * c2 * log1p(e2 / c2);
    }
    return cost;
}

/* After a warm solve: bones whose own markers are off by more than
 * GLOBAL_REINIT_C robust scales (and GLOBAL_REINIT_MED times the frame's
 * median bone residual) are taken as trapped on a wrong branch; they (and
 * nothing else) are re-initialised from their markers and the frame solved
 * again from there, keeping whichever solution has the lower plain robust
 * cost. Returns the iterations used. */
static int try_reinit(solver_global *g, const double *xyz, double *cost)
{
    memcpy(g->cut_w, g->cut, g->nm * sizeof *g->cut);
    bone_rms(g, g->err);
    double thr = GLOBAL_REINIT_C * g->o.huber_mm;
    size_t nbad = 0;
    for (size_t b = 0; b < g->nb; b++) {
        /* Trapped: off by more than thr, and jumped against the bone's
         * own running level (a bone whose markers always sit that far,
         * soft tissue on a real subject, is not re-fitted every frame). */
        double lv = g->lvl[b] >= 0 ? g->lvl[b] : 0;
        g->bad[b] = g->err[b] > thr && g->err[b] > GLOBAL_REINIT_JUMP * lv;
        nbad += g->bad[b];
    }
    if (!nbad)
        return 0;
    memcpy(g->jq_w, g->jq, 4 * g->nb * sizeof *g->jq);
    memcpy(g->ang_w, g->ang, 2 * g->nb * sizeof *g->ang);
    memcpy(g->sl_w, g->sl, 3 * g->nb * sizeof *g->sl);
    vm_copy(g->rootp_w, g->rootp);
    double c0 = full_cost(g, xyz);
    reinit_bones(g, xyz);
    /* The prediction is what the bones are believed trapped at: no prior. */
    g->prior_on = false;
    double c1;
    int it = lm(g, xyz, g->o.max_iter, 0, 0, &c1);
    if (full_cost(g, xyz) < c0) {
        *cost = c1;
        return it;
    }
    memcpy(g->jq, g->jq_w, 4 * g->nb * sizeof *g->jq);
    memcpy(g->ang, g->ang_w, 2 * g->nb * sizeof *g->ang);
    memcpy(g->sl, g->sl_w, 3 * g->nb * sizeof *g->sl);
    vm_copy(g->rootp, g->rootp_w);
    memcpy(g->cut, g->cut_w, g->nm * sizeof *g->cut);
    fk(g);
    residuals(g, xyz, g->o.huber_mm, false, false);
    return it;
}

int solver_global_solve(solver_global *g, const double *xyz, double t_s, solver_pose *poses,
                        double *gaps, solver_global_stats *st)
{
    if (!g || !xyz || !poses)
        return SOLVER_EINVAL;
    if (g->have_t && !(t_s > g->last_t))
        solver_global_reset(g);
    g->have_t = true;
    g->last_t = t_s;
    const solver_subject *s = g->subj;

    gather(g, xyz);
    /* Uninformed joints take their predicted coordinates. */
    for (size_t b = 0; b < g->nb; b++)
        g->pred[b] = g->gb[b].has_markers && g->subvis[b] == 0 && predict(g, b, t_s);

    double cost = 0;
    int iters = 0;
    if (g->nvis == 0) {
        fk(g);
    } else if (!g->warm || g->subvis[0] == 0) {
        cold_start(g, xyz);
        /* Proximal to distal: the root first, then one level of joints
         * more each stage, so distal joints do not leap to their range
         * corners while the body is still far from its markers. */
        for (g->stage = 0; g->stage < g->maxdepth; g->stage++)
            iters += lm(g, xyz, GLOBAL_COLD_STAGE, GLOBAL_COLD_STAGE / 2, GLOBAL_COLD_STAGE, &cost);
        g->stage = INT32_MAX;
        int n = g->o.max_iter * 5 > GLOBAL_COLD_ITER ? g->o.max_iter * 5 : GLOBAL_COLD_ITER;
        iters += lm(g, xyz, n, 0, n / 2, &cost);
        g->warm = true;
    } else {
        /* Warm start: the last solution moved on by its last velocity. */
        for (size_t b = 0; b < g->nb; b++)
            if (g->subvis[b] > 0 && g->hist[b].n == 2)
                predict(g, b, t_s);
        memcpy(g->jq_p, g->jq, 4 * g->nb * sizeof *g->jq);
        memcpy(g->ang_p, g->ang, 2 * g->nb * sizeof *g->ang);
        g->prior_on = g->kp > 0;
        iters = lm(g, xyz, g->o.max_iter, 0, 0, &cost);
        iters += try_reinit(g, xyz, &cost);
        g->prior_on = false;
    }
    finish_frame(g, t_s, st, cost, iters);
    if (g->subvis[0] == 0 && g->st[0] == SOLVER_LOST)
        g->warm = false;

    for (size_t i = 0; i < g->nb; i++) {
        solver_pose *o = &poses[i];
        int par = s->bones[i].parent;
        vm_copy(o->p, g->p + 3 * i);
        vm_mat_to_quat(o->q, g->R + 9 * i);
        if (par < 0) {
            memcpy(o->q_rel, o->q, sizeof o->q_rel);
        } else {
            double qc[4], qp[4];
            vm_mat_to_quat(qp, g->R + 9 * (size_t)par);
            vm_quat_conj(qc, qp);
            vm_quat_mul(o->q_rel, qc, o->q);
            vm_quat_canon(o->q_rel);
        }
        o->state = g->st[i];
        o->err_mm = g->err[i];
        o->markers = g->used[i];
        if (gaps) {
            if (par >= 0 && g->st[i] != SOLVER_LOST && g->st[par] != SOLVER_LOST) {
                double j[3];
                vm_mat_mulv(j, g->R + 9 * (size_t)par, s->bones[i].joint_in_parent);
                vm_add(j, g->p + 3 * (size_t)par, j);
                gaps[i] = vm_dist(j, g->p + 3 * i);
            } else {
                gaps[i] = NAN;
            }
        }
    }
    return SOLVER_OK;
}
