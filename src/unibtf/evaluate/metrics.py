"""Error metrics of the evaluation (docs/conventions.md, Reported errors).

- **MSE x 10^4 on preprocessed values at the measured pairs**: the paper's Table 1
  metric, ``1e4 * mean((y_pred - y_true)^2)`` over texels x pairs x RGB, with ``y`` the
  model's transform ``(log(x + eps) - mu) / sigma`` (one reference preprocessing
  for every method of a table, so the numbers compare).
- **Linear-RGB PSNR**: ``10 log10(peak^2 / MSE_linear)`` with **peak = the 99.9th
  percentile of the material's ground-truth linear values** (over the evaluated texels,
  pairs and channels; estimated from at most 2^20 seeded random values). A percentile,
  not the maximum, because HDR specular peaks would otherwise set the scale; not 1.0,
  because our values are radiance for unit irradiance, not display values.

`ErrorAccumulator` sums both over texel chunks so that large materials stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["mse_x1e4", "psnr_db", "psnr_peak", "ErrorAccumulator", "PEAK_PERCENTILE",
           "per_texel_mse_x1e4"]

PEAK_PERCENTILE = 99.9


def mse_x1e4(pred, target) -> float:
    """``1e4 * mean((pred - target)^2)`` in float64."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    return float(1e4 * np.mean(d * d))


def per_texel_mse_x1e4(pred, target) -> np.ndarray:
    """``(B, n, 3)`` x 2 -> ``(B,)`` MSE x 1e4 of each texel over its pairs and channels."""
    d = np.asarray(pred, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    return 1e4 * np.mean((d * d).reshape(d.shape[0], -1), axis=1)


def psnr_db(mse_linear: float, peak: float) -> float:
    """``10 log10(peak^2 / mse)``; inf for a perfect reconstruction."""
    if mse_linear <= 0:
        return math.inf
    return float(10.0 * math.log10(peak * peak / mse_linear))


def psnr_peak(values, max_samples: int = 1 << 20, seed: int = 0) -> float:
    """The PSNR peak of a material: the `PEAK_PERCENTILE` percentile of its values."""
    v = np.asarray(values, dtype=np.float32).reshape(-1)
    if v.size > max_samples:
        v = v[np.random.default_rng(seed).choice(v.size, max_samples, replace=False)]
    return float(np.percentile(v, PEAK_PERCENTILE))


@dataclass
class ErrorAccumulator:
    """Running sums of squared errors, preprocessed and linear, over chunks of texels."""

    sq_pre: float = 0.0
    sq_lin: float = 0.0
    count: int = 0

    def add(self, y_pred, y_true, rgb_pred, rgb_true) -> None:
        """One chunk: preprocessed and linear predictions/targets of the same shape."""
        dy = np.asarray(y_pred, np.float64) - np.asarray(y_true, np.float64)
        dl = np.asarray(rgb_pred, np.float64) - np.asarray(rgb_true, np.float64)
        self.sq_pre += float(np.sum(dy * dy))
        self.sq_lin += float(np.sum(dl * dl))
        self.count += int(dy.size)

    @property
    def mse_x1e4(self) -> float:
        """Mean squared error of the preprocessed values, x 1e4."""
        return 1e4 * self.sq_pre / max(1, self.count)

    @property
    def mse_linear(self) -> float:
        """Mean squared error of the linear RGB values."""
        return self.sq_lin / max(1, self.count)

    def psnr_db(self, peak: float) -> float:
        """PSNR in dB of the linear values against ``peak``."""
        return psnr_db(self.mse_linear, peak)
