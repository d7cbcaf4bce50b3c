"""make_material: one seeded procedural material of the database as an `ArrayBtf`.

A material is named ``f"{class}{index:02d}"`` (``"fabric12"``); index 12 of every
class is the validation split, 1..11 train. Its seed is derived from (class, index)
unless given, so the same arguments always give the same bytes.
"""

from __future__ import annotations

import hashlib

import numpy as np

from ..btf import ArrayBtf, BtfMetadata
from ..errors import UnibtfError
from ..sampling import Sampling
from .classes import CLASSES, generate_surface
from .render import render_surface

__all__ = ["make_material", "material_seed", "material_name", "default_supersample",
           "GENERATOR_VERSION", "VALIDATION_INDEX", "INDICES"]

GENERATOR_VERSION = 2
"""Bumped whenever a (class, index, texels, sampling) draw changes its values."""
VALIDATION_INDEX = 12
INDICES = range(1, 13)


def material_name(material_class: str, index: int) -> str:
    return f"{material_class}{int(index):02d}"


def material_seed(material_class: str, index: int) -> int:
    """The default seed of (class, index): a stable hash, the same on every machine."""
    digest = hashlib.sha256(f"unibtf.synth/{material_class}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def default_supersample(texels: int) -> int:
    """Internal supersampling: 2 x 2 for texels <= 48 (antialiasing), 1 above (speed)."""
    return 2 if texels <= 48 else 1


def make_material(material_class: str, index: int = 1, texels: int = 32,
                  sampling: Sampling | None = None, seed: int | None = None,
                  supersample: int | None = None, noise_level: float = 0.01,
                  progress: bool = False) -> ArrayBtf:
    """Render procedural material ``index`` (1..12) of ``material_class`` to a BTF.

    ``texels`` is the side of the square texel grid (the sample is one tile, so a larger
    grid shows the same material finer); ``sampling`` defaults to
    `Sampling.rings81`; ``seed`` defaults to `material_seed` of (class, index).
    Values are linear radiance for unit irradiance (see `unibtf.synth.render`).
    """
    if material_class not in CLASSES:
        raise UnibtfError(f"unknown material class {material_class!r}; choose one of "
                          f"{', '.join(CLASSES)}")
    index = int(index)
    if not 1 <= index <= 12:
        raise UnibtfError(f"material index must be 1..12, got {index}")
    texels = int(texels)
    if texels < 4:
        raise UnibtfError(f"texels must be at least 4, got {texels}")
    sampling = Sampling.rings81() if sampling is None else sampling
    seed = material_seed(material_class, index) if seed is None else int(seed)
    ss = default_supersample(texels) if supersample is None else int(supersample)
    rng = np.random.default_rng(seed)
    surface = generate_surface(material_class, rng, texels * ss)
    values = render_surface(surface, sampling, supersample=ss, noise_level=noise_level,
                            noise_seed=seed, progress=progress)  # (T, T, n, 3)
    name = material_name(material_class, index)
    metadata = BtfMetadata(
        name=name,
        material_class=material_class,
        split="validation" if index == VALIDATION_INDEX else "train",
        units="linear radiance for unit irradiance",
        source="procedural",
        extra={
            "seed": seed,
            "index": index,
            "generator": "unibtf.synth",
            "generator_version": GENERATOR_VERSION,
            "supersample": ss,
            "noise_level": noise_level,
            "parameters": surface.params,
        },
    )
    return ArrayBtf(values, sampling, metadata)
