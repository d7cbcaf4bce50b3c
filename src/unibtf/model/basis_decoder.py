"""The basis decoder: RGB as a latent-weighted sum of a learned universal angular basis.

``CodecConfig.decoder_kind = "basis"`` (issue 18; the shipped weights' kind; the
concatenating MLP is `unibtf.model.decoder`'s). An MLP of the directions
alone, h(light, view), gives M + 1 RGB basis values; the texel's coefficients c weigh
them:

    rgb(z, l, v) = h_0(l, v) + (1 / sqrt(M)) sum_j c_j(z) h_j(l, v)     (preprocessed space)

with c(z) = z (M = k, ``basis_size`` 0: RGB linear in the latent) or a one-layer ReLU
MLP z -> M (``basis_size`` M). The linear form is per-texel PCA's with the basis shared
by every material and continuous in the directions: a universal linear basis of 32
functions fitted to the training materials scores 1.5x lower than the shipped
concatenating decoder on the mean of the held-out materials, and lower on every one
(`benchmarks/universal_basis.py`, docs/accuracy.md): an MLP fed [z, s(l), s(v)] has to
build the products of z and the directions out of ReLUs.

The directions enter as in the concatenating decoder (`direction_features`); the basis
MLP has ``layers`` ReLU layers of ``hidden`` units and an output layer of 3 (M + 1)
(with ``reads_layers`` N > 1 the output layer reads the last N hidden layers: the later
layers widen to carry the earlier ones to it exactly, `hidden_widths`). In
training it runs once per distinct direction pair of the batch, and a whole material is
decoded with one GEMM per chunk of texels (`pair_weights`). The torch paths run it
(inference, and training through autograd), and so do the exporters: ONNX, GLSL and the
material package (hence the viewer), and the Mitsuba plugin, each parity-tested against
`UniversalCodec.decode` (docs/viewer.md, docs/mitsuba.md). In inference on the CPU the
native kernels run it, under every direction encoding (`_forward_fast`; training stays on
autograd): op ``unibtf::decode_basis`` on s(light), s(view) as they are, or, for
"fourier" and "half", op ``unibtf::decode_basis_features`` on the features this module
computes in torch, `FEATURE_BLOCK` rows at a time. The shipped k = 32 at 0.46 M
evaluations/s on one AVX2 thread against the torch definition's 0.145 M; a half-encoded
(L = 2) decoder of the shipped k = 256 shape at about 0.91x the stereographic one's rate
on one AVX-512 thread (`benchmarks/bench_decoder.py --threads 1 [--direction-encoding
half]`; figures in benchmarks/README.md).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import UnibtfError
from .decoder import (
    DIRECTION_ENCODINGS,
    NATIVE_MIN_ROWS_PER_THREAD,
    PAD_TO,
    direction_feature_count,
    direction_features,
    fast_path_applies,
    parameter_snapshot,
    require_consumable,
    snapshot_matches,
)
from .native import (
    MAX_LAYERS,
    BasisKernelWeights,
    NativeKernels,
    native_kernels,
    native_unavailable_reason,
)

__all__ = ["BasisDecoder", "DEDUPLICATE_MIN_ROWS", "FEATURE_BLOCK", "NATIVE_BASIS_CHUNK",
           "carried_width", "carry_layer", "hidden_widths"]

DEDUPLICATE_MIN_ROWS = 1024
"""From this many rows on, the basis MLP runs once per distinct direction pair when at
most half of the rows' pairs are distinct."""

FEATURE_BLOCK = 16384
"""Rows whose direction features (another encoding than the stereographic one) the
native path computes at a time, in torch, before op ``unibtf::decode_basis_features``
decodes them: 16,384 x F floats (2.6 MB at the half encoding's F = 40) instead of N x F."""

NATIVE_BASIS_CHUNK = 256
"""Rows per chunk of the native path, in each thread: a chunk's hidden activations
(256 x 112 floats) stay in L2. `benchmarks/bench_decoder.py --sweep` (64..1,024, 1 and 2
threads, M = 32 and 512) put them all within the noise of a loaded 2-core machine."""


def carried_width(hidden: int, latent_size: int) -> int:
    """Units that carry one earlier hidden layer of ``hidden`` units to an output layer of
    3 (k + 1) outputs reading it (`hidden_widths`): the layer itself (``hidden``, an
    identity block), or, where fewer, the output layer's part on it as a rank-3 (k + 1)
    projection P h and its negation, 6 (k + 1) units: relu(P h) - relu(-P h) = P h."""
    return min(int(hidden), 6 * (int(latent_size) + 1))


def hidden_widths(hidden: int, layers: int, reads_layers: int = 1,
                  latent_size: int = 0) -> list[int]:
    """The basis MLP's hidden widths when its output layer (3 (k + 1) outputs, k =
    ``latent_size``) reads the last ``reads_layers`` = N of its ``layers`` hidden layers of
    ``hidden`` units: layer j (from 0) writes [the n = max(0, j - (layers - N)) earlier
    layers it carries, h_j], each carried layer `carried_width` wide, so it is
    ``hidden`` + n `carried_width` units; every carried block is passed on unchanged by an
    identity block (post-ReLU values are non-negative, so ReLU returns them as they are;
    `carry_layer`). The output layer reads the widest, last one."""
    if not 1 <= reads_layers <= layers:
        raise UnibtfError(f"the output layer can read 1 to {layers} hidden layers, got "
                          f"{reads_layers}")
    if reads_layers > 1 and latent_size < 1:
        raise UnibtfError("an output layer reading several hidden layers needs the latent "
                          "size (its 3 (k + 1) outputs set the carried widths)")
    c = carried_width(hidden, latent_size)
    return [hidden + c * max(0, j - (layers - reads_layers)) for j in range(layers)]


def carry_layer(layer: nn.Linear, in_width: int, block: torch.Tensor) -> nn.Linear:
    """``layer`` (hidden -> hidden, ReLU after it) as a carrying layer of `hidden_widths`:
    it reads ``in_width`` = [the blocks carried so far, h_{j-1}] and writes [those blocks
    (identity), ``block`` h_{j-1} (``block`` [c, hidden]: the identity, or a projection
    and its negation), W h_{j-1} + b]."""
    hidden = layer.in_features
    kept = in_width - hidden
    c = block.shape[0]
    out = nn.Linear(in_width, kept + c + layer.out_features,
                    device=layer.weight.device, dtype=layer.weight.dtype)
    with torch.no_grad():
        out.weight.zero_()
        out.bias.zero_()
        out.weight[:kept, :kept] = torch.eye(kept, dtype=layer.weight.dtype)
        out.weight[kept:kept + c, kept:] = block.to(layer.weight.dtype)
        out.weight[kept + c:, kept:] = layer.weight
        out.bias[kept + c:] = layer.bias
    return out


class BasisDecoder(nn.Module):
    """Latent [k] + light and view -> preprocessed RGB [3], linear in the basis
    coefficients c(z) (module docstring). Attributes shared with `Decoder`:
    ``latent_size``, ``direction_encoding``, ``direction_frequencies``, ``net`` (the basis
    MLP), `linear_layers`, `macs_per_eval`."""

    kind = "basis"

    def __init__(self, latent_size: int = 32, hidden: int = 106, layers: int = 4,
                 direction_encoding: str = "stereographic", direction_frequencies: int = 4,
                 basis_size: int = 0, reads_layers: int = 1):
        super().__init__()
        if direction_encoding not in DIRECTION_ENCODINGS:
            raise UnibtfError(f"unknown direction encoding {direction_encoding!r}; choose one "
                              f"of {sorted(DIRECTION_ENCODINGS)}")
        self.latent_size = int(latent_size)
        self.basis_size = int(basis_size) or self.latent_size  # M
        # z -> M coefficients: the identity (M = k, linear in z) or one ReLU layer
        self.coefficients = None if not basis_size else nn.Sequential(
            nn.Linear(self.latent_size, hidden), nn.ReLU(), nn.Linear(hidden, self.basis_size))
        self.direction_encoding = direction_encoding
        self.direction_frequencies = int(direction_frequencies)
        self.direction_width = direction_feature_count(direction_encoding,
                                                       direction_frequencies)
        self.reads_layers = int(reads_layers)
        dims = [self.direction_width,
                *hidden_widths(hidden, layers, self.reads_layers, self.basis_size)]
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(dims[-1], 3 * (self.basis_size + 1)))
        self.net = nn.Sequential(*mods)
        self._native_cache: tuple | None = None  # (parameter snapshot, width, kernel weights)

    def __getstate__(self):
        """Copies and pickles leave the native weight cache behind (rebuilt on first use)."""
        state = dict(super().__getstate__())
        state["_native_cache"] = None
        return state

    def basis(self, light_s: torch.Tensor, view_s: torch.Tensor,
              deduplicate: bool = False) -> torch.Tensor:
        """[N, 2] stereographic light and view -> the basis [N, M + 1, 3] (row 0: the
        coefficient-free term h_0; rows 1..M: h_j already scaled by 1 / sqrt(M)).
        ``deduplicate``: computed once per distinct direction pair when at most half the
        rows' pairs are distinct (training batches at measured pairs), then gathered; off
        by default, since finding the distinct rows costs about one basis evaluation
        (measured: 188k vs 221k rows/s on 1 AVX2 thread) and a renderer's pairs are
        all distinct."""
        x = torch.cat([light_s, view_s], dim=-1)
        if deduplicate and x.shape[0] >= DEDUPLICATE_MIN_ROWS:
            distinct, inverse = torch.unique(x, dim=0, return_inverse=True)
            if 2 * distinct.shape[0] <= x.shape[0]:
                return self._basis_at(distinct)[inverse]
        return self._basis_at(x)

    def _basis_at(self, x: torch.Tensor) -> torch.Tensor:
        feats = direction_features(x[:, :2], x[:, 2:], self.direction_encoding,
                                   self.direction_frequencies)
        h = self.net(feats).view(-1, self.basis_size + 1, 3)
        scale = torch.full((self.basis_size + 1, 1), 1.0 / math.sqrt(self.basis_size),
                           dtype=h.dtype, device=h.device)
        scale[0] = 1.0
        return h * scale

    def forward(self, latents: torch.Tensor, light_s: torch.Tensor,
                view_s: torch.Tensor) -> torch.Tensor:
        """Latents [N, k], light_s / view_s [N, 2] stereographic -> preprocessed RGB [N, 3]:
        the native kernels in inference (`_forward_fast`), else the torch definition."""
        if self._fast_path_applies(latents, light_s, view_s):
            return self._forward_fast(latents, light_s, view_s)
        return self._forward_reference(latents, light_s, view_s)

    def _forward_reference(self, latents: torch.Tensor, light_s: torch.Tensor,
                           view_s: torch.Tensor) -> torch.Tensor:
        """The one torch definition (training through autograd, what decoder_training
        calls, and what the native path is tested against)."""
        h = self.basis(light_s, view_s)  # [N, M + 1, 3]
        c = self.coefficients_of(latents)  # [N, M]
        return h[:, 0] + torch.bmm(c.unsqueeze(1), h[:, 1:]).squeeze(1)

    def coefficients_of(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents [N, k] -> basis coefficients c(z) [N, M]."""
        return latents if self.coefficients is None else self.coefficients(latents)

    def pair_weights(self, light_s: torch.Tensor,
                     view_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """n pairs ([n, 2] stereographic light and view) -> (h_0 [n, 3], the basis as a
        matrix [M, 3 n]): decoding N texels at these pairs is then
        ``h_0 + (c(z) @ weights).view(N, n, 3)``, one GEMM."""
        h = self._basis_at(torch.cat([light_s, view_s], dim=-1))  # [n, M + 1, 3]
        n = h.shape[0]
        return h[:, 0], h[:, 1:].permute(1, 0, 2).reshape(self.basis_size, n * 3)

    def grid(self, latents: torch.Tensor, light_s: torch.Tensor,
             view_s: torch.Tensor) -> torch.Tensor:
        """Latents [B, k] of B texels, light_s / view_s [B, L, 2] (each texel's own L pairs)
        -> preprocessed RGB [B, L, 3]: the coefficients once per texel, the basis once per
        distinct pair (the training loss's shape; equal to `forward` on the expanded rows).
        Pairs shared by every texel (stride 0 on B: a loss on all measured pairs) take the
        one-GEMM form of `pair_weights`."""
        b, l = light_s.shape[:2]
        c = self.coefficients_of(latents)  # [B, M]
        if b > 1 and light_s.stride(0) == 0 and view_s.stride(0) == 0:
            h0, weights = self.pair_weights(light_s[0], view_s[0])
            return h0[None] + (c @ weights).view(b, l, 3)
        h = self.basis(light_s.reshape(b * l, 2), view_s.reshape(b * l, 2), deduplicate=True)
        h = h.view(b, l, self.basis_size + 1, 3)
        return h[:, :, 0] + torch.einsum("bm,blmc->blc", c, h[:, :, 1:])

    # ------------------------------------------------------------- native path
    def _basis_layer_count(self) -> int:
        """Linear layers of the basis MLP (`linear_layers` lists them first)."""
        return sum(isinstance(m, nn.Linear) for m in self.net)

    def _fast_path_applies(self, *inputs: torch.Tensor) -> bool:
        return fast_path_applies(self, *inputs)  # the concatenating decoder's rule

    def _forward_fast(self, latents: torch.Tensor, light_s: torch.Tensor,
                      view_s: torch.Tensor, chunk: int | None = None,
                      workers: int | None = None, native: bool | None = None) -> torch.Tensor:
        """Inference only; the values of `_forward_reference` to float rounding.

        ``native`` as in `Decoder._forward_fast`: None (default) takes the native kernels
        where they load (CPU), for every direction encoding, else the torch definition;
        False the torch definition; True requires them (RuntimeError where unavailable).
        The stereographic encoding runs op ``unibtf::decode_basis`` on s(light), s(view)
        as they are; another encoding's features (`direction_features`) are computed here
        in torch, `FEATURE_BLOCK` rows at a time (memory bounded by the block, not N), and
        each block runs op ``unibtf::decode_basis_features`` on them.
        Native: ``workers`` (default: torch's intra-op thread count) contiguous row parts
        (at most one per `NATIVE_MIN_ROWS_PER_THREAD` rows), ``chunk`` (default
        `NATIVE_BASIS_CHUNK`) rows at a time in each. A NaN input decodes to NaN in its
        row, as in the torch definition (a NaN direction gives NaN features)."""
        deep = self._basis_layer_count() > MAX_LAYERS
        kernels = native_kernels() if native is not False \
            and latents.device.type == "cpu" and (native or not deep) else None
        if native and kernels is None:
            raise RuntimeError(f"native decoder kernels unavailable: "
                               f"{native_unavailable_reason() or 'not a CPU tensor'}")
        if kernels is None:
            return self._forward_reference(latents, light_s, view_s)
        weights = self._native_weights(kernels)
        n = latents.shape[0]
        workers = torch.get_num_threads() if workers is None else max(1, int(workers))
        chunk = int(chunk or NATIVE_BASIS_CHUNK)

        def parts(rows: int) -> int:
            return max(1, min(workers, rows // NATIVE_MIN_ROWS_PER_THREAD))

        if self.direction_encoding == "stereographic":
            return kernels.decode_basis(weights, latents, light_s, view_s, chunk=chunk,
                                        threads=parts(n))
        if n <= FEATURE_BLOCK:
            return kernels.decode_basis_features(weights, latents,
                                                 self._features(light_s, view_s),
                                                 chunk=chunk, threads=parts(n))
        out = torch.empty((n, 3), dtype=torch.float32, device=latents.device)  # [N, 3]
        for s in range(0, n, FEATURE_BLOCK):
            e = min(n, s + FEATURE_BLOCK)
            kernels.decode_basis_features(weights, latents[s:e],
                                          self._features(light_s[s:e], view_s[s:e]),
                                          out=out[s:e], chunk=chunk, threads=parts(e - s))
        return out

    def _features(self, light_s: torch.Tensor, view_s: torch.Tensor) -> torch.Tensor:
        """[n, 2] stereographic light and view -> the basis MLP's inputs [n, F]
        (`direction_features` under this decoder's encoding)."""
        return direction_features(light_s, view_s, self.direction_encoding,
                                  self.direction_frequencies)

    def _native_weights(self, kernels: NativeKernels | None = None) -> BasisKernelWeights:
        """The layers as `NativeKernels.decode_basis` reads them, for the running
        variant's vector width: hidden widths zero-padded to a multiple of `PAD_TO`, the
        basis MLP's last layer's columns reordered to [h_0 | h_1..h_M of r | of g | of b]
        (each block padded to the vector width) with the 1 / sqrt(M) scale folded into
        h_1..h_M's weights and biases. Cached against a snapshot of the parameters' values
        (`snapshot_matches`, as `Decoder._fast_weights`). The first layer's W^T has one
        row per direction input (4, or F of another encoding: unpadded, the kernels read
        exactly that many)."""
        require_consumable(self, "the native decoder kernels")
        kernels = kernels or native_kernels()
        vw = kernels.vector_width if kernels is not None else PAD_TO
        layers = self.linear_layers()
        params = [p for l in layers for p in (l.weight, l.bias)]
        cache = getattr(self, "_native_cache", None)
        if cache is not None and cache[1] == vw and snapshot_matches(cache[0], params):
            return cache[2]

        def up(n: int, q: int) -> int:
            return -(-n // q) * q

        def dense(layer: nn.Linear, width: int) -> tuple[torch.Tensor, torch.Tensor]:
            o, i = layer.weight.shape
            wt = layer.weight.new_zeros((i, width))
            wt[:, :o] = layer.weight.detach().T
            b = layer.bias.new_zeros(width)
            b[:o] = layer.bias.detach()
            return wt, b

        m, q = self.basis_size, max(PAD_TO, vw)
        mp = up(m, vw)
        nets = self._basis_layer_count()
        basis, coef = layers[:nets], layers[nets:]
        with torch.no_grad():
            wts, bs = zip(*[dense(l, up(l.out_features, q)) for l in basis[:-1]])
            last = basis[-1]
            w = last.weight.detach().view(m + 1, 3, -1)  # [M + 1, 3, in]
            b = last.bias.detach().view(m + 1, 3)
            wt = w.new_zeros((w.shape[2], vw + 3 * mp))
            bias = b.new_zeros(vw + 3 * mp)
            scale = 1.0 / math.sqrt(m)
            wt[:, :3] = w[0].T
            bias[:3] = b[0]
            for c in range(3):
                wt[:, vw + c * mp:vw + c * mp + m] = w[1:, c].T * scale
                bias[vw + c * mp:vw + c * mp + m] = b[1:, c] * scale
            cw: list[torch.Tensor] = []
            cb: list[torch.Tensor] = []
            for i, l in enumerate(coef):
                t, v = dense(l, mp if i == len(coef) - 1 else up(l.out_features, q))
                cw.append(t)
                cb.append(v)
        weights = BasisKernelWeights(
            self.latent_size, m, vw, [*wts, wt], [*bs, bias], [l.in_features for l in basis],
            cw, cb, [l.in_features for l in coef])
        self._native_cache = (parameter_snapshot(params), vw, weights)
        return weights

    def linear_layers(self) -> list[nn.Linear]:
        """The Linear layers: the basis MLP's in order (ReLU after every one but the last),
        then the coefficient MLP's, if any."""
        extra = [] if self.coefficients is None else list(self.coefficients)
        return [m for m in [*self.net, *extra] if isinstance(m, nn.Linear)]

    def macs_per_eval(self) -> int:
        """Multiply-accumulates of one evaluation: the basis MLP and the k x 3 weighting."""
        return sum(l.in_features * l.out_features for l in self.linear_layers()) + \
            3 * self.basis_size
