"""The procedural database: build (resumable, parallel) and load seeded materials.

A build is the product classes x draws (indices) x sources x samplings. Layout of a
database folder::

    out_dir/{name}.h5             synth materials and Mitsuba sparse captures: containers
    out_dir/{name}/               Mitsuba materials at rings81: a UTIA image folder (EXR)
    out_dir/{name}.btf            Mitsuba materials at ubo2014: a UBO2014 DFMF file
    out_dir/{name}.material.json  the draw's record beside every non-container output
    out_dir/database.json         [{name, class, index, split, file, texels, sampling,
                                    source}, ...]
    out_dir/previews/{name}.png   contact sheets (with preview=True), and
    out_dir/previews/class-{class}.png  one sheet per class: every draw at one pair

Names and the split follow `unibtf.synth.material` (every 12th index is validation).
Mitsuba's outputs go through our own UTIA and DFMF writers so that training reads them
with the readers users' files go through. Every file is written atomically; a material
whose output exists and matches (name, texels, sampling, source, generator version) is
skipped, so a killed build resumes.
"""

from __future__ import annotations

import json
import os
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..atomic import atomic_write_text
from ..errors import BtfFormatError, UnibtfError
from ..sampling import Sampling
from .classes import ALL_CLASSES, CLASSES
from .material import (
    DEFAULT_SPP,
    GENERATOR_VERSION,
    INDICES,
    SOURCES,
    is_validation_index,
    material_name,
    material_sampling,
)

__all__ = ["build_database", "load_database", "write_database_index", "DATABASE_JSON",
           "is_database_file", "output_file", "entry_source", "check_build_arguments",
           "DFMF_COMPONENTS"]

DATABASE_JSON = "database.json"
DFMF_COMPONENTS = 32
"""Components per colour channel of the Mitsuba source's DFMF files (a common Bonn count)."""
_RECORD = ".material.json"


def entry_source(entry: dict) -> str:
    """What made a database.json entry's material: its ``source``, or for entries of
    older databases that lack one, ``"file"`` when it carries the keys of `make-database
    --from` (``referenced`` / ``format``) and ``"synth"`` otherwise."""
    source = entry.get("source")
    if source:
        return str(source)
    return "file" if "referenced" in entry or "format" in entry else "synth"


def output_file(name: str, source: str, sampling: str) -> str:
    """The file (or folder) name a material is stored under in the database folder."""
    if source == "mitsuba" and sampling == "rings81":
        return name  # a UTIA folder
    if source == "mitsuba" and sampling == "ubo2014":
        return f"{name}.btf"  # UBO2014 DFMF
    return f"{name}.h5"


def is_database_file(file_name: str) -> bool:
    """True for the names a build writes (materials of any class, records, previews)."""
    if file_name in ("previews", DATABASE_JSON):
        return True
    m = re.fullmatch(r"([a-z]+)(\d{2,})(-mitsuba)?(-ubo2014|-sparse\d+)?"
                     r"(\.h5|\.btf|\.material\.json)?", file_name)
    return m is not None and m.group(1) in ALL_CLASSES


def _entry(material_class: str, index: int, texels: int, sampling: Sampling,
           source: str) -> dict:
    name = material_name(material_class, index, source, sampling.name)
    return {"name": name, "class": material_class, "index": int(index),
            "split": "validation" if is_validation_index(index) else "train",
            "file": output_file(name, source, sampling.name), "texels": int(texels),
            "sampling": sampling.name, "source": source}


def _has_record(entry: dict) -> bool:
    """Whether an output is vouched for by a ``.material.json`` record: everything but
    our own renderer's containers, which carry the draw's metadata themselves."""
    return not (entry["source"] == "synth" and entry["file"].endswith(".h5"))


def _record(entry: dict, sampling: Sampling, spp: int) -> dict:
    r = {k: entry[k] for k in ("name", "class", "index", "split", "texels", "sampling",
                               "source")}
    r.update(generator_version=GENERATOR_VERSION, sampling_fingerprint=sampling.fingerprint(),
             spp=int(spp))
    return r


def _is_valid(out: Path, entry: dict, sampling: Sampling, dtype: np.dtype, spp: int) -> bool:
    """True when ``entry``'s output in ``out`` is a finished render of this very draw."""
    path = out / entry["file"]
    if not path.exists():
        return False
    if not _has_record(entry):
        from ..formats.container import ContainerBtf

        try:
            with ContainerBtf(path) as b:
                md = b.metadata
                return (md.name == entry["name"] and b.height == entry["texels"]
                        and b.width == entry["texels"] and b.sampling == sampling
                        and b.stored_dtype == dtype
                        and md.extra.get("generator_version") == GENERATOR_VERSION)
        except (BtfFormatError, OSError, KeyError, ValueError):
            return False
    record = out / f"{entry['name']}{_RECORD}"  # written after the output, atomically
    try:
        return json.loads(record.read_text()) == _record(entry, sampling, spp)
    except (OSError, ValueError):
        return False


def _write_output(out: Path, entry: dict, btf, dtype: str, spp: int) -> None:
    """Write ``btf`` where ``entry`` says, through the writer of its format."""
    path = out / entry["file"]
    record = out / f"{entry['name']}{_RECORD}"
    if record.exists():
        record.unlink()  # a stale record must not vouch for the new output while it is written
    if entry["file"].endswith(".h5"):
        from ..formats.container import write_container

        write_container(path, btf, dtype=dtype)
    elif entry["file"].endswith(".btf"):
        from ..formats.dfmf_writer import write_dfmf

        write_dfmf(path, btf, ncomp=min(DFMF_COMPONENTS, btf.height * btf.width))
    else:
        from ..formats.utia_writer import write_utia_folder

        if path.exists():
            import shutil

            shutil.rmtree(path)  # our own folder of an older draw (never a user's: guarded)
        write_utia_folder(path, btf, image_format="exr")
    if _has_record(entry):
        atomic_write_text(record, json.dumps(_record(entry, btf.sampling, spp), indent=1) + "\n")


def _build_one(out_dir: str, entry: dict, sampling_arrays: dict, dtype: str, preview: bool,
               spp: int, threads: int) -> str:
    """Worker: render one material, write its output (and preview); returns its name."""
    import torch

    from .material import make_material

    if threads:
        torch.set_num_threads(threads)
        if entry["source"] == "mitsuba":
            os.environ.setdefault("DRJIT_NUM_THREADS", str(threads))
    sampling = Sampling.from_arrays(**sampling_arrays)
    btf = make_material(entry["class"], index=entry["index"], texels=entry["texels"],
                        sampling=sampling, source=entry["source"], spp=spp)
    out = Path(out_dir)
    _write_output(out, entry, btf, dtype, spp)
    sheet = out / "previews" / f"{entry['name']}.png"
    if preview:
        from .preview import write_preview

        write_preview(btf, sheet)
    elif sheet.is_file():  # a contact sheet of an older draw: stale now
        sheet.unlink()
    return entry["name"]


def _samplings(samplings) -> list:
    """Names or `Sampling` objects, checked (a name must be one `Sampling.by_name` knows)."""
    out: list[Sampling | str] = []
    for s in samplings:
        if isinstance(s, Sampling):
            out.append(s)
        else:
            Sampling.by_name(str(s))  # refuse unknown names before any work
            out.append(str(s))
    if not out:
        raise UnibtfError("give at least one sampling")
    return out


def check_build_arguments(texels: int, classes: Sequence[str], indices: Iterable[int],
                          sources: Sequence[str], samplings: Sequence[Sampling | str],
                          spp: int, dtype: str) -> list:
    """Refuse, with one line, what `build_database` cannot build (before any work);
    returns the checked samplings (names, or `Sampling` objects as given)."""
    if int(texels) < 4:
        raise UnibtfError(f"texels must be at least 4, got {texels}")
    if np.dtype(dtype) not in (np.dtype(np.float16), np.dtype(np.float32)):
        raise UnibtfError(f"database dtype must be float16 or float32, got {dtype}")
    for c in classes:
        if c not in ALL_CLASSES:
            raise UnibtfError(f"unknown material class {c!r}; choose from {', '.join(ALL_CLASSES)}")
    for i in indices:
        if int(i) < 1:
            raise UnibtfError(f"material index must be >= 1, got {i}")
    for src in sources:
        if src not in SOURCES:
            raise UnibtfError(f"unknown source {src!r}; choose from {', '.join(SOURCES)}")
    if int(spp) < 1:
        raise UnibtfError(f"spp must be >= 1, got {spp}")
    return _samplings(samplings)


def _render_all(args: list[tuple[str, dict, dict, str, bool, int]], workers: int,
                bar) -> None:
    """Run `_build_one` on each of ``args``: in this process when ``workers`` <= 1 or
    there is at most one, else in a pool of spawned processes of one thread each;
    ``bar`` (a tqdm bar or None) counts the finished materials."""
    if workers <= 1 or len(args) <= 1:
        for a in args:
            _build_one(*a, threads=0)
            if bar is not None:
                bar.update(1)
        return
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(_build_one, *a, threads=1) for a in args]
        for f in as_completed(futures):
            f.result()
            if bar is not None:
                bar.update(1)


def _plan(out: Path, classes: list[str], indices: list[int], sources: list[str],
          names: list, texels: int, dt: np.dtype, spp: int,
          preview: bool) -> tuple[list[tuple], list[tuple]]:
    """Every (entry, sampling) of the build in (class, index, source, sampling) order, and
    what is left to do: (entry, sampling, True) to render, (entry, sampling, False) for
    a finished material that lacks only its contact sheet."""
    jobs = []  # (entry, sampling)
    for c in classes:
        for i in indices:
            for src in sources:
                for sname in names:
                    smp = material_sampling(sname, c, i)
                    jobs.append((_entry(c, i, texels, smp, src), smp))
    todo = []
    for e, smp in jobs:
        needs_preview = preview and not (out / "previews" / f"{e['name']}.png").is_file()
        if not _is_valid(out, e, smp, dt, spp):
            todo.append((e, smp, True))
        elif needs_preview:
            todo.append((e, smp, False))
    return jobs, todo


def build_database(out_dir, texels: int = 32, sampling: Sampling | str | None = None,
                   classes: Sequence[str] = CLASSES, indices: Iterable[int] = INDICES,
                   preview: bool = False, progress: bool = True, workers: int | None = None,
                   dtype: str = "float16", sources: Sequence[str] = ("synth",),
                   samplings: Sequence[Sampling | str] | None = None,
                   spp: int = DEFAULT_SPP) -> list[Path]:
    """Render and write every (class, index, source, sampling) material into ``out_dir``;
    resumable.

    ``samplings`` (names such as ``"rings81"``, ``"ubo2014"``, ``"sparse"``,
    ``"sparse300"``, or `Sampling` objects) defaults to ``[sampling]``, and that to
    rings81; a sparse sampling gives each draw its own seeded directions. ``sources``:
    ``"synth"`` (our renderer) and/or ``"mitsuba"`` (Mitsuba 3's path tracer at ``spp``
    samples). ``classes`` may be any of `ALL_CLASSES`; ``indices`` any integers >= 1
    (every 12th is validation). ``dtype`` is the stored value type of containers,
    float16 by default (half the disk; HDR values up to 65504 fit, relative error
    < 1e-3), or float32. ``workers`` processes render in parallel (default: the number
    of CPU cores), each with one thread. Shows a tqdm progress bar over materials when
    ``progress``; with ``preview`` also one contact sheet per material and one per class.
    Returns the output paths in (class, index, source, sampling) order.
    """
    out = Path(out_dir)
    samplings = [Sampling.rings81() if sampling is None else sampling] if samplings is None \
        else list(samplings)
    classes, indices, sources = list(classes), [int(i) for i in indices], list(sources)
    names = check_build_arguments(texels, classes, indices, sources, samplings, spp, dtype)
    texels, dt = int(texels), np.dtype(dtype)
    if "mitsuba" in sources:
        from ..mitsuba_runtime import available

        ok, why = available()
        if not ok:
            raise UnibtfError(f"the mitsuba source needs Mitsuba 3 ({why})")
    out.mkdir(parents=True, exist_ok=True)
    jobs, todo = _plan(out, classes, indices, sources, names, texels, dt, spp, preview)
    if workers is None:
        workers = max(1, min(len(os.sched_getaffinity(0)), len(todo)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo),
                   desc=f"database {out}", unit="material")
    render = [(e, smp) for e, smp, full in todo if full]
    for e, smp, full in todo:  # existing output, missing contact sheet
        if not full:
            from ..formats import open as open_btf
            from .preview import write_preview

            with open_btf(out / e["file"]) as b:
                write_preview(b, out / "previews" / f"{e['name']}.png")
            if bar is not None:
                bar.update(1)
    args = [(os.fspath(out), e, smp.to_arrays(), dt.name, preview, int(spp)) for e, smp in render]
    try:
        _render_all(args, workers, bar)
    finally:
        if bar is not None:
            bar.close()
    entries = [e for e, _ in jobs]
    write_database_index(out, entries)
    if preview:
        from .preview import write_class_sheet

        for c in classes:
            write_class_sheet(out, c, [e for e in entries if e["class"] == c])
    return [out / e["file"] for e in entries]


def write_database_index(out: Path, entries: list[dict]) -> None:
    """Merge ``entries`` into ``out/database.json`` (atomic), keeping other materials
    (procedural classes first, in `ALL_CLASSES` order, then the rest by class name)."""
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
    order = {c: k for k, c in enumerate(ALL_CLASSES)}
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
    missing = [e["file"] for e in entries if not Path(e["path"]).exists()]
    if missing:
        raise UnibtfError(f"{index_path}: {len(missing)} listed material file(s) missing, "
                          f"e.g. {missing[0]}; rerun 'unibtf make-database {out}' to finish")
    return entries
