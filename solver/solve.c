/* solve.c - per-frame bone solver ("local" mode).
 *
 * DESIGN. solver_new() turns the subject into flat per-bone tables (own
 * marker lists, children, rest rotations as matrices, the roll marker's rest
 * vector in bone-local coordinates) and allocates every buffer a frame can
 * need: point arrays sized to the largest marker set of a bone plus one joint
 * anchor, the LAPACK work array and the prediction history. solver_solve()
 * then only reads the subject and writes those buffers and the caller's
 * outputs, so it never allocates.
 *
 * Each bone is solved from the best information it has, parents first:
 *   1. three or more visible own markers that are not collinear: weighted
 *      rigid fit (solver_rigid_fit);
 *   2. else, with the parent tracked or predicted, its joint centre joins
 *      the points as an anchor: three or more usable points give a rigid fit;
 *   3. two points (or a collinear set reduced to two) fix the bone direction
 *      only; from a reference orientation (parent times the rest relative
 *      rotation, else this bone's previous rotation) the bone turns first
 *      about the joint's flexion axis, then by the smallest remaining swing,
 *      then rolls about its direction so the roll_ref marker lines up with
 *      its rest vector when that is well conditioned. An anchored bone whose
 *      roll_ref has a longer lever than its own off-axis markers takes this
 *      path too (roll_ref_wins);
 *   4. else extrapolation of the last two tracked poses (constant linear and
 *      angular velocity) for at most predict_max_s, then lost.
 * A bone with a forearm twist model (models.twist, solver/twist.h) is posed
 * by the model instead, before all of these, whenever its four markers are
 * seen; the model is parsed once here, its marker names mapped to indices.
 * The current pose of every bone is kept between frames (R, p), which is
 * both the "previous rotation" of step 3 and the frozen pose of a lost bone.
 *
 * Modes and skid. A subject in mode "global" gets a solver_global inside;
 * solver_solve and solver_reset forward to it, and the local tables above
 * are built but unused. The markers' bone-local positions live in mpos, a
 * copy of the static ones: when the subject has skin-skid laws, every frame
 * first rewrites mpos from the laws at the joint angles of the previous
 * frame's output (kept in prev; rest angles after a reset), and the local
 * fits read mpos, as the global solver does through
 * solver_global_set_marker_positions. Without laws mpos never changes, so
 * the local path computes the same bits as with the static positions.
 */
#include "solve.h"
#include "global.h"
#include "skid.h"
#include "twist.h"
#include "vecmath.h"

#include <stdbool.h>
#include <stdlib.h>

/* Two points closer than this (mm) give no direction. */
#define SOLVE_MIN_SPAN 1e-6
/* The roll marker's projection perpendicular to the bone direction must keep
 * this fraction of the vector's length, else the roll is left alone. */
#define SOLVE_ROLL_MIN_FRAC 0.15
/* Largest rotation (rad) a prediction may extrapolate. */
#define SOLVE_PREDICT_MAX_ANGLE (0.5 * M_PI)
/* Outlier rejection (docs/solver.md, "Mislabelled and swapped markers"). A
 * marker farther than this (mm) from where the bone's predicted pose puts
 * it is suspect this frame... */
#define SOLVE_GATE_MM 50.0
/* ...and is rejected when its residual in a rigid fit with the bone's other
 * points exceeds this (mm); with only two points a suspect is kept. */
#define SOLVE_CONSIST_MM 30.0
/* A bone fitted from four or more own markers drops its worst marker, suspect
 * or not, when its residual exceeds this (mm) and SOLVE_WORST_RATIO times
 * the RMS residual of the others. */
#define SOLVE_WORST_MM 15.0
#define SOLVE_WORST_RATIO 2.5
/* Off: on the real pyCGM Movement trial it dropped good shoulder markers
 * (residuals of 25-35 mm there), shoulders 10 -> 37 mm off Vicon's. */
#define SOLVE_WORST_RULE 0
/* At most this many markers rejected per bone and frame. */
#define SOLVE_MAX_DROPS 2
/* A marker rejected this many frames in a row is no longer suspect from the
 * prediction (the prediction is stale); only its fit residual can reject it. */
#define SOLVE_READMIT_FRAMES 25
/* A fit that keeps suspects and turns the bone farther from its predicted
 * rotation than SOLVE_ROT_RATE_DPS times the time since its last tracked
 * pose (never less than SOLVE_ROT_MIN_DEG) is not believed: its suspects
 * are rejected and the bone refitted. 600 deg/s is above the segment
 * angular velocities of walking and running (the shank peaks near
 * 400-500 deg/s); the check is against the constant-velocity prediction, so
 * it bounds the change of angular velocity over the step. The floor covers
 * the roll jitter of a nearly collinear bone (about 4 deg at 0.5 mm noise,
 * doubled by the extrapolation). */
#define SOLVE_ROT_RATE_DPS 600.0
#define SOLVE_ROT_MIN_DEG 15.0
/* Rejected markers that leave fewer than three real points stand in at
 * their predicted positions for this many frames in a row; after that they
 * are missing (anchored or two-point rule, else predicted, then lost):
 * stand-ins are the bone's own extrapolation fed back, and drift. */
#define SOLVE_STANDIN_FRAMES 3

typedef struct solver_hist {
    int n; /* tracked poses stored, 0..2; [1] is the newest */
    double t[2];
    double p[2][3];
    double q[2][4];
} solver_hist;

struct solver {
    const solver_subject *subj; /* borrowed */
    size_t nb, nm;
    solver_global *glob; /* global mode: every frame goes to it */
    solver_skid *skid;   /* skin-skid laws, NULL when the subject has none */
    int skid_passes;     /* 1: laws at the previous frame's angles; 2: again at this frame's */
    double *mpos;        /* [nm][3] bone-local marker positions used this frame */
    solver_pose *prev;   /* [nb] last frame's output (the skid laws' angles) */

    int *mstart, *mcount, *midx; /* own markers of bone i: midx[mstart[i]..+mcount[i]) */
    int *cstart, *ccount, *cidx; /* children of bone i, the same way */
    double *roll_rest;           /* [nb][3] roll_ref marker at rest, bone-local */
    bool *roll_hinge;            /* roll_ref rides a descendant bone */
    double *roll_axis;           /* [nb][3] flexion axis of the joint below
                                     on the way to it, bone-local */
    double *rest_R;              /* [nb][9] rest rotation */
    double *rel_R;               /* [nb][9] rest rotation relative to the parent */
    solver_twist_model *tw;      /* [nb] forearm twist models */
    bool *has_tw;                /* bone i has one */

    /* Current (after a frame: last) pose of every bone. */
    double *R; /* [nb][9] */
    double *p; /* [nb][3] */
    double *q; /* [nb][4] canonical */
    solver_state *st;
    double *err;
    int *used;
    solver_hist *hist;
    double last_t;
    bool have_t;
    const double *xyz; /* this frame's markers, during solver_solve */

    /* Outlier rejection. */
    bool *flag;       /* [nm] suspect: far from its bone's predicted pose */
    bool *rej;        /* [nm] rejected this frame (flag until its bone decides) */
    int *rej_run;     /* [nm] consecutive frames rejected */
    double *mpred;    /* [nm][3] predicted world position (valid when flag) */
    double *mdev;     /* [nm] distance from the prediction, mm */
    int *brej;        /* [nb] own markers rejected this frame */
    int *stand_run;   /* [nb] consecutive frames fitted with stand-ins */
    double *bq;       /* [nb][4] predicted rotation this frame (valid when bpred) */
    double *bdt;      /* [nb] time since the last tracked pose, s */
    bool *bpred;      /* [nb] the gate predicted the bone */
    bool *trust;      /* [nb] its history is of well-determined fits (turn check) */
    size_t rej_total; /* since solver_new or solver_reset */

    /* Snapshot of the per-bone state before a frame (second skid pass). */
    double *R_s, *p_s, *q_s, *err_s;
    solver_state *st_s;
    int *used_s;
    solver_hist *hist_s;
    int *stand_run_s;
    bool *trust_s;

    /* Per-bone scratch, maxpts points. */
    size_t maxpts;
    double *pa, *pb, *pw;
    int *pidx;    /* marker index, -1 for the anchor */
    double *work; /* solver_rigid_work_size() doubles */
};

const char *solver_state_name(solver_state s)
{
    switch (s) {
    case SOLVER_TRACKED: return "tracked";
    case SOLVER_PREDICTED: return "predicted";
    case SOLVER_LOST: return "lost";
    default: return "?";
    }
}

static void set_rest(solver *s, size_t i)
{
    const solver_bone *b = &s->subj->bones[i];
    memcpy(s->R + 9 * i, s->rest_R + 9 * i, 9 * sizeof(double));
    vm_copy(s->p + 3 * i, b->rest_p);
    memcpy(s->q + 4 * i, b->rest_q, 4 * sizeof(double));
    vm_quat_canon(s->q + 4 * i);
}

/* The skid laws' angles start at rest (every joint angle 0). */
static void prev_rest(solver *s)
{
    for (size_t i = 0; i < s->nb; i++) {
        const solver_bone *b = &s->subj->bones[i];
        solver_pose *o = &s->prev[i];
        memset(o, 0, sizeof *o);
        vm_copy(o->p, b->rest_p);
        memcpy(o->q, b->rest_q, sizeof o->q);
        memcpy(o->q_rel, b->parent < 0 ? b->rest_q : b->rest_q_rel, sizeof o->q_rel);
        vm_quat_canon(o->q);
        vm_quat_canon(o->q_rel);
        o->state = SOLVER_LOST;
    }
}

void solver_reset(solver *s)
{
    if (!s)
        return;
    solver_global_reset(s->glob);
    prev_rest(s);
    for (size_t i = 0; i < s->nb; i++) {
        s->hist[i].n = 0;
        set_rest(s, i);
        s->st[i] = SOLVER_LOST;
        s->err[i] = 0;
        s->used[i] = 0;
    }
    for (size_t k = 0; k < s->nm; k++) {
        s->flag[k] = s->rej[k] = false;
        s->rej_run[k] = 0;
    }
    for (size_t i = 0; i < s->nb; i++) {
        s->brej[i] = 0;
        s->stand_run[i] = 0;
        s->bpred[i] = false;
        s->trust[i] = false;
    }
    s->rej_total = 0;
    s->have_t = false;
    s->last_t = 0;
}

void solver_free(solver *s)
{
    if (!s)
        return;
    free(s->mstart);
    free(s->mcount);
    free(s->midx);
    free(s->cstart);
    free(s->ccount);
    free(s->cidx);
    free(s->roll_rest);
    free(s->roll_hinge);
    free(s->roll_axis);
    free(s->rest_R);
    free(s->rel_R);
    free(s->tw);
    free(s->has_tw);
    free(s->R);
    free(s->p);
    free(s->q);
    free(s->st);
    free(s->err);
    free(s->used);
    free(s->hist);
    free(s->pa);
    free(s->pb);
    free(s->pw);
    free(s->pidx);
    free(s->work);
    free(s->mpos);
    free(s->prev);
    free(s->R_s);
    free(s->p_s);
    free(s->q_s);
    free(s->err_s);
    free(s->st_s);
    free(s->used_s);
    free(s->hist_s);
    free(s->stand_run_s);
    free(s->trust_s);
    free(s->flag);
    free(s->rej);
    free(s->rej_run);
    free(s->mpred);
    free(s->mdev);
    free(s->brej);
    free(s->stand_run);
    free(s->bq);
    free(s->bdt);
    free(s->bpred);
    free(s->trust);
    solver_skid_free(s->skid);
    solver_global_free(s->glob);
    free(s);
}

void solver_opts_init(solver_opts *o)
{
    if (!o)
        return;
    o->mode = NULL;
    o->skid = -1;
    o->skid_passes = 1;
}

const char *solver_mode(const solver *s) { return s && s->glob ? "global" : "local"; }

int solver_rejected(const solver *s, size_t bone)
{
    return s && !s->glob && bone < s->nb ? s->brej[bone] : 0;
}

size_t solver_rejected_total(const solver *s) { return s && !s->glob ? s->rej_total : 0; }

size_t solver_skid_markers(const solver *s)
{
    return s && s->skid ? solver_skid_count(s->skid) : 0;
}

/* Roll marker of bone i at rest, in this bone's frame: R_rest^T (m_rest -
 * rest_p), with m_rest from the rest pose of the marker's own bone and the
 * marker's bone-local position of this frame (mpos). */
static void roll_rest_update(solver *s, size_t i)
{
    const solver_subject *subject = s->subj;
    const solver_bone *b = &subject->bones[i];
    if (b->roll_ref < 0)
        return;
    const solver_marker *m = &subject->markers[b->roll_ref];
    const solver_bone *mb = &subject->bones[m->bone];
    double w[3], d[3];
    vm_mat_mulv(w, s->rest_R + 9 * (size_t)m->bone, s->mpos + 3 * (size_t)b->roll_ref);
    vm_add(w, w, mb->rest_p);
    vm_sub(d, w, b->rest_p);
    vm_mat_tmulv(s->roll_rest + 3 * i, s->rest_R + 9 * i, d);
}

int solver_new(const solver_subject *subject, solver **out)
{
    return solver_new_opts(subject, NULL, out);
}

/* Which mode: 1 global, 0 local, -1 neither. */
static int mode_of(const solver_subject *subject, const solver_opts *o)
{
    const char *m = o->mode ? o->mode : subject->mode;
    if (strcmp(m, "global") == 0)
        return 1;
    return strcmp(m, "local") == 0 || (!o->mode && m[0] == '\0') ? 0 : -1;
}

/* Skid laws, the marker positions they drive, the last frame's poses and
 * the snapshot of the second pass; global mode last. */
static int new_modes(solver *s, const solver_opts *o, int global)
{
    const solver_subject *subject = s->subj;
    size_t nb = s->nb, nm = s->nm;
    s->skid_passes = o->skid_passes;
    s->mpos = calloc(3 * (nm ? nm : 1), sizeof *s->mpos);
    s->prev = calloc(nb, sizeof *s->prev);
    s->R_s = calloc(9 * nb, sizeof *s->R_s);
    s->p_s = calloc(3 * nb, sizeof *s->p_s);
    s->q_s = calloc(4 * nb, sizeof *s->q_s);
    s->err_s = calloc(nb, sizeof *s->err_s);
    s->st_s = calloc(nb, sizeof *s->st_s);
    s->used_s = calloc(nb, sizeof *s->used_s);
    s->hist_s = calloc(nb, sizeof *s->hist_s);
    s->stand_run_s = calloc(nb, sizeof *s->stand_run_s);
    s->trust_s = calloc(nb, sizeof *s->trust_s);
    if (!s->mpos || !s->prev || !s->R_s || !s->p_s || !s->q_s || !s->err_s || !s->st_s ||
        !s->used_s || !s->hist_s || !s->stand_run_s || !s->trust_s)
        return SOLVER_ENOMEM;
    for (size_t k = 0; k < nm; k++)
        vm_copy(s->mpos + 3 * k, subject->markers[k].pos);
    if (o->skid != 0) {
        int r = solver_skid_new(subject, &s->skid, NULL);
        if (r < 0)
            return r == SOLVER_ENOMEM ? r : SOLVER_ESCHEMA;
        if (solver_skid_count(s->skid) == 0) {
            solver_skid_free(s->skid);
            s->skid = NULL;
        }
    }
    if (!global)
        return SOLVER_OK;
    int r = solver_global_new(subject, NULL, &s->glob);
    if (r < 0)
        return r;
    /* The global fit reads the positions every frame; solver_solve fills
     * them from the laws first. */
    if (s->skid)
        solver_global_set_marker_positions(s->glob, s->mpos);
    return SOLVER_OK;
}

int solver_new_opts(const solver_subject *subject, const solver_opts *opts, solver **out)
{
    solver_opts def;
    solver_opts_init(&def);
    const solver_opts *o = opts ? opts : &def;
    if (!subject || !out || !subject->bones || subject->nbones == 0 ||
        (subject->nmarkers && !subject->markers) || o->skid_passes < 1 || o->skid_passes > 2)
        return SOLVER_EINVAL;
    int global = mode_of(subject, o);
    if (global < 0)
        return SOLVER_EINVAL;
    size_t nb = subject->nbones, nm = subject->nmarkers;
    /* The per-frame loop relies on these; subject_finish checks them too. */
    for (size_t i = 0; i < nb; i++) {
        const solver_bone *b = &subject->bones[i];
        if (b->parent < -1 || b->parent >= (int)i || b->roll_ref < -1 || b->roll_ref >= (int)nm)
            return SOLVER_EINVAL;
    }
    for (size_t k = 0; k < nm; k++)
        if (subject->markers[k].bone < 0 || subject->markers[k].bone >= (int)nb)
            return SOLVER_EINVAL;

    solver *s = calloc(1, sizeof *s);
    if (!s)
        return SOLVER_ENOMEM;
    s->subj = subject;
    s->nb = nb;
    s->nm = nm;
    s->mstart = calloc(nb, sizeof *s->mstart);
    s->mcount = calloc(nb, sizeof *s->mcount);
    s->midx = calloc(nm ? nm : 1, sizeof *s->midx);
    s->cstart = calloc(nb, sizeof *s->cstart);
    s->ccount = calloc(nb, sizeof *s->ccount);
    s->cidx = calloc(nb, sizeof *s->cidx);
    s->roll_rest = calloc(3 * nb, sizeof *s->roll_rest);
    s->roll_hinge = calloc(nb, sizeof *s->roll_hinge);
    s->roll_axis = calloc(3 * nb, sizeof *s->roll_axis);
    s->rest_R = calloc(9 * nb, sizeof *s->rest_R);
    s->rel_R = calloc(9 * nb, sizeof *s->rel_R);
    s->R = calloc(9 * nb, sizeof *s->R);
    s->p = calloc(3 * nb, sizeof *s->p);
    s->q = calloc(4 * nb, sizeof *s->q);
    s->st = calloc(nb, sizeof *s->st);
    s->err = calloc(nb, sizeof *s->err);
    s->used = calloc(nb, sizeof *s->used);
    s->hist = calloc(nb, sizeof *s->hist);
    s->work = calloc(solver_rigid_work_size(), sizeof *s->work);
    s->tw = calloc(nb, sizeof *s->tw);
    s->has_tw = calloc(nb, sizeof *s->has_tw);
    s->flag = calloc(nm ? nm : 1, sizeof *s->flag);
    s->rej = calloc(nm ? nm : 1, sizeof *s->rej);
    s->rej_run = calloc(nm ? nm : 1, sizeof *s->rej_run);
    s->mpred = calloc(3 * (nm ? nm : 1), sizeof *s->mpred);
    s->mdev = calloc(nm ? nm : 1, sizeof *s->mdev);
    s->brej = calloc(nb, sizeof *s->brej);
    s->stand_run = calloc(nb, sizeof *s->stand_run);
    s->bq = calloc(4 * nb, sizeof *s->bq);
    s->bdt = calloc(nb, sizeof *s->bdt);
    s->bpred = calloc(nb, sizeof *s->bpred);
    s->trust = calloc(nb, sizeof *s->trust);
    int rc = SOLVER_ENOMEM;
    if (!s->mstart || !s->mcount || !s->midx || !s->cstart || !s->ccount || !s->cidx ||
        !s->roll_rest || !s->roll_hinge || !s->roll_axis || !s->rest_R || !s->rel_R || !s->R ||
        !s->p || !s->q || !s->st || !s->err || !s->used || !s->hist || !s->work || !s->tw ||
        !s->has_tw || !s->flag || !s->rej || !s->rej_run || !s->mpred || !s->mdev || !s->brej ||
        !s->stand_run || !s->bq || !s->bdt || !s->bpred || !s->trust)
        goto fail;

    /* Twist models: parsed once, marker names mapped to indices. A model
     * that does not parse, or names markers the subject lacks, makes the
     * subject unusable (solver_twist_model_parse says where). */
    for (size_t i = 0; i < nb; i++) {
        int r = solver_twist_model_parse(subject->bones[i].models_json, subject, &s->tw[i], NULL);
        if (r < 0) {
            rc = r == SOLVER_ENOMEM ? r : SOLVER_ESCHEMA;
            goto fail;
        }
        s->has_tw[i] = r == 1;
    }

    /* Own markers, grouped by bone in marker order (counting sort). */
    for (size_t k = 0; k < nm; k++)
        s->mcount[subject->markers[k].bone]++;
    size_t maxm = 0;
    for (size_t i = 0, acc = 0; i < nb; i++) {
        s->mstart[i] = (int)acc;
        acc += (size_t)s->mcount[i];
        if ((size_t)s->mcount[i] > maxm)
            maxm = (size_t)s->mcount[i];
        s->mcount[i] = 0;
    }
    for (size_t k = 0; k < nm; k++) {
        int b = subject->markers[k].bone;
        s->midx[s->mstart[b] + s->mcount[b]++] = (int)k;
    }

    /* Children, the same way. */
    for (size_t i = 0; i < nb; i++)
        if (subject->bones[i].parent >= 0)
            s->ccount[subject->bones[i].parent]++;
    for (size_t i = 0, acc = 0; i < nb; i++) {
        s->cstart[i] = (int)acc;
        acc += (size_t)s->ccount[i];
        s->ccount[i] = 0;
    }
    for (size_t i = 0; i < nb; i++) {
        int par = subject->bones[i].parent;
        if (par >= 0)
            s->cidx[s->cstart[par] + s->ccount[par]++] = (int)i;
    }

    for (size_t i = 0; i < nb; i++) {
        const solver_bone *b = &subject->bones[i];
        double q[4];
        memcpy(q, b->rest_q, sizeof q);
        vm_quat_canon(q);
        vm_quat_to_mat(s->rest_R + 9 * i, q);
        memcpy(q, b->rest_q_rel, sizeof q);
        vm_quat_canon(q);
        vm_quat_to_mat(s->rel_R + 9 * i, q);
    }
    rc = new_modes(s, o, global);
    if (rc < 0)
        goto fail;
    rc = SOLVER_ENOMEM;
    for (size_t i = 0; i < nb; i++) {
        const solver_bone *b = &subject->bones[i];
        if (b->roll_ref < 0)
            continue;
        const solver_marker *m = &subject->markers[b->roll_ref];
        roll_rest_update(s, i);
        /* A descendant: the joint flexes about the local z of the child on
         * the way down, which in this bone's frame is rel_R(child) z. */
        for (int c = m->bone, a = subject->bones[c].parent; a >= 0;
             c = a, a = subject->bones[a].parent)
            if (a == (int)i) {
                s->roll_hinge[i] = true;
                vm_mat_col(s->roll_axis + 3 * i, s->rel_R + 9 * (size_t)c, 2);
            }
    }

    s->maxpts = 2 * maxm + 2; /* own markers, their predictions, a rigid roll_ref, the anchor */
    s->pa = calloc(3 * s->maxpts, sizeof *s->pa);
    s->pb = calloc(3 * s->maxpts, sizeof *s->pb);
    s->pw = calloc(s->maxpts, sizeof *s->pw);
    s->pidx = calloc(s->maxpts, sizeof *s->pidx);
    if (!s->pa || !s->pb || !s->pw || !s->pidx)
        goto fail;

    solver_reset(s);
    *out = s;
    return SOLVER_OK;
fail:
    solver_free(s);
    return rc;
}

/* The rotation matrix and quaternion of bone i become consistent with R. */
static void store_R(solver *s, size_t i, const double R[9])
{
    memcpy(s->R + 9 * i, R, 9 * sizeof(double));
    vm_mat_to_quat(s->q + 4 * i, R);
}

static void store_q(solver *s, size_t i, const double q[4])
{
    double *qi = s->q + 4 * i;
    memcpy(qi, q, 4 * sizeof(double));
    vm_quat_canon(qi);
    vm_quat_to_mat(s->R + 9 * i, qi);
}

/* Marker k is seen this frame and not rejected as an outlier. */
static bool seen(const solver *s, const double *xyz, int k)
{
    return vm_isfinite3(xyz + 3 * (size_t)k) && !s->rej[k];
}

/* Where the parent's current pose puts bone i's joint centre. A bone with an
 * anchor_marker (a marker on the parent, seen this frame) has a sliding
 * joint: the centre moves with that marker's deviation from where the
 * parent's fit puts it (the shoulder follows the acromion marker as the
 * shoulder girdle moves on the thorax, as Plug-in Gait's rule has it). */
static void joint_world(const solver *s, size_t i, double out[3])
{
    const solver_bone *b = &s->subj->bones[i];
    const double *Rp = s->R + 9 * (size_t)b->parent, *pp = s->p + 3 * (size_t)b->parent;
    vm_mat_mulv(out, Rp, b->joint_in_parent);
    vm_add(out, out, pp);
    int am = b->anchor_marker;
    if (am >= 0 && s->xyz && seen(s, s->xyz, am)) {
        double pred[3], dev[3];
        vm_mat_mulv(pred, Rp, s->mpos + 3 * (size_t)am);
        vm_add(pred, pred, pp);
        vm_sub(dev, s->xyz + 3 * (size_t)am, pred);
        vm_add(out, out, dev);
    }
}

/* RMS distance of the own markers among the n points under (R, t). */
static double own_rms(const solver *s, size_t n, const double R[9], const double t[3], int *count)
{
    double sum = 0;
    int c = 0;
    for (size_t k = 0; k < n; k++) {
        if (s->pidx[k] < 0)
            continue;
        double f[3];
        vm_mat_mulv(f, R, s->pa + 3 * k);
        vm_add(f, f, t);
        vm_sub(f, f, s->pb + 3 * k);
        sum += vm_dot(f, f);
        c++;
    }
    *count = c;
    return c ? sqrt(sum / c) : 0.0;
}

/* Two-point solve of bone i from points k0, k1 of the scratch arrays (k0 is
 * the anchor when anchored). Rref is the reference orientation. Returns
 * false when the points coincide. */
static bool solve_two(solver *s, size_t i, size_t k0, size_t k1, bool anchored,
                      const double Rref[9], const double *xyz, double R[9], double t[3])
{
    const double *prior = s->st[i] == SOLVER_TRACKED && s->hist[i].n ? s->R + 9 * i : Rref;
    const double *a0 = s->pa + 3 * k0, *a1 = s->pa + 3 * k1;
    const double *b0 = s->pb + 3 * k0, *b1 = s->pb + 3 * k1;
    double ul[3], uw[3], dref[3], M[9];
    vm_sub(ul, a1, a0);
    vm_sub(uw, b1, b0);
    if (vm_normalize(ul) < SOLVE_MIN_SPAN || vm_normalize(uw) < SOLVE_MIN_SPAN)
        return false;
    vm_mat_mulv(dref, Rref, ul);
    vm_normalize(dref);

    /* Flexion first: turn about the joint's flexion axis h (the parent's
     * local z, which is the reference's z) as far as the measured direction
     * asks, then the smallest remaining swing. A pure hinge is recovered
     * exactly; a minimal rotation alone would add a spurious roll whenever
     * the two points are not perpendicular to the hinge. */
    double h[3], R1[9], d1[3];
    vm_mat_col(h, Rref, 2);
    memcpy(R1, Rref, sizeof R1);
    vm_copy(d1, dref);
    {
        double pr[3], pw[3];
        vm_axpy(pr, dref, -vm_dot(dref, h), h);
        vm_axpy(pw, uw, -vm_dot(uw, h), h);
        if (vm_norm(pr) >= SOLVE_ROLL_MIN_FRAC && vm_norm(pw) >= SOLVE_ROLL_MIN_FRAC) {
            double c[3], q[4], Q[9];
            vm_cross(c, pr, pw);
            vm_quat_axis_angle(q, h, atan2(vm_dot(c, h), vm_dot(pr, pw)));
            vm_quat_to_mat(Q, q);
            vm_mat_mul(R1, Q, Rref);
            vm_mat_mulv(d1, Q, dref);
        }
    }
    vm_mat_align(M, d1, uw);
    vm_mat_mul(R, M, R1);

    /* Axial roll from the roll marker, measured from point k0 (on the
     * axis). A marker on a descendant bone moves with the joint below: only
     * its coordinate along that joint's flexion axis (the child's local z)
     * is kept by a hinge, so the roll is the one that restores it (of the
     * two, the one nearer the prior: this bone's last tracked rotation, else
     * the reference). Any other marker keeps its whole vector: the roll
     * lines up its projection off the axis with the rest one (the method's
     * marker vector against its rest vector). */
    int rr = s->subj->bones[i].roll_ref;
    if (rr >= 0 && seen(s, xyz, rr) && s->roll_hinge[i]) {
        double vl[3], vw[3], h0[3], uh[3];
        vm_sub(vl, s->roll_rest + 3 * i, a0);
        vm_sub(vw, xyz + 3 * (size_t)rr, b0);
        vm_mat_mulv(h0, R, s->roll_axis + 3 * i);
        vm_cross(uh, uw, h0);
        double A = vm_dot(h0, vw), B = vm_dot(uh, vw), C = vm_dot(uw, h0) * vm_dot(uw, vw);
        double K = hypot(A - C, B);
        if (K >= SOLVE_ROLL_MIN_FRAC * vm_norm(vw)) {
            double r = (vm_dot(vl, s->roll_axis + 3 * i) - C) / K;
            r = r > 1 ? 1 : r < -1 ? -1 : r;
            double phi0 = atan2(B, A - C), d = acos(r);
            double best[9], best_tr = -4;
            for (int k = -1; k <= 1; k += 2) {
                double q[4], Q[9], Rn[9], D[9];
                vm_quat_axis_angle(q, uw, phi0 + k * d);
                vm_quat_to_mat(Q, q);
                vm_mat_mul(Rn, Q, R);
                vm_mat_tmul(D, Rn, prior); /* trace grows as the angle shrinks */
                double tr = D[0] + D[4] + D[8];
                if (tr > best_tr) {
                    best_tr = tr;
                    memcpy(best, Rn, sizeof best);
                }
            }
            memcpy(R, best, sizeof best);
        }
    } else if (rr >= 0 && seen(s, xyz, rr)) {
        double vl[3], vr[3], vw[3], pr[3], pw[3];
        vm_sub(vl, s->roll_rest + 3 * i, a0);
        vm_mat_mulv(vr, R, vl);
        vm_sub(vw, xyz + 3 * (size_t)rr, b0);
        vm_axpy(pr, vr, -vm_dot(vr, uw), uw);
        vm_axpy(pw, vw, -vm_dot(vw, uw), uw);
        double nr = vm_norm(pr), nw = vm_norm(pw);
        if (nr >= SOLVE_ROLL_MIN_FRAC * vm_norm(vr) && nw >= SOLVE_ROLL_MIN_FRAC * vm_norm(vw) &&
            nr > 0 && nw > 0) {
            double c[3], q[4], Q[9], Rn[9];
            vm_cross(c, pr, pw);
            double ang = atan2(vm_dot(c, uw), vm_dot(pr, pw));
            vm_quat_axis_angle(q, uw, ang);
            vm_quat_to_mat(Q, q);
            vm_mat_mul(Rn, Q, R);
            memcpy(R, Rn, sizeof Rn);
        }
    }

    double ra[3];
    if (anchored) {
        vm_mat_mulv(ra, R, a0);
        vm_sub(t, b0, ra);
    } else {
        double w0 = s->pw[k0], w1 = s->pw[k1], ca[3], cb[3];
        double ws = w0 + w1;
        for (int c = 0; c < 3; c++) {
            ca[c] = (w0 * a0[c] + w1 * a1[c]) / ws;
            cb[c] = (w0 * b0[c] + w1 * b1[c]) / ws;
        }
        vm_mat_mulv(ra, R, ca);
        vm_sub(t, cb, ra);
    }
    return true;
}

/* Anchored bone i with n points (the anchor last): does its roll_ref marker
 * fix the axial roll with a longer lever than the bone's own off-axis
 * markers? Then the two-point rule (anchor, farthest marker, roll from
 * roll_ref) is better conditioned than the rigid fit - e.g. an upper-arm
 * marker 15 mm off the shoulder-elbow line against a wrist 150 mm off it. */
static bool roll_ref_wins(const solver *s, size_t i, size_t n, const double *xyz)
{
    int rr = s->subj->bones[i].roll_ref;
    if (rr < 0 || !s->roll_hinge[i] || !seen(s, xyz, rr))
        return false;
    const double *b0 = s->pb + 3 * (n - 1);
    size_t far = 0;
    double best = -1;
    for (size_t k = 0; k + 1 < n; k++) {
        double d = vm_dist(s->pb + 3 * k, b0);
        if (d > best) {
            best = d;
            far = k;
        }
    }
    double u[3];
    vm_sub(u, s->pb + 3 * far, b0);
    if (vm_normalize(u) < SOLVE_MIN_SPAN)
        return false;
    double lever_own = 0;
    for (size_t k = 0; k + 1 < n; k++) {
        double v[3], pv[3];
        vm_sub(v, s->pb + 3 * k, b0);
        vm_axpy(pv, v, -vm_dot(v, u), u);
        double l = vm_norm(pv);
        if (l > lever_own)
            lever_own = l;
    }
    double v[3], pv[3];
    vm_sub(v, xyz + 3 * (size_t)rr, b0);
    vm_axpy(pv, v, -vm_dot(v, u), u);
    double lever_rr = vm_norm(pv);
    return lever_rr >= SOLVE_ROLL_MIN_FRAC * vm_norm(v) && lever_rr > 2 * lever_own;
}

static void hist_push(solver_hist *h, double t, const double p[3], const double q[4])
{
    if (h->n == 2 || h->n == 1) {
        h->t[0] = h->t[1];
        vm_copy(h->p[0], h->p[1]);
        memcpy(h->q[0], h->q[1], sizeof h->q[0]);
    }
    h->t[1] = t;
    vm_copy(h->p[1], p);
    memcpy(h->q[1], q, sizeof h->q[1]);
    if (h->n < 2)
        h->n++;
}

/* Bone i's pose at t extrapolated from its last tracked poses (constant
 * linear and angular velocity, the angle capped). False without a tracked
 * pose within predict_max_s. */
static bool extrapolate(const solver *s, size_t i, double t, double q[4], double pos[3])
{
    const solver_hist *h = &s->hist[i];
    double dt = t - h->t[1];
    if (h->n == 0 || !(dt <= s->subj->predict_max_s))
        return false;
    memcpy(q, h->q[1], 4 * sizeof *q);
    vm_copy(pos, h->p[1]);
    if (h->n == 2) {
        double span = h->t[1] - h->t[0];
        double qc[4], dq[4];
        vm_quat_conj(qc, h->q[0]);
        vm_quat_mul(dq, h->q[1], qc); /* world-frame step from [0] to [1] */
        vm_quat_canon(dq);
        double sn = sqrt(dq[0] * dq[0] + dq[1] * dq[1] + dq[2] * dq[2]);
        double ang = 2 * atan2(sn, dq[3]);
        if (sn > 0 && span > 0) {
            double axis[3] = {dq[0] / sn, dq[1] / sn, dq[2] / sn}, e[4];
            double a = ang * dt / span;
            if (a > SOLVE_PREDICT_MAX_ANGLE)
                a = SOLVE_PREDICT_MAX_ANGLE;
            vm_quat_axis_angle(e, axis, a);
            vm_quat_mul(q, e, q);
        }
        if (span > 0) {
            double v[3];
            vm_sub(v, h->p[1], h->p[0]);
            vm_axpy(pos, pos, dt / span, v);
        }
    }
    return true;
}

/* Bone i has no usable points: extrapolate, or declare it lost. */
static void predict(solver *s, size_t i, double t, bool par_ok)
{
    s->err[i] = 0;
    s->used[i] = 0;
    if (s->hist[i].n == 0) {
        set_rest(s, i);
        s->st[i] = SOLVER_LOST;
        return;
    }
    double q[4], pos[3];
    if (!extrapolate(s, i, t, q, pos)) {
        /* Keep the pose of the last frame (the last prediction). */
        s->st[i] = SOLVER_LOST;
        return;
    }
    store_q(s, i, q);
    if (par_ok) {
        double anc[3], ra[3];
        joint_world(s, i, anc);
        vm_mat_mulv(ra, s->R + 9 * i, s->subj->bones[i].proximal);
        vm_sub(pos, anc, ra);
    }
    vm_copy(s->p + 3 * i, pos);
    s->st[i] = SOLVER_PREDICTED;
}

/* Before a frame: every marker far from where its bone's predicted pose
 * puts it is suspect (flag; rej too until its bone decides, so a bone
 * solved earlier that borrows it as roll_ref sees it as missing). A marker
 * rejected SOLVE_READMIT_FRAMES frames in a row is not suspect: the
 * prediction is what is stale by then. */
static void gate(solver *s, const double *xyz, double t)
{
    for (size_t i = 0; i < s->nb; i++) {
        s->brej[i] = 0;
        double q[4], pos[3], R[9];
        /* Only a bone tracked in the last frame with a velocity predicts
         * well enough to judge its markers by. */
        bool live =
            s->st[i] == SOLVER_TRACKED || (s->st[i] == SOLVER_PREDICTED && s->stand_run[i] > 0);
        bool pred = s->mcount[i] > 0 && live && s->hist[i].n == 2 && extrapolate(s, i, t, q, pos);
        if (pred) {
            vm_quat_canon(q);
            vm_quat_to_mat(R, q);
            memcpy(s->bq + 4 * i, q, sizeof q);
            s->bdt[i] = t - s->hist[i].t[1];
        }
        s->bpred[i] = pred;
        for (int j = 0; j < s->mcount[i]; j++) {
            int k = s->midx[s->mstart[i] + j];
            const double *x = xyz + 3 * (size_t)k;
            double *mp = s->mpred + 3 * (size_t)k;
            bool f = false;
            if (pred && vm_isfinite3(x)) {
                vm_mat_mulv(mp, R, s->mpos + 3 * (size_t)k);
                vm_add(mp, mp, pos);
                s->mdev[k] = vm_dist(mp, x);
                f = s->mdev[k] > SOLVE_GATE_MM && s->rej_run[k] < SOLVE_READMIT_FRAMES;
            }
            s->flag[k] = s->rej[k] = f;
        }
    }
}

/* After a frame: rejection runs and the running total. */
static void gate_done(solver *s)
{
    for (size_t k = 0; k < s->nm; k++)
        s->rej_run[k] = s->rej[k] ? s->rej_run[k] + 1 : 0;
    for (size_t i = 0; i < s->nb; i++)
        s->rej_total += (size_t)s->brej[i];
}

/* Bone i by its twist model, when its four markers are seen. err_mm and
 * markers report the bone's own visible markers against the model's pose
 * (they are not fitted). Returns false to fall back to the rules. */
static bool solve_twist(solver *s, size_t i, const double *xyz, double t_s)
{
    const solver_twist_model *m = &s->tw[i];
    double mk[4][3], R[9], t[3];
    for (int k = 0; k < 4; k++) {
        const double *x = xyz + 3 * (size_t)m->idx[k];
        if (!seen(s, xyz, m->idx[k]))
            return false;
        vm_copy(mk[k], x);
    }
    if (solver_twist_pose(m, (const double(*)[3])mk, R, t, NULL) != SOLVER_OK)
        return false;
    double sum = 0;
    int c = 0;
    for (int j = 0; j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        const double *x = xyz + 3 * (size_t)k;
        if (!vm_isfinite3(x))
            continue;
        double f[3];
        vm_mat_mulv(f, R, s->mpos + 3 * (size_t)k);
        vm_add(f, f, t);
        vm_sub(f, f, x);
        sum += vm_dot(f, f);
        c++;
    }
    s->err[i] = c ? sqrt(sum / c) : 0.0;
    s->used[i] = c;
    store_R(s, i, R);
    vm_copy(s->p + 3 * i, t);
    s->st[i] = SOLVER_TRACKED;
    hist_push(&s->hist[i], t_s, s->p + 3 * i, s->q + 4 * i);
    return true;
}

/* Fits bone i to its seen own markers (and stand-ins for rejected ones),
 * with the joint anchor and a rigid roll_ref when they are needed, by the
 * rules of the DESIGN paragraph. On true R, t hold the pose and the scratch
 * arrays the n points behind it (*np); *nown counts the real own markers
 * gathered, *own_fit says whether the rigid fit was of own points only and
 * *two whether the two-point rule gave the pose. */
static bool fit_points(solver *s, size_t i, const double *xyz, bool par_ok, double R[9],
                       double t[3], size_t *np, size_t *nown, bool *own_fit, bool *two)
{
    const solver_subject *subj = s->subj;
    const solver_bone *b = &subj->bones[i];
    int par = b->parent;
    *two = false;
    size_t n = 0;
    for (int j = 0; j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        if (!seen(s, xyz, k))
            continue;
        vm_copy(s->pa + 3 * n, s->mpos + 3 * (size_t)k);
        vm_copy(s->pb + 3 * n, xyz + 3 * (size_t)k);
        s->pw[n] = subj->markers[k].weight;
        s->pidx[n] = k;
        n++;
    }
    *nown = n;
    /* Too few real points: a rejected marker stands in at its predicted
     * position (not counted as used), which keeps the degree of freedom it
     * fixed moving as it did, for the first SOLVE_STANDIN_FRAMES frames of
     * a run; after that it is simply missing (the stand-ins would be the
     * bone's own extrapolation fed back). */
    for (int j = 0; n < 3 && s->stand_run[i] < SOLVE_STANDIN_FRAMES && j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        if (!s->rej[k] || !s->flag[k])
            continue;
        vm_copy(s->pa + 3 * n, s->mpos + 3 * (size_t)k);
        vm_copy(s->pb + 3 * n, s->mpred + 3 * (size_t)k);
        s->pw[n] = subj->markers[k].weight;
        s->pidx[n] = -3;
        n++;
    }

    bool ok = false;
    *own_fit = false;
    if (n >= 3) {
        ok = solver_rigid_fit(s->pa, s->pb, s->pw, n, R, t, s->work) == SOLVER_OK;
        *own_fit = ok;
    }
    if (!ok && par_ok) {
        /* A roll_ref that is not on a descendant keeps its whole vector in
         * this bone's frame: it is one more point of the fit (not counted
         * as an own marker). */
        int rr = b->roll_ref;
        if (rr >= 0 && !s->roll_hinge[i] && seen(s, xyz, rr)) {
            vm_copy(s->pa + 3 * n, s->roll_rest + 3 * i);
            vm_copy(s->pb + 3 * n, xyz + 3 * (size_t)rr);
            s->pw[n] = subj->markers[rr].weight;
            s->pidx[n] = -2;
            n++;
        }
        vm_copy(s->pa + 3 * n, b->proximal);
        joint_world(s, i, s->pb + 3 * n);
        s->pw[n] = b->joint_weight;
        s->pidx[n] = -1;
        n++;
        if (n >= 3 && !roll_ref_wins(s, i, n, xyz))
            ok = solver_rigid_fit(s->pa, s->pb, s->pw, n, R, t, s->work) == SOLVER_OK;
    }
    if (!ok && n >= 2) {
        /* Two points: the anchor (last) with the own marker farthest from
         * it, or the farthest pair of own markers. */
        size_t k0 = 0, k1 = 1;
        if (par_ok) {
            k0 = n - 1;
            double best = -1;
            for (size_t k = 0; k + 1 < n; k++) {
                double d = vm_dist(s->pb + 3 * k, s->pb + 3 * k0);
                if (d > best) {
                    best = d;
                    k1 = k;
                }
            }
        } else if (n > 2) {
            double best = -1;
            for (size_t a = 0; a < n; a++)
                for (size_t c = a + 1; c < n; c++) {
                    double d = vm_dist(s->pb + 3 * a, s->pb + 3 * c);
                    if (d > best) {
                        best = d;
                        k0 = a;
                        k1 = c;
                    }
                }
        }
        double Rref[9];
        if (par_ok)
            vm_mat_mul(Rref, s->R + 9 * (size_t)par, s->rel_R + 9 * i);
        else
            memcpy(Rref, s->R + 9 * i, sizeof Rref);
        if (solve_two(s, i, k0, k1, par_ok, Rref, xyz, R, t)) {
            ok = true;
            /* Only the pair counts as used: move it to the front so the
             * residual sees just those two points. */
            if (k0 != 0 || k1 != 1) {
                double ta[6], tb[6], tw[2];
                int ti[2] = {s->pidx[k0], s->pidx[k1]};
                vm_copy(ta, s->pa + 3 * k0);
                vm_copy(ta + 3, s->pa + 3 * k1);
                vm_copy(tb, s->pb + 3 * k0);
                vm_copy(tb + 3, s->pb + 3 * k1);
                tw[0] = s->pw[k0];
                tw[1] = s->pw[k1];
                memcpy(s->pa, ta, sizeof ta);
                memcpy(s->pb, tb, sizeof tb);
                memcpy(s->pw, tw, sizeof tw);
                memcpy(s->pidx, ti, sizeof ti);
            }
            n = 2;
            *two = true;
        }
    }
    *np = n;
    return ok;
}

/* Residual (mm) of point k of the scratch arrays under R, t. */
static double point_res(const solver *s, size_t k, const double R[9], const double t[3])
{
    double f[3];
    vm_mat_mulv(f, R, s->pa + 3 * k);
    vm_add(f, f, t);
    return vm_dist(f, s->pb + 3 * k);
}

/* The marker to reject after a fit of n points, or -1. A suspect marker
 * whose residual exceeds SOLVE_CONSIST_MM is inconsistent with the other
 * points (the worst such); under the two-point rule nothing checks it, so a
 * suspect in the pair goes (the farther from its prediction). Else, in a
 * fit of four or more own markers, the worst marker when it stands out. */
static int pick_victim(const solver *s, size_t n, const double R[9], const double t[3],
                       bool own_fit, bool two)
{
    int best = -1;
    double best_score = -1;
    for (size_t k = 0; k < n; k++) {
        int m = s->pidx[k];
        if (m < 0 || !s->flag[m])
            continue;
        if (two)
            continue; /* nothing checks it: measured worse than keeping it */
        double score = point_res(s, k, R, t);
        if (score <= SOLVE_CONSIST_MM)
            continue;
        if (score > best_score) {
            best_score = score;
            best = m;
        }
    }
    if (best >= 0 || two || !own_fit || n < 4 || !SOLVE_WORST_RULE)
        return best;
    double worst = -1, sum = 0;
    for (size_t k = 0; k < n; k++) {
        double r = point_res(s, k, R, t);
        sum += r * r;
        if (r > worst) {
            worst = r;
            best = s->pidx[k];
        }
    }
    double others = sqrt((sum - worst * worst) / (double)(n - 1));
    return worst > SOLVE_WORST_MM && worst > SOLVE_WORST_RATIO * others ? best : -1;
}

/* Bone i's seen own markers: suspects (*nsus) and the others (*nreal). */
static void count_suspects(const solver *s, size_t i, const double *xyz, int *nsus, int *nreal)
{
    int a = 0, c = 0;
    for (int j = 0; j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        if (!vm_isfinite3(xyz + 3 * (size_t)k))
            continue;
        if (s->flag[k])
            a++;
        else
            c++;
    }
    *nsus = a;
    *nreal = c;
}

/* Judges bone i's suspects against a rigid fit of its other own markers
 * (three or more): a suspect that fit puts more than SOLVE_CONSIST_MM off
 * stays rejected, the others are re-admitted. Returns false, with every
 * suspect back in the running, when that fit fails (collinear markers). */
static bool judge_left_out(solver *s, size_t i, const double *xyz, bool par_ok)
{
    double R[9], t[3];
    size_t n, nown;
    bool own_fit, two;
    for (int j = 0; j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        s->rej[k] = s->flag[k];
    }
    bool ok = fit_points(s, i, xyz, par_ok, R, t, &n, &nown, &own_fit, &two) && own_fit;
    for (int j = 0; j < s->mcount[i]; j++) {
        int k = s->midx[s->mstart[i] + j];
        if (!s->flag[k] || !vm_isfinite3(xyz + 3 * (size_t)k))
            continue;
        if (!ok) {
            s->rej[k] = false;
            continue;
        }
        double f[3];
        vm_mat_mulv(f, R, s->mpos + 3 * (size_t)k);
        vm_add(f, f, t);
        s->rej[k] = vm_dist(f, xyz + 3 * (size_t)k) > SOLVE_CONSIST_MM;
        s->brej[i] += s->rej[k];
    }
    return ok;
}

/* Whether a fit of n points still holds a suspect of bone i. */
static bool keeps_suspect(const solver *s, size_t n)
{
    for (size_t k = 0; k < n; k++)
        if (s->pidx[k] >= 0 && s->flag[s->pidx[k]])
            return true;
    return false;
}

/* Whether rotation R of bone i is farther from the gate's prediction than
 * a physiological step (SOLVE_ROT_RATE_DPS over the time since the last
 * tracked pose, at least SOLVE_ROT_MIN_DEG). Only a bone whose last frame
 * without rejections was a rigid fit of three or more own markers (or its
 * twist model) is checked: a prediction from two-point or anchored fits
 * carries their roll errors (10-20 deg on the femur in the range of
 * motion), and the check then rejected good markers. */
static bool turns_too_far(const solver *s, size_t i, const double R[9])
{
    if (!s->bpred[i] || !s->trust[i])
        return false;
    double q[4];
    vm_mat_to_quat(q, R);
    double lim = SOLVE_ROT_RATE_DPS * s->bdt[i];
    if (lim < SOLVE_ROT_MIN_DEG)
        lim = SOLVE_ROT_MIN_DEG;
    return vm_quat_angle_between(q, s->bq + 4 * i) * (180.0 / M_PI) > lim;
}

static void solve_bone(solver *s, size_t i, const double *xyz, double t_s)
{
    const solver_subject *subj = s->subj;
    const solver_bone *b = &subj->bones[i];
    int par = b->parent;
    bool par_ok = par >= 0 && s->st[par] != SOLVER_LOST;

    if (s->has_tw[i] && solve_twist(s, i, xyz, t_s)) {
        for (int j = 0; j < s->mcount[i]; j++)
            s->rej[s->midx[s->mstart[i] + j]] = false;
        s->stand_run[i] = 0;
        s->trust[i] = true;
        return;
    }
    if (s->mcount[i] == 0) {
        /* No markers in the subject: follow the parent rigidly. */
        s->err[i] = 0;
        s->used[i] = 0;
        if (par < 0) {
            set_rest(s, i);
            s->st[i] = SOLVER_LOST;
            return;
        }
        double R[9], pos[3];
        vm_mat_mul(R, s->R + 9 * (size_t)par, s->rel_R + 9 * i);
        joint_world(s, i, pos);
        store_R(s, i, R);
        vm_copy(s->p + 3 * i, pos);
        s->st[i] = s->st[par];
        return;
    }

    /* Outliers: the frame's suspects are back in the running (rej was
     * their flag so far). With three or more other markers they are judged
     * against the fit of those alone; else each fit may reject one marker
     * and fit again. */
    for (int j = 0; j < s->mcount[i]; j++)
        s->rej[s->midx[s->mstart[i] + j]] = false;
    int nsus, nreal;
    count_suspects(s, i, xyz, &nsus, &nreal);
    if (nsus > 0 && nreal >= 3)
        judge_left_out(s, i, xyz, par_ok);
    double R[9], t[3];
    size_t n, nown;
    bool own_fit, two, ok;
    for (;;) {
        ok = fit_points(s, i, xyz, par_ok, R, t, &n, &nown, &own_fit, &two);
        if (!ok || s->brej[i] >= SOLVE_MAX_DROPS)
            break;
        int v = pick_victim(s, n, R, t, own_fit, two);
        if (v < 0)
            break;
        s->rej[v] = true;
        s->brej[i]++;
    }
    if (ok && nreal > 0 && keeps_suspect(s, n) && turns_too_far(s, i, R)) {
        /* The suspects turned the bone beyond a physiological step from
         * its prediction while a marker agreeing with it remains (when
         * every marker jumped, the prediction is what is wrong): fit
         * without them (stand-ins), else predict. */
        for (size_t k = 0; k < n; k++) {
            int m = s->pidx[k];
            if (m >= 0 && s->flag[m] && !s->rej[m]) {
                s->rej[m] = true;
                s->brej[i]++;
            }
        }
        ok = fit_points(s, i, xyz, par_ok, R, t, &n, &nown, &own_fit, &two);
    }
    /* Frames in a row whose rejections left fewer than three real points. */
    s->stand_run[i] = s->brej[i] > 0 && nown < 3 ? s->stand_run[i] + 1 : 0;
    if (!ok) {
        predict(s, i, t_s, par_ok);
        return;
    }
    /* A frame with rejections keeps the verdict of the frames before it. */
    if (s->brej[i] == 0)
        s->trust[i] = own_fit && nown >= 3;
    int c;
    s->err[i] = own_rms(s, n, R, t, &c);
    s->used[i] = c;
    store_R(s, i, R);
    vm_copy(s->p + 3 * i, t);
    s->st[i] = SOLVER_TRACKED;
    hist_push(&s->hist[i], t_s, s->p + 3 * i, s->q + 4 * i);
}

/* The caller's outputs from the current per-bone state. */
static void write_poses(solver *s, solver_pose *poses, double *gaps)
{
    const solver_subject *subj = s->subj;
    for (size_t i = 0; i < s->nb; i++) {
        solver_pose *o = &poses[i];
        int par = subj->bones[i].parent;
        vm_copy(o->p, s->p + 3 * i);
        memcpy(o->q, s->q + 4 * i, sizeof o->q);
        if (par < 0) {
            memcpy(o->q_rel, o->q, sizeof o->q_rel);
        } else {
            double qc[4];
            vm_quat_conj(qc, s->q + 4 * (size_t)par);
            vm_quat_mul(o->q_rel, qc, o->q);
            vm_quat_canon(o->q_rel);
        }
        o->state = s->st[i];
        o->err_mm = s->err[i];
        o->markers = s->used[i];
        if (gaps) {
            if (par >= 0 && s->st[i] != SOLVER_LOST && s->st[par] != SOLVER_LOST) {
                double j[3];
                joint_world(s, i, j);
                gaps[i] = vm_dist(j, s->p + 3 * i);
            } else {
                gaps[i] = NAN;
            }
        }
    }
}

/* Saves (save true) or restores the per-bone state a frame changes. */
static void snapshot(solver *s, bool save)
{
    size_t nb = s->nb;
#define SNAP(dst, src, n)                                                                          \
    memcpy(save ? s->dst : s->src, save ? s->src : s->dst, (n) * sizeof *s->src)
    SNAP(R_s, R, 9 * nb);
    SNAP(p_s, p, 3 * nb);
    SNAP(q_s, q, 4 * nb);
    SNAP(err_s, err, nb);
    SNAP(st_s, st, nb);
    SNAP(used_s, used, nb);
    SNAP(hist_s, hist, nb);
    SNAP(stand_run_s, stand_run, nb);
    SNAP(trust_s, trust, nb);
#undef SNAP
}

/* The marker positions of this frame from the skid laws at the joint angles
 * of poses (the previous frame's, or this frame's first pass). */
static void skid_update(solver *s, const solver_pose *poses)
{
    solver_skid_positions(s->skid, poses, s->mpos);
    for (size_t i = 0; i < s->nb; i++)
        roll_rest_update(s, i);
}

static void solve_local(solver *s, const double *xyz, double t_s, solver_pose *poses, double *gaps)
{
    s->xyz = xyz;
    if (s->skid && s->skid_passes == 2)
        snapshot(s, true);
    gate(s, xyz, t_s);
    for (size_t i = 0; i < s->nb; i++)
        solve_bone(s, i, xyz, t_s);
    if (s->skid && s->skid_passes == 2) {
        /* Again from the same starting state, the laws now at the angles
         * of this frame's first solution. */
        write_poses(s, poses, NULL);
        skid_update(s, poses);
        snapshot(s, false);
        gate(s, xyz, t_s);
        for (size_t i = 0; i < s->nb; i++)
            solve_bone(s, i, xyz, t_s);
    }
    gate_done(s);
    write_poses(s, poses, gaps);
    s->xyz = NULL;
}

int solver_solve(solver *s, const double *xyz, double t_s, solver_pose *poses, double *gaps)
{
    if (!s || !xyz || !poses)
        return SOLVER_EINVAL;
    /* Time going backwards (or not moving) starts a new stream. */
    if (s->have_t && !(t_s > s->last_t))
        solver_reset(s);
    s->have_t = true;
    s->last_t = t_s;

    if (s->skid)
        skid_update(s, s->prev);
    int rc = SOLVER_OK;
    if (s->glob)
        rc = solver_global_solve(s->glob, xyz, t_s, poses, gaps, NULL);
    else
        solve_local(s, xyz, t_s, poses, gaps);
    if (s->skid && rc == SOLVER_OK)
        memcpy(s->prev, poses, s->nb * sizeof *poses);
    return rc;
}
