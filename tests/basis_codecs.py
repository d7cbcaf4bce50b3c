"""A small random basis codec for the consumers' parity tests (exports, Mitsuba plugin):
importable from every test folder (tests/ is on sys.path through its conftest.py)."""

from __future__ import annotations

import numpy as np
import torch

import unibtf
from unibtf.model import model_preset
from unibtf.model.codec import CodecConfig


def small_basis_codec(basis_size: int, k: int, seed: int, mu: float, sigma: float,
                      **config) -> unibtf.UniversalCodec:
    """A 2 x 24 basis decoder of ``basis_size`` functions (0: M = k) with random weights
    seeded by ``seed`` and biases N(0, 0.3^2), so that its outputs vary, under the
    preprocessing (eps 1e-3, ``mu``, ``sigma``). ``config``: further `CodecConfig` fields
    (``direction_encoding``, ``direction_frequencies``, ``encoder_kind``, ...)."""
    base = model_preset("cpu", k)
    cfg = CodecConfig(**{**base.to_dict(), "decoder_hidden": 24, "decoder_layers": 2,
                         "angular_width": 16, "angular_hidden": 16, "encoder_hidden": 16,
                         "decoder_kind": "basis", "basis_size": basis_size, **config})
    torch.manual_seed(seed)
    codec = unibtf.UniversalCodec(cfg).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=mu, sigma=sigma)
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            layer.bias.normal_(0, 0.3)
    return codec


def encoded_basis_codec(encoding: str, frequencies: int, basis_size: int, k: int, seed: int,
                        mu: float, sigma: float) -> unibtf.UniversalCodec:
    """`small_basis_codec` whose decoder reads another direction encoding's features
    (``encoding`` at L = ``frequencies``), with the projection encoder: the codec of the
    consumers' parity tests of the "half" and "fourier" encodings."""
    return small_basis_codec(basis_size, k, seed, mu=mu, sigma=sigma,
                             direction_encoding=encoding, direction_frequencies=frequencies,
                             encoder_kind="projection")


def hemisphere(rng: np.random.Generator, n: int, lift: float) -> np.ndarray:
    """n random unit directions of the upper hemisphere, float32 [n, 3]: normal draws
    whose z is made |z| + ``lift`` (none at the horizon), normalised."""
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2]) + lift
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def reference_preprocessed(codec: unibtf.UniversalCodec, latents, light,
                           view) -> torch.Tensor:
    """The torch definition (`_forward_reference`) at latents (N, k) and unit light / view
    (N, 3), before the inverse preprocessing: (N, 3) float32, whichever fast path
    `UniversalCodec.decode_preprocessed` takes."""
    with torch.no_grad():
        z = torch.as_tensor(latents, dtype=torch.float32)
        ls, vs = (unibtf.stereographic(torch.as_tensor(d, dtype=torch.float32))
                  for d in (light, view))
        return codec.decoder._forward_reference(z, ls, vs)


def reference_decode(codec: unibtf.UniversalCodec, latents, light, view):
    """Linear RGB (N, 3) float32 of the torch definition (`reference_preprocessed`, then
    the inverse preprocessing) at latents (N, k) and unit light / view (N, 3): what the
    consumers' parity tests compare against, whichever fast path `UniversalCodec.decode`
    takes."""
    with torch.no_grad():
        return codec.postprocess(reference_preprocessed(codec, latents, light, view)).numpy()
