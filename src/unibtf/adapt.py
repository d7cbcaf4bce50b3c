"""Material-adapted codecs: a universal basis folded onto one material's principal subspace.

Beyond the paper (issue 18; docs/accuracy.md, "Session 10"). A universal codec with a
linear basis decoder (``decoder_kind="basis"``, ``basis_size`` 0: RGB = h_0 + H(l, v) c)
stores a texel as its M coefficients c over M universal angular functions. One material
uses few directions of that M-dimensional space, and a texel of it can be stored by q < M
numbers along them. `adapt_codec` finds them in closed form, with no training: the
principal subspace of the material's coefficients in the metric of the decoded values,

    G = (1 / n) sum over the n pairs of H(l, v)^T H(l, v)       [M, M]
    S = cov(c) over the texels;  the top q eigenvectors of L^T S L,  G = L L^T,

so that c ~ mu + B z with z the whitened scores (unit variance per channel, as the shipped
latents) and B [M, q] G-orthogonal: the decoded values' least-squares optimum over all rank-q
affine codes of the coefficients. Then it folds mu and B into the decoder's output layer:

    h'_0 = h_0 + H mu,        h'_i = sqrt(q) (H B)_i   (i = 1..q; the decoder scales by 1/sqrt(q))

The result is an ordinary `UniversalCodec` of k = q (a linear basis decoder of q + 1
functions and the projection encoder), so every consumer runs it unchanged: the native
kernels, ONNX, GLSL, the material package and viewer, the Mitsuba plugin. Its hidden layers
are the universal model's; what is the material's own is the output layer, 3 (q + 1) x
(hidden + 1) floats (16,002 at q = 32 over a 160-wide basis MLP: 0.1 floats per texel of a
400 x 400 material), stored beside the latents. Encoding stays one evaluation of the
universal encoder per texel plus two M x M symmetric eigenproblems.
`unibtf.encode.adapt_material` encodes a material and adapts in one call; ``unibtf encode
--adapt K`` and ``unibtf evaluate --adapt K`` run it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from .btf import Btf
from .errors import UnibtfError

__all__ = ["AdaptReport", "adapt_codec", "adapt_coefficients", "adapted_head_floats",
           "check_adaptable"]

GRAM_JITTER = 1e-9
"""Relative ridge on the Gram matrix (times its mean eigenvalue) before its Cholesky
factor: basis functions that coincide at the material's pairs stay factorable."""


@dataclass
class AdaptReport:
    """What an adaptation did (`adapt_coefficients`, `unibtf.encode.adapt_material`)."""

    latent_size: int
    """q, the adapted codec's latent size."""
    universal_latent_size: int
    """M, the universal codec's."""
    explained: float
    """Fraction of the coefficients' variance (in the decoded values' metric) that the q
    directions keep."""
    head_floats: int
    """Floats of the adapted output layer (the material's own part of the decoder)."""
    pairs: int
    """Pairs the coefficients and the metric were taken at."""
    seconds: dict = dataclasses.field(default_factory=dict)
    """"fit" (the eigenproblems and the fold) and, from `unibtf.encode.adapt_material`,
    "encode" (the universal coefficients)."""

    def to_dict(self) -> dict:
        """JSON-ready."""
        return dataclasses.asdict(self)


def adapted_head_floats(codec) -> int:
    """Floats of a linear basis codec's output layer: the part `adapt_codec` makes per
    material (weights and biases of 3 (k + 1) outputs)."""
    last = codec.decoder.net[-1]
    return int(last.weight.numel() + last.bias.numel())


def check_adaptable(codec) -> None:
    """Raise `UnibtfError` unless ``codec`` can be adapted: a basis decoder linear in its
    latent and the projection encoder (the shipped weights')."""
    from .model.basis_decoder import BasisDecoder

    if not isinstance(codec.decoder, BasisDecoder) or codec.decoder.coefficients is not None:
        raise UnibtfError("adapting needs a codec whose decoder is linear in its latent "
                          "(decoder_kind 'basis' with basis_size 0: the shipped weights'); "
                          "this one is not")
    if codec.config.encoder_kind != "projection":
        raise UnibtfError("adapting needs a codec with the projection encoder "
                          "(encoder_kind 'projection': the shipped weights')")


@torch.no_grad()
def adapt_codec(codec, coefficients: np.ndarray, light_s: torch.Tensor, view_s: torch.Tensor,
                latent_size: int):
    """The universal ``codec`` (linear basis decoder, M = its k) adapted to one material
    (module docstring). ``coefficients``: the material's texels' latents from ``codec``
    ([T, M], any T >= 2); ``light_s`` / ``view_s``: the stereographic pairs [n, 2] the metric
    is taken at (the material's measured pairs). Returns (adapted codec, the texels' latents
    in it [T, q] float32, the explained variance fraction)."""
    from .model.codec import UniversalCodec

    check_adaptable(codec)
    m = codec.latent_size
    q = int(latent_size)
    if not 1 <= q <= m:
        raise UnibtfError(f"adapted latent size must be in [1, {m}] (the universal codec's k), "
                          f"got {latent_size}")
    c = torch.as_tensor(np.asarray(coefficients), dtype=torch.float64)
    if c.ndim != 2 or c.shape[1] != m or c.shape[0] < 2:
        raise UnibtfError(f"adapting needs coefficients of shape (T >= 2, {m}), got "
                          f"{tuple(c.shape)}")
    if not torch.isfinite(c).all():
        raise UnibtfError("adapting needs finite coefficients (a texel's latent is NaN or inf)")
    dec = codec.decoder.eval()
    _, weights = dec.pair_weights(light_s.to(codec.device), view_s.to(codec.device))
    w = weights.double().cpu()  # [M, 3 n], the 1/sqrt(M) scale included
    gram = w @ w.T / max(1, light_s.shape[0])  # [M, M]
    gram = gram + GRAM_JITTER * float(torch.trace(gram)) / m * torch.eye(m, dtype=torch.float64)
    chol = torch.linalg.cholesky(gram)  # G = L L^T
    mean = c.mean(0)
    u = (c - mean) @ chol  # rows: L^T (c - mu)
    cov = u.T @ u / c.shape[0]
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    lam = evals.flip(0).clamp_min(0.0)
    vecs = evecs.flip(1)[:, :q]  # [M, q]
    total = float(lam.sum())
    explained = float(lam[:q].sum()) / total if total > 0 else 1.0
    scale = lam[:q].clamp_min(1e-12 * max(total, 1e-300)).sqrt()  # [q]
    latents = (u @ vecs) / scale  # [T, q], unit variance where the material varies
    # [M, q]: L^-T V sqrt(lam)
    basis = torch.linalg.solve_triangular(chol.T, vecs * scale, upper=True)
    adapted = UniversalCodec(dataclasses.replace(codec.config, latent_size=q),
                             codec.preprocessing)
    state = {k: v.clone() for k, v in codec.state_dict().items()}
    last = f"decoder.net.{len(dec.net) - 1}"
    hidden = dec.net[-1].weight.shape[1]
    w_last = state[f"{last}.weight"].double().view(m + 1, 3, hidden)
    b_last = state[f"{last}.bias"].double().view(m + 1, 3)
    fold = basis.T * math.sqrt(q / m)  # [q, M]: h'_i = sqrt(q) (H B)_i, H = raw / sqrt(M)
    mu_s = mean / math.sqrt(m)
    w_new = torch.cat([(w_last[0] + torch.einsum("j,jch->ch", mu_s, w_last[1:]))[None],
                       torch.einsum("ij,jch->ich", fold, w_last[1:])])
    b_new = torch.cat([(b_last[0] + mu_s @ b_last[1:])[None], fold @ b_last[1:]])
    state[f"{last}.weight"] = w_new.reshape(3 * (q + 1), hidden).float()
    state[f"{last}.bias"] = b_new.reshape(-1).float()
    adapted.load_state_dict(state)
    adapted.training_record = {
        "adapted": {"universal": str(getattr(codec, "source_path", "in-memory")),
                    "universal_latent_size": m, "latent_size": q, "explained": explained,
                    "texels": int(c.shape[0]), "pairs": int(light_s.shape[0])},
        "universal_training": dict(codec.training_record),
    }
    return adapted.to(codec.device).eval(), latents.float().numpy(), explained


def adapt_coefficients(codec, btf: Btf, coefficients: np.ndarray, latent_size: int, pairs=None):
    """`adapt_codec` for the latent maps ``coefficients`` (H, W, M) that ``codec`` encoded
    ``btf`` to from ``pairs`` (None: every measured pair): the metric is taken at those
    pairs. Returns (adapted codec, latent maps (H, W, q) float32, `AdaptReport`)."""
    from .sampling import stereographic

    t0 = time.perf_counter()
    idx = slice(None) if pairs is None else np.asarray(pairs, dtype=np.int64)
    ls, vs = (torch.as_tensor(stereographic(d[idx]), dtype=torch.float32)
              for d in (btf.sampling.light, btf.sampling.view))
    adapted, latents, explained = adapt_codec(
        codec, np.asarray(coefficients).reshape(-1, codec.latent_size), ls, vs, latent_size)
    adapted.training_record["adapted"]["material"] = btf.name
    report = AdaptReport(latent_size=adapted.latent_size,
                         universal_latent_size=codec.latent_size, explained=explained,
                         head_floats=adapted_head_floats(adapted), pairs=int(ls.shape[0]),
                         seconds={"fit": time.perf_counter() - t0})
    return adapted, latents.reshape(btf.height, btf.width, -1), report
