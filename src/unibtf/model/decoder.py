"""Decoder: latent k + direction features -> hidden x layers (ReLU) -> RGB.

The shared, per-material-free "BRDF model" of the method (Rainer et al. 2019 design:
4 hidden layers of 106). Works in the preprocessed value space; `UniversalCodec.decode`
adds the inverse transform. Exported to ONNX, GLSL and Mitsuba from this module's
layers (`linear_layers`).

How the directions enter (`DIRECTION_ENCODINGS`, `direction_features`): the shipped
``"stereographic"`` takes s(light), s(view) (4 inputs) as they are; the issue-18
ablations add ``"fourier"`` (those 4 coordinates and sin/cos of 2^j pi times each,
j < L: NeRF's positional encoding) and ``"half"`` (the same of the half vector's and the
Rusinkiewicz difference vector's stereographic coordinates too). The encodings have no
weights; only the first layer's input width changes (formulas: docs/method.md, "Direction
features"). The torch paths below run every encoding. For the basis decoder
(`unibtf.model.basis_decoder`) so do the native decode kernels and the exporters (ONNX,
GLSL / material package, Mitsuba), each computing the features itself
(`require_consumable`); for this concatenating decoder they, and the native training
pass, take only the stereographic inputs and refuse the others (`require_stereographic`).

Implementations of one function:

- `Decoder._forward_reference`: ``nn.Sequential`` on the concatenated input (used
  whenever autograd records, under tracing / scripting / compiling, and for dtypes
  other than float32);
- `Decoder._forward_fast` (inference, float32), in one of two ways:
  - on the CPU, where the native kernels build (`unibtf.model.native`, the default):
    the rows split into one contiguous part per intra-op thread, each decoded by the
    operator ``unibtf::decode`` (C++) on one of torch's intra-op threads, `NATIVE_CHUNK`
    rows at a time, all layers of a chunk in that core's L2 (AVX2 EPYC, 1 thread: 0.92
    of the roofline against the torch path's 0.69, `benchmarks/bench_decoder.py`); a
    NaN input gives NaN (its ReLU keeps NaN, as torch's does);
  - otherwise (``native=False``, another device, no C++ compiler): rows in cache-sized
    chunks through oneDNN's fused linear + ReLU (or ``torch.addmm(..., out=)`` +
    in-place ``relu_``), with the hidden widths zero-padded to a multiple of `PAD_TO`
    (106 -> 112: MKL's fp32 GEMM runs about 1.5x faster on 16-aligned widths), the
    3-wide output layer as ``W @ h^T``; optionally split over Python threads running
    single-threaded kernels (`row_threads`). oneDNN's fused ReLU maps NaN to 0, so the
    rows with a NaN input are set to NaN afterwards (`_nan_where_inputs_are`).

  Both pad the hidden widths with zero columns, which add exact zeros, so the results
  equal the reference to float rounding. The padded weight copies are cached and
  rebuilt whenever a parameter changes value.

Training does not differentiate through either: the step's loss runs the decoder's
forward and backward fused, on the same padded weights (`decoder_training`).

The chunk sizes (`FAST_CHUNK`, `NATIVE_CHUNK` rows) were chosen by measurement: see
``benchmarks/bench_decoder.py --sweep``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import UnibtfError
from .native import (
    MAX_LAYERS,
    DecoderKernelWeights,
    NativeKernels,
    native_kernels,
    native_unavailable_reason,
)
from .row_threads import run_parts_in_pool, run_row_parts, split_bounds

__all__ = ["Decoder", "DIRECTION_ENCODINGS", "MAX_DIRECTION_FREQUENCIES",
           "direction_feature_count", "direction_features", "fast_path_applies",
           "is_direction_frequency_count", "parameter_snapshot", "require_consumable",
           "require_stereographic", "snapshot_matches"]

DIRECTION_ENCODINGS = {
    "stereographic": "s(light), s(view): 4 inputs (the shipped model)",
    "fourier": "s(light), s(view) and sin/cos(2^j pi x) of each of their 4 coordinates x, "
               "j < L: 4 + 8L inputs",
    "half": "as fourier, of s(light), s(view), s(half vector) and s(difference vector): "
            "8 + 16L inputs",
}
"""How directions enter the decoder (``CodecConfig.direction_encoding``): name -> inputs."""


MAX_DIRECTION_FREQUENCIES = 16
"""The most octaves L a stored decoder (a material package, the Mitsuba plugin's
properties) may declare for the ``fourier`` / ``half`` encodings."""


def is_direction_frequency_count(value) -> bool:
    """Whether a stored ``direction_frequencies`` is a valid L: an int (not a bool) in
    [0, `MAX_DIRECTION_FREQUENCIES`]; the readers of stored decoders check it."""
    return isinstance(value, int) and not isinstance(value, bool) \
        and 0 <= value <= MAX_DIRECTION_FREQUENCIES


def direction_feature_count(encoding: str, frequencies: int) -> int:
    """Decoder inputs the directions take under ``encoding`` with L = ``frequencies``."""
    if encoding == "stereographic":
        return 4
    coords = {"fourier": 4, "half": 8}[encoding]
    return coords * (1 + 2 * int(frequencies))


def _half_difference(light_s: torch.Tensor, view_s: torch.Tensor) -> torch.Tensor:
    """[..., 2] stereographic light and view -> [..., 4] (s(h), s(d)): the half vector h and
    the difference vector d (the light in the frame where h is the pole: rotated by -phi_h
    about z, then by -theta_h about y; Rusinkiewicz 1998), both stereographic."""
    def unit(s):  # inverse stereographic, [..., 2] -> [..., 3]
        r2 = (s * s).sum(dim=-1, keepdim=True)
        return torch.cat([2.0 * s, 1.0 - r2], dim=-1) / (1.0 + r2)

    lt, vw = unit(light_s), unit(view_s)
    h = lt + vw
    h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-12)  # [..., 3]
    hx, hy, hz = h.unbind(-1)
    r = torch.sqrt(hx * hx + hy * hy)  # sin theta_h
    safe = r > 1e-9
    cos_p = torch.where(safe, hx / r.clamp_min(1e-9), torch.ones_like(r))
    sin_p = torch.where(safe, hy / r.clamp_min(1e-9), torch.zeros_like(r))
    lx, ly, lz = lt.unbind(-1)
    px, py = cos_p * lx + sin_p * ly, cos_p * ly - sin_p * lx  # rotated by -phi_h
    dx, dy, dz = hz * px - r * lz, py, r * px + hz * lz  # then by -theta_h
    s_h = torch.stack([hx, hy], dim=-1) / (1.0 + hz)[..., None]
    s_d = torch.stack([dx, dy], dim=-1) / (1.0 + dz).clamp_min(1e-6)[..., None]
    return torch.cat([s_h, s_d], dim=-1)


def direction_features(light_s: torch.Tensor, view_s: torch.Tensor, encoding: str,
                       frequencies: int) -> torch.Tensor:
    """[..., 2] stereographic light and view -> [..., F] decoder inputs
    (F = `direction_feature_count`): the coordinates x, then per frequency j < L
    sin(2^j pi x) and cos(2^j pi x) of every coordinate."""
    x = torch.cat([light_s, view_s], dim=-1)  # [..., 4]
    if encoding == "stereographic":
        return x
    if encoding == "half":
        x = torch.cat([x, _half_difference(light_s, view_s)], dim=-1)  # [..., 8]
    feats = [x]
    for j in range(int(frequencies)):
        a = x * (math.pi * 2.0 ** j)
        feats += [torch.sin(a), torch.cos(a)]
    return torch.cat(feats, dim=-1)


def parameter_snapshot(params: list[torch.Tensor]) -> list[torch.Tensor]:
    """Copies of ``params``' current values, for `snapshot_matches`."""
    return [p.detach().clone() for p in params]


def snapshot_matches(snapshot: list[torch.Tensor], params: list[torch.Tensor]) -> bool:
    """Whether ``params`` still hold the values of ``snapshot`` (`parameter_snapshot`):
    how both decoders' weight caches decide reuse. Values, not version counters: those
    miss updates (the fused Adam kernel and ``p.data`` writes leave them unchanged), a
    comparison of ~50k floats does not (measured 0.08 ms per call)."""
    return len(snapshot) == len(params) and all(
        s.shape == p.shape and s.device == p.device and s.dtype == p.dtype
        and torch.equal(s, p.detach()) for s, p in zip(snapshot, params))


def fast_path_applies(decoder: nn.Module, *inputs: torch.Tensor) -> bool:
    """Whether a decoder's inference fast path (native or torch) may run: nothing records
    gradients, not tracing / scripting / compiling, float32 2-D inputs on the weights'
    device (``decoder.net[0]``). Both decoder kinds ask it."""
    if torch.is_grad_enabled() and (any(t.requires_grad for t in inputs)
                                    or any(p.requires_grad for p in decoder.parameters())):
        return False
    if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling():
        return False
    net = decoder.net
    assert isinstance(net, nn.Sequential)
    w = net[0].weight
    return all(t.dtype == torch.float32 and t.device == w.device and t.ndim == 2
               for t in inputs) and w.dtype == torch.float32


def require_consumable(decoder: "Decoder", consumer: str) -> None:
    """Refuse a decoder that a consumer running both decoder kinds cannot run (the native
    decode kernels, op ``unibtf::decode_basis``, and the ONNX, GLSL / package and Mitsuba
    exports): the concatenating MLP only with the stereographic inputs; the basis decoder
    with every direction encoding (each consumer computes `direction_features` itself,
    docs/method.md "Direction features")."""
    if getattr(decoder, "kind", "mlp") == "basis":
        return
    require_stereographic(decoder, consumer, basis=True)


def require_stereographic(decoder: "Decoder", consumer: str, basis: bool = False) -> None:
    """Refuse a decoder whose directions enter otherwise than as s(light), s(view), naming
    the encoding, and a decoder of another kind than the concatenating MLP
    (`unibtf.model.basis_decoder`) unless ``basis`` (the consumer runs the basis kind too:
    the native decode kernels, op ``unibtf::decode_basis``, and the ONNX, GLSL / package
    and Mitsuba exports; the native training pass does not): ``consumer`` (the native
    kernels, an exporter, a plugin) would feed it the wrong inputs."""
    kind = getattr(decoder, "kind", "mlp")
    if kind != "mlp" and not (basis and kind == "basis"):
        raise UnibtfError(
            f"{consumer} takes only the concatenating 'mlp' decoder; this model's decoder "
            f"is the {decoder.kind!r} kind (CodecConfig.decoder_kind): decode it with "
            f"UniversalCodec.decode (the torch path)")
    enc = getattr(decoder, "direction_encoding", "stereographic")
    if enc != "stereographic":
        raise UnibtfError(
            f"{consumer} takes only the 'stereographic' direction encoding (s(light), "
            f"s(view)); this model's decoder uses {enc!r} (L = {decoder.direction_frequencies}): "
            f"decode it with UniversalCodec.decode (the torch path)")

PAD_TO = 16
"""Hidden widths are padded to a multiple of this in the fast path."""

FAST_CHUNK = 4096
"""Rows per chunk of the fast path (measured best at 1 and 2 threads among 256..16,384:
`benchmarks/bench_decoder.py --sweep`)."""


NATIVE_CHUNK = 512
"""Rows per chunk of the native path, in each thread (a chunk's activations, 512 x 112
floats, stay in one core's L2; measured among 192..4,096: `benchmarks/bench_decoder.py
--sweep`)."""

NATIVE_MIN_ROWS_PER_THREAD = 2048
"""Below this many rows per thread the native path decodes in the calling thread only."""


def _padded(n: int) -> int:
    return -(-n // PAD_TO) * PAD_TO


_linear_relu = getattr(torch.ops.mkldnn, "_linear_pointwise", None) \
    if torch.backends.mkldnn.is_available() else None


def _relu_linear_allocates(device: torch.device) -> bool:
    """Whether `_relu_linear` returns new tensors on ``device`` (oneDNN; ``out`` unused)."""
    return _linear_relu is not None and device.type == "cpu"


def _relu_linear(h: torch.Tensor, layer: tuple[torch.Tensor, ...],
                 out: torch.Tensor | None) -> torch.Tensor:
    """ReLU(h @ W^T + b) for a padded hidden layer (W^T, b, W) of `_fast_weights`.

    On the CPU through oneDNN's linear with the bias and ReLU fused in its epilogue
    (measured 8-10 % faster than ``addmm`` + ``relu_`` on [1024, 112] @ [112, 112]: one
    pass over the output instead of two); it returns a new tensor. Elsewhere, or
    without oneDNN, ``addmm`` into ``out`` + in-place ReLU."""
    wt, b, w = layer
    if _linear_relu is not None and _relu_linear_allocates(h.device):
        return _linear_relu(h, w, b, "relu", [], "")
    return torch.addmm(b, h, wt, out=out).relu_()


def _nan_where_inputs_are(out: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
    """``out`` [N, c] with NaN in every row where an input [N, *] has a NaN, as the
    reference gives: oneDNN's fused ReLU maps NaN to 0 (the native kernels' ReLU and
    ``relu_`` keep it). One sum per input finds that there is none (measured < 1 % of
    the decode: `benchmarks/bench_decoder.py`); only then are the rows looked for."""
    if not _relu_linear_allocates(out.device) or \
            not any(bool(torch.isnan(t.sum())) for t in inputs if t.numel()):
        return out
    bad = torch.zeros(out.shape[0], dtype=torch.bool, device=out.device)
    for t in inputs:
        bad |= torch.isnan(t).flatten(1).any(dim=1)
    out[bad] = float("nan")
    return out


def hidden_buffers(hidden: list[tuple[torch.Tensor, ...]], rows: int,
                   device: torch.device) -> list[torch.Tensor | None]:
    """Per padded hidden layer a preallocated [rows, h'] output for `relu_layers`, or None
    where oneDNN returns new tensors instead."""
    if _relu_linear_allocates(device):
        return [None] * len(hidden)
    return [torch.empty((rows, layer[0].shape[1]), dtype=torch.float32, device=device)
            for layer in hidden]


def relu_layers(x: torch.Tensor, hidden: list[tuple[torch.Tensor, ...]],
                buffers: list[torch.Tensor | None]) -> list[torch.Tensor]:
    """The outputs of the padded hidden layers (ReLU after each) on ``x`` [c, in]; the
    buffers (`hidden_buffers`) are used for their first c rows."""
    c = x.shape[0]
    outs = []
    for layer, buf in zip(hidden, buffers):
        x = _relu_linear(x, layer, None if buf is None else buf[:c])
        outs.append(x)
    return outs


class Decoder(nn.Module):
    """Latent [k] + light and view directions -> preprocessed RGB [3]: ``layers`` ReLU
    layers of ``hidden`` units (``nn.Sequential`` reference; fast paths beside it)."""

    kind = "mlp"

    def __init__(self, latent_size: int = 32, hidden: int = 106, layers: int = 4,
                 direction_encoding: str = "stereographic", direction_frequencies: int = 4):
        super().__init__()
        if direction_encoding not in DIRECTION_ENCODINGS:
            raise UnibtfError(f"unknown direction encoding {direction_encoding!r}; choose one "
                              f"of {sorted(DIRECTION_ENCODINGS)}")
        self.latent_size = latent_size
        self.direction_encoding = direction_encoding
        self.direction_frequencies = int(direction_frequencies)
        self.direction_width = direction_feature_count(direction_encoding,
                                                       direction_frequencies)
        dims = [latent_size + self.direction_width] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:]):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(dims[-1], 3))
        self.net = nn.Sequential(*mods)
        self._fast_cache: tuple | None = None  # (parameter snapshot, padded weights)
        self._native_cache: tuple | None = None  # (those padded weights, width, kernel weights)

    def __getstate__(self):
        """Copies and pickles leave the weight caches behind (the native one refers to the
        padded tensors); they are rebuilt on first use."""
        state = dict(super().__getstate__())
        state["_fast_cache"] = state["_native_cache"] = None
        return state

    def forward(self, latents: torch.Tensor, light_s: torch.Tensor,
                view_s: torch.Tensor) -> torch.Tensor:
        """Latents [N, k], light_s / view_s [N, 2] stereographic -> preprocessed RGB [N, 3]."""
        if self._fast_path_applies(latents, light_s, view_s):
            return self._forward_fast(latents, light_s, view_s)
        return self._forward_reference(latents, light_s, view_s)

    def _forward_reference(self, latents: torch.Tensor, light_s: torch.Tensor,
                           view_s: torch.Tensor) -> torch.Tensor:
        """The plain definition (what the fast path is tested against)."""
        if self.direction_encoding == "stereographic":
            return self.net(torch.cat([latents, light_s, view_s], dim=-1))
        return self.net(torch.cat([latents, self.direction_features(light_s, view_s)], dim=-1))

    def direction_features(self, light_s: torch.Tensor, view_s: torch.Tensor) -> torch.Tensor:
        """[..., 2] stereographic light and view -> [..., F] this decoder's direction inputs
        (`direction_features` under its encoding)."""
        return direction_features(light_s, view_s, self.direction_encoding,
                                  self.direction_frequencies)

    # ------------------------------------------------------------- fast path
    def _fast_path_applies(self, *inputs: torch.Tensor) -> bool:
        return fast_path_applies(self, *inputs)

    def _fast_weights(self, cached: bool = True) -> list[tuple[torch.Tensor, ...]]:
        """Per hidden layer (W^T zero-padded to [in', out'], bias padded to [out'], the
        same W as [out', in']); for the output layer (W [3, in'], bias [3, 1]): it runs as
        W @ h^T, since a GEMM with 3 output columns is 4x slower than one with 3 output
        rows.

        Cached (``cached=True``) against a snapshot of the parameters' *values*
        (`snapshot_matches`)."""
        layers = self.linear_layers()
        params = [p for l in layers for p in (l.weight, l.bias)]
        if cached and self._fast_cache is not None:
            snapshot, weights = self._fast_cache
            if snapshot_matches(snapshot, params):
                return weights
        out: list[tuple[torch.Tensor, ...]] = []
        with torch.no_grad():
            for i, layer in enumerate(layers):
                o, k = layer.weight.shape
                kp = k if i == 0 else _padded(k)  # the first input is [z, directions]
                if i == len(layers) - 1:  # RGB out: [3, in'] and a bias column [3, 1]
                    w = layer.weight.new_zeros((o, kp))
                    w[:, :k] = layer.weight.detach()
                    out.append((w, layer.bias.detach().clone()[:, None]))
                    continue
                wt = layer.weight.new_zeros((kp, _padded(o)))
                wt[:k, :o] = layer.weight.detach().T
                b = layer.bias.new_zeros(_padded(o))
                b[:o] = layer.bias.detach()
                out.append((wt, b, wt.T.contiguous()))
        if cached:
            self._fast_cache = (parameter_snapshot(params), out)
        return out

    def native_layers(self, weights: list[tuple[torch.Tensor, ...]]
                      ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]]:
        """The padded layers ``weights`` (`_fast_weights`) as the native kernels read them:
        per layer (W^T [in', out'], bias [out'], W [out', in'], real input width). Hidden
        layers share the padded tensors (the kernels read only their real input rows);
        the 3-wide output layer becomes W^T [in', 16] and a bias [16] with zeros beyond
        its 3 columns, its W the [3, in'] of `_fast_weights`."""
        lin = self.linear_layers()
        layers = [(wt, b, w, lin[i].in_features) for i, (wt, b, w) in enumerate(weights[:-1])]
        w, b = weights[-1]  # [3, in'], [3, 1]
        o = w.shape[0]
        wt_out = w.new_zeros((w.shape[1], _padded(o)))
        wt_out[:, :o] = w.T
        b_out = b.new_zeros(wt_out.shape[1])
        b_out[:o] = b[:, 0]
        layers.append((wt_out, b_out, w, lin[-1].in_features))
        return layers

    def _native_weights(self) -> DecoderKernelWeights:
        """`native_layers` of the cached padded weights (`_fast_weights`, same cache) as
        the native decoder reads them (which take s(light), s(view) only)."""
        require_stereographic(self, "the native decoder kernels")
        weights = self._fast_weights()
        kernels = native_kernels()
        width = kernels.vector_width if kernels is not None else None
        if self._native_cache is not None and self._native_cache[0] is weights \
                and self._native_cache[1] == width:
            return self._native_cache[2]
        layers = [(wt, b, kin) for wt, b, _, kin in self.native_layers(weights)]
        outputs = weights[-1][0].shape[0]
        native = DecoderKernelWeights.from_layers(layers, self.latent_size, outputs, width)
        self._native_cache = (weights, width, native)
        return native

    def _forward_fast(self, latents: torch.Tensor, light_s: torch.Tensor,
                      view_s: torch.Tensor, chunk: int | None = None,
                      workers: int | None = None, native: bool | None = None) -> torch.Tensor:
        """Inference only; same values as `_forward_reference` to float rounding.

        ``native`` None (default) takes the native kernels where they load (CPU) and the
        decoder's encoding is the stereographic one, False the torch path, True requires
        them (RuntimeError where unavailable, UnibtfError for another encoding).

        Native: ``workers`` (default: torch's intra-op thread count) contiguous row parts,
        each on one of the OpenMP runtime's threads (Python threads where the kernels were
        built without OpenMP), ``chunk`` (default `NATIVE_CHUNK`) rows at a time.

        Torch: ``workers`` > 1 (CPU) splits the rows into that many contiguous parts run by
        as many Python threads with single-threaded kernels (`row_threads`). The default,
        1, lets torch's intra-op threads parallelise each chunk's kernels instead: with
        oneDNN's fused linear + ReLU and 4,096-row chunks that measured 0.80 of the
        2-thread roofline against 0.71-0.72 split over Python threads (whose
        single-threaded kernels compete with the OpenMP workers still spinning after the
        caller's last parallel region); ``benchmarks/bench_decoder.py --sweep``."""
        n = latents.shape[0]
        out = torch.empty((n, 3), dtype=torch.float32, device=latents.device)  # [N, 3]
        if native and self.direction_encoding != "stereographic":
            require_stereographic(self, "the native decoder kernels")
        kernels = native_kernels() if native is not False and latents.device.type == "cpu" \
            and self.direction_encoding == "stereographic" \
            and (native or len(self.linear_layers()) <= MAX_LAYERS) else None
        if native and kernels is None:
            raise RuntimeError(f"native decoder kernels unavailable: "
                               f"{native_unavailable_reason() or 'not a CPU tensor'}")
        if kernels is not None:
            self._forward_native(kernels, latents, light_s, view_s, out,
                                 int(chunk or NATIVE_CHUNK), workers)
            return out
        chunk = int(chunk or FAST_CHUNK)
        workers = 1 if workers is None else int(workers)
        if latents.device.type != "cpu" or workers <= 1 or n < 2 * workers * chunk:
            self._fast_rows(latents, light_s, view_s, out, chunk)
            return _nan_where_inputs_are(out, latents, light_s, view_s)
        weights = self._fast_weights()  # built once, before the threads share it
        run_row_parts(lambda a, b: self._fast_rows(latents[a:b], light_s[a:b], view_s[a:b],
                                                   out[a:b], chunk, weights),
                      split_bounds(n, workers))
        return _nan_where_inputs_are(out, latents, light_s, view_s)

    def _forward_native(self, kernels: NativeKernels, latents: torch.Tensor,
                        light_s: torch.Tensor, view_s: torch.Tensor, out: torch.Tensor,
                        chunk: int, workers: int | None) -> None:
        """Decode into ``out`` with the C kernel: one contiguous row part per worker, on
        the OpenMP runtime's threads (or Python threads where it was built without)."""
        weights = self._native_weights()  # built once, before the threads share it
        n = latents.shape[0]
        workers = torch.get_num_threads() if workers is None else max(1, int(workers))
        parts = max(1, min(workers, n // NATIVE_MIN_ROWS_PER_THREAD))
        if kernels.openmp:
            kernels.decode(weights, latents, light_s, view_s, out, chunk, threads=parts)
            return
        # Python threads, each running the kernels in its own thread (the GIL released)
        run_parts_in_pool(lambda a, b: kernels.decode(weights, latents[a:b], light_s[a:b],
                                                      view_s[a:b], out[a:b], chunk),
                          split_bounds(n, parts))

    def _fast_rows(self, latents: torch.Tensor, light_s: torch.Tensor, view_s: torch.Tensor,
                   out: torch.Tensor, chunk: int, weights=None) -> None:
        """Decode rows into ``out`` [N, 3], ``chunk`` rows at a time, in this thread."""
        weights = weights or self._fast_weights()
        n, k = latents.shape
        dev = latents.device
        rows = min(chunk, max(1, n))
        plain = self.direction_encoding == "stereographic"
        x = torch.empty((rows, k + self.direction_width), dtype=torch.float32,
                        device=dev)  # [c, k + F]
        bufs = hidden_buffers(weights[:-1], rows, dev)  # [c, hidden'] or None
        rgb_t = torch.empty((3, rows), dtype=torch.float32, device=dev)  # [3, c]
        for s in range(0, n, rows):
            e = min(n, s + rows)
            xi = x[:e - s]
            xi[:, :k].copy_(latents[s:e])
            if plain:
                xi[:, k:k + 2].copy_(light_s[s:e])
                xi[:, k + 2:].copy_(view_s[s:e])
            else:
                xi[:, k:].copy_(self.direction_features(light_s[s:e], view_s[s:e]))
            h = relu_layers(xi, weights[:-1], bufs)[-1]
            w, b = weights[-1]
            ot = rgb_t[:, :e - s]
            torch.addmm(b, w, h.T, out=ot)
            out[s:e].copy_(ot.T)

    def linear_layers(self) -> list[nn.Linear]:
        """The Linear layers in order (ReLU after every one but the last)."""
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def macs_per_eval(self) -> int:
        """Multiply-accumulates of one evaluation (FLOPs = 2 x this)."""
        return sum(l.in_features * l.out_features for l in self.linear_layers())
