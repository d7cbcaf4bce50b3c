"""The viewer's GLSL on packages of the basis decoder (``decoder_kind = "basis"``, issue 18;
viewer/parity.html in headless chromium) against torch, pixel by pixel: c = z (basis_size
0) and a coefficient MLP, float32 latents and uint8 ones (their ranges folded by package.js
into the basis MLP's last layer, or into the coefficient MLP's first).

Metric as test_parity.py: max over pixels and channels of |shader - torch| / max(1, |torch|)
on linear RGB, against `UniversalCodec.decode` of the package's own (dequantised) latents.
"""

from __future__ import annotations

import base64
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
import torch

import unibtf
from basis_codecs import hemisphere
from unibtf.export import export_material, load_material_package
from unibtf.model import model_preset
from unibtf.model.codec import CodecConfig
from unibtf.render.texture import lookup_bilinear

WIDTH = 32
N = WIDTH * WIDTH
K = 10  # not a multiple of 4: the latent's zero padding is exercised


def _basis_codec(basis_size: int) -> unibtf.UniversalCodec:
    """Random He-scaled weights (outputs of order 1, a varied signal), 2 x 24 hidden."""
    base = model_preset("cpu", K)
    cfg = CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                         "angular_width": 16, "angular_hidden": 16, "encoder_hidden": 16,
                         "decoder_kind": "basis", "basis_size": basis_size})
    codec = unibtf.UniversalCodec(cfg).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=-1.5, sigma=1.2)
    g = torch.Generator().manual_seed(5 + basis_size)
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            s = (2.0 / layer.in_features) ** 0.5
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * s)
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * 0.2)
    return codec


class ParityCase(NamedTuple):
    """What parity.html renders from: the served root, its URL, a latent map, and the
    per-pixel uv (partly outside [0, 1]), light and view written to packages/``inputs``."""

    root: Path
    base: str
    latents: np.ndarray
    uv: np.ndarray
    light: np.ndarray
    view: np.ndarray
    inputs: str


def random_case(served_root, seed: int, inputs: str, edit=None) -> ParityCase:
    """Random latents (9, 13, K), uv and upper-hemisphere light / view (``edit(light,
    view)`` may set some in place) drawn from ``seed``, the inputs written for the page."""
    root, base = served_root
    rng = np.random.default_rng(seed)
    latents = rng.normal(0, 1, (9, 13, K)).astype(np.float32)
    uv = rng.uniform(-0.5, 1.5, (N, 2)).astype(np.float32)
    light, view = hemisphere(rng, N, 0.05), hemisphere(rng, N, 0.05)
    if edit is not None:
        edit(light, view)
    x = np.zeros((N, 12), np.float32)
    x[:, 0:2], x[:, 4:7], x[:, 8:11] = uv, light, view
    (root / "packages" / inputs).write_bytes(x.tobytes())
    return ParityCase(root, base, latents, uv, light, view, inputs)


@pytest.fixture(scope="module")
def basis_case(served_root):
    return random_case(served_root, 9, "basis_inputs.bin")


def parity_pixels(page, base, name, inputs, output):
    """parity.html on packages/``name`` and packages/``inputs`` (float32 shader, ``output``
    "rgb" or "pre"), run to the end without an error: its pixels (N, 4), in input order."""
    page.goto(f"{base}viewer/parity.html?pkg=../packages/{name}/&inputs=../packages/"
              f"{inputs}&width={WIDTH}&precision=f32&output={output}")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    return np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)


def _run(page, case: ParityCase, name, output="rgb"):
    got = parity_pixels(page, case.base, name, case.inputs, output)
    assert page.console_errors == []
    return got[:, :3]


def package_latents(case: ParityCase, codec, name, fmt):
    """Export ``codec``'s package of the case's latents as packages/``name`` (``fmt``
    latents): its own (dequantised) latents at the case's uv, bilinear, (N, K) float64."""
    out = export_material(codec, case.latents, case.root / "packages" / name, onnx=False,
                          latent_format=fmt)
    return lookup_bilinear(load_material_package(out).latents,
                           case.uv[:, 0].astype(np.float64), case.uv[:, 1].astype(np.float64))


def assert_shader_equals(page, case: ParityCase, name, fmt, want, want_pre, label):
    """The package ``name`` in parity.html on the case's inputs: linear RGB to ``want``
    (N, 3, a varied signal) within test_parity*'s bounds, relative to max(1, |want|); with
    float32 latents also the preprocessed output to ``want_pre`` within 1e-5."""
    assert want.std() > 0.05  # a varied signal
    got = _run(page, case, name)
    err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
    print(f"\n{label}, {fmt}: GLSL vs torch {err:.2e}")
    assert err <= (1e-5 if fmt == "float32" else 2e-5)  # test_parity*'s bounds
    if fmt == "float32":
        got_pre = _run(page, case, name, "pre")
        print(f"preprocessed: {np.abs(got_pre - want_pre).max():.2e}")
        assert np.abs(got_pre - want_pre).max() <= 1e-5


@pytest.mark.parametrize("basis_size,fmt", [(0, "float32"), (0, "uint8"), (6, "float32"),
                                            (6, "uint8")])
def test_glsl_runs_the_basis_decoder(page, basis_case, basis_size, fmt):
    codec = _basis_codec(basis_size)
    name = f"basis{basis_size}_{fmt}"
    z = package_latents(basis_case, codec, name, fmt)
    light, view = basis_case.light, basis_case.view
    want = codec.decode(z, light, view)
    with torch.no_grad():
        want_pre = codec.decode_preprocessed(
            torch.from_numpy(z.astype(np.float32)),
            *(unibtf.stereographic(torch.from_numpy(d)) for d in (light, view))).numpy()
    assert_shader_equals(page, basis_case, name, fmt, want, want_pre,
                         f"basis_size {basis_size}")
