"""Btf: the one data model every reader returns.

A BTF is an H x W grid of texels; each texel holds one linear-RGB value per (light,
view) pair of its `Sampling`. Access is lazy: a Bonn material is 400 x 400 x 22,801 x 3
float32 = 44 GB, so nothing here loads the whole thing unless asked.

Reading: `Btf.read_flat(flat, pairs=None)` gives the texels at flat indices
``y * W + x`` (the order of a chunked pass over the grid), ``texels(ys, xs)`` the same
by (y, x), ``image(i)`` one pair for every texel.

Readers subclass `Btf` and supply the hook ``_read_flat(flat)`` (``(N, n, 3)``); they may
override ``_read_image(i)`` when a format stores images rather than texels, and
``_read_pairs(flat, pairs)`` with ``factorised = True`` when a subset of pairs costs less
than whole ABRDFs (a factorised file). A reader whose stored factors are linear in the
log domain offers them through ``log_factors()`` (a `LogFactors`), for encoding in the
compressed domain (`unibtf.encode.encode_log_factors`).

Row 0 is the top of the image (largest v), column 0 the smallest u
(docs/conventions.md, Texel grid).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from .errors import UnibtfError
from .sampling import Sampling

__all__ = ["Btf", "ArrayBtf", "CropBtf", "BtfMetadata", "TexelChunk", "LogFactors"]


@dataclass
class BtfMetadata:
    """Descriptive facts about a material; all optional."""

    name: str = ""
    """Material name, e.g. ``"fabric12"``."""
    material_class: str = ""
    """Class label (wood, wallpaper, stone, leather, felt, carpet, fabric, ...)."""
    split: str = ""
    """``"train"`` or ``"validation"`` for database materials; empty otherwise."""
    units: str = "linear radiance for unit irradiance"
    """What a value means."""
    source: str = ""
    """Where it came from: a file path, ``"procedural"``, ..."""
    extra: dict = field(default_factory=dict)
    """Format-specific facts (variant, seed, ppmm, ...); JSON-serialisable."""

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict (`from_dict` reads it back)."""
        return {"name": self.name, "material_class": self.material_class, "split": self.split,
                "units": self.units, "source": self.source, "extra": dict(self.extra)}

    @classmethod
    def from_dict(cls, d: dict) -> "BtfMetadata":
        """The metadata of a `to_dict` dict; unknown keys are left out."""
        known = {"name", "material_class", "split", "units", "source", "extra"}
        return cls(**{k: v for k, v in d.items() if k in known})


@dataclass
class TexelChunk:
    """A run of texels from `Btf.iter_chunks`: flat indices, their (y, x), and values."""

    flat: np.ndarray  # (N,) int64
    ys: np.ndarray  # (N,)
    xs: np.ndarray  # (N,)
    values: np.ndarray  # (N, n, 3) float32


@dataclass
class LogFactors:
    """A per-channel factorisation in the log domain: for channel c, texel b, pair i,
    ``log(x[b, i, c] + eps) = sum_j U[c][i, j] * SxV[c][b, j]``.

    ``U[c]``: ``(n, nc_c)``, rows in sampling order. ``SxV[c]``: ``(H * W, nc_c)``, rows in
    our flat texel order ``y * W + x`` (row 0 at the top, docs/conventions.md), or with
    ``flip_rows`` in UBO2014 file order ``(H - 1 - y) * W + x``; any array-like that takes an index
    array (a numpy memmap) works, so large files stream.
    """

    U: Sequence[np.ndarray]
    SxV: Sequence
    eps: float
    height: int
    width: int
    sampling: Sampling
    name: str = ""
    flip_rows: bool = False
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if len(self.U) != 3 or len(self.SxV) != 3:
            raise UnibtfError("log factors need one (U, SxV) pair per RGB channel")
        n, hw = len(self.sampling), self.height * self.width
        for c in range(3):
            u, s = self.U[c], self.SxV[c]
            if u.shape[0] != n or s.shape[0] != hw or u.shape[1] != s.shape[1]:
                raise UnibtfError(
                    f"{self.name or 'factors'}: channel {c} has U {tuple(u.shape)} and SxV "
                    f"{tuple(s.shape)}; expected ({n}, nc) and ({hw}, nc)")

    def rows(self, flat: np.ndarray) -> np.ndarray:
        """SxV rows of texels at flat indices ``flat`` (``y * W + x``)."""
        flat = np.asarray(flat, dtype=np.int64)
        if not self.flip_rows:
            return flat
        return (self.height - 1 - flat // self.width) * self.width + flat % self.width

    def log_values(self, flat: np.ndarray) -> np.ndarray:
        """``log(x + eps)`` of texels ``flat``: ``(N, n, 3)`` float64 (the reference)."""
        rows = self.rows(flat)
        return np.stack([np.asarray(self.SxV[c][rows], dtype=np.float64)
                         @ np.asarray(self.U[c], dtype=np.float64).T for c in range(3)], axis=-1)


class Btf:
    """Lazy access to an H x W x n x 3 linear-RGB BTF.

    Subclasses call ``super().__init__(height, width, sampling, metadata)`` and
    implement ``_read_flat`` (module docstring).
    """

    factorised: bool = False
    """True when the data are stored as factors, so that `read_flat` with ``pairs``
    computes only those pairs (O(nc x len(pairs)) per texel instead of a whole ABRDF)."""

    def __init__(self, height: int, width: int, sampling: Sampling,
                 metadata: BtfMetadata | None = None):
        if height <= 0 or width <= 0:
            raise UnibtfError(f"a BTF needs a positive texel grid, got {height} x {width}")
        self.height = int(height)
        self.width = int(width)
        self.sampling = sampling
        self.metadata = metadata or BtfMetadata()

    # ------------------------------------------------------------- to override
    def _read_flat(self, flat: np.ndarray) -> np.ndarray:
        """Texels at flat indices ``flat`` (any order, may repeat) -> ``(N, n, 3)`` float32."""
        raise NotImplementedError

    def _read_pairs(self, flat: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        """Texels ``flat`` at pair indices ``pairs`` only -> ``(N, len(pairs), 3)``; the
        default reads whole ABRDFs and indexes them."""
        return np.asarray(self._read_flat(flat), dtype=np.float32)[:, pairs]

    def log_factors(self) -> "LogFactors | None":
        """The log-domain factors of a factorised BTF (`LogFactors`), or None (default)."""
        return None

    def _read_image(self, i: int) -> np.ndarray:
        """Pair ``i`` for every texel -> ``(H, W, 3)``; default goes through texel rows."""
        out = np.empty((self.height, self.width, 3), dtype=np.float32)
        rows = max(1, (1 << 22) // max(1, self.width * len(self.sampling) * 3 * 4))
        for y0 in range(0, self.height, rows):
            y1 = min(self.height, y0 + rows)
            flat = np.arange(y0 * self.width, y1 * self.width)
            out[y0:y1] = self._read_flat(flat)[:, i, :].reshape(y1 - y0, self.width, 3)
        return out

    # ------------------------------------------------------------------ public
    @property
    def name(self) -> str:
        """The material's name (from the metadata)."""
        return self.metadata.name

    @property
    def material_class(self) -> str:
        """The material's class (from the metadata)."""
        return self.metadata.material_class

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(H, W, n, 3)``."""
        return (self.height, self.width, len(self.sampling), 3)

    @property
    def nbytes(self) -> int:
        """Size of the decoded BTF as float32."""
        return self.height * self.width * len(self.sampling) * 3 * 4

    def __repr__(self) -> str:
        label = f"{self.name!r}, " if self.name else ""
        return (f"{type(self).__name__}({label}{self.height} x {self.width} texels, "
                f"{self.sampling!r})")

    def _check_yx(self, ys, xs) -> tuple[np.ndarray, np.ndarray]:
        ys = np.asarray(ys, dtype=np.int64)
        xs = np.asarray(xs, dtype=np.int64)
        if ys.shape != xs.shape:
            raise UnibtfError(f"ys and xs differ in shape: {ys.shape} vs {xs.shape}")
        if ys.size and (ys.min() < 0 or ys.max() >= self.height or xs.min() < 0
                        or xs.max() >= self.width):
            raise UnibtfError(
                f"texel index out of range for a {self.height} x {self.width} BTF")
        return ys, xs

    def abrdf(self, y: int, x: int) -> np.ndarray:
        """One texel's ABRDF: ``(n, 3)`` float32, linear RGB, in sampling order."""
        return self.texels([y], [x])[0]

    def texels(self, ys, xs) -> np.ndarray:
        """ABRDFs of texels ``(ys[i], xs[i])``: ``(N, n, 3)`` float32."""
        ys, xs = self._check_yx(ys, xs)
        flat = (ys * self.width + xs).reshape(-1)
        out = np.asarray(self._read_flat(flat), dtype=np.float32)
        return out.reshape(ys.shape + (len(self.sampling), 3))

    def image(self, i: int) -> np.ndarray:
        """The image of pair ``i``: ``(H, W, 3)`` float32."""
        n = len(self.sampling)
        if not -n <= int(i) < n:
            raise UnibtfError(f"pair index {i} out of range for {n} pairs")
        return np.asarray(self._read_image(int(i) % n), dtype=np.float32)

    def read_flat(self, flat, pairs=None) -> np.ndarray:
        """Texels at flat indices ``flat`` (``y * W + x``; any order, may repeat), at every
        pair or only at pair indices ``pairs``: ``(N, n, 3)`` / ``(N, len(pairs), 3)``
        float32, linear RGB, in sampling order."""
        flat = np.asarray(flat, dtype=np.int64).reshape(-1)
        if flat.size and (flat.min() < 0 or flat.max() >= self.height * self.width):
            raise UnibtfError(f"flat texel index out of range [0, {self.height * self.width}) "
                              f"for a {self.height} x {self.width} BTF")
        if pairs is None:
            return np.asarray(self._read_flat(flat), dtype=np.float32)
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1)
        n = len(self.sampling)
        if pairs.size and (pairs.min() < 0 or pairs.max() >= n):
            raise UnibtfError(f"pair index out of range [0, {n})")
        return np.asarray(self._read_pairs(flat, pairs), dtype=np.float32)

    def iter_chunks(self, chunk_texels: int = 4096) -> Iterator[TexelChunk]:
        """All texels in row-major runs of at most ``chunk_texels``."""
        total = self.height * self.width
        for start in range(0, total, chunk_texels):
            flat = np.arange(start, min(total, start + chunk_texels), dtype=np.int64)
            yield TexelChunk(flat, flat // self.width, flat % self.width,
                             np.asarray(self._read_flat(flat), dtype=np.float32))

    def crop(self, y0: int, x0: int, height: int, width: int) -> "Btf":
        """A lazy view of the texels ``[y0:y0+height, x0:x0+width]``."""
        if y0 < 0 or x0 < 0 or height <= 0 or width <= 0 or y0 + height > self.height \
                or x0 + width > self.width:
            raise UnibtfError(
                f"crop [{y0}:{y0 + height}, {x0}:{x0 + width}] does not fit a "
                f"{self.height} x {self.width} BTF")
        return CropBtf(self, y0, x0, height, width)

    def to_array(self, max_bytes: int = 2 << 30) -> np.ndarray:
        """The whole BTF as ``(H, W, n, 3)`` float32, refusing beyond ``max_bytes``."""
        if self.nbytes > max_bytes:
            raise UnibtfError(
                f"{self!r} is {self.nbytes / 2**30:.1f} GiB decoded; read it with "
                f"iter_chunks()/texels() or raise max_bytes")
        flat = np.arange(self.height * self.width)
        return np.asarray(self._read_flat(flat), dtype=np.float32).reshape(self.shape)

    def close(self) -> None:
        """Release file handles (no-op for in-memory BTFs)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class ArrayBtf(Btf):
    """A BTF held in memory as an ``(H, W, n, 3)`` array."""

    def __init__(self, values: np.ndarray, sampling: Sampling,
                 metadata: BtfMetadata | None = None):
        values = np.asarray(values)
        if values.ndim != 4 or values.shape[3] != 3 or values.shape[2] != len(sampling):
            raise UnibtfError(
                f"values must have shape (H, W, {len(sampling)}, 3) to match the sampling, "
                f"got {values.shape}")
        super().__init__(values.shape[0], values.shape[1], sampling, metadata)
        self.values = values
        self._flat_view = values.reshape(-1, values.shape[2], 3)

    def _read_flat(self, flat):
        return self._flat_view[flat].astype(np.float32, copy=False)

    def _read_image(self, i):
        return self.values[:, :, i, :].astype(np.float32)


class CropBtf(Btf):
    """A rectangular window onto another Btf (see `Btf.crop`)."""

    def __init__(self, parent: Btf, y0: int, x0: int, height: int, width: int):
        md = BtfMetadata.from_dict(parent.metadata.to_dict())
        md.extra = {**md.extra, "crop": [y0, x0, height, width]}
        super().__init__(height, width, parent.sampling, md)
        self.parent, self.y0, self.x0 = parent, y0, x0

    def _read_flat(self, flat):
        ys = flat // self.width + self.y0
        xs = flat % self.width + self.x0
        return self.parent._read_flat(ys * self.parent.width + xs)

    def _read_image(self, i):
        img = self.parent._read_image(i)
        return img[self.y0:self.y0 + self.height, self.x0:self.x0 + self.width]
