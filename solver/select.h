/* select.h - the k-th smallest of an array (quickselect, Hoare partition),
 * in place and without allocation: medians and percentiles for the solver
 * (robust scales) and the clients (intensity percentiles). Header-only. */
#ifndef BONECAP_SOLVER_SELECT_H
#define BONECAP_SOLVER_SELECT_H

#include <stddef.h>

/* Defines `static inline T NAME(T *a, size_t n, size_t k)`: the k-th
 * smallest (0-based, k < n, n >= 1) of a[0..n); a is reordered. */
#define SOLVER_SELECT_KTH(NAME, T)                                                                 \
    static inline T NAME(T *a, size_t n, size_t k)                                                 \
    {                                                                                              \
        size_t lo = 0, hi = n - 1;                                                                 \
        while (lo < hi) {                                                                          \
            T p = a[lo + (hi - lo) / 2];                                                           \
            size_t i = lo, j = hi;                                                                 \
            while (i <= j) {                                                                       \
                while (a[i] < p)                                                                   \
                    i++;                                                                           \
                while (a[j] > p)                                                                   \
                    j--;                                                                           \
                if (i <= j) {                                                                      \
                    T t = a[i];                                                                    \
                    a[i] = a[j];                                                                   \
                    a[j] = t;                                                                      \
                    i++;                                                                           \
                    if (j == 0)                                                                    \
                        break;                                                                     \
                    j--;                                                                           \
                }                                                                                  \
            }                                                                                      \
            if (k <= j)                                                                            \
                hi = j;                                                                            \
            else if (k >= i)                                                                       \
                lo = i;                                                                            \
            else                                                                                   \
                break;                                                                             \
        }                                                                                          \
        return a[k];                                                                               \
    }

SOLVER_SELECT_KTH(solver_select_kth, double)
SOLVER_SELECT_KTH(solver_select_kthf, float)

#endif
