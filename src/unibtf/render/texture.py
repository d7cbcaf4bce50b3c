"""The latent texture lookup convention, shared by every renderer and exporter.

Latent maps are (H, W, k) arrays; u runs along columns (column 0 = smallest u), v along
rows with row 0 at the top (largest v), texel centres at ((j + 0.5) / W, 1 - (i + 0.5) / H),
bilinear filtering with repeat wrap. This equals
``torch.nn.functional.grid_sample(..., mode="bilinear", align_corners=False)`` on the
map flipped to v-up, and is what the Mitsuba plugin and the WebGL viewer must match.

Mipmaps (paper, Sec. 6): filtered in latent space, they decode to (approximately) the
filtered appearance, so a latent map mipmaps like a colour texture.

- `build_pyramid(latents, filter)`: level 0 is the map itself; level l + 1 halves each
  side (``max(1, s // 2)``). ``box``: area averaging over an exact partition of the
  finer level (2 x 2 boxes for even sides). ``gaussian``: a circular (repeat-wrapped)
  Gaussian blur, sigma = 1 texel of the finer level, normalised, then the same area
  averaging. Both are separable linear maps whose columns sum to the size ratio, so
  the mean of every channel is preserved exactly.
- `mip_level(footprint, n_levels)`: the continuous level ``log2(footprint)`` for a
  pixel footprint measured in finest-level texels, clamped to the pyramid;
  `lookup_trilinear` blends the bilinear lookups of the two nearest levels.

The Fig. 9 check of the claim (decode(filter(z)) against filter(decode(z))) is
`unibtf.latent.mipmap`.
"""

from __future__ import annotations

import numpy as np
import torch

from ..errors import UnibtfError

__all__ = ["lookup_bilinear", "_lookup_bilinear_reference", "FILTERS", "build_pyramid",
           "filter_matrix", "mip_level", "lookup_trilinear"]

FILTERS = ("box", "gaussian")


def lookup_bilinear(latents, u, v):
    """Bilinear, repeat-wrapped lookup: latents (H, W, k), u/v (N,) -> (N, k).

    numpy or torch in, the same kind out.
    """
    is_np = not isinstance(latents, torch.Tensor)
    lat = torch.as_tensor(np.ascontiguousarray(latents) if is_np else latents, dtype=torch.float32)
    u = torch.as_tensor(np.ascontiguousarray(u) if is_np else u, dtype=torch.float64)
    v = torch.as_tensor(np.ascontiguousarray(v) if is_np else v, dtype=torch.float64)
    h, w, _ = lat.shape
    x = u * w - 0.5  # continuous column
    y = (1.0 - v) * h - 0.5  # continuous row, row 0 at the top
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = (x - x0).to(torch.float32)[:, None]
    fy = (y - y0).to(torch.float32)[:, None]
    x0 = x0.long()
    y0 = y0.long()
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    x0, y0 = x0 % w, y0 % h
    top = lat[y0, x0] * (1 - fx) + lat[y0, x1] * fx
    bot = lat[y1, x0] * (1 - fx) + lat[y1, x1] * fx
    out = top * (1 - fy) + bot * fy
    return out.numpy() if is_np else out


def _lookup_bilinear_reference(latents: np.ndarray, u: float, v: float) -> np.ndarray:
    """One lookup by the textbook formula, for tests."""
    h, w, _ = latents.shape
    x = u * w - 0.5
    y = (1.0 - v) * h - 0.5
    j0, i0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - j0, y - i0
    acc = np.zeros(latents.shape[2])
    for di, wy in ((0, 1 - fy), (1, fy)):
        for dj, wx in ((0, 1 - fx), (1, fx)):
            acc = acc + wy * wx * latents[(i0 + di) % h, (j0 + dj) % w].astype(np.float64)
    return acc


# ----------------------------------------------------------------------------- mipmaps
def _area_matrix(size: int, out: int) -> np.ndarray:
    """(out, size) row-averaging matrix over an exact partition of [0, size)."""
    edges = np.arange(out + 1) * (size / out)
    lo = np.maximum(edges[:-1, None], np.arange(size)[None, :])
    hi = np.minimum(edges[1:, None], np.arange(size)[None, :] + 1)
    overlap = np.clip(hi - lo, 0, None)  # (out, size)
    return overlap / overlap.sum(axis=1, keepdims=True)


def _gaussian_matrix(size: int, sigma: float = 1.0) -> np.ndarray:
    """(size, size) circulant, normalised Gaussian blur with repeat wrap."""
    d = np.arange(size)[:, None] - np.arange(size)[None, :]
    d = np.minimum(np.mod(d, size), np.mod(-d, size)).astype(np.float64)
    g = np.exp(-0.5 * (d / sigma) ** 2)
    return g / g.sum(axis=1, keepdims=True)


def filter_matrix(size: int, filter: str = "box") -> np.ndarray:
    """The 1-D (next size, size) matrix taking one pyramid level to the next."""
    if filter not in FILTERS:
        raise UnibtfError(f"unknown mip filter {filter!r}; choose one of {FILTERS}")
    out = max(1, size // 2)
    a = _area_matrix(size, out)
    return a if filter == "box" else a @ _gaussian_matrix(size)


def _downsample(img: np.ndarray, filter: str) -> np.ndarray:
    """(H, W, c) -> (H', W', c) with the separable level filter."""
    my = filter_matrix(img.shape[0], filter)  # (H', H)
    mx = filter_matrix(img.shape[1], filter)  # (W', W)
    out = np.einsum("ah,hwc->awc", my, img.astype(np.float64))
    return np.einsum("bw,awc->abc", mx, out)


def build_pyramid(latents, filter: str = "box", levels: int | None = None) -> list[np.ndarray]:
    """Latent maps (H, W, k) -> [level 0 (H, W, k), level 1 (H/2, W/2, k), ...] float32,
    down to 1 x 1 (or ``levels`` levels)."""
    lat = np.asarray(latents)
    if lat.ndim != 3:
        raise UnibtfError(f"latent maps must be (H, W, k), got {lat.shape}")
    out = [lat.astype(np.float32)]
    cur = lat.astype(np.float64)
    while (levels is None or len(out) < levels) and max(cur.shape[:2]) > 1:
        cur = _downsample(cur, filter)
        out.append(cur.astype(np.float32))
    return out


def mip_level(footprint, n_levels: int) -> np.ndarray:
    """Pixel footprint in finest-level texels (N,) -> continuous level in [0, n_levels - 1]."""
    f = np.maximum(np.asarray(footprint, dtype=np.float64), 1.0)
    return np.clip(np.log2(f), 0.0, n_levels - 1)


def lookup_trilinear(pyramid: list[np.ndarray], u, v, level) -> np.ndarray:
    """Bilinear lookups in the two levels around ``level`` (N,), blended -> (N, k)."""
    u, v, level = (np.asarray(a, dtype=np.float64) for a in (u, v, level))
    k = pyramid[0].shape[2]
    out = np.zeros((u.shape[0], k), dtype=np.float32)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo).astype(np.float32)
    for lv in np.unique(lo):  # a loop over levels, not pixels
        sel = lo == lv
        z = lookup_bilinear(pyramid[lv], u[sel], v[sel])
        f = frac[sel][:, None]
        if lv + 1 < len(pyramid):
            z = z * (1 - f) + lookup_bilinear(pyramid[lv + 1], u[sel], v[sel]) * f
        out[sel] = z
    return out
