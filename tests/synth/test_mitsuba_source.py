"""The Mitsuba 3 source against closed forms and against our own renderer.

Tolerances (stated, noise-aware): a flat white Lambertian plane reads cos(theta_l)/pi
to 2 % in the mean over texels; on a V-groove (45 deg walls, direct light only) the
mean per light elevation agrees with `render_surface` to 5 % and the fraction of
shadowed texels to 0.08; interreflection (max_depth 4) adds at least 10 % light there.
"""

from __future__ import annotations

import numpy as np
import pytest

from unibtf.render.mitsuba import available
from unibtf.sampling import Sampling
from unibtf.synth.classes import ALL_CLASSES, generate_surface
from unibtf.synth.heightfield import tile_coords
from unibtf.synth.mitsuba_source import (
    MAPPING,
    MITSUBA_CLASSES,
    _spec_normal_map,
    render_surface_mitsuba,
    surface_mesh_arrays,
    tile_copies,
)
from unibtf.synth.render import render_surface
from unibtf.synth.surface import MicroSurface

_OK, _WHY = available()
needs_mitsuba = pytest.mark.skipif(not _OK, reason=_WHY)


def lambertian(height: np.ndarray, albedo) -> MicroSurface:
    r = height.shape[0]
    alb = np.array(np.broadcast_to(np.asarray(albedo, np.float32), (r, r, 3)))
    return MicroSurface(height=height.astype(np.float32), albedo=alb,
                        spec_color=np.zeros((r, r, 3), np.float32),
                        alpha_t=np.full((r, r), 0.3, np.float32),
                        alpha_b=np.full((r, r), 0.3, np.float32), bounce=0.0)


def v_groove(r: int, period: int = 2, slope: float = 1.0) -> np.ndarray:
    """A periodic triangle wave along u (ridges along v), walls at atan(slope)."""
    u, _ = tile_coords(r)
    h = slope / period * np.abs((u * period) % 1.0 - 0.5)
    return h - h.mean()


def test_mesh_is_periodic_faces_up_and_follows_the_grid():
    r = 4
    h = np.arange(r * r, dtype=np.float64).reshape(r, r) / 100
    pos, nrm, uv, faces = surface_mesh_arrays(h, copies=1)
    m = 3 * r + 1
    assert pos.shape == (m * m, 3) and faces.shape == (2 * (m - 1) ** 2, 3)
    grid = pos.reshape(m, m, 3)
    # vertex (j, i) of the centre tile sits on grid pixel (row j, col i), row 0 = top
    centre = grid[r:2 * r, r:2 * r]
    np.testing.assert_allclose(centre[..., 2], h)
    np.testing.assert_allclose(centre[0, :, 0], (np.arange(r) + 0.5) / r)
    np.testing.assert_allclose(centre[:, 0, 1], 1 - (np.arange(r) + 0.5) / r)
    np.testing.assert_allclose(grid[0:r, 0:r, 2], h)  # a copy repeats the tile
    np.testing.assert_allclose(uv.reshape(m, m, 2)[..., 1], 1 - grid[..., 1])
    e1 = pos[faces[:, 1]] - pos[faces[:, 0]]
    e2 = pos[faces[:, 2]] - pos[faces[:, 0]]
    assert (np.cross(e1, e2)[:, 2] > 0).all()  # counter-clockwise seen from above
    assert tile_copies(np.zeros((4, 4)), 80) == 1
    assert tile_copies(v_groove(16, slope=1.0), 80) == 3  # span 0.25: 2 x 0.25 x tan 80


def test_every_class_and_every_surface_field_is_accounted_for():
    assert MITSUBA_CLASSES == ALL_CLASSES
    named = {f for key in MAPPING for f in key.split("/")}
    fields = set(MicroSurface.__dataclass_fields__) - {"params"}
    assert fields <= named, fields - named  # a new MicroSurface field needs a MAPPING line


def test_spec_normal_map_is_the_shading_normal_without_slope_and_tilts_with_it():
    r = 16
    u, v = tile_coords(r)
    h = 0.05 * np.sin(2 * np.pi * u) * np.cos(2 * np.pi * v)
    surface = lambertian(h, 0.5)
    surface.spec_slope = np.zeros((r, r, 2), np.float32)
    np.testing.assert_allclose(_spec_normal_map(surface), np.broadcast_to([0.5, 0.5, 1.0],
                                                                          (r, r, 3)), atol=1e-12)
    flat = lambertian(np.zeros((r, r)), 0.5)
    flat.spec_slope = np.broadcast_to(np.float32([0.5, 0.0]), (r, r, 2)).copy()
    local = _spec_normal_map(flat) * 2 - 1  # on a flat plane the frame is (u, v, z)
    np.testing.assert_allclose(local, np.broadcast_to([-0.5, 0.0, 1.0] / np.sqrt(1.25),
                                                      (r, r, 3)), atol=1e-6)


@needs_mitsuba
def test_sheen_lobe_equals_our_renderers_on_a_flat_plane():
    r = 8
    plain = lambertian(np.zeros((r, r)), 0.0)
    sheen = lambertian(np.zeros((r, r)), 0.0)
    sheen.sheen_color = np.full((r, r, 3), 0.5, np.float32)
    sheen.sheen_rough = 0.4
    s = Sampling.from_degrees([0, 60, 75, 80, 60], [0, 0, 0, 180, 0], [30, 60, 75, 80, 0],
                              [0, 0, 0, 180, 0])
    # ours adds a Schlick specular lobe even at F0 = 0: compare the sheen's share only
    ours = (render_surface(sheen, s, noise_level=0.0)
            - render_surface(plain, s, noise_level=0.0)).mean(axis=(0, 1, 3))
    mine = render_surface_mitsuba(sheen, s, spp=4, max_depth=2).mean(axis=(0, 1, 3))
    assert ours[2] > 10 * ours[0] > 0  # a grazing lobe
    np.testing.assert_allclose(mine, ours, rtol=1e-3)


@needs_mitsuba
def test_spec_slope_moves_the_highlight_as_our_renderer_does():
    r = 8
    flat = lambertian(np.zeros((r, r)), 0.1)
    flat.spec_color = np.full((r, r, 3), 0.9, np.float32)
    flat.alpha_t = flat.alpha_b = np.full((r, r), 0.1, np.float32)
    flat.spec_slope = np.broadcast_to(np.float32([0.5, 0.0]), (r, r, 2)).copy()
    # n_spec ~ (-slope, 1) leans 26.6 deg towards -u: a light overhead mirrors to 53 deg,
    # phi 180
    s = Sampling.from_degrees([0, 0], [0, 0], [53.13, 53.13], [0, 180])
    ours = render_surface(flat, s, noise_level=0.0).mean(axis=(0, 1, 3))
    mine = render_surface_mitsuba(flat, s, spp=4).mean(axis=(0, 1, 3))
    assert ours[1] > 20 * ours[0] and mine[1] > 20 * mine[0]
    np.testing.assert_allclose(mine[1], ours[1], rtol=0.15)


@needs_mitsuba
def test_flat_white_lambertian_plane_reads_cos_over_pi():
    theta_l = np.array([0.0, 30.0, 60.0, 75.0])
    s = Sampling.from_degrees(theta_l, [0, 40, 100, 200], [0, 45, 10, 70], [0, 0, 90, 180])
    values = render_surface_mitsuba(lambertian(np.zeros((8, 8)), 1.0), s, spp=4)
    assert values.shape == (8, 8, 4, 3) and values.dtype == np.float32
    want = np.cos(np.radians(theta_l)) / np.pi
    np.testing.assert_allclose(values.mean(axis=(0, 1, 3)), want, rtol=0.02)


@needs_mitsuba
def test_v_groove_shadowing_agrees_with_our_renderer_and_bounces_add_light():
    r = 32
    theta = [0, 20, 40, 50, 60, 70, 60]
    s = Sampling.from_degrees(theta, [0] * 6 + [90], [0] * 7, [0] * 7)
    surface = lambertian(v_groove(r), 0.8)
    ours = render_surface(surface, s, noise_level=0.0)
    direct = render_surface_mitsuba(surface, s, spp=32, max_depth=2, seed=3)
    mean_ours, mean_mi = ours.mean(axis=(0, 1, 3)), direct.mean(axis=(0, 1, 3))
    np.testing.assert_allclose(mean_mi, mean_ours, rtol=0.05)
    shadowed_ours = (ours[..., 0] < 0.02).mean(axis=(0, 1))
    shadowed_mi = (direct[..., 0] < 0.02).mean(axis=(0, 1))
    assert shadowed_ours[4] > 0.3  # the walls do cast shadows at 50 deg and flatter
    np.testing.assert_allclose(shadowed_mi, shadowed_ours, atol=0.08)
    assert shadowed_mi[6] == 0.0  # light along the grooves: nothing in shadow
    bounced = render_surface_mitsuba(surface, s, spp=32, max_depth=4, seed=3)
    assert (bounced.mean(axis=(0, 1, 3)) > 1.1 * mean_mi).all()


@needs_mitsuba
def test_values_finite_non_negative_and_deterministic_for_a_seed():
    surface = generate_surface("leather", np.random.default_rng(5), 16)
    s = Sampling.sparse(6, seed=2)
    a = render_surface_mitsuba(surface, s, supersample=2, spp=4, seed=7)
    assert a.shape == (8, 8, 6, 3)
    assert np.isfinite(a).all() and (a >= 0).all() and a.mean() > 0.005
    b = render_surface_mitsuba(surface, s, supersample=2, spp=4, seed=7)
    assert a.tobytes() == b.tobytes()
    c = render_surface_mitsuba(surface, s, supersample=2, spp=4, seed=8)
    assert not np.array_equal(a, c)  # the Monte Carlo noise is kept, and seeded
    assert np.abs(a - c).mean() < 0.2 * a.mean()


@needs_mitsuba
def test_texel_orientation_matches_our_renderer():
    r = 16
    u, v = tile_coords(r)
    # asymmetric under u -> -u and v -> -v: red follows sin(2 pi u), green sin(2 pi v)
    albedo = np.stack([0.5 + 0.4 * np.sin(2 * np.pi * u), 0.5 + 0.4 * np.sin(2 * np.pi * v),
                       np.full_like(u, 0.5)], axis=-1)
    surface = lambertian(np.zeros((r, r)), albedo)
    s = Sampling.from_degrees([0, 40], [0, 30], [0, 50], [0, 120])
    ours = render_surface(surface, s, noise_level=0.0)
    mine = render_surface_mitsuba(surface, s, spp=16)
    scale = ours.max()
    # Mitsuba averages each texel's footprint (16 random points) of a bilinear texture,
    # ours reads the texel centre: 3.2 % of the peak at most, measured
    assert np.abs(mine - ours).max() < 0.05 * scale
    assert np.abs(mine - ours[:, ::-1]).max() > 0.3 * scale  # u mirrored: far off
    assert np.abs(mine - ours[::-1]).max() > 0.3 * scale  # v mirrored: far off
