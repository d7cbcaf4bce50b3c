"""Direction encodings of the decoder (issue 18 ablations): the stereographic default is
the shipped model exactly; "fourier" and "half" run on the torch paths (fast == reference,
fused training pass == autograd), train, save and load; every consumer that takes only
s(light), s(view) refuses them by name; the recipe's squared loss."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.model import UniversalCodec, model_preset
from unibtf.model.codec import CodecConfig
from unibtf.model.decoder import Decoder, direction_feature_count, direction_features
from unibtf.model.decoder_training import decoder_l1_loss, reference_decoder_l1_loss
from unibtf.sampling import stereographic
from unibtf.train.recipes import TrainRecipe, recipe

ENCODINGS = [("stereographic", 4), ("fourier", 4), ("fourier", 8), ("half", 4)]


def _config(encoding: str, frequencies: int, k: int = 8) -> CodecConfig:
    base = model_preset("cpu", k)
    return CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                          "angular_width": 16, "angular_hidden": 16, "encoder_hidden": 16,
                          "direction_encoding": encoding,
                          "direction_frequencies": frequencies})


def _directions(n: int, seed: int) -> torch.Tensor:
    """n upper-hemisphere unit vectors up to ~85 degrees."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d[:, 2] = d[:, 2].abs() + 0.1
    return torch.nn.functional.normalize(d, dim=1)


def _codec(encoding: str, frequencies: int, k: int = 8) -> UniversalCodec:
    torch.manual_seed(3)
    return UniversalCodec(_config(encoding, frequencies, k)).eval()


# ------------------------------------------------------------------ the default

def test_a_saved_cpu_model_decodes_as_the_plain_definition(tmp_path):
    """A saved ``cpu`` model's config record has no encoding keys, loads as the
    stereographic default, and its decode equals the first layer fed [z, s(l), s(v)] as
    before (the shipped weights are basis-decoder models since issue 18:
    tests/model/test_basis_decoder.py)."""
    torch.manual_seed(0)
    UniversalCodec(model_preset("cpu", 32)).save(tmp_path / "m.safetensors")
    record = json.loads((tmp_path / "m.json").read_text())
    assert "direction_encoding" not in record["config"]
    codec = UniversalCodec.load(tmp_path / "m.safetensors")
    assert codec.config.direction_encoding == "stereographic"
    assert codec.config.to_dict() == record["config"]  # records and checkpoints still match
    assert codec.decoder.direction_width == 4
    assert codec.decoder.net[0].in_features == 32 + 4
    light, view = _directions(300, 1), _directions(300, 2)
    z = torch.randn(300, 32, generator=torch.Generator().manual_seed(0)) * 0.05
    x = torch.cat([z, stereographic(light), stereographic(view)], dim=1)
    with torch.no_grad():
        expected = codec.postprocess(codec.decoder.net(x))
    torch.testing.assert_close(codec.decode(z, light, view), expected, rtol=1e-5, atol=1e-6)
    # the default-path (native where it builds) decode is exactly the torch call it was
    with torch.inference_mode():
        ls, vs = stereographic(light), stereographic(view)
        assert torch.equal(codec.decoder._forward_reference(z, ls, vs), codec.decoder.net(x))


def test_default_config_and_recipe_records_are_unchanged():
    assert "direction_encoding" not in CodecConfig().to_dict()
    assert "loss" not in recipe("paper").to_dict()  # L1 records read as before ...
    old_cpu = recipe("cpu", loss="l1").to_dict()
    assert "loss" not in old_cpu and TrainRecipe.from_dict(old_cpu).loss == "l1"
    assert recipe("cpu").to_dict()["loss"] == "l2"  # ... and the cpu recipe says its loss
    fourier = _config("fourier", 6)
    d = fourier.to_dict()
    assert (d["direction_encoding"], d["direction_frequencies"]) == ("fourier", 6)
    assert CodecConfig.from_dict(d) == fourier
    assert TrainRecipe.from_dict(recipe("cpu", loss="l2").to_dict()).loss == "l2"


def test_bad_encodings_are_refused_by_name():
    with pytest.raises(UnibtfError, match="direction_encoding .*'polar'"):
        CodecConfig(direction_encoding="polar")
    with pytest.raises(UnibtfError, match="direction_frequencies"):
        CodecConfig(direction_encoding="fourier", direction_frequencies=40)
    with pytest.raises(UnibtfError, match="unknown direction encoding 'polar'"):
        Decoder(8, direction_encoding="polar")
    with pytest.raises(UnibtfError, match="loss must be 'l1' or 'l2'"):
        recipe("cpu", loss="huber")


# ------------------------------------------------------------------ the features

def test_feature_counts_and_fourier_columns():
    ls, vs = stereographic(_directions(50, 3)), stereographic(_directions(50, 4))
    for enc, L in ENCODINGS:
        f = direction_features(ls, vs, enc, L)
        assert f.shape == (50, direction_feature_count(enc, L))
    assert [direction_feature_count(e, L) for e, L in ENCODINGS] == [4, 36, 68, 72]
    f = direction_features(ls, vs, "fourier", 3)
    x = torch.cat([ls, vs], dim=1)
    torch.testing.assert_close(f[:, :4], x)
    torch.testing.assert_close(f[:, 4:8], torch.sin(math.pi * x))  # j = 0
    torch.testing.assert_close(f[:, 8:12], torch.cos(math.pi * x))
    torch.testing.assert_close(f[:, 20:24], torch.sin(4 * math.pi * x))  # j = 2
    assert direction_feature_count("fourier", 0) == 4


def test_half_and_difference_vectors_closed_forms():
    """l = v: h = l and d is the pole (s(d) = 0); v the mirror of l about the normal: h is
    the pole (s(h) = 0) and d = l. Also the half vector of any pair bisects it."""
    light = _directions(40, 5)
    mirror = light * torch.tensor([-1.0, -1.0, 1.0])
    ls = stereographic(light)
    f = direction_features(ls, ls, "half", 0)  # [s(l), s(v), s(h), s(d)]
    torch.testing.assert_close(f[:, 4:6], ls, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(f[:, 6:8], torch.zeros(40, 2), atol=1e-6, rtol=0)
    f = direction_features(ls, stereographic(mirror), "half", 0)
    torch.testing.assert_close(f[:, 4:6], torch.zeros(40, 2), atol=1e-6, rtol=0)
    torch.testing.assert_close(f[:, 6:8], ls, atol=1e-5, rtol=1e-5)
    view = _directions(40, 6)
    f = direction_features(ls, stereographic(view), "half", 0)
    s_h = f[:, 4:6]
    r2 = (s_h * s_h).sum(1, keepdim=True)
    h = torch.cat([2 * s_h, 1 - r2], 1) / (1 + r2)
    torch.testing.assert_close((h * light).sum(1), (h * view).sum(1), atol=1e-5, rtol=0)
    # the difference vector's polar angle is the angle between l and h
    s_d = f[:, 6:8]
    d_z = (1 - (s_d * s_d).sum(1)) / (1 + (s_d * s_d).sum(1))
    torch.testing.assert_close(d_z, (h * light).sum(1), atol=1e-5, rtol=0)


# ------------------------------------------------------------------ torch paths

@pytest.mark.parametrize("encoding,frequencies", ENCODINGS)
def test_fast_path_equals_reference(encoding, frequencies):
    codec = _codec(encoding, frequencies)
    dec = codec.decoder
    ls, vs = stereographic(_directions(700, 7)), stereographic(_directions(700, 8))
    z = torch.randn(700, 8, generator=torch.Generator().manual_seed(1))
    with torch.inference_mode():
        ref = dec._forward_reference(z, ls, vs)
        fast = dec._forward_fast(z, ls, vs, chunk=256, native=False)
        default = dec(z, ls, vs)  # native for stereographic where it builds, else torch
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(default, ref, rtol=1e-5, atol=1e-5)
    assert dec.net[0].in_features == 8 + direction_feature_count(encoding, frequencies)


@pytest.mark.parametrize("loss", ["l1", "l2"])
@pytest.mark.parametrize("encoding,frequencies", ENCODINGS)
def test_fused_training_pass_equals_autograd(encoding, frequencies, loss):
    dec = _codec(encoding, frequencies).decoder.train()
    b, n = 5, 37
    g = torch.Generator().manual_seed(2)
    ls = stereographic(_directions(b * n, 9)).view(b, n, 2)
    vs = stereographic(_directions(b * n, 10)).view(b, n, 2)
    targets = torch.randn(b, n, 3, generator=g)
    z = torch.randn(b, 8, generator=g, requires_grad=True)
    params = [z, *dec.parameters()]
    fused = decoder_l1_loss(dec, z, ls, vs, targets, 50.0, chunk=64, loss=loss,
                            native=None if (encoding, loss) == ("stereographic", "l1")
                            else False)
    g_fused = torch.autograd.grad(fused, params)
    ref = reference_decoder_l1_loss(dec, z, ls, vs, targets, 50.0, loss)
    g_ref = torch.autograd.grad(ref, params)
    torch.testing.assert_close(fused, ref, rtol=1e-5, atol=1e-5)
    for a, r in zip(g_fused, g_ref):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-5)
    if loss == "l2":
        d = (dec._forward_reference(z.detach()[:, None].expand(b, n, 8).reshape(-1, 8),
                                    ls.reshape(-1, 2), vs.reshape(-1, 2)).view(b, n, 3)
             - targets)
        assert float(ref.detach()) == pytest.approx(float((d * d).sum().detach() / 50.0), rel=1e-5)


@pytest.mark.parametrize("encoding,frequencies,loss",
                         [("fourier", 4, "l1"), ("half", 2, "l1"), ("stereographic", 4, "l2")])
def test_each_encoding_trains_saves_and_loads(tmp_path, tiny_train_database, encoding,
                                              frequencies, loss):
    from unibtf.train import train

    db = tiny_train_database
    config = _config(encoding, frequencies)
    torch.set_num_threads(1)
    kw = dict(recipe="cpu", model=config, latent_size=None, progress=False, batch_size=8,
              encoder_pairs=32, loss_pairs=16, validation_interval=40, warmup_steps=5,
              loss=loss)
    untrained = train(db, tmp_path / "run0", steps=0, **kw).training_record
    codec = train(db, tmp_path / "run", steps=40, **kw)
    rec = codec.training_record
    assert rec["steps"] == 40
    # it learnt something: the validation error fell from the initialisation's
    assert rec["final_validation_mse_x1e4"] < 0.9 * untrained["final_validation_mse_x1e4"]
    assert rec["recipe_fields"].get("loss", "l1") == loss
    loaded = UniversalCodec.load(tmp_path / "run" / "model.safetensors")
    assert loaded.config == config
    light, view = _directions(64, 11), _directions(64, 12)
    z = np.random.default_rng(0).normal(0, 0.1, (64, 8)).astype(np.float32)
    np.testing.assert_allclose(loaded.decode(z, light.numpy(), view.numpy()),
                               codec.decode(z, light.numpy(), view.numpy()), rtol=1e-6)


# ------------------------------------------------------------------ consumers refuse

@pytest.fixture(scope="module")
def fourier_codec():
    return _codec("fourier", 4)


def test_native_kernels_refuse(fourier_codec):
    dec = fourier_codec.decoder
    ls = stereographic(_directions(10, 1))
    z = torch.zeros(10, 8)
    with torch.inference_mode(), pytest.raises(UnibtfError, match="native decoder .*'fourier'"):
        dec._forward_fast(z, ls, ls, native=True)
    with pytest.raises(UnibtfError, match="native decoder kernels .*'fourier'"):
        dec._native_weights()
    zg = z.clone().requires_grad_(True)
    with pytest.raises(UnibtfError, match="native training pass .*'fourier'"):
        decoder_l1_loss(dec.train(), zg, ls[None], ls[None], torch.zeros(1, 10, 3), 1.0,
                        native=True)
    dec.eval()


def test_onnx_glsl_package_refuse(fourier_codec, tmp_path):
    from unibtf.export.glsl import generate_glsl
    from unibtf.export.onnx import export_onnx
    from unibtf.export.package import export_material

    with pytest.raises(UnibtfError, match="ONNX export .*'fourier'"):
        export_onnx(fourier_codec, tmp_path / "d.onnx")
    assert not (tmp_path / "d.onnx").exists()
    with pytest.raises(UnibtfError, match="GLSL .*'fourier'"):
        generate_glsl(fourier_codec)
    with pytest.raises(UnibtfError, match="material-package export .*'fourier'"):
        export_material(fourier_codec, np.zeros((4, 4, 8), np.float32), tmp_path / "pkg")


def test_mitsuba_plugin_refuses(fourier_codec):
    from unibtf.render import mitsuba as um

    ok, why = um.available()
    if not ok:
        pytest.skip(f"Mitsuba cannot load here: {why}")
    with pytest.raises(UnibtfError, match="Mitsuba plugin .*'fourier'"):
        um.unibtf_bsdf_dict(fourier_codec, np.zeros((4, 4, 8), np.float32))


def test_decode_at_pairs_follows_the_encoding(fourier_codec):
    """encode.decode_at_pairs splits the first layer into latent and direction parts: it
    must use the encoding's features, not [s(l), s(v)]."""
    from unibtf.encode import _reference_decode_at_pairs, decode_at_pairs

    dec = fourier_codec.decoder
    ls, vs = stereographic(_directions(30, 2)), stereographic(_directions(30, 3))
    z = torch.randn(6, 8, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(decode_at_pairs(dec, z, ls, vs),
                               _reference_decode_at_pairs(dec, z, ls, vs), rtol=1e-5, atol=1e-5)
