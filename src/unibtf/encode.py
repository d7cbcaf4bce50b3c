"""Whole materials to latent maps and back, streaming: `encode_btf`, `decode_latents`.

Encoding (docs/method.md, Encoding cheaply): the angular MLP depends only on
the directions, so `encode_btf` evaluates it once per material (one pass over the
pairs the encoder sees), then streams texels through pooling and the encoder head in
chunks: peak memory depends on the chunk size, never on H x W.

Three paths, chosen by `encode_material` (the CLI's entry) and recorded in its report:

- ``full``: every measured pair of every texel (`encode_btf`).
- ``compressed``: the input is a factorisation whose factors live in the model's input
  space, ``log(x + eps) = U @ SxV^T`` per channel with the model's eps. Pooling is
  linear in the preprocessed values ``y = (log(x + eps) - mu) / sigma``, so with
  ``A = angular weights [n, 3, m]`` the features of texel b, channel c are
  ``(SxV_c[b] @ P_c - mu * mean_i A[i, c, :]) / sigma`` with ``P_c = U_c^T A[:, c, :] / n``
  (``[nc, m]``) projected once per material: O(nc x m) per texel instead of O(n x m)
  (`encode_log_factors`).
- ``subset``: factors that do not fit (linear-RGB DFMF colour model 0; colour model 11,
  whose log-RGB is not linear in the factors; a different eps) take the paper's fast
  path (Fig. 7): the encoder sees a fixed random ~10% of the pairs.

Decoding: `decode_latents` (an image at one (light, view) pair or per-pixel directions),
`decode_abrdf` (one latent -> its ABRDF at every pair of a sampling) and
`decode_at_pairs` (many latents x many pairs, preprocessed, with the decoder's first
layer split into a latent part and a direction part, each computed once).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from .btf import Btf, LogFactors
from .errors import ParameterError, UnibtfError
from .model.codec import load_codec  # re-exported: the one loader of a codec by path or k
from .preprocess import check_values
from .sampling import Sampling, stereographic

__all__ = ["encode_btf", "decode_latents", "decode_abrdf", "decode_at_pairs", "LogFactors",
           "encode_log_factors", "encode_material", "EncodeReport", "log_factors_of",
           "default_chunk_texels", "SUBSET_FRACTION", "encode_file", "decode_file",
           "load_codec", "adapted_model_path", "codec_for_latents"]

SUBSET_FRACTION = 0.10
"""Fraction of pairs the fast path gives the encoder (paper, Fig. 7: converged by 10%)."""


def _progress(iterable, total, desc, enabled, unit="chunk"):
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit)


def default_chunk_texels(n_pairs: int, budget_bytes: int = 64 << 20) -> int:
    """Texels per chunk so that one chunk's float32 values stay near ``budget_bytes``."""
    return int(max(16, min(16384, budget_bytes // max(1, n_pairs * 3 * 4))))


@torch.inference_mode()
def encode_btf(codec, btf: Btf, chunk_texels: int | None = None, pairs=None,
               progress: bool = False, clamp_negative: bool = True) -> np.ndarray:
    """Encode every texel of ``btf`` -> ``(H, W, k)`` float32 latent maps.

    ``pairs``: optional pair indices (a subset of the sampling) the encoder sees, e.g.
    a random 10% for the paper's fast path (Fig. 7). ``chunk_texels`` defaults to a
    size that keeps one chunk's values near 64 MiB. The angular weights are computed
    once, for the pairs used, and shared by every chunk.
    """
    sampling = btf.sampling
    idx, light, view = sampling.directions_at(pairs, btf.name or "the BTF")
    if chunk_texels is None:
        chunk_texels = default_chunk_texels(len(sampling))
    device = codec.device
    weights = codec.angular_weights(codec.direction_inputs(light, view, device))  # [n, 3, m]
    total_texels = btf.height * btf.width
    out = np.empty((total_texels, codec.latent_size), dtype=np.float32)  # [H*W, k]
    starts = range(0, total_texels, chunk_texels)
    for start in _progress(starts, len(starts), f"encode {btf.name or 'btf'}", progress):
        flat = np.arange(start, min(total_texels, start + chunk_texels), dtype=np.int64)
        vals = btf.read_flat(flat, idx)  # [B, n, 3]; a factorised file reads only idx
        v = torch.tensor(vals, dtype=torch.float32, device=device)  # own copy: log in place
        v = check_values(v, f"texels {flat[0]}..{flat[-1]} of {btf.name or 'the BTF'}",
                         clamp_negative=clamp_negative)
        z = codec.encode_linear(v, weights)  # [B, k]
        out[flat[0]:flat[-1] + 1] = z.cpu().numpy()
    return out.reshape(btf.height, btf.width, codec.latent_size)


# ----------------------------------------------------------- compressed domain
def log_factors_of(btf) -> LogFactors | None:
    """The log-domain factors of a factorised BTF (its ``log_factors()``, a `LogFactors`),
    or None when it has none.

    UBO2014 files (`unibtf.formats.ubo2014.Ubo2014Btf.log_factors`) qualify when their
    stored channels are ``log(x + eps)`` of linear RGB; any other BTF may offer a
    ``log_factors()`` method.
    """
    fn = getattr(btf, "log_factors", None)
    return fn() if callable(fn) else None


def _pools(codec) -> bool:
    """Whether the codec's encoder is the pooling one (the compressed-domain path's)."""
    return getattr(codec.config, "encoder_kind", "pooling") == "pooling"


def _is_factorised(btf) -> bool:
    return bool(getattr(btf, "factorised", False)) or log_factors_of(btf) is not None


@torch.inference_mode()
def encode_log_factors(codec, factors: LogFactors, chunk_texels: int = 16384,
                       progress: bool = False) -> np.ndarray:
    """Encode straight from log-domain factors -> ``(H, W, k)`` latent maps.

    Requires ``factors.eps`` to equal the model's eps (otherwise the factors are not in
    the model's input space: use the subset path). Cost per texel: O(nc x m).
    """
    pre = codec.preprocessing
    if not _pools(codec):
        raise UnibtfError(f"{factors.name or 'factors'}: the compressed-domain encoding runs "
                          "the pooling encoder; this model's is the projection encoder: "
                          "encode from the pairs (mode full or subset)")
    if not np.isclose(factors.eps, pre.eps, rtol=1e-6, atol=0.0):
        raise UnibtfError(
            f"{factors.name or 'factors'}: stored as log(x + {factors.eps:g}) but the model "
            f"uses log(x + {pre.eps:g}); encode from a subset of pairs instead")
    device = codec.device
    head = codec.pooling_networks()[1]
    s = factors.sampling
    n = len(s)
    weights = codec.angular_weights(codec.direction_inputs(s.light, s.view, device))  # [n,3,m]
    w64 = weights.to(torch.float64)
    proj = [torch.as_tensor(np.asarray(factors.U[c], dtype=np.float64), device=device).T
            @ w64[:, c, :] / n for c in range(3)]  # 3 x [nc_c, m]
    mean_w = w64.mean(dim=0)  # [3, m]
    total = factors.height * factors.width
    out = np.empty((total, codec.latent_size), dtype=np.float32)
    m = weights.shape[2]
    starts = range(0, total, chunk_texels)
    for start in _progress(starts, len(starts), f"encode {factors.name or 'factors'} "
                           "(compressed domain)", progress):
        stop = min(total, start + chunk_texels)
        feats = torch.empty((stop - start, 3, m), dtype=torch.float64, device=device)
        for c in range(3):
            rows = factors.rows(np.arange(start, stop))
            sxv = torch.as_tensor(np.asarray(factors.SxV[c][rows], dtype=np.float64),
                                  device=device)  # [B, nc_c]
            feats[:, c, :] = (sxv @ proj[c] - pre.mu * mean_w[c]) / pre.sigma
        out[start:stop] = head(feats.to(torch.float32)).cpu().numpy()
    return out.reshape(factors.height, factors.width, codec.latent_size)


@dataclass
class EncodeReport:
    """How `encode_material` encoded a material."""

    path: str
    """``full``, ``compressed`` or ``subset``."""
    pairs_used: int
    """Pairs the encoder saw per texel (for ``compressed``: all, through the factors)."""
    pairs_total: int
    seconds: float
    reason: str
    subset_seed: int | None = None
    refine: dict | None = None
    """`unibtf.refine.RefineReport.to_dict` when the latents were refined."""
    adapt: dict | None = None
    """`unibtf.adapt.AdaptReport.to_dict` when the codec was adapted to the material."""

    def to_dict(self) -> dict:
        """The report as a JSON-ready dict."""
        return dict(self.__dict__)


def _subset_pairs(btf: Btf, mode: str, subset_fraction: float, seed: int) -> np.ndarray | None:
    """The subset path's seeded random pair indices where ``mode`` takes it (``subset``, or
    ``auto`` on a factorised file: the paper's fast path), else None."""
    if not (mode == "subset" or (mode == "auto" and _is_factorised(btf))):
        return None
    if not 0.0 < subset_fraction <= 1.0:
        raise UnibtfError(f"subset fraction must be in (0, 1], got {subset_fraction}")
    return btf.sampling.random_subset_indices(fraction=subset_fraction, rng=seed)


def encode_material(codec, btf: Btf, mode: str = "auto", subset_fraction: float = SUBSET_FRACTION,
                    seed: int = 0, chunk_texels: int | None = None, progress: bool = False
                    ) -> tuple[np.ndarray, EncodeReport]:
    """Encode a whole material, choosing the path (module docstring) -> (latents, report).

    ``mode``: ``auto`` (compressed where the factors fit, subset for other factorised
    files, full otherwise), or force ``full``, ``subset`` or ``compressed``.
    """
    if mode not in ("auto", "full", "subset", "compressed"):
        raise UnibtfError(f"unknown encode mode {mode!r}; choose auto, full, subset or compressed")
    n = len(btf.sampling)
    factors = log_factors_of(btf)
    fits = factors is not None and np.isclose(factors.eps, codec.preprocessing.eps,
                                              rtol=1e-6) and _pools(codec)
    t0 = time.perf_counter()
    if mode == "compressed" or (mode == "auto" and fits):
        if factors is None:
            raise ParameterError("mode", f"{btf.name or 'the BTF'} has no log-domain factors; "
                                 f"use {ParameterError.NAME} full or subset")
        lat = encode_log_factors(codec, factors, progress=progress)
        reason = f"log-domain factors with the model's eps ({factors.eps:g})"
        return lat, EncodeReport("compressed", n, n, time.perf_counter() - t0, reason)
    idx = _subset_pairs(btf, mode, subset_fraction, seed)
    if idx is not None:
        lat = encode_btf(codec, btf, chunk_texels=chunk_texels, pairs=idx, progress=progress)
        reason = ("factors not in the model's input space: the paper's fast path"
                  if mode == "auto" else "requested")
        return lat, EncodeReport("subset", len(idx), n, time.perf_counter() - t0, reason, seed)
    lat = encode_btf(codec, btf, chunk_texels=chunk_texels, progress=progress)
    return lat, EncodeReport("full", n, n, time.perf_counter() - t0,
                             "requested" if mode == "full" else "measured values")


# -------------------------------------------------------------------- decoding
@torch.inference_mode()
def decode_at_pairs(decoder, latents, light_s, view_s, rows_per_step: int = 1 << 17):
    """Every latent at every pair, preprocessed: ``[N, k] x [n, 2] x [n, 2] -> [N, n, 3]``.

    Works for any `unibtf.model.decoder.Decoder`. The first layer's latent part
    (``z W_z^T``, once per texel) and direction part (``d W_d^T + b``, once per pair) are
    computed separately and summed, so no ``[N * n, k + 4]`` input is ever built. A
    `unibtf.model.basis_decoder.BasisDecoder` computes its basis once for the n pairs and
    decodes a chunk of texels with one GEMM. Torch tensors in and out.
    """
    n = light_s.shape[0]
    step = max(1, rows_per_step // max(1, n))
    out = torch.empty((latents.shape[0], n, 3), dtype=torch.float32, device=latents.device)
    if getattr(decoder, "kind", "mlp") == "basis":
        h0, weights = decoder.pair_weights(light_s, view_s)
        for s in range(0, latents.shape[0], step):
            c = decoder.coefficients_of(latents[s:s + step])
            out[s:s + step] = h0[None] + (c @ weights).view(c.shape[0], n, 3)
        return out
    layers = decoder.linear_layers()
    first = layers[0]
    k = latents.shape[1]
    wz, wd = first.weight[:, :k], first.weight[:, k:]  # [h, k], [h, F]
    dirs = decoder.direction_features(light_s, view_s).to(wd.dtype)  # [n, F]
    dpart = dirs @ wd.T + first.bias  # [n, h]
    for s in range(0, latents.shape[0], step):
        z = latents[s:s + step]
        h = torch.relu((z @ wz.T)[:, None, :] + dpart[None])  # [b, n, h]
        h = h.reshape(-1, h.shape[-1])
        for layer in layers[1:-1]:
            h = torch.relu(layer(h))
        out[s:s + step] = layers[-1](h).reshape(z.shape[0], n, 3)
    return out


def _reference_decode_at_pairs(decoder, latents, light_s, view_s):
    """Plain per-texel loop over the decoder's own forward (the test reference)."""
    n = light_s.shape[0]
    return torch.stack([decoder(z.expand(n, -1), light_s, view_s) for z in latents])


@torch.inference_mode()
def decode_abrdf(codec, latent, sampling: Sampling) -> np.ndarray:
    """One latent vector ``(k,)`` -> its ABRDF ``(n, 3)`` linear RGB at every pair."""
    z = torch.as_tensor(np.asarray(latent, dtype=np.float32)).reshape(1, -1).to(codec.device)
    if z.shape[1] != codec.latent_size:
        raise UnibtfError(f"latent has {z.shape[1]} values, the model expects {codec.latent_size}")
    ls = torch.as_tensor(stereographic(sampling.light), dtype=torch.float32, device=codec.device)
    vs = torch.as_tensor(stereographic(sampling.view), dtype=torch.float32, device=codec.device)
    y = decode_at_pairs(codec.decoder, z, ls, vs)[0]  # [n, 3]
    return codec.postprocess(y).cpu().numpy()


@torch.inference_mode()
def decode_latents(codec, latents: np.ndarray, light, view, chunk: int = 65536) -> np.ndarray:
    """Decode ``(H, W, k)`` latent maps -> ``(H, W, 3)`` linear RGB.

    ``light``/``view``: one unit vector ``(3,)`` each for the whole map, or per-pixel
    ``(H, W, 3)`` arrays.
    """
    latents = np.asarray(latents, dtype=np.float32)
    if latents.ndim != 3 or latents.shape[2] != codec.latent_size:
        raise UnibtfError(f"latent maps must be (H, W, {codec.latent_size}), got {latents.shape}")
    h, w, k = latents.shape
    light = np.broadcast_to(np.asarray(light, dtype=np.float32), (h, w, 3)).reshape(-1, 3)
    view = np.broadcast_to(np.asarray(view, dtype=np.float32), (h, w, 3)).reshape(-1, 3)
    rgb = codec.decode(latents.reshape(-1, k), np.ascontiguousarray(light),
                       np.ascontiguousarray(view), chunk=chunk)
    return rgb.reshape(h, w, 3)


# ------------------------------------------------------------- file level (CLI)
def _adapt_file(codec, btf: Btf, latent_size: int, mode: str, subset_fraction: float, seed: int,
                chunk_texels, progress: bool, reads_layers: int = 1):
    """`encode_file`'s ``adapt``: the codec adapted to ``btf`` (`unibtf.adapt`) from the
    pairs `encode_material` would give the encoder (every pair, or the subset path's)
    -> (adapted codec, latents, `EncodeReport` with ``adapt``)."""
    from .adapt import adapt_material

    if mode not in ("auto", "full", "subset"):
        raise ParameterError("mode", f"adapting reads the material's values: "
                             f"{ParameterError.NAME} must be auto, full or subset, got {mode!r}")
    n = len(btf.sampling)
    pairs = _subset_pairs(btf, mode, subset_fraction, seed)
    adapted, latents, done = adapt_material(codec, btf, latent_size, pairs, chunk_texels,
                                            progress, reads_layers=reads_layers)
    report = EncodeReport("full" if pairs is None else "subset",
                          n if pairs is None else len(pairs), n, done.seconds,
                          "adapted to the material (--adapt)", None if pairs is None else seed)
    report.adapt = done.to_dict()
    return adapted, latents, report


def adapted_model_path(output):
    """Where `encode_file` with ``adapt`` writes the material's adapted codec: beside the
    latent maps, ``NAME.model.safetensors`` (and its ``.json``) for ``NAME.exr``: a Path."""
    from pathlib import Path

    output = Path(output)
    return output.with_name(output.stem + ".model.safetensors")


def codec_for_latents(latents_path, meta: dict, model=None, latent_size: int | None = None):
    """The codec that decodes a latent-map file: ``model`` when given (not None or
    ``"default"``); else the model its metadata names (an adapted codec beside the file,
    `adapted_model_path`; another at its recorded path); else the shipped codec of
    ``latent_size`` (default: the maps' k from ``meta``)."""
    from pathlib import Path

    if model is not None and str(model) != "default":
        return load_codec(model)
    named = meta.get("model")
    if named:
        beside = [Path(latents_path).parent / Path(str(named)).name] if meta.get("adapted") else []
        for candidate in (*beside, Path(str(named))):
            if candidate.is_file():
                return load_codec(candidate)
        if meta.get("adapted"):
            raise UnibtfError(f"{latents_path}: its latents were adapted to the material and "
                              f"need their model {Path(str(named)).name}, which is not beside "
                              f"them (pass --model)")
    return load_codec(None, int(latent_size or meta.get("latent_size") or 32))


def encode_file(btf_path, output, model=None, latent_size: int = 32, mode: str = "auto",
                subset_fraction: float = SUBSET_FRACTION, seed: int = 0,
                chunk_texels: int | None = None, progress: bool = False, refine=None,
                adapt: int | None = None, adapt_layers: int = 1):
    """Open ``btf_path``, encode it (`encode_material`), optionally adapt the codec to the
    material at ``adapt`` floats per texel (`unibtf.adapt`, its output layer reading the
    last ``adapt_layers`` hidden layers; the adapted codec is written
    to `adapted_model_path`), optionally refine the latents against the material's values
    (``refine``: a `unibtf.refine.RefineConfig`), write the latent maps to ``output`` with
    their metadata; atomic. Returns (output path, `EncodeReport`); the adaptation's and the
    refinement's reports are ``report.adapt`` and ``report.refine``."""
    from pathlib import Path

    from .formats import open as open_btf
    from .latent_io import LATENT_SUFFIXES, write_latents

    output = Path(output)
    if output.suffix.lower() not in LATENT_SUFFIXES:
        raise UnibtfError(f"{output}: latent maps are written as {', '.join(LATENT_SUFFIXES)}")
    codec = load_codec(model, latent_size)
    with open_btf(btf_path) as btf:
        if adapt:
            codec, latents, report = _adapt_file(codec, btf, int(adapt), mode, subset_fraction,
                                                 seed, chunk_texels, progress, int(adapt_layers))
            codec.save(adapted_model_path(output))
            codec.source_path = adapted_model_path(output)
        else:
            latents, report = encode_material(codec, btf, mode=mode,
                                              subset_fraction=subset_fraction, seed=seed,
                                              chunk_texels=chunk_texels, progress=progress)
        if refine is not None and refine.steps > 0:
            from .refine import refine_latents

            latents, refined = refine_latents(codec, btf, latents, refine, progress=progress)
            report.refine = refined.to_dict()
        meta = {
            "source": str(btf_path),
            "material": btf.name,
            "model": (adapted_model_path(output).name if adapt
                      else str(getattr(codec, "source_path", model))),
            "adapted": bool(adapt),
            "latent_size": codec.latent_size,
            "height": btf.height,
            "width": btf.width,
            "sampling": btf.sampling.name,
            "sampling_fingerprint": btf.sampling.fingerprint(),
            "encode": report.to_dict(),
        }
    return write_latents(output, latents, meta), report


def _sampling_from(spec) -> Sampling:
    from pathlib import Path

    from .formats import open as open_btf

    if spec in ("rings81", "ubo2014"):
        return Sampling.by_name(spec)
    if Path(spec).exists():
        with open_btf(spec) as b:
            return b.sampling
    raise UnibtfError(f"unknown sampling {spec!r}: give rings81, ubo2014 or a BTF file")


def decode_file(latents_path, output, model=None, light_deg=(45.0, 0.0), view_deg=(0.0, 0.0),
                texel=None, sampling=None, exposure: float = 1.0):
    """Decode a latent-map file or a material package folder (its latents in any storage
    format, decoded by its own decoder unless ``model`` is given): an image at one
    (light, view) (``texel`` None) or the ABRDF of ``texel = (y, x)`` at every pair of
    ``sampling``. Returns (path, description)."""
    from pathlib import Path

    from .atomic import atomic_write_text
    from .latent_io import read_latents, write_rgb_image
    from .sampling import degrees_from_directions, directions_from_degrees

    if (Path(latents_path) / "package.json").is_file():  # a material package (unibtf export)
        from .package_io import load_material_package

        pkg = load_material_package(latents_path)
        source = pkg.manifest.get("source_btf") or {}
        lat, meta = pkg.latents, {"sampling": source.get("sampling")}
        codec = pkg.build_codec() if model is None else load_codec(model, lat.shape[2])
    else:
        lat, meta = read_latents(latents_path)
        codec = codec_for_latents(latents_path, meta, model, lat.shape[2])
    if codec.latent_size != lat.shape[2]:
        raise UnibtfError(f"{latents_path}: latent maps have k = {lat.shape[2]} but the model "
                          f"has k = {codec.latent_size}")
    output = Path(output)
    if texel is None:
        for name, d in (("light_deg", light_deg), ("view_deg", view_deg)):
            if len(d) != 2 or not 0.0 <= float(d[0]) <= 90.0:
                raise ParameterError(name, f"{ParameterError.NAME} takes THETA PHI in degrees "
                                           f"with 0 <= theta <= 90, got {list(d)}")
        light = directions_from_degrees(*map(float, light_deg))
        view = directions_from_degrees(*map(float, view_deg))
        rgb = decode_latents(codec, lat, light, view)
        write_rgb_image(output, rgb, exposure)
        return output, (f"a {lat.shape[0]} x {lat.shape[1]} image at light {list(light_deg)}, "
                        f"view {list(view_deg)} (degrees)")
    if len(texel) != 2:
        raise ParameterError("texel", f"{ParameterError.NAME} takes Y X, got {list(texel)}")
    y, x = int(texel[0]), int(texel[1])
    if not (0 <= y < lat.shape[0] and 0 <= x < lat.shape[1]):
        raise UnibtfError(f"texel ({y}, {x}) outside the {lat.shape[0]} x {lat.shape[1]} maps")
    spec = sampling or meta.get("sampling")
    if not spec:
        raise ParameterError("sampling", f"{latents_path} records no sampling; pass "
                                         f"{ParameterError.NAME}")
    s = _sampling_from(spec)
    abrdf = decode_abrdf(codec, lat[y, x], s)  # [n, 3]
    if output.suffix.lower() == ".npy":
        from .atomic import atomic_output

        with atomic_output(output) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, abrdf.astype(np.float32))
    elif output.suffix.lower() == ".csv":
        tl, pl = degrees_from_directions(s.light)
        tv, pv = degrees_from_directions(s.view)
        rows = ["theta_light_deg,phi_light_deg,theta_view_deg,phi_view_deg,r,g,b"]
        rows += [f"{a:.4f},{b:.4f},{c:.4f},{d:.4f},{e[0]:.6g},{e[1]:.6g},{e[2]:.6g}"
                 for a, b, c, d, e in zip(tl, pl, tv, pv, abrdf)]
        atomic_write_text(output, "\n".join(rows) + "\n")
    else:
        raise UnibtfError(f"{output}: an ABRDF is written as .npy or .csv")
    return output, f"the ABRDF of texel ({y}, {x}) at {len(s)} pairs of {s.name}"
