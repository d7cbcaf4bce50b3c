"""Reader of UTIA-style BTF image folders: one image per (light, view) pair.

Names (docs/formats.md): ``tl{theta_l:03d}_pl{phi_l:03d}_tv{theta_v:03d}_pv{phi_v:03d}.{png,exr}``
in integer degrees, either all in one folder or in one subfolder per view named
``tv{theta_v:03d}_pv{phi_v:03d}/`` (inside which a file may carry the full name or only
``tl{..}_pl{..}.png``; a full name that contradicts its folder is an error). PNG is
sRGB (8 or 16 bit) and linearised; EXR (and Radiance ``.hdr``) is linear float. Files
not named like this are ignored. The sampling comes from the names (see `image_set`);
missing combinations, duplicate angles (e.g. the same pair as .png and .exr), theta
above 90 or phi of 360 and more, images of different sizes, files larger than their
header implies and NaN/Inf values are `BtfFormatError`s naming the images.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..btf import Btf, BtfMetadata
from ..errors import BtfFormatError
from .image_set import (
    DEFAULT_CACHE_BYTES,
    ImageSetBtf,
    NamedImage,
    describe_image_set,
    read_limited,
)
from .images import IMAGE_EXTENSIONS

__all__ = ["sniff", "open_btf", "describe", "UtiaBtf", "scan_folder"]

_FULL_RE = re.compile(r"^tl(\d{1,3})_pl(\d{1,3})_tv(\d{1,3})_pv(\d{1,3})$", re.IGNORECASE)
_LIGHT_RE = re.compile(r"^tl(\d{1,3})_pl(\d{1,3})$", re.IGNORECASE)
_VIEW_DIR_RE = re.compile(r"^tv(\d{1,3})_pv(\d{1,3})$", re.IGNORECASE)


def _named_image(angles: tuple, p: Path) -> NamedImage:
    """The image file ``p`` with readers that read no more than asked."""
    def stream(fn):
        try:
            with p.open("rb") as fh:
                return fn(fh)
        except OSError as e:
            raise BtfFormatError(p, f"cannot read image ({e.strerror or e})") from None

    def read(limit: int) -> bytes:
        return stream(lambda fh: read_limited(fh.read, limit, str(p)))

    try:
        size = p.stat().st_size
    except OSError as e:
        raise BtfFormatError(p, f"cannot read image ({e.strerror or e})") from None
    return NamedImage(angles, str(p), read, lambda n: stream(lambda fh: fh.read(n)), size)


def _is_image(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS


def scan_folder(path: Path) -> tuple[list[NamedImage], str]:
    """The named images of a UTIA folder and its layout ("flat" or "per-view folders")."""
    images: list[NamedImage] = []
    layouts = set()
    for p in sorted(path.iterdir()):
        if _is_image(p):
            m = _FULL_RE.match(p.stem)
            if m:
                images.append(_named_image(tuple(int(g) for g in m.groups()), p))
                layouts.add("flat")
        elif p.is_dir():
            mv = _VIEW_DIR_RE.match(p.name)
            if not mv:
                continue
            view = tuple(int(g) for g in mv.groups())
            for q in sorted(p.iterdir()):
                if not _is_image(q):
                    continue
                m = _FULL_RE.match(q.stem)
                if m:
                    a = tuple(int(g) for g in m.groups())
                    if a[2:] != view:
                        raise BtfFormatError(q, f"file name says view tv{a[2]:03d} pv{a[3]:03d} "
                                                f"but it lies in folder {p.name}/")
                else:
                    ml = _LIGHT_RE.match(q.stem)
                    if not ml:
                        continue
                    a = tuple(int(g) for g in ml.groups()) + view
                images.append(_named_image(a, q))
                layouts.add("per-view folders")
    return images, " + ".join(sorted(layouts)) or "empty"


class UtiaBtf(ImageSetBtf):
    """A lazy `Btf` over a UTIA image folder."""

    def __init__(self, path: str | Path, cache_bytes: int = DEFAULT_CACHE_BYTES):
        path = Path(path)
        if not path.is_dir():
            raise BtfFormatError(path, "a UTIA BTF is a folder of images")
        images, layout = scan_folder(path)
        exts = sorted({Path(i.label).suffix.lower().lstrip(".") for i in images})
        super().__init__(path, images, f"UTIA image folder ({layout}; {', '.join(exts)})",
                         BtfMetadata(name=path.name), cache_bytes=cache_bytes)


def sniff(path: Path) -> bool:
    """True when ``path`` is a folder of UTIA-named images."""
    if not path.is_dir():
        return False
    for p in path.iterdir():
        if p.suffix.lower() in IMAGE_EXTENSIONS and _FULL_RE.match(p.stem):
            return True
        if p.is_dir() and _VIEW_DIR_RE.match(p.name):
            return True
    return False


def open_btf(path: Path) -> Btf:
    """Open the UTIA image folder at ``path`` as a lazy `Btf`."""
    return UtiaBtf(path)


def describe(path: Path) -> dict:
    """Facts about the folder at ``path`` (`unibtf.describe`)."""
    with UtiaBtf(path) as b:
        return describe_image_set(b)
