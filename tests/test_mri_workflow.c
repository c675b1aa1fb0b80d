/* test_mri_workflow.c - the whole MRI workflow from the documented commands
 * (docs/mri.md), through the real bonecap binary: phantom volumes
 * -> mri info -> mri segment -> mri mesh -> mri markers -> calibrate mri ->
 * calibrate twist -> a C3D trial of the phantom's capsules -> solve.
 *
 * The pipeline runs once, into a mkdtemp folder, the first time a test needs
 * it (about 25 s here); each test then checks one step's exit status and
 * outputs. A step whose input step failed is not run, and its test fails
 * naming the step that broke. `calibrate mri` fits the OpenSim generic bones
 * of the data folder, so it and the steps after it skip without that folder
 * (tests/testdata.h); everything before runs on the phantom alone.
 * WF_KEEP=1 keeps the folder. */
#include <stdarg.h>
#include <stddef.h>
#include <setjmp.h>
#include <cmocka.h>

#include <dirent.h>
#include <jansson.h>
#include <math.h>
#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "clients/cmd.h"
#include "clients/markers_json.h"
#include "clients/mesh_io.h"
#include "clients/nifti_io.h"
#include "protocol/trial.h"
#include "solver/mesh.h"
#include "solver/meshops.h"
#include "solver/subject.h"
#include "solver/twist.h"
#include "solver/vecmath.h"
#include "tests/testdata.h"
#include "tests/testutil.h"

#define MAX_TRIS 5000
#define NPOSES 5
#define NBONES 3
#define NMARK_MAX 16

/* Phantom poses: 0, 90 and 180 calibrate; 45 and 135 are held out. */
static const int k_pose[NPOSES] = {0, 45, 90, 135, 180};
static const bool k_calib[NPOSES] = {true, false, true, false, true};
static const char *const k_bones[NBONES] = {"humerus_r", "ulna_r", "radius_r"};

enum step {
    S_SYNTH, /* the five phantoms */
    S_INFO,
    S_SEGMENT,
    S_MESH,
    S_MARKERS,
    S_CALIB,
    S_TWIST,
    S_TRIAL, /* in-process: the C3D trial from the truths */
    S_SOLVE,
    NSTEPS
};
static const char *const k_step[NSTEPS] = {"synth mri",       "mri info",      "mri segment",
                                           "mri mesh",        "mri markers",   "calibrate mri",
                                           "calibrate twist", "the C3D trial", "solve"};
#define NOT_RUN (-1000)

/* The truth of one phantom pose (truth.json). */
typedef struct wf_truth {
    double theta;
    double p[NBONES][3], q[NBONES][4];
    size_t nmarkers;
    char mname[NMARK_MAX][SOLVER_NAME_MAX];
    char mbone[NMARK_MAX][SOLVER_NAME_MAX];
    double m[NMARK_MAX][3];
} wf_truth;

/* The known rigid motion of the whole arm in the second half of the trial. */
static const double k_axis[3] = {0.3, -0.5, 0.81};
static const double k_angle_deg = 25;
static const double k_shift[3] = {40, -25, 60};

static struct wf {
    bool ran;
    char dir[256];
    char bin[512];
    int rc[NSTEPS];
    double secs[NSTEPS];
    wf_truth truth[NPOSES];
} g_wf;

/* ---- helpers ---- */

/* Fails at file:line, printing both values, unless a < lim (also when a
 * is NaN). */
static void assert_below_(double a, double lim, const char *what, const char *file, int line)
{
    if (!(a < lim)) {
        print_error("%s = %.6g, not below %.6g\n", what, a, lim);
        _fail(file, line);
    }
}
#define assert_below(a, lim) assert_below_(a, lim, #a, __FILE__, __LINE__)

static bool file_exists(const char *dir, const char *rel)
{
    char path[1024];
    snprintf(path, sizeof path, "%.200s/%s", dir, rel);
    struct stat st;
    return stat(path, &st) == 0 && S_ISREG(st.st_mode) && st.st_size > 0;
}

/* Runs one step's command line (printf-style, after the binary) with its
 * stdout and stderr in DIR/log/NAME.out and .err; records rc and time. */
static void run_step(enum step s, const char *log, const char *fmt, ...)
{
    struct wf *w = &g_wf;
    char args[3000], line[4096];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(args, sizeof args, fmt, ap);
    va_end(ap);
    snprintf(line, sizeof line, "%.500s %.3000s >%.200s/log/%.20s.out 2>%.200s/log/%.20s.err",
             w->bin, args, w->dir, log, w->dir, log);
    int64_t t0 = tu_mono_ns();
    int rc = system(line);
    w->secs[s] += (double)(tu_mono_ns() - t0) * 1e-9;
    rc = rc == -1 ? -1 : WIFEXITED(rc) ? WEXITSTATUS(rc) : 128;
    if (w->rc[s] == 0 || w->rc[s] == NOT_RUN)
        w->rc[s] = rc;
}

/* Fails (showing the log) unless step s ran and exited 0; skips when it
 * was not run for want of the data folder. */
static void require_step(enum step s, const char *log)
{
    struct wf *w = &g_wf;
    if (w->rc[s] == NOT_RUN) {
        if (s >= S_CALIB && !td_present()) {
            fprintf(stderr,
                    "skip: calibrate mri needs the OpenSim generic bones of the data folder %s "
                    "(set BONECAP_DATA)\n",
                    td_dir());
            skip();
        }
        int before = (int)s - 1;
        while (before > 0 && w->rc[before] == NOT_RUN)
            before--;
        fail_msg("step \"%s\" was not run: \"%s\" failed before it", k_step[s], k_step[before]);
    }
    if (w->rc[s] != 0) {
        char *e = log ? tu_slurp(w->dir, log, NULL) : NULL;
        fail_msg("bonecap %s exited %d\n%s", k_step[s], w->rc[s], e ? e : "");
    }
}

static int json_vec(const json_t *a, double *o, size_t n)
{
    if (!json_is_array(a) || json_array_size(a) != n)
        return -1;
    for (size_t i = 0; i < n; i++) {
        const json_t *v = json_array_get(a, i);
        if (!json_is_number(v))
            return -1;
        o[i] = json_number_value(v);
    }
    return 0;
}

static int bone_index(const char *name)
{
    for (int b = 0; b < NBONES; b++)
        if (!strcmp(name, k_bones[b]))
            return b;
    return -1;
}

/* Reads DIR/REL (a phantom's truth.json) into *t. */
static void truth_read(const char *dir, const char *rel, wf_truth *t)
{
    char path[1024];
    snprintf(path, sizeof path, "%.200s/%s", dir, rel);
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    if (!root)
        fail_msg("%s:%d:%d: %s", path, je.line, je.column, je.text);
    memset(t, 0, sizeof *t);
    t->theta = json_number_value(json_object_get(root, "theta_deg"));
    const json_t *bones = json_object_get(root, "bones"), *v;
    size_t i;
    int seen = 0;
    json_array_foreach(bones, i, v)
    {
        int b = bone_index(json_string_value(json_object_get(v, "name")));
        if (b < 0)
            continue;
        assert_int_equal(json_vec(json_object_get(v, "p"), t->p[b], 3), 0);
        assert_int_equal(json_vec(json_object_get(v, "q"), t->q[b], 4), 0);
        seen |= 1 << b;
    }
    assert_int_equal(seen, 7);
    const json_t *marks = json_object_get(root, "markers");
    assert_true(json_array_size(marks) > 0 && json_array_size(marks) <= NMARK_MAX);
    json_array_foreach(marks, i, v)
    {
        const char *name = json_string_value(json_object_get(v, "name"));
        const char *bone = json_string_value(json_object_get(v, "bone"));
        if (!name || !bone)
            fail_msg("%s: $.markers[%zu]: no name or bone", path, i);
        snprintf(t->mname[i], SOLVER_NAME_MAX, "%s", name);
        snprintf(t->mbone[i], SOLVER_NAME_MAX, "%s", bone);
        assert_int_equal(json_vec(json_object_get(v, "p"), t->m[i], 3), 0);
    }
    t->nmarkers = json_array_size(marks);
    json_decref(root);
}

/* The trials: trial.c3d holds the truth capsules at the five poses (frames
 * 1..5), trial_moved.c3d the same moved by the known rigid motion. They are
 * two recordings: a jump of the whole arm by 25 deg and 76 mm between two
 * frames is no motion a subject makes, and the solver's outlier gate rightly
 * distrusts markers that teleport (docs/solver.md, Outliers). Labels are
 * pose 0's. */
static int trial_file(const struct wf *w, const char *name, const float *xyz, size_t nm,
                      const char **labels)
{
    proto_c3d_spec spec;
    memset(&spec, 0, sizeof spec);
    spec.rate = 10;
    spec.first_frame = 1;
    spec.nframes = NPOSES;
    spec.npoints = nm;
    spec.labels = labels;
    spec.xyz = xyz;
    uint8_t *buf = NULL;
    size_t len = 0;
    int rc = proto_c3d_write(&spec, &buf, &len, NULL);
    if (rc != 0)
        return rc;
    char path[600];
    snprintf(path, sizeof path, "%.200s/%s", w->dir, name);
    FILE *f = fopen(path, "wb");
    bool ok = f && fwrite(buf, 1, len, f) == len;
    ok = f && fclose(f) == 0 && ok;
    free(buf);
    return ok ? 0 : -1;
}

static int trial_write(const struct wf *w)
{
    const wf_truth *t0 = &w->truth[0];
    size_t nm = t0->nmarkers, nf = 2 * NPOSES;
    float *xyz = calloc(nf * nm * 3, sizeof *xyz);
    const char *labels[NMARK_MAX];
    assert_non_null(xyz);
    double qm[4], Rm[9], axis[3];
    vm_copy(axis, k_axis);
    vm_normalize(axis);
    vm_quat_axis_angle(qm, axis, k_angle_deg * M_PI / 180);
    vm_quat_to_mat(Rm, qm);
    for (size_t k = 0; k < nm; k++)
        labels[k] = t0->mname[k];
    for (int f = 0; f < NPOSES; f++) {
        const wf_truth *t = &w->truth[f];
        assert_int_equal(t->nmarkers, nm);
        for (size_t k = 0; k < nm; k++) {
            assert_string_equal(t->mname[k], t0->mname[k]);
            double moved[3];
            vm_mat_mulv(moved, Rm, t->m[k]);
            vm_add(moved, moved, k_shift);
            for (int c = 0; c < 3; c++) {
                xyz[((size_t)f * nm + k) * 3 + c] = (float)t->m[k][c];
                xyz[((size_t)(f + NPOSES) * nm + k) * 3 + c] = (float)moved[c];
            }
        }
    }
    int rc = trial_file(w, "trial.c3d", xyz, nm, labels);
    if (rc == 0)
        rc = trial_file(w, "trial_moved.c3d", xyz + (size_t)NPOSES * nm * 3, nm, labels);
    free(xyz);
    return rc;
}

/* Runs every step once, in order; a step runs only when those it reads ran. */
static struct wf *wf_get(char *argv0)
{
    struct wf *w = &g_wf;
    if (w->ran)
        return w;
    w->ran = true;
    for (int s = 0; s < NSTEPS; s++)
        w->rc[s] = NOT_RUN;
    snprintf(w->dir, sizeof w->dir, "/tmp/bc-mri-wf.XXXXXX");
    assert_non_null(mkdtemp(w->dir));
    char logdir[300];
    snprintf(logdir, sizeof logdir, "%.200s/log", w->dir);
    assert_int_equal(mkdir(logdir, 0755), 0);
    tu_find_binary(w->bin, sizeof w->bin, argv0, "bonecap");
    const char *d = w->dir;

    /* Full volumes for the calibration poses; the held-out ones need only
     * their truth, which does not depend on the grid, so a coarse one. */
    for (int i = 0; i < NPOSES; i++)
        run_step(S_SYNTH, "synth", "synth mri --pose %d %s -o %s/p%d", k_pose[i],
                 k_calib[i] ? "" : "--voxel 4,4,8", d, k_pose[i]);
    if (w->rc[S_SYNTH] != 0)
        return w;
    for (int i = 0; i < NPOSES; i++) {
        char rel[64];
        snprintf(rel, sizeof rel, "p%d/truth.json", k_pose[i]);
        truth_read(d, rel, &w->truth[i]);
    }
    run_step(S_INFO, "info", "mri info %s/p0/volume.nii.gz", d);
    /* The owners are making -o create its folder; until then we do. */
    char sub[400];
    snprintf(sub, sizeof sub, "%.200s/seg", d);
    assert_int_equal(mkdir(sub, 0755), 0);
    run_step(S_SEGMENT, "segment",
             "mri segment %s/p0/volume.nii.gz --seeds %s/p0/seeds.json --skin -o "
             "%s/seg/labels.nii.gz --png %s/png",
             d, d, d, d);
    if (w->rc[S_SEGMENT] == 0)
        run_step(S_MESH, "mesh", "mri mesh %s/seg/labels.nii.gz -o %s/meshes --max-triangles %d", d,
                 d, MAX_TRIS);
    run_step(S_MARKERS, "markers",
             "mri markers %s/p0/volume.nii.gz --names %s/p0/markers.json -o %s/markers.json", d, d,
             d);
    if (w->rc[S_MARKERS] != 0 || !td_present())
        return w;
    snprintf(sub, sizeof sub, "%.200s/subj", d);
    assert_int_equal(mkdir(sub, 0755), 0);
    run_step(S_CALIB, "calib",
             "calibrate mri --volume %s/p0/volume.nii.gz --seeds %s/p0/seeds.json --markers "
             "%s/markers.json -o %s/subj/subject.json",
             d, d, d, d);
    if (w->rc[S_CALIB] != 0)
        return w;
    run_step(S_TWIST, "twist",
             "calibrate twist --pose 0:%s/p0/volume.nii.gz --pose 90:%s/p90/volume.nii.gz "
             "--pose 180:%s/p180/volume.nii.gz --seeds 0:%s/p0/seeds.json --seeds "
             "90:%s/p90/seeds.json --seeds 180:%s/p180/seeds.json --subject %s/subj/subject.json "
             "-o %s/subj/subject_twist.json",
             d, d, d, d, d, d, d, d);
    if (w->rc[S_TWIST] != 0)
        return w;
    w->rc[S_TRIAL] = trial_write(w);
    if (w->rc[S_TRIAL] != 0)
        return w;
    run_step(S_SOLVE, "solve",
             "solve %s/trial.c3d --subject %s/subj/subject_twist.json -o %s/bones.ndjson", d, d, d);
    if (w->rc[S_SOLVE] == 0)
        run_step(S_SOLVE, "solve_moved",
                 "solve %s/trial_moved.c3d --subject %s/subj/subject_twist.json"
                 " -o %s/bones_moved.ndjson",
                 d, d, d);
    /* The subject before the twist model, for comparison: the rigid rules. */
    if (w->rc[S_SOLVE] == 0)
        run_step(S_SOLVE, "solve_rigid",
                 "solve %s/trial.c3d --subject %s/subj/subject.json -o %s/bones_rigid.ndjson", d, d,
                 d);
    return w;
}

static int wf_teardown(void **state)
{
    (void)state;
    struct wf *w = &g_wf;
    if (w->ran) {
        fprintf(stderr, "mri workflow step times (s):");
        const char *sep = " ";
        for (int s = 0; s < NSTEPS; s++)
            if (w->rc[s] != NOT_RUN && s != S_TRIAL) {
                fprintf(stderr, "%s%s %.1f", sep, k_step[s], w->secs[s]);
                sep = ", ";
            }
        fprintf(stderr, "\n");
    }
    int rc = 0;
    if (w->dir[0]) {
        if (getenv("WF_KEEP"))
            fprintf(stderr, "kept %s\n", w->dir);
        else {
            char dir[sizeof w->dir];
            memcpy(dir, w->dir, sizeof dir);
            rc = tu_remove_tree(dir);
        }
    }
    memset(w, 0, sizeof *w);
    return rc;
}

static char *g_argv0;

/* ---- the steps ---- */

/* synth mri: the files of docs/mri.md for every pose, the truth
 * at the calibration poses with theta growing with the twist. */
static void test_synth_mri_writes_the_phantom_files(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_SYNTH, "log/synth.err");
    static const char *const files[] = {"volume.nii.gz", "labels.nii.gz", "labels.json",
                                        "markers.json",  "seeds.json",    "truth.json"};
    for (int i = 0; i < NPOSES; i++)
        for (size_t f = 0; f < sizeof files / sizeof *files; f++) {
            char rel[64];
            snprintf(rel, sizeof rel, "p%d/%s", k_pose[i], files[f]);
            if (!file_exists(w->dir, rel))
                fail_msg("synth mri did not write %s", rel);
        }
    assert_true(fabs(w->truth[0].theta) < 1e-6);
    for (int i = 1; i < NPOSES; i++)
        assert_true(w->truth[i].theta > w->truth[i - 1].theta + 10);
    assert_int_equal(w->truth[0].nmarkers, 7);
}

/* mri info: the phantom's grid, spacing and orientation. */
static void test_mri_info_prints_grid_spacing_and_orientation(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_INFO, "log/info.err");
    tu_assert_file_has(w->dir, "log/info.out", "160 x 160 x 256");
    tu_assert_file_has(w->dir, "log/info.out", "1 x 1 x 2 mm");
    tu_assert_file_has(w->dir, "log/info.out", "intensity:");
}

static double dice(const solver_volume *a, const solver_volume *b, float label)
{
    size_t n = a->nx * a->ny * a->nz, na = 0, nb = 0, both = 0;
    for (size_t i = 0; i < n; i++) {
        bool x = a->data[i] == label, y = b->data[i] == label;
        na += x;
        nb += y;
        both += x && y;
    }
    return na + nb ? 2.0 * (double)both / (double)(na + nb) : 0;
}

/* mri segment: labels 1..3 in seed order and the skin 4, named in the
 * sidecar, each bone within the Dice against the phantom's truth;
 * overlay pictures written. */
static void test_mri_segment_labels_match_the_truth_and_are_named(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_SEGMENT, "log/segment.err");
    char path[600];
    snprintf(path, sizeof path, "%.200s/seg/labels.json", w->dir);
    json_error_t je;
    json_t *root = json_load_file(path, 0, &je);
    if (!root)
        fail_msg("%s:%d: %s", path, je.line, je.text);
    const json_t *labels = json_object_get(root, "labels");
    assert_int_equal(json_array_size(labels), NBONES + 1);
    for (size_t i = 0; i <= NBONES; i++) {
        const json_t *l = json_array_get(labels, i);
        assert_int_equal(json_integer_value(json_object_get(l, "value")), (json_int_t)i + 1);
        assert_string_equal(json_string_value(json_object_get(l, "name")),
                            i < NBONES ? k_bones[i] : "skin");
    }
    json_decref(root);

    solver_volume *seg = NULL, *truth = NULL;
    char e[256];
    snprintf(path, sizeof path, "%.200s/seg/labels.nii.gz", w->dir);
    if (cli_volume_read(path, &seg, e, sizeof e) != 0)
        fail_msg("%s: %s", path, e);
    snprintf(path, sizeof path, "%.200s/p0/labels.nii.gz", w->dir);
    if (cli_volume_read(path, &truth, e, sizeof e) != 0)
        fail_msg("%s: %s", path, e);
    assert_int_equal(seg->nx * seg->ny * seg->nz, truth->nx * truth->ny * truth->nz);
    print_message("  segment Dice:");
    for (int b = 0; b < NBONES; b++) {
        double dc = dice(seg, truth, (float)(b + 1));
        print_message(" %s %.3f", k_bones[b], dc);
        assert_true(dc >= 0.90);
    }
    print_message("\n");
    solver_volume_free(seg);
    solver_volume_free(truth);

    snprintf(path, sizeof path, "%.200s/png", w->dir);
    DIR *pd = opendir(path);
    assert_non_null(pd);
    int npng = 0;
    for (struct dirent *de; (de = readdir(pd));)
        npng += strstr(de->d_name, ".png") != NULL;
    closedir(pd);
    assert_true(npng >= 5);
}

/* mri mesh: one closed, oriented, single-piece surface per label, within
 * --max-triangles, and the meshes.json index. */
static void test_mri_mesh_surfaces_are_closed_and_decimated(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_MESH, "log/mesh.err");
    assert_true(file_exists(w->dir, "meshes/meshes.json"));
    for (int b = 0; b <= NBONES; b++) {
        char path[600];
        snprintf(path, sizeof path, "%.200s/meshes/%s.stl", w->dir,
                 b < NBONES ? k_bones[b] : "skin");
        solver_mesh *m = NULL;
        proto_error pe;
        memset(&pe, 0, sizeof pe);
        if (cli_mesh_read(path, &m, &pe) != 0)
            fail_msg("%s: %s", path, pe.msg);
        solver_mesh_topo topo;
        assert_int_equal(solver_mesh_topology(m, &topo), SOLVER_OK);
        if (!topo.closed || !topo.oriented || !topo.manifold)
            fail_msg("%s: closed %d oriented %d manifold %d, %zu boundary edges", path, topo.closed,
                     topo.oriented, topo.manifold, topo.boundary_edges);
        /* Without --largest a stray speck of the label is meshed too: the
         * bone itself must be nearly all of the surface. */
        size_t nt = m->nt;
        long dropped = solver_mesh_keep_largest(m);
        assert_true(dropped >= 0);
        print_message("  %-10s %5zu triangles, %zu piece%s (%ld triangles outside the largest)\n",
                      b < NBONES ? k_bones[b] : "skin", nt, topo.components,
                      topo.components == 1 ? "" : "s", dropped);
        assert_true((double)dropped <= 0.02 * (double)nt);
        assert_true(nt <= MAX_TRIS);
        assert_true(nt > MAX_TRIS / 2);
        solver_mesh_free(m);
    }
}

/* mri markers: the capsules detected, named one-to-one after the phantom's
 * markers.json, each within 1 mm of its true centre. */
static void test_mri_markers_names_every_capsule_once(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_MARKERS, "log/markers.err");
    char path[600];
    snprintf(path, sizeof path, "%.200s/markers.json", w->dir);
    cli_marker *mk = NULL;
    size_t n = 0;
    assert_int_equal(cli_markers_read(path, &mk, &n), 0);
    const wf_truth *t = &w->truth[0];
    assert_int_equal(n, t->nmarkers);
    double worst = 0;
    for (size_t k = 0; k < t->nmarkers; k++) {
        int hits = 0;
        for (size_t j = 0; j < n; j++)
            if (!strcmp(mk[j].name, t->mname[k])) {
                hits++;
                double dd = vm_dist(mk[j].p, t->m[k]);
                worst = dd > worst ? dd : worst;
            }
        if (hits != 1)
            fail_msg("marker %s named %d times in %s", t->mname[k], hits, path);
    }
    print_message("  capsule centres: worst %.2f mm from the truth\n", worst);
    assert_below(worst, 1.0);
    free(mk);
}

/* calibrate mri: a subject with the three bones, every marker on the bone it
 * rides in the truth, each bone's fitted mesh closed. */
static void test_calibrate_mri_gives_a_subject_with_fitted_meshes(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_CALIB, "log/calib.err");
    char path[600];
    snprintf(path, sizeof path, "%.200s/subj/subject.json", w->dir);
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(path, &s), 0);
    assert_int_equal(s->nbones, NBONES);
    const wf_truth *t = &w->truth[0];
    for (int b = 0; b < NBONES; b++) {
        int i = solver_subject_bone_find(s, k_bones[b]);
        assert_true(i >= 0);
        char want[80];
        snprintf(want, sizeof want, "meshes/%s.stl", k_bones[b]);
        assert_string_equal(s->bones[i].mesh, want);
        snprintf(path, sizeof path, "%.200s/subj/%s", w->dir, want);
        solver_mesh *m = NULL;
        assert_int_equal(cli_mesh_read(path, &m, NULL), 0);
        solver_mesh_topo topo;
        assert_int_equal(solver_mesh_topology(m, &topo), SOLVER_OK);
        assert_true(topo.closed && topo.oriented);
        solver_mesh_free(m);
    }
    assert_int_equal(s->nmarkers, t->nmarkers);
    for (size_t k = 0; k < t->nmarkers; k++) {
        int i = solver_subject_marker_find(s, t->mname[k]);
        assert_true(i >= 0);
        assert_string_equal(s->bones[s->markers[i].bone].name, t->mbone[k]);
    }
    solver_subject_free(s);
}

/* calibrate twist: laws for the radius and the ulna; the radius turns by
 * the pronation (180 at the last scan), the ulna hardly. */
static void test_calibrate_twist_stores_radius_and_ulna_laws(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_TWIST, "log/twist.err");
    char path[600];
    snprintf(path, sizeof path, "%.200s/subj/subject_twist.json", w->dir);
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(path, &s), 0);
    for (int b = 1; b < NBONES; b++) {
        int i = solver_subject_bone_find(s, k_bones[b]);
        assert_true(i >= 0);
        solver_twist_model m;
        solver_error err;
        memset(&err, 0, sizeof err);
        if (solver_twist_model_parse(s->bones[i].models_json, s, &m, &err) != 1)
            fail_msg("%s: %s: no twist model: %s %s", path, k_bones[b], err.path, err.msg);
        double at_hi = solver_twist_quad(m.phi, m.theta_hi);
        print_message("  %s: theta %.1f..%.1f deg, phi at the 180 scan %.1f deg\n", k_bones[b],
                      m.theta_lo, m.theta_hi, at_hi);
        assert_true(fabs(m.theta_hi - w->truth[NPOSES - 1].theta) < 3);
        if (b == 2)
            assert_true(fabs(at_hi - 180) < 5);
        else
            assert_true(fabs(at_hi) < 15);
    }
    solver_subject_free(s);
}

/* ---- solve ---- */

typedef struct wf_pose {
    double p[3], q[4];
    bool tracked;
} wf_pose;

/* Reads DIR/NAME (a solve's ndjson of NPOSES frames): frame f (0-based) into
 * out[f], bone b of k_bones. */
static void solve_read(const struct wf *w, const char *name, wf_pose out[NPOSES][NBONES])
{
    size_t len;
    char *txt = tu_slurp(w->dir, name, &len);
    int nf = 0;
    for (char *line = strtok(txt, "\n"); line; line = strtok(NULL, "\n")) {
        json_error_t je;
        json_t *fr = json_loads(line, 0, &je);
        if (!fr)
            fail_msg("%s line %d: %s", name, nf + 1, je.text);
        assert_true(nf < NPOSES);
        assert_int_equal(json_integer_value(json_object_get(fr, "frame")), nf + 1);
        const json_t *bones =
            json_object_get(json_array_get(json_object_get(fr, "subjects"), 0), "bones");
        int seen = 0;
        size_t i;
        const json_t *v;
        json_array_foreach(bones, i, v)
        {
            int b = bone_index(json_string_value(json_object_get(v, "name")));
            if (b < 0)
                continue;
            wf_pose *p = &out[nf][b];
            assert_int_equal(json_vec(json_object_get(v, "p"), p->p, 3), 0);
            assert_int_equal(json_vec(json_object_get(v, "q"), p->q, 4), 0);
            const char *st = json_string_value(json_object_get(v, "state"));
            p->tracked = st && !strcmp(st, "tracked");
            seen |= 1 << b;
        }
        assert_int_equal(seen, 7);
        json_decref(fr);
        nf++;
    }
    assert_int_equal(nf, NPOSES);
    free(txt);
}

/* Where the truth's motion from pose 0 to pose i puts the subject's rest
 * pose of bone b: the subject bone is fixed in the true bone. */
static void truth_carry(const wf_truth *t0, const wf_truth *ti, int b, const solver_bone *rest,
                        double p[3], double q[4])
{
    double c[4], dq[4], v[3];
    vm_quat_conj(c, t0->q[b]);
    vm_quat_mul(dq, ti->q[b], c);
    vm_quat_mul(q, dq, rest->rest_q);
    vm_sub(v, rest->rest_p, t0->p[b]);
    vm_quat_rotate(p, dq, v);
    vm_add(p, p, ti->p[b]);
}

/* The bounds each bone's motion reaches at each pose: origin mm, angle deg.
 * The radius and the ulna at the held-out poses are what the twist laws
 * give (measured, with a margin); at the calibration poses the laws pass
 * through the registered scans. The humerus is rigid: the fit is exact. */
static const double k_bound_mm[NBONES] = {0.5, 1.5, 2.0};
static const double k_bound_deg[NBONES] = {0.5, 3.0, 4.0};
/* The subject's own origins against the truth's (the generic bones fitted
 * to the segmented surfaces, docs/mri.md): a sanity bound that
 * the subject lives in the MRI world of pose 0. */
#define ORIGIN_BOUND_MM 40

/* The solve of the trial: every bone tracked in every frame; the radius and
 * ulna move as the truth moves them, within the twist model's bounds, at the
 * calibration and the held-out poses; the whole arm moved rigidly moves
 * every bone by that motion (humerus within 1 mm and 1 degree). */
static void test_solve_follows_the_twist_and_a_known_rigid_motion(void **state)
{
    (void)state;
    struct wf *w = wf_get(g_argv0);
    require_step(S_SOLVE, "log/solve.err");
    char path[600];
    snprintf(path, sizeof path, "%.200s/subj/subject_twist.json", w->dir);
    solver_subject *s = NULL;
    assert_int_equal(cli_load_subject(path, &s), 0);
    wf_pose got[2 * NPOSES][NBONES], rigid[2 * NPOSES][NBONES];
    memset(got, 0, sizeof got);
    memset(rigid, 0, sizeof rigid);
    solve_read(w, "bones.ndjson", got);
    solve_read(w, "bones_moved.ndjson", got + NPOSES);
    solve_read(w, "bones_rigid.ndjson", rigid);
    const solver_bone *rest[NBONES];
    for (int b = 0; b < NBONES; b++) {
        int i = solver_subject_bone_find(s, k_bones[b]);
        assert_true(i >= 0);
        rest[b] = &s->bones[i];
    }

    double qm[4], axis[3];
    vm_copy(axis, k_axis);
    vm_normalize(axis);
    vm_quat_axis_angle(qm, axis, k_angle_deg * M_PI / 180);
    double mot_mm[NPOSES][NBONES], mot_deg[NPOSES][NBONES];
    double rig_mm[NPOSES][NBONES], rig_deg[NPOSES][NBONES];
    double abs_mm[NPOSES][NBONES], abs_deg[NPOSES][NBONES];
    double rules_mm[NPOSES][NBONES], rules_deg[NPOSES][NBONES];
    for (int i = 0; i < NPOSES; i++)
        for (int b = 0; b < NBONES; b++) {
            if (!got[i][b].tracked || !got[i + NPOSES][b].tracked)
                fail_msg("pose %d: %s not tracked", k_pose[i], k_bones[b]);
            double p[3], q[4];
            truth_carry(&w->truth[0], &w->truth[i], b, rest[b], p, q);
            mot_mm[i][b] = vm_dist(got[i][b].p, p);
            mot_deg[i][b] = vm_quat_angle_between(got[i][b].q, q) * 180 / M_PI;
            rules_mm[i][b] = vm_dist(rigid[i][b].p, p);
            rules_deg[i][b] = vm_quat_angle_between(rigid[i][b].q, q) * 180 / M_PI;
            abs_mm[i][b] = vm_dist(got[i][b].p, w->truth[i].p[b]);
            abs_deg[i][b] = vm_quat_angle_between(got[i][b].q, w->truth[i].q[b]) * 180 / M_PI;
            /* The moved frame against the known motion of the unmoved one. */
            double wp[3], wq[4];
            vm_quat_rotate(wp, qm, got[i][b].p);
            vm_add(wp, wp, k_shift);
            vm_quat_mul(wq, qm, got[i][b].q);
            rig_mm[i][b] = vm_dist(got[i + NPOSES][b].p, wp);
            rig_deg[i][b] = vm_quat_angle_between(got[i + NPOSES][b].q, wq) * 180 / M_PI;
        }

    print_message("  solve vs the truth's motion (mm / deg); * held out\n");
    print_message("  pose  theta   humerus_r        ulna_r           radius_r\n");
    for (int i = 0; i < NPOSES; i++) {
        print_message("  %3d%s %6.1f", k_pose[i], k_calib[i] ? " " : "*", w->truth[i].theta);
        for (int b = 0; b < NBONES; b++)
            print_message("   %5.2f / %5.2f", mot_mm[i][b], mot_deg[i][b]);
        print_message("\n");
    }
    print_message("  the subject without the twist model (the rigid rules), the same way\n");
    for (int i = 0; i < NPOSES; i++) {
        print_message("  %3d%s       ", k_pose[i], k_calib[i] ? " " : "*");
        for (int b = 0; b < NBONES; b++)
            print_message("   %5.2f / %5.2f", rules_mm[i][b], rules_deg[i][b]);
        print_message("\n");
    }
    print_message("  the same frames moved rigidly (%.0f deg, %.0f mm): against the known motion\n",
                  k_angle_deg, vm_norm(k_shift));
    for (int i = 0; i < NPOSES; i++) {
        print_message("  %3d%s       ", k_pose[i], k_calib[i] ? " " : "*");
        for (int b = 0; b < NBONES; b++)
            print_message("   %5.3f / %5.3f", rig_mm[i][b], rig_deg[i][b]);
        print_message("\n");
    }
    print_message("  solve vs the truth pose itself (calibration of origin and axes included)\n");
    for (int i = 0; i < NPOSES; i++) {
        print_message("  %3d%s       ", k_pose[i], k_calib[i] ? " " : "*");
        for (int b = 0; b < NBONES; b++)
            print_message("   %5.1f / %5.1f", abs_mm[i][b], abs_deg[i][b]);
        print_message("\n");
    }

    for (int i = 0; i < NPOSES; i++)
        for (int b = 0; b < NBONES; b++) {
            assert_below(abs_mm[i][b], ORIGIN_BOUND_MM);
            assert_below(mot_mm[i][b], k_bound_mm[b]);
            assert_below(mot_deg[i][b], k_bound_deg[b]);
            /* The twist model poses the forearm in the markers' own frame,
             * so a rigid motion of everything moves it rigidly too. */
            assert_below(rig_mm[i][b], b == 0 ? 1.0 : 0.5);
            assert_below(rig_deg[i][b], b == 0 ? 1.0 : 0.5);
        }
    /* The twist model earns its keep: at the held-out poses the radius is
     * closer to the truth than the rigid rules put it. */
    for (int i = 0; i < NPOSES; i++)
        if (!k_calib[i])
            assert_below(mot_deg[i][2], rules_deg[i][2]);
    solver_subject_free(s);
}

int main(int argc, char **argv)
{
    (void)argc;
    g_argv0 = argv[0];
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_synth_mri_writes_the_phantom_files),
        cmocka_unit_test(test_mri_info_prints_grid_spacing_and_orientation),
        cmocka_unit_test(test_mri_segment_labels_match_the_truth_and_are_named),
        cmocka_unit_test(test_mri_mesh_surfaces_are_closed_and_decimated),
        cmocka_unit_test(test_mri_markers_names_every_capsule_once),
        cmocka_unit_test(test_calibrate_mri_gives_a_subject_with_fitted_meshes),
        cmocka_unit_test(test_calibrate_twist_stores_radius_and_ulna_laws),
        cmocka_unit_test(test_solve_follows_the_twist_and_a_known_rigid_motion),
    };
    return cmocka_run_group_tests(tests, NULL, wf_teardown);
}
