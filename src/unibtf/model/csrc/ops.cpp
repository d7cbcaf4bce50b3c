/* The unibtf native kernels as torch operators (namespace `unibtf`): schemas, CPU
 * implementations and the choice of instruction-set variant.
 *
 * Built by unibtf/model/native.py through torch.utils.cpp_extension (one build for every
 * x86-64 CPU: kernels_{generic,avx2,avx512}.cpp each compile their own variant) and
 * loaded with torch.ops.load_library. At load the best variant the CPU runs is chosen
 * (`select_isa` changes it; native.py applies UNIBTF_NATIVE_ISA). The fake (meta)
 * kernels and the training loss's autograd formula are registered in native.py.
 *
 * Threads: a call splits its rows (or ABRDFs) into `threads` contiguous parts run on
 * torch's intra-op threads (at::parallel_for), each part through the chosen variant's
 * single-threaded kernels; the training pass sums its parts' gradients in part order,
 * so the result does not depend on the scheduling.
 */
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>
#include <torch/library.h>

#include <atomic>
#include <string>
#include <vector>

#include "kernels.h"

namespace unibtf {
namespace {

std::vector<const IsaKernels *> compiled() {
    std::vector<const IsaKernels *> all = {kernels_generic()};
#if defined(__x86_64__) || defined(_M_X64)
    all.push_back(kernels_avx2());
    all.push_back(kernels_avx512());
#endif
    return all;
}

bool supports(const std::string &isa) {
    if (isa == "generic") return true;
#if defined(__x86_64__) || defined(_M_X64)
    __builtin_cpu_init();
    if (isa == "avx2") return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    if (isa == "avx512")
        return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx2") &&
               __builtin_cpu_supports("fma");
#endif
    return false;
}

const IsaKernels *best() {
    const IsaKernels *pick = kernels_generic();
    for (const IsaKernels *k : compiled())
        if (supports(k->name)) pick = k;  /* compiled() lists them narrowest first */
    return pick;
}

std::atomic<const IsaKernels *> g_kernels{nullptr};

const IsaKernels &active() {
    const IsaKernels *k = g_kernels.load();
    if (!k) {
        k = best();
        g_kernels.store(k);
    }
    return *k;
}

/* ------------------------------------------------------------- the variant */
std::vector<std::string> isa_variants() {
    std::vector<std::string> names;
    for (const IsaKernels *k : compiled()) names.emplace_back(k->name);
    return names;
}

bool cpu_supports(std::string isa) { return supports(isa); }

std::string select_isa(std::string isa) {
    for (const IsaKernels *k : compiled()) {
        if (isa != k->name) continue;
        TORCH_CHECK_VALUE(supports(isa), "unibtf native kernels: this CPU cannot run the ",
                          isa, " variant");
        g_kernels.store(k);
        return isa;
    }
    TORCH_CHECK_VALUE(false, "unibtf native kernels: no variant named ", isa);
    return isa;
}

std::string selected_isa() { return active().name; }

int64_t vector_width() { return active().vector_width; }

/* ------------------------------------------------------------- checks */
void check_f32(const at::Tensor &t, const char *name, int64_t dims) {
    TORCH_CHECK_VALUE(t.scalar_type() == at::kFloat && t.device().is_cpu() && t.dim() == dims,
                      name, ": expected a ", dims, "-D float32 CPU tensor, got ", t.sizes(),
                      " ", t.scalar_type(), " on ", t.device());
}

/* a 2-D float32 CPU tensor with unit column stride (a copy where it has none) */
at::Tensor rows_of(const at::Tensor &t, const char *name) {
    check_f32(t, name, 2);
    return t.stride(1) == 1 ? t : t.contiguous();
}

int64_t round_up(int64_t n, int64_t m) { return (n + m - 1) / m * m; }

std::vector<int64_t> split(int64_t n, int64_t parts) {
    std::vector<int64_t> cuts(parts + 1);
    for (int64_t i = 0; i <= parts; i++) cuts[i] = n * i / parts;
    return cuts;
}

/* Run part(r0, r1) on min(threads, n) contiguous row parts of n rows on the intra-op
 * threads; false when any part returned non-zero (out of memory). */
template <typename Part>
bool run_row_parts(int64_t n, int64_t threads, Part part) {
    int64_t parts = std::max<int64_t>(1, std::min(threads, n));
    std::vector<int64_t> cuts = split(n, parts);
    std::atomic<int> status{0};
    at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; p++)
            if (part(cuts[p], cuts[p + 1]) != 0) status.store(-1);
    });
    return status.load() == 0;
}

/* ------------------------------------------------------------- GEMM */
void gemm_into(at::Tensor out, const at::Tensor &a, const at::Tensor &b,
               const c10::optional<at::Tensor> &bias, bool relu, bool accumulate,
               int64_t threads) {
    const IsaKernels &kern = active();
    check_f32(a, "gemm: a", 2);
    check_f32(b, "gemm: b", 2);
    check_f32(out, "gemm: out", 2);
    int64_t m = a.size(0), k = a.size(1), n = b.size(1), vw = kern.vector_width;
    bool bias_ok = !bias || (bias->scalar_type() == at::kFloat && bias->device().is_cpu() &&
                             bias->dim() == 1 && bias->size(0) == n && bias->is_contiguous());
    TORCH_CHECK_VALUE(b.size(0) == k && out.size(0) == m && out.size(1) == n && n % vw == 0 &&
                          b.stride(1) == 1 && out.stride(1) == 1 && bias_ok,
                      "gemm: a ", a.sizes(), ", b ", b.sizes(), ", out ", out.sizes(),
                      ": float32 CPU, unit column strides, widths multiples of ", vw);
    TORCH_CHECK_VALUE(k <= INT32_MAX, "gemm: inner dimension ", k, " too large");
    const float *pa = a.data_ptr<float>(), *pb = b.data_ptr<float>();
    const float *pbias = bias ? bias->data_ptr<float>() : nullptr;
    float *pc = out.data_ptr<float>();
    int64_t sa = a.stride(0), sk = a.stride(1), ldb = b.stride(0), ldc = out.stride(0);
    constexpr int64_t kTile = 6;  /* parts of whole register tiles */
    int64_t tiles = (m + kTile - 1) / kTile;
    int64_t parts = std::max<int64_t>(1, std::min<int64_t>(threads, tiles));
    at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; p++) {
            int64_t r0 = std::min(m, tiles * p / parts * kTile),
                    r1 = std::min(m, tiles * (p + 1) / parts * kTile);
            if (r1 > r0)
                kern.gemm(pa + r0 * sa, sa, sk, r1 - r0, (int)k, pb, ldb, (int)n, pbias,
                          pc + r0 * ldc, ldc, relu, accumulate);
        }
    });
}

at::Tensor gemm(const at::Tensor &a, const at::Tensor &b, const c10::optional<at::Tensor> &bias,
                bool relu, int64_t threads) {
    check_f32(a, "gemm: a", 2);
    check_f32(b, "gemm: b", 2);
    at::Tensor out = at::empty({a.size(0), b.size(1)}, a.options());
    gemm_into(out, a, b, bias, relu, false, threads);
    return out;
}

/* ------------------------------------------------------------- decoder inference */
at::Tensor decode(const at::Tensor &latents, const at::Tensor &light_s, const at::Tensor &view_s,
                  at::TensorList weights_t, at::TensorList biases, at::IntArrayRef in_features,
                  int64_t outputs, int64_t chunk, int64_t threads) {
    const IsaKernels &kern = active();
    at::Tensor z = rows_of(latents, "decode: latents"), ls = rows_of(light_s, "decode: light_s"),
               vs = rows_of(view_s, "decode: view_s");
    int64_t n = z.size(0), k = z.size(1), layers = (int64_t)weights_t.size();
    TORCH_CHECK_VALUE(ls.size(0) == n && ls.size(1) == 2 && vs.size(0) == n && vs.size(1) == 2,
                      "decode: light_s ", ls.sizes(), " and view_s ", vs.sizes(),
                      " must be [", n, ", 2]");
    TORCH_CHECK_VALUE(layers >= 1 && layers <= kMaxLayers && (int64_t)biases.size() == layers &&
                          (int64_t)in_features.size() == layers,
                      "decode: ", layers, " weights, ", biases.size(), " biases, ",
                      in_features.size(), " input widths: expected 1..", kMaxLayers, " of each");
    TORCH_CHECK_VALUE(in_features[0] == k + 4, "decode: latents ", z.sizes(),
                      " do not match a k = ", in_features[0] - 4, " decoder");
    DecodeArgs d{};
    d.n = n; d.k = (int)k; d.nlayers = (int)layers; d.chunk = chunk;
    int64_t prev = k + 4;
    for (int64_t l = 0; l < layers; l++) {
        const at::Tensor &w = weights_t[l], &b = biases[l];
        check_f32(w, "decode: weights_t", 2);
        check_f32(b, "decode: biases", 1);
        int64_t np = w.size(1);
        TORCH_CHECK_VALUE(w.stride(1) == 1 && np % kern.vector_width == 0 &&
                              w.size(0) >= in_features[l] && in_features[l] <= prev &&
                              b.size(0) == np && b.is_contiguous(),
                          "decode: layer ", l, " W^T ", w.sizes(), " bias ", b.sizes(),
                          ": expected [>= ", in_features[l], ", a multiple of ",
                          kern.vector_width, "] with unit column stride and a bias of that width");
        d.kin[l] = (int)in_features[l];
        d.np[l] = (int)np;
        d.wt[l] = w.data_ptr<float>();
        d.ldw[l] = w.stride(0);
        d.bias[l] = b.data_ptr<float>();
        prev = np;
    }
    TORCH_CHECK_VALUE(outputs >= 1 && outputs <= prev, "decode: ", outputs,
                      " outputs from a last layer of width ", prev);
    at::Tensor out = at::empty({n, outputs}, z.options());
    d.z = z.data_ptr<float>(); d.ldz = z.stride(0);
    d.ls = ls.data_ptr<float>(); d.ldl = ls.stride(0);
    d.vs = vs.data_ptr<float>(); d.ldv = vs.stride(0);
    d.out = out.data_ptr<float>(); d.ldo = out.stride(0); d.nout = (int)outputs;
    if (n == 0) return out;
    bool ok = run_row_parts(n, threads, [&](int64_t r0, int64_t r1) {
        return kern.decode(d, r0, r1);
    });
    TORCH_CHECK(ok, "native decode of ", n, " rows: out of memory");
    return out;
}

/* ------------------------------------------------------------- basis decoder inference */
/* `what`'s layers into `st` with the checks of `decode`: the first reads `first_in`
 * columns; returns the last layer's padded width. */
int64_t layer_stack(LayerStack &st, at::TensorList weights_t, at::TensorList biases,
                    at::IntArrayRef in_features, int64_t first_in, const char *what,
                    int64_t vw) {
    int64_t layers = (int64_t)weights_t.size();
    TORCH_CHECK_VALUE(layers <= kMaxLayers && (int64_t)biases.size() == layers &&
                          (int64_t)in_features.size() == layers,
                      "decode_basis: ", what, ": ", layers, " weights, ", biases.size(),
                      " biases, ", in_features.size(), " input widths: expected up to ",
                      kMaxLayers, " of each");
    TORCH_CHECK_VALUE(layers == 0 || in_features[0] == first_in, "decode_basis: ", what,
                      " reads ", layers ? in_features[0] : 0, " inputs, not ", first_in);
    st.nlayers = (int)layers;
    int64_t prev = first_in;
    for (int64_t l = 0; l < layers; l++) {
        const at::Tensor &w = weights_t[l], &b = biases[l];
        check_f32(w, "decode_basis: weights_t", 2);
        check_f32(b, "decode_basis: biases", 1);
        int64_t np = w.size(1);
        TORCH_CHECK_VALUE(w.stride(1) == 1 && np % vw == 0 && w.size(0) >= in_features[l] &&
                              in_features[l] >= 1 && in_features[l] <= prev &&
                              b.size(0) == np && b.is_contiguous(),
                          "decode_basis: ", what, " layer ", l, " W^T ", w.sizes(), " bias ",
                          b.sizes(), ": expected [>= ", in_features[l], ", a multiple of ", vw,
                          "] with unit column stride and a bias of that width");
        st.kin[l] = (int)in_features[l];
        st.np[l] = (int)np;
        st.wt[l] = w.data_ptr<float>();
        st.ldw[l] = w.stride(0);
        st.bias[l] = b.data_ptr<float>();
        prev = np;
    }
    return prev;
}

/* The basis decoder on latents and either light_s, view_s [n, 2] (the stereographic
 * inputs; `features` undefined) or `features` [n, F] (any direction encoding's, computed
 * by the caller; light_s, view_s undefined): the checks, then the rows in `threads`
 * parts. `op` names the operator in the errors. */
at::Tensor basis_rows(const char *op, const at::Tensor &latents, const at::Tensor &light_s,
                      const at::Tensor &view_s, const at::Tensor &features,
                      at::TensorList weights_t, at::TensorList biases,
                      at::IntArrayRef in_features, at::TensorList coef_weights_t,
                      at::TensorList coef_biases, at::IntArrayRef coef_in_features,
                      int64_t basis_size, int64_t chunk, int64_t threads) {
    const IsaKernels &kern = active();
    const int64_t vw = kern.vector_width;
    at::Tensor z = rows_of(latents, "decode_basis: latents"), ls, vs, x;
    int64_t n = z.size(0), k = z.size(1), m = basis_size, mp = round_up(m, vw), inputs = 4;
    if (features.defined()) {
        x = rows_of(features, "decode_basis_features: features");
        inputs = x.size(1);
        TORCH_CHECK_VALUE(x.size(0) == n && inputs >= 1 && inputs <= INT32_MAX,
                          op, ": features ", x.sizes(), " must be [", n, ", F >= 1]");
    } else {
        ls = rows_of(light_s, "decode_basis: light_s");
        vs = rows_of(view_s, "decode_basis: view_s");
        TORCH_CHECK_VALUE(ls.size(0) == n && ls.size(1) == 2 && vs.size(0) == n &&
                              vs.size(1) == 2,
                          op, ": light_s ", ls.sizes(), " and view_s ", vs.sizes(),
                          " must be [", n, ", 2]");
    }
    TORCH_CHECK_VALUE(m >= 1 && k >= 1, op, ": basis size ", m, ", latent size ", k);
    BasisDecodeArgs d{};
    TORCH_CHECK_VALUE(!weights_t.empty(), op, ": no basis layers");
    int64_t last = layer_stack(d.basis, weights_t, biases, in_features, inputs,
                               "the basis MLP", vw);
    TORCH_CHECK_VALUE(last == vw + 3 * mp, op, ": the basis MLP's last layer is ",
                      last, " wide; a basis of ", m, " functions takes ", vw + 3 * mp,
                      " (h_0, then M = ", m, " rounded up to ", mp, " per channel)");
    if (coef_weights_t.empty()) {
        TORCH_CHECK_VALUE(k == m, op, ": latents ", z.sizes(), " for c = z with M = ",
                          m, " (a k = ", m, " decoder)");
        d.coef.nlayers = 0;
    } else {
        int64_t cw = layer_stack(d.coef, coef_weights_t, coef_biases, coef_in_features, k,
                                 "the coefficient MLP (latents)", vw);
        TORCH_CHECK_VALUE(cw == mp, op, ": the coefficient MLP gives ", cw,
                          " columns for M = ", m, " (padded: ", mp, ")");
    }
    at::Tensor out = at::empty({n, 3}, z.options());
    d.n = n; d.k = (int)k; d.m = (int)m; d.mp = (int)mp; d.chunk = chunk;
    d.z = z.data_ptr<float>(); d.ldz = z.stride(0);
    if (x.defined()) {
        d.x = x.data_ptr<float>(); d.ldx = x.stride(0); d.nx = (int)inputs;
    } else {
        d.ls = ls.data_ptr<float>(); d.ldl = ls.stride(0);
        d.vs = vs.data_ptr<float>(); d.ldv = vs.stride(0);
    }
    d.out = out.data_ptr<float>(); d.ldo = out.stride(0);
    if (n == 0) return out;
    bool ok = run_row_parts(n, threads, [&](int64_t r0, int64_t r1) {
        return kern.decode_basis(d, r0, r1);
    });
    TORCH_CHECK(ok, "native basis decode of ", n, " rows: out of memory");
    return out;
}

at::Tensor decode_basis(const at::Tensor &latents, const at::Tensor &light_s,
                        const at::Tensor &view_s, at::TensorList weights_t,
                        at::TensorList biases, at::IntArrayRef in_features,
                        at::TensorList coef_weights_t, at::TensorList coef_biases,
                        at::IntArrayRef coef_in_features, int64_t basis_size, int64_t chunk,
                        int64_t threads) {
    return basis_rows("decode_basis", latents, light_s, view_s, at::Tensor(), weights_t,
                      biases, in_features, coef_weights_t, coef_biases, coef_in_features,
                      basis_size, chunk, threads);
}

at::Tensor decode_basis_features(const at::Tensor &latents, const at::Tensor &features,
                                 at::TensorList weights_t, at::TensorList biases,
                                 at::IntArrayRef in_features, at::TensorList coef_weights_t,
                                 at::TensorList coef_biases, at::IntArrayRef coef_in_features,
                                 int64_t basis_size, int64_t chunk, int64_t threads) {
    return basis_rows("decode_basis_features", latents, at::Tensor(), at::Tensor(), features,
                      weights_t, biases, in_features, coef_weights_t, coef_biases,
                      coef_in_features, basis_size, chunk, threads);
}

/* ------------------------------------------------------------- decoder training */
std::tuple<at::Tensor, at::Tensor, std::vector<at::Tensor>, std::vector<at::Tensor>>
decoder_loss(const at::Tensor &latents, const at::Tensor &light_s, const at::Tensor &view_s,
             const at::Tensor &targets, at::TensorList weights, at::TensorList biases,
             double normaliser, std::string loss, int64_t chunk, int64_t threads) {
    const IsaKernels &kern = active();
    const int64_t vw = kern.vector_width;
    check_f32(latents, "decoder_loss: latents", 2);
    check_f32(light_s, "decoder_loss: light_s", 3);
    check_f32(view_s, "decoder_loss: view_s", 3);
    check_f32(targets, "decoder_loss: targets", 3);
    TORCH_CHECK_VALUE(loss == "l1" || loss == "l2",
                      "decoder_loss: loss must be 'l1' or 'l2', got '", loss, "'");
    at::Tensor z = latents.contiguous(), ls = light_s.contiguous(), vs = view_s.contiguous(),
               tg = targets.contiguous();
    int64_t nb = tg.size(0), L = tg.size(1), k = z.size(1), layers = (int64_t)weights.size();
    TORCH_CHECK_VALUE(z.size(0) == nb && ls.size(0) == nb && ls.size(1) == L && ls.size(2) == 2 &&
                          vs.sizes() == ls.sizes(),
                      "decoder_loss: shapes latents ", z.sizes(), ", light_s ", ls.sizes(),
                      ", view_s ", vs.sizes(), ", targets ", tg.sizes(), " do not match");
    TORCH_CHECK_VALUE(layers >= 2 && layers <= kMaxLayers && (int64_t)biases.size() == layers,
                      "decoder_loss: ", layers, " weights and ", biases.size(),
                      " biases: expected 2..", kMaxLayers, " layers");
    /* pack: W^T [in, np] and bias [np] (np = out rounded up to the vector width), the
     * backward's W [out, np_prev], layer 0's latent columns [out_0, round_up(k)] */
    TrainArgs t{};
    std::vector<at::Tensor> keep, dwt, db;
    int64_t prev_np = 0, prev_out = k + 4;
    for (int64_t l = 0; l < layers; l++) {
        const at::Tensor &w = weights[l], &b = biases[l];
        check_f32(w, "decoder_loss: weights", 2);
        check_f32(b, "decoder_loss: biases", 1);
        int64_t out = w.size(0), in = w.size(1), np = round_up(out, vw);
        TORCH_CHECK_VALUE(in == prev_out && b.size(0) == out,
                          "decoder_loss: layer ", l, " weight ", w.sizes(), " bias ", b.sizes(),
                          " after an input of width ", prev_out,
                          l == 0 ? " (k + 4: the stereographic decoder)" : "");
        at::Tensor wt = at::zeros({in, np}, w.options());
        wt.narrow(1, 0, out).copy_(w.t());
        at::Tensor bp = at::zeros({np}, w.options());
        bp.narrow(0, 0, out).copy_(b);
        t.kin[l] = (int)in;
        t.np[l] = (int)np;
        t.wt[l] = wt.data_ptr<float>();
        t.ldwt[l] = wt.stride(0);
        t.bias[l] = bp.data_ptr<float>();
        if (l >= 1) {
            at::Tensor wb = at::zeros({out, prev_np}, w.options());
            wb.narrow(1, 0, in).copy_(w);
            t.w[l] = wb.data_ptr<float>();
            t.ldw[l] = wb.stride(0);
            keep.push_back(wb);
        }
        keep.push_back(wt);
        keep.push_back(bp);
        prev_np = np;
        prev_out = out;
    }
    int64_t nout = weights[layers - 1].size(0);
    TORCH_CHECK_VALUE(tg.size(2) == nout, "decoder_loss: targets ", tg.sizes(),
                      " for a decoder of ", nout, " outputs");
    int64_t kpad = round_up(k, vw);
    at::Tensor w1z = at::zeros({weights[0].size(0), kpad}, weights[0].options());
    w1z.narrow(1, 0, k).copy_(weights[0].narrow(1, 0, k));
    t.nb = nb; t.L = L; t.k = (int)k; t.nlayers = (int)layers; t.nout = (int)nout;
    t.z = z.data_ptr<float>(); t.ls = ls.data_ptr<float>(); t.vs = vs.data_ptr<float>();
    t.targets = tg.data_ptr<float>();
    t.w1z = w1z.data_ptr<float>(); t.ldw1z = w1z.stride(0); t.kpad = (int)kpad;
    t.squared = loss == "l2";
    t.chunk = chunk;

    int64_t parts = std::max<int64_t>(1, std::min(threads, nb));
    std::vector<int64_t> cuts = split(nb, parts);
    std::vector<std::vector<at::Tensor>> acc_w(parts), acc_b(parts);
    for (int64_t p = 0; p < parts; p++)
        for (int64_t l = 0; l < layers; l++) {
            acc_w[p].push_back(at::zeros({t.kin[l], t.np[l]}, z.options()));
            acc_b[p].push_back(at::zeros({t.np[l]}, z.options()));
        }
    at::Tensor g_lat = at::zeros({nb, k}, z.options());
    std::vector<double> sums(parts, 0.0);
    std::vector<int> status(parts, 0);
    at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; p++) {
            float *pw[kMaxLayers], *pb[kMaxLayers];
            for (int64_t l = 0; l < layers; l++) {
                pw[l] = acc_w[p][l].data_ptr<float>();
                pb[l] = acc_b[p][l].data_ptr<float>();
            }
            sums[p] = kern.train(t, cuts[p], cuts[p + 1], pw, pb, g_lat.data_ptr<float>(),
                                 &status[p]);
        }
    });
    double total = 0.0;
    for (int64_t p = 0; p < parts; p++) {
        TORCH_CHECK(status[p] == 0, "native decoder training pass on ", nb, " x ", L,
                    " rows: out of memory");
        total += sums[p];
        if (p > 0)
            for (int64_t l = 0; l < layers; l++) {
                acc_w[0][l].add_(acc_w[p][l]);
                acc_b[0][l].add_(acc_b[p][l]);
            }
    }
    double scale = 1.0 / normaliser;
    for (int64_t l = 0; l < layers; l++) {
        int64_t out = weights[l].size(0);
        dwt.push_back(acc_w[0][l].narrow(1, 0, out).t().mul(scale).contiguous());
        db.push_back(acc_b[0][l].narrow(0, 0, out).mul(scale));
    }
    at::Tensor value = at::empty({}, z.options());
    value.fill_(total * scale);
    return {value, g_lat.mul_(scale), dwt, db};
}

/* ------------------------------------------------------------- FMA peak */
double fma_peak(int64_t iterations, int64_t threads) {
    const IsaKernels &kern = active();
    int64_t parts = std::max<int64_t>(1, threads);
    std::vector<double> sums(parts, 0.0);
    at::parallel_for(0, parts, 1, [&](int64_t p0, int64_t p1) {
        for (int64_t p = p0; p < p1; p++) sums[p] = kern.fma_loop(iterations);
    });
    double s = 0.0;
    for (double v : sums) s += v;
    return s;
}

}  // namespace
}  // namespace unibtf

TORCH_LIBRARY(unibtf, m) {
    m.def("isa_variants() -> str[]", &unibtf::isa_variants);
    m.def("cpu_supports(str isa) -> bool", &unibtf::cpu_supports);
    m.def("select_isa(str isa) -> str", &unibtf::select_isa);
    m.def("selected_isa() -> str", &unibtf::selected_isa);
    m.def("vector_width() -> int", &unibtf::vector_width);
    m.def("fma_peak(int iterations, int threads=1) -> float", &unibtf::fma_peak);
    m.def("gemm(Tensor a, Tensor b, Tensor? bias=None, bool relu=False, int threads=1) -> Tensor");
    m.def("gemm_into(Tensor(a!) out, Tensor a, Tensor b, Tensor? bias=None, bool relu=False, "
          "bool accumulate=False, int threads=1) -> ()");
    m.def("decode(Tensor latents, Tensor light_s, Tensor view_s, Tensor[] weights_t, "
          "Tensor[] biases, int[] in_features, int outputs, int chunk=512, int threads=1) "
          "-> Tensor");
    m.def("decode_basis(Tensor latents, Tensor light_s, Tensor view_s, Tensor[] weights_t, "
          "Tensor[] biases, int[] in_features, Tensor[] coef_weights_t, Tensor[] coef_biases, "
          "int[] coef_in_features, int basis_size, int chunk=256, int threads=1) -> Tensor");
    m.def("decode_basis_features(Tensor latents, Tensor features, Tensor[] weights_t, "
          "Tensor[] biases, int[] in_features, Tensor[] coef_weights_t, Tensor[] coef_biases, "
          "int[] coef_in_features, int basis_size, int chunk=256, int threads=1) -> Tensor");
    m.def("decoder_loss(Tensor latents, Tensor light_s, Tensor view_s, Tensor targets, "
          "Tensor[] weights, Tensor[] biases, float normaliser, str loss, int chunk, int threads) "
          "-> (Tensor, Tensor, Tensor[], Tensor[])");  /* no defaults: autograd's input spec */
}

TORCH_LIBRARY_IMPL(unibtf, CPU, m) {
    m.impl("gemm", &unibtf::gemm);
    m.impl("gemm_into", &unibtf::gemm_into);
    m.impl("decode", &unibtf::decode);
    m.impl("decode_basis", &unibtf::decode_basis);
    m.impl("decode_basis_features", &unibtf::decode_basis_features);
    m.impl("decoder_loss", &unibtf::decoder_loss);
}
