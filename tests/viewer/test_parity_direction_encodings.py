"""The viewer's GLSL on packages of a basis decoder with the other direction encodings
(``half`` at L = 2, the one to ship, and ``fourier`` at L = 3; viewer/parity.html in
headless chromium): the features computed in the shader, the basis MLP of their width,
against the torch definition pixel by pixel, with the r <= 1e-9 guard's directions (h at
the pole) among the inputs; float32 latents and uint8 ones (their ranges folded by
package.js into the basis MLP's last layer, or the coefficient MLP's first); the shipped
k = 256 adapted to a material, its output layer reading 1 or 2 hidden layers (wider
later layers).

Metric as test_parity_basis.py: max over pixels and channels of |shader - torch| /
max(1, |torch|) on linear RGB, against the torch definition on the package's own
(dequantised) latents; the preprocessed output to 1e-5 absolute. Also the shader's
``unibtf_sincospi`` alone, through a probe spliced into decoder.glsl, and the viewer page
rendering a half-encoded package.
"""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
from PIL import Image
from test_parity_basis import (
    K,
    N,
    assert_shader_equals,
    package_latents,
    parity_pixels,
    random_case,
)

from basis_codecs import (
    encoded_basis_codec,
    reference_decode,
    reference_preprocessed,
    shipped_k256_adapted,
)
from unibtf.export import export_material


def _guarded_directions(light, view):
    light[:2] = view[:2] = [0.0, 0.0, 1.0]  # h at the pole: the r <= 1e-9 guard
    view[2:8] = light[2:8] * [-1.0, -1.0, 1.0]  # mirrored pairs: r = 0 again
    view[8:12] = light[8:12]  # light = view: d at the pole


@pytest.fixture(scope="module")
def encoding_case(served_root):
    return random_case(served_root, 21, "encoding_inputs.bin", edit=_guarded_directions)


@pytest.mark.parametrize("encoding,frequencies,basis_size,fmt", [
    ("half", 2, 0, "float32"), ("half", 2, 0, "uint8"), ("half", 2, 6, "float32"),
    ("fourier", 3, 0, "float32")])
def test_glsl_runs_the_encoded_basis_decoder(page, encoding_case, encoding, frequencies,
                                             basis_size, fmt):
    codec = encoded_basis_codec(encoding, frequencies, basis_size, K, 31 + basis_size,
                                mu=-1.5, sigma=1.2)
    name = f"{encoding}{frequencies}_basis{basis_size}_{fmt}"
    z = package_latents(encoding_case, codec, name, fmt).astype(np.float32)
    light, view = encoding_case.light, encoding_case.view
    assert_shader_equals(page, encoding_case, name, fmt, reference_decode(codec, z, light, view),
                         reference_preprocessed(codec, z, light, view).numpy(),
                         f"{encoding} L = {frequencies}, basis_size {basis_size}")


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
    codec = encoded_basis_codec("half", 2, 0, K, 3, mu=0.0, sigma=1.0)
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
    got = parity_pixels(page, base, "probe", "sincospi_inputs.bin", "pre")
    t64 = t.astype(np.float64)
    err = max(np.abs(got[:, 0] - np.sin(np.pi * t64)).max(),
              np.abs(got[:, 1] - np.cos(np.pi * t64)).max())
    print(f"\nunibtf_sincospi on the GPU: {err:.2e} from sin / cos(pi t)")
    assert err <= 3e-7  # a few float32 roundings of values <= 1


def test_viewer_renders_a_half_encoded_package(page, encoding_case):
    """The viewer page itself (its decode shader splices in the same decoder.glsl) renders
    a half-encoded package on a sphere without console errors."""
    root, base, latents, *_ = encoding_case
    codec = encoded_basis_codec("half", 2, 0, K, 31, mu=-1.5, sigma=1.2)
    export_material(codec, latents, root / "packages" / "half_view", onnx=False)
    page.goto(f"{base}viewer/index.html?pkg=../packages/half_view/&res=64x64&shape=1")
    page.wait_for_function("window.viewerState.refined || window.viewerState.error",
                           timeout=60_000)
    state = page.evaluate("window.viewerState")
    assert state["error"] is None and state["loaded"] and state["refined"]
    assert page.console_errors == []
    shot = np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())))[..., :3]
    assert shot.astype(float).std() > 5  # an image, not a blank canvas


@pytest.mark.parametrize("reads", [1, 2])
def test_glsl_runs_the_shipped_k256_adapted_to_a_material(page, encoding_case, reads):
    # the decoder `encode --adapt 32` makes of the shipped k = 256 (its basis MLP's shape
    # and half-vector features as shipped, the output layer the material's own, reading
    # the last 1 or 2 hidden layers: hidden widths 512, 512 or 512, 710), through the
    # package and the shader, on whitened latents like the adapted codec's own
    codec = shipped_k256_adapted(reads)
    widths = [l.out_features for l in codec.decoder.linear_layers()[:-1]]
    assert widths == {1: [512, 512], 2: [512, 710]}[reads]
    rng = np.random.default_rng(4)
    case = encoding_case._replace(latents=rng.normal(0, 1, (9, 13, 32)).astype(np.float32))
    name = f"shipped_k256_adapted32_reads{reads}"
    z = package_latents(case, codec, name, "float32").astype(np.float32)
    assert_shader_equals(page, case, name, "float32",
                         reference_decode(codec, z, case.light, case.view),
                         reference_preprocessed(codec, z, case.light, case.view).numpy(),
                         f"shipped k = 256 adapted to 32, reads_layers {reads}")
