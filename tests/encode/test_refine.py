"""Encode-time refinement (`unibtf.refine`, `unibtf encode --refine`): it lowers the
material's error at all pairs, leaves the decoder untouched, is seeded and streams."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf.cli import main as cli_main
from unibtf.encode import decode_at_pairs, encode_btf
from unibtf.errors import UnibtfError
from unibtf.formats.container import write_container
from unibtf.latent_io import read_latents
from unibtf.refine import RefineConfig, refine_latents


def _mse_x1e4(codec, btf, latents) -> float:
    y = codec.preprocess(torch.from_numpy(btf.values.reshape(-1, len(btf.sampling), 3)))
    ls = torch.as_tensor(btf.sampling.light_stereo, dtype=torch.float32)
    vs = torch.as_tensor(btf.sampling.view_stereo, dtype=torch.float32)
    pred = decode_at_pairs(codec.decoder, torch.from_numpy(latents.reshape(-1, latents.shape[-1])),
                           ls, vs)
    return 1e4 * float(torch.mean((pred - y) ** 2))


def test_refinement_lowers_the_error_and_leaves_the_decoder_alone(codec, smooth_btf):
    z0 = encode_btf(codec, smooth_btf)
    state = {k: v.clone() for k, v in codec.state_dict().items()}
    cfg = RefineConfig(steps=30, pairs_per_step=64, lr=0.05, chunk_texels=32, seed=3)
    z1, report = refine_latents(codec, smooth_btf, z0, cfg)
    before, after = _mse_x1e4(codec, smooth_btf, z0), _mse_x1e4(codec, smooth_btf, z1)
    assert after < 0.7 * before, (before, after)
    assert report.texels == 63 and report.steps == 30 and report.pairs_per_step == 64
    assert report.mse_x1e4_after < report.mse_x1e4_before and report.kept_fraction > 0.5
    assert report.seconds > 0 and report.to_dict()["seconds_per_1000_texels"] > 0
    assert all(torch.equal(v, state[k]) for k, v in codec.state_dict().items())
    assert all(p.requires_grad for p in codec.decoder.parameters())  # restored
    assert np.array_equal(z0, encode_btf(codec, smooth_btf))  # input latents not modified
    # seeded: the same run gives the same bytes
    short = RefineConfig(steps=3, pairs_per_step=16, chunk_texels=32, seed=3)
    assert np.array_equal(refine_latents(codec, smooth_btf, z0, short)[0],
                          refine_latents(codec, smooth_btf, z0, short)[0])
    # a texel keeps its start where refining made it worse on the check pairs: a rate so
    # large that every step overshoots keeps (nearly) every start
    z4, r4 = refine_latents(codec, smooth_btf, z0, RefineConfig(steps=5, lr=50.0, seed=3))
    assert r4.mse_x1e4_after <= r4.mse_x1e4_before
    kept = np.all(z4 == z0, axis=-1).mean()
    assert kept == pytest.approx(1.0 - r4.kept_fraction) and kept > 0.5
    # zero steps: the latents as they were
    z3, r3 = refine_latents(codec, smooth_btf, z0, RefineConfig(steps=0))
    assert np.array_equal(z3, z0) and r3.mse_x1e4_before == r3.mse_x1e4_after


def test_bad_refinement_arguments_are_clear_errors(codec, smooth_btf):
    z0 = encode_btf(codec, smooth_btf)
    with pytest.raises(UnibtfError, match=r"needs \(9, 7, 16\)"):
        refine_latents(codec, smooth_btf, z0[:, :3])
    with pytest.raises(UnibtfError, match="steps must be >= 0"):
        RefineConfig(steps=-1)
    with pytest.raises(UnibtfError, match="lr must be"):
        RefineConfig(lr=float("nan"))


def test_cli_encode_refine_records_its_report(tmp_path, smooth_btf, capsys):
    src = tmp_path / "smooth.h5"
    write_container(src, smooth_btf)
    out = tmp_path / "z.npy"
    assert cli_main(["encode", str(src), "-o", str(out), "--refine", "5", "--refine-pairs", "32",
                     "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "refined 63 texels x 5 steps" in text and "per 1,000 texels" in text
    lat, meta = read_latents(out)
    assert lat.shape == (9, 7, 32) and meta["encode"]["refine"]["steps"] == 5
    assert cli_main(["encode", str(src), "-o", str(tmp_path / "y.npy"), "--refine", "-2"]) == 2
    assert "--refine must be" in capsys.readouterr().err
