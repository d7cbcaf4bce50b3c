"""`unibtf train` and `unibtf make-database` refuse meaningless arguments and unsafe
outputs with one line, before reading any data."""

from __future__ import annotations

import pytest

from unibtf.cli import main


@pytest.mark.parametrize("flags,expect", [
    (["--lr", "nan"], "lr must be a finite number"),
    (["--lr", "-1"], "lr must be a finite number"),
    (["--minutes", "nan"], "minutes must be a finite number"),
    (["--minutes", "0"], "minutes must be a finite number"),
    (["--epochs", "0"], "epochs must be >= 1"),
    (["--steps", "-3"], "steps must be >= 0"),
    (["--seed", "-1"], "seed must be in"),
    (["--threads", "2147483648"], "--threads must be"),
    (["--checkpoint-minutes", "inf"], "checkpoint_minutes must be"),
    (["--device", "gpu0"], "device must be a torch device"),
])
def test_train_refuses_bad_numbers(tiny_database, tmp_path, capsys, flags, expect):
    assert main(["train", str(tiny_database), "--run-dir", str(tmp_path / "r"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]
    assert not (tmp_path / "r").exists()


def test_train_refuses_a_run_dir_inside_the_database(tiny_database, capsys):
    before = sorted(p.name for p in tiny_database.iterdir())
    assert main(["train", str(tiny_database), "--run-dir", str(tiny_database / "run")]) == 2
    assert "inside" in capsys.readouterr().err
    assert sorted(p.name for p in tiny_database.iterdir()) == before


def test_make_database_resumes_a_build_killed_before_its_index(tmp_path, capsys):
    from train_fixtures import tiny_sampling

    from unibtf.synth import build_database
    from unibtf.synth.database import DATABASE_JSON

    out = tmp_path / "db"
    build_database(out, texels=4, sampling=tiny_sampling(), classes=("wood",), indices=(1,),
                   progress=False, workers=1)
    (out / DATABASE_JSON).unlink()  # killed after its containers, before the index
    assert main(["make-database", str(out), "--classes", "wood", "--indices", "1",
                 "--texels", "4", "--no-progress"]) == 0
    assert (out / DATABASE_JSON).is_file()


def test_make_database_refuses_a_folder_of_other_files(tmp_path, capsys):
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "wood01.h5").write_bytes(b"not ours")
    (mine / "holiday.jpg").write_bytes(b"also not ours")
    assert main(["make-database", str(mine), "--classes", "wood", "--indices", "1"]) == 2
    err = capsys.readouterr().err
    assert "not a unibtf database" in err and str(mine) in err
    assert (mine / "wood01.h5").read_bytes() == b"not ours"
    assert "holiday.jpg" in err


def test_an_unknown_validation_name_is_the_parameter_in_the_library_and_the_flag_in_the_cli(
        tmp_path, capsys):
    import numpy as np
    from train_fixtures import tiny_sampling

    from unibtf.btf import ArrayBtf, BtfMetadata
    from unibtf.errors import ParameterError
    from unibtf.formats.container import write_container
    from unibtf.train.file_database import build_file_database

    src = tmp_path / "scans"
    src.mkdir()
    s = tiny_sampling()
    for name in ("wool01", "wool02"):
        values = np.full((2, 2, len(s), 3), 0.25, np.float32)
        write_container(src / f"{name}.h5", ArrayBtf(values, s, BtfMetadata(name=name)))
    with pytest.raises(ParameterError) as e:
        build_file_database(tmp_path / "db", [src], validation=["wool09"])
    assert e.value.parameter == "validation"
    assert str(e.value) == "validation names no given material: ['wool09']"
    assert main(["make-database", str(tmp_path / "db2"), "--from", str(src),
                 "--validation", "wool09"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("--validation names no given material: ['wool09']")
    assert not (tmp_path / "db2" / "database.json").exists()
