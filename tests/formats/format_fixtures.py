"""Input builders shared by the format tests (imported by name: no conftest clash).

`build_raw_dfmf` writes the UBO2014 layout straight from docs/formats.md with `struct`, sharing
no code with `unibtf.formats.dfmf_writer`, so that reader and writer cannot agree on a
mistake. `make_utia_folder` writes a UTIA image folder of random images.
"""

from __future__ import annotations

import io
import struct

import numpy as np
from PIL import Image

LIGHTS = [(0, 0), (30, 0), (30, 120), (60, 240)]
VIEWS = [(0, 0), (45, 90), (75, 300)]
H, W = 6, 5


def build_raw_dfmf(view_angles, light_angles, width, height, factors, colour_model=0,
                   version=4, rotations=None, cosine=0, xml=b"", scalar=4,
                   signature=b"!DFMF08FCR", meta_size_delta=0):
    """view_angles (nV, 2) rad; light_angles (nV, nL_v, 2) or a list of (nL_v, 2);
    factors: 3 x (U (rows, nc), SxV (cols, nc)); returns bytes."""
    dt = {2: "<f2", 4: "<f4", 8: "<f8"}[scalar]
    meta = struct.pack("<I", version) + b"setup".ljust(80, b"\0") + b"sensor".ljust(80, b"\0")
    meta += b"lamp".ljust(80, b"\0") + struct.pack("<4f", 3.5, 1, 1, 1)
    if version > 1:
        meta += struct.pack("<I", cosine)
    if version > 2:
        meta += struct.pack("<I", len(xml)) + xml
    if version > 3:
        meta += struct.pack("<I", 3) + b"".join(
            struct.pack("<I", 1) + c for c in (b"R", b"G", b"B")
        )
    out = signature + struct.pack("<I", len(meta) + 4 + meta_size_delta) + meta
    out += struct.pack("<I", len(view_angles))
    for v, la in zip(view_angles, light_angles):
        la = np.asarray(la, "<f4")
        out += np.asarray(v, "<f4").tobytes() + struct.pack("<I", len(la)) + la.tobytes()
    out += struct.pack("<II", width, height)
    if signature.endswith(b"R"):
        rot = np.zeros((0, 3, 3)) if rotations is None else np.asarray(rotations)
        out += struct.pack("<I", len(rot)) + np.asarray(rot, "<f4").tobytes()
    ncomp = max(u.shape[1] for u, _ in factors)
    out += struct.pack("<Ii", ncomp, colour_model) + np.zeros(3, "<f4").tobytes()
    out += np.eye(3, dtype="<f4").tobytes()
    for u, sxv in factors:
        nc = u.shape[1]
        out += struct.pack("<BIII", scalar, nc, u.shape[0], sxv.shape[0])
        out += (
            np.ones(nc, dt).tobytes() + np.asarray(u, dt).tobytes() + np.asarray(sxv, dt).tobytes()
        )
    return out


def srgb8(px):
    c = px / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def png_bytes(px) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="PNG")
    return buf.getvalue()


def exr_write(path, px):
    import OpenEXR

    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {"RGB": np.asarray(px, np.float32)}).write(str(path))


def pairs():
    return [(l, v) for v in VIEWS for l in LIGHTS]


def make_utia_folder(root, layout="flat", ext="png", rng=None, skip=None):
    rng = rng or np.random.default_rng(2)
    truth = {}
    for (tl, pl), (tv, pv) in pairs():
        a = (tl, pl, tv, pv)
        if a == skip:
            continue
        name = f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}.{ext}"
        folder = root if layout == "flat" else root / f"tv{tv:03d}_pv{pv:03d}"
        folder.mkdir(parents=True, exist_ok=True)
        if layout == "short":
            name = f"tl{tl:03d}_pl{pl:03d}.{ext}"
        if ext == "png":
            px = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            (folder / name).write_bytes(png_bytes(px))
            truth[a] = srgb8(px)
        else:
            px = (rng.random((H, W, 3)) * 10).astype(np.float32)
            exr_write(folder / name, px)
            truth[a] = px
    return truth
