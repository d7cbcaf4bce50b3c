/* The kernels' body, compiled once per instruction set: the including file defines
 * UNIBTF_VW (floats per vector), UNIBTF_NVMAX (vectors per register tile's row),
 * UNIBTF_MR (rows per register tile), UNIBTF_ISA (the variant's name) and
 * UNIBTF_GETTER (the function returning its IsaKernels), then pushes its
 * `#pragma GCC target` (defining UNIBTF_TARGETED: popped before the getter) and
 * includes this file.
 *
 * Everything here has internal linkage (an anonymous namespace) and uses no standard
 * library templates, so no function compiled for one instruction set can be merged by
 * the linker with another variant's copy (which would run AVX-512 code on an AVX2 CPU).
 *
 * GEMM: a register-blocked micro-kernel written with GCC vector extensions (MR rows x
 * NVMAX vectors of accumulators: 6 x 2 ymm of the 16 on AVX2, 6 x 4 zmm of the 32 on
 * AVX-512), bias and ReLU fused into its store, blocked over rows (MC) and the inner
 * dimension (KC) so that a block of A stays in L2 and a panel of B in L1. The ReLU is
 * NaN-propagating (x < 0 ? 0 : x), as torch's: a NaN input decodes to NaN.
 * Decoder: each call runs all layers of a chunk of rows whose activations stay in L2.
 * Basis decoder: the same layers for the basis MLP (on s(l), s(v), or on a feature
 * matrix the caller computed for another direction encoding) and the coefficient MLP,
 * then the coefficient-weighted sum of the basis per row.
 * Training: the same forward on one ABRDF's rows at a time, then the loss gradient and
 * the backward through the same buffers.
 */

#include "kernels.h"  /* included (with <cstdlib>) before the target pragma */

namespace unibtf {
namespace {

constexpr int VW = UNIBTF_VW;
constexpr int NVMAX = UNIBTF_NVMAX;
constexpr int MR = UNIBTF_MR;

typedef float vf __attribute__((vector_size(VW * 4)));
typedef float vf_unaligned __attribute__((vector_size(VW * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VW * 4)));

inline vf load(const float *p) { return *(const vf_unaligned *)p; }
inline void store(float *p, vf v) { *(vf_unaligned *)p = v; }
/* x in every lane: `x - vf{}` folds to a plain broadcast (a load-port vbroadcastss);
 * `vf{} + x` would not (0 + -0 is +0), costing an add on each use */
inline vf broadcast(float x) { return x - vf{}; }
/* max(x, 0) that keeps NaN: clears the lanes that compare below zero only */
inline vf relu(vf v) { return (vf)((vi)v & ~(vi)(v < vf{})); }

inline int64_t min64(int64_t a, int64_t b) { return a < b ? a : b; }

/* c[i, 0:NV*VW] (op)= act(init + sum_k a[i*sa + k*sk] * b[k, 0:NV*VW]) for i < M. */
template <int M, int NV>
void tile(const float *__restrict__ a, int64_t sa, int64_t sk, int K,
          const float *__restrict__ b, int64_t ldb, const float *__restrict__ bias,
          float *__restrict__ c, int64_t ldc, int act, int acc_c) {
    vf acc[M][NV];
#pragma GCC unroll 8
    for (int j = 0; j < NV; j++) {
        vf bj = bias ? load(bias + j * VW) : vf{};
#pragma GCC unroll 8
        for (int i = 0; i < M; i++) acc[i][j] = acc_c ? load(c + (int64_t)i * ldc + j * VW) : bj;
    }
    for (int k = 0; k < K; k++) {
        vf bv[NV];
#pragma GCC unroll 8
        for (int j = 0; j < NV; j++) bv[j] = load(b + (int64_t)k * ldb + j * VW);
#pragma GCC unroll 8
        for (int i = 0; i < M; i++) {
            vf ai = broadcast(a[(int64_t)i * sa + (int64_t)k * sk]);
#pragma GCC unroll 8
            for (int j = 0; j < NV; j++) acc[i][j] += ai * bv[j];
        }
    }
#pragma GCC unroll 8
    for (int i = 0; i < M; i++)
#pragma GCC unroll 8
        for (int j = 0; j < NV; j++)
            store(c + (int64_t)i * ldc + j * VW, act ? relu(acc[i][j]) : acc[i][j]);
}

typedef void (*tile_fn)(const float *, int64_t, int64_t, int, const float *, int64_t,
                        const float *, float *, int64_t, int, int);

template <int M>
struct TileRow {
    static tile_fn get(int nv) {
        switch (nv) {
            case 1: return tile<M, 1>;
            case 2: return tile<M, (NVMAX >= 2 ? 2 : 1)>;
            case 3: return tile<M, (NVMAX >= 3 ? 3 : 1)>;
            default: return tile<M, (NVMAX >= 4 ? 4 : 1)>;
        }
    }
};

tile_fn tile_for(int m, int nv) {
    switch (m) {
        case 1: return TileRow<1>::get(nv);
        case 2: return TileRow<2>::get(nv);
        case 3: return TileRow<3>::get(nv);
        case 4: return TileRow<4>::get(nv);
        case 5: return TileRow<5>::get(nv);
        default: return TileRow<MR>::get(nv);
    }
}

constexpr int KC = 256; /* inner-dimension block: a panel of b, KC x NVMAX*VW floats, in L1/L2 */
constexpr int MC = 192; /* row block: a block of A, MC x KC floats, stays in L2 */

void gemm(const float *a, int64_t sa, int64_t sk, int64_t M, int K, const float *b,
          int64_t ldb, int NP, const float *bias, float *c, int64_t ldc, int act, int acc_c) {
    if (K > KC) {
        for (int k0 = 0; k0 < K; k0 += KC) {
            int kb = K - k0 < KC ? K - k0 : KC, last = k0 + kb == K;
            gemm(a + k0 * sk, sa, sk, M, kb, b + (int64_t)k0 * ldb, ldb, NP,
                 k0 == 0 ? bias : nullptr, c, ldc, last ? act : 0, k0 == 0 ? acc_c : 1);
        }
        return;
    }
    if (M > MC) {
        for (int64_t m0 = 0; m0 < M; m0 += MC)
            gemm(a + m0 * sa, sa, sk, min64(M - m0, MC), K, b, ldb, NP, bias, c + m0 * ldc,
                 ldc, act, acc_c);
        return;
    }
    for (int p0 = 0; p0 < NP; p0 += NVMAX * VW) {
        int nv = (NP - p0) / VW;
        if (nv > NVMAX) nv = NVMAX;
        for (int64_t r = 0; r < M; r += MR) {
            int m = (int)min64(M - r, MR);
            tile_for(m, nv)(a + r * sa, sa, sk, K, b + p0, ldb, bias ? bias + p0 : nullptr,
                            c + r * ldc + p0, ldc, act, acc_c);
        }
    }
}

float *alloc_floats(int64_t count) {
    std::size_t bytes = ((std::size_t)count * sizeof(float) + 63) / 64 * 64;
    return (float *)std::aligned_alloc(64, bytes ? bytes : 64);
}

/* The dense layers of a chunk: `rows` rows of a (row stride lda) through nlayers layers
 * (ReLU after all but the last), alternating between the buffers h0 and h1 (each
 * rows x the widest np); returns the last layer's output, lda set to its row stride. */
const float *run_layers(const float *a, int64_t &lda, int64_t rows, int nlayers,
                        const int *kin, const int *np, const float *const *wt,
                        const int64_t *ldw, const float *const *bias, float *h0, float *h1) {
    float *dst = h0;
    for (int l = 0; l < nlayers; l++) {
        gemm(a, lda, 1, rows, kin[l], wt[l], ldw[l], np[l], bias[l], dst, np[l],
             l < nlayers - 1, 0);
        a = dst;
        lda = np[l];
        dst = dst == h0 ? h1 : h0;
    }
    return a;
}

int decode(const DecodeArgs &d, int64_t r0, int64_t r1) {
    int64_t n = r1 - r0;
    if (n <= 0) return 0;
    int width = 0, k = d.k, k0 = d.k + 4;
    for (int l = 0; l < d.nlayers; l++) width = d.np[l] > width ? d.np[l] : width;
    int64_t chunk = d.chunk < 1 ? 1 : min64(d.chunk, n);
    float *x = alloc_floats(chunk * k0), *h0 = alloc_floats(chunk * width),
          *h1 = alloc_floats(chunk * width);
    int status = 0;
    if (!x || !h0 || !h1) {
        status = -1;
        goto done;
    }
    for (int64_t s = r0; s < r1; s += chunk) {
        int64_t rows = min64(r1 - s, chunk);
        for (int64_t r = 0; r < rows; r++) {
            float *xr = x + r * k0;
            const float *zr = d.z + (s + r) * d.ldz;
            for (int i = 0; i < k; i++) xr[i] = zr[i];
            xr[k] = d.ls[(s + r) * d.ldl];
            xr[k + 1] = d.ls[(s + r) * d.ldl + 1];
            xr[k + 2] = d.vs[(s + r) * d.ldv];
            xr[k + 3] = d.vs[(s + r) * d.ldv + 1];
        }
        int64_t lda = k0;
        const float *a = run_layers(x, lda, rows, d.nlayers, d.kin, d.np, d.wt, d.ldw, d.bias,
                                    h0, h1);
        for (int64_t r = 0; r < rows; r++)
            for (int j = 0; j < d.nout; j++) d.out[(s + r) * d.ldo + j] = a[r * lda + j];
    }
done:
    std::free(x);
    std::free(h0);
    std::free(h1);
    return status;
}

inline float lane_sum(vf v) {
    float s = 0.0f;
#pragma GCC unroll 16
    for (int i = 0; i < VW; i++) s += v[i];
    return s;
}

int widest(const LayerStack &s) {
    int w = 0;
    for (int l = 0; l < s.nlayers; l++) w = s.np[l] > w ? s.np[l] : w;
    return w;
}

/* The basis decoder (BasisDecodeArgs) on rows [r0, r1), a chunk at a time: the basis MLP
 * on the direction features (the chunk's rows of x read in place, or [light, view]
 * gathered into a 4-wide buffer) and the coefficients c(z) through the same layer code
 * (`run_layers`), then rgb_c = h_0c + sum_j c_j h_jc, VW coefficients at a time. */
int decode_basis(const BasisDecodeArgs &d, int64_t r0, int64_t r1) {
    int64_t n = r1 - r0;
    if (n <= 0) return 0;
    const int k = d.k, mp = d.mp, wb = widest(d.basis);
    const int wc = d.coef.nlayers ? widest(d.coef) : mp;
    const int64_t chunk = d.chunk < 1 ? 1 : min64(d.chunk, n);
    float *x = d.x ? nullptr : alloc_floats(chunk * 4), *h0 = alloc_floats(chunk * wb),
          *h1 = alloc_floats(chunk * wb), *c0 = alloc_floats(chunk * wc),
          *c1 = d.coef.nlayers ? alloc_floats(chunk * wc) : nullptr;
    int status = 0;
    if ((!d.x && !x) || !h0 || !h1 || !c0 || (d.coef.nlayers && !c1)) {
        status = -1;
        goto done;
    }
    if (!d.coef.nlayers) __builtin_memset(c0, 0, sizeof(float) * chunk * mp);  /* the padding */
    for (int64_t s = r0; s < r1; s += chunk) {
        int64_t rows = min64(r1 - s, chunk);
        const float *feats = d.x ? d.x + s * d.ldx : x;
        int64_t ldh = d.x ? d.ldx : 4;
        if (!d.x)
            for (int64_t r = 0; r < rows; r++) {
                float *xr = x + r * 4;
                xr[0] = d.ls[(s + r) * d.ldl];
                xr[1] = d.ls[(s + r) * d.ldl + 1];
                xr[2] = d.vs[(s + r) * d.ldv];
                xr[3] = d.vs[(s + r) * d.ldv + 1];
            }
        const float *h = run_layers(feats, ldh, rows, d.basis.nlayers, d.basis.kin, d.basis.np,
                                    d.basis.wt, d.basis.ldw, d.basis.bias, h0, h1);
        const float *c = c0;
        int64_t ldc = mp;
        if (d.coef.nlayers) {
            ldc = d.ldz;
            c = run_layers(d.z + s * d.ldz, ldc, rows, d.coef.nlayers, d.coef.kin, d.coef.np,
                           d.coef.wt, d.coef.ldw, d.coef.bias, c0, c1);
        } else {
            for (int64_t r = 0; r < rows; r++) {
                const float *zr = d.z + (s + r) * d.ldz;
                for (int i = 0; i < k; i++) c0[r * mp + i] = zr[i];
            }
        }
        for (int64_t r = 0; r < rows; r++) {
            const float *hr = h + r * ldh + VW, *cr = c + r * ldc;
            vf ar = {}, ag = {}, ab = {};
            for (int j = 0; j < mp; j += VW) {
                vf cv = load(cr + j);
                ar += cv * load(hr + j);
                ag += cv * load(hr + mp + j);
                ab += cv * load(hr + 2 * mp + j);
            }
            float *o = d.out + (s + r) * d.ldo;
            o[0] = h[r * ldh] + lane_sum(ar);
            o[1] = h[r * ldh + 1] + lane_sum(ag);
            o[2] = h[r * ldh + 2] + lane_sum(ab);
        }
    }
done:
    std::free(x);
    std::free(h0);
    std::free(h1);
    std::free(c0);
    std::free(c1);
    return status;
}

/* g[r, :width] = 0 where h[r, :width] <= 0 (the ReLU's derivative), width % VW == 0. */
void relu_grad(float *g, int64_t ldg, const float *h, int64_t ldh, int64_t rows, int width) {
    for (int64_t r = 0; r < rows; r++)
        for (int j = 0; j < width; j += VW) {
            vf hv = load(h + r * ldh + j);
            store(g + r * ldg + j, (vf)((vi)load(g + r * ldg + j) & (vi)(hv > vf{})));
        }
}

/* dst[:width] += column sums of g[rows, :width], width % VW == 0. */
void colsum_add(const float *g, int64_t ldg, int64_t rows, int width, float *dst) {
    for (int j = 0; j < width; j += VW) {
        vf s0 = {}, s1 = {};
        int64_t r = 0;
        for (; r + 1 < rows; r += 2) {
            s0 += load(g + r * ldg + j);
            s1 += load(g + (r + 1) * ldg + j);
        }
        if (r < rows) s0 += load(g + r * ldg + j);
        store(dst + j, load(dst + j) + s0 + s1);
    }
}

double train(const TrainArgs &t, int64_t first, int64_t end, float *const *dwt,
             float *const *db, float *g_latents, int *status) {
    *status = 0;
    const int64_t nb = end - first, L = t.L;
    const int k = t.k, nlayers = t.nlayers, last = nlayers - 1, nout = t.nout, kpad = t.kpad;
    const int *kin = t.kin, *np = t.np;
    if (nlayers < 2 || nlayers > kMaxLayers || nb <= 0 || L <= 0) return 0.0;
    const float *z = t.z + first * k, *ls = t.ls + first * L * 2, *vs = t.vs + first * L * 2,
                *targets = t.targets + first * L * nout;
    float *glat = g_latents + first * k;
    int width = 0;
    for (int l = 0; l < nlayers; l++) width = np[l] > width ? np[l] : width;
    const int64_t chunk = t.chunk < 1 ? 1 : t.chunk;
    const int whole = L <= chunk;                                  /* chunks of whole ABRDFs */
    int64_t per = whole ? (chunk / L > 0 ? chunk / L : 1) : 1;     /* ABRDFs per chunk */
    if (per > nb) per = nb;
    const int64_t cmax = whole ? per * L : chunk;                  /* rows per chunk */
    float *buf[kMaxLayers] = {};
    int ok = 1;
    for (int l = 0; l < last; l++) ok &= (buf[l] = alloc_floats(cmax * width)) != nullptr;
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
    __builtin_memset(sg, 0, sizeof(float) * cmax * np[last]);
    for (int64_t a0 = 0; a0 < nb; a0 += per) {
        int64_t nbc = min64(nb - a0, per);
        for (int64_t s0 = 0; s0 < L; s0 += whole ? L : chunk) {
            int64_t nl = whole ? L : min64(L - s0, chunk);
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
            gemm(zc, k, 1, nbc, k, t.wt[0], t.ldwt[0], np[0], t.bias[0], zpart, np[0], 0, 0);
            for (int64_t j = 0; j < nbc; j++)
                gemm(lv + j * nl * 4, 4, 1, nl, 4, t.wt[0] + (int64_t)k * t.ldwt[0], t.ldwt[0],
                     np[0], zpart + j * np[0], buf[0] + j * nl * np[0], np[0], 1, 0);
            for (int l = 1; l < last; l++)
                gemm(buf[l - 1], np[l - 1], 1, c, kin[l], t.wt[l], t.ldwt[l], np[l], t.bias[l],
                     buf[l], np[l], 1, 0);
            gemm(buf[last - 1], np[last - 1], 1, c, kin[last], t.wt[last], t.ldwt[last],
                 np[last], t.bias[last], pred, np[last], 0, 0);
            /* the loss and its gradient in pred's columns (those >= nout of sg stay 0) */
            for (int64_t j = 0; j < nbc; j++)
                for (int64_t r = 0; r < nl; r++) {
                    const float *tg = targets + ((a0 + j) * L + s0 + r) * nout;
                    int64_t row = j * nl + r;
                    for (int q = 0; q < nout; q++) {
                        float d = pred[row * np[last] + q] - tg[q];
                        if (t.squared) {
                            loss += (double)d * d;
                            sg[row * np[last] + q] = 2.0f * d;
                        } else {
                            loss += d < 0 ? -d : d;
                            sg[row * np[last] + q] = (float)((d > 0) - (d < 0));
                        }
                    }
                }
            /* backward: output layer */
            colsum_add(sg, np[last], c, np[last], db[last]);
            gemm(buf[last - 1], 1, np[last - 1], kin[last], (int)c, sg, np[last], np[last],
                 nullptr, dwt[last], np[last], 0, 1);
            float *g = g0, *spare = g1;
            gemm(sg, np[last], 1, c, nout, t.w[last], t.ldw[last], np[last - 1], nullptr, g,
                 np[last - 1], 0, 0);
            /* hidden layers last - 1 .. 1 */
            for (int l = last - 1; l >= 1; l--) {
                relu_grad(g, np[l], buf[l], np[l], c, np[l]);
                colsum_add(g, np[l], c, np[l], db[l]);
                gemm(buf[l - 1], 1, np[l - 1], kin[l], (int)c, g, np[l], np[l], nullptr,
                     dwt[l], np[l], 0, 1);
                gemm(g, np[l], 1, c, kin[l + 1], t.w[l], t.ldw[l], np[l - 1], nullptr, spare,
                     np[l - 1], 0, 0);
                float *sw = g; g = spare; spare = sw;
            }
            /* layer 0: its latent part's gradients are per-ABRDF row sums of g */
            relu_grad(g, np[0], buf[0], np[0], c, np[0]);
            __builtin_memset(rows_sum, 0, sizeof(float) * nbc * np[0]);
            for (int64_t j = 0; j < nbc; j++)
                colsum_add(g + j * nl * np[0], np[0], nl, np[0], rows_sum + j * np[0]);
            colsum_add(rows_sum, np[0], nbc, np[0], db[0]);
            gemm(zc, 1, k, k, (int)nbc, rows_sum, np[0], np[0], nullptr, dwt[0], np[0], 0, 1);
            gemm(lv, 1, 4, 4, (int)c, g, np[0], np[0], nullptr, dwt[0] + (int64_t)k * np[0],
                 np[0], 0, 1);
            gemm(rows_sum, np[0], 1, nbc, kin[1], t.w1z, t.ldw1z, kpad, nullptr, tmp, kpad, 0, 0);
            for (int64_t j = 0; j < nbc; j++)
                for (int i = 0; i < k; i++) glat[(a0 + j) * k + i] += tmp[j * kpad + i];
        }
    }
done:
    for (int l = 0; l < last; l++) std::free(buf[l]);
    std::free(lv); std::free(pred); std::free(sg); std::free(g0);
    std::free(g1); std::free(zpart); std::free(rows_sum); std::free(tmp);
    return loss;
}

/* Register-only FMAs, 24 independent vector chains; the result depends on every one. */
double fma_loop(int64_t iters) {
    vf acc[24];
    vf x = broadcast(1.0000001f), y = broadcast(-1e-7f);
    for (int i = 0; i < 24; i++) acc[i] = broadcast((float)i);
    for (int64_t t = 0; t < iters; t++) {
#pragma GCC unroll 24
        for (int i = 0; i < 24; i++) acc[i] = acc[i] * x + y;
    }
    double s = 0;
    for (int i = 0; i < 24; i++)
        for (int j = 0; j < VW; j++) s += acc[i][j];
    return s;
}

const IsaKernels kTable = {UNIBTF_ISA, VW, gemm, decode, decode_basis, train, fma_loop};

}  // namespace

#ifdef UNIBTF_TARGETED  /* the getter runs before any CPU check: baseline code */
#pragma GCC pop_options
#endif

const IsaKernels *UNIBTF_GETTER() { return &kTable; }

}  // namespace unibtf
