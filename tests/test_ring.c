/* test_ring.c - the SPSC ring: single-thread semantics (empty, full,
 * wraparound, drop counting) and a two-thread stress checking that every
 * item arrives once, in order. Also run under ThreadSanitizer (make tsan). */
#include <setjmp.h>
#include <stdarg.h>
#include <stddef.h>
#include <stdint.h>
#include <cmocka.h>

#include <stdlib.h>

#include <uv.h>

#include "server/config.h"
#include "server/ring.h"

#define ITEM(i) ((void *)(uintptr_t)(i))

static void test_ring_init_rejects_capacities_that_are_not_powers_of_two(void **state)
{
    srv_ring r;
    size_t bad[] = {0, 1, 3, 6, 100, SRV_RING_MAX * 2};
    for (size_t i = 0; i < sizeof bad / sizeof bad[0]; i++) {
        assert_int_equal(srv_ring_init(&r, bad[i]), SRV_EINVAL);
        srv_ring_fini(&r);
    }
    assert_int_equal(srv_ring_init(&r, 2), 0);
    assert_int_equal(srv_ring_capacity(&r), 2);
    srv_ring_fini(&r);
    srv_ring_fini(NULL);
}

static void test_ring_empty_pop_fails_and_full_push_drops_and_counts(void **state)
{
    srv_ring r;
    assert_int_equal(srv_ring_init(&r, 4), 0);
    void *it = ITEM(99);
    assert_true(srv_ring_empty(&r));
    assert_false(srv_ring_pop(&r, &it));
    assert_ptr_equal(it, ITEM(99));
    for (uintptr_t i = 1; i <= 4; i++)
        assert_true(srv_ring_push(&r, ITEM(i)));
    assert_int_equal(srv_ring_count(&r), 4);
    assert_false(srv_ring_push(&r, ITEM(5)));
    assert_false(srv_ring_push(&r, ITEM(6)));
    assert_int_equal(r.dropped, 2);
    for (uintptr_t i = 1; i <= 4; i++) {
        assert_true(srv_ring_pop(&r, &it));
        assert_ptr_equal(it, ITEM(i));
    }
    assert_false(srv_ring_pop(&r, &it));
    assert_true(srv_ring_empty(&r));
    assert_int_equal(r.dropped, 2);
    srv_ring_fini(&r);
}

static void test_ring_wraps_around_many_times_in_order(void **state)
{
    srv_ring r;
    assert_int_equal(srv_ring_init(&r, 8), 0);
    uintptr_t next_in = 1, next_out = 1;
    for (int round = 0; round < 1000; round++) {
        int n = 1 + round % 4; /* at most 4 queued before, so never full */
        for (int k = 0; k < n; k++)
            assert_true(srv_ring_push(&r, ITEM(next_in++)));
        int m = 1 + (round * 7) % n;
        for (int k = 0; k < m; k++) {
            void *it;
            assert_true(srv_ring_pop(&r, &it));
            assert_ptr_equal(it, ITEM(next_out++));
        }
        while (srv_ring_count(&r) > 4) {
            void *it;
            assert_true(srv_ring_pop(&r, &it));
            assert_ptr_equal(it, ITEM(next_out++));
        }
    }
    assert_int_equal(srv_ring_count(&r), next_in - next_out);
    assert_int_equal(r.dropped, 0);
    srv_ring_fini(&r);
}

static void test_ring_indices_wrap_past_size_max(void **state)
{
    srv_ring r;
    assert_int_equal(srv_ring_init(&r, 4), 0);
    /* Start both sides just below the wrap of size_t. */
    atomic_store(&r.head, SIZE_MAX - 2);
    atomic_store(&r.tail, SIZE_MAX - 2);
    r.head_cache = r.tail_cache = SIZE_MAX - 2;
    for (uintptr_t i = 1; i <= 4; i++)
        assert_true(srv_ring_push(&r, ITEM(i)));
    assert_false(srv_ring_push(&r, ITEM(5)));
    assert_int_equal(srv_ring_count(&r), 4);
    for (uintptr_t i = 1; i <= 4; i++) {
        void *it;
        assert_true(srv_ring_pop(&r, &it));
        assert_ptr_equal(it, ITEM(i));
    }
    assert_true(srv_ring_empty(&r));
    srv_ring_fini(&r);
}

#define STRESS_ITEMS 3000000u

typedef struct stress {
    srv_ring ring;
    uint64_t pushed;  /* producer: items accepted */
    uint64_t refused; /* producer: pushes refused (full) */
} stress;

static void producer(void *arg)
{
    stress *s = arg;
    /* Every value is offered until accepted, so the consumer must see
     * 1..STRESS_ITEMS exactly; the refusals exercise the full path. */
    for (uintptr_t i = 1; i <= STRESS_ITEMS; i++) {
        while (!srv_ring_push(&s->ring, ITEM(i)))
            s->refused++;
        s->pushed++;
    }
}

static void test_ring_two_threads_deliver_millions_once_in_order(void **state)
{
    stress *s = srv_aligned_calloc(SRV_CACHE_LINE, sizeof *s);
    assert_non_null(s);
    assert_int_equal(srv_ring_init(&s->ring, 64), 0);
    uv_thread_t t;
    assert_int_equal(uv_thread_create(&t, producer, s), 0);
    uintptr_t expect = 1;
    uint64_t bad = 0;
    while (expect <= STRESS_ITEMS) {
        void *it;
        if (srv_ring_pop(&s->ring, &it)) {
            if ((uintptr_t)it != expect)
                bad++;
            expect++;
        }
    }
    assert_int_equal(uv_thread_join(&t), 0);
    void *it;
    assert_false(srv_ring_pop(&s->ring, &it));
    assert_int_equal(bad, 0);
    assert_int_equal(s->pushed, STRESS_ITEMS);
    assert_int_equal(s->ring.dropped, s->refused);
    srv_ring_fini(&s->ring);
    free(s);
}

static void test_pow2_ceil(void **state)
{
    assert_int_equal(srv_pow2_ceil(1), 1);
    assert_int_equal(srv_pow2_ceil(2), 2);
    assert_int_equal(srv_pow2_ceil(3), 4);
    assert_int_equal(srv_pow2_ceil(1000), 1024);
    assert_int_equal(srv_pow2_ceil(SIZE_MAX), 0);
}

int main(void)
{
    const struct CMUnitTest tests[] = {
        cmocka_unit_test(test_ring_init_rejects_capacities_that_are_not_powers_of_two),
        cmocka_unit_test(test_ring_empty_pop_fails_and_full_push_drops_and_counts),
        cmocka_unit_test(test_ring_wraps_around_many_times_in_order),
        cmocka_unit_test(test_ring_indices_wrap_past_size_max),
        cmocka_unit_test(test_ring_two_threads_deliver_millions_once_in_order),
        cmocka_unit_test(test_pow2_ceil),
    };
    return cmocka_run_group_tests_name("ring", tests, NULL, NULL);
}
