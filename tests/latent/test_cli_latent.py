"""``unibtf mipmap / synthesize / tsne / blend`` end to end on a random-weight model."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

import unibtf
from unibtf.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("latent_cli")
    torch.manual_seed(0)
    unibtf.UniversalCodec(unibtf.model.model_preset("cpu", latent_size=4)).save(d / "m.safetensors")
    rng = np.random.default_rng(0)
    for i in range(3):
        np.save(d / f"wood{i:02d}.npy", (i + 0.2 * rng.normal(size=(8, 8, 4))).astype(np.float32))
    return d


def test_latent_commands(files, tmp_path, capsys):
    m = str(files / "m.safetensors")
    src = str(files / "wood00.npy")
    assert main(["mipmap", src, "--model", m, "-o", str(tmp_path / "mip"), "--write-levels"]) == 0
    rec = json.loads((tmp_path / "mip" / "mip_errors.json").read_text())
    assert [lv["size"] for lv in rec["levels"]] == [[8, 8], [4, 4], [2, 2], [1, 1]]
    assert (tmp_path / "mip" / "level_3.exr").is_file()
    assert main(["synthesize", src, "--model", m, "--factor", "2", "--pixels", "32",
                 "-o", str(tmp_path / "q")]) == 0
    assert Image.open(tmp_path / "q" / "fig10.png").size == (68, 32)
    assert main(["tsne", *(str(files / f"wood{i:02d}.npy") for i in range(3)),
                 "--per-material", "20", "-o", str(tmp_path / "t.png")]) == 0
    assert json.loads((tmp_path / "t.json").read_text())["texels"] == 60
    assert main(["blend", src, str(files / "wood01.npy"), "--model", m, "--t", "0.3",
                 "-o", str(tmp_path / "b.exr"), "--latents-out", str(tmp_path / "b.npy")]) == 0
    np.testing.assert_allclose(np.load(tmp_path / "b.npy"),
                               0.7 * np.load(src) + 0.3 * np.load(files / "wood01.npy"),
                               atol=1e-6)
    out = capsys.readouterr().out
    assert out.count("wrote") >= 6
