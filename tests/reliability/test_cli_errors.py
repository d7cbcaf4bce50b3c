"""Bad arguments and operating-system failures end in one line, ``unibtf CMD: error:
PATH: what``, exit status 2, and no output: output paths the OS refuses, render
numbers that make no image (or would allocate without bound), codec JSON fields out
of range."""

from __future__ import annotations

import errno
import json
import os
import re
import time

import numpy as np
import pytest
import torch
from reliability_fixtures import TINY_CODEC, tiny_sampling

from unibtf.cli import main as cli_main
from unibtf.errors import UnibtfError
from unibtf.latent_io import write_latents
from unibtf.model import CodecConfig, UniversalCodec
from unibtf.model.codec import MAX_PARAMETERS


@pytest.fixture
def model(tmp_path):
    torch.manual_seed(0)
    UniversalCodec(TINY_CODEC).save(tmp_path / "tiny.safetensors")
    return tmp_path / "tiny.safetensors"


@pytest.fixture
def latents(tmp_path):
    lat = np.random.default_rng(1).normal(0, 0.3, (6, 6, 8)).astype(np.float32)
    return write_latents(tmp_path / "lat.npy", lat)


def _one_line_error(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith(f"unibtf {command}: error: ") and err.count("\n") == 1, err
    return err


# ------------------------------------------------------------------- output paths
def test_parent_that_is_a_file(tmp_path, latents, model, capsys):
    (tmp_path / "afile").write_text("x")
    rc = cli_main(["decode", str(latents), "--model", str(model), "-o",
                   str(tmp_path / "afile" / "out.png")])
    assert rc == 2
    err = _one_line_error(capsys, "decode")
    assert f"{tmp_path / 'afile'}: is a file, but a folder is needed here" in err


def test_convert_onto_an_existing_folder(tmp_path, capsys):
    from unibtf.btf import ArrayBtf, BtfMetadata
    from unibtf.formats.container import write_container

    s = tiny_sampling()
    src = write_container(tmp_path / "m.h5", ArrayBtf(np.full((3, 3, len(s), 3), 0.2, np.float32),
                                                      s, BtfMetadata(name="m")))
    folder = tmp_path / "taken.h5"
    folder.mkdir()
    assert cli_main(["convert", str(src), str(folder), "--no-progress"]) == 2
    err = _one_line_error(capsys, "convert")
    assert str(folder) in err and ".part" not in err
    assert folder.is_dir() and not list(folder.iterdir())


def test_read_only_file_system_is_one_line(tmp_path, latents, model, capsys, monkeypatch):
    """EROFS cannot be provoked without a mount (and chmod does not stop root), so the
    writer raises it exactly as the OS would."""
    import unibtf.latent_io as latent_io

    out = tmp_path / "ro" / "out.png"

    def refuse(path, *a, **k):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))

    monkeypatch.setattr(latent_io, "write_rgb_image", refuse)
    assert cli_main(["decode", str(latents), "--model", str(model), "-o", str(out)]) == 2
    err = _one_line_error(capsys, "decode")
    assert err.endswith(f"{out}: Read-only file system\n"), err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder(tmp_path, latents, model, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert cli_main(["decode", str(latents), "--model", str(model), "-o",
                         str(ro / "out.png")]) == 2
    finally:
        ro.chmod(0o755)
    assert "Permission denied" in _one_line_error(capsys, "decode")


# ---------------------------------------------------------------------- render
@pytest.mark.parametrize("args, message", [
    (["--tiling", "nan"], "tiling must be two finite numbers > 0"),
    (["--tiling", "2", "0"], "tiling must be two finite numbers > 0"),
    (["--tiling", "1", "2", "3"], "tiling takes one or two numbers"),
    (["--animate", "-1"], r"animate takes a frame count in 0\.\.3600"),
    (["--animate", "1000000"], r"animate takes a frame count in 0\.\.3600"),
    (["--animate", "3000", "--width", "1024", "--height", "1024"], "pixels in all"),
    (["--width", "100000", "--height", "100000"],
     r"image size must be whole numbers in 1\.\.16384"),
    (["--width", "8192", "--height", "8192"], "16,777,216 pixels"),
    (["--width", "0"], "image size"),
    (["--light-position", "nan", "0", "1"], "light position must be three finite numbers"),
    (["--light-position", "1", "2"], "light position must be three finite numbers"),
    (["--light", "directional", "--light-direction", "0", "0", "0"],
     "light direction must be a non-zero vector"),
    (["--light", "directional", "--light-direction", "0", "inf", "1"],
     "light direction must be three finite numbers"),
    (["--intensity", "nan"], "light intensity must be a finite number"),
    (["--exposure", "inf"], "exposure must be a finite number of stops"),
    (["--engine", "mitsuba", "--spp", "0"], r"spp must be a whole number in 1\.\.65536"),
])
def test_render_refuses_bad_numbers_before_rendering(tmp_path, latents, model, args, message,
                                                     capsys):
    out = tmp_path / "r.png"
    t = time.monotonic()
    rc = cli_main(["render", str(latents), "--model", str(model), "--no-progress", "-o",
                   str(out), *args])
    assert rc == 2
    assert time.monotonic() - t < 10  # refused, not attempted
    err = _one_line_error(capsys, "render")
    assert re.search(message, err), err
    assert not out.exists() and not (tmp_path / "r.gif").exists()


def test_render_still_renders_good_numbers(tmp_path, latents, model, capsys):
    out = tmp_path / "ok.png"
    assert cli_main(["render", str(latents), "--model", str(model), "--no-progress",
                     "--width", "24", "--height", "16", "--tiling", "2", "3",
                     "--light-position", "0.5", "0.5", "2", "-o", str(out)]) == 0
    from PIL import Image

    img = np.asarray(Image.open(out))
    assert img.shape == (16, 24, 3) and img.max() > 0


@pytest.mark.parametrize("args, message", [
    (["--light", "45", "nan"], "--light takes finite angles"),
    (["--view", "inf", "0"], "--view takes"),
    (["--exposure", "nan"], "--exposure must be a finite number > 0"),
    (["--exposure", "0"], "--exposure must be a finite number > 0"),
])
def test_decode_refuses_bad_numbers(tmp_path, latents, model, args, message, capsys):
    out = tmp_path / "d.png"
    assert cli_main(["decode", str(latents), "--model", str(model), "-o", str(out), *args]) == 2
    assert message in _one_line_error(capsys, "decode")
    assert not out.exists()


# ---------------------------------------------------------------- codec records
def _edited_model(tmp_path, model, edit):
    record = json.loads(model.with_suffix(".json").read_text())
    edit(record)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(model.read_bytes())
    bad.with_suffix(".json").write_text(json.dumps(record))
    return bad


@pytest.mark.parametrize("edit, message", [
    (lambda r: r["config"].update(latent_size=-1),
     r"latent_size must be an integer in \[1, 1024\], got -1"),
    (lambda r: r["config"].update(angular_width=10 ** 9), "angular_width must be an integer"),
    (lambda r: r["config"].update(decoder_hidden=4096, decoder_layers=32),
     f"more than the {MAX_PARAMETERS:,}"),
    (lambda r: r["config"].update(encoder_hidden=2.5), "encoder_hidden must be an integer"),
    (lambda r: r["config"].update(angular_layers=True), "angular_layers must be an integer"),
    (lambda r: r["config"].update(latent_size="8"), "latent_size must be an integer"),
    (lambda r: r.update(config=[1, 2]), "'config' must be an object"),
    (lambda r: r.pop("preprocessing"), "'preprocessing' must be an object"),
    (lambda r: r["preprocessing"].update(sigma=float("nan")), "'sigma' must be a finite number"),
    (lambda r: r["preprocessing"].update(eps=-1.0), "eps and sigma must be > 0"),
    (lambda r: r["preprocessing"].pop("mu"), "'mu' must be a finite number"),
])
def test_codec_json_fields_are_range_checked(tmp_path, latents, model, edit, message, capsys,
                                             monkeypatch):
    bad = _edited_model(tmp_path, model, edit)
    allocated = []
    real_init = UniversalCodec.__init__

    def counting_init(self, *a, **k):
        allocated.append(1)
        real_init(self, *a, **k)

    monkeypatch.setattr(UniversalCodec, "__init__", counting_init)
    assert cli_main(["decode", str(latents), "--model", str(bad), "-o",
                     str(tmp_path / "o.png")]) == 2
    err = _one_line_error(capsys, "decode")
    assert str(bad.with_suffix(".json")) in err and re.search(message, err), err
    assert not allocated  # refused before any network was built


def test_config_ranges_hold_for_direct_construction():
    with pytest.raises(UnibtfError, match="latent_size"):
        CodecConfig(latent_size=0)
    with pytest.raises(UnibtfError, match="weights"):
        CodecConfig(angular_width=8192, encoder_hidden=4096)
    cfg = CodecConfig(latent_size=np.int64(16))  # numpy integers are fine, stored as int
    assert type(cfg.latent_size) is int and cfg.parameter_count() < MAX_PARAMETERS
    n = sum(p.numel() for n_, p in UniversalCodec(TINY_CODEC).named_parameters()
            if not n_.endswith("bias"))
    assert n == TINY_CODEC.parameter_count()
