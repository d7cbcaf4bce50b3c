"""The Mitsuba plugin runs the basis decoder (``decoder_kind = "basis"``, issue 18): its
eval equals `UniversalCodec.decode` for c = z (basis_size 0) and a coefficient MLP, from
the codec and from a material package; and the torch definition for a codec adapted to a
material whose output layer reads 2 hidden layers (wider later layers,
`unibtf.model.basis_decoder.hidden_widths`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from basis_codecs import reference_decode, small_adapted_codec, small_basis_codec
from unibtf.export.package import export_material
from unibtf.render import lookup_bilinear
from unibtf.render import mitsuba as um

OK, WHY = um.available()
pytestmark = pytest.mark.skipif(not OK, reason=f"Mitsuba cannot render here: {WHY}")


def basis_codec(basis_size: int, k: int = 8) -> unibtf.UniversalCodec:
    """A small random basis codec with outputs of order 1 (`basis_codecs.small_basis_codec`)."""
    return small_basis_codec(basis_size, k, 11 + basis_size, mu=-1.5, sigma=1.2)


def _inputs(n: int, k: int, seed: int):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(2, n, 3))
    d[..., 2] = np.abs(d[..., 2]) + 0.05
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    lat = rng.normal(0, 1, (5, 7, k)).astype(np.float32)
    return lat, rng.uniform(0, 1, (n, 2)), d[0], d[1]


def _eval(mi, bsdf, uv, view, light):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, len(view))
    si.uv = mi.Point2f(*[mi.Float(uv[:, c].astype(np.float32)) for c in range(2)])
    si.wi = mi.Vector3f(*[mi.Float(view[:, c].astype(np.float32)) for c in range(3)])
    si.sh_frame = mi.Frame3f(mi.Normal3f(0, 0, 1))
    wo = mi.Vector3f(*[mi.Float(light[:, c].astype(np.float32)) for c in range(3)])
    out = bsdf.eval(mi.BSDFContext(), si, wo)
    return np.stack([np.array(c, dtype=np.float64) for c in out], axis=-1)


def eval_at_texels(mi, bsdf, lat, uv, view, light):
    """The plugin's eval at texture coordinates uv (the BSDF's v axis points up: 1 - v)
    and the latents there, bilinear from ``lat``: (eval [N, 3], latents [N, k])."""
    got = _eval(mi, bsdf, np.stack([uv[:, 0], 1 - uv[:, 1]], 1), view, light)
    return got, lookup_bilinear(lat, uv[:, 0], uv[:, 1])


def assert_plugin_loads_the_package(tmp_path, codec, lat, uv, view, light):
    """``codec``'s material package of ``lat``, loaded by the plugin from its folder,
    evaluates as the plugin built from the codec itself."""
    mi = um._mitsuba()
    out = export_material(codec, lat, tmp_path / "pkg", onnx=False)
    from_pkg = mi.load_dict({"type": "unibtf", "material": str(out)})
    direct = mi.load_dict(um.unibtf_bsdf_dict(codec, lat))
    got, want = _eval(mi, from_pkg, uv, view, light), _eval(mi, direct, uv, view, light)
    assert np.abs(want).max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("basis_size", [0, 5])
def test_basis_eval_equals_codec_decode(basis_size):
    mi = um._mitsuba()
    codec = basis_codec(basis_size)
    lat, uv, view, light = _inputs(1500, 8, seed=basis_size)
    bsdf = mi.load_dict(um.unibtf_bsdf_dict(codec, lat))
    got, z = eval_at_texels(mi, bsdf, lat, uv, view, light)
    want = codec.decode(z, light.astype(np.float32), view.astype(np.float32))
    assert want.std() > 0.05  # a varied signal
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    other = basis_codec(basis_size + 1 if basis_size else 8)  # another decoder differs
    with torch.no_grad():
        other.decoder.net[-1].bias.add_(0.1)
    assert np.abs(other.decode(z, light.astype(np.float32), view.astype(np.float32))
                  - got).max() > 1e-3


def test_plugin_loads_a_basis_package(tmp_path):
    assert_plugin_loads_the_package(tmp_path, basis_codec(5), *_inputs(500, 8, seed=3))


@pytest.mark.parametrize("q", [2, 4])
def test_eval_of_an_adapted_codec_reading_two_layers_equals_the_torch_definition(tmp_path, q):
    """A small codec adapted to a material, its output layer reading 2 hidden layers (half
    features; hidden widths 24, 42: the earlier layer carried as a projection, or 24, 48:
    by an identity block), from its properties and from its package. The shipped k = 256
    shape runs as well, but Dr.Jit's LLVM backend takes about 15 s to trace 1,000
    evaluations of its 512-wide layers."""
    mi = um._mitsuba()
    codec = small_adapted_codec(q)
    props = um.unibtf_bsdf_dict(codec, np.zeros((2, 2, q), np.float32))
    wide = 24 + {2: 18, 4: 24}[q]
    assert [tuple(props[f"decoder_layer_{i}"].shape) for i in range(3)] == [
        (41, 24), (25, wide), (wide + 1, 3 * (q + 1))]
    lat, uv, view, light = _inputs(1500, q, seed=q)
    bsdf = mi.load_dict(um.unibtf_bsdf_dict(codec, lat))
    got, z = eval_at_texels(mi, bsdf, lat, uv, view, light)
    want = np.maximum(reference_decode(codec, z, light, view), 0)  # the plugin clamps at 0
    assert want.std() > 1e-2  # a varied signal (of a real material's scale: 0.03)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert_plugin_loads_the_package(tmp_path, codec, lat, uv, view, light)
