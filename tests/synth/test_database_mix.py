"""Databases of several samplings, draws and classes: names, split, sparse scans, class
sheets, `unibtf info DB`, `make-database --list-classes` and its folder guard."""

from __future__ import annotations

import json

import numpy as np
import pytest

import unibtf
from unibtf import Sampling
from unibtf.cli import main as cli_main
from unibtf.synth import build_database, load_database
from unibtf.synth.database import is_database_file, output_file
from unibtf.synth.material import is_validation_index, material_name, material_sampling


def test_names_and_split_rules():
    assert material_name("fabric", 12) == "fabric12"
    assert material_name("fabric", 3, "mitsuba", "ubo2014") == "fabric03-mitsuba-ubo2014"
    assert material_name("wood", 7, "synth", "sparse300") == "wood07-sparse300"
    assert material_name("wood", 7, "synth", "tiny4") == "wood07"  # custom: as before
    assert [i for i in range(1, 40) if is_validation_index(i)] == [12, 24, 36]
    assert output_file("wood07-mitsuba", "mitsuba", "rings81") == "wood07-mitsuba"
    assert output_file("wood07-mitsuba-ubo2014", "mitsuba", "ubo2014").endswith(".btf")
    assert output_file("wood07-sparse300", "synth", "sparse300").endswith(".h5")
    for ok in ("wood07.h5", "fabric12-mitsuba", "stone03-mitsuba-ubo2014.btf",
               "felt101-sparse64.h5", "wood07-mitsuba.material.json", "previews"):
        assert is_database_file(ok), ok
    for foreign in ("notes.txt", "marble01.h5", "wood.h5", "wood07.h5.bak"):
        assert not is_database_file(foreign), foreign


def test_sparse_scans_differ_per_draw_and_are_shared_by_sources():
    a = material_sampling("sparse64", "felt", 1)
    assert a == material_sampling("sparse64", "felt", 1)
    assert a != material_sampling("sparse64", "felt", 2)
    assert a != material_sampling("sparse64", "wood", 1)
    assert len(a) == 64 and a.name == "sparse64"


def test_mixed_sampling_build_names_files_and_values(tmp_path):
    out = tmp_path / "db"
    paths = build_database(out, texels=4, classes=["felt"], indices=[1, 24],
                           samplings=["rings81", "sparse48"], progress=False, workers=1,
                           preview=True)
    names = [e["name"] for e in load_database(out)]
    assert names == ["felt01", "felt01-sparse48", "felt24", "felt24-sparse48"]
    assert [p.name for p in paths] == [f"{n}.h5" for n in names]
    rows = {e["name"]: e for e in json.loads((out / "database.json").read_text())}
    assert rows["felt24-sparse48"]["split"] == "validation"
    assert rows["felt01"]["split"] == "train" and rows["felt01"]["source"] == "synth"
    assert rows["felt01-sparse48"]["sampling"] == "sparse48"
    with unibtf.open(out / "felt01-sparse48.h5") as b, unibtf.open(out / "felt24-sparse48.h5") as c:
        assert len(b.sampling) == 48 and b.sampling != c.sampling  # one scan per draw
        v = b.to_array()
        assert np.isfinite(v).all() and v.min() >= 0 and v.max() > 0
        assert b.sampling == material_sampling("sparse48", "felt", 1)
    with unibtf.open(out / "felt01.h5") as b:
        assert b.sampling == Sampling.rings81()
    from PIL import Image

    sheet = np.asarray(Image.open(out / "previews" / "class-felt.png"))
    assert sheet.shape[1] >= 4 * 64 and sheet.std() > 5
    # a second run renders nothing (resume) and keeps every file
    stamps = {p: p.stat().st_mtime_ns for p in paths}
    build_database(out, texels=4, classes=["felt"], indices=[1, 24],
                   samplings=["rings81", "sparse48"], progress=False, workers=1)
    assert all(p.stat().st_mtime_ns == t for p, t in stamps.items())


def test_info_summarises_a_database(tmp_path, capsys):
    out = tmp_path / "db"
    build_database(out, texels=4, classes=["wood", "stone"], indices=[1, 12],
                   samplings=["sparse32"], progress=False, workers=1)
    assert cli_main(["info", str(out)]) in (0, None)
    text = capsys.readouterr().out
    assert "materials: 4" in text and "unibtf training database" in text
    assert "wood: 2 (1 train, 1 validation)" in text
    assert "synth: 4" in text and "sparse32: 4" in text and "4 x 4: 4" in text
    assert f"{4 * 16 * 32 * 3:,} RGB values" in text
    assert cli_main(["info", str(out), "--json"]) in (0, None)
    info = json.loads(capsys.readouterr().out)
    on_disk = sum(p.stat().st_size for p in out.glob("*.h5"))
    assert info["bytes on disk"].startswith(f"{on_disk:,} ")


def test_list_classes_names_every_class_and_its_sources(capsys):
    from unibtf.synth.classes import ALL_CLASSES, CLASSES

    assert cli_main(["make-database", "--list-classes"]) in (0, None)
    lines = capsys.readouterr().out.strip().splitlines()
    assert [ln.split()[0] for ln in lines] == list(ALL_CLASSES)
    for ln in lines:
        assert ln.split()[1].startswith("synth")
        assert ("(Bonn)" in ln) == (ln.split()[0] in CLASSES)


def test_cli_rejects_bad_build_arguments(tmp_path, capsys):
    def error(*argv: str) -> str:
        assert cli_main(["make-database", *argv]) == 2
        return capsys.readouterr().err

    assert "give OUT_DIR" in error()
    assert "--count must be" in error(str(tmp_path / "a"), "--count", "0")
    assert "unknown sampling 'dome9'" in error(str(tmp_path / "b"), "--sampling", "dome9")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "wood01-sparse32.h5").write_bytes(b"")  # ours: a killed build resumes
    (tmp_path / "c" / "thesis.tex").write_text("x")
    assert "thesis.tex" in error(str(tmp_path / "c"), "--count", "1")
    assert (tmp_path / "c" / "thesis.tex").read_text() == "x"


def test_mitsuba_materials_go_through_our_writers_and_resume(tmp_path):
    from unibtf.render.mitsuba import available

    ok, why = available()
    if not ok:
        pytest.skip(f"Mitsuba 3 unavailable: {why}")
    out = tmp_path / "db"
    build_database(out, texels=4, classes=["stone"], indices=[12], sources=["mitsuba"],
                   samplings=["rings81", "ubo2014", "sparse16"], spp=2, progress=False,
                   workers=1)
    rows = {e["name"]: e for e in load_database(out)}
    assert set(rows) == {"stone12-mitsuba", "stone12-mitsuba-ubo2014",
                         "stone12-mitsuba-sparse16"}
    assert all(e["source"] == "mitsuba" and e["split"] == "validation" for e in rows.values())
    formats = {}
    for name, e in rows.items():
        with unibtf.open(e["path"]) as b:  # the readers users' files go through
            formats[name] = unibtf.formats.describe(e["path"])["format"]
            v = b.to_array()
            assert b.height == 4 and np.isfinite(v).all() and v.max() > 0
        record = json.loads((out / f"{name}.material.json").read_text())
        assert record["source"] == "mitsuba" and record["spp"] == 2
    assert formats == {"stone12-mitsuba": "utia", "stone12-mitsuba-ubo2014": "ubo2014",
                       "stone12-mitsuba-sparse16": "container"}
    stamps = {p: p.stat().st_mtime_ns for p in out.iterdir() if p.name != "database.json"}
    build_database(out, texels=4, classes=["stone"], indices=[12], sources=["mitsuba"],
                   samplings=["rings81", "ubo2014", "sparse16"], spp=2, progress=False,
                   workers=1)
    assert {p: p.stat().st_mtime_ns for p in out.iterdir() if p.name != "database.json"} == stamps
    # a record that does not match this draw no longer vouches for its output: re-rendered
    (out / "stone12-mitsuba-sparse16.material.json").write_text("{}")
    build_database(out, texels=4, classes=["stone"], indices=[12], sources=["mitsuba"],
                   samplings=["sparse16"], spp=2, progress=False, workers=1)
    assert (out / "stone12-mitsuba-sparse16.h5").stat().st_mtime_ns != \
        stamps[out / "stone12-mitsuba-sparse16.h5"]
