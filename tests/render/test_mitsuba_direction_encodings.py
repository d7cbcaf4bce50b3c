"""The Mitsuba plugin runs a basis decoder with the other direction encodings (``half``,
``fourier``; its Dr.Jit `direction_features`): features and eval against the torch
definition, from the codec's properties and from a material package; the properties
carry the encoding, and a decoder whose first layer does not take the named encoding's
features, or a concatenating decoder with another encoding, is refused."""

from __future__ import annotations

import numpy as np
import pytest
import test_mitsuba_basis
import torch
from test_mitsuba_basis import assert_plugin_loads_the_package, eval_at_texels

from basis_codecs import encoded_basis_codec, reference_decode
from unibtf.model.decoder import direction_features as torch_features
from unibtf.render import mitsuba as um

OK, WHY = um.available()
pytestmark = pytest.mark.skipif(not OK, reason=f"Mitsuba cannot render here: {WHY}")

K = 8
CASES = [("half", 2, 0), ("half", 2, 5), ("fourier", 3, 0)]


def encoded_codec(encoding: str, frequencies: int, basis_size: int = 0):
    """test_mitsuba_basis' codec (seed 11) with another direction encoding."""
    return encoded_basis_codec(encoding, frequencies, basis_size, K, 11, mu=-1.5, sigma=1.2)


def _inputs(n: int, seed: int):
    """test_mitsuba_basis' inputs (its first direction as the light here), float32, with
    the r <= 1e-9 guard's directions among them."""
    lat, uv, d0, d1 = test_mitsuba_basis._inputs(n, K, seed)
    light, view = d0.astype(np.float32), d1.astype(np.float32)
    light[:2] = view[:2] = [0.0, 0.0, 1.0]  # h at the pole: the r <= 1e-9 guard
    view[2] = [-light[2, 0], -light[2, 1], light[2, 2]]  # mirrored: r = 0 again
    return lat, uv, view, light


@pytest.mark.parametrize("encoding,frequencies", [("half", 2), ("fourier", 3), ("half", 0)])
def test_drjit_features_equal_torch(encoding, frequencies):
    mi = um._mitsuba()
    from unibtf.render.mitsuba_bsdf import direction_features

    _, _, view, light = _inputs(2000, seed=1)
    ls, vs = (d[:, :2] / (1 + d[:, 2:]) for d in (light, view))
    got = direction_features(mi.Vector2f(mi.Float(ls[:, 0]), mi.Float(ls[:, 1])),
                             mi.Vector2f(mi.Float(vs[:, 0]), mi.Float(vs[:, 1])),
                             encoding, frequencies)
    got = np.stack([np.array(f) for f in got], axis=1)
    want = torch_features(torch.from_numpy(ls), torch.from_numpy(vs), encoding,
                          frequencies).numpy()
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=2e-6)  # both float32: sin / cos differ
    if encoding == "half":  # the guarded rows' s(h), s(d) (NaN without the guard)
        np.testing.assert_allclose(got[:3, 4:8], want[:3, 4:8], atol=1e-7)


@pytest.mark.parametrize("encoding,frequencies,basis_size", CASES)
def test_eval_equals_the_torch_definition(encoding, frequencies, basis_size):
    mi = um._mitsuba()
    codec = encoded_codec(encoding, frequencies, basis_size)
    lat, uv, view, light = _inputs(1500, seed=basis_size)
    props = um.unibtf_bsdf_dict(codec, lat)
    assert (props["decoder_direction_encoding"], props["decoder_direction_frequencies"]) == (
        encoding, frequencies)
    bsdf = mi.load_dict(props)
    got, z = eval_at_texels(mi, bsdf, lat, uv, view, light)
    want = np.maximum(reference_decode(codec, z, light, view), 0)  # the plugin clamps at 0
    assert want.std() > 0.05  # a varied signal
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # read as the stereographic encoding's weights (or another L), the same weights fail
    wrong = dict(props, decoder_direction_encoding="fourier" if encoding == "half" else "half")
    with pytest.raises(Exception, match="must take .* inputs"):
        mi.load_dict(wrong)


def test_plugin_loads_a_half_encoded_package(tmp_path):
    assert_plugin_loads_the_package(tmp_path, encoded_codec("half", 2, 5),
                                    *_inputs(500, seed=3))


def test_bad_encoding_properties_are_refused():
    import unibtf
    from unibtf.model import model_preset

    mi = um._mitsuba()
    lat = np.zeros((2, 3, 8), np.float32)
    props = um.unibtf_bsdf_dict(unibtf.UniversalCodec(model_preset("cpu", K)).eval(), lat)
    with pytest.raises(Exception, match="concatenating decoder takes only the 'stereographic'"):
        mi.load_dict(dict(props, decoder_direction_encoding="half",
                          decoder_direction_frequencies=2))
    codec = encoded_codec("half", 2)
    props = um.unibtf_bsdf_dict(codec, lat)
    with pytest.raises(Exception, match="decoder_direction_encoding must be one of"):
        mi.load_dict(dict(props, decoder_direction_encoding="spherical"))
    bad = dict(props)
    del bad["decoder_direction_frequencies"]
    with pytest.raises(Exception, match="decoder_direction_frequencies must be an integer"):
        mi.load_dict(bad)
