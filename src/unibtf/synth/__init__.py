"""unibtf.synth: procedural BTF materials and the training / validation databases.

The stand-in for measured databases (docs/synth.md): 19 classes (`ALL_CLASSES`; the
first seven, `CLASSES`, named as Bonn's), any number of seeded draws per class (every
12th index = validation), each a periodic micro-geometry with spatially varying
reflectance, rendered at any `Sampling` by one of two sources: our tensor renderer
(`render_surface`: parallax, self-shadowing, masking, one-bounce interreflection,
subsurface blur, anisotropic, sheen, coat, flake and translucency lobes, HDR values,
mild sensor noise) or Mitsuba 3's path tracer (`unibtf.synth.mitsuba_source`). Values
are linear radiance for unit irradiance (see `unibtf.synth.render`).
"""

from .classes import ALL_CLASSES, CLASS_DESCRIPTIONS, CLASSES, generate_surface
from .database import build_database, load_database
from .material import make_material, material_name, material_seed
from .render import render_surface
from .surface import MicroSurface

__all__ = ["CLASSES", "ALL_CLASSES", "CLASS_DESCRIPTIONS", "make_material", "build_database",
           "load_database", "material_name", "material_seed", "generate_surface", "render_surface",
           "MicroSurface"]
