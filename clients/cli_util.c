/* cli_util.c - file, range and clock helpers shared by the bonecap subcommands. */
#include <errno.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>

#include "clients/cmd.h"

int cli_read_file(const char *path, uint8_t **buf, size_t *len)
{
    FILE *f = fopen(path, "rb");
    if (!f) {
        fprintf(stderr, "bonecap: %s: %s\n", path, strerror(errno));
        return -1;
    }
    struct stat st;
    if (fstat(fileno(f), &st) != 0 || !S_ISREG(st.st_mode)) {
        fprintf(stderr, "bonecap: %s: not a regular file\n", path);
        fclose(f);
        return -1;
    }
    size_t n = (size_t)st.st_size;
    uint8_t *b = malloc(n + 1);
    if (!b) {
        fprintf(stderr, "bonecap: %s: out of memory (%zu bytes)\n", path, n);
        fclose(f);
        return -1;
    }
    if (n && fread(b, 1, n, f) != n) {
        fprintf(stderr, "bonecap: %s: read error\n", path);
        free(b);
        fclose(f);
        return -1;
    }
    fclose(f);
    b[n] = 0;
    *buf = b;
    *len = n;
    return 0;
}

int cli_load_trial(const char *path, unsigned flags, proto_trial **out)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    proto_error err;
    memset(&err, 0, sizeof err);
    int rc = proto_trial_read(buf, len, flags, out, &err);
    free(buf);
    if (rc < 0) {
        if (err.line > 0)
            fprintf(stderr, "bonecap: %s:%ld: %s\n", path, err.line, err.msg);
        else if (err.offset >= 0)
            fprintf(stderr, "bonecap: %s: byte %ld: %s\n", path, err.offset, err.msg);
        else
            fprintf(stderr, "bonecap: %s: %s\n", path, err.msg[0] ? err.msg : proto_strerror(rc));
        return -1;
    }
    return 0;
}

int cli_load_subject(const char *path, solver_subject **out)
{
    uint8_t *buf;
    size_t len;
    if (cli_read_file(path, &buf, &len) != 0)
        return -1;
    solver_error err;
    memset(&err, 0, sizeof err);
    int rc = solver_subject_parse((const char *)buf, len, path, out, &err);
    free(buf);
    if (rc < 0) {
        fprintf(stderr, "bonecap: %s:%d:%d: %s%s%s\n", path, err.line, err.column, err.path,
                err.path[0] ? ": " : "", err.msg[0] ? err.msg : solver_strerror(rc));
        return -1;
    }
    return 0;
}

int cli_save_subject(const char *path, const solver_subject *s)
{
    char *txt = solver_subject_dump(s);
    if (!txt) {
        fprintf(stderr, "bonecap: %s: out of memory\n", path);
        return -1;
    }
    size_t n = strlen(path) + 8;
    char *tmp = malloc(n);
    if (!tmp) {
        free(txt);
        return -1;
    }
    snprintf(tmp, n, "%s.tmp", path);
    FILE *f = fopen(tmp, "w");
    int rc = -1;
    if (!f) {
        fprintf(stderr, "bonecap: %s: %s\n", tmp, strerror(errno));
    } else {
        size_t len = strlen(txt);
        int ok = fwrite(txt, 1, len, f) == len;
        ok = (fclose(f) == 0) && ok;
        if (!ok)
            fprintf(stderr, "bonecap: %s: write error\n", tmp);
        else if (rename(tmp, path) != 0)
            fprintf(stderr, "bonecap: %s: %s\n", path, strerror(errno));
        else
            rc = 0;
        if (rc != 0)
            remove(tmp);
    }
    free(tmp);
    free(txt);
    return rc;
}

int cli_parse_range(const char *s, long *a, long *b)
{
    const char *colon = strchr(s, ':');
    if (!colon)
        return -1;
    char *end;
    if (colon != s) {
        long v = strtol(s, &end, 10);
        if (end != colon)
            return -1;
        *a = v;
    }
    if (colon[1]) {
        long v = strtol(colon + 1, &end, 10);
        if (*end)
            return -1;
        *b = v;
    }
    return 0;
}

int cli_frame_indices(const proto_trial *t, long a, long b, size_t *i0, size_t *i1)
{
    long first = t->first_frame;
    long last = first + (long)t->nframes - 1;
    if (a < first)
        a = first;
    if (b > last)
        b = last;
    if (t->nframes == 0 || a > b) {
        fprintf(stderr, "bonecap: frame range %ld:%ld is empty (file has frames %ld:%ld)\n", a, b,
                first, last);
        return -1;
    }
    *i0 = (size_t)(a - first);
    *i1 = (size_t)(b - first);
    return 0;
}

double cli_now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int cli_make_dirs(const char *prog, const char *dir)
{
    char buf[4096];
    if (snprintf(buf, sizeof buf, "%s", dir) >= (int)sizeof buf) {
        fprintf(stderr, "%s: %s: path too long\n", prog, dir);
        return -1;
    }
    for (char *p = buf + 1;; p++) {
        if (*p != '/' && *p)
            continue;
        char c = *p;
        *p = 0;
        struct stat st;
        if (mkdir(buf, 0777) != 0 && errno != EEXIST) {
            fprintf(stderr, "%s: %s: cannot create: %s\n", prog, buf, strerror(errno));
            return -1;
        }
        if (stat(buf, &st) != 0 || !S_ISDIR(st.st_mode)) {
            fprintf(stderr, "%s: %s: not a folder\n", prog, buf);
            return -1;
        }
        if (!c)
            return 0;
        *p = c;
    }
}

int cli_make_parent_dirs(const char *prog, const char *path)
{
    const char *slash = strrchr(path, '/');
    if (!slash || slash == path)
        return 0;
    char buf[4096];
    size_t n = (size_t)(slash - path);
    if (n >= sizeof buf) {
        fprintf(stderr, "%s: %s: path too long\n", prog, path);
        return -1;
    }
    memcpy(buf, path, n);
    buf[n] = 0;
    return cli_make_dirs(prog, buf);
}
