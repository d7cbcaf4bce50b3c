"""The renderer's effects on surfaces built here: parallax, self-shadowing, anisotropy,
the value convention, and the same effects on the database classes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from unibtf import Sampling
from unibtf.sampling import directions_from_degrees
from unibtf.synth import MicroSurface, generate_surface, make_material, render_surface
from unibtf.synth.heightfield import tile_coords
from unibtf.synth.render import march_views, shadow_maps

R = 48


def _surface(height, albedo=None, alpha=0.5, tangent=None, alpha_b=None, f0=0.04, **kw):
    r = height.shape[0]
    if albedo is None:
        albedo = np.full((r, r, 3), 0.5)
    return MicroSurface(
        height=(height - height.mean()).astype(np.float32),
        albedo=np.asarray(albedo, np.float32),
        spec_color=np.full((r, r, 3), f0, np.float32),
        alpha_t=np.full((r, r), alpha, np.float32),
        alpha_b=np.full((r, r), alpha if alpha_b is None else alpha_b, np.float32),
        tangent_angle=None if tangent is None else np.full((r, r), tangent, np.float32),
        bounce=kw.pop("bounce", 0.0), **kw)


def _pairs(*quads) -> Sampling:
    tl, pl, tv, pv = zip(*quads)
    return Sampling.from_degrees(tl, pl, tv, pv)


def _plateau(height_value=0.06, radius=0.12):
    """A flat-topped raised disc at the tile centre, its top painted white, ground dark."""
    u, v = tile_coords(R)
    d = np.hypot(u - 0.5, v - 0.5)
    top = d < radius
    h = np.where(top, height_value, 0.0)
    albedo = np.where(top[..., None], 0.9, 0.05) * np.ones(3)
    return h, albedo


def test_flat_white_lambertian_is_cos_over_pi():
    h = np.zeros((16, 16))
    surf = _surface(h, albedo=np.full((16, 16, 3), 0.95), alpha=1.0, f0=0.0)
    s = _pairs((0, 0, 0, 0), (60, 0, 0, 0), (60, 90, 30, 200))
    v = render_surface(surf, s, noise_level=0.0)  # (16, 16, 3, 3)
    expected = 0.95 * np.cos(np.deg2rad([0, 60, 60])) / math.pi
    # F0 = 0 still leaves the Schlick grazing term of a rough lobe: a 1e-4 effect
    np.testing.assert_allclose(v.mean(axis=(0, 1, 3)), expected, rtol=1e-3)


def test_parallax_moves_a_raised_feature_against_the_view():
    hval = 0.06
    h, albedo = _plateau(hval)
    surf = _surface(h, albedo, alpha=1.0, f0=0.0)
    s = _pairs((0, 0, 0, 0), (0, 0, 60, 0), (0, 0, 60, 90))
    img = render_surface(surf, s, noise_level=0.0)[..., 0]  # (R, R, 3 pairs)
    u, v = tile_coords(R)

    def centroid(k):
        w = img[:, :, k] > 0.5 * img[:, :, k].max()
        return np.array([u[w].mean(), v[w].mean()])

    c0, cx, cy = centroid(0), centroid(1), centroid(2)
    shift = (hval - h.mean()) * math.tan(math.radians(60))  # the top above the mean plane
    np.testing.assert_allclose(c0, [0.5, 0.5], atol=1.0 / R)
    # viewed from +x the top is seen from reference points at smaller u (and from +y, smaller v)
    np.testing.assert_allclose(cx - c0, [-shift, 0.0], atol=1.5 / R)
    np.testing.assert_allclose(cy - c0, [0.0, -shift], atol=1.5 / R)


def test_march_hits_the_plateau_top_and_the_ground():
    h, _ = _plateau(0.06)
    height = torch.as_tensor(h - h.mean(), dtype=torch.float32)
    cols, rows = march_views(height, directions_from_degrees([45], [0]))
    from unibtf.synth.heightfield import sample_wrapped

    hit_h = sample_wrapped(height, cols[0], rows[0])
    # the hit lies on the ray: height at the hit = t * cos(theta), t = horizontal / sin
    t = (cols[0] - torch.arange(R * R) % R) / R / math.sin(math.radians(45))
    np.testing.assert_allclose(hit_h.numpy(), (t * math.cos(math.radians(45))).numpy(), atol=2e-3)
    hits = hit_h.numpy()
    assert (np.abs(hits - float(height.max())) < 1e-3).mean() > 0.02  # some on the top
    assert (np.abs(hits - float(height.min())) < 1e-3).mean() > 0.5  # most on the ground


def test_shadow_map_darkens_the_ground_behind_a_plateau_only():
    h, _ = _plateau(0.06, radius=0.1)
    height = torch.as_tensor(h - h.mean(), dtype=torch.float32)
    light = directions_from_degrees([70, 0], [0, 0])  # grazing from +x, and overhead
    sh = shadow_maps(height, light).reshape(2, R, R).numpy()
    u, v = tile_coords(R)
    behind = (np.abs(v - 0.5) < 0.03) & (u > 0.29) & (u < 0.37)  # the -x side of the disc
    in_front = (np.abs(v - 0.5) < 0.03) & (u > 0.66) & (u < 0.8)
    assert sh[0][behind].mean() < 0.05
    assert sh[0][in_front].min() == pytest.approx(1.0)
    assert sh[1].min() == pytest.approx(1.0)  # overhead light: no shadows


def test_anisotropic_lobe_depends_on_azimuth_isotropic_does_not():
    h = np.zeros((16, 16))
    # off-mirror pairs (half vector tilted 15 deg towards azimuth a), rotated about z
    quads = [(30, 180 + a, 60, a) for a in (0, 45, 90)]
    s = _pairs(*quads)
    aniso = _surface(h, alpha=0.1, alpha_b=0.6, tangent=0.0, f0=0.05)
    iso = _surface(h, alpha=0.25, f0=0.05)
    va = render_surface(aniso, s, noise_level=0.0).mean(axis=(0, 1, 3))
    vi = render_surface(iso, s, noise_level=0.0).mean(axis=(0, 1, 3))
    np.testing.assert_allclose(vi, vi[0], rtol=1e-4)
    assert va[0] > 1.5 * va[2] or va[2] > 1.5 * va[0], va


def test_fabric_changes_with_light_azimuth_at_fixed_elevation():
    # view fixed at 45 deg, light circling at 45 deg elevation: near-mirror highlights of
    # the threads are stretched, so texel values vary with the light azimuth
    phis = np.arange(0, 360, 15)
    s = _pairs(*[(45, p, 45, 0) for p in phis])
    m = make_material("fabric", 1, texels=16, sampling=s)
    per_texel = m.values.mean(-1)  # (16, 16, n)
    spread = per_texel.max(-1) / per_texel.min(-1)
    assert np.median(spread) > 2.0
    # and the azimuthal profile is not symmetric between the two thread directions
    prof = per_texel.mean((0, 1))
    assert (
        abs(prof[np.searchsorted(phis, 90)] - prof[np.searchsorted(phis, 0)]) > 0.01 * prof.mean()
    )


@pytest.mark.parametrize("material_class", ["carpet", "stone", "leather"])
def test_high_relief_classes_are_darker_and_shadowed_under_grazing_light(material_class):
    s = _pairs((0, 0, 0, 0), (75, 0, 0, 0), (75, 120, 0, 0), (75, 240, 0, 0))
    m = make_material(material_class, 1, texels=16, sampling=s)
    v = m.values.mean(-1)  # (16, 16, 4)
    normal, grazing = v[..., 0], v[..., 1:].mean(-1)
    assert (grazing < normal).mean() > 0.9
    # and self-shadowing is part of it: the same surface without shadows is brighter
    rng = np.random.default_rng(m.metadata.extra["seed"])
    surf = generate_surface(material_class, rng, 32)
    lit = render_surface(surf, s, supersample=2, noise_level=0.0, shadows=False).mean(-1)
    shadowed = render_surface(surf, s, supersample=2, noise_level=0.0).mean(-1)
    np.testing.assert_allclose(shadowed[..., 0], lit[..., 0], rtol=1e-5)  # overhead: no shadow
    np.testing.assert_allclose(shadowed, m.values.mean(-1), rtol=0.05, atol=1e-4)
    assert shadowed[..., 1:].mean() < 0.95 * lit[..., 1:].mean()


def test_subsurface_blur_softens_shadow_edges():
    h, _ = _plateau(0.06, radius=0.1)
    s = _pairs((70, 0, 0, 0))
    hard = render_surface(_surface(h, alpha=1.0, f0=0.0), s, noise_level=0.0)[..., 0, 0]
    soft = render_surface(_surface(h, alpha=1.0, f0=0.0, sss_weight=0.8, sss_radius_px=2.0),
                          s, noise_level=0.0)[..., 0, 0]
    grad = lambda img: np.abs(np.diff(img, axis=1)).max()  # noqa: E731
    assert grad(soft) < 0.7 * grad(hard)
    np.testing.assert_allclose(soft.mean(), hard.mean(), rtol=0.02)  # blur keeps energy


def test_sensor_noise_is_mild_and_seeded():
    h = np.zeros((16, 16))
    s = _pairs((30, 0, 0, 0))
    surf = _surface(h, alpha=1.0, f0=0.0)
    clean = render_surface(surf, s, noise_level=0.0)
    a = render_surface(surf, s, noise_level=0.01, noise_seed=5)
    b = render_surface(surf, s, noise_level=0.01, noise_seed=5)
    assert a.tobytes() == b.tobytes()
    rel = (a / clean - 1.0).std()
    assert 0.005 < rel < 0.02
