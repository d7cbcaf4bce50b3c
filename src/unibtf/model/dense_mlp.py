"""A ReLU MLP's forward and backward on the native GEMMs (float32 CPU).

Owns `native_mlp`: ``ReLU(... ReLU(x W_1^T + b_1) ...) W_L^T + b_L``, the stack of
``nn.Linear`` layers with a ReLU after all but the last (what an ``nn.Sequential`` of
them computes), through `NativeKernels.gemm` with each layer's bias and ReLU fused and its
rows split over torch's OpenMP threads. Under autograd a custom ``Function`` keeps every
layer's output and runs the backward on the same kernels: dW^T = x^T g, db = sum g,
dx = g W, the ReLU's mask from the kept outputs.

Used by `AngularMLP` (the encoder's per-pair MLP: 1,024 rows per ``cpu`` training step,
22,801 per UBO2014 material when encoding), where it measured faster than torch's
``addmm`` (MKL's AVX2 code on AMD CPUs; `benchmarks/README.md`). It applies where the
native kernels load and every layer's output width is a multiple of their vector width;
`native_mlp` returns None elsewhere and the caller runs its ``nn.Sequential``.
"""

from __future__ import annotations

import torch
from torch import nn

from .native import NativeKernels, native_kernels

__all__ = ["native_mlp"]

_threshold_backward = torch.ops.aten.threshold_backward.default


def native_mlp(x: torch.Tensor, layers: list[nn.Linear]) -> torch.Tensor | None:
    """The MLP of ``layers`` (ReLU between them) on x [N, in] -> [N, out], or None where
    the native path does not apply (another device or dtype, tracing, compiling, no
    native kernels, an output width off the vector width)."""
    if x.device.type != "cpu" or x.dtype != torch.float32 or x.ndim != 2:
        return None
    if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling():
        return None
    params = [p for layer in layers for p in (layer.weight, layer.bias)]
    if any(p.dtype != torch.float32 or p.device.type != "cpu" for p in params):
        return None
    kernels = native_kernels()
    if kernels is None or any(layer.out_features % kernels.vector_width for layer in layers):
        return None
    threads = torch.get_num_threads()
    if torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in params)):
        return _NativeMLP.apply(kernels, threads, x, *params)
    with torch.no_grad():
        return _forward(kernels, threads, x, params[0::2], params[1::2])[-1]


def _forward(kernels: NativeKernels, threads: int, x: torch.Tensor, weights, biases):
    """Every layer's output, the input first: [x, h_1, ..., h_L]."""
    outs = [x]
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = torch.empty((x.shape[0], w.shape[0]), dtype=torch.float32)  # [N, out]
        kernels.gemm(outs[-1], w.detach().T.contiguous(), h, bias=b.detach().contiguous(),
                     relu=i < len(weights) - 1, threads=threads)
        outs.append(h)
    return outs


class _NativeMLP(torch.autograd.Function):
    @staticmethod
    def forward(ctx, kernels, threads, x, *params):
        weights, biases = params[0::2], params[1::2]
        outs = _forward(kernels, threads, x.detach(), weights, biases)
        ctx.kernels, ctx.threads, ctx.layers = kernels, threads, len(weights)
        ctx.save_for_backward(*outs, *weights)
        return outs[-1]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):
        kernels, threads, n = ctx.kernels, ctx.threads, ctx.layers
        saved = ctx.saved_tensors
        outs, weights = saved[:n + 1], saved[n + 1:]
        g = grad_out.contiguous()  # [N, out_L]
        grads: list[torch.Tensor | None] = [None] * (2 * n)
        g_x = None
        for i in range(n - 1, -1, -1):
            if i < n - 1:
                g = _threshold_backward(g, outs[i + 1], 0.0)  # ReLU' (a new tensor)
            w = weights[i]  # [out, in]
            dwt = torch.empty((w.shape[1], w.shape[0]), dtype=torch.float32)  # dW^T [in, out]
            kernels.gemm(outs[i].T, g, dwt, threads=threads)
            grads[2 * i] = dwt.T.contiguous()
            grads[2 * i + 1] = g.sum(dim=0)
            if i == 0 and not ctx.needs_input_grad[2]:
                break
            if w.shape[1] % kernels.vector_width:  # an input width off the vector width
                g = g @ w
            else:
                g = kernels.gemm(g, w, torch.empty((g.shape[0], w.shape[1]),
                                                   dtype=torch.float32), threads=threads)
            if i == 0:
                g_x = g
        return (None, None, g_x, *grads)
