"""Storage formats of latent maps: how a package's (H, W, k) float32 latents become bytes
and back.

Every format stores the k channels as L = ceil(k / 4) RGBA layers (channel c in layer
c // 4, component c % 4, zero padded; row 0 = top), one layer after the other in one
file, so that a GPU uploads each layer as one slice of a 2-D array texture:

==========  ======================  =================  ===============================
name        file                    bytes / texel      error (on latents)
==========  ======================  =================  ===============================
float32     latents_f32.bin         16 L               none
float16     latents_f16.bin         8 L                IEEE half rounding
uint8       latents_u8.bin          4 L                half a step of its channel's
                                                       affine range (clamped values)
uint4       latents_u4.bin          2 L                likewise, 15 steps a channel
bc7         latents_bc7.bin         L (4 x 4 blocks)   BC7 of the uint8 layers
                                                       (etcpak encoder; measured,
                                                       docs/compression.md)
==========  ======================  =================  ===============================

The quantised formats (uint8, uint4, bc7) choose one affine range per channel from the
data: the 0.1 and 99.9 percentiles over the texels (`channel_ranges`), values outside
clamped to it. A channel's value is ``lo + q * scale`` for its stored code q (0 .. 255,
or 0 .. 15), so a GPU sampling the layer as UNORM (v = q / 255 or q / 15) gets
``lo + v * scale * steps``; the ranges are stored per layer (``lo``, ``scale``: 4 numbers
each). uint4 packs two channels a byte (component 2j in the low nibble of byte j, 2j + 1
in the high one). bc7 compresses each uint8 layer as BC7 (16 bytes per 4 x 4 block, the
texel grid padded to multiples of 4 by repeating the last row and column), the format
WebGL2 samples natively through ``EXT_texture_compression_bptc``; it is encoded with
`etcpak` and decoded here with `texture2ddecoder` (etcpak's own BC7 decoder crashes on
Python 3.11 wheels).

`encode_latents` returns the bytes and a metadata record (format, per-layer offsets, byte
counts, SHA-256 and ranges) that `decode_latents` checks before it decodes: a truncated,
padded or corrupted layer is an error naming the file and the layer.

This module is pure numpy (plus the two block-codec packages for bc7): the package
reader `unibtf.package_io` imports it, so it imports nothing from export/, render/ or cli/.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from ..errors import UnibtfError

__all__ = ["LatentFormat", "LATENT_FORMATS", "latent_format", "encode_latents", "decode_latents",
           "channel_ranges", "RANGE_PERCENTILES", "DEFAULT_LATENT_FORMAT"]

RANGE_PERCENTILES = (0.1, 99.9)
"""Percentiles of each channel's values (over the texels) that bound its affine range."""

DEFAULT_LATENT_FORMAT = "float32"


@dataclass(frozen=True)
class LatentFormat:
    """One storage format (see the module docstring's table)."""

    name: str
    file: str
    steps: int | None     # quantisation steps per channel (None: floating point)
    description: str

    def layer_bytes(self, height: int, width: int) -> int:
        """Bytes of one RGBA layer of ``height`` x ``width`` texels."""
        if self.name == "bc7":
            return ((height + 3) // 4) * ((width + 3) // 4) * 16
        per_texel = {"float32": 16, "float16": 8, "uint8": 4, "uint4": 2}[self.name]
        return height * width * per_texel

    def total_bytes(self, height: int, width: int, latent_size: int) -> int:
        """Bytes of the whole latent file for k = ``latent_size`` channels."""
        return (latent_size + 3) // 4 * self.layer_bytes(height, width)

    def bytes_per_texel(self, height: int, width: int, latent_size: int) -> float:
        """Latent bytes per texel (the file's bytes over H x W)."""
        return self.total_bytes(height, width, latent_size) / (height * width)


LATENT_FORMATS = {f.name: f for f in (
    LatentFormat("float32", "latents_f32.bin", None, "IEEE float32, little-endian"),
    LatentFormat("float16", "latents_f16.bin", None, "IEEE half floats, little-endian"),
    LatentFormat("uint8", "latents_u8.bin", 255, "8 bit per channel, per-channel affine range"),
    LatentFormat("uint4", "latents_u4.bin", 15, "4 bit per channel, per-channel affine range"),
    LatentFormat("bc7", "latents_bc7.bin", 255, "BC7 (BPTC) blocks of the 8-bit layers"),
)}
"""The formats by name, in order of decreasing size."""


def latent_format(name: str) -> LatentFormat:
    """The format called ``name``; `UnibtfError` listing the names otherwise."""
    try:
        return LATENT_FORMATS[name]
    except (KeyError, TypeError):
        raise UnibtfError(f"unknown latent format {name!r:.40}: use one of "
                          f"{', '.join(LATENT_FORMATS)}") from None


# ----------------------------------------------------------------------------- layout
def pack_layers(latents: np.ndarray) -> np.ndarray:
    """(H, W, k) -> [L, H, W, 4] with L = ceil(k / 4), zero padded, in the input's dtype."""
    h, w, k = latents.shape
    n = (k + 3) // 4
    padded = np.zeros((h, w, n * 4), latents.dtype)
    padded[..., :k] = latents
    return np.ascontiguousarray(padded.reshape(h, w, n, 4).transpose(2, 0, 1, 3))


def unpack_layers(layers: np.ndarray, k: int) -> np.ndarray:
    """[L, H, W, 4] -> (H, W, k), in the layers' dtype."""
    n, h, w, _ = layers.shape
    return np.ascontiguousarray(layers.transpose(1, 2, 0, 3).reshape(h, w, n * 4)[..., :k])


def channel_ranges(latents: np.ndarray,
                   percentiles: tuple[float, float] = RANGE_PERCENTILES
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (lo, hi) float32 arrays of (H, W, k) latents: the given percentiles
    over the texels (lo <= hi; equal for a constant channel)."""
    flat = np.asarray(latents, np.float64).reshape(-1, latents.shape[-1])
    lo, hi = np.percentile(flat, list(percentiles), axis=0)
    lo, hi = lo.astype(np.float32), hi.astype(np.float32)
    return lo, np.maximum(hi, lo)


# ----------------------------------------------------------------------------- codecs
def _quantise(layers: np.ndarray, lo: np.ndarray, scale: np.ndarray, steps: int) -> np.ndarray:
    """[L, H, W, 4] float32 -> uint8 codes 0 .. steps (per-layer lo / scale [L, 4])."""
    lo4, sc4 = lo[:, None, None, :], scale[:, None, None, :]
    safe = np.where(sc4 > 0, sc4, 1).astype(np.float32)
    q = np.rint((np.clip(layers, lo4, lo4 + sc4 * np.float32(steps)) - lo4) / safe)
    q = np.where(sc4 > 0, q, 0)
    return np.clip(q, 0, steps).astype(np.uint8)


def _dequantise(codes: np.ndarray, lo: np.ndarray, scale: np.ndarray) -> np.ndarray:
    return (lo[:, None, None, :] + codes.astype(np.float32) * scale[:, None, None, :]
            ).astype(np.float32)


def _bc7_encode(layer_u8: np.ndarray) -> bytes:
    """One [H, W, 4] uint8 layer -> BC7 blocks (grid padded to multiples of 4)."""
    import etcpak

    h, w, _ = layer_u8.shape
    hp, wp = (h + 3) // 4 * 4, (w + 3) // 4 * 4
    padded = np.pad(layer_u8, ((0, hp - h), (0, wp - w), (0, 0)), mode="edge")
    return etcpak.compress_bc7(np.ascontiguousarray(padded).tobytes(), wp, hp, None)


def _bc7_decode(blocks: bytes, h: int, w: int) -> np.ndarray:
    """BC7 blocks -> [H, W, 4] uint8 RGBA (texture2ddecoder gives BGRA)."""
    import texture2ddecoder

    hp, wp = (h + 3) // 4 * 4, (w + 3) // 4 * 4
    bgra = np.frombuffer(texture2ddecoder.decode_bc7(blocks, wp, hp), np.uint8)
    return bgra.reshape(hp, wp, 4)[:h, :w, [2, 1, 0, 3]]


def _layer_to_bytes(fmt: LatentFormat, layer: np.ndarray) -> bytes:
    """One [H, W, 4] layer (float32 values, or uint8 codes) -> its stored bytes."""
    if fmt.name == "float32":
        return layer.astype("<f4").tobytes()
    if fmt.name == "float16":
        return layer.astype("<f2").tobytes()
    if fmt.name == "uint8":
        return layer.tobytes()
    if fmt.name == "uint4":
        return (layer[..., 0::2] | (layer[..., 1::2] << 4)).astype(np.uint8).tobytes()
    return _bc7_encode(layer)


def _layer_from_bytes(fmt: LatentFormat, data: bytes, h: int, w: int) -> np.ndarray:
    """Inverse of `_layer_to_bytes`: [H, W, 4] float32 values or uint8 codes."""
    if fmt.name == "float32":
        return np.frombuffer(data, "<f4").reshape(h, w, 4).astype(np.float32)
    if fmt.name == "float16":
        return np.frombuffer(data, "<f2").reshape(h, w, 4).astype(np.float32)
    if fmt.name == "uint8":
        return np.frombuffer(data, np.uint8).reshape(h, w, 4)
    if fmt.name == "uint4":
        b = np.frombuffer(data, np.uint8).reshape(h, w, 2)
        out = np.empty((h, w, 4), np.uint8)
        out[..., 0::2], out[..., 1::2] = b & 15, b >> 4
        return out
    return _bc7_decode(data, h, w)


def encode_latents(latents: np.ndarray, name: str = DEFAULT_LATENT_FORMAT) -> tuple[bytes, dict]:
    """(H, W, k) float32 latents -> (file bytes, metadata) in format ``name``.

    Metadata: ``{"name", "file", "height", "width", "latent_size", "bytes",
    "bytes_per_texel", "layers": [{"offset", "bytes", "sha256"[, "lo", "scale"]}]}``, the
    ranges (4 floats a layer) for the quantised formats.
    """
    fmt = latent_format(name)
    latents = np.asarray(latents, np.float32)
    if latents.ndim != 3 or min(latents.shape) < 1:
        raise UnibtfError(f"latent maps must be (H, W, k), got shape {latents.shape}")
    if not np.isfinite(latents).all():
        raise UnibtfError("latent maps contain NaN or Inf")
    h, w, k = latents.shape
    layers = pack_layers(latents)
    lo = scale = None
    if fmt.steps is not None:
        clo, chi = channel_ranges(latents)
        lo = pack_layers(clo[None, None, :])[:, 0, 0, :]   # [L, 4], zero for padding
        hi = pack_layers(chi[None, None, :])[:, 0, 0, :]
        scale = ((hi - lo) / np.float32(fmt.steps)).astype(np.float32)
        layers = _quantise(layers, lo, scale, fmt.steps)
    blobs, records, offset = [], [], 0
    for i, layer in enumerate(layers):
        data = _layer_to_bytes(fmt, layer)
        record = {"offset": offset, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        if lo is not None:
            record["lo"] = [float(v) for v in lo[i]]
            record["scale"] = [float(v) for v in scale[i]]
        blobs.append(data)
        records.append(record)
        offset += len(data)
    meta = {"name": fmt.name, "file": fmt.file, "height": h, "width": w, "latent_size": k,
            "bytes": offset, "bytes_per_texel": fmt.bytes_per_texel(h, w, k), "layers": records}
    return b"".join(blobs), meta


def _finite_list(v, n: int) -> bool:
    return (isinstance(v, list) and len(v) == n
            and all(isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c)
                    for c in v))


def decode_latents(data: bytes, meta: dict, source="latents") -> np.ndarray:
    """File bytes + the metadata of `encode_latents` -> (H, W, k) float32 latents.

    ``source`` (the file's path) names the file in errors: a wrong total size, a layer
    whose bytes or checksum do not match its record, or damaged metadata.
    """
    if not isinstance(meta, dict):
        raise UnibtfError(f"{source}: latent format record must be an object")
    fmt = latent_format(meta.get("name"))
    try:
        h, w, k = (int(meta[key]) for key in ("height", "width", "latent_size"))
    except (KeyError, TypeError, ValueError):
        raise UnibtfError(f"{source}: latent format record lacks height / width / "
                          "latent_size") from None
    if min(h, w, k) < 1:
        raise UnibtfError(f"{source}: latent format record has a zero size ({h} x {w} x {k})")
    n_layers, per_layer = (k + 3) // 4, fmt.layer_bytes(h, w)
    expect = n_layers * per_layer
    if len(data) != expect:
        raise UnibtfError(f"{source}: {len(data)} bytes, expected {expect} ({n_layers} {fmt.name} "
                          f"layers of {h} x {w}; truncated or corrupted)")
    records = meta.get("layers")
    if not isinstance(records, list) or len(records) != n_layers:
        raise UnibtfError(f"{source}: the latent format record must list {n_layers} layers")
    layers, lo, scale = [], [], []
    for i, r in enumerate(records):
        where = f"{source}: layer {i} of {n_layers} ({fmt.name})"
        if not isinstance(r, dict) or r.get("offset") != i * per_layer \
                or r.get("bytes") != per_layer:
            raise UnibtfError(f"{where}: record does not place it at byte {i * per_layer} with "
                              f"{per_layer} bytes (corrupted manifest)")
        chunk = data[i * per_layer:(i + 1) * per_layer]
        want = r.get("sha256")
        if want is not None and hashlib.sha256(chunk).hexdigest() != want:
            raise UnibtfError(f"{where}: checksum mismatch (corrupted)")
        if fmt.steps is not None:
            if not (_finite_list(r.get("lo"), 4) and _finite_list(r.get("scale"), 4)) \
                    or min(r["scale"]) < 0:
                raise UnibtfError(f"{where}: 'lo' and 'scale' must be 4 finite numbers each "
                                  "(scale >= 0)")
            lo.append(r["lo"])
            scale.append(r["scale"])
        try:
            layers.append(_layer_from_bytes(fmt, chunk, h, w))
        except (ValueError, RuntimeError) as e:
            raise UnibtfError(f"{where}: cannot be decoded ({e})") from None
    stacked = np.stack(layers)
    if fmt.steps is not None:
        if stacked.max(initial=0) > fmt.steps:
            raise UnibtfError(f"{source}: codes above {fmt.steps} (corrupted)")
        stacked = _dequantise(stacked, np.asarray(lo, np.float32), np.asarray(scale, np.float32))
    return unpack_layers(stacked, k).astype(np.float32, copy=False)
