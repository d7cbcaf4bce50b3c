"""Training databases from BTF files: a user's own measured materials, referenced or copied.

`build_file_database(out_dir, paths)` turns files and folders that our readers open
(UBO2014 DFMF / FMF ``.btf``, UBO2003 / ATRIUM zips, UTIA folders, containers) into
entries of ``out_dir/database.json``, the index `unibtf.train` trains from; it merges
with entries already there, so procedural and measured materials mix freely.

Per material:

- **class**: from a labels CSV (``name,class[,split]``, header optional) or, without
  a row there, from the file name: its leading letters (``carpet01_W400xH400.btf`` ->
  ``carpet``); the digits after them are its index;
- **split**: the CSV's third column, else ``validation`` for the names given as
  ``validation``, else -- with neither -- the 12th material of each class (ordered by
  index, then name) as in Rainer et al. 2020, ``train`` for the rest;
- **storage**: *referenced* (default): the entry names the file by a path relative to
  the database folder and nothing is copied; a large file is never decoded whole --
  training reads a fixed random subset of at most ``max_texels`` texels through the
  reader (`Btf.texels`; a DFMF file reconstructs them from its factors). With
  ``copy=True`` each material is converted into a float16 container inside the
  database folder instead (all texels, the reader's values).

Errors name the file: a path that does not exist, a file no reader opens, two
materials of one name, a CSV row that names no given material.
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

from ..errors import BtfFormatError, ParameterError, UnibtfError

__all__ = ["FileMaterial", "collect_materials", "read_labels", "build_file_database",
           "DEFAULT_MAX_TEXELS", "class_from_name"]

DEFAULT_MAX_TEXELS = 4096
"""Texels a referenced material contributes to training (a fixed random subset): at
Dome 1's 22,801 pairs, 4,096 texels are 560 MB of float16 values in memory."""

_BTF_SUFFIXES = {".btf", ".h5", ".hdf5", ".zip"}


@dataclass
class FileMaterial:
    """One BTF file or folder found for the database."""

    name: str
    path: Path
    material_class: str
    index: int
    height: int
    width: int
    sampling: str
    pairs: int
    format: str


def class_from_name(name: str) -> tuple[str, int | None]:
    """``"carpet01_resampled"`` -> (``"carpet"``, 1): leading letters, then their digits."""
    m = re.match(r"([A-Za-z]+)[-_ ]?(\d+)?", name)
    if not m:
        return "unknown", None
    return m.group(1).lower(), (int(m.group(2)) if m.group(2) else None)


def _material_name(path: Path) -> str:
    name = path.name
    for suffix in (".btf", ".h5", ".hdf5", ".zip"):
        if name.lower().endswith(suffix):
            return name[: -len(suffix)]
    return name


def _describe(path: Path) -> FileMaterial:
    from ..formats import open as open_btf
    from ..formats import reader_for

    reader = reader_for(path)  # BtfFormatError naming the path when nothing claims it
    with open_btf(path) as btf:
        name = _material_name(path)
        cls, index = class_from_name(name)
        return FileMaterial(name=name, path=path, material_class=cls, index=index or 0,
                            height=btf.height, width=btf.width, sampling=btf.sampling.name,
                            pairs=len(btf.sampling),
                            format=reader.__name__.rsplit(".", 1)[-1])


def collect_materials(paths: Iterable[str | os.PathLike]) -> list[FileMaterial]:
    """The materials ``paths`` name: each path that a reader opens is one material; a
    folder that no reader claims contributes each of its entries that one does (not
    recursively; entries with a BTF suffix that fail to open are errors, others are
    skipped). Raises `UnibtfError` / `BtfFormatError` naming the path at fault."""
    from ..formats import reader_for

    found: list[FileMaterial] = []
    for p in map(Path, paths):
        if not p.exists():
            raise UnibtfError(f"{p}: no such file or folder")
        try:
            reader_for(p)
            found.append(_describe(p))
            continue
        except BtfFormatError:
            if not p.is_dir():
                raise
        before = len(found)
        for child in sorted(p.iterdir()):
            if child.name.startswith("."):
                continue
            try:
                found.append(_describe(child))
            except BtfFormatError:
                if child.suffix.lower() in _BTF_SUFFIXES:
                    raise
        if len(found) == before:
            raise UnibtfError(f"{p}: a folder with no BTF that unibtf can read (containers "
                              f".h5, UBO2014 .btf, UBO2003/ATRIUM zips, UTIA folders)")
    seen: dict[str, Path] = {}
    for m in found:
        if m.name in seen:
            raise UnibtfError(f"{m.path}: a second material named {m.name!r} (the first is "
                              f"{seen[m.name]}); rename one")
        seen[m.name] = m.path
    return found


def read_labels(path: str | os.PathLike) -> dict[str, tuple[str, str | None]]:
    """A labels CSV: ``name,class[,split]`` per row (a ``name,class`` header is skipped)
    -> {name: (class, split or None)}."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise UnibtfError(f"{path}: cannot read the labels CSV ({e})") from None
    labels: dict[str, tuple[str, str | None]] = {}
    for i, row in enumerate(csv.reader(text.splitlines()), start=1):
        row = [c.strip() for c in row]
        if not row or not any(row) or row[0].startswith("#"):
            continue
        if i == 1 and row[0].lower() == "name":
            continue
        if len(row) < 2 or not row[0] or not row[1]:
            raise UnibtfError(f"{path}: line {i}: expected name,class[,split], got {row}")
        split = row[2] if len(row) > 2 and row[2] else None
        if split not in (None, "train", "validation"):
            raise UnibtfError(f"{path}: line {i}: split must be 'train' or 'validation', "
                              f"got {split!r}")
        labels[row[0]] = (row[1], split)
    return labels


def _assign_splits(materials: list[FileMaterial], labels, validation: set[str] | None
                   ) -> dict[str, str]:
    splits: dict[str, str] = {}
    by_class: dict[str, list[FileMaterial]] = {}
    for m in materials:
        by_class.setdefault(m.material_class, []).append(m)
    for ms in by_class.values():
        ms.sort(key=lambda m: (m.index, m.name))
        for pos, m in enumerate(ms, start=1):
            explicit = labels.get(m.name, (None, None))[1]
            if explicit is not None:
                splits[m.name] = explicit
            elif validation is not None:
                splits[m.name] = "validation" if m.name in validation else "train"
            else:
                splits[m.name] = "validation" if pos == 12 else "train"
    return splits


def build_file_database(out_dir: str | os.PathLike, paths: Sequence[str | os.PathLike],
                        labels: str | os.PathLike | None = None,
                        validation: Sequence[str] | None = None, copy: bool = False,
                        max_texels: int = DEFAULT_MAX_TEXELS, progress: bool = False
                        ) -> list[dict]:
    """Add the materials in ``paths`` to the database in ``out_dir``; returns their entries.

    labels: a CSV path (see `read_labels`); validation: material names for the
    validation split (default: the 12th of each class); copy: convert into containers
    in ``out_dir`` instead of referencing; max_texels: texels a referenced material
    contributes to training (a fixed random subset; all when it has fewer)."""
    from ..synth.database import write_database_index

    if int(max_texels) < 1:
        raise UnibtfError(f"max_texels must be >= 1, got {max_texels}")
    out = Path(out_dir)
    materials = collect_materials(paths)
    label_map = read_labels(labels) if labels is not None else {}
    names = {m.name for m in materials}
    unknown = sorted(set(label_map) - names)
    if unknown:
        raise UnibtfError(f"{labels}: names no given material: {unknown[:5]} (materials: "
                          f"{sorted(names)[:8]})")
    val = None if validation is None else set(validation)
    if val is not None and val - names:
        raise ParameterError("validation", f"{ParameterError.NAME} names no given material: "
                                           f"{sorted(val - names)[:5]}")
    for m in materials:
        if m.name in label_map:
            m.material_class = label_map[m.name][0]
    splits = _assign_splits(materials, label_map, val)
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    it = materials
    if progress and copy:
        from tqdm import tqdm

        it = tqdm(materials, desc=f"copy into {out}", unit="material")
    for m in it:
        entry = {"name": m.name, "class": m.material_class, "index": m.index,
                 "split": splits[m.name], "texels": max(m.height, m.width),
                 "height": m.height, "width": m.width, "sampling": m.sampling,
                 "pairs": m.pairs, "source": "file", "format": m.format}
        if copy:
            from ..formats.convert import convert_btf

            target = out / f"{m.name}.h5"
            if m.path.resolve() != target.resolve():
                convert_btf(m.path, target, dtype="float16")
            entry.update(file=target.name, referenced=False, max_texels=None)
        else:
            rel = os.path.relpath(m.path.resolve(), out.resolve())
            entry.update(file=rel, referenced=True, max_texels=int(max_texels))
        entries.append(entry)
    write_database_index(out, entries)
    return entries
