/* flatwm's fused CPU kernel: LayerNorm over the last axis followed by Mish, forward and backward,
 * one pass over each row (see cpu_kernels.py for why and how it is built and checked).
 *
 * Mish(h) = h t with t = tanh(softplus(h)) = n / (n + 2), n = e (e + 2), e = exp(h): one
 * exponential. e is taken at h clamped to [-87, 20]: above 20, t is 1 in float32; below -87, h t
 * is below float32's smallest normal. A NaN passes through the clamp (both tests are false).
 *
 * No -ffast-math: the row sums are vectorised through explicit simd reductions, and NaN and
 * infinity keep their IEEE meaning, so a diverging run still shows NaN downstream.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#ifdef _OPENMP
#include <omp.h>
#endif

/* Rows are split across OpenMP threads (torch's own runtime, see cpu_kernels.py) from this many
 * elements on; below it one thread is faster than waking the others. */
#define PARALLEL_MIN 32768

/* exp(x) for x in [-87, 20]: 2^k p(r), k = round(x / ln 2), r = x - k ln 2 (ln 2 split in two
 * for exact reduction), p a degree-7 polynomial for exp on [-ln2/2, ln2/2]; within 2 ulp.
 * Written without branches or calls so that the loops around it vectorise. */
static inline float exp_reduced(float x) {
    float k = __builtin_rintf(x * 1.44269504088896341f);
    float r = x - k * 0.693145751953125f;
    r = r - k * 1.42860676533018704e-06f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits = ((int32_t)k + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

static inline float clamp_exp_arg(float h) { return h > 20.f ? 20.f : (h < -87.f ? -87.f : h); }

/* y = Mish(LayerNorm(x + c) w + b) for each of `rows` rows of `cols` (c: the preceding Linear
 * layer's bias, added here rather than in a pass of its own). When xhat is not NULL the
 * normalised rows and 1 / std are stored for the backward. */
void ln_mish_forward(const float* x, const float* c, const float* w, const float* b, float* y, float* xhat,
                     float* rstd, int64_t rows, int64_t cols, float eps) {
#pragma omp parallel for schedule(static) if (rows * cols >= PARALLEL_MIN)
    for (int64_t i = 0; i < rows; ++i) {
        const float* xr = x + i * cols;
        float* yr = y + i * cols;
        float s = 0.f;
#pragma omp simd reduction(+ : s)
        for (int64_t j = 0; j < cols; ++j) s += xr[j] + c[j];
        float mean = s / (float)cols;
        float v = 0.f;
#pragma omp simd reduction(+ : v)
        for (int64_t j = 0; j < cols; ++j) {
            float d = xr[j] + c[j] - mean;
            v += d * d;
        }
        float rs = 1.0f / sqrtf(v / (float)cols + eps);
        if (xhat) {
            float* hr = xhat + i * cols;
            rstd[i] = rs;
#pragma omp simd
            for (int64_t j = 0; j < cols; ++j) hr[j] = (xr[j] + c[j] - mean) * rs;
        }
#pragma omp simd
        for (int64_t j = 0; j < cols; ++j) {
            float h = (xr[j] + c[j] - mean) * rs * w[j] + b[j];
            float e = exp_reduced(clamp_exp_arg(h));
            float n = e * (e + 2.f);
            yr[j] = h * (n / (n + 2.f));
        }
    }
}

/* Given dL/dy, dL/dx for each row, and dL/dw, dL/db, dL/dc summed over the rows into gw, gb, gc
 * (dL/dc is the sum of the rows of dL/dx: c is added to every row). Mish'(h) =
 * t + h sigmoid(h) (1 - t^2); the LayerNorm backward is rstd (g - mean(g) - xhat mean(g xhat))
 * with g = dL/dxhat = dL/dh w. Each thread sums its rows' dL/dw, dL/db into a slice of its own,
 * added up afterwards in thread order: the same threads give the same sums, bit for bit.
 * Returns 0, or -1 if its scratch memory was refused. */
int ln_mish_backward(const float* gy, const float* xhat, const float* rstd, const float* w, const float* b,
                     float* gx, float* gw, float* gb, float* gc, int64_t rows, int64_t cols) {
    int parallel = rows * cols >= PARALLEL_MIN;
    int slots = 1;
#ifdef _OPENMP
    if (parallel) slots = omp_get_max_threads();
#endif
    /* per thread: one row of dL/dxhat, then its dL/dw, dL/db and dL/dc sums */
    float* scratch = calloc((size_t)slots * 4 * (size_t)cols, sizeof(float));
    if (scratch == NULL) return -1;
#pragma omp parallel num_threads(slots) if (parallel)
    {
        int me = 0;
#ifdef _OPENMP
        me = omp_get_thread_num();
#endif
        float* g = scratch + (size_t)me * 4 * (size_t)cols;
        float* tgw = g + cols;
        float* tgb = g + 2 * cols;
        float* tgc = g + 3 * cols;
#pragma omp for schedule(static)
        for (int64_t i = 0; i < rows; ++i) {
            const float* gyr = gy + i * cols;
            const float* hr = xhat + i * cols;
            float* gxr = gx + i * cols;
            float sg = 0.f, sgx = 0.f;
#pragma omp simd reduction(+ : sg, sgx)
            for (int64_t j = 0; j < cols; ++j) {
                float h = hr[j] * w[j] + b[j];
                float e = exp_reduced(clamp_exp_arg(h));
                float n = e * (e + 2.f);
                float t = n / (n + 2.f);
                float sig = e / (e + 1.f);
                float gh = gyr[j] * (t + h * sig * (1.f - t * t));
                tgw[j] += gh * hr[j];
                tgb[j] += gh;
                float gj = gh * w[j];
                g[j] = gj;
                sg += gj;
                sgx += gj * hr[j];
            }
            float mg = sg / (float)cols, mgx = sgx / (float)cols, rs = rstd[i];
#pragma omp simd
            for (int64_t j = 0; j < cols; ++j) {
                float gj = rs * (g[j] - mg - hr[j] * mgx);
                gxr[j] = gj;
                tgc[j] += gj;
            }
        }
    }
    for (int64_t j = 0; j < cols; ++j) {
        gw[j] = 0.f;
        gb[j] = 0.f;
        gc[j] = 0.f;
    }
    for (int s = 0; s < slots; ++s) {
        const float* part = scratch + (size_t)s * 4 * (size_t)cols;
        for (int64_t j = 0; j < cols; ++j) {
            gw[j] += part[cols + j];
            gb[j] += part[2 * cols + j];
            gc[j] += part[3 * cols + j];
        }
    }
    free(scratch);
    return 0;
}
