"""The ONNX export's self-check on both decoder paths (native kernels and torch).

The shipped k = 32 codec tripped the old fixed 1e-5 bound on AVX2 CPUs (1.5e-5); the
check now measures the difference in units of the outputs' float32 rounding, which
must pass on either path and still catch a decoder that computes something else.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.export.onnx import (
    ONNX_TOLERANCE,
    _random_inputs,
    check_onnx,
    export_onnx,
    float32_rounding_sd,
)
from unibtf.model import load_default_codec, native


@pytest.fixture(params=["native", "torch"])
def decoder_path(request, monkeypatch):
    """Which decoder `UniversalCodec.decode` runs on: the native kernels (skipped where
    no C compiler exists, via the shared fixture) or torch's, as with UNIBTF_NATIVE=0."""
    if request.param == "native":
        request.getfixturevalue("native_kernels")
    else:
        monkeypatch.setattr(native, "_state",
                            {"kernels": None, "reason": "disabled by UNIBTF_NATIVE"})
        assert native.native_kernels() is None
    return request.param


@pytest.fixture(scope="module")
def codec32():
    return load_default_codec(32)


def test_shipped_codec_exports_on_either_decoder_path(tmp_path, codec32, decoder_path):
    path = export_onnx(codec32, tmp_path / "decoder.onnx")  # check=True: raises on failure
    assert path.is_file()
    err = check_onnx(codec32, path, n=1000, seed=3)
    assert 0 < err <= ONNX_TOLERANCE / 2  # real rounding differences, well inside


def test_rounding_model_grows_with_the_output(codec32):
    lat, light, view = _random_inputs(32, 200, seed=1)
    sd_pre, sd_rgb = float32_rounding_sd(codec32, lat, light, view)
    rgb = codec32.decode(lat, light, view)
    assert np.all(sd_pre > 0) and np.all(sd_rgb > 0)
    u = np.finfo(np.float32).eps / 2
    assert 1 < np.median(sd_pre) / u < 1e4  # a few to thousands of roundings, not 1e-5
    big, small = np.argmax(np.abs(rgb)), np.argmin(np.abs(rgb))
    assert sd_rgb.flat[big] > 100 * sd_rgb.flat[small]  # relative, not absolute


def test_check_catches_a_changed_weight(tmp_path, codec32, decoder_path):
    path = export_onnx(codec32, tmp_path / "decoder.onnx")
    weight = codec32.decoder.linear_layers()[0].weight
    with torch.no_grad():
        old = float(weight[0, 0])
        weight[0, 0] = old * 1.01
    try:
        err = check_onnx(codec32, path)
    finally:
        with torch.no_grad():
            weight[0, 0] = old
    assert err > 10 * ONNX_TOLERANCE
    assert check_onnx(codec32, path) <= ONNX_TOLERANCE  # restored: passes again


def test_export_refuses_a_graph_that_differs_and_writes_nothing(tmp_path, codec32,
                                                                decoder_path, monkeypatch):
    decode = codec32.decode
    monkeypatch.setattr(codec32, "decode", lambda *a, **kw: decode(*a, **kw) * (1 + 1e-4))
    target = tmp_path / "decoder.onnx"
    with pytest.raises(UnibtfError, match="decoder.onnx: onnxruntime differs from torch"):
        export_onnx(codec32, target)
    assert not target.exists() and not list(tmp_path.iterdir())


@pytest.mark.skipif(platform.machine() != "x86_64", reason="x86 compiler flags")
def test_avx2_native_build_passes_the_check(tmp_path, native_kernels):
    """On CPUs with AVX-512 the kernels above are the 16-lane variant: force the 8-lane
    AVX2 one (UNIBTF_NATIVE_ISA; where the fixed bound failed) and run the check on it."""
    if native_kernels.vector_width == 8:
        pytest.skip("the loaded native kernels are the AVX2 build: covered above")
    script = ("import torch\n"
              "from unibtf.model import load_default_codec\n"
              "from unibtf.model.native import native_kernels\n"
              "from unibtf.export.onnx import check_onnx, export_onnx\n"
              "c = load_default_codec(32)\n"
              f"p = export_onnx(c, {str(tmp_path / 'd.onnx')!r})\n"
              "print(native_kernels().vector_width, check_onnx(c, p, n=1000, seed=3))\n")
    env = {**os.environ, "UNIBTF_NATIVE_ISA": "avx2", "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       env=env, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    width, err = r.stdout.split()
    assert int(width) == 8 and float(err) <= ONNX_TOLERANCE / 2
