"""Readers and writers of BTF files; `open` dispatches on what a path holds.

Every reader module in this package answers the same three calls:

- ``sniff(path) -> bool``: cheap check (magic bytes, extension, folder layout);
- ``open_btf(path) -> Btf``: a lazy `Btf` (raise `BtfFormatError` on bad input);
- ``describe(path) -> dict``: facts for ``unibtf info`` (format variant, sizes, ...).

Readers are tried in `READERS` order; the first whose ``sniff`` says yes opens the file.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from ..btf import Btf
from ..errors import BtfFormatError
from .utia_writer import write_utia_folder

__all__ = ["open", "describe", "READERS", "reader_for", "write_utia_folder"]

# module names inside unibtf.formats, tried in order
READERS: tuple[str, ...] = ("container", "ubo2014", "ubo2003", "utia")


def _reader_modules():
    for name in READERS:
        try:
            yield importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as e:  # a reader not built (yet) in this tree
            if e.name != f"{__name__}.{name}":
                raise


def reader_for(path: str | os.PathLike):
    """The reader module that claims ``path``; BtfFormatError if none or if it is missing."""
    p = Path(path)
    if not p.exists():
        raise BtfFormatError(p, "no such file or folder")
    for mod in _reader_modules():
        try:
            if mod.sniff(p):
                return mod
        except BtfFormatError:
            raise
        except OSError as e:
            raise BtfFormatError(p, f"cannot read: {e.strerror or e}") from None
    kind = "folder" if p.is_dir() else "file"
    raise BtfFormatError(
        p, f"not a BTF {kind} unibtf can read (tried: {', '.join(READERS)}); supported: "
           "unibtf containers (.h5), Bonn UBO2014 .btf, UBO2003/ATRIUM zips, UTIA image folders")


def open(path: str | os.PathLike) -> Btf:  # noqa: A001 - mirrors io.open
    """Open any supported BTF file or folder as a lazy `Btf`."""
    return reader_for(path).open_btf(Path(path))


def describe(path: str | os.PathLike) -> dict:
    """Facts about a supported file: format, variant, texels, sampling, value range..."""
    mod = reader_for(path)
    info = {"path": os.fspath(path), "format": mod.__name__.rsplit(".", 1)[-1]}
    info.update(mod.describe(Path(path)))
    return info
