"""The accuracy-diagnosis probes: latent refinement, per-material fit, error breakdown."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.evaluate.diagnosis import (
    FitConfig,
    FitResult,
    error_breakdown,
    fit_material,
    score_latents,
)
from unibtf.evaluate.metrics import mse_x1e4
from unibtf.model.codec import CodecConfig, UniversalCodec


@pytest.fixture
def toy_material():
    """A decoder with known latents: values are that decoder's own output, so latents
    exist that reproduce them exactly."""
    torch.manual_seed(0)
    decoder = UniversalCodec(CodecConfig(latent_size=4, angular_width=8, angular_hidden=8,
                                         angular_layers=1, encoder_hidden=8,
                                         decoder_hidden=16, decoder_layers=2)).decoder.eval()
    rng = np.random.default_rng(0)
    n, t = 60, 24
    inputs = torch.from_numpy(rng.uniform(-0.9, 0.9, (n, 4)).astype(np.float32))  # [n, 4]
    z_true = torch.from_numpy(rng.normal(size=(t, 4)).astype(np.float32))
    with torch.no_grad():
        values = torch.stack([decoder(z.expand(n, -1), inputs[:, :2], inputs[:, 2:])
                              for z in z_true])  # [t, n, 3]
    return decoder, z_true, values, inputs


def test_score_latents_is_the_table_metric(toy_material):
    decoder, z, values, inputs = toy_material
    noisy = values + 0.1
    got = score_latents(decoder, z, inputs[:, :2], inputs[:, 2:], noisy)
    assert got == pytest.approx(mse_x1e4(values.numpy(), noisy.numpy()), rel=1e-5)
    assert got == pytest.approx(100.0, rel=1e-4)  # 1e4 * 0.1^2


def test_frozen_decoder_refinement_recovers_the_latents(toy_material):
    decoder, z_true, values, inputs = toy_material
    start = z_true + 0.5 * torch.randn(z_true.shape, generator=torch.Generator().manual_seed(1))
    before = [p.detach().clone() for p in decoder.parameters()]
    cfg = FitConfig(train_decoder=False, minutes=None, max_steps=300, pairs_per_step=32,
                    lr_latents=3e-2, check_every=50, patience=100)
    res = fit_material(decoder, start, values, inputs, config=cfg)
    first, last = res.history[0]["mse_x1e4"], res.history[-1]["mse_x1e4"]
    assert first > 100.0
    assert last < 0.05 * first
    assert res.steps == 300 and res.stopped_by == "steps" and not res.converged
    # the decoder is frozen, and the caller's decoder and latents are never touched
    assert all(torch.equal(a, b) for a, b in zip(before, res.decoder.parameters()))
    assert all(torch.equal(a, p) for a, p in zip(before, decoder.parameters()))
    assert not torch.equal(start, res.latents)


def test_joint_fit_moves_a_copy_of_the_decoder_and_converges(toy_material):
    decoder, z_true, values, inputs = toy_material
    before = [p.detach().clone() for p in decoder.parameters()]
    cfg = FitConfig(train_decoder=True, minutes=None, max_steps=2000, pairs_per_step=32,
                    lr_latents=3e-2, lr_decoder=3e-3, check_every=20, patience=3,
                    tolerance=0.5)
    start = z_true + 0.3 * torch.randn(z_true.shape, generator=torch.Generator().manual_seed(2))
    res = fit_material(decoder, start, values, inputs, config=cfg)
    assert res.history[-1]["mse_x1e4"] < 0.5 * res.history[0]["mse_x1e4"]
    assert res.converged and res.stopped_by == "converged" and res.steps < 2000
    assert not all(torch.equal(a, b) for a, b in zip(before, res.decoder.parameters()))
    assert all(torch.equal(a, p) for a, p in zip(before, decoder.parameters()))
    # the curve's steps and seconds only grow
    steps = [h["step"] for h in res.history]
    secs = [h["seconds"] for h in res.history]
    assert steps == sorted(steps) and secs == sorted(secs) and steps[-1] == res.steps


def test_fit_material_rejects_mismatched_shapes(toy_material):
    decoder, z, values, inputs = toy_material
    with pytest.raises(UnibtfError, match="same T and n"):
        fit_material(decoder, z[:-1], values, inputs, config=FitConfig(max_steps=1))
    with pytest.raises(UnibtfError, match=r"shape \(T, 4\)"):
        fit_material(decoder, torch.zeros(len(z), 5), values, inputs)


def test_end_slope_of_a_power_law():
    hist = [{"step": 0, "seconds": 0.0, "mse_x1e4": 500.0}]  # the start: skipped
    hist += [{"step": i, "seconds": float(t), "mse_x1e4": 100.0 * t ** -0.5}
             for i, t in enumerate([1, 2, 4, 8, 16, 32, 64], start=1)]
    res = FitResult(torch.zeros(1, 1), None, hist)
    assert res.end_slope() == pytest.approx(-0.5, abs=1e-9)
    assert FitResult(torch.zeros(1, 1), None, hist[:3]).end_slope() is None


def test_error_breakdown_bins_and_shares():
    # 2 texels x 3 pairs x 3 channels; errors placed by hand
    y_true = np.zeros((2, 3, 3))
    y_pred = np.zeros((2, 3, 3))
    y_pred[:, 0] = 1.0  # pair 0 (light theta 10, view theta 80): squared error 1 each
    y_pred[0, 2, 0] = 2.0  # pair 2 (light theta 50): one squared error of 4
    v_true = np.full((2, 3, 3), 0.1)  # diffuse ...
    v_true[:, 0] = 0.001  # ... except pair 0: deep shadow
    v_true[0, 2, 0] = 3.0  # and the highlight
    out = error_breakdown(y_pred, y_true, v_true, np.array([10.0, 30.0, 50.0]),
                          np.array([80.0, 0.0, 90.0]))
    total = 6 * 1.0 + 4.0
    assert out["total"]["sse"] == pytest.approx(total)
    assert out["total"]["mse_x1e4"] == pytest.approx(1e4 * total / 18)
    light = {r["bin"]: r for r in out["light_theta"]}
    assert light["0-30"]["sse"] == pytest.approx(6.0) and light["0-30"]["count"] == 6
    assert light["30-45"]["sse"] == 0.0 and light["30-45"]["count"] == 6
    assert light["45-60"]["share"] == pytest.approx(0.4)
    view = {r["bin"]: r for r in out["view_theta"]}
    assert view["75-90"]["sse"] == pytest.approx(10.0) and view["75-90"]["count"] == 12
    levels = out["value_level"]
    assert [r["count"] for r in levels] == [6, 11, 1]
    assert [r["sse"] for r in levels] == pytest.approx([6.0, 0.0, 4.0])
    assert sum(r["share"] for r in levels) == pytest.approx(1.0)
    with pytest.raises(UnibtfError, match="one shape"):
        error_breakdown(y_pred, y_true, v_true[:1], np.zeros(3), np.zeros(3))
