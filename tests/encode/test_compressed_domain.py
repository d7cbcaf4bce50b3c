"""The compressed-domain encode (log-domain UBO2014 factors) equals the direct path."""

import warnings

import numpy as np
import pytest
import torch

import unibtf
from unibtf.encode import (
    LogFactors,
    encode_btf,
    encode_log_factors,
    encode_material,
    log_factors_of,
)
from unibtf.formats.dfmf_writer import write_dfmf, write_fmf
from unibtf.model import model_preset
from unibtf.preprocess import LogStandardize


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_projection_math_on_plain_arrays_equals_direct_encode(codec):
    s = unibtf.Sampling.rings81()
    rng = np.random.default_rng(0)
    h, w, nc = 6, 5, 10
    U = [np.concatenate([np.ones((len(s), 1)), 0.3 * rng.normal(size=(len(s), nc - 1))], 1)
         for _ in range(3)]
    S = [np.concatenate([np.full((h * w, 1), -2.0), 0.2 * rng.normal(size=(h * w, nc - 1))], 1)
         for _ in range(3)]
    f = LogFactors(U, S, eps=1e-3, height=h, width=w, sampling=s)
    values = (np.exp(f.log_values(np.arange(h * w))) - 1e-3).reshape(h, w, len(s), 3)
    assert values.min() > 0
    direct = encode_btf(codec, unibtf.ArrayBtf(values.astype(np.float32), s))
    compressed = encode_log_factors(codec, f)
    assert _rel(compressed, direct) < 1e-4
    # flipped storage (UBO2014 rows bottom-up) gives the same maps
    order = (h - 1 - np.arange(h * w) // w) * w + np.arange(h * w) % w
    flipped = LogFactors(U, [x[np.argsort(order)] for x in S], 1e-3, h, w, s, flip_rows=True)
    np.testing.assert_allclose(encode_log_factors(codec, flipped), compressed, rtol=1e-6, atol=1e-7)


def test_log_domain_dfmf_file_is_encoded_in_the_compressed_domain(tmp_path, codec, smooth_btf):
    path = write_dfmf(tmp_path / "m.btf", smooth_btf, ncomp=12, scalar=4, log_domain_eps=1e-3)
    with unibtf.open(path) as b:
        assert log_factors_of(b) is not None
        lat, report = encode_material(codec, b)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the direct path must not clamp anything
            direct = encode_btf(codec, b)
    assert report.path == "compressed" and report.pairs_used == len(smooth_btf.sampling)
    assert _rel(lat, direct) < 1e-4
    # and both agree with encoding the original values (the factors are nearly exact)
    assert _rel(lat, encode_btf(codec, smooth_btf)) < 2e-2


def test_fmf_dynamic_range_file_fits_only_a_model_with_its_eps(tmp_path, smooth_btf):
    path = write_fmf(tmp_path / "f.btf", smooth_btf, ncomp=20, scalar=4, log_domain=True)
    torch.manual_seed(1)
    fits = unibtf.UniversalCodec(model_preset("cpu", 8), LogStandardize(1e-5, -2.5, 1.7)).eval()
    other = unibtf.UniversalCodec(model_preset("cpu", 8), LogStandardize(1e-3, -2.5, 1.7)).eval()
    with unibtf.open(path) as b:
        lat, report = encode_material(fits, b)
        assert report.path == "compressed"
        assert _rel(lat, encode_btf(fits, b)) < 1e-4
        lat2, report2 = encode_material(other, b)
        assert report2.path == "subset" and report2.pairs_used == 17
        with pytest.raises(unibtf.UnibtfError, match="subset"):
            encode_log_factors(other, log_factors_of(b))


@pytest.mark.parametrize("colour_model", [0, 11])
def test_linear_and_yuv_factors_take_the_subset_path_reading_only_those_pairs(
        tmp_path, codec, smooth_btf, colour_model):
    path = write_dfmf(tmp_path / "m.btf", smooth_btf, ncomp=12, scalar=4, colour_model=colour_model)
    with unibtf.open(path) as b:
        assert log_factors_of(b) is None
        lat, report = encode_material(codec, b, seed=5)
        idx = b.sampling.random_subset_indices(fraction=0.1, rng=5)
        # the reader's full decode, then indexed, gives the same latents
        values = b.to_array()[:, :, idx]
    assert report.path == "subset" and report.pairs_used == len(idx)
    ref = encode_btf(codec, unibtf.ArrayBtf(values, b.sampling.subset(idx)))
    np.testing.assert_allclose(lat, ref, rtol=1e-4, atol=1e-5)
