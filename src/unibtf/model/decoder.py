"""Decoder: latent k + s(light) 2 + s(view) 2 -> hidden x layers (ReLU) -> RGB.

The shared, per-material-free "BRDF model" of the method (Rainer et al. 2019 design:
4 hidden layers of 106). Works in the preprocessed value space; `UniversalCodec.decode`
adds the inverse transform. Exported to ONNX, GLSL and Mitsuba from this module's
layers (`linear_layers`).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Decoder"]


class Decoder(nn.Module):
    def __init__(self, latent_size: int = 32, hidden: int = 106, layers: int = 4):
        super().__init__()
        self.latent_size = latent_size
        dims = [latent_size + 4] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(dims[-1], 3))
        self.net = nn.Sequential(*mods)

    def forward(self, latents: torch.Tensor, light_s: torch.Tensor,
                view_s: torch.Tensor) -> torch.Tensor:
        # latents: [N, k], light_s, view_s: [N, 2] stereographic -> [N, 3] preprocessed
        return self.net(torch.cat([latents, light_s, view_s], dim=-1))

    def linear_layers(self) -> list[nn.Linear]:
        """The Linear layers in order (ReLU after every one but the last)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def macs_per_eval(self) -> int:
        """Multiply-accumulates of one evaluation (FLOPs = 2 x this)."""
        return sum(l.in_features * l.out_features for l in self.linear_layers())
