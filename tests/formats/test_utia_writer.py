"""UTIA folder writer: round trips through the project's reader, refusals, atomicity;
and the DFMF writer at the full UBO2014 Dome 1 sampling (151 x 151 pairs)."""

from __future__ import annotations

import numpy as np
import pytest

import unibtf
from unibtf import Sampling, UnibtfError
from unibtf.formats import write_utia_folder
from unibtf.formats.dfmf_writer import write_dfmf
from unibtf.formats.ubo2014 import Ubo2014Btf
from unibtf.formats.utia import UtiaBtf
from unibtf.formats.utia_writer import utia_angles
from unibtf.sampling import directions_from_degrees


def small_product() -> Sampling:
    """3 lights x 4 views at integer degrees, including the pole and phi 345."""
    lights = directions_from_degrees([0, 30, 60], [0, 90, 345])
    views = directions_from_degrees([0, 15, 45, 75], [0, 0, 200, 30])
    return Sampling.product(lights, views, name="small")


def hdr_values(rng, shape) -> np.ndarray:
    """Linear values spanning 1e-3 .. 300, as BTFs with highlights do."""
    return np.exp(rng.uniform(np.log(1e-3), np.log(300.0), shape)).astype(np.float32)


def test_rings81_names_are_integers_and_the_folder_reads_back_exactly(tmp_path):
    s = Sampling.rings81()
    angles = utia_angles(s)
    assert angles.shape == (6561, 4) and angles[:, [0, 2]].max() == 75
    values = hdr_values(np.random.default_rng(0), (2, 3, len(s), 3))  # H=2, W=3
    out = write_utia_folder(tmp_path / "rings", values, sampling=s)
    assert len(list(out.iterdir())) == 6561
    assert (out / "tl075_pl345_tv060_pv018.exr").is_file()
    with unibtf.open(out) as b:
        assert isinstance(b, UtiaBtf)
        assert b.sampling.n_lights == 81 and b.sampling.n_views == 81
        np.testing.assert_allclose(b.sampling.light, s.light, atol=1e-12)
        np.testing.assert_allclose(b.sampling.view, s.view, atol=1e-12)
        np.testing.assert_array_equal(b.to_array(), values)  # float32 EXR: lossless


@pytest.mark.parametrize("layout", ["flat", "per-view"])
def test_hdr_round_trip_within_rgbe_precision(tmp_path, layout):
    s = small_product()
    rng = np.random.default_rng(1)
    values = hdr_values(rng, (4, 5, len(s), 3))
    out = write_utia_folder(tmp_path / "m", unibtf.ArrayBtf(values, s), image_format="hdr",
                            layout=layout)
    if layout == "per-view":
        assert (out / "tv045_pv200" / "tl060_pl345.hdr").is_file()
    else:
        assert (out / "tl060_pl345_tv045_pv200.hdr").is_file()
    with unibtf.open(out) as b:
        assert b.sampling == s  # the reader's order is the writer's (sorted by theta, phi)
        got = b.to_array()
    # RGBE keeps 8 mantissa bits of each pixel's largest channel (truncated)
    bound = values.max(axis=-1, keepdims=True) / 128
    err = values - got
    assert (err >= -1e-6 * values).all() and (err <= bound).all()
    assert np.abs(err).max() > 0  # it is lossy, unlike EXR


def test_reader_order_is_by_angles_whatever_the_written_order(tmp_path):
    s = small_product()
    perm = np.random.default_rng(2).permutation(len(s))
    shuffled = s.subset(perm)
    values = hdr_values(np.random.default_rng(3), (2, 2, len(s), 3))
    write_utia_folder(tmp_path / "m", values[:, :, perm], sampling=shuffled)
    with unibtf.open(tmp_path / "m") as b:
        assert b.sampling == s
        np.testing.assert_array_equal(b.to_array(), values)


def test_non_integer_angles_are_refused_naming_the_pair(tmp_path):
    with pytest.raises(UnibtfError, match=r"pair 7 has light theta 23\.5"):
        write_utia_folder(tmp_path / "ubo", np.zeros((1, 1, 22801, 3)), sampling=Sampling.ubo2014())
    with pytest.raises(UnibtfError, match="not an integer number of degrees"):
        utia_angles(Sampling.sparse(20, seed=1))
    nearly = directions_from_degrees([30.0 + 1e-8], [10.0])  # within 1e-6 deg: accepted
    assert utia_angles(Sampling.product(nearly, nearly))[0].tolist() == [30, 10, 30, 10]
    assert not (tmp_path / "ubo").exists()


def test_pairs_that_round_to_the_same_name_are_refused():
    d = directions_from_degrees([30.0, 30.0], [10.0, 370.0])  # phi 370 = 10
    with pytest.raises(UnibtfError, match="pairs 0 and 1 both round to tl030 pl010"):
        utia_angles(Sampling(d, d))


def test_failure_leaves_no_folder_and_keeps_an_existing_one(tmp_path):
    s = small_product()
    good = np.ones((2, 2, len(s), 3), np.float32)
    out = write_utia_folder(tmp_path / "m", good, sampling=s)
    bad = good.copy()
    bad[1, 0, 7, 2] = np.nan  # the eighth image fails after seven were written
    with pytest.raises(UnibtfError, match=r"pair 7 .*NaN or Inf"):
        write_utia_folder(out, bad, sampling=s)
    with pytest.raises(UnibtfError, match="NaN or Inf"):
        write_utia_folder(tmp_path / "new", bad, sampling=s)
    assert not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no temporaries left
    with unibtf.open(out) as b:
        np.testing.assert_array_equal(b.to_array(), good)
    with pytest.raises(UnibtfError, match="non-negative"):
        write_utia_folder(tmp_path / "neg", -good, sampling=s, image_format="hdr")
    with pytest.raises(UnibtfError, match="image_format must be one of exr, hdr"):
        write_utia_folder(tmp_path / "x", good, sampling=s, image_format="png")


def test_dfmf_at_the_ubo2014_sampling_reads_back(tmp_path):
    s = Sampling.ubo2014()
    rng = np.random.default_rng(4)
    rank, h, w = 3, 4, 3
    # (texels x pairs) matrices of rank 3 per channel, positive
    a = rng.uniform(0.2, 1.0, (3, h * w, rank))
    b = rng.uniform(0.2, 1.0, (3, rank, len(s)))
    truth = np.einsum("ctr,crn->tnc", a, b).reshape(h, w, len(s), 3).astype(np.float32)
    path = write_dfmf(tmp_path / "m.btf", truth, ncomp=rank, scalar=4, sampling=s)
    with unibtf.open(path) as btf:
        assert isinstance(btf, Ubo2014Btf)
        assert btf.sampling.n_lights == 151 and btf.sampling.n_views == 151
        np.testing.assert_allclose(btf.sampling.light, s.light, atol=1e-6)
        np.testing.assert_allclose(btf.sampling.view, s.view, atol=1e-6)
        got = btf.to_array()
    assert np.abs(got - truth).max() / truth.max() < 3e-6  # float32 factors
