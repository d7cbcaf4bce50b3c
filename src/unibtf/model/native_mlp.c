/* unibtf native CPU kernels: blocked fp32 GEMMs with bias and ReLU fused, the decoder's
 * forward pass, and the decoder's L1 training loss forward + backward in one pass.
 *
 * Built and loaded by unibtf/model/native.py (cc -O3 -march=native -fopenmp, once per
 * machine, cached); called through ctypes. With OpenMP, each call splits its rows over
 * `threads` threads of the process's OpenMP runtime, which is torch's own libgomp (loaded
 * before this library, under the same soname), so the threads are torch's intra-op
 * workers; without OpenMP each call runs in the calling thread (the GIL is released).
 *
 * Why it exists: torch's fp32 GEMM on this project's layer shapes ([rows, 36..128] @
 * [.., 112..384]) leaves time on the table: MKL dispatches AVX2 code on AMD CPUs, and
 * oneDNN's per-call and per-layer overheads (a parallel region per layer, activations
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
#ifdef _OPENMP
#include <omp.h>
#endif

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

/* c[i, 0:NV*VW] (op)= act(init + sum_k a[i*sa + k*sk] * b[k, 0:NV*VW]) for i < M, with
 * M, NV compile-time constants. init: c itself (acc = 1), else bias, else zero. sa, sk:
 * a's strides per row and per k ((lda, 1) for A, (1, lda) for A^T). */
#define TILE(M, NV)                                                                          \
    static void tile_##M##_##NV(const float *restrict a, int64_t sa, int64_t sk, int K,      \
                                const float *restrict b, int64_t ldb,                        \
                                const float *restrict bias, float *restrict c, int64_t ldc,  \
                                int act, int acc_c) {                                        \
        vf acc[M][NV];                                                                       \
        _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++) {                               \
            vf bj = bias ? load(bias + j * VW) : (vf){0};                                    \
            _Pragma("GCC unroll 8") for (int i = 0; i < M; i++)                              \
                acc[i][j] = acc_c ? load(c + (int64_t)i * ldc + j * VW) : bj;                \
        }                                                                                    \
        for (int k = 0; k < K; k++) {                                                        \
            vf bv[NV];                                                                       \
            _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++)                             \
                bv[j] = load(b + (int64_t)k * ldb + j * VW);                                 \
            _Pragma("GCC unroll 8") for (int i = 0; i < M; i++) {                            \
                vf ai = broadcast(a[(int64_t)i * sa + (int64_t)k * sk]);                     \
                _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++) acc[i][j] += ai * bv[j]; \
            }                                                                                \
        }                                                                                    \
        _Pragma("GCC unroll 8") for (int i = 0; i < M; i++)                                  \
            _Pragma("GCC unroll 8") for (int j = 0; j < NV; j++)                             \
                store(c + (int64_t)i * ldc + j * VW, act ? relu(acc[i][j]) : acc[i][j]);     \
    }

#if NVMAX == 4
#define TILES(M) TILE(M, 1) TILE(M, 2) TILE(M, 3) TILE(M, 4)
#define TILE_ROW(M) {0, tile_##M##_1, tile_##M##_2, tile_##M##_3, tile_##M##_4}
#else
#define TILES(M) TILE(M, 1) TILE(M, 2)
#define TILE_ROW(M) {0, tile_##M##_1, tile_##M##_2}
#endif
TILES(1) TILES(2) TILES(3) TILES(4) TILES(5) TILES(6)

typedef void (*tile_fn)(const float *, int64_t, int64_t, int, const float *, int64_t,
                        const float *, float *, int64_t, int, int);
static const tile_fn TILE_FNS[MR + 1][NVMAX + 1] = {
    {0}, TILE_ROW(1), TILE_ROW(2), TILE_ROW(3), TILE_ROW(4), TILE_ROW(5), TILE_ROW(6)};

#define KC 256 /* inner-dimension block: a block of a panel of b, 256 x 64 floats, in L2 */
#define MC 192 /* row block: a block of A, 192 x KC floats, stays in L2 across the panels */

/* c[M, NP] (row stride ldc) (op)= act(init + A @ b[K, NP]) with A[i, k] = a[i*sa + k*sk].
 * Blocked like any GEMM: rows in blocks of MC (the block of A stays in L2 while every
 * column panel passes over it), K in blocks of KC (weight gradients: K = rows; the later
 * blocks accumulate onto c), and per block, column panels of NVMAX vectors (a panel of b
 * stays in L1 while the block's rows pass, MR at a time). */
static void gemm(const float *a, int64_t sa, int64_t sk, int64_t M, int K, const float *b,
                 int64_t ldb, int NP, const float *bias, float *c, int64_t ldc, int act,
                 int acc_c) {
    if (K > KC) {
        for (int k0 = 0; k0 < K; k0 += KC) {
            int kb = K - k0 < KC ? K - k0 : KC, last = k0 + kb == K;
            gemm(a + k0 * sk, sa, sk, M, kb, b + (int64_t)k0 * ldb, ldb, NP,
                 k0 == 0 ? bias : 0, c, ldc, last ? act : 0, k0 == 0 ? acc_c : 1);
        }
        return;
    }
    if (M > MC) {
        for (int64_t m0 = 0; m0 < M; m0 += MC)
            gemm(a + m0 * sa, sa, sk, M - m0 < MC ? M - m0 : MC, K, b, ldb, NP, bias,
                 c + m0 * ldc, ldc, act, acc_c);
        return;
    }
    for (int p0 = 0; p0 < NP; p0 += NVMAX * VW) {
        int nv = (NP - p0) / VW;
        if (nv > NVMAX) nv = NVMAX;
        for (int64_t r = 0; r < M; r += MR) {
            int m = M - r < MR ? (int)(M - r) : MR;
            TILE_FNS[m][nv](a + r * sa, sa, sk, K, b + p0, ldb, bias ? bias + p0 : 0,
                            c + r * ldc + p0, ldc, act, acc_c);
        }
    }
}

int unibtf_vector_width(void) { return VW; }

/* 1 when built with OpenMP: the calls below then split their rows over `threads`
 * threads of the process's OpenMP runtime (torch's own libgomp, loaded first, whose
 * workers are the intra-op threads: no second pool competing for the cores). */
int unibtf_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

#ifdef _OPENMP
#define THREAD_RANGE(n, a, b)                                  \
    int64_t a = (n) * omp_get_thread_num() / omp_get_num_threads(), \
            b = (n) * (omp_get_thread_num() + 1) / omp_get_num_threads()
#else
#define THREAD_RANGE(n, a, b) int64_t a = 0, b = (n)
#endif

/* `gemm` with its M rows split into `threads` contiguous ranges (OpenMP; ranges of whole
 * MR-row tiles): c[M, NP] (op)= act(init + A @ b[K, NP]), A[i, k] = a[i*sa + k*sk];
 * bias may be NULL (zero); acc = 1 adds onto c. */
void unibtf_gemm(const float *a, int64_t sa, int64_t sk, int64_t M, int K, const float *b,
                 int64_t ldb, int NP, const float *bias, float *c, int64_t ldc, int act,
                 int acc, int threads) {
    int64_t tiles = (M + MR - 1) / MR;
    if (threads < 1) threads = 1;
    if (threads > tiles) threads = tiles > 0 ? (int)tiles : 1;
#pragma omp parallel num_threads(threads)
    {
        THREAD_RANGE(tiles, t0, t1);
        int64_t r0 = t0 * MR, r1 = t1 * MR < M ? t1 * MR : M;
        if (r1 > r0)
            gemm(a + r0 * sa, sa, sk, r1 - r0, K, b, ldb, NP, bias, c + r0 * ldc, ldc, act, acc);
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
static int decode_range(int64_t n, int k, const float *z, int64_t ldz, const float *ls,
                        int64_t ldl, const float *vs, int64_t ldv, int nlayers, const int *kin,
                        const int *np, const float *const *wt, const int64_t *ldw,
                        const float *const *bias, float *out, int64_t ldo, int nout,
                        int64_t chunk) {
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
            gemm(a, lda, 1, rows, kin[l], wt[l], ldw[l], np[l], bias[l], dst, np[l],
                 l < nlayers - 1, 0);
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

/* `decode_range` on rows [0, n), split into `threads` contiguous ranges (OpenMP). */
int unibtf_decode(int64_t n, int k, const float *z, int64_t ldz, const float *ls, int64_t ldl,
                  const float *vs, int64_t ldv, int nlayers, const int *kin, const int *np,
                  const float *const *wt, const int64_t *ldw, const float *const *bias,
                  float *out, int64_t ldo, int nout, int64_t chunk, int threads) {
    int status = 0;
    if (threads < 1) threads = 1;
#pragma omp parallel num_threads(threads) reduction(| : status)
    {
        THREAD_RANGE(n, a, b);
        if (b > a)
            status |= decode_range(b - a, k, z + a * ldz, ldz, ls + a * ldl, ldl, vs + a * ldv,
                                   ldv, nlayers, kin, np, wt, ldw, bias, out + a * ldo, ldo,
                                   nout, chunk);
    }
    return status;
}

/* g[r, :width] = 0 where h[r, :width] <= 0 (the ReLU's derivative), width % VW == 0. */
static void relu_grad(float *g, int64_t ldg, const float *h, int64_t ldh, int64_t rows,
                      int width) {
    for (int64_t r = 0; r < rows; r++)
        for (int j = 0; j < width; j += VW) {
            vf hv = load(h + r * ldh + j);
            store(g + r * ldg + j, (vf)((vi)load(g + r * ldg + j) & (hv > (vf){0})));
        }
}

/* dst[:width] += column sums of g[rows, :width], width % VW == 0. */
static void colsum_add(const float *g, int64_t ldg, int64_t rows, int width, float *dst) {
    for (int j = 0; j < width; j += VW) {
        vf s0 = {0}, s1 = {0};
        int64_t r = 0;
        for (; r + 1 < rows; r += 2) {
            s0 += load(g + r * ldg + j);
            s1 += load(g + (r + 1) * ldg + j);
        }
        if (r < rows) s0 += load(g + r * ldg + j);
        store(dst + j, load(dst + j) + s0 + s1);
    }
}

#define MAX_LAYERS 16

/* The decoder's L1 training loss on nb ABRDFs x L pairs and its gradient, forward and
 * backward together, a chunk of rows at a time (activations in L2). Rows: latents
 * z [nb, k]; light / view [nb * L, 2]; targets [nb * L, nout]; all contiguous.
 * Layer l: forward wt[l] [K'_l, np[l]] (row stride ldwt[l]), bias[l] [np[l]], real input
 * width kin[l]; layer 0's input is [z, s(l), s(v)] with its latent part computed once per
 * ABRDF; backward w[l] = W_l [rows >= real out, np[l - 1]] (row stride ldw[l]) for l >= 1,
 * and w1z = W_0's latent columns [rows >= kin[1], kpad] (kpad % VW == 0, k <= kpad).
 * Accumulates (+=) the weight gradients in the forward layout, dwt[l] [>= kin[l], np[l]]
 * (row stride np[l]) and db[l] [np[l]], and the latents' gradient g_latents [nb, k];
 * returns sum |pred - target| (unscaled). *status = -1 if memory ran out, else 0. */
static double train_range(int64_t nb, int64_t L, int k, const float *z, const float *ls,
                          const float *vs, const float *targets, int nlayers, const int *kin,
                          const int *np, const float *const *wt, const int64_t *ldwt,
                          const float *const *bias, const float *const *w, const int64_t *ldw,
                          const float *w1z, int64_t ldw1z, int kpad, int nout,
                          float *const *dwt, float *const *db, float *g_latents, int64_t chunk,
                          int *status) {
    *status = 0;
    if (nlayers < 2 || nlayers > MAX_LAYERS || nb <= 0 || L <= 0) return 0.0;
    int width = 0, last = nlayers - 1;
    for (int l = 0; l < nlayers; l++) width = np[l] > width ? np[l] : width;
    int whole = L <= chunk;                      /* chunks of whole ABRDFs */
    int64_t per = whole ? (chunk / L > 0 ? chunk / L : 1) : 1;  /* ABRDFs per chunk */
    if (per > nb) per = nb;
    int64_t cmax = whole ? per * L : chunk;      /* rows per chunk */
    float *buf[MAX_LAYERS];
    int ok = 1;
    for (int l = 0; l < last; l++) ok &= (buf[l] = alloc_floats(cmax * width)) != 0;
    float *lv = alloc_floats(cmax * 4), *pred = alloc_floats(cmax * np[last]),
          *sg = alloc_floats(cmax * np[last]), *g0 = alloc_floats(cmax * width),
          *g1 = alloc_floats(cmax * width), *zpart = alloc_floats(per * np[0]),
          *rows_sum = alloc_floats(per * np[0]), *tmp = alloc_floats(per * kpad);
    ok &= lv && pred && sg && g0 && g1 && zpart && rows_sum && tmp;
    double loss = 0.0;
    if (!ok) {
        *status = -1;
        goto done;
    }
    memset(sg, 0, sizeof(float) * cmax * np[last]);
    for (int64_t a0 = 0; a0 < nb; a0 += per) {
        int64_t nbc = nb - a0 < per ? nb - a0 : per;
        for (int64_t s0 = 0; s0 < L; s0 += whole ? L : chunk) {
            int64_t nl = whole ? L : (L - s0 < chunk ? L - s0 : chunk);
            int64_t c = nbc * nl;
            for (int64_t j = 0; j < nbc; j++)
                for (int64_t r = 0; r < nl; r++) {
                    int64_t src = (a0 + j) * L + s0 + r;
                    float *d = lv + (j * nl + r) * 4;
                    d[0] = ls[src * 2]; d[1] = ls[src * 2 + 1];
                    d[2] = vs[src * 2]; d[3] = vs[src * 2 + 1];
                }
            /* forward: layer 0 = ReLU(z W0z^T + b0 (once per ABRDF) + lv W0lv^T) */
            const float *zc = z + a0 * k;
            gemm(zc, k, 1, nbc, k, wt[0], ldwt[0], np[0], bias[0], zpart, np[0], 0, 0);
            for (int64_t j = 0; j < nbc; j++)
                gemm(lv + j * nl * 4, 4, 1, nl, 4, wt[0] + (int64_t)k * ldwt[0], ldwt[0], np[0],
                     zpart + j * np[0], buf[0] + j * nl * np[0], np[0], 1, 0);
            for (int l = 1; l < last; l++)
                gemm(buf[l - 1], np[l - 1], 1, c, kin[l], wt[l], ldwt[l], np[l], bias[l],
                     buf[l], np[l], 1, 0);
            gemm(buf[last - 1], np[last - 1], 1, c, kin[last], wt[last], ldwt[last], np[last],
                 bias[last], pred, np[last], 0, 0);
            /* L1 loss and its sign gradient (columns >= nout of sg stay zero) */
            for (int64_t j = 0; j < nbc; j++)
                for (int64_t r = 0; r < nl; r++) {
                    const float *t = targets + ((a0 + j) * L + s0 + r) * nout;
                    int64_t row = j * nl + r;
                    for (int q = 0; q < nout; q++) {
                        float d = pred[row * np[last] + q] - t[q];
                        loss += d < 0 ? -d : d;
                        sg[row * np[last] + q] = (float)((d > 0) - (d < 0));
                    }
                }
            /* backward: output layer */
            colsum_add(sg, np[last], c, np[last], db[last]);
            gemm(buf[last - 1], 1, np[last - 1], kin[last], (int)c, sg, np[last], np[last], 0,
                 dwt[last], np[last], 0, 1);
            float *g = g0, *spare = g1;
            gemm(sg, np[last], 1, c, nout, w[last], ldw[last], np[last - 1], 0, g,
                 np[last - 1], 0, 0);
            /* hidden layers last - 1 .. 1 */
            for (int l = last - 1; l >= 1; l--) {
                relu_grad(g, np[l], buf[l], np[l], c, np[l]);
                colsum_add(g, np[l], c, np[l], db[l]);
                gemm(buf[l - 1], 1, np[l - 1], kin[l], (int)c, g, np[l], np[l], 0, dwt[l],
                     np[l], 0, 1);
                gemm(g, np[l], 1, c, kin[l + 1], w[l], ldw[l], np[l - 1], 0, spare,
                     np[l - 1], 0, 0);
                float *t = g; g = spare; spare = t;
            }
            /* layer 0: its latent part's gradients are per-ABRDF row sums of g */
            relu_grad(g, np[0], buf[0], np[0], c, np[0]);
            memset(rows_sum, 0, sizeof(float) * nbc * np[0]);
            for (int64_t j = 0; j < nbc; j++)
                colsum_add(g + j * nl * np[0], np[0], nl, np[0], rows_sum + j * np[0]);
            colsum_add(rows_sum, np[0], nbc, np[0], db[0]);
            gemm(zc, 1, k, k, (int)nbc, rows_sum, np[0], np[0], 0, dwt[0], np[0], 0, 1);
            gemm(lv, 1, 4, 4, (int)c, g, np[0], np[0], 0, dwt[0] + (int64_t)k * np[0], np[0],
                 0, 1);
            gemm(rows_sum, np[0], 1, nbc, kin[1], w1z, ldw1z, kpad, 0, tmp, kpad, 0, 0);
            for (int64_t j = 0; j < nbc; j++)
                for (int i = 0; i < k; i++) g_latents[(a0 + j) * k + i] += tmp[j * kpad + i];
        }
    }
done:
    for (int l = 0; l < last; l++) free(buf[l]);
    free(lv); free(pred); free(sg); free(g0); free(g1); free(zpart); free(rows_sum); free(tmp);
    return loss;
}

/* `train_range` on all nb ABRDFs, split into `threads` contiguous ranges (OpenMP), each
 * with its own gradient sums (zeroed here), added into dwt / db in thread order after the
 * parallel region (the same sums whatever the scheduling); same arguments otherwise. */
double unibtf_decoder_l1_train(int64_t nb, int64_t L, int k, const float *z, const float *ls,
                               const float *vs, const float *targets, int nlayers,
                               const int *kin, const int *np, const float *const *wt,
                               const int64_t *ldwt, const float *const *bias,
                               const float *const *w, const int64_t *ldw, const float *w1z,
                               int64_t ldw1z, int kpad, int nout, float *const *dwt,
                               float *const *db, float *g_latents, int64_t chunk, int threads,
                               int *status) {
    *status = 0;
    if (nlayers < 2 || nlayers > MAX_LAYERS || nb <= 0 || L <= 0) return 0.0;
    if (threads < 1) threads = 1;
    if (threads > nb) threads = (int)nb;
    double losses[threads];
    int statuses[threads], used = 1;
    float *acc[threads][MAX_LAYERS], *acc_b[threads][MAX_LAYERS];
    memset(acc, 0, sizeof(acc));
    memset(acc_b, 0, sizeof(acc_b));
#pragma omp parallel num_threads(threads)
    {
#ifdef _OPENMP
        int t = omp_get_thread_num();
        if (t == 0) used = omp_get_num_threads();
#else
        int t = 0;
#endif
        THREAD_RANGE(nb, a, b);
        int ok = 1;
        for (int l = 0; l < nlayers; l++) {
            ok &= (acc[t][l] = (float *)calloc((size_t)kin[l] * np[l], sizeof(float))) != 0;
            ok &= (acc_b[t][l] = (float *)calloc((size_t)np[l], sizeof(float))) != 0;
        }
        losses[t] = 0.0;
        statuses[t] = ok ? 0 : -1;
        if (ok && b > a)
            losses[t] = train_range(b - a, L, k, z + a * k, ls + a * L * 2, vs + a * L * 2,
                                    targets + a * L * nout, nlayers, kin, np, wt, ldwt, bias, w,
                                    ldw, w1z, ldw1z, kpad, nout, acc[t], acc_b[t],
                                    g_latents + a * k, chunk, &statuses[t]);
    }
    double loss = 0.0;
    for (int t = 0; t < used; t++) {
        loss += losses[t];
        if (statuses[t]) *status = statuses[t];
        for (int l = 0; l < nlayers; l++) {
            if (!acc[t][l] || !acc_b[t][l]) continue;
            for (int64_t i = 0; i < (int64_t)kin[l] * np[l]; i++) dwt[l][i] += acc[t][l][i];
            for (int j = 0; j < np[l]; j++) db[l][j] += acc_b[t][l][j];
        }
    }
    for (int t = 0; t < used; t++)
        for (int l = 0; l < nlayers; l++) {
            free(acc[t][l]);
            free(acc_b[t][l]);
        }
    return loss;
}

/* Register-only fused multiply-adds (24 independent vector chains): `iters` x 24 x VW
 * FMAs in one thread. Returns a value that depends on every chain, so that nothing is
 * optimised away. */
static double fma_loop(int64_t iters) {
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

/* `fma_loop` in each of `threads` OpenMP threads at once (the cores' register-only fp32
 * rate, for the benchmarks); returns the sum of their checksums. */
double unibtf_fma_peak(int64_t iters, int threads) {
    double s = 0;
    if (threads < 1) threads = 1;
#pragma omp parallel num_threads(threads) reduction(+ : s)
    s += fma_loop(iters);
    return s;
}
