"""The ``unibtf`` command line: a thin layer over the library.

Each subcommand lives in its own module here (one dataclass, see `command`); this
module discovers them, builds the argparse tree and turns deliberate errors
(`UnibtfError`) and the operating system's (missing files, read-only file systems, a
parent that is a file, an output that is a folder: any `OSError`) into one-line
messages, ``unibtf CMD: error: PATH: what``, instead of tracebacks.

The library names its own parameters in its errors (`ParameterError`); here each is
re-worded with the command's flag for it (`parameter_flag`): the flag of the field of
the same name, or the one a command maps it to in its ``parameter_flags`` class
attribute (library parameter -> flag, for a field named otherwise).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import pkgutil
import sys

from ..errors import ParameterError, UnibtfError
from .command import COMMANDS, add_to_parser, description, flag

__all__ = ["main", "build_parser", "os_error_line", "parameter_flag"]

_NOT_COMMANDS = {"command", "__main__"}


def _discover() -> None:
    for info in pkgutil.iter_modules(__path__):
        if info.name not in _NOT_COMMANDS and not info.name.startswith("_"):
            importlib.import_module(f"{__name__}.{info.name}")


def build_parser() -> argparse.ArgumentParser:
    """The ``unibtf`` argument parser with every subcommand."""
    _discover()
    parser = argparse.ArgumentParser(
        prog="unibtf",
        description="unibtf: one neural codec for all measured materials (BTFs). "
                    "Encode any BTF to latent maps with one universal network; decode, "
                    "render, evaluate and export them.",
        epilog="Run 'unibtf COMMAND --help' for the options of a command. "
               "Start with 'unibtf demo'.",
    )
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"unibtf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in sorted(COMMANDS):
        cls = COMMANDS[name]
        short, long = description(cls)
        p = sub.add_parser(name, help=short, description=long,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_to_parser(cls, p)
        p.set_defaults(_command=cls)
    return parser


def os_error_line(e: OSError) -> str:
    """``PATH: what`` for an OSError, on one line (the path when the error names one)."""
    import os

    what = e.strerror or (str(e).strip().splitlines() or [type(e).__name__])[0]
    if e.filename is None:
        return what
    # a rename of our temporary file onto the output names the output (filename2)
    path = os.fspath(e.filename if e.filename2 is None else e.filename2)
    if isinstance(e, (FileExistsError, NotADirectoryError)) and os.path.isfile(path):
        what = "is a file, but a folder is needed here"  # e.g. the parent of an output
    elif isinstance(e, IsADirectoryError):
        what = "is a folder, but a file is needed here"
    return f"{path}: {what}"


def parameter_flag(cls, parameter: str) -> str:
    """How the command ``cls`` spells the library parameter ``parameter``: its
    ``parameter_flags`` entry, the flag (or, when positional, the metavar) of the field
    of that name, or else the library's name itself."""
    mapped = getattr(cls, "parameter_flags", {}).get(parameter)
    if mapped:
        return mapped
    for f in dataclasses.fields(cls):
        if f.name == parameter:
            if f.metadata.get("positional"):
                return f.metadata.get("metavar") or f.name
            return flag(f.name)
    return parameter


def main(argv: list[str] | None = None) -> int:
    """Run ``unibtf`` with ``argv``; returns the exit status (errors printed, one line)."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    cls = getattr(ns, "_command", None)
    if cls is None:
        parser.print_help()
        return 0
    kwargs = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls)}
    try:
        result = cls(**kwargs).main()
    except ParameterError as e:  # the library names its parameter; the flag replaces it
        line = e.naming(parameter_flag(cls, e.parameter), lambda p: parameter_flag(cls, p))
        print(f"unibtf {cls.command_name}: error: {line}", file=sys.stderr)
        return 2
    except UnibtfError as e:
        print(f"unibtf {cls.command_name}: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"unibtf {cls.command_name}: error: {e.filename or e}: no such file or folder",
              file=sys.stderr)
        return 2
    except OSError as e:  # read-only file system, a parent that is a file, a folder as -o ...
        print(f"unibtf {cls.command_name}: error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"unibtf {cls.command_name}: error: out of memory; try smaller inputs or outputs",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"unibtf {cls.command_name}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
