"""Fixtures for the format tests: an independent UBO2014 byte builder (SPEC 2b).

`raw_dfmf` writes the layout straight from SPEC 2b with `struct`, sharing no code with
`unibtf.formats.dfmf_writer`, so that reader and writer cannot agree on a mistake.
"""

from __future__ import annotations

import struct

import numpy as np
import pytest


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
        meta += struct.pack("<I", 3) + b"".join(struct.pack("<I", 1) + c for c in (b"R", b"G", b"B"))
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
        out += np.ones(nc, dt).tobytes() + np.asarray(u, dt).tobytes() + np.asarray(sxv, dt).tobytes()
    return out


@pytest.fixture
def raw_dfmf():
    return build_raw_dfmf


@pytest.fixture
def small_raw_file(tmp_path):
    """A valid 4 x 3 texel, 3 lights x 2 views DFMF: (path, bytes)."""
    rng = np.random.default_rng(1)
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    factors = [(rng.random((6, 2)), rng.random((12, 2))) for _ in range(3)]
    data = build_raw_dfmf(views, lights, 4, 3, factors, scalar=2)
    path = tmp_path / "small.btf"
    path.write_bytes(data)
    return path, data
