"""The decoder as ONNX: ``latents [N, k], light [N, 3], view [N, 3] -> rgb [N, 3]``.

The exported graph is `UniversalCodec.decode` without its chunking: stereographic
inputs (and from them the decoder's direction features), the decoder MLP and the
inverse preprocessing, so an engine gets linear RGB
out. A second output, ``preprocessed``, is the MLP's raw output. N is dynamic.
`export_onnx` checks the file with onnxruntime against torch on random inputs.

The check's tolerance is in units of the float32 rounding each output can carry
(`float32_rounding_sd`): the two runtimes sum in different orders (blocked FMAs of 8
or 16 lanes in the native decoder, MLAS in onnxruntime, oneDNN in torch), so their
difference scales with the magnitudes inside the MLP and, through the exponential of
the inverse preprocessing, with the output's own magnitude (a fixed bound of 1e-5
relative to max(1, |rgb|) tripped at 1.5e-5 on the shipped k = 32 weights with the
AVX2 native decoder).

The basis decoder (``decoder_kind = "basis"``, `unibtf.model.basis_decoder`) exports too,
with every direction encoding: the graph computes the encoding's direction features from
s(light), s(view) (`direction_features`, traced: for "fourier" and "half" Sin / Cos, and
for "half" the half and difference vectors' Sqrt / ReduceL2 / Where / Max, the guards of
docs/method.md "Direction features" included), runs the basis MLP on every row's features
(no de-duplication: the ``torch.unique`` of `BasisDecoder.basis` has no plain ONNX
form), the coefficient MLP (or c = z) and the weighted sum
``h_0 + (1 / sqrt M) sum_j c_j h_j``; the rounding model follows that form
(`float32_rounding_sd`; the features' own rounding by Monte Carlo arithmetic,
`_feature_rounding`), so the same `ONNX_TOLERANCE` applies. The concatenating decoder
exports with the stereographic inputs only (`require_consumable`).
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils._python_dispatch import TorchDispatchMode

from ..atomic import atomic_output
from ..errors import UnibtfError
from ..model.decoder import direction_features, require_consumable

__all__ = ["export_onnx", "check_onnx", "float32_rounding_sd", "DecodeGraph",
           "ONNX_TOLERANCE"]

ONNX_TOLERANCE = 8.0
"""Max difference allowed between onnxruntime and torch, per output, in units of
`float32_rounding_sd`. Measured on an AVX2 CPU over 3 x 2,000 random inputs of each
shipped codec and two random ones: at most 1.6 on the native decoder path and on the
torch path (``UNIBTF_NATIVE=0``); one decoder weight changed by 1 % gives 14-2,400
wherever it reaches the output (a weight into a dead ReLU changes nothing)."""

_U = float(np.finfo(np.float32).eps) / 2  # unit roundoff of float32


class DecodeGraph(nn.Module):
    """codec.decode as one traceable module."""

    def __init__(self, codec):
        super().__init__()
        require_consumable(codec.decoder, "the ONNX export")
        self.decoder = codec.decoder
        self.eps = float(codec.preprocessing.eps)
        self.mu = float(codec.preprocessing.mu)
        self.sigma = float(codec.preprocessing.sigma)

    def forward(self, latents, light, view):
        """Latents [N, k], light / view [N, 3] -> (linear RGB, preprocessed), each [N, 3]."""
        light_s = light[:, :2] / (1 + light[:, 2:3])
        view_s = view[:, :2] / (1 + view[:, 2:3])
        if getattr(self.decoder, "kind", "mlp") == "basis":
            y = self._basis_forward(latents, light_s, view_s)
        else:
            y = self.decoder(latents, light_s, view_s)
        return torch.exp(y * self.sigma + self.mu) - self.eps, y

    def _basis_forward(self, latents, light_s, view_s):
        """`BasisDecoder.forward` without its de-duplication of direction pairs: the
        basis MLP on every row, then h_0 + (1 / sqrt M) sum_j c_j h_j."""
        dec = self.decoder
        m = dec.basis_size
        feats = direction_features(light_s, view_s, dec.direction_encoding,
                                   dec.direction_frequencies)
        h = dec.net(feats).view(-1, m + 1, 3)
        c = dec.coefficients_of(latents)  # [N, M]
        weighted = torch.bmm(c.unsqueeze(1), h[:, 1:] * (1.0 / math.sqrt(m))).squeeze(1)
        return h[:, 0] + weighted


def _random_inputs(k: int, n: int, seed: int = 0):
    g = np.random.default_rng(seed)
    lat = g.normal(0, 1, (n, k)).astype(np.float32)
    dirs = []
    for _ in range(2):
        d = g.normal(0, 1, (n, 3))
        d[:, 2] = np.abs(d[:, 2]) + 0.05
        dirs.append((d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32))
    return lat, dirs[0], dirs[1]


def float32_rounding_sd(codec, latents, light, view) -> tuple[np.ndarray, np.ndarray]:
    """Standard deviations of the float32 rounding error of ``codec``'s decode, per
    output: (preprocessed [N, 3], rgb [N, 3]).

    A first-order statistical model, evaluated in float64 on the codec's own weights:
    each input carries one rounding (the stereographic division); a Linear layer
    passes its input's error variance through W**2 and adds, for a dot product of n
    terms, n x unit-roundoff**2 x (sum of its squared terms + bias**2); a ReLU passes
    the variance of the units it lets through. The rgb output adds the slope of the
    inverse preprocessing, (rgb + eps) sigma, and a few roundings of the exponential.

    The basis decoder: the basis MLP (from its direction features: the 4 stereographic
    inputs as above, another encoding's with the rounding variance `_feature_rounding`
    estimates) and the coefficient MLP (from the latent; c = z, one rounding, without one)
    as above, then the scaling
    by 1 / sqrt(M) (one rounding) and the weighted sum y = h_0 + sum_j c_j g_j, a dot
    product of M + 1 terms: var(h_0) + sum_j (c_j^2 var(g_j) + g_j^2 var(c_j)) plus
    (M + 1) unit-roundoff^2 x its squared terms.
    """
    lat = np.asarray(latents, np.float64)
    light, view = np.asarray(light, np.float64), np.asarray(view, np.float64)
    dirs = np.concatenate([light[:, :2] / (1 + light[:, 2:3]),
                           view[:, :2] / (1 + view[:, 2:3])], axis=1)  # [N, 4]
    dec = codec.decoder
    layers = dec.linear_layers()
    if getattr(dec, "kind", "mlp") == "basis":
        n_net = sum(isinstance(m, nn.Linear) for m in dec.net)
        if dec.direction_encoding == "stereographic":
            feats, var_feats = dirs, (_U * dirs) ** 2
        else:
            feats, var_feats = _feature_rounding(dec, light, view)
        hb, var_hb = _layers_rounding(layers[:n_net], feats, var_feats)
        if n_net < len(layers):
            c, var_c = _layers_rounding(layers[n_net:], lat, (_U * lat) ** 2)
        else:
            c, var_c = lat, (_U * lat) ** 2
        m = dec.basis_size
        hb, var_hb = hb.reshape(-1, m + 1, 3), var_hb.reshape(-1, m + 1, 3)
        s = 1.0 / math.sqrt(m)
        g = hb[:, 1:] * s
        var_g = var_hb[:, 1:] * s * s + (_U * g) ** 2
        terms = c[:, :, None] * g  # [N, M, 3]
        h = hb[:, 0] + terms.sum(axis=1)
        var = (var_hb[:, 0] + (c[:, :, None] ** 2 * var_g).sum(axis=1)
               + (g ** 2 * var_c[:, :, None]).sum(axis=1)
               + _U ** 2 * (m + 1) * (hb[:, 0] ** 2 + (terms ** 2).sum(axis=1)))
    else:
        x = np.concatenate([lat, dirs], axis=1)  # [N, k + 4]
        h, var = _layers_rounding(layers, x, (_U * x) ** 2)
    pre = codec.preprocessing
    sd_y = np.sqrt(var)  # [N, 3]
    with np.errstate(over="ignore"):
        shifted = np.exp(h * pre.sigma + pre.mu)  # rgb + eps, [N, 3]
    sd_rgb = np.sqrt((shifted * pre.sigma * sd_y) ** 2 + 4 * (_U * shifted) ** 2
                     + (_U * pre.eps) ** 2)
    return sd_y, sd_rgb


_ROUNDING_OPS = frozenset({"add", "sub", "rsub", "mul", "div", "sqrt", "rsqrt", "sin", "cos",
                           "sum", "linalg_vector_norm", "norm", "pow", "reciprocal", "exp",
                           "log"})
"""The aten ops whose results float32 rounds (`_FloatRounding`); the others (cat, stack,
where, comparisons, clamps, views) return their inputs' values exactly."""

FEATURE_ROUNDING_DRAWS = 32
"""Monte Carlo draws of `_feature_rounding` (the variance estimate's relative spread is
about sqrt(2 / 32) = 0.25, well inside `ONNX_TOLERANCE`)."""


class _FloatRounding(TorchDispatchMode):
    """Under this mode every float64 result of a rounding op (`_ROUNDING_OPS`) is
    multiplied by (1 + u xi), xi ~ N(0, 1) from ``generator``, u float32's unit roundoff:
    one simulated float32 rounding per operation (Monte Carlo arithmetic, Parker 1997)."""

    def __init__(self, generator: torch.Generator):
        super().__init__()
        self.generator = generator

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func.overloadpacket.__name__.rstrip("_") in _ROUNDING_OPS and \
                isinstance(out, torch.Tensor) and out.dtype == torch.float64:
            noise = torch.randn(out.shape, dtype=out.dtype, generator=self.generator)
            out = out * (1.0 + _U * noise)
        return out


def _feature_rounding(dec, light: np.ndarray, view: np.ndarray,
                      draws: int = FEATURE_ROUNDING_DRAWS,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(direction features [N, F] in float64, the variance of their float32 rounding) for
    ``dec``'s encoding from unit light / view [N, 3]: the mean squared deviation from the
    exact features over ``draws`` evaluations of the stereographic projection and
    `direction_features` with one simulated rounding per operation (`_FloatRounding`,
    seeded: the same inputs give the same estimate). It follows each operation's
    conditioning (the sin / cos of 2^j pi x carry 2^j pi x's error; the half vector's
    azimuth near the pole amplifies its inputs' error) without a formula per encoding."""
    lt = torch.from_numpy(np.asarray(light, np.float64))
    vw = torch.from_numpy(np.asarray(view, np.float64))

    def features() -> torch.Tensor:
        ls = lt[:, :2] / (1 + lt[:, 2:3])
        vs = vw[:, :2] / (1 + vw[:, 2:3])
        return direction_features(ls, vs, dec.direction_encoding, dec.direction_frequencies)

    with torch.no_grad():
        exact = features()
        g = torch.Generator().manual_seed(seed)
        var = torch.zeros_like(exact)
        for _ in range(draws):
            with _FloatRounding(g):
                var += (features() - exact) ** 2
    return exact.numpy(), (var / draws).numpy()


def _layers_rounding(layers, h: np.ndarray, var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear layers (ReLU after all but the last) on float64 inputs ``h`` with rounding
    variance ``var`` -> (outputs, their rounding variance): `float32_rounding_sd`'s model."""
    for i, layer in enumerate(layers):
        w = layer.weight.detach().double().cpu().numpy()  # [out, in]
        b = layer.bias.detach().double().cpu().numpy()
        z = h @ w.T + b
        var = var @ (w ** 2).T + _U ** 2 * w.shape[1] * ((h ** 2) @ (w ** 2).T + b ** 2)
        if i < len(layers) - 1:
            var *= z > 0
            z = np.maximum(z, 0)
        h = z
    return h, var


def _in_rounding_units(got: np.ndarray, want: np.ndarray, sd: np.ndarray) -> float:
    """Max |got - want| / (sqrt(2) sd): two independent runs each carry sd. Equal
    values (infinities included) count 0; a NaN on either side alone counts inf."""
    got, want = np.asarray(got, np.float64), np.asarray(want, np.float64)
    same = (got == want) | (np.isnan(got) & np.isnan(want))
    with np.errstate(invalid="ignore", over="ignore"):
        ratio = np.abs(got - want) / np.maximum(np.sqrt(2.0) * sd, np.finfo(np.float64).tiny)
    ratio = np.where(same, 0.0, np.where(np.isnan(ratio), np.inf, ratio))
    return float(ratio.max(initial=0.0))


def check_onnx(codec, path: str | os.PathLike, n: int = 257, seed: int = 0) -> float:
    """The largest difference between onnxruntime on ``path`` and ``codec.decode`` on n
    random inputs, over both outputs (rgb and preprocessed), in units of their float32
    rounding (`float32_rounding_sd`); compare with `ONNX_TOLERANCE`."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    lat, light, view = _random_inputs(codec.latent_size, n, seed)
    rgb_ort, pre_ort = sess.run(None, {"latents": lat, "light": light, "view": view})
    rgb_torch = codec.decode(lat, light, view)
    with torch.inference_mode():
        pre_torch = codec.decode_preprocessed(
            *(torch.from_numpy(a) for a in (lat, light[:, :2] / (1 + light[:, 2:3]),
                                            view[:, :2] / (1 + view[:, 2:3])))).numpy()
    sd_pre, sd_rgb = float32_rounding_sd(codec, lat, light, view)
    return max(_in_rounding_units(rgb_ort, rgb_torch, sd_rgb),
               _in_rounding_units(pre_ort, pre_torch, sd_pre))


def export_onnx(codec, path: str | os.PathLike, check: bool = True, opset: int = 17) -> Path:
    """Write the decoder (with pre/postprocessing) to ``path`` as ONNX; atomic.

    With ``check`` the file is run with onnxruntime and compared with torch; an error is
    raised (and nothing written) above `ONNX_TOLERANCE` (see `check_onnx`).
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
                raise UnibtfError(f"{path}: onnxruntime differs from torch by {err:.3g} times "
                                  f"the float32 rounding of the outputs (allowed "
                                  f"{ONNX_TOLERANCE:g}); the exported graph does not compute "
                                  f"this decoder")
    return path
