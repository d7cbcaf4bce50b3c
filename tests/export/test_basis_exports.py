"""The exporters run the basis decoder (``decoder_kind = "basis"``, issue 18), each
against `UniversalCodec.decode`, for c = z (basis_size 0) and a coefficient MLP: ONNX
(onnxruntime), the GLSL weight texture (a numpy walk of its layout, as the shader reads
it), the material package (manifest keys, decoder.bin read back, `build_codec`,
``unibtf decode PKG``), and the refusal of malformed basis packages; the concatenating
decoder's package keeps its keys."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import unibtf
from basis_codecs import encoded_basis_codec, small_basis_codec
from unibtf.errors import UnibtfError
from unibtf.export.glsl import (
    decoder_layer_arrays,
    decoder_layout,
    decoder_weight_texture,
    generate_glsl,
)
from unibtf.export.onnx import ONNX_TOLERANCE, check_onnx, export_onnx, float32_rounding_sd
from unibtf.export.package import export_material, load_material_package

K = 10  # not a multiple of 4: the latent's padding is exercised
ENCODED_CASES = [("half", 2, 0), ("half", 2, 6), ("fourier", 3, 0)]
"""(direction encoding, L, basis_size) of the exporters' tests of the other encodings."""


def basis_codec(basis_size: int, k: int = K, seed: int = 0) -> unibtf.UniversalCodec:
    """A small random basis codec whose outputs vary (`basis_codecs.small_basis_codec`)."""
    return small_basis_codec(basis_size, k, seed + 7 * basis_size, mu=-1.2, sigma=1.1)


def encoded_codec(encoding: str, frequencies: int, basis_size: int = 0, k: int = K,
                  seed: int = 0) -> unibtf.UniversalCodec:
    """The same with another direction encoding (`basis_codecs.encoded_basis_codec`),
    seeded by ``seed`` alone."""
    return encoded_basis_codec(encoding, frequencies, basis_size, k, seed, mu=-1.2, sigma=1.1)


def _inputs(n: int, k: int, seed: int):
    rng = np.random.default_rng(seed)
    lat = rng.normal(0, 1.5, (n, k)).astype(np.float32)
    d = rng.normal(size=(2, n, 3))
    d[..., 2] = np.abs(d[..., 2]) + 0.02
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return lat, d[0].astype(np.float32), d[1].astype(np.float32)


def _preprocessed(codec, lat, light, view, reference: bool = False):
    """`decode_preprocessed` (``reference``: the torch definition, `_forward_reference`)
    at the float32 s(light), s(view)."""
    with torch.no_grad():
        ls = torch.from_numpy(light[:, :2] / (1 + light[:, 2:]))
        vs = torch.from_numpy(view[:, :2] / (1 + view[:, 2:]))
        run = codec.decoder._forward_reference if reference else codec.decode_preprocessed
        return run(torch.from_numpy(lat), ls, vs).numpy()


@pytest.mark.parametrize("basis_size", [0, 6])
def test_onnx_runs_the_basis_decoder(tmp_path, basis_size):
    import onnxruntime as ort

    codec = basis_codec(basis_size)
    path = export_onnx(codec, tmp_path / "decoder.onnx")  # its own check passed
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (1, 1500):  # 1500 rows, half of them repeated pairs
        lat, light, view = _inputs(n, K, seed=n)
        if n > 1:
            light[n // 2:], view[n // 2:] = light[:n // 2], view[:n // 2]  # repeated pairs
        rgb, pre = sess.run(None, {"latents": lat, "light": light, "view": view})
        want, want_pre = codec.decode(lat, light, view), _preprocessed(codec, lat, light, view)
        sd_pre, sd_rgb = float32_rounding_sd(codec, lat, light, view)
        assert np.max(np.abs(rgb - want) / (np.sqrt(2) * sd_rgb)) <= ONNX_TOLERANCE
        assert np.max(np.abs(pre - want_pre) / (np.sqrt(2) * sd_pre)) <= ONNX_TOLERANCE
        assert np.abs(pre - want_pre).max() <= 1e-4
    assert want.std() > 1e-2
    assert check_onnx(codec, path) <= ONNX_TOLERANCE
    other = basis_codec(basis_size, seed=5)
    assert check_onnx(other, path) > 100 * ONNX_TOLERANCE  # a different decoder is caught


def assert_rounding_model_is_close_to_measured(codec, lat, light, view, ls64, vs64):
    """float32_rounding_sd against the float32 decode's error (`decode_preprocessed`)
    from the decoder run in float64 on s(light), s(view) = ``ls64``, ``vs64``: of the
    model's order, neither far above nor far below it."""
    got = _preprocessed(codec, lat, light, view)
    dec64 = codec.decoder.double()
    try:
        with torch.no_grad():
            exact = dec64(torch.from_numpy(lat).double(), ls64, vs64).numpy()
    finally:
        codec.decoder.float()
    sd, _ = float32_rounding_sd(codec, lat, light, view)
    ratio = np.abs(got - exact) / sd
    assert ratio.max() <= ONNX_TOLERANCE
    assert 0.05 < np.sqrt(np.mean(ratio ** 2)) < 3.0


def test_rounding_model_of_the_basis_form_is_close_to_measured():
    """float32_rounding_sd on the basis form: the float32 decode's error against float64
    (on the same float32 s(light), s(view)) is of its order."""
    codec = basis_codec(0, k=32)
    lat, light, view = _inputs(4000, 32, seed=1)
    ls, vs = (torch.from_numpy(d[:, :2] / (1 + d[:, 2:])).double() for d in (light, view))
    assert_rounding_model_is_close_to_measured(codec, lat, light, view, ls, vs)


def _texture_forward(tex, info, layout, z, inputs):
    """The basis shader's arithmetic in numpy, reading the weights only from the texture
    through the records, as unibtf_decode_preprocessed does, on the basis MLP's
    ``inputs`` [N, F] (s(light), s(view), or another encoding's features)."""
    flat = tex.reshape(-1, 4)
    m, n_net = layout

    def run(records, x):
        for n, d in enumerate(records):
            ip, op = d["in_padded"], d["out_padded"]
            w = flat[d["weight_texel"]:d["weight_texel"] + op * ip // 4]
            w = w.reshape(op // 4, ip // 4, 4, 4).transpose(0, 2, 1, 3).reshape(op, ip)
            x = x @ w.T + flat[d["bias_texel"]:d["bias_texel"] + op // 4].reshape(-1)
            if n < len(records) - 1:
                x = np.maximum(x, 0)
        return x

    k4 = (z.shape[1] + 3) // 4 * 4
    zp = np.zeros((len(z), k4), np.float32)
    zp[:, :z.shape[1]] = z
    h = run(info[:n_net], inputs).reshape(len(z), m + 1, 4)
    c = run(info[n_net:], zp) if len(info) > n_net else zp
    assert np.all(h[:, :, 3] == 0)  # the 4th row of every basis function is padding
    return h[:, 0, :3] + np.einsum("nm,nmc->nc", c[:, :m], h[:, 1:, :3]) / np.sqrt(m)


@pytest.mark.parametrize("basis_size", [0, 6])
def test_weight_texture_and_glsl_of_the_basis_decoder(basis_size):
    codec = basis_codec(basis_size)
    layout = decoder_layout(codec)
    m = basis_size or K
    assert layout == (m, 3)
    tex, info = decoder_weight_texture(decoder_layer_arrays(codec), K, basis=layout)
    assert [d["part"] for d in info] == ["basis"] * 3 + ["coefficients"] * (2 if basis_size else 0)
    assert info[0]["in_padded"] == 4 and info[2]["out_padded"] == 4 * (m + 1)
    lat, light, view = _inputs(50, K, seed=2)
    ls, vs = (d[:, :2] / (1 + d[:, 2:]) for d in (light, view))
    np.testing.assert_allclose(_texture_forward(tex, info, layout, lat,
                                                np.concatenate([ls, vs], axis=1)),
                               _preprocessed(codec, lat, light, view), atol=2e-5)
    src = generate_glsl(codec)
    assert f"#define UNIBTF_LAYERS {(K + 3) // 4}" in src
    assert "highp vec3 unibtf_decode(highp vec4 z[UNIBTF_LAYERS], highp vec3 light, " in src
    assert "    a[0] = vec4(light_s, view_s);" in src
    assert src.count(" * h[") == m  # one term per basis function (3 basis layers: h out)
    assert ("    for (int i = 0; i < 3; ++i) p[i] = z[i];" in src) == bool(basis_size)


def export_package(tmp_path, codec, name="pkg"):
    """``codec``'s package (no ONNX) of a random 5 x 6 latent map, in tmp_path / name."""
    maps = np.random.default_rng(4).normal(0, 1, (5, 6, K)).astype(np.float32)
    return export_material(codec, maps, tmp_path / name, onnx=False)


@pytest.mark.parametrize("basis_size", [0, 6])
def test_package_of_the_basis_decoder_round_trips(tmp_path, basis_size):
    codec = basis_codec(basis_size)
    out = export_package(tmp_path, codec)
    m = json.loads((out / "package.json").read_text())
    size = basis_size or K
    assert (m["decoder_kind"], m["basis_size"]) == ("basis", size)
    assert "decoder_output" in m and m["decoder_input"].startswith("basis MLP")
    assert [(r["in"], r["out"], r["part"], r["activation"]) for r in m["layers"]] == [
        (4, 24, "basis", "relu"), (24, 24, "basis", "relu"),
        (24, 3 * (size + 1), "basis", "none")] + (
        [(K, 24, "coefficients", "relu"), (24, size, "coefficients", "none")]
        if basis_size else [])
    pkg = load_material_package(out)
    assert (pkg.decoder_kind, pkg.basis_size, pkg.basis_layers) == ("basis", size, 3)
    lat, light, view = _inputs(200, K, seed=3)
    want = codec.decode(lat, light, view)
    np.testing.assert_allclose(pkg.decode(lat, light, view), want, rtol=1e-5, atol=1e-6)
    rebuilt = pkg.build_codec()
    assert rebuilt.config.decoder_kind == "basis"
    np.testing.assert_array_equal(rebuilt.decode(lat, light, view), want)


def test_package_of_the_mlp_decoder_has_no_basis_keys(tmp_path, codec8, latents8):
    out = export_material(codec8, latents8, tmp_path / "pkg", onnx=False)
    m = json.loads((out / "package.json").read_text())
    assert not {"decoder_kind", "basis_size", "decoder_output"} & set(m)
    assert all("part" not in r for r in m["layers"] + m["decoder_texture"]["layers"])
    assert m["decoder_input"] == "concat(latent[0:k], s(light), s(view))"
    assert load_material_package(out).decoder_kind == "mlp"


def edit_manifest(out, edit):
    """The package.json of the package folder ``out`` rewritten through ``edit(manifest)``
    (in place); its path."""
    mpath = out / "package.json"
    manifest = json.loads(mpath.read_text())
    edit(manifest)
    mpath.write_text(json.dumps(manifest))
    return mpath


def assert_damage_is_refused(out, damage, message):
    """The package ``out``, its manifest edited by ``damage``, does not load: an error
    matching ``message``, in one line that names the manifest."""
    mpath = edit_manifest(out, damage)
    with pytest.raises(UnibtfError, match=message) as e:
        load_material_package(out)
    assert str(mpath) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("damage, message", [
    (lambda m: m.update(decoder_kind="fancy"), "decoder_kind must be 'mlp' or 'basis'"),
    (lambda m: m.update(basis_size=7), r"3 \(M \+ 1\) = 24 outputs \(M = 7\)"),
    (lambda m: m.pop("basis_size"), "basis_size must be an integer"),
    (lambda m: m["layers"][0].update(part="coefficients"), "part 'basis', then 'coefficients'"),
    (lambda m: m.pop("decoder_kind"), "do not take k \\+ 4 = 14 inputs"),
])
def test_malformed_basis_package_is_an_error_naming_it(tmp_path, damage, message):
    out = export_material(basis_codec(0), np.zeros((2, 3, K), np.float32), tmp_path / "pkg",
                          onnx=False)
    assert_damage_is_refused(out, damage, message)


def test_cli_decodes_a_basis_package(tmp_path):
    """`unibtf decode PKG` decodes with the package's own (basis) decoder."""
    from unibtf.cli import main
    from unibtf.sampling import directions_from_degrees

    codec = basis_codec(0)
    maps = np.random.default_rng(6).normal(0, 1, (4, 5, K)).astype(np.float32)
    out = export_material(codec, maps, tmp_path / "pkg", onnx=False)
    assert main(["decode", str(out), "--light", "45", "0", "--view", "30", "90",
                 "-o", str(tmp_path / "img.npy")]) == 0
    got = np.load(tmp_path / "img.npy")
    light = np.broadcast_to(directions_from_degrees(45.0, 0.0), (20, 3)).astype(np.float32)
    view = np.broadcast_to(directions_from_degrees(30.0, 90.0), (20, 3)).astype(np.float32)
    want = codec.decode(load_material_package(out).latents.reshape(20, K), light, view)
    np.testing.assert_allclose(got.reshape(20, 3), want, rtol=1e-5, atol=1e-6)
