"""The classes beyond Bonn's seven: metals, plastics, paint, tiles, rubber, thin sheets,
velvet and mixtures, each a seeded `MicroSurface` generator.

Same contract as `unibtf.synth.classes` (which registers these in `ALL_CLASSES`): a
generator takes a random generator and a grid resolution R, draws everything it needs
before and independently of R, and evaluates its patterns on continuous, periodic tile
coordinates, so one seed gives the same material at every resolution.

- metal: polished conductor (silver, gold, copper, chrome, ...), F0 colours near 1,
  roughness down to 0.006: mirror highlights of hundreds;
- brushed: a conductor with fine grooves along one direction and anisotropic GGX
  (smooth along the grooves, rough across);
- stamped: a conductor with a pressed or engraved relief (tread plate, dimples, engraved
  lines, hammered);
- plastic: saturated diffuse colour under one glossy dielectric lobe, smooth or with a
  moulded grain;
- paint: car paint, a pigment with metallic flakes (their own tilted normals,
  `MicroSurface.spec_slope`) under a sharp clear coat with orange peel;
- tiles: glazed ceramic tiles (square, brick or basket bond) in recessed rough grout;
- rubber: dark, rough, faintly sheeny, with a stipple, ribs or a fine grain;
- leaf: foliage, a vein network on a waxy blade, thin and translucent (light through the
  leaf lights its shadowed parts, `MicroSurface.translucency`);
- paper: thin fibrous sheets (white, tinted, kraft; sometimes laid lines or crumpled),
  translucent;
- velvet: a dense deep pile with strong masking and sheen; the backing between tufts
  gets no interreflection (`MicroSurface.bounce_map` 0), so fully shadowed points
  render exact 0.0;
- print: a printed motif (dots, stripes, checks, blobs) in one to three inks on a woven
  fabric (the `fabric` class's weave);
- rust: patches of rough, crusty rust on a (sometimes brushed) metal.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from .classes import _colour, _fabric, _fibre_field, _full, _hsv, _mix, _srgb_to_linear
from .heightfield import fbm, smoothstep, streak_noise, tile_coords, value_noise, worley
from .surface import MicroSurface

__all__ = ["NEW_CLASSES", "NEW_GENERATORS", "NEW_DESCRIPTIONS"]

# F0 of common conductors (linear RGB, normal incidence)
_METALS: dict[str, tuple[float, float, float]] = {
    "silver": (0.97, 0.96, 0.91),
    "aluminium": (0.91, 0.92, 0.92),
    "gold": (1.0, 0.78, 0.34),
    "copper": (0.96, 0.64, 0.54),
    "brass": (0.91, 0.78, 0.42),
    "chrome": (0.55, 0.56, 0.55),
    "steel": (0.56, 0.57, 0.58),
    "titanium": (0.54, 0.50, 0.45),
    "nickel": (0.66, 0.61, 0.53),
}

# the directions a periodic streak pattern may take (integer lattice directions)
_DIRECTIONS = ((1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2))


def _make(height, albedo, f0, alpha_t, alpha_b=None, alpha_min: float = 0.005,
          **kw) -> MicroSurface:
    """Like `classes._finish` (float32, centred heights, clipped albedo), with a lower
    roughness floor (polished metal) and F0 clipped to [0, 1]."""
    f32 = np.float32
    r = height.shape[0]
    spec = np.broadcast_to(np.asarray(f0, float), (r, r, 3)) if np.ndim(f0) < 3 else f0
    a_t = np.broadcast_to(np.asarray(alpha_t, float), (r, r))
    a_b = a_t if alpha_b is None else np.broadcast_to(np.asarray(alpha_b, float), (r, r))
    conv = {k: (v.astype(f32) if isinstance(v, np.ndarray) else v) for k, v in kw.items()}
    return MicroSurface(
        height=(height - height.mean()).astype(f32),
        albedo=np.clip(albedo, 0.0, 0.95).astype(f32),
        spec_color=np.ascontiguousarray(np.clip(spec, 0.0, 1.0), dtype=f32),
        alpha_t=np.clip(a_t, alpha_min, 1.0).astype(f32),
        alpha_b=np.clip(a_b, alpha_min, 1.0).astype(f32),
        **conv,
    )


def _metal_f0(rng: np.random.Generator, names=tuple(_METALS)) -> tuple[str, np.ndarray]:
    """A conductor's name and its F0, tinted and dimmed a little per draw."""
    name = str(rng.choice(list(names)))
    f0 = np.array(_METALS[name]) * rng.uniform(0.9, 1.02) * (1 + rng.uniform(-0.04, 0.04, 3))
    return name, np.clip(f0, 0.0, 1.0)


def _metal(rng: np.random.Generator, r: int) -> MicroSurface:
    metal, f0 = _metal_f0(rng)
    p = {
        "metal": metal,
        "alpha": float(np.exp(rng.uniform(math.log(0.006), math.log(0.05)))),
        "wave": float(rng.uniform(0.0002, 0.0015)),
        "wave_freq": int(rng.integers(2, 6)),
        "smudge": float(rng.uniform(0.0, 0.8)),
        "polish_marks": float(rng.uniform(0.0, 0.0004)),
    }
    p["f0_rgb"] = f0.round(4).tolist()
    u, v = tile_coords(r)
    wave = fbm(u, v, p["wave_freq"], 3, rng)
    marks = streak_noise(u, v, _DIRECTIONS[int(rng.integers(len(_DIRECTIONS)))], 2, 64, rng)
    smudge = np.clip(fbm(u, v, 3, 3, rng) + 0.2, 0.0, 1.0) * p["smudge"]
    height = p["wave"] * wave + p["polish_marks"] * marks
    alpha = p["alpha"] * (1 + 3 * smudge)  # fingerprints and haze: rougher patches
    albedo = np.zeros((r, r, 3)) + 0.01 * smudge[..., None]
    spec = f0[None, None] * (1 - 0.15 * smudge[..., None])
    return _make(height, albedo, spec, alpha, bounce=0.3, metallic=True, params=p)


def _brushed(rng: np.random.Generator, r: int) -> MicroSurface:
    metal, f0 = _metal_f0(rng, ("aluminium", "steel", "silver", "titanium", "brass", "copper",
                                "nickel", "gold"))
    d = _DIRECTIONS[int(rng.integers(len(_DIRECTIONS)))]
    p = {
        "metal": metal,
        "direction": list(d),
        "alpha_along": float(rng.uniform(0.02, 0.08)),
        "alpha_across": float(rng.uniform(0.15, 0.45)),
        "groove_depth": float(rng.uniform(0.0005, 0.002)),
        "groove_freq": int(rng.choice([48, 64, 96, 128])),
        "circular_jitter": float(rng.uniform(0.0, 0.15)),
    }
    p["f0_rgb"] = f0.round(4).tolist()
    u, v = tile_coords(r)
    grooves = streak_noise(u, v, d, 2, p["groove_freq"], rng)
    coarse = streak_noise(u, v, d, 1, p["groove_freq"] // 8, rng)
    height = p["groove_depth"] * (0.7 * grooves + 0.3 * coarse)
    angle = math.atan2(d[1], d[0]) + p["circular_jitter"] * value_noise(u, v, 2, 2, rng)
    tone = 1 + 0.05 * coarse
    spec = f0[None, None] * tone[..., None]
    albedo = np.full((r, r, 3), 0.005)
    return _make(height, albedo, spec, _full(r, p["alpha_along"]), _full(r, p["alpha_across"]),
                 tangent_angle=angle, bounce=0.3, metallic=True, params=p)


def _stamped(rng: np.random.Generator, r: int) -> MicroSurface:
    metal, f0 = _metal_f0(rng)
    p = {
        "metal": metal,
        "relief": str(rng.choice(["treadplate", "dimples", "engraved", "hammered"])),
        "repeat": int(rng.integers(3, 9)),
        "depth": float(rng.uniform(0.006, 0.02)),
        "alpha": float(rng.uniform(0.05, 0.3)),
        "wear": float(rng.uniform(0.0, 0.6)),
    }
    p["f0_rgb"] = f0.round(4).tolist()
    u, v = tile_coords(r)
    k = p["repeat"]
    if p["relief"] == "treadplate":  # raised bars in alternating orientations
        x, y = np.mod(k * u, 1.0) - 0.5, np.mod(k * v, 1.0) - 0.5
        flip = (np.floor(k * u) + np.floor(k * v)) % 2 == 0
        along = np.where(flip, x + y, x - y) / math.sqrt(2)
        across = np.where(flip, x - y, x + y) / math.sqrt(2)
        relief = ((1 - smoothstep(0.28, 0.36, np.abs(along)))
                  * (1 - smoothstep(0.05, 0.1, np.abs(across))))
    elif p["relief"] == "dimples":  # pressed round dimples on a grid
        d = np.hypot(np.mod(k * u, 1.0) - 0.5, np.mod(k * v, 1.0) - 0.5)
        relief = -(1 - smoothstep(0.15, 0.35, d)) ** 1.5
    elif p["relief"] == "engraved":  # engraved guilloche-like grooves
        a, b = rng.integers(1, 4, size=2)
        phase = 2 * math.pi * (k * u + 0.5 * np.sin(2 * math.pi * (a * v + b * u)))
        relief = -smoothstep(0.7, 0.95, np.cos(phase))
    else:  # hammered: overlapping shallow dents
        f1, _, _ = worley(u, v, k + 2, rng)
        relief = -(1 - np.clip(f1, 0, 1)) ** 2
    fine = fbm(u, v, 32, 2, rng)
    height = p["depth"] * relief + 0.0005 * fine
    wear = np.clip(relief - relief.mean(), 0, None) * p["wear"] / max(float(np.ptp(relief)), 1e-6)
    alpha = p["alpha"] * (1 - 0.6 * wear) * (1 + 0.2 * fine)
    albedo = np.zeros((r, r, 3)) + 0.01
    return _make(height, albedo, f0[None, None] * np.ones((r, r, 1)), alpha, bounce=0.3,
                 metallic=True, params=p)


def _plastic(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "alpha": float(np.exp(rng.uniform(math.log(0.04), math.log(0.35)))),
        "f0": float(rng.uniform(0.035, 0.06)),
        "grain": str(rng.choice(["smooth", "stipple", "grain", "ribs"])),
        "grain_depth": float(rng.uniform(0.0005, 0.004)),
        "grain_freq": int(rng.integers(16, 48)),
        "sss_weight": float(rng.uniform(0.0, 0.5)),
    }
    col = _colour(rng, (0.0, 1.0), (0.5, 1.0), (0.3, 0.95)) if rng.random() < 0.8 else \
        _colour(rng, (0.0, 1.0), (0.0, 0.1), (0.1, 0.95))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    f = p["grain_freq"]
    if p["grain"] == "smooth":
        tex = 0.1 * fbm(u, v, 4, 2, rng)
    elif p["grain"] == "stipple":
        tex = smoothstep(0.2, 0.7, value_noise(u, v, f, f, rng))
    elif p["grain"] == "grain":
        f1, f2, _ = worley(u, v, f // 2, rng)
        tex = smoothstep(0.0, 0.3, f2 - f1)
    else:
        d = _DIRECTIONS[int(rng.integers(2))]
        tex = 0.5 + 0.5 * np.cos(2 * math.pi * (f // 3) * (d[0] * u + d[1] * v))
    height = p["grain_depth"] * tex
    albedo = col[None, None] * (1 + 0.03 * fbm(u, v, 8, 2, rng))[..., None]
    return _make(height, albedo, p["f0"], _full(r, p["alpha"]), alpha_min=0.02,
                 sss_weight=p["sss_weight"], sss_radius_px=r / 64, bounce=0.8, params=p)


def _paint(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "flake_cells": int(rng.integers(40, 120)),
        "flake_density": float(rng.uniform(0.3, 0.9)),
        "flake_tilt": float(rng.uniform(0.08, 0.35)),
        "flake_alpha": float(rng.uniform(0.03, 0.12)),
        "coat_alpha": float(rng.uniform(0.015, 0.05)),
        "orange_peel": float(rng.uniform(0.0002, 0.0012)),
        "pearl": bool(rng.random() < 0.25),
    }
    pigment = _colour(rng, (0.0, 1.0), (0.3, 1.0), (0.1, 0.7))
    if p["pearl"]:  # interference flakes: a hue shifted from the pigment
        flake = _srgb_to_linear(_hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.7), 0.95))
    else:
        tint = pigment / max(float(pigment.max()), 1e-3)
        flake = np.clip(0.6 * tint + 0.4 * rng.uniform(0.6, 1.0), 0, 1)
    p["pigment_rgb"] = pigment.round(4).tolist()
    p["flake_rgb"] = flake.round(4).tolist()
    u, v = tile_coords(r)
    k = p["flake_cells"]
    _, _, cell = worley(u, v, k, rng, jitter=0.9)
    slopes = rng.normal(0.0, p["flake_tilt"], size=(k * k, 2))
    present = rng.random(k * k) < p["flake_density"]
    is_flake = present[cell]
    slope = np.where(is_flake[..., None], slopes[cell], 0.0)
    peel = fbm(u, v, 8, 3, rng)
    height = p["orange_peel"] * peel
    albedo = pigment[None, None] * np.where(is_flake, 0.5, 1.0)[..., None]
    f0 = np.where(is_flake[..., None], flake[None, None], 0.04)
    alpha = np.where(is_flake, p["flake_alpha"], 0.35)
    return _make(height, albedo, f0, alpha, alpha_min=0.02, spec_slope=slope,
                 coat_weight=_full(r, 1.0), coat_alpha=p["coat_alpha"],
                 coat_smoothing_px=max(0.5, r / 64), bounce=0.5, params=p)


def _tiles(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "bond": str(rng.choice(["grid", "brick", "basket"])),
        "count": int(rng.integers(2, 7)),
        "grout_width": float(rng.uniform(0.03, 0.1)),
        "grout_depth": float(rng.uniform(0.005, 0.02)),
        "bevel": float(rng.uniform(0.02, 0.08)),
        "glaze_alpha": float(rng.uniform(0.02, 0.1)),
        "glaze_weight": float(rng.uniform(0.6, 1.0)),
        "tile_variation": float(rng.uniform(0.0, 0.25)),
        "crackle": bool(rng.random() < 0.25),
    }
    tile_c = _colour(rng, (0.0, 1.0), (0.0, 0.8), (0.3, 0.95))
    grout_c = _colour(rng, (0.05, 0.15), (0.0, 0.2), (0.3, 0.8))
    p["tile_rgb"] = tile_c.round(4).tolist()
    p["grout_rgb"] = grout_c.round(4).tolist()
    u, v = tile_coords(r)
    k = p["count"]
    x, y = k * u, k * v
    if p["bond"] == "brick":
        x = x + 0.5 * (np.floor(y) % 2)
    iu, iv = np.floor(x), np.floor(y)
    fx, fy = x - iu, y - iv
    if p["bond"] == "basket":  # each square split in two, alternating orientation
        horizontal = (iu + iv) % 2 == 0
        split = np.where(horizontal, fy, fx)
        half = split >= 0.5
        fsplit = np.where(half, split - 0.5, split) * 2
        fx = np.where(horizontal, fx, fsplit)
        fy = np.where(horizontal, fsplit, fy)
        iu = iu * 2 + half
    edge = np.minimum(np.minimum(fx, 1 - fx), np.minimum(fy, 1 - fy))  # in tile-size units
    g = p["grout_width"] / 2
    tile_mask = smoothstep(g, g + p["bevel"], edge)
    tone = rng.uniform(-1, 1, size=(4 * k, 4 * k))
    t_id = tone[np.mod(iv.astype(int), 4 * k), np.mod(iu.astype(int), 4 * k)]
    glaze_wave = fbm(u, v, 2 * k, 2, rng)
    grout_tex = fbm(u, v, 32, 2, rng)
    height = p["grout_depth"] * (tile_mask - 1) + 0.0008 * glaze_wave * tile_mask \
        + 0.001 * grout_tex * (1 - tile_mask)
    colour = tile_c[None, None] * (1 + p["tile_variation"] * t_id)[..., None]
    if p["crackle"]:
        f1, f2, _ = worley(u, v, 6 * k, rng)
        colour = colour * (1 - 0.5 * (1 - smoothstep(0.0, 0.06, f2 - f1)))[..., None]
    grout = grout_c[None, None] * (1 - 0.3 * grout_tex)[..., None]
    albedo = colour * tile_mask[..., None] + grout * (1 - tile_mask)[..., None]
    return _make(height, albedo, 0.04, 0.3 * tile_mask + 0.9 * (1 - tile_mask), alpha_min=0.02,
                 coat_weight=p["glaze_weight"] * tile_mask, coat_alpha=p["glaze_alpha"],
                 coat_smoothing_px=max(0.5, r / 96), sss_weight=0.15, sss_radius_px=r / 96,
                 bounce=0.8, params=p)


def _rubber(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "texture": str(rng.choice(["stipple", "ribs", "grain", "studs"])),
        "freq": int(rng.integers(6, 30)),
        "depth": float(rng.uniform(0.002, 0.012)),
        "alpha": float(rng.uniform(0.45, 0.9)),
        "sheen": float(rng.uniform(0.03, 0.15)),
        "sheen_rough": float(rng.uniform(0.5, 0.9)),
    }
    col = _colour(rng, (0.0, 1.0), (0.0, 0.15), (0.06, 0.25)) if rng.random() < 0.7 else \
        _colour(rng, (0.0, 1.0), (0.4, 0.9), (0.15, 0.4))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    f = p["freq"]
    if p["texture"] == "stipple":
        tex = smoothstep(0.0, 0.8, value_noise(u, v, 2 * f, 2 * f, rng))
    elif p["texture"] == "ribs":
        d = _DIRECTIONS[int(rng.integers(4))]
        tex = smoothstep(-0.3, 0.3, np.cos(2 * math.pi * f * (d[0] * u + d[1] * v)))
    elif p["texture"] == "grain":
        tex = 0.5 + 0.5 * fbm(u, v, f, 3, rng)
    else:
        kk = max(3, f // 3)
        dd = np.hypot(np.mod(kk * u, 1.0) - 0.5, np.mod(kk * v, 1.0) - 0.5)
        tex = 1 - smoothstep(0.2, 0.3, dd)
    fine = fbm(u, v, 48, 2, rng)
    height = p["depth"] * tex + 0.0004 * fine
    albedo = col[None, None] * (1 + 0.1 * fine)[..., None]
    sheen = np.broadcast_to(np.full(3, p["sheen"]), (r, r, 3)).copy()
    return _make(height, albedo, 0.04, _full(r, p["alpha"]) * (1 + 0.1 * fine), alpha_min=0.02,
                 sheen_color=sheen, sheen_rough=p["sheen_rough"], bounce=0.8, params=p)


def _leaf(rng: np.random.Generator, r: int) -> MicroSurface:
    autumn = bool(rng.random() < 0.2)
    p = {
        "autumn": autumn,
        "areoles": int(rng.integers(3, 8)),
        "vein_width": float(rng.uniform(0.03, 0.09)),
        "vein_height": float(rng.uniform(0.003, 0.01)),
        "undulation": float(rng.uniform(0.015, 0.05)),
        "pucker": float(rng.uniform(0.3, 1.0)),
        "midribs": int(rng.integers(1, 3)),
        "alpha": float(rng.uniform(0.15, 0.45)),
        "wax": float(rng.uniform(0.0, 0.6)),
        "translucency": float(rng.uniform(0.6, 1.2)),
        "sss_weight": float(rng.uniform(0.3, 0.6)),
    }
    hue = (0.0, 0.12) if autumn else (0.17, 0.36)
    blade = _colour(rng, hue, (0.5, 0.95), (0.2, 0.6))
    vein_c = np.clip(blade * rng.uniform(1.1, 1.6) + 0.02 * rng.uniform(0, 1, 3), 0, 1)
    # a leaf transmits about as much as it reflects, a little yellower
    through = np.clip(blade * np.array([1.15, 1.05, 0.6]), 0, 1)
    p["blade_rgb"] = blade.round(4).tolist()
    u, v = tile_coords(r)
    f1, f2, _ = worley(u, v, p["areoles"], rng)
    minor = 1 - smoothstep(0.0, p["vein_width"] * p["areoles"] * 0.5, f2 - f1)
    d = _DIRECTIONS[int(rng.integers(len(_DIRECTIONS)))]
    along = (d[0] * u + d[1] * v) * p["midribs"]
    major = 1 - smoothstep(0.0, p["vein_width"], np.abs(np.mod(along, 1.0) - 0.5) * 2 / 2)
    veins = np.maximum(0.5 * minor, major)
    bulge = smoothstep(0.0, 0.5, f2 - f1)
    cells = fbm(u, v, 24, 2, rng)
    wave = fbm(u, v, 2, 2, rng)  # the blade is not flat: it bulges and curls
    height = p["vein_height"] * (veins + p["pucker"] * bulge) + 0.0003 * cells \
        + p["undulation"] * wave
    albedo = _mix(blade, vein_c, veins) * (1 + 0.08 * cells)[..., None]
    trans = p["translucency"] * through[None, None] * (1 - 0.6 * veins)[..., None]
    coat = p["wax"] * (1 - 0.5 * veins) if p["wax"] > 0.2 else None
    return _make(height, albedo, 0.04, _full(r, p["alpha"]), alpha_min=0.02,
                 translucency=trans, coat_weight=coat, coat_alpha=0.15,
                 coat_smoothing_px=max(0.5, r / 64), sss_weight=p["sss_weight"],
                 sss_radius_px=r / 48, bounce=0.6, params=p)


def _paper(rng: np.random.Generator, r: int) -> MicroSurface:
    kind = str(rng.choice(["white", "tinted", "kraft", "newsprint"]))
    p = {
        "kind": kind,
        "fibre_layers": int(rng.integers(4, 8)),
        "fibre_freq": int(rng.integers(24, 64)),
        "fibre_depth": float(rng.uniform(0.0005, 0.002)),
        "crumple": float(rng.uniform(0.01, 0.05)) if rng.random() < 0.6 else 0.0,
        "sag": float(rng.uniform(0.003, 0.015)),
        "laid": bool(rng.random() < 0.3),
        "alpha": float(rng.uniform(0.55, 0.9)),
        "translucency": float(rng.uniform(0.1, 0.3)),
        "sss_weight": float(rng.uniform(0.4, 0.7)),
    }
    if kind == "white":
        col = _colour(rng, (0.1, 0.6), (0.0, 0.06), (0.88, 0.97))
    elif kind == "tinted":
        col = _colour(rng, (0.0, 1.0), (0.15, 0.5), (0.6, 0.92))
    elif kind == "kraft":
        col = _colour(rng, (0.06, 0.1), (0.4, 0.6), (0.45, 0.7))
    else:
        col = _colour(rng, (0.1, 0.15), (0.05, 0.15), (0.7, 0.85))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    fib, _ = _fibre_field(u, v, rng, p["fibre_layers"], 3, p["fibre_freq"])
    crumple = 1 - 2 * np.abs(fbm(u, v, 2, 4, rng, gain=0.6))  # ridged: creases and folds
    sag = fbm(u, v, 1, 2, rng)
    height = p["fibre_depth"] * fib + p["crumple"] * crumple + p["sag"] * sag
    albedo = col[None, None] * (0.92 + 0.08 * fib)[..., None]
    thick = np.ones((r, r))
    if p["laid"]:  # laid lines: thinner lines let more light through
        lines = 1 - smoothstep(0.0, 0.15, np.abs(np.mod(int(rng.integers(12, 30)) * v, 1.0) - 0.5))
        thick = 1 - 0.3 * lines
    trans = p["translucency"] * col[None, None] / thick[..., None] * (1 - 0.2 * fib)[..., None]
    return _make(height, albedo, 0.035, _full(r, p["alpha"]), alpha_min=0.02,
                 translucency=np.clip(trans, 0.0, 0.6), sss_weight=p["sss_weight"],
                 sss_radius_px=r / 40, bounce=0.8, params=p)


def _velvet(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "tufts": int(rng.integers(4, 8)),
        "pile": float(rng.uniform(0.08, 0.16)),
        "tuft_radius": float(rng.uniform(0.28, 0.38)),
        "lean": float(rng.uniform(0.0, 0.3)),
        "sheen": float(rng.uniform(0.4, 1.0)),
        "sheen_rough": float(rng.uniform(0.2, 0.4)),
        "crush": float(rng.uniform(0.0, 0.4)),
    }
    col = _colour(rng, (0.0, 1.0), (0.5, 1.0), (0.25, 0.75))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    k = p["tufts"]
    jitter = rng.uniform(-0.1, 0.1, size=(k, k, 2))
    lean_dir = rng.uniform(0, 2 * math.pi)
    x, y = u * k, v * k
    cx, cy = np.floor(x).astype(int), np.floor(y).astype(int)
    best = np.full(x.shape, np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            nx, ny = cx + dx, cy + dy
            jx, jy = np.mod(nx, k), np.mod(ny, k)
            ox = nx + 0.5 + jitter[jy, jx, 0] + p["lean"] * 0.2 * math.cos(lean_dir)
            oy = ny + 0.5 + jitter[jy, jx, 1] + p["lean"] * 0.2 * math.sin(lean_dir)
            best = np.minimum(best, np.hypot(ox - x, oy - y))
    prof = np.clip(1 - (best / p["tuft_radius"]) ** 4, 0, 1) ** 0.25  # steep-walled tufts
    crush = smoothstep(0.2, 0.8, fbm(u, v, 2, 2, rng) + 0.5) * p["crush"]
    fib, _ = _fibre_field(u, v, rng, 3, 2, 10 * k)
    height = p["pile"] * prof * (0.9 + 0.1 * fib) * (1 - 0.5 * crush)
    depth = prof  # 0 at the backing, 1 at the tips
    albedo = col[None, None] * (0.15 + 0.85 * depth[..., None]) * (0.85 + 0.15 * fib[..., None])
    sheen = np.clip(col * 0.6 + 0.4, 0, 1)[None, None] * (p["sheen"] * depth)[..., None]
    reach = np.clip((depth - 0.35) / 0.65, 0.0, 1.0)  # no interreflection at the backing
    return _make(height, albedo, 0.03, _full(r, 0.8), alpha_min=0.02, sheen_color=sheen,
                 sheen_rough=p["sheen_rough"], bounce=1.0, bounce_map=reach, params=p)


def _print(rng: np.random.Generator, r: int) -> MicroSurface:
    base = _fabric(rng, r)
    p = dict(base.params)
    p.update({
        "motif": str(rng.choice(["dots", "stripes", "checks", "blobs"])),
        "print_repeat": int(rng.integers(1, 4)),
        "inks": int(rng.integers(1, 4)),
        "coverage": float(rng.uniform(0.25, 0.6)),
        "bleed": float(rng.uniform(0.02, 0.08)),
    })
    # inks contrast with the cloth: dark on a light cloth, light on a dark one
    light_cloth = float(np.mean(p["warp_rgb"])) > 0.12
    val = (0.05, 0.35) if light_cloth else (0.55, 0.95)
    inks = [_colour(rng, (0.0, 1.0), (0.5, 1.0), val) for _ in range(3)]
    p["ink_rgb"] = [c.round(4).tolist() for c in inks[:p["inks"]]]
    u, v = tile_coords(r)
    k = p["print_repeat"]
    b = p["bleed"]
    # motifs at the scale of the tile (1..3 repeats), coarser than the weave
    if p["motif"] == "dots":
        d = np.hypot(np.mod(k * u, 1.0) - 0.5, np.mod(k * v + 0.5 * np.floor(k * u), 1.0) - 0.5)
        field = 1 - d / (0.5 * math.sqrt(p["coverage"]) + 1e-6)
        which = np.mod(np.floor(k * u), p["inks"])
    elif p["motif"] == "stripes":
        s = np.mod(k * u, 1.0)
        field = p["coverage"] - s
        which = np.mod(np.floor(k * u), p["inks"])
    elif p["motif"] == "checks":
        su, sv = np.mod(k * u, 1.0) < math.sqrt(p["coverage"]), np.mod(k * v, 1.0) < 0.5
        field = np.where(su ^ sv, 1.0, -1.0)
        which = np.mod(np.floor(k * v), p["inks"])
    else:  # blobs: a thresholded noise
        field = fbm(u, v, k + 1, 3, rng) - 0.5 * (1 - 2 * p["coverage"])
        which = np.mod(np.floor(3 * (fbm(u, v, k, 2, rng) + 1)), p["inks"])
    mask = smoothstep(-b, b, field)
    ink = np.zeros((r, r, 3))
    for i in range(p["inks"]):
        ink += (which == i)[..., None] * inks[i][None, None]
    albedo = base.albedo.astype(float)
    shade = albedo.mean(-1, keepdims=True) / max(float(albedo.mean()), 1e-6)
    printed = ink * np.clip(0.6 + 0.4 * shade, 0.0, 1.5)
    albedo = albedo * (1 - mask[..., None]) + printed * mask[..., None]
    base.albedo = np.clip(albedo, 0.0, 0.95).astype(np.float32)
    base.params = p
    return base


def _rust(rng: np.random.Generator, r: int) -> MicroSurface:
    metal, f0 = _metal_f0(rng, ("steel", "chrome", "nickel", "titanium", "aluminium"))
    p = {
        "metal": metal,
        "coverage": float(rng.uniform(0.2, 0.75)),
        "patch_freq": int(rng.integers(2, 6)),
        "crust": float(rng.uniform(0.002, 0.01)),
        "pitting": float(rng.uniform(0.0, 0.004)),
        "metal_alpha": float(rng.uniform(0.08, 0.35)),
        "brushed": bool(rng.random() < 0.4),
    }
    rust_c = _colour(rng, (0.02, 0.08), (0.55, 0.9), (0.25, 0.6))
    rust_dark = rust_c * rng.uniform(0.3, 0.6)
    p["rust_rgb"] = rust_c.round(4).tolist()
    p["f0_rgb"] = f0.round(4).tolist()
    u, v = tile_coords(r)
    n = fbm(u, v, p["patch_freq"], 5, rng, gain=0.6)
    level = 1 - 2 * p["coverage"]
    mask = smoothstep(level - 0.08, level + 0.08, n * 1.6)
    crust = 0.5 + 0.5 * fbm(u, v, 24, 3, rng)
    pits = np.clip(value_noise(u, v, 40, 40, rng) - 0.6, 0, None)
    d = _DIRECTIONS[int(rng.integers(len(_DIRECTIONS)))]
    grooves = streak_noise(u, v, d, 2, 96, rng) if p["brushed"] else np.zeros((r, r))
    height = mask * p["crust"] * crust - p["pitting"] * pits * mask + 0.0005 * grooves * (1 - mask)
    rust_albedo = _mix(rust_c, rust_dark, crust)
    albedo = rust_albedo * mask[..., None] + 0.01 * (1 - mask)[..., None]
    f0_map = f0[None, None] * (1 - mask)[..., None] + 0.04 * mask[..., None]
    alpha = p["metal_alpha"] * (1 - mask) + 0.9 * mask
    kw = {}
    if p["brushed"]:  # grooves: rougher across them, on the bare metal only
        kw = {"tangent_angle": _full(r, math.atan2(d[1], d[0]))}
    alpha_b = p["metal_alpha"] * (2.5 if p["brushed"] else 1.0) * (1 - mask) + 0.9 * mask
    return _make(height, albedo, f0_map, alpha, alpha_b, alpha_min=0.02, sss_weight=0.1,
                 sss_radius_px=r / 64, bounce=0.8, params=p, **kw)


NEW_GENERATORS: dict[str, Callable[[np.random.Generator, int], MicroSurface]] = {
    "metal": _metal, "brushed": _brushed, "stamped": _stamped, "plastic": _plastic,
    "paint": _paint, "tiles": _tiles, "rubber": _rubber, "leaf": _leaf, "paper": _paper,
    "velvet": _velvet, "print": _print, "rust": _rust,
}
NEW_CLASSES: tuple[str, ...] = tuple(NEW_GENERATORS)

NEW_DESCRIPTIONS: dict[str, str] = {
    "metal": "polished conductor (silver, gold, copper, chrome, ...): mirror peaks of hundreds",
    "brushed": "brushed metal: fine grooves along one direction, anisotropic highlight",
    "stamped": "stamped or engraved metal: tread plate, dimples, engraved lines or hammered",
    "plastic": "glossy plastic: saturated diffuse colour under one dielectric lobe, moulded grain",
    "paint": "car paint: pigment and tilted metallic flakes (sparkle) under a clear coat",
    "tiles": "glazed ceramic tiles (grid, brick or basket bond) in recessed rough grout",
    "rubber": "rubber: dark, rough, faintly sheeny; stipple, ribs, studs or grain",
    "leaf": "foliage: veined waxy blade, thin and translucent (shadowed parts glow)",
    "paper": "paper: thin fibrous sheet (white, tinted, kraft, newsprint), translucent",
    "velvet": "velvet: deep dense pile, strong masking and sheen, exact zeros in full shadow",
    "print": "a printed motif in one to three inks on a woven fabric",
    "rust": "rust patches (rough, crusty) on a plain or brushed metal",
}
