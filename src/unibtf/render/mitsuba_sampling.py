"""Importance sampling for the `unibtf` Mitsuba BSDF: a light-direction table from the decoder.

`LightTable` tabulates the decoded luminance at one latent vector (the material's mean
latent) over a grid of view directions x light directions and stores it in a
conditional `mi.MarginalContinuous2D2`: the two parameters are the view direction's
coordinates on the unit square (``mi.warp.uniform_hemisphere_to_square``), the sampled
2-D domain is the light direction on the same square. That square-to-hemisphere warp is
area-preserving (Jacobian 1 / (2 pi) everywhere), so a density p on the square is the
solid-angle density p / (2 pi) on the hemisphere, exactly.

`mixture_pdf` and `mixture_sample` combine the table with cosine-weighted sampling
(probability ``1 - table_weight``): the cosine part keeps the support the whole upper
hemisphere, so the estimator stays unbiased wherever the table is poor. The BSDF's
`pdf`, `eval_pdf` and `sample` all go through `mixture_pdf`, so they return the same
density.

Requires the ``llvm_ad_rgb`` variant to be set before import (`unibtf.render.mitsuba`
does that).
"""

from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

__all__ = ["LightTable", "table_directions", "mixture_pdf", "mixture_sample"]

INV_TWO_PI = 1.0 / (2.0 * math.pi)


def table_directions(views: int, lights: int) -> tuple[np.ndarray, np.ndarray]:
    """Grid nodes of the table, as unit vectors.

    Returns view (views, views, 3) indexed [a, b] for the view square point
    (a / (views - 1), b / (views - 1)), and light (lights, lights, 3) indexed [row, col]
    for the light square point (col / (lights - 1), row / (lights - 1)).
    """
    pv = np.linspace(0.0, 1.0, views)
    a, b = np.meshgrid(pv, pv, indexing="ij")  # (views, views)
    vd = mi.warp.square_to_uniform_hemisphere(mi.Point2f(a.ravel(), b.ravel()))
    view = np.stack([np.array(c) for c in vd], axis=-1).reshape(views, views, 3)
    pl = np.linspace(0.0, 1.0, lights)
    col, row = np.meshgrid(pl, pl, indexing="xy")  # (lights, lights): [row, col]
    ld = mi.warp.square_to_uniform_hemisphere(mi.Point2f(col.ravel(), row.ravel()))
    light = np.stack([np.array(c) for c in ld], axis=-1).reshape(lights, lights, 3)
    return view, light


class LightTable:
    """A conditional light-direction distribution, tabulated from a decoder.

    ``values``: (views, views, lights, lights) non-negative luminance of ``eval``
    (Mitsuba's f * cos) at the nodes of `table_directions`. A small floor (1e-3 of the
    mean of each view's slice) keeps every slice samplable.
    """

    def __init__(self, values: np.ndarray):
        values = np.asarray(values, dtype=np.float64)
        if (
            values.ndim != 4
            or values.shape[0] != values.shape[1]
            or values.shape[2] != values.shape[3]
        ):
            raise ValueError(f"table values must be (V, V, L, L), got {values.shape}")
        values = np.where(np.isfinite(values), np.maximum(values, 0.0), 0.0)
        mean = values.mean(axis=(2, 3), keepdims=True)
        values = values + 1e-3 * mean + 1e-12
        self.values = values.astype(np.float32)
        self.views, self.lights = values.shape[0], values.shape[2]
        pv = np.linspace(0.0, 1.0, self.views).tolist()
        self.distribution = mi.MarginalContinuous2D2(self.values, [pv, pv], normalize=True)

    @staticmethod
    def _params(view: mi.Vector3f) -> mi.Point2f:
        return mi.warp.uniform_hemisphere_to_square(view)

    def pdf(self, view: mi.Vector3f, light: mi.Vector3f, active=True) -> mi.Float:
        """Solid-angle density of ``light`` given ``view`` (local frame, upper hemisphere)."""
        pos = mi.warp.uniform_hemisphere_to_square(light)
        p = self.distribution.eval(pos, self._params(view), active)
        return dr.select(active & (light.z > 0), p * INV_TWO_PI, 0.0)

    def sample(self, view: mi.Vector3f, sample2: mi.Point2f, active=True):
        """Draw a light direction given ``view``: (direction, solid-angle density)."""
        pos, p = self.distribution.sample(sample2, self._params(view), active)
        return mi.warp.square_to_uniform_hemisphere(pos), p * INV_TWO_PI


def mixture_pdf(table: LightTable | None, table_weight: float, view: mi.Vector3f,
                light: mi.Vector3f, active=True) -> mi.Float:
    """(1 - w) cos(light) / pi + w table(light | view); 0 below either horizon."""
    active = active & (view.z > 0) & (light.z > 0)
    p = mi.warp.square_to_cosine_hemisphere_pdf(light)
    if table is not None and table_weight > 0:
        p = (1.0 - table_weight) * p + table_weight * table.pdf(view, light, active)
    return dr.select(active, p, 0.0)


def mixture_sample(table: LightTable | None, table_weight: float, view: mi.Vector3f,
                   sample1: mi.Float, sample2: mi.Point2f, active=True) -> mi.Vector3f:
    """A light direction from the mixture (``sample1`` picks the component)."""
    d = mi.warp.square_to_cosine_hemisphere(sample2)
    if table is not None and table_weight > 0:
        use_table = active & (sample1 < table_weight)
        dt, _ = table.sample(view, sample2, use_table)
        d = dr.select(use_table, dt, d)
    return d
