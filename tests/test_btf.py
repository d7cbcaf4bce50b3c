import numpy as np
import pytest

from unibtf import UnibtfError


def test_texels_abrdf_image_agree(random_btf):
    v = random_btf.values
    np.testing.assert_array_equal(random_btf.abrdf(2, 3), v[2, 3])
    got = random_btf.texels(np.array([0, 5, 2]), np.array([4, 0, 3]))
    np.testing.assert_array_equal(got, v[[0, 5, 2], [4, 0, 3]])
    np.testing.assert_array_equal(random_btf.image(7), v[:, :, 7])
    # the generic image path through texel rows gives the same image
    from unibtf.btf import Btf

    np.testing.assert_array_equal(Btf._read_image(random_btf, 7), v[:, :, 7])


def test_chunks_cover_every_texel_once(random_btf):
    seen = np.concatenate([c.flat for c in random_btf.iter_chunks(7)])
    assert np.array_equal(seen, np.arange(30))
    chunk = next(random_btf.iter_chunks(7))
    np.testing.assert_array_equal(chunk.values, random_btf.values.reshape(30, -1, 3)[:7])


def test_crop_is_a_view(random_btf):
    c = random_btf.crop(1, 2, 3, 2)
    assert (c.height, c.width) == (3, 2)
    np.testing.assert_array_equal(c.to_array(), random_btf.values[1:4, 2:4])
    np.testing.assert_array_equal(c.image(5), random_btf.values[1:4, 2:4, 5])
    with pytest.raises(UnibtfError, match="does not fit"):
        random_btf.crop(4, 0, 3, 1)


def test_out_of_range_texel_is_an_error(random_btf):
    with pytest.raises(UnibtfError, match="out of range"):
        random_btf.abrdf(6, 0)
    with pytest.raises(UnibtfError, match="out of range"):
        random_btf.image(len(random_btf.sampling))


def test_to_array_refuses_huge(random_btf):
    with pytest.raises(UnibtfError, match="GiB decoded"):
        random_btf.to_array(max_bytes=100)


def test_read_flat_at_all_or_some_pairs_and_checks_indices(random_btf):
    v = random_btf.values.reshape(30, -1, 3)
    flat = np.array([29, 0, 7, 7])
    np.testing.assert_array_equal(random_btf.read_flat(flat), v[flat])
    pairs = np.array([5, 0, 3])
    got = random_btf.read_flat(flat, pairs)
    assert got.shape == (4, 3, 3) and got.dtype == np.float32
    np.testing.assert_array_equal(got, v[flat][:, pairs])
    assert not random_btf.factorised and random_btf.log_factors() is None
    with pytest.raises(UnibtfError, match=r"flat texel index out of range \[0, 30\)"):
        random_btf.read_flat([30])
    with pytest.raises(UnibtfError, match=r"pair index out of range"):
        random_btf.read_flat([0], [len(random_btf.sampling)])
    # a crop reads through its parent's grid
    c = random_btf.crop(1, 2, 3, 2)
    np.testing.assert_array_equal(
        c.read_flat([0, 5], [1]), random_btf.values[[1, 3], [2, 3]][:, [1]]
    )
