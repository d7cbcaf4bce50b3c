"""Where the CLI's latent maps come from: a latent-map file, a BTF to encode, or a
procedural material named ``synth:CLASS:INDEX[:TEXELS]`` (built in memory at the
rings81 sampling), and which codec decodes them.

`load_codec(model, latent_size)` (re-exported from `unibtf.model.codec`): a model path,
or the shipped default (``load_default_codec``) when ``model`` is None / ``"default"``;
`codec_for_input(spec, model, latent_size)`: the same, except that a latent-map file is
decoded by the codec it was made with where it names one (a material-adapted codec beside
it, ``encode --adapt``; `unibtf.encode.codec_for_latents`).
`load_material(spec, codec)`: -> `MaterialSource` (latents, the BTF when there is one
for reference renders, a name and a class).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UnibtfError
from ..model.codec import load_codec

__all__ = ["MaterialSource", "load_codec", "load_material", "is_latent_file", "read_latent_file",
           "write_latent_file", "codec_for_input"]

_LATENT_SUFFIXES = (".exr", ".npy", ".safetensors")


@dataclass
class MaterialSource:
    """A material given on the command line: its latents and, where known, its BTF,
    name and class."""

    latents: np.ndarray | None
    """(H, W, k) latent maps (None until encoded when only a BTF was given)."""
    btf: object | None = None
    """The original BTF, when the input was one."""
    name: str = ""
    material_class: str = ""
    meta: dict = field(default_factory=dict)


def is_latent_file(spec) -> bool:
    """True when ``spec`` names a latent file (by its suffix), not a BTF."""
    return not str(spec).startswith("synth:") and Path(str(spec)).suffix.lower() in _LATENT_SUFFIXES


def read_latent_file(path) -> tuple[np.ndarray, dict]:
    """(H, W, k) + metadata, through `unibtf.latent_io` when present, else plain .npy."""
    try:
        from ..latent_io import read_latents
    except ImportError:
        if Path(path).suffix.lower() != ".npy" or not Path(path).is_file():
            raise UnibtfError(f"{path}: cannot read latent maps (only .npy without latent_io)")
        return np.load(path, allow_pickle=False).astype(np.float32), {}
    return read_latents(path)


def codec_for_input(spec, model=None, latent_size: int = 32):
    """The codec for a command's input ``spec``: a latent-map file's own (`unibtf.encode.
    codec_for_latents`: ``model`` when given, else the model its metadata names, an adapted
    codec beside it first, else the shipped one of its k); otherwise `load_codec`."""
    if is_latent_file(spec):
        from ..encode import codec_for_latents

        latents, meta = read_latent_file(spec)
        return codec_for_latents(spec, meta, model, latents.shape[2])
    return load_codec(model, latent_size)


def write_latent_file(path, latents, meta: dict | None = None) -> Path:
    """Write latent maps by suffix (`unibtf.latent_io`, else .npy); atomic."""
    try:
        from ..latent_io import write_latents
    except ImportError:
        from ..atomic import atomic_output

        if Path(path).suffix.lower() != ".npy":
            raise UnibtfError(f"{path}: only .npy latent maps can be written without latent_io")
        with atomic_output(path) as tmp, open(tmp, "wb") as fh:
            np.save(fh, np.asarray(latents, dtype=np.float32))
        return Path(path)
    return write_latents(path, latents, meta)


def _synth_material(spec: str):
    from ..sampling import Sampling
    from ..synth import CLASSES, make_material

    parts = spec.split(":")
    if len(parts) not in (3, 4) or parts[1] not in CLASSES:
        raise UnibtfError(f"{spec!r}: a procedural material is synth:CLASS:INDEX[:TEXELS] with "
                          f"CLASS one of {', '.join(CLASSES)}")
    try:
        index = int(parts[2])
        texels = int(parts[3]) if len(parts) == 4 else 32
    except ValueError:
        raise UnibtfError(f"{spec!r}: INDEX and TEXELS must be integers") from None
    return make_material(parts[1], index=index, texels=texels, sampling=Sampling.rings81())


def load_material(spec, codec=None, encode: bool = True, progress: bool = False) -> MaterialSource:
    """Latent maps for ``spec`` (latent file, BTF path, or ``synth:CLASS:INDEX``).

    A BTF is encoded with ``codec`` (`unibtf.encode_btf`) when ``encode``.
    """
    spec_s = str(spec)
    if is_latent_file(spec_s):
        lat, meta = read_latent_file(spec_s)
        if codec is not None and lat.shape[2] != codec.latent_size:
            raise UnibtfError(f"{spec_s}: latent size {lat.shape[2]} does not match the model's "
                              f"{codec.latent_size}")
        return MaterialSource(lat, None, meta.get("name", Path(spec_s).stem),
                              meta.get("material_class", ""), meta)
    if spec_s.startswith("synth:"):
        btf = _synth_material(spec_s)
    else:
        from ..formats import open as open_btf

        btf = open_btf(spec_s)
    lat = None
    if encode:
        if codec is None:
            raise UnibtfError(f"{spec_s}: encoding a BTF needs a model")
        from ..encode import encode_btf

        lat = encode_btf(codec, btf, progress=progress)
    return MaterialSource(lat, btf, btf.name or Path(spec_s).stem, btf.material_class or "",
                          {"source": spec_s})
