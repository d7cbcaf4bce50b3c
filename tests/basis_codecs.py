"""A small random basis codec for the consumers' parity tests (exports, Mitsuba plugin):
importable from every test folder (tests/ is on sys.path through its conftest.py)."""

from __future__ import annotations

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


def reference_decode(codec: unibtf.UniversalCodec, latents, light, view):
    """Linear RGB (N, 3) float32 of the torch definition (`_forward_reference`, then the
    inverse preprocessing) at latents (N, k) and unit light / view (N, 3): what the
    consumers' parity tests compare against, whichever fast path `UniversalCodec.decode`
    takes."""
    with torch.no_grad():
        z = torch.as_tensor(latents, dtype=torch.float32)
        ls, vs = (unibtf.stereographic(torch.as_tensor(d, dtype=torch.float32))
                  for d in (light, view))
        return codec.postprocess(codec.decoder._forward_reference(z, ls, vs)).numpy()
