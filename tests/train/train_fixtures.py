"""Builders of tiny training databases (imported by name: no conftest clash).

`tiny_sampling` (7 x 7 pairs), `analytic_material` (a diffuse albedo plus a
Blinn-Phong-like lobe per texel) and `write_tiny_database`, which writes them the way
unibtf.synth writes a database (one container per material + database.json).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from unibtf.btf import ArrayBtf, BtfMetadata
from unibtf.formats.container import write_container
from unibtf.sampling import Sampling, directions_from_degrees


def tiny_sampling() -> Sampling:
    """7 lights x 7 views = 49 pairs."""
    theta = [0, 30, 30, 30, 60, 60, 60]
    phi = [0, 0, 120, 240, 60, 180, 300]
    d = directions_from_degrees(theta, phi)
    return Sampling.product(d, d, name="tiny49")


def analytic_material(seed: int, size: int, sampling: Sampling) -> np.ndarray:
    """(size, size, n, 3): per texel a diffuse albedo and a Blinn-Phong-like lobe."""
    rng = np.random.default_rng(seed)
    t = size * size
    albedo = rng.uniform(0.05, 0.9, (t, 1, 3)) * rng.uniform(0.3, 1.0, (1, 1, 3))
    spec = rng.uniform(0.0, 2.0, (t, 1, 1)) * (seed % 3) / 2
    expo = rng.uniform(5, 60, (t, 1, 1))
    light, view = sampling.light, sampling.view
    h = light + view
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    cos_l = light[:, 2][None, :, None]
    lobe = spec * h[:, 2][None, :, None] ** expo
    values = (albedo / np.pi + lobe) * cos_l + 1e-3
    return values.reshape(size, size, len(sampling), 3).astype(np.float32)


def write_tiny_database(folder: Path, classes=("wood", "felt"), per_class: int = 3,
                        size: int = 6, sampling: Sampling | None = None) -> Path:
    """``per_class`` materials per class; the last of each class is validation."""
    sampling = sampling or tiny_sampling()
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for ci, cls in enumerate(classes):
        for i in range(1, per_class + 1):
            name = f"{cls}{i:02d}"
            split = "validation" if i == per_class else "train"
            values = analytic_material(100 * ci + i, size, sampling)
            md = BtfMetadata(name=name, material_class=cls, split=split, source="test")
            write_container(folder / f"{name}.h5", ArrayBtf(values, sampling, md))
            entries.append({"name": name, "class": cls, "index": i, "split": split,
                            "file": f"{name}.h5"})
    (folder / "database.json").write_text(json.dumps(entries, indent=1))
    return folder
