"""Periodic pattern primitives on the unit tile: the building blocks of height fields.

Everything here is a function of continuous tile coordinates (u, v) in [0, 1), so a
pattern drawn with a given random generator is the same at every resolution, and
everything is periodic on the tile (integer lattice frequencies only), so materials tile
seamlessly and ray marching may wrap around. Grids are ``[row, col]`` arrays with row 0
at the top (largest v), column 0 at the smallest u (docs/conventions.md).

Also owns the grid operations on such fields: normals from heights, periodic Gaussian
blur (FFT), and bilinear sampling with wrap-around (torch, used by the renderer).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "tile_coords", "value_noise", "fbm", "streak_noise", "worley", "smoothstep",
    "height_normals", "gaussian_blur", "sample_wrapped",
]


def tile_coords(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre tile coordinates ``(u, v)``, each ``(R, R)`` float64, row 0 = top."""
    c = (np.arange(resolution) + 0.5) / resolution
    u = np.broadcast_to(c[None, :], (resolution, resolution))
    v = np.broadcast_to(1.0 - c[:, None], (resolution, resolution))
    return u, v


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step: 0 below ``e0``, 1 above ``e1``, smooth between."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _fade(t: np.ndarray) -> np.ndarray:
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def value_noise(u: np.ndarray, v: np.ndarray, fu: int, fv: int,
                rng: np.random.Generator) -> np.ndarray:
    """Periodic value noise in [-1, 1] on an ``fu x fv`` lattice (quintic interpolation).

    ``u, v`` may be any real coordinates; the pattern has period 1/fu... in lattice
    units, i.e. period 1 in (u, v) when fu, fv are integers.
    """
    fu, fv = int(fu), int(fv)
    lattice = rng.uniform(-1.0, 1.0, size=(fv, fu))
    x = np.asarray(u) * fu
    y = np.asarray(v) * fv
    x0 = np.floor(x)
    y0 = np.floor(y)
    tx = _fade(x - x0)
    ty = _fade(y - y0)
    i0 = np.mod(x0.astype(np.int64), fu)
    j0 = np.mod(y0.astype(np.int64), fv)
    i1 = np.mod(i0 + 1, fu)
    j1 = np.mod(j0 + 1, fv)
    a = lattice[j0, i0] * (1 - tx) + lattice[j0, i1] * tx
    b = lattice[j1, i0] * (1 - tx) + lattice[j1, i1] * tx
    return a * (1 - ty) + b * ty


def fbm(u, v, base: int, octaves: int, rng: np.random.Generator, gain: float = 0.5,
        aspect: tuple[int, int] = (1, 1)) -> np.ndarray:
    """Fractal sum of value noise, roughly in [-1, 1]; frequencies base * 2^k * aspect."""
    total = np.zeros(np.broadcast(u, v).shape)
    amp, norm = 1.0, 0.0
    for k in range(octaves):
        f = base * 2 ** k
        total += amp * value_noise(u, v, f * aspect[0], f * aspect[1], rng)
        norm += amp
        amp *= gain
    return total / norm


def streak_noise(u, v, direction: tuple[int, int], long_freq: int, short_freq: int,
                 rng: np.random.Generator) -> np.ndarray:
    """Noise stretched along an integer lattice direction ``(a, b)`` (fibres, grain).

    The coordinates are sheared by the integer matrix ``[[a, b], [-b, a]]``, which keeps
    the pattern periodic on the tile; ``long_freq`` is the (low) frequency along the
    streaks, ``short_freq`` the (high) one across them.
    """
    a, b = direction
    s = a * u + b * v
    t = -b * u + a * v
    return value_noise(s, t, long_freq, short_freq, rng)


def worley(u, v, cells: int, rng: np.random.Generator, jitter: float = 0.8
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Periodic cellular noise on a ``cells x cells`` jittered grid.

    Returns ``(f1, f2, cell_id)``: distances (tile units times ``cells``) to the nearest
    and second-nearest feature point, and the flat index of the nearest cell.
    """
    pts = 0.5 + jitter * rng.uniform(-0.5, 0.5, size=(cells, cells, 2))  # [cy, cx, (x, y)]
    x = np.asarray(u) * cells
    y = np.asarray(v) * cells
    cx = np.floor(x).astype(np.int64)
    cy = np.floor(y).astype(np.int64)
    best1 = np.full(x.shape, np.inf)
    best2 = np.full(x.shape, np.inf)
    best_id = np.zeros(x.shape, np.int64)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            nx = cx + dx
            ny = cy + dy
            wx = np.mod(nx, cells)
            wy = np.mod(ny, cells)
            p = pts[wy, wx]
            d = np.hypot(nx + p[..., 0] - x, ny + p[..., 1] - y)
            closer = d < best1
            best2 = np.where(closer, best1, np.minimum(best2, d))
            best_id = np.where(closer, wy * cells + wx, best_id)
            best1 = np.where(closer, d, best1)
    return best1, best2, best_id


def height_normals(height: np.ndarray) -> np.ndarray:
    """Unit normals ``(R, R, 3)`` of a periodic height field ``(R, R)`` in tile units."""
    r = height.shape[0]
    dh_dcol = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) * 0.5 * r
    dh_drow = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) * 0.5 * r
    dh_du = dh_dcol
    dh_dv = -dh_drow  # rows run towards smaller v
    n = np.stack([-dh_du, -dh_dv, np.ones_like(height)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def gaussian_blur(field: np.ndarray, sigma_px: float) -> np.ndarray:
    """Periodic Gaussian blur over the first two axes after any leading batch axes.

    ``field`` is ``(..., R, R)`` or, when ``channels_last``-shaped ``(..., R, R, C)``
    is wanted, move the channel axis first. ``sigma_px`` is in pixels; 0 returns a copy.
    """
    if sigma_px <= 0:
        return field.copy()
    r0, r1 = field.shape[-2], field.shape[-1]
    f0 = np.fft.fftfreq(r0)[:, None]
    f1 = np.fft.rfftfreq(r1)[None, :]
    kernel = np.exp(-2.0 * (np.pi * sigma_px) ** 2 * (f0 ** 2 + f1 ** 2))
    spec = np.fft.rfft2(field, axes=(-2, -1))
    return np.fft.irfft2(spec * kernel, s=(r0, r1), axes=(-2, -1)).astype(field.dtype)


def sample_wrapped(field: torch.Tensor, cols: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup with wrap-around.

    ``field`` is ``(R, R)`` or ``(R, R, C)``; ``cols, rows`` are float pixel coordinates
    of any equal shape S (pixel centres at integers). Returns ``S`` or ``S + (C,)``.
    """
    r_rows, r_cols = field.shape[0], field.shape[1]
    c0 = torch.floor(cols)
    r0 = torch.floor(rows)
    fc = cols - c0
    fr = rows - r0
    c0i = torch.remainder(c0.long(), r_cols)
    r0i = torch.remainder(r0.long(), r_rows)
    c1i = torch.remainder(c0i + 1, r_cols)
    r1i = torch.remainder(r0i + 1, r_rows)
    if field.dim() == 3:
        fc = fc[..., None]
        fr = fr[..., None]
    a = field[r0i, c0i] * (1 - fc) + field[r0i, c1i] * fc
    b = field[r1i, c0i] * (1 - fc) + field[r1i, c1i] * fc
    return a * (1 - fr) + b * fr
