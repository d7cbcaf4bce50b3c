"""Shared inputs of the reliability tests: a small codec configuration and recipe
overrides that train in seconds, the 49-pair sampling of the toy database, and
`tree_snapshot`, which tells whether anything under a path changed."""

from __future__ import annotations

import hashlib
import os

from unibtf.model import CodecConfig
from unibtf.sampling import Sampling, directions_from_degrees

TINY_CODEC = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                         encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
"""A codec small enough that a training step takes a few milliseconds."""

FAST_RECIPE = dict(encoder_pairs=24, loss_pairs=16, batch_size=16, warmup_steps=5,
                   validation_interval=10, validation_texels=4, final_validation_texels=4)
"""Overrides of the ``cpu`` recipe for tiny runs."""


def tiny_sampling() -> Sampling:
    """7 lights x 7 views = 49 pairs."""
    d = directions_from_degrees([0, 30, 30, 30, 60, 60, 60], [0, 0, 120, 240, 60, 180, 300])
    return Sampling.product(d, d, name="tiny49")


def tree_snapshot(root) -> dict[str, str]:
    """Every entry under ``root`` (or the file itself, as ``"."``): relative path ->
    sha256 of the content, ``"dir"``, or ``"link:TARGET"`` (links are not followed)."""
    root = os.fspath(root)
    if os.path.isfile(root) and not os.path.islink(root):
        with open(root, "rb") as fh:
            return {".": hashlib.sha256(fh.read()).hexdigest()}
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for d in dirs:
            out[os.path.relpath(os.path.join(dirpath, d), root)] = "dir"
        for f in files:
            p = os.path.join(dirpath, f)
            if os.path.islink(p):
                out[os.path.relpath(p, root)] = "link:" + os.readlink(p)
                continue
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out
