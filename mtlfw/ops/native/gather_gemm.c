/* Fused gather-GEMM kernels for sparse convolution on the CPU (float32).
 *
 * out[j, :] = sum_k sum_c X[table[j, k], c] * W[k, c, :]     (table entries >= n_in: none)
 *
 * No im2col block is materialised and only the valid (j, k) pairs cost FLOPs. The kernels
 * read the table as a plan (mtlfw_plan_build, below): its valid pairs
 * grouped by tile of output rows and offset, built once per kernel map and direction. Output
 * channels are processed in register blocks of 16/32/64 so the accumulators stay in
 * vector registers; rows are split over threads. Results equal the pure-PyTorch path
 * up to float summation order.
 */
#include "mtlfw_native.h"
#include "parallel.h"
#include "plan_acc.h"
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* 16 floats (one AVX-512 register; two AVX or four NEON registers elsewhere). Written out for
 * the 16-channel blocks, which GCC otherwise vectorises across the wrong loop (shuffles
 * and 128-bit FMAs: 5 GFLOP/s where the 32-channel blocks reach 30-80). */
typedef float vf16 __attribute__((vector_size(64)));
static inline vf16 ld16(const float *p) { vf16 v; memcpy(&v, p, sizeof v); return v; }
static inline void st16(float *p, vf16 v) { memcpy(p, &v, sizeof v); }

#define R64 4
/* input channels staged at a time in the 64-channel forward block (see DEFINE_BLOCK) */
#define CSTAGE 128
#define R32 4
#define R16 8

typedef struct {
    const float *x; int64_t cin;
    /* the map as a plan (see mtlfw_plan_build): pairs grouped by (tile, offset), only valid ones */
    const int64_t *poffs; const uint8_t *prows; const int32_t *pidx; int64_t k;
    const float *w; int64_t cout;
    float *out; int64_t row0, row1;
    /* weight-gradient mode */
    const float *g; float *gw;
    /* tiles of TILE rows are handed out dynamically: rows differ in neighbour count */
    int64_t *next_tile;
    /* forward epilogue: out = relu?(acc + bias) (bias may be NULL) */
    const float *bias; int relu;
} job_t;

static inline void epilogue(const job_t *J, float *dst, const float *src, int64_t ob, int64_t n) {
    if (!J->bias && !J->relu) { memcpy(dst, src, sizeof(float) * n); return; }
    for (int64_t o = 0; o < n; ++o) {
        float v = src[o] + (J->bias ? J->bias[ob + o] : 0.f);
        dst[o] = J->relu && v < 0.f ? 0.f : v;
    }
}

#define TILE MTLFW_PLAN_TILE
static inline int64_t take_tile(const job_t *J) {
    return __atomic_fetch_add(J->next_tile, TILE, __ATOMIC_RELAXED);
}

/* The pairs of tile t0 / TILE at offset k, from the plan: cnt of them, their rows in the tile
 * (ascending) and their input rows. Reading them is a contiguous copy; compacting the table's
 * column k in place (a strided read and a branch per entry) cost half the time of a 16-channel
 * convolution. */
static inline int tile_pairs(const job_t *J, int64_t t0, int64_t k, int *rows, const float **xs) {
    const int64_t s = J->poffs[(t0 / TILE) * J->k + k];
    const int cnt = (int)(J->poffs[(t0 / TILE) * J->k + k + 1] - s);
    const uint8_t *pr = J->prows + s;
    const int32_t *pi = J->pidx + s;
    for (int q = 0; q < cnt; ++q) { rows[q] = pr[q]; xs[q] = J->x + pi[q] * J->cin; }
    return cnt;
}

/* Rows are processed in tiles of TILE. Within a tile the loop runs over kernel offsets
 * outermost, so the (C_in x OB) weight slice of one offset stays in L1 while every row of
 * the tile that has a neighbour at that offset is accumulated: the plan lists those rows,
 * handled R at a time (R accumulator rows of OB channels in vector registers, one weight
 * load serving R rows). Only valid pairs cost FLOPs. STAGE: the R rows' inputs are first
 * copied side by side (CSTAGE channels at a time), so the broadcasts read one base pointer
 * instead of R: the 64-channel loop otherwise runs out of general registers (row pointers
 * spilled to mask registers and the stack, 5-7 % slower); the 32-channel one is faster
 * without (its copy costs more than it saves). */
#define DEFINE_BLOCK(R, OB, STAGE)                                                     \
static void fwd_tile_##R##_##OB(const job_t *J, int64_t ob, int64_t t0, int64_t t1,   \
                                 float *buf) {                                         \
    const int64_t cin = J->cin, cout = J->cout, K = J->k;                              \
    const int64_t nt = t1 - t0;                                                        \
    int rows[TILE];                                                                    \
    const float *xs[TILE];                                                             \
    for (int64_t q = 0; q < nt * OB; ++q) buf[q] = 0.f;                                \
    for (int64_t k = 0; k < K; ++k) {                                                  \
        const int cnt = tile_pairs(J, t0, k, rows, xs);                                \
        if (!cnt) continue;                                                            \
        const float *wk = J->w + k * cin * cout + ob;                                  \
        int p = 0;                                                                     \
        for (; p + R <= cnt; p += R) {                                                 \
            if (p + 2 * R <= cnt)                                                      \
                for (int r = 0; r < R; ++r)                                            \
                    for (int64_t c = 0; c < cin; c += 16)                              \
                        __builtin_prefetch(xs[p + R + r] + c);                         \
            float acc[R][OB];                                                          \
            for (int r = 0; r < R; ++r)                                                \
                for (int o = 0; o < OB; ++o) acc[r][o] = buf[rows[p + r] * OB + o];    \
            if (STAGE) {                                                               \
                for (int64_t c0 = 0; c0 < cin; c0 += CSTAGE) {                         \
                    const int64_t cc = cin - c0 < CSTAGE ? cin - c0 : CSTAGE;          \
                    float xst[R][CSTAGE];                                              \
                    for (int r = 0; r < R; ++r)                                        \
                        memcpy(xst[r], xs[p + r] + c0, sizeof(float) * cc);            \
                    for (int64_t c = 0; c < cc; ++c) {                                 \
                        const float *wr = wk + (c0 + c) * cout;                        \
                        for (int r = 0; r < R; ++r) {                                  \
                            const float xv = xst[r][c];                                \
                            for (int o = 0; o < OB; ++o) acc[r][o] += xv * wr[o];      \
                        }                                                              \
                    }                                                                  \
                }                                                                      \
            } else {                                                                   \
                for (int64_t c = 0; c < cin; ++c) {                                    \
                    const float *wr = wk + c * cout;                                   \
                    for (int r = 0; r < R; ++r) {                                      \
                        const float xv = xs[p + r][c];                                 \
                        for (int o = 0; o < OB; ++o) acc[r][o] += xv * wr[o];          \
                    }                                                                  \
                }                                                                      \
            }                                                                          \
            for (int r = 0; r < R; ++r)                                                \
                for (int o = 0; o < OB; ++o) buf[rows[p + r] * OB + o] = acc[r][o];    \
        }                                                                              \
        for (; p < cnt; ++p) {                                                         \
            float acc[OB];                                                             \
            for (int o = 0; o < OB; ++o) acc[o] = buf[rows[p] * OB + o];               \
            for (int64_t c = 0; c < cin; ++c) {                                        \
                const float *wr = wk + c * cout;                                       \
                const float xv = xs[p][c];                                             \
                for (int o = 0; o < OB; ++o) acc[o] += xv * wr[o];                     \
            }                                                                          \
            for (int o = 0; o < OB; ++o) buf[rows[p] * OB + o] = acc[o];               \
        }                                                                              \
    }                                                                                  \
    for (int64_t j = 0; j < nt; ++j)                                                   \
        epilogue(J, J->out + (t0 + j) * cout + ob, buf + j * OB, ob, OB);              \
}
DEFINE_BLOCK(R64, 64, 1)
DEFINE_BLOCK(R32, 32, 0)
DEFINE_BLOCK(1, 8, 0)
DEFINE_BLOCK(1, 1, 0)

/* 16 output channels: R16 rows at once in vector registers, one weight load serving R16
 * rows, R16 independent FMA chains. */
static void fwd_tile_16(const job_t *J, int64_t ob, int64_t t0, int64_t t1, float *buf) {
    const int64_t cin = J->cin, cout = J->cout, K = J->k;
    const int64_t nt = t1 - t0;
    int rows[TILE];
    const float *xs[TILE];
    for (int64_t q = 0; q < nt * 16; ++q) buf[q] = 0.f;
    for (int64_t k = 0; k < K; ++k) {
        const int cnt = tile_pairs(J, t0, k, rows, xs);
        if (!cnt) continue;
        const float *wk = J->w + k * cin * cout + ob;
        int p = 0;
        for (; p + R16 <= cnt; p += R16) {
            if (p + 2 * R16 <= cnt)
                for (int r = 0; r < R16; ++r)
                    for (int64_t c = 0; c < cin; c += 16) __builtin_prefetch(xs[p + R16 + r] + c);
            vf16 acc[R16];
            for (int r = 0; r < R16; ++r) acc[r] = ld16(buf + rows[p + r] * 16);
            for (int64_t c = 0; c < cin; ++c) {
                const vf16 wv = ld16(wk + c * cout);
                for (int r = 0; r < R16; ++r) acc[r] += xs[p + r][c] * wv;
            }
            for (int r = 0; r < R16; ++r) st16(buf + rows[p + r] * 16, acc[r]);
        }
        for (; p < cnt; ++p) {
            vf16 acc = ld16(buf + rows[p] * 16);
            for (int64_t c = 0; c < cin; ++c) acc += xs[p][c] * ld16(wk + c * cout);
            st16(buf + rows[p] * 16, acc);
        }
    }
    for (int64_t j = 0; j < nt; ++j)
        epilogue(J, J->out + (t0 + j) * cout + ob, buf + j * 16, ob, 16);
}

static void fwd_rows(const job_t *J) {
    const int64_t cout = J->cout;
    float buf[TILE * 64];
    for (int64_t t0 = take_tile(J); t0 < J->row1; t0 = take_tile(J)) {
        const int64_t t1 = t0 + TILE < J->row1 ? t0 + TILE : J->row1;
        int64_t ob = 0;
        for (; ob + 64 <= cout; ob += 64) fwd_tile_R64_64(J, ob, t0, t1, buf);
        for (; ob + 32 <= cout; ob += 32) fwd_tile_R32_32(J, ob, t0, t1, buf);
        for (; ob + 16 <= cout; ob += 16) fwd_tile_16(J, ob, t0, t1, buf);
        for (; ob + 8 <= cout; ob += 8) fwd_tile_1_8(J, ob, t0, t1, buf);
        for (; ob < cout; ob += 1) fwd_tile_1_1(J, ob, t0, t1, buf);
    }
}

/* gw[k, c, o] += X[table[j,k], c] * g[j, o]; each thread owns its own gw buffer. Same
 * tiling as the forward: per offset, the plan's rows of a tile; a (CB x OB) block of gw_k
 * stays in registers while all of them are accumulated. */
#define DEFINE_WBLOCK(CB, OB)                                                          \
static void wgrad_block_##CB##_##OB(const float **xs, const float **gs, int cnt,       \
                                     float *gwk, int64_t cout, int64_t c0, int64_t ob) {\
    float acc[CB][OB];                                                                 \
    for (int a = 0; a < CB; ++a)                                                       \
        for (int o = 0; o < OB; ++o) acc[a][o] = gwk[(c0 + a) * cout + ob + o];        \
    for (int p = 0; p < cnt; ++p) {                                                    \
        const float *gr = gs[p] + ob;                                                  \
        const float *xr = xs[p] + c0;                                                  \
        for (int a = 0; a < CB; ++a) {                                                 \
            const float xv = xr[a];                                                    \
            for (int o = 0; o < OB; ++o) acc[a][o] += xv * gr[o];                      \
        }                                                                              \
    }                                                                                  \
    for (int a = 0; a < CB; ++a)                                                       \
        for (int o = 0; o < OB; ++o) gwk[(c0 + a) * cout + ob + o] = acc[a][o];        \
}
DEFINE_WBLOCK(4, 64)
DEFINE_WBLOCK(4, 32)
DEFINE_WBLOCK(1, 1)

/* 16 output channels: CB input channels' gw rows in vector registers */
#define DEFINE_WBLOCK16(CB)                                                            \
static void wgrad_block16_##CB(const float **xs, const float **gs, int cnt,            \
                               float *gwk, int64_t cout, int64_t c0, int64_t ob) {     \
    vf16 acc[CB];                                                                      \
    for (int a = 0; a < CB; ++a) acc[a] = ld16(gwk + (c0 + a) * cout + ob);            \
    for (int p = 0; p < cnt; ++p) {                                                    \
        const vf16 gv = ld16(gs[p] + ob);                                              \
        const float *xr = xs[p] + c0;                                                  \
        for (int a = 0; a < CB; ++a) acc[a] += xr[a] * gv;                             \
    }                                                                                  \
    for (int a = 0; a < CB; ++a) st16(gwk + (c0 + a) * cout + ob, acc[a]);             \
}
DEFINE_WBLOCK16(8)
DEFINE_WBLOCK16(4)
DEFINE_WBLOCK16(1)

static void wgrad_rows(const job_t *J) {
    const int64_t cin = J->cin, cout = J->cout, K = J->k;
    const float *xs[TILE], *gs[TILE];
    int rows[TILE];
    /* a static row range per thread (whole tiles): each thread's partial sum always covers the
     * same rows, so the weight gradient is bitwise reproducible whatever the thread timing */
    for (int64_t t0 = J->row0; t0 < J->row1; t0 += TILE) {
        for (int64_t k = 0; k < K; ++k) {
            const int cnt = tile_pairs(J, t0, k, rows, xs);
            if (!cnt) continue;
            for (int q = 0; q < cnt; ++q) gs[q] = J->g + (t0 + rows[q]) * cout;
            float *gwk = J->gw + k * cin * cout;
            int64_t ob = 0;
            for (; ob + 16 <= cout; ob += 16) {
                const int64_t w = cout - ob >= 64 ? 64 : cout - ob >= 32 ? 32 : 16;
                int64_t c0 = 0;
                if (w == 16)
                    for (; c0 + 8 <= cin; c0 += 8) wgrad_block16_8(xs, gs, cnt, gwk, cout, c0, ob);
                for (; c0 + 4 <= cin; c0 += 4) {
                    if (w == 64) wgrad_block_4_64(xs, gs, cnt, gwk, cout, c0, ob);
                    else if (w == 32) wgrad_block_4_32(xs, gs, cnt, gwk, cout, c0, ob);
                    else wgrad_block16_4(xs, gs, cnt, gwk, cout, c0, ob);
                }
                for (; c0 < cin; ++c0)
                    for (int64_t o = ob; o < ob + w; o += 16) wgrad_block16_1(xs, gs, cnt, gwk, cout, c0, o);
                ob += w - 16;
            }
            for (; ob < cout; ++ob)
                for (int64_t c0 = 0; c0 < cin; ++c0) wgrad_block_1_1(xs, gs, cnt, gwk, cout, c0, ob);
        }
    }
}

static void *fwd_thread(void *p) { fwd_rows((const job_t *)p); return NULL; }
static void *wgrad_thread(void *p) { wgrad_rows((const job_t *)p); return NULL; }

#define MAX_THREADS 256

static void run(job_t *base, int nthreads, int64_t n_rows, void *(*fn)(void *), float *gw_bufs) {
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (n_rows < 256 * nthreads) nthreads = 1;
    job_t jobs[MAX_THREADS];
    int64_t next_tile = 0;
    const int64_t per = ((n_rows + nthreads - 1) / nthreads + TILE - 1) / TILE * TILE;
    for (int t = 0; t < nthreads; ++t) {
        jobs[t] = *base;
        if (gw_bufs) {  /* weight gradient: static ranges (reproducible sums) */
            jobs[t].row0 = t * per < n_rows ? t * per : n_rows;
            jobs[t].row1 = (t + 1) * per < n_rows ? (t + 1) * per : n_rows;
        } else {  /* forward: dynamic tiles; every output row is computed whole by one thread */
            jobs[t].row0 = 0;
            jobs[t].row1 = n_rows;
        }
        jobs[t].next_tile = &next_tile;
        if (gw_bufs) jobs[t].gw = gw_bufs + (int64_t)t * base->k * base->cin * base->cout;
    }
    par_run(nthreads, fn, jobs, sizeof(job_t));
}

int mtlfw_threads_used(int nthreads, int64_t n_rows) {
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    return n_rows < 256 * nthreads ? 1 : nthreads;
}

/* A kernel map's table (n_out, K; entries >= n_in: none) as the kernels read it, a "plan": its
 * (output row, offset, input row) pairs grouped by tile of TILE output rows, then by offset,
 * each group in ascending row order (the order the per-offset scan of the table gave, so every
 * result is bit for bit the same). offs[(t * K + k)] .. offs[t * K + k + 1] is group (t, k);
 * rows[] holds the row within the tile, idx[] the input row (int32: the caller checks that
 * n_in < 2^31). Built once per map and direction and used by every convolution through it
 * (forward, weight gradient), in one pass over the table split over threads by tile
 * (plan_acc.h: each tile's groups collected row by row, then copied to the thread's share of
 * rows[] / idx[], the shares moved down to their places after the prefix sum over offs). */
typedef struct { const int64_t *table; int64_t n_out, K, n_in, j0, j1; plan_acc_t *acc; } plan_job_t;

static void *plan_build_thread(void *p) {
    const plan_job_t *P = (const plan_job_t *)p;
    plan_acc_t A = *P->acc;  /* a copy on this thread's stack: the threads' accumulators share lines */
    const int64_t *table = P->table, K = P->K, n_in = P->n_in, j1 = P->j1;
    for (int64_t j = P->j0; j < j1; ++j) plan_acc_row(&A, j, table + j * K, K, n_in, j + 1 == j1);
    *P->acc = A;
    return NULL;
}

int mtlfw_tile_rows(void) { return TILE; }

/* offs: ntiles * K + 1 entries; rows, idx: n_out * K each. Returns the number of pairs (the
 * first offs[end] entries of rows and idx), or -1 when a thread's tile buffers could not be
 * allocated. */
int64_t mtlfw_plan_build(const int64_t *table, int64_t n_out, int64_t K, int64_t n_in, int64_t *offs, uint8_t *rows,
                         int32_t *idx, int nthreads) {
    const int64_t ntiles = (n_out + TILE - 1) / TILE;
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (ntiles < 8 * nthreads) nthreads = 1;
    plan_job_t jobs[MAX_THREADS];
    plan_acc_t acc[MAX_THREADS];
    int fail = 0;
    for (int t = 0; t < nthreads; ++t) {
        const int64_t j0 = ntiles * t / nthreads * TILE, j1 = ntiles * (t + 1) / nthreads * TILE;
        plan_job_t P = {table, n_out, K, n_in, j0 < n_out ? j0 : n_out, j1 < n_out ? j1 : n_out, &acc[t]};
        if (plan_acc_init(&acc[t], K, offs, rows, idx, P.j0)) fail = 1;
        jobs[t] = P;
    }
    int64_t pairs = -1;
    if (!fail) {
        par_run(nthreads, plan_build_thread, jobs, sizeof(plan_job_t));
        pairs = plan_acc_finish(acc, nthreads, ntiles, K);
    }
    for (int t = 0; t < nthreads; ++t) plan_acc_free(&acc[t]);
    return pairs;
}

/* The plan of a submanifold map's transposed table from the map's plan: table_t[j, k] is
 * table[j, K-1-k] (the offsets are symmetric), so its groups are the plan's, each tile's in
 * reverse offset order; a copy of the pairs, no pass over a table. */
void mtlfw_plan_mirror(const int64_t *offs, const uint8_t *rows, const int32_t *idx, int64_t ntiles, int64_t K,
                       int64_t *offs2, uint8_t *rows2, int32_t *idx2) {
    int64_t at = 0;
    offs2[0] = 0;
    for (int64_t t = 0; t < ntiles; ++t)
        for (int64_t k = 0; k < K; ++k) {
            const int64_t g = t * K + (K - 1 - k), s = offs[g], c = offs[g + 1] - s;
            memcpy(rows2 + at, rows + s, (size_t)c);
            memcpy(idx2 + at, idx + s, (size_t)c * sizeof(int32_t));
            at += c;
            offs2[t * K + k + 1] = at;
        }
}

/* The plan of the table whose transpose is table_t (n rows, K offsets; entries >= m: none)
 * without building that table: its pairs are (r = table_t[i, k], k, i). A plan lists a
 * group's rows ascending; scanning i ascending gives that wherever r grows with i at every
 * offset, as it does for a strided map over sorted sites (at a fixed offset an input's output
 * is an exact affine function of its coordinates, and outputs are numbered in key order).
 * That is checked, not assumed: -2 where it does not hold (the caller builds the table and
 * its plan), -1 when memory could not be allocated, else the number of pairs. Two passes over
 * table_t split over threads by input rows (counts per thread and group, then each thread's
 * pairs scattered after those of the threads before it), so the plan does not depend on the
 * thread count. offs: ceil(m / TILE) * K + 1 entries; rows, idx: the pair count's worth
 * (n * K at most). */
typedef struct {
    const int64_t *table_t; int64_t n, K, m, i0, i1, groups;
    int64_t *cnt, *first, *last; uint8_t *rows; int32_t *idx; int bad, phase;
} tplan_job_t;

static void *tplan_thread(void *p) {
    tplan_job_t *J = (tplan_job_t *)p;
    const int64_t K = J->K, m = J->m;
    if (J->phase == 0) {
        for (int64_t k = 0; k < K; ++k) { J->first[k] = -1; J->last[k] = -1; }
        for (int64_t i = J->i0; i < J->i1; ++i) {
            const int64_t *row = J->table_t + i * K;
            for (int64_t k = 0; k < K; ++k) {
                const int64_t r = row[k];
                if (r < 0 || r >= m) continue;
                if (r <= J->last[k]) J->bad = 1;
                if (J->first[k] < 0) J->first[k] = r;
                J->last[k] = r;
                ++J->cnt[(r / TILE) * K + k];
            }
        }
        return NULL;
    }
    for (int64_t i = J->i0; i < J->i1; ++i) {  /* phase 1: cnt now holds this thread's cursors */
        const int64_t *row = J->table_t + i * K;
        for (int64_t k = 0; k < K; ++k) {
            const int64_t r = row[k];
            if (r < 0 || r >= m) continue;
            const int64_t at = J->cnt[(r / TILE) * K + k]++;
            J->rows[at] = (uint8_t)(r % TILE);
            J->idx[at] = (int32_t)i;
        }
    }
    return NULL;
}

int64_t mtlfw_plan_from_transposed(const int64_t *table_t, int64_t n, int64_t K, int64_t m, int64_t *offs,
                                   uint8_t *rows, int32_t *idx, int nthreads) {
    const int64_t groups = (m + TILE - 1) / TILE * K;
    if (nthreads < 1) nthreads = 1;
    if (nthreads > MAX_THREADS) nthreads = MAX_THREADS;
    if (n < 4096) nthreads = 1;
    int64_t *mem = (int64_t *)calloc((size_t)nthreads * (size_t)(groups + 2 * K + 1), sizeof(int64_t));
    if (!mem) return -1;
    tplan_job_t jobs[MAX_THREADS];
    for (int t = 0; t < nthreads; ++t) {
        int64_t *base = mem + (size_t)t * (size_t)(groups + 2 * K + 1);
        tplan_job_t J = {table_t, n, K, m, n * t / nthreads, n * (t + 1) / nthreads, groups, base, base + groups,
                         base + groups + K, rows, idx, 0, 0};
        jobs[t] = J;
    }
    par_run(nthreads, tplan_thread, jobs, sizeof(tplan_job_t));
    int bad = 0;
    int64_t *first[MAX_THREADS], *last[MAX_THREADS], *cnt[MAX_THREADS];
    for (int t = 0; t < nthreads; ++t) {
        bad |= jobs[t].bad;
        first[t] = jobs[t].first; last[t] = jobs[t].last; cnt[t] = jobs[t].cnt;
    }
    if (bad || !plan_threads_in_order(nthreads, first, last, K)) { free(mem); return -2; }
    const int64_t at = plan_counts_to_cursors(nthreads, cnt, groups, offs);
    for (int t = 0; t < nthreads; ++t) jobs[t].phase = 1;
    par_run(nthreads, tplan_thread, jobs, sizeof(tplan_job_t));
    free(mem);
    return at;
}

void mtlfw_gather_gemm(const float *x, int64_t cin, const int64_t *poffs, const uint8_t *prows,
                       const int32_t *pidx, int64_t n_out, int64_t k, const float *w, int64_t cout, float *out,
                       const float *bias, int relu, int nthreads) {
    job_t J = {x, cin, poffs, prows, pidx, k, w, cout, out, 0, n_out, NULL, NULL, NULL, bias, relu};
    run(&J, nthreads, n_out, fwd_thread, NULL);
}

/* gw_bufs: nthreads_used * k * cin * cout floats, zeroed by the caller; the caller sums them */
void mtlfw_gather_wgrad(const float *x, int64_t cin, const int64_t *poffs, const uint8_t *prows,
                        const int32_t *pidx, int64_t n_out, int64_t k, const float *g, int64_t cout, float *gw_bufs,
                        int nthreads) {
    job_t J = {x, cin, poffs, prows, pidx, k, NULL, cout, NULL, 0, n_out, g, NULL, NULL, NULL, 0};
    run(&J, nthreads, n_out, wgrad_thread, gw_bufs);
}

/* 1 when the kernels run their threads in the OpenMP team (see parallel.h), 0 on pthreads */
int mtlfw_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}
