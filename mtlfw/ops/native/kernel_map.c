/* Kernel-map construction with an open-addressing hash table (linear probing).
 *
 * Coordinates are int32 (batch, z, y, x) rows; keys are the row-major linear index on the
 * (batch, D, H, W) grid. Table layouts match mtlfw/ops/kernel_map.py: offsets in row-major
 * (dz, dy, dx) order, "none" written as the caller's sentinel.
 */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct { int64_t *keys; int64_t *vals; uint64_t mask; int shift; int64_t size; } hmap_t;

static int hmap_init(hmap_t *h, int64_t n) {
    uint64_t cap = 16; int bits = 4;
    while (cap < (uint64_t)(2 * n + 1)) { cap <<= 1; ++bits; }
    h->keys = (int64_t *)malloc(cap * sizeof(int64_t));
    h->vals = (int64_t *)malloc(cap * sizeof(int64_t));
    if (!h->keys || !h->vals) { free(h->keys); free(h->vals); return -1; }
    memset(h->keys, 0xff, cap * sizeof(int64_t)); /* -1 = empty */
    h->mask = cap - 1; h->shift = 64 - bits; h->size = 0;
    return 0;
}
static void hmap_free(hmap_t *h) { free(h->keys); free(h->vals); }
static inline uint64_t hslot(const hmap_t *h, int64_t key) {
    return ((uint64_t)key * 0x9E3779B97F4A7C15ull) >> h->shift;
}
/* double the capacity; returns -1 on allocation failure */
static int hmap_grow(hmap_t *h) {
    hmap_t g;
    if (hmap_init(&g, (int64_t)(h->mask + 1))) return -1;
    for (uint64_t s = 0; s <= h->mask; ++s) {
        if (h->keys[s] == -1) continue;
        uint64_t t = hslot(&g, h->keys[s]);
        while (g.keys[t] != -1) t = (t + 1) & g.mask;
        g.keys[t] = h->keys[s]; g.vals[t] = h->vals[s];
    }
    g.size = h->size;
    hmap_free(h);
    *h = g;
    return 0;
}
/* insert key if absent with value *next (then ++*next); returns the key's value, or -2
 * when the table could not grow. The load factor stays at most 1/2. */
static inline int64_t hmap_get_or_add(hmap_t *h, int64_t key, int64_t *next) {
    uint64_t s = hslot(h, key);
    for (;;) {
        int64_t k = h->keys[s];
        if (k == key) return h->vals[s];
        if (k == -1) break;
        s = (s + 1) & h->mask;
    }
    if ((uint64_t)(2 * (h->size + 1)) > h->mask + 1) {
        if (hmap_grow(h)) return -2;
        s = hslot(h, key);
        while (h->keys[s] != -1) s = (s + 1) & h->mask;
    }
    h->keys[s] = key; h->vals[s] = *next; ++h->size;
    return (*next)++;
}
static inline int64_t hmap_find(const hmap_t *h, int64_t key) {
    uint64_t s = hslot(h, key);
    for (;;) {
        int64_t k = h->keys[s];
        if (k == key) return h->vals[s];
        if (k == -1) return -1;
        s = (s + 1) & h->mask;
    }
}

/* Submanifold: table[j, k] = row at coords[j] + offset_k - centre, or n (none).
 * Returns 0, or -1 on allocation failure. */
int mtlfw_subm_table(const int32_t *coords, int64_t n, const int64_t *shape /* D,H,W */,
                     const int64_t *ksize, int64_t *table) {
    const int64_t D = shape[0], H = shape[1], W = shape[2];
    const int64_t kz = ksize[0], ky = ksize[1], kx = ksize[2], K = kz * ky * kx;
    hmap_t h;
    if (hmap_init(&h, n)) return -1;
    for (int64_t i = 0; i < n; ++i) {
        const int32_t *c = coords + 4 * i;
        int64_t key = ((c[0] * D + c[1]) * H + c[2]) * W + c[3];
        int64_t v = i;
        uint64_t s = hslot(&h, key);
        while (h.keys[s] != -1 && h.keys[s] != key) s = (s + 1) & h.mask;
        h.keys[s] = key; h.vals[s] = v; (void)v;
    }
    for (int64_t j = 0; j < n; ++j) {
        const int32_t *c = coords + 4 * j;
        int64_t *t = table + j * K;
        int64_t k = 0;
        for (int64_t a = 0; a < kz; ++a) {
            const int64_t z = c[1] + a - kz / 2;
            for (int64_t b = 0; b < ky; ++b) {
                const int64_t y = c[2] + b - ky / 2;
                for (int64_t d = 0; d < kx; ++d, ++k) {
                    const int64_t x = c[3] + d - kx / 2;
                    if (z < 0 || z >= D || y < 0 || y >= H || x < 0 || x >= W) { t[k] = n; continue; }
                    const int64_t r = hmap_find(&h, ((c[0] * D + z) * H + y) * W + x);
                    t[k] = r < 0 ? n : r;
                }
            }
        }
    }
    hmap_free(&h);
    return 0;
}

/* Strided conv: output o receives input at o*stride - pad + offset. Fills
 * table_t[i, k] = output id (numbered in order of first appearance) or -1, and out_keys
 * (capacity n*K) with each output's key on the output grid. Returns the output count, or
 * -1 on allocation failure. */
int64_t mtlfw_conv_table(const int32_t *coords, int64_t n, const int64_t *in_shape,
                         const int64_t *out_shape, const int64_t *ksize, const int64_t *stride,
                         const int64_t *pad, int64_t *table_t, int64_t *out_keys) {
    const int64_t OD = out_shape[0], OH = out_shape[1], OW = out_shape[2];
    const int64_t kz = ksize[0], ky = ksize[1], kx = ksize[2], K = kz * ky * kx;
    (void)in_shape;
    hmap_t h;
    if (hmap_init(&h, n + 16)) return -1;
    int64_t m = 0;
    for (int64_t i = 0; i < n; ++i) {
        const int32_t *c = coords + 4 * i;
        int64_t *t = table_t + i * K;
        int64_t k = 0;
        for (int64_t a = 0; a < kz; ++a) {
            const int64_t nz = c[1] + pad[0] - a;
            const int ok_z = nz >= 0 && nz % stride[0] == 0 && nz / stride[0] < OD;
            for (int64_t b = 0; b < ky; ++b) {
                const int64_t ny = c[2] + pad[1] - b;
                const int ok_y = ok_z && ny >= 0 && ny % stride[1] == 0 && ny / stride[1] < OH;
                for (int64_t d = 0; d < kx; ++d, ++k) {
                    const int64_t nx = c[3] + pad[2] - d;
                    if (!(ok_y && nx >= 0 && nx % stride[2] == 0 && nx / stride[2] < OW)) { t[k] = -1; continue; }
                    const int64_t key = ((c[0] * OD + nz / stride[0]) * OH + ny / stride[1]) * OW + nx / stride[2];
                    const int64_t before = m;
                    const int64_t id = hmap_get_or_add(&h, key, &m);
                    if (id < 0) { hmap_free(&h); return -1; }
                    if (m != before) out_keys[id] = key;
                    t[k] = id;
                }
            }
        }
    }
    hmap_free(&h);
    return m;
}
