"""LogStandardize: the invertible value transform of docs/conventions.md, saved with a model.

``y = (log(x + eps) - mu) / sigma`` and its inverse ``x = exp(y * sigma + mu) - eps``.
The statistics are one scalar mu and one scalar sigma shared by the three channels,
computed once over the training database and never re-fit per material. Scalar, not
per channel, because training permutes the RGB channels of every ABRDF (docs/method.md): with
per-channel statistics a permuted input would no longer be in the model's input space,
and the codec would learn a hue bias.

Negative or NaN measurements are input errors: `check_values` raises, or clamps
negatives to zero with a warning when asked to.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .errors import UnibtfError

__all__ = ["LogStandardize", "check_values", "DEFAULT_EPS"]

DEFAULT_EPS = 1e-3
"""Offset inside the log: values are linear radiance for unit irradiance, typically
0.001 .. 10; 1e-3 keeps the darkest shadows from dominating the loss."""


def check_values(values, what: str = "values", clamp_negative: bool = False):
    """Raise on NaN/Inf; raise on negatives, or clamp them to 0 with a warning.

    Returns the (possibly clamped) values, numpy or torch as given.
    """
    is_np = isinstance(values, np.ndarray)
    if values.size == 0 if is_np else values.numel() == 0:
        return values
    # one pass in the common case: min and max carry NaN (it propagates), Inf and negatives
    if is_np:
        lo, hi = float(np.min(values)), float(np.max(values))
    else:
        import torch

        lo, hi = (float(t) for t in torch.aminmax(values))
    finite = np.isfinite(lo) and np.isfinite(hi)
    neg = 0
    if finite and lo < 0:
        neg = int((values < 0).sum())
    if not finite:
        raise UnibtfError(f"{what} contain NaN or Inf; fix or mask the measurements first")
    if neg:
        if not clamp_negative:
            raise UnibtfError(
                f"{what} contain {neg} negative measurements; pass clamp_negative=True "
                f"to clamp them to 0")
        warnings.warn(f"{what}: clamped {neg} negative measurements to 0", stacklevel=2)
        values = values.clip(min=0) if is_np else values.clamp(min=0)
    return values


@dataclass
class LogStandardize:
    """``y = (log(x + eps) - mu) / sigma`` with database-wide scalar statistics."""

    eps: float = DEFAULT_EPS
    mu: float = 0.0
    sigma: float = 1.0

    def __post_init__(self):
        if not (self.eps > 0 and math.isfinite(self.eps)):
            raise UnibtfError(f"eps must be a positive number, got {self.eps}")
        if not (self.sigma > 0 and math.isfinite(self.sigma)):
            raise UnibtfError(f"sigma must be a positive number, got {self.sigma}")

    @classmethod
    def fit(cls, batches: Iterable, eps: float = DEFAULT_EPS) -> "LogStandardize":
        """Statistics over an iterable of value arrays (any shape, linear RGB)."""
        total, s1, s2 = 0, 0.0, 0.0
        for v in batches:
            lv = np.log(np.asarray(v, dtype=np.float64) + eps)
            total += lv.size
            s1 += float(lv.sum())
            s2 += float((lv * lv).sum())
        if total == 0:
            raise UnibtfError("cannot fit preprocessing statistics on no values")
        mu = s1 / total
        sigma = math.sqrt(max(s2 / total - mu * mu, 1e-12))
        return cls(eps=eps, mu=mu, sigma=sigma)

    def forward(self, x):
        """Linear RGB -> preprocessed (numpy or torch, same kind out)."""
        if isinstance(x, np.ndarray):
            return ((np.log(x + self.eps) - self.mu) / self.sigma).astype(
                np.result_type(x.dtype, np.float32))
        import torch

        return (torch.log(x + self.eps) - self.mu) / self.sigma

    def inverse(self, y):
        """Preprocessed -> linear RGB (numpy or torch)."""
        if isinstance(y, np.ndarray):
            return (np.exp(y * self.sigma + self.mu) - self.eps).astype(
                np.result_type(y.dtype, np.float32))
        import torch

        return torch.exp(y * self.sigma + self.mu) - self.eps

    __call__ = forward

    def to_dict(self) -> dict:
        """The parameters as a JSON-ready dict."""
        return {"kind": "log_standardize", "eps": self.eps, "mu": self.mu, "sigma": self.sigma}

    @classmethod
    def from_dict(cls, d: dict, source: str | None = None) -> "LogStandardize":
        """From `to_dict`'s record; errors name ``source`` (the file it came from)."""
        where = f"{source}: " if source else ""
        if not isinstance(d, dict):
            raise UnibtfError(f"{where}preprocessing record must be an object, got {d!r}")
        extra = set(d) - {"kind", "eps", "mu", "sigma"}
        if extra or d.get("kind", "log_standardize") != "log_standardize":
            raise UnibtfError(f"{where}unknown preprocessing record {d}")
        vals = {}
        for key in ("eps", "mu", "sigma"):
            v = d.get(key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise UnibtfError(f"{where}preprocessing {key!r} must be a finite number, "
                                  f"got {v!r}")
            vals[key] = float(v)
        if vals["eps"] <= 0 or vals["sigma"] <= 0:
            raise UnibtfError(f"{where}preprocessing eps and sigma must be > 0, got "
                              f"eps {vals['eps']}, sigma {vals['sigma']}")
        return cls(**vals)
