"""The fused decoder loss passes (native kernels and torch): the same loss and gradients
as plain autograd through the reference decoder, for any chunking, thread split and
sizes; other dtypes fall back."""

import pytest
import torch

from unibtf.model import UniversalCodec, model_preset
from unibtf.model.decoder import Decoder
from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss


@pytest.fixture(params=[False, True], ids=["torch", "native"])
def native(request):
    if request.param:
        request.getfixturevalue("native_kernels")
    return request.param


def _batch(b, l, k, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(b, k, generator=g, dtype=dtype).requires_grad_(True)
    ls = torch.rand(b, l, 2, generator=g, dtype=dtype) * 2 - 1
    vs = torch.rand(b, l, 2, generator=g, dtype=dtype) * 2 - 1
    t = torch.randn(b, l, 3, generator=g, dtype=dtype)
    return z, ls, vs, t


def _loss_and_grads(fn, decoder, z, ls, vs, t, **kw):
    decoder.zero_grad(set_to_none=True)
    z.grad = None
    loss = fn(decoder, z, ls, vs, t, 3.0 * t.shape[0] * t.shape[1], **kw)
    (2.5 * loss).backward()  # a non-unit incoming gradient
    return loss.detach(), [z.grad.clone()] + [p.grad.clone() for p in decoder.parameters()]


@pytest.mark.parametrize("b,l,chunk,workers", [(64, 256, None, 1), (64, 256, None, 2),
                                               (7, 50, 120, 2), (3, 300, 128, 1),
                                               (5, 33, 1, 3), (1, 17, None, 2),
                                               (6, 100, 250, 2), (2, 1000, 300, 2)])
def test_fused_loss_and_gradients_equal_autograd(b, l, chunk, workers, native, monkeypatch):
    import unibtf.model.decoder_training as training

    if native:  # the native pass must not fall back to the torch one
        monkeypatch.setattr(training, "_loss_and_gradients", None)
    torch.manual_seed(1)
    decoder = UniversalCodec(model_preset("cpu", 32)).train().decoder
    batch = _batch(b, l, 32)
    ref_loss, ref = _loss_and_grads(reference_decoder_l1_loss, decoder, *batch)
    threads = torch.get_num_threads()
    loss, fused = _loss_and_grads(decoder_l1_loss, decoder, *batch, chunk=chunk,
                                  workers=workers, native=native)
    assert any(name in type(loss.grad_fn).__name__ for name in ("Fused", "unibtf_decoder_loss")) \
        if loss.grad_fn else True
    assert torch.get_num_threads() == threads
    torch.testing.assert_close(loss, ref_loss, rtol=1e-6, atol=0)
    for g, r in zip(fused, ref):
        assert g.shape == r.shape and g.is_contiguous()
        scale = float(r.abs().max())
        assert scale > 0
        assert float((g - r).abs().max()) <= 1e-5 * scale


@pytest.mark.parametrize("k,hidden,layers", [(5, 20, 2), (8, 106, 4), (128, 50, 3)])
def test_other_widths_and_latent_sizes(native, k, hidden, layers):
    torch.manual_seed(2)
    decoder = Decoder(latent_size=k, hidden=hidden, layers=layers)
    batch = _batch(9, 40, k, seed=3)
    _, ref = _loss_and_grads(reference_decoder_l1_loss, decoder, *batch)
    _, fused = _loss_and_grads(decoder_l1_loss, decoder, *batch, chunk=64, workers=2,
                               native=native)
    for g, r in zip(fused, ref):
        torch.testing.assert_close(g, r, rtol=1e-5, atol=1e-7)


def test_native_pass_without_openmp_splits_abrdfs_over_python_threads(monkeypatch,
                                                                      native_kernels):
    monkeypatch.setattr(native_kernels, "openmp", False)
    torch.manual_seed(9)
    decoder = UniversalCodec(model_preset("cpu", 32)).train().decoder
    batch = _batch(12, 64, 32, seed=10)
    ref_loss, ref = _loss_and_grads(reference_decoder_l1_loss, decoder, *batch)
    loss, fused = _loss_and_grads(decoder_l1_loss, decoder, *batch, chunk=128, workers=3,
                                  native=True)
    torch.testing.assert_close(loss, ref_loss, rtol=1e-6, atol=0)
    for g, r in zip(fused, ref):
        assert float((g - r).abs().max()) <= 1e-5 * float(r.abs().max())


def test_float64_uses_autograd_and_matches():
    torch.manual_seed(4)
    decoder = Decoder(latent_size=8, hidden=16, layers=2).double()
    batch = _batch(4, 10, 8, dtype=torch.float64)
    loss = decoder_l1_loss(decoder, *batch, 120.0)
    assert loss.dtype == torch.float64 and loss.grad_fn is not None
    assert "Fused" not in type(loss.grad_fn).__name__
    torch.testing.assert_close(loss, reference_decoder_l1_loss(decoder, *batch, 120.0))


def test_a_training_step_on_the_fused_loss_reduces_it(native):
    torch.manual_seed(5)
    decoder = UniversalCodec(model_preset("cpu", 16)).train().decoder
    z, ls, vs, t = _batch(16, 64, 16, seed=6)
    opt = torch.optim.Adam(list(decoder.parameters()) + [z], lr=1e-3, fused=True)
    losses = []
    for _ in range(30):
        loss = decoder_l1_loss(decoder, z, ls, vs, t, t.numel(), native=native)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_without_gradients_it_is_the_plain_loss():
    torch.manual_seed(7)
    decoder = UniversalCodec(model_preset("cpu", 32)).eval().decoder
    z, ls, vs, t = _batch(6, 40, 32, seed=8)
    ref = reference_decoder_l1_loss(decoder, z, ls, vs, t, 720.0).detach()
    with torch.no_grad():
        loss = decoder_l1_loss(decoder, z, ls, vs, t, 720.0)
    assert loss.grad_fn is None
    torch.testing.assert_close(loss, ref, rtol=1e-6, atol=0)
