"""Tone mapping and image files for renders: linear radiance -> 8-bit sRGB PNG, or
float EXR (linear, RGB half/float), both written atomically.

`tonemap(img, exposure)`: multiply by ``exposure``, clip to [0, 1] (``method="clip"``)
or compress with Reinhard ``x / (1 + x)`` (``"reinhard"``), then the sRGB transfer
curve, as uint8. `auto_exposure(img)` maps the 99th percentile of the luminance of
non-zero pixels to 0.9, so that a render needs no hand-tuned exposure; animations
fix one exposure for all frames.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_output
from ..errors import UnibtfError

__all__ = ["tonemap", "auto_exposure", "linear_to_srgb", "write_png", "write_exr",
           "write_image", "read_exr", "IMAGE_SUFFIXES"]

IMAGE_SUFFIXES = (".png", ".exr")


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve on [0, 1] values."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def auto_exposure(img: np.ndarray, percentile: float = 99.0, target: float = 0.9) -> float:
    """Exposure that maps the ``percentile`` of non-zero luminance to ``target``."""
    lum = np.asarray(img, dtype=np.float64)[..., :3].mean(axis=-1)
    lum = lum[np.isfinite(lum) & (lum > 0)]
    if lum.size == 0:
        return 1.0
    p = float(np.percentile(lum, percentile))
    return target / p if p > 0 else 1.0


def tonemap(img: np.ndarray, exposure: float = 1.0, method: str = "clip") -> np.ndarray:
    """Linear (H, W, 3) -> uint8 sRGB (H, W, 3)."""
    x = np.nan_to_num(np.asarray(img, dtype=np.float64) * exposure, nan=0.0, posinf=1.0)
    x = np.maximum(x, 0.0)
    if method == "reinhard":
        x = x / (1.0 + x)
    elif method != "clip":
        raise UnibtfError(f"unknown tone mapping {method!r}; use 'clip' or 'reinhard'")
    return np.round(linear_to_srgb(x) * 255).astype(np.uint8)


def write_png(path: str | os.PathLike, img: np.ndarray, exposure: float | None = None,
              method: str = "clip") -> float:
    """Tone-map linear ``img`` and write an 8-bit PNG (atomic). Returns the exposure used."""
    from PIL import Image

    if exposure is None:
        exposure = auto_exposure(img)
    data = tonemap(img, exposure, method)
    with atomic_output(path) as tmp:
        Image.fromarray(data).save(tmp, format="PNG")
    return float(exposure)


def write_exr(path: str | os.PathLike, img: np.ndarray) -> None:
    """Write linear (H, W, 3) float32 RGB to an OpenEXR file (ZIP, lossless; atomic)."""
    import OpenEXR

    img = np.ascontiguousarray(np.asarray(img, dtype=np.float32)[..., :3])
    if img.ndim != 3:
        raise UnibtfError(f"{path}: an image must be (H, W, 3), got {img.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {"RGB": img}
    with atomic_output(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Read an RGB OpenEXR render back -> (H, W, 3) float32."""
    import OpenEXR

    with OpenEXR.File(str(path)) as f:
        ch = f.channels()
        if "RGB" in ch:
            return np.asarray(ch["RGB"].pixels, dtype=np.float32)
        if all(c in ch for c in "RGB"):
            return np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"], -1)
    raise UnibtfError(f"{path}: no RGB channels")


def write_image(path: str | os.PathLike, img: np.ndarray, exposure: float | None = None,
                method: str = "clip") -> float | None:
    """Write by suffix: ``.png`` tone-mapped, ``.exr`` linear. Returns the PNG exposure."""
    suffix = Path(path).suffix.lower()
    if suffix == ".png":
        return write_png(path, img, exposure, method)
    if suffix == ".exr":
        write_exr(path, img)
        return None
    raise UnibtfError(f"{path}: unknown image kind {suffix!r}; use .png or .exr")
