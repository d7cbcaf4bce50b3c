"""Per-material PCA of the ABRDF matrix in the preprocessed space (docs/method.md, Baselines).

A material's ABRDFs form a ``T x D`` matrix (texels x (n pairs x 3 channels)), in the
same preprocessed space the universal model works in. PCA keeps the mean and the q
leading principal directions; a texel is stored as its q coefficients. Two budgets,
both reported beside a latent size k:

- ``per_texel``: q = k coefficients per texel and the basis for free, an upper bound on
  what PCA can do at k floats per texel;
- ``total``: coefficients + basis + mean within the floats of the latent maps,
  ``H W q + q D + D <= H W k``; q = `total_storage_components` (None when not even the
  mean fits: then PCA has no representation at that budget).

The basis is fitted on all texels, or on a seeded random subset (``fit_texels``) of a
large material; the SVD goes through the smaller of the two Gram matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..btf import Btf
from ..errors import UnibtfError

__all__ = ["PcaModel", "fit_pca", "total_storage_components", "components_for_budget",
           "fit_material_pca", "BUDGETS"]

BUDGETS = ("per_texel", "total", "total400")
"""PCA storage budgets: k floats per texel (``per_texel``); all of the material's floats
(coefficients, basis and mean) within H x W x k (``total``); and the same for a
400 x 400 material of this sampling (``total400``): the basis amortised over 160,000
texels, as on a real Bonn / UTIA scan, whatever size the evaluated material has."""
REFERENCE_TEXELS = 400 * 400
"""Texels of a full-size measured material (the ``total400`` budget)."""


@dataclass
class PcaModel:
    """Mean ``(D,)`` and orthonormal basis rows ``(q, D)`` of one material, float64."""

    mean: np.ndarray
    basis: np.ndarray

    @property
    def components(self) -> int:
        """q, the number of basis vectors."""
        return int(self.basis.shape[0])

    def project(self, y: np.ndarray) -> np.ndarray:
        """``(N, D)`` -> coefficients ``(N, q)``."""
        return (np.asarray(y, dtype=np.float64) - self.mean) @ self.basis.T

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """Coefficients ``(N, q)`` -> ``(N, D)``."""
        return self.mean + np.asarray(coeffs, dtype=np.float64) @ self.basis


def fit_pca(y: np.ndarray, components: int, gram_dtype=None) -> PcaModel:
    """PCA of ``y`` ``(T, D)`` keeping ``components`` directions (fewer if rank allows).

    ``gram_dtype``: precision of the Gram product (the one O(T^2 D) step); default float64
    for small matrices, float32 above 2^22 entries (a 32 x 32 rings81 material: 2e10
    multiply-adds, 5x faster); the eigen-decomposition is always float64.
    """
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[0] < 1:
        raise UnibtfError(f"PCA needs a (texels, dims) matrix, got {y.shape}")
    if components < 0:
        raise UnibtfError(f"PCA components must be >= 0, got {components}")
    mean = y.mean(axis=0)
    x = y - mean  # [T, D]
    t, d = x.shape
    q = min(components, t, d)
    if q == 0:
        return PcaModel(mean, np.zeros((0, d)))
    if gram_dtype is None:
        gram_dtype = np.float32 if x.size > (1 << 22) else np.float64
    xg = x.astype(gram_dtype, copy=False)
    if t <= d:  # eigenvectors of the T x T Gram matrix give the right singular vectors
        evals, evecs = np.linalg.eigh((xg @ xg.T).astype(np.float64))  # ascending
        order = np.argsort(evals)[::-1][:q]
        sv = np.sqrt(np.clip(evals[order], 0.0, None))
        keep = sv > sv[0] * 1e-10 if sv.size and sv[0] > 0 else np.zeros(q, bool)
        basis = (evecs[:, order[keep]].T @ x) / sv[keep, None]  # [q', D]
    else:
        evals, evecs = np.linalg.eigh((xg.T @ xg).astype(np.float64))
        order = np.argsort(evals)[::-1][:q]
        basis = evecs[:, order].T
    return PcaModel(mean, basis)


def total_storage_components(texels: int, dims: int, latent_size: int) -> int | None:
    """Largest q with ``texels q + q dims + dims <= texels latent_size``; None if even the
    mean alone (q = 0) does not fit."""
    budget = texels * latent_size - dims
    if budget < 0:
        return None
    return int(budget // (texels + dims))


def components_for_budget(budget: str, latent_size: int, texels: int, dims: int) -> int | None:
    """q for ``budget`` (``per_texel``, ``total`` or ``total400``, see `BUDGETS`) at latent
    size k; ``total400`` is ``floor(k * 160,000 / (160,000 + dims))`` (dims = 3 n): 28
    components at k = 32 for rings81, 22 for Dome 1."""
    if budget == "per_texel":
        return int(latent_size)
    if budget == "total":
        return total_storage_components(texels, dims, latent_size)
    if budget == "total400":
        return int(latent_size) * REFERENCE_TEXELS // (REFERENCE_TEXELS + int(dims))
    raise UnibtfError(f"unknown PCA budget {budget!r}; choose one of {BUDGETS}")


def fit_material_pca(btf: Btf, preprocessing, components: int, fit_texels: int | None = 4096,
                     seed: int = 0) -> PcaModel:
    """Fit a material's PCA on its preprocessed ABRDFs (all texels, or a seeded random
    ``fit_texels`` of them when the material has more)."""
    total = btf.height * btf.width
    if fit_texels is None or total <= fit_texels:
        flat = np.arange(total)
    else:
        flat = np.sort(np.random.default_rng(seed).choice(total, fit_texels, replace=False))
    values = np.asarray(btf.read_flat(flat), dtype=np.float32)  # [T, n, 3]
    y = preprocessing.forward(np.clip(values, 0.0, None)).reshape(len(flat), -1)
    return fit_pca(y, components)
