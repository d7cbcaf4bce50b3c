"""The error types of unibtf.

`BtfFormatError` is the one error raised for bad input files (docs/conventions.md, Bad
input): it always names the file and, where it applies, the byte offset or the image,
and says what was expected. `UnibtfError` is the base for every other error the library raises on
purpose (bad arguments, incompatible models), so that the CLI can print any of them as
one line instead of a traceback.
"""

from __future__ import annotations

import os
import re
from typing import Callable

__all__ = ["UnibtfError", "BtfFormatError", "SamplingError", "ParameterError",
           "check_known_keys"]


class UnibtfError(Exception):
    """Base class of the errors unibtf raises deliberately."""


class SamplingError(UnibtfError, ValueError):
    """Directions that are not unit vectors of the upper hemisphere, or mismatched arrays."""


class ParameterError(UnibtfError):
    """An error about one parameter of a library call, worded so that a front end can
    name the parameter its own way (the CLI: by its flag).

    ``message`` holds `NAME` where the parameter's name goes: ``str(e)`` names it as the
    library spells it (``parameter``), ``e.naming("--lr")`` as the caller does. A message
    that names further parameters writes ``ParameterError.name_of("other")`` for each;
    ``e.naming(flag, other=flag_of)`` names those through the callable ``flag_of``
    (`parameters` lists them all, the main one first). ``spelled`` is how ``str(e)``
    writes the main one when not by its bare name (``spelled="replace=True"``).
    """

    NAME = "{param}"
    _OTHER = re.compile(r"\{param:(\w+)\}")

    def __init__(self, parameter: str, message: str, spelled: str | None = None):
        self.parameter = parameter
        self.message = message
        self.parameters = (parameter, *(m for m in self._OTHER.findall(message)
                                        if m != parameter))
        super().__init__(self.naming(spelled or parameter))

    @staticmethod
    def name_of(parameter: str) -> str:
        """The placeholder of a further parameter ``parameter`` in a message."""
        return "{param:%s}" % parameter

    def naming(self, name: str, other: Callable[[str], str] | None = None) -> str:
        """The message with the parameter called ``name`` (and each further parameter
        ``p`` called ``other(p)``; by default as the library spells it)."""
        text = self._OTHER.sub(lambda m: other(m.group(1)) if other else m.group(1),
                               self.message)
        return text.replace(self.NAME, name)


class BtfFormatError(UnibtfError, ValueError):
    """A file or folder that is not a valid BTF of the format it claims to be.

    Parameters
    ----------
    path:
        The file (or folder, or image inside a folder) at fault.
    problem:
        What is wrong and, where it helps, what was expected.
    offset:
        Byte offset in the file where the problem was found, if known.
    """

    def __init__(self, path: str | os.PathLike | None, problem: str, offset: int | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        self.offset = offset
        where = self.path if self.path is not None else "<input>"
        if offset is not None:
            where = f"{where} (at byte {offset})"
        super().__init__(f"{where}: {problem}")


def check_known_keys(given, known, where: str | os.PathLike | None, what: str) -> None:
    """Raise `UnibtfError` naming ``where`` (a file) when ``given`` has keys outside
    ``known``: configuration records never silently ignore a misspelt key."""
    unknown = sorted(set(given) - set(known))
    if unknown:
        prefix = f"{where}: " if where else ""
        raise UnibtfError(f"{prefix}unknown {what} {unknown}; known: {sorted(known)}")
