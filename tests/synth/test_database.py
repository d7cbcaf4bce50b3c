"""build_database / load_database / `unibtf make-database`: files, index, resume, progress."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import unibtf
from unibtf import Sampling, UnibtfError
from unibtf.cli import main as cli_main
from unibtf.sampling import directions_from_degrees
from unibtf.synth import build_database, load_database, make_material


@pytest.fixture(scope="module")
def tiny_sampling() -> Sampling:
    d = directions_from_degrees([0, 45, 45, 75], [0, 0, 180, 90])
    return Sampling.product(d, d, name="tiny4")


def test_build_writes_containers_index_and_previews(tmp_path, tiny_sampling, capsys):
    paths = build_database(tmp_path / "db", texels=8, sampling=tiny_sampling,
                           classes=["felt", "fabric"], indices=[1, 12], preview=True,
                           progress=True, workers=1)
    err = capsys.readouterr().err
    assert "material" in err and "4/4" in err  # the tqdm bar over materials
    assert [p.name for p in paths] == ["felt01.h5", "felt12.h5", "fabric01.h5", "fabric12.h5"]
    entries = load_database(tmp_path / "db")
    assert [e["name"] for e in entries] == ["felt01", "felt12", "fabric01", "fabric12"]
    e = entries[3]
    assert e["class"] == "fabric" and e["index"] == 12 and e["split"] == "validation"
    assert e["texels"] == 8 and e["sampling"] == "tiny4" and e["file"] == "fabric12.h5"
    assert os.path.isabs(e["path"])
    with unibtf.open(e["path"]) as b:
        assert b.stored_dtype == np.float16
        assert b.metadata.split == "validation" and b.metadata.material_class == "fabric"
        ref = make_material("fabric", 12, texels=8, sampling=tiny_sampling).values
        got = b.to_array()
        np.testing.assert_allclose(got, ref, rtol=1e-3, atol=1e-6)  # float16 storage
    from PIL import Image

    png = Image.open(tmp_path / "db" / "previews" / "fabric12.png")
    assert png.size[0] > 4 * 8 * 4 and png.mode == "RGB"
    assert np.asarray(png).std() > 5  # not a blank sheet


def test_build_resumes_and_rebuilds_only_bad_files(tmp_path, tiny_sampling):
    out = tmp_path / "db"
    build_database(out, texels=6, sampling=tiny_sampling, classes=["stone"], indices=[1, 2],
                   progress=False, workers=1)
    ok, bad = out / "stone01.h5", out / "stone02.h5"
    stamp = ok.stat().st_mtime_ns
    bad.write_bytes(b"truncated")  # a killed build cannot leave this, but a user might
    build_database(out, texels=6, sampling=tiny_sampling, classes=["stone"], indices=[1, 2],
                   progress=False, workers=1)
    assert ok.stat().st_mtime_ns == stamp  # skipped
    with unibtf.open(bad) as b:  # rebuilt
        assert b.metadata.name == "stone02"
    # a different texel count is a different database: rebuilt, not reused
    build_database(out, texels=4, sampling=tiny_sampling, classes=["stone"], indices=[1],
                   progress=False, workers=1)
    with unibtf.open(ok) as b:
        assert b.height == 4
    assert not list(out.glob("*.part"))
    # the index keeps both entries, merged
    assert [e["name"] for e in json.loads((out / "database.json").read_text())] == \
        ["stone01", "stone02"]


@pytest.mark.slow
def test_parallel_build_matches_serial(tmp_path, tiny_sampling):
    build_database(tmp_path / "a", texels=6, sampling=tiny_sampling, classes=["wood"],
                   indices=[1, 2], progress=False, workers=1, dtype="float32")
    build_database(tmp_path / "b", texels=6, sampling=tiny_sampling, classes=["wood"],
                   indices=[1, 2], progress=False, workers=2, dtype="float32")
    for name in ("wood01.h5", "wood02.h5"):
        with unibtf.open(tmp_path / "a" / name) as a, unibtf.open(tmp_path / "b" / name) as b:
            assert a.to_array().tobytes() == b.to_array().tobytes()


def test_load_database_errors_name_the_folder(tmp_path):
    with pytest.raises(UnibtfError, match="no database index"):
        load_database(tmp_path)
    (tmp_path / "database.json").write_text(json.dumps([{"name": "x", "file": "x.h5"}]))
    with pytest.raises(UnibtfError, match="missing"):
        load_database(tmp_path)


def test_bad_class_is_a_clear_error(tmp_path):
    with pytest.raises(UnibtfError, match="unknown material class 'marble'"):
        build_database(tmp_path, classes=["marble"], progress=False)
    with pytest.raises(UnibtfError, match="unknown sampling 'dome2'"):
        build_database(tmp_path, classes=["wood"], samplings=["dome2"], progress=False)
    with pytest.raises(UnibtfError, match="unknown source"):
        build_database(tmp_path, classes=["wood"], sources=["blender"], progress=False)
    assert not (tmp_path / "database.json").exists()


def test_cli_make_database(tmp_path, capsys):
    rc = cli_main(["make-database", str(tmp_path / "db"), "--texels", "4", "--classes", "carpet",
                   "--indices", "3", "--no-progress", "--workers", "1", "--preview"])
    assert rc in (0, None)
    out = capsys.readouterr().out
    assert "database.json" in out
    entries = load_database(tmp_path / "db")
    assert [e["name"] for e in entries] == ["carpet03"]
    assert entries[0]["sampling"] == "rings81"
    assert (tmp_path / "db" / "previews" / "carpet03.png").is_file()
