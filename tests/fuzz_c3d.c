/* fuzz_c3d.c - libFuzzer entry for the C3D/TRC readers (`make fuzz`).
 * Run: build/fuzz/fuzz_c3d CORPUS_DIR -max_len=200000
 * Seed the corpus with small real files and files from proto_c3d_write. */
#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "protocol/trial.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    proto_trial *t = NULL;
    proto_error err;
    memset(&err, 0, sizeof err);
    int rc = proto_trial_read(data, size, PROTO_READ_ANALOG, &t, &err);
    if (rc == 0) {
        /* Touch what the reader promised so ASan sees every array. */
        volatile float sink = 0;
        for (size_t i = 0; i < t->nframes * t->npoints * 3; i++)
            sink += t->xyz[i];
        for (size_t i = 0; i < t->npoints; i++)
            sink += (float)(strlen(t->labels[i]) + strlen(t->names[i]) + strlen(t->subjects[i]) +
                            strlen(t->descriptions[i]));
        (void)sink;
        proto_trial_free(t);
    } else if (rc >= 0 || err.msg[0] == '\0' || err.offset < -1 || err.offset > (long)size) {
        __builtin_trap(); /* the error contract was broken */
    }
    return 0;
}
