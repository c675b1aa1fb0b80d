/* fuzz_nifti.c - libFuzzer entry for the NIfTI reader (`make fuzz`).
 * The Makefile's fuzz rule links protocol/ and solver/ only, so the reader's source is included
 * here. Each input is written to a temporary .nii (first byte even) or, gzip-compressed, to a
 * .nii.gz (first byte odd) and read back. Any input must read, or fail with a message naming
 * the file; whatever reads must be written and read again with the same voxels.
 * Run: build/fuzz/fuzz_nifti CORPUS_DIR (seed with a few small .nii files). */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>
#include <zlib.h>

#include "clients/nifti_io.c"

int LLVMFuzzerTestOneInput(const unsigned char *data, size_t size);

static int put_file(const char *path, const unsigned char *data, size_t size, bool gz)
{
    if (gz) {
        gzFile z = gzopen(path, "wb1");
        if (!z)
            return -1;
        int ok = size == 0 || gzwrite(z, data, (unsigned)size) == (int)size;
        return gzclose(z) == Z_OK && ok ? 0 : -1;
    }
    FILE *f = fopen(path, "wb");
    if (!f)
        return -1;
    int ok = fwrite(data, 1, size, f) == size;
    return fclose(f) == 0 && ok ? 0 : -1;
}

int LLVMFuzzerTestOneInput(const unsigned char *data, size_t size)
{
    char path[64], again[64], err[1024];
    bool gz = size > 0 && (data[0] & 1);
    snprintf(path, sizeof path, "/tmp/fuzz_nifti.%d.nii%s", (int)getpid(), gz ? ".gz" : "");
    snprintf(again, sizeof again, "/tmp/fuzz_nifti.%d.w.nii.gz", (int)getpid());
    if (put_file(path, data, size, gz))
        return 0;
    solver_volume *v = NULL;
    err[0] = 0;
    int rc = cli_volume_read(path, &v, err, sizeof err);
    if (rc != 0) {
        if (rc != -1 || v || !strstr(err, path))
            __builtin_trap();
    } else {
        solver_volume *w = NULL;
        if (v->nx <= 32767 && v->ny <= 32767 && v->nz <= 32767 &&
            cli_volume_write(again, v, CLI_NIFTI_FLOAT32, err, sizeof err) == 0) {
            if (cli_volume_read(again, &w, err, sizeof err) != 0 || w->nx != v->nx ||
                memcmp(w->data, v->data, v->nx * v->ny * v->nz * sizeof(float)))
                __builtin_trap(); /* what we write we must read */
            solver_volume_free(w);
        }
        solver_volume_free(v);
    }
    unlink(path);
    unlink(again);
    return 0;
}
