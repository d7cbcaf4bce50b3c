"""Outputs never destroy inputs or user files (issue 16, items 2 and 4): an ``-o`` that
is, contains or lies inside an input is refused before any work, and ``export``
replaces only a package of its own, and only with --force. Every refused case checks
that the input and the victim are unchanged byte for byte."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest
import torch
from PIL import Image
from reliability_fixtures import tree_snapshot

import unibtf
from unibtf.cli import main
from unibtf.errors import UnibtfError
from unibtf.export.package import export_material, load_material_package, package_foreign_reason
from unibtf.latent_io import read_latents, write_latents
from unibtf.model import model_preset
from unibtf.output_paths import check_outputs


def _codec():
    torch.manual_seed(0)
    return unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval()


@pytest.fixture
def model(tmp_path):
    path = tmp_path / "model.safetensors"
    _codec().save(path)
    return path


@pytest.fixture
def latents(tmp_path):
    lat = np.random.default_rng(1).normal(0, 1, (5, 4, 8)).astype(np.float32)
    return write_latents(tmp_path / "lat.npy", lat, {"name": "wool"})


@pytest.fixture
def utia(tmp_path):
    """A UTIA folder: 3 lights x 2 views of 5 x 4 random PNGs."""
    root = tmp_path / "utia"
    root.mkdir()
    rng = np.random.default_rng(2)
    for tv, pv in ((0, 0), (45, 90)):
        for tl, pl in ((0, 0), (30, 0), (60, 240)):
            buf = io.BytesIO()
            Image.fromarray(rng.integers(0, 256, (5, 4, 3), dtype=np.uint8)).save(buf, "PNG")
            (root / f"tl{tl:03d}_pl{pl:03d}_tv{tv:03d}_pv{pv:03d}.png").write_bytes(buf.getvalue())
    with unibtf.open(root) as btf:  # a real UTIA folder
        assert (btf.height, btf.width, len(btf.sampling)) == (5, 4, 6)
    return root


def _export(*args):
    return main(["export", *map(str, args), "--no-onnx", "--no-progress"])


def test_export_leaves_an_unrelated_folder_untouched(tmp_path, latents, model, capsys):
    victim = tmp_path / "victim"
    (victim / "sub").mkdir(parents=True)
    (victim / "notes.txt").write_text("mine")
    (victim / "sub" / "data.bin").write_bytes(b"\x00\x01\x02")
    before = tree_snapshot(victim)
    for force in ([], ["--force"]):
        assert _export(latents, "--model", model, "-o", victim, *force) == 2
        err = capsys.readouterr().err
        assert "victim" in err and "not a material package" in err and "no package.json" in err
        assert tree_snapshot(victim) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lat.npy", "lat.npy.json",
                                                          "model.json", "model.safetensors",
                                                          "victim"]


def test_export_leaves_an_unrelated_file_untouched(tmp_path, latents, model, capsys):
    victim = tmp_path / "victim.txt"
    victim.write_text("mine")
    assert _export(latents, "--model", model, "-o", victim, "--force") == 2
    assert "is not a folder" in capsys.readouterr().err
    assert victim.read_text() == "mine"


def test_export_onto_its_utia_input_is_refused(utia, model, capsys):
    before = tree_snapshot(utia)
    assert _export(utia, "--model", model, "-o", utia, "--force") == 2
    assert "the output is the input" in capsys.readouterr().err
    assert tree_snapshot(utia) == before


def test_export_onto_its_latent_file_is_refused(latents, model, capsys):
    before = tree_snapshot(latents)
    assert _export(latents, "--model", model, "-o", latents, "--force") == 2
    assert "the output is the input" in capsys.readouterr().err
    assert latents.is_file() and tree_snapshot(latents) == before


def test_export_inside_its_input_is_refused(utia, model, capsys):
    before = tree_snapshot(utia)
    assert _export(utia, "--model", model, "-o", utia / "pkg") == 2
    assert "lies inside the input" in capsys.readouterr().err
    assert tree_snapshot(utia) == before and not (utia / "pkg").exists()


def test_export_into_a_folder_holding_its_input_is_refused(tmp_path, model, capsys):
    work = tmp_path / "work"
    lat = write_latents(work / "lat.npy", np.zeros((3, 3, 8), np.float32))
    before = tree_snapshot(work)
    assert _export(lat, "--model", model, "-o", work, "--force") == 2
    assert "contains the input" in capsys.readouterr().err
    assert tree_snapshot(work) == before


def test_a_symlink_to_the_input_is_seen_through(tmp_path, utia, model, capsys):
    link = tmp_path / "link"
    link.symlink_to(utia, target_is_directory=True)
    before = tree_snapshot(utia)
    assert _export(utia, "--model", model, "-o", link, "--force") == 2
    assert "the output is the input" in capsys.readouterr().err
    assert tree_snapshot(utia) == before and link.is_symlink()


def test_force_replaces_only_our_own_package(tmp_path, latents, model, capsys):
    pkg = tmp_path / "pkg"
    assert _export(latents, "--model", model, "-o", pkg) == 0
    first = tree_snapshot(pkg)
    other = write_latents(tmp_path / "other.npy", np.full((5, 4, 8), 0.5, np.float32))

    assert _export(other, "--model", model, "-o", pkg) == 2  # ours, but no --force
    assert "a material package exists there; pass --force" in capsys.readouterr().err
    assert tree_snapshot(pkg) == first

    assert _export(other, "--model", model, "-o", pkg, "--force") == 0
    np.testing.assert_array_equal(load_material_package(pkg).latents, read_latents(other)[0])

    (pkg / "reference").mkdir()
    (pkg / "reference" / "my_photo.png").write_bytes(b"not ours")
    second = tree_snapshot(pkg)
    assert _export(latents, "--model", model, "-o", pkg, "--force") == 2
    assert "reference/my_photo.png is not one of its files" in capsys.readouterr().err
    assert tree_snapshot(pkg) == second
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_an_empty_folder_is_written_without_force(tmp_path, latents, model):
    (tmp_path / "empty").mkdir()
    assert _export(latents, "--model", model, "-o", tmp_path / "empty") == 0
    assert load_material_package(tmp_path / "empty").name == "wool"


def test_the_library_refuses_as_the_cli_does(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "a.txt").write_text("mine")
    lat = np.zeros((3, 3, 8), np.float32)
    with pytest.raises(UnibtfError, match="victim.*not a material package"):
        export_material(_codec(), lat, victim, onnx=False, replace=True)
    assert (victim / "a.txt").read_text() == "mine"
    pkg = export_material(_codec(), lat, tmp_path / "pkg", onnx=False)
    assert package_foreign_reason(pkg) is None
    with pytest.raises(UnibtfError, match="replace=True"):
        export_material(_codec(), lat, pkg, onnx=False)
    (pkg / "package.json").write_text('{"format": "something-else"}')
    assert "not a unibtf-material-package manifest" in package_foreign_reason(pkg)


@pytest.fixture
def exr_latents(tmp_path):
    lat = np.random.default_rng(3).normal(0, 1, (5, 4, 8)).astype(np.float32)
    return write_latents(tmp_path / "lat.exr", lat)


def test_decode_onto_its_input_is_refused(tmp_path, exr_latents, model, capsys):
    before = tree_snapshot(exr_latents)
    hard = tmp_path / "hard.exr"
    os.link(exr_latents, hard)  # a second name of the same file: compared by inode
    for out in (exr_latents, hard):
        assert main(["decode", str(exr_latents), "--model", str(model), "-o", str(out)]) == 2
        assert "the output is the input" in capsys.readouterr().err
    assert tree_snapshot(exr_latents) == before
    assert main(["decode", str(exr_latents), "--model", str(model), "-o",
                 str(tmp_path / "img.exr")]) == 0  # a fresh name works
    assert tree_snapshot(exr_latents) == before


def test_render_onto_its_input_is_refused(exr_latents, model, capsys):
    before = tree_snapshot(exr_latents)
    assert main(["render", str(exr_latents), "--model", str(model), "--width", "8",
                 "--height", "8", "--no-progress", "-o", str(exr_latents)]) == 2
    assert "the output is the input" in capsys.readouterr().err
    assert tree_snapshot(exr_latents) == before


def test_encode_onto_its_model_and_convert_into_its_input_are_refused(tmp_path, utia, model,
                                                                      capsys):
    before_model, before_utia = tree_snapshot(model), tree_snapshot(utia)
    assert main(["encode", str(utia), "--model", str(model), "-o", str(model),
                 "--no-progress"]) == 2
    assert "the output is the input" in capsys.readouterr().err
    assert main(["convert", str(utia), str(utia / "utia.h5"), "--no-progress"]) == 2
    assert "lies inside the input" in capsys.readouterr().err
    assert tree_snapshot(model) == before_model and tree_snapshot(utia) == before_utia


def test_check_outputs_skips_what_is_not_a_path(tmp_path):
    out = tmp_path / "out.png"
    check_outputs([out, None], ["synth:wood:12", "default", None, tmp_path / "missing.h5"])
    with pytest.raises(UnibtfError, match="out.png: the output is the input"):
        out.write_bytes(b"x")
        check_outputs([out], ["synth:wood:12", out])
