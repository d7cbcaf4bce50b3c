"""The basis decoder's native kernels (ops ``unibtf::decode_basis`` on s(light), s(view)
and ``unibtf::decode_basis_features`` on another direction encoding's features): on every
variant this CPU runs they equal the torch definition (`BasisDecoder._forward_reference`)
for c = z and for a coefficient MLP, at row counts off the vector width and the chunk,
on 1 and 2 threads, NaN rows included, for the stereographic, "half" (L = 2) and
"fourier" (L = 3) encodings, the latter over several feature blocks; `BasisDecoder`
takes them in inference only (training stays on autograd), by default for every
encoding; `UniversalCodec.decode` of the shipped k = 32 weights and of a half-encoded
codec of the shipped k = 256 shape runs them and equals the torch path, as does, on
every variant, the shipped k = 256 adapted to 32 with its output layer reading 2 hidden
layers (hidden widths 512, 710) and a random codec of that shape; their fake
kernels give the shapes; bad inputs are refused with the reason."""

import copy
import dataclasses
import pickle

import numpy as np
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.fx.experimental.proxy_tensor import make_fx

from basis_codecs import hemisphere, shipped_k256_adapted
from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig, UniversalCodec, basis_decoder, model_preset
from unibtf.model.basis_decoder import BasisDecoder
from unibtf.model.codec import default_weights_dir
from unibtf.model.decoder import direction_features, require_consumable, require_stereographic
from unibtf.model.native import NativeKernels
from unibtf.sampling import stereographic


def _decoder(k=8, basis_size=0, seed=0, encoding="stereographic", frequencies=4):
    torch.manual_seed(seed)
    cfg = CodecConfig(**{**model_preset("cpu", k).to_dict(), "decoder_kind": "basis",
                         "basis_size": basis_size, "direction_encoding": encoding,
                         "direction_frequencies": frequencies})
    dec = UniversalCodec(cfg).eval().decoder
    with torch.no_grad():  # non-zero biases, so that h_0's and the padding's are exercised
        for layer in dec.linear_layers():
            layer.bias.normal_(0.0, 0.1)
    return dec


def _rows(n, k=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, k, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            torch.rand(n, 2, generator=g) * 2 - 1)


def _hemisphere(n, g):
    """n unit vectors of the upper hemisphere (up to ~87 degrees), [n, 3]."""
    d = torch.randn(n, 3, generator=g)
    d[:, 2] = d[:, 2].abs() + 0.05
    return torch.nn.functional.normalize(d, dim=1)


def _hemisphere_rows(n, k=8, seed=0):
    """Latents [n, k] and the stereographic coordinates of random upper-hemisphere light
    and view directions [n, 2] each (where the encodings' features are defined)."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, k, generator=g)
    return z, stereographic(_hemisphere(n, g)), stereographic(_hemisphere(n, g))


def _close(a, b):
    """Float rounding only: 1e-5 of the output's scale."""
    scale = float(b[torch.isfinite(b)].abs().max())
    assert scale > 0.05  # not a trivial decoder
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * scale, equal_nan=True)


def _fast_paths_equal_the_reference(dec, rows, op, chunks):
    """1, 7 and 4099 rows (``rows(n, seed=n)``) through `_forward_fast` on 1 and 2 threads
    and in chunks of 5, and through ``op(z, ls, vs, chunk=, threads=2)`` at ``chunks``,
    against `_forward_reference`: the last rows and their reference."""
    for n in (1, 7, 4099):
        z, ls, vs = rows(n, seed=n)
        with torch.inference_mode():
            ref = dec._forward_reference(z, ls, vs)
            for workers in (1, 2):
                _close(dec._forward_fast(z, ls, vs, native=True, workers=workers), ref)
            _close(dec._forward_fast(z, ls, vs, native=True, chunk=5), ref)
            for chunk in chunks:
                _close(op(z, ls, vs, chunk=chunk, threads=2), ref)
    return z, ls, vs, ref


@pytest.mark.parametrize("basis_size", [0, 20], ids=["c=z", "coefficient-mlp-20"])
def test_every_variant_equals_the_reference(variant, native_kernels, basis_size):
    """M = k = 8 and M = 20 (not a multiple of 8 or 16: padded blocks); 1, 7 and 4099
    rows (off the vector width, the register tile and the chunk) through `_forward_fast`
    on 1 and 2 threads (4099 rows: two parts), and the operator on 2 threads with odd
    chunks (two parts of 7 rows each)."""
    width = {"generic": 4, "avx2": 8, "avx512": 16}[variant]
    assert native_kernels.isa == variant and native_kernels.vector_width == width
    dec = _decoder(8, basis_size)
    w = dec._native_weights()
    assert w.vector_width == width and w.weights_t[-1].shape[1] % width == 0
    _fast_paths_equal_the_reference(
        dec, _rows, lambda z, ls, vs, **kw: native_kernels.decode_basis(w, z, ls, vs, **kw),
        chunks=(3, 7, 64))
    z, ls, vs = _rows(14, seed=3)
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
        one = native_kernels.decode_basis(w, z, ls, vs, chunk=4, threads=1)
        two = native_kernels.decode_basis(w, z, ls, vs, chunk=4, threads=2)
    torch.testing.assert_close(two, one, rtol=0, atol=0)  # rows split, same arithmetic
    _close(one, ref)


def _nan_stays_in_its_row(dec, z, ls, vs):
    """NaN put in rows 10 (latent), 4000 (light) and 4999 (view) of 5000: NaN in those
    rows of the reference and of `_forward_fast` on 2 threads, the other rows finite and
    equal."""
    z[10, 0] = float("nan")
    ls[4000, 1] = float("nan")
    vs[4999, 0] = float("nan")
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
        fast = dec._forward_fast(z, ls, vs, native=True, workers=2)
    bad = torch.zeros(5000, dtype=torch.bool)
    bad[[10, 4000, 4999]] = True
    assert torch.isnan(ref[bad]).all() and torch.isnan(fast[bad]).all()
    assert torch.isfinite(fast[~bad]).all()
    _close(fast[~bad], ref[~bad])


def test_a_nan_input_decodes_to_nan_in_its_row_only(variant, native_kernels):
    for basis_size in (0, 20):
        _nan_stays_in_its_row(_decoder(8, basis_size), *_rows(5000))


def _count_native_calls(monkeypatch, op="decode_basis",
                        record=lambda args, kwargs: kwargs.get("threads")):
    """The calls of `NativeKernels`.``op`` from now on, each as ``record(args, kwargs)``
    (its threads unless told)."""
    calls = []
    original = getattr(NativeKernels, op)

    def counting(self, *args, **kwargs):
        calls.append(record(args, kwargs))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(NativeKernels, op, counting)
    return calls


def test_inference_takes_the_native_kernel_and_training_autograd(native_kernels, monkeypatch):
    calls = _count_native_calls(monkeypatch)
    dec = _decoder(8, 20)
    z, ls, vs = _rows(300)
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
        fast = dec(z, ls, vs)
    assert len(calls) == 1
    _close(fast, ref)
    with torch.no_grad():
        _close(dec(z, ls, vs), ref)
    assert len(calls) == 2
    with torch.inference_mode():  # native=False: the torch definition, bit for bit
        torch.testing.assert_close(dec._forward_fast(z, ls, vs, native=False), ref,
                                   rtol=0, atol=0)
    assert len(calls) == 2
    dec.train()
    out = dec(z, ls, vs)  # autograd records: the torch definition
    assert len(calls) == 2 and out.requires_grad
    out.sum().backward()
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for p in dec.parameters())
    assert len(calls) == 2
    zd = z.double()  # another dtype: the torch definition
    with torch.inference_mode():
        assert dec.double()(zd, ls.double(), vs.double()).dtype == torch.float64
    assert len(calls) == 2


@pytest.mark.parametrize("encoding", ["stereographic", "half"])
def test_the_cached_weights_follow_parameter_writes_and_copies(native_kernels, encoding):
    dec = _decoder(8, 0, encoding=encoding, frequencies=2)
    z, ls, vs = _hemisphere_rows(50)
    with torch.inference_mode():
        before = dec(z, ls, vs)
    assert dec._native_weights() is dec._native_weights()  # cached
    with torch.no_grad():
        dec.net[-1].bias.data[:3] += 0.25  # h_0's: in place, no version bump through .data
    with torch.inference_mode():
        after = dec(z, ls, vs)
        _close(after, dec._forward_reference(z, ls, vs))
    torch.testing.assert_close(after - before, torch.full_like(after, 0.25), rtol=0, atol=1e-5)
    for clone in (copy.deepcopy(dec), pickle.loads(pickle.dumps(dec))):
        assert clone._native_cache is None
        with torch.inference_mode():
            torch.testing.assert_close(clone(z, ls, vs), after, rtol=0, atol=0)


def test_native_true_and_false_semantics(native_kernels, monkeypatch):
    """native=True runs every encoding (the features computed in torch), the default takes
    the native kernels for them too, native=False the torch definition bit for bit."""
    calls = _count_native_calls(monkeypatch, "decode_basis_features")
    fourier = _decoder(8, 0, encoding="fourier", frequencies=3)
    z, ls, vs = _hemisphere_rows(40)
    with torch.inference_mode():
        ref = fourier._forward_reference(z, ls, vs)
        _close(fourier._forward_fast(z, ls, vs, native=True), ref)
        assert len(calls) == 1
        _close(fourier(z, ls, vs), ref)  # the default: native too
        assert len(calls) == 2
        torch.testing.assert_close(fourier._forward_fast(z, ls, vs, native=False), ref,
                                   rtol=0, atol=0)
        assert len(calls) == 2
    dec = _decoder(8, 0)
    require_stereographic(dec, "the native decoder kernels", basis=True)  # no error
    require_consumable(fourier, "the native decoder kernels")  # no error: the basis kind
    with pytest.raises(UnibtfError, match="native training pass .*'basis' kind"):
        require_stereographic(dec, "the native training pass")


ENCODINGS = [("half", 2), ("fourier", 3)]
"""The other direction encodings the native path is tested on, (name, L): F = 40, 28."""


@pytest.mark.parametrize("encoding,frequencies", ENCODINGS, ids=["half-L2", "fourier-L3"])
@pytest.mark.parametrize("basis_size", [0, 20], ids=["c=z", "coefficient-mlp-20"])
def test_every_encoding_on_every_variant_equals_the_reference(variant, native_kernels,
                                                               monkeypatch, encoding,
                                                               frequencies, basis_size):
    """The basis MLP on F = 40 (half) or 28 (fourier) inputs: the first layer's W^T has F
    rows, unpadded; 1, 7 and 4099 rows at random upper-hemisphere directions through
    `_forward_fast` on 1 and 2 threads, 4099 rows also in feature blocks of 1,000 (five
    blocks, the last of 99 rows), and the operator with odd chunks on 2 threads."""
    width = {"generic": 4, "avx2": 8, "avx512": 16}[variant]
    dec = _decoder(8, basis_size, encoding=encoding, frequencies=frequencies)
    f = dec.direction_width
    assert f == {"half": 40, "fourier": 28}[encoding]
    w = dec._native_weights()
    assert w.vector_width == width and w.kin[0] == f and w.weights_t[0].shape[0] == f

    def features_op(z, ls, vs, **kw):
        feats = direction_features(ls, vs, encoding, frequencies)
        return native_kernels.decode_basis_features(w, z, feats, **kw)

    z, ls, vs, ref = _fast_paths_equal_the_reference(dec, _hemisphere_rows, features_op,
                                                     chunks=(3, 64))
    feats = direction_features(ls, vs, encoding, frequencies)
    blocks = _count_native_calls(monkeypatch, "decode_basis_features",
                                 lambda args, kwargs: args[2].shape[0])  # the feature rows
    monkeypatch.setattr(basis_decoder, "FEATURE_BLOCK", 1000)
    with torch.inference_mode():
        _close(dec._forward_fast(z, ls, vs, native=True, workers=2), ref)
    assert blocks == [1000] * 4 + [99]
    # the comparison can fail: the same features in another column order decode otherwise
    perm = torch.randperm(f, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode():
        wrong = native_kernels.decode_basis_features(w, z, feats[:, perm].contiguous())
    assert float((wrong - ref).abs().max()) > 1e-2 * float(ref.abs().max())


@pytest.mark.parametrize("encoding,frequencies", ENCODINGS, ids=["half-L2", "fourier-L3"])
def test_a_nan_direction_decodes_to_nan_in_its_row_under_every_encoding(
        variant, native_kernels, encoding, frequencies):
    _nan_stays_in_its_row(_decoder(8, 20, encoding=encoding, frequencies=frequencies),
                          *_hemisphere_rows(5000, seed=4))


def _decode_on_two_threads(codec, z, light, view):
    """``codec.decode`` with torch set to 2 threads (restored after)."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        return codec.decode(z, light, view)
    finally:
        torch.set_num_threads(threads)


def test_a_half_encoded_codec_of_the_shipped_k256_shape_decodes_natively(native_kernels,
                                                                         monkeypatch):
    """UniversalCodec.decode of a basis codec with the shipped cpu_k256 configuration
    (2 x 512 since session 14, M = 256) with the half encoding, L = 2 (random weights,
    biases N(0, 0.1^2)), on two threads: the native op, and the values of the torch
    definition."""
    shipped = UniversalCodec.load(default_weights_dir() / "cpu_k256.safetensors").config
    cfg = CodecConfig(**{**shipped.to_dict(), "direction_encoding": "half",
                         "direction_frequencies": 2})
    torch.manual_seed(1)
    codec = UniversalCodec(cfg).eval()
    assert codec.decoder.direction_width == 40 and codec.decoder.basis_size == 256
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            layer.bias.normal_(0.0, 0.1)
    calls = _count_native_calls(monkeypatch, "decode_basis_features")
    g = torch.Generator().manual_seed(2)
    n = 4500
    z = torch.randn(n, 256, generator=g) * 0.3
    light, view = _hemisphere(n, g), _hemisphere(n, g)
    native = _decode_on_two_threads(codec, z, light, view)
    assert calls == [2]
    with torch.inference_mode():
        ref = codec.postprocess(codec.decoder._forward_reference(
            z, stereographic(light), stereographic(view)))
    assert torch.isfinite(native).all() and float(native.std()) > 1e-2
    torch.testing.assert_close(native, ref, rtol=2e-5, atol=1e-6)


def _reads2_shipped_shape(weights: str) -> UniversalCodec:
    """The shipped k = 256 adapted to 32 with its output layer reading 2 hidden layers
    (``"adapted"``: `adapt_material` on a synthetic fabric; identity and projection blocks
    among its weights), or a codec of its configuration with random weights and biases
    N(0, 0.1^2) (``"random"``: no zero blocks to hide a misplaced row or column)."""
    if weights == "adapted":
        return shipped_k256_adapted(2)
    shipped = UniversalCodec.load(default_weights_dir() / "cpu_k256.safetensors").config
    torch.manual_seed(3)
    codec = UniversalCodec(dataclasses.replace(shipped, latent_size=32,
                                               decoder_reads_layers=2)).eval()
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            layer.bias.normal_(0.0, 0.1)
    return codec


@pytest.mark.parametrize("weights", ["adapted", "random"])
def test_a_reads2_codec_of_the_shipped_shape_decodes_natively_on_every_variant(
        variant, native_kernels, weights):
    """Hidden widths 512 and 710 (`hidden_widths`: 512 + 6 (32 + 1); 710 is padded to 720
    columns, of which the last layer reads 710 rows): 1, 7 and 2100 rows at random
    upper-hemisphere directions through `_forward_fast` on 1 and 2 threads (2100 rows: two
    parts) and in chunks of 5, against the torch definition."""
    width = {"generic": 4, "avx2": 8, "avx512": 16}[variant]
    dec = _reads2_shipped_shape(weights).decoder
    assert [l.out_features for l in dec.linear_layers()] == [512, 710, 99]
    w = dec._native_weights()
    assert w.vector_width == width and w.kin == [40, 512, 710]
    assert w.weights_t[1].shape == (512, 720) and w.weights_t[2].shape[0] == 710
    for n in (1, 7, 2100):
        z, ls, vs = _hemisphere_rows(n, k=32, seed=n)
        with torch.inference_mode():
            ref = dec._forward_reference(z, ls, vs)
            for workers in (1, 2):
                _close(dec._forward_fast(z, ls, vs, native=True, workers=workers), ref)
            _close(dec._forward_fast(z[:300], ls[:300], vs[:300], native=True, chunk=5),
                   ref[:300])


def test_the_shipped_k32_decodes_natively_as_on_the_torch_path(native_kernels, monkeypatch):
    codec = UniversalCodec.load(default_weights_dir() / "cpu_k32.safetensors")
    assert isinstance(codec.decoder, BasisDecoder) and codec.decoder.basis_size == 32
    rng = np.random.default_rng(5)
    n = 5003
    z = rng.normal(0.0, 0.3, (n, 32)).astype(np.float32)
    light, view = hemisphere(rng, n, 0.05), hemisphere(rng, n, 0.05)
    calls = _count_native_calls(monkeypatch)
    native = _decode_on_two_threads(codec, z, light, view)
    assert calls == [2]  # one call, two row parts
    inputs = codec.direction_inputs(light, view)
    with torch.inference_mode():
        pre = codec.decoder._forward_fast(torch.from_numpy(z), inputs[:, :2], inputs[:, 2:],
                                          native=False)
        torch_path = codec.postprocess(pre).numpy()
    assert native.shape == (n, 3) and np.isfinite(native).all() and native.max() > 0.05
    np.testing.assert_allclose(native, torch_path, rtol=2e-5, atol=1e-6)


def _op_has_a_fake_kernel_and_traces(op, name, inputs, w, ref):
    """``op`` (`torch.ops.unibtf`.``name``) on ``inputs`` (its leading tensors: z and
    s(l), s(v), or z and the features) and the weights ``w``: the shapes under
    FakeTensorMode, make_fx records it (its fake kernel) and the graph equals the eager
    call, which equals ``ref``; opcheck."""
    nb, nc = len(w.weights_t), len(w.coef_weights_t)
    params = (*w.weights_t, *w.biases, *w.coef_weights_t, *w.coef_biases)
    n_in = len(inputs)

    def run(*t):
        p = t[n_in:]
        return op(*t[:n_in], list(p[:nb]), list(p[nb:2 * nb]), w.kin,
                  list(p[2 * nb:2 * nb + nc]), list(p[2 * nb + nc:]), w.coef_kin,
                  w.basis_size, 64, 2)

    with FakeTensorMode() as mode:
        out = run(*(mode.from_tensor(t) for t in (*inputs, *params)))
        assert out.shape == (len(inputs[0]), 3) and out.dtype == torch.float32
    eager = run(*inputs, *params)
    graph = make_fx(run, tracing_mode="fake")(*inputs, *params)  # the fake kernel
    assert f"unibtf.{name}" in graph.code
    torch.testing.assert_close(graph(*inputs, *params), eager, rtol=0, atol=0)
    _close(eager, ref)
    torch.library.opcheck(op.default, (*inputs, w.weights_t, w.biases, w.kin,
                                       w.coef_weights_t, w.coef_biases, w.coef_kin,
                                       w.basis_size, 64, 1))


def test_the_fake_kernel_gives_shapes_and_tracing_sees_the_op(native_kernels):
    dec = _decoder(8, 20)
    z, ls, vs = _rows(301)
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
    _op_has_a_fake_kernel_and_traces(torch.ops.unibtf.decode_basis, "decode_basis",
                                     (z, ls, vs), dec._native_weights(), ref)


def test_bad_inputs_are_refused_with_the_reason(native_kernels):
    dec = _decoder(8, 0)
    w = dec._native_weights()
    z, ls, vs = _rows(10, k=16)
    with pytest.raises(ValueError, match="k = 8 basis decoder"):
        native_kernels.decode_basis(w, z, ls, vs)
    with pytest.raises(ValueError, match="float32 CPU"):
        native_kernels.decode_basis(w, z[:, :8].double(), ls, vs)
    with pytest.raises(ValueError, match="must be \\[10, 2\\]"):  # the operator checks too
        torch.ops.unibtf.decode_basis(z[:, :8], ls[:9], vs, w.weights_t, w.biases, w.kin, [],
                                      [], [], 8, 64, 1)
    with pytest.raises(ValueError, match="c = z with M = 8"):
        torch.ops.unibtf.decode_basis(z, ls, vs, w.weights_t, w.biases, w.kin, [], [], [],
                                      8, 64, 1)
    with pytest.raises(ValueError, match="a basis of 17 functions takes"):  # 17 pads to
        torch.ops.unibtf.decode_basis(z[:, :8], ls, vs, w.weights_t, w.biases, w.kin, [],
                                      [], [], 17, 64, 1)  # more than 8 at 4, 8, 16 lanes
    with pytest.raises(ValueError, match="basis MLP layer 1"):
        bad = list(w.weights_t)
        bad[1] = bad[1][:, :7].contiguous()
        torch.ops.unibtf.decode_basis(z[:, :8], ls, vs, bad, w.biases, w.kin, [], [], [],
                                      8, 64, 1)
    with pytest.raises(ValueError, match="laid out for"):
        other = copy.copy(w)
        other.vector_width = 2 * native_kernels.vector_width
        native_kernels.decode_basis(other, z[:, :8], ls, vs)
    with pytest.raises(ValueError, match="shapes"):
        with torch.inference_mode():
            dec._forward_fast(z, ls, vs, native=True)


def test_the_features_op_fake_kernel_and_its_refusals(native_kernels):
    """op ``unibtf::decode_basis_features``: shapes under FakeTensorMode and make_fx,
    opcheck, and the refusals of features of the wrong width (each op reads its own
    first-layer width: 4 for decode_basis, F for decode_basis_features)."""
    dec = _decoder(8, 20, encoding="half", frequencies=2)
    w = dec._native_weights()
    z, ls, vs = _hemisphere_rows(301)
    x = direction_features(ls, vs, "half", 2)
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
    _op_has_a_fake_kernel_and_traces(torch.ops.unibtf.decode_basis_features,
                                     "decode_basis_features", (z, x), w, ref)
    with pytest.raises(ValueError, match="k = 8 basis decoder of 40 direction inputs"):
        native_kernels.decode_basis_features(w, z, x[:, :28].contiguous())
    with pytest.raises(ValueError, match="features .* must be \\[301, F >= 1\\]"):
        torch.ops.unibtf.decode_basis_features(z, x[:300], w.weights_t, w.biases, w.kin,
                                               w.coef_weights_t, w.coef_biases, w.coef_kin,
                                               20, 64, 1)
    with pytest.raises(ValueError, match="the basis MLP reads 40 inputs, not 4"):
        native_kernels.decode_basis(w, z, ls, vs)  # s(l), s(v) into a half decoder
    plain = _decoder(8, 20)._native_weights()
    with pytest.raises(ValueError, match="the basis MLP reads 4 inputs, not 40"):
        torch.ops.unibtf.decode_basis_features(z, x, plain.weights_t, plain.biases, plain.kin,
                                               plain.coef_weights_t, plain.coef_biases,
                                               plain.coef_kin, 20, 64, 1)
