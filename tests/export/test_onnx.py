"""The ONNX decoder (onnxruntime) against the torch codec on random inputs: the
concatenating decoder, and basis decoders of the "half" (L = 2) and "fourier" (L = 3)
direction encodings, whose graphs compute the features themselves (the rounding model
of those features against a float64 decode too), and adapted codecs whose output layer
reads 2 hidden layers (wider later layers)."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch
from test_basis_exports import (
    ENCODED_CASES,
    _preprocessed,
    assert_rounding_model_is_close_to_measured,
    encoded_codec,
)

from basis_codecs import shipped_k256_adapted, small_adapted_codec
from unibtf.export.onnx import ONNX_TOLERANCE, check_onnx, export_onnx, float32_rounding_sd


def _inputs(rng, n, k):
    lat = rng.normal(0, 1.5, (n, k)).astype(np.float32)
    dirs = rng.normal(size=(2, n, 3))
    dirs[..., 2] = np.abs(dirs[..., 2]) + 0.02
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return lat, dirs[0].astype(np.float32), dirs[1].astype(np.float32)


def _run_and_compare(sess, codec, lat, light, view):
    """onnxruntime's outputs (rgb, preprocessed) at (lat, light, view), compared with
    `UniversalCodec.decode` and ``decode_preprocessed``: within float32 rounding (units of
    its estimated spread, as the export's own check), not a fixed 1e-5 that one CPU's
    kernels round past and another's not, and small in absolute terms. Returns rgb, pre
    and decode's rgb."""
    rgb, pre = sess.run(None, {"latents": lat, "light": light, "view": view})
    want = codec.decode(lat, light, view)
    want_pre = _preprocessed(codec, lat, light, view)
    sd_pre, sd_rgb = float32_rounding_sd(codec, lat, light, view)
    tiny = np.finfo(np.float64).tiny
    assert np.max(np.abs(rgb - want) / np.maximum(np.sqrt(2) * sd_rgb, tiny)) <= ONNX_TOLERANCE
    assert np.max(np.abs(pre - want_pre) / np.maximum(np.sqrt(2) * sd_pre, tiny)) \
        <= ONNX_TOLERANCE
    assert np.abs(pre - want_pre).max() <= 1e-4  # and small in absolute terms
    return rgb, pre, want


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
        rgb, _, want = _run_and_compare(sess, codec, lat, light, view)
        assert rgb.shape == (n, 3)
    assert want.std() > 1e-3  # the comparison is over a varied signal


def test_check_onnx_catches_a_different_decoder(tmp_path, codec_factory):
    codec = codec_factory(8)
    path = export_onnx(codec, tmp_path / "decoder.onnx")
    assert check_onnx(codec, path) <= ONNX_TOLERANCE
    other = codec_factory(8, seed=99)
    assert check_onnx(other, path) > 1e-2


@pytest.mark.parametrize("encoding,frequencies,basis_size", ENCODED_CASES,
                         ids=["half-L2", "half-L2-coefficient-mlp", "fourier-L3"])
def test_onnx_runs_a_basis_decoder_of_another_direction_encoding(tmp_path, encoding,
                                                                 frequencies, basis_size):
    """The graph computes the encoding's features (Sin / Cos; the half vector's Sqrt and
    Where) from the light and view vectors; onnxruntime equals `UniversalCodec.decode`
    (and the preprocessed output ``decode_preprocessed``) within the float32 rounding
    model at random upper-hemisphere directions; another decoder of the same shape, or
    the same weights read with another encoding's features, is caught."""
    import onnxruntime as ort

    codec = encoded_codec(encoding, frequencies, basis_size)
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
        _, pre, want = _run_and_compare(sess, codec, lat, light, view)
        ref_pre = _preprocessed(codec, lat, light, view, reference=True)
        assert np.abs(pre - ref_pre).max() <= 1e-4  # the torch definition too
    assert want.std() > 1e-2
    assert check_onnx(codec, path) <= ONNX_TOLERANCE
    other = encoded_codec(encoding, frequencies, basis_size, seed=5)
    assert check_onnx(other, path) > 100 * ONNX_TOLERANCE
    # features in the wrong places are caught: the same weights with their columns of
    # s(h) and s(d) (half) or of s(l) and s(v) (fourier) swapped in every block
    order = {"half": [0, 1, 2, 3, 6, 7, 4, 5], "fourier": [2, 3, 0, 1]}[encoding]
    swapped = encoded_codec(encoding, frequencies, basis_size)
    with torch.no_grad():
        w = swapped.decoder.net[0].weight  # [hidden, F]: x, sin(pi x), cos(pi x), ...
        cols = torch.arange(w.shape[1]).view(-1, len(order))  # one row per block
        w.copy_(w[:, cols[:, order].flatten()])
    assert check_onnx(swapped, path) > 100 * ONNX_TOLERANCE


@pytest.mark.parametrize("adapted", ["shipped-k256-to-32", "small-to-2", "small-to-4"])
def test_onnx_runs_an_adapted_codec_whose_output_layer_reads_two_hidden_layers(tmp_path,
                                                                              adapted):
    """The shipped k = 256 adapted to 32 reading 2 hidden layers (hidden widths 512, 710),
    and a small codec adapted to 2 and 4 (24, 42: the earlier layer carried as a projection;
    24, 48: by an identity block): onnxruntime equals `UniversalCodec.decode` and the torch
    definition, and the graph holds those widths."""
    import onnxruntime as ort

    codec = shipped_k256_adapted(2) if adapted.startswith("shipped") else \
        small_adapted_codec(int(adapted[-1]))
    widths = [l.out_features for l in codec.decoder.linear_layers()[:-1]]
    assert widths == {"shipped-k256-to-32": [512, 710], "small-to-2": [24, 42],
                      "small-to-4": [24, 48]}[adapted]
    path = export_onnx(codec, tmp_path / "decoder.onnx")  # its own check passed
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    shapes = {tuple(t.dims) for t in model.graph.initializer}
    assert {(widths[0], widths[1]), (widths[1], widths[0])} & shapes  # W or W^T
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    lat, light, view = _inputs(np.random.default_rng(8), 1500, codec.latent_size)
    _, pre, want = _run_and_compare(sess, codec, lat, light, view)
    assert np.abs(pre - _preprocessed(codec, lat, light, view, reference=True)).max() <= 1e-4
    assert want.std() > 1e-2


def test_the_rounding_model_of_the_half_features_is_close_to_measured():
    """float32_rounding_sd with the half encoding's features (`_feature_rounding`): the
    float32 decode's error against float64 is of the model's order, neither far above
    nor far below it."""
    codec = encoded_codec("half", 2, k=32)
    lat, light, view = _inputs(np.random.default_rng(1), 4000, 32)
    light64, view64 = torch.from_numpy(light).double(), torch.from_numpy(view).double()
    assert_rounding_model_is_close_to_measured(  # s(light), s(view) in float64 too
        codec, lat, light, view, light64[:, :2] / (1 + light64[:, 2:]),
        view64[:, :2] / (1 + view64[:, 2:]))
