"""The viewer's GLSL on packages of a basis decoder with the other direction encodings
(``half`` at L = 2, the one to ship, and ``fourier`` at L = 3; viewer/parity.html in
headless chromium): the features computed in the shader, the basis MLP of their width,
against the torch definition pixel by pixel, with the r <= 1e-9 guard's directions (h at
the pole) among the inputs; float32 latents and uint8 ones (their ranges folded by
package.js into the basis MLP's last layer, or the coefficient MLP's first).

Metric as test_parity_basis.py: max over pixels and channels of |shader - torch| /
max(1, |torch|) on linear RGB, against the torch definition on the package's own
(dequantised) latents; the preprocessed output to 1e-5 absolute. Also the shader's
``unibtf_sincospi`` alone, through a probe spliced into decoder.glsl, and the viewer page
rendering a half-encoded package.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json

import numpy as np
import pytest
import torch
from PIL import Image

import unibtf
from basis_codecs import reference_decode, small_basis_codec
from unibtf.export import export_material, load_material_package
from unibtf.render.texture import lookup_bilinear

WIDTH = 32
N = WIDTH * WIDTH
K = 10  # not a multiple of 4: the latent's zero padding is exercised


def _dirs(rng, n):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def encoding_case(served_root):
    root, base = served_root
    rng = np.random.default_rng(21)
    latents = rng.normal(0, 1, (9, 13, K)).astype(np.float32)
    uv = rng.uniform(-0.5, 1.5, (N, 2)).astype(np.float32)
    light, view = _dirs(rng, N), _dirs(rng, N)
    light[:2] = view[:2] = [0.0, 0.0, 1.0]  # h at the pole: the r <= 1e-9 guard
    view[2:8] = light[2:8] * [-1.0, -1.0, 1.0]  # mirrored pairs: r = 0 again
    view[8:12] = light[8:12]  # light = view: d at the pole
    inputs = np.zeros((N, 12), np.float32)
    inputs[:, 0:2], inputs[:, 4:7], inputs[:, 8:11] = uv, light, view
    (root / "packages" / "encoding_inputs.bin").write_bytes(inputs.tobytes())
    return root, base, latents, uv, light, view


def _run(page, base, name, output="rgb"):
    page.goto(f"{base}viewer/parity.html?pkg=../packages/{name}/&inputs=../packages/"
              f"encoding_inputs.bin&width={WIDTH}&precision=f32&output={output}")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    assert page.console_errors == []
    return np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)[:, :3]


@pytest.mark.parametrize("encoding,frequencies,basis_size,fmt", [
    ("half", 2, 0, "float32"), ("half", 2, 0, "uint8"), ("half", 2, 6, "float32"),
    ("fourier", 3, 0, "float32")])
def test_glsl_runs_the_encoded_basis_decoder(page, encoding_case, encoding, frequencies,
                                             basis_size, fmt):
    root, base, latents, uv, light, view = encoding_case
    codec = small_basis_codec(basis_size, K, 31 + basis_size, mu=-1.5, sigma=1.2,
                              direction_encoding=encoding, direction_frequencies=frequencies,
                              encoder_kind="projection")
    name = f"{encoding}{frequencies}_basis{basis_size}_{fmt}"
    out = export_material(codec, latents, root / "packages" / name, onnx=False,
                          latent_format=fmt)
    z = lookup_bilinear(load_material_package(out).latents, uv[:, 0].astype(np.float64),
                        uv[:, 1].astype(np.float64)).astype(np.float32)
    want = reference_decode(codec, z, light, view)
    assert want.std() > 0.05  # a varied signal
    got = _run(page, base, name)
    err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
    print(f"\n{encoding} L = {frequencies}, basis_size {basis_size}, {fmt}: "
          f"GLSL vs torch {err:.2e}")
    assert err <= (1e-5 if fmt == "float32" else 2e-5)  # test_parity*'s bounds
    if fmt == "float32":
        with torch.no_grad():
            want_pre = codec.decoder._forward_reference(
                torch.from_numpy(z),
                *(unibtf.stereographic(torch.from_numpy(d)) for d in (light, view))).numpy()
        got_pre = _run(page, base, name, "pre")
        print(f"preprocessed: {np.abs(got_pre - want_pre).max():.2e}")
        assert np.abs(got_pre - want_pre).max() <= 1e-5


SINCOSPI_PROBE = """highp vec3 unibtf_decode_preprocessed(highp vec4 z[UNIBTF_LAYERS],
                                      highp vec2 light_s, highp vec2 view_s) {
    highp vec4 s, c;
    unibtf_sincospi(vec4(light_s.x, 0.0, 0.0, 0.0), s, c);
    return vec3(s.x, c.x, 0.0);
}

highp vec3 unibtf_decode_preprocessed_model("""


def test_glsl_sincospi_is_accurate_on_the_gpu(page, served_root):
    """The shader's sin(pi t), cos(pi t) (``unibtf_sincospi``, in place of the GPU's
    built-in sin / cos, 2e-4 off in SwiftShader) to float32 rounding, at |t| up to 2^15
    (x 2^(L-1) at L = 16), quarter turns and their neighbours, both signs: the package's
    decoder.glsl with a probe that returns them, run by parity.html."""
    root, base = served_root
    rng = np.random.default_rng(3)
    edges = np.array([0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 0.125, 2.0 ** 15, 1e-7])
    edges = np.concatenate([edges, np.nextafter(edges.astype(np.float32), np.float32(9)),
                            np.nextafter(edges.astype(np.float32), np.float32(-9))])
    t = np.concatenate([edges, -edges, rng.uniform(-1, 1, 400), rng.uniform(-8, 8, 200),
                        rng.uniform(-2.0 ** 15, 2.0 ** 15, 200)]).astype(np.float32)
    t = np.resize(t, N)
    inputs = np.zeros((N, 12), np.float32)
    inputs[:, 4], inputs[:, 10] = t, 1.0  # light (t, 0, 0): s(light) = (t, 0) exactly
    (root / "packages" / "sincospi_inputs.bin").write_bytes(inputs.tobytes())
    codec = small_basis_codec(0, K, 3, mu=0.0, sigma=1.0, direction_encoding="half",
                              direction_frequencies=2, encoder_kind="projection")
    out = export_material(codec, np.zeros((2, 2, K), np.float32), root / "packages" / "probe",
                          onnx=False)
    src = (out / "decoder.glsl").read_text()
    assert src.count("highp vec3 unibtf_decode_preprocessed(") == 1
    src = src.replace("highp vec3 unibtf_decode_preprocessed(", SINCOSPI_PROBE)
    (out / "decoder.glsl").write_bytes(src.encode())
    m = json.loads((out / "package.json").read_text())
    m["files"]["decoder.glsl"] = {"bytes": len(src.encode()),
                                  "sha256": hashlib.sha256(src.encode()).hexdigest()}
    (out / "package.json").write_text(json.dumps(m))
    page.goto(f"{base}viewer/parity.html?pkg=../packages/probe/&inputs=../packages/"
              f"sincospi_inputs.bin&width={WIDTH}&precision=f32&output=pre")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    got = np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)
    t64 = t.astype(np.float64)
    err = max(np.abs(got[:, 0] - np.sin(np.pi * t64)).max(),
              np.abs(got[:, 1] - np.cos(np.pi * t64)).max())
    print(f"\nunibtf_sincospi on the GPU: {err:.2e} from sin / cos(pi t)")
    assert err <= 3e-7  # a few float32 roundings of values <= 1


def test_viewer_renders_a_half_encoded_package(page, encoding_case):
    """The viewer page itself (its decode shader splices in the same decoder.glsl) renders
    a half-encoded package on a sphere without console errors."""
    root, base, latents, *_ = encoding_case
    codec = small_basis_codec(0, K, 31, mu=-1.5, sigma=1.2, direction_encoding="half",
                              direction_frequencies=2, encoder_kind="projection")
    export_material(codec, latents, root / "packages" / "half_view", onnx=False)
    page.goto(f"{base}viewer/index.html?pkg=../packages/half_view/&res=64x64&shape=1")
    page.wait_for_function("window.viewerState.refined || window.viewerState.error",
                           timeout=60_000)
    state = page.evaluate("window.viewerState")
    assert state["error"] is None and state["loaded"] and state["refined"]
    assert page.console_errors == []
    shot = np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())))[..., :3]
    assert shot.astype(float).std() > 5  # an image, not a blank canvas
