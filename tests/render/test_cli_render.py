"""``unibtf render`` end to end on a random-weight model and a tiny procedural material."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import unibtf
from unibtf.cli import main
from unibtf.render.tonemap import read_exr


@pytest.fixture(scope="module")
def model_and_latents(tmp_path_factory):
    d = tmp_path_factory.mktemp("render_cli")
    torch.manual_seed(0)
    codec = unibtf.UniversalCodec(unibtf.model.model_preset("cpu", latent_size=8))
    codec.save(d / "model.safetensors")
    lat = np.random.default_rng(0).normal(size=(8, 8, 8)).astype(np.float32)
    np.save(d / "lat.npy", lat)
    return d


def test_render_cli_png_exr_and_compare(model_and_latents, tmp_path, capsys):
    d = model_and_latents
    m = str(d / "model.safetensors")
    assert main(["render", str(d / "lat.npy"), "--model", m, "--width", "40", "--height", "32",
                 "--shape", "cylinder", "--tiling", "2", "3", "-o", str(tmp_path / "c.exr")]) == 0
    img = read_exr(tmp_path / "c.exr")
    assert img.shape == (32, 40, 3) and np.isfinite(img).all() and img.max() > 0
    assert main(["render", "synth:felt:12:8", "--model", m, "--width", "32", "--height", "32",
                 "--compare", "--light", "directional", "--camera", "orthographic",
                 "--no-progress", "-o", str(tmp_path / "cmp.png")]) == 0
    assert Image.open(tmp_path / "cmp.png").size == (64, 32)
    out = capsys.readouterr().out
    assert "relative RMSE" in out and "wrote" in out


def test_render_cli_animation_and_errors(model_and_latents, tmp_path, capsys):
    d = model_and_latents
    m = str(d / "model.safetensors")
    assert main(["render", str(d / "lat.npy"), "--model", m, "--width", "24", "--height", "24",
                 "--animate", "3", "--no-progress", "-o", str(tmp_path / "anim.gif")]) == 0
    assert Image.open(tmp_path / "anim.gif").n_frames == 3
    assert len(list((tmp_path / "anim_frames").glob("frame_*.png"))) == 3
    capsys.readouterr()
    rc = main(["render", str(d / "lat.npy"), "--model", m, "--compare",
               "-o", str(tmp_path / "x.png")])
    assert rc != 0
    assert "needs a BTF" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
