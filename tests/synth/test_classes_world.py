"""Every material class (the Bonn 7 and the new ones): the registry, values, how the
classes differ from each other, and each new class's defining effect (HDR mirror
highlights, anisotropy, exact zeros, translucency, flakes).

Draws are the database's (material_seed of class and index), rendered at 16 texels
(32 x 32 grid, 2 x 2 supersampling) at a few designed (light, view) pairs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import numpy as np
import pytest

import unibtf.synth
from unibtf import Sampling
from unibtf.synth import ALL_CLASSES, CLASS_DESCRIPTIONS, CLASSES, MicroSurface, generate_surface
from unibtf.synth.heightfield import tile_coords
from unibtf.synth.material import material_seed
from unibtf.synth.render import render_surface

TEXELS = 16
SS = 2
INDICES = (1, 2, 3)

# (theta_light, phi_light, theta_view, phi_view) in degrees, and a name for each
PAIRS = {
    "head_on": (0, 0, 0, 0),          # light = view = normal: also the head-on mirror pair
    "mirror45": (45, 0, 45, 180),
    "mirror45_rot": (45, 90, 45, 270),
    "off45": (45, 0, 45, 150),         # 30 degrees off the mirror azimuth ...
    "off45_rot": (45, 90, 45, 240),    # ... and the same pair rotated by 90 degrees
    "graze_light": (75, 0, 0, 0),
    "graze_light_rot": (75, 90, 0, 0),
    "graze_view": (0, 0, 75, 0),
    "retro75": (75, 0, 75, 0),
    "light30": (30, 0, 0, 0),
    "mirror60": (60, 180, 60, 0),
    "mirror30": (30, 45, 30, 225),
    "generic": (60, 0, 30, 90),
    "near_spec": (45, 0, 20, 180),
    "off45b": (45, 0, 45, 210),
    "off45b_rot": (45, 90, 45, 300),
    "mirror75": (75, 0, 75, 180),
}
K = {name: i for i, name in enumerate(PAIRS)}


@pytest.fixture(scope="module")
def sampling() -> Sampling:
    return Sampling.from_degrees(*zip(*PAIRS.values()))


def _surface(material_class: str, index: int) -> MicroSurface:
    seed = material_seed(material_class, index)
    return generate_surface(material_class, np.random.default_rng(seed), TEXELS * SS)


def _render(surface: MicroSurface, sampling: Sampling, seed: int = 0, **kw) -> np.ndarray:
    return render_surface(surface, sampling, supersample=SS, noise_seed=seed, **kw)


@pytest.fixture(scope="module")
def draws(sampling) -> dict[tuple[str, int], np.ndarray]:
    """(class, index) -> (T, T, pairs, 3) values, for every class and INDICES."""
    return {(c, i): _render(_surface(c, i), sampling, material_seed(c, i))
            for c in ALL_CLASSES for i in INDICES}


def _mean(v: np.ndarray, pair: str) -> float:
    return float(v[:, :, K[pair]].mean())


# ---- registry -------------------------------------------------------------------------

def test_registry_keeps_the_bonn_seven_first_and_names_are_letters():
    assert CLASSES == ("wood", "wallpaper", "stone", "leather", "felt", "carpet", "fabric")
    assert ALL_CLASSES[:7] == CLASSES
    assert len(ALL_CLASSES) == len(set(ALL_CLASSES)) == 19
    assert {"metal", "brushed", "stamped", "plastic", "paint", "tiles", "rubber", "leaf",
            "paper", "velvet", "print", "rust"} == set(ALL_CLASSES[7:])
    assert all(c.isalpha() and c.islower() for c in ALL_CLASSES)
    assert list(CLASS_DESCRIPTIONS) == list(ALL_CLASSES)
    assert all(d and "\n" not in d for d in CLASS_DESCRIPTIONS.values())
    assert unibtf.synth.ALL_CLASSES is ALL_CLASSES


def test_unknown_class_is_a_clear_error():
    with pytest.raises(ValueError, match="'marble'.*velvet"):
        generate_surface("marble", np.random.default_rng(0), 8)


# ---- every class ----------------------------------------------------------------------

def test_every_class_renders_finite_non_negative_values(draws):
    for (c, i), v in draws.items():
        assert v.shape == (TEXELS, TEXELS, len(PAIRS), 3), (c, i)
        assert np.isfinite(v).all(), (c, i)
        assert v.min() >= 0.0, (c, i)
        assert _mean(v, "light30") > 1e-3, (c, i)  # not black


def _statistics(v: np.ndarray) -> dict[str, float]:
    """Physical signatures of one render (luminance; ratios, so the colour drops out)."""
    lum = v.mean(-1)  # (T, T, pairs)
    m = lum.mean(axis=(0, 1)) + 1e-6
    t = v.shape[0]
    blocks = v[:, :, K["light30"]].reshape(t // 2, 2, t // 2, 2, 3).mean(axis=(1, 3))
    ratio = lum[:, :, K["graze_light"]] / (lum[:, :, K["head_on"]] + 1e-6)
    return {
        # how far the mirror pair stands above an off-specular one (gloss, HDR)
        "specular_peak": math.log10(m[K["mirror45"]] / m[K["generic"]]),
        # mirror reflection growing towards grazing (dielectric Fresnel) or not (metal)
        "fresnel": math.log10(m[K["mirror75"]] / m[K["mirror30"]]),
        # back-scatter at grazing (sheen, retro-reflection of a pile)
        "sheen": math.log10(m[K["retro75"]] / m[K["light30"]]),
        # off-mirror lobe change when light and view rotate by 90 degrees
        "anisotropy": max(abs(math.log10(m[K["off45"]] / m[K["off45_rot"]])),
                          abs(math.log10(m[K["off45b"]] / m[K["off45b_rot"]]))),
        # relief: per-texel shading change when a grazing light turns by 90 degrees
        "relief": float(np.log((lum[:, :, K["graze_light"]] + 1e-4)
                               / (lum[:, :, K["graze_light_rot"]] + 1e-4)).std()),
        # shadow depth: darkest 5% of grazing-lit texels, relative to head-on lit
        "shadow": float(np.percentile(ratio, 5) / (np.median(ratio) + 1e-9)),
        # colour and brightness variation at a coarse scale (prints, rust, tiles, flakes)
        "coarse_variation": float((blocks.std(axis=(0, 1))
                                   / (blocks.mean(axis=(0, 1)) + 1e-9)).max()),
        # texels that are exactly black
        "zeros": float((v == 0).all(-1).mean()),
    }


def test_every_pair_of_classes_is_told_apart_by_a_physical_statistic(draws):
    """For every pair of classes, at least one statistic's range over the class's draws
    does not overlap the other's: no class is a re-coloured copy of another, even with
    each class's wide seeded variation."""
    stats = {key: _statistics(v) for key, v in draws.items()}
    names = list(next(iter(stats.values())))
    ranges = {c: {n: (min(stats[(c, i)][n] for i in INDICES),
                      max(stats[(c, i)][n] for i in INDICES)) for n in names}
              for c in ALL_CLASSES}
    alike = []
    for a, b in itertools.combinations(ALL_CLASSES, 2):
        if not any(ranges[a][n][1] < ranges[b][n][0] or ranges[b][n][1] < ranges[a][n][0]
                   for n in names):
            alike.append((a, b))
    assert not alike, f"classes no statistic tells apart: {alike}"


def test_two_draws_of_a_class_differ(draws):
    for c in ALL_CLASSES:
        a, b = draws[(c, 1)], draws[(c, 2)]
        rel = np.abs(a - b).mean() / (0.5 * (a.mean() + b.mean()))
        assert rel > 0.05, (c, rel)


def test_same_seed_gives_the_same_bytes():
    s = Sampling.sparse(16, 3)
    for c in ALL_CLASSES[7:]:
        v1 = _render(generate_surface(c, np.random.default_rng(5), 16), s, 5)
        v2 = _render(generate_surface(c, np.random.default_rng(5), 16), s, 5)
        assert v1.tobytes() == v2.tobytes(), c


def test_a_seed_is_the_same_material_at_every_resolution():
    """All draws happen before the grid: the parameters do not depend on R (and they are
    plain JSON for the metadata)."""
    for c in ALL_CLASSES[7:]:
        a = generate_surface(c, np.random.default_rng(9), 16).params
        b = generate_surface(c, np.random.default_rng(9), 48).params
        assert a == b, c
        assert json.loads(json.dumps(a)) == a, c


# ---- each new class's defining effect ---------------------------------------------------

def test_polished_metal_has_hdr_highlights_at_its_mirror_pairs(draws):
    for i in INDICES:
        v = draws[("metal", i)]
        for pair in ("head_on", "mirror30", "mirror45", "mirror60", "mirror75"):
            assert _mean(v, pair) > 10.0, (i, pair, _mean(v, pair))
        assert v[:, :, K["head_on"]].max() > 100.0  # peaks of hundreds
        assert _mean(v, "generic") < 0.05  # and almost nothing off the mirror: no diffuse


def test_brushed_metal_is_anisotropic_and_polished_metal_is_not(draws):
    for i in INDICES:
        s_brushed = _statistics(draws[("brushed", i)])["anisotropy"]
        s_metal = _statistics(draws[("metal", i)])["anisotropy"]
        assert s_brushed > math.log10(2.0), (i, s_brushed)  # > 2x under a 90 degree turn
        assert s_metal < 0.02, (i, s_metal)


def test_velvet_holds_exact_zeros_in_full_shadow_only(draws):
    for i in INDICES:
        v = draws[("velvet", i)]
        black = (v == 0).all(-1)  # (T, T, pairs)
        assert black[:, :, K["graze_light"]].mean() > 0.02, i  # grazing light: black gaps
        assert not black[:, :, K["head_on"]].any(), i  # lit from the view: nothing is black
        assert (v[:, :, K["graze_light"]] > 0).mean() > 0.5, i  # the tufts stay lit
    # the Bonn carpet, a deep pile too, has interreflection everywhere: no exact zero
    assert not any((draws[("carpet", i)] == 0).all(-1).any() for i in INDICES)


def test_zeros_survive_the_sensor_noise():
    """A fully shadowed point reads 0.0 at any noise level (the noise is multiplicative)."""
    surf = _surface("velvet", 1)
    s = Sampling.from_degrees([75], [0], [0], [0])
    quiet = _render(surf, s, noise_level=0.0)
    noisy = _render(surf, s, noise_level=0.05)
    assert ((quiet == 0) == (noisy == 0)).all()
    assert (quiet == 0).mean() > 0.02


def _plateau(r: int):
    """A flat-topped disc of height 0.06 at the tile centre on flat ground."""
    u, v = tile_coords(r)
    top = np.hypot(u - 0.5, v - 0.5) < 0.15
    return np.where(top, 0.06, 0.0), top


def test_translucency_lights_the_shadow_by_its_stated_amount():
    """Behind a plateau under a 60-degree light, opaque ground is black (no bounce, no
    subsurface) and translucent ground reads translucency * cos(60) / pi."""
    r = 48
    h, top = _plateau(r)
    base = dict(height=(h - h.mean()).astype(np.float32),
                albedo=np.full((r, r, 3), 0.5, np.float32),
                spec_color=np.full((r, r, 3), 0.04, np.float32),
                alpha_t=np.full((r, r), 0.5, np.float32), alpha_b=np.full((r, r), 0.5, np.float32),
                bounce=0.0)
    tr = np.array([0.3, 0.2, 0.1], np.float32)
    opaque = MicroSurface(**base)
    sheet = MicroSurface(**base, translucency=np.broadcast_to(tr, (r, r, 3)).copy())
    s = Sampling.from_degrees([60], [0], [0], [0])  # light from +u, view straight down
    vo = render_surface(opaque, s, noise_level=0.0)[:, :, 0]
    vt = render_surface(sheet, s, noise_level=0.0)[:, :, 0]
    # ground just on the -u side of the disc is in its shadow
    u, v = tile_coords(r)
    shadowed = (~top) & (np.abs(v - 0.5) < 0.05) & (u > 0.27) & (u < 0.33)
    assert shadowed.sum() >= 6
    assert (vo[shadowed] == 0).all()
    expected = np.broadcast_to(tr * 0.5 / math.pi, vt[shadowed].shape)
    np.testing.assert_allclose(vt[shadowed], expected, rtol=1e-5)


@pytest.mark.parametrize("material_class", ["leaf", "paper"])
def test_thin_sheets_glow_in_shadow(material_class):
    """Each leaf and paper draw, given a plateau to cast a shadow: its shadowed ground
    still reads a tenth or more of its lit ground (the light through the sheet), less
    than the lit ground, and at least twice what the same surface made opaque reads."""
    r = TEXELS * SS
    h, top = _plateau(r)
    u, v = tile_coords(r)
    shadowed = (~top) & (np.abs(v - 0.5) < 0.05) & (u > 0.27) & (u < 0.33)
    sunlit = (~top) & (np.abs(v - 0.5) < 0.05) & (u > 0.68) & (u < 0.8)
    s = Sampling.from_degrees([60], [0], [0], [0])
    for i in INDICES:
        surf = dataclasses.replace(_surface(material_class, i),
                                   height=(h - h.mean()).astype(np.float32))
        assert surf.translucency is not None
        glow = render_surface(surf, s, noise_level=0.0)[:, :, 0].mean(-1)
        opaque = render_surface(dataclasses.replace(surf, translucency=None), s,
                                noise_level=0.0)[:, :, 0].mean(-1)
        ratio = glow[shadowed].mean() / glow[sunlit].mean()
        assert ratio > 0.1, (i, ratio)
        assert glow[shadowed].mean() > 2.0 * opaque[shadowed].mean(), i
        assert ratio < 1.0, (i, ratio)  # the glow does not outshine direct light


def test_paint_flakes_sparkle_and_plastic_does_not(draws):
    """Near the mirror direction single flakes catch the light: the brightest texel
    stands far above the mean in car paint, not in smooth plastic."""
    for i in INDICES:
        paint = draws[("paint", i)][:, :, K["near_spec"]].mean(-1)
        plastic = draws[("plastic", i)][:, :, K["near_spec"]].mean(-1)
        assert paint.max() > 3.0 * paint.mean(), i
        assert plastic.max() < 1.5 * plastic.mean(), i


def test_spec_slope_moves_the_highlight_and_nothing_else():
    """A uniform flake tilt of slope 0.3 along +u moves the head-on mirror highlight to a
    light tilted by the same amount; with no specular lobe the tilt changes nothing."""
    r = 16
    zero = np.zeros((r, r), np.float32)
    kw = dict(height=zero, albedo=np.full((r, r, 3), 0.3, np.float32),
              spec_color=np.full((r, r, 3), 0.9, np.float32),
              alpha_t=np.full((r, r), 0.05, np.float32), alpha_b=np.full((r, r), 0.05, np.float32),
              bounce=0.0)
    slope = np.zeros((r, r, 2), np.float32)
    slope[..., 0] = 0.3  # dh/du = 0.3: the spec normal tilts towards -u
    theta = math.degrees(2 * math.atan(0.3))  # mirror of the head-on view about it
    s = Sampling.from_degrees([0, theta], [0, 180], [0, 0], [0, 0])
    plain = render_surface(MicroSurface(**kw), s, noise_level=0.0).mean(axis=(0, 1, 3))
    tilted = render_surface(MicroSurface(**kw, spec_slope=slope), s,
                            noise_level=0.0).mean(axis=(0, 1, 3))
    assert plain[0] > 50 * plain[1]
    assert tilted[1] > 50 * tilted[0]
    kw["spec_color"] = np.zeros((r, r, 3), np.float32)
    a = render_surface(MicroSurface(**kw), s, noise_level=0.0)
    b = render_surface(MicroSurface(**kw, spec_slope=slope), s, noise_level=0.0)
    np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)  # only Schlick's grazing term


def test_bounce_map_scales_the_interreflection_only():
    r = 32
    h, _ = _plateau(r)
    kw = dict(height=(h - h.mean()).astype(np.float32), albedo=np.full((r, r, 3), 0.8, np.float32),
              spec_color=np.full((r, r, 3), 0.04, np.float32),
              alpha_t=np.full((r, r), 0.5, np.float32), alpha_b=np.full((r, r), 0.5, np.float32),
              bounce=1.0)
    s = Sampling.from_degrees([0, 60], [0, 0], [0, 0], [0, 0])
    full = render_surface(MicroSurface(**kw), s, noise_level=0.0)
    ones = render_surface(MicroSurface(**kw, bounce_map=np.ones((r, r), np.float32)), s,
                          noise_level=0.0)
    none = render_surface(MicroSurface(**kw, bounce_map=np.zeros((r, r), np.float32)), s,
                          noise_level=0.0)
    off = render_surface(dataclasses.replace(MicroSurface(**kw), bounce=0.0), s, noise_level=0.0)
    np.testing.assert_array_equal(full, ones)
    np.testing.assert_array_equal(none, off)
    assert (full - off).max() > 1e-3  # the plateau's foot does receive a bounce
