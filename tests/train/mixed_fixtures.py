"""Builders of small mixed databases (several samplings and sources in one database.json)
for the streaming, selection and sampling-mix tests (imported by name)."""

from __future__ import annotations

import json
from pathlib import Path

from train_fixtures import analytic_material, tiny_sampling

from unibtf.btf import ArrayBtf, BtfMetadata
from unibtf.formats.container import write_container
from unibtf.sampling import Sampling, directions_from_degrees


def small_product() -> Sampling:
    """4 lights x 4 views = 16 pairs (another n than tiny49's 49)."""
    d = directions_from_degrees([0, 40, 40, 40], [0, 0, 120, 240])
    return Sampling.product(d, d, name="small16")


def write_mixed_database(folder: Path, spec, size: int = 6, old_style: bool = False) -> Path:
    """``spec``: (class, source, sampling, count) rows; material i of a row is
    f"{class}{i:02d}" (+ "-{source}" / "-{sampling name}" suffixes as the database
    contract names them), the last of each row validation. ``old_style``: entries
    without "source" and "sampling" keys (a database written before they existed)."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for row, (cls, source, sampling, count) in enumerate(spec):
        for i in range(1, count + 1):
            name = f"{cls}{i:02d}" + ("" if source == "synth" else f"-{source}") + \
                ("" if sampling.name in ("rings81", "tiny49") else f"-{sampling.name}")
            split = "validation" if i == count else "train"
            values = analytic_material(100 * row + i, size, sampling)
            md = BtfMetadata(name=name, material_class=cls, split=split, source="test")
            write_container(folder / f"{name}.h5", ArrayBtf(values, sampling, md))
            e = {"name": name, "class": cls, "index": i, "split": split, "file": f"{name}.h5"}
            if not old_style:
                e.update(source=source, sampling=sampling.name)
            entries.append(e)
    (folder / "database.json").write_text(json.dumps(entries, indent=1))
    return folder


__all__ = ["small_product", "tiny_sampling", "write_mixed_database"]
