/* Trilinear lookup in a dense float32 grid, forward and backward: the compiled path of nerf/grid.py's DenseGrid
 * (same definitions, same float32 arithmetic), built by kernels/__init__.py and called through ctypes.
 *
 * table (res^3, C): vertex (i, j, k) at row (i * res + j) * res + k; points (M, 3) in [-1, 1]^3, the grid's corner
 * vertices at ±1; out (M, C). The backward adds each point's gradient into g_table (res^3, C), which the caller
 * zeroes; it runs on one thread, since neighbouring points share vertices and a float add cannot be split
 * between threads without atomics that cost more than the add.
 */
#include <math.h>
#include <stdint.h>

static inline void corners(const float *p, int64_t r, int64_t idx[8], float w[8]) {
    int64_t b[3];
    float f[3];
    for (int a = 0; a < 3; a++) {
        float x = p[a] < -1.0f ? -1.0f : (p[a] > 1.0f ? 1.0f : p[a]);
        x = (x + 1.0f) * 0.5f * (float)(r - 1);
        float base = floorf(x);
        if (base > (float)(r - 2)) base = (float)(r - 2);
        if (base < 0.0f) base = 0.0f;
        f[a] = x - base;
        b[a] = (int64_t)base;
    }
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

void fs_grid_backward(int64_t M, int64_t res, int64_t C, const float *points, const float *g_out, float *g_table) {
    for (int64_t m = 0; m < M; m++) {
        int64_t idx[8];
        float w[8];
        corners(points + 3 * m, res, idx, w);
        const float *g = g_out + C * m;
        for (int n = 0; n < 8; n++) {
            float *t = g_table + C * idx[n];
            for (int64_t c = 0; c < C; c++) t[c] += w[n] * g[c];
        }
    }
}
