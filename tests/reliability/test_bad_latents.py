"""NaN, Inf and absurdly large latents are refused wherever latent maps come in (every
file kind, every command that reads them, `UniversalCodec.decode`), with one line that
names the file and the first bad texel; non-numeric .npy files likewise."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from reliability_fixtures import TINY_CODEC

from unibtf.cli import main as cli_main
from unibtf.errors import UnibtfError
from unibtf.latent_io import LATENT_LIMIT, channel_names, read_latents
from unibtf.model import UniversalCodec

K = 8
BAD = {"nan": np.nan, "inf": -np.inf, "huge": 1e30, "over_limit": 2 * LATENT_LIMIT}


def _maps(value=None, at=(2, 1, 5)) -> np.ndarray:
    lat = np.random.default_rng(0).normal(0, 0.3, (4, 3, K)).astype(np.float32)
    if value is not None:
        lat[at] = value
    return lat


def _write_raw(path, lat):
    """Write latent maps without `write_latents` (which refuses NaN / Inf itself)."""
    kind = path.suffix
    if kind == ".npy":
        np.save(path, lat)
    elif kind == ".safetensors":
        from safetensors.numpy import save_file

        save_file({"latents": lat}, str(path))
    else:
        import OpenEXR

        channels = {n: np.ascontiguousarray(lat[:, :, i])
                    for i, n in enumerate(channel_names(lat.shape[2]))}
        with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION,
                           "type": OpenEXR.scanlineimage}, channels) as f:
            f.write(str(path))
    return path


@pytest.mark.parametrize("kind", [".npy", ".exr", ".safetensors"])
@pytest.mark.parametrize("bad", sorted(BAD))
def test_read_refuses_bad_values_naming_file_and_texel(tmp_path, kind, bad):
    path = _write_raw(tmp_path / f"lat{kind}", _maps(BAD[bad]))
    with pytest.raises(UnibtfError) as e:
        read_latents(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and "texel (y 2, x 1), channel 5" in msg, msg
    assert "\n" not in msg
    lat, _ = read_latents(path, check=False)  # what `unibtf info` reads
    assert lat.shape == (4, 3, K)


def test_read_names_the_first_bad_texel_in_row_major_order(tmp_path):
    lat = _maps(np.nan, at=(3, 2, 0))
    lat[1, 2, 7] = np.inf
    with pytest.raises(UnibtfError, match=r"texel \(y 1, x 2\), channel 7 \(2 bad values\)"):
        read_latents(_write_raw(tmp_path / "two.npy", lat))


def test_values_at_the_limit_are_accepted(tmp_path):
    lat = _maps(LATENT_LIMIT)
    lat[0, 0, 0] = -LATENT_LIMIT
    got, _ = read_latents(_write_raw(tmp_path / "edge.npy", lat))
    assert got[2, 1, 5] == LATENT_LIMIT and got[0, 0, 0] == -LATENT_LIMIT


@pytest.mark.parametrize("array, message", [
    (np.array([[["a", "b"]]]), "must hold numbers, the file holds dtype <U1"),
    (np.array([[[{}]]], dtype=object), "cannot read latent maps .*allow_pickle=False"),
    (np.zeros((4, 0, 8), np.float32), r"must be \(H, W, k\)"),
])
def test_non_numeric_or_empty_npy_is_one_line(tmp_path, array, message, capsys):
    path = tmp_path / "odd.npy"
    np.save(path, array, allow_pickle=True)
    with pytest.raises(UnibtfError, match=message):
        read_latents(path)
    assert cli_main(["decode", str(path), "-o", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err, err


def _tiny_model(tmp_path):
    torch.manual_seed(0)
    UniversalCodec(TINY_CODEC).save(tmp_path / "tiny.safetensors")
    return tmp_path / "tiny.safetensors"


COMMANDS = {
    "decode": lambda lat, out, m: ["decode", lat, "--model", m, "-o", f"{out}.png"],
    "render": lambda lat, out, m: ["render", lat, "--model", m, "--width", "16", "--height",
                                   "16", "--no-progress", "-o", f"{out}.png"],
    "mipmap": lambda lat, out, m: ["mipmap", lat, "--model", m, "-o", out],
    "synthesize": lambda lat, out, m: ["synthesize", lat, "--model", m, "-o", out],
    "blend": lambda lat, out, m: ["blend", lat, lat, "--model", m, "-o", f"{out}.png"],
    "export": lambda lat, out, m: ["export", lat, "--model", m, "--no-onnx", "-o", out],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_refuses_bad_latents(tmp_path, command, capsys):
    model = _tiny_model(tmp_path)
    path = _write_raw(tmp_path / "bad.npy", _maps(np.nan))
    out = tmp_path / "out"
    rc = cli_main([str(a) for a in COMMANDS[command](path, out, model)])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert err.startswith(f"unibtf {command}: error: {path}: latent maps hold nan at texel "
                          f"(y 2, x 1), channel 5") and err.count("\n") == 1, err
    assert not list(tmp_path.glob("out*"))


def test_info_reports_bad_values_instead_of_refusing(tmp_path, capsys):
    path = _write_raw(tmp_path / "bad.npy", _maps(1e30))
    assert cli_main(["info", str(path)]) == 0
    assert "bad_values: 1 NaN, Inf or |z| > 10000" in capsys.readouterr().out


@pytest.mark.parametrize("value", [np.nan, np.inf, 1e30])
def test_codec_decode_refuses_bad_rows(value):
    torch.manual_seed(0)
    codec = UniversalCodec(TINY_CODEC).eval()
    z = np.zeros((6, K), np.float32)
    d = np.tile([0.0, 0.0, 1.0], (6, 1))
    good = codec.decode(z, d, d)
    assert good.shape == (6, 3) and np.isfinite(good).all()
    z[4, 3] = value
    with pytest.raises(UnibtfError, match=r"latents row 4, channel 3 is (nan|inf|1e\+30)"):
        codec.decode(z, d, d)
    with pytest.raises(UnibtfError, match="row 4, channel 3"):
        codec.decode(torch.from_numpy(z), torch.from_numpy(d), torch.from_numpy(d))
    z[4, 3] = 0.5 * LATENT_LIMIT  # inside the bound: decodes
    assert codec.decode(z, d, d).shape == (6, 3)


def test_shipped_encoder_stays_far_below_the_limit():
    """The bound's justification (latent_io.LATENT_LIMIT): real latents are O(1), and
    even absurd radiances give |z| around 10."""
    from unibtf.encode import encode_btf
    from unibtf.model.codec import load_default_codec
    from unibtf.sampling import Sampling
    from unibtf.synth import make_material

    codec = load_default_codec(32)
    s = Sampling.rings81()
    lat = encode_btf(codec, make_material("wood", index=3, texels=8, sampling=s))
    assert np.abs(lat).max() < 5
    extreme = codec.encode(np.full((2, len(s), 3), 1e6, np.float32), s.light, s.view)
    assert np.abs(extreme).max() < LATENT_LIMIT / 100


def test_npy_sidecar_metadata_must_be_an_object(tmp_path):
    path = _write_raw(tmp_path / "m.npy", _maps())
    (tmp_path / "m.npy.json").write_text(json.dumps([1, 2]))
    with pytest.raises(UnibtfError, match="metadata must be a JSON object"):
        read_latents(path)


def test_render_refuses_bad_in_memory_latents(tmp_path):
    from unibtf.render.job import default_scene, render_material_files

    torch.manual_seed(0)
    codec = UniversalCodec(TINY_CODEC).eval()
    scene = default_scene(width=8, height=8)
    with pytest.raises(UnibtfError, match=r"latent maps hold inf at texel \(y 2, x 1\)"):
        render_material_files(tmp_path / "r.png", scene, codec, _maps(np.inf))
    render_material_files(tmp_path / "r.png", scene, codec, _maps())
    assert (tmp_path / "r.png").is_file()


def test_package_with_nan_latents_is_refused_on_load(tmp_path):
    from unibtf.export.package import export_material, load_material_package
    from unibtf.model import model_preset

    codec = UniversalCodec(model_preset("cpu", latent_size=8))
    pkg = export_material(codec, np.zeros((3, 4, 8), np.float32), tmp_path / "pkg", onnx=False)
    assert load_material_package(pkg).latents.shape == (3, 4, 8)
    raw = bytearray((pkg / "latents_f32.bin").read_bytes())
    raw[4 * 5: 4 * 6] = np.float32(np.nan).tobytes()  # one value of the first layer
    (pkg / "latents_f32.bin").write_bytes(bytes(raw))
    import hashlib  # a package written with NaN latents: its checksum agrees with them

    manifest = json.loads((pkg / "package.json").read_text())
    manifest["files"]["latents_f32.bin"]["sha256"] = hashlib.sha256(raw).hexdigest()
    layer0 = manifest["latent_format"]["layers"][0]  # and so does its layer's record
    layer0["sha256"] = hashlib.sha256(raw[:layer0["bytes"]]).hexdigest()
    (pkg / "package.json").write_text(json.dumps(manifest))
    with pytest.raises(UnibtfError, match=r"latents_f32\.bin: latent maps hold nan"):
        load_material_package(pkg)
