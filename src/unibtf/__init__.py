"""unibtf: one neural codec for all measured materials (BTFs).

One network, trained once on many materials, projects any texel's measurements (any
count, order and directions) to a short latent vector; a small decoder turns latent +
light + view into RGB. This module is the public API (docs/api.md); every name in
``__all__`` is a contract.
"""

from __future__ import annotations

import importlib

from .btf import ArrayBtf, Btf, BtfMetadata
from .errors import BtfFormatError, SamplingError, UnibtfError
from .formats import describe, open
from .preprocess import LogStandardize
from .sampling import Sampling, inverse_stereographic, stereographic

__version__ = "0.1.0"

# Heavier parts load on first use, so that `import unibtf` stays fast.
_LAZY = {
    "UniversalCodec": ("unibtf.model.codec", "UniversalCodec"),
    "CodecConfig": ("unibtf.model.codec", "CodecConfig"),
    "load_default_codec": ("unibtf.model.codec", "load_default_codec"),
    "encode_btf": ("unibtf.encode", "encode_btf"),
    "decode_latents": ("unibtf.encode", "decode_latents"),
    "write_container": ("unibtf.formats.container", "write_container"),
    "write_dfmf": ("unibtf.formats.dfmf_writer", "write_dfmf"),
    "convert_btf": ("unibtf.formats.convert", "convert_btf"),
    "read_latents": ("unibtf.latent_io", "read_latents"),
    "write_latents": ("unibtf.latent_io", "write_latents"),
}
_SUBMODULES = ("synth", "model", "train", "encode", "adapt", "latent", "render", "export",
               "evaluate", "baselines", "formats")

__all__ = [
    "Sampling", "Btf", "ArrayBtf", "BtfMetadata", "open", "describe", "BtfFormatError",
    "SamplingError", "UnibtfError", "LogStandardize", "stereographic",
    "inverse_stereographic", *_LAZY, *_SUBMODULES,
]


def __getattr__(name):
    if name in _LAZY:
        mod, attr = _LAZY[name]
        value = getattr(importlib.import_module(mod), attr)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
        globals()[name] = value
        return value
    raise AttributeError(f"module 'unibtf' has no attribute {name!r}")
