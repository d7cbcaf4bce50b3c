"""Writers of factorised Bonn UBO2014 ``.btf`` files (DFMF, and FMF for fixtures).

`write_dfmf` turns a `Btf` (or an ``(H, W, n, 3)`` array plus its `Sampling`) into a
``!DFMF08FCR`` file that `ubo2014.Ubo2014Btf` (and the layout of docs/formats.md) reads:
per stored channel a truncated SVD ``A = U S V^T`` of the ``(n pairs) x (W H texels)``
matrix, stored as S, U and SxV = V S in half, float or double.

- Colour model 0 stores R, G, B; colour model 11 stores (log(Y + 1e-5), U / (Y + 1e-5),
  V / (Y + 1e-5)) of the YUV transform whose inverse is docs/formats.md's YUV -> RGB matrix.
- ``log_domain_eps=eps`` (colour model 0 only) factorises log(x + eps) instead of x and
  marks the file with ``<unibtf dynamic_range="log" eps="..."/>`` in the XML block
  (DFMF has no dynamic-range flag); the reader sees the marker and returns linear values.
- The SVD is exact (LAPACK) when the matrix fits ``exact_max_bytes``, else a randomized
  range finder with power iterations that streams the BTF in texel chunks (memory
  O((n + W H) (ncomp + oversample)) per channel, never the whole BTF).
- Rows are written bottom-up (UBO2014's orientation) and the output is atomic.

`write_fmf` writes the single-matrix FMF variant (``!FMF12FCER`` with extension byte,
dynamic-range flag and optional f16 height map, or ``!FMF06FCR``) for tests and export.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..atomic import atomic_output
from ..btf import ArrayBtf, Btf
from ..sampling import Sampling
from .ubo2014 import LOG_EPS, YUV_TO_RGB, unibtf_xml_marker

__all__ = ["write_dfmf", "write_dfmf_factors", "write_fmf", "truncated_svd"]

RGB_TO_YUV = np.linalg.inv(YUV_TO_RGB)
_SCALAR_DTYPES: dict[int, np.dtype] = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_HALF_MAX = 65504.0


# ----------------------------------------------------------------- inputs
def _as_btf(source, sampling: Sampling | None) -> Btf:
    if isinstance(source, Btf):
        return source
    if sampling is None:
        raise ValueError("an array source needs its sampling= (the (light, view) pairs)")
    return ArrayBtf(np.asarray(source), sampling)


def _light_lists(s: Sampling) -> tuple[np.ndarray, np.ndarray]:
    """-> view dirs (nV, 3), light dirs (nV, nL, 3): pairs grouped by view, light fastest."""
    if s.n_lights is not None:
        ld = s.light_directions()
        vd = s.view_directions()
        return vd, np.broadcast_to(ld, (len(vd),) + ld.shape)
    n = len(s)
    same = np.all(np.isclose(s.view, s.view[0]), axis=1)
    nl = int(np.argmin(same)) if not same.all() else n
    if n % nl or not np.allclose(s.view.reshape(-1, nl, 3), s.view[::nl][:, None, :]):
        raise ValueError("UBO2014 files need the pairs grouped by view (every view listing "
                         "the same number of lights, light index fastest)")
    return s.view[::nl], s.light.reshape(-1, nl, 3)


def _angles(d: np.ndarray) -> np.ndarray:
    """unit vectors (..., 3) -> (theta, phi) radians float32 (..., 2)."""
    theta = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(d[..., 1], d[..., 0]), 2 * np.pi)
    return np.stack([theta, phi], axis=-1).astype("<f4")


def _stored_channels(values: np.ndarray, colour_model: int, log_eps: float | None) -> np.ndarray:
    """linear RGB (B, n, 3) float64 -> stored channels (B, n, 3) float64."""
    if colour_model == 0:
        if log_eps is None:
            return values
        bad = values + log_eps <= 0
        if bad.any():
            raise ValueError(f"{int(bad.sum())} values are <= -eps ({-log_eps}); log(x + eps) "
                             "is undefined for them")
        return np.log(values + log_eps)
    yuv = values @ RGB_TO_YUV.T
    y = yuv[..., 0] + LOG_EPS
    if (y <= 0).any():
        raise ValueError(f"{int((y <= 0).sum())} values have luminance Y <= -1e-5; colour "
                         "model 11 stores log(Y + 1e-5) and cannot hold them")
    return np.stack([np.log(y), yuv[..., 1] / y, yuv[..., 2] / y], axis=-1)


# -------------------------------------------------------------------- SVD
def truncated_svd(passes: Callable[[], Iterator[tuple[np.ndarray, list[np.ndarray]]]],
                  n_rows: int, n_cols: int, n_mats: int, k: int, exact: bool,
                  oversample: int = 10, power_iters: int = 2, seed: int = 0,
                  progress: bool = False):
    """Rank-``k`` SVDs of ``n_mats`` matrices ``A_m`` (n_rows x n_cols) given by columns.

    ``passes()`` starts one pass over the data, yielding ``(cols, [A_m[:, cols]])``
    blocks (cols: int64 column indices, blocks (n_rows, B) float64). Returns a list of
    ``(U (n_rows, k), S (k,), SxV (n_cols, k))``.
    """
    if exact:
        full = [np.zeros((n_rows, n_cols)) for _ in range(n_mats)]
        for cols, blocks in passes():
            for a, b in zip(full, blocks):
                a[:, cols] = b
        out = []
        for a in full:
            u, s, vt = np.linalg.svd(a, full_matrices=False)
            out.append((u[:, :k], s[:k], (vt[:k].T * s[:k])))
        return out
    ell = min(n_rows, n_cols, k + oversample)
    rng = np.random.default_rng(seed)
    omega = rng.standard_normal((n_cols, ell))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=2 + 2 * power_iters, desc="randomized SVD passes", unit="pass")

    def left(z):  # Y_m = A_m Z_m  (n_rows, ell)
        ys = [np.zeros((n_rows, ell)) for _ in range(n_mats)]
        for cols, blocks in passes():
            for y, b, zm in zip(ys, blocks, z):
                y += b @ zm[cols]
        bar and bar.update()
        return ys

    def right(q):  # Z_m = A_m^T Q_m  (n_cols, ell)
        zs = [np.zeros((n_cols, ell)) for _ in range(n_mats)]
        for cols, blocks in passes():
            for zm, b, qm in zip(zs, blocks, q):
                zm[cols] = b.T @ qm
        bar and bar.update()
        return zs

    ys = left([omega] * n_mats)
    for _ in range(power_iters):
        qs = [np.linalg.qr(y)[0] for y in ys]
        zs = [np.linalg.qr(z)[0] for z in right(qs)]
        ys = left(zs)
    qs = [np.linalg.qr(y)[0] for y in ys]
    bts = right(qs)  # B^T = A^T Q  (n_cols, ell)
    bar and bar.close()
    out = []
    for q, bt in zip(qs, bts):
        ub, sb, vbt = np.linalg.svd(bt, full_matrices=False)  # B^T = ub sb vbt
        out.append((q @ vbt.T[:, :k], sb[:k], ub[:, :k] * sb[:k]))
    return out


def _column_passes(btf: Btf, transform: Callable[[np.ndarray], list[np.ndarray]],
                   chunk_texels: int):
    """A pass factory: file columns (rows bottom-up) and per-matrix blocks."""
    h, w = btf.height, btf.width

    def passes():
        for chunk in btf.iter_chunks(chunk_texels):
            cols = (h - 1 - chunk.ys) * w + chunk.xs
            yield cols, transform(chunk.values.astype(np.float64))
    return passes


# ----------------------------------------------------------------- bytes
def _text80(s: str) -> bytes:
    b = s.encode("utf-8")[:79]
    return b + b"\0" * (80 - len(b))


def _header_bytes(signature: bytes, btf: Btf | _Grid, cosine_flag: bool, xml: str,
                  channel_names: list[str], setup: str, sensor: str, light_source: str,
                  ppmm: float, rotations: np.ndarray | None) -> bytes:
    meta = struct.pack("<I", 4) + _text80(setup) + _text80(sensor) + _text80(light_source)
    meta += struct.pack("<f3f", ppmm, 1.0, 1.0, 1.0) + struct.pack("<I", int(bool(cosine_flag)))
    xb = xml.encode("utf-8")
    meta += struct.pack("<I", len(xb)) + xb + struct.pack("<I", len(channel_names))
    for name in channel_names:
        nb = name.encode("utf-8")
        meta += struct.pack("<I", len(nb)) + nb
    out = [signature, struct.pack("<I", len(meta) + 4), meta]
    views, lights = _light_lists(btf.sampling)
    va, la = _angles(views), _angles(lights)  # (nV, 2), (nV, nL, 2)
    out.append(struct.pack("<I", len(va)))
    for v in range(len(va)):
        out += [va[v].tobytes(), struct.pack("<I", la.shape[1]), la[v].tobytes()]
    out.append(struct.pack("<II", btf.width, btf.height))
    if signature.endswith(b"R"):
        rot = np.zeros((0, 3, 3), "<f4") if rotations is None else np.asarray(rotations, "<f4")
        out += [struct.pack("<I", len(rot)), rot.reshape(-1, 3, 3).tobytes()]
    return b"".join(out)


def _cast(a: np.ndarray, scalar: int, what: str) -> bytes:
    if scalar == 2 and np.abs(a).max(initial=0.0) > _HALF_MAX:
        raise ValueError(f"{what} holds values beyond the half-float range (|x| > 65504); "
                         "write with scalar=4")
    return np.ascontiguousarray(a, dtype=_SCALAR_DTYPES[scalar]).tobytes()


def _plan(btf: Btf, ncomp: int, scalar: int, n_rows: int, exact_max_bytes: int, method: str):
    if scalar not in _SCALAR_DTYPES:
        raise ValueError(f"scalar must be 2 (half), 4 (float) or 8 (double), got {scalar}")
    n_cols = btf.height * btf.width
    kmax = min(n_rows, n_cols)
    if not 1 <= ncomp <= kmax:
        raise ValueError(
            f"ncomp must be in [1, {kmax}] for a {n_rows} x {n_cols} matrix, got {ncomp}"
        )
    if method not in ("auto", "exact", "randomized"):
        raise ValueError(f"method must be 'auto', 'exact' or 'randomized', got {method!r}")
    exact = method == "exact" or (method == "auto" and n_rows * n_cols * 8 * 3 <= exact_max_bytes)
    chunk = max(1, (32 << 20) // max(1, len(btf.sampling) * 3 * 8))
    return n_cols, exact, chunk


def write_dfmf(path: str | os.PathLike, source: Btf | np.ndarray, ncomp: int = 32,
               scalar: int = 2, colour_model: int = 0, log_domain_eps: float | None = None,
               sampling: Sampling | None = None, *, cosine_flag: bool = False,
               setup: str = "unibtf", sensor: str = "", light_source: str = "",
               ppmm: float = 0.0, rotations: np.ndarray | None = None, method: str = "auto",
               exact_max_bytes: int = 256 << 20, oversample: int = 10, power_iters: int = 2,
               seed: int = 0, progress: bool = False) -> Path:
    """Write ``source`` as a DFMF UBO2014 file with ``ncomp`` components per channel.

    ``source`` is a `Btf` or an ``(H, W, n, 3)`` linear-RGB array with ``sampling``
    (pairs grouped by view, light index fastest, as UBO2014 stores them).
    ``cosine_flag`` only sets the header flag (values are written as given).
    """
    btf = _as_btf(source, sampling)
    if colour_model not in (0, 11):
        raise ValueError(
            f"colour_model must be 0 (RGB) or 11 (log-luminance YUV), got {colour_model}"
        )
    if log_domain_eps is not None and (colour_model != 0 or not log_domain_eps > 0):
        raise ValueError("log_domain_eps needs colour_model=0 and a positive eps")
    n = len(btf.sampling)
    n_cols, exact, chunk = _plan(btf, ncomp, scalar, n, exact_max_bytes, method)
    transform = lambda v: [c.T for c in np.moveaxis(  # noqa: E731 - (B, n, 3) -> 3 x (n, B)
        _stored_channels(v, colour_model, log_domain_eps), 2, 0)]
    svds = truncated_svd(_column_passes(btf, transform, chunk), n, n_cols, 3, ncomp, exact,
                         oversample, power_iters, seed, progress)
    return write_dfmf_factors(path, btf.sampling, btf.height, btf.width, svds, scalar,
                              colour_model, log_domain_eps, cosine_flag=cosine_flag,
                              material=btf.name or "", setup=setup, sensor=sensor,
                              light_source=light_source, ppmm=ppmm, rotations=rotations)


class _Grid:
    """The few facts `_header_bytes` needs from a Btf."""

    def __init__(self, sampling, height, width):
        self.sampling, self.height, self.width = sampling, int(height), int(width)


def write_dfmf_factors(path: str | os.PathLike, sampling: Sampling, height: int, width: int,
                       factors, scalar: int = 2, colour_model: int = 0,
                       log_domain_eps: float | None = None, *, cosine_flag: bool = False,
                       material: str = "", setup: str = "unibtf", sensor: str = "",
                       light_source: str = "", ppmm: float = 0.0,
                       rotations: np.ndarray | None = None) -> Path:
    """Write given factors as a DFMF file: ``factors`` = 3 x (U (n, nc), S (nc,), SxV (W H, nc))
    with rows in ``sampling`` order and columns in file order (``(H - 1 - y) W + x``)."""
    if scalar not in _SCALAR_DTYPES:
        raise ValueError(f"scalar must be 2 (half), 4 (float) or 8 (double), got {scalar}")
    if colour_model not in (0, 11):
        raise ValueError(
            f"colour_model must be 0 (RGB) or 11 (log-luminance YUV), got {colour_model}"
        )
    n, n_cols = len(sampling), int(height) * int(width)
    if len(factors) != 3:
        raise ValueError(f"need factors for 3 channels, got {len(factors)}")
    for u, s, sxv in factors:
        if u.ndim != 2 or u.shape[0] != n or sxv.shape != (n_cols, u.shape[1]) or \
                np.shape(s) != (u.shape[1],):
            raise ValueError(f"factor shapes U {u.shape}, S {np.shape(s)}, SxV {sxv.shape} do "
                             f"not fit {n} pairs x {n_cols} texels")
    ncomp = max(u.shape[1] for u, _, _ in factors)
    names = ["R", "G", "B"] if colour_model == 0 else ["Ylog", "U/Y", "V/Y"]
    xml = unibtf_xml_marker(log_domain_eps, material=material)
    head = _header_bytes(b"!DFMF08FCR", _Grid(sampling, height, width), cosine_flag, xml, names,
                         setup, sensor, light_source, ppmm, rotations)
    path = Path(path)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(head)
            fh.write(struct.pack("<Ii", ncomp, colour_model))
            fh.write(np.zeros(3, "<f4").tobytes() + np.eye(3, dtype="<f4").tobytes())
            for name, (u, s, sxv) in zip(names, factors):
                fh.write(struct.pack("<BIII", scalar, u.shape[1], n, n_cols))
                fh.write(_cast(np.asarray(s), scalar, f"{name} S"))
                fh.write(_cast(u, scalar, f"{name} U"))
                for c0 in range(0, n_cols, 1 << 20):  # bounded temporaries
                    fh.write(_cast(sxv[c0:c0 + (1 << 20)], scalar, f"{name} SxV"))
    return path


def write_fmf(path: str | os.PathLike, source: Btf | np.ndarray, ncomp: int = 32,
              scalar: int = 2, sampling: Sampling | None = None, *, extension: int | None = 2,
              log_domain: bool = False, height_map: np.ndarray | None = None,
              cosine_flag: bool = False, method: str = "auto",
              exact_max_bytes: int = 256 << 20, seed: int = 0, progress: bool = False) -> Path:
    """Write ``source`` as an FMF UBO2014 file (one SVD of the (3 n) x (W H) matrix).

    ``extension`` None writes ``!FMF06FCR`` (no extension byte); 0, 1 or 2 writes
    ``!FMF12FCER`` with that extension version: >= 1 stores the dynamic-range flag
    (``log_domain``: values stored as log(x + 1e-5)), 2 a half-float height map.
    """
    btf = _as_btf(source, sampling)
    if log_domain and (extension is None or extension < 1):
        raise ValueError("log_domain needs extension >= 1 (the dynamic-range flag)")
    n = len(btf.sampling)
    n_cols, exact, chunk = _plan(btf, ncomp, scalar, 3 * n, exact_max_bytes, method)

    def transform(v):  # (B, n, 3) -> [(3 n, B)], row = 3 * pair + c
        if log_domain:
            v = _stored_channels(v, 0, LOG_EPS)
        return [v.reshape(len(v), 3 * n).T]

    (u, s, sxv), = truncated_svd(_column_passes(btf, transform, chunk), 3 * n, n_cols, 1,
                                 ncomp, exact, seed=seed, progress=progress)
    sig = b"!FMF06FCR" if extension is None else b"!FMF12FCER"
    head = _header_bytes(sig, btf, cosine_flag, unibtf_xml_marker(None), ["R", "G", "B"],
                         "unibtf", "", "", 0.0, None)
    body = []
    if extension is not None:
        body.append(struct.pack("<B", extension))
        if extension >= 1:
            body.append(struct.pack("<I", int(log_domain)))
        if extension >= 2:
            hm = np.zeros((0, 0)) if height_map is None else np.asarray(height_map)
            body += [struct.pack("<II", *hm.shape), np.asarray(hm, "<f2").tobytes()]
    body += [struct.pack("<IBIII", ncomp, scalar, ncomp, 3 * n, n_cols),
             _cast(s, scalar, "S"), _cast(u, scalar, "U"), _cast(sxv, scalar, "SxV")]
    path = Path(path)
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(head)
            for b in body:
                fh.write(b)
    return path
