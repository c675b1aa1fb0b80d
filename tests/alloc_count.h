/* alloc_count.h - counts the malloc, calloc and realloc calls of a test or
 * benchmark binary, so a per-frame path can be asserted allocation-free.
 *
 * Include it in exactly one file of the binary: it defines malloc, calloc
 * and realloc, forwarding to glibc's own. Where that interposition works
 * (glibc, no AddressSanitizer, which brings its own allocator) COUNT_ALLOCS
 * is defined; elsewhere nothing is, and callers skip their counts:
 *
 *     #ifdef COUNT_ALLOCS
 *         nallocs = 0; count_allocs = 1;  ... the path ...  count_allocs = 0;
 *         assert_int_equal(nallocs, 0);
 *     #endif
 */
#ifndef BONECAP_TESTS_ALLOC_COUNT_H
#define BONECAP_TESTS_ALLOC_COUNT_H

#include <stddef.h>

#if defined(__GLIBC__) && !defined(__SANITIZE_ADDRESS__)
#define COUNT_ALLOCS 1
extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
static volatile int count_allocs; /* count while nonzero */
static volatile long nallocs;     /* calls counted so far */
void *malloc(size_t n)
{
    if (count_allocs)
        nallocs++;
    return __libc_malloc(n);
}
void *calloc(size_t a, size_t b)
{
    if (count_allocs)
        nallocs++;
    return __libc_calloc(a, b);
}
void *realloc(void *p, size_t n)
{
    if (count_allocs)
        nallocs++;
    return __libc_realloc(p, n);
}
#endif

#endif
