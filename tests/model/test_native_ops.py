"""The native kernels as torch operators: their fake kernels give the right shapes and
dtypes under FakeTensorMode, `make_fx`, `torch.compile` and `torch.export` trace
through them with the same numbers as eager, `torch.library.opcheck` passes, the loss's
registered autograd matches autograd through the reference, and a NaN latent decodes to
NaN on both fast decoder paths (native and oneDNN) as on the reference."""

import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.fx.experimental.proxy_tensor import make_fx

from unibtf.model import UniversalCodec, model_preset
from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss


@pytest.fixture
def decoder():
    torch.manual_seed(3)
    return UniversalCodec(model_preset("cpu", 8)).eval().decoder


def _rows(n, k=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, k, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            torch.rand(n, 2, generator=g) * 2 - 1)


def _loss_args(decoder, b=5, l=40, k=8, seed=1):
    g = torch.Generator().manual_seed(seed)
    lin = decoder.linear_layers()
    return (torch.randn(b, k, generator=g), torch.rand(b, l, 2, generator=g),
            torch.rand(b, l, 2, generator=g), torch.randn(b, l, 3, generator=g),
            [m.weight.detach() for m in lin], [m.bias.detach() for m in lin])


def test_fake_kernels_give_shapes_and_dtypes(native_kernels, decoder):
    w = decoder._native_weights()
    z, ls, vs = _rows(300)
    args = _loss_args(decoder)
    with FakeTensorMode() as mode:
        fz, fl, fv = (mode.from_tensor(t) for t in (z, ls, vs))
        fw = [mode.from_tensor(t) for t in w.weights_t]
        fb = [mode.from_tensor(t) for t in w.biases]
        out = torch.ops.unibtf.decode(fz, fl, fv, fw, fb, w.kin, 3, 512, 1)
        assert out.shape == (300, 3) and out.dtype == torch.float32
        y = torch.ops.unibtf.gemm(fz, mode.from_tensor(torch.randn(8, 16)), None, True, 1)
        assert y.shape == (300, 16)
        fargs = [mode.from_tensor(t) for t in args[:4]] + \
            [[mode.from_tensor(t) for t in ts] for ts in args[4:]]
        loss, g_lat, g_w, g_b = torch.ops.unibtf.decoder_loss(*fargs, 10.0, "l2", 256, 1)
        assert loss.shape == () and g_lat.shape == (5, 8)
        assert [t.shape for t in g_w] == [t.shape for t in args[4]]
        assert [t.shape for t in g_b] == [t.shape for t in args[5]]


def test_make_fx_compile_and_export_trace_the_decode_op(native_kernels, decoder):
    w = decoder._native_weights()
    z, ls, vs = _rows(3000)

    layers = len(w.weights_t)

    def run(z, ls, vs, *params):
        return torch.ops.unibtf.decode(z, ls, vs, list(params[:layers]), list(params[layers:]),
                                       w.kin, 3, 512, 2) * 2.0

    params = (*w.weights_t, *w.biases)
    eager = run(z, ls, vs, *params)
    graph = make_fx(run)(z, ls, vs, *params)
    assert "unibtf.decode" in graph.code
    torch.testing.assert_close(graph(z, ls, vs, *params), eager, rtol=0, atol=0)
    fake_graph = make_fx(run, tracing_mode="fake")(z, ls, vs, *params)  # the fake kernel
    assert "unibtf.decode" in fake_graph.code
    torch.testing.assert_close(fake_graph(z, ls, vs, *params), eager, rtol=0, atol=0)
    compiled = torch.compile(run, backend="eager", fullgraph=True)
    torch.testing.assert_close(compiled(z, ls, vs, *params), eager, rtol=0, atol=0)


    class Decode(torch.nn.Module):
        def forward(self, z, ls, vs, *params):
            return run(z, ls, vs, *params)

    exported = torch.export.export(Decode(), (z, ls, vs, *params))
    assert "unibtf.decode" in str(exported.graph)
    torch.testing.assert_close(exported.module()(z, ls, vs, *params), eager, rtol=0, atol=0)
    with torch.inference_mode():
        ref = decoder._forward_reference(z, ls, vs)
    torch.testing.assert_close(eager / 2.0, ref, rtol=1e-5, atol=1e-5)


def test_opcheck_passes(native_kernels, decoder):
    w = decoder._native_weights()
    z, ls, vs = _rows(100)
    torch.library.opcheck(torch.ops.unibtf.decode.default,
                          (z, ls, vs, w.weights_t, w.biases, w.kin, 3, 64, 1))
    a, b, bias = torch.randn(20, 12), torch.randn(12, 16), torch.randn(16)
    torch.library.opcheck(torch.ops.unibtf.gemm.default, (a, b, bias, True, 1))
    torch.library.opcheck(torch.ops.unibtf.gemm_into.default,
                          (torch.empty(20, 16), a, b, bias, False, False, 1))
    z2, l2, v2, t2, ws, bs = _loss_args(decoder)
    args = (z2.requires_grad_(True), l2, v2, t2, [t.requires_grad_(True) for t in ws],
            [t.requires_grad_(True) for t in bs], 7.0, "l1", 256, 1)
    # the gradients are the exact ones, not finite differences of the piecewise-linear
    # loss: the autograd registration is checked, gradcheck below and in the parity test
    torch.library.opcheck(torch.ops.unibtf.decoder_loss.default, args,
                          test_utils=("test_schema", "test_autograd_registration",
                                      "test_faketensor"))


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_the_registered_autograd_equals_the_reference(native_kernels, loss):
    torch.manual_seed(4)
    dec = UniversalCodec(model_preset("cpu", 8)).train().decoder
    z = torch.randn(9, 8, requires_grad=True)
    ls, vs, t = torch.rand(9, 70, 2), torch.rand(9, 70, 2), torch.randn(9, 70, 3)
    results = []
    for fn in (lambda: decoder_l1_loss(dec, z, ls, vs, t, 11.0, native=True, loss=loss),
               lambda: reference_decoder_l1_loss(dec, z, ls, vs, t, 11.0, loss)):
        dec.zero_grad()
        z.grad = None
        value = fn()
        (3.0 * value).backward()
        results.append([value.detach(), z.grad.clone()]
                       + [p.grad.clone() for p in dec.parameters()])
    native_loss = decoder_l1_loss(dec, z, ls, vs, t, 11.0, native=True, loss=loss)
    assert "unibtf_decoder_loss" in type(native_loss.grad_fn).__name__
    for a, b in zip(*results):
        assert float((a - b).abs().max()) <= 2e-6 * max(1.0, float(b.abs().max()))


@pytest.mark.parametrize("native", [True, False], ids=["native", "onednn"])
def test_a_nan_latent_decodes_to_nan_on_both_fast_paths(decoder, native, request):
    if native:
        request.getfixturevalue("native_kernels")
    z, ls, vs = _rows(5000)
    z[10, 0] = float("nan")
    ls[4000, 1] = float("nan")
    with torch.inference_mode():
        ref = decoder._forward_reference(z, ls, vs)
        fast = decoder._forward_fast(z, ls, vs, native=native)
    bad = torch.zeros(5000, dtype=torch.bool)
    bad[[10, 4000]] = True
    assert torch.isnan(ref[bad]).all() and torch.isnan(fast[bad]).all()
    assert torch.isfinite(fast[~bad]).all()
    torch.testing.assert_close(fast[~bad], ref[~bad], rtol=1e-5, atol=1e-5)
