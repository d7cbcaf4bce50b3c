"""Fuzzing every reader of files we did not write: mutated copies of small valid inputs.

Families: UBO2003 zips and UTIA folders (members / files in every image format read:
8- and 16-bit PNG, JPEG, Radiance HDR, OpenEXR), HDF5 containers (plain and gzip),
latent maps (.exr, .npy + its .json, .safetensors), material packages (manifest values
and binary files) and codec files (.json record and .safetensors weights). Mutations:
bytes set, u32 fields overwritten, truncation, appended bytes; for JSON, any value
replaced by another kind or by an extreme, keys dropped or added; for image sets,
names with angles outside their range.

Only `UnibtfError` (`BtfFormatError` included) naming the file may escape a read; each
case has a 2 s hypothesis deadline. Every family runs in a fresh interpreter (this file
run as a script), so that its peak RSS is its own (`RSS_CAP_MB` above the imports) and
a crash in a C library fails one family instead of the whole run; the child reports
its case count, seconds, growth and the minimal failing case as one JSON line.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

FAMILIES = ("ubo2003", "utia", "container", "latents", "package", "codec")
EXAMPLES = {"ubo2003": 120, "utia": 120, "container": 150, "latents": 150, "package": 120,
            "codec": 100}
RSS_CAP_MB = 200
"""Peak RSS growth allowed per family: the valid inputs are a few KB, so growth beyond
this means a header's claim was allocated or inflated."""
TAG = "fuzzcase"  # a folder name every error message must carry (it names the file)
ALPHABET = "az09 ./\\\x00{}[]\":,-\u00e9\u2603"
"""Characters of drawn strings: an explicit alphabet, because hypothesis builds (and
caches under the working folder) a table of all of Unicode for open text strategies,
which costs a fresh child 3 s and 200 MB of peak RSS."""


@pytest.mark.parametrize("family", FAMILIES)
def test_reader_fuzz(tmp_path, family):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONHASHSEED": "0"}
    r = subprocess.run([sys.executable, __file__, family, str(tmp_path), str(EXAMPLES[family])],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    assert r.returncode == 0, f"child exited {r.returncode}: {r.stderr[-3000:]}"
    report = json.loads(r.stdout.strip().splitlines()[-1])
    assert report["failure"] is None, report["failure"]
    assert report["cases"] >= EXAMPLES[family] // 2  # hypothesis ran (it may stop early)
    assert report["grown_mb"] < RSS_CAP_MB, json.dumps(report)


def test_utia_phi_of_360_is_refused_naming_the_file(tmp_path):
    from unibtf.errors import BtfFormatError
    from unibtf.formats.utia import UtiaBtf

    folder = tmp_path / "utia"
    folder.mkdir()
    png = _Inputs(tmp_path).png8()
    for name in ("tl000_pl000_tv000_pv000.png", "tl030_pl360_tv000_pv000.png"):
        (folder / name).write_bytes(png)
    with pytest.raises(BtfFormatError, match=r"tl030_pl360_tv000_pv000.png: light phi 360 deg "
                                             r"is outside \[0, 360\)"):
        UtiaBtf(folder)
    (folder / "tl030_pl360_tv000_pv000.png").rename(folder / "tl030_pl000_tv000_pv000.png")
    with UtiaBtf(folder) as b:
        assert len(b.sampling) == 2 and b.image(1).shape == (3, 4, 3)


def test_package_reference_outside_the_package_is_refused(tmp_path):
    """A manifest naming ``../outside.bin`` (present, of the right size) as a reference
    image: refused, not read."""
    import numpy as np

    from unibtf.errors import UnibtfError
    from unibtf.export.package import export_material, load_material_package

    lat = np.zeros((3, 4, 8), np.float32)
    pkg = export_material(_tiny_codec(), lat, tmp_path / "pkg", onnx=False)
    (tmp_path / "outside.bin").write_bytes(bytes(3 * 4 * 3 * 4))
    manifest = json.loads((pkg / "package.json").read_text())
    manifest["references"] = [{"file": "../outside.bin", "light": [0, 0, 1],
                               "view": [0, 0, 1], "pair_index": 0}]
    (pkg / "package.json").write_text(json.dumps(manifest))
    with pytest.raises(UnibtfError, match=r"package.json: file name '../outside.bin' is not "
                                          r"a relative path inside the package"):
        load_material_package(pkg)
    manifest["references"][0]["file"] = "latents_f32.bin"  # inside, wrong size: its own error
    (pkg / "package.json").write_text(json.dumps(manifest))
    with pytest.raises(UnibtfError, match=r"latents_f32.bin: 384 bytes, expected 144"):
        load_material_package(pkg)


# ------------------------------------------------------------------ the child side
class _Inputs:
    """Small valid inputs of every family, built in ``root``."""

    def __init__(self, root: Path):
        import numpy as np

        self.root = Path(root)
        self.rng = np.random.default_rng(0)
        self.pixels = self.rng.random((3, 4, 3)).astype(np.float32) * 0.8 + 0.05

    def png8(self) -> bytes:
        import io

        import numpy as np
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray((self.pixels * 255).astype(np.uint8), "RGB").save(buf, "PNG")
        return buf.getvalue()

    def png16(self) -> bytes:
        import struct
        import zlib

        def chunk(kind, body):
            return struct.pack(">I", len(body)) + kind + body + struct.pack(
                ">I", zlib.crc32(kind + body))

        px = (self.pixels * 65535).astype(">u2")
        rows = b"".join(b"\x02" + px[y].tobytes() for y in range(3))  # filter Up
        ihdr = struct.pack(">IIBBBBB", 4, 3, 16, 2, 0, 0, 0)
        return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))

    def jpeg(self) -> bytes:
        import io

        import numpy as np
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray((self.pixels * 255).astype(np.uint8), "RGB").save(buf, "JPEG")
        return buf.getvalue()

    def hdr(self) -> bytes:
        from unibtf.formats.images import write_rgbe

        return write_rgbe(self.pixels)

    def exr(self) -> bytes:
        import OpenEXR

        path = self.root / "tmp.exr"
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        OpenEXR.File(header, {"RGB": self.pixels}).write(str(path))
        data = path.read_bytes()
        path.unlink()
        return data

    def images(self) -> list[tuple[str, bytes]]:
        return [("png", self.png8()), ("png", self.png16()), ("hdr", self.hdr()),
                ("exr", self.exr()), ("jpg", self.jpeg())]


ANGLES = [(0, 0, 0, 0), (45, 90, 0, 0), (0, 0, 30, 180), (45, 90, 30, 180)]


def _mutate_bytes(data: bytes, mutations) -> bytes:
    import struct

    out = bytearray(data)
    for kind, at, value in mutations:
        if not out:
            break
        at %= len(out)
        if kind == "byte":
            out[at] = value & 0xFF
        elif kind == "u32" and at + 4 <= len(out):
            struct.pack_into("<I" if value & 1 else ">I", out, at, value)
        elif kind == "truncate":
            del out[at:]
        elif kind == "append":
            out += bytes([value & 0xFF]) * (1 + at % 64)
    return bytes(out)


def _json_paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _json_paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _json_paths(v, prefix + (i,))


def _mutate_json(doc, edits):
    import copy

    doc = copy.deepcopy(doc)
    for which, op, value in edits:
        paths = [p for p in _json_paths(doc) if p]
        if not paths:
            break
        path = paths[which % len(paths)]
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        if op == "drop":
            del parent[path[-1]]
        elif op == "add" and isinstance(parent, dict):
            parent[f"x{which}"] = value
        else:
            parent[path[-1]] = value
    return doc


def _strategies():
    from hypothesis import strategies as st

    u32 = st.one_of(st.sampled_from([0, 1, 255, 2**16, 2**31, 2**32 - 1]),
                    st.integers(0, 2**32 - 1))
    mutation = st.one_of(
        st.tuples(st.just("byte"), st.integers(0, 2**31), st.integers(0, 255)),
        st.tuples(st.just("u32"), st.integers(0, 2**31), u32),
        st.tuples(st.just("truncate"), st.integers(0, 2**31), st.just(0)),
        st.tuples(st.just("append"), st.integers(0, 2**31), st.integers(0, 255)))
    json_value = st.one_of(
        st.none(), st.booleans(), st.integers(-2**63, 2**64),
        st.sampled_from([0, -1, 2**31, 10**12, 1e308, float("nan"), float("inf"), -0.0]),
        st.floats(allow_nan=True), st.text(ALPHABET, max_size=6),
        st.sampled_from(["../../outside.bin", "/etc/hostname", "latents_f32.bin", ".", ""]),
        st.lists(st.integers(-3, 3), max_size=3), st.dictionaries(st.text(ALPHABET, max_size=2),
                                                                   st.integers(), max_size=2))
    edit = st.tuples(st.integers(0, 10**6), st.sampled_from(["set", "set", "drop", "add"]),
                     json_value)
    return st, st.lists(mutation, min_size=1, max_size=4), st.lists(edit, min_size=1, max_size=3)


def _exercise_btf(path: Path) -> None:
    import numpy as np

    import unibtf
    from unibtf.formats import describe

    describe(path)
    with unibtf.open(path) as b:
        b.abrdf(0, 0)
        b.image(len(b.sampling) - 1)
        b.texels(np.arange(b.height) % b.height, np.arange(b.height) % b.width)


class _Family:
    """One family: ``cases(st, bytes_mut, json_edit)`` draws a case, ``run(case, dir)``
    writes it under ``dir`` and reads it."""

    def __init__(self, inputs: _Inputs):
        self.inputs = inputs


class _Ubo2003(_Family):
    def __init__(self, inputs):
        super().__init__(inputs)
        import io
        import zipfile

        images = inputs.images()
        self.zips = []
        for variant in range(2):  # four members of different formats, stored / deflated
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w") as z:
                for j, a in enumerate(ANGLES):
                    ext, data = images[(j + variant) % len(images)]
                    name = f"{j:05d} tl{a[0]:03d} pl{a[1]:03d} tv{a[2]:03d} pv{a[3]:03d}.{ext}"
                    z.writestr(name, data, zipfile.ZIP_DEFLATED if variant else zipfile.ZIP_STORED)
            self.zips.append(buf.getvalue())

    def cases(self, st, mut, edit):
        return st.tuples(st.integers(0, 1), mut)

    def run(self, case, where: Path):
        variant, mutations = case
        path = where / "m.zip"
        path.write_bytes(_mutate_bytes(self.zips[variant], mutations))
        _exercise_btf(path)


class _Utia(_Family):
    def cases(self, st, mut, edit):
        names = st.sampled_from([None, "tl091_pl000_tv000_pv000", "tl000_pl360_tv000_pv000",
                                 "tl000_pl999_tv030_pv180", "tl045_pl090_tv030_pv180"])
        return st.tuples(st.integers(0, 4), st.integers(0, 3), mut, names)

    def run(self, case, where: Path):
        first, target, mutations, rename = case
        images = self.inputs.images()
        folder = where / "utia"
        folder.mkdir()
        for j, a in enumerate(ANGLES):
            ext, data = images[(j + first) % len(images)]
            if j == target:
                data = _mutate_bytes(data, mutations)
            stem = f"tl{a[0]:03d}_pl{a[1]:03d}_tv{a[2]:03d}_pv{a[3]:03d}"
            if j == target and rename:
                stem = rename
            (folder / f"{stem}.{ext}").write_bytes(data)
        _exercise_btf(folder)


class _Container(_Family):
    def __init__(self, inputs):
        super().__init__(inputs)
        import numpy as np

        from unibtf import ArrayBtf, Sampling
        from unibtf.formats.container import write_container
        from unibtf.sampling import directions_from_degrees

        d = directions_from_degrees([0, 45], [0, 90])
        btf = ArrayBtf(inputs.rng.random((3, 4, 4, 3)).astype(np.float32),
                       Sampling.product(d, d, name="fz"))
        self.files = []
        for compression in (None, "gzip"):
            path = inputs.root / "valid.h5"
            write_container(path, btf, compression=compression)
            self.files.append(path.read_bytes())
            path.unlink()

    def cases(self, st, mut, edit):
        attrs = st.one_of(st.none(), st.tuples(
            st.sampled_from(["height", "width", "version", "format", "metadata",
                             "sampling/n_lights", "sampling/name"]),
            st.one_of(st.integers(-2**62, 2**62), st.sampled_from([0, -1, 2**40]),
                      st.text(ALPHABET.replace("\x00", ""), max_size=8),
                      st.sampled_from(["{", "[]", '{"name": 3}']),
                      st.floats(allow_nan=True))))
        return st.tuples(st.integers(0, 1), mut, attrs)

    def run(self, case, where: Path):
        variant, mutations, attr = case
        path = where / "m.h5"
        if attr is None:
            path.write_bytes(_mutate_bytes(self.files[variant], mutations))
        else:
            import h5py

            path.write_bytes(self.files[variant])
            key, value = attr
            with h5py.File(path, "a") as f:
                obj, name = (f["sampling"], key.split("/")[1]) if "/" in key else (f, key)
                obj.attrs[name] = value
        _exercise_btf(path)
        from unibtf.formats.container import ContainerBtf

        try:
            with ContainerBtf(path) as b:
                b.load()
        except Exception as e:  # the container-specific read of everything
            _check_error(e)


class _Latents(_Family):
    def __init__(self, inputs):
        super().__init__(inputs)
        from unibtf.latent_io import write_latents

        lat = inputs.rng.normal(0, 1, (3, 4, 5)).astype("float32")
        self.files = {}
        for suffix in (".exr", ".npy", ".safetensors"):
            path = inputs.root / f"valid{suffix}"
            write_latents(path, lat, {"codec": "fz"})
            self.files[suffix] = path.read_bytes()
            if suffix == ".npy":
                self.files[".npy.json"] = path.with_name(path.name + ".json").read_bytes()

    def cases(self, st, mut, edit):
        return st.tuples(st.sampled_from([".exr", ".npy", ".safetensors", ".npy.json"]), mut)

    def run(self, case, where: Path):
        from unibtf.latent_io import read_latents

        which, mutations = case
        for suffix in (".exr", ".npy", ".safetensors"):
            (where / f"m{suffix}").write_bytes(self.files[suffix])
        (where / "m.npy.json").write_bytes(self.files[".npy.json"])
        (where / f"m{which}").write_bytes(_mutate_bytes(self.files[which], mutations))
        read_latents(where / f"m{'.npy' if which == '.npy.json' else which}")


def _tiny_codec():
    import torch

    from unibtf.model import CodecConfig, UniversalCodec

    torch.manual_seed(0)
    return UniversalCodec(CodecConfig(latent_size=8, angular_width=16, angular_hidden=32,
                                      angular_layers=2, encoder_hidden=32, decoder_hidden=24,
                                      decoder_layers=2)).eval()


class _Package(_Family):
    def __init__(self, inputs):
        super().__init__(inputs)
        from unibtf.export.package import export_material

        lat = inputs.rng.normal(0, 0.5, (3, 4, 8)).astype("float32")
        out = export_material(_tiny_codec(), lat, inputs.root / "valid_pkg", onnx=False)
        self.files = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
        self.manifest = json.loads(self.files["package.json"])
        self.binaries = sorted(n for n in self.files if n.endswith(".bin"))
        (inputs.root / "outside.bin").write_bytes(bytes(48))

    def cases(self, st, mut, edit):
        return st.one_of(st.tuples(st.just("json"), edit),
                         st.tuples(st.sampled_from(self.binaries), mut))

    def run(self, case, where: Path):
        from unibtf.export.package import load_material_package

        target, change = case
        pkg = where / "pkg"
        pkg.mkdir()
        for name, data in self.files.items():
            (pkg / name).write_bytes(data)
        if target == "json":
            text = json.dumps(_mutate_json(self.manifest, change))
            (pkg / "package.json").write_text(text)
        else:
            (pkg / target).write_bytes(_mutate_bytes(self.files[target], change))
        p = load_material_package(pkg)
        p.build_decoder()


class _Codec(_Family):
    def __init__(self, inputs):
        super().__init__(inputs)
        json_path = _tiny_codec().save(inputs.root / "valid_model.safetensors")
        self.record = json.loads(json_path.read_text())
        self.weights = json_path.with_suffix(".safetensors").read_bytes()

    def cases(self, st, mut, edit):
        return st.one_of(st.tuples(st.just("json"), edit), st.tuples(st.just("weights"), mut))

    def run(self, case, where: Path):
        from unibtf.model import UniversalCodec

        target, change = case
        record = _mutate_json(self.record, change) if target == "json" else self.record
        (where / "model.json").write_text(json.dumps(record))
        weights = _mutate_bytes(self.weights, change) if target == "weights" else self.weights
        (where / "model.safetensors").write_bytes(weights)
        UniversalCodec.load(where / "model.safetensors")


def _check_error(e: BaseException) -> None:
    """Re-raise ``e`` unless it is a clean error naming the fuzzed file."""
    from unibtf.errors import UnibtfError

    if not isinstance(e, UnibtfError):
        raise e
    if TAG not in str(e):
        raise AssertionError(f"error does not name the file: {e}") from e


def _child(family: str, root: Path, examples: int) -> dict:
    import shutil
    import time

    from hypothesis import HealthCheck, given, settings

    from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib

    inputs = _Inputs(root)
    fam = {"ubo2003": _Ubo2003, "utia": _Utia, "container": _Container, "latents": _Latents,
           "package": _Package, "codec": _Codec}[family](inputs)
    st, mut, edit = _strategies()
    state = {"cases": 0, "failure": None, "worst_mb": 0.0, "worst_case": None}
    where = root / TAG

    @settings(max_examples=examples, deadline=2000, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck), print_blob=False)
    @given(fam.cases(st, mut, edit))
    def fuzz(case):
        state["cases"] += 1
        shutil.rmtree(where, ignore_errors=True)
        where.mkdir()
        overall[0] = max(overall[0], peak_rss_mib())
        reset_peak_rss()
        base = rss_mib()
        try:
            fam.run(case, where)
        except Exception as e:  # noqa: BLE001 - sorting clean errors from the rest
            try:
                _check_error(e)
            except BaseException as bad:
                state["failure"] = f"{case!r}: {type(bad).__name__}: {bad}"
                raise
        finally:  # the case that raised the peak most, for the report
            grew = peak_rss_mib() - base
            if grew > state["worst_mb"]:
                state["worst_mb"], state["worst_case"] = round(grew, 1), repr(case)[:400]

    reset_peak_rss()
    before = rss_mib()
    overall = [before]  # the highest peak over the cases (each case resets the mark)
    t0 = time.perf_counter()
    try:
        fuzz()
    except Exception as e:  # noqa: BLE001 - reported, with the minimal case, to the test
        state["failure"] = state["failure"] or f"{type(e).__name__}: {e}"
    grown = max(overall[0], peak_rss_mib()) - before
    return {
        "family": family,
        "cases": state["cases"],
        "seconds": round(time.perf_counter() - t0, 2),
        "grown_mb": round(grown, 1),
        "failure": state["failure"],
        "worst_case_mb": state["worst_mb"],
        "worst_case": state["worst_case"],
    }


if __name__ == "__main__":
    import contextlib
    import io
    import warnings

    warnings.simplefilter("ignore")
    with contextlib.redirect_stdout(io.StringIO()):  # hypothesis' notes stay out of the report
        result = _child(sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]))
    print(json.dumps(result))
