"""AngularMLP: per (light, view) pair, the 3 x m weights of the learned linear layer.

Input: ``(n, 4)`` stereographic ``(s(light), s(view))``; output ``(n, 3, m)``. It depends
only on directions, so callers evaluate it once per distinct pair (per batch during
training, per material when encoding), never once per texel. On the CPU (float32) it
runs, forward and backward, on the native kernels (`unibtf.model.dense_mlp`), elsewhere
through its ``nn.Sequential``.
"""

from __future__ import annotations

import torch
from torch import nn

from .dense_mlp import native_mlp

__all__ = ["AngularMLP"]


class AngularMLP(nn.Module):
    """4 -> hidden x layers (ReLU) -> 3m."""

    def __init__(self, width: int = 800, hidden: int = 128, layers: int = 4):
        super().__init__()
        self.width = width
        dims = [4] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(dims[-1], 3 * width))
        self.net = nn.Sequential(*mods)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Inputs [n, 4] stereographic (light, view) -> weights [n, 3, m]."""
        out = native_mlp(inputs, self.linear_layers())
        if out is None:
            out = self.net(inputs)
        return out.view(inputs.shape[0], 3, self.width)

    def linear_layers(self) -> list[nn.Linear]:
        """The Linear layers in order (ReLU after every one but the last)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]
