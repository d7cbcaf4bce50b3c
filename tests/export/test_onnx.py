"""The ONNX decoder (onnxruntime) against the torch codec on random inputs: the
concatenating decoder, and basis decoders of the "half" (L = 2) and "fourier" (L = 3)
direction encodings, whose graphs compute the features themselves (the rounding model
of those features against a float64 decode too)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

import unibtf
from unibtf.export.onnx import ONNX_TOLERANCE, check_onnx, export_onnx, float32_rounding_sd
from unibtf.model import model_preset
from unibtf.model.codec import CodecConfig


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


def _encoded_basis_codec(encoding: str, frequencies: int, basis_size: int = 0, k: int = 10,
                         seed: int = 0) -> unibtf.UniversalCodec:
    """A small basis codec (projection encoder, 2 x 24 basis MLP of the encoding's F
    inputs) with random weights, biases N(0, 0.3^2) and non-trivial preprocessing."""
    cfg = CodecConfig(**{**model_preset("cpu", k).to_dict(), "decoder_hidden": 24,
                         "decoder_layers": 2, "angular_width": 16, "angular_hidden": 16,
                         "encoder_hidden": 16, "decoder_kind": "basis",
                         "encoder_kind": "projection", "basis_size": basis_size,
                         "direction_encoding": encoding,
                         "direction_frequencies": frequencies})
    torch.manual_seed(seed)
    codec = unibtf.UniversalCodec(cfg).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=-1.2, sigma=1.1)
    with torch.no_grad():
        for layer in codec.decoder.linear_layers():
            layer.bias.normal_(0, 0.3)
    return codec


ENCODINGS = [("half", 2, 0), ("half", 2, 6), ("fourier", 3, 0)]


@pytest.mark.parametrize("encoding,frequencies,basis_size", ENCODINGS,
                         ids=["half-L2", "half-L2-coefficient-mlp", "fourier-L3"])
def test_onnx_runs_a_basis_decoder_of_another_direction_encoding(tmp_path, encoding,
                                                                 frequencies, basis_size):
    """The graph computes the encoding's features (Sin / Cos; the half vector's Sqrt and
    Where) from the light and view vectors; onnxruntime equals `UniversalCodec.decode`
    (and the preprocessed output ``decode_preprocessed``) within the float32 rounding
    model at random upper-hemisphere directions; another decoder of the same shape, or
    the same weights read with another encoding's features, is caught."""
    import onnxruntime as ort

    codec = _encoded_basis_codec(encoding, frequencies, basis_size)
    assert codec.decoder.direction_width == {"half": 40, "fourier": 28}[encoding]
    path = export_onnx(codec, tmp_path / "decoder.onnx")  # its own check passed
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    ops = {node.op_type for node in model.graph.node}
    assert {"Sin", "Cos"} <= ops
    assert encoding != "half" or {"Sqrt", "Where"} <= ops
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(7)
    for n in (1, 1500):
        lat, light, view = _inputs(rng, n, codec.latent_size)
        rgb, pre = sess.run(None, {"latents": lat, "light": light, "view": view})
        want = codec.decode(lat, light, view)
        with torch.no_grad():
            ls = torch.from_numpy(light[:, :2] / (1 + light[:, 2:]))
            vs = torch.from_numpy(view[:, :2] / (1 + view[:, 2:]))
            want_pre = codec.decode_preprocessed(torch.from_numpy(lat), ls, vs).numpy()
            ref_pre = codec.decoder._forward_reference(torch.from_numpy(lat), ls, vs).numpy()
        sd_pre, sd_rgb = float32_rounding_sd(codec, lat, light, view)
        tiny = np.finfo(np.float64).tiny
        assert np.max(np.abs(rgb - want) / np.maximum(np.sqrt(2) * sd_rgb, tiny)) <= ONNX_TOLERANCE
        assert np.max(np.abs(pre - want_pre) / np.maximum(np.sqrt(2) * sd_pre, tiny)) \
            <= ONNX_TOLERANCE
        assert np.abs(pre - want_pre).max() <= 1e-4
        assert np.abs(pre - ref_pre).max() <= 1e-4  # the torch definition too
    assert want.std() > 1e-2
    assert check_onnx(codec, path) <= ONNX_TOLERANCE
    other = _encoded_basis_codec(encoding, frequencies, basis_size, seed=5)
    assert check_onnx(other, path) > 100 * ONNX_TOLERANCE
    # features in the wrong places are caught: the same weights with their columns of
    # s(h) and s(d) (half) or of s(l) and s(v) (fourier) swapped in every block
    order = {"half": [0, 1, 2, 3, 6, 7, 4, 5], "fourier": [2, 3, 0, 1]}[encoding]
    swapped = _encoded_basis_codec(encoding, frequencies, basis_size)
    with torch.no_grad():
        w = swapped.decoder.net[0].weight  # [hidden, F]: x, sin(pi x), cos(pi x), ...
        cols = torch.arange(w.shape[1]).view(-1, len(order))  # one row per block
        w.copy_(w[:, cols[:, order].flatten()])
    assert check_onnx(swapped, path) > 100 * ONNX_TOLERANCE


def test_the_rounding_model_of_the_half_features_is_close_to_measured():
    """float32_rounding_sd with the half encoding's features (`_feature_rounding`): the
    float32 decode's error against float64 is of the model's order, neither far above
    nor far below it."""
    codec = _encoded_basis_codec("half", 2, k=32)
    lat, light, view = _inputs(np.random.default_rng(1), 4000, 32)
    with torch.no_grad():
        ls = torch.from_numpy(light[:, :2] / (1 + light[:, 2:]))
        vs = torch.from_numpy(view[:, :2] / (1 + view[:, 2:]))
        got = codec.decode_preprocessed(torch.from_numpy(lat), ls, vs).numpy()
    dec64 = codec.decoder.double()
    try:
        with torch.no_grad():
            light64, view64 = torch.from_numpy(light).double(), torch.from_numpy(view).double()
            exact = dec64(torch.from_numpy(lat).double(),
                          light64[:, :2] / (1 + light64[:, 2:]),
                          view64[:, :2] / (1 + view64[:, 2:])).numpy()
    finally:
        codec.decoder.float()
    sd, _ = float32_rounding_sd(codec, lat, light, view)
    ratio = np.abs(got - exact) / sd
    assert ratio.max() <= ONNX_TOLERANCE
    assert 0.05 < np.sqrt(np.mean(ratio ** 2)) < 3.0
