/* unibtf native CPU kernels: dense fp32 layers and the decoder's forward pass on a range
 * of rows, in the calling thread.
 *
 * Built and loaded by unibtf/model/native.py (cc -O3 -march=native, once per machine,
 * cached); called through ctypes, which releases the GIL, so Python threads run row
 * ranges of one batch on several cores.
 *
 * Why it exists: torch's fp32 GEMM on this project's layer shapes ([rows, 36..112] @
 * [.., 112]) leaves time on the table at both ends: MKL dispatches AVX2 code on AMD CPUs,
 * and oneDNN's per-call and per-layer overheads (a parallel region per layer, activations
 * of 4,096-row chunks that outgrow L2) cost 15-30 % of the decoder's time. Here each
 * thread runs all layers of a chunk of rows whose activations stay in its L2, through a
 * register-blocked micro-kernel written with GCC vector extensions (AVX-512: 16 lanes,
 * AVX2: 8, otherwise 4), with bias and ReLU fused into the store.
 *
 * Layout: activations row-major [rows, width] with a row stride; weights transposed,
 * W^T [K, NP] row-major with row stride ldw and NP a multiple of the vector width
 * (columns beyond the layer's real width zero, so they produce exact zeros).
 */

#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#if defined(__AVX512F__)
#define VW 16
#define NVMAX 4
#elif defined(__AVX2__) && defined(__FMA__)
#define VW 8
#define NVMAX 2
#else
#define VW 4
#define NVMAX 2
#endif
#define MR 6 /* rows per register tile */

typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vf_unaligned __attribute__((vector_size(VW * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VW * 4)));

static inline vf load(const float *p) { return *(const vf_unaligned *)p; }
static inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }
static inline vf broadcast(float x) { return (vf){0} + x; }
static inline vf relu(vf v) { return (vf)((vi)v & (v > (vf){0})); }

/* c[i, 0:NV*VW] = act(bias + a[i, 0:K] @ b[0:K, 0:NV*VW]) for i < M (M, NV constants). */
#define TILE(M, NV)                                                                         \
    static void tile_##M##_##NV(const float *restrict a, int64_t lda, int K,                \
                                const float *restrict b, int64_t ldb,                       \
                                const float *restrict bias, float *restrict c, int64_t ldc, \
                                int act) {                                                  \
        vf acc[M][NV];                                                                      \
        _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++) {                              \
            vf bj = load(bias + j * VW);                                                    \
            _Pragma("GCC unroll 8") for (int i = 0; i < M; i++) acc[i][j] = bj;             \
        }                                                                                   \
        for (int k = 0; k < K; k++) {                                                       \
            vf bv[NV];                                                                      \
            _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++)                            \
                bv[j] = load(b + (int64_t)k * ldb + j * VW);                                \
            _Pragma("GCC unroll 8") for (int i = 0; i < M; i++) {                           \
                vf ai = broadcast(a[(int64_t)i * lda + k]);                                 \
                _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++) acc[i][j] += ai * bv[j]; \
            }                                                                               \
        }                                                                                   \
        _Pragma("GCC unroll 8") for (int i = 0; i < M; i++)                                 \
            _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++)                            \
                store(c + (int64_t)i * ldc + j * VW, act ? relu(acc[i][j]) : acc[i][j]);    \
    }

#if NVMAX == 4
#define TILES(M) TILE(M, 1) TILE(M, 2) TILE(M, 3) TILE(M, 4)
#define TILE_ROW(M) {0, tile_##M##_1, tile_##M##_2, tile_##M##_3, tile_##M##_4}
#else
#define TILES(M) TILE(M, 1) TILE(M, 2)
#define TILE_ROW(M) {0, tile_##M##_1, tile_##M##_2}
#endif
TILES(1) TILES(2) TILES(3) TILES(4) TILES(5) TILES(6)

typedef void (*tile_fn)(const float *, int64_t, int, const float *, int64_t, const float *,
                        float *, int64_t, int);
static const tile_fn TILE_FNS[MR + 1][NVMAX + 1] = {
    {0}, TILE_ROW(1), TILE_ROW(2), TILE_ROW(3), TILE_ROW(4), TILE_ROW(5), TILE_ROW(6)};

int unibtf_vector_width(void) { return VW; }

/* c[rows, NP] (row stride ldc) = act(a[rows, K] @ wt[K, NP] + bias[NP]); act: 1 = ReLU.
 * Column panels of NVMAX vectors (a panel of wt stays in L1 while all rows pass). */
void unibtf_dense(const float *a, int64_t lda, int64_t rows, int K, const float *wt,
                  int64_t ldw, int NP, const float *bias, float *c, int64_t ldc, int act) {
    for (int p0 = 0; p0 < NP; p0 += NVMAX * VW) {
        int nv = (NP - p0) / VW;
        if (nv > NVMAX) nv = NVMAX;
        for (int64_t r = 0; r < rows; r += MR) {
            int m = rows - r < MR ? (int)(rows - r) : MR;
            TILE_FNS[m][nv](a + r * lda, lda, K, wt + p0, ldw, bias + p0, c + r * ldc + p0,
                            ldc, act);
        }
    }
}

static float *alloc_floats(int64_t count) {
    size_t bytes = ((size_t)count * sizeof(float) + 63) / 64 * 64;
    return (float *)aligned_alloc(64, bytes ? bytes : 64);
}

/* The decoder on rows [0, n): x = [z, s(light), s(view)] -> nlayers dense layers (ReLU
 * after all but the last) -> the first nout columns of the last into out[n, nout].
 * Layer l reads kin[l] columns of its input and writes np[l] (a multiple of VW) through
 * wt[l] [kin[l], np[l]] (row stride ldw[l]) and bias[l] [np[l]]. Rows go `chunk` at a
 * time through two ping-pong buffers. Returns 0, or -1 if memory ran out. */
int unibtf_decode(int64_t n, int k, const float *z, int64_t ldz, const float *ls, int64_t ldl,
                  const float *vs, int64_t ldv, int nlayers, const int *kin, const int *np,
                  const float *const *wt, const int64_t *ldw, const float *const *bias,
                  float *out, int64_t ldo, int nout, int64_t chunk) {
    int width = 0, k0 = k + 4;
    for (int l = 0; l < nlayers; l++) width = np[l] > width ? np[l] : width;
    if (chunk < 1) chunk = 1;
    if (chunk > n) chunk = n > 0 ? n : 1;
    float *x = alloc_floats(chunk * k0), *h0 = alloc_floats(chunk * width),
          *h1 = alloc_floats(chunk * width);
    if (!x || !h0 || !h1) {
        free(x); free(h0); free(h1);
        return -1;
    }
    for (int64_t s = 0; s < n; s += chunk) {
        int64_t rows = n - s < chunk ? n - s : chunk;
        for (int64_t r = 0; r < rows; r++) {
            float *xr = x + r * k0;
            memcpy(xr, z + (s + r) * ldz, (size_t)k * sizeof(float));
            xr[k] = ls[(s + r) * ldl];
            xr[k + 1] = ls[(s + r) * ldl + 1];
            xr[k + 2] = vs[(s + r) * ldv];
            xr[k + 3] = vs[(s + r) * ldv + 1];
        }
        const float *a = x;
        int64_t lda = k0;
        float *dst = h0;
        for (int l = 0; l < nlayers; l++) {
            unibtf_dense(a, lda, rows, kin[l], wt[l], ldw[l], np[l], bias[l], dst, np[l],
                         l < nlayers - 1);
            a = dst;
            lda = np[l];
            dst = dst == h0 ? h1 : h0;
        }
        for (int64_t r = 0; r < rows; r++)
            for (int j = 0; j < nout; j++) out[(s + r) * ldo + j] = a[r * lda + j];
    }
    free(x); free(h0); free(h1);
    return 0;
}

/* Register-only fused multiply-adds (24 independent vector chains): `iters` x 24 x VW
 * FMAs, the core's peak fp32 rate for the benchmarks. Returns a value that depends on
 * every chain, so that nothing is optimised away. */
double unibtf_fma_peak(int64_t iters) {
    vf acc[24];
    vf x = broadcast(1.0000001f), y = broadcast(-1e-7f);
    for (int i = 0; i < 24; i++) acc[i] = broadcast((float)i);
    for (int64_t t = 0; t < iters; t++) {
        _Pragma("GCC unroll 24") for (int i = 0; i < 24; i++) acc[i] = acc[i] * x + y;
    }
    double s = 0;
    for (int i = 0; i < 24; i++)
        for (int j = 0; j < VW; j++) s += acc[i][j];
    return s;
}
