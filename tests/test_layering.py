"""Imports point one way: no lower layer of unibtf imports a higher one.

The pipeline, lowest first: errors and small helpers -> samplings, preprocessing and
latent files -> Btf -> formats -> synth -> model -> adapt -> train / baselines / refine ->
package reading -> encode -> render -> latent / export -> evaluate -> demo -> the
package root -> cli. `LAYERS` lists every unit of ``src/unibtf`` (a top-level module or
package, or a module placed apart from its package) in that order; a module may import
its own unit and the units of lower layers, never a higher layer and never a peer (a
unit of its own layer). Every ``import`` is read with ``ast``, function-local ones
included, since a local import hides a cycle as well as a top-level one does.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

import unibtf

SRC = Path(unibtf.__file__).resolve().parent

LAYERS: list[tuple[str, ...]] = [
    ("errors",),
    ("atomic", "output_paths", "process_memory", "record_paths", "mitsuba_runtime"),
    ("sampling", "preprocess"),
    ("latent_io",),
    # pure numpy codecs of the latent storage formats, read by package_io and by the
    # training's quantisation noise (train.loop): placed below both, apart from export/
    ("export.latent_formats",),
    ("btf",),
    ("formats",),
    ("synth",),
    ("model",),
    # PCA of ABRDF matrices (numpy): the PCA baseline's and the training's universal-PCA
    # initialisation (train.pca_init), placed below both, apart from the rest of baselines/
    ("baselines.pca",),
    # the material-adapted codec (closed form on a codec): below train, whose span
    # training refits the universal head with it (train.span)
    ("adapt",),
    ("train", "baselines", "refine"),
    ("package_io",),
    ("encode",),
    ("render",),
    ("latent", "export"),
    ("evaluate", "file_info"),
    ("demo",),
    ("",),  # the package root, unibtf/__init__.py: the public API
    ("cli",),
]
RANK = {unit: rank for rank, units in enumerate(LAYERS) for unit in units}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["unibtf", *parts])


def _modules() -> list[tuple[str, Path]]:
    return sorted((_module_name(p), p) for p in SRC.rglob("*.py"))


MODULES = dict(_modules())


def _unit(module: str) -> str:
    """The `LAYERS` unit of a module name ``unibtf.a.b...``: the longest listed prefix."""
    rest = module.split(".")[1:]
    for n in range(len(rest), 0, -1):
        if ".".join(rest[:n]) in RANK:
            return ".".join(rest[:n])
    return ""


def _resolve(target: str) -> str:
    """``unibtf.a.b.name`` -> the deepest existing module (a name imported from a module
    belongs to that module; from the root package, to the root)."""
    parts = target.split(".")
    while len(parts) > 1 and ".".join(parts) not in MODULES:
        parts.pop()
    return ".".join(parts)


def imports_of(module: str, path: Path) -> list[tuple[str, int]]:
    """Every unibtf module that ``module`` imports, with the line: (module, lineno)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                stem = ".".join(base + ([node.module] if node.module else []))
            else:
                stem = node.module or ""
            # `from pkg import name`: name may be a submodule or an attribute
            targets = [f"{stem}.{a.name}" for a in node.names]
        else:
            continue
        out += [(_resolve(t), node.lineno) for t in targets
                if t == "unibtf" or t.startswith("unibtf.")]
    return out


def violations(modules: dict[str, Path]) -> list[str]:
    bad: list[str] = []
    for module, path in modules.items():
        unit = _unit(module)
        for target, line in imports_of(module, path):
            other = _unit(target)
            if other == unit:
                continue
            if RANK[other] >= RANK[unit]:
                kind = "a peer" if RANK[other] == RANK[unit] else "a higher layer"
                line = (f"{path.parent.name}/{path.name}:{line}: {module} ({unit or 'root'}) "
                        f"imports {target} ({other or 'root'}), {kind}")
                if line not in bad:
                    bad.append(line)
    return bad


def private_imports(modules: dict[str, Path]) -> list[str]:
    """``from X import _name`` where X is another unit: a reach into its internals."""
    bad = []
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = package.split(".")[:len(package.split(".")) - node.level + 1]
            stem = ".".join(base + ([node.module] if node.module else [])) if node.level \
                else node.module or ""
            if stem.startswith("unibtf") and _unit(_resolve(stem)) != _unit(module):
                bad += [f"{module}:{node.lineno}: {stem}.{a.name}" for a in node.names
                        if a.name.startswith("_") and not a.name.startswith("__")]
    return bad


def test_every_unit_is_placed_in_the_layer_table():
    units = {m.split(".")[1] for m in MODULES if m.count(".") >= 1}
    assert units - set(RANK) == set(), "place the new module or package in LAYERS"


def test_no_layer_imports_a_higher_one_or_a_peer():
    assert violations(MODULES) == []


def test_no_unit_imports_another_ones_private_names():
    assert private_imports(MODULES) == []


def test_only_btf_py_calls_the_read_hook():
    # readers implement Btf._read_flat; everyone else reads through Btf.read_flat
    callers = [f"{m}:{node.lineno}" for m, p in MODULES.items() if m != "unibtf.btf"
               for node in ast.walk(ast.parse(p.read_text()))
               if isinstance(node, ast.Attribute) and node.attr in ("_read_flat", "_read_pairs")
               and not (isinstance(node.value, ast.Name) and node.value.id == "self")]
    assert callers == []


def test_the_check_sees_local_and_relative_imports(tmp_path):
    # a function-local, relative import upward (render -> latent) and an absolute one
    # (btf -> model) are both caught; imports downward and inside a unit are not
    pkg = tmp_path / "unibtf"
    (pkg / "render").mkdir(parents=True)
    point_light = pkg / "render" / "point_light.py"
    point_light.write_text("from ..errors import UnibtfError\nfrom .scene import SceneSpec\n"
                           "def f():\n    from ..latent.mipmap import build_pyramid\n")
    btf = pkg / "btf.py"
    btf.write_text("import numpy\nimport unibtf.model.codec\n")
    fake = {"unibtf.render.point_light": point_light, "unibtf.btf": btf}
    assert sorted(violations(fake)) == [
        "render/point_light.py:4: unibtf.render.point_light (render) imports "
        "unibtf.latent.mipmap (latent), a higher layer",
        "unibtf/btf.py:2: unibtf.btf (btf) imports unibtf.model.codec (model), a higher layer"]


def test_peers_may_not_import_each_other(tmp_path):
    f = tmp_path / "export" / "package.py"
    f.parent.mkdir()
    f.write_text("def g():\n    from ..latent import blend\n")
    (got,) = violations({"unibtf.export.package": f})
    assert got.endswith("imports unibtf.latent.blend (latent), a peer")


@pytest.mark.parametrize("module", [m for m in MODULES if not m.endswith("__main__")])
def test_every_module_imports(module):
    if module == "unibtf.render.mitsuba_bsdf":  # a plugin: needs Mitsuba with its variant
        from unibtf.render.mitsuba import _mitsuba, available

        ok, why = available()
        if not ok:
            pytest.skip(why)
        _mitsuba()
    importlib.import_module(module)


def test_private_names_of_another_unit_are_caught(tmp_path):
    f = tmp_path / "encode.py"
    f.write_text(
        "from .formats.ubo2014 import _directions, Ubo2014Btf\nfrom . import __version__\n"
    )
    assert private_imports({"unibtf.encode": f}) == [
        "unibtf.encode:1: unibtf.formats.ubo2014._directions"]
