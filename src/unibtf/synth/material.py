"""make_material: one seeded procedural material of the database as an `ArrayBtf`.

A material is one draw (class, index) of a generator, rendered by one source at one
sampling. The draw (micro-geometry and reflectance) depends only on (class, index); the
source is our own tensor renderer (``"synth"``, `unibtf.synth.render`) or Mitsuba 3's
path tracer (``"mitsuba"``, `unibtf.synth.mitsuba_source`). Names
(`material_name`): ``f"{class}{index:02d}"`` (``"fabric12"``) for the synth source at
rings81 or a custom sampling, with ``"-mitsuba"`` for the path tracer and
``"-ubo2014"`` / ``"-sparse300"`` for those samplings (``"fabric12-mitsuba-ubo2014"``).
Every index divisible by 12 is the validation split (so the 12th draw of each class is
validation at every source and sampling), the others train. Seeds come from (class,
index) unless given, so the same arguments always give the same bytes; a sparse
capture's directions are seeded by the draw too (`material_sampling`).
"""

from __future__ import annotations

import hashlib

import numpy as np

from ..btf import ArrayBtf, BtfMetadata
from ..errors import UnibtfError
from ..sampling import Sampling, sampling_kind
from .classes import ALL_CLASSES, generate_surface
from .render import render_surface

__all__ = ["make_material", "material_seed", "material_name", "material_sampling",
           "is_validation_index", "default_supersample", "GENERATOR_VERSION",
           "VALIDATION_INDEX", "INDICES", "SOURCES", "DEFAULT_SPP"]

SOURCES: tuple[str, ...] = ("synth", "mitsuba")
"""The renderers a database material can come from."""
DEFAULT_SPP = 16
"""Samples per texel and pair of the Mitsuba source (its Monte Carlo noise)."""

GENERATOR_VERSION = 2
"""Bumped whenever a (class, index, texels, sampling) draw changes its values."""
VALIDATION_INDEX = 12
INDICES = range(1, 13)


def is_validation_index(index: int) -> bool:
    """True for the validation draws: every index divisible by `VALIDATION_INDEX` (12)."""
    return int(index) % VALIDATION_INDEX == 0


def material_name(material_class: str, index: int, source: str = "synth",
                  sampling: str = "rings81") -> str:
    """``f"{class}{index:02d}"`` plus ``-{source}`` unless synth and ``-{sampling}`` for
    the ubo2014 and sparse kinds (rings81 and custom samplings add nothing)."""
    name = f"{material_class}{int(index):02d}"
    if source != "synth":
        name += f"-{source}"
    if sampling_kind(sampling) in ("ubo2014", "sparse"):
        name += f"-{sampling}"
    return name


def material_sampling(sampling: str | Sampling, material_class: str, index: int) -> Sampling:
    """The `Sampling` of draw (class, index) at ``sampling`` (a Sampling is returned as
    it is): a sparse capture gets its own directions, seeded by the draw, so that each
    sparse material is a different scan (and both sources of a draw share it)."""
    if isinstance(sampling, Sampling):
        return sampling
    return Sampling.by_name(str(sampling), seed=material_seed(material_class, index))


def material_seed(material_class: str, index: int) -> int:
    """The default seed of (class, index): a stable hash, the same on every machine."""
    digest = hashlib.sha256(f"unibtf.synth/{material_class}/{int(index)}".encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def default_supersample(texels: int) -> int:
    """Internal supersampling: 2 x 2 for texels <= 48 (antialiasing), 1 above (speed)."""
    return 2 if texels <= 48 else 1


def make_material(material_class: str, index: int = 1, texels: int = 32,
                  sampling: Sampling | str | None = None, seed: int | None = None,
                  supersample: int | None = None, noise_level: float = 0.01,
                  progress: bool = False, source: str = "synth",
                  spp: int = DEFAULT_SPP) -> ArrayBtf:
    """Render procedural material ``index`` (>= 1) of ``material_class`` to a BTF.

    ``texels`` is the side of the square texel grid (the sample is one tile, so a larger
    grid shows the same material finer); ``sampling`` (a `Sampling` or a name, see
    `material_sampling`) defaults to `Sampling.rings81`; ``seed`` defaults to
    `material_seed` of (class, index). ``source`` ``"synth"`` renders with our own
    renderer (``noise_level``: its multiplicative sensor noise), ``"mitsuba"`` path
    traces the same draw with Mitsuba 3 at ``spp`` samples (its Monte Carlo noise).
    Values are linear radiance for unit irradiance (see `unibtf.synth.render`).
    """
    if material_class not in ALL_CLASSES:
        raise UnibtfError(f"unknown material class {material_class!r}; choose one of "
                          f"{', '.join(ALL_CLASSES)}")
    if source not in SOURCES:
        raise UnibtfError(f"unknown source {source!r}; choose one of {', '.join(SOURCES)}")
    index = int(index)
    if index < 1:
        raise UnibtfError(f"material index must be >= 1, got {index}")
    texels = int(texels)
    if texels < 4:
        raise UnibtfError(f"texels must be at least 4, got {texels}")
    sampling = material_sampling("rings81" if sampling is None else sampling,
                                 material_class, index)
    seed = material_seed(material_class, index) if seed is None else int(seed)
    ss = default_supersample(texels) if supersample is None else int(supersample)
    rng = np.random.default_rng(seed)
    surface = generate_surface(material_class, rng, texels * ss)
    if source == "mitsuba":
        from .mitsuba_source import render_surface_mitsuba

        values = render_surface_mitsuba(surface, sampling, supersample=ss, spp=int(spp),
                                        seed=seed, progress=progress)
        how = {"renderer": "mitsuba", "spp": int(spp)}
    else:
        values = render_surface(surface, sampling, supersample=ss, noise_level=noise_level,
                                noise_seed=seed, progress=progress)  # (T, T, n, 3)
        how = {"noise_level": noise_level}
    name = material_name(material_class, index, source, sampling.name)
    metadata = BtfMetadata(
        name=name,
        material_class=material_class,
        split="validation" if is_validation_index(index) else "train",
        units="linear radiance for unit irradiance",
        source="procedural" if source == "synth" else "procedural, path traced (Mitsuba 3)",
        extra={
            "seed": seed,
            "index": index,
            "generator": "unibtf.synth",
            "generator_version": GENERATOR_VERSION,
            "supersample": ss,
            "source": source,
            **how,
            "parameters": surface.params,
        },
    )
    return ArrayBtf(values, sampling, metadata)
