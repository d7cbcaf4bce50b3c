import numpy as np
import pytest
import torch

from unibtf import Sampling, SamplingError, inverse_stereographic, stereographic
from unibtf.sampling import DOME1_RINGS, degrees_from_directions, directions_from_degrees


def test_degrees_vectors_stereographic_round_trip():
    rng = np.random.default_rng(1)
    theta = rng.uniform(0, 89.9, 1000)
    phi = rng.uniform(0, 360, 1000)
    d = directions_from_degrees(theta, phi)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    s = stereographic(d)
    assert np.all(np.linalg.norm(s, axis=1) <= 1.0 + 1e-12)
    back = inverse_stereographic(s)
    np.testing.assert_allclose(back, d, atol=1e-6)
    t2, p2 = degrees_from_directions(back)
    np.testing.assert_allclose(t2, theta, atol=1e-6)
    dphi = np.abs((p2 - phi + 180) % 360 - 180)
    assert dphi.max() < 1e-6


def test_stereographic_works_on_torch_tensors():
    d = torch.tensor(directions_from_degrees([10.0, 70.0], [20.0, 200.0]))
    back = inverse_stereographic(stereographic(d))
    torch.testing.assert_close(back, d, atol=1e-6, rtol=0)


def test_dome1_has_151_distinct_directions_in_rings():
    s = Sampling.ubo2014()
    assert len(s) == 151 * 151 == 22801
    assert (s.n_lights, s.n_views) == (151, 151)
    d = s.light_directions()
    assert len(np.unique(np.round(d, 9), axis=0)) == 151
    assert np.all(d[:, 2] >= 0)
    theta, phi = degrees_from_directions(d)
    for ring_theta, count, offset in DOME1_RINGS:
        on_ring = np.isclose(theta, ring_theta, atol=1e-6)
        assert on_ring.sum() == count
        expected = np.sort((offset + 360.0 * np.arange(count) / count) % 360)
        np.testing.assert_allclose(np.sort(phi[on_ring]) if ring_theta else [0.0],
                                   expected if ring_theta else [0.0], atol=1e-6)
    # pairs: light index fastest
    assert np.array_equal(s.light[1], d[1]) and np.array_equal(s.view[1], d[0])
    assert s.pair_index(3, 2) == 2 * 151 + 3
    np.testing.assert_array_equal(s.view_directions(), d)


def test_rings81():
    s = Sampling.rings81()
    assert len(s) == 6561 and s.n_lights == 81
    theta, _ = degrees_from_directions(s.light_directions())
    counts = [int(np.isclose(theta, t).sum()) for t in (0, 15, 30, 45, 60, 75)]
    assert counts == [1, 6, 12, 18, 20, 24]


def test_below_horizon_is_an_error():
    good = directions_from_degrees([10.0], [0.0])
    bad = np.array([[0.6, 0.0, -0.8]])
    with pytest.raises(SamplingError, match="below the horizon"):
        Sampling.from_vectors(bad, good)


def test_non_unit_vectors_are_an_error():
    with pytest.raises(SamplingError, match="not a unit vector"):
        Sampling.from_vectors(np.array([[0.0, 0.0, 2.0]]), np.array([[0.0, 0.0, 1.0]]))
    with pytest.raises(SamplingError, match="differ in length"):
        Sampling.from_vectors(np.array([[0.0, 0.0, 1.0]]), np.zeros((2, 3)) + [0, 0, 1])


def test_random_subset_is_sorted_unique_and_seeded():
    s = Sampling.rings81()
    a = s.random_subset_indices(fraction=0.1, rng=3)
    b = s.random_subset_indices(fraction=0.1, rng=3)
    assert np.array_equal(a, b) and len(a) == 656 and len(np.unique(a)) == len(a)
    sub = s.subset(a)
    assert len(sub) == 656 and np.array_equal(sub.light, s.light[a])
    with pytest.raises(SamplingError):
        s.random_subset_indices(fraction=1.5)


def test_serialisation_round_trip_and_fingerprint():
    s = Sampling.rings81()
    t = Sampling.from_arrays(**s.to_arrays())
    assert t == s and t.n_lights == 81 and t.fingerprint() == s.fingerprint()
    assert s.subset([0, 1]).fingerprint() != s.fingerprint()


def test_nearest_pair_finds_exact_pair():
    s = Sampling.rings81()
    assert s.nearest_pair(s.light[1234], s.view[1234]) == 1234


def test_sparse_sampling_is_a_seeded_jittered_capture():
    from unibtf.sampling import SPARSE_MAX_THETA_DEG, sampling_kind

    s = Sampling.sparse(300, seed=7)
    assert len(s) == 300 and s.name == "sparse300" and s.n_lights is None
    assert sampling_kind(s.name) == "sparse" and sampling_kind("rings81") == "rings81"
    assert sampling_kind("custom") == "custom" and sampling_kind("sparsely") == "custom"
    assert s == Sampling.sparse(300, seed=7) and s != Sampling.sparse(300, seed=8)
    assert Sampling.by_name("sparse", seed=7) == s
    for d in (s.light, s.view):
        theta = np.degrees(np.arccos(d[:, 2]))
        assert theta.max() <= SPARSE_MAX_THETA_DEG + 1e-9
        # stratified in cos theta: each tenth of the cap's solid angle holds 30 +- 1
        cos_min = np.cos(np.radians(SPARSE_MAX_THETA_DEG))
        band = np.floor((1 - d[:, 2]) / (1 - cos_min) * 10).clip(0, 9)
        assert np.all(np.abs(np.bincount(band.astype(int), minlength=10) - 30) <= 1)
    # light and view are paired at random, not aligned
    assert abs(np.corrcoef(s.light[:, 2], s.view[:, 2])[0, 1]) < 0.2
    with pytest.raises(SamplingError, match="sparse"):
        Sampling.by_name("dome2")


def test_sampling_kind_recognises_standard_sets_under_any_name():
    from unibtf.sampling import sampling_kind

    r = Sampling.rings81()
    renamed = Sampling(r.light, r.view, name="image-set")  # what a folder reader calls it
    assert sampling_kind(renamed) == "rings81" and sampling_kind(renamed.name) == "custom"
    u = Sampling.ubo2014()
    assert sampling_kind(Sampling(u.light, u.view, name="x")) == "ubo2014"
    assert sampling_kind(r.subset(np.arange(6560))) == "custom"  # one pair short
    assert sampling_kind(Sampling.sparse(40, seed=2)) == "sparse"
