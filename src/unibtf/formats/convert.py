"""Conversion of any supported BTF into the unibtf container (or a DFMF ``.btf``).

`convert_btf(src, dst)` opens ``src`` with `unibtf.open` (UBO2014 ``.btf``, UBO2003 /
ATRIUM zip, UTIA folder, container) and streams it into ``dst``: a container (``.h5``,
float32 exact or float16) by default, or a factorised DFMF file when ``dst`` ends in
``.btf`` (``ncomp`` components per channel). Outputs are atomic: a failed conversion
leaves nothing behind. Image sets are decoded once (see `image_set.ImageSetBtf`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import UnibtfError

__all__ = ["convert_btf"]


def convert_btf(src: str | os.PathLike, dst: str | os.PathLike, dtype="float32",
                progress: bool = False, ncomp: int = 32, scalar: int = 2,
                colour_model: int = 0, log_domain_eps: float | None = None) -> Path:
    """Convert ``src`` into ``dst``; returns ``dst``.

    ``dtype`` (float32 or float16) applies to containers; ``ncomp``, ``scalar``,
    ``colour_model`` and ``log_domain_eps`` to ``.btf`` (DFMF) outputs.
    """
    from . import open as open_btf
    from .container import write_container

    src, dst = Path(src), Path(dst)
    if dst.suffix.lower() not in (".h5", ".hdf5", ".btf"):
        raise UnibtfError(f"{dst}: the output must end in .h5 (a unibtf container) or .btf "
                          f"(a DFMF file), not {dst.suffix or 'no suffix'!r}")
    if src.resolve() == dst.resolve():
        raise UnibtfError(f"source and destination are the same file: {src}")
    with open_btf(src) as btf:
        if hasattr(btf, "decode_all"):  # image sets: one decode of every image
            btf.decode_all(progress=progress)
        if dst.suffix.lower() == ".btf":
            from .dfmf_writer import write_dfmf

            try:
                return write_dfmf(dst, btf, ncomp=ncomp, scalar=scalar, colour_model=colour_model,
                                  log_domain_eps=log_domain_eps, progress=progress)
            except ValueError as e:
                raise UnibtfError(f"cannot write {dst}: {e}") from None
        try:
            dt = np.dtype(dtype)
        except TypeError:
            raise UnibtfError(f"unknown dtype {dtype!r}; use float32 or float16") from None
        if dt not in (np.dtype(np.float32), np.dtype(np.float16)):
            raise UnibtfError(f"container dtype must be float32 or float16, got {dt}")
        return write_container(dst, btf, dtype=dt, progress=progress)
