/* bf16 gather-GEMM on the CPU's matrix units (Intel AMX), fp32 accumulation.
 *
 * out[j, :] = sum_k sum_c X[table[j, k], c] * W[k, c, :]      (X, W bf16; out bf16 or fp32)
 *
 * Output rows are taken 16 at a time (one AMX tile of rows). For a block of 16 rows the K
 * neighbour rows of each are gathered side by side into a (16, K*C_in) bf16 buffer in L1/L2
 * (a zero row where there is no neighbour), and that buffer times the packed weight is
 * accumulated in up to four 16x16 fp32 accumulator tiles, 32 reduction elements per
 * instruction. Chunks of 32 reduction elements in which no row of the block has a neighbour
 * are skipped. Every output row is computed whole by one thread, in a fixed order, so the
 * result does not depend on the thread count or timing.
 *
 * The weight gradient, sum_j cols_j^T g_j, uses the same gathered blocks, transposed, with
 * rows split into one static range per thread (per-thread fp32 partial sums, added by the
 * caller), so it is reproducible too.
 *
 * Packed weight layout (see mtlfw/ops/native/__init__.py: pack_weight_bf16): the (K*C_in,
 * C_out) matrix zero-padded to (KCp, COp) with KCp a multiple of 32 and COp of 16, stored as
 * [KCp/32][COp/16][16][16][2]: one contiguous 1 KiB B tile per (chunk, column tile), rows of
 * the tile holding pairs of reduction elements (the VNNI layout AMX expects).
 */
#include "mtlfw_native.h"
#include "parallel.h"
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(MTLFW_AMX_EMULATE) && defined(__x86_64__) && defined(__AVX512BW__) && defined(__AVX512VL__)
/* the tile instructions modelled in software (amx_emulate.h): to test these kernels on a CPU
 * without AMX */
#define MTLFW_HAVE_AMX 1
#include "amx_emulate.h"
#elif defined(__x86_64__) && defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__)
#define MTLFW_HAVE_AMX 1
#define MTLFW_REAL_AMX 1
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif
/* (a CPU with AVX512-BF16 and no AMX runs bf16 on dpbf16.c's plan kernels instead) */

#ifdef MTLFW_HAVE_AMX

#define ARCH_REQ_XCOMP_PERM 0x1023
#define XFEATURE_XTILEDATA 18

typedef struct {
    uint8_t palette, start_row, reserved[14];
    uint16_t colsb[16];
    uint8_t rows[16];
} tilecfg_t;

static void tile_config(void) {
    tilecfg_t cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.palette = 1;
    for (int t = 0; t < 8; ++t) { cfg.rows[t] = 16; cfg.colsb[t] = 64; }
    _tile_loadconfig(&cfg);
}

static int amx_state = -1; /* -1 unknown, 0 unusable, 1 usable */

int mtlfw_amx_available(void) {
#if defined(MTLFW_AMX_EMULATE)
    amx_state = 1;
#else
    if (amx_state < 0) {
        /* the kernel hands out the tile state only on request (Linux >= 5.16) */
        amx_state = syscall(SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) == 0 ? 1 : 0;
    }
#endif
    return amx_state;
}

/* 1 when the tile instructions are the software model (a test build), 0 otherwise */
int mtlfw_amx_emulated(void) {
#ifdef MTLFW_AMX_EMULATE
    return 1;
#else
    return 0;
#endif
}

/* which units run these kernels: 1 AMX, 3 the software model (2, AVX512-BF16, is dpbf16.c's) */
int mtlfw_bf16_units(void) {
#if defined(MTLFW_AMX_EMULATE)
    return 3;
#else
    return 1;
#endif
}

static inline uint16_t f2bf(float f) {  /* round to nearest even (NaN kept NaN) */
    uint32_t u;
    memcpy(&u, &f, 4);
    if ((u & 0x7fffffffu) > 0x7f800000u) return (uint16_t)((u >> 16) | 0x40);
    u += 0x7fffu + ((u >> 16) & 1u);
    return (uint16_t)(u >> 16);
}

typedef struct {
    const uint16_t *x; int64_t n_in, cin;
    const int64_t *table; int64_t n_out, k;
    const uint16_t *wp; int64_t cout, kcp, cop;
    void *out; int out_f32;
    int64_t *next;
    const float *bias; int relu;  /* epilogue: out = relu?(acc + bias), bias may be NULL */
} fwd_job_t;

/* copy n bf16 values (or zeros when src is NULL) with 512-bit masked moves */
static inline void copy_bf16(uint16_t *dst, const uint16_t *src, int64_t n) {
    for (int64_t c = 0; c < n; c += 32) {
        const __mmask32 m = n - c >= 32 ? 0xffffffffu : (__mmask32)((1u << (n - c)) - 1u);
        const __m512i v = src ? _mm512_maskz_loadu_epi16(m, src + c) : _mm512_setzero_si512();
        _mm512_mask_storeu_epi16(dst + c, m, v);
    }
}

/* bit k set where table row t has a neighbour at offset k (K <= 64) */
static inline uint64_t row_bits(const int64_t *t, int64_t K, int64_t n_in) {
    const __m512i lim = _mm512_set1_epi64(n_in);
    uint64_t bits = 0;
    for (int64_t k = 0; k < K; k += 8) {
        const __mmask8 lm = K - k >= 8 ? 0xff : (__mmask8)((1u << (K - k)) - 1u);
        bits |= (uint64_t)_mm512_mask_cmplt_epi64_mask(lm, _mm512_maskz_loadu_epi64(lm, t + k), lim) << k;
    }
    return bits;
}

/* Gather the K (<= 64) neighbours of rows [r0, r0 + nr) into buf (16, kcp), zeros where
 * there is none and in rows nr..15; mark in live[c] the 32-element chunks where at least one
 * row has a neighbour. The buffer is all zeros on entry: each row's valid offsets (row_bits,
 * kept in rowbits for clear_block) are visited bit by bit, so a missing neighbour costs
 * nothing and no branch depends on the data. */
static void gather_block(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t K, int64_t kcp,
                         int64_t r0, int64_t nr, uint16_t *buf, uint8_t *live, uint64_t *rowbits) {
    memset(live, 0, (size_t)(kcp / 32));
    const __mmask32 m = cin >= 32 ? 0xffffffffu : (__mmask32)((1u << cin) - 1u);
    uint64_t any = 0;
    for (int64_t r = 0; r < nr; ++r) {
        const int64_t *t = table + (r0 + r) * K;
        uint16_t *dst = buf + r * kcp;
        uint64_t bits = row_bits(t, K, n_in);
        any |= bits;
        rowbits[r] = bits;
        if (cin <= 32) {
            for (; bits; bits &= bits - 1) {
                const int k = __builtin_ctzll(bits);
                _mm512_mask_storeu_epi16(dst + k * cin, m, _mm512_maskz_loadu_epi16(m, x + t[k] * cin));
            }
        } else {
            for (; bits; bits &= bits - 1) {
                const int k = __builtin_ctzll(bits);
                copy_bf16(dst + k * cin, x + t[k] * cin, cin);
            }
        }
    }
    for (; any; any &= any - 1) {
        const int64_t k = __builtin_ctzll(any);
        for (int64_t c = (k * cin) / 32; c <= (k * cin + cin - 1) / 32; ++c) live[c] = 1;
    }
}

/* One accumulator tile (16 rows x 16 fp32 columns) to the output: rows [r0, r0 + nr),
 * columns [c0, c0 + 16) clipped to C_out, as bf16 (round to nearest even) or fp32. */
static void write_tile(const fwd_job_t *J, const float *s, int64_t r0, int64_t nr, int64_t c0) {
    int64_t w = J->cout - c0;
    if (w > 16) w = 16;
    if (w <= 0) return;
    const __mmask16 m = w == 16 ? 0xffff : (__mmask16)((1u << w) - 1u);
    const __m512 bias = J->bias ? _mm512_maskz_loadu_ps(m, J->bias + c0) : _mm512_setzero_ps();
    for (int64_t r = 0; r < nr; ++r) {
        __m512 v = _mm512_add_ps(_mm512_loadu_ps(s + r * 16), bias);
        if (J->relu) v = _mm512_max_ps(v, _mm512_setzero_ps());
        if (J->out_f32) {
            _mm512_mask_storeu_ps((float *)J->out + (r0 + r) * J->cout + c0, m, v);
        } else {
            const __m256i b = (__m256i)_mm512_cvtneps_pbh(v);
            _mm256_mask_storeu_epi16((uint16_t *)J->out + (r0 + r) * J->cout + c0, m, b);
        }
    }
}

/* Undo gather_block's writes, leaving the buffer all zeros again (cheaper than clearing it
 * whole: only the valid pairs were written). */
static void clear_block(int64_t cin, int64_t kcp, int64_t nr, uint16_t *buf, const uint64_t *rowbits) {
    for (int64_t r = 0; r < nr; ++r) {
        uint16_t *dst = buf + r * kcp;
        for (uint64_t bits = rowbits[r]; bits; bits &= bits - 1) copy_bf16(dst + __builtin_ctzll(bits) * cin, NULL, cin);
    }
}

#define STORE(T, R0, NR, C0)                     \
    do {                                         \
        _tile_stored(T, scratch, 64);            \
        write_tile(J, scratch, R0, NR, C0);      \
    } while (0)

/* Register blocking: the 4 accumulator tiles cover 64 rows x 16 columns when C_out <= 16
 * (one weight tile serves four row tiles), else 32 rows x 32 columns (each of two row
 * tiles and two weight tiles serves two products), so a weight tile is read from cache
 * once per 64 or 32 rows rather than once per 16. */
static void *fwd_thread(void *p) {
    const fwd_job_t *J = (const fwd_job_t *)p;
    const int64_t kcp = J->kcp, nch = kcp / 32, ntile = J->cop / 16;
    const int rb = ntile == 1 ? 4 : 2, rows = 16 * rb;
    uint16_t *buf = (uint16_t *)aligned_alloc(64, sizeof(uint16_t) * rows * kcp);
    uint8_t *live = (uint8_t *)malloc((size_t)nch), *lv = (uint8_t *)malloc((size_t)nch);
    float scratch[16 * 16] __attribute__((aligned(64)));
    uint64_t rowbits[64];
    if (!buf || !live || !lv) { free(buf); free(live); free(lv); return (void *)1; }
    memset(buf, 0, sizeof(uint16_t) * rows * kcp);
    tile_config();
    const int64_t nblk = (J->n_out + rows - 1) / rows;
    for (int64_t b = __atomic_fetch_add(J->next, 1, __ATOMIC_RELAXED); b < nblk; b = __atomic_fetch_add(J->next, 1, __ATOMIC_RELAXED)) {
        const int64_t r0 = b * rows;
        int64_t nr[4];
        memset(live, 0, (size_t)nch);
        for (int q = 0; q < rb; ++q) {
            const int64_t left = J->n_out - (r0 + 16 * q);
            nr[q] = left <= 0 ? 0 : left < 16 ? left : 16;
            gather_block(J->x, J->n_in, J->cin, J->table, J->k, kcp, r0 + 16 * q, nr[q], buf + q * 16 * kcp, lv,
                         rowbits + 16 * q);
            for (int64_t c = 0; c < nch; ++c) live[c] |= lv[c];
        }
        const int64_t st = kcp * 2;
        if (rb == 4) {
            _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
            for (int64_t c = 0; c < nch; ++c) {
                if (!live[c]) continue;
                _tile_loadd(6, J->wp + c * 512, 64);
                _tile_loadd(4, buf + c * 32, st);
                _tile_dpbf16ps(0, 4, 6);
                _tile_loadd(5, buf + 16 * kcp + c * 32, st);
                _tile_dpbf16ps(1, 5, 6);
                _tile_loadd(4, buf + 32 * kcp + c * 32, st);
                _tile_dpbf16ps(2, 4, 6);
                _tile_loadd(5, buf + 48 * kcp + c * 32, st);
                _tile_dpbf16ps(3, 5, 6);
            }
            STORE(0, r0, nr[0], 0);
            STORE(1, r0 + 16, nr[1], 0);
            STORE(2, r0 + 32, nr[2], 0);
            STORE(3, r0 + 48, nr[3], 0);
            for (int q = 0; q < rb; ++q) clear_block(J->cin, kcp, nr[q], buf + q * 16 * kcp, rowbits + 16 * q);
            continue;
        }
        for (int64_t g0 = 0; g0 < ntile; g0 += 2) {
            const int two = ntile - g0 >= 2;
            _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
            for (int64_t c = 0; c < nch; ++c) {
                if (!live[c]) continue;
                const uint16_t *wc = J->wp + (c * ntile + g0) * 512;
                _tile_loadd(4, buf + c * 32, st);
                _tile_loadd(5, buf + 16 * kcp + c * 32, st);
                _tile_loadd(6, wc, 64);
                _tile_dpbf16ps(0, 4, 6);
                _tile_dpbf16ps(2, 5, 6);
                if (two) {
                    _tile_loadd(7, wc + 512, 64);
                    _tile_dpbf16ps(1, 4, 7);
                    _tile_dpbf16ps(3, 5, 7);
                }
            }
            STORE(0, r0, nr[0], g0 * 16);
            STORE(2, r0 + 16, nr[1], g0 * 16);
            if (two) {
                STORE(1, r0, nr[0], g0 * 16 + 16);
                STORE(3, r0 + 16, nr[1], g0 * 16 + 16);
            }
        }
        for (int q = 0; q < rb; ++q) clear_block(J->cin, kcp, nr[q], buf + q * 16 * kcp, rowbits + 16 * q);
    }
    _tile_release();
    free(buf); free(live); free(lv);
    return NULL;
}

#define MAX_THREADS 256

/* mtlfw_threads_used (gather_gemm.c, declared in mtlfw_native.h): the same thread rule as the fp32 kernels */

/* Returns 0, or -1 when AMX is unusable, k > 64 or memory ran out (the caller falls back). */
int mtlfw_gather_gemm_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out, int64_t k,
                           const uint16_t *wp, int64_t cout, int64_t kcp, int64_t cop, void *out, int out_f32,
                           const float *bias, int relu, int nthreads) {
    if (!mtlfw_amx_available() || k > 64) return -1;  /* row_bits covers up to 64 offsets */
    nthreads = mtlfw_threads_used(nthreads, n_out);
    int64_t next = 0;
    fwd_job_t J = {x, n_in, cin, table, n_out, k, wp, cout, kcp, cop, out, out_f32, &next, bias, relu};
    /* every thread runs the one job: blocks are handed out dynamically through J.next */
    return par_run(nthreads, fwd_thread, &J, 0) ? -1 : 0;
}

/* Weight gradient, as its transpose: gwT[o, kc] = sum_j g[j, o] * cols[j, kc], cols the
 * gathered rows (bf16), g (n_out, cout) bf16. gw_bufs: nthreads_used x (cop, kcp) fp32,
 * zeroed by the caller, one static row range per thread (the caller sums them, so the
 * result does not depend on timing). Rows are taken WSUB x 32 at a time: the A tiles are g's
 * rows transposed (16 output channels by 32 rows), the B tiles the gathered rows
 * interleaved in pairs (16 row pairs by 16 reduction elements x 2). Each B tile is loaded
 * once and serves up to four accumulator tiles (64 output channels) kept in registers over
 * the WSUB sub-blocks. */
typedef struct {
    const uint16_t *x; int64_t n_in, cin;
    const int64_t *table; int64_t n_out, k;
    const uint16_t *g; int64_t cout, kcp, cop;
    float *gw; int64_t row0, row1;
} wgrad_job_t;

#define WSUB 8

static void *wgrad_thread(void *p) {
    const wgrad_job_t *J = (const wgrad_job_t *)p;
    const int64_t kcp = J->kcp, cop = J->cop, K = J->k, cin = J->cin, nq = kcp / 16, ntile = cop / 16;
    /* bv: [WSUB][16 row pairs][kcp][2] bf16;  at: [WSUB][ntile][16 o][32 rows] bf16 */
    uint16_t *bv = (uint16_t *)aligned_alloc(64, sizeof(uint16_t) * WSUB * 32 * kcp);
    uint16_t *at = (uint16_t *)aligned_alloc(64, sizeof(uint16_t) * WSUB * ntile * 512);
    uint16_t *tmp = (uint16_t *)aligned_alloc(64, sizeof(uint16_t) * 2 * kcp);
    uint8_t *live = (uint8_t *)malloc((size_t)nq);
    if (!bv || !at || !tmp || !live) { free(bv); free(at); free(tmp); free(live); return (void *)1; }
    memset(tmp, 0, sizeof(uint16_t) * 2 * kcp);
    tile_config();
    const __m512i lo = _mm512_set_epi16(47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6, 37, 5, 36, 4,
                                        35, 3, 34, 2, 33, 1, 32, 0);
    const __m512i hi = _mm512_set_epi16(63, 31, 62, 30, 61, 29, 60, 28, 59, 27, 58, 26, 57, 25, 56, 24, 55, 23, 54, 22, 53, 21, 52,
                                        20, 51, 19, 50, 18, 49, 17, 48, 16);
    for (int64_t j0 = J->row0; j0 < J->row1; j0 += WSUB * 32) {
        const int64_t nrow = J->row1 - j0 < WSUB * 32 ? J->row1 - j0 : WSUB * 32;
        const int nsub = (int)((nrow + 31) / 32);
        memset(live, 0, (size_t)nq);
        memset(at, 0, sizeof(uint16_t) * nsub * ntile * 512);
        uint64_t any = 0;
        for (int64_t jj = 0; jj < nsub * 32; jj += 2) {
            uint64_t pair_bits[2] = {0, 0};
            /* rows j, j + 1 gathered into tmp[0], tmp[1] (zeros where none), then interleaved */
            for (int h = 0; h < 2; ++h) {
                const int64_t r = jj + h;
                uint16_t *dst = tmp + h * kcp;
                if (r >= nrow) continue;
                const int64_t *t = J->table + (j0 + r) * K;
                uint64_t bits = row_bits(t, K, J->n_in);
                pair_bits[h] = bits;
                any |= bits;
                for (; bits; bits &= bits - 1) {
                    const int64_t k = __builtin_ctzll(bits);
                    copy_bf16(dst + k * cin, J->x + t[k] * cin, cin);
                }
                const uint16_t *gr = J->g + (j0 + r) * J->cout;
                uint16_t *a = at + (r / 32) * ntile * 512;
                for (int64_t o = 0; o < J->cout; ++o) a[(o / 16) * 512 + (o % 16) * 32 + (r % 32)] = gr[o];
            }
            uint16_t *b = bv + ((jj / 32) * 16 + (jj % 32) / 2) * kcp * 2;
            for (int64_t c = 0; c < kcp; c += 32) {
                const __m512i va = _mm512_loadu_si512(tmp + c), vb = _mm512_loadu_si512(tmp + kcp + c);
                _mm512_storeu_si512(b + 2 * c, _mm512_permutex2var_epi16(va, lo, vb));
                _mm512_storeu_si512(b + 2 * c + 32, _mm512_permutex2var_epi16(va, hi, vb));
            }
            /* undo the gathers: tmp is all zeros again */
            for (int h = 0; h < 2; ++h)
                for (uint64_t bits = pair_bits[h]; bits; bits &= bits - 1)
                    copy_bf16(tmp + h * kcp + __builtin_ctzll(bits) * cin, NULL, cin);
        }
        for (; any; any &= any - 1) {
            const int64_t k = __builtin_ctzll(any);
            for (int64_t q = (k * cin) / 16; q <= (k * cin + cin - 1) / 16; ++q) live[q] = 1;
        }
        for (int64_t t0 = 0; t0 < ntile; t0 += 4) {
            const int nt = ntile - t0 < 4 ? (int)(ntile - t0) : 4;
            for (int64_t q = 0; q < nq; ++q) {
                if (!live[q]) continue;
                float *c0 = J->gw + t0 * 16 * kcp + q * 16;
                const int64_t cs = kcp * 4, tstep = 16 * kcp;
                _tile_loadd(0, c0, cs);
                if (nt > 1) _tile_loadd(1, c0 + tstep, cs);
                if (nt > 2) _tile_loadd(2, c0 + 2 * tstep, cs);
                if (nt > 3) _tile_loadd(3, c0 + 3 * tstep, cs);
                for (int sb = 0; sb < nsub; ++sb) {
                    _tile_loadd(5, bv + sb * 16 * kcp * 2 + q * 32, kcp * 4);
                    const uint16_t *a = at + (sb * ntile + t0) * 512;
                    _tile_loadd(4, a, 64);
                    _tile_dpbf16ps(0, 4, 5);
                    if (nt > 1) { _tile_loadd(6, a + 512, 64); _tile_dpbf16ps(1, 6, 5); }
                    if (nt > 2) { _tile_loadd(4, a + 1024, 64); _tile_dpbf16ps(2, 4, 5); }
                    if (nt > 3) { _tile_loadd(6, a + 1536, 64); _tile_dpbf16ps(3, 6, 5); }
                }
                _tile_stored(0, c0, cs);
                if (nt > 1) _tile_stored(1, c0 + tstep, cs);
                if (nt > 2) _tile_stored(2, c0 + 2 * tstep, cs);
                if (nt > 3) _tile_stored(3, c0 + 3 * tstep, cs);
            }
        }
    }
    _tile_release();
    free(bv); free(at); free(tmp); free(live);
    return NULL;
}

int mtlfw_gather_wgrad_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out, int64_t k,
                            const uint16_t *g, int64_t cout, int64_t kcp, int64_t cop, float *gw_bufs, int nthreads) {
    if (!mtlfw_amx_available() || k > 64) return -1;  /* row_bits covers up to 64 offsets */
    nthreads = mtlfw_threads_used(nthreads, n_out);
    /* static ranges: each partial sum always covers the same rows */
    const int64_t per = ((n_out + nthreads - 1) / nthreads + 31) / 32 * 32;
    wgrad_job_t jobs[MAX_THREADS];
    for (int t = 0; t < nthreads; ++t) {
        const int64_t a = t * per < n_out ? t * per : n_out, b = (t + 1) * per < n_out ? (t + 1) * per : n_out;
        wgrad_job_t w = {x, n_in, cin, table, n_out, k, g, cout, kcp, cop, gw_bufs + (int64_t)t * kcp * cop, a, b};
        jobs[t] = w;
    }
    return par_run(nthreads, wgrad_thread, jobs, sizeof(wgrad_job_t)) ? -1 : 0;
}

#else /* no bf16 units at build time: the entry points exist and say so */

int mtlfw_amx_available(void) { return 0; }
int mtlfw_amx_emulated(void) { return 0; }
int mtlfw_bf16_units(void) { return 0; }
int mtlfw_gather_gemm_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out, int64_t k,
                           const uint16_t *wp, int64_t cout, int64_t kcp, int64_t cop, void *out, int out_f32,
                           const float *bias, int relu, int nthreads) {
    (void)bias; (void)relu; (void)x; (void)n_in; (void)cin; (void)table; (void)n_out; (void)k; (void)wp; (void)cout; (void)kcp; (void)cop;
    (void)out; (void)out_f32; (void)nthreads;
    return -1;
}
int mtlfw_gather_wgrad_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out, int64_t k,
                            const uint16_t *g, int64_t cout, int64_t kcp, int64_t cop, float *gw_bufs, int nthreads) {
    (void)x; (void)n_in; (void)cin; (void)table; (void)n_out; (void)k; (void)g; (void)cout; (void)kcp; (void)cop;
    (void)gw_bufs; (void)nthreads;
    return -1;
}
#endif
