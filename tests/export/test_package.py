"""Material packages: round trip, the GLSL weight-texture layout, corruption, atomicity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.export.glsl import decoder_layer_arrays, decoder_weight_texture, generate_glsl
from unibtf.export.package import export_material, load_material_package
from unibtf.render.texture import lookup_bilinear


def test_package_round_trip(tmp_path, codec8, latents8, random_btf):
    btf = random_btf  # 6 x 5 texels
    lat = latents8[:btf.height, :btf.width]
    out = export_material(codec8, lat, tmp_path / "pkg", reference_btf=btf, onnx=False)
    pkg = load_material_package(out)
    assert pkg.latent_size == 8 and pkg.name == "random"
    np.testing.assert_array_equal(pkg.latents, lat)
    np.testing.assert_allclose(pkg.latents_f16, lat, rtol=1e-3, atol=1e-4)
    assert np.abs(pkg.latents_f16.astype(np.float32) - lat).max() > 0  # really half floats
    for (w, b), layer in zip(pkg.layers, codec8.decoder.linear_layers()):
        np.testing.assert_array_equal(w, layer.weight.detach().numpy())
        np.testing.assert_array_equal(b, layer.bias.detach().numpy())
    assert pkg.preprocessing == codec8.preprocessing
    # the numpy decode of the package, and a torch decoder rebuilt from it, equal the codec
    rng = np.random.default_rng(0)
    z = lookup_bilinear(lat, rng.uniform(0, 1, 50), rng.uniform(0, 1, 50))
    d = rng.normal(size=(50, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.1
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    want = codec8.decode(z, d, d[::-1].copy())
    np.testing.assert_allclose(pkg.decode(z, d, d[::-1]), want, rtol=1e-5, atol=1e-6)
    dec = pkg.build_decoder()
    for a, b in zip(dec.state_dict().values(), codec8.decoder.state_dict().values()):
        torch.testing.assert_close(a, b)
    # references: the BTF's images at measured pairs, with their directions
    assert len(pkg.references) >= 2
    for ref in pkg.references:
        i = ref.pair_index
        np.testing.assert_array_equal(ref.image, btf.image(i))
        np.testing.assert_allclose(ref.light, btf.sampling.light[i])
        np.testing.assert_allclose(ref.view, btf.sampling.view[i])
    files = json.loads((out / "package.json").read_text())["files"]
    assert {"latents_f32.bin", "decoder.bin", "decoder.glsl",
            "preview.png", "decoder_texture_f32.bin"} <= set(files)
    assert pkg.latent_format == "float32" and "latents_f16.bin" not in files  # one format


def test_latent_layers_are_rgba_row_zero_at_top(tmp_path, codec8):
    lat = np.arange(3 * 4 * 8, dtype=np.float32).reshape(3, 4, 8)
    out = export_material(codec8, lat, tmp_path / "pkg", onnx=False)
    raw = np.fromfile(out / "latents_f32.bin", "<f4").reshape(2, 3, 4, 4)  # [L][H][W][4]
    assert raw[0, 0, 0].tolist() == [0, 1, 2, 3]  # row 0 col 0, channels 0..3
    assert raw[1, 0, 0].tolist() == [4, 5, 6, 7]  # layer 1 = channels 4..7
    assert raw[0, 2, 1].tolist() == lat[2, 1, :4].tolist()


def _shader_forward(tex, info, z, light_s, view_s, k):
    """What the generated GLSL computes, in numpy: reads 4x4 blocks of the texture."""
    flat = tex.reshape(-1, 4).astype(np.float64)
    k4 = (k + 3) // 4 * 4
    x = np.zeros((len(z), info[0]["in_padded"]))
    x[:, :k] = z
    x[:, k4:k4 + 4] = np.concatenate([light_s, view_s], 1)
    for n, d in enumerate(info):
        out = np.zeros((len(z), d["out_padded"]))
        for o in range(d["out_padded"] // 4):
            acc = np.tile(flat[d["bias_texel"] + o], (len(z), 1))
            for i in range(d["in_padded"] // 4):
                t = d["weight_texel"] + o * d["in_padded"] + 4 * i
                acc += x[:, 4 * i:4 * i + 4] @ flat[t:t + 4].T
            out[:, 4 * o:4 * o + 4] = acc
        x = out if n == len(info) - 1 else np.maximum(out, 0)
    return x[:, :3]


@pytest.mark.parametrize("k", [8, 10])
def test_weight_texture_layout_reproduces_decoder(k, codec_factory):
    codec = codec_factory(k)
    tex, info = decoder_weight_texture(decoder_layer_arrays(codec), k)
    assert tex.shape[1] == 1024 and all(d["in_padded"] % 4 == 0 for d in info)
    rng = np.random.default_rng(2)
    z = rng.normal(size=(20, k)).astype(np.float32)
    ls, vs = rng.uniform(-0.7, 0.7, (2, 20, 2)).astype(np.float32)
    with torch.no_grad():
        want = codec.decode_preprocessed(*(torch.from_numpy(a) for a in (z, ls, vs))).numpy()
    np.testing.assert_allclose(_shader_forward(tex, info, z, ls, vs, k), want, atol=1e-5)
    src = generate_glsl(codec)
    assert f"#define UNIBTF_LATENT_SIZE {k}" in src
    assert f"#define UNIBTF_LAYERS {(k + 3) // 4}" in src
    assert "unibtf_decode(" in src and "texelFetch" in src


@pytest.mark.parametrize("damage, message", [
    ("truncate_decoder", "decoder.bin"),
    ("bad_json", "not valid JSON"),
    ("flip_latent_byte", "checksum"),
    ("missing_latents", r"latents_f32\.bin: file listed in the package is missing"),
])
def test_corrupted_package_is_an_error_naming_the_file(tmp_path, codec8, latents8, damage, message):
    out = export_material(codec8, latents8, tmp_path / "pkg", onnx=False)
    if damage == "truncate_decoder":
        data = (out / "decoder.bin").read_bytes()
        (out / "decoder.bin").write_bytes(data[:len(data) // 2])
    elif damage == "bad_json":
        (out / "package.json").write_text('{"format": "unibtf-material-package", ')
    elif damage == "flip_latent_byte":
        data = bytearray((out / "latents_f32.bin").read_bytes())
        data[10] ^= 0xFF
        (out / "latents_f32.bin").write_bytes(bytes(data))
    else:
        (out / "latents_f32.bin").unlink()
    with pytest.raises(UnibtfError, match=message):
        load_material_package(out)


def test_failed_export_leaves_nothing(tmp_path, codec8, latents8):
    bad = latents8.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(UnibtfError, match="NaN"):
        export_material(codec8, bad, tmp_path / "pkg")
    with pytest.raises(UnibtfError, match=r"\(H, W, 8\)"):
        export_material(codec8, latents8[..., :4], tmp_path / "pkg")
    assert list(tmp_path.iterdir()) == []
