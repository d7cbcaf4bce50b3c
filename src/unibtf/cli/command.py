"""How a CLI subcommand is declared: a dataclass whose fields are its flags.

A subcommand module in `unibtf.cli` defines one dataclass decorated with `command`;
its docstring is the ``--help`` text, each field is a flag (``--field-name``, plus any
``aliases``; under a heading with ``group``) or, with ``arg(..., positional=True)``, a
positional argument, and its ``main()`` calls one library function and prints where the
outputs went. `unibtf.cli` discovers the modules. `field_docs` reads the docstrings under
a dataclass's fields, so that flags derived from a library's config dataclass carry the
field's own documentation as their help.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import textwrap
import typing
from pathlib import Path

__all__ = ["command", "arg", "add_to_parser", "COMMANDS", "flag", "field_docs"]

COMMANDS: dict[str, type] = {}


def arg(default=dataclasses.MISSING, *, help: str = "", positional: bool = False,
        choices=None, short: str | None = None, metavar: str | None = None,
        group: str | None = None, aliases: tuple[str, ...] = (), parse=None):
    """A dataclass field that is a CLI argument (``help`` shows in ``--help``).

    ``group``: the heading it is listed under; ``aliases``: more spellings of the flag;
    ``parse``: the function that turns the given string into the value (default: the
    field's type)."""
    md = {"help": help, "positional": positional, "choices": choices, "short": short,
          "metavar": metavar, "group": group, "aliases": tuple(aliases), "parse": parse}
    if isinstance(default, (list, dict, set)):
        val = default
        return dataclasses.field(default_factory=lambda: type(val)(val), metadata=md)
    return dataclasses.field(default=default, metadata=md)


def command(name: str):
    """Register a dataclass as the subcommand ``name``."""

    def deco(cls):
        cls = dataclasses.dataclass(cls)
        cls.command_name = name
        COMMANDS[name] = cls
        return cls

    return deco


def _unwrap_optional(tp):
    if typing.get_origin(tp) in (typing.Union, getattr(__import__("types"), "UnionType", ())):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def flag(name: str) -> str:
    """The flag of the field ``name``: ``--name-with-dashes``."""
    return f"--{name.replace('_', '-')}"


def field_docs(cls) -> dict[str, str]:
    """The docstring under each field of the class ``cls`` (a string literal right after
    the field's annotated assignment, as attribute docstrings are written), cleaned of
    indentation; fields without one are left out. Read from the class's source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and \
                isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and \
                isinstance(after.value.value, str):
            docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def add_to_parser(cls, parser: argparse.ArgumentParser) -> None:
    """Add the fields of command dataclass ``cls`` to ``parser`` as flags."""
    hints = typing.get_type_hints(cls)
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in dataclasses.fields(cls):
        md = f.metadata
        tp, _ = _unwrap_optional(hints[f.name])
        kwargs: dict = {"help": md.get("help", "")}
        has_default = f.default is not dataclasses.MISSING or \
            f.default_factory is not dataclasses.MISSING
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        if md.get("choices"):
            kwargs["choices"] = md["choices"]
        if md.get("metavar"):
            kwargs["metavar"] = md["metavar"]
        origin = typing.get_origin(tp)
        if tp is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
            kwargs["default"] = bool(default) if default is None or \
                isinstance(default, bool) else default  # a marker such as "the recipe's"
        elif origin in (list, tuple):
            (inner,) = typing.get_args(tp)[:1]
            kwargs["type"] = inner
            kwargs["nargs"] = "+" if not md.get("positional") else "*"
            kwargs["default"] = default
        else:
            kwargs["type"] = Path if tp is Path else tp
            kwargs["default"] = default
        if md.get("parse") is not None:
            kwargs["type"] = md["parse"]
        if has_default and default is not None and not md.get("positional") and \
                not isinstance(default, bool):
            kwargs["help"] = (kwargs["help"] + f" (default: {default})").strip()
        target = parser
        if md.get("group"):
            if md["group"] not in groups:
                groups[md["group"]] = parser.add_argument_group(md["group"])
            target = groups[md["group"]]
        if md.get("positional"):
            if has_default and "nargs" not in kwargs:
                kwargs["nargs"] = "?"
            kwargs.pop("action", None) if tp is not bool else None
            target.add_argument(f.name, **kwargs)
        else:
            flags = [flag(f.name), *md.get("aliases", ())]
            if md.get("short"):
                flags.insert(0, md["short"])
            if not has_default:
                kwargs["required"] = True
            target.add_argument(*flags, dest=f.name, **kwargs)


def description(cls) -> tuple[str, str]:
    doc = inspect.cleandoc(cls.__doc__ or "")
    first = " ".join(doc.split("\n\n", 1)[0].split()) if doc else ""
    parts = re.split(r"(?<!\bal)(?<!e\.g)\. (?=[A-Z])", first, maxsplit=1)
    if len(parts) > 1:
        first = parts[0] + "."
    return first, doc
