/* Front-to-back alpha compositing of depth-sorted rows per pixel block, forward and backward, in double.
 *
 * The compiled fast path of splat/rasterize.py's `_live_terms` + `_Composite` (same definitions), built by
 * kernels/__init__.py with the system C compiler and called through ctypes. A row is one (Gaussian, block) pair; blocks are
 * independent, so they run in parallel (OpenMP). Each pixel's alpha is evaluated from the Gaussian's mean and
 * conic directly, so rows that never reach a pixel cost no memory outside this file.
 *
 * Layouts (row-major, contiguous; V Gaussians, R rows, nb = nbx * nby blocks of P = B * B pixels, C channels):
 *   means2d (V, 2) pixels; conics (V, 3) (a, b, c); opacities (V,); feats (V, C)
 *   gauss   (R,)     the Gaussian of each row, rows sorted by block and front to back within a block
 *   start   (nb + 1) rows start[b] .. start[b+1]-1 belong to block b
 *   out     (C, P, nb) composited features, background included; pixel p of block b is (row p / B, column p % B)
 *   t_final (P, nb)    transmittance behind the last live row
 *   end     (P, nb)    one past the last live row of each pixel (start[b] when none): where the backward begins
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#ifdef _OPENMP
#include <omp.h>
#endif

typedef struct {
    double dx, dy, e;  /* pixel centre minus mean, and log alpha before the clamp */
} Term;

static inline Term term(const double *m, const double *q, double log_o, double px, double py) {
    Term t;
    t.dx = px - m[0];
    t.dy = py - m[1];
    t.e = log_o - 0.5 * (q[0] * t.dx * t.dx + 2.0 * q[1] * t.dx * t.dy + q[2] * t.dy * t.dy);
    return t;
}

/* Returns 0, or -1 where a thread's block buffers could not be had. The buffers are on the heap: their size
 * follows the block side and channel count a user configures, and the stack of an OpenMP thread is small. */
int fs_composite_forward(int64_t nbx, int64_t nby, int64_t B, int64_t C, const double *means2d,
                         const double *conics, const double *opacities, const double *feats, const int64_t *gauss,
                         const int64_t *start, const double *background, double alpha_min, double alpha_max,
                         double t_min, double *out, double *t_final, int64_t *end, int n_threads) {
    const int64_t nb = nbx * nby, P = B * B;
    const double log_alpha_min = log(alpha_min);
    int failed = 0;
    if (n_threads < 1) n_threads = 1;
#pragma omp parallel num_threads(n_threads) reduction(|| : failed)
    {
    double *T = malloc((size_t)P * sizeof(double)), *acc = malloc((size_t)(C * P) * sizeof(double));
    int64_t *last = malloc((size_t)P * sizeof(int64_t));
    const int ok = T && acc && last;
    if (!ok) failed = 1;
#pragma omp for schedule(dynamic, 16)
    for (int64_t b = 0; b < nb; b++) {
        if (!ok) continue;
        const double x0 = (double)((b % nbx) * B) + 0.5, y0 = (double)((b / nbx) * B) + 0.5;
        for (int64_t p = 0; p < P; p++) {
            T[p] = 1.0;
            last[p] = start[b];
        }
        for (int64_t i = 0; i < C * P; i++) acc[i] = 0.0;
        int64_t open = P;  /* pixels whose transmittance is still >= t_min */
        for (int64_t r = start[b]; r < start[b + 1] && open > 0; r++) {
            const int64_t g = gauss[r];
            const double *m = means2d + 2 * g, *q = conics + 3 * g, *f = feats + C * g, log_o = log(opacities[g]);
            for (int64_t p = 0; p < P; p++) {
                if (T[p] < t_min) continue;
                const Term t = term(m, q, log_o, x0 + (double)(p % B), y0 + (double)(p / B));
                if (t.e < log_alpha_min) continue;  /* alpha < alpha_min without calling exp */
                double a = exp(t.e);
                if (a > alpha_max) a = alpha_max;
                if (a < alpha_min) continue;
                const double w = a * T[p];
                for (int64_t c = 0; c < C; c++) acc[c * P + p] += w * f[c];
                T[p] *= 1.0 - a;
                last[p] = r + 1;
                if (T[p] < t_min) open--;
            }
        }
        for (int64_t p = 0; p < P; p++) {
            for (int64_t c = 0; c < C; c++) out[(c * P + p) * nb + b] = acc[c * P + p] + T[p] * background[c];
            t_final[p * nb + b] = T[p];
            end[p * nb + b] = last[p];
        }
    }
    free(T);
    free(acc);
    free(last);
    }
    return failed ? -1 : 0;
}

/* Gradients of the forward's outputs, walking each pixel's live rows back to front (the transmittance in front
 * of a row is the one behind it divided by 1 - alpha). Only the first n_geom channels pass gradients to alpha;
 * every channel's features get theirs. Outputs (overwritten): g_means2d (V, 2), g_conics (V, 3),
 * g_opacities (V,), g_feats (V, C). Each thread sums into its own copy, added up at the end, so the result does
 * not depend on which thread took which block. Returns 0, or -1 where the scratch memory could not be had. */
int fs_composite_backward(int64_t nbx, int64_t nby, int64_t B, int64_t C, int64_t n_geom, int64_t V,
                          const double *means2d, const double *conics, const double *opacities, const double *feats,
                          const int64_t *gauss, const int64_t *start, const double *background, double alpha_min,
                          double alpha_max, const double *t_final, const int64_t *end, const double *g_out,
                          const double *g_final, double *g_means2d, double *g_conics, double *g_opacities,
                          double *g_feats, int n_threads) {
    const int64_t nb = nbx * nby, P = B * B, K = 6 + C;  /* per Gaussian: mean x, y, conic a, b, c, opacity, feats */
    const double log_alpha_min = log(alpha_min);
    if (n_threads < 1) n_threads = 1;
    double *scratch = calloc((size_t)(n_threads * V * K), sizeof(double));
    if (!scratch) return -1;
    int failed = 0;
#pragma omp parallel num_threads(n_threads) reduction(|| : failed)
    {
#ifdef _OPENMP
        double *mine = scratch + (int64_t)omp_get_thread_num() * V * K;
#else
        double *mine = scratch;
#endif
        double *T = malloc((size_t)P * sizeof(double)), *behind = malloc((size_t)P * sizeof(double));
        double *g_pix = malloc((size_t)(C * P) * sizeof(double)), *g_row = malloc((size_t)K * sizeof(double));
        int64_t *stop = malloc((size_t)P * sizeof(int64_t));
        const int ok = T && behind && g_pix && g_row && stop;
        if (!ok) failed = 1;
#pragma omp for schedule(dynamic, 16)
        for (int64_t b = 0; b < nb; b++) {
            if (!ok) continue;
            const double x0 = (double)((b % nbx) * B) + 0.5, y0 = (double)((b / nbx) * B) + 0.5;
            int64_t last = start[b];
            for (int64_t p = 0; p < P; p++) {
                const int64_t pb = p * nb + b;
                double g_t = g_final ? g_final[pb] : 0.0;
                for (int64_t c = 0; c < C; c++) g_pix[c * P + p] = g_out[(c * P + p) * nb + b];
                for (int64_t c = 0; c < n_geom; c++) g_t += g_pix[c * P + p] * background[c];
                T[p] = t_final[pb];
                behind[p] = T[p] * g_t;  /* what the rows behind the current one and the background pass back */
                stop[p] = end[pb];
                if (stop[p] > last) last = stop[p];
            }
            /* rows outer, back to front, so each row's Gaussian is read once and its gradient summed in g_row */
            for (int64_t r = last - 1; r >= start[b]; r--) {
                const int64_t g = gauss[r];
                const double *m = means2d + 2 * g, *q = conics + 3 * g, *f = feats + C * g, log_o = log(opacities[g]);
                int touched = 0;
                for (int64_t k = 0; k < K; k++) g_row[k] = 0.0;
                for (int64_t p = 0; p < P; p++) {
                    if (r >= stop[p]) continue;
                    const Term t = term(m, q, log_o, x0 + (double)(p % B), y0 + (double)(p / B));
                    if (t.e < log_alpha_min) continue;
                    const double raw = exp(t.e);
                    const double a = raw > alpha_max ? alpha_max : raw;
                    if (a < alpha_min) continue;
                    const double keep = 1.0 / (1.0 - a);
                    T[p] *= keep;  /* now the transmittance in front of row r */
                    const double w = a * T[p];
                    double dot = 0.0;
                    for (int64_t c = 0; c < n_geom; c++) dot += g_pix[c * P + p] * f[c];
                    for (int64_t c = 0; c < C; c++) g_row[6 + c] += w * g_pix[c * P + p];
                    const double g_alpha = T[p] * dot - behind[p] * keep;
                    behind[p] += w * dot;
                    touched = 1;
                    if (raw < alpha_max) {
                        const double g_e = g_alpha * raw;  /* d alpha / d e = alpha below the clamp */
                        g_row[0] += g_e * (q[0] * t.dx + q[1] * t.dy);
                        g_row[1] += g_e * (q[1] * t.dx + q[2] * t.dy);
                        g_row[2] -= 0.5 * g_e * t.dx * t.dx;
                        g_row[3] -= g_e * t.dx * t.dy;
                        g_row[4] -= 0.5 * g_e * t.dy * t.dy;
                        g_row[5] += g_e;  /* d e / d opacity = 1 / opacity, applied once below */
                    }
                }
                if (touched) {
                    double *acc = mine + K * g;
                    g_row[5] /= opacities[g];
                    for (int64_t k = 0; k < K; k++) acc[k] += g_row[k];
                }
            }
        }
        free(T);
        free(behind);
        free(g_pix);
        free(stop);
#pragma omp barrier
        double *sum = g_row;  /* K doubles, reused */
#pragma omp for schedule(static)
        for (int64_t g = 0; g < V; g++) {
            if (!sum) continue;
            for (int64_t k = 0; k < K; k++) sum[k] = 0.0;
            for (int i = 0; i < n_threads; i++)
                for (int64_t k = 0; k < K; k++) sum[k] += scratch[((int64_t)i * V + g) * K + k];
            g_means2d[2 * g] = sum[0];
            g_means2d[2 * g + 1] = sum[1];
            for (int k = 0; k < 3; k++) g_conics[3 * g + k] = sum[2 + k];
            g_opacities[g] = sum[5];
            for (int64_t c = 0; c < C; c++) g_feats[C * g + c] = sum[6 + c];
        }
        free(g_row);
    }
    free(scratch);
    return failed ? -1 : 0;
}

/* Binning: V Gaussians in depth order (order[v] is the v-th nearest), each with its block rectangle
 * rect[v] = (bx0, bx1, by0, by1), inclusive -> every (Gaussian, block) row, sorted by block and front to back within
 * a block: a counting sort, O(rows), stable in depth. start (nb + 1) must be zero on entry; gauss and block hold
 * one entry per row. Returns 0, or -1 where the scratch memory could not be had. */
int fs_bin(int64_t V, int64_t nbx, int64_t nb, const int64_t *order, const int64_t *rect, int64_t *start,
           int64_t *gauss, int64_t *block) {
    for (int64_t v = 0; v < V; v++) {
        const int64_t *q = rect + 4 * v;
        for (int64_t by = q[2]; by <= q[3]; by++)
            for (int64_t bx = q[0]; bx <= q[1]; bx++) start[by * nbx + bx + 1]++;
    }
    for (int64_t b = 0; b < nb; b++) start[b + 1] += start[b];
    int64_t *next = malloc((size_t)(nb > 0 ? nb : 1) * sizeof(int64_t));
    if (!next) return -1;
    for (int64_t b = 0; b < nb; b++) next[b] = start[b];
    for (int64_t v = 0; v < V; v++) {
        const int64_t *q = rect + 4 * v;
        for (int64_t by = q[2]; by <= q[3]; by++)
            for (int64_t bx = q[0]; bx <= q[1]; bx++) {
                const int64_t b = by * nbx + bx, r = next[b]++;
                gauss[r] = order[v];
                block[r] = b;
            }
    }
    free(next);
    return 0;
}
