"""A small random basis codec for the consumers' parity tests (exports, Mitsuba plugin):
importable from every test folder (tests/ is on sys.path through its conftest.py)."""

from __future__ import annotations

import functools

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


@functools.cache
def shipped_k256_adapted(reads_layers: int) -> unibtf.UniversalCodec:
    """The codec `unibtf encode --adapt 32` makes of the shipped k = 256 (its output layer
    reading the last ``reads_layers`` hidden layers) for an 8 x 8-texel synthetic fabric:
    the half-encoded basis MLP of the shipped shape, 2 x 512 (reads_layers 2: layers 512 x
    40, 710 x 512, 99 x 710), M = 32. Once per process (about 10 s at 2 layers): do not
    modify it."""
    from unibtf import Sampling, synth
    from unibtf.adapt import adapt_material
    from unibtf.model.codec import load_default_codec

    material = synth.make_material("fabric", 12, texels=8, sampling=Sampling.rings81())
    return adapt_material(load_default_codec(256), material, 32, reads_layers=reads_layers)[0]


@functools.cache
def small_adapted_codec(latent_size: int, reads_layers: int = 2) -> unibtf.UniversalCodec:
    """`small_basis_codec` (2 x 24, k = 12, the half encoding at L = 2 and the projection
    encoder) adapted at ``latent_size`` = q to the 8 x 8-texel synthetic fabric, its output
    layer reading the last ``reads_layers`` hidden layers: at 2, the first hidden layer is
    carried as a rank-3 (q + 1) projection and its negation where 6 (q + 1) < 24 (q = 2:
    widths 24, 42), else by an identity block (q = 4: 24, 48). In milliseconds; cached: do
    not modify it."""
    from unibtf import Sampling, synth
    from unibtf.adapt import adapt_material

    universal = small_basis_codec(0, 12, 5, mu=-1.2, sigma=1.1, direction_encoding="half",
                                  direction_frequencies=2, encoder_kind="projection")
    material = synth.make_material("fabric", 12, texels=8, sampling=Sampling.rings81())
    return adapt_material(universal, material, latent_size, reads_layers=reads_layers)[0]
