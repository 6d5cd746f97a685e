/* Building a plan (gather_gemm.c's format: a kernel map's pairs grouped by tile of
 * MTLFW_PLAN_TILE rows, then by offset, rows ascending) on several threads, shared by every
 * builder: mtlfw_plan_build (from a table), the submanifold map (while its neighbours are found)
 * and the strided bitmap map (while its outputs are ranked), and, for the plans filled by
 * scatter (mtlfw_plan_from_transposed, the strided map's forward plan), the cross-thread order
 * check and cursors.
 *
 * plan_acc_t: each thread takes whole tiles of rows; per tile, each offset's pairs go to a
 * buffer, copied out at the tile's end to the thread's share of rows[] / idx[], which starts at
 * its first row * K (the most pairs the rows before could have); plan_acc_finish moves each
 * share down to its place after the prefix sum over offs. The result does not depend on the
 * thread count. */
#ifndef MTLFW_PLAN_ACC_H
#define MTLFW_PLAN_ACC_H
#include "mtlfw_native.h"
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct plan_acc {
    int64_t *offs; uint8_t *rows; int32_t *idx; int64_t at;
    uint8_t *tr; int32_t *ti; int64_t *tc;
    int64_t first_row;  /* the thread's range starts at a tile's first row */
} plan_acc_t;

/* offs: tiles * K + 1 entries, rows and idx: (rows of the map) * K slots; j0: the thread's first row */
static inline int plan_acc_init(plan_acc_t *A, int64_t K, int64_t *offs, uint8_t *rows, int32_t *idx, int64_t j0) {
    A->offs = offs; A->rows = rows; A->idx = idx; A->at = j0 * K; A->first_row = j0;
    /* each on cache lines of its own: the threads write their cursors at every entry, and two
     * threads' buffers sharing a line cost more than the rest of the map */
    const int64_t Kb = K > 0 ? K : 1;
    const size_t line = 64, nc = ((size_t)Kb * sizeof(int64_t) + line - 1) / line * line;
    A->tr = (uint8_t *)aligned_alloc(line, ((size_t)(Kb * MTLFW_PLAN_TILE) + line - 1) / line * line);
    A->ti = (int32_t *)aligned_alloc(line, (size_t)(Kb * MTLFW_PLAN_TILE) * sizeof(int32_t));
    A->tc = (int64_t *)aligned_alloc(line, nc);
    if (!A->tr || !A->ti || !A->tc) return -1;
    memset(A->tc, 0, nc);
    return 0;
}
static inline void plan_acc_free(plan_acc_t *A) { free(A->tr); free(A->ti); free(A->tc); }

/* the end of a tile: its groups out to the thread's share */
static inline void plan_acc_flush(plan_acc_t *A, int64_t tile, int64_t K) {
    int64_t *o = A->offs + 1 + tile * K;
    for (int64_t k = 0; k < K; ++k) {
        memcpy(A->rows + A->at, A->tr + k * MTLFW_PLAN_TILE, (size_t)A->tc[k]);
        memcpy(A->idx + A->at, A->ti + k * MTLFW_PLAN_TILE, (size_t)A->tc[k] * sizeof(int32_t));
        A->at += A->tc[k];
        o[k] = A->tc[k];
        A->tc[k] = 0;
    }
}

/* one valid pair (row j of the tile, offset k, input v); a row has one pair per offset at most */
static inline void plan_acc_push(plan_acc_t *A, int64_t j, int64_t k, int64_t v) {
    const int64_t c = A->tc[k]++;
    A->tr[k * MTLFW_PLAN_TILE + c] = (uint8_t)(j % MTLFW_PLAN_TILE);
    A->ti[k * MTLFW_PLAN_TILE + c] = (int32_t)v;
}

/* row j of a table (K entries, >= none: none), every entry written and the cursor advanced on
 * valid ones (an unpredictable branch per entry cost more than the writes); last: j is the
 * last row of the thread's range */
static inline void plan_acc_row(plan_acc_t *A, int64_t j, const int64_t *t, int64_t K, int64_t none, int last) {
    const uint8_t ri = (uint8_t)(j % MTLFW_PLAN_TILE);
    /* local restrict pointers: a uint8_t store may alias anything, so through A every entry
     * reloaded A's fields */
    uint8_t *restrict tr = A->tr;
    int32_t *restrict ti = A->ti;
    int64_t *restrict tc = A->tc;
    for (int64_t k = 0; k < K; ++k) {
        const int64_t c = tc[k], v = t[k];
        tr[k * MTLFW_PLAN_TILE + c] = ri;
        ti[k * MTLFW_PLAN_TILE + c] = (int32_t)v;
        tc[k] = c + (v < none);
    }
    if (j % MTLFW_PLAN_TILE == MTLFW_PLAN_TILE - 1 || last) plan_acc_flush(A, j / MTLFW_PLAN_TILE, K);
}

/* after every thread's rows: the prefix sums over offs and each share moved down; returns the pairs */
static inline int64_t plan_acc_finish(plan_acc_t *acc, int nthreads, int64_t ntiles, int64_t K) {
    int64_t *offs = acc[0].offs;
    offs[0] = 0;
    for (int64_t q = 0; q < ntiles * K; ++q) offs[q + 1] += offs[q];
    for (int t = 1; t < nthreads; ++t) {  /* destinations never pass their sources */
        const int64_t from = acc[t].first_row * K, to = offs[acc[t].first_row / MTLFW_PLAN_TILE * K];
        const int64_t len = acc[t].at - from;
        if (from != to && len > 0) {
            memmove(acc[0].rows + to, acc[0].rows + from, (size_t)len);
            memmove(acc[0].idx + to, acc[0].idx + from, (size_t)len * sizeof(int32_t));
        }
    }
    return offs[ntiles * K];
}

/* A plan filled by scatter, each thread a range of the inputs in order: 1 when at every offset
 * each thread's outputs (first[t][k] .. last[t][k], -1: none) come after those of the threads
 * before it, so that the scattered groups list their rows ascending */
static inline int plan_threads_in_order(int nthreads, int64_t *const *first, int64_t *const *last, int64_t K) {
    for (int64_t k = 0; k < K; ++k) {
        int64_t prev = -1;
        for (int t = 0; t < nthreads; ++t) {
            if (first[t][k] < 0) continue;
            if (first[t][k] <= prev) return 0;
            prev = last[t][k];
        }
    }
    return 1;
}

/* each thread's pair count per group (cnt[t][g]) turned into its cursor there, the threads'
 * pairs of a group one after another; offs (groups + 1) the groups' starts; returns the pairs */
static inline int64_t plan_counts_to_cursors(int nthreads, int64_t *const *cnt, int64_t groups, int64_t *offs) {
    int64_t at = 0;
    for (int64_t g = 0; g < groups; ++g) {
        offs[g] = at;
        for (int t = 0; t < nthreads; ++t) {
            const int64_t c = cnt[t][g];
            cnt[t][g] = at;
            at += c;
        }
    }
    offs[groups] = at;
    return at;
}

#endif
