/* A software model of the AMX tile instructions amx_bf16.c uses (and AVX512-BF16's
 * _mm512_cvtneps_pbh), so that its kernels can be built and tested on a CPU without AMX:
 * MTLFW_AMX_EMULATE=1 in the environment builds the library with -DMTLFW_AMX_EMULATE.
 * For tests only: every tile product is a scalar triple loop, orders of magnitude slower.
 *
 * The model follows Intel's pseudocode: eight tile registers per thread (16 rows of 64
 * bytes), shaped by the last _tile_loadconfig; TDPBF16PS adds, for each output row m and
 * column n, the products of the pairs of bf16 elements k of A's row m and B's row k, two
 * fp32 multiply-adds per pair (denormal flushing is not modelled). */
#ifndef MTLFW_AMX_EMULATE_H
#define MTLFW_AMX_EMULATE_H

#include <immintrin.h>
#include <stdint.h>
#include <string.h>

typedef struct {
    uint8_t t[8][16 * 64] __attribute__((aligned(64)));
    int rows[8], colsb[8];
} emu_tiles_t;

static __thread emu_tiles_t emu_tiles;

static inline void emu_tile_loadconfig(const void *cfg) {
    const uint8_t *c = (const uint8_t *)cfg;  /* palette, start_row, 14 reserved, colsb[16] u16, rows[16] u8 */
    for (int i = 0; i < 8; ++i) {
        uint16_t cb;
        memcpy(&cb, c + 16 + 2 * i, 2);
        emu_tiles.colsb[i] = cb;
        emu_tiles.rows[i] = c[48 + i];
    }
}

static inline void emu_tile_zero(int t) { memset(emu_tiles.t[t], 0, sizeof emu_tiles.t[t]); }

static inline void emu_tile_loadd(int t, const void *base, int64_t stride) {
    for (int r = 0; r < emu_tiles.rows[t]; ++r)
        memcpy(emu_tiles.t[t] + 64 * r, (const uint8_t *)base + r * stride, (size_t)emu_tiles.colsb[t]);
}

static inline void emu_tile_stored(int t, void *base, int64_t stride) {
    for (int r = 0; r < emu_tiles.rows[t]; ++r)
        memcpy((uint8_t *)base + r * stride, emu_tiles.t[t] + 64 * r, (size_t)emu_tiles.colsb[t]);
}

static inline float emu_bf2f(uint16_t h) {
    const uint32_t u = (uint32_t)h << 16;
    float f;
    memcpy(&f, &u, 4);
    return f;
}

static inline void emu_tile_dpbf16ps(int c, int a, int b) {
    float *C = (float *)emu_tiles.t[c];
    const uint16_t *A = (const uint16_t *)emu_tiles.t[a], *B = (const uint16_t *)emu_tiles.t[b];
    const int M = emu_tiles.rows[c], N = emu_tiles.colsb[c] / 4, K = emu_tiles.colsb[a] / 4;
    for (int m = 0; m < M; ++m)
        for (int k = 0; k < K; ++k)
            for (int n = 0; n < N; ++n) {
                float acc = C[16 * m + n];
                acc += emu_bf2f(A[32 * m + 2 * k]) * emu_bf2f(B[32 * k + 2 * n]);
                acc += emu_bf2f(A[32 * m + 2 * k + 1]) * emu_bf2f(B[32 * k + 2 * n + 1]);
                C[16 * m + n] = acc;
            }
}

static inline uint16_t f2bf(float f);  /* amx_bf16.c's rounding (nearest even, NaN kept NaN) */

/* fp32 -> bf16 of 16 lanes, with that rounding */
static inline __m256i emu_cvtneps_pbh(__m512 v) {
    float f[16];
    uint16_t h[16];
    _mm512_storeu_ps(f, v);
    for (int i = 0; i < 16; ++i) h[i] = f2bf(f[i]);
    return _mm256_loadu_si256((const __m256i *)h);
}

#undef _tile_loadconfig
#undef _tile_release
#undef _tile_zero
#undef _tile_loadd
#undef _tile_stored
#undef _tile_dpbf16ps
#undef _mm512_cvtneps_pbh
#define _tile_loadconfig(cfg) emu_tile_loadconfig(cfg)
#define _tile_release() ((void)0)
#define _tile_zero(t) emu_tile_zero(t)
#define _tile_loadd(t, base, stride) emu_tile_loadd(t, base, stride)
#define _tile_stored(t, base, stride) emu_tile_stored(t, base, stride)
#define _tile_dpbf16ps(c, a, b) emu_tile_dpbf16ps(c, a, b)
#define _mm512_cvtneps_pbh(v) emu_cvtneps_pbh(v)

#endif
