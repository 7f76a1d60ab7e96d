/* The splat field's point query: the compiled path of splat/field.py's SplatField.query (same definitions), built
 * by kernels/__init__.py and called through ctypes.
 *
 * The Gaussians are listed in a hierarchy of L uniform grids. Level l has cells of edge cell[l], dims[3l .. 3l+2]
 * cells a side, and its (cell key, Gaussian) pairs sorted by key in keys / members[offset[l] .. offset[l+1]). A
 * point meets the Gaussians listed in its own cell on every level. Per Gaussian g:
 *   geom[10g ..]   = mean (3), the upper triangle of its precision with off-diagonals doubled (xx, 2xy, 2xz, yy,
 *                    2yz, zz), the squared Mahalanobis cutoff d2max;
 *   values[5g ..]  = peak density, fruit probability, rgb (3).
 * acc (M, 5) gets, per point, sum w, sum w * fruit, sum w * rgb with w = peak * exp(-d2 / 2) over the Gaussians
 * with d2 <= d2max. Each point's sums are its own, in a fixed order, so threads never share a write and the
 * result does not depend on the schedule. Everything is float64.
 */
#include <math.h>
#include <stdint.h>

/* first index in keys[lo, hi) whose key is >= key (right = 0) or > key (right = 1) */
static inline int64_t bound(const int64_t *keys, int64_t lo, int64_t hi, int64_t key, int right) {
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (keys[mid] < key || (right && keys[mid] == key)) lo = mid + 1;
        else hi = mid;
    }
    return lo;
}

/* the key of p's cell on a level, or -1 where p lies outside that level's grid */
static inline int64_t cell_key(const double *p, const double *lo, double cell, const int64_t *dims) {
    int64_t c[3];
    for (int a = 0; a < 3; a++) {
        c[a] = (int64_t)floor((p[a] - lo[a]) / cell);
        if (c[a] < 0 || c[a] >= dims[a]) return -1;
    }
    return (c[0] * dims[1] + c[1]) * dims[2] + c[2];
}

void fs_field_query(int64_t M, const double *points, int64_t L, const double *cell, const int64_t *dims,
                    const int64_t *offset, const int64_t *keys, const int64_t *members, const double *lo,
                    const double *geom, const double *values, double *acc, int n_threads) {
#pragma omp parallel for schedule(dynamic, 256) num_threads(n_threads)
    for (int64_t m = 0; m < M; m++) {
        const double *p = points + 3 * m;
        double s[5] = {0.0, 0.0, 0.0, 0.0, 0.0};
        for (int64_t l = 0; l < L; l++) {
            int64_t key = cell_key(p, lo, cell[l], dims + 3 * l);
            if (key < 0) continue;
            int64_t a = bound(keys, offset[l], offset[l + 1], key, 0);
            int64_t b = bound(keys, a, offset[l + 1], key, 1);
            for (int64_t i = a; i < b; i++) {
                const double *gm = geom + 10 * members[i];
                double dx = p[0] - gm[0], dy = p[1] - gm[1], dz = p[2] - gm[2];
                double m2 = dx * (gm[3] * dx + gm[4] * dy + gm[5] * dz) + dy * (gm[6] * dy + gm[7] * dz)
                            + gm[8] * dz * dz;
                if (m2 > gm[9]) continue;
                const double *v = values + 5 * members[i];
                double w = v[0] * exp(-0.5 * m2);
                s[0] += w;
                for (int c = 1; c < 5; c++) s[c] += w * v[c];
            }
        }
        for (int c = 0; c < 5; c++) acc[5 * m + c] = s[c];
    }
}

/* near[m] = 1 where point m's cell lists a Gaussian on some level (SplatField.fruit_support), else 0 */
void fs_field_support(int64_t M, const double *points, int64_t L, const double *cell, const int64_t *dims,
                      const int64_t *offset, const int64_t *keys, const double *lo, uint8_t *near, int n_threads) {
#pragma omp parallel for schedule(static) num_threads(n_threads)
    for (int64_t m = 0; m < M; m++) {
        const double *p = points + 3 * m;
        uint8_t hit = 0;
        for (int64_t l = 0; l < L && !hit; l++) {
            int64_t key = cell_key(p, lo, cell[l], dims + 3 * l);
            if (key < 0) continue;
            int64_t a = bound(keys, offset[l], offset[l + 1], key, 0);
            hit = a < offset[l + 1] && keys[a] == key;
        }
        near[m] = hit;
    }
}
