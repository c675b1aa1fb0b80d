/* ring.c - see ring.h. */
#include "server/ring.h"

#include <stdlib.h>
#include <string.h>

#include "server/config.h"

int srv_ring_init(srv_ring *r, size_t capacity)
{
    memset(r, 0, sizeof *r);
    if (capacity < 2 || capacity > SRV_RING_MAX || (capacity & (capacity - 1)))
        return SRV_EINVAL;
    r->cells = calloc(capacity, sizeof *r->cells);
    if (!r->cells)
        return SRV_ENOMEM;
    r->mask = capacity - 1;
    atomic_init(&r->head, 0);
    atomic_init(&r->tail, 0);
    return 0;
}

void srv_ring_fini(srv_ring *r)
{
    if (!r)
        return;
    free(r->cells);
    r->cells = NULL;
    r->mask = 0;
}

size_t srv_ring_count(srv_ring *r)
{
    size_t h = atomic_load_explicit(&r->head, memory_order_acquire);
    size_t t = atomic_load_explicit(&r->tail, memory_order_acquire);
    return t - h;
}

size_t srv_ring_capacity(const srv_ring *r) { return r->cells ? r->mask + 1 : 0; }

size_t srv_pow2_ceil(size_t n)
{
    size_t p = 1;
    while (p < n) {
        if (p > SIZE_MAX / 2)
            return 0;
        p <<= 1;
    }
    return p;
}

void *srv_aligned_calloc(size_t align, size_t size)
{
    size_t n = (size + align - 1) / align * align;
    void *p = aligned_alloc(align, n ? n : align);
    if (p)
        memset(p, 0, n ? n : align);
    return p;
}
