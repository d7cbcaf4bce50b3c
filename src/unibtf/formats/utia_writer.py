"""Writer of UTIA-style BTF image folders, the layout `unibtf.formats.utia` reads.

`write_utia_folder` writes one linear float image per (light, view) pair, named
``tl{theta_l:03d}_pl{phi_l:03d}_tv{theta_v:03d}_pv{phi_v:03d}.{exr,hdr}`` in integer
degrees, either all in one folder (``layout="flat"``) or in one subfolder per view
``tv{theta_v:03d}_pv{phi_v:03d}/`` holding ``tl{..}_pl{..}.{ext}`` (``"per-view"``).

- The names carry the sampling, so every angle must be an integer number of degrees
  (to within `ANGLE_TOL_DEG`); a sampling that is not (UBO2014's 52.5 deg ring, a sparse
  capture) is refused, naming the first pair that is not. Rings81 qualifies. The
  azimuth of a direction at the pole is written as 0; 360 as 0. Two pairs with the same
  names are refused.
- ``image_format="exr"``: OpenEXR, float32 R, G, B, ZIP compressed (lossless);
  ``"hdr"``: Radiance RGBE (`images.write_rgbe`, 8-bit mantissas: about 1/128 of a
  pixel's largest channel). Values must be finite; RGBE also needs them non-negative.
- The folder appears whole or not at all (`atomic.atomic_output_dir`); an existing
  folder at ``path`` is replaced in one step.
- Image rows are texel rows (row 0 = top), as the reader returns them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_output_dir
from ..btf import ArrayBtf, Btf
from ..errors import UnibtfError
from ..sampling import Sampling
from .images import write_rgbe

__all__ = ["write_utia_folder", "utia_angles", "ANGLE_TOL_DEG", "IMAGE_FORMATS", "LAYOUTS"]

ANGLE_TOL_DEG = 1e-6
"""How far from an integer number of degrees an angle may be to be named by it."""
IMAGE_FORMATS = ("exr", "hdr")
LAYOUTS = ("flat", "per-view")
_POLE_DEG = 1e-6  # theta below this: the azimuth is undefined and written as 0


def utia_angles(sampling: Sampling, where: str = "sampling") -> np.ndarray:
    """``(n, 4)`` int64 (theta_l, phi_l, theta_v, phi_v) in degrees of every pair, or a
    `UnibtfError` naming the first pair whose angle is not an integer number of degrees
    or whose rounded angles repeat another pair's."""
    tl, pl, tv, pv = sampling.degrees()
    pl = np.where(tl < _POLE_DEG, 0.0, pl)
    pv = np.where(tv < _POLE_DEG, 0.0, pv)
    a = np.stack([tl, pl, tv, pv], axis=1)  # (n, 4) float64
    rounded = np.rint(a)
    off = np.abs(a - rounded) > ANGLE_TOL_DEG
    if off.any():
        i, k = (int(x) for x in np.argwhere(off)[0])
        names = ("light theta", "light phi", "view theta", "view phi")
        raise UnibtfError(
            f"{where}: pair {i} has {names[k]} {a[i, k]:.6f} deg, not an integer number of "
            f"degrees ({int(off.any(axis=1).sum())} of {len(a)} pairs are not); UTIA folders "
            "name images by integer degrees: write this sampling as a container or DFMF")
    out = rounded.astype(np.int64)
    out[:, 1] %= 360
    out[:, 3] %= 360
    _, first, counts = np.unique(out, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        dup = out[first[np.argmax(counts > 1)]]
        same = np.flatnonzero((out == dup).all(axis=1))
        raise UnibtfError(f"{where}: pairs {int(same[0])} and {int(same[1])} both round to "
                          f"tl{dup[0]:03d} pl{dup[1]:03d} tv{dup[2]:03d} pv{dup[3]:03d}")
    return out


def _write_exr(path: Path, image: np.ndarray) -> None:
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(image, dtype=np.float32)}) as f:
        f.write(str(path))


def write_utia_folder(path: str | os.PathLike, btf: Btf | np.ndarray, image_format: str = "exr",
                      layout: str = "flat", sampling: Sampling | None = None,
                      progress: bool = False) -> Path:
    """Write ``btf`` (a `Btf`, or an ``(H, W, n, 3)`` array with its ``sampling``) as a
    UTIA image folder at ``path``; atomic. Returns the folder."""
    path = Path(path)
    if image_format not in IMAGE_FORMATS:
        raise UnibtfError(f"{path}: image_format must be one of {', '.join(IMAGE_FORMATS)}, "
                          f"got {image_format!r}")
    if layout not in LAYOUTS:
        raise UnibtfError(f"{path}: layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if not isinstance(btf, Btf):
        if sampling is None:
            raise UnibtfError(f"{path}: an array needs its sampling= (the light, view pairs)")
        btf = ArrayBtf(np.asarray(btf), sampling)
    angles = utia_angles(btf.sampling, where=str(path))
    pairs = range(len(angles))
    if progress:
        from tqdm import tqdm

        pairs = tqdm(pairs, desc=f"write {path.name}", unit="image")
    with atomic_output_dir(path) as tmp:
        for i in pairs:
            tl, pl, tv, pv = (int(x) for x in angles[i])
            image = np.asarray(btf.image(i), dtype=np.float32)  # (H, W, 3), row 0 = top
            if not np.isfinite(image).all():
                raise UnibtfError(f"{path}: pair {i} (tl{tl:03d} pl{pl:03d} tv{tv:03d} "
                                  f"pv{pv:03d}) holds NaN or Inf; refusing to write it")
            light = f"tl{tl:03d}_pl{pl:03d}"
            view = f"tv{tv:03d}_pv{pv:03d}"
            if layout == "flat":
                target = tmp / f"{light}_{view}.{image_format}"
            else:
                (tmp / view).mkdir(exist_ok=True)
                target = tmp / view / f"{light}.{image_format}"
            if image_format == "exr":
                _write_exr(target, image)
            else:
                if image.min() < 0:
                    raise UnibtfError(f"{path}: pair {i} holds negative values "
                                      f"({float(image.min()):.4g}); Radiance HDR stores "
                                      "non-negative values only: write EXR")
                target.write_bytes(write_rgbe(image))
    return path
