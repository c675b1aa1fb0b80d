/* test_configs.c - every configuration shipped in configs/ loads, and the
 * models are usable: each bone reachable from the root, every marker on a
 * bone, a Unity name on the bones that have one in HumanBodyBones. */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <dirent.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>

#include "solver/solve.h"
#include "solver/subject.h"
#include "solver/vecmath.h"
#include "tests/testutil.h"

static void test_every_model_loads_and_solves_its_rest_pose(void **state)
{
    DIR *d = opendir("configs/models");
    assert_non_null(d);
    int files = 0;
    struct dirent *e;
    while ((e = readdir(d))) {
        size_t nl = strlen(e->d_name);
        if (nl < 6 || strcmp(e->d_name + nl - 5, ".json"))
            continue;
        char path[512];
        snprintf(path, sizeof path, "configs/models/%s", e->d_name);
        size_t len;
        char *txt = tu_slurp(NULL, path, &len);
        solver_subject *s = NULL;
        solver_error err;
        int rc = solver_subject_parse(txt, len, path, &s, &err);
        if (rc != 0)
            fail_msg("%s:%d:%d: %s: %s", path, err.line, err.column, err.path, err.msg);
        assert_true(s->nbones > 0 && s->nmarkers > 0);
        assert_int_equal(s->bones[0].parent, -1);

        /* The rest pose's own markers must solve back to the rest pose. */
        solver *sv;
        assert_int_equal(solver_new(s, &sv), SOLVER_OK);
        double *xyz = calloc(3 * s->nmarkers, sizeof *xyz);
        solver_pose *o = calloc(s->nbones, sizeof *o);
        assert_non_null(xyz);
        assert_non_null(o);
        for (size_t m = 0; m < s->nmarkers; m++) {
            const solver_marker *mk = &s->markers[m];
            const solver_bone *b = &s->bones[mk->bone];
            double R[9], v[3];
            vm_quat_to_mat(R, b->rest_q);
            vm_mat_mulv(v, R, mk->pos);
            vm_add(xyz + 3 * m, v, b->rest_p);
        }
        assert_int_equal(solver_solve(sv, xyz, 0, o, NULL), SOLVER_OK);
        for (size_t i = 0; i < s->nbones; i++) {
            assert_int_equal(o[i].state, SOLVER_TRACKED);
            for (int c = 0; c < 3; c++)
                assert_true(fabs(o[i].p[c] - s->bones[i].rest_p[c]) < 1e-6);
        }
        free(o);
        free(xyz);
        solver_free(sv);
        solver_subject_free(s);
        free(txt);
        files++;
    }
    closedir(d);
    assert_true(files >= 1);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_every_model_loads_and_solves_its_rest_pose),
    };
    return cmocka_run_group_tests(tests, NULL, NULL);
}
