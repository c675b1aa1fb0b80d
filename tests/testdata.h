/* testdata.h - where the real recordings are, for tests and benchmarks.
 * BONECAP_DATA overrides the default ../shared/data (relative to the
 * repository root, where tests run). Tests that need the data call
 * TD_REQUIRE() first: without the folder they print why and skip. */
#ifndef BONECAP_TESTS_TESTDATA_H
#define BONECAP_TESTS_TESTDATA_H

#include <stdio.h>
#include <stdlib.h>
#include <sys/stat.h>

static inline const char *td_dir(void)
{
    const char *d = getenv("BONECAP_DATA");
    return (d && *d) ? d : "../shared/data";
}

/* Full path of a file under the data folder (static buffer, one at a time
 * per call site is fine for tests). */
static inline const char *td_path(char *buf, size_t size, const char *rel)
{
    snprintf(buf, size, "%s/%s", td_dir(), rel);
    return buf;
}

static inline int td_present(void)
{
    struct stat st;
    return stat(td_dir(), &st) == 0 && S_ISDIR(st.st_mode);
}

#define TD_REQUIRE()                                                                               \
    do {                                                                                           \
        if (!td_present()) {                                                                       \
            fprintf(stderr, "skip: data folder %s absent (set BONECAP_DATA)\n", td_dir());         \
            skip();                                                                                \
        }                                                                                          \
    } while (0)

#endif
