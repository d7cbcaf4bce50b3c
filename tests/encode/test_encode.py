import numpy as np
import pytest
import torch

import unibtf
from unibtf.encode import (
    _reference_decode_at_pairs,
    decode_abrdf,
    decode_at_pairs,
    decode_latents,
    encode_btf,
    encode_material,
)


@pytest.mark.parametrize("chunk", [None, 7, 1])
def test_encoding_a_material_equals_encoding_its_texels_one_at_a_time(codec, smooth_btf, chunk):
    lat = encode_btf(codec, smooth_btf, chunk_texels=chunk)
    assert lat.shape == (9, 7, 16) and lat.dtype == np.float32
    s = smooth_btf.sampling
    one = np.stack([codec.encode(smooth_btf.abrdf(y, x)[None], s.light, s.view)[0]
                    for y in range(9) for x in range(7)]).reshape(9, 7, 16)
    np.testing.assert_allclose(lat, one, rtol=1e-5, atol=1e-6)
    assert np.abs(lat).max() > 1e-3  # not trivially zero


def test_encoding_is_invariant_to_pair_order(codec, smooth_btf):
    s = smooth_btf.sampling
    perm = np.random.default_rng(0).permutation(len(s))
    shuffled = unibtf.ArrayBtf(smooth_btf.values[:, :, perm], s.subset(perm))
    np.testing.assert_allclose(encode_btf(codec, shuffled), encode_btf(codec, smooth_btf),
                               rtol=1e-4, atol=1e-6)


def test_subset_pairs_equal_a_btf_holding_only_those_pairs(codec, smooth_btf):
    idx = smooth_btf.sampling.random_subset_indices(fraction=0.1, rng=3)
    sub = unibtf.ArrayBtf(smooth_btf.values[:, :, idx], smooth_btf.sampling.subset(idx))
    np.testing.assert_allclose(encode_btf(codec, smooth_btf, pairs=idx), encode_btf(codec, sub),
                               rtol=1e-5, atol=1e-6)
    lat, report = encode_material(codec, smooth_btf, mode="subset", seed=3)
    assert report.path == "subset" and report.pairs_used == len(idx) == 17
    np.testing.assert_allclose(lat, encode_btf(codec, sub), rtol=1e-5, atol=1e-6)


def test_plain_btf_takes_the_full_path(codec, smooth_btf):
    lat, report = encode_material(codec, smooth_btf)
    assert report.path == "full" and report.pairs_used == report.pairs_total == 169
    np.testing.assert_array_equal(lat, encode_btf(codec, smooth_btf))
    with pytest.raises(unibtf.UnibtfError, match="no log-domain factors"):
        encode_material(codec, smooth_btf, mode="compressed")


def test_bad_pairs_and_values_are_errors(codec, smooth_btf):
    with pytest.raises(unibtf.UnibtfError, match="pairs"):
        encode_btf(codec, smooth_btf, pairs=[0, 999])
    bad = unibtf.ArrayBtf(smooth_btf.values.copy(), smooth_btf.sampling)
    bad.values[2, 3, 5, 1] = np.nan
    with pytest.raises(unibtf.UnibtfError, match="NaN"):
        encode_btf(codec, bad)


def test_decode_at_pairs_matches_the_decoder_forward(codec, smooth_btf):
    s = smooth_btf.sampling
    z = torch.from_numpy(encode_btf(codec, smooth_btf).reshape(-1, 16)[:11])
    ls = torch.as_tensor(s.light_stereo, dtype=torch.float32)
    vs = torch.as_tensor(s.view_stereo, dtype=torch.float32)
    with torch.inference_mode():
        fast = decode_at_pairs(codec.decoder, z, ls, vs, rows_per_step=500)  # several steps
        ref = _reference_decode_at_pairs(codec.decoder, z, ls, vs)
    assert fast.shape == (11, 169, 3)
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-6)


def test_decode_abrdf_and_image_agree_with_codec_decode(codec, smooth_btf):
    s = smooth_btf.sampling
    lat = encode_btf(codec, smooth_btf)
    ab = decode_abrdf(codec, lat[4, 2], s)
    ref = codec.decode(np.repeat(lat[4, 2][None], len(s), 0), s.light, s.view)
    np.testing.assert_allclose(ab, ref, rtol=1e-5, atol=1e-6)
    img = decode_latents(codec, lat, s.light[40], s.view[40])
    assert img.shape == (9, 7, 3)
    np.testing.assert_allclose(img[4, 2], ab[40], rtol=1e-5, atol=1e-6)
