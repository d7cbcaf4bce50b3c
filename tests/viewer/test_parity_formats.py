"""The viewer's GLSL decoder on packages of every latent format (viewer/parity.html in
headless chromium): float32 / float16 as float textures, uint8 / uint4 as RGBA8 UNORM and
bc7 as BPTC blocks sampled by the GPU (EXT_texture_compression_bptc) or decoded on load
by viewer/bc7.js (forced here with bc7=js; automatic without the extension or for a grid
not in whole 4 x 4 blocks), each quantised format's ranges folded into the first layer's
weights (package.js). Each must decode the package's own (dequantised) latents like
torch, and stay within its format's bound of the float32 latents' image.

Metric as test_parity.py: max over pixels and channels of |shader - torch| /
max(1, |torch|) on linear RGB.
"""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
import torch

import unibtf
from basis_codecs import hemisphere
from unibtf.export import export_material, load_material_package
from unibtf.model import model_preset
from unibtf.render.texture import lookup_bilinear

WIDTH = 32
N = WIDTH * WIDTH

SAME_LATENTS_BOUND = {"float32": 1e-5, "float16": 1e-5, "uint8": 2e-5, "uint4": 2e-5, "bc7": 2e-5}
"""GLSL against torch on the package's decoded latents: float formats as test_parity's
fp32 bound; the quantised ones also round the folded weights (W * scale, b + W lo) in
float32 (all measured at 3.6e-7 .. 4.8e-7 here, SwiftShader's BPTC decode of bc7 included)."""
IMAGE_RMSE_BOUND = {"float32": 1e-6, "float16": 2e-3, "uint8": 1e-2, "uint4": 0.06, "bc7": 0.2}
"""Relative RMSE of the GLSL image against the float32 latents' torch image: the format's
own error (measured 2.1e-7, 5.4e-5, 1.6e-3, 0.020, 0.083)."""


def _fixed_latents(h, w, k, seed=7):
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / 3.0
    ch = [np.sin(x * rng.uniform(0.5, 2) + rng.uniform(0, 6)) * np.cos(y * rng.uniform(0.5, 2))
          + 0.2 * rng.normal(size=(h, w)) for _ in range(k)]
    return np.stack(ch, -1).astype(np.float32)


@pytest.fixture(scope="module")
def format_case(served_root):
    root, base = served_root
    torch.manual_seed(4)
    codec = unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=-1.5, sigma=1.2)
    g = torch.Generator().manual_seed(4)
    with torch.no_grad():  # He-scaled weights: a varied signal of order 1 (as test_parity)
        layers = codec.decoder.linear_layers()
        for n, layer in enumerate(layers):
            s = (2.0 / layer.in_features) ** 0.5 * (0.5 if n == len(layers) - 1 else 1.0)
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * s)
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * 0.1)
    latents = _fixed_latents(12, 16, 8)  # WebGL2 takes BPTC in whole 4 x 4 blocks
    rng = np.random.default_rng(8)
    uv = rng.uniform(-0.5, 1.5, (N, 2)).astype(np.float32)
    light, view = hemisphere(rng, N, 0.05), hemisphere(rng, N, 0.05)
    inputs = np.zeros((N, 12), np.float32)
    inputs[:, 0:2], inputs[:, 4:7], inputs[:, 8:11] = uv, light, view
    (root / "packages" / "formats_inputs.bin").write_bytes(inputs.tobytes())
    ref = codec.decode(lookup_bilinear(latents, uv[:, 0].astype(np.float64),
                                       uv[:, 1].astype(np.float64)), light, view)
    return root, base, codec, latents, uv, light, view, ref


def _run(page, base, name, extra=""):
    page.goto(f"{base}viewer/parity.html?pkg=../packages/fmt_{name}/&inputs=../packages/"
              f"formats_inputs.bin&width={WIDTH}&precision=f32{extra}")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    assert page.console_errors == []
    page.upload = result["upload"]
    return np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)[:, :3]


@pytest.mark.parametrize("name,extra,upload", [
    ("float32", "", "float32"), ("float16", "", "float16"), ("uint8", "", "uint8"),
    ("uint4", "", "uint4"), ("bc7", "", "bptc"), ("bc7", "&bc7=js", "bc7 decoded in JS to RGBA8")])
def test_glsl_decodes_each_format(page, format_case, name, extra, upload):
    root, base, codec, latents, uv, light, view, ref = format_case
    out = export_material(codec, latents, root / "packages" / f"fmt_{name}", onnx=False,
                          latent_format=name, replace=True)
    pkg = load_material_package(out)
    z = lookup_bilinear(pkg.latents, uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64))
    want = codec.decode(z, light, view)
    got = _run(page, base, name, extra)
    assert page.upload == upload
    err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
    rmse = float(np.sqrt(((got - ref) ** 2).mean()) / np.sqrt((ref ** 2).mean()))
    print(
        f"\n{name} ({upload}): GLSL vs torch on its latents {err:.2e}; "
        f"vs the float32 image rel. RMSE {rmse:.2e}"
    )
    assert err <= SAME_LATENTS_BOUND[name]
    assert rmse <= IMAGE_RMSE_BOUND[name]
    if name != "float32":
        assert rmse > 1e-6  # the format's rounding really reached the image


def test_bc7_grid_not_in_whole_blocks_decodes_in_js(page, format_case):
    root, base, codec, latents, uv, light, view, _ = format_case
    out = export_material(codec, latents[:10, :14], root / "packages" / "fmt_odd", onnx=False,
                          latent_format="bc7")  # WebGL2 takes no 14 x 10 BPTC texture
    pkg = load_material_package(out)
    z = lookup_bilinear(pkg.latents, uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64))
    want = codec.decode(z, light, view)
    got = _run(page, base, "odd")
    assert page.upload == "bc7 decoded in JS to RGBA8"
    assert float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want)))) <= 2e-5


def test_damaged_bc7_layer_is_named_in_the_viewer(page, format_case):
    root, base = format_case[:2]
    out = export_material(format_case[2], format_case[3], root / "packages" / "fmt_bad",
                          onnx=False, latent_format="bc7")
    m = json.loads((out / "package.json").read_text())
    m["latent_format"]["layers"][1]["sha256"] = "0" * 64  # layer 1 no longer matches
    (out / "package.json").write_text(json.dumps(m))
    page.goto(f"{base}viewer/index.html?pkg=../packages/fmt_bad/&res=64x64")
    page.wait_for_function("window.viewerState.error !== null", timeout=30_000)
    assert "latents_bc7.bin: layer 1 of 2 (bc7): checksum mismatch" in page.inner_text("#error")


def test_js_bc7_decoder_is_bit_exact(page, served_root):
    """viewer/bc7.js against texture2ddecoder on random blocks: every mode (0 .. 7 and the
    reserved one), partitions, rotations and index selections, on a grid of 18 x 14
    texels (partial blocks cropped)."""
    import texture2ddecoder

    root, base = served_root
    rng = np.random.default_rng(11)
    blocks = rng.integers(0, 256, (64 * 64, 16), dtype=np.uint8)  # 256 x 256 texels
    blocks[:9, 0] = 1 << np.arange(9) % 8  # a block of each mode up front, reserved = 0
    blocks[8, 0] = 0
    want = np.frombuffer(texture2ddecoder.decode_bc7(blocks.tobytes(), 256, 256), np.uint8
                         ).reshape(256, 256, 4)[..., [2, 1, 0, 3]]
    small = blocks[:20].tobytes()  # 5 x 4 blocks = 20 x 16 texels, cropped to 18 x 14
    want_small = np.frombuffer(texture2ddecoder.decode_bc7(small, 20, 16), np.uint8
                               ).reshape(16, 20, 4)[:14, :18][..., [2, 1, 0, 3]]
    page.goto(f"{base}viewer/parity.html?pkg=none")  # any page of the served origin
    got = page.evaluate("""async ([a, b]) => {
        const { decodeBC7 } = await import("./bc7.js");
        const bytes = (s) => Uint8Array.from(atob(s), (c) => c.charCodeAt(0));
        const b64 = (u) => btoa(Array.from(u, (c) => String.fromCharCode(c)).join(""));
        return [b64(decodeBC7(bytes(a), 256, 256)), b64(decodeBC7(bytes(b), 18, 14))];
    }""", [base64.b64encode(blocks.tobytes()).decode(), base64.b64encode(small).decode()])
    big = np.frombuffer(base64.b64decode(got[0]), np.uint8).reshape(256, 256, 4)
    np.testing.assert_array_equal(big, want)
    np.testing.assert_array_equal(
        np.frombuffer(base64.b64decode(got[1]), np.uint8).reshape(14, 18, 4), want_small)


@pytest.mark.parametrize("name", ["uint4", "bc7"])
def test_viewer_page_renders_a_quantised_package(page, format_case, name):
    root, base, codec, latents = format_case[:4]
    export_material(codec, latents, root / "packages" / f"view_{name}", onnx=False,
                    latent_format=name)
    page.goto(f"{base}viewer/index.html?pkg=../packages/view_{name}/&res=64x64")
    page.wait_for_function("window.viewerState.loaded || window.viewerState.error !== null",
                           timeout=60_000)
    assert page.evaluate("window.viewerState.error") is None
    label = page.inner_text("#pkg-name")
    assert f"{name} latents" in label and ("(bptc)" in label) == (name == "bc7")
    assert page.console_errors == []
