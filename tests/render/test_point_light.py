"""The builtin renderer: constant maps, determinism, the light's scale, local frames,
footprints and the reference render from a measured BTF."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.render.point_light import (
    _texel_footprint,
    _top_pairs,
    _top_pairs_reference,
    intersect_scene,
    render_btf_reference,
    render_point_light,
    shade_directions,
)
from unibtf.render.scene import CameraSpec, LightSpec, SceneSpec
from unibtf.render.texture import lookup_bilinear
from unibtf.sampling import directions_from_degrees


@pytest.fixture(scope="module")
def codec():
    torch.manual_seed(0)
    return unibtf.UniversalCodec(unibtf.model.model_preset("cpu", latent_size=8)).eval()


def _latents(h=8, w=8, k=8, seed=0):
    return np.random.default_rng(seed).normal(size=(h, w, k)).astype(np.float32)


def _top_down(width=32, height=32, light=None, tiling=(1.0, 1.0)):
    return SceneSpec(shape="plane", width=width, height=height, tiling=tiling,
                     camera=CameraSpec(origin=(0, 0, 3), target=(0, 0, 0), up=(0, 1, 0),
                                       orthographic=True, ortho_size=2.0),
                     light=light or LightSpec(kind="directional", direction=(0.3, 0.2, 1.0),
                                              intensity=2.0))


def test_constant_latent_map_decodes_to_constant_image(codec):
    z = np.random.default_rng(1).normal(size=8).astype(np.float32)
    lat = np.broadcast_to(z, (6, 6, 8)).copy()
    scene = _top_down(tiling=(3.0, 2.0))
    img = render_point_light(codec, lat, scene)
    hit = intersect_scene(scene).mask
    assert hit.all()  # the orthographic view covers exactly the plane
    light = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    expected = 2.0 * codec.decode(z[None], light[None].astype(np.float32),
                                  np.array([[0, 0, 1.0]], dtype=np.float32))[0]
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to(expected, (32 * 32, 3)),
                               rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("shape", ["plane", "cylinder"])
def test_render_is_finite_and_deterministic(codec, shape):
    cam = CameraSpec() if shape == "plane" else CameraSpec(origin=(0, 1.2, 5.4), up=(0, 1, 0),
                                                           fov_deg=36)
    scene = SceneSpec(shape=shape, width=48, height=40, tiling=(2, 2), camera=cam,
                      light=LightSpec(position=(1.5, 1.0, 3.0)))
    lat = _latents()
    a = render_point_light(codec, lat, scene)
    b = render_point_light(codec, lat, scene)
    assert a.shape == (40, 48, 3) and a.dtype == np.float32
    assert np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    mask = intersect_scene(scene).mask
    assert 0.2 < mask.mean() < 0.95  # object and background both in view
    assert (a[mask].sum(-1) > 0).mean() > 0.6  # the rest: unlit side, inner wall
    np.testing.assert_array_equal(a[~mask], 0.0)


def test_point_light_scales_with_intensity_over_distance_squared(codec):
    lat = _latents()
    near = LightSpec(position=(0.0, 0.0, 1.0), intensity=3.0)
    far = LightSpec(position=(0.0, 0.0, 2.0), intensity=12.0)
    # the light direction at the plane's centre pixel is the same for both: +z
    sc_near, sc_far = _top_down(light=near, width=33, height=33), _top_down(light=far, width=33,
                                                                             height=33)
    a = render_point_light(codec, lat, sc_near, mip=False)
    b = render_point_light(codec, lat, sc_far, mip=False)
    np.testing.assert_allclose(a[16, 16], b[16, 16], rtol=1e-5)  # 3/1 == 12/4
    c = render_point_light(codec, lat, _top_down(light=LightSpec(position=(0, 0, 1), intensity=6),
                                                 width=33, height=33), mip=False)
    np.testing.assert_allclose(c, 2 * a, rtol=1e-6)


def test_light_below_the_horizon_gives_black(codec):
    scene = _top_down(light=LightSpec(kind="directional", direction=(0.2, 0.1, -1.0)))
    img = render_point_light(codec, _latents(), scene)
    np.testing.assert_array_equal(img, 0.0)


def test_plane_uv_orientation_and_cylinder_frames():
    scene = _top_down(width=16, height=16)
    hits = intersect_scene(scene)
    uv = hits.uv.reshape(16, 16, 2)
    assert uv[0, 0, 0] < 0.1 and uv[0, 0, 1] > 0.9  # image top-left = small u, large v
    assert uv[-1, -1, 0] > 0.9 and uv[-1, -1, 1] < 0.1
    cyl = SceneSpec(shape="cylinder", width=24, height=24,
                    camera=CameraSpec(origin=(0, 0.5, 5), up=(0, 1, 0), fov_deg=40))
    h = intersect_scene(cyl)
    p = h.position
    np.testing.assert_allclose(p[:, 0] ** 2 + p[:, 2] ** 2, 1.0, atol=1e-9)
    # tangent = d(position)/du, normalised: position(u) = (sin 2 pi u, y, cos 2 pi u)
    phi = 2 * np.pi * h.uv[:, 0]
    np.testing.assert_allclose(h.tangent, np.stack([np.cos(phi), 0 * phi, -np.sin(phi)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(np.cross(h.tangent, h.bitangent), h.normal, atol=1e-12)
    np.testing.assert_allclose(h.bitangent, np.tile([0, 1.0, 0], (len(p), 1)), atol=1e-12)
    # the visible side faces the camera: view above the horizon on the outside wall
    _, view, _, _ = shade_directions(cyl, h)
    assert (view[:, 2] > 0).mean() > 0.99


def test_footprint_of_a_top_down_view():
    scene = _top_down(width=40, height=40, tiling=(2.0, 2.0))
    hits = intersect_scene(scene)
    foot = _texel_footprint(hits, scene.tiling, 64, 64)
    np.testing.assert_allclose(foot, 64 * 2 / 40, rtol=1e-9)  # texels per pixel


def test_top_pairs_search_matches_brute_force():
    s = unibtf.Sampling.rings81()
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2, 500, 3))
    d[..., 2] = np.abs(d[..., 2])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    a, wa = _top_pairs(s, d[0], d[1], 4, chunk=128)
    b, wb = _top_pairs_reference(s, d[0], d[1], 4)
    np.testing.assert_array_equal(np.sort(a, 1), np.sort(b, 1))
    np.testing.assert_allclose(np.sort(wa, 1), np.sort(wb, 1), atol=1e-5)
    np.testing.assert_allclose(wa.sum(1), 1.0, atol=1e-6)
    # the general (non-product) path, on the same pairs
    flat = unibtf.Sampling.from_vectors(s.light, s.view)
    c, _ = _top_pairs(flat, d[0], d[1], 1)
    np.testing.assert_array_equal(c[:, 0], b[:, 0])


def test_reference_render_reproduces_the_measured_value_at_a_measured_pair():
    dirs = directions_from_degrees([0, 30, 30, 30, 60, 60], [0, 0, 120, 240, 60, 180])
    sampling = unibtf.Sampling.product(dirs, dirs, name="six")
    rng = np.random.default_rng(3)
    per_pair = rng.uniform(0.1, 1.0, size=(len(sampling), 3)).astype(np.float32)
    values = np.broadcast_to(per_pair, (4, 5, len(sampling), 3)).copy()
    btf = unibtf.ArrayBtf(values, sampling, unibtf.BtfMetadata(name="pairs"))
    light = dirs[2]  # measured light 2, view = +z (measured view 0) under the ortho camera
    scene = _top_down(light=LightSpec(kind="directional", direction=tuple(light), intensity=1.5))
    img = render_btf_reference(btf, scene, neighbours=1)
    want = 1.5 * per_pair[sampling.pair_index(2, 0)]
    np.testing.assert_allclose(img.reshape(-1, 3), np.broadcast_to(want, (32 * 32, 3)),
                               rtol=1e-6)
    # blended: an exact hit dominates the Shepard weights (distance 0 -> weight 1e6)
    blended = render_btf_reference(btf, scene, neighbours=4)
    np.testing.assert_allclose(blended.reshape(-1, 3)[0], want, rtol=1e-3)
    # the streaming path (one measured image per pair in use) gives the same image
    streamed = render_btf_reference(btf, scene, neighbours=4, max_bytes=0)
    np.testing.assert_allclose(streamed, blended, rtol=1e-5)


def test_reference_render_samples_texels_like_the_latent_lookup():
    s = unibtf.Sampling.product(directions_from_degrees([0, 40], [0, 90]),
                                directions_from_degrees([0, 40], [0, 90]))
    texel = np.random.default_rng(5).uniform(0, 1, size=(3, 4)).astype(np.float32)
    values = np.broadcast_to(texel[:, :, None, None], (3, 4, len(s), 3)).copy()
    btf = unibtf.ArrayBtf(values, s, unibtf.BtfMetadata(name="grid"))
    scene = _top_down(width=8, height=8, tiling=(1.5, 1.0),
                      light=LightSpec(kind="directional", direction=(0, 0, 1), intensity=1.0))
    img = render_btf_reference(btf, scene, neighbours=1)
    hits = intersect_scene(scene)
    want = lookup_bilinear(texel[:, :, None], hits.uv[:, 0] * 1.5, hits.uv[:, 1])[:, 0]
    np.testing.assert_allclose(img.reshape(-1, 3)[:, 0], want, rtol=1e-5)
    assert img[0, 0, 0] != img[-1, -1, 0]
