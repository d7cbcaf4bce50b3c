"""Sampling: the ordered list of (light, view) direction pairs of a BTF.

Owns the direction conventions of docs/conventions.md: unit vectors in the material's local frame
(z = surface normal, x = the texture's u axis), conversion from (theta, phi) in
degrees, the stereographic parametrisation ``s(d) = (d.x, d.y) / (1 + d.z)`` used as
network input and its inverse, the two standard measurement setups (Bonn Dome 1 with
151 x 151 pairs; the 81-direction ring set with 81 x 81 pairs), sparse captures (a few
hundred pairs with jittered, independent light and view directions, as a handheld or
gonioreflectometer scan gives), the sampling kinds a database mixes, and random subsets.

Pair order for products of a light set and a view set follows UBO2014: the light index
runs fastest, ``pair = v * n_lights + l``.
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .errors import SamplingError

__all__ = [
    "Sampling",
    "directions_from_degrees",
    "degrees_from_directions",
    "stereographic",
    "inverse_stereographic",
    "DOME1_RINGS",
    "RINGS81",
    "SAMPLING_KINDS",
    "SPARSE_MAX_THETA_DEG",
    "sampling_kind",
    "named_pairs",
]

# (theta_deg, count, phi_offset_deg) per ring, docs/conventions.md, Samplings.
DOME1_RINGS: tuple[tuple[float, int, float], ...] = (
    (0.0, 1, 0.0),
    (11.0, 6, 15.0),
    (23.5, 12, 0.0),
    (30.0, 12, 15.0),
    (37.5, 12, 0.0),
    (45.0, 18, 0.0),
    (52.5, 18, 7.5),
    (60.0, 24, 0.0),
    (67.5, 24, 7.5),
    (75.0, 24, 0.0),
)
RINGS81: tuple[tuple[float, int, float], ...] = (
    (0.0, 1, 0.0),
    (15.0, 6, 0.0),
    (30.0, 12, 0.0),
    (45.0, 18, 0.0),
    (60.0, 20, 0.0),
    (75.0, 24, 0.0),
)

SAMPLING_KINDS: tuple[str, ...] = ("ubo2014", "rings81", "sparse")
"""The kinds of sampling a database is built at (``make-database --sampling``)."""
SPARSE_MAX_THETA_DEG = 80.0
"""Sparse captures draw directions up to this elevation from the normal."""
SPARSE_DEFAULT_PAIRS = 300

_UNIT_TOL = 1e-4
_HORIZON_TOL = 1e-6


def directions_from_degrees(theta_deg, phi_deg) -> np.ndarray:
    """(theta, phi) in degrees -> unit vectors, shape ``(..., 3)`` float64."""
    t = np.deg2rad(np.asarray(theta_deg, dtype=np.float64))
    p = np.deg2rad(np.asarray(phi_deg, dtype=np.float64))
    st = np.sin(t)
    return np.stack([st * np.cos(p), st * np.sin(p), np.cos(t)], axis=-1)


def degrees_from_directions(d) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors ``(..., 3)`` -> (theta_deg, phi_deg), phi in [0, 360)."""
    d = np.asarray(d, dtype=np.float64)
    theta = np.rad2deg(np.arccos(np.clip(d[..., 2], -1.0, 1.0)))
    phi = np.mod(np.rad2deg(np.arctan2(d[..., 1], d[..., 0])), 360.0)
    return theta, phi


def stereographic(d):
    """Upper-hemisphere unit vectors ``(..., 3)`` -> points of the unit disk ``(..., 2)``.

    Works on numpy arrays and torch tensors alike (returns the same kind).
    """
    return d[..., :2] / (1.0 + d[..., 2:3])


def inverse_stereographic(s):
    """Points of the unit disk ``(..., 2)`` -> unit vectors ``(..., 3)`` (numpy or torch)."""
    r2 = (s[..., 0:1] ** 2 + s[..., 1:2] ** 2)
    denom = 1.0 + r2
    xy = 2.0 * s / denom
    z = (1.0 - r2) / denom
    if isinstance(s, np.ndarray):
        return np.concatenate([xy, z], axis=-1)
    import torch

    return torch.cat([xy, z], dim=-1)


def _ring_directions(rings) -> np.ndarray:
    thetas, phis = [], []
    for theta, count, offset in rings:
        for k in range(count):
            thetas.append(theta)
            phis.append(offset + 360.0 * k / count)
    return directions_from_degrees(thetas, phis)


_STANDARD_PAIRS = {"rings81": 81 * 81, "ubo2014": 151 * 151}


def _sparse_pairs(name: str) -> int | None:
    """N of a ``"sparse{N}"`` name; None for any other name."""
    return int(name[6:]) if name.startswith("sparse") and name[6:].isdigit() else None


def named_pairs(name: str) -> int | None:
    """The pair count of the sampling a name stands for (``"ubo2014"``, ``"rings81"``,
    ``"sparse{N}"``) without building it; None for any other name."""
    name = str(name)
    return _STANDARD_PAIRS[name] if name in _STANDARD_PAIRS else _sparse_pairs(name)


def sampling_kind(sampling: "str | Sampling") -> str:
    """The kind of a sampling or of its name: ``"ubo2014"``, ``"rings81"``, ``"sparse"``
    (any ``"sparse{N}"``) or ``"custom"`` (everything else). A `Sampling` whose name says
    nothing (a reader's ``"image-set"``, say) is recognised by its directions: the same
    pairs as `Sampling.ubo2014` or `Sampling.rings81` are that kind."""
    name = sampling.name if isinstance(sampling, Sampling) else str(sampling)
    if name in _STANDARD_PAIRS:
        return name
    if _sparse_pairs(name) is not None:
        return "sparse"
    if isinstance(sampling, Sampling):
        fp = sampling.fingerprint()
        for kind, pairs in _STANDARD_PAIRS.items():
            if len(sampling) == pairs and fp == _standard_fingerprint(kind):
                return kind
    return "custom"


@functools.lru_cache(maxsize=None)
def _standard_fingerprint(kind: str) -> str:
    return Sampling.by_name(kind).fingerprint()


def _jittered_hemisphere(count: int, rng: np.random.Generator, max_theta_deg: float
                         ) -> np.ndarray:
    """``count`` directions stratified over the cap ``theta <= max_theta_deg`` (equal
    solid angle per stratum: a golden-angle spiral in cos theta), each jittered within
    its stratum and the whole set rotated by a random azimuth."""
    cos_min = np.cos(np.radians(max_theta_deg))
    k = np.arange(count, dtype=np.float64)
    u = (k + rng.uniform(0.0, 1.0, count)) / count  # one jittered sample per band
    cos_t = 1.0 - u * (1.0 - cos_min)
    golden = np.pi * (3.0 - np.sqrt(5.0))
    phi = k * golden + rng.uniform(0.0, 2 * np.pi) + rng.uniform(-0.5, 0.5, count) * golden
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t * cos_t))
    return np.stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t], axis=1)


def _validate_directions(d: np.ndarray, what: str) -> np.ndarray:
    d = np.asarray(d, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise SamplingError(f"{what} directions must have shape (n, 3), got {d.shape}")
    if not np.all(np.isfinite(d)):
        raise SamplingError(f"{what} directions contain NaN or Inf")
    norms = np.linalg.norm(d, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > _UNIT_TOL)
    if bad.size:
        i = int(bad[0])
        raise SamplingError(
            f"{what} direction {i} is not a unit vector (length {norms[i]:.6f}); "
            f"{bad.size} of {len(d)} are off by more than {_UNIT_TOL}"
        )
    below = np.flatnonzero(d[:, 2] < -_HORIZON_TOL)
    if below.size:
        i = int(below[0])
        raise SamplingError(
            f"{what} direction {i} = {d[i].round(4).tolist()} is below the horizon (z < 0); "
            f"{below.size} of {len(d)} are; directions must lie in the upper hemisphere"
        )
    off = np.abs(norms - 1.0) > 1e-12  # renormalise only where it changes bits
    if off.any() or (d[:, 2] < 0).any():
        d = d.copy()
        d[off] /= norms[off, None]
        d[:, 2] = np.maximum(d[:, 2], 0.0)
    return d


@dataclass(frozen=True, eq=False)
class Sampling:
    """n (light, view) direction pairs as unit vectors of the local frame.

    Attributes:
        light, view: ``(n, 3)`` float64 unit vectors with z >= 0.
        name: A short label ("ubo2014", "rings81", "custom", ...).
        n_lights, n_views: For a product sampling (every light with every view, light
            index fastest), the sizes of the two direction sets; None otherwise.
    """

    light: np.ndarray
    view: np.ndarray
    name: str = "custom"
    n_lights: int | None = None
    n_views: int | None = None

    def __post_init__(self):
        light = np.array(_validate_directions(self.light, "light"))  # own copy, then frozen
        view = np.array(_validate_directions(self.view, "view"))
        if light.shape != view.shape:
            raise SamplingError(
                f"light and view lists differ in length: {len(light)} vs {len(view)}"
            )
        light.setflags(write=False)
        view.setflags(write=False)
        object.__setattr__(self, "light", light)
        object.__setattr__(self, "view", view)
        if (self.n_lights is None) != (self.n_views is None):
            raise SamplingError("give both n_lights and n_views, or neither")
        if self.n_lights is not None and self.n_lights * self.n_views != len(light):
            raise SamplingError(
                f"n_lights x n_views = {self.n_lights} x {self.n_views} != {len(light)} pairs"
            )

    # ----------------------------------------------------------------- builders
    @classmethod
    def from_vectors(cls, light, view, name: str = "custom") -> "Sampling":
        """Pairs given as two ``(n, 3)`` arrays of unit vectors."""
        return cls(np.asarray(light), np.asarray(view), name=name)

    @classmethod
    def from_degrees(cls, theta_light_deg, phi_light_deg, theta_view_deg, phi_view_deg,
                     name: str = "custom") -> "Sampling":
        """Pairs given as four length-n sequences of angles in degrees."""
        return cls(
            directions_from_degrees(theta_light_deg, phi_light_deg),
            directions_from_degrees(theta_view_deg, phi_view_deg),
            name=name,
        )

    @classmethod
    def product(cls, light_dirs, view_dirs, name: str = "custom") -> "Sampling":
        """Every light direction with every view direction, light index fastest."""
        light_dirs = _validate_directions(light_dirs, "light")
        view_dirs = _validate_directions(view_dirs, "view")
        nl, nv = len(light_dirs), len(view_dirs)
        light = np.tile(light_dirs, (nv, 1))
        view = np.repeat(view_dirs, nl, axis=0)
        return cls(light, view, name=name, n_lights=nl, n_views=nv)

    @classmethod
    def ubo2014(cls) -> "Sampling":
        """Bonn UBO2014 Dome 1: 151 lights x 151 views = 22,801 pairs (docs/conventions.md)."""
        d = _ring_directions(DOME1_RINGS)
        return cls.product(d, d, name="ubo2014")

    @classmethod
    def rings81(cls) -> "Sampling":
        """The 81-direction ring set (UBO2003 / ATRIUM / UTIA style): 6,561 pairs."""
        d = _ring_directions(RINGS81)
        return cls.product(d, d, name="rings81")

    @classmethod
    def sparse(cls, pairs: int = SPARSE_DEFAULT_PAIRS, seed: int = 0,
               max_theta_deg: float = SPARSE_MAX_THETA_DEG) -> "Sampling":
        """A sparse capture: ``pairs`` (light, view) pairs, not a product, with light and
        view directions each jittered-stratified over the cap up to ``max_theta_deg`` and
        paired at random (a handheld or gonioreflectometer scan). Named ``f"sparse{pairs}"``;
        a pure function of (pairs, seed, max_theta_deg)."""
        pairs = int(pairs)
        if not 1 <= pairs <= 1 << 20:
            raise SamplingError(f"a sparse sampling needs 1 .. {1 << 20} pairs, got {pairs}")
        if not 0.0 < float(max_theta_deg) <= 90.0:
            raise SamplingError(f"max_theta_deg must be in (0, 90], got {max_theta_deg}")
        rng = np.random.default_rng([int(seed), pairs, 0x5BA75E])
        light = _jittered_hemisphere(pairs, rng, float(max_theta_deg))
        view = _jittered_hemisphere(pairs, rng, float(max_theta_deg))[rng.permutation(pairs)]
        return cls(light, view, name=f"sparse{pairs}")

    @classmethod
    def by_name(cls, name: str, seed: int = 0) -> "Sampling":
        """``"ubo2014"``, ``"rings81"``, ``"sparse"`` (300 pairs) or ``"sparse{N}"``
        (``seed`` picks a sparse capture's directions); an error naming the choices
        otherwise."""
        builders = {"ubo2014": cls.ubo2014, "rings81": cls.rings81}
        if name in builders:
            return builders[name]()
        if name == "sparse":
            return cls.sparse(SPARSE_DEFAULT_PAIRS, seed)
        pairs = _sparse_pairs(name)
        if pairs is not None:
            return cls.sparse(pairs, seed)
        raise SamplingError(f"unknown sampling {name!r}; choose one of ubo2014, rings81, "
                            f"sparse or sparseN (N pairs)")

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self.light)

    def __repr__(self) -> str:
        prod = f", {self.n_lights} lights x {self.n_views} views" if self.n_lights else ""
        return f"Sampling({self.name!r}, n={len(self)}{prod})"

    def __eq__(self, other) -> bool:
        if not isinstance(other, Sampling):
            return NotImplemented
        return (len(self) == len(other) and np.array_equal(self.light, other.light)
                and np.array_equal(self.view, other.view))

    def __hash__(self) -> int:
        return hash(self.fingerprint())

    def fingerprint(self) -> str:
        """A content hash of the directions (used to cache angular weights)."""
        h = hashlib.sha1()
        h.update(np.ascontiguousarray(self.light).tobytes())
        h.update(np.ascontiguousarray(self.view).tobytes())
        return h.hexdigest()[:16]

    @property
    def light_stereo(self) -> np.ndarray:
        """``(n, 2)`` stereographic light coordinates."""
        return stereographic(self.light)

    @property
    def view_stereo(self) -> np.ndarray:
        """``(n, 2)`` stereographic view coordinates."""
        return stereographic(self.view)

    def network_inputs(self) -> np.ndarray:
        """``(n, 4)`` float32 ``(s(light), s(view))``, the angular MLP's input."""
        return np.concatenate([self.light_stereo, self.view_stereo], axis=1).astype(np.float32)

    def degrees(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(theta_light, phi_light, theta_view, phi_view) in degrees."""
        tl, pl = degrees_from_directions(self.light)
        tv, pv = degrees_from_directions(self.view)
        return tl, pl, tv, pv

    def subset(self, indices: Sequence[int] | np.ndarray, name: str | None = None) -> "Sampling":
        """The pairs at ``indices``, in that order."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1 or (idx.size and (idx.min() < -len(self) or idx.max() >= len(self))):
            raise SamplingError(f"subset indices out of range for a sampling of {len(self)} pairs")
        return Sampling(self.light[idx], self.view[idx], name=name or f"{self.name}[subset]")

    def directions_at(self, pairs, owner: str = "the BTF"
                      ) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
        """(pair indices as int64 or None, light, view) of the pairs ``pairs`` selects
        (None: every pair); `SamplingError` naming ``owner`` unless they are a non-empty
        1-D list of indices into this sampling."""
        if pairs is None:
            return None, self.light, self.view
        idx = np.asarray(pairs, dtype=np.int64)
        if idx.ndim != 1 or idx.size == 0 or idx.min() < 0 or idx.max() >= len(self):
            raise SamplingError(f"pairs must be a non-empty 1-D list of indices into the "
                                f"{len(self)} pairs of {owner}")
        return idx, self.light[idx], self.view[idx]

    def random_subset_indices(self, fraction: float | None = None, count: int | None = None,
                              rng: np.random.Generator | int | Sequence[int] | None = None,
                              ) -> np.ndarray:
        """Sorted random pair indices: ``count`` of them, or ``round(fraction * n)`` (>= 1)."""
        if (fraction is None) == (count is None):
            raise SamplingError("give exactly one of fraction or count")
        n = len(self)
        if count is None:
            if fraction is None or not 0.0 < fraction <= 1.0:
                raise SamplingError(f"fraction must be in (0, 1], got {fraction}")
            count = max(1, int(round(fraction * n)))
        if not 1 <= count <= n:
            raise SamplingError(f"count must be in [1, {n}], got {count}")
        rng = np.random.default_rng(rng)
        return np.sort(rng.choice(n, size=count, replace=False))

    def random_subset(self, fraction: float | None = None, count: int | None = None,
                      rng: np.random.Generator | int | Sequence[int] | None = None) -> "Sampling":
        """A random subset of the pairs (see `random_subset_indices`)."""
        return self.subset(self.random_subset_indices(fraction, count, rng))

    def light_directions(self) -> np.ndarray:
        """The distinct light directions of a product sampling, ``(n_lights, 3)``."""
        self._require_product()
        return self.light[: self.n_lights]

    def view_directions(self) -> np.ndarray:
        """The distinct view directions of a product sampling, ``(n_views, 3)``."""
        self._require_product()
        return self.view[:: self.n_lights]

    def pair_index(self, light_index: int, view_index: int) -> int:
        """Pair index of (light l, view v) in a product sampling: ``v * n_lights + l``."""
        n_lights = self._require_product()
        return int(view_index) * n_lights + int(light_index)

    def nearest_pair(self, light, view) -> int:
        """Index of the measured pair closest to (light, view) (sum of angular distances)."""
        light = np.asarray(light, dtype=np.float64)
        view = np.asarray(view, dtype=np.float64)
        score = self.light @ light + self.view @ view
        return int(np.argmax(score))

    def _require_product(self) -> int:
        """``n_lights`` of a product sampling; a SamplingError for any other."""
        if self.n_lights is None:
            raise SamplingError(f"{self!r} is not a product of a light set and a view set")
        return self.n_lights

    # ------------------------------------------------------------ serialisation
    def to_arrays(self) -> dict:
        """Arrays and attributes that `from_arrays` reads back exactly."""
        return {
            "light": np.asarray(self.light),
            "view": np.asarray(self.view),
            "name": self.name,
            "n_lights": -1 if self.n_lights is None else int(self.n_lights),
            "n_views": -1 if self.n_views is None else int(self.n_views),
        }

    @classmethod
    def from_arrays(cls, light, view, name="custom", n_lights=-1, n_views=-1) -> "Sampling":
        """The sampling of `to_arrays`'s arrays (n_lights / n_views -1: not a product)."""
        nl = None if n_lights is None or int(n_lights) < 0 else int(n_lights)
        nv = None if n_views is None or int(n_views) < 0 else int(n_views)
        return cls(np.asarray(light, dtype=np.float64), np.asarray(view, dtype=np.float64),
                   name=str(name), n_lights=nl, n_views=nv)
