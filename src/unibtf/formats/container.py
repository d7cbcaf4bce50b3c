"""The unibtf dataset container: one HDF5 file per material.

Why HDF5 (h5py) and not zarr: a material is one self-describing file (easy to copy,
checksum and ship), chunked random access to texels is native, wheels exist for every
platform, and other tools (h5dump, HDFView, MATLAB) can read it. Zarr's folder of
small files buys little for per-material data of tens of MB to a few GB.

Layout (format version 1):

- root attributes: ``format = "unibtf-container"``, ``version = 1``, ``height``,
  ``width``, ``metadata`` (JSON of `BtfMetadata`);
- ``/sampling/light``, ``/sampling/view``: ``(n, 3)`` float64 unit vectors, with
  attributes ``name``, ``n_lights``, ``n_views`` (-1 when not a product sampling);
- ``/values``: ``(H * W, n, 3)`` float32 or float16, texels in row-major order
  (flat index ``y * W + x``), chunked along texels (about 1 MiB a chunk) so that a
  random texel costs one chunk read and a row-major pass streams.

Values round-trip bit-exactly in the stored dtype.

Reading checks every attribute's type and every dataset's shape and dtype before
reading data (a damaged file claiming a huge sampling allocates nothing), and turns
whatever h5py raises on a damaged file, when opening and on every later read, into a
`BtfFormatError` naming the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from ..atomic import atomic_output
from ..btf import Btf, BtfMetadata
from ..errors import BtfFormatError, UnibtfError
from ..sampling import Sampling

__all__ = ["write_container", "ContainerBtf", "sniff", "open_btf", "describe", "FORMAT", "VERSION"]

FORMAT = "unibtf-container"
VERSION = 1
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_CHUNK_BYTES = 1 << 20
_MAX_PAIRS = 1 << 22  # (light, view) pairs a container may hold; measured BTFs: 6,561
_H5_ERRORS = (OSError, RuntimeError, ValueError, TypeError, KeyError, AttributeError,
              IndexError, OverflowError)  # what h5py raises on damaged files


def _chunk_texels(n: int, itemsize: int, total: int) -> int:
    return int(max(1, min(total, _CHUNK_BYTES // max(1, n * 3 * itemsize))))


def write_container(path: str | os.PathLike, btf: Btf, dtype=np.float32,
                    compression: str | None = None, progress: bool = False) -> Path:
    """Write ``btf`` to ``path`` as a container, streaming texels; atomic.

    ``dtype`` is float32 (exact) or float16 (half the size); ``compression`` is None,
    ``"lzf"`` or ``"gzip"``.
    """
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float16)):
        raise ValueError(f"container dtype must be float32 or float16, got {dtype}")
    path = Path(path)
    n = len(btf.sampling)
    total = btf.height * btf.width
    chunk = _chunk_texels(n, dtype.itemsize, total)
    with atomic_output(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT
            f.attrs["version"] = VERSION
            f.attrs["height"] = btf.height
            f.attrs["width"] = btf.width
            f.attrs["metadata"] = json.dumps(btf.metadata.to_dict())
            s = btf.sampling.to_arrays()
            g = f.create_group("sampling")
            g.create_dataset("light", data=s["light"])
            g.create_dataset("view", data=s["view"])
            g.attrs["name"] = s["name"]
            g.attrs["n_lights"] = s["n_lights"]
            g.attrs["n_views"] = s["n_views"]
            ds = f.create_dataset("values", shape=(total, n, 3), dtype=dtype,
                                  chunks=(chunk, n, 3), compression=compression)
            step = max(chunk, (64 << 20) // max(1, n * 3 * 4) // chunk * chunk)
            it = btf.iter_chunks(step)
            if progress:
                from tqdm import tqdm

                it = tqdm(it, total=(total + step - 1) // step, desc=f"write {path.name}",
                          unit="chunk")
            for c in it:
                ds[c.flat[0]:c.flat[-1] + 1] = c.values.astype(dtype, copy=False)
    return path


def sniff(path: Path) -> bool:
    """True when ``path`` is an HDF5 file holding our container."""
    if not path.is_file():
        return False
    with path.open("rb") as fh:
        if fh.read(8) != _HDF5_MAGIC:
            return False
    return True


class ContainerBtf(Btf):
    """A lazy `Btf` over a container file (h5py, chunked reads)."""

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        self.path = path
        try:
            self._file = h5py.File(path, "r")
        except _H5_ERRORS as e:
            raise BtfFormatError(path, f"not a readable HDF5 file ({e})") from None
        f = self._file
        try:
            if _str_attr(f.attrs, "format", "", path) != FORMAT:
                raise BtfFormatError(path, f"HDF5 file without format={FORMAT!r}; "
                                           "not a unibtf container")
            version = _int_attr(f.attrs, "version", -1, path)
            if version != VERSION:
                raise BtfFormatError(path, f"container version {version}; this unibtf reads "
                                           f"version {VERSION}")
            for key in ("sampling/light", "sampling/view", "values"):
                if key not in f:
                    raise BtfFormatError(path, f"missing dataset /{key}")
            g = f["sampling"]
            for key in ("light", "view"):
                ds = g[key]
                if not isinstance(ds, h5py.Dataset) or len(ds.shape) != 2 \
                        or ds.shape[1] != 3 or not 1 <= ds.shape[0] <= _MAX_PAIRS \
                        or ds.dtype.kind != "f":
                    raise BtfFormatError(path, f"/sampling/{key} must be (n, 3) floats with "
                                               f"1 <= n <= {_MAX_PAIRS}, got "
                                               f"{getattr(ds, 'shape', None)} "
                                               f"{getattr(ds, 'dtype', type(ds).__name__)}")
            sampling = Sampling.from_arrays(g["light"][()], g["view"][()],
                                            _str_attr(g.attrs, "name", "custom", path),
                                            _int_attr(g.attrs, "n_lights", -1, path),
                                            _int_attr(g.attrs, "n_views", -1, path))
            h, w = _int_attr(f.attrs, "height", None, path), _int_attr(f.attrs, "width", None, path)
            if h < 1 or w < 1:
                raise BtfFormatError(path, f"height {h} and width {w} must be at least 1")
            self._values = f["values"]
            if not isinstance(self._values, h5py.Dataset) \
                    or self._values.dtype not in (np.float32, np.float16):
                raise BtfFormatError(path, f"/values must hold float32 or float16, got "
                                           f"{getattr(self._values, 'dtype', 'a group')}")
            if self._values.shape != (h * w, len(sampling), 3):
                raise BtfFormatError(
                    path, f"/values has shape {self._values.shape}, expected "
                          f"({h * w}, {len(sampling)}, 3) from height, width and sampling")
            md = BtfMetadata.from_dict(json.loads(_str_attr(f.attrs, "metadata", "{}", path)))
        except BtfFormatError:
            f.close()
            raise
        except (*_H5_ERRORS, json.JSONDecodeError, UnibtfError) as e:
            f.close()
            raise BtfFormatError(path, f"malformed container: {e}") from None
        if not md.source:
            md.source = os.fspath(path)
        super().__init__(h, w, sampling, md)

    @property
    def stored_dtype(self) -> np.dtype:
        """The dtype the values are stored in."""
        return self._values.dtype

    def _read_values(self, selection) -> np.ndarray:
        """``/values[selection]`` as float32; a damaged chunk is a BtfFormatError."""
        try:
            return self._values[selection].astype(np.float32, copy=False)
        except _H5_ERRORS as e:
            raise BtfFormatError(self.path, f"cannot read /values ({type(e).__name__}: "
                                            f"{e})") from None

    def _read_flat(self, flat):
        flat = np.asarray(flat, dtype=np.int64)
        if flat.size == 0:
            return np.empty((0, len(self.sampling), 3), np.float32)
        if flat.size > 1 and np.all(np.diff(flat) == 1):  # contiguous run: one slice
            return self._read_values(slice(int(flat[0]), int(flat[-1]) + 1))
        uniq, inverse = np.unique(flat, return_inverse=True)
        data = self._read_values(uniq)  # h5py needs increasing indices
        return data if len(uniq) == len(flat) and np.array_equal(uniq, flat) else data[inverse]

    def _read_image(self, i):
        return self._read_values((slice(None), i, slice(None))).reshape(self.height, self.width, 3)

    def close(self):
        """Close the HDF5 file."""
        if self._file:
            self._file.close()

    def load(self) -> "Btf":
        """The whole material in memory as an `ArrayBtf` (for training)."""
        from ..btf import ArrayBtf

        try:
            values = self._values[()]
        except _H5_ERRORS as e:
            raise BtfFormatError(self.path, f"cannot read /values ({type(e).__name__}: "
                                            f"{e})") from None
        return ArrayBtf(values.reshape(self.height, self.width, len(self.sampling), 3),
                        self.sampling, self.metadata)


def _int_attr(attrs, key: str, default, path) -> int:
    """An integer attribute (a missing one is ``default``, or an error when None)."""
    if key not in attrs:
        if default is None:
            raise BtfFormatError(path, f"missing attribute {key!r}")
        return default
    v = attrs[key]
    if isinstance(v, np.ndarray) and v.shape in ((), (1,)):
        v = v.reshape(()).item()
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise BtfFormatError(path, f"attribute {key!r} must be an integer, got {v!r:.60}")
    return int(v)


def _str_attr(attrs, key: str, default: str, path) -> str:
    v = attrs.get(key, default)
    if isinstance(v, bytes):
        v = v.decode("utf-8", errors="replace")
    if not isinstance(v, str):
        raise BtfFormatError(path, f"attribute {key!r} must be a string, got {v!r:.60}")
    return v


def open_btf(path: Path) -> Btf:
    """Open our container at ``path`` as a lazy `Btf`."""
    return ContainerBtf(path)


def describe(path: Path) -> dict:
    """Facts about the container at ``path`` (`unibtf.describe`)."""
    with ContainerBtf(path) as b:
        v = b._values
        sample = b.read_flat(np.unique(np.linspace(0, b.height * b.width - 1, 64).astype(int)))
        return {
            "variant": f"unibtf container v{VERSION} ({v.dtype}, chunks {v.chunks}, "
                       f"compression {v.compression})",
            "texels": f"{b.height} x {b.width}",
            "sampling": repr(b.sampling),
            "value_range_sampled": [float(sample.min()), float(sample.max())],
            "metadata": b.metadata.to_dict(),
        }
