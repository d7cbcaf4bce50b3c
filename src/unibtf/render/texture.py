"""The latent texture lookup convention, shared by every renderer and exporter.

Latent maps are (H, W, k) arrays; u runs along columns (column 0 = smallest u), v along
rows with row 0 at the top (largest v), texel centres at ((j + 0.5) / W, 1 - (i + 0.5) / H),
bilinear filtering with repeat wrap. This equals
``torch.nn.functional.grid_sample(..., mode="bilinear", align_corners=False)`` on the
map flipped to v-up, and is what the Mitsuba plugin and the WebGL viewer must match.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["lookup_bilinear", "_lookup_bilinear_reference"]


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
    acc = 0.0
    for di, wy in ((0, 1 - fy), (1, fy)):
        for dj, wx in ((0, 1 - fx), (1, fx)):
            acc = acc + wy * wx * latents[(i0 + di) % h, (j0 + dj) % w].astype(np.float64)
    return acc
