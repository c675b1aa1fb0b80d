/* fuzz_nifti.c - libFuzzer entry for the NIfTI reader and writer (`make fuzz`).
 * The Makefile's fuzz rule links protocol/ and solver/ only, so the reader's source is included
 * here (nifticlib, znzlib and zlib come from LDLIBS_FORMATS). The first byte of an input picks
 * the container; the rest is the file, written to a temporary .nii (first byte even) or,
 * gzip-compressed, to a .nii.gz (first byte odd) and read back. Any input must read, or fail with a message naming the file; whatever reads must be
 * written and read again with the same voxels; and neither the pre-check nor nifticlib may
 * print anything (stderr goes to a file around each call, which must stay empty).
 * Run: build/fuzz/fuzz_nifti CORPUS_DIR (seed with a few small .nii files, each after a 0 or 1
 * byte). */
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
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

/* stderr into log (truncated) until unmute; unmute traps if anything was printed. */
static int mute(const char *log)
{
    fflush(stderr);
    int saved = dup(2);
    int fd = open(log, O_WRONLY | O_CREAT | O_TRUNC, 0600);
    if (saved < 0 || fd < 0 || dup2(fd, 2) != 2)
        __builtin_trap();
    close(fd);
    return saved;
}

static void unmute(int saved, const char *log)
{
    fflush(stderr);
    if (dup2(saved, 2) != 2)
        __builtin_trap();
    close(saved);
    struct stat st;
    if (stat(log, &st) != 0 || st.st_size != 0)
        __builtin_trap(); /* the reader or nifticlib printed something */
}

int LLVMFuzzerTestOneInput(const unsigned char *data, size_t size)
{
    char path[64], again[64], log[64], err[1024];
    if (size == 0)
        return 0;
    bool gz = data[0] & 1;
    data++;
    size--;
    snprintf(path, sizeof path, "/tmp/fuzz_nifti.%d.nii%s", (int)getpid(), gz ? ".gz" : "");
    snprintf(again, sizeof again, "/tmp/fuzz_nifti.%d.w.nii.gz", (int)getpid());
    snprintf(log, sizeof log, "/tmp/fuzz_nifti.%d.stderr", (int)getpid());
    if (put_file(path, data, size, gz))
        return 0;
    solver_volume *v = NULL;
    err[0] = 0;
    int saved = mute(log);
    int rc = cli_volume_read(path, &v, err, sizeof err);
    unmute(saved, log);
    if (rc != 0) {
        if (rc != -1 || v || !strstr(err, path))
            __builtin_trap();
    } else {
        solver_volume *w = NULL;
        saved = mute(log);
        int wrc = v->nx <= 32767 && v->ny <= 32767 && v->nz <= 32767
                      ? cli_volume_write(again, v, CLI_NIFTI_FLOAT32, err, sizeof err)
                      : -1;
        int rrc = wrc == 0 ? cli_volume_read(again, &w, err, sizeof err) : 0;
        unmute(saved, log);
        if (wrc == 0) {
            if (rrc != 0 || w->nx != v->nx || w->ny != v->ny || w->nz != v->nz ||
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
