"""Material-adapted codecs (`unibtf.adapt`): the fold is exact, the subspace is the decoded
values' least-squares optimum, and the result is an ordinary codec."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf import ArrayBtf, BtfMetadata
from unibtf.adapt import adapt_codec, adapt_material, adapted_head_floats
from unibtf.encode import decode_at_pairs, encode_btf
from unibtf.errors import UnibtfError
from unibtf.model.codec import CodecConfig
from unibtf.model.projection_encoder import project_latents
from unibtf.sampling import stereographic

M = 12


def _codec(seed: int = 0, kind: str = "basis", encoder: str = "projection"):
    cfg = CodecConfig(latent_size=M, decoder_hidden=24, decoder_layers=2, angular_width=16,
                      angular_hidden=16, encoder_hidden=16, decoder_kind=kind,
                      encoder_kind=encoder)
    torch.manual_seed(seed)
    codec = unibtf.UniversalCodec(cfg).eval()
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            layer.bias.normal_(0, 0.3)
    return codec


def _pairs(sampling):
    return (torch.as_tensor(stereographic(sampling.light), dtype=torch.float32),
            torch.as_tensor(stereographic(sampling.view), dtype=torch.float32))


def _material(codec, sampling, coefficients: np.ndarray, shape=(10, 20)) -> ArrayBtf:
    """Values the codec decodes from ``coefficients`` (one row per texel)."""
    ls, vs = _pairs(sampling)
    y = decode_at_pairs(codec.decoder, torch.as_tensor(coefficients, dtype=torch.float32), ls, vs)
    values = codec.postprocess(y.numpy()).astype(np.float32)
    return ArrayBtf(values.reshape(*shape, len(sampling), 3), sampling,
                    BtfMetadata(name="lowrank", material_class="test"))


def _decoded(codec, latents, sampling) -> np.ndarray:
    ls, vs = _pairs(sampling)
    z = torch.as_tensor(latents.reshape(-1, codec.latent_size), dtype=torch.float32)
    return decode_at_pairs(codec.decoder, z, ls, vs).numpy().astype(np.float64)


def test_a_material_of_rank_q_is_reproduced_at_q(small_sampling):
    codec = _codec()
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(3, M))
    coeffs = 0.4 + rng.normal(size=(200, 3)) @ directions  # rank 3 around a mean
    btf = _material(codec, small_sampling, coeffs)
    # what the universal codec reconstructs (its ridge projection is not lossless here)
    target = _decoded(codec, encode_btf(codec, btf), small_sampling)
    adapted, latents, report = adapt_material(codec, btf, 3)
    assert adapted.latent_size == 3 and latents.shape == (10, 20, 3)
    assert report.explained > 1 - 1e-6 and report.universal_latent_size == M
    assert report.head_floats == adapted_head_floats(adapted) == 3 * 4 * 25
    err = np.abs(_decoded(adapted, latents, small_sampling) - target).max()
    assert err < 1e-4, err
    # the latents are whitened scores: unit variance per channel
    np.testing.assert_allclose(latents.reshape(-1, 3).std(0), 1.0, rtol=1e-3)
    # two directions are not enough: the error is of the order of the values' spread
    _, lat2, rep2 = adapt_material(codec, btf, 2)
    assert rep2.explained < 0.95
    assert np.abs(_decoded(*adapt_material(codec, btf, 2)[:2], small_sampling) - target).max() > 0.05


def test_the_adapted_codecs_own_encoder_gives_its_latents(small_sampling):
    """The latents are the least-squares fit of the universal reconstruction through the
    folded basis: the adapted codec's projection encoder (without its ridge prior) finds
    them again; with the prior, nearly (it shrinks weak channels a little at 169 pairs)."""
    codec = _codec(seed=3)
    rng = np.random.default_rng(2)
    coeffs = rng.normal(size=(200, M)) * np.geomspace(1.0, 0.05, M)
    btf = _material(codec, small_sampling, coeffs)
    adapted, latents, _ = adapt_material(codec, btf, 5)
    recon = _decoded(codec, encode_btf(codec, btf), small_sampling)  # [T, n, 3]
    ls, vs = _pairs(small_sampling)
    with torch.no_grad():
        basis = adapted.angular_weights(torch.cat([ls, vs], dim=-1)).double()
    exact = project_latents(torch.as_tensor(recon), basis, ridge=1e-9).numpy()
    np.testing.assert_allclose(exact, latents.reshape(-1, 5), atol=1e-3)
    again = encode_btf(adapted, btf).reshape(-1, 5)  # the codec's own encoder, ridge on
    np.testing.assert_allclose(again, latents.reshape(-1, 5), atol=0.05 * np.abs(latents).max())


def test_full_rank_adaptation_decodes_as_the_universal_codec(small_sampling):
    codec = _codec(seed=4)
    rng = np.random.default_rng(3)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)))
    universal = encode_btf(codec, btf)
    adapted, latents, report = adapt_material(codec, btf, M)
    np.testing.assert_allclose(_decoded(adapted, latents, small_sampling),
                               _decoded(codec, universal, small_sampling), atol=2e-4)
    assert report.explained == pytest.approx(1.0)


def test_the_subspace_is_optimal_in_the_decoded_values_metric(small_sampling):
    """The G-metric PCA beats the plain PCA of the coefficients (which ignores how much
    each coefficient changes the decoded values), and the error falls with q."""
    codec = _codec(seed=5)
    rng = np.random.default_rng(4)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)) * np.geomspace(1, 0.1, M))
    universal = encode_btf(codec, btf).reshape(-1, M).astype(np.float64)
    target = _decoded(codec, universal, small_sampling)
    errors = []
    for q in (2, 4, 6):
        adapted, latents, _ = adapt_material(codec, btf, q)
        err = np.mean((_decoded(adapted, latents, small_sampling) - target) ** 2)
        mean = universal.mean(0)
        _, _, vt = np.linalg.svd(universal - mean, full_matrices=False)
        plain = mean + (universal - mean) @ vt[:q].T @ vt[:q]
        err_plain = np.mean((_decoded(codec, plain, small_sampling) - target) ** 2)
        assert err < err_plain, (q, err, err_plain)
        errors.append(err)
    assert errors[0] > errors[1] > errors[2]


def test_an_adapted_codec_saves_and_loads(small_sampling, tmp_path):
    codec = _codec(seed=6)
    rng = np.random.default_rng(5)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)))
    adapted, latents, _ = adapt_material(codec, btf, 4)
    path = adapted.save(tmp_path / "adapted.safetensors")
    back = unibtf.UniversalCodec.load(path)
    assert back.latent_size == 4
    assert back.training_record["adapted"]["material"] == "lowrank"
    np.testing.assert_allclose(_decoded(back, latents, small_sampling),
                               _decoded(adapted, latents, small_sampling), atol=1e-6)


def test_bad_inputs_are_refused(small_sampling):
    codec = _codec()
    ls, vs = _pairs(small_sampling)
    good = np.random.default_rng(0).normal(size=(50, M))
    with pytest.raises(UnibtfError, match="latent size must be in"):
        adapt_codec(codec, good, ls, vs, M + 1)
    with pytest.raises(UnibtfError, match="shape"):
        adapt_codec(codec, good[:, :5], ls, vs, 3)
    bad = good.copy()
    bad[3, 2] = np.nan
    with pytest.raises(UnibtfError, match="finite"):
        adapt_codec(codec, bad, ls, vs, 3)
    with pytest.raises(UnibtfError, match="linear in its latent"):
        adapt_codec(_codec(kind="mlp", encoder="pooling"), good, ls, vs, 3)
    with pytest.raises(UnibtfError, match="projection encoder"):
        adapt_codec(_codec(encoder="pooling"), good, ls, vs, 3)
