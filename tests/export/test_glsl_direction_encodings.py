"""The GLSL export of a basis decoder with the other direction encodings (``half``,
``fourier``; docs/method.md "Direction features"), without a browser: the weight texture
walked in numpy as the shader reads it, on the features that the generated source's
feature lines compute (executed here line by line, ``unibtf_sincospi`` taken as exact
sin / cos of pi t), against the torch definition; the concatenating decoder with another
encoding stays refused. The shader itself runs in
tests/viewer/test_parity_direction_encodings.py (chromium)."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from basis_codecs import small_basis_codec
from unibtf.errors import UnibtfError
from unibtf.export.glsl import (
    decoder_layer_arrays,
    decoder_layout,
    decoder_weight_texture,
    generate_glsl,
)
from unibtf.model.decoder import _half_difference, direction_feature_count, direction_features

K = 10  # not a multiple of 4: the latent's padding is exercised
CASES = [("half", 2, 0), ("half", 2, 6), ("fourier", 3, 0)]


def encoded_codec(encoding: str, frequencies: int, basis_size: int = 0, seed: int = 3):
    return small_basis_codec(basis_size, K, seed, mu=-1.2, sigma=1.1,
                             direction_encoding=encoding, direction_frequencies=frequencies,
                             encoder_kind="projection")


def _inputs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    lat = rng.normal(0, 1.5, (n, K)).astype(np.float32)
    d = rng.normal(size=(2, n, 3))
    d[..., 2] = np.abs(d[..., 2]) + 0.02
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    light, view = d[0].astype(np.float32), d[1].astype(np.float32)
    light[:2] = view[:2] = [0.0, 0.0, 1.0]  # h at the pole: the r <= 1e-9 guard
    view[2] = [-light[2, 0], -light[2, 1], light[2, 2]]  # mirrored: r = 0 again
    return lat, light, view


def _glsl_features(src: str, ls: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """The generated ``a[i] = ...`` feature lines of ``unibtf_decode_preprocessed`` run
    in numpy (vec4 arithmetic per row; ``unibtf_half_difference`` as torch's): [N, F]."""
    body = src[src.index("highp vec3 unibtf_decode_preprocessed"):]
    body = body[:body.index("    // layer 0")]
    a: dict[int, np.ndarray] = {}
    for line in body.splitlines():
        line = line.strip()
        if m := re.fullmatch(r"a\[(\d+)\] = (.*);", line):
            i, rhs = int(m[1]), m[2]
            if rhs == "vec4(light_s, view_s)":
                a[i] = np.concatenate([ls, vs], axis=1)
            else:
                assert rhs == "unibtf_half_difference(light_s, view_s)", rhs
                a[i] = _half_difference(torch.from_numpy(ls), torch.from_numpy(vs)).numpy()
        elif m := re.fullmatch(r"unibtf_sincospi\(([0-9.]+) \* a\[(\d+)\], a\[(\d+)\], "
                               r"a\[(\d+)\]\);", line):
            t = np.float32(float(m[1])) * a[int(m[2])]  # sin(pi t), cos(pi t) as the shader's
            a[int(m[3])] = np.sin(np.pi * t.astype(np.float64)).astype(np.float32)
            a[int(m[4])] = np.cos(np.pi * t.astype(np.float64)).astype(np.float32)
    assert sorted(a) == list(range(len(a)))
    return np.concatenate([a[i] for i in range(len(a))], axis=1)


def _texture_forward(tex, info, layout, z, feats):
    """The basis shader's layers in numpy, weights read only from the texture."""
    flat = tex.reshape(-1, 4)
    m, n_net = layout

    def run(records, x):
        for n, d in enumerate(records):
            ip, op = d["in_padded"], d["out_padded"]
            w = flat[d["weight_texel"]:d["weight_texel"] + op * ip // 4]
            w = w.reshape(op // 4, ip // 4, 4, 4).transpose(0, 2, 1, 3).reshape(op, ip)
            x = x @ w.T + flat[d["bias_texel"]:d["bias_texel"] + op // 4].reshape(-1)
            if n < len(records) - 1:
                x = np.maximum(x, 0)
        return x

    zp = np.zeros((len(z), (K + 3) // 4 * 4), np.float32)
    zp[:, :K] = z
    h = run(info[:n_net], feats).reshape(len(z), m + 1, 4)
    c = run(info[n_net:], zp) if len(info) > n_net else zp
    assert np.all(h[:, :, 3] == 0)
    return h[:, 0, :3] + np.einsum("nm,nmc->nc", c[:, :m], h[:, 1:, :3]) / np.sqrt(m)


@pytest.mark.parametrize("encoding,frequencies,basis_size", CASES)
def test_glsl_features_and_texture_equal_the_torch_definition(encoding, frequencies,
                                                              basis_size):
    codec = encoded_codec(encoding, frequencies, basis_size)
    width = direction_feature_count(encoding, frequencies)  # 40 for half at L = 2
    layout = decoder_layout(codec)
    tex, info = decoder_weight_texture(decoder_layer_arrays(codec), K, basis=layout)
    assert (info[0]["in"], info[0]["in_padded"]) == (width, width)
    src = generate_glsl(codec)
    assert ("highp vec4 unibtf_half_difference(" in src) == (encoding == "half")
    assert f"direction features {encoding}, L = {frequencies}" in src.splitlines()[0]
    # UNIBTF_WIDEST holds the F / 4 feature vec4s
    assert int(re.search(r"#define UNIBTF_WIDEST (\d+)", src)[1]) >= width // 4

    lat, light, view = _inputs(300, seed=4)
    ls, vs = (d[:, :2] / (1 + d[:, 2:]) for d in (light, view))
    feats = _glsl_features(src, ls, vs)
    with torch.no_grad():
        want_feats = direction_features(torch.from_numpy(ls), torch.from_numpy(vs),
                                        encoding, frequencies).numpy()
        want = codec.decoder._forward_reference(torch.from_numpy(lat), torch.from_numpy(ls),
                                                torch.from_numpy(vs)).numpy()
    assert feats.shape == (300, width)
    np.testing.assert_allclose(feats, want_feats, atol=2e-6)
    got = _texture_forward(tex, info, layout, lat, feats)
    assert want.std() > 0.05  # a varied signal
    np.testing.assert_allclose(got, want, atol=3e-5)
    # the texture of another encoding's decoder is caught
    other = encoded_codec("fourier" if encoding == "half" else "half", frequencies,
                          basis_size, seed=9)
    with torch.no_grad():
        other_out = other.decoder._forward_reference(
            torch.from_numpy(lat), torch.from_numpy(ls), torch.from_numpy(vs)).numpy()
    assert np.abs(other_out - got).max() > 1e-2


def test_glsl_features_use_exact_octaves_and_no_builtin_trigonometry():
    """sin / cos of 2^j pi x as unibtf_sincospi of 2^j x (exact products); the built-in
    sin / cos, inaccurate on some GPUs (SwiftShader: 2e-4), are not called."""
    src = generate_glsl(encoded_codec("fourier", 3))
    consts = [float(c) for c in re.findall(r"unibtf_sincospi\(([0-9.]+) \*", src)]
    assert consts == [1.0, 2.0, 4.0]
    code = re.sub(r"//.*", "", src)
    assert "unibtf_sincospi(" in code and not re.search(r"\b(sin|cos)\(", code)


def test_stereographic_basis_glsl_is_unchanged():
    """The shipped encoding keeps its one input vec4 and no feature code."""
    src = generate_glsl(small_basis_codec(0, K, 3, mu=-1.2, sigma=1.1))
    assert "    a[0] = vec4(light_s, view_s);" in src
    assert "unibtf_sincospi" not in src and "unibtf_half_difference" not in src
    assert "direction features stereographic (s(light), s(view))" in src.splitlines()[0]


@pytest.mark.parametrize("encoding", ["half", "fourier"])
def test_concatenating_decoder_with_another_encoding_is_refused(encoding):
    from unibtf.model import model_preset
    from unibtf.model.codec import CodecConfig, UniversalCodec

    cfg = CodecConfig(**{**model_preset("cpu", 8).to_dict(), "direction_encoding": encoding,
                         "direction_frequencies": 2})
    codec = UniversalCodec(cfg).eval()
    with pytest.raises(UnibtfError, match=f"GLSL / material-package export takes only the "
                                          f"'stereographic' direction encoding.*{encoding!r}"
                       ) as e:
        generate_glsl(codec)
    assert "\n" not in str(e.value)
