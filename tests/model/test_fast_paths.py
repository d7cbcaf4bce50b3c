"""The decoder's fast inference paths (native kernels and torch) equal its plain
reference (values), training still runs the reference (gradients), and the padded-weight
caches follow weight changes."""

import pytest
import torch

from unibtf.model import UniversalCodec, model_preset
from unibtf.model.decoder import Decoder


def _close(a, ref):
    return float((a - ref).abs().max()) <= 1e-6 * max(1.0, float(ref.abs().max()))


def _inputs(n, k=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, k, generator=g), torch.rand(n, 2, generator=g) * 2 - 1,
            torch.rand(n, 2, generator=g) * 2 - 1)


@pytest.fixture
def codec():
    torch.manual_seed(3)
    return UniversalCodec(model_preset("cpu", 32)).eval()


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("n,chunk,workers", [(1, None, 1), (1000, 256, 1), (5000, 1024, 2),
                                             (4099, 1000, 2), (9000, 512, 3),
                                             (4103, 7, 2)])
def test_fast_path_values_equal_the_reference(codec, n, chunk, workers, native, request):
    if native:
        request.getfixturevalue("native_kernels")
    z, ls, vs = _inputs(n)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    with torch.inference_mode():
        fast = codec.decoder._forward_fast(z, ls, vs, chunk=chunk, workers=workers,
                                           native=native)
    assert fast.shape == (n, 3) and fast.is_contiguous()
    assert _close(fast, ref)
    assert ref.abs().max() > 0.1  # a real signal, not zeros


@pytest.mark.parametrize("latent_size", [8, 16, 64, 128])
def test_native_path_at_every_latent_size_and_on_strided_inputs(latent_size, native_kernels):
    torch.manual_seed(latent_size)
    dec = UniversalCodec(model_preset("cpu", latent_size)).eval().decoder
    z, ls, vs = _inputs(4500, latent_size)
    both = torch.cat([ls, vs], dim=1)  # views with a row stride of 4
    ref = dec._forward_reference(z, ls, vs).detach()
    with torch.inference_mode():
        fast = dec._forward_fast(z, both[:, :2], both[:, 2:], native=True)
        strided = dec._forward_fast(z.T.contiguous().T, ls, vs, native=True)  # column-major
    assert _close(fast, ref) and _close(strided, ref)


def test_native_path_without_openmp_splits_rows_over_python_threads(codec, monkeypatch,
                                                                   native_kernels):
    monkeypatch.setattr(native_kernels, "openmp", False)
    z, ls, vs = _inputs(9000)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    with torch.inference_mode():
        assert _close(codec.decoder._forward_fast(z, ls, vs, workers=3, native=True), ref)


def test_native_path_reports_why_it_is_unavailable(codec, monkeypatch):
    import unibtf.model.native as native_module

    monkeypatch.setattr(native_module, "_state", {"kernels": None, "reason": "no compiler (test)"})
    z, ls, vs = _inputs(3000)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    with torch.inference_mode():
        with pytest.raises(RuntimeError, match="no compiler \\(test\\)"):
            codec.decoder._forward_fast(z, ls, vs, native=True)
        assert _close(codec.decode_preprocessed(z, ls, vs), ref)  # the torch path instead


def test_public_calls_take_the_fast_path_and_match(codec, monkeypatch):
    z, ls, vs = _inputs(3000)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    calls = []
    orig = Decoder._forward_fast
    monkeypatch.setattr(Decoder, "_forward_fast",
                        lambda self, *a, **kw: calls.append(1) or orig(self, *a, **kw))
    threads = torch.get_num_threads()
    with torch.no_grad():
        a = codec.decode_preprocessed(z, ls, vs)
    with torch.inference_mode():
        b = codec.decode_preprocessed(z, ls, vs)
    assert len(calls) == 2 and torch.get_num_threads() == threads
    assert _close(a, ref) and _close(b, ref)


def test_gradients_go_through_the_reference_and_are_unchanged(codec):
    z, ls, vs = _inputs(700)
    z.requires_grad_(True)
    out = codec.decode_preprocessed(z, ls, vs)
    assert out.grad_fn is not None
    (out * torch.linspace(-1, 1, 3)).sum().backward()
    grads = [p.grad.clone() for p in codec.decoder.parameters()] + [z.grad.clone()]
    codec.zero_grad()
    z2 = z.detach().clone().requires_grad_(True)
    ref = codec.decoder.net(torch.cat([z2, ls, vs], dim=-1))
    (ref * torch.linspace(-1, 1, 3)).sum().backward()
    for g, p in zip(grads, list(codec.decoder.parameters()) + [z2]):
        torch.testing.assert_close(g, p.grad, rtol=0, atol=0)
    torch.testing.assert_close(out.detach(), ref.detach(), rtol=0, atol=0)


def test_cache_follows_weight_updates_and_state_dict_is_unchanged(codec):
    keys = {k: tuple(v.shape) for k, v in codec.state_dict().items()}
    z, ls, vs = _inputs(2500)
    with torch.no_grad():
        before = codec.decode_preprocessed(z, ls, vs)
        opt = torch.optim.SGD(codec.parameters(), lr=0.1)
        for p in codec.decoder.parameters():
            p.grad = torch.ones_like(p)
        with torch.enable_grad():
            opt.step()
        after = codec.decode_preprocessed(z, ls, vs)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    assert (after - before).abs().max() > 1e-2
    torch.testing.assert_close(after, ref, rtol=0, atol=1e-5)
    other = UniversalCodec(model_preset("cpu", 32)).eval()
    other.load_state_dict(codec.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(other.decode_preprocessed(z, ls, vs), ref, rtol=0, atol=1e-5)
    assert {k: tuple(v.shape) for k, v in codec.state_dict().items()} == keys


@pytest.mark.parametrize("update", ["fused_adam", "data_write"])
def test_cache_follows_updates_that_leave_version_counters_alone(codec, update):
    z, ls, vs = _inputs(2500)
    with torch.no_grad():
        before = codec.decode_preprocessed(z, ls, vs)
    params = list(codec.decoder.parameters())
    versions = [p._version for p in params]
    if update == "fused_adam":
        opt = torch.optim.Adam(params, lr=0.05, fused=True)
        for p in params:
            p.grad = torch.ones_like(p)
        opt.step()
    else:
        for p in params:
            p.data.mul_(1.1)
    assert [p._version for p in params] == versions  # the case a version key would miss
    with torch.no_grad():
        after = codec.decode_preprocessed(z, ls, vs)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    assert (after - before).abs().max() > 1e-2
    torch.testing.assert_close(after, ref, rtol=0, atol=1e-5)


def test_other_dtypes_and_tracing_use_the_reference(codec):
    z, ls, vs = _inputs(64)
    d = codec.decoder.double()
    with torch.no_grad():
        y = d(z.double(), ls.double(), vs.double())
    assert y.dtype == torch.float64
    torch.testing.assert_close(y, d.net(torch.cat([z, ls, vs], -1).double()))


def test_addmm_fallback_without_onednn_matches_the_reference(codec, monkeypatch):
    import unibtf.model.decoder as decoder_module
    from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss

    monkeypatch.setattr(decoder_module, "_linear_relu", None)
    z, ls, vs = _inputs(3000)
    ref = codec.decoder._forward_reference(z, ls, vs).detach()
    with torch.inference_mode():
        fast = codec.decoder._forward_fast(z, ls, vs, chunk=700, native=False)
    assert _close(fast, ref)
    dec = codec.decoder.train()
    t = torch.randn(10, 300, 3)
    zl = z[:10].clone().requires_grad_(True)
    args = (zl, ls[:3000].view(10, 300, 2), vs[:3000].view(10, 300, 2), t, 9000.0)
    grads = []
    for fn in (decoder_l1_loss, reference_decoder_l1_loss):
        dec.zero_grad()
        zl.grad = None
        fn(dec, *args).backward()
        grads.append([zl.grad.clone()] + [p.grad.clone() for p in dec.parameters()])
    for g, r in zip(*grads):
        assert float((g - r).abs().max()) <= 1e-5 * float(r.abs().max())


def test_copies_and_pickles_rebuild_the_weight_caches(codec):
    import copy
    import io

    z, ls, vs = _inputs(3000)
    with torch.inference_mode():
        before = codec.decode_preprocessed(z, ls, vs)  # fills the caches
    dec = copy.deepcopy(codec.decoder)
    assert dec._fast_cache is None and dec._native_cache is None
    buf = io.BytesIO()
    torch.save(codec.decoder, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=False)
    with torch.no_grad():
        dec.net[0].bias.add_(0.5)  # the copy's weights are its own
        after = dec(z, ls, vs)
        again = codec.decode_preprocessed(z, ls, vs)
        reloaded = loaded(z, ls, vs)
    assert (after - before).abs().max() > 1e-3
    assert _close(after, dec._forward_reference(z, ls, vs).detach())
    torch.testing.assert_close(again, before, rtol=0, atol=0)
    torch.testing.assert_close(reloaded, before, rtol=0, atol=0)
