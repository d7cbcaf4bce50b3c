"""Reader of UBO2003 / ATRIUM BTF zips: one image per (light, view) pair.

Members are named like ``00008 tl000 pl000 tv030 pv030.jpg``: the angles are the last
characters of the name, in integer degrees (``tl``/``pl`` light theta/phi, ``tv``/``pv``
view theta/phi); whatever precedes them (an image number, a folder) is ignored.
JPEG and 8-bit PNG are sRGB and linearised; ``.hdr`` (Radiance RGBE) and ``.exr`` are
linear. Images are read lazily from the zip (`zipfile`); the sampling comes from the
names (see `image_set`). Members that do not carry the four angles are ignored.
"""

from __future__ import annotations

import re
import zipfile
from pathlib import Path

from ..btf import Btf, BtfMetadata
from ..errors import BtfFormatError
from .image_set import DEFAULT_CACHE_BYTES, ImageSetBtf, NamedImage, describe_image_set
from .images import IMAGE_EXTENSIONS

__all__ = ["sniff", "open_btf", "describe", "parse_member_name", "Ubo2003Btf"]

_ZIP_MAGIC = b"PK\x03\x04"
_NAME_RE = re.compile(r"tl\s*(\d{1,3})[\s_]*pl\s*(\d{1,3})[\s_]*tv\s*(\d{1,3})[\s_]*pv\s*(\d{1,3})$",
                      re.IGNORECASE)


def parse_member_name(name: str) -> tuple[int, int, int, int] | None:
    """``'00008 tl000 pl000 tv030 pv030.jpg'`` -> (0, 0, 30, 30); None if not an image."""
    base = name.rsplit("/", 1)[-1]
    stem, dot, ext = base.rpartition(".")
    if not dot or f".{ext.lower()}" not in IMAGE_EXTENSIONS:
        return None
    m = _NAME_RE.search(stem[-25:])
    if not m:
        return None
    return tuple(int(g) for g in m.groups())  # type: ignore[return-value]


class Ubo2003Btf(ImageSetBtf):
    """A lazy `Btf` over a UBO2003/ATRIUM zip; `close()` closes the zip."""

    def __init__(self, path: str | Path, cache_bytes: int = DEFAULT_CACHE_BYTES):
        path = Path(path)
        try:
            self._zip = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise BtfFormatError(path, f"not a readable zip file ({e})") from None
        try:
            images = []
            exts = set()
            for info in self._zip.infolist():
                if info.is_dir():
                    continue
                angles = parse_member_name(info.filename)
                if angles is None:
                    continue
                exts.add(info.filename.rsplit(".", 1)[-1].lower())
                images.append(NamedImage(angles, f"{path}!{info.filename}",
                                         self._member_reader(path, info)))
            kind = "HDR" if exts & {"hdr", "pic", "exr"} else "LDR"
            super().__init__(path, images, f"UBO2003/ATRIUM zip ({kind}: {', '.join(sorted(exts))})",
                             BtfMetadata(name=path.stem), cache_bytes=cache_bytes)
        except BaseException:
            self._zip.close()
            raise

    def _member_reader(self, path, info):
        def read() -> bytes:
            try:
                return self._zip.read(info)
            except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
                raise BtfFormatError(f"{path}!{info.filename}", f"cannot read zip member ({e})") from None
        return read

    def close(self):
        super().close()
        self._zip.close()


def sniff(path: Path) -> bool:
    if not path.is_file():
        return False
    with path.open("rb") as fh:
        if fh.read(4) != _ZIP_MAGIC:
            return False
    try:
        with zipfile.ZipFile(path) as z:
            return any(parse_member_name(n) for n in z.namelist())
    except (zipfile.BadZipFile, OSError, ValueError):
        return False


def open_btf(path: Path) -> Btf:
    return Ubo2003Btf(path)


def describe(path: Path) -> dict:
    with Ubo2003Btf(path) as b:
        return describe_image_set(b)
