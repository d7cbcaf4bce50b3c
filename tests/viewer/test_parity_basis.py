"""The viewer's GLSL on packages of the basis decoder (``decoder_kind = "basis"``, issue 18;
viewer/parity.html in headless chromium) against torch, pixel by pixel: c = z (basis_size
0) and a coefficient MLP, float32 latents and uint8 ones (their ranges folded by package.js
into the basis MLP's last layer, or into the coefficient MLP's first).

Metric as test_parity.py: max over pixels and channels of |shader - torch| / max(1, |torch|)
on linear RGB, against `UniversalCodec.decode` of the package's own (dequantised) latents.
"""

from __future__ import annotations

import base64

import numpy as np
import pytest
import torch

import unibtf
from unibtf.export import export_material, load_material_package
from unibtf.model import model_preset
from unibtf.model.codec import CodecConfig
from unibtf.render.texture import lookup_bilinear

WIDTH = 32
N = WIDTH * WIDTH
K = 10  # not a multiple of 4: the latent's zero padding is exercised


def _dirs(rng, n):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.05
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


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


@pytest.fixture(scope="module")
def basis_case(served_root):
    root, base = served_root
    rng = np.random.default_rng(9)
    latents = rng.normal(0, 1, (9, 13, K)).astype(np.float32)
    uv = rng.uniform(-0.5, 1.5, (N, 2)).astype(np.float32)
    light, view = _dirs(rng, N), _dirs(rng, N)
    inputs = np.zeros((N, 12), np.float32)
    inputs[:, 0:2], inputs[:, 4:7], inputs[:, 8:11] = uv, light, view
    (root / "packages" / "basis_inputs.bin").write_bytes(inputs.tobytes())
    return root, base, latents, uv, light, view


def _run(page, base, name, output="rgb"):
    page.goto(f"{base}viewer/parity.html?pkg=../packages/{name}/&inputs=../packages/"
              f"basis_inputs.bin&width={WIDTH}&precision=f32&output={output}")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    assert page.console_errors == []
    return np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)[:, :3]


@pytest.mark.parametrize("basis_size,fmt", [(0, "float32"), (0, "uint8"), (6, "float32"),
                                            (6, "uint8")])
def test_glsl_runs_the_basis_decoder(page, basis_case, basis_size, fmt):
    root, base, latents, uv, light, view = basis_case
    codec = _basis_codec(basis_size)
    name = f"basis{basis_size}_{fmt}"
    out = export_material(codec, latents, root / "packages" / name, onnx=False,
                          latent_format=fmt)
    z = lookup_bilinear(load_material_package(out).latents, uv[:, 0].astype(np.float64),
                        uv[:, 1].astype(np.float64))
    want = codec.decode(z, light, view)
    assert want.std() > 0.05  # a varied signal
    got = _run(page, base, name)
    err = float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))
    print(f"\nbasis_size {basis_size}, {fmt}: GLSL vs torch {err:.2e}")
    assert err <= (1e-5 if fmt == "float32" else 2e-5)  # test_parity*'s bounds
    if fmt == "float32":
        with torch.no_grad():
            want_pre = codec.decode_preprocessed(
                torch.from_numpy(z.astype(np.float32)),
                *(unibtf.stereographic(torch.from_numpy(d)) for d in (light, view))).numpy()
        assert np.abs(_run(page, base, name, "pre") - want_pre).max() <= 1e-5
