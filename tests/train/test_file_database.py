"""Databases from users' own BTF files (`unibtf make-database --from`) and `--init`."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from PIL import Image
from train_fixtures import analytic_material, tiny_sampling

from unibtf import UniversalCodec
from unibtf.btf import ArrayBtf, BtfMetadata
from unibtf.cli import main
from unibtf.errors import UnibtfError
from unibtf.formats.container import write_container
from unibtf.formats.dfmf_writer import write_dfmf
from unibtf.model import model_preset
from unibtf.preprocess import LogStandardize
from unibtf.train import train
from unibtf.train.data import TrainingSet, read_database
from unibtf.train.file_database import build_file_database, class_from_name
from unibtf.train.loop import TrainingObjective, step_inputs
from unibtf.train.recipes import recipe

UTIA_LIGHTS = [(0, 0), (30, 0), (30, 120), (60, 240)]
UTIA_VIEWS = [(0, 0), (45, 90), (75, 300)]


def write_utia_folder(root, seed: int, size: int = 6):
    """A UTIA image folder: one sRGB PNG per (light, view), named tlTTT_plPPP_tvTTT_pvPPP."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True)
    for tv, pv in UTIA_VIEWS:
        for tl, pl in UTIA_LIGHTS:
            px = rng.integers(20, 236, (size, size, 3), dtype=np.uint8)
            Image.fromarray(px).save(root / f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}.png")
    return root


def material(seed: int, name: str, size: int = 6) -> ArrayBtf:
    s = tiny_sampling()
    return ArrayBtf(analytic_material(seed, size, s), s, BtfMetadata(name=name))


@pytest.fixture
def user_files(tmp_path):
    """Own files in three formats, in a folder of their own: DFMF, UTIA, containers."""
    src = tmp_path / "scans"
    src.mkdir()
    write_dfmf(src / "wool01.btf", material(1, "wool01"), ncomp=8)
    write_dfmf(src / "wool02.btf", material(2, "wool02"), ncomp=8)
    write_utia_folder(src / "tile01", seed=3)
    write_utia_folder(src / "tile02", seed=4)
    write_container(src / "wool03.h5", material(5, "wool03"))
    (src / "README.txt").write_text("scanned on the dome\n")  # not a BTF: skipped
    return src


def test_database_from_dfmf_utia_and_container_files_trains_two_steps(user_files, tmp_path):
    db = tmp_path / "db"
    entries = build_file_database(db, [user_files], validation=["wool03", "tile02"])
    by = {e["name"]: e for e in entries}
    assert sorted(by) == ["tile01", "tile02", "wool01", "wool02", "wool03"]
    assert {by[n]["format"] for n in by} == {"ubo2014", "utia", "container"}
    assert by["tile01"]["class"] == "tile" and by["wool02"]["class"] == "wool"
    assert by["wool03"]["split"] == "validation" and by["wool01"]["split"] == "train"
    assert all(e["referenced"] for e in entries)
    assert not list(db.glob("*.h5"))  # referenced, not copied
    assert (db / by["wool01"]["file"]).resolve() == (user_files / "wool01.btf").resolve()
    codec = train(db, tmp_path / "run", recipe="cpu", model="cpu", latent_size=8, steps=2,
                  progress=False)
    t = codec.training_record
    assert t["steps"] == 2 and np.isfinite(t["final_validation_mse_x1e4"])
    assert set(t["validation_mse_x1e4"]) == {"wool03", "tile02"}


def test_procedural_and_own_materials_mix_in_one_database(user_files, tmp_path):
    from unibtf.synth import build_database

    db = tmp_path / "db"
    build_database(db, texels=4, sampling=tiny_sampling(), classes=("felt",), indices=(1, 12),
                   progress=False, workers=1)
    build_file_database(db, [user_files / "wool01.btf", user_files / "tile01"])
    names = {e.name: e.split for e in read_database(db)}
    assert names == {"felt01": "train", "felt12": "validation", "wool01": "train",
                     "tile01": "train"}
    codec = train(db, tmp_path / "run", recipe="cpu", model="cpu", latent_size=8, steps=2,
                  progress=False)
    assert codec.training_record["steps"] == 2


def test_labels_csv_sets_class_and_split_and_copy_converts(user_files, tmp_path):
    labels = tmp_path / "labels.csv"
    labels.write_text("name,class,split\nwool01,knit,validation\ntile01,ceramic\n")
    db = tmp_path / "db"
    entries = build_file_database(db, [user_files], labels=labels, copy=True)
    by = {e["name"]: e for e in entries}
    assert (by["wool01"]["class"], by["wool01"]["split"]) == ("knit", "validation")
    assert (by["tile01"]["class"], by["tile01"]["split"]) == ("ceramic", "train")
    assert by["wool02"]["class"] == "wool"  # no row: from the file name
    assert all(not e["referenced"] and (db / e["file"]).is_file() for e in entries)
    import unibtf

    with unibtf.open(db / "wool01.h5") as copied, unibtf.open(user_files / "wool01.btf") as orig:
        np.testing.assert_allclose(copied.texels([2], [3]), orig.texels([2], [3]),
                                   rtol=2e-3, atol=1e-4)  # float16 container


def test_twelfth_of_each_class_is_validation_by_default(tmp_path):
    src = tmp_path / "scans"
    src.mkdir()
    for i in range(1, 14):
        write_container(src / f"leather{i:02d}.h5", material(i, f"leather{i:02d}", size=2))
    entries = build_file_database(tmp_path / "db", [src])
    val = [e["name"] for e in entries if e["split"] == "validation"]
    assert val == ["leather12"]


@pytest.mark.parametrize("case", ["missing", "unreadable", "csv_unknown", "duplicate"])
def test_bad_inputs_give_one_line_errors_naming_the_file(user_files, tmp_path, capsys, case):
    db = tmp_path / "db"
    args = ["make-database", str(db), "--from"]
    if case == "missing":
        target = tmp_path / "nowhere.btf"
        args += [str(target)]
    elif case == "unreadable":
        target = user_files / "broken.btf"
        target.write_bytes(b"!DFMF08FCR" + b"\0" * 20)
        args += [str(target)]
    elif case == "csv_unknown":
        target = tmp_path / "labels.csv"
        target.write_text("wool01,knit\nwoll02,knit\n")
        args += [str(user_files / "wool01.btf"), "--labels", str(target)]
    else:
        other = tmp_path / "other"
        other.mkdir()
        write_container(other / "wool01.h5", material(9, "wool01"))
        target = other / "wool01.h5"
        args += [str(user_files / "wool01.btf"), str(target)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and target.name in err[0] and "Traceback" not in err[0]
    assert not (db / "database.json").exists()


def test_class_from_file_names():
    assert class_from_name("carpet01_resampled_W400xH400_L151xV151") == ("carpet", 1)
    assert class_from_name("Wool") == ("wool", None)
    assert class_from_name("1234") == ("unknown", None)


def test_init_loads_weights_exactly_first_loss_equals_parent_loss(tiny_database, tmp_path):
    torch.manual_seed(7)
    parent = UniversalCodec(model_preset("cpu", latent_size=8),
                            LogStandardize(eps=1e-3, mu=-2.5, sigma=1.7))
    with torch.no_grad():
        for p in parent.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = parent.save(tmp_path / "parent.safetensors")
    codec = train(tiny_database, tmp_path / "run", recipe="finetune", init=path, steps=2,
                  seed=3, progress=False)
    assert codec.preprocessing.to_dict() == parent.preprocessing.to_dict()
    assert codec.config == parent.config
    rec = codec.training_record
    assert rec["parent"]["model"] == path.name
    # the loss of the parent itself on the trainer's first batch
    tset = TrainingSet.from_database(tiny_database, recipe("finetune"), seed=3,
                                     preprocessing=parent.preprocessing)
    full = tset.batch(0, 0, 0)
    group = tset.train.groups[full.group]
    inputs = step_inputs(group, full, torch.device("cpu"))
    pairs = group.n if full.loss_pairs is None else full.loss_pairs.shape[1]
    with torch.no_grad():
        expected = float(
            TrainingObjective(parent, recipe("finetune").loss)(*inputs, len(full) * pairs * 3)
        )
    assert rec["first_step_loss"] == pytest.approx(expected, rel=1e-6)
    # and a randomly initialised run of the same settings starts elsewhere
    fresh = train(tiny_database, tmp_path / "fresh", recipe="finetune", model="cpu",
                  latent_size=8, steps=1, seed=3, progress=False)
    assert abs(fresh.training_record["first_step_loss"] - expected) > 1e-3


def test_init_default_records_the_shipped_parent_in_the_model_card(tiny_database, tmp_path):
    from unibtf.train.model_card import model_card_markdown

    codec = train(tiny_database, tmp_path / "run", recipe="finetune", init="default",
                  latent_size=8, steps=1, progress=False)
    assert codec.config.latent_size == 8
    assert codec.training_record["parent"]["model"] == "default (shipped cpu_k8)"
    card = model_card_markdown([tmp_path / "run" / "model.safetensors"])
    assert "parent model (--init): default (shipped cpu_k8)" in card


RSS_SCRIPT = textwrap.dedent("""
    import json, sys
    import numpy as np
    from unibtf.formats.dfmf_writer import write_dfmf_factors
    from unibtf.sampling import Sampling, directions_from_degrees
    from unibtf.train import train
    from unibtf.train.file_database import build_file_database

    root, side = sys.argv[1], int(sys.argv[2])
    theta = [0] + [20] * 7 + [45] * 8 + [70] * 8            # 24 directions
    phi = [0] + [i * 360 / 7 for i in range(7)] + [i * 45 for i in range(8)] * 2
    d = directions_from_degrees(theta, phi)
    s = Sampling.product(d, d, name="rss576")
    rng = np.random.default_rng(0)
    n, t, nc = len(s), side * side, 4
    factors = [(rng.random((n, nc)).astype(np.float32) * 0.5 + 0.1,
                np.ones(nc, np.float32), rng.random((t, nc)).astype(np.float32) * 0.3)
               for _ in range(3)]
    write_dfmf_factors(f"{root}/scan01.btf", s, side, side, factors, scalar=4)
    write_dfmf_factors(f"{root}/scan02.btf", s, side, side, factors, scalar=4)
    build_file_database(f"{root}/db", [f"{root}/scan01.btf", f"{root}/scan02.btf"],
                        validation=["scan02"], max_texels=512)
    codec = train(f"{root}/db", f"{root}/run", recipe="cpu", model="cpu", latent_size=8,
                  steps=2, progress=False)
    from unibtf.process_memory import peak_rss_mib
    print(json.dumps({"rss_mib": peak_rss_mib(),
                      "steps": codec.training_record["steps"]}))
""")


@pytest.mark.slow
def test_referenced_400x400_file_is_never_loaded_whole(tmp_path):
    def peak(side):
        root = tmp_path / f"s{side}"
        root.mkdir()
        r = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(root), str(side)],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        return json.loads(r.stdout.strip().splitlines()[-1])

    small, big = peak(24), peak(400)
    assert small["steps"] == big["steps"] == 2
    whole_mib = 400 * 400 * 576 * 3 * 4 / 2**20  # one material decoded as float32: 1,055 MiB
    # the 400 x 400 run reads 512 texels per material, like the 24 x 24 one; decoding it
    # whole would add >= 1 GiB
    assert big["rss_mib"] - small["rss_mib"] < 0.15 * whole_mib, (small, big)


def test_negative_dfmf_reconstructions_are_clamped_not_nan(tmp_path):
    """A factorised file's reconstruction dips below 0 where the material is dark;
    log(x + eps) of it would be NaN, so the trainer clamps to 0 (as the encoder does)."""
    s = tiny_sampling()
    rng = np.random.default_rng(0)  # full-rank, mostly dark: a rank-2 DFMF undershoots
    v = (rng.gamma(0.3, 0.05, (6, 6, len(s), 3))).astype(np.float32)
    src = tmp_path / "scans"
    src.mkdir()
    for name in ("dark01", "dark02"):
        write_dfmf(src / f"{name}.btf", ArrayBtf(v, s, BtfMetadata(name=name)), ncomp=2)
    import unibtf

    with unibtf.open(src / "dark01.btf") as b:
        assert b.texels(np.arange(6), np.arange(6)).min() < 0  # the premise
    build_file_database(tmp_path / "db", [src], validation=["dark02"])
    with pytest.warns(UserWarning, match="clamped"):
        codec = train(tmp_path / "db", tmp_path / "run", recipe="cpu", model="cpu",
                      latent_size=8, steps=3, progress=False)
    t = codec.training_record
    assert np.isfinite(t["final_train_loss"]) and np.isfinite(t["final_validation_mse_x1e4"])


def test_a_diverging_run_stops_with_an_error_instead_of_saving_nan(tiny_database, tmp_path):
    with pytest.raises(UnibtfError, match="non-finite"):
        train(tiny_database, tmp_path / "run", recipe="cpu", model="cpu", latent_size=8,
              steps=40, lr=1e30, progress=False)
    assert not (tmp_path / "run" / "model.safetensors").exists()
