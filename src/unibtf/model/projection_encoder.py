"""The projection encoder: a texel's latent as the ridge least-squares fit of its
measurements through the basis decoder's basis (``CodecConfig.encoder_kind =
"projection"``, issue 18).

With a basis decoder linear in the latent (`unibtf.model.basis_decoder`, M = k),
``y(l, v) = h_0(l, v) + H(l, v) z`` for the texel's measured pairs, so the best latent for
those pairs is a linear least-squares problem with a k x k normal matrix (M x M where
the decoder has M functions):

    z = (H^T H + RIDGE I)^-1 H^T (y - h_0)        (over the texel's measured pairs and RGB)

It takes any count, order and directions of pairs, like the pooling encoder, has no
weights of its own, and is exact for its decoder: no encoder error beyond the basis'.
Where the decoder's M basis functions are weighed by a coefficient MLP c(z) of a shorter
latent (``basis_size`` M > 0), the same fit gives the M coefficients and the codec's
coefficient encoder (an MLP, `UniversalCodec.latents_of_coefficients`) maps them to the
k latents: the fit is exact, the MLP is the learned part.
The ridge term is the prior of a latent of unit variance per channel (the whitened
coefficients `unibtf.train.pca_init` starts from) under measurement noise of variance
`RIDGE`; it keeps the solve well posed from few pairs. With a mask (training's random
subsets), every texel solves over its own pairs; it is differentiable in the basis, so
training fits the decoder through its own encoder.
"""

from __future__ import annotations

import torch

__all__ = ["project_latents", "RIDGE"]

RIDGE = 0.03
"""Noise variance (preprocessed units) of the ridge prior: about the residual MSE of a
32-function universal basis on the held-out materials (0.0343, benchmarks/universal_basis.py)."""


def project_latents(y: torch.Tensor, basis: torch.Tensor,
                    mask: torch.Tensor | None = None, ridge: float = RIDGE) -> torch.Tensor:
    """y [B, n, 3] preprocessed, basis [n, k + 1, 3] (`BasisDecoder.basis` at the n pairs;
    k here is its M), mask [B, n] 0/1 or None -> coefficients [B, k] (module docstring)."""
    h0, h = basis[:, 0], basis[:, 1:]  # [n, 3], [n, k, 3]
    k = h.shape[1]
    r = y - h0[None]  # [B, n, 3]
    eye = torch.eye(k, dtype=y.dtype, device=y.device)
    if mask is None:
        a = h.permute(0, 2, 1).reshape(-1, k)  # [3 n, k]
        normal = a.T @ a + ridge * eye  # [k, k], shared by every texel
        rhs = r.reshape(r.shape[0], -1) @ a  # [B, k]
        return torch.linalg.solve(normal, rhs.T).T
    m = mask.to(y.dtype)  # [B, n]
    hh = torch.einsum("nkc,njc->nkj", h, h).reshape(h.shape[0], k * k)  # [n, k * k]
    normal = (m @ hh).view(-1, k, k) + ridge * eye  # [B, k, k]
    rhs = torch.einsum("bn,bnc,nkc->bk", m, r, h)  # [B, k]
    return torch.linalg.solve(normal, rhs.unsqueeze(-1)).squeeze(-1)
