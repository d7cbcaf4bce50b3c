"""Training from a database larger than memory: the on-disk cache of preprocessed values
and the background loader that reads the upcoming batches' texel rows.

When a training set's preprocessed values would exceed the recipe's RAM cap
(`TrainRecipe.memory_limit_gb`), `TrainingSet.from_database` writes them once into
``RUN_DIR/stream_cache.h5`` instead of holding them (`StreamCache`): one HDF5 file with
one *contiguous* dataset ``/{split}/values{g}`` of shape ``[T, n, 3]`` per sampling
group (texel rows, row-major), in the dtype the in-memory path would use (float16 above
`MEMORY_FLOAT32_LIMIT`, float32 below), filled by the very code that fills the
in-memory tensors, so both paths hold the same numbers bit for bit. A later run (a
resume) with the same files reuses the cache; its ``key`` attribute names every
material file with its size and modification time.

`DiskValues` reads rows of such a dataset with ``os.preadv`` at the dataset's byte offset:
the GIL is released during the read, nothing is cached in the process (file pages stay in
the OS page cache, which is not this process's RSS), and consecutive rows are one read.
`BatchPrefetcher` runs on a background thread: it walks the steps from the current one,
computes each epoch's plan itself (a pure function of seed and epoch, as
`TrainingSet.epoch_plan`), reads each batch's rows and puts them in a bounded queue,
whose depth the RAM cap sets; the training step takes them in step order. The seconds
the step waited on the queue are counted (`BatchPrefetcher.wait_seconds`), so that a
run can show it did not wait on disk.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..errors import UnibtfError

__all__ = ["DiskValues", "StreamCache", "BatchPrefetcher", "CACHE_NAME", "file_identity"]

CACHE_NAME = "stream_cache.h5"
_FORMAT = "unibtf-stream-cache"
_VERSION = 1
_NP_DTYPES = {torch.float32: np.float32, torch.float16: np.float16}


def file_identity(path: Path) -> list:
    """[path, size, mtime_ns] of a file (a folder: of every file inside it, sorted)."""
    path = Path(path)
    if path.is_dir():
        return [str(path), [file_identity(p) for p in sorted(path.rglob("*")) if p.is_file()]]
    st = path.stat()
    return [str(path.resolve()), st.st_size, st.st_mtime_ns]


def _pread_into(fd: int, buffer: memoryview, offset: int, path: Path) -> None:
    """Fill ``buffer`` from ``fd`` at ``offset`` (short reads continued)."""
    done = 0
    while done < len(buffer):
        got = os.preadv(fd, [buffer[done:]], offset + done)
        if got <= 0:
            raise UnibtfError(f"{path}: the stream cache ends early (read {done} of "
                              f"{len(buffer)} bytes at offset {offset}); delete it to rebuild")
        done += got


class DiskValues:
    """A read-only ``[T, n, 3]`` tensor of preprocessed values held in a contiguous HDF5
    dataset, read row by row on demand (``values[rows]`` with a 1-D index tensor, array
    or a slice). Stands in for `SamplingGroup.values` where the set streams: ``shape``,
    ``dtype``, ``device`` (cpu), ``contiguous()`` and ``to()`` (itself: rows are moved
    where they are used)."""

    device = torch.device("cpu")

    def __init__(self, path: str | os.PathLike, offset: int, shape, dtype: torch.dtype):
        self.path = Path(path)
        self.offset = int(offset)
        self.shape = torch.Size(shape)
        self.dtype = dtype
        self._np_dtype = np.dtype(_NP_DTYPES[dtype])
        self._row_bytes = int(self.shape[1]) * int(self.shape[2]) * self._np_dtype.itemsize
        self._fd = os.open(self.path, os.O_RDONLY)
        if os.fstat(self._fd).st_size < self.offset + self._row_bytes * int(self.shape[0]):
            os.close(self._fd)
            raise UnibtfError(f"{self.path}: the stream cache is shorter than its values "
                              f"{tuple(self.shape)}; delete it to rebuild")

    def __len__(self) -> int:
        return int(self.shape[0])

    @property
    def nbytes(self) -> int:
        """The bytes of the values on disk."""
        return self._row_bytes * int(self.shape[0])

    def contiguous(self) -> "DiskValues":
        """Itself: the rows are read on demand (the tensor call the training set makes)."""
        return self

    def to(self, *args, **kwargs) -> "DiskValues":
        """Itself: the rows stay on disk and are read to the CPU."""
        return self

    def rows(self, rows) -> torch.Tensor:
        """``[len(rows), n, 3]`` values of the rows, in the given order (duplicates allowed)."""
        rows = np.asarray(rows.cpu() if isinstance(rows, torch.Tensor) else rows,
                          dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= len(self)):
            raise IndexError(f"rows {rows.min()}..{rows.max()} outside 0..{len(self) - 1}")
        out = np.empty((len(rows), *self.shape[1:]), self._np_dtype)
        flat = memoryview(out.reshape(-1).view(np.uint8))
        # each row straight into its place (no sort, no gather copy: the GIL is held only
        # between reads); a run of consecutive rows is one read
        starts = np.flatnonzero(np.diff(rows, prepend=-2) != 1)
        ends = np.append(starts[1:], len(rows))
        rb = self._row_bytes
        for a, b in zip(starts.tolist(), ends.tolist()):
            _pread_into(self._fd, flat[a * rb:b * rb], self.offset + int(rows[a]) * rb,
                        self.path)
        return torch.from_numpy(out)

    def __getitem__(self, index) -> torch.Tensor:
        if isinstance(index, slice):
            return self.rows(np.arange(len(self))[index])
        return self.rows(index)

    def close(self) -> None:
        """Close the file."""
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self):
        try:
            self.close()
        except OSError:
            pass


class _DiskStore:
    """Where `MaterialSet.from_btfs` puts one split's groups: datasets of the cache
    being written (h5py, contiguous layout)."""

    def __init__(self, cache: "StreamCache", split: str):
        self.cache, self.split = cache, split
        self.datasets: list = []
        self.chunk_bytes = cache.chunk_bytes

    def allocate(self, shape, dtype: torch.dtype) -> int:
        f = self.cache._writing
        ds = f.require_group(self.split).create_dataset(
            f"values{len(self.datasets)}", shape=tuple(shape), dtype=_NP_DTYPES[dtype],
            track_times=False)
        self.datasets.append(ds)
        return len(self.datasets) - 1

    def write(self, g: int, first: int, values: torch.Tensor) -> None:
        self.datasets[g][first:first + values.shape[0]] = values.numpy()

    def read(self, g: int, start: int, stop: int) -> torch.Tensor:
        return torch.from_numpy(self.datasets[g][start:stop])

    def chunk_texels(self, n: int) -> int:
        """Texels a standardisation chunk holds: its float32 copy and temporaries (about
        16 bytes a value) within ``chunk_bytes``, at most the in-memory path's chunk."""
        return max(1, min(16 << 20, self.chunk_bytes // 16) // (n * 3))


class StreamCache:
    """``RUN_DIR/stream_cache.h5``: a training set's preprocessed values on disk.

    ``key`` (JSON-able) identifies what the cache holds: the material files (with size
    and modification time), their texel caps and the value dtype; a cache whose key
    differs is rebuilt. The file is written under a temporary name and renamed when
    complete (`commit`), so a killed build leaves no half cache behind."""

    def __init__(self, path: str | os.PathLike, key: dict, chunk_bytes: int = 64 << 20):
        self.path = Path(path)
        self.key = json.dumps(key, sort_keys=True)
        self.chunk_bytes = int(chunk_bytes)
        self._writing = None
        self._tmp: Path | None = None
        self.reused = False
        self.stored: dict = {}

    def existing(self) -> dict | None:
        """The stored preprocessing and layouts ({"preprocessing", "layout"}) if the file
        on disk holds this key, else None."""
        import h5py

        if not self.path.is_file():
            return None
        try:
            with h5py.File(self.path, "r") as f:
                if f.attrs.get("format") != _FORMAT or int(f.attrs.get("version", -1)) != \
                        _VERSION or f.attrs.get("key") != self.key:
                    return None
                return json.loads(f.attrs["contents"])
        except (OSError, KeyError, ValueError, TypeError):
            return None  # unreadable: rebuilt

    def begin(self) -> None:
        """Start writing the cache into a temporary file beside ``path``."""
        import h5py

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._writing = h5py.File(self._tmp, "w")
        self._writing.attrs["format"] = _FORMAT
        self._writing.attrs["version"] = _VERSION

    def store(self, split: str) -> _DiskStore:
        """A writer of one split's values (starts the file on first use)."""
        if self._writing is None:
            self.begin()
        return _DiskStore(self, split)

    def commit(self, contents: dict) -> None:
        """Record ``contents`` (preprocessing, layouts) and the key; close and rename."""
        f = self._writing
        f.attrs["contents"] = json.dumps(contents)
        f.attrs["key"] = self.key  # last: a file without it is never reused
        f.close()
        self._writing = None
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        """Close and delete an unfinished cache file."""
        if self._writing is not None:
            self._writing.close()
            self._writing = None
        if self._tmp is not None and self._tmp.exists():
            self._tmp.unlink()

    def values(self, split: str) -> list[DiskValues]:
        """The committed file's value datasets of ``split``, in group order."""
        import h5py

        out = []
        with h5py.File(self.path, "r") as f:
            if split not in f:
                return out
            grp = f[split]
            for g in range(len(grp)):
                ds = grp[f"values{g}"]
                offset = ds.id.get_offset()
                if offset is None:  # never written (an empty group): nothing to read
                    raise UnibtfError(f"{self.path}: /{split}/values{g} holds no data; "
                                      f"delete the file to rebuild")
                dtype = torch.float16 if ds.dtype == np.float16 else torch.float32
                out.append(DiskValues(self.path, offset, ds.shape, dtype))
        return out


class BatchPrefetcher:
    """Reads the texel rows of steps ``start, start + 1, ...`` on a background thread.

    ``plan_of(epoch)``: that epoch's list of (group, rows); ``groups``: the groups'
    `DiskValues`; ``depth``: batches held ready (the queue's bound). `get(step)` returns
    (rows, values [B, n, 3]) of ``step``, which must be the next step in order."""

    def __init__(self, plan_of: Callable[[int], list], groups: list[DiskValues],
                 steps_per_epoch: int, start: int, depth: int):
        self._plan_of = plan_of
        self._groups = groups
        self._spe = int(steps_per_epoch)
        self.next_step = int(start)
        self.depth = max(1, int(depth))
        self._queue: queue.Queue = queue.Queue(maxsize=self.depth)
        self._stop = threading.Event()
        self.wait_seconds = 0.0
        """Seconds `get` waited for a batch after the first (the steady state)."""
        self.first_wait_seconds = 0.0
        """Seconds the first `get` waited (the loader's start)."""
        self.waits = 0
        """Calls of `get` after the first that found the queue empty."""
        self.steps = 0
        self._thread = threading.Thread(target=self._run, args=(int(start),),
                                        name="unibtf-prefetch", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, step: int) -> None:
        plans: dict[int, list] = {}
        try:
            while not self._stop.is_set():
                epoch, index = divmod(step, self._spe)
                if epoch not in plans:
                    plans = {epoch: self._plan_of(epoch)}  # only the current epoch's
                gi, rows = plans[epoch][index]
                values = self._groups[gi].rows(rows)
                if not self._put((step, rows, values)):
                    return
                step += 1
        except BaseException as e:  # handed to the training thread, which raises it
            self._put((None, None, e))

    def get(self, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The rows and values of ``step`` (steps in order); re-raises the thread's error."""
        if step != self.next_step:
            raise RuntimeError(f"prefetcher expected step {self.next_step}, got {step}")
        t0 = time.monotonic()
        if self._queue.empty() and self.steps:
            self.waits += 1
        item = self._queue.get()
        if self.steps:
            self.wait_seconds += time.monotonic() - t0
        else:
            self.first_wait_seconds = time.monotonic() - t0
        if item[0] is None:
            raise item[2]
        self.next_step += 1
        self.steps += 1
        return item[1], item[2]

    def close(self) -> None:
        """Stop the prefetching thread."""
        self._stop.set()
        self._thread.join(timeout=5.0)
