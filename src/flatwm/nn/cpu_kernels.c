/* flatwm's fused CPU kernels: LayerNorm over the last axis followed by Mish (TD-MPC2's hidden
 * blocks) or by SimNorm (its latent blocks), forward and backward, one pass over each row (see
 * cpu_kernels.py for why and how they are built and checked).
 *
 * Mish(h) = h t with t = tanh(softplus(h)) = n / (n + 2), n = e (e + 2), e = exp(h): one
 * exponential. e is taken at h clamped to [-87, 20]: above 20, t is 1 in float32; below -87, h t
 * is below float32's smallest normal. The clamp turns a NaN into -87; y = h t is NaN through h.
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
 * k is rounded by adding and subtracting 1.5 * 2^23, which also leaves k in the low bits of the
 * sum's representation: two additions where a rounding, a conversion and an integer add took
 * four instructions. Written without branches or calls so that the loops around it vectorise. */
static inline float exp_reduced(float x) {
    float shifted = x * 1.44269504088896341f + 12582912.f;
    float k = shifted - 12582912.f;
    int32_t kbits;
    memcpy(&kbits, &shifted, sizeof kbits);
    float r = x - k * 0.693145751953125f;
    r = r - k * 1.42860676533018704e-06f;
    float p = 1.9875691500e-4f;
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * r * r + r + 1.0f;
    int32_t bits = (kbits - 0x4B400000 + 127) << 23;
    float scale;
    memcpy(&scale, &bits, sizeof scale);
    return p * scale;
}

/* h clamped to [-87, 20] by one max and one min (a NaN becomes -87: the callers' results stay
 * NaN through the factor h itself, or through the group flag of the SimNorm block). */
static inline float clamp_exp_arg(float h) {
    h = h > -87.f ? h : -87.f;
    return h < 20.f ? h : 20.f;
}

/* The mean of row i of x + c (c: the preceding Linear layer's bias, added here rather than in a
 * pass of its own) and 1 / its standard deviation, into *m and *rs, and also into mean[i] and
 * rstd[i] for the backward unless mean is NULL. */
static inline void row_stats(const float* xr, const float* c, int64_t cols, float eps, int64_t i, float* mean,
                             float* rstd, float* m, float* rs) {
    float s = 0.f;
#pragma omp simd reduction(+ : s)
    for (int64_t j = 0; j < cols; ++j) s += xr[j] + c[j];
    float mu = s / (float)cols;
    float v = 0.f;
#pragma omp simd reduction(+ : v)
    for (int64_t j = 0; j < cols; ++j) {
        float d = xr[j] + c[j] - mu;
        v += d * d;
    }
    float r = 1.0f / sqrtf(v / (float)cols + eps);
    *m = mu;
    *rs = r;
    if (mean) {
        mean[i] = mu;
        rstd[i] = r;
    }
}

/* Mish's divisions run in a pass of their own over a chunk of this many elements: in one loop
 * with the exponential before them, a core with 128-bit vector units (AMD znver1) took 2.5x as
 * long for the same instructions. Why is not pinned down: there a loop of divisions alone runs
 * at 0.5 ns per element, and the exponential's loop alone at 2. The results are the same. */
#define CHUNK 64

/* y = Mish(h), h = (x + c - m) rs w + b, for one row: h and n = e (e + 2) in a first pass over
 * each chunk, h n / (n + 2) in a second (the same operations as one pass, bit for bit). */
static inline void mish_row(const float* xr, const float* c, float m, float rs, const float* w, const float* b,
                            float* yr, int64_t cols) {
    float n[CHUNK];
    for (int64_t j0 = 0; j0 < cols; j0 += CHUNK) {
        int64_t len = cols - j0 < CHUNK ? cols - j0 : CHUNK;
#pragma omp simd
        for (int64_t j = 0; j < len; ++j) {
            float h = (xr[j0 + j] + c[j0 + j] - m) * rs * w[j0 + j] + b[j0 + j];
            float e = exp_reduced(clamp_exp_arg(h));
            yr[j0 + j] = h;
            n[j] = e * (e + 2.f);
        }
#pragma omp simd
        for (int64_t j = 0; j < len; ++j) yr[j0 + j] *= n[j] / (n[j] + 2.f);
    }
}

/* A softmax over each group of `dim` consecutive entries of the row y, in place, shifted by the
 * group's maximum as torch's softmax is. A NaN or an infinity in a group makes the whole group
 * NaN (through z, the sum of h * 0). */
static inline void group_softmax(float* yr, int64_t cols, int64_t dim) {
    for (int64_t g = 0; g < cols; g += dim) {
        float* hg = yr + g;
        float top = hg[0];
        for (int64_t k = 1; k < dim; ++k) top = hg[k] > top ? hg[k] : top;
        float s = 0.f, z = 0.f;
        for (int64_t k = 0; k < dim; ++k) {
            float d = hg[k] - top;
            z += hg[k] * 0.f;
            float e = exp_reduced(d > -87.f ? d : -87.f);
            hg[k] = e;
            s += e;
        }
        float inv = 1.f / (s + z);
        for (int64_t k = 0; k < dim; ++k) hg[k] *= inv;
    }
}

/* y = SimNorm(h), h = (x + c - m) rs w + b, for one row: a softmax over each group of `dim`
 * consecutive features (group_softmax). */
static inline void simnorm_row(const float* xr, const float* c, float m, float rs, const float* w, const float* b,
                               float* yr, int64_t cols, int64_t dim) {
#pragma omp simd
    for (int64_t j = 0; j < cols; ++j) yr[j] = (xr[j] + c[j] - m) * rs * w[j] + b[j];
    /* with the group size a constant the compiler unrolls and vectorises the groups: 8 is
     * TD-MPC2's, and 4x faster so */
    if (dim == 8)
        group_softmax(yr, cols, 8);
    else
        group_softmax(yr, cols, dim);
}

/* y = act(LayerNorm(x + c) w + b) for each of `rows` rows of `cols`, act Mish when dim is 0,
 * else SimNorm over groups of dim (dividing cols). When mean is not NULL the rows' means and
 * 1 / std are stored for the backward, which recomputes the normalised rows from x with the same
 * operations (bit for bit what the forward used): the forward writes y alone. */
void ln_act_forward(const float* x, const float* c, const float* w, const float* b, float* y, float* mean,
                    float* rstd, int64_t rows, int64_t cols, int64_t dim, float eps) {
#pragma omp parallel for schedule(static) if (rows * cols >= PARALLEL_MIN)
    for (int64_t i = 0; i < rows; ++i) {
        const float* xr = x + i * cols;
        float m, rs;
        row_stats(xr, c, cols, eps, i, mean, rstd, &m, &rs);
        if (dim == 0)
            mish_row(xr, c, m, rs, w, b, y + i * cols, cols);
        else
            simnorm_row(xr, c, m, rs, w, b, y + i * cols, cols, dim);
    }
}

/* Per-thread scratch of the backward passes: a normalised row, a row of dL/dh, and the thread's
 * sums of dL/dw, dL/db and dL/dc (dL/dc is the sum of the rows of dL/dx: c is added to every
 * row). Each thread sums its rows into a slice of its own, added up afterwards in thread order:
 * the same threads give the same sums, bit for bit. */
enum { XHAT, GH, GW, GB, GC, SLICES };

static inline void normalised_row(const float* xr, const float* c, float m, float rs, float* xh, int64_t cols) {
#pragma omp simd
    for (int64_t j = 0; j < cols; ++j) xh[j] = (xr[j] + c[j] - m) * rs;
}

/* The LayerNorm backward of one row given gh = dL/dh, h = xhat w + b: dL/dx = rstd (g - mean(g) -
 * xhat mean(g xhat)) with g = gh w, written to gxr; dL/dw, dL/db, dL/dc added to the thread's sums. */
static inline void layer_norm_backward_row(float* t, const float* w, float rs, float* gxr, int64_t cols) {
    const float* xh = t + XHAT * cols;
    float* gh = t + GH * cols;
    float* tgw = t + GW * cols;
    float* tgb = t + GB * cols;
    float* tgc = t + GC * cols;
    float sg = 0.f, sgx = 0.f;
#pragma omp simd reduction(+ : sg, sgx)
    for (int64_t j = 0; j < cols; ++j) {
        tgw[j] += gh[j] * xh[j];
        tgb[j] += gh[j];
        float gj = gh[j] * w[j];
        gh[j] = gj;
        sg += gj;
        sgx += gj * xh[j];
    }
    float mg = sg / (float)cols, mgx = sgx / (float)cols;
#pragma omp simd
    for (int64_t j = 0; j < cols; ++j) {
        float gj = rs * (gh[j] - mg - xh[j] * mgx);
        gxr[j] = gj;
        tgc[j] += gj;
    }
}

static float* backward_scratch(int64_t rows, int64_t cols, int* slots) {
    (void)rows; /* unused without OpenMP: one slot whatever the size */
    *slots = 1;
#ifdef _OPENMP
    if (rows * cols >= PARALLEL_MIN) *slots = omp_get_max_threads();
#endif
    return calloc((size_t)*slots * SLICES * (size_t)cols, sizeof(float));
}

static void sum_slots(const float* scratch, int slots, float* gw, float* gb, float* gc, int64_t cols) {
    for (int64_t j = 0; j < cols; ++j) {
        gw[j] = 0.f;
        gb[j] = 0.f;
        gc[j] = 0.f;
    }
    for (int s = 0; s < slots; ++s) {
        const float* part = scratch + (size_t)s * SLICES * (size_t)cols;
        for (int64_t j = 0; j < cols; ++j) {
            gw[j] += part[GW * cols + j];
            gb[j] += part[GB * cols + j];
            gc[j] += part[GC * cols + j];
        }
    }
}

static inline int thread_slot(void) {
#ifdef _OPENMP
    return omp_get_thread_num();
#else
    return 0;
#endif
}

/* dL/dh of Mish for one row, h = xhat w + b: Mish'(h) = t + h sigmoid(h) (1 - t^2), with the
 * divisions in a second pass over each chunk as in mish_row. */
static inline void mish_backward_row(const float* gyr, const float* xh, const float* w, const float* b, float* gh,
                                     int64_t cols) {
    float e[CHUNK];
    for (int64_t j0 = 0; j0 < cols; j0 += CHUNK) {
        int64_t len = cols - j0 < CHUNK ? cols - j0 : CHUNK;
#pragma omp simd
        for (int64_t j = 0; j < len; ++j) {
            float h = xh[j0 + j] * w[j0 + j] + b[j0 + j];
            gh[j0 + j] = h;
            e[j] = exp_reduced(clamp_exp_arg(h));
        }
#pragma omp simd
        for (int64_t j = 0; j < len; ++j) {
            float h = gh[j0 + j];
            float n = e[j] * (e[j] + 2.f);
            float tt = n / (n + 2.f);
            float sig = e[j] / (e[j] + 1.f);
            gh[j0 + j] = gyr[j0 + j] * (tt + h * sig * (1.f - tt * tt));
        }
    }
}

/* dL/dh of SimNorm for one row, from its output y: y (dL/dy - sum over the group of dL/dy y). */
static inline void group_softmax_backward(const float* gyr, const float* yr, float* gh, int64_t cols, int64_t dim) {
    for (int64_t g = 0; g < cols; g += dim) {
        float dot = 0.f;
        for (int64_t k = g; k < g + dim; ++k) dot += gyr[k] * yr[k];
        for (int64_t k = g; k < g + dim; ++k) gh[k] = yr[k] * (gyr[k] - dot);
    }
}

/* Given dL/dy, dL/dx for each row, and dL/dw, dL/db, dL/dc summed over the rows into gw, gb, gc,
 * for the block of ln_act_forward (dim 0: Mish, else SimNorm, whose backward needs its output y;
 * Mish's needs b, and y may be NULL). Returns 0, or -1 if its scratch memory was refused. */
int ln_act_backward(const float* gy, const float* y, const float* x, const float* c, const float* mean,
                    const float* rstd, const float* w, const float* b, float* gx, float* gw, float* gb, float* gc,
                    int64_t rows, int64_t cols, int64_t dim) {
    int slots;
    float* scratch = backward_scratch(rows, cols, &slots);
    if (scratch == NULL) return -1;
#pragma omp parallel num_threads(slots) if (slots > 1)
    {
        float* t = scratch + (size_t)thread_slot() * SLICES * (size_t)cols;
        float* xh = t + XHAT * cols;
        float* gh = t + GH * cols;
#pragma omp for schedule(static)
        for (int64_t i = 0; i < rows; ++i) {
            const float* gyr = gy + i * cols;
            normalised_row(x + i * cols, c, mean[i], rstd[i], xh, cols);
            if (dim == 0)
                mish_backward_row(gyr, xh, w, b, gh, cols);
            else if (dim == 8) /* a constant group size, as in the forward */
                group_softmax_backward(gyr, y + i * cols, gh, cols, 8);
            else
                group_softmax_backward(gyr, y + i * cols, gh, cols, dim);
            layer_norm_backward_row(t, w, rstd[i], gx + i * cols, cols);
        }
    }
    sum_slots(scratch, slots, gw, gb, gc, cols);
    free(scratch);
    return 0;
}
