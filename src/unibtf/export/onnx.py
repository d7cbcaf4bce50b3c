"""The decoder as ONNX: ``latents [N, k], light [N, 3], view [N, 3] -> rgb [N, 3]``.

The exported graph is `UniversalCodec.decode` without its chunking: stereographic
inputs, the decoder MLP and the inverse preprocessing, so an engine gets linear RGB
out. A second output, ``preprocessed``, is the MLP's raw output. N is dynamic.
`export_onnx` checks the file with onnxruntime against torch on random inputs.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..atomic import atomic_output
from ..errors import UnibtfError

__all__ = ["export_onnx", "check_onnx", "DecodeGraph", "ONNX_TOLERANCE"]

ONNX_TOLERANCE = 1e-5
"""Max abs difference allowed between onnxruntime and torch, relative to max(1, |rgb|)."""


class DecodeGraph(nn.Module):
    """codec.decode as one traceable module."""

    def __init__(self, codec):
        super().__init__()
        self.decoder = codec.decoder
        self.eps = float(codec.preprocessing.eps)
        self.mu = float(codec.preprocessing.mu)
        self.sigma = float(codec.preprocessing.sigma)

    def forward(self, latents, light, view):
        # latents [N, k], light/view [N, 3] -> rgb [N, 3], preprocessed [N, 3]
        light_s = light[:, :2] / (1 + light[:, 2:3])
        view_s = view[:, :2] / (1 + view[:, 2:3])
        y = self.decoder(latents, light_s, view_s)
        return torch.exp(y * self.sigma + self.mu) - self.eps, y


def _random_inputs(k: int, n: int, seed: int = 0):
    g = np.random.default_rng(seed)
    lat = g.normal(0, 1, (n, k)).astype(np.float32)
    dirs = []
    for _ in range(2):
        d = g.normal(0, 1, (n, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.05
        dirs.append((d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32))
    return lat, dirs[0], dirs[1]


def check_onnx(codec, path: str | os.PathLike, n: int = 257, seed: int = 0) -> float:
    """Max relative difference (see `ONNX_TOLERANCE`) between onnxruntime on ``path``
    and ``codec.decode`` on n random inputs."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    lat, light, view = _random_inputs(codec.latent_size, n, seed)
    rgb_ort, _ = sess.run(None, {"latents": lat, "light": light, "view": view})
    rgb_torch = codec.decode(lat, light, view)
    return float(np.max(np.abs(rgb_ort - rgb_torch) / np.maximum(1.0, np.abs(rgb_torch))))


def export_onnx(codec, path: str | os.PathLike, check: bool = True, opset: int = 17) -> Path:
    """Write the decoder (with pre/postprocessing) to ``path`` as ONNX; atomic.

    With ``check`` the file is run with onnxruntime and compared with torch; an error is
    raised (and nothing written) above `ONNX_TOLERANCE`.
    """
    path = Path(path)
    graph = DecodeGraph(codec).eval().cpu()
    lat, light, view = (torch.from_numpy(a) for a in _random_inputs(codec.latent_size, 4))
    with atomic_output(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # dynamo=False: the TorchScript exporter needs no onnxscript (not a dependency)
        torch.onnx.export(graph, (lat, light, view), str(tmp), dynamo=False,
                          input_names=["latents", "light", "view"],
                          output_names=["rgb", "preprocessed"], opset_version=opset,
                          dynamic_axes={name: {0: "N"} for name in
                                        ("latents", "light", "view", "rgb", "preprocessed")})
        if check:
            err = check_onnx(codec, tmp)
            if not err <= ONNX_TOLERANCE:
                raise UnibtfError(f"{path}: onnxruntime differs from torch by {err:.2e} "
                                  f"(> {ONNX_TOLERANCE:g})")
    return path
