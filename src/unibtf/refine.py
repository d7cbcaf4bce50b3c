"""Encode-time refinement: latents optimised against the material's own values.

Beyond the paper: the universal encoder gives every texel's latent in one network
evaluation; `refine_latents` then treats those latents as the starting point of a
small optimisation per texel, with the decoder frozen, minimising the squared error in
the model's preprocessed value space (the space of the evaluation's MSE x 1e4) at the
material's measured pairs. Nothing of the model changes, so the refined maps decode
and render everywhere the encoder's maps do.

Streaming and bounded memory: texels are refined in chunks (a chunk's values, its
latents and Adam's two moments are all that is held), each chunk for ``steps`` Adam
steps; every step draws ``pairs_per_step`` random measured pairs (shared by the chunk's
texels, seeded by (seed, chunk, step)), so the cost per step does not grow with the
sampling. Afterwards each texel keeps the better of its start and its refined latent
on a fixed set of check pairs, so refinement never makes a texel worse there. The
report gives the time per 1,000 texels and the error on the check pairs before and
after.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .btf import Btf
from .errors import UnibtfError
from .preprocess import check_values

__all__ = ["RefineConfig", "RefineReport", "refine_latents"]


@dataclass(frozen=True)
class RefineConfig:
    """How hard `refine_latents` works."""

    steps: int = 50
    """Adam steps per texel chunk (0: no refinement)."""
    pairs_per_step: int = 256
    """Random measured pairs per step (all pairs when the sampling has fewer)."""
    lr: float = 0.01
    """Adam learning rate on the latents (they are O(1)); cosine decay to 10 % of it."""
    check_pairs: int = 1024
    """Fixed random pairs on which each texel's refined latent is compared with its start:
    a texel keeps whichever is better there, so refinement never makes a texel worse on
    them (all pairs when the sampling has fewer)."""
    chunk_texels: int = 1024
    """Texels refined together (memory: chunk x pairs of values plus chunk x k x 3)."""
    seed: int = 0

    def __post_init__(self):
        if int(self.steps) < 0:
            raise UnibtfError(f"refine steps must be >= 0, got {self.steps}")
        if min(int(self.pairs_per_step), int(self.chunk_texels), int(self.check_pairs)) < 1:
            raise UnibtfError("refine pairs_per_step, check_pairs and chunk_texels must be >= 1")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UnibtfError(f"refine lr must be a finite number > 0, got {self.lr}")


@dataclass
class RefineReport:
    """What `refine_latents` did."""

    steps: int
    texels: int
    pairs_per_step: int
    seconds: float
    mse_x1e4_before: float
    """MSE x 1e4 (preprocessed) of the starting latents on the check pairs."""
    mse_x1e4_after: float
    """The same for the returned latents (per texel the better of start and refined)."""
    kept_fraction: float = 0.0
    """Fraction of texels whose refined latent beat its start on the check pairs."""

    @property
    def seconds_per_1000_texels(self) -> float:
        """Wall seconds per 1,000 texels."""
        return 1000.0 * self.seconds / max(1, self.texels)

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict, with the rate per 1,000 texels."""
        d = asdict(self)
        d["seconds_per_1000_texels"] = round(self.seconds_per_1000_texels, 3)
        return d


def _texel_errors(decoder, z, y, light_s, view_s, pairs) -> torch.Tensor:
    """Per-texel mean squared error ``[B]`` of latents ``z [B, k]`` at ``pairs [P]``
    against ``y [B, n, 3]``."""
    b, p = z.shape[0], pairs.shape[0]
    zz = z[:, None, :].expand(b, p, z.shape[1]).reshape(b * p, -1)
    ls = light_s[pairs].repeat(b, 1)
    vs = view_s[pairs].repeat(b, 1)
    pred = decoder(zz, ls, vs).reshape(b, p, 3)
    return torch.mean((pred - y[:, pairs]) ** 2, dim=(1, 2))


def refine_latents(codec, btf: Btf, latents: np.ndarray, config: RefineConfig | None = None,
                   progress: bool = False) -> tuple[np.ndarray, RefineReport]:
    """Refine ``latents`` ``(H, W, k)`` (the encoder's, for ``btf``) -> (refined latents,
    `RefineReport`). The codec is not modified."""
    c = config or RefineConfig()
    k = codec.latent_size
    h, w = btf.height, btf.width
    lat = np.asarray(latents, dtype=np.float32)
    if lat.shape != (h, w, k):
        raise UnibtfError(f"latents have shape {lat.shape}; {btf.name or 'the BTF'} needs "
                          f"({h}, {w}, {k})")
    out = lat.reshape(h * w, k).copy()
    n = len(btf.sampling)
    p = min(int(c.pairs_per_step), n)
    device = codec.device
    light_s = torch.as_tensor(btf.sampling.light_stereo, dtype=torch.float32, device=device)
    view_s = torch.as_tensor(btf.sampling.view_stereo, dtype=torch.float32, device=device)
    decoder = codec.decoder
    was_training = decoder.training
    decoder.eval()
    frozen = [(q, q.requires_grad) for q in decoder.parameters()]
    for q, _ in frozen:
        q.requires_grad_(False)
    t0 = time.perf_counter()
    before = after = 0.0
    kept = 0
    check = torch.randperm(n, generator=torch.Generator().manual_seed(int(c.seed) + 7919))[
        :min(int(c.check_pairs), n)].to(device)
    chunks = list(range(0, h * w, int(c.chunk_texels)))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(chunks), desc=f"refine {btf.name or 'btf'}", unit="chunk")
    try:
        for ci, start in enumerate(chunks):
            flat = np.arange(start, min(h * w, start + int(c.chunk_texels)), dtype=np.int64)
            v = torch.tensor(btf.texels(flat // w, flat % w), dtype=torch.float32,
                             device=device)
            v = check_values(v, f"texels {flat[0]}..{flat[-1]} of {btf.name or 'the BTF'}",
                             clamp_negative=True)
            y = codec.preprocess(v)  # [B, n, 3]
            z0 = torch.tensor(out[flat], device=device)
            z = z0.clone().requires_grad_(True)
            _refine_chunk(decoder, z, y, light_s, view_s, c, p, n, ci)
            with torch.no_grad():
                e0 = _texel_errors(decoder, z0, y, light_s, view_s, check)
                e1 = _texel_errors(decoder, z.detach(), y, light_s, view_s, check)
                better = e1 < e0
                z_out = torch.where(better[:, None], z.detach(), z0)
            before += float(e0.sum())
            after += float(torch.minimum(e0, e1).sum())
            kept += int(better.sum())
            out[flat] = z_out.cpu().numpy()
            if bar is not None:
                bar.update(1)
    finally:
        for q, flag in frozen:
            q.requires_grad_(flag)
        decoder.train(was_training)
        if bar is not None:
            bar.close()
    if not np.isfinite(out).all():
        raise UnibtfError(f"refinement of {btf.name or 'the BTF'} diverged (non-finite "
                          f"latents); try a smaller lr than {c.lr}")
    texels = h * w
    report = RefineReport(int(c.steps), texels, p, time.perf_counter() - t0,
                          1e4 * before / texels, 1e4 * after / texels, kept / texels)
    return out.reshape(h, w, k), report


def _refine_chunk(decoder, z, y, light_s, view_s, c: RefineConfig, p: int, n: int,
                  chunk: int) -> None:
    """``c.steps`` Adam steps on one chunk's latents ``z`` (in place)."""
    if c.steps == 0:
        return
    g = torch.Generator().manual_seed(int(c.seed) * 1_000_003 + chunk)
    opt = torch.optim.Adam([z], lr=c.lr)
    with torch.enable_grad():
        for step in range(int(c.steps)):
            for group in opt.param_groups:  # cosine decay to 10 % of the rate
                group["lr"] = c.lr * (0.1 + 0.45 * (1 + math.cos(math.pi * step / c.steps)))
            pairs = torch.randperm(n, generator=g)[:p].to(z.device)
            loss = torch.mean(_texel_errors(decoder, z, y, light_s, view_s, pairs))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
