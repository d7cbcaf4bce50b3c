"""Rendering neural materials: the shared scene description, the latent texture lookup,
our own point-light renderer (`point_light`) and the Mitsuba 3 plugin (`mitsuba`,
optional extra). Both renderers take the same `SceneSpec` so that their images agree.
"""

from .scene import CameraSpec, LightSpec, SceneSpec
from .texture import lookup_bilinear

__all__ = ["SceneSpec", "CameraSpec", "LightSpec", "lookup_bilinear"]
