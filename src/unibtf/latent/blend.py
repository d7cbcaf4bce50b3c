"""Material blends in the shared latent space: ``(1 - t) a + t b`` per texel, with a
scalar ``t`` or a mask image (per-texel t in [0, 1]); something no per-material codec
can do, since two per-material codecs have unrelated latent spaces.

Maps of different sizes are brought to the first map's size by repeat-tiling the
second (latent maps tile like textures); a mask image is converted to grey, resized
(bilinear) to the latent grid and scaled to [0, 1] (row 0 of the image = row 0 of
the map, docs/conventions.md orientation).
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import UnibtfError

__all__ = ["blend_latents", "load_mask", "tile_to", "blend_strip", "write_blend"]


def tile_to(latents: np.ndarray, height: int, width: int) -> np.ndarray:
    """Repeat-tile (and crop) latent maps (H, W, k) to (height, width, k)."""
    lat = np.asarray(latents)
    reps = (-(-height // lat.shape[0]), -(-width // lat.shape[1]), 1)
    return np.tile(lat, reps)[:height, :width]


def load_mask(path: str | os.PathLike, height: int, width: int) -> np.ndarray:
    """A mask image -> (height, width) float32 in [0, 1]."""
    from PIL import Image

    try:
        img = Image.open(path).convert("F")
    except (OSError, ValueError) as e:
        raise UnibtfError(f"{path}: cannot read the mask image ({e})") from None
    arr = np.asarray(img.resize((width, height), Image.BILINEAR), dtype=np.float32)
    top = 255.0 if arr.max() > 1.0 else 1.0
    return np.clip(arr / top, 0.0, 1.0)


def blend_latents(a, b, t) -> np.ndarray:
    """Blend latent maps a (H, W, k) and b (H', W', k) -> (H, W, k) float32.

    ``t``: a scalar, or an (H, W) array of per-texel weights of ``b``.
    """
    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if a.ndim != 3 or b.ndim != 3 or a.shape[2] != b.shape[2]:
        raise UnibtfError(f"blending needs two (H, W, k) maps of the same k, got {a.shape} "
                          f"and {b.shape}")
    b = tile_to(b, a.shape[0], a.shape[1])
    t = np.asarray(t, dtype=np.float32)
    if t.ndim == 0:
        w = t
    elif t.shape == a.shape[:2]:
        w = t[..., None]
    else:
        raise UnibtfError(f"blend weights must be a scalar or ({a.shape[0]}, {a.shape[1]}), "
                          f"got {t.shape}")
    if np.any(w < 0) or np.any(w > 1):
        raise UnibtfError("blend weights must lie in [0, 1]")
    return (1 - w) * a + w * b


def blend_strip(codec, a, b, ts, scene, mip: bool = True) -> np.ndarray:
    """Render the blend at each scalar in ``ts`` side by side -> (H, len(ts) W, 3) linear."""
    from ..render.point_light import render_point_light

    return np.concatenate([render_point_light(codec, blend_latents(a, b, t), scene, mip=mip)
                           for t in ts], axis=1)


def write_blend(out_png, codec, a, b, t=0.5, mask=None, scene=None, latents_out=None,
                strip: int = 0, mip: bool = True) -> list:
    """Render a blend of ``a`` and ``b`` to ``out_png`` (and write its latent maps).

    ``mask``: a path or an (H, W) array (overrides ``t``). ``strip`` > 1: render a strip
    of that many blends with t from 0 to 1 instead. Returns the written paths.
    """
    from ..render.job import default_scene
    from ..render.tonemap import auto_exposure, write_image

    scene = scene or default_scene("plane", tiling=(2.0, 2.0))
    a = np.asarray(a, dtype=np.float32)
    if mask is not None:
        t = load_mask(mask, a.shape[0], a.shape[1]) if isinstance(mask, (str, os.PathLike)) \
            else np.asarray(mask, dtype=np.float32)
    paths = []
    if strip and strip > 1:
        img = blend_strip(codec, a, b, np.linspace(0, 1, strip), scene, mip=mip)
        blended = blend_latents(a, b, 0.5)
    else:
        blended = blend_latents(a, b, t)
        from ..render.point_light import render_point_light

        img = render_point_light(codec, blended, scene, mip=mip)
    write_image(out_png, img, auto_exposure(img))
    paths.append(out_png)
    if latents_out is not None:
        from .source import write_latent_file

        paths.append(write_latent_file(latents_out, blended, {"name": "blend"}))
    return paths
