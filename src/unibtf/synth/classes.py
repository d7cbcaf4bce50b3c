"""The material classes: the seven Bonn classes' generators here, and the registry of all
(`ALL_CLASSES`, `CLASS_DESCRIPTIONS`, `generate_surface`); the others' generators live in
`unibtf.synth.more_classes`. Class-typical micro-geometry and reflectance, seeded.

Each generator takes a random generator and a grid resolution R and returns a
`MicroSurface`. All random draws happen before (and independently of) R, and every
pattern is a function of continuous tile coordinates, so one seed gives the same
material at every resolution. Heights are in tile units (the sample is a 1 x 1 tile).

- wood: growth rings (warped stripes) with grooved late wood, pores and fine streaks
  under a sharp varnish coat;
- wallpaper: an embossed periodic motif on paper texture, printed in two or three inks,
  sometimes a metallic ink;
- stone: fractal (sometimes ridged) relief, mottled or speckled albedo, rough, with a
  little subsurface blur;
- leather: Voronoi cells bulging between creases, under a glossy coat;
- felt: a tangle of fibres in several directions, saturated colour, sheen, strong
  subsurface glow;
- carpet: a grid of jittered tufts with deep gaps (deep self-shadowing), sheen and
  subsurface;
- fabric: woven warp and weft threads (plain, twill or satin) with anisotropic
  highlights along the threads.
"""

from __future__ import annotations

import colorsys
import math
from typing import Callable

import numpy as np

from .heightfield import fbm, smoothstep, streak_noise, tile_coords, value_noise, worley
from .surface import MicroSurface

__all__ = ["CLASSES", "ALL_CLASSES", "CLASS_DESCRIPTIONS", "GENERATORS", "generate_surface"]

CLASSES: tuple[str, ...] = ("wood", "wallpaper", "stone", "leather", "felt", "carpet", "fabric")
"""The seven Bonn classes (the defaults and Table 1)."""
ALL_CLASSES: tuple[str, ...] = CLASSES + (
    "metal", "brushed", "stamped", "plastic", "paint", "tiles", "rubber", "leaf", "paper",
    "velvet", "print", "rust")
"""Every class `generate_surface` makes: the Bonn seven first, then the others
(`unibtf.synth.more_classes`). Class names are letters only."""


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0)))


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _colour(rng: np.random.Generator, hue: tuple[float, float], sat: tuple[float, float],
            val: tuple[float, float]) -> np.ndarray:
    """A random linear-RGB colour from HSV ranges given in display (sRGB) terms."""
    return _srgb_to_linear(_hsv(rng.uniform(*hue), rng.uniform(*sat), rng.uniform(*val)))


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of colours ``a, b`` (3,) by ``t`` (R, R) -> (R, R, 3)."""
    t = t[..., None]
    return a[None, None] * (1 - t) + b[None, None] * t


def _full(r: int, value: float) -> np.ndarray:
    return np.full((r, r), float(value))


def _centre(h: np.ndarray) -> np.ndarray:
    return h - h.mean()


def _finish(height, albedo, f0, alpha_t, alpha_b=None, **kw) -> MicroSurface:
    f32 = np.float32
    r = height.shape[0]
    spec = np.broadcast_to(np.asarray(f0, float), (r, r, 3)) if np.ndim(f0) < 3 else f0
    a_t = np.asarray(alpha_t, float)
    a_b = a_t if alpha_b is None else np.asarray(alpha_b, float)
    conv = {}
    for k, v in kw.items():
        conv[k] = v.astype(f32) if isinstance(v, np.ndarray) else v
    return MicroSurface(
        height=_centre(height).astype(f32),
        albedo=np.clip(albedo, 0.0, 0.95).astype(f32),
        spec_color=np.ascontiguousarray(spec, dtype=f32),
        alpha_t=np.clip(a_t, 0.02, 1.0).astype(f32),
        alpha_b=np.clip(a_b, 0.02, 1.0).astype(f32),
        **conv,
    )


def _wood(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "rings": int(rng.integers(4, 10)),
        "warp": float(rng.uniform(0.3, 1.2)),
        "late_fraction": float(rng.uniform(0.2, 0.45)),
        "groove_depth": float(rng.uniform(0.002, 0.006)),
        "pore_depth": float(rng.uniform(0.001, 0.004)),
        "coat_alpha": float(rng.uniform(0.03, 0.08)),
        "coat_weight": float(rng.uniform(0.5, 1.0)),
        "base_alpha": float(rng.uniform(0.3, 0.6)),
    }
    early = _colour(rng, (0.05, 0.11), (0.35, 0.7), (0.45, 0.85))
    late = early * rng.uniform(0.35, 0.7) * _srgb_to_linear(_hsv(rng.uniform(0.0, 0.08), 0.3, 1.0))
    p["early_rgb"] = early.round(4).tolist()
    u, v = tile_coords(r)
    warp = p["warp"] * fbm(u, v, 2, 3, rng) + 0.15 * value_noise(u, v, 1, 3, rng)
    phase = v * p["rings"] + warp
    ring = np.mod(phase, 1.0)
    late_w = smoothstep(1 - p["late_fraction"], 1 - p["late_fraction"] * 0.5, ring) * \
        (1 - smoothstep(0.97, 1.0, ring))
    streak = streak_noise(u, v, (1, 0), 3, 96, rng)
    pores = np.clip(streak_noise(u, v, (1, 0), 24, 64, rng) - 0.5, 0, None) * 2
    height = -p["groove_depth"] * late_w - p["pore_depth"] * pores + 0.0008 * streak
    albedo = _mix(early, late, np.clip(late_w + 0.15 * streak, 0, 1)) * (1 - 0.4 * pores[..., None])
    return _finish(height, albedo, 0.04, _full(r, p["base_alpha"]),
                   coat_weight=_full(r, p["coat_weight"]) * (1 - 0.3 * pores),
                   coat_alpha=p["coat_alpha"], coat_smoothing_px=max(1.0, r / 20),
                   sss_weight=0.1, sss_radius_px=r / 64, bounce=0.6, params=p)


def _wallpaper(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "motif": str(rng.choice(["damask", "stripes", "diamonds", "dots"])),
        "repeat": int(rng.integers(2, 5)),
        "emboss": float(rng.uniform(0.003, 0.01)),
        "metallic_ink": bool(rng.random() < 0.4),
        "paper_alpha": float(rng.uniform(0.45, 0.8)),
    }
    paper = _colour(rng, (0.0, 1.0), (0.05, 0.35), (0.7, 0.95))
    ink = _colour(rng, (0.0, 1.0), (0.4, 0.9), (0.25, 0.7))
    ink2 = _colour(rng, (0.0, 1.0), (0.2, 0.7), (0.4, 0.8))
    p["paper_rgb"] = paper.round(4).tolist()
    p["ink_rgb"] = ink.round(4).tolist()
    u, v = tile_coords(r)
    k = p["repeat"]
    x, y = 2 * math.pi * k * u, 2 * math.pi * k * v
    if p["motif"] == "damask":
        c = rng.uniform(-1, 1, size=4)
        m = (np.cos(x) * np.cos(y) + c[0] * np.cos(2 * x) + c[1] * np.cos(2 * y)
             + c[2] * np.cos(x + 2 * y) + c[3] * np.cos(2 * x - y))
        motif = smoothstep(0.2, 0.6, m / (1 + np.abs(c).sum()) + 0.3)
        print_mask = smoothstep(0.4, 0.55, motif) * (1 - smoothstep(0.85, 0.95, motif))
    elif p["motif"] == "stripes":
        s = 0.5 + 0.5 * np.cos(x * 2)
        motif = smoothstep(0.3, 0.7, s)
        dots = smoothstep(0.6, 0.8, 0.5 + 0.5 * np.cos(x * 4) * np.cos(y * 4))
        print_mask = np.clip(1 - motif, 0, 1) * dots
    elif p["motif"] == "diamonds":
        d = np.abs(np.mod(k * u * 2, 1) - 0.5) + np.abs(np.mod(k * v * 2, 1) - 0.5)
        motif = smoothstep(0.32, 0.4, d)
        print_mask = 1 - smoothstep(0.15, 0.22, d)
    else:
        d = np.hypot(
            np.mod(k * u * 2, 1) - 0.5, np.mod(k * v * 2 + 0.25 * np.floor(k * u * 2), 1) - 0.5
        )
        motif = 1 - smoothstep(0.22, 0.3, d)
        print_mask = smoothstep(0.3, 0.34, d) * (1 - smoothstep(0.36, 0.4, d))
    texture = fbm(u, v, 16, 3, rng)
    height = p["emboss"] * motif + 0.0012 * texture
    albedo = _mix(paper, ink2, 0.6 * motif * rng.uniform(0.3, 1.0)) * (
        1 + 0.06 * texture[..., None]
    )
    albedo = albedo * (1 - print_mask[..., None]) + ink[None, None] * print_mask[..., None]
    f0 = np.broadcast_to(np.array([0.035] * 3), (r, r, 3)).copy()
    alpha = _full(r, p["paper_alpha"])
    if p["metallic_ink"]:
        gold = _srgb_to_linear(_hsv(rng.uniform(0.08, 0.15), rng.uniform(0.3, 0.7), 0.95))
        f0 = f0 * (1 - print_mask[..., None]) + gold[None, None] * print_mask[..., None]
        albedo = albedo * (1 - 0.8 * print_mask[..., None])
        alpha = alpha * (1 - print_mask) + 0.18 * print_mask
    return _finish(height, albedo, f0, alpha, bounce=0.8, params=p)


def _stone(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "relief": float(rng.uniform(0.04, 0.07)),
        "base_freq": int(rng.integers(3, 7)),
        "ridged": bool(rng.random() < 0.4),
        "speckle": float(rng.uniform(0.0, 0.6)),
        "alpha": float(rng.uniform(0.45, 0.8)),
        "polish": float(rng.uniform(0.0, 1.0)),
    }
    base = _colour(rng, (0.0, 0.13), (0.0, 0.35), (0.35, 0.8))
    dark = base * rng.uniform(0.25, 0.6)
    p["base_rgb"] = base.round(4).tolist()
    u, v = tile_coords(r)
    n = fbm(u, v, p["base_freq"], 5, rng, gain=0.7)
    if p["ridged"]:
        n = 1 - 2 * np.abs(n)
    height = p["relief"] * n
    mottle = fbm(u, v, 3, 4, rng)
    grains = value_noise(u, v, 48, 48, rng)
    speck = smoothstep(0.55, 0.7, grains) * p["speckle"]
    albedo = _mix(base, dark, np.clip(0.5 + 0.6 * mottle, 0, 1))
    albedo = albedo * (1 - speck[..., None]) + 0.9 * speck[..., None] * (base + 0.3)[None, None]
    # polished stones keep a mild glossy film on the high spots
    coat = None
    if p["polish"] > 0.6:
        coat = 0.5 * smoothstep(-0.2, 0.4, n)
    return _finish(height, albedo, 0.04, _full(r, p["alpha"]) * (1 - 0.3 * speck),
                   coat_weight=coat, coat_alpha=0.12, coat_smoothing_px=max(1.0, r / 16),
                   sss_weight=0.3, sss_radius_px=r / 48, bounce=1.0, params=p)


def _leather(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "cells": int(rng.integers(4, 9)),
        "crease_width": float(rng.uniform(0.12, 0.3)),
        "depth": float(rng.uniform(0.015, 0.03)),
        "coat_alpha": float(rng.uniform(0.08, 0.2)),
        "coat_weight": float(rng.uniform(0.35, 0.9)),
        "alpha": float(rng.uniform(0.35, 0.6)),
    }
    col = _colour(rng, (0.0, 0.1) if rng.random() < 0.75 else (0.0, 1.0), (0.3, 0.85), (0.12, 0.6))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    f1, f2, cell = worley(u, v, p["cells"], rng)
    edge = f2 - f1
    bulge = smoothstep(0.0, p["crease_width"], edge)
    fine = fbm(u, v, 24, 2, rng)
    cell_tone = rng.uniform(-1, 1, size=p["cells"] ** 2)[cell]
    height = p["depth"] * (np.sqrt(bulge) + 0.15 * fine)
    tone = 1 + 0.12 * cell_tone + 0.08 * fine
    albedo = col[None, None] * tone[..., None] * (0.45 + 0.55 * bulge[..., None])
    return _finish(height, albedo, 0.04, _full(r, p["alpha"]),
                   coat_weight=_full(r, p["coat_weight"]) * (0.4 + 0.6 * bulge),
                   coat_alpha=p["coat_alpha"], coat_smoothing_px=max(0.5, r / 64),
                   sss_weight=0.15, sss_radius_px=r / 64, bounce=0.8, params=p)


def _fibre_field(u, v, rng, layers: int, long_freq: int, short_freq: int):
    """Max of several streak-noise layers in random integer directions (a fibre tangle)."""
    dirs = [(1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1), (1, -2)]
    total = np.full(np.shape(u), -np.inf)
    angle = np.zeros(np.shape(u))
    for _ in range(layers):
        d = dirs[int(rng.integers(len(dirs)))]
        s = streak_noise(u, v, d, long_freq, short_freq, rng)
        s = s + 0.3 * value_noise(u, v, 4, 4, rng)
        take = s > total
        angle = np.where(take, math.atan2(d[1], d[0]), angle)
        total = np.maximum(total, s)
    return total, angle


def _felt(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "fibre_layers": int(rng.integers(4, 8)),
        "fibre_freq": int(rng.integers(20, 40)),
        "depth": float(rng.uniform(0.006, 0.014)),
        "sheen_rough": float(rng.uniform(0.25, 0.5)),
        "sheen": float(rng.uniform(0.3, 0.8)),
        "sss_weight": float(rng.uniform(0.55, 0.85)),
        "sss_radius": float(rng.uniform(0.03, 0.06)),
    }
    col = _colour(rng, (0.0, 1.0), (0.45, 0.95), (0.3, 0.85))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    fib, _ = _fibre_field(u, v, rng, p["fibre_layers"], 3, p["fibre_freq"])
    clump = fbm(u, v, 4, 3, rng)
    height = p["depth"] * (0.6 * fib + 0.4 * clump)
    albedo = col[None, None] * (0.8 + 0.2 * fib[..., None] + 0.15 * clump[..., None])
    sheen = np.clip(albedo * 0.5 + 0.5 * col, 0, 1) * p["sheen"]
    return _finish(height, albedo, 0.03, _full(r, 0.8), sheen_color=sheen,
                   sheen_rough=p["sheen_rough"], sss_weight=p["sss_weight"],
                   sss_radius_px=p["sss_radius"] * r / 2, bounce=1.2, params=p)


def _carpet(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "tufts": int(rng.integers(5, 10)),
        "pile": float(rng.uniform(0.035, 0.07)),
        "tuft_radius": float(rng.uniform(0.38, 0.5)),
        "loop": bool(rng.random() < 0.35),
        "tweed": float(rng.uniform(0.0, 0.6)),
        "sheen": float(rng.uniform(0.2, 0.6)),
        "sss_weight": float(rng.uniform(0.4, 0.7)),
    }
    col = _colour(rng, (0.0, 1.0), (0.2, 0.85), (0.25, 0.8))
    alt = _colour(rng, (0.0, 1.0), (0.2, 0.85), (0.25, 0.8))
    p["rgb"] = col.round(4).tolist()
    u, v = tile_coords(r)
    k = p["tufts"]
    jitter = rng.uniform(-0.12, 0.12, size=(k, k, 2))
    tone = rng.uniform(0, 1, size=(k, k))
    x, y = u * k, v * k
    cx, cy = np.floor(x).astype(int), np.floor(y).astype(int)
    best = np.full(x.shape, np.inf)
    owner = np.zeros(x.shape, int)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            nx, ny = cx + dx, cy + dy
            jx, jy = np.mod(nx, k), np.mod(ny, k)
            d = np.hypot(nx + 0.5 + jitter[jy, jx, 0] - x, ny + 0.5 + jitter[jy, jx, 1] - y)
            take = d < best
            owner = np.where(take, jy * k + jx, owner)
            best = np.minimum(best, d)
    rad = best / p["tuft_radius"]
    if p["loop"]:
        prof = np.clip(1 - ((rad - 0.6) / 0.45) ** 2, 0, 1) ** 0.7
    else:
        prof = np.clip(1 - rad ** 2, 0, 1) ** 0.6
    fib, _ = _fibre_field(u, v, rng, 3, 2, 8 * k)
    height = p["pile"] * (prof * (0.85 + 0.15 * fib))
    t = tone.reshape(-1)[owner]
    base = _mix(col, alt, (t < p["tweed"]).astype(float))
    albedo = base * (0.75 + 0.25 * fib[..., None]) * (0.5 + 0.5 * prof[..., None])
    sheen = np.clip(base, 0, 1) * p["sheen"]
    return _finish(height, albedo, 0.03, _full(r, 0.7), sheen_color=sheen, sheen_rough=0.45,
                   sss_weight=p["sss_weight"], sss_radius_px=r / 40, bounce=1.2, params=p)


_WEAVES = {
    "plain": lambda i, j: (i + j) % 2 == 0,
    "twill": lambda i, j: (i + j) % 4 < 2,
    "twill3": lambda i, j: (i + j) % 3 == 0,
    "satin": lambda i, j: (2 * i + j) % 5 == 0,
}


def _fabric(rng: np.random.Generator, r: int) -> MicroSurface:
    p = {
        "weave": str(rng.choice(sorted(_WEAVES))),
        "threads": int(rng.choice([6, 8, 10, 12])),
        "thread_height": float(rng.uniform(0.025, 0.045)),
        "alpha_along": float(rng.uniform(0.08, 0.2)),
        "alpha_across": float(rng.uniform(0.45, 0.8)),
        "f0": float(rng.uniform(0.03, 0.07)),
        "shot": bool(rng.random() < 0.4),
    }
    warp_c = _colour(rng, (0.0, 1.0), (0.2, 0.9), (0.2, 0.85))
    weft_c = _colour(rng, (0.0, 1.0), (0.2, 0.9), (0.2, 0.85)) if p["shot"] else \
        warp_c * rng.uniform(0.7, 1.1)
    p["warp_rgb"] = warp_c.round(4).tolist()
    u, v = tile_coords(r)
    k = p["threads"]
    x, y = u * k, v * k
    i = np.floor(x).astype(int) % k  # warp thread index (threads run along v)
    j = np.floor(y).astype(int) % k  # weft thread index (threads run along u)
    fx, fy = np.mod(x, 1.0), np.mod(y, 1.0)
    warp_top = _WEAVES[p["weave"]](i, j)
    # thread cross-sections (rounded) and the rise where a thread passes over
    prof_warp = np.sqrt(np.clip(1 - (2 * fx - 1) ** 2 / 0.7, 0, 1))
    prof_weft = np.sqrt(np.clip(1 - (2 * fy - 1) ** 2 / 0.7, 0, 1))
    lift_warp = np.where(warp_top, 1.0, 0.35) * (0.75 + 0.25 * np.sin(math.pi * fy))
    lift_weft = np.where(warp_top, 0.35, 1.0) * (0.75 + 0.25 * np.sin(math.pi * fx))
    hw = prof_warp * lift_warp
    hf = prof_weft * lift_weft
    yarn_w = streak_noise(u, v, (0, 1), 2 * k, 12 * k, rng)
    yarn_f = streak_noise(u, v, (1, 0), 2 * k, 12 * k, rng)
    on_warp = hw >= hf
    height = p["thread_height"] * (np.maximum(hw, hf) + 0.08 * np.where(on_warp, yarn_w, yarn_f))
    tangent = np.where(on_warp, 0.5 * math.pi, 0.0)
    twist = float(rng.uniform(-0.3, 0.3))
    tangent = tangent + twist
    albedo = np.where(on_warp[..., None], warp_c[None, None], weft_c[None, None])
    albedo = albedo * (0.75 + 0.25 * np.maximum(hw, hf)[..., None])
    return _finish(height, albedo, p["f0"], _full(r, p["alpha_along"]), _full(r, p["alpha_across"]),
                   tangent_angle=tangent, sss_weight=0.2, sss_radius_px=r / 64, bounce=1.0,
                   params=p)


GENERATORS: dict[str, Callable[[np.random.Generator, int], MicroSurface]] = {
    "wood": _wood, "wallpaper": _wallpaper, "stone": _stone, "leather": _leather,
    "felt": _felt, "carpet": _carpet, "fabric": _fabric,
}

# The other classes live in more_classes, which uses this module's helpers above; the
# package imports this module first, so importing it here (at the end) is not circular.
from .more_classes import NEW_DESCRIPTIONS, NEW_GENERATORS  # noqa: E402

GENERATORS.update(NEW_GENERATORS)
if tuple(GENERATORS) != ALL_CLASSES:
    raise ImportError(f"unibtf.synth: generators {list(GENERATORS)} do not match ALL_CLASSES")

CLASS_DESCRIPTIONS: dict[str, str] = {
    "wood": "growth rings with grooved late wood, pores and streaks under varnish",
    "wallpaper": "an embossed motif printed in two or three inks, sometimes metallic",
    "stone": "fractal or ridged relief, mottled or speckled, rough, a little subsurface",
    "leather": "bulging cells between creases under a glossy coat",
    "felt": "a tangle of fibres, saturated colour, sheen, strong subsurface glow",
    "carpet": "jittered tufts with deep gaps (deep self-shadowing), sheen, subsurface",
    "fabric": "woven warp and weft (plain, twill or satin), anisotropic highlights",
    **NEW_DESCRIPTIONS,
}
"""One line per class of `ALL_CLASSES`, in its order."""


def generate_surface(
    material_class: str, rng: np.random.Generator, resolution: int
) -> MicroSurface:
    """The `MicroSurface` of one random draw of ``material_class`` on an R x R grid."""
    try:
        gen = GENERATORS[material_class]
    except KeyError:
        raise ValueError(f"unknown material class {material_class!r}; choose one of "
                         f"{list(ALL_CLASSES)}") from None
    return gen(rng, int(resolution))
