"""Texture synthesis on latent maps by image quilting (Efros & Freeman, SIGGRAPH 2001).

The output is laid out as a grid of square patches of side ``patch`` that overlap
their left and top neighbours by ``overlap`` texels. For each grid position, every
``patch x patch`` window of the source (no wrap) is a candidate; its error is the sum
of squared latent differences over the overlap with what is already placed (left strip,
top strip, or both). All candidates' errors come from one correlation pass:
``SSD = sum M S^2 - 2 sum M S T + sum M T^2`` with the overlap mask M, the source S
and the template T, via ``torch.nn.functional.conv2d`` (no loop over candidates).
One candidate is drawn at random among those within ``(1 + tolerance)`` of the best.
The patch is then cut along the minimum-error boundary: dynamic programming over the
per-texel overlap error, a vertical path in the left strip and a horizontal path in
the top strip; texels on the new side of both cuts take the new patch, the others keep
what was there. No feathering: every output texel is exactly one source texel, which
`QuiltResult.source_yx` records (the tests check it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import UnibtfError

__all__ = ["QuiltResult", "quilt_latents", "minimum_error_cut", "default_patch_size",
           "synthesis_scene", "write_synthesis",
           "DEFAULT_FACTOR"]

DEFAULT_FACTOR = 5
MAX_OUTPUT_TEXELS = 1 << 24
"""Largest quilt (H x W texels) made: 4096 x 4096 x k = 32 float32 is 2 GiB."""
"""Default enlargement of `quilt_latents` (output side = factor x source side)."""


@dataclass
class QuiltResult:
    """A quilted latent map and where each of its texels came from."""

    latents: np.ndarray
    """(H_out, W_out, k) float32."""
    source_yx: np.ndarray
    """(H_out, W_out, 2) int64: the source texel (row, column) each output texel copies."""
    placements: list[tuple[int, int, int, int]]
    """(out_row, out_col, src_row, src_col) of every placed patch, in order."""
    patch: int
    overlap: int


def default_patch_size(height: int, width: int) -> tuple[int, int]:
    """Patch side about a third of the smaller source side (at least 4), overlap 1/4 of it."""
    side = max(4, min(height, width) // 3)
    side = min(side, height, width)
    return side, max(1, side // 4)


def minimum_error_cut(err: np.ndarray) -> np.ndarray:
    """Minimum-error vertical path through ``err`` (rows, cols) -> (rows,) column per row.

    Dynamic programming: cost[r, c] = err[r, c] + min(cost[r-1, c-1 .. c+1]); the path is
    traced back from the cheapest last-row entry. Loops over rows, vectorised over columns.
    """
    rows, cols = err.shape
    cost = np.asarray(err, dtype=np.float64).copy()
    back = np.zeros((rows, cols), dtype=np.int64)
    for r in range(1, rows):
        prev = np.pad(cost[r - 1], 1, constant_values=np.inf)  # (cols + 2,)
        choices = np.stack([prev[:-2], prev[1:-1], prev[2:]])  # left, same, right
        arg = np.argmin(choices, axis=0)
        back[r] = np.arange(cols) + arg - 1
        cost[r] += choices[arg, np.arange(cols)]
    path = np.empty(rows, dtype=np.int64)
    path[-1] = int(np.argmin(cost[-1]))
    for r in range(rows - 1, 0, -1):
        path[r - 1] = back[r, path[r]]
    return path


def _candidate_errors(src: torch.Tensor, src_sq: torch.Tensor, template: torch.Tensor,
                      mask: torch.Tensor) -> torch.Tensor:
    """SSD of every source window against the masked template.

    src [1, k, H, W], src_sq [1, 1, H, W] (sum over k of src^2), template [k, p, p],
    mask [p, p] -> [H - p + 1, W - p + 1].
    """
    mt = (template * mask)[None]  # [1, k, p, p]
    cross = F.conv2d(src, mt)[0, 0]
    msq = F.conv2d(src_sq, mask[None, None])[0, 0]
    tsq = float((mask * (template ** 2).sum(0)).sum())
    return msq - 2 * cross + tsq


def _quilt_sizes(h: int, w: int, factor: float, out_size: tuple[int, int] | None,
                 patch: int | None, overlap: int | None, seed: int) -> tuple[int, int, int, int]:
    """The checked output size and patch geometry of `quilt_latents` for an H x W source:
    (out rows, out cols, patch, overlap); a UnibtfError naming the bad argument."""
    if out_size is None:
        if not (np.isfinite(factor) and factor > 0):
            raise UnibtfError(f"enlargement factor must be a finite number > 0, got {factor}")
        out_size = (int(round(h * factor)), int(round(w * factor)))
    oh, ow = (int(s) for s in out_size)
    if oh < 1 or ow < 1:
        raise UnibtfError(f"output size must be positive, got {out_size}")
    if oh * ow > MAX_OUTPUT_TEXELS:
        raise UnibtfError(f"output of {oh} x {ow} texels is more than the "
                          f"{MAX_OUTPUT_TEXELS:,} this quilts (4096 x 4096); use a smaller factor")
    if not 0 <= int(seed) < 2 ** 63:
        raise UnibtfError(f"seed must be a non-negative integer, got {seed}")
    dp, do = default_patch_size(h, w)
    patch = int(patch or dp)
    overlap = int(do if overlap is None else overlap)
    if not (1 <= patch <= min(h, w)):
        raise UnibtfError(f"patch size {patch} must be between 1 and the source's smaller "
                          f"side {min(h, w)}")
    if not (0 <= overlap < patch):
        raise UnibtfError(f"overlap {overlap} must be >= 0 and smaller than the patch {patch}")
    return oh, ow, patch, overlap


def quilt_latents(latents, factor: float = DEFAULT_FACTOR, out_size: tuple[int, int] | None = None,
                  patch: int | None = None, overlap: int | None = None,
                  tolerance: float = 0.1, seed: int = 0, progress: bool = False) -> QuiltResult:
    """Enlarge latent maps (H, W, k) by image quilting -> `QuiltResult`.

    ``out_size`` (rows, cols) overrides ``factor`` (output = round(factor x source)).
    ``patch`` / ``overlap`` default to `default_patch_size`.
    """
    src_np = np.asarray(latents, dtype=np.float32)
    if src_np.ndim != 3:
        raise UnibtfError(f"latent maps must be (H, W, k), got {src_np.shape}")
    h, w, k = src_np.shape
    oh, ow, patch, overlap = _quilt_sizes(h, w, factor, out_size, patch, overlap, seed)
    rng = np.random.default_rng(seed)
    step = patch - overlap
    ny = max(1, int(np.ceil((oh - overlap) / step)))
    nx = max(1, int(np.ceil((ow - overlap) / step)))
    ch, cw = (ny - 1) * step + patch, (nx - 1) * step + patch  # canvas, cropped at the end
    canvas = np.zeros((ch, cw, k), dtype=np.float32)
    owner = np.zeros((ch, cw, 2), dtype=np.int64)
    src64 = torch.from_numpy(src_np.astype(np.float64)).permute(2, 0, 1)[None]  # [1, k, H, W]
    src_sq = (src64 ** 2).sum(1, keepdim=True)  # [1, 1, H, W]
    yy, xx = np.meshgrid(np.arange(patch), np.arange(patch), indexing="ij")
    placements = []
    cells = [(i, j) for i in range(ny) for j in range(nx)]
    if progress:
        from tqdm import tqdm

        cells = tqdm(cells, desc="quilt", unit="patch")
    for i, j in cells:
        y0, x0 = i * step, j * step
        mask = np.zeros((patch, patch))
        if j > 0:
            mask[:, :overlap] = 1
        if i > 0:
            mask[:overlap, :] = 1
        if mask.any():
            template = torch.from_numpy(canvas[y0:y0 + patch, x0:x0 + patch].astype(np.float64))
            err = _candidate_errors(src64, src_sq, template.permute(2, 0, 1),
                                    torch.from_numpy(mask)).numpy()
            err = np.maximum(err, 0.0)
            ok = np.argwhere(err <= err.min() * (1 + tolerance) + 1e-12)
            sy, sx = ok[rng.integers(len(ok))]
        else:
            sy = rng.integers(h - patch + 1)
            sx = rng.integers(w - patch + 1)
        new = src_np[sy:sy + patch, sx:sx + patch]  # (p, p, k)
        take = np.ones((patch, patch), dtype=bool)
        if overlap and (i > 0 or j > 0):
            diff = ((canvas[y0:y0 + patch, x0:x0 + patch] - new) ** 2).sum(-1)  # (p, p)
            if j > 0:  # vertical cut in the left strip: left of it keeps the old texels
                path = minimum_error_cut(diff[:, :overlap])
                take &= xx >= path[:, None]
            if i > 0:  # horizontal cut in the top strip
                path = minimum_error_cut(diff[:overlap, :].T)
                take &= yy >= path[None, :]
        region = (slice(y0, y0 + patch), slice(x0, x0 + patch))
        canvas[region][take] = new[take]
        owner[region][take] = np.stack([sy + yy, sx + xx], -1)[take]
        placements.append((int(y0), int(x0), int(sy), int(sx)))
    return QuiltResult(canvas[:oh, :ow].copy(), owner[:oh, :ow].copy(), placements,
                       patch, overlap)


def synthesis_scene(pixels: int, tiling: float = 1.0):
    """Top-down orthographic view of the whole plane, a point light above one corner."""
    from ..render.scene import CameraSpec, LightSpec, SceneSpec

    return SceneSpec(shape="plane", width=pixels, height=pixels, tiling=(tiling, tiling),
                     camera=CameraSpec(origin=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0),
                                       up=(0.0, 1.0, 0.0), orthographic=True, ortho_size=2.0),
                     light=LightSpec(kind="point", position=(1.2, 1.0, 2.5), intensity=8.0))


def write_synthesis(out_dir, latents, codec=None, factor: float = DEFAULT_FACTOR,
                    patch: int | None = None, overlap: int | None = None, seed: int = 0,
                    pixels: int = 320, name: str = "", progress: bool = False):
    """Quilt ``latents`` and write ``quilt.exr`` (latent maps) and, with a codec,
    ``fig10.png``: the source tiled ``factor`` times | the quilt, on the same plane.
    Returns (paths, QuiltResult)."""
    from pathlib import Path

    from .source import write_latent_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    res = quilt_latents(latents, factor=factor, patch=patch, overlap=overlap, seed=seed,
                        progress=progress)
    meta = {"name": f"{name}_quilt" if name else "quilt", "source": name, "factor": factor,
            "patch": res.patch, "overlap": res.overlap, "seed": seed}
    paths = [write_latent_file(out_dir / "quilt.exr", res.latents, meta)]
    if codec is not None:
        from ..render.point_light import render_point_light
        from ..render.tonemap import auto_exposure, write_png

        h, w = np.shape(latents)[:2]
        tiles = res.latents.shape[0] / h
        tiled = render_point_light(codec, latents, synthesis_scene(pixels, tiles))
        quilt = render_point_light(codec, res.latents, synthesis_scene(pixels, 1.0))
        gap = np.ones((pixels, 4, 3), dtype=np.float32) * 1e3
        exposure = auto_exposure(np.concatenate([tiled, quilt], axis=1))
        p = out_dir / "fig10.png"
        write_png(p, np.concatenate([tiled, gap, quilt], axis=1), exposure)
        paths.append(p)
    return paths, res
