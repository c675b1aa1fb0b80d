/* ring.h - bounded lock-free single-producer/single-consumer ring of
 * pointers.
 *
 * DESIGN. Capacity is a power of two, so an index maps to a cell with a
 * mask (as nng's lmq does). head and tail count items ever popped and
 * pushed (size_t, wrapping); count = tail - head. tail is written only by
 * the producer (release), head only by the consumer (release); each side
 * loads the other's index with acquire, so the item stored in a cell
 * happens-before the consumer reads it and the consumer's read
 * happens-before the producer reuses the cell. Each side also keeps a
 * private copy of the other side's index and reloads it only when the ring
 * looks full (producer) or empty (consumer), so a push or pop in steady
 * state touches one shared cache line. head, tail and the two private
 * copies sit on separate cache lines so the two threads never falsely share.
 *
 * Threads: exactly one producer thread calls srv_ring_push, exactly one
 * consumer thread calls srv_ring_pop/peek; the roles may move between
 * threads only with a happens-before edge (thread start/join). _init and
 * _fini run with neither side active.
 */
#ifndef BONECAP_SERVER_RING_H
#define BONECAP_SERVER_RING_H

#include <stdalign.h>
#include <stdatomic.h>
#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#define SRV_CACHE_LINE 64
#define SRV_RING_MAX ((size_t)1 << 24)

typedef struct srv_ring {
    /* consumer's line */
    alignas(SRV_CACHE_LINE) _Atomic size_t head;
    size_t tail_cache; /* consumer's last view of tail */
    /* producer's line */
    alignas(SRV_CACHE_LINE) _Atomic size_t tail;
    size_t head_cache; /* producer's last view of head */
    uint64_t dropped;  /* pushes refused because full; producer only */
    /* read-only after init */
    alignas(SRV_CACHE_LINE) size_t mask;
    void **cells; /* [mask + 1], owned */
} srv_ring;

/* Caller storage (alignment: prefer srv_aligned_alloc for heap objects that
 * embed a ring). capacity is a power of two in [2, SRV_RING_MAX]. Allocates
 * the cells. Returns 0, SRV_EINVAL or SRV_ENOMEM; on failure r is safe to
 * _fini. */
int srv_ring_init(srv_ring *r, size_t capacity);
/* Frees the cells; items still inside are not the ring's. Accepts a zeroed
 * or failed ring. */
void srv_ring_fini(srv_ring *r);

/* Producer only. Returns true when item was queued; false when the ring is
 * full (the item is not taken, and r->dropped is incremented). Never
 * blocks. */
static inline bool srv_ring_push(srv_ring *r, void *item)
{
    size_t t = atomic_load_explicit(&r->tail, memory_order_relaxed);
    if (t - r->head_cache > r->mask) {
        r->head_cache = atomic_load_explicit(&r->head, memory_order_acquire);
        if (t - r->head_cache > r->mask) {
            r->dropped++;
            return false;
        }
    }
    r->cells[t & r->mask] = item;
    atomic_store_explicit(&r->tail, t + 1, memory_order_release);
    return true;
}

/* Consumer only. Returns true and sets *item to the oldest item; false when
 * the ring is empty. Never blocks. */
static inline bool srv_ring_pop(srv_ring *r, void **item)
{
    size_t h = atomic_load_explicit(&r->head, memory_order_relaxed);
    if (h == r->tail_cache) {
        r->tail_cache = atomic_load_explicit(&r->tail, memory_order_acquire);
        if (h == r->tail_cache)
            return false;
    }
    *item = r->cells[h & r->mask];
    atomic_store_explicit(&r->head, h + 1, memory_order_release);
    return true;
}

/* Either side: true when the ring held no item at the moment of the load
 * (acquire). The consumer uses it before sleeping. */
static inline bool srv_ring_empty(srv_ring *r)
{
    return atomic_load_explicit(&r->head, memory_order_acquire) ==
           atomic_load_explicit(&r->tail, memory_order_acquire);
}

/* Items queued, as seen from either side (approximate while both run). */
size_t srv_ring_count(srv_ring *r);
size_t srv_ring_capacity(const srv_ring *r);

/* Smallest power of two >= n (n >= 1), or 0 on overflow. */
size_t srv_pow2_ceil(size_t n);

/* aligned_alloc(align, size rounded up to a multiple of align), zeroed; NULL
 * on failure. Free with free(). */
void *srv_aligned_calloc(size_t align, size_t size);

#endif
