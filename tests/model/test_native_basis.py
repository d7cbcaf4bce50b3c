"""The basis decoder's native kernel (op ``unibtf::decode_basis``): on every variant this
CPU runs it equals the torch definition (`BasisDecoder._forward_reference`) for c = z and
for a coefficient MLP, at row counts off the vector width and the chunk, on 1 and 2
threads, NaN rows included; `BasisDecoder` takes it in inference only (training stays on
autograd); `UniversalCodec.decode` of the shipped k = 32 weights runs it and equals the
torch path; its fake kernel gives the shapes; bad inputs are refused with the reason."""

import copy
import pickle

import numpy as np
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.fx.experimental.proxy_tensor import make_fx

from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig, UniversalCodec, model_preset
from unibtf.model.basis_decoder import BasisDecoder
from unibtf.model.codec import default_weights_dir
from unibtf.model.decoder import require_stereographic
from unibtf.model.native import NativeKernels


def _decoder(k=8, basis_size=0, seed=0, encoding="stereographic"):
    torch.manual_seed(seed)
    cfg = CodecConfig(**{**model_preset("cpu", k).to_dict(), "decoder_kind": "basis",
                         "basis_size": basis_size, "direction_encoding": encoding})
    dec = UniversalCodec(cfg).eval().decoder
    with torch.no_grad():  # non-zero biases, so that h_0's and the padding's are exercised
        for layer in dec.linear_layers():
            layer.bias.normal_(0.0, 0.1)
    return dec


def _rows(n, k=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, k, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            torch.rand(n, 2, generator=g) * 2 - 1)


def _close(a, b):
    """Float rounding only: 1e-5 of the output's scale."""
    scale = float(b[torch.isfinite(b)].abs().max())
    assert scale > 0.05  # not a trivial decoder
    torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5 * scale, equal_nan=True)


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
    for n in (1, 7, 4099):
        z, ls, vs = _rows(n, seed=n)
        with torch.inference_mode():
            ref = dec._forward_reference(z, ls, vs)
            for workers in (1, 2):
                _close(dec._forward_fast(z, ls, vs, native=True, workers=workers), ref)
            _close(dec._forward_fast(z, ls, vs, native=True, chunk=5), ref)
            for chunk in (3, 7, 64):
                _close(native_kernels.decode_basis(w, z, ls, vs, chunk=chunk, threads=2), ref)
    z, ls, vs = _rows(14, seed=3)
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
        one = native_kernels.decode_basis(w, z, ls, vs, chunk=4, threads=1)
        two = native_kernels.decode_basis(w, z, ls, vs, chunk=4, threads=2)
    torch.testing.assert_close(two, one, rtol=0, atol=0)  # rows split, same arithmetic
    _close(one, ref)


def test_a_nan_input_decodes_to_nan_in_its_row_only(variant, native_kernels):
    for basis_size in (0, 20):
        dec = _decoder(8, basis_size)
        z, ls, vs = _rows(5000)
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


def _count_native_calls(monkeypatch):
    calls = []
    original = NativeKernels.decode_basis

    def counting(self, *args, **kwargs):
        calls.append(kwargs.get("threads"))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(NativeKernels, "decode_basis", counting)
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


def test_the_cached_weights_follow_parameter_writes_and_copies(native_kernels):
    dec = _decoder(8, 0)
    z, ls, vs = _rows(50)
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


def test_native_true_and_false_semantics(native_kernels):
    fourier = _decoder(8, 0, encoding="fourier")
    z, ls, vs = _rows(40)
    with torch.inference_mode():
        with pytest.raises(UnibtfError, match="native decoder kernels .*'fourier'"):
            fourier._forward_fast(z, ls, vs, native=True)
        # the default takes the torch definition for another encoding
        torch.testing.assert_close(fourier(z, ls, vs), fourier._forward_reference(z, ls, vs),
                                   rtol=0, atol=0)
    dec = _decoder(8, 0)
    require_stereographic(dec, "the native decoder kernels", basis=True)  # no error
    with pytest.raises(UnibtfError, match="native training pass .*'basis' kind"):
        require_stereographic(dec, "the native training pass")


def test_the_shipped_k32_decodes_natively_as_on_the_torch_path(native_kernels, monkeypatch):
    codec = UniversalCodec.load(default_weights_dir() / "cpu_k32.safetensors")
    assert isinstance(codec.decoder, BasisDecoder) and codec.decoder.basis_size == 32
    rng = np.random.default_rng(5)
    n = 5003

    def hemisphere(n):
        d = rng.normal(size=(n, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.05
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    z = rng.normal(0.0, 0.3, (n, 32)).astype(np.float32)
    light, view = hemisphere(n), hemisphere(n)
    threads = torch.get_num_threads()
    calls = _count_native_calls(monkeypatch)
    try:
        torch.set_num_threads(2)
        native = codec.decode(z, light, view)
    finally:
        torch.set_num_threads(threads)
    assert calls == [2]  # one call, two row parts
    inputs = codec.direction_inputs(light, view)
    with torch.inference_mode():
        pre = codec.decoder._forward_fast(torch.from_numpy(z), inputs[:, :2], inputs[:, 2:],
                                          native=False)
        torch_path = codec.postprocess(pre).numpy()
    assert native.shape == (n, 3) and np.isfinite(native).all() and native.max() > 0.05
    np.testing.assert_allclose(native, torch_path, rtol=2e-5, atol=1e-6)


def test_the_fake_kernel_gives_shapes_and_tracing_sees_the_op(native_kernels):
    dec = _decoder(8, 20)
    w = dec._native_weights()
    z, ls, vs = _rows(301)
    nb, nc = len(w.weights_t), len(w.coef_weights_t)
    params = (*w.weights_t, *w.biases, *w.coef_weights_t, *w.coef_biases)

    def run(z, ls, vs, *p):
        return torch.ops.unibtf.decode_basis(z, ls, vs, list(p[:nb]), list(p[nb:2 * nb]), w.kin,
                                             list(p[2 * nb:2 * nb + nc]), list(p[2 * nb + nc:]),
                                             w.coef_kin, w.basis_size, 64, 2)

    with FakeTensorMode() as mode:
        out = run(*(mode.from_tensor(t) for t in (z, ls, vs, *params)))
        assert out.shape == (301, 3) and out.dtype == torch.float32
    eager = run(z, ls, vs, *params)
    graph = make_fx(run, tracing_mode="fake")(z, ls, vs, *params)  # the fake kernel
    assert "unibtf.decode_basis" in graph.code
    torch.testing.assert_close(graph(z, ls, vs, *params), eager, rtol=0, atol=0)
    with torch.inference_mode():
        _close(eager, dec._forward_reference(z, ls, vs))
    torch.library.opcheck(torch.ops.unibtf.decode_basis.default,
                          (z, ls, vs, w.weights_t, w.biases, w.kin, w.coef_weights_t,
                           w.coef_biases, w.coef_kin, w.basis_size, 64, 1))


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
