/* bf16 gather-GEMM on AVX512-BF16 (VDPBF16PS: per fp32 lane, two bf16 products added), for
 * CPUs with avx512_bf16 and no AMX (AMD Zen 4 and later, Intel Cooper Lake).
 *
 * out[j, :] = sum_k sum_c X[table[j, k], c] * W[k, c, :]      (X, W bf16; fp32 sums)
 *
 * Read through the fp32 kernels' plans (gather_gemm.c: a kernel map's valid pairs grouped by
 * tile of output rows and offset), so only valid (row, offset) pairs cost products, unlike
 * the AMX kernel, which multiplies gathered 16-row blocks whole (the tile units can afford
 * the zeros; a vector unit cannot). Per tile of rows, offset k and 16, 32 or 64 output
 * channels, the accumulators of 8 or 4 rows stay in registers while the C_in / 2 pairs of input
 * channels are added, each weight row (16 channels x one pair, the packed weight's VNNI
 * layout: see amx_bf16.py's pack_weight_bf16) loaded once for those rows. Each output row is computed whole
 * by one thread in a fixed order (offsets, then channel pairs), so the result does not
 * depend on the thread count.
 *
 * The weight gradient pairs a tile's rows at one offset, (j, j'): a lane (output channel o)
 * adds x[j, c] g[j, o] + x[j', c] g[j', o], the gradient rows interleaved by one permute and
 * the input pair broadcast; a block of 16 input channels' accumulators stays in registers
 * over the pairs. Static row ranges per thread, per-thread partial sums added by the caller.
 * C_in must be even (a pair of channels per 32-bit lane); the caller checks. */
#include "mtlfw_native.h"
#include "parallel.h"
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(MTLFW_AMX_EMULATE) && defined(__x86_64__) && defined(__AVX512BW__) && defined(__AVX512VL__)
/* the test build (MTLFW_AMX_EMULATE=1): VDPBF16PS and VCVTNEPS2BF16 modelled with AVX-512F,
 * so that these kernels are checked on any AVX-512 CPU (and, on one that has the instruction,
 * against it) */
#define MTLFW_DP 1
#include <immintrin.h>
typedef __m512i dp_bh_t;
/* VDPBF16PS's pseudocode: per lane, the odd pair's product added first, then the even's;
 * bf16 -> fp32 is a 16-bit shift, and a product of two bf16 values is exact in fp32 */
static inline __m512 dp_emu(__m512 acc, __m512i a, __m512i b) {
    const __m512i hi = _mm512_set1_epi32((int)0xffff0000u);
    const __m512 ao = _mm512_castsi512_ps(_mm512_and_si512(a, hi)), bo = _mm512_castsi512_ps(_mm512_and_si512(b, hi));
    const __m512 ae = _mm512_castsi512_ps(_mm512_slli_epi32(a, 16)), be = _mm512_castsi512_ps(_mm512_slli_epi32(b, 16));
    acc = _mm512_add_ps(acc, _mm512_mul_ps(ao, bo));
    return _mm512_add_ps(acc, _mm512_mul_ps(ae, be));
}
/* fp32 -> bf16, round to nearest even (NaN kept NaN) */
static inline __m256i cvt_emu(__m512 v) {
    const __m512i u = _mm512_castps_si512(v);
    const __m512i r = _mm512_add_epi32(u, _mm512_add_epi32(_mm512_set1_epi32(0x7fff),
                                                            _mm512_and_si512(_mm512_srli_epi32(u, 16), _mm512_set1_epi32(1))));
    const __mmask16 nan = _mm512_cmp_ps_mask(v, v, _CMP_UNORD_Q);
    const __m512i out = _mm512_mask_or_epi32(r, nan, u, _mm512_set1_epi32(0x00400000));
    return _mm512_cvtepi32_epi16(_mm512_srli_epi32(out, 16));
}
#define DP(acc, a, b) dp_emu(acc, a, b)
#define BH(v) (v)
#define CVT(v) cvt_emu(v)
#elif defined(__x86_64__) && defined(__AVX512BF16__) && defined(__AVX512BW__) && defined(__AVX512VL__)
#define MTLFW_DP 1
#include <immintrin.h>
typedef __m512bh dp_bh_t;
#define DP(acc, a, b) _mm512_dpbf16_ps(acc, a, b)
#define BH(v) ((__m512bh)(v))
#define CVT(v) ((__m256i)_mm512_cvtneps_pbh(v))
#endif

#ifdef MTLFW_DP

#define MAX_THREADS 256

typedef struct {
    const uint16_t *x; int64_t cin;
    const int64_t *poffs; const uint8_t *prows; const int32_t *pidx; int64_t n_out, k;
    const uint16_t *wp; int64_t cout, ntile;
    void *out; int out_f32; const float *bias; int relu;
    int64_t *next; int64_t tile;
    /* weight gradient */
    const uint16_t *g; float *gw; int64_t row0, row1;
} dp_job_t;

/* the packed weight's row of pair q (reduction elements 2q, 2q + 1) for output channels 16g..16g+15 */
static inline const uint16_t *wrow(const dp_job_t *J, int64_t q, int64_t g) {
    return J->wp + (((q >> 4) * J->ntile + g) * 16 + (q & 15)) * 32;
}

static void dp_epilogue(const dp_job_t *J, int64_t t0, int64_t nt, int64_t g, const float *buf, int64_t ld);

/* NG (1, 2 or 4) column tiles of 16 output channels at once, RB rows: each broadcast input pair
 * serves NG weight rows, each weight row RB rows (RB x NG accumulators in registers) */
#define DEFINE_FWD(NG, RB)                                                                                     \
static void dp_fwd_tile_##NG(const dp_job_t *J, int64_t t0, int64_t nt, int64_t g, float *buf, int *rows,     \
                             const int32_t **xs) {                                                             \
    const int64_t hp = J->cin / 2, K = J->k, T = J->tile;                                                      \
    memset(buf, 0, sizeof(float) * 16 * NG * nt);                                                              \
    for (int64_t k = 0; k < K; ++k) {                                                                          \
        const int64_t s = J->poffs[(t0 / T) * K + k];                                                          \
        const int cnt = (int)(J->poffs[(t0 / T) * K + k + 1] - s);                                             \
        if (!cnt) continue;                                                                                    \
        for (int q = 0; q < cnt; ++q) {                                                                        \
            rows[q] = J->prows[s + q];                                                                         \
            xs[q] = (const int32_t *)(J->x + (int64_t)J->pidx[s + q] * J->cin);                                \
        }                                                                                                      \
        const int64_t q0 = k * hp;                                                                             \
        int p = 0;                                                                                             \
        for (; p + RB <= cnt; p += RB) {                                                                       \
            __m512 acc[RB][NG];                                                                                \
            for (int r = 0; r < RB; ++r)                                                                       \
                for (int h = 0; h < NG; ++h) acc[r][h] = _mm512_loadu_ps(buf + (rows[p + r] * NG + h) * 16);    \
            for (int64_t q = 0; q < hp; ++q) {                                                                 \
                dp_bh_t w[NG];                                                                                 \
                for (int h = 0; h < NG; ++h) w[h] = BH(_mm512_loadu_si512(wrow(J, q0 + q, g + h)));            \
                for (int r = 0; r < RB; ++r) {                                                                 \
                    const dp_bh_t a = BH(_mm512_set1_epi32(xs[p + r][q]));                                     \
                    for (int h = 0; h < NG; ++h) acc[r][h] = DP(acc[r][h], a, w[h]);                           \
                }                                                                                              \
            }                                                                                                  \
            for (int r = 0; r < RB; ++r)                                                                       \
                for (int h = 0; h < NG; ++h) _mm512_storeu_ps(buf + (rows[p + r] * NG + h) * 16, acc[r][h]);    \
        }                                                                                                      \
        for (; p < cnt; ++p) {                                                                                 \
            __m512 acc[NG];                                                                                    \
            for (int h = 0; h < NG; ++h) acc[h] = _mm512_loadu_ps(buf + (rows[p] * NG + h) * 16);              \
            for (int64_t q = 0; q < hp; ++q) {                                                                 \
                const dp_bh_t a = BH(_mm512_set1_epi32(xs[p][q]));                                             \
                for (int h = 0; h < NG; ++h) acc[h] = DP(acc[h], a, BH(_mm512_loadu_si512(wrow(J, q0 + q, g + h)))); \
            }                                                                                                  \
            for (int h = 0; h < NG; ++h) _mm512_storeu_ps(buf + (rows[p] * NG + h) * 16, acc[h]);              \
        }                                                                                                      \
    }                                                                                                          \
    for (int h = 0; h < NG; ++h) dp_epilogue(J, t0, nt, g + h, buf + 16 * h, 16 * NG);                         \
}

/* a tile's fp32 sums (row stride ld floats) + bias, ReLU, to the output (fp32 or bf16) */
static void dp_epilogue(const dp_job_t *J, int64_t t0, int64_t nt, int64_t g, const float *buf, int64_t ld) {
    const int64_t c0 = 16 * g, w = J->cout - c0 < 16 ? J->cout - c0 : 16;
    const __mmask16 m = w == 16 ? 0xffff : (__mmask16)((1u << w) - 1u);
    const __m512 bias = J->bias ? _mm512_maskz_loadu_ps(m, J->bias + c0) : _mm512_setzero_ps();
    for (int64_t j = 0; j < nt; ++j) {
        __m512 v = _mm512_add_ps(_mm512_loadu_ps(buf + j * ld), bias);
        if (J->relu) v = _mm512_max_ps(v, _mm512_setzero_ps());
        if (J->out_f32) {
            _mm512_mask_storeu_ps((float *)J->out + (t0 + j) * J->cout + c0, m, v);
        } else {
            _mm256_mask_storeu_epi16((uint16_t *)J->out + (t0 + j) * J->cout + c0, m, CVT(v));
        }
    }
}
DEFINE_FWD(1, 8)
DEFINE_FWD(2, 8)
DEFINE_FWD(4, 4)

static void *dp_fwd_thread(void *p) {
    const dp_job_t *J = (const dp_job_t *)p;
    const int64_t T = J->tile;
    float *buf = (float *)aligned_alloc(64, sizeof(float) * 64 * (size_t)T);
    int *rows = (int *)malloc(sizeof(int) * (size_t)T);
    const int32_t **xs = (const int32_t **)malloc(sizeof(*xs) * (size_t)T);
    if (!buf || !rows || !xs) { free(buf); free(rows); free(xs); return (void *)1; }
    for (int64_t t0 = __atomic_fetch_add(J->next, T, __ATOMIC_RELAXED); t0 < J->n_out;
         t0 = __atomic_fetch_add(J->next, T, __ATOMIC_RELAXED)) {
        const int64_t nt = J->n_out - t0 < T ? J->n_out - t0 : T;
        int64_t g = 0;
        for (; g + 4 <= J->ntile; g += 4) dp_fwd_tile_4(J, t0, nt, g, buf, rows, xs);
        for (; g + 2 <= J->ntile; g += 2) dp_fwd_tile_2(J, t0, nt, g, buf, rows, xs);
        for (; g < J->ntile; ++g) dp_fwd_tile_1(J, t0, nt, g, buf, rows, xs);
    }
    free(buf); free(rows); free(xs);
    return NULL;
}

int mtlfw_dp_available(void) { return 1; }

int mtlfw_dp_gather_gemm(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows, const int32_t *pidx,
                         int64_t n_out, int64_t k, const uint16_t *wp, int64_t cout, int64_t cop, void *out, int out_f32,
                         const float *bias, int relu, int nthreads) {
    if (cin % 2) return -2;
    nthreads = mtlfw_threads_used(nthreads, n_out);
    int64_t next = 0;
    dp_job_t J = {x, cin, poffs, prows, pidx, n_out, k, wp, cout, cop / 16, out, out_f32, bias, relu, &next,
                  mtlfw_tile_rows(), NULL, NULL, 0, 0};
    return par_run(nthreads, dp_fwd_thread, &J, 0) ? -1 : 0;
}

/* gw[k, c, o] over the rows [row0, row1) of this thread (whole tiles), pairs of a tile's rows
 * at one offset at a time */
static void *dp_wgrad_thread(void *p) {
    const dp_job_t *J = (const dp_job_t *)p;
    const int64_t cin = J->cin, cout = J->cout, K = J->k, T = J->tile, ntile = (cout + 15) / 16;
    const int64_t npair_max = (T + 1) / 2;
    /* per pair: the two gradient rows interleaved, per output-channel tile (32 bf16 each), and
     * the two input rows interleaved (cin int32 each) */
    uint16_t *gb = (uint16_t *)aligned_alloc(64, sizeof(uint16_t) * 32 * (size_t)(npair_max * ntile));
    int32_t *xb = (int32_t *)aligned_alloc(64, sizeof(int32_t) * (size_t)(npair_max * (cin + 16)));
    if (!gb || !xb) { free(gb); free(xb); return (void *)1; }
    const __m512i lo = _mm512_set_epi16(47, 15, 46, 14, 45, 13, 44, 12, 43, 11, 42, 10, 41, 9, 40, 8, 39, 7, 38, 6, 37, 5, 36, 4,
                                        35, 3, 34, 2, 33, 1, 32, 0);
    for (int64_t t0 = J->row0; t0 < J->row1; t0 += T) {
        for (int64_t k = 0; k < K; ++k) {
            const int64_t s = J->poffs[(t0 / T) * K + k];
            const int cnt = (int)(J->poffs[(t0 / T) * K + k + 1] - s);
            if (!cnt) continue;
            const int np = (cnt + 1) / 2;
            for (int q = 0; q < np; ++q) {
                const int a = 2 * q, b = 2 * q + 1;
                const uint16_t *ga = J->g + (t0 + J->prows[s + a]) * cout;
                const uint16_t *xa = J->x + (int64_t)J->pidx[s + a] * cin;
                const uint16_t *gbr = b < cnt ? J->g + (t0 + J->prows[s + b]) * cout : NULL;
                const uint16_t *xbr = b < cnt ? J->x + (int64_t)J->pidx[s + b] * cin : NULL;
                for (int64_t t = 0; t < ntile; ++t) {
                    const int64_t w = cout - 16 * t < 16 ? cout - 16 * t : 16;
                    const __mmask32 m = (__mmask32)((1u << w) - 1u);
                    const __m512i va = _mm512_maskz_loadu_epi16(m, ga + 16 * t);
                    const __m512i vb = gbr ? _mm512_maskz_loadu_epi16(m, gbr + 16 * t) : _mm512_setzero_si512();
                    _mm512_store_si512(gb + (q * ntile + t) * 32, _mm512_permutex2var_epi16(va, lo, vb));
                }
                /* the two input rows interleaved the same way, 16 channels a permute (a scalar loop
                 * here cost as much as the products where C_in and C_out are 16) */
                int32_t *xp = xb + q * (cin + 16);
                for (int64_t c = 0; c < cin; c += 16) {
                    const int64_t w = cin - c < 16 ? cin - c : 16;
                    const __mmask32 m = (__mmask32)((1u << w) - 1u);
                    const __m512i va = _mm512_maskz_loadu_epi16(m, xa + c);
                    const __m512i vb = xbr ? _mm512_maskz_loadu_epi16(m, xbr + c) : _mm512_setzero_si512();
                    _mm512_storeu_si512(xp + c, _mm512_permutex2var_epi16(va, lo, vb));
                }
            }
            float *gwk = J->gw + k * cin * cout;
            for (int64_t t = 0; t < ntile; ++t) {
                const int64_t w = cout - 16 * t < 16 ? cout - 16 * t : 16;
                const __mmask16 m = w == 16 ? 0xffff : (__mmask16)((1u << w) - 1u);
                for (int64_t c0 = 0; c0 < cin; c0 += 16) {
                    const int cb = cin - c0 < 16 ? (int)(cin - c0) : 16;
                    __m512 acc[16];
                    if (cb == 16) {  /* the common case, unrolled: the 16 accumulators in registers */
                        for (int i = 0; i < 16; ++i) acc[i] = _mm512_maskz_loadu_ps(m, gwk + (c0 + i) * cout + 16 * t);
                        for (int q = 0; q < np; ++q) {
                            const dp_bh_t bg = BH(_mm512_load_si512(gb + (q * ntile + t) * 32));
                            const int32_t *xp = xb + q * (cin + 16) + c0;
                            for (int i = 0; i < 16; ++i) acc[i] = DP(acc[i], BH(_mm512_set1_epi32(xp[i])), bg);
                        }
                        for (int i = 0; i < 16; ++i) _mm512_mask_storeu_ps(gwk + (c0 + i) * cout + 16 * t, m, acc[i]);
                        continue;
                    }
                    for (int i = 0; i < cb; ++i) acc[i] = _mm512_maskz_loadu_ps(m, gwk + (c0 + i) * cout + 16 * t);
                    for (int q = 0; q < np; ++q) {
                        const dp_bh_t bg = BH(_mm512_load_si512(gb + (q * ntile + t) * 32));
                        const int32_t *xp = xb + q * (cin + 16) + c0;
                        for (int i = 0; i < cb; ++i) acc[i] = DP(acc[i], BH(_mm512_set1_epi32(xp[i])), bg);
                    }
                    for (int i = 0; i < cb; ++i) _mm512_mask_storeu_ps(gwk + (c0 + i) * cout + 16 * t, m, acc[i]);
                }
            }
        }
    }
    free(gb); free(xb);
    return NULL;
}

/* gw_bufs: mtlfw_threads_used(nthreads, n_out) x (k, cin, cout) fp32, zeroed by the caller,
 * one static range of whole tiles per thread (the caller sums them: reproducible). */
int mtlfw_dp_gather_wgrad(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows,
                          const int32_t *pidx, int64_t n_out, int64_t k, const uint16_t *g, int64_t cout,
                          float *gw_bufs, int nthreads) {
    nthreads = mtlfw_threads_used(nthreads, n_out);
    const int64_t T = mtlfw_tile_rows();
    const int64_t per = ((n_out + nthreads - 1) / nthreads + T - 1) / T * T;
    dp_job_t jobs[MAX_THREADS];
    for (int t = 0; t < nthreads; ++t) {
        const int64_t a = t * per < n_out ? t * per : n_out, b = (t + 1) * per < n_out ? (t + 1) * per : n_out;
        dp_job_t J = {x, cin, poffs, prows, pidx, n_out, k, NULL, cout, 0, NULL, 0, NULL, 0, NULL, T, g,
                      gw_bufs + (int64_t)t * k * cin * cout, a, b};
        jobs[t] = J;
    }
    return par_run(nthreads, dp_wgrad_thread, jobs, sizeof(dp_job_t)) ? -1 : 0;
}

#else /* no AVX512-BF16 (nor its model) at build time */

int mtlfw_dp_available(void) { return 0; }
int mtlfw_dp_gather_gemm(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows, const int32_t *pidx,
                         int64_t n_out, int64_t k, const uint16_t *wp, int64_t cout, int64_t cop, void *out, int out_f32,
                         const float *bias, int relu, int nthreads) {
    (void)x; (void)cin; (void)poffs; (void)prows; (void)pidx; (void)n_out; (void)k; (void)wp; (void)cout; (void)cop;
    (void)out; (void)out_f32; (void)bias; (void)relu; (void)nthreads;
    return -1;
}
int mtlfw_dp_gather_wgrad(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows,
                          const int32_t *pidx, int64_t n_out, int64_t k, const uint16_t *g, int64_t cout,
                          float *gw_bufs, int nthreads) {
    (void)x; (void)cin; (void)poffs; (void)prows; (void)pidx; (void)n_out; (void)k; (void)g; (void)cout;
    (void)gw_bufs; (void)nthreads;
    return -1;
}
#endif
