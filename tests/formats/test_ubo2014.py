"""UBO2014 reader and DFMF/FMF writer: exact round trips, layout, options, bad input."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest

import unibtf
from unibtf import BtfFormatError, Sampling
from unibtf.formats.dfmf_writer import write_dfmf, write_fmf
from unibtf.formats.ubo2014 import LOG_EPS, YUV_TO_RGB, Ubo2014Btf, parse_header
from unibtf.sampling import directions_from_degrees

# max |read - true| / max |true| per stored scalar size (output is float32)
TOL = {2: 4e-3, 4: 3e-6, 8: 3e-7}
H, W, RANK = 5, 7, 3


@pytest.fixture
def sampling() -> Sampling:
    lights = directions_from_degrees([0, 30, 30, 60, 60, 75], [0, 0, 120, 45, 200, 300])
    views = directions_from_degrees([0, 45, 60, 20], [0, 90, 270, 10])
    return Sampling.product(lights, views)


def low_rank_channels(n, rng, lo=0.2, hi=1.0):
    """(H, W, n, 3): each channel a rank-RANK matrix over (texel, pair), factors in [lo, hi]."""
    chans = []
    for c in range(3):
        a, b = rng.uniform(lo, hi, (H * W, RANK)), rng.uniform(lo, hi, (RANK, n))
        chans.append((a @ b).reshape(H, W, n))
    return np.stack(chans, axis=-1)


def decode_model11(c):
    """Independent colour model 11 decoding (docs/formats.md) (float64)."""
    y = np.exp(c[..., 0]) - LOG_EPS
    yuv = np.stack([y, c[..., 1] * (y + LOG_EPS), c[..., 2] * (y + LOG_EPS)], axis=-1)
    return yuv @ YUV_TO_RGB.T


@pytest.mark.parametrize("colour_model", [0, 11])
@pytest.mark.parametrize("scalar", [2, 4, 8])
def test_dfmf_low_rank_tensor_reads_back_to_stored_precision(tmp_path, sampling, scalar,
                                                            colour_model):
    rng = np.random.default_rng(scalar + colour_model)
    if colour_model == 0:
        truth = low_rank_channels(len(sampling), rng)
    else:  # low-rank (log Y, U/Y, V/Y) channels, as colour model 11 stores them
        truth = decode_model11(low_rank_channels(len(sampling), rng, -0.45, 0.45))
    path = write_dfmf(tmp_path / "m.btf", truth, ncomp=RANK, scalar=scalar,
                      colour_model=colour_model, sampling=sampling)
    with unibtf.open(path) as b:
        assert isinstance(b, Ubo2014Btf)
        got = b.to_array()
        assert got.shape == truth.shape and got.dtype == np.float32
        err = np.abs(got - truth).max() / np.abs(truth).max()
        assert err <= TOL[scalar], err
        assert b.metadata.extra["scalar_size"] == [scalar] * 3
        assert b.metadata.extra["colour_model"] == colour_model
    # one fewer component is clearly worse: the rank matters
    write_dfmf(tmp_path / "r.btf", truth, ncomp=RANK - 1, scalar=8, colour_model=colour_model,
               sampling=sampling)
    with unibtf.open(tmp_path / "r.btf") as b:
        assert np.abs(b.to_array() - truth).max() / np.abs(truth).max() > 100 * TOL[8]


def test_randomized_svd_matches_exact_on_low_rank(tmp_path, sampling):
    truth = low_rank_channels(len(sampling), np.random.default_rng(5))
    write_dfmf(tmp_path / "m.btf", truth, ncomp=RANK, scalar=8, sampling=sampling,
               method="randomized", power_iters=1)
    with unibtf.open(tmp_path / "m.btf") as b:
        assert np.abs(b.to_array() - truth).max() <= TOL[8] * np.abs(truth).max()


def test_sampling_comes_from_the_file(tmp_path, sampling):
    truth = low_rank_channels(len(sampling), np.random.default_rng(2))
    write_dfmf(tmp_path / "m.btf", truth, ncomp=2, scalar=4, sampling=sampling)
    with unibtf.open(tmp_path / "m.btf") as b:
        assert (b.sampling.n_lights, b.sampling.n_views) == (6, 4)
        np.testing.assert_allclose(b.sampling.light, sampling.light, atol=1e-6)
        np.testing.assert_allclose(b.sampling.view, sampling.view, atol=1e-6)
        assert (b.height, b.width) == (H, W)


def test_per_view_light_lists_give_a_general_sampling(tmp_path):
    rng = np.random.default_rng(3)
    views = directions_from_degrees([0, 40], [0, 90])
    light = np.concatenate([directions_from_degrees([0, 30, 60], [0, 10, 20]),
                            directions_from_degrees([5, 30, 60], [0, 10, 20])])  # shifted at v=1
    s = Sampling(light, np.repeat(views, 3, axis=0))
    truth = rng.uniform(0.1, 1, (H, W, 6, 3))
    write_dfmf(tmp_path / "m.btf", truth, ncomp=6, scalar=8, sampling=s)
    with unibtf.open(tmp_path / "m.btf") as b:
        assert b.sampling.n_lights is None and not b.metadata.extra["shared_light_list"]
        np.testing.assert_allclose(b.sampling.light, light, atol=1e-6)
        np.testing.assert_allclose(b.to_array(), truth, atol=1e-6)


def test_rows_are_flipped_and_pairs_light_fastest(tmp_path, raw_dfmf):
    """Hand-built file: rank 1, U[row] = row + 1, SxV[col] = col: value = (row+1) * col."""
    nv, nl, w, h = 2, 3, 4, 3
    views = np.array([[0.0, 0.0], [0.6, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.4, 0.5], [0.8, 2.0]]] * nv)
    u = np.arange(1, nl * nv + 1, dtype=float)[:, None]
    sxv = np.arange(w * h, dtype=float)[:, None]
    path = tmp_path / "raw.btf"
    path.write_bytes(raw_dfmf(views, lights, w, h, [(u, sxv)] * 3))
    with unibtf.open(path) as b:
        a = b.to_array()  # (H, W, n, 3)
        for y in range(h):
            for x in range(w):
                col = (h - 1 - y) * w + x  # file row 0 is the bottom
                np.testing.assert_array_equal(a[y, x, :, 0], u[:, 0] * col)
        v, l = 1, 2
        np.testing.assert_allclose(
            b.sampling.light[v * nl + l],
            [np.sin(0.8) * np.cos(2.0), np.sin(0.8) * np.sin(2.0), np.cos(0.8)],
            atol=1e-6,
        )
        np.testing.assert_allclose(b.sampling.view[v * nl + l, 2], np.cos(0.6), atol=1e-6)


def test_texels_from_factors_equal_full_images_and_raw_factors(tmp_path, sampling):
    rng = np.random.default_rng(4)
    truth = rng.uniform(0.05, 2.0, (H, W, len(sampling), 3))
    write_dfmf(tmp_path / "m.btf", truth, ncomp=5, scalar=2, colour_model=11, sampling=sampling)
    with unibtf.open(tmp_path / "m.btf") as b:
        images = np.stack([b.image(i) for i in range(len(b.sampling))], axis=2)  # (H, W, n, 3)
        ys, xs = rng.integers(0, H, 9), rng.integers(0, W, 9)
        tex = b.texels(ys, xs)
        np.testing.assert_allclose(tex, images[ys, xs], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b.abrdf(2, 3), images[2, 3], rtol=1e-5, atol=1e-6)
        f = b.factors()
        assert not f.factor_log_domain and f.colour_model == 11 and f.flip_rows
        cols = f.texel_column(ys, xs)
        stored = np.stack([c.SxV[cols].astype(np.float64) @ c.U.astype(np.float64).T
                           for c in f.channels], axis=-1)  # (N, n, 3)
        np.testing.assert_allclose(decode_model11(stored), tex, rtol=1e-5, atol=1e-6)
        assert isinstance(f.channels[0].SxV, np.memmap) or isinstance(f.channels[0].SxV.base,
                                                                       np.ndarray)
        # only some pairs, computed from the factors, agree with the whole ABRDFs
        assert b.factorised and b.log_factors() is None  # colour model 11: not log-linear
        pairs = np.array([len(b.sampling) - 1, 0, 4])
        flat = ys * W + xs
        np.testing.assert_allclose(b.read_flat(flat, pairs), tex[:, pairs], rtol=1e-5, atol=1e-6)


def test_log_domain_dfmf_marked_and_restored(tmp_path, sampling):
    eps = 1e-3
    logv = low_rank_channels(
        len(sampling), np.random.default_rng(6), -0.6, 0.6
    )  # log(x + eps), low rank
    truth = np.exp(logv) - eps
    write_dfmf(tmp_path / "m.btf", truth, ncomp=RANK, scalar=4, log_domain_eps=eps,
               sampling=sampling)
    assert b'dynamic_range="log"' in (tmp_path / "m.btf").read_bytes()[:2000]
    with unibtf.open(tmp_path / "m.btf") as b:
        np.testing.assert_allclose(b.to_array(), truth, rtol=1e-5, atol=1e-6)
        f = b.factors()
        assert f.factor_log_domain and f.log_domain_eps == eps
        c = f.channels[0]
        col = f.texel_column(1, 2)
        np.testing.assert_allclose(c.U.astype(float) @ c.SxV[col].astype(float),
                                   logv[1, 2, :, 0], atol=1e-5)


@pytest.mark.parametrize("extension", [None, 0, 1, 2])
def test_fmf_variants(tmp_path, sampling, extension):
    rng = np.random.default_rng(7)
    log_domain = extension is not None and extension >= 1
    # FMF factorises all channels together: make the (3 n) x texels matrix low rank
    a, bm = rng.uniform(0.2, 1, (H * W, RANK)), rng.uniform(0.2, 1, (RANK, 3 * len(sampling)))
    lowrank = (a @ bm).reshape(H, W, len(sampling), 3)
    truth = np.exp(lowrank) - LOG_EPS if log_domain else lowrank
    hmap = rng.standard_normal((3, 4)).astype(np.float16) if extension == 2 else None
    write_fmf(tmp_path / "f.btf", truth, ncomp=RANK, scalar=8, sampling=sampling,
              extension=extension, log_domain=log_domain, height_map=hmap)
    with unibtf.open(tmp_path / "f.btf") as b:
        np.testing.assert_allclose(b.to_array(), truth, rtol=2e-6, atol=1e-6)
        assert b.factors().factor_log_domain == log_domain
        assert b.metadata.extra["fmf_extension"] == extension
        if hmap is not None:
            np.testing.assert_array_equal(b.height_map, hmap.astype(np.float32))
        img = b.image(4)
        np.testing.assert_allclose(img, truth[:, :, 4], rtol=2e-6, atol=1e-6)
    info = unibtf.describe(tmp_path / "f.btf")
    assert info["format"] == "ubo2014" and "FMF" in info["variant"]


def test_cosine_flag_recorded_and_optional_division(tmp_path, sampling):
    truth = np.random.default_rng(8).uniform(0.1, 1, (H, W, len(sampling), 3))
    write_dfmf(tmp_path / "c.btf", truth, ncomp=min(24, H * W), scalar=8, sampling=sampling,
               cosine_flag=True)
    cos = np.maximum(sampling.light[:, 2], 1e-3)
    with Ubo2014Btf(tmp_path / "c.btf") as b:
        assert b.cosine_flag and b.metadata.extra["cosine_flag"]
        stored = b.to_array()
    with Ubo2014Btf(tmp_path / "c.btf", cosine="remove") as b:
        np.testing.assert_allclose(b.to_array(), stored / cos[:, None], rtol=1e-5)
        np.testing.assert_allclose(b.image(7), stored[:, :, 7] / cos[7], rtol=1e-5)
    with Ubo2014Btf(tmp_path / "c.btf", cosine="include") as b:  # flag set: nothing to add
        np.testing.assert_array_equal(b.to_array(), stored)


def test_rotations_are_exposed(tmp_path, sampling):
    truth = np.random.default_rng(9).uniform(0.1, 1, (H, W, len(sampling), 3))
    rot = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])
    write_dfmf(tmp_path / "r.btf", truth, ncomp=2, sampling=sampling, rotations=rot)
    with unibtf.open(tmp_path / "r.btf") as b:
        np.testing.assert_array_equal(b.rotations, rot.astype(np.float32))
        assert b.metadata.extra["rotations"] == 2


def test_hdr_values_are_not_clamped(tmp_path, sampling):
    truth = np.full((H, W, len(sampling), 3), 0.5)
    truth[1, 2, 3] = [40.0, 250.0, 1000.0]
    write_dfmf(tmp_path / "h.btf", truth, ncomp=2, scalar=4, sampling=sampling)
    with unibtf.open(tmp_path / "h.btf") as b:
        np.testing.assert_allclose(b.abrdf(1, 2)[3], [40.0, 250.0, 1000.0], rtol=1e-5)
        assert b.to_array().max() > 999


def test_describe_lists_the_facts(tmp_path, sampling):
    truth = decode_model11(low_rank_channels(len(sampling), np.random.default_rng(10), -0.4, 0.4))
    write_dfmf(tmp_path / "d.btf", truth, ncomp=4, scalar=2, colour_model=11, sampling=sampling)
    info = unibtf.describe(tmp_path / "d.btf")
    assert info["variant"] == "UBO2014 DFMF (!DFMF08FCR)"
    assert info["texels"] == f"{H} x {W}" and "6 lights x 4 views" in info["sampling"]
    assert info["colour_model"] == 11 and info["scalar_size"] == [2, 2, 2]
    assert info["ncomp"] == 4 and info["cosine_flag"] is False and info["rotations"] == 0
    lo, hi = info["value_range_sampled"]  # all 35 texels are sampled here
    np.testing.assert_allclose([lo, hi], [truth.min(), truth.max()], rtol=1e-2)


def test_half_overflow_is_refused(tmp_path, sampling):
    truth = np.full((H, W, len(sampling), 3), 3e4)
    with pytest.raises(ValueError, match="half-float range"):
        write_dfmf(tmp_path / "o.btf", truth, ncomp=1, scalar=2, sampling=sampling)
    assert not list(tmp_path.iterdir())  # atomic: nothing left behind


# ------------------------------------------------------------------ bad input
def test_wrong_magic(tmp_path, small_raw_file):
    path, data = small_raw_file
    path.write_bytes(b"!XYZW08FC" + data[9:])
    with pytest.raises(BtfFormatError, match="signature") as e:
        Ubo2014Btf(path)
    assert str(path) in str(e.value) and e.value.offset == 0


@pytest.mark.parametrize("keep", [12, 100, 300, 400, -1])
def test_truncated_file_names_offset(tmp_path, small_raw_file, keep):
    path, data = small_raw_file
    path.write_bytes(data[:keep] if keep > 0 else data[:-1])
    with pytest.raises(BtfFormatError) as e:
        Ubo2014Btf(path)
    assert str(path) in str(e.value)
    assert ("ends" in e.value.problem or "too short" in e.value.problem
            or "size" in e.value.problem)


def test_meta_size_field_mismatch(tmp_path, raw_dfmf, small_raw_file):
    _, good = small_raw_file
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    f = [(np.ones((6, 1)), np.ones((12, 1)))] * 3
    p = tmp_path / "s.btf"
    p.write_bytes(raw_dfmf(views, lights, 4, 3, f, meta_size_delta=4))
    with pytest.raises(BtfFormatError, match="meta block size field") as e:
        Ubo2014Btf(p)
    assert e.value.offset == 10


def test_inconsistent_light_lists(tmp_path, raw_dfmf):
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = [np.array([[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]), np.array([[0.0, 0.0], [0.3, 0.5]])]
    p = tmp_path / "l.btf"
    p.write_bytes(raw_dfmf(views, lights, 4, 3, [(np.ones((6, 1)), np.ones((12, 1)))] * 3))
    with pytest.raises(BtfFormatError, match="inconsistent light lists: view 1 has 2 lights"):
        Ubo2014Btf(p)


def test_row_count_must_match_the_sampling(tmp_path, raw_dfmf):
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    p = tmp_path / "r.btf"
    p.write_bytes(raw_dfmf(views, lights, 4, 3, [(np.ones((5, 1)), np.ones((12, 1)))] * 3))
    with pytest.raises(BtfFormatError, match="5 rows, expected 6"):
        Ubo2014Btf(p)


@pytest.mark.parametrize("what", ["texels", "views", "lights", "components", "rotations"])
def test_header_claiming_huge_sizes_fails_fast_without_allocating(tmp_path, raw_dfmf, what):
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    data = bytearray(raw_dfmf(views, lights, 4, 3, [(np.ones((6, 1)), np.ones((12, 1)))] * 3))
    meta_end = 10 + struct.unpack_from("<I", data, 10)[0]
    dirs_end = meta_end + 4 + 2 * (12 + 3 * 8)
    big = 0xFFFFFFFF
    if what == "texels":  # W = H = 65535: 2^32 texels
        struct.pack_into("<II", data, dirs_end, 65535, 65535)
    elif what == "views":
        struct.pack_into("<I", data, meta_end, big)
    elif what == "lights":
        struct.pack_into("<I", data, meta_end + 12, big)
    elif what == "rotations":
        struct.pack_into("<I", data, dirs_end + 8, big)
    else:  # channel 0: nc
        struct.pack_into("<I", data, dirs_end + 12 + 4 + 4 + 12 + 36 + 1, big)
    p = tmp_path / "huge.btf"
    p.write_bytes(bytes(data))
    t0 = time.perf_counter()
    with pytest.raises(BtfFormatError):
        Ubo2014Btf(p)
    assert time.perf_counter() - t0 < 0.5


def test_trailing_bytes_are_an_error(tmp_path, small_raw_file):
    path, data = small_raw_file
    path.write_bytes(data + b"\0\0\0\0")
    with pytest.raises(BtfFormatError, match="4 bytes after the last factor"):
        Ubo2014Btf(path)


def test_unknown_colour_model_and_scalar_size(tmp_path, raw_dfmf):
    views = np.array([[0.0, 0.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5]]])
    f = [(np.ones((2, 1)), np.ones((2, 1)))] * 3
    p = tmp_path / "m.btf"
    p.write_bytes(raw_dfmf(views, lights, 2, 1, f, colour_model=7))
    with pytest.raises(BtfFormatError, match="colour model 7 is not supported"):
        Ubo2014Btf(p)
    data = bytearray(raw_dfmf(views, lights, 2, 1, f))
    at = data.index(struct.pack("<BIII", 4, 1, 2, 2))
    data[at] = 3
    p.write_bytes(bytes(data))
    with pytest.raises(BtfFormatError, match="scalar size 3") as e:
        Ubo2014Btf(p)
    assert e.value.offset == at


def test_directions_below_the_horizon(tmp_path, raw_dfmf):
    views = np.array([[2.0, 0.0]])  # theta > pi / 2
    lights = np.array([[[0.0, 0.0]]])
    p = tmp_path / "d.btf"
    p.write_bytes(raw_dfmf(views, lights, 1, 1, [(np.ones((1, 1)), np.ones((1, 1)))] * 3))
    with pytest.raises(BtfFormatError, match="upper hemisphere"):
        Ubo2014Btf(p)


def test_non_finite_factors_are_reported_with_offset(tmp_path, small_raw_file):
    path, data = small_raw_file
    h = parse_header(path)
    c = h.channels[1]
    data = bytearray(data)
    off = c.SxV_offset + (5 * c.ncomp + 1) * 2
    data[off:off + 2] = np.array([np.nan], "<f2").tobytes()
    path.write_bytes(bytes(data))
    with Ubo2014Btf(path) as b:  # the header is fine; the value is found when read
        b.abrdf(0, 0)
        y, x = (h.height - 1 - 5 // h.width), 5 % h.width
        with pytest.raises(BtfFormatError, match="SxV row 5") as e:
            b.abrdf(y, x)
        assert e.value.offset == c.SxV_offset + 5 * c.ncomp * 2
        with pytest.raises(BtfFormatError):
            b.image(0)
