/* Every function of the native library that Python calls (through ctypes: mtlfw/ops/native/build.py
 * holds the same signatures) or that one kernel file calls in another. Each C file includes this
 * header, so a definition that drifts from its declaration fails to compile. Pointers are to
 * contiguous CPU buffers; `nthreads` is torch's thread count; functions returning int give 0 on
 * success and < 0 on an allocation failure (-2: a kernel larger than supported). */
#ifndef MTLFW_NATIVE_H
#define MTLFW_NATIVE_H

#include <stdint.h>

/* rows of a plan's tile: its pairs are grouped by tile of this many output rows, then by offset */
#define MTLFW_PLAN_TILE 128

/* gather_gemm.c: fp32 gather-GEMM through plans (a kernel map's pairs grouped by output tile and offset) */
int mtlfw_threads_used(int nthreads, int64_t n_rows);
int mtlfw_tile_rows(void);
int64_t mtlfw_plan_build(const int64_t *table, int64_t n_out, int64_t K, int64_t n_in, int64_t *offs, uint8_t *rows,
                         int32_t *idx, int nthreads);
void mtlfw_plan_mirror(const int64_t *offs, const uint8_t *rows, const int32_t *idx, int64_t ntiles, int64_t K,
                       int64_t *offs2, uint8_t *rows2, int32_t *idx2);
int64_t mtlfw_plan_from_transposed(const int64_t *table_t, int64_t n, int64_t K, int64_t m, int64_t *offs,
                                   uint8_t *rows, int32_t *idx, int nthreads);
void mtlfw_gather_gemm(const float *x, int64_t cin, const int64_t *poffs, const uint8_t *prows, const int32_t *pidx,
                       int64_t n_out, int64_t k, const float *w, int64_t cout, float *out, const float *bias, int relu,
                       int nthreads);
void mtlfw_gather_wgrad(const float *x, int64_t cin, const int64_t *poffs, const uint8_t *prows, const int32_t *pidx,
                        int64_t n_out, int64_t k, const float *g, int64_t cout, float *gw_bufs, int nthreads);
int mtlfw_openmp(void);

/* kernel_map.c: submanifold and strided kernel maps, and the voxelizer */
int mtlfw_subm_table(const int32_t *coords, int64_t n, const int64_t *shape, const int64_t *ksize, int64_t *table,
                     int64_t *table_t, int64_t plane_max, int nthreads);
int64_t mtlfw_subm_map(const int32_t *coords, int64_t n, const int64_t *shape, const int64_t *ksize, int64_t *table,
                       int64_t *table_t, int64_t plane_max, int64_t *offs, uint8_t *rows, int32_t *idx, int nthreads);
int64_t mtlfw_conv_table(const int32_t *coords, int64_t n, const int64_t *in_shape, const int64_t *out_shape,
                         const int64_t *ksize, const int64_t *stride, const int64_t *pad, int64_t *table_t,
                         int64_t *out_keys);
void mtlfw_conv_fill(const int64_t *table_t, int64_t n, int64_t K, int64_t m, int64_t *table, int nthreads);
void mtlfw_conv_finish(int64_t *table_t, int64_t n, int64_t K, const int64_t *rank, int64_t m, int64_t *table);
int64_t mtlfw_conv_table_bitmap(const int32_t *coords, int64_t n, int64_t batch_size, const int64_t *out_shape,
                                const int64_t *ksize, const int64_t *stride, const int64_t *pad, int64_t *table_t,
                                int64_t *out_keys, int nthreads);
int64_t mtlfw_conv_map_bitmap(const int32_t *coords, int64_t n, int64_t batch_size, const int64_t *out_shape,
                              const int64_t *ksize, const int64_t *stride, const int64_t *pad, int64_t *table_t,
                              int64_t *out_keys, int64_t *t_offs, uint8_t *t_rows, int32_t *t_idx, int64_t *f_offs,
                              uint8_t *f_rows, int32_t *f_idx, int64_t *info, int32_t *out_coords, int nthreads);
void mtlfw_keys_to_coords(const int64_t *keys, int64_t m, int64_t D, int64_t H, int64_t W, int32_t *out);
int64_t mtlfw_voxelize(const float *pts, int64_t n, int64_t C, const int64_t *bidx, const float *lo, const float *vs,
                       const int64_t *grid, int64_t B, int64_t max_pts, int64_t max_vox, int64_t *keys_out,
                       float *feats, int32_t *counts_out, int64_t *p2v);

/* amx_bf16.c: bf16 gather-GEMM on the AMX tile units or their software model (stubs returning
 * "unavailable" elsewhere; AVX512-BF16 without AMX runs dpbf16.c's kernels) */
int mtlfw_amx_available(void);
int mtlfw_amx_emulated(void);
int mtlfw_bf16_units(void);
int mtlfw_gather_gemm_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out,
                           int64_t k, const uint16_t *wp, int64_t cout, int64_t kcp, int64_t cop, void *out,
                           int out_f32, const float *bias, int relu, int nthreads);
int mtlfw_gather_wgrad_bf16(const uint16_t *x, int64_t n_in, int64_t cin, const int64_t *table, int64_t n_out,
                            int64_t k, const uint16_t *g, int64_t cout, int64_t kcp, int64_t cop, float *gw_bufs,
                            int nthreads);

/* dpbf16.c: bf16 gather-GEMM through plans on AVX512-BF16 (stubs returning "unavailable" elsewhere) */
int mtlfw_dp_available(void);
int mtlfw_dp_gather_gemm(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows, const int32_t *pidx,
                         int64_t n_out, int64_t k, const uint16_t *wp, int64_t cout, int64_t cop, void *out, int out_f32,
                         const float *bias, int relu, int nthreads);
int mtlfw_dp_gather_wgrad(const uint16_t *x, int64_t cin, const int64_t *poffs, const uint8_t *prows,
                          const int32_t *pidx, int64_t n_out, int64_t k, const uint16_t *g, int64_t cout,
                          float *gw_bufs, int nthreads);

/* boxes.c: the point -> box index of points in rotated boxes */
int mtlfw_points_in_boxes(const float *xyz, int64_t n, int64_t stride, const float *boxes, const float *cs,
                          const float *sn, const float *half, const uint8_t *finite, int64_t m, int64_t *out);

#endif
