/* Kernel-map construction with an open-addressing hash table (linear probing).
 *
 * Coordinates are int32 (batch, z, y, x) rows; keys are the row-major linear index on the
 * (batch, D, H, W) grid. Table layouts match mtlfw/ops/kernel_map.py: offsets in row-major
 * (dz, dy, dx) order, "none" written as the caller's sentinel.
 */
#include "mtlfw_native.h"
#include "parallel.h"
#include "plan_acc.h"
#include <math.h>
#include <pthread.h>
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

/* Submanifold maps. When the sites are sorted by key (voxelizer and conv outputs always
 * are), the neighbours at one offset are a monotone sequence of keys, so each offset is a
 * linear merge-join against the sorted keys; offsets are split over threads. Unsorted
 * sites fall back to a hash table. Writes table[j, k] and its transpose
 * table_t[j, K-1-k] (= table[j, k] for symmetric offsets); "none" is n. */
typedef struct {
    const int32_t *coords; const int64_t *keys; int64_t n; int64_t D, H, W;
    int64_t kz, ky, kx; int64_t *table, *table_t; const hmap_t *h;
    int64_t j0, j1;
    int planes;  /* sorted sites and planes that fit: subm_rows_planes */
    plan_acc_t *acc;       /* the map's plan, collected row by row (plan_acc.h; NULL: none) */
    int64_t *scratch;      /* table NULL: each row is written here (K entries), for the plan only */
} subm_job_t;

#define PT MTLFW_PLAN_TILE

static int64_t lower_bound(const int64_t *a, int64_t n, int64_t q) {
    int64_t lo = 0, hi = n;
    while (lo < hi) { const int64_t mid = (lo + hi) / 2; if (a[mid] < q) lo = mid + 1; else hi = mid; }
    return lo;
}

#define MAX_K 343 /* up to 7x7x7 kernels */
/* Sorted sites: the kx offsets of one (dz, dy) row of the kernel are kx consecutive keys, so
 * one search position per row (kz * ky of them, not K) walks forward with j, and the row's
 * kx neighbours are read from there on; keys are unique and increasing, so each offset of
 * the row is at most a step or two past the one before. */
static void subm_rows_sorted(const subm_job_t *S) {
    const int64_t kx = S->kx, R = S->kz * S->ky, K = R * kx, n = S->n, hx = S->kx / 2;
    int64_t dz[MAX_K], dy[MAX_K], roff[MAX_K], p[MAX_K];
    for (int64_t r = 0; r < R; ++r) {
        dz[r] = r / S->ky - S->kz / 2;
        dy[r] = r % S->ky - S->ky / 2;
        roff[r] = (dz[r] * S->H + dy[r]) * S->W - hx;  /* the key offset of the row's first tap */
        p[r] = S->j0 >= n ? n : lower_bound(S->keys, n, S->keys[S->j0] + roff[r]);
    }
    for (int64_t j = S->j0; j < S->j1; ++j) {
        const int32_t *c = S->coords + 4 * j;
        const int64_t key = S->keys[j];
        int64_t *t = S->table ? S->table + j * K : S->scratch, *tt = S->table_t ? S->table_t + j * K : NULL;
        for (int64_t r = 0; r < R; ++r) {
            const int64_t q0 = key + roff[r];
            int64_t pk = p[r];
            while (pk < n && S->keys[pk] < q0) ++pk;  /* q0 grows with j: only forward */
            p[r] = pk;
            const int64_t z = c[1] + dz[r], y = c[2] + dy[r];
            const int zy = z >= 0 && z < S->D && y >= 0 && y < S->H;
            for (int64_t d = 0; d < kx; ++d) {
                const int64_t q = q0 + d, x = c[3] + d - hx;
                int64_t res = n;
                while (pk < n && S->keys[pk] < q) ++pk;
                if (zy && x >= 0 && x < S->W && pk < n && S->keys[pk] == q) res = pk;
                t[r * kx + d] = res;
                if (tt) tt[K - 1 - (r * kx + d)] = res;
            }
        }
        if (S->acc) plan_acc_row(S->acc, j, t, K, n, j + 1 == S->j1);
    }
}

/* Unsorted sites: a hash lookup per (site, offset). */
static void subm_rows_hash(const subm_job_t *S) {
    const int64_t K = S->kz * S->ky * S->kx, n = S->n;
    int64_t dz[MAX_K], dy[MAX_K], dx[MAX_K], off[MAX_K];
    for (int64_t k = 0; k < K; ++k) {
        dz[k] = k / (S->ky * S->kx) - S->kz / 2;
        dy[k] = (k / S->kx) % S->ky - S->ky / 2;
        dx[k] = k % S->kx - S->kx / 2;
        off[k] = (dz[k] * S->H + dy[k]) * S->W + dx[k];
    }
    for (int64_t j = S->j0; j < S->j1; ++j) {
        const int32_t *c = S->coords + 4 * j;
        int64_t *t = S->table ? S->table + j * K : S->scratch, *tt = S->table_t ? S->table_t + j * K : NULL;
        for (int64_t k = 0; k < K; ++k) {
            int64_t r = n;
            const int64_t z = c[1] + dz[k], y = c[2] + dy[k], x = c[3] + dx[k];
            if (z >= 0 && z < S->D && y >= 0 && y < S->H && x >= 0 && x < S->W) {
                const int64_t f = hmap_find(S->h, S->keys[j] + off[k]);
                r = f < 0 ? n : f;
            }
            t[k] = r;
            if (tt) tt[K - 1 - k] = r;
        }
        if (S->acc) plan_acc_row(S->acc, j, t, K, n, j + 1 == S->j1);
    }
}

/* Sorted sites, a grid whose (y, x) planes are small enough (the caller's plane_max bytes): the sites of
 * kz consecutive z slices are scattered into dense planes of the (y, x) grid padded by the
 * kernel's half-width (entry: site + 1, 0 = none), so each of the K neighbours is one load,
 * without a search or a bounds test on y and x (a site's slices come one after another in
 * key order, so each slice is scattered into a plane once per thread and cleared after).
 * The planes come from a pool kept by the process and handed back all zero: their pages are
 * touched once, not once per map. */
#define SUBM_POOL 64
static struct { int32_t *buf; size_t cap; int busy; } subm_pool[SUBM_POOL];
static pthread_mutex_t subm_pool_lock = PTHREAD_MUTEX_INITIALIZER;

/* an all-zero buffer of at least n int32 from the pool, or NULL (the caller searches instead) */
static int32_t *plane_take(size_t n) {
    int32_t *got = NULL;
    pthread_mutex_lock(&subm_pool_lock);
    int free_slot = -1;
    for (int i = 0; i < SUBM_POOL && !got; ++i) {
        if (subm_pool[i].busy) continue;
        if (subm_pool[i].cap >= n) { subm_pool[i].busy = 1; got = subm_pool[i].buf; }
        else if (free_slot < 0) free_slot = i;
    }
    if (!got && free_slot >= 0) {
        int32_t *b = (int32_t *)calloc(n, sizeof(int32_t));
        if (b) {
            free(subm_pool[free_slot].buf);
            subm_pool[free_slot].buf = b; subm_pool[free_slot].cap = n; subm_pool[free_slot].busy = 1;
            got = b;
        }
    }
    pthread_mutex_unlock(&subm_pool_lock);
    return got;
}
static void plane_give(int32_t *b) {
    pthread_mutex_lock(&subm_pool_lock);
    for (int i = 0; i < SUBM_POOL; ++i)
        if (subm_pool[i].buf == b) subm_pool[i].busy = 0;
    pthread_mutex_unlock(&subm_pool_lock);
}

/* the sites [lo, hi) of one slice written into (v = 1: site + 1) or cleared from (v = 0) a plane */
static void plane_put(int32_t *pl, const int32_t *coords, int64_t lo, int64_t hi, int64_t pw, int64_t hy, int64_t hx, int v) {
    for (int64_t i = lo; i < hi; ++i) {
        const int32_t *c = coords + 4 * i;
        pl[(c[2] + hy) * pw + c[3] + hx] = v ? (int32_t)(i + 1) : 0;
    }
}

static int subm_rows_planes(const subm_job_t *S) {
    const int64_t kz = S->kz, ky = S->ky, kx = S->kx, hz = kz / 2, hy = ky / 2, hx = kx / 2, n = S->n;
    const int64_t K = kz * ky * kx, pw = S->W + 2 * hx, ps = (S->H + 2 * hy) * pw, hw = S->H * S->W;
    if (S->j0 >= S->j1) return 0;
    int32_t *ring = plane_take((size_t)(kz * ps));
    if (!ring) return -1;
    int64_t tag[MAX_K], lo[MAX_K], hi[MAX_K];
    for (int64_t q = 0; q < kz; ++q) tag[q] = -1;
    const int32_t *pa[MAX_K];  /* per kernel z tap: the plane of that slice, NULL outside the grid */
    int64_t end = -1;           /* first key past the current slice */
    for (int64_t j = S->j0; j < S->j1; ++j) {
        const int32_t *c = S->coords + 4 * j;
        if (S->keys[j] >= end) {  /* a new slice: its kz neighbouring slices into the ring */
            const int64_t sl = S->keys[j] / hw;  /* b * D + z: one division a slice, not a site */
            end = (sl + 1) * hw;
            for (int64_t a = 0; a < kz; ++a) {
                const int64_t z2 = c[1] + a - hz, s2 = sl + a - hz;
                pa[a] = NULL;
                if (z2 < 0 || z2 >= S->D) continue;
                const int64_t slot = s2 % kz;
                int32_t *pl = ring + slot * ps;
                pa[a] = pl;
                if (tag[slot] == s2) continue;
                if (tag[slot] >= 0) plane_put(pl, S->coords, lo[slot], hi[slot], pw, hy, hx, 0);
                lo[slot] = lower_bound(S->keys, n, s2 * hw);
                hi[slot] = lower_bound(S->keys, n, (s2 + 1) * hw);
                plane_put(pl, S->coords, lo[slot], hi[slot], pw, hy, hx, 1);
                tag[slot] = s2;
            }
        }
        int64_t *t = S->table ? S->table + j * K : S->scratch, *tt = S->table_t ? S->table_t + j * K : NULL;
        const int64_t at = (int64_t)c[2] * pw + c[3];
        if (ky == 3 && kx == 3) {  /* the common 3 x 3 rows, unrolled */
            for (int64_t a = 0; a < kz; ++a, t += 9) {
                if (!pa[a]) { for (int q = 0; q < 9; ++q) t[q] = n; continue; }
                const int32_t *pl = pa[a] + at;
                for (int b = 0; b < 3; ++b, pl += pw)
                    for (int d = 0; d < 3; ++d) t[b * 3 + d] = pl[d] ? (int64_t)pl[d] - 1 : n;
            }
            t -= K;
        } else {
            for (int64_t a = 0; a < kz; ++a) {
                int64_t *ta = t + a * ky * kx;
                if (!pa[a]) { for (int64_t q = 0; q < ky * kx; ++q) ta[q] = n; continue; }
                const int32_t *pl = pa[a] + at;
                for (int64_t b = 0; b < ky; ++b, pl += pw)
                    for (int64_t d = 0; d < kx; ++d) ta[b * kx + d] = pl[d] ? (int64_t)pl[d] - 1 : n;
            }
        }
        if (tt)
            for (int64_t k = 0; k < K; ++k) tt[K - 1 - k] = t[k];
        if (S->acc) plan_acc_row(S->acc, j, t, K, n, j + 1 == S->j1);
    }
    for (int64_t q = 0; q < kz; ++q)
        if (tag[q] >= 0) plane_put(ring + q * ps, S->coords, lo[q], hi[q], pw, hy, hx, 0);
    plane_give(ring);
    return 0;
}

static void subm_rows(const subm_job_t *S) {
    if (S->h) subm_rows_hash(S);
    else if (!S->planes || subm_rows_planes(S) != 0) subm_rows_sorted(S);
}
static void *subm_thread(void *p) { subm_rows((const subm_job_t *)p); return NULL; }

/* With offs (tiles * K + 1), rows and idx (n * K each): the table's plan too (plan_acc_t), and
 * table may then be NULL (the plan alone). Returns the plan's pairs (0 without one); -1: an
 * allocation failed, -2: a kernel larger than supported. */
int64_t mtlfw_subm_map(const int32_t *coords, int64_t n, const int64_t *shape /* D,H,W */, const int64_t *ksize,
                       int64_t *table, int64_t *table_t, int64_t plane_max, int64_t *offs, uint8_t *rows, int32_t *idx,
                       int nthreads) {
    const int64_t D = shape[0], H = shape[1], W = shape[2];
    const int64_t K = ksize[0] * ksize[1] * ksize[2];
    if (K > MAX_K) return -2;
    int64_t *keys = (int64_t *)malloc((n > 0 ? n : 1) * sizeof(int64_t));
    if (!keys) return -1;
    int sorted = 1, inside = 1;  /* inside: every site on the grid (the planes are written at the sites) */
    for (int64_t i = 0; i < n; ++i) {
        const int32_t *c = coords + 4 * i;
        keys[i] = (((int64_t)c[0] * D + c[1]) * H + c[2]) * W + c[3];
        if (i && keys[i] <= keys[i - 1]) sorted = 0;
        inside &= c[0] >= 0 && c[1] >= 0 && c[1] < D && c[2] >= 0 && c[2] < H && c[3] >= 0 && c[3] < W;
    }
    hmap_t h;
    int use_hash = !sorted;
    if (use_hash) {
        if (hmap_init(&h, n)) { free(keys); return -1; }
        for (int64_t i = 0; i < n; ++i) {
            uint64_t s = hslot(&h, keys[i]);
            while (h.keys[s] != -1 && h.keys[s] != keys[i]) s = (s + 1) & h.mask;
            h.keys[s] = keys[i]; h.vals[s] = i;
        }
    }
    if (nthreads < 1) nthreads = 1;
    if (n < 4096) nthreads = 1;
    const uint64_t plane_bytes = (uint64_t)ksize[0] * (uint64_t)(H + 2 * (ksize[1] / 2)) * (uint64_t)(W + 2 * (ksize[2] / 2)) * 4u;
    const int planes = !use_hash && inside && n > 0 && plane_bytes <= (uint64_t)(plane_max > 0 ? plane_max : 0) && n < INT32_MAX;
    subm_job_t jobs[64];
    plan_acc_t acc[64];
    if (nthreads > 64) nthreads = 64;
    const int64_t ntiles = (n + PT - 1) / PT;
    /* a row of scratch per thread, each on cache lines of its own (shared lines cost 4x the map) */
    const int64_t srow = (K + 7) / 8 * 8 + 8;
    int64_t *scratch = (int64_t *)aligned_alloc(64, (size_t)(nthreads * srow) * sizeof(int64_t));
    int fail = !scratch;
    for (int t = 0; t < nthreads; ++t) {  /* whole tiles a thread: the plan's groups are per tile */
        const int64_t j0 = ntiles * t / nthreads * PT, j1 = ntiles * (t + 1) / nthreads * PT;
        subm_job_t S = {coords, keys, n, D, H, W, ksize[0], ksize[1], ksize[2], table, table_t,
                        use_hash ? &h : NULL, j0 < n ? j0 : n, j1 < n ? j1 : n, planes, NULL,
                        scratch ? scratch + t * srow : NULL};
        if (offs) {
            if (plan_acc_init(&acc[t], K, offs, rows, idx, S.j0)) fail = 1;
            S.acc = &acc[t];
        }
        jobs[t] = S;
    }
    if (!fail) par_run(nthreads, subm_thread, jobs, sizeof(subm_job_t));
    int64_t pairs = 0;
    if (offs) {
        if (!fail) pairs = plan_acc_finish(acc, nthreads, ntiles, K);
        for (int t = 0; t < nthreads; ++t) plan_acc_free(&acc[t]);
    }
    free(scratch);
    if (use_hash) hmap_free(&h);
    free(keys);
    return fail ? -1 : pairs;
}

int mtlfw_subm_table(const int32_t *coords, int64_t n, const int64_t *shape, const int64_t *ksize, int64_t *table,
                     int64_t *table_t, int64_t plane_max, int nthreads) {
    return (int)mtlfw_subm_map(coords, n, shape, ksize, table, table_t, plane_max, NULL, NULL, NULL, nthreads);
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

/* After mtlfw_conv_table and sorting its keys: rank[id] = position of output id in key
 * order. Rewrites table_t in place (ids -> ranks, -1 -> m) and fills table (m, K) with the
 * input row per (output, offset), n = none (mtlfw_conv_fill). */
void mtlfw_conv_finish(int64_t *table_t, int64_t n, int64_t K, const int64_t *rank, int64_t m,
                       int64_t *table) {
    for (int64_t q = 0; q < n * K; ++q) table_t[q] = table_t[q] < 0 ? m : rank[table_t[q]];
    mtlfw_conv_fill(table_t, n, K, m, table, 1);
}

/* Strided conv map without a hash table or a sort: a bitmap over the output grid
 * (batch_size x OD x OH x OW bits) marks the outputs any input reaches; each output's id is
 * its rank among the marked bits (prefix popcounts per 64-bit word), so outputs come out
 * numbered in key order directly. Fills table_t (n, K) with output ranks, m = none;
 * out_keys (capacity n*K) with the sorted output keys; returns m, or -1 when memory cannot be
 * allocated (the caller falls back to the hash-table builder). Marking and ranking are split
 * over threads by input row (in whole tiles of MTLFW_PLAN_TILE rows): each thread marks a
 * bitmap of its own (plain ORs: an atomic OR per tap was most of the marking pass), OR-ed into
 * the first one after, or, where one bitmap per thread would take more than BM_PRIVATE_BYTES,
 * all mark one with atomic ORs. Each pass visits only the taps of a row that reach an output
 * (per axis the taps that divide exactly: 1-8 of a 3x3x3 stride-2 kernel's 27), the marking
 * pass writes nothing but bits, and the ranking pass writes each row of table_t once.
 *
 * With plans (mtlfw_conv_map_bitmap), the same passes also give both plans the native kernels
 * read the map through (gather_gemm.c's format, bit for bit what mtlfw_plan_build and
 * mtlfw_plan_from_transposed make of table_t), so no pass over table_t is needed for them:
 *   - the transposed plan (the table_t direction: inverse conv, input gradient): pairs grouped
 *     by tile of input rows and offset, collected per tile while ranking;
 *   - the forward plan (the table direction): pairs grouped by tile of output rows and
 *     offset, rows ascending, counted while ranking and scattered in a third pass. Read down
 *     the inputs, an offset's outputs grow with the input row wherever the inputs are sorted
 *     (the voxelizer's and every strided map's are); that is checked, and where it fails
 *     info[1] is 0 and the forward plan is left to the caller;
 * and, where out_coords is given (capacity n*K rows), the outputs' (batch, z, y, x) rows. With
 * plans, table_t may be NULL: the plan kernels read nothing else (the map's 8 bytes per input
 * and offset are then neither written nor paged in). Per
 * row its taps are found once: the marking pass keeps them for the ranking pass.
 * The result does not depend on the thread count. */
/* the most memory one bitmap per thread may take (beyond it: one bitmap, atomic ORs) */
#define BM_PRIVATE_BYTES (64ull << 20)

typedef struct {
    const int32_t *coords; int64_t i0, i1, K, kz, ky, kx, OD, OH, OW;
    const int64_t *stride, *pad;
    int64_t *table_t; uint64_t *bits; const int64_t *base; int64_t m;
    int phase, atomic;  /* atomic: several threads mark the same bitmap */
    /* plans (NULL: none): the transposed plan, collected per input tile (plan_acc.h); the
     * forward plan's counts (then cursors) per group and first / last output per offset (the
     * order check), its rows / idx */
    plan_acc_t *acc;
    int64_t *f_cnt, *f_first, *f_last; uint8_t *f_rows; int32_t *f_idx; int bad;
    /* the marking pass's taps, for the ranking pass: per row their count, then key << 9 | offset */
    uint16_t *tap_n; int64_t *taps;
} bm_job_t;

/* The taps along one axis of input coordinate c that reach an output: tap[q] (in [0, k)) and its
 * output coordinate o[q] = (c + pad - tap) / stride, exact and inside [0, size); returns how many.
 * One division per axis and row: (q, r) = divmod(c + pad, stride) walked down tap by tap. */
static inline int bm_taps(int64_t c, int64_t pad, int64_t stride, int64_t size, int64_t k, int64_t *tap, int64_t *o) {
    int64_t v = c + pad;
    int64_t q = v < 0 ? 0 : stride == 1 ? v : stride == 2 ? v >> 1 : v / stride;  /* a 64-bit divide: ~40 cycles */
    int64_t r = v - q * stride;
    int cnt = 0;
    for (int64_t a = 0; a < k; ++a, --v) {
        if (v >= 0 && r == 0 && q < size) { tap[cnt] = a; o[cnt] = q; ++cnt; }
        if (--r < 0) { r += stride; --q; }
    }
    return cnt;
}

/* the valid taps of input row c: their offsets k[] and output keys key[]; returns how many */
static inline int bm_row(const bm_job_t *J, const int32_t *c, int64_t *kk, int64_t *key) {
    int64_t za[MAX_K], zo[MAX_K], yb[MAX_K], yo[MAX_K], xd[MAX_K], xo[MAX_K];
    const int nz = bm_taps(c[1], J->pad[0], J->stride[0], J->OD, J->kz, za, zo);
    if (!nz) return 0;
    const int ny = bm_taps(c[2], J->pad[1], J->stride[1], J->OH, J->ky, yb, yo);
    if (!ny) return 0;
    const int nx = bm_taps(c[3], J->pad[2], J->stride[2], J->OW, J->kx, xd, xo);
    int cnt = 0;
    for (int a = 0; a < nz; ++a)
        for (int b = 0; b < ny; ++b) {
            const int64_t row = ((c[0] * J->OD + zo[a]) * J->OH + yo[b]) * J->OW, k0 = (za[a] * J->ky + yb[b]) * J->kx;
            for (int d = 0; d < nx; ++d) { kk[cnt] = k0 + xd[d]; key[cnt] = row + xo[d]; ++cnt; }
        }
    return cnt;
}

static void bm_mark(const bm_job_t *J) {
    int64_t kk[MAX_K], key[MAX_K];
    int64_t *tp = J->taps;
    for (int64_t i = J->i0; i < J->i1; ++i) {
        const int cnt = bm_row(J, J->coords + 4 * i, kk, key);
        J->tap_n[i - J->i0] = (uint16_t)cnt;
        for (int q = 0; q < cnt; ++q) *tp++ = key[q] << 9 | kk[q];
        for (int q = 0; q < cnt; ++q) {
            if (J->atomic) __atomic_fetch_or(&J->bits[key[q] >> 6], 1ull << (key[q] & 63), __ATOMIC_RELAXED);
            else J->bits[key[q] >> 6] |= 1ull << (key[q] & 63);
        }
    }
}

static inline int64_t bm_rank_of(const bm_job_t *J, int64_t key) {
    const uint64_t below = J->bits[key >> 6] & ((1ull << (key & 63)) - 1);
    return J->base[key >> 6] + __builtin_popcountll(below);
}

static void bm_rank(bm_job_t *J) {
    const int64_t K = J->K, m = J->m;
    int64_t kk[MAX_K], key[MAX_K];
    plan_acc_t *A = J->acc;
    if (A)
        for (int64_t k = 0; k < K; ++k) { J->f_first[k] = -1; J->f_last[k] = -1; }
    const int64_t *tp = J->taps;
    for (int64_t i = J->i0; i < J->i1; ++i) {
        int64_t *t = J->table_t ? J->table_t + i * K : NULL;  /* NULL: the plans alone */
        if (t)
            for (int64_t k = 0; k < K; ++k) t[k] = m;
        const int cnt = J->tap_n[i - J->i0];  /* the taps the marking pass found */
        for (int q = 0; q < cnt; ++q, ++tp) { kk[q] = *tp & 511; key[q] = *tp >> 9; }
        if (!A) {
            for (int q = 0; q < cnt; ++q) t[kk[q]] = bm_rank_of(J, key[q]);
            continue;
        }
        for (int q = 0; q < cnt; ++q) {  /* a row has one pair per offset at most: any order of its taps */
            const int64_t k = kk[q], r = bm_rank_of(J, key[q]);
            if (t) t[k] = r;
            plan_acc_push(A, i, k, r);
            if (r <= J->f_last[k]) J->bad = 1;
            if (J->f_first[k] < 0) J->f_first[k] = r;
            J->f_last[k] = r;
            ++J->f_cnt[(r / PT) * K + k];
        }
        if (i % PT == PT - 1 || i + 1 == J->i1) plan_acc_flush(A, i / PT, K);  /* the end of an input tile */
    }
}

/* the forward plan's pairs scattered: f_cnt holds this thread's cursor per group. The pairs are
 * read from the transposed plan's groups of the thread's input tiles, a stream of 5 bytes a pair
 * (reading them back from table_t was a cache miss a pair, most of this pass); per offset they
 * come in ascending input row, the order the forward groups list them in. */
static void bm_scatter(const bm_job_t *J) {
    const int64_t K = J->K;
    const plan_acc_t *A = J->acc;
    for (int64_t tile = J->i0 / PT; tile * PT < J->i1; ++tile)
        for (int64_t k = 0; k < K; ++k) {
            const int64_t g = tile * K + k, s = A->offs[g], e = A->offs[g + 1];
            for (int64_t q = s; q < e; ++q) {
                const int64_t r = A->idx[q], at = J->f_cnt[(r / PT) * K + k]++;
                J->f_rows[at] = (uint8_t)(r % PT);
                J->f_idx[at] = (int32_t)(tile * PT + A->rows[q]);
            }
        }
}

static void *bm_thread(void *p) {
    bm_job_t *J = (bm_job_t *)p;
    if (J->phase == 0) bm_mark(J);
    else if (J->phase == 1) bm_rank(J);
    else bm_scatter(J);
    return NULL;
}

static void bm_run(bm_job_t *jobs, int nthreads) { par_run(nthreads, bm_thread, jobs, sizeof(bm_job_t)); }

int64_t mtlfw_conv_map_bitmap(const int32_t *coords, int64_t n, int64_t batch_size, const int64_t *out_shape,
                              const int64_t *ksize, const int64_t *stride, const int64_t *pad, int64_t *table_t,
                              int64_t *out_keys, int64_t *t_offs, uint8_t *t_rows, int32_t *t_idx, int64_t *f_offs,
                              uint8_t *f_rows, int32_t *f_idx, int64_t *info, int32_t *out_coords, int nthreads) {
    const int64_t OD = out_shape[0], OH = out_shape[1], OW = out_shape[2];
    const int64_t K = ksize[0] * ksize[1] * ksize[2];
    const int64_t cells = batch_size * OD * OH * OW, words = (cells + 63) / 64;
    const int plans = t_offs != NULL;
    if (ksize[0] > MAX_K || ksize[1] > MAX_K || ksize[2] > MAX_K || K > MAX_K) return -1;  /* per-row tap buffers */
    if (nthreads < 1) nthreads = 1;
    if (nthreads > 64) nthreads = 64;
    if (n < 4096) nthreads = 1;
    const int64_t wcap = words > 0 ? words : 1, itiles = (n + PT - 1) / PT;
    const int private_maps = nthreads > 1 && (uint64_t)wcap * 8u * (uint64_t)nthreads <= BM_PRIVATE_BYTES;
    const int nmaps = private_maps ? nthreads : 1;
    uint64_t *bits = (uint64_t *)calloc((size_t)(wcap * nmaps), sizeof(uint64_t));
    int64_t *base = (int64_t *)malloc((size_t)(words + 1) * sizeof(int64_t));
    if (!bits || !base) { free(bits); free(base); return -1; }
    /* the taps kept between the passes, key << 9 | offset in one int64: K <= MAX_K < 512, and the
     * keys are below 2^54 wherever the bitmap (one bit a key) could be allocated */
    int64_t *taps = (int64_t *)malloc((size_t)(n > 0 ? n * K : 1) * sizeof(int64_t));
    uint16_t *tap_n = (uint16_t *)malloc((size_t)(n > 0 ? n : 1) * sizeof(uint16_t));
    if (!taps || !tap_n) { free(taps); free(tap_n); free(bits); free(base); return -1; }
    bm_job_t jobs[64];
    for (int t = 0; t < nthreads; ++t) {
        int64_t i0 = itiles * t / nthreads * PT, i1 = itiles * (t + 1) / nthreads * PT;  /* whole input tiles */
        bm_job_t J = {coords, i0 < n ? i0 : n, i1 < n ? i1 : n, K, ksize[0], ksize[1], ksize[2], OD, OH, OW,
                      stride, pad, table_t, private_maps ? bits + t * wcap : bits, base, 0, 0,
                      nthreads > 1 && !private_maps,
                      NULL, NULL, NULL, NULL, NULL, NULL, 0,
                      tap_n + (i0 < n ? i0 : n), taps + (i0 < n ? i0 : n) * K};
        jobs[t] = J;
    }
    bm_run(jobs, nthreads);
    for (int t = 1; t < nmaps; ++t) {
        const uint64_t *b = bits + t * wcap;
        for (int64_t w = 0; w < words; ++w) bits[w] |= b[w];
    }
    int64_t m = 0;
    for (int64_t w = 0; w < words; ++w) {
        base[w] = m;
        for (uint64_t v = bits[w]; v; v &= v - 1) out_keys[m++] = w * 64 + __builtin_ctzll(v);
    }
    base[words] = m;
    if (out_coords) mtlfw_keys_to_coords(out_keys, m, OD, OH, OW, out_coords);
    const int64_t groups = (m + PT - 1) / PT * K;
    int64_t *mem = NULL;
    plan_acc_t acc[64];
    int fail = 0;
    if (plans) {
        mem = (int64_t *)calloc((size_t)nthreads * (size_t)(groups + 2 * K + 1), sizeof(int64_t));
        fail = !mem;
    }
    for (int t = 0; t < nthreads; ++t) {
        bm_job_t *J = &jobs[t];
        J->bits = bits; J->phase = 1; J->m = m;
        if (plans) {
            if (plan_acc_init(&acc[t], K, t_offs, t_rows, t_idx, J->i0)) fail = 1;
            J->acc = &acc[t];
            if (mem) {
                int64_t *b = mem + (size_t)t * (size_t)(groups + 2 * K + 1);
                J->f_cnt = b; J->f_first = b + groups; J->f_last = b + groups + K;
            }
            J->f_rows = f_rows; J->f_idx = f_idx;
        }
    }
    if (!fail) bm_run(jobs, nthreads);
    free(bits); free(base); free(taps); free(tap_n);
    if (!plans) return m;
    if (!fail) {
        info[0] = plan_acc_finish(acc, nthreads, itiles, K);  /* the transposed plan's pairs */
        int bad = 0;
        int64_t *first[64], *last[64], *cnt[64];
        for (int t = 0; t < nthreads; ++t) {
            bad |= jobs[t].bad;
            first[t] = jobs[t].f_first; last[t] = jobs[t].f_last; cnt[t] = jobs[t].f_cnt;
        }
        info[1] = !bad && plan_threads_in_order(nthreads, first, last, K);
        if (info[1]) {  /* the forward plan: cursors per (group, thread), then the scatter */
            plan_counts_to_cursors(nthreads, cnt, groups, f_offs);
            for (int t = 0; t < nthreads; ++t) jobs[t].phase = 2;
            bm_run(jobs, nthreads);
        }
    }
    for (int t = 0; t < nthreads && plans; ++t) plan_acc_free(&acc[t]);
    free(mem);
    return fail ? -1 : m;
}

int64_t mtlfw_conv_table_bitmap(const int32_t *coords, int64_t n, int64_t batch_size, const int64_t *out_shape,
                                const int64_t *ksize, const int64_t *stride, const int64_t *pad, int64_t *table_t,
                                int64_t *out_keys, int nthreads) {
    return mtlfw_conv_map_bitmap(coords, n, batch_size, out_shape, ksize, stride, pad, table_t, out_keys, NULL, NULL,
                                 NULL, NULL, NULL, NULL, NULL, NULL, nthreads);
}

/* table (m, K): the input row per (output, offset), n = none, from a ranked table_t; split
 * over threads in two passes (the none-fill by output rows, then the scatter by input rows:
 * every (output, offset) slot is written by one input at most, so no two threads meet). */
typedef struct { const int64_t *table_t; int64_t n, K, m; int64_t *table; int64_t a0, a1; int phase; } fill_job_t;

static void *fill_thread(void *p) {
    const fill_job_t *F = (const fill_job_t *)p;
    if (F->phase == 0) {
        for (int64_t q = F->a0 * F->K; q < F->a1 * F->K; ++q) F->table[q] = F->n;
        return NULL;
    }
    for (int64_t i = F->a0; i < F->a1; ++i)
        for (int64_t k = 0; k < F->K; ++k) {
            const int64_t r = F->table_t[i * F->K + k];
            if (r < F->m) F->table[r * F->K + k] = i;
        }
    return NULL;
}

void mtlfw_conv_fill(const int64_t *table_t, int64_t n, int64_t K, int64_t m, int64_t *table, int nthreads) {
    if (nthreads < 1) nthreads = 1;
    if (nthreads > 64) nthreads = 64;
    if (n < 4096) nthreads = 1;
    fill_job_t jobs[64];
    for (int phase = 0; phase < 2; ++phase) {
        const int64_t rows = phase == 0 ? m : n;
        for (int t = 0; t < nthreads; ++t) {
            fill_job_t F = {table_t, n, K, m, table, rows * t / nthreads, rows * (t + 1) / nthreads, phase};
            jobs[t] = F;
        }
        par_run(nthreads, fill_thread, jobs, sizeof(fill_job_t));
    }
}

/* (batch, z, y, x) int32 rows of row-major keys on a (batch, D, H, W) grid (keys >= 0) */
void mtlfw_keys_to_coords(const int64_t *keys, int64_t m, int64_t D, int64_t H, int64_t W, int32_t *out) {
    for (int64_t q = 0; q < m; ++q) {
        int64_t r = keys[q];
        const int64_t x = r % W; r /= W;
        const int64_t y = r % H; r /= H;
        const int64_t z = r % D;
        out[4 * q] = (int32_t)(r / D); out[4 * q + 1] = (int32_t)z; out[4 * q + 2] = (int32_t)y; out[4 * q + 3] = (int32_t)x;
    }
}

/* Mean voxelization, bit for bit the rule of mtlfw/ops/voxelize.py's torch path, in one pass
 * over the points with a hash table instead of a sort of all of them. A point is in range when
 * floor((p - lo) / vs) (float32, as torch computes it) lies in [0, grid) on every axis, its
 * key ((b * D + z) * H + y) * W + x. Voxels are created in input order; with max_vox > 0 a
 * frame's voxels after its first max_vox are dropped (the cells whose first point comes
 * earliest are kept), with max_pts > 0 a voxel's points after its first max_pts are. Kept
 * voxels are numbered in key order (an LSD radix sort of their keys); features are the
 * float32 sums of their points in input order divided by the count, as torch's index_add_
 * and division give them. Outputs (capacity n rows each): keys_out, feats (n x C), counts,
 * p2v (n: the voxel row of each point or -1). Returns the voxel count, or -1 when memory
 * could not be allocated. */
/* cnt: 65536 counters of the caller's (not on the stack: the caller may be a thread with a small one) */
static void radix_sort_pairs(int64_t *key, int64_t *val, int64_t *tk, int64_t *tv, int64_t m, int64_t maxkey, size_t *cnt) {
    for (int shift = 0; shift < 63 && (maxkey >> shift) > 0; shift += 16) {
        memset(cnt, 0, 65536 * sizeof(size_t));
        for (int64_t q = 0; q < m; ++q) ++cnt[(key[q] >> shift) & 0xffff];
        size_t sum = 0;
        for (int d = 0; d < 65536; ++d) { const size_t c = cnt[d]; cnt[d] = sum; sum += c; }
        for (int64_t q = 0; q < m; ++q) {
            const size_t o = cnt[(key[q] >> shift) & 0xffff]++;
            tk[o] = key[q]; tv[o] = val[q];
        }
        memcpy(key, tk, (size_t)m * sizeof(int64_t));
        memcpy(val, tv, (size_t)m * sizeof(int64_t));
    }
}

int64_t mtlfw_voxelize(const float *pts, int64_t n, int64_t C, const int64_t *bidx, const float *lo, const float *vs,
                       const int64_t *grid /* x, y, z cells */, int64_t B, int64_t max_pts, int64_t max_vox,
                       int64_t *keys_out, float *feats, int32_t *counts_out, int64_t *p2v) {
    const int64_t W = grid[0], H = grid[1], D = grid[2];
    hmap_t h;
    if (hmap_init(&h, n + 16)) return -1;
    int64_t *vkey = (int64_t *)malloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *vcnt = (int64_t *)calloc((size_t)(n + 1), sizeof(int64_t));
    int64_t *fcnt = (int64_t *)calloc((size_t)(B + 1), sizeof(int64_t));
    int64_t *tk = (int64_t *)malloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *tv = (int64_t *)malloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *rank = (int64_t *)malloc((size_t)(n + 1) * sizeof(int64_t));
    int64_t *kv = (int64_t *)malloc((size_t)(n + 1) * sizeof(int64_t));
    size_t *digits = (size_t *)malloc(65536 * sizeof(size_t));
    if (!vkey || !vcnt || !fcnt || !tk || !tv || !rank || !kv || !digits) {
        hmap_free(&h); free(vkey); free(vcnt); free(fcnt); free(tk); free(tv); free(rank); free(kv); free(digits);
        return -1;
    }
    int64_t nv = 0;
    for (int64_t i = 0; i < n; ++i) {
        const float *p = pts + i * C;
        const float fx = floorf((p[0] - lo[0]) / vs[0]), fy = floorf((p[1] - lo[1]) / vs[1]);
        const float fz = floorf((p[2] - lo[2]) / vs[2]);
        const int64_t b = bidx[i];
        /* NaN fails every comparison; +-inf fails the bounds */
        if (!(fx >= 0.f && fx < (float)W && fy >= 0.f && fy < (float)H && fz >= 0.f && fz < (float)D) ||
            b < 0 || b >= B) { p2v[i] = -1; continue; }
        const int64_t key = ((b * D + (int64_t)fz) * H + (int64_t)fy) * W + (int64_t)fx;
        const int64_t before = nv;
        const int64_t v = hmap_get_or_add(&h, key, &nv);
        if (v < 0) { nv = -1; break; }
        if (nv != before) {  /* a new cell: kept while its frame has room */
            vkey[v] = key;
            if (max_vox > 0 && fcnt[b] >= max_vox) vcnt[v] = -1;
            else ++fcnt[b];
        }
        if (vcnt[v] < 0 || (max_pts > 0 && vcnt[v] >= max_pts)) { p2v[i] = -1; continue; }
        ++vcnt[v];
        p2v[i] = v;
    }
    int64_t m = 0;
    if (nv >= 0) {
        for (int64_t v = 0; v < nv; ++v)
            if (vcnt[v] >= 0) { keys_out[m] = vkey[v]; kv[m] = v; ++m; }
        radix_sort_pairs(keys_out, kv, tk, tv, m, B * D * H * W, digits);
        for (int64_t q = 0; q < m; ++q) rank[kv[q]] = q;
        memset(feats, 0, (size_t)(m * C) * sizeof(float));
        memset(counts_out, 0, (size_t)m * sizeof(int32_t));
        for (int64_t i = 0; i < n; ++i) {
            if (p2v[i] < 0) continue;
            const int64_t o = rank[p2v[i]];
            p2v[i] = o;
            float *f = feats + o * C;
            const float *p = pts + i * C;
            for (int64_t c = 0; c < C; ++c) f[c] += p[c];
            ++counts_out[o];
        }
        for (int64_t o = 0; o < m; ++o) {
            const float cnt = (float)counts_out[o];
            for (int64_t c = 0; c < C; ++c) feats[o * C + c] /= cnt;
        }
    }
    hmap_free(&h); free(vkey); free(vcnt); free(fcnt); free(tk); free(tv); free(rank); free(kv); free(digits);
    return nv < 0 ? -1 : m;
}
