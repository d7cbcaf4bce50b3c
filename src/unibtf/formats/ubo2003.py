"""Reader of UBO2003 / ATRIUM BTF zips: one image per (light, view) pair.

Members are named like ``00008 tl000 pl000 tv030 pv030.jpg``: the angles are the last
characters of the name, in integer degrees (``tl``/``pl`` light theta/phi, ``tv``/``pv``
view theta/phi); whatever precedes them (an image number, a folder) is ignored.
JPEG and 8-bit PNG are sRGB and linearised; ``.hdr`` (Radiance RGBE) and ``.exr`` are
linear. Images are read lazily from the zip (`zipfile`); the sampling comes from the
names (see `image_set`). Members that do not carry the four angles are ignored.
Opening inflates only each member's first bytes (its image header); a member declaring
or inflating to more than that header implies is refused (`image_set`).
"""

from __future__ import annotations

import re
import struct
import zipfile
import zlib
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

__all__ = ["sniff", "open_btf", "describe", "parse_member_name", "Ubo2003Btf"]

_ZIP_MAGIC = b"PK\x03\x04"
_ZIP_ERRORS = (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError,
               RuntimeError, zlib.error, struct.error)  # what zipfile raises on damaged zips
_NAME_RE = re.compile(
    r"tl\s*(\d{1,3})[\s_]*pl\s*(\d{1,3})[\s_]*tv\s*(\d{1,3})[\s_]*pv\s*(\d{1,3})$", re.IGNORECASE
)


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
        except _ZIP_ERRORS as e:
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
                label = f"{path}!{info.filename}"
                read, head = self._member_readers(label, info)
                images.append(NamedImage(angles, label, read, head, info.file_size))
            kind = "HDR" if exts & {"hdr", "pic", "exr"} else "LDR"
            super().__init__(
                path,
                images,
                f"UBO2003/ATRIUM zip ({kind}: {', '.join(sorted(exts))})",
                BtfMetadata(name=path.stem),
                cache_bytes=cache_bytes,
            )
        except BaseException:
            self._zip.close()
            raise

    def _member_readers(self, label: str, info: zipfile.ZipInfo):
        """(read_bytes(limit), read_head(n)) of one member, inflating no further."""
        def stream(fn):
            try:
                with self._zip.open(info) as fh:
                    return fn(fh)
            except BtfFormatError:
                raise
            except _ZIP_ERRORS as e:
                raise BtfFormatError(label, f"cannot read zip member ({e})") from None

        def read(limit: int) -> bytes:
            if info.file_size > limit:
                raise BtfFormatError(label, f"declares {info.file_size} bytes, more than the "
                                            f"{limit} its header implies (a decompression bomb "
                                            "or a corrupt zip)")
            return stream(lambda fh: read_limited(fh.read, limit, label))

        return read, lambda n: stream(lambda fh: fh.read(n))

    def close(self):
        """Close the zip file."""
        super().close()
        self._zip.close()


def sniff(path: Path) -> bool:
    """True when ``path`` is a zip holding a UBO2003 / ATRIUM image set."""
    if not path.is_file():
        return False
    with path.open("rb") as fh:
        if fh.read(4) != _ZIP_MAGIC:
            return False
    try:
        with zipfile.ZipFile(path) as z:
            return any(parse_member_name(n) for n in z.namelist())
    except _ZIP_ERRORS:
        return False


def open_btf(path: Path) -> Btf:
    """Open the UBO2003 / ATRIUM zip at ``path`` as a lazy `Btf`."""
    return Ubo2003Btf(path)


def describe(path: Path) -> dict:
    """Facts about the zip at ``path`` (`unibtf.describe`)."""
    with Ubo2003Btf(path) as b:
        return describe_image_set(b)
