/* The AMX tile instructions amx_bf16.c uses, run on AVX512-BF16's VDPBF16PS: the bf16 kernels
 * on CPUs with avx512_bf16 and no AMX (AMD Zen 4 and later, Intel Cooper Lake), at the bf16
 * dot-product rate (two bf16 products summed into fp32 per lane, twice the fp32 FMA's work).
 *
 * Tiles 0-3 are the kernels' accumulators: 16 x 16 fp32 held in this thread's memory (loaded,
 * zeroed, stored). Tiles 4-7 are only ever operands, read where they lie: a load records the
 * address and stride (amx_bf16.c does not write an operand's memory between its load and its
 * last use). TDPBF16PS(C, A, B) is, for each row m of C, 16 VDPBF16PS: C[m] += A[m, pair k]
 * (broadcast) . B[k] (16 columns x 2), k = 0..15, with B's 16 rows held in registers and eight
 * rows' chains interleaved. Each
 * lane sums its pairs in the order AMX does (pair k after k - 1), and within a pair as
 * VDPBF16PS does (fp32 products of bf16 values are exact; each sum rounds to nearest even;
 * denormal inputs and results are flushed to zero, as AMX flushes them). */
#ifndef MTLFW_DPBF16_TILES_H
#define MTLFW_DPBF16_TILES_H

#include <immintrin.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    float acc[4][256] __attribute__((aligned(64)));
    const uint8_t *op[8];
    int64_t stride[8];
} dp_tiles_t;

static __thread dp_tiles_t dp_tiles;

static inline void dp_tile_zero(int t) { memset(dp_tiles.acc[t], 0, sizeof dp_tiles.acc[t]); }

static inline void dp_tile_loadd(int t, const void *base, int64_t stride) {
    if (t < 4) {
        for (int r = 0; r < 16; ++r) memcpy(dp_tiles.acc[t] + 16 * r, (const uint8_t *)base + r * stride, 64);
    } else {
        dp_tiles.op[t] = (const uint8_t *)base;
        dp_tiles.stride[t] = stride;
    }
}

static inline void dp_tile_stored(int t, void *base, int64_t stride) {
    for (int r = 0; r < 16; ++r) memcpy((uint8_t *)base + r * stride, dp_tiles.acc[t] + 16 * r, 64);
}

static inline void dp_tile_dpbf16ps(int c, int a, int b) {
    const uint8_t *A = dp_tiles.op[a], *B = dp_tiles.op[b];
    const int64_t sa = dp_tiles.stride[a], sb = dp_tiles.stride[b];
    __m512bh bk[16];
    for (int k = 0; k < 16; ++k) bk[k] = (__m512bh)_mm512_loadu_si512(B + k * sb);
    float *C = dp_tiles.acc[c];
    /* eight rows at a time: eight independent chains of VDPBF16PS hide its latency */
    for (int m0 = 0; m0 < 16; m0 += 8) {
        __m512 acc[8];
        for (int i = 0; i < 8; ++i) acc[i] = _mm512_load_ps(C + 16 * (m0 + i));
        for (int k = 0; k < 16; ++k)
            for (int i = 0; i < 8; ++i)
                acc[i] = _mm512_dpbf16_ps(acc[i], (__m512bh)_mm512_set1_epi32(((const int32_t *)(A + (m0 + i) * sa))[k]),
                                          bk[k]);
        for (int i = 0; i < 8; ++i) _mm512_store_ps(C + 16 * (m0 + i), acc[i]);
    }
}

#undef _tile_loadconfig
#undef _tile_release
#undef _tile_zero
#undef _tile_loadd
#undef _tile_stored
#undef _tile_dpbf16ps
#define _tile_loadconfig(cfg) ((void)(cfg))
#define _tile_release() ((void)0)
#define _tile_zero(t) dp_tile_zero(t)
#define _tile_loadd(t, base, stride) dp_tile_loadd(t, base, stride)
#define _tile_stored(t, base, stride) dp_tile_stored(t, base, stride)
#define _tile_dpbf16ps(c, a, b) dp_tile_dpbf16ps(c, a, b)

#endif
