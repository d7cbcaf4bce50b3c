"""The GLSL export of a basis decoder with the other direction encodings (``half``,
``fourier``; docs/method.md "Direction features"), without a browser: the weight texture
walked in numpy as the shader reads it, on the features that the generated source's
feature lines compute (executed here line by line, ``unibtf_sincospi`` taken as exact
sin / cos of pi t), against the torch definition; the concatenating decoder with another
encoding stays refused. The shader itself runs in
tests/viewer/test_parity_direction_encodings.py (chromium)."""

from __future__ import annotations

import functools
import re

import numpy as np
import pytest
import test_basis_exports as exports
import torch
from test_basis_exports import ENCODED_CASES, K, _preprocessed, _texture_forward, basis_codec

from unibtf.errors import UnibtfError
from unibtf.export.glsl import (
    decoder_layer_arrays,
    decoder_layout,
    decoder_weight_texture,
    generate_glsl,
)
from unibtf.model.decoder import _half_difference, direction_feature_count, direction_features

encoded_codec = functools.partial(exports.encoded_codec, seed=3)


def _inputs(n: int, seed: int):
    """test_basis_exports' inputs with the r <= 1e-9 guard's directions among them."""
    lat, light, view = exports._inputs(n, K, seed)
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


@pytest.mark.parametrize("encoding,frequencies,basis_size", ENCODED_CASES)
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
    want = _preprocessed(codec, lat, light, view, reference=True)
    assert feats.shape == (300, width)
    np.testing.assert_allclose(feats, want_feats, atol=2e-6)
    got = _texture_forward(tex, info, layout, lat, feats)
    assert want.std() > 0.05  # a varied signal
    np.testing.assert_allclose(got, want, atol=3e-5)
    # the texture of another encoding's decoder is caught
    other = encoded_codec("fourier" if encoding == "half" else "half", frequencies,
                          basis_size, seed=9)
    other_out = _preprocessed(other, lat, light, view, reference=True)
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
    src = generate_glsl(basis_codec(0, seed=3))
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
