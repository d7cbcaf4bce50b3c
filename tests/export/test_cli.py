"""``unibtf export`` and ``unibtf view`` end to end on small inputs built here."""

from __future__ import annotations

import json
import subprocess
import sys
import urllib.request

import numpy as np
import pytest

from unibtf.cli import main
from unibtf.export.package import load_material_package
from unibtf.formats.container import write_container
from unibtf.latent_io import write_latents


@pytest.fixture
def model_path(tmp_path, codec8):
    codec8.save(tmp_path / "model.safetensors")
    return tmp_path / "model.safetensors"


def test_export_btf_encodes_and_keeps_references(tmp_path, random_btf, model_path, codec8, capsys):
    btf_path = write_container(tmp_path / "m.h5", random_btf)
    out = tmp_path / "pkg"
    assert main(["export", str(btf_path), "--model", str(model_path), "-o", str(out),
                 "--no-progress"]) == 0
    assert str(out) in capsys.readouterr().out
    pkg = load_material_package(out)
    from unibtf import encode_btf

    np.testing.assert_allclose(pkg.latents, encode_btf(codec8, random_btf), atol=1e-5)
    assert len(pkg.references) >= 2 and (out / "decoder.onnx").is_file()
    assert (out / "reference" / "ref_00.png").is_file()


@pytest.mark.parametrize("suffix", [".npy", ".exr"])
def test_export_latent_file(tmp_path, latents8, model_path, suffix):
    lat_path = write_latents(tmp_path / f"lat{suffix}", latents8, {"name": "wool"})
    out = tmp_path / "pkg"
    assert main(["export", str(lat_path), "--model", str(model_path), "-o", str(out),
                 "--no-onnx"]) == 0
    pkg = load_material_package(out)
    assert pkg.name == "wool" and pkg.references == []
    np.testing.assert_array_equal(pkg.latents, latents8)
    assert not (out / "decoder.onnx").exists()


def test_export_wrong_latent_size_is_one_line_error(tmp_path, model_path):
    lat_path = write_latents(tmp_path / "lat.npy", np.zeros((4, 4, 16), np.float32))
    r = subprocess.run([sys.executable, "-m", "unibtf.cli", "export", str(lat_path), "--model",
                        str(model_path), "-o", str(tmp_path / "pkg")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "lat.npy" in r.stderr and "16" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "pkg").exists()


@pytest.mark.parametrize("input_kind", ["package", "latents"])
def test_view_serves_viewer_and_package(tmp_path, latents8, model_path, input_kind):
    lat_path = write_latents(tmp_path / "lat.npy", latents8)
    target = lat_path
    if input_kind == "package":
        target = tmp_path / "pkg"
        assert main(["export", str(lat_path), "--model", str(model_path), "-o", str(target),
                     "--no-onnx"]) == 0
    proc = subprocess.Popen([sys.executable, "-m", "unibtf.cli", "view", str(target), "--model",
                             str(model_path)], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        url = line.rsplit(" ", 1)[-1].strip()
        assert url.startswith("http://127.0.0.1:") and "viewer/index.html?pkg=/pkg/" in url
        base = url.split("viewer/")[0]
        html = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "viewer.js" in html
        manifest = json.loads(urllib.request.urlopen(base + "pkg/package.json", timeout=10).read())
        assert manifest["latent_size"] == 8
        with pytest.raises(urllib.error.HTTPError):  # nothing outside the two roots
            urllib.request.urlopen(base + "pkg/../../etc/passwd", timeout=10)
    finally:
        proc.terminate()
        proc.wait(timeout=10)
