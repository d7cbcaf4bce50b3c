"""MicroSurface: one procedural material's micro-geometry and reflectance parameters.

A MicroSurface is a periodic height field on the unit tile plus per-pixel reflectance
maps, all sampled on an ``R x R`` grid (row 0 = top = largest v, docs/conventions.md), and a few
per-material scalars. The renderer (`unibtf.synth.render`) turns it into a BTF.

Reflectance model, per shading point (the point where the view ray hits the height
field), all lobes evaluated against the local normal of the height field:

- diffuse: ``albedo / pi`` times the irradiance there, which includes the light cosine,
  self-shadowing, an optional subsurface blur of the irradiance (``sss_weight``,
  ``sss_radius_px``) and a one-bounce interreflection term from the surroundings
  (``bounce`` times the unoccluded part of the hemisphere, ``1 - visibility``);
- specular: anisotropic GGX (``alpha_t`` along ``tangent_angle``, ``alpha_b`` across)
  with Schlick Fresnel from ``spec_color`` (F0) and Smith masking;
- coat: an isotropic sharp GGX lobe on a smoothed normal (varnish, glossy finish),
  weight ``coat_weight``, roughness ``coat_alpha``;
- sheen: a Charlie-style grazing lobe (felt, carpet), ``sheen_color``, ``sheen_rough``;
- flakes / sparkle: ``spec_slope`` tilts the normal that the specular lobe (only) sees,
  per pixel (metallic flakes under a clear coat, scratches), leaving shadows, masking
  and the diffuse and coat lobes on the height field's own normal;
- translucency: a thin sheet (leaf, paper) passes part of the light that falls on it
  through to every point, shadowed or not: ``translucency`` (per channel) times the
  plane irradiance ``max(0, l_z)``, leaving diffusely (``/ pi``);
- ``bounce_map`` scales the interreflection term per pixel; where it is 0 (and there is
  no subsurface blur) a fully shadowed point renders an exact 0.0 (deep pile, velvet).

Every field after ``alpha_b`` defaults to "off", so a surface that does not set it
renders exactly as before the field existed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["MicroSurface"]


@dataclass
class MicroSurface:
    """Height field and reflectance maps of one material on an R x R grid."""

    height: np.ndarray
    """``(R, R)`` heights in tile units (the tile is 1 x 1), mean 0 = the reference plane."""
    albedo: np.ndarray
    """``(R, R, 3)`` diffuse albedo in [0, 1]."""
    spec_color: np.ndarray
    """``(R, R, 3)`` specular F0 (0.02-0.05 for dielectrics, higher for metallic ink)."""
    alpha_t: np.ndarray
    """``(R, R)`` GGX roughness along the tangent."""
    alpha_b: np.ndarray
    """``(R, R)`` GGX roughness across the tangent (equal to alpha_t: isotropic)."""
    tangent_angle: np.ndarray | None = None
    """``(R, R)`` tangent direction in the plane, radians from +u; None = isotropic."""
    coat_weight: np.ndarray | None = None
    """``(R, R)`` clear-coat weight in [0, 1]; None = no coat."""
    coat_alpha: float = 0.05
    """GGX roughness of the coat."""
    coat_smoothing_px: float = 2.0
    """Blur (pixels of this grid) of the height field that the coat follows."""
    sheen_color: np.ndarray | None = None
    """``(R, R, 3)`` sheen reflectance; None = no sheen."""
    sheen_rough: float = 0.4
    """Sheen roughness (0.1 sharp grazing rim .. 1 broad)."""
    sss_weight: float = 0.0
    """Fraction of the diffuse irradiance that is blurred (subsurface transport)."""
    sss_radius_px: float = 0.0
    """Gaussian sigma of that blur in pixels of this grid."""
    bounce: float = 1.0
    """Scale of the one-bounce interreflection term."""
    spec_slope: np.ndarray | None = None
    """``(R, R, 2)`` extra height gradient ``(dh/du, dh/dv)`` (tile units per tile unit)
    added to the height field's for the specular lobe's normal only; None = none."""
    translucency: np.ndarray | None = None
    """``(R, R, 3)`` fraction per channel of the plane irradiance ``max(0, l_z)`` that
    reaches the point through the sheet (shadowed or not) and leaves it diffusely, added
    as ``translucency * max(0, l_z) / pi`` (under the coat's attenuation); None = opaque."""
    bounce_map: np.ndarray | None = None
    """``(R, R)`` per-pixel factor in [0, 1] on the interreflection term (times
    ``bounce``); None = 1 everywhere."""
    metallic: bool = False
    """A hint for other renderers (Mitsuba): the specular lobe is a conductor's (F0 =
    ``spec_color``, albedo about 0). Our renderer evaluates the same lobes either way."""
    params: dict = field(default_factory=dict)
    """The drawn parameters (JSON-serialisable) for the metadata."""

    @property
    def resolution(self) -> int:
        """The grid's side in samples."""
        return int(self.height.shape[0])

    def __post_init__(self):
        r = self.height.shape[0]
        if self.height.shape != (r, r):
            raise ValueError(f"height must be square (R, R), got {self.height.shape}")
        for name in ("albedo", "spec_color", "sheen_color", "translucency"):
            a = getattr(self, name)
            if a is not None and a.shape != (r, r, 3):
                raise ValueError(f"{name} must have shape ({r}, {r}, 3), got {a.shape}")
        for name in ("alpha_t", "alpha_b", "tangent_angle", "coat_weight", "bounce_map"):
            a = getattr(self, name)
            if a is not None and a.shape != (r, r):
                raise ValueError(f"{name} must have shape ({r}, {r}), got {a.shape}")
        if self.spec_slope is not None and self.spec_slope.shape != (r, r, 2):
            raise ValueError(f"spec_slope must have shape ({r}, {r}, 2), "
                             f"got {self.spec_slope.shape}")
