"""Material-adapted codecs (`unibtf.adapt`): the fold is exact, the subspace is the decoded
values' least-squares optimum in the decoder's feature span, and the result is an ordinary
codec that every command finds beside its latents."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf import ArrayBtf, BtfMetadata
from unibtf.adapt import adapt_material, adapted_head_floats
from unibtf.encode import decode_at_pairs, encode_btf
from unibtf.errors import UnibtfError
from unibtf.model.codec import CodecConfig
from unibtf.model.projection_encoder import project_latents
from unibtf.sampling import stereographic

M = 12
HIDDEN = 24


def _codec(seed: int = 0, kind: str = "basis", encoder: str = "projection", layers: int = 2):
    cfg = CodecConfig(latent_size=M, decoder_hidden=HIDDEN, decoder_layers=layers, angular_width=16,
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


def _values(codec, btf) -> np.ndarray:
    flat = np.arange(btf.height * btf.width)
    return codec.preprocess(np.asarray(btf.read_flat(flat), np.float64))


def _mse(a, b) -> float:
    return float(np.mean((a - b) ** 2))


def test_a_material_of_rank_q_is_reproduced_at_q(small_sampling):
    """Values the decoder makes from rank-3 coefficients lie in a 3-dimensional affine
    subspace of its feature span: adapted at q = 3 they decode exactly (the universal
    codec's own ridge projection does not, at 169 pairs), at q = 2 they do not."""
    codec = _codec()
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(3, M))
    coeffs = 0.4 + rng.normal(size=(200, 3)) @ directions  # rank 3 around a mean
    btf = _material(codec, small_sampling, coeffs)
    target = _values(codec, btf)
    adapted, latents, report = adapt_material(codec, btf, 3, ridge=1e-9)  # exact fit
    assert adapted.latent_size == 3 and latents.shape == (10, 20, 3)
    assert report.explained > 1 - 1e-6 and report.universal_latent_size == M
    assert report.head_floats == adapted_head_floats(adapted) == 3 * 4 * (HIDDEN + 1)
    err = np.abs(_decoded(adapted, latents, small_sampling) - target).max()
    assert err < 2e-3, err
    # the default ridge (towards the universal code, for sparse pairs) costs little here
    default = _decoded(*adapt_material(codec, btf, 3)[:2], small_sampling)
    assert np.abs(default - target).max() < 0.01
    universal = np.abs(_decoded(codec, encode_btf(codec, btf), small_sampling) - target).max()
    assert universal > 10 * err
    np.testing.assert_allclose(latents.reshape(-1, 3).std(0), 1.0, rtol=1e-3)  # whitened
    adapted2, lat2, rep2 = adapt_material(codec, btf, 2)
    assert rep2.explained < 0.95
    assert np.abs(_decoded(adapted2, lat2, small_sampling) - target).max() > 0.05


def test_the_adapted_codecs_own_encoder_gives_its_latents(small_sampling):
    """The latents are the least-squares fit of the values through the folded basis: the
    adapted codec's projection encoder (without its ridge prior) finds them again; with
    the prior, nearly (it shrinks weak channels a little at 169 pairs)."""
    codec = _codec(seed=3)
    rng = np.random.default_rng(2)
    coeffs = rng.normal(size=(200, M)) * np.geomspace(1.0, 0.05, M)
    btf = _material(codec, small_sampling, coeffs)
    adapted, latents, _ = adapt_material(codec, btf, 5, ridge=1e-9)
    ls, vs = _pairs(small_sampling)
    with torch.no_grad():
        basis = adapted.angular_weights(torch.cat([ls, vs], dim=-1)).double()
    exact = project_latents(torch.as_tensor(_values(codec, btf)), basis, ridge=1e-9).numpy()
    np.testing.assert_allclose(exact, latents.reshape(-1, 5), atol=2e-3)
    again = encode_btf(adapted, btf).reshape(-1, 5)  # the codec's own encoder, ridge on
    np.testing.assert_allclose(again, latents.reshape(-1, 5), atol=0.05 * np.abs(latents).max())


def test_the_subspace_is_optimal_in_the_decoded_values_metric(small_sampling):
    """Against two rank-q codes of the same material: the universal codec's coefficients
    cut to their own principal subspace (plain PCA of the coefficients, the code the
    decoder's M functions allow), and the adapted code; the adapted one is lower at every
    q, and the error falls with q."""
    codec = _codec(seed=5)
    rng = np.random.default_rng(4)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)) * np.geomspace(1, 0.1, M))
    target = _values(codec, btf)
    universal = encode_btf(codec, btf).reshape(-1, M).astype(np.float64)
    errors = []
    for q in (2, 4, 6):
        adapted, latents, _ = adapt_material(codec, btf, q)
        err = _mse(_decoded(adapted, latents, small_sampling), target)
        mean = universal.mean(0)
        vt = np.linalg.svd(universal - mean, full_matrices=False)[2][:q]
        plain = mean + (universal - mean) @ vt.T @ vt
        err_plain = _mse(_decoded(codec, plain, small_sampling), target)
        assert err < err_plain, (q, err, err_plain)
        errors.append(err)
    assert errors[0] > errors[1] > errors[2]


def test_the_ridge_rule_follows_the_pairs():
    from unibtf.adapt import feature_ridge

    assert feature_ridge(161, 6561) == pytest.approx(1.0e-4, rel=0.01)  # measured best
    assert feature_ridge(161, 656) == pytest.approx(1.0e-2, rel=0.01)
    assert 0.1 <= feature_ridge(161, 66) <= 1.1


def test_a_subset_of_the_pairs_adapts_close_to_all_of_them(small_sampling):
    codec = _codec(seed=9)
    rng = np.random.default_rng(7)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)) * np.geomspace(1, 0.1, M))
    target = _values(codec, btf)
    full = _mse(_decoded(*adapt_material(codec, btf, 4)[:2], small_sampling), target)
    pairs = np.sort(rng.choice(len(small_sampling), 60, replace=False))
    adapted, latents, report = adapt_material(codec, btf, 4, pairs=pairs)
    assert report.pairs == 60
    part = _mse(_decoded(adapted, latents, small_sampling), target)  # scored at every pair
    assert full * (1 - 1e-6) <= part < 3 * full + 1e-6  # the all-pair fit's optimum, to rounding


def test_a_subset_of_the_pairs_chooses_the_subspace_for_every_pair(small_sampling):
    # a material exactly in the feature span: 60 pairs determine every texel's A, and the
    # rank-q subspace is then taken in the metric of all the pairs (not the 60 fitted):
    # the same codec as the all-pair fit's, to rounding
    codec = _codec(seed=9)
    rng = np.random.default_rng(7)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)) * np.geomspace(1, 0.1, M))
    full = _decoded(*adapt_material(codec, btf, 4)[:2], small_sampling)
    pairs = np.sort(rng.choice(len(small_sampling), 60, replace=False))
    part = _decoded(*adapt_material(codec, btf, 4, pairs=pairs)[:2], small_sampling)
    assert _mse(part, full) < 1e-6 * _mse(full, full.mean((0, 1)))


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
    btf = _material(codec, small_sampling, np.random.default_rng(0).normal(size=(200, M)))
    with pytest.raises(UnibtfError, match="latent size must be in"):
        adapt_material(codec, btf, 3 * (HIDDEN + 1) + 1)
    with pytest.raises(UnibtfError, match="latent size must be in"):
        adapt_material(codec, btf, 0)
    with pytest.raises(UnibtfError, match="indices into the 169 pairs of lowrank"):
        adapt_material(codec, btf, 3, pairs=[0, 169])
    with pytest.raises(UnibtfError, match="linear in its latent"):
        adapt_material(_codec(kind="mlp", encoder="pooling"), btf, 3)
    with pytest.raises(UnibtfError, match="projection encoder"):
        adapt_material(_codec(encoder="pooling"), btf, 3)
    values = np.asarray(btf.values).copy()
    values[1, 2, 5, 0] = np.nan
    bad = ArrayBtf(values, small_sampling, BtfMetadata(name="bad"))
    with pytest.raises(UnibtfError, match="texels 0..199 of bad"):
        adapt_material(codec, bad, 3)


def test_encode_adapt_writes_a_model_that_decode_and_export_find(tmp_path, smooth_btf, capsys):
    from unibtf.cli import main
    from unibtf.formats.container import write_container
    from unibtf.latent_io import read_latents
    from unibtf.package_io import load_material_package

    codec = _codec(seed=7)
    model = tmp_path / "universal.safetensors"
    codec.save(model)
    src = write_container(tmp_path / "m.h5", smooth_btf)
    out = tmp_path / "lat.exr"
    assert main(["encode", str(src), "--model", str(model), "--adapt", "4", "-o", str(out),
                 "--no-progress"]) == 0
    said = capsys.readouterr().out
    assert "adapted the k = 12 model to the material at k = 4" in said
    lat, meta = read_latents(out)
    assert lat.shape == (9, 7, 4) and meta["adapted"] and meta["model"] == "lat.model.safetensors"
    assert meta["encode"]["adapt"]["head_floats"] == 3 * 5 * 25
    adapted = unibtf.UniversalCodec.load(tmp_path / "lat.model.safetensors")
    assert (tmp_path / "lat.model.json").is_file()  # not lat.json / lat.safetensors
    assert not (tmp_path / "lat.safetensors").exists()
    # decode without --model: the adapted codec beside the maps
    assert main(["decode", str(out), "--texel", "2", "3", "--sampling", str(src),
                 "-o", str(tmp_path / "ab.npy")]) == 0
    s = smooth_btf.sampling
    want = adapted.decode(np.repeat(lat[2, 3][None], len(s), 0), s.light, s.view)
    np.testing.assert_allclose(np.load(tmp_path / "ab.npy"), want, rtol=1e-5, atol=1e-6)
    # 4 adapted floats reconstruct the texel better than the universal model's 12
    universal = encode_btf(codec, smooth_btf)
    ref = codec.decode(np.repeat(universal[2, 3][None], len(s), 0), s.light, s.view)
    truth = np.log(smooth_btf.values[2, 3] + 1e-3)
    assert np.abs(np.log(want + 1e-3) - truth).mean() < np.abs(np.log(ref + 1e-3) - truth).mean()
    # export without --model: the package carries the adapted decoder
    assert main(["export", str(out), "-o", str(tmp_path / "pkg"), "--no-onnx"]) == 0
    pkg = load_material_package(tmp_path / "pkg")
    assert pkg.build_codec().latent_size == 4
    # the latent applications decode with it too; the ones that compare latent spaces refuse
    assert main(["mipmap", str(out), "-o", str(tmp_path / "mip")]) == 0
    assert main(["tsne", str(out), str(out), "-o", str(tmp_path / "t.png")]) == 2
    assert "own space" in capsys.readouterr().err
    # moved without its model: one line naming what is missing
    (tmp_path / "lat.model.safetensors").rename(tmp_path / "elsewhere.safetensors")
    capsys.readouterr()
    assert main(["decode", str(out), "-o", str(tmp_path / "img.exr")]) == 2
    assert "lat.model.safetensors" in capsys.readouterr().err
    # a source model too small for the size asked: the flag is named
    assert main(["encode", str(src), "--latent-size", "32", "--adapt", "32", "-o",
                 str(tmp_path / "b.exr"), "--no-progress"]) == 2
    assert "--latent-size 128 or 256" in capsys.readouterr().err
    # without --model or --latent-size, --adapt starts from the shipped k = 256
    assert main(["encode", str(src), "--adapt", "8", "-o", str(tmp_path / "c.npy"),
                 "--no-progress"]) == 0
    assert read_latents(tmp_path / "c.npy")[1]["encode"]["adapt"]["universal_latent_size"] == 256


def test_evaluate_adds_an_adapted_row_equal_to_a_direct_computation(tmp_path, small_sampling):
    from dataclasses import replace

    from unibtf.errors import ParameterError
    from unibtf.evaluate.report import evaluate_materials, quick_config

    codec = _codec(seed=8)
    rng = np.random.default_rng(6)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)) * np.geomspace(1, 0.1, M))
    cfg = replace(quick_config(), include_custom=False, pca_budgets=(), fig7_percents=(),
                  write_latent_maps=False, eval_pairs=None, max_eval_texels=200,
                  metric="model", adapt_sizes=(4,))
    r = evaluate_materials([btf], [codec], tmp_path, cfg, log=lambda s: None)
    by = {x["method"]: x for x in r.records}
    row = by["Universal (12) adapted to 4"]
    assert row["family"] == "universal_adapted" and row["floats_per_texel"] == 4.0
    adapted, latents, _ = adapt_material(codec, btf, 4)
    target = codec.preprocess(np.asarray(btf.read_flat(np.arange(200)), np.float64))
    direct = 1e4 * np.mean((_decoded(adapted, latents, small_sampling) - target) ** 2)
    assert row["mse_x1e4"] == pytest.approx(direct, rel=1e-4)
    assert row["mse_x1e4"] > by["Universal (12)"]["mse_x1e4"]
    with pytest.raises(ParameterError, match="below the largest evaluated codec"):
        evaluate_materials([btf], [codec], tmp_path, replace(cfg, adapt_sizes=(12,)),
                           log=lambda s: None)
    # --adapt-from: a row per source codec and size below its k
    small = CodecConfig(**{**codec.config.to_dict(), "latent_size": 6})
    other = unibtf.UniversalCodec(small, codec.preprocessing).eval()
    both = evaluate_materials([btf], [other, codec], tmp_path / "b",
                              replace(cfg, adapt_sizes=(4, 8), adapt_from=(6, 12)),
                              log=lambda s: None)
    assert {x["method"] for x in both.records if x["family"] == "universal_adapted"} == {
        "Universal (6) adapted to 4", "Universal (12) adapted to 4", "Universal (12) adapted to 8"}
    with pytest.raises(ParameterError, match="not evaluated adaptable codecs"):
        evaluate_materials([btf], [codec], tmp_path, replace(cfg, adapt_from=(7,)),
                           log=lambda s: None)


def test_gcv_chooses_a_ridge_that_predicts_unseen_pairs():
    """`_gcv_ridge` scores every ridge of its grid from one pass over the texels' residuals;
    on a noisy linear problem its choice predicts fresh pairs (drawn like the fitted ones)
    within 10 % of the grid's best ridge, and neither shrinks everything nor nothing."""
    from unibtf.adapt import GCV_GRID, _gcv_ridge

    rng = np.random.default_rng(4)
    n, p, texels = 150, 30, 300
    phi = torch.from_numpy(rng.normal(size=(n, p)))
    fresh = torch.from_numpy(rng.normal(size=(2000, p)))
    w = torch.from_numpy(rng.normal(size=(texels, 3, p)) * np.geomspace(1.0, 0.01, p))
    truth = torch.einsum("nh,bch->bnc", phi, w)
    r = truth + 0.3 * torch.from_numpy(rng.normal(size=truth.shape))
    gram = phi.T @ phi / n
    chosen = _gcv_ridge(gram, phi, lambda flat: (None, r[flat]), texels, 64)
    mean_eig = float(torch.trace(gram)) / p

    def unseen_error(rel: float) -> float:
        c = torch.linalg.solve(gram + rel * mean_eig * torch.eye(p),
                               torch.einsum("nh,bnc->hbc", phi, r).reshape(p, -1) / n)
        pred = torch.einsum("mh,hbc->bmc", fresh, c.reshape(p, texels, 3))
        return float((pred - torch.einsum("mh,bch->bmc", fresh, w)).square().mean())

    errors = {rel: unseen_error(rel) for rel in GCV_GRID}
    assert GCV_GRID[0] < chosen < GCV_GRID[-1]
    assert errors[chosen] <= 1.1 * min(errors.values()), (chosen, min(errors, key=errors.get))


def test_the_default_ridge_is_the_capped_gcv_choice(small_sampling):
    codec = _codec(seed=5)
    rng = np.random.default_rng(6)
    btf = _material(codec, small_sampling, rng.normal(size=(200, M)))
    from unibtf.adapt import feature_ridge

    adapted, _, _ = adapt_material(codec, btf, 4)
    rec = adapted.training_record["adapted"]
    assert rec["ridge_rule"] == "gcv, capped by feature_ridge"
    assert 0 < rec["feature_ridge"] <= feature_ridge(HIDDEN + 1, len(small_sampling))
    ruled, _, _ = adapt_material(codec, btf, 4, ridge="rule")
    assert ruled.training_record["adapted"]["feature_ridge"] == feature_ridge(
        HIDDEN + 1, len(small_sampling))
    with pytest.raises(UnibtfError, match="ridge must be a number, 'rule' or None"):
        adapt_material(codec, btf, 4, ridge="gvc")
