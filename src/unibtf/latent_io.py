"""Latent maps on disk: multi-channel OpenEXR, .npy and .safetensors, written atomically.

A latent map is an ``(H, W, k)`` float32 array (one latent vector per texel, row 0 at
the top, docs/conventions.md). Three file kinds, chosen by the suffix:

- ``.exr``: one scanline OpenEXR image with k FLOAT channels named ``latent.000`` ..
  ``latent.{k-1:03d}`` (zero-padded, so that the sorted channel order, the order
  OpenEXR stores them in, is the latent order), ZIP compressed, lossless. The metadata
  dict is a JSON string in the header attribute ``unibtf``.
- ``.npy``: the array itself; the metadata goes to ``NAME.npy.json`` beside it.
- ``.safetensors``: one tensor ``latents``; metadata as JSON under the key ``unibtf``.

`write_latents(path, latents, meta)` / `read_latents(path) -> (latents, meta)`.
`write_rgb_image` writes what the decoder makes of them: ``.exr`` (linear float RGB),
``.png`` (8-bit sRGB after an exposure) or ``.npy``. Files appear whole or not at all
(`unibtf.atomic`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .atomic import atomic_output, atomic_write_text
from .errors import UnibtfError

__all__ = ["write_latents", "read_latents", "write_rgb_image", "LATENT_SUFFIXES",
           "IMAGE_SUFFIXES", "channel_names", "check_latent_values", "LATENT_LIMIT"]

LATENT_SUFFIXES = (".exr", ".npy", ".safetensors")
IMAGE_SUFFIXES = (".exr", ".png", ".npy")
_META_KEY = "unibtf"
LATENT_LIMIT = 1e4
"""Largest |z| a latent map may hold. The shipped encoders (k = 8..256, whitened
universal-PCA coefficients; measured 2026-12-18) give |z| <= 15.6 on all 84 procedural
materials of data/db (3.7 at k = 8, 12.1 at k = 32) and at most 20.4 for constant
radiance 1e6, and mipmaps, blends and quilts only average or copy latents, so 1e4 is
over two orders of magnitude above anything an encoder makes, yet far below where the
float32 decoder overflows (1e30 decodes to Inf). Values beyond it are damage, not a
material."""
_CHANNEL_PREFIX = "latent."


def channel_names(k: int) -> list[str]:
    """EXR channel names of a k-channel latent map; sorted order == latent order."""
    width = max(3, len(str(k - 1)))
    return [f"{_CHANNEL_PREFIX}{i:0{width}d}" for i in range(k)]


def _suffix(path: Path) -> str:
    s = path.suffix.lower()
    if s not in LATENT_SUFFIXES:
        raise UnibtfError(f"{path}: unknown latent-map file kind {path.suffix!r}; use one of "
                          f"{', '.join(LATENT_SUFFIXES)}")
    return s


def check_latent_values(lat: np.ndarray, source=None) -> np.ndarray:
    """Refuse (H, W, k) maps holding NaN, Inf or |z| > `LATENT_LIMIT`: the error names
    ``source`` (a file) and the first bad texel (row y, column x, channel), row-major."""
    ok = np.abs(lat) <= LATENT_LIMIT  # NaN compares False
    if ok.all():
        return lat
    y, x, c = (int(i) for i in np.argwhere(~ok)[0])
    count = int(ok.size - np.count_nonzero(ok))
    prefix = f"{source}: " if source is not None else ""
    plural = "s" if count > 1 else ""
    raise UnibtfError(f"{prefix}latent maps hold {float(lat[y, x, c]):.6g} at texel "
                      f"(y {y}, x {x}), channel {c} ({count} bad value{plural}); latents must "
                      f"be finite with |z| <= {LATENT_LIMIT:g}")


def _check_latents(latents) -> np.ndarray:
    lat = np.asarray(latents)
    if lat.ndim != 3 or lat.shape[2] < 1 or lat.shape[0] < 1 or lat.shape[1] < 1:
        raise UnibtfError(f"latent maps must have shape (H, W, k), got {lat.shape}")
    lat = np.ascontiguousarray(lat, dtype=np.float32)
    if not np.isfinite(lat).all():
        raise UnibtfError("latent maps contain NaN or Inf; refusing to write them")
    return lat


def write_latents(path: str | os.PathLike, latents, meta: dict | None = None) -> Path:
    """Write ``(H, W, k)`` latent maps to ``path`` (.exr, .npy or .safetensors); atomic."""
    path = Path(path)
    kind = _suffix(path)
    lat = _check_latents(latents)
    meta = dict(meta or {})
    meta.setdefault("latent_size", int(lat.shape[2]))
    meta_json = json.dumps(meta, default=str, sort_keys=True)
    if kind == ".exr":
        import OpenEXR

        names = channel_names(lat.shape[2])
        channels = {name: np.ascontiguousarray(lat[:, :, i]) for i, name in enumerate(names)}
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                  _META_KEY: meta_json}
        with atomic_output(path) as tmp:
            with OpenEXR.File(header, channels) as f:
                f.write(str(tmp))
    elif kind == ".npy":
        with atomic_output(path) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, lat)
        atomic_write_text(_npy_meta_path(path), meta_json + "\n")
    else:
        from safetensors.numpy import save_file

        with atomic_output(path) as tmp:
            save_file({"latents": lat}, str(tmp), metadata={_META_KEY: meta_json})
    return path


def _npy_meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".json")


def read_latents(path: str | os.PathLike, check: bool = True) -> tuple[np.ndarray, dict]:
    """Read latent maps -> ``((H, W, k) float32, meta dict)``.

    ``check``: refuse NaN, Inf and |z| > `LATENT_LIMIT` (`check_latent_values`); only
    ``unibtf info``, which reports what a file holds, reads without it."""
    path = Path(path)
    kind = _suffix(path)
    if not path.is_file():
        raise UnibtfError(f"{path}: no such latent-map file")
    try:
        if kind == ".exr":
            lat, meta_json = _read_exr(path)
        elif kind == ".npy":
            lat = np.load(path, allow_pickle=False)
            mp = _npy_meta_path(path)
            meta_json = mp.read_text() if mp.is_file() else "{}"
        else:
            from safetensors import safe_open

            with safe_open(str(path), framework="numpy") as f:
                if "latents" not in f.keys():
                    raise UnibtfError(f"{path}: no tensor named 'latents' (has {list(f.keys())})")
                lat = f.get_tensor("latents")
                meta_json = (f.metadata() or {}).get(_META_KEY, "{}")
    except UnibtfError:
        raise
    except Exception as e:  # noqa: BLE001 - the readers raise many kinds
        raise UnibtfError(f"{path}: cannot read latent maps ({type(e).__name__}: {e})") from None
    try:
        meta = json.loads(meta_json)
    except json.JSONDecodeError as e:
        raise UnibtfError(f"{path}: latent-map metadata is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise UnibtfError(f"{path}: latent-map metadata must be a JSON object, got "
                          f"{type(meta).__name__}")
    if np.asarray(lat).dtype.kind not in "fiu":
        raise UnibtfError(f"{path}: latent maps must hold numbers, the file holds dtype "
                          f"{np.asarray(lat).dtype}")
    lat = np.asarray(lat, dtype=np.float32)
    if lat.ndim != 3 or 0 in lat.shape:
        raise UnibtfError(f"{path}: latent maps must be (H, W, k), file holds {lat.shape}")
    if check:
        check_latent_values(lat, path)
    return lat, meta


def _read_exr(path: Path) -> tuple[np.ndarray, str]:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as f:
        header = f.header()
        channels = f.channels()
        names = sorted(n for n in channels if n.startswith(_CHANNEL_PREFIX))
        if not names:
            raise UnibtfError(f"{path}: no '{_CHANNEL_PREFIX}NNN' channels; not a latent map "
                              f"(channels: {sorted(channels)[:6]})")
        expected = channel_names(len(names))
        if names != expected:
            raise UnibtfError(f"{path}: latent channels are not {expected[0]}..{expected[-1]} "
                              f"without gaps (found {names[:3]}...)")
        lat = np.stack([np.asarray(channels[n].pixels, dtype=np.float32) for n in names], axis=-1)
        meta = header.get(_META_KEY, "{}")
    if isinstance(meta, bytes):
        meta = meta.decode()
    return lat, str(meta)


def write_rgb_image(path: str | os.PathLike, rgb, exposure: float = 1.0) -> Path:
    """Write an ``(H, W, 3)`` linear-RGB image: ``.exr`` float (exposure ignored), ``.png``
    8-bit sRGB of ``rgb * exposure`` clipped to [0, 1], or ``.npy``; atomic."""
    path = Path(path)
    img = np.asarray(rgb, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise UnibtfError(f"an RGB image must be (H, W, 3), got {img.shape}")
    kind = path.suffix.lower()
    if kind not in IMAGE_SUFFIXES:
        raise UnibtfError(f"{path}: unknown image kind {path.suffix!r}; use one of "
                          f"{', '.join(IMAGE_SUFFIXES)}")
    with atomic_output(path) as tmp:
        if kind == ".exr":
            import OpenEXR

            header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
            with OpenEXR.File(header, {"RGB": np.ascontiguousarray(img)}) as f:
                f.write(str(tmp))
        elif kind == ".png":
            from PIL import Image

            x = np.clip(img.astype(np.float64) * exposure, 0.0, 1.0)
            srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
            Image.fromarray(np.round(srgb * 255).astype(np.uint8), "RGB").save(tmp, format="PNG")
        else:
            with open(tmp, "wb") as fh:
                np.save(fh, img)
    return path
