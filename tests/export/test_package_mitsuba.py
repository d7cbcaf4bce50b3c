"""The Mitsuba plugin loads a material package of every latent format (its ``material``
property): it evaluates as the plugin given the package's decoded latents and weights."""

from __future__ import annotations

import numpy as np
import pytest
from test_latent_formats import fixed_map

from unibtf.export.package import export_material, load_material_package
from unibtf.render import mitsuba as um

OK, WHY = um.available()
pytestmark = pytest.mark.skipif(not OK, reason=f"Mitsuba cannot render here: {WHY}")


def _eval(mi, bsdf, uv, wi, wo):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.uv = mi.Point2f(*[mi.Float(uv[:, c].astype(np.float32)) for c in range(2)])
    si.wi = mi.Vector3f(*[mi.Float(wi[:, c].astype(np.float32)) for c in range(3)])
    si.sh_frame = mi.Frame3f(mi.Normal3f(0, 0, 1))
    out = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*[mi.Float(wo[:, c].astype(np.float32))
                                                        for c in range(3)]))
    return np.stack([np.array(c, dtype=np.float64) for c in out], axis=-1)


@pytest.mark.parametrize("name", ["uint8", "bc7"])
def test_plugin_loads_package_of_each_format(tmp_path, codec8, name):
    mi = um._mitsuba()
    out = export_material(codec8, fixed_map(8, 8, 8), tmp_path / "pkg", onnx=False,
                          latent_format=name)
    pkg = load_material_package(out)
    from_pkg = mi.load_dict({"type": "unibtf", "material": str(out)})
    direct = mi.load_dict(um.unibtf_bsdf_dict(codec8, pkg.latents))
    rng = np.random.default_rng(3)
    n = 500
    d = rng.normal(size=(2, n, 3))
    d[..., 2] = np.abs(d[..., 2]) + 0.05
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    uv = rng.uniform(0, 1, (n, 2))
    got, want = _eval(mi, from_pkg, uv, d[0], d[1]), _eval(mi, direct, uv, d[0], d[1])
    assert np.abs(want).max() > 0
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
