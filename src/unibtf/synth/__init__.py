"""unibtf.synth: procedural BTF materials and the 7 x 12 training / validation database.

The stand-in for the Bonn database (SPEC 5): seven classes named as Bonn's, twelve
seeded materials each (index 12 = validation), each a periodic micro-geometry with
spatially varying reflectance, rendered at any `Sampling` with parallax,
self-shadowing, masking, one-bounce interreflection, subsurface blur, anisotropic,
sheen and sharp coat lobes, HDR values and mild sensor noise. Values are linear
radiance for unit irradiance (see `unibtf.synth.render`).
"""

from .classes import ALL_CLASSES, CLASS_DESCRIPTIONS, CLASSES, generate_surface
from .database import build_database, load_database
from .material import make_material, material_name, material_seed
from .render import render_surface
from .surface import MicroSurface

__all__ = ["CLASSES", "ALL_CLASSES", "CLASS_DESCRIPTIONS", "make_material", "build_database",
           "load_database", "material_name", "material_seed", "generate_surface", "render_surface",
           "MicroSurface"]
