"""Reader of Bonn UBO2014 ``.btf`` files (DFMF and FMF variants, docs/formats.md).

Our own numpy reader, memory-mapped, little-endian. Every size field is checked against
the file length *before* anything is allocated or mapped as an array, so a header that
claims 2^32 texels raises `BtfFormatError` at once; the file must end exactly where the
last factor ends. Errors name the file, the byte offset and what was expected.

Layout (docs/formats.md, The UBO2014 layout; offsets relative to the file start):

- signature ``!DFMF08FC``, ``!FMF12FCE`` or ``!FMF06FC``, optionally followed by ``R``
  (a rotation block follows the texel size);
- meta block: u32 size (counted from this field to the end of the channel names, and
  checked), u32 version, char[80] x 3 (setup, sensor, light source), f32 ppmm,
  f32[3] rgb scale; version > 1: u32 cosine flag; > 2: u32 length + XML; > 3: u32
  channel count + per channel u32 length + name (else R, G, B);
- directions: u32 nV; per view f32 theta, f32 phi (radians), u32 nL, nL x (f32 theta,
  f32 phi). Every view must list the same number of lights (else "inconsistent light
  lists"); when all views share one list the sampling is `Sampling.product`
  (``n_lights``/``n_views`` set), otherwise one light list per view. Pair order is the
  file's row order: ``pair = row = v * nL + l``;
- u32 W, u32 H; with ``R``: u32 nRot + nRot x 9 f32 (3 x 3 row-major), exposed as
  `Ubo2014Btf.rotations` and not applied to anything;
- DFMF body: u32 ncomp, i32 colour model, f32[3] mean, f32[9] transform, then per
  channel u8 scalar size (2 half, 4 f32, 8 f64), u32 nc, u32 rows (= nL nV), u32 cols
  (= W H, ``col = y_file * W + x``), S[nc], U[rows x nc], SxV[cols x nc] row-major;
- FMF body (one factorisation of all channels): with the ``E`` signature a u8
  extension version; >= 1: u32 dynamic-range flag (non-zero: values stored as
  log(x + 1e-5)); >= 2: u32 rows, u32 cols + rows x cols f16 height map (row-major, as
  stored: orientation not verified, exposed as `Ubo2014Btf.height_map`); then u32
  ncomp, u8 scalar size, u32 nc, u32 rows (= 3 nL nV, channel fastest:
  ``row = 3 * pair + c``), u32 cols (= W H), S, U, SxV.

Values: ``c[pair, col] = U[pair] . SxV[col]`` per stored channel (S is already folded
into SxV), then the colour model (0 RGB; 11 log-luminance YUV: Y = exp(c0) - eps,
U = c1 (Y + eps), V = c2 (Y + eps), then YUV -> RGB; 12 log RGB: exp(c) - eps;
eps = 1e-5), then the log-domain flag (FMF dynamic-range flag, or the unibtf XML
marker ``<unibtf dynamic_range="log" eps="..."/>`` written by `write_dfmf`): exp(v) - eps.
Nothing is clamped: HDR values stay as they are and the small negatives an SVD
produces are kept. Rows are flipped so that row 0 is the top (UBO2014 stores rows
bottom-up): texel (y, x) is file column ``(H - 1 - y) * W + x``.

The cosine flag (version > 1) says cos(theta_light) is already multiplied into the
values. It is recorded in the metadata and `Ubo2014Btf.cosine_flag`; values are
returned as stored unless asked: ``cosine="remove"`` divides by cos(theta_light) when
the flag is set, ``cosine="include"`` multiplies by it when the flag is not set.
The rgb scale factors of the header are recorded, not applied.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..btf import Btf, BtfMetadata, LogFactors
from ..errors import BtfFormatError, SamplingError
from ..sampling import Sampling

__all__ = [
    "sniff", "open_btf", "describe", "parse_header", "Ubo2014Btf", "Ubo2014Header",
    "ChannelFactors", "Ubo2014Factors", "SIGNATURES", "YUV_TO_RGB", "LOG_EPS",
    "unibtf_xml_marker",
]

# signature -> (body kind, rotation block, FMF extension byte)
SIGNATURES: dict[bytes, tuple[str, bool, bool]] = {
    b"!DFMF08FCR": ("DFMF", True, False),
    b"!DFMF08FC": ("DFMF", False, False),
    b"!FMF12FCER": ("FMF", True, True),
    b"!FMF12FCE": ("FMF", False, True),
    b"!FMF06FCR": ("FMF", True, False),
    b"!FMF06FC": ("FMF", False, False),
}
YUV_TO_RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
LOG_EPS = 1e-5
COLOUR_MODELS = {0: "RGB", 11: "log-luminance YUV (Ylog, U/Y, V/Y)", 12: "log RGB"}
_SCALARS = {2: np.dtype("<f2"), 4: np.dtype("<f4"), 8: np.dtype("<f8")}
_THETA_TOL = 1e-3
_COSINE_MODES = ("as_stored", "remove", "include")
_MARKER_RE = re.compile(r"<unibtf\b([^>]*)/?>")
_ATTR_RE = re.compile(r'(\w+)="([^"]*)"')
_CHUNK_FLOATS = 1 << 20  # bound on temporaries in texel reads (floats per channel block)


def unibtf_xml_marker(eps: float | None, **attrs) -> str:
    """The XML element `write_dfmf` stores; ``eps`` set marks log-domain factors."""
    items = {"writer": "unibtf", **{k: str(v) for k, v in attrs.items()}}
    if eps is not None:
        items.update(dynamic_range="log", eps=repr(float(eps)))
    body = " ".join(f'{k}="{v}"' for k, v in items.items())
    return f'<?xml version="1.0"?>\n<unibtf {body}/>\n'


def _parse_marker(xml: str) -> dict:
    m = _MARKER_RE.search(xml)
    return dict(_ATTR_RE.findall(m.group(1))) if m else {}


# ------------------------------------------------------------------- parsing
class _Cursor:
    """Bounds-checked little-endian reads over the mapped bytes."""

    def __init__(self, buf: np.ndarray, path: Path, pos: int = 0):
        self.buf, self.path, self.pos, self.size = buf, path, pos, len(buf)

    def fail(self, problem: str, offset: int | None = None):
        raise BtfFormatError(self.path, problem, offset=self.pos if offset is None else offset)

    def need(self, nbytes: int, what: str) -> None:
        if nbytes < 0 or self.pos + nbytes > self.size:
            self.fail(f"file ends at byte {self.size} but {what} needs {nbytes} bytes from byte "
                      f"{self.pos} (truncated file or a wrong size field)")

    def take(self, nbytes: int, what: str) -> np.ndarray:
        self.need(nbytes, what)
        out = self.buf[self.pos:self.pos + nbytes]
        self.pos += nbytes
        return out

    def scalar(self, dtype: str, what: str):
        dt = np.dtype(dtype)
        return self.take(dt.itemsize, what).view(dt)[0].item()

    def u8(self, what):
        return int(self.scalar("<u1", what))

    def u32(self, what):
        return int(self.scalar("<u4", what))

    def i32(self, what):
        return int(self.scalar("<i4", what))

    def f32(self, what):
        return float(self.scalar("<f4", what))

    def array(self, dtype, shape: tuple[int, ...], what: str) -> np.ndarray:
        dt = np.dtype(dtype)
        count = 1
        for s in shape:
            count *= int(s)
        return self.take(count * dt.itemsize, what).view(dt).reshape(shape)

    def text(self, nbytes: int, what: str) -> str:
        raw = self.take(nbytes, what).tobytes()
        return raw.split(b"\0", 1)[0].decode("latin-1").strip()


@dataclass
class ChannelFactors:
    """One stored channel's factors, memory-mapped, in file order.

    ``value[pair, col] = U[pair] @ SxV[col]``; ``S`` is informative (already in SxV).
    """

    name: str
    U: np.ndarray  # (n_pairs, nc), file dtype, row = pair = v * nL + l (a strided view for FMF)
    SxV: np.ndarray  # (W * H, nc), file dtype, col = (H - 1 - y) * W + x
    S: np.ndarray  # (nc,)
    scalar_size: int
    U_offset: int  # byte offset of U in the file
    SxV_offset: int  # byte offset of SxV in the file
    U_row_stride: int  # file rows between consecutive pairs (1 DFMF, 3 FMF)

    @property
    def ncomp(self) -> int:
        """The channel's number of components."""
        return int(self.U.shape[1])


@dataclass
class Ubo2014Header:
    """Everything the header says, plus where the factors lie."""

    path: Path
    signature: str
    kind: str  # "DFMF" or "FMF"
    version: int
    setup: str
    sensor: str
    light_source: str
    ppmm: float
    rgb_scale: tuple[float, float, float]
    cosine_flag: bool
    xml: str
    channel_names: list[str]
    view_angles: np.ndarray  # (nV, 2) float32 (theta, phi) radians
    light_angles: np.ndarray  # (nV, nL, 2) float32
    shared_lights: bool
    width: int
    height: int
    rotations: np.ndarray  # (nRot, 3, 3) float32
    ncomp: int
    colour_model: int
    colour_mean: np.ndarray  # (3,)
    colour_transform: np.ndarray  # (3, 3)
    channels: list[ChannelFactors]
    fmf_extension: int | None = None
    dynamic_range_flag: int = 0
    height_map: np.ndarray | None = None  # (rows, cols) float32
    marker: dict = field(default_factory=dict)

    @property
    def n_views(self) -> int:
        """The number of view directions."""
        return int(self.view_angles.shape[0])

    @property
    def n_lights(self) -> int:
        """The number of light directions per view."""
        return int(self.light_angles.shape[1])

    @property
    def log_domain_eps(self) -> float | None:
        """eps when the stored channels are log(x + eps) of linear RGB, else None."""
        if self.kind == "FMF" and self.dynamic_range_flag:
            return float(self.marker.get("eps", LOG_EPS))
        if self.kind == "DFMF" and self.marker.get("dynamic_range") == "log":
            return float(self.marker["eps"])
        if self.kind == "DFMF" and self.colour_model == 12:
            return LOG_EPS
        return None


def _directions(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    t = theta.astype(np.float64)
    p = phi.astype(np.float64)
    st = np.sin(t)
    return np.stack([st * np.cos(p), st * np.sin(p), np.cos(t)], axis=-1)


def _check_angles(cur: _Cursor, angles: np.ndarray, what: str, offset: int) -> None:
    """angles (..., 2) float32 (theta, phi) radians."""
    a = angles.reshape(-1, 2)
    bad = ~np.isfinite(a).all(axis=1)
    bad |= (a[:, 0] < -_THETA_TOL) | (a[:, 0] > np.pi / 2 + _THETA_TOL)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        cur.fail(f"{what} {i}: (theta, phi) = ({a[i, 0]:.6g}, {a[i, 1]:.6g}) rad is not a "
                 "direction of the upper hemisphere (expected finite theta in [0, pi/2])",
                 offset=offset + 8 * i)


def _parse_meta(cur: _Cursor) -> dict:
    start = cur.pos
    size = cur.u32("the meta block size")
    version = cur.u32("the meta block version")
    if not 1 <= version <= 255:
        cur.fail(f"meta block version {version}: expected 1 to 4 (a corrupt header?)", start + 4)
    out = {"version": version}
    out["setup"] = cur.text(80, "the measurement setup name")
    out["sensor"] = cur.text(80, "the image sensor name")
    out["light_source"] = cur.text(80, "the light source name")
    out["ppmm"] = cur.f32("ppmm")
    out["rgb_scale"] = tuple(float(v) for v in cur.array("<f4", (3,), "the rgb scale factors"))
    out["cosine_flag"] = bool(cur.u32("the cosine flag")) if version > 1 else False
    out["xml"] = ""
    if version > 2:
        n = cur.u32("the XML length")
        out["xml"] = cur.take(n, "the XML block").tobytes().decode("utf-8", errors="replace")
    names = ["R", "G", "B"]
    if version > 3:
        at = cur.pos
        nch = cur.u32("the channel count")
        if nch != 3:
            cur.fail(f"{nch} colour channels: this reader returns RGB and needs exactly 3 "
                     "(multispectral UBO2014 files are not supported)", at)
        names = []
        for c in range(nch):
            n = cur.u32(f"the length of channel name {c}")
            names.append(cur.text(n, f"channel name {c}"))
    out["channel_names"] = names
    if cur.pos - start != size:
        cur.fail(f"meta block size field says {size} bytes but the block holds "
                 f"{cur.pos - start} bytes (version {version})", start)
    return out


def _parse_directions(cur: _Cursor) -> tuple[np.ndarray, np.ndarray, bool]:
    at = cur.pos
    nv = cur.u32("the view count")
    if nv == 0:
        cur.fail("view count is 0", at)
    cur.need(12 * nv, f"{nv} views (at least 12 bytes each)")
    views = np.empty((nv, 2), np.float32)
    lights = None
    shared = True
    nl0 = 0
    for v in range(nv):
        va = cur.pos
        views[v] = cur.array("<f4", (2,), f"view {v} angles")
        _check_angles(cur, views[v:v + 1], f"view {v} (index within it)", va)
        at = cur.pos
        nl = cur.u32(f"the light count of view {v}")
        if v == 0:
            if nl == 0:
                cur.fail("view 0 lists 0 lights", at)
            cur.need(8 * nl * nv + 12 * (nv - 1), f"{nv} views of {nl} lights")
            nl0 = nl
            lights = np.empty((nv, nl, 2), np.float32)
        elif nl != nl0:
            cur.fail(f"inconsistent light lists: view {v} has {nl} lights but view 0 has {nl0} "
                     "(every view must list the same number of lights)", at)
        la = cur.pos
        lights[v] = cur.array("<f4", (nl, 2), f"the {nl} light directions of view {v}")
        _check_angles(cur, lights[v], f"view {v}, light", la)
        if v and shared and not np.array_equal(lights[v], lights[0]):
            shared = False
    return views, lights, shared


def _parse_channel_block(cur: _Cursor, what: str, rows_expected: int, cols_expected: int,
                         rows_meaning: str):
    at = cur.pos
    scalar = cur.u8(f"{what} scalar size")
    if scalar not in _SCALARS:
        cur.fail(f"{what} scalar size {scalar}: expected 2 (half), 4 (float) or 8 (double)", at)
    return scalar, *_parse_matrix_sizes(cur, what, scalar, rows_expected, cols_expected,
                                        rows_meaning)


def _parse_matrix_sizes(cur: _Cursor, what: str, scalar: int, rows_expected: int,
                        cols_expected: int, rows_meaning: str):
    at = cur.pos
    nc = cur.u32(f"{what} component count")
    rows = cur.u32(f"{what} row count")
    cols = cur.u32(f"{what} column count")
    if nc == 0:
        cur.fail(f"{what} has 0 components", at)
    if rows != rows_expected:
        cur.fail(f"{what} has {rows} rows, expected {rows_expected} ({rows_meaning})", at + 4)
    if cols != cols_expected:
        cur.fail(f"{what} has {cols} columns, expected {cols_expected} (W x H texels)", at + 8)
    cur.need(scalar * nc * (1 + rows + cols), f"{what} factors ({nc} components of "
                                              f"{rows} + {cols} rows, {scalar}-byte scalars)")
    dt = _SCALARS[scalar]
    S = cur.array(dt, (nc,), f"{what} S")
    u_off = cur.pos
    U = cur.array(dt, (rows, nc), f"{what} U")
    v_off = cur.pos
    SxV = cur.array(dt, (cols, nc), f"{what} SxV")
    return nc, S, U, u_off, SxV, v_off


def _parse_with_signature(buf: np.ndarray, path: Path, sig: bytes) -> Ubo2014Header:
    kind, has_rot, has_ext = SIGNATURES[sig]
    cur = _Cursor(buf, path, len(sig))
    meta = _parse_meta(cur)
    views, lights, shared = _parse_directions(cur)
    nv, nl = views.shape[0], lights.shape[1]
    at = cur.pos
    width = cur.u32("the texture width")
    height = cur.u32("the texture height")
    if width == 0 or height == 0:
        cur.fail(f"texture size {width} x {height}: expected positive sizes", at)
    rotations = np.zeros((0, 3, 3), np.float32)
    if has_rot:
        nrot = cur.u32("the rotation count")
        rotations = np.array(cur.array("<f4", (nrot, 3, 3), f"{nrot} rotation matrices"))
    n_pairs, n_texels = nl * nv, width * height
    common = dict(path=path, signature=sig.decode(), kind=kind, version=meta["version"],
                  setup=meta["setup"], sensor=meta["sensor"], light_source=meta["light_source"],
                  ppmm=meta["ppmm"], rgb_scale=meta["rgb_scale"], cosine_flag=meta["cosine_flag"],
                  xml=meta["xml"], channel_names=meta["channel_names"], view_angles=views,
                  light_angles=lights, shared_lights=shared, width=width, height=height,
                  rotations=rotations, marker=_parse_marker(meta["xml"]))
    channels: list[ChannelFactors] = []
    if kind == "DFMF":
        ncomp = cur.u32("the component count")
        at = cur.pos
        model = cur.i32("the colour model")
        if model not in COLOUR_MODELS:
            cur.fail(f"colour model {model} is not supported; supported: "
                     + ", ".join(f"{k} ({v})" for k, v in COLOUR_MODELS.items()), at)
        mean = np.array(cur.array("<f4", (3,), "the colour mean"))
        transform = np.array(cur.array("<f4", (3, 3), "the colour transform"))
        for c, name in enumerate(meta["channel_names"]):
            what = f"channel {c} ({name})"
            scalar, nc, S, U, u_off, SxV, v_off = _parse_channel_block(
                cur, what, n_pairs, n_texels, f"nL x nV = {nl} x {nv}")
            channels.append(ChannelFactors(name, U, SxV, S, scalar, u_off, v_off, 1))
        header = Ubo2014Header(**common, ncomp=ncomp, colour_model=model, colour_mean=mean,
                               colour_transform=transform, channels=channels)
        if header.marker.get("dynamic_range") == "log":
            try:
                eps = float(header.marker.get("eps", ""))
            except ValueError:
                eps = float("nan")
            if not (np.isfinite(eps) and eps > 0) or model != 0:
                cur.fail(f"unibtf log-domain marker with eps={header.marker.get('eps')!r} and "
                         f"colour model {model}: expected a positive eps and colour model 0", 0)
    else:
        ext = cur.u8("the FMF extension version") if has_ext else None
        drr = 0
        hmap = None
        if ext is not None and ext >= 1:
            drr = cur.u32("the dynamic-range flag")
        if ext is not None and ext >= 2:
            hr = cur.u32("the height map rows")
            hc = cur.u32("the height map columns")
            if hr * hc:
                hmap = cur.array("<f2", (hr, hc), f"the {hr} x {hc} height map").astype(np.float32)
        if ext is not None and ext >= 3:
            cur.fail(f"FMF extension version {ext}: expected 0, 1 or 2", cur.pos)
        ncomp = cur.u32("the component count")
        scalar, nc, S, U, u_off, SxV, v_off = _parse_channel_block(
            cur, "the FMF matrix", 3 * n_pairs, n_texels, f"3 channels x nL x nV = 3 x {nl} x {nv}")
        for c, name in enumerate(meta["channel_names"]):
            channels.append(ChannelFactors(name, U[c::3], SxV, S, scalar,
                                           u_off + c * nc * scalar, v_off, 3))
        header = Ubo2014Header(**common, ncomp=ncomp, colour_model=0,
                               colour_mean=np.zeros(3, np.float32),
                               colour_transform=np.eye(3, dtype=np.float32), channels=channels,
                               fmf_extension=ext, dynamic_range_flag=drr, height_map=hmap)
    if cur.pos != cur.size:
        cur.fail(f"{cur.size - cur.pos} bytes after the last factor; the file should end at "
                 f"byte {cur.pos} (a wrong size field?)")
    return header


def _map(path: Path) -> np.ndarray:
    try:
        size = path.stat().st_size
    except OSError as e:
        raise BtfFormatError(path, f"cannot read: {e.strerror or e}") from None
    if size < 16:
        raise BtfFormatError(path, f"file of {size} bytes is too short for a UBO2014 header")
    try:
        return np.memmap(path, dtype=np.uint8, mode="r")
    except (OSError, ValueError) as e:
        raise BtfFormatError(path, f"cannot map the file: {e}") from None


def parse_header(path: str | os.PathLike, buf: np.ndarray | None = None) -> Ubo2014Header:
    """Parse and validate the whole file structure (no factor values are read)."""
    path = Path(path)
    buf = _map(path) if buf is None else buf
    head = buf[:10].tobytes()
    candidates = sorted((s for s in SIGNATURES if head.startswith(s)), key=len, reverse=True)
    if not candidates:
        raise BtfFormatError(path, f"signature {head!r}: expected one of "
                                   f"{', '.join(s.decode() for s in SIGNATURES)}", offset=0)
    first_error = None
    for sig in candidates:  # '!FMF06FC' + a size byte 'R' is ambiguous: try both readings
        try:
            return _parse_with_signature(buf, path, sig)
        except BtfFormatError as e:
            first_error = first_error or e
    raise first_error


# -------------------------------------------------------------------- model
@dataclass
class Ubo2014Factors:
    """The factorisation as stored, for work in the compressed domain.

    Stored channel ``c`` at pair ``p`` and texel ``(y, x)`` (row 0 = top) is
    ``channels[c].U[p] @ channels[c].SxV[texel_column(y, x)]``; `decode_channels` turns
    the three stored channels into linear RGB exactly as `Ubo2014Btf` does (colour
    model, then the log-domain flag, then the cosine option).
    """

    channels: list[ChannelFactors]
    colour_model: int
    colour_mean: np.ndarray  # (3,)
    colour_transform: np.ndarray  # (3, 3)
    factor_log_domain: bool
    """True when the stored channels are log(x + eps) of linear RGB (eps in log_domain_eps)."""
    log_domain_eps: float | None
    height: int
    width: int
    n_lights: int
    n_views: int
    row_convention: str = "row = pair = v * n_lights + l (light index fastest)"
    col_convention: str = (
        "col = (H - 1 - y) * W + x: the file stores rows bottom-up, y = 0 is the top"
    )
    flip_rows: bool = True
    decode_channels: object = None
    """callable: (..., n or 1, 3) stored channels + pair indices -> linear RGB."""

    def texel_column(self, ys, xs) -> np.ndarray:
        """The stored column of texels (``ys``, ``xs``): see ``col_convention``."""
        return (self.height - 1 - np.asarray(ys, np.int64)) * self.width + np.asarray(xs, np.int64)


class Ubo2014Btf(Btf):
    """A lazy, memory-mapped `Btf` over a UBO2014 ``.btf`` file (see the module docstring).

    Factorised: ``read_flat(flat, pairs)`` computes only those pairs from the factors,
    and `log_factors` offers them for encoding in the compressed domain.

    Parameters
    ----------
    path: the file.
    cosine: ``"as_stored"`` (default: values as in the file), ``"remove"`` (divide by
        cos(theta_light), clamped at 1e-3, when the file's cosine flag is set) or
        ``"include"`` (multiply by cos(theta_light) when the flag is not set).
    """

    factorised = True

    def __init__(self, path: str | os.PathLike, cosine: str = "as_stored"):
        path = Path(path)
        if cosine not in _COSINE_MODES:
            raise ValueError(f"cosine must be one of {_COSINE_MODES}, got {cosine!r}")
        self.path = path
        self._buf = _map(path)
        h = parse_header(path, self._buf)
        self.header = h
        try:
            light = _directions(h.light_angles[..., 0], h.light_angles[..., 1]).reshape(-1, 3)
            view_dirs = _directions(h.view_angles[:, 0], h.view_angles[:, 1])  # (nV, 3)
            if h.shared_lights:
                sampling = Sampling.product(light[:h.n_lights], view_dirs, name="ubo2014-file")
            else:
                sampling = Sampling(light, np.repeat(view_dirs, h.n_lights, axis=0),
                                    name="ubo2014-file")
        except SamplingError as e:
            raise BtfFormatError(path, f"bad directions: {e}") from None
        md = BtfMetadata(name=path.stem, source=os.fspath(path), extra=self._extra())
        super().__init__(h.height, h.width, sampling, md)
        self.cosine = cosine
        self.cosine_flag = h.cosine_flag
        self.rotations = h.rotations
        self.height_map = h.height_map
        self.log_domain_eps = h.log_domain_eps
        cos_l = np.maximum(sampling.light[:, 2], 1e-3).astype(np.float32)  # (n,)
        self._cos_scale = None
        if cosine == "remove" and h.cosine_flag:
            self._cos_scale = 1.0 / cos_l
        elif cosine == "include" and not h.cosine_flag:
            self._cos_scale = cos_l
        # log-domain values restored after the colour model (FMF flag, unibtf marker)
        self._final_exp = h.log_domain_eps is not None and h.colour_model != 12
        wide = any(c.scalar_size == 8 for c in h.channels)
        self._ct = np.float64 if wide else np.float32
        self._UT: list[np.ndarray] | None = None  # per channel (nc, n) compute dtype

    # ---------------------------------------------------------------- facts
    def _extra(self) -> dict:
        h = self.header
        return {
            "variant": f"UBO2014 {h.kind} ({h.signature})",
            "signature": h.signature,
            "header_version": h.version,
            "setup": h.setup, "sensor": h.sensor, "light_source": h.light_source,
            "ppmm": h.ppmm, "rgb_scale": list(h.rgb_scale),
            "cosine_flag": h.cosine_flag,
            "colour_model": h.colour_model,
            "colour_model_name": COLOUR_MODELS.get(h.colour_model, "?"),
            "channel_names": h.channel_names,
            "ncomp": h.ncomp,
            "ncomp_per_channel": [c.ncomp for c in h.channels],
            "scalar_size": [c.scalar_size for c in h.channels],
            "rotations": int(h.rotations.shape[0]),
            "shared_light_list": h.shared_lights,
            "n_lights": h.n_lights, "n_views": h.n_views,
            "log_domain_eps": h.log_domain_eps,
            "fmf_extension": h.fmf_extension,
            "dynamic_range_flag": h.dynamic_range_flag,
            "height_map": None if h.height_map is None else list(h.height_map.shape),
            "xml_bytes": len(h.xml),
        }

    def factors(self) -> Ubo2014Factors:
        """The stored factors (memory-mapped, file order) and how to decode them."""
        h = self.header
        return Ubo2014Factors(
            channels=h.channels, colour_model=h.colour_model, colour_mean=h.colour_mean,
            colour_transform=h.colour_transform, factor_log_domain=h.log_domain_eps is not None,
            log_domain_eps=h.log_domain_eps, height=h.height, width=h.width,
            n_lights=h.n_lights, n_views=h.n_views, decode_channels=self.decode_channels)

    def log_factors(self) -> LogFactors | None:
        """The factors as a `LogFactors` when the stored channels are ``log(x + eps)`` of
        linear RGB: a DFMF written with our log-domain marker (colour model 0), DFMF
        colour model 12, or an FMF with its dynamic-range flag, read with
        ``cosine="as_stored"`` (or a cosine option that changes nothing). Otherwise None:
        linear RGB (colour model 0) and colour model 11 are not linear in the factors
        (``log R = c0 + log(1 + 1.13983 c2)``), nor is ``x * cos``."""
        f = self.factors()
        rescaled = (self.cosine == "remove" and self.cosine_flag) or \
            (self.cosine == "include" and not self.cosine_flag)  # x * cos: not log-linear
        if not f.factor_log_domain or f.colour_model not in (0, 12) or rescaled:
            return None
        return LogFactors(U=[ch.U for ch in f.channels], SxV=[ch.SxV for ch in f.channels],
                          eps=float(f.log_domain_eps), height=f.height, width=f.width,
                          sampling=self.sampling, name=self.name, flip_rows=True)

    # ------------------------------------------------------------- decoding
    def _pair_factors(self) -> list[np.ndarray]:
        if self._UT is None:
            out = []
            for c in self.header.channels:
                ut = np.ascontiguousarray(np.asarray(c.U, dtype=self._ct).T)  # (nc, n)
                if not np.isfinite(ut).all():
                    bad = int(np.flatnonzero(~np.isfinite(ut).T.reshape(-1))[0])
                    row, k = divmod(bad, c.ncomp)
                    raise BtfFormatError(
                        self.path,
                        f"channel {c.name}: U[{row}, {k}] is NaN or Inf",
                        offset=c.U_offset + (row * c.U_row_stride * c.ncomp + k) * c.scalar_size,
                    )
                out.append(ut)
            self._UT = out
        return self._UT

    def decode_channels(self, stored: np.ndarray, pairs: np.ndarray | slice | None = None
                        ) -> np.ndarray:
        """Stored channels ``(..., P, 3)`` at pairs ``pairs`` (default all) -> linear RGB."""
        h = self.header
        c = np.asarray(stored)
        with np.errstate(over="ignore", invalid="ignore"):
            if h.colour_model == 11:
                ey = np.exp(c[..., 0])
                yuv = np.stack([ey - LOG_EPS, c[..., 1] * ey, c[..., 2] * ey], axis=-1)
                c = yuv @ YUV_TO_RGB.T.astype(c.dtype)
            elif h.colour_model == 12:
                c = np.exp(c) - LOG_EPS
            if self._final_exp:
                c = np.exp(c) - h.log_domain_eps
        if self._cos_scale is not None:
            scale = self._cos_scale if pairs is None else self._cos_scale[pairs]
            c = c * scale[:, None].astype(c.dtype)
        return c

    def _bad_texel_factor(self, ch: ChannelFactors, cols: np.ndarray, block: np.ndarray):
        bad = np.flatnonzero(~np.isfinite(block).all(axis=1))
        col = int(cols[bad[0]])
        raise BtfFormatError(
            self.path,
            f"channel {ch.name}: SxV row {col} (texel column) holds NaN or Inf",
            offset=ch.SxV_offset + col * ch.ncomp * ch.scalar_size,
        )

    def _read_flat(self, flat):
        flat = np.asarray(flat, dtype=np.int64)
        n = len(self.sampling)
        out = np.empty((flat.size, n, 3), np.float32)
        if flat.size == 0:
            return out
        uts = self._pair_factors()
        cols_all = (self.height - 1 - flat // self.width) * self.width + flat % self.width
        step = max(1, _CHUNK_FLOATS // n)
        chans = self.header.channels
        # plain RGB in float32: write straight into the output, nothing to decode or check
        direct = (self.header.colour_model == 0 and not self._final_exp
                  and self._cos_scale is None and self._ct == np.float32)
        for s0 in range(0, flat.size, step):
            cols = cols_all[s0:s0 + step]
            stored = out[s0:s0 + cols.size] if direct else np.empty((cols.size, n, 3), self._ct)
            cache: dict[int, np.ndarray] = {}
            for ci, (ch, ut) in enumerate(zip(chans, uts)):
                key = id(ch.SxV) if ch.U_row_stride == 3 else ci  # FMF channels share SxV
                t = cache.get(key)
                if t is None:
                    t = np.asarray(ch.SxV[cols], dtype=self._ct)  # (B, nc) gather from the map
                    if not np.isfinite(t).all():
                        self._bad_texel_factor(ch, cols, t)
                    cache[key] = t
                stored[:, :, ci] = t @ ut  # (B, nc) @ (nc, n) -> (B, n)
            if direct:
                continue
            rgb = self.decode_channels(stored)
            if not np.isfinite(rgb).all():
                b, p, _ = np.argwhere(~np.isfinite(rgb))[0]
                f = int(flat[s0 + b])
                raise BtfFormatError(
                    self.path,
                    f"decoded value of texel (y, x) = "
                    f"({f // self.width}, {f % self.width}), pair {p} "
                    "is not finite (overflow in exp of the colour model?)",
                )
            out[s0:s0 + cols.size] = rgb
        return out

    def _read_pairs(self, flat, pairs):
        """Texels ``flat`` at ``pairs`` only, from the factors: O(nc x len(pairs)) per
        texel instead of O(nc x n)."""
        f = self.factors()
        cols = f.texel_column(flat // self.width, flat % self.width)
        stored = np.empty((flat.size, pairs.size, 3), np.float64)
        for c, ch in enumerate(f.channels):
            stored[:, :, c] = np.asarray(ch.SxV[cols], np.float64) @ np.asarray(ch.U[pairs],
                                                                                np.float64).T
        return np.asarray(f.decode_channels(stored, pairs), dtype=np.float32)

    def _read_image(self, i):
        uts = self._pair_factors()
        hw = self.height * self.width
        stored = np.empty((hw, 3), self._ct)
        step = max(1, _CHUNK_FLOATS // max(1, self.header.channels[0].ncomp))
        for ci, (ch, ut) in enumerate(zip(self.header.channels, uts)):
            for c0 in range(0, hw, step):
                block = np.asarray(ch.SxV[c0:c0 + step], dtype=self._ct)  # (B, nc)
                if not np.isfinite(block).all():
                    self._bad_texel_factor(ch, np.arange(c0, c0 + len(block)), block)
                stored[c0:c0 + step, ci] = block @ ut[:, i]
        rgb = self.decode_channels(stored[:, None, :], pairs=np.array([i]))[:, 0, :]
        if not np.isfinite(rgb).all():
            raise BtfFormatError(self.path, f"decoded image of pair {i} holds non-finite values")
        # file rows run bottom-up: flip so that row 0 is the top
        return rgb.reshape(self.height, self.width, 3)[::-1].astype(np.float32)

    def close(self):
        """Drop the cached factors and the file's buffer."""
        self._UT = None
        self._buf = None


def sniff(path: Path) -> bool:
    """True when ``path`` starts with a UBO2014 signature."""
    if not path.is_file():
        return False
    with path.open("rb") as fh:
        head = fh.read(10)
    return any(head.startswith(s) for s in SIGNATURES) or head.startswith((b"!DFMF", b"!FMF"))


def open_btf(path: Path, cosine: str = "as_stored") -> Btf:
    """Open the UBO2014 file at ``path`` as a lazy `Btf` (``cosine``: see `Ubo2014Btf`)."""
    return Ubo2014Btf(path, cosine=cosine)


def describe(path: Path) -> dict:
    """Facts about the UBO2014 file at ``path`` (`unibtf.describe`)."""
    with Ubo2014Btf(path) as b:
        total = b.height * b.width
        count = int(max(1, min(64, (64 << 20) // (len(b.sampling) * 12), total)))
        flat = np.unique(np.linspace(0, total - 1, count).astype(np.int64))
        sample = b.read_flat(flat)
        facts = {
            "variant": b.metadata.extra["variant"],
            "texels": f"{b.height} x {b.width}",
            "sampling": repr(b.sampling),
            "value_range_sampled": [float(sample.min()), float(sample.max())],
            "value_range_texels": int(flat.size),
            "file_bytes": int(len(b._buf)),
        }
        facts.update({k: v for k, v in b.metadata.extra.items() if k != "variant"})
        return facts
