"""Paths and command lines as records keep them: without the machine they ran on.

Training records, model cards and benchmark results travel (in the wheel, in the
repository), so what they name must mean the same on another machine. `portable_path`
turns a path into one relative to the working directory when it lies inside it, into its
bare name when it lies in the temporary folder, and otherwise into its last two parts
(``SOMEWHERE/data/db`` -> ``data/db``). `portable_command` does that to every absolute
word of a command line and reduces the program (``.venv/bin/unibtf``, an absolute
python) to its name: ``CHECKOUT/.venv/bin/unibtf train SOMEWHERE/data/db
--run-dir=CHECKOUT/runs/k32`` (absolute paths all) is recorded as
``unibtf train data/db --run-dir=runs/k32``.
"""

from __future__ import annotations

import os
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

__all__ = ["portable_path", "portable_command"]

_PROGRAM = re.compile(r"(unibtf|python[0-9.]*|torchrun|pytest)")
"""Programs a record names bare: a word naming one of these loses its folder."""


def portable_path(path: str | os.PathLike, base: str | os.PathLike | None = None) -> str:
    """``path`` as a record should keep it: relative to ``base`` (default: the working directory)
    where inside it, the bare name where in the temporary folder, else its last two parts.

    A relative path is returned unchanged (as a string).
    """
    text = os.fspath(path)
    if not os.path.isabs(text):
        return text
    p = Path(os.path.normpath(text))
    for root, bare in ((Path.cwd() if base is None else Path(base), False),
                       (Path(tempfile.gettempdir()), True)):
        try:
            rel = p.relative_to(os.path.normpath(os.path.abspath(root)))
        except ValueError:
            continue
        return (p.name if bare else rel.as_posix()) or "."
    parts = p.parts[1:]
    return "/".join(parts[-2:]) if parts else "."


def _portable_word(word: str, base: str | os.PathLike | None) -> str:
    if word.startswith("--") and "=" in word:
        flag, _, value = word.partition("=")
        return f"{flag}={_portable_word(value, base)}"
    if "/" in word and _PROGRAM.fullmatch(PurePosixPath(word).name):
        return PurePosixPath(word).name
    return portable_path(word, base) if os.path.isabs(word) else word


def portable_command(argv: Sequence[str] | str, base: str | os.PathLike | None = None) -> str:
    """One line for a command: `portable_path` applied to each absolute word (also after
    ``--flag=``); a program (``unibtf``, ``python3.11``, ``torchrun``) named by its path
    keeps only its name. ``argv`` is a list of words or one line split at spaces."""
    words = argv.split() if isinstance(argv, str) else list(argv)
    return " ".join(_portable_word(w, base) for w in words)
