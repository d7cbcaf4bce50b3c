"""The basis decoder (``CodecConfig.decoder_kind = "basis"``, issue 18): RGB linear in the
latent (M = k) over an angular basis; its three evaluation forms agree (per row, per
texel x own pairs, per texel x shared pairs / decode_at_pairs); the default config's
records are unchanged; it trains (with the loss on every pair), saves and loads; the
exporters and the native decode kernel run it, with every direction encoding, the native
training pass refuses it by name, and the consumers refuse the concatenating decoder with a
direction encoding other than the stereographic one."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.model import UniversalCodec, model_preset
from unibtf.model.basis_decoder import BasisDecoder
from unibtf.model.codec import CodecConfig
from unibtf.model.decoder_training import decoder_l1_loss
from unibtf.sampling import stereographic


def _config(basis_size: int = 0, k: int = 8) -> CodecConfig:
    base = model_preset("cpu", k)
    return CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                          "angular_width": 16, "angular_hidden": 16, "encoder_hidden": 16,
                          "decoder_kind": "basis", "basis_size": basis_size})


def _directions(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d[:, 2] = d[:, 2].abs() + 0.1
    return d / d.norm(dim=1, keepdim=True)


def _codec(basis_size: int = 0) -> UniversalCodec:
    torch.manual_seed(3)
    return UniversalCodec(_config(basis_size)).eval()


def test_default_records_unchanged_and_fields_round_trip():
    assert "decoder_kind" not in model_preset("cpu", 32).to_dict()
    assert "basis_size" not in model_preset("cpu", 32).to_dict()
    c = _config(16)
    assert CodecConfig.from_dict(c.to_dict()) == c and c.to_dict()["decoder_kind"] == "basis"
    assert isinstance(UniversalCodec(c).decoder, BasisDecoder)
    assert UniversalCodec(c).decoder.macs_per_eval() == \
        4 * 24 + 24 * 24 + 24 * 3 * 17 + 8 * 24 + 24 * 16 + 3 * 16
    with pytest.raises(UnibtfError, match="decoder_kind must be one of"):
        CodecConfig(decoder_kind="tree")
    with pytest.raises(UnibtfError, match="basis_size must be an integer"):
        CodecConfig(decoder_kind="basis", basis_size=-1)


def test_linear_in_the_latent_when_m_equals_k():
    dec = _codec().decoder
    ls, vs = stereographic(_directions(50, 1)), stereographic(_directions(50, 2))
    g = torch.Generator().manual_seed(0)
    z1, z2 = torch.randn(50, 8, generator=g), torch.randn(50, 8, generator=g)
    with torch.no_grad():
        f0 = dec(torch.zeros(50, 8), ls, vs)
        lhs = dec(2.0 * z1 - 0.5 * z2, ls, vs) - f0
        rhs = 2.0 * (dec(z1, ls, vs) - f0) - 0.5 * (dec(z2, ls, vs) - f0)
        moved = float((dec(z1, ls, vs) - f0).abs().mean())
    torch.testing.assert_close(lhs, rhs, rtol=1e-5, atol=1e-5)
    assert moved > 1e-2  # the latent matters


@pytest.mark.parametrize("basis_size", [0, 12])
def test_row_grid_and_shared_pair_forms_agree(basis_size):
    from unibtf.encode import decode_at_pairs

    dec = _codec(basis_size).decoder
    n, b = 40, 5
    ls, vs = stereographic(_directions(n, 4)), stereographic(_directions(n, 5))
    z = torch.randn(b, 8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        rows = dec(z[:, None].expand(b, n, 8).reshape(-1, 8), ls.repeat(b, 1),
                   vs.repeat(b, 1)).view(b, n, 3)
        shared = dec.grid(z, ls[None].expand(b, n, 2), vs[None].expand(b, n, 2))
        own = dec.grid(z, ls[None].repeat(b, 1, 1), vs[None].repeat(b, 1, 1))
        at_pairs = decode_at_pairs(dec, z, ls, vs, rows_per_step=2 * n)  # chunks of 2
    for other in (shared, own, at_pairs):
        torch.testing.assert_close(other, rows, rtol=1e-5, atol=1e-5)


def test_repeated_pairs_run_the_basis_once_per_distinct_pair():
    dec = _codec().decoder
    calls = []
    dec.net.register_forward_hook(lambda mod, inp, out: calls.append(inp[0].shape[0]))
    ls, vs = stereographic(_directions(30, 6)), stereographic(_directions(30, 7))
    with torch.no_grad():  # 1,200 rows, 30 distinct pairs
        out = dec.basis(ls.repeat(40, 1), vs.repeat(40, 1), deduplicate=True)
        plain = dec.basis(ls.repeat(40, 1), vs.repeat(40, 1))
    assert calls == [30, 1200]
    torch.testing.assert_close(out, plain, rtol=1e-5, atol=1e-5)


def test_loss_gradients_match_autograd_on_rows():
    dec = _codec(6).decoder.train()
    b, n = 4, 20
    ls, vs = stereographic(_directions(n, 8)), stereographic(_directions(n, 9))
    z = torch.randn(b, 8, requires_grad=True)
    t = torch.randn(b, n, 3)
    loss = decoder_l1_loss(dec, z, ls[None].expand(b, n, 2), vs[None].expand(b, n, 2), t,
                           7.0, loss="l2")
    grads = torch.autograd.grad(loss, [z, *dec.parameters()])
    pred = dec(z[:, None].expand(b, n, 8).reshape(-1, 8), ls.repeat(b, 1), vs.repeat(b, 1))
    ref = ((pred.view(b, n, 3) - t) ** 2).sum() / 7.0
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-5)
    for g, r in zip(grads, torch.autograd.grad(ref, [z, *dec.parameters()])):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("loss_pairs", [16, 1 << 20])  # own random pairs; every pair
def test_trains_saves_and_loads(tmp_path, tiny_train_database, loss_pairs):
    from unibtf.train import train

    db = tiny_train_database
    config = _config()
    torch.set_num_threads(1)
    kw = dict(recipe="cpu", model=config, latent_size=None, progress=False, batch_size=8,
              encoder_pairs=32, loss_pairs=loss_pairs, validation_interval=40,
              warmup_steps=5)
    untrained = train(db, tmp_path / "run0", steps=0, **kw).training_record
    codec = train(db, tmp_path / "run", steps=40, **kw)
    rec = codec.training_record
    assert rec["final_validation_mse_x1e4"] < 0.9 * untrained["final_validation_mse_x1e4"]
    loaded = UniversalCodec.load(tmp_path / "run" / "model.safetensors")
    assert loaded.config == config and isinstance(loaded.decoder, BasisDecoder)
    light, view = _directions(64, 11).numpy(), _directions(64, 12).numpy()
    z = np.random.default_rng(0).normal(0, 0.1, (64, 8)).astype(np.float32)
    np.testing.assert_allclose(loaded.decode(z, light, view), codec.decode(z, light, view),
                               rtol=1e-6)


def test_consumers_run_it_with_every_direction_encoding(tmp_path):
    """The exporters run the basis kind, with every direction encoding (their parity tests:
    tests/export/test_basis_exports.py, tests/render/test_mitsuba_basis.py and the
    test_*_direction_encodings.py beside them); `require_stereographic` still refuses it
    for a consumer that does not say it runs it (the native training pass: the native
    decode kernel runs it, tests/model/test_native_basis.py), and the exporters refuse the
    concatenating decoder whose directions are not s(light), s(view)
    (`require_consumable`)."""
    from unibtf.export.glsl import generate_glsl
    from unibtf.export.onnx import export_onnx
    from unibtf.export.package import export_material
    from unibtf.model.decoder import require_stereographic

    codec = _codec()
    assert "unibtf_decode_preprocessed" in generate_glsl(codec)
    assert export_onnx(codec, tmp_path / "d.onnx").is_file()
    with pytest.raises(UnibtfError, match="native training pass .*'basis' kind"):
        require_stereographic(codec.decoder, "the native training pass")
    z = torch.zeros((2, codec.latent_size), requires_grad=True)
    d = torch.zeros((2, 3, 2))
    with pytest.raises(UnibtfError, match="native training pass .*'basis' kind"):
        decoder_l1_loss(codec.decoder, z, d, d, torch.zeros((2, 3, 3)), 1.0, native=True)
    require_stereographic(codec.decoder, "an exporter", basis=True)  # no error
    fourier = UniversalCodec(CodecConfig(**{**_config().to_dict(),
                                            "direction_encoding": "fourier"})).eval()
    assert "unibtf_sincospi" in generate_glsl(fourier)
    assert export_onnx(fourier, tmp_path / "f.onnx").is_file()
    assert export_material(fourier, np.zeros((4, 4, 8), np.float32), tmp_path / "f_pkg",
                           onnx=False).is_dir()
    mlp = UniversalCodec(CodecConfig(**{**model_preset("cpu", 8).to_dict(),
                                        "direction_encoding": "fourier"})).eval()
    with pytest.raises(UnibtfError, match="ONNX export .*'fourier'"):
        export_onnx(mlp, tmp_path / "m.onnx")
    assert not (tmp_path / "m.onnx").exists()
    with pytest.raises(UnibtfError, match="GLSL .*'fourier'"):
        generate_glsl(mlp)
    with pytest.raises(UnibtfError, match="material-package export .*'fourier'"):
        export_material(mlp, np.zeros((4, 4, 8), np.float32), tmp_path / "pkg")
    assert not (tmp_path / "pkg").exists()


def test_a_decoder_deeper_than_the_native_kernels_take_decodes_on_torch():
    """CodecConfig allows 32 layers, the native kernels 16 per MLP: the default path falls
    back to torch (equal to the definition) where asking for native is refused."""
    from unibtf.model.decoder import Decoder
    from unibtf.model.native import MAX_LAYERS, native_kernels

    torch.manual_seed(0)
    z, d = torch.randn(7, 8), torch.randn(7, 2) * 0.3
    for dec in (BasisDecoder(8, 16, MAX_LAYERS + 2), Decoder(8, 16, MAX_LAYERS + 2)):
        with torch.no_grad():
            ref = dec._forward_reference(z, d, d)
            torch.testing.assert_close(dec(z, d, d), ref, rtol=1e-5, atol=1e-6)
            if native_kernels() is not None:
                with pytest.raises(ValueError, match="expected"):
                    dec._forward_fast(z, d, d, native=True)
