"""Decompression bombs: small files whose images inflate far past what their headers say.

Each bomb is built here (a deflate stream of 512 MiB of zeros is a 0.5 MB repetition
of one full-flushed 1 MiB block) and read in a fresh interpreter whose peak RSS growth
(the peak after the read minus the RSS after the imports, `unibtf.process_memory`:
``ru_maxrss`` would carry the parent pytest's size) must stay under `CAP_MB`; the
old readers inflated the whole member or IDAT first (1 GB and more for these files).
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

from unibtf.errors import BtfFormatError
from unibtf.formats.images import MAX_IMAGE_PIXELS, decode_image, image_header

BOMB_MIB = 512
CAP_MB = 300
ZEROS = bytes(1 << 20)


def _deflate_zeros(prefix: bytes, mib: int) -> tuple[bytes, int, int, int]:
    """(raw deflate stream, crc32, adler32, length) of ``prefix`` + mib MiB of zeros."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(ZEROS) + c.flush(zlib.Z_FULL_FLUSH)  # the same after every full flush
    stream = head + block * mib + c.flush()
    crc, adler = zlib.crc32(prefix), zlib.adler32(prefix)
    for _ in range(mib):
        crc, adler = zlib.crc32(ZEROS, crc), zlib.adler32(ZEROS, adler)
    return stream, crc, adler, len(prefix) + mib * len(ZEROS)


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _png(w: int, h: int, depth: int, idat: bytes) -> bytes:
    """An RGB PNG with the given header and (zlib) pixel data."""
    ihdr = struct.pack(">IIBBBBB", w, h, depth, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat)
            + _chunk(b"IEND", b""))


def _small_png(depth: int = 8) -> bytes:
    """A valid 8 x 8 RGB PNG (filter 0 rows of zeros)."""
    return _png(8, 8, depth, zlib.compress(bytes(8 * (1 + 8 * 3 * depth // 8))))


def _idat_bomb(depth: int) -> bytes:
    """An 8 x 8 PNG header over an IDAT that inflates to `BOMB_MIB` MiB."""
    raw, _, adler, _ = _deflate_zeros(b"", BOMB_MIB)
    return _png(8, 8, depth, b"\x78\xda" + raw + struct.pack(">I", adler))


def _zip(path, name: str, stream: bytes, crc: int, size: int) -> None:
    """A one-member zip (deflated) written by hand from a ready deflate stream."""
    fname = name.encode()
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0, crc, len(stream), size,
                        len(fname), 0) + fname
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0, crc,
                          len(stream), size, len(fname), 0, 0, 0, 0, 0, 0) + fname
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central),
                      len(local) + len(stream), 0)
    path.write_bytes(local + stream + central + end)


_READ = """
import json, sys
from unibtf.errors import BtfFormatError
from unibtf.formats import ubo2003, utia
from unibtf.formats.images import decode_image
from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib
kind, path = sys.argv[1], sys.argv[2]
reset_peak_rss()
before = rss_mib()
error = None
try:
    if kind == "image":
        decode_image(open(path, "rb").read(), path)
    else:
        btf = (ubo2003.Ubo2003Btf if kind == "zip" else utia.UtiaBtf)(path)
        btf.image(0)
        btf.close()
except BtfFormatError as e:
    error = str(e)
grown = peak_rss_mib() - before
print(json.dumps({"error": error, "grown_mb": grown}))
"""


def _read_in_subprocess(kind: str, path) -> dict:
    r = subprocess.run([sys.executable, "-c", _READ, kind, str(path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


def test_zip_member_declaring_far_more_than_its_header_is_refused(tmp_path):
    name = "00000 tl000 pl000 tv000 pv000.png"
    png = _small_png()
    stream, crc, _, size = _deflate_zeros(png, BOMB_MIB)  # the PNG, then 512 MiB of zeros
    path = tmp_path / "bomb.zip"
    _zip(path, name, stream, crc, size)
    assert path.stat().st_size < 1 << 20 and size > BOMB_MIB << 20
    out = _read_in_subprocess("zip", path)
    assert out["grown_mb"] < CAP_MB, out
    assert out["error"] is not None and f"bomb.zip!{name}" in out["error"]
    assert f"holds {size} bytes but its header says 8 x 8" in out["error"]


def test_zip_member_with_an_idat_bomb_stops_inflating(tmp_path):
    """The member itself is small (0.5 MB, declared honestly); its PNG's IDAT is the bomb."""
    name = "tl000 pl000 tv000 pv000.png"
    png = _idat_bomb(16)
    path = tmp_path / "idat.zip"
    c = zlib.compressobj(1, zlib.DEFLATED, -15)
    _zip(path, name, c.compress(png) + c.flush(), zlib.crc32(png), len(png))
    out = _read_in_subprocess("zip", path)
    assert out["grown_mb"] < CAP_MB, out
    assert out["error"] is not None and "inflates past" in out["error"]
    assert f"idat.zip!{name}" in out["error"]


@pytest.mark.parametrize("depth", [16, 8])
def test_png_with_tiny_header_and_huge_idat_is_bounded(tmp_path, depth):
    """16-bit: our decoder (refuses past the 8 x 8 size); 8-bit: pillow's (stops there)."""
    folder = tmp_path / "utia"
    folder.mkdir()
    path = folder / "tl000_pl000_tv000_pv000.png"
    path.write_bytes(_idat_bomb(depth))
    assert path.stat().st_size < 1 << 20
    out = _read_in_subprocess("image", path)
    assert out["grown_mb"] < CAP_MB, out
    if depth == 16:
        assert out["error"] and str(path) in out["error"] and "inflates past" in out["error"]
    out = _read_in_subprocess("folder", folder)
    assert out["grown_mb"] < CAP_MB, out


def test_honest_images_still_decode(tmp_path):
    for depth in (8, 16):
        got = decode_image(_small_png(depth), "ok.png")
        assert got.shape == (8, 8, 3) and float(np.abs(got).max()) == 0.0


def test_header_sizes_past_the_cap_are_refused_before_decoding():
    side = int(MAX_IMAGE_PIXELS ** 0.5) + 1
    png = _png(side, side, 16, zlib.compress(b""))
    with pytest.raises(BtfFormatError, match=r"huge.png: png header says .* more than"):
        image_header(png, "huge.png")
    with pytest.raises(BtfFormatError, match="huge.png: png header says"):
        decode_image(png, "huge.png")
    hdr = b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 65536 +X 65536\n"
    with pytest.raises(BtfFormatError, match="huge.hdr: rgbe header says 65536 x 65536"):
        decode_image(hdr, "huge.hdr")


def test_image_file_larger_than_its_header_implies_is_refused(tmp_path):
    folder = tmp_path / "utia"
    folder.mkdir()
    path = folder / "tl000_pl000_tv000_pv000.png"
    path.write_bytes(_small_png() + bytes(17 << 20))  # 8 x 8 pixels, 17 MiB of trailer
    from unibtf.formats.utia import UtiaBtf

    with pytest.raises(BtfFormatError, match=r"tl000_pl000_tv000_pv000.png: holds 17825\d+ "
                                             r"bytes but its header says 8 x 8"):
        UtiaBtf(folder)
