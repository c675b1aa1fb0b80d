/* skid.c - skin-skid laws (skid.h): parsing, evaluation and fitting.
 *
 * DESIGN. A law is a constant offset plus one linear and one quadratic
 * vector coefficient per angle term. Parsing resolves every marker and joint
 * name to an index once and copies what evaluation needs (static marker
 * positions, the bones' rest_q_rel), so solver_skid_positions touches only
 * the solver_skid and the poses. The fit is ridge regression on
 * standardised regressors (each angle and its square), one small symmetric
 * positive definite system per marker solved by LAPACKE dposv for the three
 * coordinates at once. */
#include "skid.h"
#include "vecmath.h"

#include <jansson.h>
#include <lapacke.h>
#include <math.h>
#include <stdarg.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define DEG (M_PI / 180.0)
#define SKID_MAX_JOINTS 8 /* joints per marker: its own and up to 7 children */
#define SKID_MAX_FEAT (SKID_MAX_JOINTS * 3 * 2)

static const char *const angle_names[3] = {"flexion", "abduction", "rotation"};

typedef struct skid_term {
    int bone;   /* joint = this bone's joint to its parent */
    int marker; /* the marker whose law holds the term */
    int angle;  /* 0 flexion, 1 abduction, 2 rotation */
    double lin[3], quad[3];
    double lo, hi; /* validity range, rad */
} skid_term;

typedef struct skid_law {
    int marker;
    double base[3]; /* static position + offset */
    size_t t0, nt;
} skid_law;

struct solver_skid {
    size_t nmarkers, nbones, nlaws, nterms;
    double *pos;        /* [nmarkers][3] static */
    double *rest_q_rel; /* [nbones][4] */
    skid_law *laws;
    skid_term *terms;
    /* The terms grouped by joint (stable in term order), so each joint's
     * angles are computed once per evaluation: joint j's terms are
     * terms[jidx[jstart[j] .. jstart[j + 1])]. */
    size_t *jstart; /* [nbones + 1] */
    size_t *jidx;   /* [nterms] */
};

static int fail_at(solver_error *err, int code, const char *bone, const char *path, const char *fmt,
                   ...)
{
    if (err) {
        memset(err, 0, sizeof *err);
        snprintf(err->path, sizeof err->path, "$.bones[%s].models.skid%s", bone, path);
        va_list ap;
        va_start(ap, fmt);
        vsnprintf(err->msg, sizeof err->msg, fmt, ap);
        va_end(ap);
    }
    return code;
}

void solver_skid_free(solver_skid *k)
{
    if (!k)
        return;
    free(k->pos);
    free(k->rest_q_rel);
    free(k->laws);
    free(k->terms);
    free(k->jstart);
    free(k->jidx);
    free(k);
}

size_t solver_skid_count(const solver_skid *k) { return k ? k->nlaws : 0; }

static void angles_from(const double rest_q_rel[4], const double q_rel[4], double out[3])
{
    double c[4], J[4], m[9];
    vm_quat_conj(c, rest_q_rel);
    vm_quat_mul(J, c, q_rel);
    vm_quat_to_mat(m, J);
    double s = m[7] > 1 ? 1 : m[7] < -1 ? -1 : m[7];
    out[0] = atan2(-m[1], m[4]);
    out[1] = asin(s);
    out[2] = atan2(-m[6], m[8]);
}

void solver_skid_joint_angles(const solver_subject *s, size_t b, const double q_rel[4],
                              double out[3])
{
    angles_from(s->bones[b].rest_q_rel, q_rel, out);
}

void solver_skid_positions(const solver_skid *k, const solver_pose *poses, double *pos)
{
    memcpy(pos, k->pos, k->nmarkers * 3 * sizeof *pos);
    for (size_t l = 0; l < k->nlaws; l++)
        vm_copy(pos + 3 * k->laws[l].marker, k->laws[l].base);
    /* Joint by joint: one angle decomposition per joint, not per term. The
     * terms of a law are joint-major in ascending bone order when fitted, so
     * each marker's sum runs in its law's term order. */
    for (size_t j = 0; j < k->nbones; j++) {
        if (k->jstart[j] == k->jstart[j + 1])
            continue;
        double a[3];
        angles_from(k->rest_q_rel + 4 * j, poses[j].q_rel, a);
        for (size_t u = k->jstart[j]; u < k->jstart[j + 1]; u++) {
            const skid_term *T = &k->terms[k->jidx[u]];
            double *o = pos + 3 * T->marker;
            double x = a[T->angle];
            x = x < T->lo ? T->lo : x > T->hi ? T->hi : x;
            vm_axpy(o, o, x, T->lin);
            vm_axpy(o, o, x * x, T->quad);
        }
    }
}

/* Groups the parsed terms by joint (counting sort, stable). */
static void index_joints(solver_skid *k)
{
    memset(k->jstart, 0, (k->nbones + 1) * sizeof *k->jstart);
    for (size_t t = 0; t < k->nterms; t++)
        k->jstart[k->terms[t].bone + 1]++;
    for (size_t j = 0; j < k->nbones; j++)
        k->jstart[j + 1] += k->jstart[j]; /* jstart[j]: first slot of joint j */
    for (size_t t = 0; t < k->nterms; t++)
        k->jidx[k->jstart[k->terms[t].bone]++] = t; /* jstart[j] ends at joint j's end */
    for (size_t j = k->nbones; j > 0; j--)
        k->jstart[j] = k->jstart[j - 1];
    k->jstart[0] = 0;
}

/* ---- parsing ---- */

static bool get_vec3(const json_t *a, double v[3])
{
    if (!json_is_array(a) || json_array_size(a) != 3)
        return false;
    for (size_t i = 0; i < 3; i++) {
        const json_t *x = json_array_get(a, i);
        if (!json_is_number(x) || !isfinite(json_number_value(x)))
            return false;
        v[i] = json_number_value(x);
    }
    return true;
}

static int parse_term(const solver_subject *s, const char *bname, const char *mname, size_t ti,
                      const json_t *jt, skid_term *T, solver_error *err)
{
    char p[160];
    snprintf(p, sizeof p, ".markers.%s.terms[%zu]", mname, ti);
    const char *joint = json_string_value(json_object_get(jt, "joint"));
    const char *angle = json_string_value(json_object_get(jt, "angle"));
    const json_t *coef = json_object_get(jt, "coef"), *range = json_object_get(jt, "range_deg");
    if (!json_is_object(jt) || !joint || !angle)
        return fail_at(err, SOLVER_ESCHEMA, bname, p,
                       "a term needs \"joint\" (a bone name) and \"angle\"");
    T->bone = solver_subject_bone_find(s, joint);
    if (T->bone < 0 || s->bones[T->bone].parent < 0)
        return fail_at(err, SOLVER_ESCHEMA, bname, p,
                       "joint '%s' is not a bone with a parent (the joint is named by its child "
                       "bone)",
                       joint);
    T->angle = -1;
    for (int a = 0; a < 3; a++)
        if (!strcmp(angle, angle_names[a]))
            T->angle = a;
    if (T->angle < 0)
        return fail_at(err, SOLVER_ESCHEMA, bname, p,
                       "angle '%s' is not flexion, abduction or rotation", angle);
    if (!json_is_array(coef) || json_array_size(coef) != 2 ||
        !get_vec3(json_array_get(coef, 0), T->lin) || !get_vec3(json_array_get(coef, 1), T->quad))
        return fail_at(err, SOLVER_ESCHEMA, bname, p,
                       "coef must be [[linear x,y,z], [quadratic x,y,z]] (mm/rad, mm/rad^2)");
    double r[2];
    if (!json_is_array(range) || json_array_size(range) != 2 ||
        !json_is_number(json_array_get(range, 0)) || !json_is_number(json_array_get(range, 1)))
        return fail_at(err, SOLVER_ESCHEMA, bname, p, "range_deg must be [lo, hi]");
    r[0] = json_number_value(json_array_get(range, 0));
    r[1] = json_number_value(json_array_get(range, 1));
    if (!(r[0] <= r[1]) || fabs(r[0]) > 360 || fabs(r[1]) > 360)
        return fail_at(err, SOLVER_ESCHEMA, bname, p,
                       "range_deg [%g, %g]: need lo <= hi in degrees", r[0], r[1]);
    T->lo = r[0] * DEG;
    T->hi = r[1] * DEG;
    return 0;
}

/* Counts (pass 0) or fills (pass 1) the laws of bone b. */
static int parse_bone(const solver_subject *s, size_t b, solver_skid *k, bool fill,
                      solver_error *err)
{
    const solver_bone *bn = &s->bones[b];
    if (!bn->models_json)
        return 0;
    json_error_t je;
    json_t *root = json_loads(bn->models_json, 0, &je);
    if (!root)
        return fail_at(
            err, json_error_code(&je) == json_error_out_of_memory ? SOLVER_ENOMEM : SOLVER_EPARSE,
            bn->name, "", "models are not JSON: %s", je.text);
    int rc = 0;
    const json_t *skid = json_object_get(root, "skid");
    const json_t *mk = skid ? json_object_get(skid, "markers") : NULL;
    if (!json_is_object(mk))
        goto done; /* absent, or a bare list of names: no laws */
    const char *name;
    json_t *law;
    json_object_foreach((json_t *)mk, name, law)
    {
        char p[160];
        snprintf(p, sizeof p, ".markers.%s", name);
        int m = solver_subject_marker_find(s, name);
        if (m < 0 || s->markers[m].bone != (int)b) {
            rc = fail_at(err, SOLVER_ESCHEMA, bn->name, p, "'%s' is not a marker of bone %s", name,
                         bn->name);
            goto done;
        }
        const json_t *terms = json_object_get(law, "terms");
        if (!json_is_array(terms)) {
            rc = fail_at(err, SOLVER_ESCHEMA, bn->name, p, "a law needs \"terms\": [...]");
            goto done;
        }
        double off[3] = {0, 0, 0};
        const json_t *jo = json_object_get(law, "offset");
        if (jo && !get_vec3(jo, off)) {
            rc = fail_at(err, SOLVER_ESCHEMA, bn->name, p, "offset must be [x, y, z] mm");
            goto done;
        }
        if (fill) {
            skid_law *L = &k->laws[k->nlaws];
            L->marker = m;
            vm_add(L->base, s->markers[m].pos, off);
            L->t0 = k->nterms;
            L->nt = json_array_size(terms);
            for (size_t t = 0; t < L->nt; t++) {
                if ((rc = parse_term(s, bn->name, name, t, json_array_get(terms, t),
                                     &k->terms[k->nterms + t], err)) != 0)
                    goto done;
                k->terms[k->nterms + t].marker = m;
            }
        }
        k->nlaws++;
        k->nterms += json_array_size(terms);
    }
done:
    json_decref(root);
    return rc;
}

int solver_skid_new(const solver_subject *s, solver_skid **out, solver_error *err)
{
    if (!s || !out)
        return fail_at(err, SOLVER_EINVAL, "?", "", "NULL argument");
    solver_skid *k = calloc(1, sizeof *k);
    if (!k)
        return fail_at(err, SOLVER_ENOMEM, "?", "", "out of memory");
    int rc;
    for (size_t b = 0; b < s->nbones; b++)
        if ((rc = parse_bone(s, b, k, false, err)) != 0)
            goto fail;
    k->nmarkers = s->nmarkers;
    k->nbones = s->nbones;
    k->pos = malloc((s->nmarkers * 3 + 1) * sizeof *k->pos);
    k->rest_q_rel = malloc((s->nbones * 4 + 1) * sizeof *k->rest_q_rel);
    k->laws = calloc(k->nlaws + 1, sizeof *k->laws);
    k->terms = calloc(k->nterms + 1, sizeof *k->terms);
    k->jstart = calloc(s->nbones + 1, sizeof *k->jstart);
    k->jidx = calloc(k->nterms + 1, sizeof *k->jidx);
    if (!k->pos || !k->rest_q_rel || !k->laws || !k->terms || !k->jstart || !k->jidx) {
        rc = fail_at(err, SOLVER_ENOMEM, "?", "", "out of memory");
        goto fail;
    }
    for (size_t m = 0; m < s->nmarkers; m++)
        vm_copy(k->pos + 3 * m, s->markers[m].pos);
    for (size_t b = 0; b < s->nbones; b++)
        memcpy(k->rest_q_rel + 4 * b, s->bones[b].rest_q_rel, 4 * sizeof(double));
    k->nlaws = k->nterms = 0;
    for (size_t b = 0; b < s->nbones; b++)
        if ((rc = parse_bone(s, b, k, true, err)) != 0)
            goto fail;
    index_joints(k);
    *out = k;
    return 0;
fail:
    solver_skid_free(k);
    return rc;
}

/* ---- fitting ---- */

void solver_skid_fit_config_init(solver_skid_fit_config *cfg)
{
    cfg->ridge = 1e-2;
    cfg->min_std_deg = 2.0;
    cfg->min_frames = 50;
}

/* The joints that move the skin under a marker of bone b. */
static size_t marker_joints(const solver_subject *s, int b, int *js)
{
    size_t n = 0;
    if (s->bones[b].parent >= 0)
        js[n++] = b;
    for (size_t c = 0; c < s->nbones && n < SKID_MAX_JOINTS; c++)
        if (s->bones[c].parent == b)
            js[n++] = (int)c;
    return n;
}

typedef struct fit_law {
    size_t frames, nterms;
    double offset[3];
    skid_term terms[SKID_MAX_JOINTS * 3];
    double before, after;
} fit_law;

/* Features of one frame: f[2k] = a_k, f[2k+1] = a_k^2 over the nj*3 angles. */
static bool frame_features(const solver_subject *s, const solver_pose *P, const int *js, size_t nj,
                           double *f)
{
    for (size_t j = 0; j < nj; j++) {
        if (P[js[j]].state != SOLVER_TRACKED)
            return false;
        double a[3];
        angles_from(s->bones[js[j]].rest_q_rel, P[js[j]].q_rel, a);
        for (int k = 0; k < 3; k++) {
            f[2 * (3 * j + k)] = a[k];
            f[2 * (3 * j + k) + 1] = a[k] * a[k];
        }
    }
    return true;
}

static bool observed(const solver_subject *s, const solver_pose *P, const double *xyz, size_t m,
                     double d[3])
{
    const solver_pose *pb = &P[s->markers[m].bone];
    const double *x = xyz + 3 * m;
    if (pb->state != SOLVER_TRACKED || !vm_isfinite3(x))
        return false;
    double w[3], qc[4];
    vm_sub(w, x, pb->p);
    vm_quat_conj(qc, pb->q);
    vm_quat_rotate(d, qc, w);
    vm_sub(d, d, s->markers[m].pos);
    return true;
}

static int fit_marker(const solver_subject *s, size_t m, size_t n, const solver_pose *poses,
                      const double *xyz, const solver_skid_fit_config *cfg, fit_law *out)
{
    int js[SKID_MAX_JOINTS];
    size_t nj = marker_joints(s, s->markers[m].bone, js), nf = nj * 6;
    memset(out, 0, sizeof *out);
    if (nj == 0)
        return 0;
    double sum[SKID_MAX_FEAT] = {0}, sq[SKID_MAX_FEAT] = {0}, lo[SKID_MAX_FEAT], hi[SKID_MAX_FEAT],
           f[SKID_MAX_FEAT], dsum[3] = {0, 0, 0};
    for (size_t k = 0; k < nf; k++) {
        lo[k] = INFINITY;
        hi[k] = -INFINITY;
    }
    size_t cnt = 0;
    for (size_t i = 0; i < n; i++) {
        const solver_pose *P = poses + i * s->nbones;
        double d[3];
        if (!observed(s, P, xyz + 3 * i * s->nmarkers, m, d) || !frame_features(s, P, js, nj, f))
            continue;
        for (size_t k = 0; k < nf; k++) {
            sum[k] += f[k];
            sq[k] += f[k] * f[k];
            lo[k] = f[k] < lo[k] ? f[k] : lo[k];
            hi[k] = f[k] > hi[k] ? f[k] : hi[k];
        }
        vm_add(dsum, dsum, d);
        cnt++;
    }
    if (cnt < cfg->min_frames)
        return 0;
    /* regressors: angles that vary, and their squares */
    double mean[SKID_MAX_FEAT], sd[SKID_MAX_FEAT], dmean[3];
    int use[SKID_MAX_FEAT], nu = 0;
    vm_scale(dmean, dsum, 1.0 / (double)cnt);
    for (size_t k = 0; k < nf; k++) {
        mean[k] = sum[k] / (double)cnt;
        double v = sq[k] / (double)cnt - mean[k] * mean[k];
        sd[k] = v > 0 ? sqrt(v) : 0;
    }
    for (size_t k = 0; k < nf; k += 2)
        if (sd[k] >= cfg->min_std_deg * DEG) {
            use[nu++] = (int)k;
            use[nu++] = (int)k + 1;
        }
    double A[SKID_MAX_FEAT * SKID_MAX_FEAT] = {0}, B[SKID_MAX_FEAT * 3] = {0};
    for (size_t i = 0; i < n; i++) {
        const solver_pose *P = poses + i * s->nbones;
        double d[3];
        if (!observed(s, P, xyz + 3 * i * s->nmarkers, m, d) || !frame_features(s, P, js, nj, f))
            continue;
        double z[SKID_MAX_FEAT];
        for (int u = 0; u < nu; u++)
            z[u] = (f[use[u]] - mean[use[u]]) / sd[use[u]];
        for (int u = 0; u < nu; u++) {
            for (int v = 0; v < nu; v++)
                A[u * nu + v] += z[u] * z[v];
            for (int c = 0; c < 3; c++)
                B[u * 3 + c] += z[u] * (d[c] - dmean[c]);
        }
    }
    for (int u = 0; u < nu; u++)
        A[u * nu + u] += cfg->ridge * (double)cnt;
    if (nu > 0) {
        lapack_int info = LAPACKE_dposv(LAPACK_ROW_MAJOR, 'U', nu, 3, A, nu, B, 3);
        if (info < 0)
            return SOLVER_EINVAL;
        if (info > 0)
            nu = 0; /* not positive definite: no angle terms */
    }
    vm_copy(out->offset, dmean);
    for (int u = 0; u < nu; u += 2) {
        int k = use[u];
        skid_term *T = &out->terms[out->nterms++];
        T->bone = js[k / 6];
        T->angle = (k / 2) % 3;
        T->lo = lo[k];
        T->hi = hi[k];
        for (int c = 0; c < 3; c++) {
            T->lin[c] = B[u * 3 + c] / sd[k];
            T->quad[c] = B[(u + 1) * 3 + c] / sd[k + 1];
            out->offset[c] -= T->lin[c] * mean[k] + T->quad[c] * mean[k + 1];
        }
    }
    /* figures */
    double sb = 0, sa = 0;
    for (size_t i = 0; i < n; i++) {
        const solver_pose *P = poses + i * s->nbones;
        double d[3];
        if (!observed(s, P, xyz + 3 * i * s->nmarkers, m, d) || !frame_features(s, P, js, nj, f))
            continue;
        double p[3];
        vm_copy(p, out->offset);
        for (size_t t = 0; t < out->nterms; t++) {
            const skid_term *T = &out->terms[t];
            size_t jj = 0;
            while (js[jj] != T->bone)
                jj++;
            double a = f[2 * (3 * jj + (size_t)T->angle)];
            vm_axpy(p, p, a, T->lin);
            vm_axpy(p, p, a * a, T->quad);
        }
        sb += vm_dot(d, d);
        double e[3];
        vm_sub(e, d, p);
        sa += vm_dot(e, e);
    }
    out->frames = cnt;
    out->before = sqrt(sb / (double)cnt);
    out->after = sqrt(sa / (double)cnt);
    return 0;
}

static json_t *vec_json(const double v[3]) { return json_pack("[f,f,f]", v[0], v[1], v[2]); }

static json_t *law_json(const solver_subject *s, const fit_law *L)
{
    json_t *terms = json_array();
    if (!terms)
        return NULL;
    for (size_t t = 0; t < L->nterms; t++) {
        const skid_term *T = &L->terms[t];
        json_t *jt = json_pack("{s:s,s:s,s:[o,o],s:[f,f]}", "joint", s->bones[T->bone].name,
                               "angle", angle_names[T->angle], "coef", vec_json(T->lin),
                               vec_json(T->quad), "range_deg", T->lo / DEG, T->hi / DEG);
        if (json_array_append_new(terms, jt) != 0) {
            json_decref(terms);
            return NULL;
        }
    }
    return json_pack("{s:o,s:o,s:I,s:f}", "offset", vec_json(L->offset), "terms", terms, "frames",
                     (json_int_t)L->frames, "rms_mm", L->after);
}

int solver_skid_fit(solver_subject *s, size_t n, const solver_pose *poses, const double *xyz,
                    const solver_skid_fit_config *cfg, solver_skid_fit_stat *stats,
                    solver_error *err)
{
    if (!s || !poses || !xyz || !cfg)
        return fail_at(err, SOLVER_EINVAL, "?", "", "NULL argument");
    int rc = 0;
    char **txt = calloc(s->nbones + 1, sizeof *txt);
    json_t **laws = calloc(s->nbones + 1, sizeof *laws);
    fit_law *L = malloc(sizeof *L);
    if (!txt || !laws || !L) {
        rc = fail_at(err, SOLVER_ENOMEM, "?", "", "out of memory");
        goto fail;
    }
    for (size_t m = 0; m < s->nmarkers; m++) {
        if ((rc = fit_marker(s, m, n, poses, xyz, cfg, L)) != 0) {
            fail_at(err, rc, s->bones[s->markers[m].bone].name, "", "LAPACK misuse");
            goto fail;
        }
        if (stats) {
            stats[m].frames = L->frames;
            stats[m].terms = L->nterms;
            stats[m].rms_before = L->frames ? L->before : NAN;
            stats[m].rms_after = L->frames ? L->after : NAN;
        }
        if (!L->frames)
            continue;
        int b = s->markers[m].bone;
        if (!laws[b] && !(laws[b] = json_object()))
            goto nomem;
        json_t *lj = law_json(s, L);
        if (!lj || json_object_set_new(laws[b], s->markers[m].name, lj) != 0)
            goto nomem;
    }
    for (size_t b = 0; b < s->nbones; b++) {
        const solver_bone *bn = &s->bones[b];
        json_error_t je;
        json_t *models = bn->models_json ? json_loads(bn->models_json, 0, &je) : json_object();
        if (!models) {
            bool oom = !bn->models_json || json_error_code(&je) == json_error_out_of_memory;
            rc = fail_at(err, oom ? SOLVER_ENOMEM : SOLVER_EPARSE, bn->name, "",
                         oom ? "out of memory" : "models are not JSON");
            goto fail;
        }
        bool bad = false;
        if (laws[b])
            bad = json_object_set_new(models, "skid", json_pack("{s:O}", "markers", laws[b])) != 0;
        else
            json_object_del(models, "skid");
        txt[b] = !bad && json_object_size(models) ? json_dumps(models, JSON_COMPACT) : NULL;
        bad = bad || (json_object_size(models) && !txt[b]);
        json_decref(models);
        if (bad)
            goto nomem;
    }
    for (size_t b = 0; b < s->nbones; b++) {
        free(s->bones[b].models_json);
        s->bones[b].models_json = txt[b];
        txt[b] = NULL;
    }
    goto fail;
nomem:
    rc = fail_at(err, SOLVER_ENOMEM, "?", "", "out of memory");
fail:
    for (size_t b = 0; txt && laws && b < s->nbones; b++) {
        free(txt[b]);
        json_decref(laws[b]);
    }
    free(txt);
    free(laws);
    free(L);
    return rc;
}
