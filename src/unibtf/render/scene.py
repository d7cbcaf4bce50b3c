"""SceneSpec: what to render, independent of the renderer.

Conventions (world space, right-handed, z up):

- ``plane``: the square [-1, 1] x [-1, 1] at z = 0, normal +z, u = (x + 1) / 2 along +x,
  v = (y + 1) / 2 along +y (tangent +x = texture u, docs/conventions.md local frame).
- ``cylinder``: radius 1 around the world y axis, y in [-1, 1]; u = phi / (2 pi) with
  phi measured from +z towards +x (so u increases to the right when seen from +z),
  v = (y + 1) / 2; local frame: normal radial, tangent = d(position)/du, bitangent +y.
- ``obj``: a triangle mesh file with uvs (the Mitsuba engine only).

Texture coordinates are multiplied by ``tiling`` before the latent lookup
(`unibtf.render.texture.lookup_bilinear`). BTF values are radiance per unit irradiance
measured perpendicular to the light (the light cosine is inside the value), so a point
light of intensity I at distance r contributes ``value * I / r^2`` and a directional
light of irradiance E contributes ``value * E``. Images are linear radiance.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import UnibtfError

__all__ = ["CameraSpec", "LightSpec", "SceneSpec", "SHAPES", "MAX_SIDE", "MAX_PIXELS"]

SHAPES = ("plane", "cylinder", "obj")
MAX_SIDE = 16384
"""Largest image width or height."""
MAX_PIXELS = 1 << 24
"""Largest width x height (4096 x 4096). The builtin renderer keeps rays, hits, ray
differentials and latents per pixel, measured at ~580 bytes per pixel (peak RSS 370 MB at
256 x 256, 940 MB at 1024 x 1024), so this is already ~10 GB; larger requests are refused
before anything is allocated."""


def _vector3(name: str, v) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise UnibtfError(f"{name} must be three numbers x y z, got {v!r}") from None
    if len(t) != 3 or not all(np.isfinite(t)):
        raise UnibtfError(f"{name} must be three finite numbers x y z, got {list(t)}")
    return t


@dataclass
class CameraSpec:
    """A pinhole (``fov_deg``) or orthographic (``ortho_size``) camera."""

    origin: tuple[float, float, float] = (0.0, -2.2, 3.0)
    """Camera position."""
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Point looked at."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Up vector (need not be orthogonal to the view direction)."""
    fov_deg: float = 40.0
    """Horizontal field of view of the perspective camera."""
    orthographic: bool = False
    """Orthographic projection instead of perspective."""
    ortho_size: float = 2.2
    """Width of the orthographic view in world units."""


@dataclass
class LightSpec:
    """A point light (position, intensity) or a directional light (direction, irradiance)."""

    kind: str = "point"
    """``"point"`` or ``"directional"``."""
    position: tuple[float, float, float] = (1.5, -1.0, 3.0)
    """Point light position."""
    direction: tuple[float, float, float] = (0.4, -0.3, 1.0)
    """Directional light: direction *towards* the light (normalised on use)."""
    intensity: float = 10.0
    """Point light radiant intensity (W/sr), or directional irradiance (W/m^2)."""

    def __post_init__(self):
        if self.kind not in ("point", "directional"):
            raise UnibtfError(f"light kind must be 'point' or 'directional', got {self.kind!r}")
        self.position = _vector3("light position", self.position)
        self.direction = _vector3("light direction", self.direction)
        if float(np.linalg.norm(self.direction)) < 1e-9:
            raise UnibtfError(f"light direction must be a non-zero vector (towards the light), "
                              f"got {list(self.direction)}")
        if not (np.isfinite(self.intensity) and self.intensity >= 0):
            raise UnibtfError(f"light intensity must be a finite number >= 0, "
                              f"got {self.intensity}")


@dataclass
class SceneSpec:
    """One object textured with latent maps, one light, one camera."""

    shape: str = "plane"
    """``plane``, ``cylinder`` or ``obj``."""
    obj_path: str | None = None
    """Mesh file when shape is ``obj``."""
    width: int = 256
    """Image width in pixels."""
    height: int = 256
    """Image height in pixels."""
    tiling: tuple[float, float] = (1.0, 1.0)
    """uv multipliers before the latent lookup (repeat wrap)."""
    camera: CameraSpec = field(default_factory=CameraSpec)
    light: LightSpec = field(default_factory=LightSpec)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Radiance where no object is hit."""

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise UnibtfError(f"shape must be one of {SHAPES}, got {self.shape!r}")
        if self.shape == "obj" and not self.obj_path:
            raise UnibtfError("shape 'obj' needs obj_path")
        w, h = self.width, self.height
        if not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (w, h)) \
                or not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE) or w * h > MAX_PIXELS:
            raise UnibtfError(f"image size must be whole numbers in 1..{MAX_SIDE} with width x "
                              f"height <= {MAX_PIXELS:,} pixels (4096 x 4096), got {w} x {h}")
        try:
            tiling = tuple(float(t) for t in self.tiling)
        except (TypeError, ValueError):
            raise UnibtfError(f"tiling must be two numbers (u, v), got {self.tiling!r}") from None
        if len(tiling) != 2 or not all(np.isfinite(t) and t > 0 for t in tiling):
            raise UnibtfError(f"tiling must be two finite numbers > 0 (u, v), got {list(tiling)}")
        self.tiling = tiling

    def camera_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel ray origins and unit directions, (H, W, 3) each, pixel centres,
        row 0 at the top of the image."""
        c = self.camera
        o = np.asarray(c.origin, dtype=np.float64)
        fwd = np.asarray(c.target, dtype=np.float64) - o
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(c.up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-9:
            raise UnibtfError("camera up vector is parallel to the view direction")
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        aspect = self.height / self.width
        xs = ((np.arange(self.width) + 0.5) / self.width) * 2 - 1
        ys = 1 - ((np.arange(self.height) + 0.5) / self.height) * 2
        px, py = np.meshgrid(xs, ys)  # (H, W)
        if c.orthographic:
            half = c.ortho_size / 2
            origins = o + (px[..., None] * half) * right + (py[..., None] * half * aspect) * up
            dirs = np.broadcast_to(fwd, origins.shape).copy()
        else:
            t = np.tan(np.deg2rad(c.fov_deg) / 2)
            dirs = fwd + (px[..., None] * t) * right + (py[..., None] * t * aspect) * up
            dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
            origins = np.broadcast_to(o, dirs.shape).copy()
        return origins, dirs
