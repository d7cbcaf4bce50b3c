"""Contact sheets: a PNG grid of one material under several light / view pairs.

Each tile is the rectified texel image of the measured pair nearest to a chosen
(light, view) pair, labelled with its angles. One exposure for the whole sheet (set
from the frontal image), Reinhard tone mapping, sRGB encoding, so a person can see
shadows, parallax, highlights and sheen at a glance.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..atomic import atomic_output
from ..btf import Btf
from ..sampling import directions_from_degrees

__all__ = ["write_preview", "contact_sheet", "PREVIEW_PAIRS", "tone_map"]

# (theta_light, phi_light, theta_view, phi_view) in degrees
PREVIEW_PAIRS: tuple[tuple[float, float, float, float], ...] = (
    (0, 0, 0, 0), (45, 0, 0, 0), (75, 0, 0, 0), (75, 90, 0, 0),
    (45, 180, 45, 0), (60, 180, 60, 0), (75, 180, 75, 0), (75, 270, 75, 90),
    (30, 0, 60, 0), (60, 90, 45, 0), (75, 0, 75, 0), (15, 45, 75, 225),
)


def tone_map(values: np.ndarray, exposure: float) -> np.ndarray:
    """Linear radiance -> 8-bit sRGB (Reinhard on ``exposure * values``)."""
    x = np.maximum(values * exposure, 0.0)
    x = x / (1.0 + x)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.clip(np.round(srgb * 255.0), 0, 255).astype(np.uint8)


def contact_sheet(btf: Btf, pairs=PREVIEW_PAIRS, columns: int = 4, tile_px: int = 128):
    """The sheet as a PIL image."""
    from PIL import Image, ImageDraw

    s = btf.sampling
    idx = [s.nearest_pair(directions_from_degrees(tl, pl), directions_from_degrees(tv, pv))
           for tl, pl, tv, pv in pairs]
    images = [btf.image(i) for i in idx]  # each (H, W, 3)
    exposure = 0.5 / max(float(np.median([np.mean(im) for im in images])), 1e-6)
    scale = max(1, tile_px // max(btf.height, btf.width))
    th, tw = btf.height * scale, btf.width * scale
    label_h = 14
    rows = math.ceil(len(images) / columns)
    sheet = Image.new("RGB", (columns * (tw + 4) + 4, rows * (th + label_h + 4) + 20), (32, 32, 32))
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 3), f"{btf.name or 'material'} ({btf.material_class})  exposure {exposure:.2f}",
              fill=(230, 230, 230))
    tl_, pl_, tv_, pv_ = s.degrees()
    for k, (img, i) in enumerate(zip(images, idx)):
        r, c = divmod(k, columns)
        tile = Image.fromarray(tone_map(img, exposure)).resize((tw, th), Image.NEAREST)
        x0, y0 = 4 + c * (tw + 4), 20 + r * (th + label_h + 4)
        sheet.paste(tile, (x0, y0))
        draw.text((x0, y0 + th + 1),
                  f"L{tl_[i]:.0f}/{pl_[i]:.0f} V{tv_[i]:.0f}/{pv_[i]:.0f}", fill=(200, 200, 200))
    return sheet


def write_preview(btf: Btf, path, **kwargs) -> Path:
    """Write the contact sheet of ``btf`` to ``path`` (PNG, atomic)."""
    path = Path(path)
    sheet = contact_sheet(btf, **kwargs)
    with atomic_output(path) as tmp:
        sheet.save(tmp, format="PNG")
    return path
