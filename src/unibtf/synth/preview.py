"""Contact sheets: PNG grids of labelled texel images.

`contact_sheet` shows one material under several light / view pairs: each tile is the
rectified texel image of the measured pair nearest to a chosen (light, view) pair,
labelled with its angles, one exposure for the whole sheet (set from the frontal
image). `write_class_sheet` shows every draw of one class in a database at one pair,
each at its own exposure. Reinhard tone mapping, sRGB encoding, so a person can see
shadows, parallax, highlights and sheen at a glance; both share one grid layout
(`tile_grid`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..atomic import atomic_output
from ..btf import Btf
from ..sampling import directions_from_degrees

__all__ = ["write_preview", "contact_sheet", "write_class_sheet", "tile_grid",
           "PREVIEW_PAIRS", "tone_map"]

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


def tile_grid(title: str, tiles: list[tuple[str, np.ndarray]], columns: int, scale: int = 1):
    """A PIL image: ``title`` on top, then labelled 8-bit RGB tiles ``(label, (h, w, 3))``
    (all one size, enlarged ``scale`` times, nearest) in rows of ``columns``."""
    from PIL import Image, ImageDraw

    th, tw = tiles[0][1].shape[0] * scale, tiles[0][1].shape[1] * scale
    label_h = 14
    rows = math.ceil(len(tiles) / columns)
    sheet = Image.new("RGB", (columns * (tw + 4) + 4, rows * (th + label_h + 4) + 20), (32, 32, 32))
    draw = ImageDraw.Draw(sheet)
    draw.text((4, 3), title, fill=(230, 230, 230))
    for k, (label, rgb) in enumerate(tiles):
        r, c = divmod(k, columns)
        x0, y0 = 4 + c * (tw + 4), 20 + r * (th + label_h + 4)
        sheet.paste(Image.fromarray(rgb).resize((tw, th), Image.NEAREST), (x0, y0))
        draw.text((x0, y0 + th + 1), label, fill=(200, 200, 200))
    return sheet


def contact_sheet(btf: Btf, pairs=PREVIEW_PAIRS, columns: int = 4, tile_px: int = 128):
    """The sheet as a PIL image."""
    s = btf.sampling
    idx = [s.nearest_pair(directions_from_degrees(tl, pl), directions_from_degrees(tv, pv))
           for tl, pl, tv, pv in pairs]
    images = [btf.image(i) for i in idx]  # each (H, W, 3)
    exposure = 0.5 / max(float(np.median([np.mean(im) for im in images])), 1e-6)
    tl_, pl_, tv_, pv_ = s.degrees()
    tiles = [(f"L{tl_[i]:.0f}/{pl_[i]:.0f} V{tv_[i]:.0f}/{pv_[i]:.0f}", tone_map(img, exposure))
             for img, i in zip(images, idx)]
    return tile_grid(f"{btf.name or 'material'} ({btf.material_class})  exposure {exposure:.2f}",
                     tiles, columns, max(1, tile_px // max(btf.height, btf.width)))


def write_class_sheet(folder, material_class: str, entries: list[dict],
                      tile_px: int = 64, columns: int = 12) -> Path:
    """``folder/previews/class-{class}.png``: every listed database entry of one class
    (their ``file`` relative to ``folder``) at one pair, light 45 deg and view 0 deg (the
    nearest measured pair), each tone-mapped at its own exposure."""
    from ..formats import open as open_btf

    folder = Path(folder)
    light = directions_from_degrees(45.0, 0.0)
    view = directions_from_degrees(0.0, 0.0)
    tiles, side = [], 1
    for e in entries:
        with open_btf(folder / e["file"]) as b:
            img = b.image(b.sampling.nearest_pair(light, view))
            side = max(side, b.height, b.width)
        tiles.append((e["name"][:11], tone_map(img, 0.5 / max(float(np.mean(img)), 1e-6))))
    sheet = tile_grid(f"class {material_class}: {len(tiles)} materials, light 45, view 0",
                      tiles, max(1, min(columns, len(tiles))), max(1, tile_px // side))
    return _save(sheet, folder / "previews" / f"class-{material_class}.png")


def _save(sheet, path: Path) -> Path:
    with atomic_output(path) as tmp:
        sheet.save(tmp, format="PNG")
    return path


def write_preview(btf: Btf, path, **kwargs) -> Path:
    """Write the contact sheet of ``btf`` to ``path`` (PNG, atomic)."""
    return _save(contact_sheet(btf, **kwargs), Path(path))
