"""The viewer page in headless chromium: an exported package renders without console
errors (plain, A/B split, from a zip), and a corrupted package shows an error element."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch
from PIL import Image

import unibtf
from unibtf.cli import main
from unibtf.formats.container import write_container
from unibtf.model import model_preset

WAIT = "window.viewerState.refined || window.viewerState.error"


@pytest.fixture(scope="module")
def exported(served_root, tmp_path_factory):
    """A package written by `unibtf export` from a small BTF, served at packages/good/."""
    root, base = served_root
    work = tmp_path_factory.mktemp("export")
    torch.manual_seed(0)
    codec = unibtf.UniversalCodec(model_preset("cpu", latent_size=8))
    codec.save(work / "model.safetensors")
    d = unibtf.sampling.directions_from_degrees([0, 30, 30, 30, 60, 60], [0, 0, 120, 240, 60, 300])
    sampling = unibtf.Sampling.product(d, d)
    rng = np.random.default_rng(0)
    btf = unibtf.ArrayBtf(rng.gamma(2.0, 0.2, (12, 10, len(sampling), 3)).astype(np.float32),
                          sampling, unibtf.BtfMetadata(name="gamma-noise"))
    write_container(work / "m.h5", btf)
    out = root / "packages" / "good"
    assert main(["export", str(work / "m.h5"), "--model", str(work / "model.safetensors"),
                 "-o", str(out), "--no-onnx", "--no-progress"]) == 0
    return root, base, out


def _canvas_pixels(page):
    return np.asarray(Image.open(io.BytesIO(page.locator("#canvas").screenshot())))[..., :3]


@pytest.mark.parametrize("extra", ["&shape=1", "&shape=0&ab=1"])
def test_exported_package_renders_without_console_errors(page, exported, extra):
    _, base, _ = exported
    page.goto(f"{base}viewer/index.html?pkg=../packages/good/&res=64x64{extra}")
    page.wait_for_function(WAIT, timeout=60_000)
    state = page.evaluate("window.viewerState")
    assert state["error"] is None and state["loaded"] and state["refined"]
    assert page.locator("#error").is_hidden()
    assert page.console_errors == []
    pixels = _canvas_pixels(page).astype(float)
    assert pixels.std() > 5  # an image, not a blank canvas
    assert "cached" in page.inner_text("#frame-time")
    if "ab=1" in extra:
        assert np.isfinite(state["abPsnr"])
        assert "PSNR" in page.inner_text("#ab-stats")


def test_zip_package_loads_through_the_file_input(page, exported, tmp_path):
    _, base, out = exported
    zpath = tmp_path / "good.zip"
    with zipfile.ZipFile(zpath, "w", zipfile.ZIP_DEFLATED) as z:
        for f in out.rglob("*"):
            if f.is_file():
                z.write(f, f"good/{f.relative_to(out).as_posix()}")
    page.goto(f"{base}viewer/index.html?res=64x64")
    page.set_input_files("#pkg-files", str(zpath))
    page.wait_for_function(WAIT, timeout=60_000)
    assert page.evaluate("window.viewerState.error") is None
    assert "gamma-noise" in page.inner_text("#pkg-name")
    assert page.console_errors == []


@pytest.mark.parametrize("damage, expected", [
    ("truncate_decoder", "decoder.bin"),
    ("bad_json", "package.json: not valid JSON"),
    ("truncate_latents", "latents_f32.bin"),
])
def test_corrupted_package_shows_error_element(page, exported, damage, expected):
    import shutil

    root, base, good = exported
    bad = root / "packages" / damage
    shutil.copytree(good, bad, dirs_exist_ok=True)
    name = {"truncate_decoder": "decoder.bin", "truncate_latents": "latents_f32.bin"}.get(damage)
    if name:
        data = (bad / name).read_bytes()
        (bad / name).write_bytes(data[:-100])
    else:
        (bad / "package.json").write_text('{"format": "unibtf-material-package", "vers')
    page.goto(f"{base}viewer/index.html?pkg=../packages/{damage}/&res=64x64")
    page.wait_for_function("window.viewerState.error !== null", timeout=30_000)
    box = page.locator("#error")
    assert box.is_visible()
    assert expected in box.inner_text()
    assert page.evaluate("window.viewerState.loaded") is False
