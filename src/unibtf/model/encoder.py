"""Order- and count-invariant pooling and the encoder head.

`pool_features` is the heart of the method: for sample i and channel c the weight
vector ``A[i, c, :]`` is scaled by the measurement ``y[b, i, c]`` and averaged over the
(masked) samples, giving a ``(B, 3, m)`` feature matrix whatever n and the sample
order. With a mask, each ABRDF of a batch averages over its own subset while the
angular weights are shared: one GEMM per channel, no per-texel MLP.

`EncoderHead`: PReLU(features + bias) -> Linear(3m, hidden) -> ReLU -> Linear(hidden, k).

On the CPU (float32, no gradient in the values) the three per-channel GEMMs run on the
native kernels straight from the strided [B, n, 3] values and [n, 3, m] weights, where
``torch.einsum`` first copies both into channel-major order (measured 24.7 vs 44.5 ms
for 245 texels x 22,801 pairs, m = 128, 2 threads, encoding a material); the weights'
gradient (training) likewise, as per-channel GEMMs of the values' transposed views.
"""

from __future__ import annotations

import torch
from torch import nn

from .native import native_kernels

__all__ = ["pool_features", "_pool_features_reference", "EncoderHead"]


def pool_features(y: torch.Tensor, weights: torch.Tensor,
                  mask: torch.Tensor | None = None) -> torch.Tensor:
    """Masked mean of ``y[b, i, c] * weights[i, c, :]`` over samples i.

    y: [B, n, 3] preprocessed values; weights: [n, 3, m]; mask: [B, n] (0/1) or None.
    Returns [B, 3, m].
    """
    native = _native_pool(y, weights, mask)
    if native is not None:
        return native
    if mask is None:
        count = torch.full((y.shape[0], 1, 1), float(y.shape[1]), dtype=y.dtype,
                           device=y.device)
    else:
        mask = mask.to(y.dtype)
        y = y * mask[:, :, None]
        count = mask.sum(dim=1).clamp(min=1.0)[:, None, None]
    # per channel c: [B, n] @ [n, m]
    feats = torch.einsum("bnc,ncm->bcm", y, weights)
    return feats / count


def _native_pool(y: torch.Tensor, weights: torch.Tensor,
                 mask: torch.Tensor | None) -> torch.Tensor | None:
    """`pool_features` on the native GEMMs (one per channel, reading the strided values
    and weights in place; with a mask, the values are first scaled by mask / count,
    without one the output by 1 / n),
    differentiable in the weights; None where it does not apply (gradients in y, tracing
    or compiling, another device or dtype, m off the kernels' vector width, no native
    kernels)."""
    if torch.is_grad_enabled() and y.requires_grad:
        return None
    if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling():
        return None
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in (y, weights)) \
            or y.ndim != 3 or weights.ndim != 3 or y.shape[1] == 0:
        return None
    kernels = native_kernels()
    if kernels is None or weights.shape[2] % kernels.vector_width:
        return None
    y = y.detach()
    if mask is None:  # the mean's 1 / n goes onto the small output, not onto every value
        values, scale = y, 1.0 / y.shape[1]
    else:
        mask = mask.to(y.dtype)
        share = mask / mask.sum(dim=1, keepdim=True).clamp(min=1.0)  # [B, n]
        values, scale = y * share[:, :, None], 1.0
    threads = torch.get_num_threads()
    if torch.is_grad_enabled() and weights.requires_grad:
        return _NativePool.apply(kernels, threads, values, weights, scale)
    return _pool_sums(kernels, threads, values, weights.detach()).mul_(scale)


def _pool_sums(kernels, threads: int, values: torch.Tensor, weights: torch.Tensor):
    """sum_i values[b, i, c] * weights[i, c, :] -> [B, 3, m], one GEMM per channel."""
    if weights.stride(2) != 1:
        weights = weights.contiguous()
    b, m = values.shape[0], weights.shape[2]
    out = torch.empty((b, 3, m), dtype=torch.float32)
    for c in range(3):  # [B, n] (strided) @ [n, m] -> [B, m]
        kernels.gemm(values[:, :, c], weights[:, c, :], out[:, c, :], threads=threads)
    return out


class _NativePool(torch.autograd.Function):
    """``scale`` x `_pool_sums`, with the weights' gradient:
    dW[:, c, :] = values[:, :, c]^T (scale g[:, c, :])."""

    @staticmethod
    def forward(ctx, kernels, threads, values, weights, scale):
        ctx.kernels, ctx.threads, ctx.scale = kernels, threads, scale
        ctx.save_for_backward(values)
        return _pool_sums(kernels, threads, values, weights.detach()).mul_(scale)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        (values,) = ctx.saved_tensors
        g = grad_out * ctx.scale if ctx.scale != 1.0 else grad_out.contiguous()  # [B, 3, m]
        n, m = values.shape[1], g.shape[2]
        grad_w = torch.empty((n, 3, m), dtype=torch.float32)
        for c in range(3):  # [n, B] (a transposed view) @ [B, m] -> [n, m]
            ctx.kernels.gemm(values[:, :, c].T, g[:, c, :], grad_w[:, c, :],
                             threads=ctx.threads)
        return None, None, None, grad_w, None


def _pool_features_reference(y, weights, mask=None):
    """Plain loop over texels (the slow reference `pool_features` is tested against)."""
    out = []
    for b in range(y.shape[0]):
        keep = slice(None) if mask is None else mask[b].bool()
        yb, wb = y[b][keep], weights[keep]  # [n', 3], [n', 3, m]
        out.append((yb[:, :, None] * wb).mean(dim=0))
    return torch.stack(out)


class EncoderHead(nn.Module):
    """Features [B, 3, m] -> latent [B, k]."""

    def __init__(self, width: int, latent_size: int, hidden: int = 128):
        super().__init__()
        self.bias = nn.Parameter(torch.zeros(3 * width))
        self.act = nn.PReLU(3 * width)
        self.fc1 = nn.Linear(3 * width, hidden)
        self.fc2 = nn.Linear(hidden, latent_size)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """Pooled features [B, 3, m] -> latents [B, k]."""
        h = self.act(features.flatten(1) + self.bias)
        return self.fc2(torch.relu(self.fc1(h)))
