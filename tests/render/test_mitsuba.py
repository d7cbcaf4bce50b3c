"""The Mitsuba 3 plugin: eval == codec.decode, uv orientation, sampling vs pdf, furnace,
direct-light agreement with an independent numpy reference, determinism, material swap."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.model import model_preset
from unibtf.render import CameraSpec, LightSpec, SceneSpec, lookup_bilinear
from unibtf.render import mitsuba as um

OK, WHY = um.available()
pytestmark = pytest.mark.skipif(not OK, reason=f"Mitsuba cannot render here: {WHY}")


@pytest.fixture(scope="module")
def mi():
    return um._mitsuba()


@pytest.fixture(scope="module")
def codec():
    torch.manual_seed(0)
    return unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval()


def asymmetric_latents(h=8, w=8, k=8, seed=0) -> np.ndarray:
    """Smooth maps, different along u and v and not symmetric under either flip."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    lat = 0.2 * rng.normal(size=(h, w, k))
    lat[..., 0] += 2.0 * j / (w - 1) - 1.0         # ramps with u (columns)
    lat[..., 1] += 1.5 * (i / (h - 1)) ** 2        # grows towards the bottom rows (small v)
    lat[:2, :2, 2] += 2.0                          # a bump in the top-left corner
    return lat.astype(np.float32)


def bsdf_and_context(mi, codec, lat, **kw):
    bsdf = mi.load_dict(um.unibtf_bsdf_dict(codec, lat, **kw))
    return bsdf, mi.BSDFContext()


def interactions(mi, uv_mitsuba: np.ndarray, wi: np.ndarray):
    import drjit as dr

    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.uv = mi.Point2f(*[mi.Float(uv_mitsuba[:, c].astype(np.float32)) for c in range(2)])
    si.wi = mi.Vector3f(*[mi.Float(wi[:, c].astype(np.float32)) for c in range(3)])
    si.sh_frame = mi.Frame3f(mi.Normal3f(0, 0, 1))
    return si


def vec3(mi, a):
    return mi.Vector3f(
        *[mi.Float(np.ascontiguousarray(a[:, c], dtype=np.float32)) for c in range(3)]
    )


def arr(v):
    return np.stack([np.array(c, dtype=np.float64) for c in v], axis=-1)


def hemisphere(rng, n, min_z=0.05):
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = np.maximum(d[:, 2], min_z)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


# ------------------------------------------------------------------- eval
@pytest.mark.parametrize("tiling,includes_cosine", [((1.0, 1.0), True), ((2.0, 3.0), False)])
def test_eval_equals_codec_decode(mi, codec, tiling, includes_cosine):
    rng = np.random.default_rng(1)
    lat = asymmetric_latents(6, 10)
    n = 2000
    u, v = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
    view, light = hemisphere(rng, n), hemisphere(rng, n)
    bsdf, ctx = bsdf_and_context(mi, codec, lat, tiling=tiling, includes_cosine=includes_cosine)
    si = interactions(mi, np.stack([u, 1 - v], 1), view)  # Mitsuba's mesh uv stores 1 - v
    got = arr(bsdf.eval(ctx, si, vec3(mi, light)))
    z = lookup_bilinear(lat, u * tiling[0], v * tiling[1])
    want = codec.decode(z, light.astype(np.float32), view.astype(np.float32)).astype(np.float64)
    if not includes_cosine:
        want = want * light[:, 2:3]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # eval_pdf returns the same value and the same pdf as pdf
    val2, pdf2 = bsdf.eval_pdf(ctx, si, vec3(mi, light))
    np.testing.assert_array_equal(arr(val2), got)
    np.testing.assert_array_equal(np.array(pdf2), np.array(bsdf.pdf(ctx, si, vec3(mi, light))))


def test_eval_zero_below_horizon(mi, codec):
    rng = np.random.default_rng(2)
    lat = asymmetric_latents()
    bsdf, ctx = bsdf_and_context(mi, codec, lat)
    view = hemisphere(rng, 64)
    light = hemisphere(rng, 64) * np.array([1, 1, -1])
    si = interactions(mi, rng.uniform(0, 1, (64, 2)), view)
    assert np.all(arr(bsdf.eval(ctx, si, vec3(mi, light))) == 0)
    assert np.all(np.array(bsdf.pdf(ctx, si, vec3(mi, light))) == 0)


# ------------------------------------------------------------------- sampling
def test_pdf_integrates_to_one(mi, codec):
    bsdf, ctx = bsdf_and_context(mi, codec, asymmetric_latents())
    # midpoint rule in (cos theta, phi): d omega = d(cos theta) d phi
    nc, nphi = 200, 400
    c = (np.arange(nc) + 0.5) / nc
    phi = (np.arange(nphi) + 0.5) / nphi * 2 * np.pi
    cc, pp = np.meshgrid(c, phi, indexing="ij")
    s = np.sqrt(1 - cc ** 2)
    wo = np.stack([s * np.cos(pp), s * np.sin(pp), cc], -1).reshape(-1, 3)
    for view in ([0, 0, 1], [0.6, -0.3, 0.74], [-0.9, 0.2, 0.2]):
        view = np.asarray(view, float) / np.linalg.norm(view)
        si = interactions(mi, np.full((len(wo), 2), 0.3), np.tile(view, (len(wo), 1)))
        p = np.array(bsdf.pdf(ctx, si, vec3(mi, wo)), dtype=np.float64)
        total = p.sum() * (1.0 / nc) * (2 * np.pi / nphi)
        assert total == pytest.approx(1.0, abs=5e-3), view


@pytest.mark.parametrize("view", [(0.0, 0.0, 1.0), (0.7, 0.2, 0.68)])
def test_sample_draws_from_pdf_chi2(mi, codec, view):
    from mitsuba.chi2 import ChiSquareTest, SphericalDomain

    bsdf, ctx = bsdf_and_context(mi, codec, asymmetric_latents())
    view = np.asarray(view) / np.linalg.norm(view)

    def si_for(n):
        return interactions(mi, np.full((n, 2), 0.4), np.tile(view, (n, 1)))

    def sample_func(sample):
        n = dr_width(sample)
        bs, _ = bsdf.sample(ctx, si_for(n), sample[0], mi.Point2f(sample[1], sample[2]))
        return bs.wo

    def pdf_func(wo):
        return bsdf.pdf(ctx, si_for(dr_width(wo)), wo)

    test = ChiSquareTest(domain=SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func,
                         sample_dim=3, sample_count=200_000, res=31, ires=8)
    assert test.run(significance_level=0.01), test.messages


def dr_width(x):
    import drjit as dr

    return dr.width(x)


def test_sample_weight_is_eval_over_pdf(mi, codec):
    rng = np.random.default_rng(3)
    bsdf, ctx = bsdf_and_context(mi, codec, asymmetric_latents())
    n = 4096
    si = interactions(mi, rng.uniform(0, 1, (n, 2)), hemisphere(rng, n))
    s1 = mi.Float(rng.uniform(0, 1, n).astype(np.float32))
    s2 = mi.Point2f(*[mi.Float(rng.uniform(0, 1, n).astype(np.float32)) for _ in range(2)])
    bs, weight = bsdf.sample(ctx, si, s1, s2)
    value, pdf = bsdf.eval_pdf(ctx, si, bs.wo)
    pdf = np.array(pdf)
    np.testing.assert_allclose(np.array(bs.pdf), pdf, rtol=1e-6)
    ok = pdf > 0
    np.testing.assert_allclose(arr(weight)[ok], arr(value)[ok] / pdf[ok, None], rtol=1e-5)
    # about 75 % of the samples came from the table: the table's density differs from cosine
    assert np.array(bs.wo.z).min() > 0


# ------------------------------------------------------------------- images
def reference_plane_direct(codec, lat, scene: SceneSpec, supersample: int = 4):
    """Independent direct lighting of the SceneSpec plane in numpy: analytic hits of
    supersample^2 rays per pixel (box filter), lookup_bilinear, codec.decode(light, view)
    * I / r^2. Returns the image and the mask of pixels fully inside the plane."""
    import dataclasses

    s = supersample
    big = dataclasses.replace(scene, width=scene.width * s, height=scene.height * s)
    img, hit = _plane_direct_centres(codec, lat, big)
    img = img.reshape(scene.height, s, scene.width, s, 3).mean((1, 3))
    inside = hit.reshape(scene.height, s, scene.width, s).all((1, 3))
    return img, inside


def _plane_direct_centres(codec, lat, scene):
    o, d = scene.camera_rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t = -o[:, 2] / d[:, 2]
    p = o + t[:, None] * d
    hit = (t > 0) & (np.abs(p[:, 0]) <= 1) & (np.abs(p[:, 1]) <= 1)
    u, v = (p[:, 0] + 1) / 2, (p[:, 1] + 1) / 2
    to_l = np.asarray(scene.light.position) - p
    r2 = (to_l ** 2).sum(1)
    light = to_l / np.sqrt(r2)[:, None]
    view = -d
    z = lookup_bilinear(lat, u * scene.tiling[0], v * scene.tiling[1])
    val = codec.decode(z, light.astype(np.float32), view.astype(np.float32)).astype(np.float64)
    img = np.where(hit[:, None], val * scene.light.intensity / r2[:, None], 0.0)
    return img.reshape(scene.height, scene.width, 3), hit.reshape(scene.height, scene.width)


def small_scene(shape="plane", **kw) -> SceneSpec:
    cam = CameraSpec(
        origin=(0.3, -0.4, 3.2), target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_deg=45
    )
    return SceneSpec(shape=shape, width=32, height=32, camera=cam,
                     light=LightSpec(position=(0.8, -0.6, 2.0), intensity=5.0), **kw)


def relative_error(a, b, mask=None):
    if mask is not None:
        a, b = a[mask], b[mask]
    return float(np.abs(a - b).mean() / np.abs(b).mean())


@pytest.mark.parametrize("tiling", [(1.0, 1.0), (2.0, 1.0)])
def test_direct_light_agrees_with_numpy_reference_unmirrored(codec, tiling):
    lat = asymmetric_latents()
    scene = small_scene(tiling=tiling)
    ref, inside = reference_plane_direct(codec, lat, scene)
    assert inside.sum() > 300
    img = um.render_scene(codec, lat, scene, spp=32, max_depth=2, reconstruction_filter="box")
    assert img.shape == (32, 32, 3) and img.dtype == np.float32
    err = relative_error(img, ref, inside)
    assert err < 0.01, err
    # the test can tell a mirrored texture apart
    for flipped in (lat[:, ::-1].copy(), lat[::-1].copy()):
        assert (
            relative_error(img, reference_plane_direct(codec, flipped, scene)[0], inside) > 3 * err
        )


def test_user_obj_and_rectangle_unmirrored(mi, codec, tmp_path):
    """A hand-written OBJ (standard uv, v up) and Mitsuba's built-in rectangle (flip_v
    false) both render like the numpy reference of the plane."""
    lat = asymmetric_latents()
    obj = tmp_path / "quad.obj"
    obj.write_text("v -1 -1 0\nv 1 -1 0\nv 1 1 0\nv -1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "vn 0 0 1\nf 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n")
    scene = small_scene("obj", obj_path=str(obj))
    ref, inside = reference_plane_direct(codec, lat, scene)
    img = um.render_scene(codec, lat, scene, spp=16, max_depth=2, reconstruction_filter="box")
    assert relative_error(img, ref, inside) < 0.015
    d = um.build_scene_dict(codec, lat, scene, max_depth=2, spp=16, reconstruction_filter="box")
    d["object"] = {"type": "rectangle", "bsdf": um.unibtf_bsdf_dict(codec, lat, flip_v=False)}
    rect = um.render_loaded(mi.load_dict(d), 16)
    assert relative_error(rect, ref, inside) < 0.015
    assert (
        relative_error(rect, reference_plane_direct(codec, lat[::-1].copy(), scene)[0], inside)
        > 0.05
    )


def test_cylinder_frame_matches_scenespec(codec):
    """On the cylinder, the hit's local frame is (d/du, +y, radial) and u = phi / 2 pi."""
    hits = um.scene_hits(small_scene("cylinder"))
    ok = hits["valid"]
    p = hits["position"][ok]
    phi = np.arctan2(p[:, 0], p[:, 2]) % (2 * np.pi)
    u = hits["uv"][ok, 0]
    du = np.abs(((u - phi / (2 * np.pi)) + 0.5) % 1.0 - 0.5)
    assert du.max() < 1e-4
    np.testing.assert_allclose(hits["uv"][ok, 1], (p[:, 1] + 1) / 2, atol=1e-5)


def test_camera_matches_scenespec(mi):
    for cam in (CameraSpec(), CameraSpec(orthographic=True, ortho_size=2.5, origin=(0.5, -1, 3))):
        scene = SceneSpec(width=8, height=6, camera=cam)
        sensor = mi.load_dict(
            um.build_scene_dict(None, None, scene, bsdf={"type": "diffuse"})["sensor"]
        )
        o, d = scene.camera_rays()
        x = (np.arange(8) + 0.5) / 8
        y = (np.arange(6) + 0.5) / 6
        xx, yy = np.meshgrid(x, y)
        ray, _ = sensor.sample_ray(0.0, 0.0, mi.Point2f(mi.Float(xx.ravel().astype(np.float32)),
                                                             mi.Float(yy.ravel().astype(np.float32))),
                                  mi.Point2f(0.5, 0.5))
        np.testing.assert_allclose(
            np.broadcast_to(arr(ray.d), (48, 3)), d.reshape(-1, 3), atol=1e-5
        )
        if cam.orthographic:
            op = np.broadcast_to(arr(ray.o), (48, 3))
            # Mitsuba starts orthographic rays on the near plane: compare the lines
            diff = op - o.reshape(-1, 3)
            along = (diff * d.reshape(-1, 3)).sum(1, keepdims=True)
            np.testing.assert_allclose(diff - along * d.reshape(-1, 3), 0, atol=1e-5)


def constant_codec(albedo: float) -> "unibtf.UniversalCodec":
    """A decoder whose output is the constant f = albedo / pi (last layer: zero weights)."""
    c = unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval()
    last = c.decoder.linear_layers()[-1]
    pre = c.preprocessing
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(float((np.log(albedo / np.pi + pre.eps) - pre.mu) / pre.sigma))
    return c


def test_furnace_constant_decoder_renders_like_diffuse():
    albedo = 0.6
    c = constant_codec(albedo)
    lat = asymmetric_latents()
    scene = small_scene("cylinder")
    opts = dict(spp=64, max_depth=4, envmap=1.0, includes_cosine=False)
    ours = um.render_scene(c, lat, scene, **opts)
    diffuse = um.render_scene(None, None, scene, bsdf={"type": "diffuse", "reflectance": {
        "type": "rgb", "value": albedo}}, **opts)
    assert np.isfinite(ours).all()
    # the background (constant env = 1) is seen directly where the cylinder is missed
    assert ours.max() > 0.9
    assert abs(ours.mean() / diffuse.mean() - 1) < 0.02
    assert relative_error(ours, diffuse) < 0.06


def test_render_finite_and_deterministic(codec):
    lat = asymmetric_latents()
    scene = small_scene("cylinder")
    a = um.render_scene(codec, lat, scene, spp=4, seed=7)
    b = um.render_scene(codec, lat, scene, spp=4, seed=7)
    c = um.render_scene(codec, lat, scene, spp=4, seed=8)
    assert np.isfinite(a).all() and a.max() > 0
    # Dr.Jit's parallel film accumulation may reorder float sums: equal to 1e-6 relative
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * float(a.max()))
    assert np.abs(a - c).max() > 1e-3 * float(a.max())


def test_traverse_swaps_latents_without_reloading(mi, codec):
    lat_a = asymmetric_latents(seed=0)
    lat_b = asymmetric_latents(seed=5)[::-1].copy()
    scene = small_scene()
    loaded = mi.load_dict(um.build_scene_dict(codec, lat_a, scene, spp=4))
    img_a = um.render_loaded(loaded, 4, seed=1)
    params = mi.traverse(loaded)
    assert "object.bsdf.latents" in params
    params["object.bsdf.latents"] = mi.TensorXf(lat_b)
    params.update()
    img_swapped = um.render_loaded(loaded, 4, seed=1)
    img_b = um.render_loaded(
        mi.load_dict(um.build_scene_dict(codec, lat_b, scene, spp=4)), 4, seed=1
    )
    np.testing.assert_allclose(img_swapped, img_b, rtol=1e-5, atol=1e-6 * float(img_b.max()))
    assert relative_error(img_a, img_b) > 0.01


def test_write_render_exr_and_png(mi, tmp_path):
    img = np.random.default_rng(0).uniform(0, 2, (5, 7, 3)).astype(np.float32)
    exr, png = um.write_render(img, tmp_path / "out.exr")
    back = np.array(mi.Bitmap(str(exr)))
    np.testing.assert_array_equal(back, img)
    from PIL import Image

    assert Image.open(png).size == (7, 5)


def test_render_btf_nearest_picks_texel_and_pair():
    """The full-BTF renderer returns the nearest texel's value at the nearest pair."""
    rng = np.random.default_rng(4)
    from unibtf.sampling import directions_from_degrees

    sampling = unibtf.Sampling.product(directions_from_degrees([0, 30, 45, 60], [0, 0, 90, 200]),
                                       directions_from_degrees([0, 30, 50], [0, 180, 270]))
    h, w = 4, 6
    values = rng.uniform(0.1, 1.0, (h, w, len(sampling), 3)).astype(np.float32)
    btf = unibtf.ArrayBtf(values, sampling)
    scene = small_scene()
    img = um.render_btf_nearest(btf, scene)
    hits = um.scene_hits(scene)
    lit = np.nonzero(hits["lit"])[0]
    assert len(lit) > 100
    for idx in lit[:: max(1, len(lit) // 40)]:
        u, v = hits["uv"][idx]
        col, row = int(u * w) % w, int((1 - v) * h) % h
        pair = sampling.nearest_pair(hits["light"][idx], hits["view"][idx])
        want = values[row, col, pair] * hits["irradiance_scale"][idx]
        np.testing.assert_allclose(img.reshape(-1, 3)[idx], want, rtol=1e-5)


@pytest.mark.slow
def test_fig5_sheet_writes_png(codec, tmp_path):
    sampling = unibtf.Sampling.rings81()
    rng = np.random.default_rng(5)
    values = rng.uniform(0.1, 1.0, (8, 8, len(sampling), 3)).astype(np.float32)
    btf = unibtf.ArrayBtf(values, sampling)
    lat = asymmetric_latents()
    scene = SceneSpec(
        shape="cylinder",
        width=48,
        height=48,
        camera=CameraSpec(origin=(0, 0, 4.5), target=(0, 0, 0), up=(0, 1, 0), fov_deg=30),
    )
    out = um.fig5_sheet(btf, codec, lat, tmp_path / "fig5.png", scene=scene, spp=4, title="test")
    from PIL import Image

    sheet = Image.open(out["png"])
    assert sheet.size[0] > 3 * 48 and np.isfinite(out["decoded"]).all()
    assert (tmp_path / "fig5_btf.exr").is_file() and (tmp_path / "fig5_decoded.exr").is_file()
    assert out["btf"].max() > 0


@pytest.mark.parametrize("shape", ["plane", "cylinder"])
def test_direct_light_agrees_with_point_light_renderer(codec, shape):
    """Side by side with our own renderer (`render_point_light`, no mipmapping), direct
    light only: Mitsuba's box-filtered pixel averages vs 4 x 4 supersampled pixel centres,
    on the pixels that lie fully on the object."""
    import dataclasses

    from unibtf.render.point_light import intersect_scene, render_point_light

    lat = asymmetric_latents()
    scene = small_scene(shape)
    s = 4
    big = dataclasses.replace(scene, width=scene.width * s, height=scene.height * s)
    ref = render_point_light(codec, lat, big, mip=False).reshape(32, s, 32, s, 3).mean((1, 3))
    inside = np.asarray(intersect_scene(big).mask).reshape(32, s, 32, s).all((1, 3))
    assert inside.sum() > 200
    img = um.render_scene(codec, lat, scene, spp=32, max_depth=2, reconstruction_filter="box")
    assert relative_error(img, ref, inside) < 0.015


def test_module_imports_the_real_mitsuba(mi):
    """`unibtf.render.mitsuba` must not shadow the mitsuba package inside itself."""
    assert mi.__name__ == "mitsuba" and mi.variant() == um.VARIANT
    assert hasattr(mi, "register_bsdf")
