"""The procedural database: build (resumable, parallel) and load the 7 x 12 materials.

Layout of a database folder::

    out_dir/{name}.h5          one dataset container per material (float16 by default)
    out_dir/database.json      [{name, class, index, split, file, texels, sampling}, ...]
    out_dir/previews/{name}.png  contact sheets (with preview=True)

Every file is written atomically; a material whose file already exists and matches
(name, texels, sampling, generator version) is skipped, so a killed build resumes.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..atomic import atomic_write_text
from ..errors import BtfFormatError, UnibtfError
from ..sampling import Sampling
from .classes import CLASSES
from .material import GENERATOR_VERSION, INDICES, material_name

__all__ = ["build_database", "load_database", "write_database_index", "DATABASE_JSON"]

DATABASE_JSON = "database.json"


def _entry(material_class: str, index: int, texels: int, sampling: Sampling) -> dict:
    name = material_name(material_class, index)
    return {"name": name, "class": material_class, "index": int(index),
            "split": "validation" if int(index) == 12 else "train", "file": f"{name}.h5",
            "texels": int(texels), "sampling": sampling.name}


def _is_valid(path: Path, name: str, texels: int, sampling: Sampling, dtype: np.dtype) -> bool:
    """True when ``path`` is a finished container of this very draw."""
    if not path.is_file():
        return False
    from ..formats.container import ContainerBtf

    try:
        with ContainerBtf(path) as b:
            md = b.metadata
            return (md.name == name and b.height == texels and b.width == texels
                    and b.sampling == sampling and b.stored_dtype == dtype
                    and md.extra.get("generator_version") == GENERATOR_VERSION)
    except (BtfFormatError, OSError, KeyError, ValueError):
        return False


def _build_one(out_dir: str, material_class: str, index: int, texels: int,
               sampling_arrays: dict, dtype: str, preview: bool, threads: int) -> str:
    """Worker: render one material, write its container (and preview); returns its name."""
    import torch

    from ..formats.container import write_container
    from .material import make_material

    if threads:
        torch.set_num_threads(threads)
    sampling = Sampling.from_arrays(**sampling_arrays)
    btf = make_material(material_class, index=index, texels=texels, sampling=sampling)
    out = Path(out_dir)
    name = btf.metadata.name
    write_container(out / f"{name}.h5", btf, dtype=dtype)
    sheet = out / "previews" / f"{name}.png"
    if preview:
        from .preview import write_preview

        write_preview(btf, sheet)
    elif sheet.is_file():  # a contact sheet of an older draw: stale now
        sheet.unlink()
    return name


def build_database(out_dir, texels: int = 32, sampling: Sampling | None = None,
                   classes: Sequence[str] = CLASSES, indices: Iterable[int] = INDICES,
                   preview: bool = False, progress: bool = True, workers: int | None = None,
                   dtype: str = "float16") -> list[Path]:
    """Render and write every (class, index) material into ``out_dir``; resumable.

    ``sampling`` defaults to `Sampling.rings81`; ``dtype`` is the stored value type,
    float16 by default (half the disk; HDR values up to 65504 fit, relative error
    < 1e-3), or float32. ``workers`` processes render in parallel (default: the
    number of CPU cores), each rendering with one torch thread. Shows a tqdm progress
    bar over materials when ``progress``. Returns the container paths in (class, index)
    order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sampling = Sampling.rings81() if sampling is None else sampling
    texels = int(texels)
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float16), np.dtype(np.float32)):
        raise UnibtfError(f"database dtype must be float16 or float32, got {dtype}")
    classes = list(classes)
    for c in classes:
        if c not in CLASSES:
            raise UnibtfError(f"unknown material class {c!r}; choose from {', '.join(CLASSES)}")
    indices = [int(i) for i in indices]
    for i in indices:
        if not 1 <= i <= 12:
            raise UnibtfError(f"material index must be 1..12, got {i}")
    entries = [_entry(c, i, texels, sampling) for c in classes for i in indices]
    todo = []
    for e in entries:
        path = out / e["file"]
        needs_preview = preview and not (out / "previews" / f"{e['name']}.png").is_file()
        if not _is_valid(path, e["name"], texels, sampling, dt):
            todo.append((e, True))
        elif needs_preview:
            todo.append((e, False))
    if workers is None:
        workers = max(1, min(len(os.sched_getaffinity(0)), len(todo)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(entries), initial=len(entries) - len(todo),
                   desc=f"database {out}", unit="material")
    render = [e for e, full in todo if full]
    previews_only = [e for e, full in todo if not full]
    for e in previews_only:  # existing container, missing contact sheet
        from ..formats.container import ContainerBtf
        from .preview import write_preview

        with ContainerBtf(out / e["file"]) as b:
            write_preview(b, out / "previews" / f"{e['name']}.png")
        if bar is not None:
            bar.update(1)
    args = [(os.fspath(out), e["class"], e["index"], texels, sampling.to_arrays(), dt.name,
             preview) for e in render]
    try:
        if workers <= 1 or len(render) <= 1:
            for a in args:
                _build_one(*a, threads=0)
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=workers,
                                     mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_build_one, *a, threads=1) for a in args]
                for f in as_completed(futures):
                    f.result()
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    write_database_index(out, entries)
    return [out / e["file"] for e in entries]


def write_database_index(out: Path, entries: list[dict]) -> None:
    """Merge ``entries`` into ``out/database.json`` (atomic), keeping other materials
    (procedural classes first, in `CLASSES` order, then the rest by class name)."""
    index_path = out / DATABASE_JSON
    merged: dict[str, dict] = {}
    if index_path.is_file():
        try:
            for e in json.loads(index_path.read_text()):
                merged[e["name"]] = e
        except (json.JSONDecodeError, KeyError, TypeError):
            merged = {}
    for e in entries:
        merged[e["name"]] = e
    order = {c: k for k, c in enumerate(CLASSES)}
    rows = sorted(merged.values(), key=lambda e: (order.get(e["class"], len(order)),
                                                   e["class"], e["index"], e["name"]))
    atomic_write_text(index_path, json.dumps(rows, indent=1) + "\n")


def load_database(out_dir) -> list[dict]:
    """The entries of ``out_dir/database.json``, each with ``path`` (absolute) added."""
    out = Path(out_dir)
    index_path = out / DATABASE_JSON
    if not index_path.is_file():
        raise UnibtfError(f"{index_path}: no database index here; build one with "
                          f"'unibtf make-database {out}'")
    try:
        rows = json.loads(index_path.read_text())
        entries = [dict(e, path=os.fspath((out / e["file"]).resolve())) for e in rows]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise UnibtfError(f"{index_path}: malformed database index ({e})") from None
    missing = [e["file"] for e in entries if not Path(e["path"]).is_file()]
    if missing:
        raise UnibtfError(f"{index_path}: {len(missing)} listed material file(s) missing, "
                          f"e.g. {missing[0]}; rerun 'unibtf make-database {out}' to finish")
    return entries
