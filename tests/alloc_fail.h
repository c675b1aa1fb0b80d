/* alloc_fail.h - allocation-failure injection for the chaos tests: the
 * binary's malloc, calloc, realloc and free forward to glibc's own, and
 * while `armed` is set they count (nalloc: attempts, live: blocks made minus
 * blocks freed) and make attempt number fail_at return NULL.
 *
 * Include it in exactly one file of the binary. Where the interposition
 * works (glibc, no AddressSanitizer, which brings its own allocator) CHAOS
 * is defined; elsewhere nothing is, and the tests skip. */
#ifndef BONECAP_TESTS_ALLOC_FAIL_H
#define BONECAP_TESTS_ALLOC_FAIL_H

#include <stddef.h>

#if defined(__GLIBC__) && !defined(__SANITIZE_ADDRESS__)
#define CHAOS 1
extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void __libc_free(void *);

static volatile int armed;    /* count and fail only while set */
static volatile long fail_at; /* the allocation (1-based) that fails */
static volatile long nalloc;  /* allocations attempted while armed */
static volatile long live;    /* allocations made minus frees, while armed */

static int chaos_fail(void) { return armed && ++nalloc == fail_at; }
void *malloc(size_t n)
{
    if (chaos_fail())
        return NULL;
    void *p = __libc_malloc(n);
    if (armed && p)
        live++;
    return p;
}
void *calloc(size_t a, size_t b)
{
    if (chaos_fail())
        return NULL;
    void *p = __libc_calloc(a, b);
    if (armed && p)
        live++;
    return p;
}
void *realloc(void *q, size_t n)
{
    if (chaos_fail())
        return NULL;
    void *p = __libc_realloc(q, n);
    if (armed && p && !q)
        live++;
    return p;
}
void free(void *p)
{
    if (armed && p)
        live--;
    __libc_free(p);
}
#endif

#endif
