/* Trilinear lookup in a dense float32 grid, forward and backward: the compiled path of nerf/grid.py's DenseGrid
 * (same definitions, same float32 arithmetic), built by kernels/__init__.py and called through ctypes.
 *
 * table (res^3, C): vertex (i, j, k) at row (i * res + j) * res + k; points (M, 3) in [-1, 1]^3, the grid's corner
 * vertices at ±1; out (M, C). The backward adds each point's gradient into g_table (res^3, C), which the caller
 * zeroes. Neighbouring points share vertices, so threads cannot add in point order without atomics that cost more
 * than the add; instead the points are bucketed by their cell's first index i, and a cell at i writes only the
 * vertex slabs i and i + 1: all cells with even i are added in parallel (no two touch one slab), then all with odd i.
 * Within a bucket the points keep their order, so every vertex sums its terms in one order whatever the threads.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>

/* a coordinate in [-1, 1] (clamped) -> its cell's index in [0, r - 2] and the offset in the cell */
static inline int64_t cell(float p, int64_t r, float *f) {
    float x = p < -1.0f ? -1.0f : (p > 1.0f ? 1.0f : p);
    x = (x + 1.0f) * 0.5f * (float)(r - 1);
    float base = floorf(x);
    if (base > (float)(r - 2)) base = (float)(r - 2);
    if (base < 0.0f) base = 0.0f;
    *f = x - base;
    return (int64_t)base;
}

static inline void corners(const float *p, int64_t r, int64_t idx[8], float w[8]) {
    int64_t b[3];
    float f[3];
    for (int a = 0; a < 3; a++) b[a] = cell(p[a], r, &f[a]);
    int n = 0;
    for (int dx = 0; dx < 2; dx++)
        for (int dy = 0; dy < 2; dy++)
            for (int dz = 0; dz < 2; dz++, n++) {
                idx[n] = ((b[0] + dx) * r + b[1] + dy) * r + b[2] + dz;
                w[n] = (dx ? f[0] : 1.0f - f[0]) * (dy ? f[1] : 1.0f - f[1]) * (dz ? f[2] : 1.0f - f[2]);
            }
}

void fs_grid_forward(int64_t M, int64_t res, int64_t C, const float *points, const float *table, float *out,
                     int n_threads) {
#pragma omp parallel for schedule(static) num_threads(n_threads)
    for (int64_t m = 0; m < M; m++) {
        int64_t idx[8];
        float w[8];
        corners(points + 3 * m, res, idx, w);
        float *o = out + C * m;
        for (int64_t c = 0; c < C; c++) o[c] = 0.0f;
        for (int n = 0; n < 8; n++) {
            const float *t = table + C * idx[n];
            for (int64_t c = 0; c < C; c++) o[c] += w[n] * t[c];
        }
    }
}

static void add_point(int64_t m, int64_t res, int64_t C, const float *points, const float *g_out, float *g_table) {
    int64_t idx[8];
    float w[8];
    corners(points + 3 * m, res, idx, w);
    const float *g = g_out + C * m;
    for (int n = 0; n < 8; n++) {
        float *t = g_table + C * idx[n];
        for (int64_t c = 0; c < C; c++) t[c] += w[n] * g[c];
    }
}

void fs_grid_backward(int64_t M, int64_t res, int64_t C, const float *points, const float *g_out, float *g_table,
                      int n_threads) {
    int64_t cells = res - 1;
    int64_t *start = calloc((size_t)cells + 1, sizeof(int64_t));
    int64_t *order = malloc((size_t)(M > 0 ? M : 1) * sizeof(int64_t));
    int32_t *slab = malloc((size_t)(M > 0 ? M : 1) * sizeof(int32_t));
    if (!start || !order || !slab) { /* no memory for the buckets: one thread, in point order */
        free(start), free(order), free(slab);
        for (int64_t m = 0; m < M; m++) add_point(m, res, C, points, g_out, g_table);
        return;
    }
    float f;
    for (int64_t m = 0; m < M; m++) {
        slab[m] = (int32_t)cell(points[3 * m], res, &f);
        start[slab[m] + 1]++;
    }
    for (int64_t i = 0; i < cells; i++) start[i + 1] += start[i];
    for (int64_t m = 0; m < M; m++) order[start[slab[m]]++] = m;  /* start[i] now ends bucket i */
    for (int64_t i = cells; i > 0; i--) start[i] = start[i - 1];
    start[0] = 0;
    for (int parity = 0; parity < 2; parity++) {
#pragma omp parallel for schedule(dynamic, 1) num_threads(n_threads)
        for (int64_t i = parity; i < cells; i += 2)
            for (int64_t k = start[i]; k < start[i + 1]; k++) add_point(order[k], res, C, points, g_out, g_table);
    }
    free(start), free(order), free(slab);
}
