"""Quantisation-aware training (the recipe's ``latent_noise``): the field's records, the
noise's magnitude per format, that the objective perturbs the decoder's latents
straight-through, and that training without the option is the training of before."""

from __future__ import annotations

import json

import pytest
import torch

import unibtf.train.trainer as trainer_module
from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig, UniversalCodec
from unibtf.train import train
from unibtf.train.loop import (
    BC7_NOISE_RMS,
    MATERIAL_RANGE_FRACTION,
    TrainingObjective,
    quantisation_noise,
)
from unibtf.train.recipes import TrainRecipe, recipe

SMALL = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
FAST = dict(encoder_pairs=24, loss_pairs=16, batch_size=16, warmup_steps=5,
            validation_interval=10, validation_texels=8, final_validation_texels=16)


def test_the_field_round_trips_and_old_records_load():
    on = recipe("finetune", latent_noise="bc7")
    d = on.to_dict()
    assert d["latent_noise"] == "bc7" and TrainRecipe.from_dict(d) == on
    off = recipe("cpu")
    assert "latent_noise" not in off.to_dict()  # records of before: no such key
    assert TrainRecipe.from_dict(off.to_dict()).latent_noise is None
    with pytest.raises(UnibtfError, match="latent_noise must be one of uint8, uint4, bc7"):
        recipe("cpu", latent_noise="float16")


def _latents(b=4096, k=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, k, generator=g) * torch.linspace(0.5, 3.0, k) + torch.arange(k)


@pytest.mark.parametrize("fmt,steps", [("uint8", 255), ("uint4", 15)])
def test_affine_noise_is_half_a_step_of_a_materials_range(fmt, steps):
    z = _latents()
    torch.manual_seed(1)
    noise = quantisation_noise(z, fmt)
    lo, hi = torch.quantile(z, torch.tensor([0.001, 0.999]), dim=0)
    step = MATERIAL_RANGE_FRACTION * (hi - lo) / steps  # a step of a material's range
    per = noise / step
    assert float(per.abs().max()) <= 0.5 + 1e-5  # at most half a step
    assert abs(float(per.std()) - 12 ** -0.5) < 0.01  # uniform: step / sqrt(12)
    assert abs(float(per.mean())) < 0.01


def test_bc7_noise_has_the_measured_rms_per_range():
    z = _latents()
    torch.manual_seed(2)
    noise = quantisation_noise(z, "bc7")
    lo, hi = torch.quantile(z, torch.tensor([0.001, 0.999]), dim=0)
    rel = noise / (hi - lo)  # the batch's range
    for c in range(z.shape[1]):  # channel c is component c % 4 of its RGBA layer
        r = rel[:, c]
        assert abs(float(r.pow(2).mean().sqrt()) / BC7_NOISE_RMS[c % 4] - 1) < 0.06, c
        kurtosis = float(r.pow(4).mean() / r.pow(2).mean() ** 2)
        assert 4.5 < kurtosis < 7.5, kurtosis  # Laplace: 6 (a Gaussian's is 3)
    with pytest.raises(UnibtfError, match="unknown latent format 'png'"):
        quantisation_noise(z, "png")


def _objective_inputs(codec, b=32, p=20, l_pairs=12, seed=0):
    g = torch.Generator().manual_seed(seed)
    enc_in = torch.rand(p, 4, generator=g) - 0.5
    values = torch.randn(b, p, 3, generator=g)
    mask = torch.ones(b, p, dtype=torch.bool)
    light, view = torch.rand(b, l_pairs, 2, generator=g), torch.rand(b, l_pairs, 2, generator=g)
    targets = torch.randn(b, l_pairs, 3, generator=g)
    return enc_in, values, mask, light, view, targets, float(b * l_pairs * 3)


@pytest.mark.parametrize("fmt,rms,fraction", [
    ("uint4", 1 / (15 * 12 ** 0.5), MATERIAL_RANGE_FRACTION),
    ("bc7", (sum(BC7_NOISE_RMS[c % 4] ** 2 for c in range(8)) / 8) ** 0.5, 1.0)])
def test_the_objective_feeds_noisy_latents_straight_through(fmt, rms, fraction):
    torch.manual_seed(0)
    codec = UniversalCodec(SMALL)
    inputs = _objective_inputs(codec)
    seen = {}

    class Spy(TrainingObjective):
        def decoder_loss(self, latents, *rest):
            seen["latents"] = latents
            latents.retain_grad()
            return super().decoder_loss(latents, *rest)

    obj = Spy(codec, "l2", latent_noise=fmt)
    loss = obj(*inputs)
    loss.backward()
    with torch.no_grad():
        clean = codec.encode_preprocessed(inputs[1], codec.angular_weights(inputs[0]), inputs[2])
    d = seen["latents"].detach() - clean
    span = (clean.max(0).values - clean.min(0).values)
    rel = float((d / (fraction * span)).pow(2).mean().sqrt())
    assert 0.6 * rms < rel < 1.2 * rms, rel  # the stated magnitude (batch of 32)
    # straight-through: the encoder gets the gradient of the noisy latents unchanged
    g_latents = seen["latents"].grad
    assert g_latents is not None and float(g_latents.abs().sum()) > 0
    enc_grads = [p.grad for m in (codec.angular, codec.head) for p in m.parameters()
                 if p.grad is not None]
    assert enc_grads and sum(float(g.abs().sum()) for g in enc_grads) > 0


def test_without_the_option_the_objective_draws_nothing():
    torch.manual_seed(0)
    codec = UniversalCodec(SMALL)
    inputs = _objective_inputs(codec)
    state = torch.get_rng_state()
    a = TrainingObjective(codec, "l2")(*inputs)
    assert torch.equal(torch.get_rng_state(), state)
    b = TrainingObjective(codec, "l2", latent_noise=None)(*inputs)
    assert float(a.detach()) == float(b.detach())


class _ObjectiveOfBefore(TrainingObjective):
    """The objective as it was before the option: encode, then the decoder's loss."""

    def forward(self, encoder_inputs, encoder_values, mask, light_s, view_s, targets,
                normaliser):
        weights = self.codec.angular_weights(encoder_inputs)
        latents = self.codec.encode_preprocessed(encoder_values, weights, mask)
        return self.decoder_loss(latents, light_s, view_s, targets, normaliser)


def _weights(codec):
    return {k: v.detach().clone() for k, v in codec.state_dict().items()}


def test_training_without_the_option_is_bit_identical_to_before(tiny_database, tmp_path,
                                                                monkeypatch):
    now = _weights(train(tiny_database, tmp_path / "now", recipe="cpu", model=SMALL, steps=6,
                         seed=3, progress=False, **FAST))
    monkeypatch.setattr(trainer_module, "TrainingObjective", _ObjectiveOfBefore)
    before = _weights(train(tiny_database, tmp_path / "before", recipe="cpu", model=SMALL,
                            steps=6, seed=3, progress=False, **FAST))
    assert now.keys() == before.keys()
    for k in now:
        assert torch.equal(now[k], before[k]), k
    rec = json.loads((tmp_path / "now" / "model.json").read_text())["training"]
    assert "latent_noise" not in rec["recipe_fields"]


def test_a_run_with_the_option_records_it(tiny_database, tmp_path):
    train(tiny_database, tmp_path / "qat", recipe="cpu", model=SMALL, steps=2, seed=3,
          progress=False, latent_noise="uint4", **FAST)
    rec = json.loads((tmp_path / "qat" / "model.json").read_text())["training"]
    assert rec["recipe_fields"]["latent_noise"] == "uint4"
    loaded = UniversalCodec.load(tmp_path / "qat" / "model.safetensors")
    assert TrainRecipe.from_dict(loaded.training_record["recipe_fields"]).latent_noise == "uint4"


def test_the_trainer_trains_with_the_noise(tiny_database, tmp_path):
    off = _weights(train(tiny_database, tmp_path / "off", recipe="cpu", model=SMALL, steps=3,
                         seed=3, progress=False, **FAST))
    on = _weights(train(tiny_database, tmp_path / "on", recipe="cpu", model=SMALL, steps=3,
                        seed=3, progress=False, latent_noise="bc7", **FAST))
    assert any(not torch.equal(off[k], on[k]) for k in off)


def test_the_train_cli_flag_sets_the_field():
    from test_recipe_flags import _parsed

    assert _parsed("--latent-noise", "bc7").recipe_overrides()["latent_noise"] == "bc7"
    assert _parsed("--recipe", "finetune", "--latent-noise", "none"
                   ).recipe_overrides().get("latent_noise") is None
    assert "latent_noise" not in _parsed().recipe_overrides()
