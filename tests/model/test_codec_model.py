"""The universal model (docs/method.md): invariances, shapes, gradients, pooling vs reference,
save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf import LogStandardize, Sampling
from unibtf.model import CodecConfig, UniversalCodec, model_preset
from unibtf.model.encoder import _pool_features_reference, pool_features
from unibtf.sampling import directions_from_degrees
from unibtf.train.loop import TrainingObjective

SMALL = CodecConfig(latent_size=8, angular_width=24, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)


def _sampling() -> Sampling:
    theta = [0, 20, 20, 20, 45, 45, 45, 45, 70, 70]
    phi = [0, 0, 120, 240, 45, 135, 225, 315, 10, 190]
    d = directions_from_degrees(theta, phi)
    return Sampling.product(d, d)  # 100 pairs


def _values(n: int, texels: int = 5, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).gamma(2.0, 0.3, (texels, n, 3)).astype(np.float32)


def _codec(config=SMALL, seed=0) -> UniversalCodec:
    torch.manual_seed(seed)
    codec = UniversalCodec(config, LogStandardize(mu=-1.0, sigma=1.5))
    with torch.no_grad():  # non-trivial PReLU / bias so every branch matters
        codec.head.bias.normal_(0, 0.1)
    return codec.eval()


def test_encode_invariant_to_sample_order():
    s = _sampling()
    codec = _codec(model_preset("cpu"))
    values = _values(len(s))
    perm = np.random.default_rng(1).permutation(len(s))
    z = codec.encode(values, s.light, s.view)
    z_perm = codec.encode(values[:, perm], s.light[perm], s.view[perm])
    assert np.abs(z).max() > 1e-3
    np.testing.assert_allclose(z_perm, z, atol=1e-5, rtol=0)


def test_encode_invariant_to_duplicating_every_sample():
    s = _sampling()
    codec = _codec(model_preset("cpu"))
    values = _values(len(s))
    z = codec.encode(values, s.light, s.view)
    twice = np.concatenate([values, values], axis=1)
    z2 = codec.encode(twice, np.concatenate([s.light, s.light]),
                      np.concatenate([s.view, s.view]))
    np.testing.assert_allclose(z2, z, atol=1e-5, rtol=0)
    # a different subset is *not* the same ABRDF: the test can fail
    z_half = codec.encode(values[:, ::2], s.light[::2], s.view[::2])
    assert np.abs(z_half - z).max() > 1e-4


@pytest.mark.parametrize("k", [8, 16, 32, 64, 128])
def test_output_shapes_for_every_latent_size(k):
    s = _sampling()
    codec = _codec(model_preset("cpu", latent_size=k))
    values = _values(len(s), texels=7)
    z = codec.encode(values, s.light, s.view)
    assert z.shape == (7, k) and z.dtype == np.float32
    zt = codec.encode(torch.from_numpy(values), s.light, s.view)
    assert isinstance(zt, torch.Tensor) and zt.shape == (7, k)
    rgb = codec.decode(z[:, :].repeat(3, axis=0), s.light[:21], s.view[:21])
    assert rgb.shape == (21, 3)
    assert codec.latent_size == k and codec.decoder.latent_size == k


def test_gradients_reach_every_parameter():
    s = _sampling()
    codec = _codec(SMALL).train()
    objective = TrainingObjective(codec)
    y = codec.preprocess(torch.from_numpy(_values(len(s), texels=6)))
    inputs = torch.from_numpy(s.network_inputs())
    mask = (torch.rand(6, len(s), generator=torch.Generator().manual_seed(0)) < 0.6).float()
    loss = objective(inputs, y, mask, inputs[None, :, :2].expand(6, -1, -1),
                     inputs[None, :, 2:].expand(6, -1, -1), y, y.numel())
    loss.backward()
    for name, p in codec.named_parameters():
        assert p.grad is not None, name
        assert float(p.grad.abs().sum()) > 0, f"no gradient reaches {name}"


@pytest.mark.parametrize("masked", [False, True])
def test_pool_features_matches_reference_values_and_gradients(masked):
    g = torch.Generator().manual_seed(3)
    b, n, m = 4, 37, 11
    y = torch.randn(b, n, 3, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(n, 3, m, generator=g, dtype=torch.float64, requires_grad=True)
    mask = (torch.rand(b, n, generator=g) < 0.4).double() if masked else None
    if masked:
        mask[0] = 0
        mask[0, 5] = 1  # a single kept sample
    fast = pool_features(y, w, mask)
    ref = _pool_features_reference(y, w, mask)
    assert fast.shape == (b, 3, m)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)
    cot = torch.randn(b, 3, m, generator=g, dtype=torch.float64)
    gf = torch.autograd.grad(fast, (y, w), cot)
    gr = torch.autograd.grad(ref, (y, w), cot)
    for a, r in zip(gf, gr):
        torch.testing.assert_close(a, r, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("b,n,m", [(245, 3000, 128), (1, 7, 16), (64, 1024, 48)])
def test_native_pooling_matches_values_and_weight_gradients(b, n, m, masked, native_kernels,
                                                            monkeypatch):
    import unibtf.model.encoder as encoder

    g = torch.Generator().manual_seed(b)
    y = torch.randn(b, n, 3, generator=g)
    w = torch.randn(n, 3, m, generator=g).requires_grad_(True)
    mask = (torch.rand(b, n, generator=g) < 0.5).float() if masked else None
    if masked:
        mask[0] = 0  # an ABRDF with no kept sample pools to zeros
    cot = torch.randn(b, 3, m, generator=g)
    runs = []
    for native in (True, False):
        if not native:
            monkeypatch.setattr(encoder, "_native_pool", lambda *a: None)
        w.grad = None
        out = pool_features(y, w, mask)
        assert ("NativePool" in type(out.grad_fn).__name__) == native
        out.backward(cot)
        runs.append((out.detach(), w.grad.clone()))
    ref = _pool_features_reference(y.double(), w.detach().double(),
                                   None if mask is None else mask.double()).float()
    if masked:
        ref[0] = 0  # the reference averages an empty subset to NaN
    for out, grad in runs:
        assert out.shape == (b, 3, m)
        torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(grad, runs[1][1], rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(pool_features(y, w, mask), ref, rtol=1e-4, atol=1e-5)
    assert encoder._native_pool(y.requires_grad_(True), w, mask) is None  # dy: einsum


def test_masked_pooling_equals_encoding_the_subset():
    s = _sampling()
    codec = _codec(SMALL)
    values = _values(len(s), texels=3)
    keep = np.sort(np.random.default_rng(2).choice(len(s), 30, replace=False))
    z_subset = codec.encode(values[:, keep], s.light[keep], s.view[keep])
    mask = torch.zeros(3, len(s))
    mask[:, keep] = 1
    with torch.no_grad():
        weights = codec.angular_weights(torch.from_numpy(s.network_inputs()))
        z_mask = codec.encode_preprocessed(codec.preprocess(torch.from_numpy(values)),
                                           weights, mask)
    np.testing.assert_allclose(z_mask.numpy(), z_subset, atol=1e-5, rtol=0)


def test_save_load_gives_identical_outputs(tmp_path):
    s = _sampling()
    codec = _codec(model_preset("cpu", latent_size=16), seed=5)
    codec.training_record = {"steps": 3}
    values = _values(len(s))
    z = codec.encode(values, s.light, s.view)
    rgb = codec.decode(z[:, :].repeat(20, axis=0)[:100], s.light, s.view)
    codec.save(tmp_path / "m.safetensors")
    back = UniversalCodec.load(tmp_path / "m.safetensors")
    assert back.config == codec.config and back.preprocessing == codec.preprocessing
    assert back.training_record == {"steps": 3}
    np.testing.assert_array_equal(back.encode(values, s.light, s.view), z)
    np.testing.assert_array_equal(back.decode(z.repeat(20, axis=0)[:100], s.light, s.view), rgb)
