"""The ONNX decoder (onnxruntime) against the torch codec on random inputs."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from unibtf.export.onnx import ONNX_TOLERANCE, check_onnx, export_onnx, float32_rounding_sd


def _inputs(rng, n, k):
    lat = rng.normal(0, 1.5, (n, k)).astype(np.float32)
    dirs = rng.normal(size=(2, n, 3))
    dirs[..., 2] = np.abs(dirs[..., 2]) + 0.02
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return lat, dirs[0].astype(np.float32), dirs[1].astype(np.float32)


@pytest.mark.parametrize("k", [8, 32])
def test_onnx_matches_torch_on_random_inputs(tmp_path, k, codec_factory):
    import onnxruntime as ort

    codec = codec_factory(k, seed=k)
    path = export_onnx(codec, tmp_path / "decoder.onnx")
    onnx.checker.check_model(onnx.load(str(path)))
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(5)
    for n in (1, 1000):  # the batch axis is dynamic
        lat, light, view = _inputs(rng, n, k)
        rgb, pre = sess.run(None, {"latents": lat, "light": light, "view": view})
        want = codec.decode(lat, light, view)
        assert rgb.shape == (n, 3)
        with torch.no_grad():
            ls = torch.from_numpy(light[:, :2] / (1 + light[:, 2:]))
            vs = torch.from_numpy(view[:, :2] / (1 + view[:, 2:]))
            want_pre = codec.decode_preprocessed(torch.from_numpy(lat), ls, vs).numpy()
        # within float32 rounding (units of its estimated spread, as the export's own
        # check), not a fixed 1e-5 that one CPU's kernels round past and another's not
        sd_pre, sd_rgb = float32_rounding_sd(codec, lat, light, view)
        tiny = np.finfo(np.float64).tiny
        assert np.max(np.abs(rgb - want) / np.maximum(np.sqrt(2) * sd_rgb, tiny)) <= ONNX_TOLERANCE
        assert np.max(np.abs(pre - want_pre) / np.maximum(np.sqrt(2) * sd_pre, tiny)) \
            <= ONNX_TOLERANCE
        assert np.abs(pre - want_pre).max() <= 1e-4  # and small in absolute terms
    assert want.std() > 1e-3  # the comparison is over a varied signal


def test_check_onnx_catches_a_different_decoder(tmp_path, codec_factory):
    codec = codec_factory(8)
    path = export_onnx(codec, tmp_path / "decoder.onnx")
    assert check_onnx(codec, path) <= ONNX_TOLERANCE
    other = codec_factory(8, seed=99)
    assert check_onnx(other, path) > 1e-2
