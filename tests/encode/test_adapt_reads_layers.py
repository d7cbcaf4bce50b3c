"""An adapted output layer that reads the last N hidden layers (`unibtf.adapt.adapt_material`
``reads_layers``, ``CodecConfig.decoder_reads_layers``): built as a plain wider ReLU MLP
whose carried blocks are exact, so a material in the span of the concatenated layers comes
back at its rank, which the last layer's span alone cannot do."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_adapt import HIDDEN, M, _decoded, _pairs
from test_adapt import _codec as small_adaptable_codec

from unibtf import ArrayBtf, BtfMetadata
from unibtf.adapt import _features, adapt_material, adapted_head_floats
from unibtf.encode import decode_at_pairs
from unibtf.errors import UnibtfError
from unibtf.model.basis_decoder import carried_width, hidden_widths
from unibtf.model.codec import CodecConfig, UniversalCodec


def _codec(layers: int = 2, seed: int = 0) -> UniversalCodec:
    return small_adaptable_codec(seed=seed, layers=layers)


def _material_in_span(codec, sampling, reads: int, rank: int, seed: int = 1):
    """Preprocessed values y = A_t phi, phi the last ``reads`` hidden layers and 1, with
    the texels' A in a rank-``rank`` affine subspace; -> (Btf, y [T, n, 3])."""
    ls, vs = _pairs(sampling)
    with torch.no_grad():
        phi = _features(codec.decoder, ls, vs, reads).numpy()  # [n, F]
    rng = np.random.default_rng(seed)
    f = phi.shape[1]
    basis = rng.normal(0, 0.4 / np.sqrt(f), size=(rank + 1, 3, f))
    scores = rng.normal(size=(200, rank))
    a = basis[0][None] + np.einsum("tr,rcf->tcf", scores, basis[1:])
    y = np.einsum("nf,tcf->tnc", phi, a)
    values = codec.postprocess(y).astype(np.float32)
    btf = ArrayBtf(values.reshape(10, 20, len(sampling), 3), sampling,
                   BtfMetadata(name="span", material_class="test"))
    return btf, codec.preprocess(values.reshape(200, len(sampling), 3).astype(np.float64))


def test_the_widths_carry_each_earlier_layer_at_its_cheapest():
    # the shipped k = 256's basis MLP (2 x 512) adapted to 32: the first layer carried as a
    # rank-99 projection and its negation (198 units) rather than itself (512)
    assert carried_width(512, 32) == 198 and carried_width(24, 3) == 24
    assert hidden_widths(512, 2, 2, 32) == [512, 710]
    assert hidden_widths(512, 2, 1, 32) == [512, 512]
    assert hidden_widths(24, 3, 3, 2) == [24, 42, 60]
    assert hidden_widths(24, 3, 2, 2) == [24, 24, 42]
    with pytest.raises(UnibtfError, match="1 to 2 hidden layers"):
        hidden_widths(24, 2, 3, 2)
    with pytest.raises(UnibtfError, match="needs the latent size"):
        hidden_widths(24, 2, 2)


def test_the_config_counts_and_checks_the_wider_layers():
    cfg = CodecConfig(latent_size=2, decoder_hidden=HIDDEN, decoder_layers=3,
                      decoder_reads_layers=3, decoder_kind="basis", encoder_kind="projection")
    codec = UniversalCodec(cfg)
    weights = sum(layer.weight.numel() for layer in codec.decoder.linear_layers())
    assert cfg.parameter_count() == weights
    assert [layer.out_features for layer in codec.decoder.linear_layers()] == [24, 42, 60, 9]
    assert CodecConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(UnibtfError, match="decoder_reads_layers"):
        replace(cfg, decoder_reads_layers=4)
    with pytest.raises(UnibtfError, match="decoder_reads_layers"):
        CodecConfig(decoder_kind="mlp", decoder_reads_layers=2)


@pytest.mark.parametrize("layers,reads,rank", [
    (2, 2, 2),  # the first layer carried as a projection and its negation (18 < 24 units)
    (2, 2, 3),  # carried as itself (24 units: no cheaper)
    (3, 3, 2),  # two carried layers, the first passed on through the second's identity
    (3, 2, 2),  # the first layer not read
])
def test_a_material_in_the_span_of_the_read_layers_comes_back_at_its_rank(
        small_sampling, layers, reads, rank):
    codec = _codec(layers)
    btf, target = _material_in_span(codec, small_sampling, reads, rank)
    adapted, latents, report = adapt_material(codec, btf, rank, ridge=1e-9, reads_layers=reads)
    assert adapted.config.decoder_reads_layers == reads and report.reads_layers == reads
    assert [layer.out_features for layer in adapted.decoder.linear_layers()[:-1]] == \
        hidden_widths(HIDDEN, layers, reads, rank)
    assert report.head_floats == adapted_head_floats(codec, rank, reads) == \
        3 * (rank + 1) * (reads * HIDDEN + 1)
    scale = np.abs(target).max()
    err = np.abs(_decoded(adapted, latents, small_sampling) - target).max()
    assert err < 2e-3 * scale, err
    # the last layer's span alone does not hold the material
    last = adapt_material(codec, btf, rank, ridge=1e-9)
    assert np.abs(_decoded(*last[:2], small_sampling) - target).max() > 20 * err


def test_reading_more_layers_never_fits_worse_and_saves_and_loads(small_sampling, tmp_path):
    """On values of no particular span (the universal decoder's own, plus a texture), the
    wider span fits at least as well at every q; the adapted codec round-trips its file."""
    codec = _codec(seed=4)
    rng = np.random.default_rng(3)
    ls, vs = _pairs(small_sampling)
    coeffs = torch.as_tensor(rng.normal(size=(200, M)), dtype=torch.float32)
    y = decode_at_pairs(codec.decoder, coeffs, ls, vs).numpy()
    y = y + 0.3 * np.sin(3 * ls[:, :1].numpy() + 5 * vs[:, 1:].numpy())[None] * \
        rng.normal(size=(200, 1, 3))
    btf = ArrayBtf(codec.postprocess(y).astype(np.float32).reshape(10, 20, -1, 3),
                   small_sampling, BtfMetadata(name="textured", material_class="test"))
    target = codec.preprocess(np.asarray(btf.read_flat(np.arange(200)), np.float64))
    for q in (2, 5):
        one = adapt_material(codec, btf, q)
        two = adapt_material(codec, btf, q, reads_layers=2)
        e1 = np.mean((_decoded(*one[:2], small_sampling) - target) ** 2)
        e2 = np.mean((_decoded(*two[:2], small_sampling) - target) ** 2)
        assert e2 < e1, (q, e1, e2)
    two[0].save(tmp_path / "adapted.safetensors")
    back = UniversalCodec.load(tmp_path / "adapted.safetensors")
    assert back.config.decoder_reads_layers == 2
    np.testing.assert_array_equal(_decoded(back, two[1], small_sampling),
                                  _decoded(two[0], two[1], small_sampling))


def test_an_adapted_codec_adapts_again_only_at_its_own_reading(small_sampling):
    codec = _codec(seed=6)
    btf, _ = _material_in_span(codec, small_sampling, 2, 3)
    adapted = adapt_material(codec, btf, 5, reads_layers=2)[0]
    with pytest.raises(UnibtfError, match="already reads 2 hidden layers"):
        adapt_material(adapted, btf, 3, reads_layers=1)
    again = adapt_material(adapted, btf, 3, reads_layers=2)[0]
    assert again.config.decoder_reads_layers == 2
    # carried as a projection (18 units at q = 2): another q would need other widths
    narrow = adapt_material(codec, btf, 2, reads_layers=2)[0]
    with pytest.raises(UnibtfError, match=r"units sized for k = 2 \(hidden widths \[24, 42\]\)"):
        adapt_material(narrow, btf, 1, reads_layers=2)
    assert adapt_material(narrow, btf, 2, reads_layers=2)[0].config.latent_size == 2
    with pytest.raises(UnibtfError, match="1 to 2 hidden layers"):
        adapt_material(codec, btf, 3, reads_layers=3)


def test_evaluate_adds_a_row_per_reading(tmp_path, small_sampling):
    from unibtf.evaluate.report import evaluate_materials, quick_config

    codec = _codec(seed=8)
    btf, _ = _material_in_span(codec, small_sampling, 2, 3, seed=5)
    cfg = replace(quick_config(), include_custom=False, pca_budgets=(), fig7_percents=(),
                  write_latent_maps=False, eval_pairs=None, max_eval_texels=200,
                  metric="model", adapt_sizes=(3,), adapt_layers=(1, 2))
    by = {x["method"]: x for x in evaluate_materials([btf], [codec], tmp_path, cfg,
                                                     log=lambda s: None).records}
    one, two = by["Universal (12) adapted to 3"], by[
        "Universal (12) adapted to 3, output reads 2 layers"]
    assert two["floats_per_texel"] == round(3 + 3 * 4 * (2 * HIDDEN + 1) / 160_000, 2)
    assert two["mse_x1e4"] < 0.01 * one["mse_x1e4"]  # the material is in the wider span
    from unibtf.errors import ParameterError

    with pytest.raises(ParameterError, match=r"must be in 1 \.\. 2 .*got \[3\]"):
        evaluate_materials([btf], [codec], tmp_path / "bad", replace(cfg, adapt_layers=(1, 3)),
                           log=lambda s: None)


def test_the_encode_command_refuses_adapt_layers_without_adapt(tmp_path, capsys):
    from unibtf.cli import main

    assert main(["encode", str(tmp_path / "missing.h5"), "-o", str(tmp_path / "z.npy"),
                 "--adapt-layers", "2"]) != 0
    assert "--adapt-layers needs --adapt" in capsys.readouterr().err
