/* unibtf native CPU kernels: the interface every ISA variant implements.
 *
 * The kernels themselves (kernels_impl.h) are plain C++ on raw float pointers, compiled
 * once per instruction set (kernels_generic.cpp, kernels_avx2.cpp, kernels_avx512.cpp,
 * each with its own `#pragma GCC target`), so that one build runs on any x86-64 CPU;
 * ops.cpp picks a variant at load (`select_isa`) and binds them as torch operators.
 *
 * Layout: activations row-major [rows, width] with a row stride; weights transposed,
 * W^T [K, NP] row-major with row stride ldw and NP a multiple of the variant's vector
 * width (columns beyond a layer's real width zero, so they produce exact zeros).
 */
#pragma once

#include <cstdint>

namespace unibtf {

constexpr int kMaxLayers = 16;

/* The decoder's inference on rows [0, n): x = [z, light, view] -> nlayers dense layers
 * (ReLU after all but the last, NaN-propagating) -> the first nout columns into out. */
struct DecodeArgs {
    int64_t n;
    int k;
    const float *z; int64_t ldz;
    const float *ls; int64_t ldl;
    const float *vs; int64_t ldv;
    int nlayers;
    int kin[kMaxLayers];  /* real input width of each layer (rows of wt read) */
    int np[kMaxLayers];   /* padded output width, a multiple of the vector width */
    const float *wt[kMaxLayers]; int64_t ldw[kMaxLayers];
    const float *bias[kMaxLayers];
    float *out; int64_t ldo; int nout;
    int64_t chunk;
};

/* The decoder's training loss (L1 or squared) on nb ABRDFs x L pairs with its gradient,
 * forward and backward together. Rows: z [nb, k]; ls, vs [nb * L, 2]; targets
 * [nb * L, nout]; all contiguous. Layer l: forward wt[l] [>= kin[l], np[l]] (row stride
 * ldwt[l]) and bias[l] [np[l]]; backward w[l] = W_l [>= real out_l, np[l - 1]] (row
 * stride ldw[l]) for l >= 1, and w1z = W_0's latent columns [>= kin[1], kpad]. */
struct TrainArgs {
    int64_t nb, L;
    int k;
    const float *z, *ls, *vs, *targets;
    int nlayers;
    int kin[kMaxLayers], np[kMaxLayers];
    const float *wt[kMaxLayers]; int64_t ldwt[kMaxLayers];
    const float *bias[kMaxLayers];
    const float *w[kMaxLayers]; int64_t ldw[kMaxLayers];
    const float *w1z; int64_t ldw1z; int kpad;
    int nout;
    int squared;  /* 0: sum |d|, gradient sign(d); 1: sum d^2, gradient 2 d */
    int64_t chunk;
};

/* The basis decoder's inference (unibtf/model/basis_decoder.py) on rows [0, n):
 *   rgb = h_0(l, v) + sum_j c_j(z) h_j(l, v),
 * h = the basis MLP on the direction features (the `basis` layers: ReLU after all but
 * the last): [light, view] (4 inputs: the stereographic encoding) where x is null, else
 * the rows of x [n, nx] (any encoding's features, computed by the caller; the first
 * layer reads nx inputs, so its W^T has nx rows: no padding of the input width),
 * c = z (ncoef 0: M = k) or the coefficient MLP on z (the `coef` layers, ReLU after all
 * but the last; its last layer's padded width is mp). The basis MLP's last layer has
 * np = vw + 3 mp columns: [h_0 r, g, b, zeros to the vector width | h_1..h_M of r,
 * zeros to mp | the same of g | of b] (mp = M rounded up to the vector width; the
 * 1 / sqrt(M) scale already in its weights). Columns beyond a real width are zeros. */
struct LayerStack {
    int nlayers;
    int kin[kMaxLayers];  /* real input width of each layer (rows of wt read) */
    int np[kMaxLayers];   /* padded output width, a multiple of the vector width */
    const float *wt[kMaxLayers]; int64_t ldw[kMaxLayers];
    const float *bias[kMaxLayers];
};

struct BasisDecodeArgs {
    int64_t n;
    int k, m, mp;  /* latent size, basis size M, M padded to the vector width */
    const float *z; int64_t ldz;
    const float *ls; int64_t ldl;
    const float *vs; int64_t ldv;
    const float *x; int64_t ldx; int nx;  /* the features [n, nx], or null: ls, vs */
    LayerStack basis, coef;  /* coef.nlayers 0: c = z */
    float *out; int64_t ldo;  /* [n, 3] */
    int64_t chunk;
};

struct IsaKernels {
    const char *name;
    int vector_width;
    /* c[M, NP] (op)= act(init + A @ b[K, NP]), A[i, k] = a[i*sa + k*sk]; init = c
     * (acc = 1), else bias, else 0; act = NaN-propagating ReLU. One thread. */
    void (*gemm)(const float *a, int64_t sa, int64_t sk, int64_t M, int K, const float *b,
                 int64_t ldb, int NP, const float *bias, float *c, int64_t ldc, int act,
                 int acc);
    /* DecodeArgs rows [r0, r1) in this thread; 0, or -1 when memory ran out. */
    int (*decode)(const DecodeArgs &args, int64_t r0, int64_t r1);
    /* BasisDecodeArgs rows [r0, r1) in this thread; 0, or -1 when memory ran out. */
    int (*decode_basis)(const BasisDecodeArgs &args, int64_t r0, int64_t r1);
    /* TrainArgs ABRDFs [a0, a1) in this thread: adds the weight gradients into dwt[l]
     * [kin[l], np[l]] and db[l] [np[l]], the latents' into g_latents [nb, k] (rows a0..);
     * returns the loss sum; *status = -1 when memory ran out. */
    double (*train)(const TrainArgs &args, int64_t a0, int64_t a1, float *const *dwt,
                    float *const *db, float *g_latents, int *status);
    /* iters x 24 x vector_width register-only FMAs; a checksum. */
    double (*fma_loop)(int64_t iters);
};

const IsaKernels *kernels_generic();
#if defined(__x86_64__) || defined(_M_X64)
const IsaKernels *kernels_avx2();
const IsaKernels *kernels_avx512();
#endif

}  // namespace unibtf
