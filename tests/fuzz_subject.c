/* fuzz_subject.c - libFuzzer entry for the subject JSON loader (`make fuzz`).
 * Run: build/fuzz/fuzz_subject CORPUS_DIR (seed with configs/models and
 * tests/data/subjects). Any input must load, or fail with a message and a
 * JSON path; whatever loads must dump and load again. */
#include <stdlib.h>
#include <string.h>

#include "solver/subject.h"

int LLVMFuzzerTestOneInput(const unsigned char *data, size_t size);

int LLVMFuzzerTestOneInput(const unsigned char *data, size_t size)
{
    solver_subject *s = NULL;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = solver_subject_parse((const char *)data, size, "fuzz", &s, &err);
    if (rc != 0) {
        if (rc > 0 || !err.msg[0] || err.path[0] != '$')
            __builtin_trap();
        return 0;
    }
    char *txt = solver_subject_dump(s);
    if (txt) {
        solver_subject *again = NULL;
        if (solver_subject_parse(txt, strlen(txt), "dump", &again, &err) != 0)
            __builtin_trap(); /* what we write we must read */
        solver_subject_free(again);
        free(txt);
    }
    solver_subject_free(s);
    return 0;
}
