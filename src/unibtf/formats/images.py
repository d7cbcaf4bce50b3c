"""Decoding single BTF images into linear RGB float32 (shared by the image-set readers).

Owns the pixel conventions of the image formats unibtf reads:

- PNG / JPEG, 8-bit: sRGB-encoded; decoded with pillow and linearised with the sRGB
  transfer function (IEC 61966-2-1) through a 256-entry table.
- PNG, 16-bit: pillow reduces 16-bit RGB PNGs to 8 bits, so they go through the small
  PNG decoder here (non-interlaced, grey / RGB / RGBA, every filter type) and are
  linearised as sRGB with full 16-bit precision. 16-bit grey PNGs work the same way.
- OpenEXR (``.exr``): linear float, read with the ``OpenEXR`` module (3.x API); R, G, B
  channels (A ignored), a single Y channel is replicated.
- Radiance RGBE (``.hdr``, ``.pic``): linear float, read by the reader here (flat and
  new-style run-length scanlines, ``-Y H +X W`` orientation); `write_rgbe` writes flat
  RGBE files (used by tests and for exporting images).

Every decoder takes the encoded bytes plus a label (the file or zip member name) used
in `BtfFormatError` messages, and returns ``(H, W, 3)`` float32 with row 0 at the top.
`image_size` reads only the header. Non-finite values are reported by `check_finite`.

Decompression bombs: `image_header` gives what a header implies (texels x channels x
bytes per channel; `ImageHeader.encoded_limit` is the most bytes such an image may take
encoded); images over `MAX_IMAGE_PIXELS` are refused before anything is allocated, and
the 16-bit PNG decoder stops inflating its pixel data at the size its header implies.
`read_image_header` finds a header in a growing prefix, so that a reader can check an
image (a zip member, a file) before reading or inflating all of it.
"""

from __future__ import annotations

import io
import re
import struct
import zlib
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import BtfFormatError

__all__ = [
    "IMAGE_EXTENSIONS", "decode_image", "image_size", "image_header", "read_image_header",
    "ImageHeader", "MAX_IMAGE_PIXELS", "METADATA_BYTES", "srgb_to_linear", "linear_to_srgb",
    "read_rgbe", "write_rgbe", "check_finite",
]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".hdr", ".pic")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

MAX_IMAGE_PIXELS = 1 << 26
"""Largest image read (8192 x 8192 texels); measured BTF images hold 0.1 - 2 Mpx."""

METADATA_BYTES = 16 << 20
"""Allowance for what an encoded image holds besides pixels (ICC profiles, EXIF, EXR
attributes and offset tables)."""

_HEADER_PREFIXES = (1 << 16, 1 << 20, METADATA_BYTES)


@dataclass(frozen=True)
class ImageHeader:
    """What an image's header implies: its size and its pixel layout as stored."""

    height: int
    width: int
    channels: int
    bytes_per_channel: int

    @property
    def raw_bytes(self) -> int:
        """Texels x channels x bytes per channel."""
        return self.height * self.width * self.channels * self.bytes_per_channel

    @property
    def encoded_limit(self) -> int:
        """The most bytes the encoded image may take: twice its raw pixels (no format
        read here needs more: PNG adds a byte per row, RLE and JPEG stay below) plus
        `METADATA_BYTES`."""
        return 2 * self.raw_bytes + METADATA_BYTES

    def describe(self) -> str:
        """``W x H x C channel(s) x B bit``, for messages."""
        return (f"{self.width} x {self.height} x {self.channels} channel(s) x "
                f"{8 * self.bytes_per_channel} bit")


# ---------------------------------------------------------------- sRGB transfer
def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear values (float32)."""
    c = np.asarray(c, dtype=np.float64)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return lin.astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB-encoded values (float32); the inverse of the above."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    enc = np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1.0 / 2.4) - 0.055)
    return enc.astype(np.float32)


_SRGB8_TABLE = srgb_to_linear(np.arange(256) / 255.0)  # (256,) float32


def _to_rgb(a: np.ndarray, label: str) -> np.ndarray:
    """(H, W) or (H, W, c) -> (H, W, 3), dropping alpha, replicating grey."""
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        return a[:, :, :3]
    if a.ndim == 3 and a.shape[2] in (1, 2):
        return np.repeat(a[:, :, :1], 3, axis=2)
    raise BtfFormatError(label, f"unsupported pixel layout {a.shape}; expected grey, RGB or RGBA")


# ------------------------------------------------------------------ dispatch
def _kind(label: str, data: bytes) -> str:
    if data[:8] == _PNG_MAGIC:
        return "png"
    if data[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if data[:4] == b"\x76\x2f\x31\x01":
        return "exr"
    if data[:2] == b"#?":
        return "rgbe"
    raise BtfFormatError(label, "not a PNG, JPEG, OpenEXR or Radiance HDR image "
                                f"(first bytes {data[:8]!r})")


def decode_image(data: bytes, label: str) -> np.ndarray:
    """Encoded image bytes -> ``(H, W, 3)`` float32 linear RGB (row 0 at the top)."""
    kind = _kind(label, data)
    image_header(data, label)  # the size checks, before any decoder allocates
    try:
        if kind == "exr":
            return _decode_exr(data, label)
        if kind == "rgbe":
            return read_rgbe(data, label)
        if kind == "png" and _png_bit_depth(data, label) == 16:
            return _decode_png16(data, label)
        return _decode_pillow8(data, label)
    except BtfFormatError:
        raise
    except Exception as e:  # decoder libraries raise many types on corrupt input
        raise BtfFormatError(
            label, f"cannot decode {kind} image: {type(e).__name__}: {e}"
        ) from None


def image_size(data: bytes, label: str) -> tuple[int, int]:
    """``(height, width)`` from the header only (no pixel decoding where avoidable)."""
    head = image_header(data, label)
    return head.height, head.width


def image_header(data: bytes, label: str) -> ImageHeader:
    """The header of the encoded image ``data`` (the whole image, or a prefix holding
    its header). Raises `BtfFormatError` for an unreadable header and for images over
    `MAX_IMAGE_PIXELS`."""
    kind = _kind(label, data)
    try:
        if kind == "png":
            head = _png_header(data, label)
        elif kind == "exr":
            import OpenEXR

            hd = OpenEXR.File(io.BytesIO(data), header_only=True).header()
            lo, hi = hd["dataWindow"]
            head = ImageHeader(int(hi[1]) - int(lo[1]) + 1, int(hi[0]) - int(lo[0]) + 1,
                               max(1, len(hd.get("channels") or ())), 4)
        elif kind == "rgbe":
            _, h, w, _ = _rgbe_header(data, label)
            head = ImageHeader(h, w, 4, 1)
        else:
            from PIL import Image

            with Image.open(io.BytesIO(data)) as im:
                head = ImageHeader(int(im.size[1]), int(im.size[0]), len(im.getbands()), 1)
    except BtfFormatError:
        raise
    except Exception as e:
        raise BtfFormatError(label, f"cannot read {kind} header: {type(e).__name__}: {e}") from None
    if head.height <= 0 or head.width <= 0:
        raise BtfFormatError(label, f"{kind} header says {head.width} x {head.height} pixels")
    if head.height * head.width > MAX_IMAGE_PIXELS:
        raise BtfFormatError(label, f"{kind} header says {head.width} x {head.height} pixels, "
                                    f"more than the {MAX_IMAGE_PIXELS} read")
    return head


def read_image_header(read_head: Callable[[int], bytes], label: str) -> ImageHeader:
    """`image_header` from the shortest prefix that holds it: ``read_head(n)`` returns
    the first n bytes of the image (fewer when it is shorter), read or inflated no
    further; tried with 64 KiB, 1 MiB and 16 MiB."""
    for n in _HEADER_PREFIXES:
        data = read_head(n)
        try:
            return image_header(data, label)
        except BtfFormatError:
            if len(data) < n or n == _HEADER_PREFIXES[-1]:
                raise
    raise AssertionError("unreachable")


def check_finite(values: np.ndarray, label: str) -> np.ndarray:
    """Raise BtfFormatError naming ``label`` if ``values`` hold NaN or Inf."""
    bad = ~np.isfinite(values)
    if bad.any():
        idx = np.argwhere(bad)[0]
        raise BtfFormatError(
            label,
            f"{int(bad.sum())} non-finite values (NaN or Inf), the "
            f"first at pixel (row, col, channel) = {tuple(int(i) for i in idx)}",
        )
    return values


# -------------------------------------------------------------- 8-bit pillow
def _decode_pillow8(data: bytes, label: str) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float64) / 65535.0
            return _to_rgb(srgb_to_linear(a), label)
        if im.mode not in ("RGB", "RGBA", "L", "LA"):
            im = im.convert("RGB")
        a = np.asarray(im)
    if a.dtype != np.uint8:
        raise BtfFormatError(label, f"unexpected pixel type {a.dtype}")
    return _to_rgb(_SRGB8_TABLE[a], label)


# --------------------------------------------------------------- 16-bit PNG
def _png_chunks(data: bytes, label: str):
    pos = 8
    while pos + 8 <= len(data):
        (length,) = struct.unpack_from(">I", data, pos)
        ctype = data[pos + 4:pos + 8]
        if pos + 12 + length > len(data):
            raise BtfFormatError(label, f"PNG chunk {ctype!r} runs past the end of the file",
                                 offset=pos)
        yield ctype, data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if ctype == b"IEND":
            return


def _png_bit_depth(data: bytes, label: str) -> int:
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise BtfFormatError(label, "PNG without an IHDR chunk")
    return data[24]


_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel


def _png_header(data: bytes, label: str) -> ImageHeader:
    depth = _png_bit_depth(data, label)
    w, h = struct.unpack_from(">II", data, 16)
    channels = _PNG_CHANNELS.get(data[25])
    if channels is None or depth not in (1, 2, 4, 8, 16):
        raise BtfFormatError(label, f"PNG header with colour type {data[25]} and bit depth "
                                    f"{depth}: not a valid PNG", offset=24)
    return ImageHeader(h, w, channels, 2 if depth == 16 else 1)


def _inflate_exactly(idat: bytes, size: int, label: str) -> bytes:
    """The zlib stream ``idat`` inflated, which must give ``size`` bytes; stops at
    size + 1 bytes instead of inflating whatever the stream holds."""
    d = zlib.decompressobj()
    raw = d.decompress(idat, size + 1)
    if len(raw) > size or (d.unconsumed_tail and d.decompress(d.unconsumed_tail, 1)):
        raise BtfFormatError(label, f"PNG pixel data inflates past {size} bytes, what its "
                                    "header implies (a decompression bomb or a corrupt file)")
    return raw


def _decode_png16(data: bytes, label: str) -> np.ndarray:
    """16-bit PNG (grey, grey+alpha, RGB, RGBA; non-interlaced) -> linear (H, W, 3)."""
    ihdr = data[16:29]
    w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", ihdr)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(ctype)  # no 16-bit palette PNGs
    if channels is None:
        raise BtfFormatError(label, f"16-bit PNG of colour type {ctype} is not supported")
    if interlace:
        raise BtfFormatError(label, "interlaced 16-bit PNGs are not supported; re-save "
                                    "without interlacing")
    idat = b"".join(d for t, d in _png_chunks(data, label) if t == b"IDAT")
    bpp = 2 * channels
    stride = w * bpp
    raw = _inflate_exactly(idat, h * (stride + 1), label)
    if len(raw) != h * (stride + 1):
        raise BtfFormatError(label, f"PNG pixel data holds {len(raw)} bytes, expected "
                                    f"{h * (stride + 1)} for {w} x {h} x {channels} x 16 bit")
    rows = np.frombuffer(raw, np.uint8).reshape(h, stride + 1)
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int64)
    for y in range(h):
        f = int(rows[y, 0])
        line = rows[y, 1:].astype(np.int64)
        if f == 0:
            rec = line
        elif f == 1:  # Sub: running sum per byte lane
            rec = np.empty_like(line)
            for j in range(bpp):
                rec[j::bpp] = np.cumsum(line[j::bpp]) & 0xFF
        elif f == 2:  # Up
            rec = (line + prev) & 0xFF
        elif f in (3, 4):  # Average, Paeth: sequential over pixels, vector over bytes
            rec = np.empty_like(line)
            left = np.zeros(bpp, np.int64)
            upleft = np.zeros(bpp, np.int64)
            for i in range(0, stride, bpp):
                up = prev[i:i + bpp]
                if f == 3:
                    cur = (line[i:i + bpp] + (left + up) // 2) & 0xFF
                else:
                    p = left + up - upleft
                    pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upleft)
                    pred = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
                    cur = (line[i:i + bpp] + pred) & 0xFF
                rec[i:i + bpp] = cur
                left, upleft = cur, up
        else:
            raise BtfFormatError(label, f"PNG row {y} has unknown filter type {f}")
        out[y] = rec
        prev = rec
    a = out.view(">u2").reshape(h, w, channels).astype(np.float64) / 65535.0
    return _to_rgb(srgb_to_linear(a), label)


# -------------------------------------------------------------------- EXR
def _decode_exr(data: bytes, label: str) -> np.ndarray:
    import OpenEXR

    f = OpenEXR.File(io.BytesIO(data))
    ch = f.channels()
    if "RGB" in ch:
        a = np.asarray(ch["RGB"].pixels)
    elif "RGBA" in ch:
        a = np.asarray(ch["RGBA"].pixels)[:, :, :3]
    elif all(c in ch for c in "RGB"):
        a = np.stack([np.asarray(ch[c].pixels) for c in "RGB"], axis=2)
    elif "Y" in ch:
        a = np.asarray(ch["Y"].pixels)
    else:
        raise BtfFormatError(label, f"EXR without R, G, B (or Y) channels: has {sorted(ch)}")
    return np.ascontiguousarray(_to_rgb(a, label), dtype=np.float32)


# -------------------------------------------------------------- Radiance RGBE
_RES_RE = re.compile(rb"^-Y (\d+) \+X (\d+)$")


def _rgbe_header(data: bytes, label: str) -> tuple[int, int, int, bytes]:
    """-> (pixel data offset, height, width, format)."""
    end = data.find(b"\n\n", 0, 65536)
    if end < 0:
        raise BtfFormatError(label, "Radiance HDR header without the blank line that ends it")
    fmt = b"32-bit_rle_rgbe"
    for line in data[:end].split(b"\n"):
        if line.startswith(b"FORMAT="):
            fmt = line[7:].strip()
    nl = data.find(b"\n", end + 2)
    if nl < 0:
        raise BtfFormatError(label, "Radiance HDR without a resolution line", offset=end + 2)
    m = _RES_RE.match(data[end + 2:nl].strip())
    if not m:
        raise BtfFormatError(label, f"Radiance HDR resolution line {data[end + 2:nl][:40]!r}: "
                                    "only '-Y H +X W' (top-down) is supported", offset=end + 2)
    if fmt != b"32-bit_rle_rgbe":
        raise BtfFormatError(label, f"Radiance HDR FORMAT={fmt.decode(errors='replace')}; "
                                    "only 32-bit_rle_rgbe is supported")
    return nl + 1, int(m.group(1)), int(m.group(2)), fmt


def read_rgbe(data: bytes, label: str = "<rgbe>") -> np.ndarray:
    """Radiance RGBE bytes -> ``(H, W, 3)`` float32 linear."""
    pos, h, w, _ = _rgbe_header(data, label)
    if h <= 0 or w <= 0 or h * w > MAX_IMAGE_PIXELS:
        raise BtfFormatError(label, f"implausible Radiance HDR size {w} x {h}")
    buf = np.frombuffer(data, np.uint8)
    rgbe = np.empty((h, w, 4), np.uint8)
    for y in range(h):
        head = buf[pos:pos + 4]
        if 8 <= w < 32768 and len(head) == 4 and head[0] == 2 and head[1] == 2 \
                and (int(head[2]) << 8 | int(head[3])) == w:
            pos += 4
            for c in range(4):  # new-style RLE: each component separately
                x = 0
                line = rgbe[y, :, c]
                while x < w:
                    if pos >= len(buf):
                        raise BtfFormatError(label, f"truncated RLE scanline {y}", offset=pos)
                    count = int(buf[pos])
                    pos += 1
                    if count > 128:
                        count -= 128
                        if x + count > w or pos >= len(buf):
                            raise BtfFormatError(label, f"bad RLE run in scanline {y}", offset=pos)
                        line[x:x + count] = buf[pos]
                        pos += 1
                    else:
                        if count == 0 or x + count > w or pos + count > len(buf):
                            raise BtfFormatError(label, f"bad RLE dump in scanline {y}", offset=pos)
                        line[x:x + count] = buf[pos:pos + count]
                        pos += count
                    x += count
        else:  # flat scanline
            if pos + 4 * w > len(buf):
                raise BtfFormatError(label, f"truncated at scanline {y} of {h}", offset=pos)
            rgbe[y] = buf[pos:pos + 4 * w].reshape(w, 4)
            pos += 4 * w
    e = rgbe[:, :, 3].astype(np.int32)
    scale = np.where(e > 0, np.ldexp(1.0, e - (128 + 8)), 0.0)  # (H, W)
    return (rgbe[:, :, :3].astype(np.float64) * scale[:, :, None]).astype(np.float32)


def write_rgbe(values: np.ndarray) -> bytes:
    """``(H, W, 3)`` non-negative linear values -> Radiance RGBE bytes (flat scanlines)."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3), got {v.shape}")
    if not np.all(np.isfinite(v)) or v.min() < 0:
        raise ValueError("RGBE stores finite non-negative values only")
    h, w, _ = v.shape
    m = v.max(axis=2)
    mant, ex = np.frexp(m)  # m = mant * 2**ex, mant in [0.5, 1)
    ok = m >= 1e-32
    scale = np.where(ok, np.ldexp(1.0, 8 - ex), 0.0)  # 256 / 2**ex
    rgb = np.where(ok[:, :, None], np.floor(v * scale[:, :, None]), 0).clip(0, 255)
    e = np.where(ok, ex + 128, 0).clip(0, 255)
    px = np.concatenate([rgb, e[:, :, None]], axis=2).astype(np.uint8)
    head = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode()
    return head + px.tobytes()
