"""Where a command may write: the one rule that keeps unibtf from destroying user files.

1. An output must not be an input, contain one, or lie inside one. Writing it would
   overwrite what is being read, or delete it along with a replaced folder, or write
   into a measured folder. Paths are compared after resolving symbolic links, and
   existing files also by inode (hard links, case-insensitive file systems).
2. An existing output folder is replaced only when it is ours and the user asked for
   it. The caller says how to recognise its own folders (a material package by its
   manifest, `unibtf.export.package.package_foreign_reason`); anything else (a user's
   folder, a file, a symbolic link) is refused whatever ``--force`` says. An empty
   folder holds nothing to lose and is replaced without asking.

`check_outputs(outputs, inputs)` applies rule 1 and `check_replaceable_folder(...)`
rule 2. CLI commands call them before any work, so a refused command has read and
written nothing. Inputs that are not paths on disk (``synth:wood:12``, ``default``,
a sampling name) are skipped, as are outputs given as None.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Iterable

from .errors import ParameterError, UnibtfError

__all__ = ["check_outputs", "check_replaceable_folder"]

PathLike = str | os.PathLike


def _real(p: PathLike) -> Path:
    return Path(os.path.realpath(os.fspath(p)))


def _same(out: Path, out_real: Path, inp: Path, inp_real: Path) -> bool:
    if out_real == inp_real:
        return True
    try:
        return os.path.samefile(out, inp)
    except OSError:  # the output does not exist yet
        return False


def _conflict(out: PathLike, inp: PathLike) -> str | None:
    """What writing ``out`` would do to the existing input ``inp``, or None."""
    out_real, inp_real = _real(out), _real(inp)
    if _same(Path(out), out_real, Path(inp), inp_real):
        return f"is the input {inp}"
    if inp_real in out_real.parents:
        return f"lies inside the input {inp}"
    if out_real in inp_real.parents:
        return f"contains the input {inp}"
    return None


def check_outputs(outputs: Iterable[PathLike | None], inputs: Iterable[PathLike | None],
                  flag: str | None = None) -> None:
    """Raise `UnibtfError` when an output is, contains or lies inside an input (rule 1
    of the module docstring). ``flag``: how the caller names the output in the message
    (a CLI: its option, e.g. ``DST``); default "output"."""
    ins = [i for i in inputs if i is not None and str(i) != "" and os.path.lexists(os.fspath(i))]
    for out in outputs:
        if out is None or str(out) == "":
            continue
        for inp in ins:
            why = _conflict(out, inp)
            if why:
                raise UnibtfError(f"{out}: the output {why}; writing it would destroy what is "
                                  f"read; choose another {flag or 'output'}")


def check_replaceable_folder(path: PathLike, foreign_reason: Callable[[Path], str | None],
                             replace: bool, what: str = "material package",
                             parameter: str = "replace") -> None:
    """Raise `UnibtfError` unless the folder output ``path`` may be written (rule 2).

    ``foreign_reason(path)`` returns None for a folder of ours, else why it is not;
    ``replace`` is the user's consent to replace one of ours, given to the caller as its
    ``parameter`` (the `ParameterError` without it names that; the CLI names its flag).
    Missing paths and empty folders pass.
    """
    path = Path(path)
    if not os.path.lexists(path):
        return
    if path.is_symlink():
        raise UnibtfError(f"{path}: is a symbolic link; name a new folder or the {what} itself")
    if not path.is_dir():
        raise UnibtfError(f"{path}: exists and is not a folder; unibtf replaces only a {what} "
                          "it wrote; choose another output")
    if not any(path.iterdir()):
        return
    why = foreign_reason(path)
    if why is not None:
        raise UnibtfError(f"{path}: exists and is not a {what} written by unibtf ({why}); it "
                          "is never replaced: choose another output or remove it yourself")
    if not replace:
        raise ParameterError(parameter, f"{path}: a {what} exists there; pass "
                                        f"{ParameterError.NAME} to replace it",
                             spelled=f"{parameter}=True")
