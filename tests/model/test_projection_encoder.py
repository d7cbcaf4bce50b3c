"""The projection encoder (``CodecConfig.encoder_kind = "projection"``, issue 18): the
least-squares latent through the basis decoder's own basis recovers a decoded latent
exactly, whatever the count and order of the pairs; a mask equals the texel's own subset;
the configuration rules; the compressed-domain path refuses it; it trains."""

from __future__ import annotations

import types

import numpy as np
import pytest
import torch

from basis_codecs import hemisphere
from unibtf.errors import UnibtfError
from unibtf.model import UniversalCodec, model_preset
from unibtf.model.codec import CodecConfig
from unibtf.model.projection_encoder import project_latents


def _codec(k: int = 6) -> UniversalCodec:
    base = model_preset("cpu", k)
    config = CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                            "decoder_kind": "basis", "encoder_kind": "projection"})
    torch.manual_seed(2)
    codec = UniversalCodec(config).eval()
    with torch.no_grad():  # a basis well above the ridge: the fit is then exact
        codec.decoder.net[-1].weight.mul_(4.0)
    return codec


def _directions(n: int, seed: int) -> np.ndarray:
    return hemisphere(np.random.default_rng(seed), n, 0.1)


def test_config_rules_and_default_records():
    assert "encoder_kind" not in model_preset("cpu", 32).to_dict()
    with pytest.raises(UnibtfError, match="'projection' needs decoder_kind 'basis'"):
        CodecConfig(encoder_kind="projection")
    with pytest.raises(UnibtfError, match="encoder_kind must be one of"):
        CodecConfig(encoder_kind="attention")
    c = _codec().config
    assert CodecConfig.from_dict(c.to_dict()) == c


def test_a_projection_codec_holds_no_pooling_networks(tmp_path):
    """No angular MLP or head is allocated or saved; a file saved with them (before they
    were dropped) loads to the same codec; asking for them says why there are none."""
    from safetensors.torch import load_file, save_file

    codec = _codec()
    assert codec.angular is None and codec.head is None
    with pytest.raises(UnibtfError, match="projection encoder: it has no angular MLP"):
        codec.pooling_networks()
    codec.save(tmp_path / "p.safetensors")
    state = load_file(str(tmp_path / "p.safetensors"))
    assert not any(k.startswith(("angular.", "head.")) for k in state)
    assert sum(v.numel() for v in state.values()) == sum(
        p.numel() for p in codec.parameters())
    legacy = UniversalCodec(model_preset("cpu", 6))  # the pooling networks' weights
    state.update({f"angular.{k}": v for k, v in legacy.angular.state_dict().items()})
    state.update({f"head.{k}": v for k, v in legacy.head.state_dict().items()})
    save_file(state, str(tmp_path / "p.safetensors"))
    back = UniversalCodec.load(tmp_path / "p.safetensors")
    light, view = _directions(30, 4), _directions(30, 5)
    z = np.full((30, 6), 0.3, np.float32)
    np.testing.assert_array_equal(back.decode(z, light, view), codec.decode(z, light, view))


def test_projection_onto_more_functions_than_floats_has_a_coefficient_encoder():
    """basis_size M != k: the ridge fit gives M coefficients, an MLP M -> k the latent."""
    base = model_preset("cpu", 6)
    config = CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                            "decoder_kind": "basis", "encoder_kind": "projection",
                            "basis_size": 20, "encoder_hidden": 16})
    codec = UniversalCodec(config).eval()
    enc = codec.coefficient_encoder
    assert enc is not None and enc[0].in_features == 20 and enc[-1].out_features == 6
    assert config.parameter_count() == sum(p.numel() for n, p in codec.named_parameters()
                                           if n.endswith("weight"))
    light, view = _directions(50, 1), _directions(50, 2)
    values = np.random.default_rng(0).uniform(0.01, 0.5, (3, 50, 3)).astype(np.float32)
    y = torch.from_numpy(codec.preprocess(values))
    with torch.no_grad():
        basis = codec.angular_weights(codec.direction_inputs(light, view))  # [50, 21, 3]
        expected = enc(project_latents(y, basis))
    assert basis.shape == (50, 21, 3)
    np.testing.assert_allclose(codec.encode(values, light, view), expected.numpy(),
                               rtol=1e-4, atol=1e-5)


def test_decoded_latents_come_back_from_any_pairs_in_any_order():
    codec = _codec()
    n = 150
    light, view = _directions(n, 1), _directions(n, 2)
    z = np.random.default_rng(0).normal(0, 0.5, (4, 6)).astype(np.float32)
    values = np.stack([codec.decode(np.repeat(z[i:i + 1], n, 0), light, view)
                       for i in range(4)])  # [4, n, 3] linear RGB
    # the ridge prior shrinks a little (1e-2 on latents of size ~0.5); without it: exact
    np.testing.assert_allclose(codec.encode(values, light, view), z, atol=1e-2)
    order = np.random.default_rng(3).permutation(n)[:40]  # 40 of the pairs, shuffled
    np.testing.assert_allclose(codec.encode(values[:, order], light[order], view[order]), z,
                               atol=1e-2)
    basis = codec.angular_weights(codec.direction_inputs(light[order], view[order]))
    y = codec.preprocess(torch.from_numpy(values[:, order]))
    exact = project_latents(y.double(), basis.detach().double(), ridge=0.0)
    np.testing.assert_allclose(exact.detach().numpy(),
                               z, atol=1e-4)


def test_a_mask_equals_each_texels_own_subset():
    codec = _codec()
    n = 60
    inputs = codec.direction_inputs(_directions(n, 4), _directions(n, 5))
    basis = codec.angular_weights(inputs)
    y = torch.randn(3, n, 3, generator=torch.Generator().manual_seed(1))
    mask = torch.zeros(3, n)
    subsets = [torch.arange(0, 40), torch.arange(10, 60), torch.arange(0, 60, 2)]
    for b, idx in enumerate(subsets):
        mask[b, idx] = 1.0
    got = project_latents(y, basis, mask)
    for b, idx in enumerate(subsets):
        torch.testing.assert_close(got[b], project_latents(y[b:b + 1, idx], basis[idx])[0],
                                   rtol=1e-4, atol=1e-4)


def test_the_compressed_domain_path_refuses_it():
    from unibtf.encode import encode_log_factors

    with pytest.raises(UnibtfError, match="projection encoder"):
        encode_log_factors(_codec(), types.SimpleNamespace(name="f", eps=1e-3))


def test_it_trains(tiny_train_database, tmp_path):
    from unibtf.train import train

    config = _codec().config
    torch.set_num_threads(1)
    kw = dict(recipe="cpu", model=config, latent_size=None, progress=False, batch_size=8,
              encoder_pairs=32, loss_pairs=1 << 20, validation_interval=40, warmup_steps=5)
    untrained = train(tiny_train_database, tmp_path / "run0", steps=0, **kw).training_record
    rec = train(tiny_train_database, tmp_path / "run", steps=40, **kw).training_record
    assert rec["final_validation_mse_x1e4"] < 0.9 * untrained["final_validation_mse_x1e4"]
