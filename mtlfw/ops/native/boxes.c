/* Points in 3D boxes (x, y, z_center, l, w, h, yaw), the rule of mtlfw/geometry/boxes.py's
 * points_in_boxes: out[i] = the lowest index of the boxes containing point i (faces count as
 * inside), or -1. Candidates come from a BEV grid over the boxes (each box listed in the cells
 * its bounding square reaches, in index order); a point is tested only against its cell's
 * boxes, in the box's own frame, with the arithmetic of the PyTorch path operation for
 * operation (float32, no fused multiply-adds), so both give the same answer bit for bit. The
 * cosines, sines and half sizes come from the caller (torch's own), for the same reason. One
 * thread: it runs in data-loader workers. */
#include "mtlfw_native.h"
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

#if defined(__clang__)
#define NO_FMA_FN
#elif defined(__GNUC__)
#define NO_FMA_FN __attribute__((optimize("fp-contract=off")))
#else
#define NO_FMA_FN
#endif

/* the PyTorch path's test: d = p - c; lx = d.x * cs + d.y * sn; ly = -d.x * sn + d.y * cs */
NO_FMA_FN static int inside_box(const float *p, const float *b, float cs, float sn, const float *half) {
#if defined(__clang__)
#pragma clang fp contract(off)
#endif
    const float dx = p[0] - b[0], dy = p[1] - b[1], dz = p[2] - b[2];
    const float a = dx * cs, c = dy * sn;
    const float lx = a + c;
    const float e = -dx * sn, f = dy * cs;
    const float ly = e + f;
    return fabsf(lx) <= half[0] && fabsf(ly) <= half[1] && fabsf(dz) <= half[2];
}

static int cmp_double(const void *a, const void *b) {
    const double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}

/* xyz: n rows of `stride` floats (x, y, z first); boxes (m, 7); cs, sn (m,); half (m, 3);
 * finite (m,): boxes with a non-finite value hold no point. Returns 0, or -1 when memory ran out. */
int mtlfw_points_in_boxes(const float *xyz, int64_t n, int64_t stride, const float *boxes, const float *cs,
                          const float *sn, const float *half, const uint8_t *finite, int64_t m, int64_t *out) {
    for (int64_t i = 0; i < n; ++i) out[i] = -1;
    int64_t mf = 0;
    for (int64_t j = 0; j < m; ++j) mf += finite[j] != 0;
    if (n == 0 || mf == 0) return 0;
    double *reach = (double *)malloc(sizeof(double) * (size_t)m);
    double *sorted = (double *)malloc(sizeof(double) * (size_t)mf);
    if (!reach || !sorted) { free(reach); free(sorted); return -1; }
    double g0x = INFINITY, g0y = INFINITY, g1x = -INFINITY, g1y = -INFINITY;
    int64_t q = 0;
    for (int64_t j = 0; j < m; ++j) {
        if (!finite[j]) continue;
        const float *b = boxes + 7 * j;
        /* half the BEV diagonal, with a margin for the float32 test's rounding */
        reach[j] = sqrt((double)b[3] * b[3] + (double)b[4] * b[4]) / 2 * (1 + 1e-5) + 1e-5;
        sorted[q++] = reach[j];
        if (b[0] - reach[j] < g0x) g0x = b[0] - reach[j];
        if (b[1] - reach[j] < g0y) g0y = b[1] - reach[j];
        if (b[0] + reach[j] > g1x) g1x = b[0] + reach[j];
        if (b[1] + reach[j] > g1y) g1y = b[1] + reach[j];
    }
    qsort(sorted, (size_t)mf, sizeof(double), cmp_double);
    const double ext = fmax(g1x - g0x, g1y - g0y);
    const double cell = fmax(fmax(sorted[mf / 2], ext / 1024), 1e-6);  /* about a box's half-diagonal */
    /* cells are floor((v - g0) * inv): one monotone map for the boxes' squares and the points */
    const double inv = 1.0 / cell;
    free(sorted);
    const int64_t nx = (int64_t)floor((g1x - g0x) * inv) + 1, ny = (int64_t)floor((g1y - g0y) * inv) + 1;
    /* each box's cells (x0, x1, y0, y1), then its index in every one of them by a counting sort
     * by cell (boxes visited in index order: each cell's list ascends) */
    int64_t *span = (int64_t *)malloc(sizeof(int64_t) * 4 * (size_t)m);
    int64_t *start = (int64_t *)calloc((size_t)(nx * ny + 1), sizeof(int64_t));
    if (!span || !start) { free(span); free(start); free(reach); return -1; }
    int64_t total = 0;
    for (int64_t j = 0; j < m; ++j) {
        int64_t *sp = span + 4 * j;
        if (!finite[j]) { sp[0] = 0; sp[1] = -1; sp[2] = 0; sp[3] = -1; continue; }  /* no cell */
        const float *b = boxes + 7 * j;
        sp[0] = (int64_t)floor((b[0] - reach[j] - g0x) * inv), sp[1] = (int64_t)floor((b[0] + reach[j] - g0x) * inv);
        sp[2] = (int64_t)floor((b[1] - reach[j] - g0y) * inv), sp[3] = (int64_t)floor((b[1] + reach[j] - g0y) * inv);
        if (sp[0] < 0) sp[0] = 0;
        if (sp[2] < 0) sp[2] = 0;
        if (sp[1] > nx - 1) sp[1] = nx - 1;
        if (sp[3] > ny - 1) sp[3] = ny - 1;
        for (int64_t x = sp[0]; x <= sp[1]; ++x)
            for (int64_t y = sp[2]; y <= sp[3]; ++y) { ++start[x * ny + y]; ++total; }
    }
    for (int64_t c = 0, s = 0; c <= nx * ny; ++c) { const int64_t k = start[c]; start[c] = s; s += k; }
    int32_t *lists = (int32_t *)malloc(sizeof(int32_t) * (size_t)(total > 0 ? total : 1));
    int64_t *fill = (int64_t *)malloc(sizeof(int64_t) * (size_t)(nx * ny));
    if (!lists || !fill) { free(lists); free(fill); free(span); free(start); free(reach); return -1; }
    for (int64_t c = 0; c < nx * ny; ++c) fill[c] = start[c];
    for (int64_t j = 0; j < m; ++j) {
        const int64_t *sp = span + 4 * j;
        for (int64_t x = sp[0]; x <= sp[1]; ++x)
            for (int64_t y = sp[2]; y <= sp[3]; ++y) lists[fill[x * ny + y]++] = (int32_t)j;
    }
    for (int64_t i = 0; i < n; ++i) {
        const float *p = xyz + i * stride;
        if (!isfinite(p[0]) || !isfinite(p[1])) continue;
        const double fx = floor((p[0] - g0x) * inv), fy = floor((p[1] - g0y) * inv);
        if (fx < 0 || fy < 0 || fx >= nx || fy >= ny) continue;
        const int64_t c = (int64_t)fx * ny + (int64_t)fy;
        for (int64_t e = start[c]; e < start[c + 1]; ++e) {
            const int64_t j = lists[e];
            if (inside_box(p, boxes + 7 * j, cs[j], sn[j], half + 3 * j)) { out[i] = j; break; }
        }
    }
    free(lists);
    free(fill);
    free(span);
    free(start);
    free(reach);
    return 0;
}
