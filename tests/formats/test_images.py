"""Image decoding: sRGB linearisation, 8/16-bit PNG (every filter type), JPEG, EXR, RGBE."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from unibtf import BtfFormatError
from unibtf.formats.images import (
    check_finite,
    decode_image,
    image_size,
    linear_to_srgb,
    read_rgbe,
    srgb_to_linear,
    write_rgbe,
)


def srgb_reference(c):
    """IEC 61966-2-1 decoding, written out independently."""
    c = np.asarray(c, np.float64)
    out = np.empty_like(c)
    lo = c <= 0.04045
    out[lo] = c[lo] / 12.92
    out[~lo] = ((c[~lo] + 0.055) / 1.055) ** 2.4
    return out


def test_srgb_transfer_known_values_and_inverse():
    np.testing.assert_allclose(srgb_to_linear([0.0, 0.04045, 0.5, 1.0]),
                               [0.0, 0.04045 / 12.92, 0.21404114, 1.0], rtol=1e-6)
    c = np.linspace(0, 1, 101)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(c)), c, atol=1e-6)


def test_png8_is_linearised(rng=np.random.default_rng(0)):
    px = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="PNG")
    got = decode_image(buf.getvalue(), "a.png")
    assert got.shape == (5, 7, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, srgb_reference(px / 255.0), rtol=1e-6, atol=1e-8)
    assert image_size(buf.getvalue(), "a.png") == (5, 7)


def _png16(px: np.ndarray, filt: int) -> bytes:
    """An RGB 16-bit PNG with every row filtered by ``filt`` (independent encoder)."""
    h, w, c = px.shape
    raw = px.astype(">u2").reshape(h, w * c).view(np.uint8).reshape(h, -1).astype(np.int64)
    bpp = 2 * c
    rows = []
    prev = np.zeros(raw.shape[1], np.int64)
    for y in range(h):
        cur = raw[y]
        left = np.concatenate([np.zeros(bpp, np.int64), cur[:-bpp]])
        upleft = np.concatenate([np.zeros(bpp, np.int64), prev[:-bpp]])
        if filt == 0:
            f = cur
        elif filt == 1:
            f = cur - left
        elif filt == 2:
            f = cur - prev
        elif filt == 3:
            f = cur - (left + prev) // 2
        else:
            p = left + prev - upleft
            pa, pb, pc = abs(p - left), abs(p - prev), abs(p - upleft)
            f = cur - np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prev, upleft))
        rows.append(bytes([filt]) + (f & 0xFF).astype(np.uint8).tobytes())
        prev = cur

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("filt", [0, 1, 2, 3, 4])
def test_png16_every_filter_full_precision(filt):
    px = np.random.default_rng(filt).integers(0, 65536, (4, 6, 3))
    got = decode_image(_png16(px, filt), "b.png")
    np.testing.assert_allclose(got, srgb_reference(px / 65535.0), rtol=1e-6, atol=1e-9)


def test_jpeg_matches_pillow_decode_linearised():
    px = np.random.default_rng(1).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="JPEG", quality=95)
    ref = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    np.testing.assert_allclose(decode_image(buf.getvalue(), "c.jpg"), srgb_reference(ref / 255.0),
                               rtol=1e-6, atol=1e-8)


def test_exr_float_is_linear_and_exact(tmp_path):
    import OpenEXR

    px = np.random.default_rng(2).random((3, 5, 3)).astype(np.float32) * 100
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": px}).write(str(tmp_path / "x.exr"))
    data = (tmp_path / "x.exr").read_bytes()
    np.testing.assert_array_equal(decode_image(data, "x.exr"), px)
    assert image_size(data, "x.exr") == (3, 5)


def test_rgbe_round_trip_and_rle():
    px = np.random.default_rng(3).random((4, 9, 3)) * 50
    data = write_rgbe(px)
    got = read_rgbe(data)
    # shared exponent, 8-bit mantissas, truncation: error below 1/128 of the pixel's max
    assert np.all(got <= px) and np.all(px - got <= px.max(axis=2, keepdims=True) * 2 ** -7)
    # the same pixels as new-style RLE scanlines: a run of one byte and dumps
    head, body = data.split(b"+X 9\n")
    flat = np.frombuffer(body, np.uint8).reshape(4, 9, 4)
    rle = b""
    for y in range(4):
        rle += bytes([2, 2, 0, 9])
        for c in range(4):
            line = flat[y, :, c]
            rle += (
                bytes([128 + 3, line[0]])
                if np.all(line[:3] == line[0])
                else bytes([3]) + line[:3].tobytes()
            )
            rle += bytes([6]) + line[3:].tobytes()
    got_rle = read_rgbe(head + b"+X 9\n" + rle)
    expect = np.frombuffer(body, np.uint8).reshape(4, 9, 4).copy()
    for y in range(4):
        for c in range(4):
            if np.all(flat[y, :3, c] == flat[y, 0, c]):
                expect[y, :3, c] = flat[y, 0, c]
    e = expect[:, :, 3].astype(int)
    ref = expect[:, :, :3] * np.where(e > 0, 2.0 ** (e - 136), 0)[:, :, None]
    np.testing.assert_allclose(got_rle, ref, rtol=1e-7)
    assert image_size(data, "x.hdr") == (4, 9)


def test_bad_images_raise_naming_them():
    with pytest.raises(BtfFormatError, match="bad.png"):
        decode_image(b"\x89PNG\r\n\x1a\n" + b"\0" * 40, "bad.png")
    with pytest.raises(BtfFormatError, match="not a PNG, JPEG"):
        decode_image(b"hello world", "x.txt")
    with pytest.raises(BtfFormatError, match="truncated"):
        read_rgbe(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 4 +X 4\n" + b"\1" * 10, "t.hdr")
    a = np.ones((2, 2, 3), np.float32)
    a[1, 0, 2] = np.nan
    with pytest.raises(BtfFormatError, match=r"img.exr: 1 non-finite .* \(1, 0, 2\)"):
        check_finite(a, "img.exr")
