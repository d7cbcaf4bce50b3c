"""The GLSL decoder (viewer/parity.html in headless chromium) against torch, pixel by pixel.

Metric: max over pixels and channels of |shader - torch| / max(1, |torch|) (an absolute
error for values up to 1, relative above), on linear RGB. fp32 latents must stay within
1e-5; the half-float latent error is printed (pytest -s) and bounded loosely.
"""

from __future__ import annotations

import base64

import numpy as np
import pytest
import torch

import unibtf
from basis_codecs import hemisphere
from unibtf.export import export_material
from unibtf.model import model_preset
from unibtf.render.texture import lookup_bilinear

WIDTH = 64
N = WIDTH * WIDTH


def _he_init(decoder, seed):
    """Weights N(0, 2 / fan_in), biases N(0, 0.1^2): preprocessed outputs of order 1, so
    that the test sees a varied signal whatever the codec's default init is."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        layers = decoder.linear_layers()
        for n, layer in enumerate(layers):
            scale = (2.0 / layer.in_features) ** 0.5 * (0.5 if n == len(layers) - 1 else 1.0)
            layer.weight.copy_(torch.randn(layer.weight.shape, generator=g) * scale)
            layer.bias.copy_(torch.randn(layer.bias.shape, generator=g) * 0.1)


@pytest.fixture(scope="module")
def parity_case(served_root):
    root, base = served_root
    torch.manual_seed(3)
    codec = unibtf.UniversalCodec(model_preset("cpu", latent_size=32)).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=-1.5, sigma=1.2)
    _he_init(codec.decoder, seed=3)
    rng = np.random.default_rng(7)
    latents = rng.normal(0, 1, (9, 13, 32)).astype(np.float32)  # odd sizes: wrap is visible
    export_material(codec, latents, root / "packages" / "parity", onnx=False)
    uv = rng.uniform(-1.5, 2.5, (N, 2)).astype(np.float32)  # outside [0, 1): repeat wrap
    uv[:16] = [[(j + 0.5) / 13, 1 - (i + 0.5) / 9] for i, j in zip(range(16), range(16))]
    light, view = hemisphere(rng, N, 0.05), hemisphere(rng, N, 0.05)
    inputs = np.zeros((N, 12), np.float32)
    inputs[:, 0:2], inputs[:, 4:7], inputs[:, 8:11] = uv, light, view
    (root / "packages" / "parity_inputs.bin").write_bytes(inputs.tobytes())
    z = lookup_bilinear(latents, uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64))
    return base, codec, z, light, view


def _run_parity(page, base, precision, output="rgb"):
    page.goto(f"{base}viewer/parity.html?pkg=../packages/parity/&inputs=../packages/"
              f"parity_inputs.bin&width={WIDTH}&precision={precision}&output={output}")
    page.wait_for_function("window.parity && window.parity.done", timeout=60_000)
    result = page.evaluate("window.parity")
    assert result["error"] is None, result["error"]
    assert page.console_errors == []
    data = np.frombuffer(base64.b64decode(result["data"]), np.float32).reshape(N, 4)
    return data[:, :3]  # row 0 = bottom = inputs 0 .. WIDTH-1, so pixel order = input order


def _decode_fp64(codec, z, light, view):
    """codec.decode in float64 (a deep copy), the exact reference both fp32 paths approach."""
    import copy

    dec = copy.deepcopy(codec.decoder).double()
    pre = codec.preprocessing
    with torch.no_grad():
        ls = unibtf.stereographic(torch.from_numpy(light).double())
        vs = unibtf.stereographic(torch.from_numpy(view).double())
        y = dec(torch.from_numpy(z).double(), ls, vs)
        return (torch.exp(y * pre.sigma + pre.mu) - pre.eps).numpy()


def _error(got, want):
    return float(np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))))


def test_glsl_decoder_matches_torch_fp32_and_reports_half(page, parity_case):
    base, codec, z, light, view = parity_case
    want = codec.decode(z, light, view)  # (N, 3) linear RGB
    assert want.std() > 0.05  # a real signal, not a constant
    got = _run_parity(page, base, "f32")
    err32 = _error(got, want)
    ref64 = _decode_fp64(codec, z, light, view)
    print(f"\nGLSL vs torch, fp32 latents: max err {err32:.2e} (rgb range "
          f"{want.min():.3f}..{want.max():.3f}); vs fp64: GLSL {_error(got, ref64):.2e}, "
          f"torch fp32 {_error(want, ref64):.2e}")
    assert err32 <= 1e-5
    got16 = _run_parity(page, base, "f16")
    err16 = _error(got16, want)
    print(f"GLSL vs torch, fp16 latents: max err {err16:.2e}")
    assert err16 > err32  # the half path really ran on rounded latents
    assert err16 < 5e-2


def test_glsl_preprocessed_output_matches_decoder(page, parity_case):
    base, codec, z, light, view = parity_case
    with torch.no_grad():
        ls = unibtf.stereographic(torch.from_numpy(light))
        vs = unibtf.stereographic(torch.from_numpy(view))
        want = codec.decode_preprocessed(torch.from_numpy(z), ls, vs).numpy()
    got = _run_parity(page, base, "f32", output="pre")
    assert np.abs(got - want).max() <= 1e-5
