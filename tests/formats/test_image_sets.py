"""UBO2003/ATRIUM zips and UTIA folders built in the test: sampling, values, bad input."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
from format_fixtures import (
    LIGHTS,
    VIEWS,
    H,
    W,
    exr_write,
    make_utia_folder,
    pairs,
    png_bytes,
    srgb8,
)
from PIL import Image

import unibtf
from unibtf import BtfFormatError
from unibtf.formats.image_set import ImageSetBtf
from unibtf.formats.images import write_rgbe
from unibtf.formats.ubo2003 import parse_member_name
from unibtf.sampling import directions_from_degrees


def test_member_names_parse_angles_from_the_end():
    assert parse_member_name("00008 tl000 pl000 tv030 pv030.jpg") == (0, 0, 30, 30)
    assert parse_member_name("set/12 tl075 pl345 tv060 pv120.HDR") == (75, 345, 60, 120)
    assert parse_member_name("readme.txt") is None
    assert parse_member_name("tl000 pl000.jpg") is None


def test_ubo2003_jpeg_zip(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "wool.zip"
    truth = {}
    with zipfile.ZipFile(path, "w") as z:
        order = rng.permutation(len(pairs()))  # zip order and numbering unrelated to angles
        for k, i in enumerate(order):
            (tl, pl), (tv, pv) = pairs()[i]
            px = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
            buf = io.BytesIO()
            Image.fromarray(px).save(buf, format="JPEG", quality=90)
            decoded = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
            truth[(tl, pl, tv, pv)] = srgb8(decoded)
            z.writestr(
                f"wool/{k:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}.jpg", buf.getvalue()
            )
        z.writestr("wool/readme.txt", "not an image")
    with unibtf.open(path) as b:
        s = b.sampling
        assert (s.n_lights, s.n_views) == (4, 3) and (b.height, b.width) == (H, W)
        ld = directions_from_degrees(*np.array(sorted(LIGHTS), float).T)
        vd = directions_from_degrees(*np.array(sorted(VIEWS), float).T)
        np.testing.assert_allclose(s.light_directions(), ld, atol=1e-12)
        np.testing.assert_allclose(s.view_directions(), vd, atol=1e-12)
        tl, pl, tv, pv = [np.round(a).astype(int) % 360 for a in s.degrees()]
        for i in range(len(s)):
            expect = truth[(tl[i], pl[i], tv[i], pv[i])]
            np.testing.assert_allclose(b.image(i), expect, rtol=1e-6, atol=1e-7)
        a = b.to_array()
        np.testing.assert_allclose(a[2, 3, 5], truth[(tl[5], pl[5], tv[5], pv[5])][2, 3], rtol=1e-6)
    info = unibtf.describe(path)
    assert info["format"] == "ubo2003" and "LDR" in info["variant"] and info["images"] == 12


def test_ubo2003_hdr_zip_values_are_linear(tmp_path):
    rng = np.random.default_rng(1)
    path = tmp_path / "hdr.zip"
    truth = {}
    with zipfile.ZipFile(path, "w") as z:
        for k, ((tl, pl), (tv, pv)) in enumerate(pairs()):
            px = rng.random((H, W, 3)) * 20
            data = write_rgbe(px)
            rgbe = np.frombuffer(data[-H * W * 4:], np.uint8).reshape(H, W, 4).astype(float)
            truth[(tl, pl, tv, pv)] = rgbe[:, :, :3] * 2.0 ** (rgbe[:, :, 3:] - 136)
            z.writestr(f"{k:05d} tl{tl:03d} pl{pl:03d} tv{tv:03d} pv{pv:03d}.hdr", data)
    with unibtf.open(path) as b:
        tl, pl, tv, pv = [np.round(a).astype(int) % 360 for a in b.sampling.degrees()]
        for i in (0, 7, 11):
            np.testing.assert_array_equal(
                b.image(i), truth[(tl[i], pl[i], tv[i], pv[i])].astype(np.float32)
            )
        assert "HDR" in b.metadata.extra["variant"]


@pytest.mark.parametrize("layout,ext", [("flat", "png"), ("per-view", "exr"), ("short", "png")])
def test_utia_folder_sampling_and_values(tmp_path, layout, ext):
    root = tmp_path / "mat"
    truth = make_utia_folder(root, layout, ext)
    (root / "notes.txt").write_text("ignored")
    with unibtf.open(root) as b:
        assert type(b).__name__ == "UtiaBtf"
        assert (b.sampling.n_lights, b.sampling.n_views) == (4, 3)
        tl, pl, tv, pv = [np.round(a).astype(int) % 360 for a in b.sampling.degrees()]
        a = b.to_array()  # (H, W, n, 3)
        for i in range(len(b.sampling)):
            np.testing.assert_allclose(a[:, :, i], truth[(tl[i], pl[i], tv[i], pv[i])],
                                       rtol=1e-6, atol=1e-8)
        if ext == "exr":  # float images read back bit-exactly
            np.testing.assert_array_equal(a[:, :, 3], truth[(tl[3], pl[3], tv[3], pv[3])])
        np.testing.assert_array_equal(b.texels([1, 4], [0, 2]), a[[1, 4], [0, 2]])
    info = unibtf.describe(root)
    assert info["format"] == "utia" and info["texels"] == f"{H} x {W}" and info["product"]


def test_shifted_light_at_one_pair_keeps_per_view_grouping(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root)
    old = root / "tl000_pl000_tv000_pv000.png"
    old.rename(root / "tl005_pl000_tv000_pv000.png")  # light moved off the camera
    with unibtf.open(root) as b:
        assert b.sampling.n_lights is None and len(b.sampling) == 12
        np.testing.assert_allclose(b.sampling.light[0], directions_from_degrees(5, 0), atol=1e-12)


def test_missing_image_is_named(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root, skip=(30, 120, 45, 90))
    with pytest.raises(BtfFormatError, match="missing image.*tl030 pl120 tv045 pv090") as e:
        unibtf.open(root)
    assert str(root) in str(e.value)


def test_duplicate_angles_are_named(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root)
    exr_write(root / "tl030_pl000_tv075_pv300.exr", np.ones((H, W, 3)))
    with pytest.raises(BtfFormatError, match="duplicate image for tl030 pl000 tv075 pv300") as e:
        unibtf.open(root)
    assert "tl030_pl000_tv075_pv300.png" in str(e.value) and ".exr" in str(e.value)


def test_images_of_different_sizes_name_both(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root)
    bad = root / "tl060_pl240_tv045_pv090.png"
    bad.write_bytes(png_bytes(np.zeros((H + 1, W, 3), np.uint8)))
    with pytest.raises(BtfFormatError, match=f"is {W} x {H + 1} pixels but .* is {W} x {H}") as e:
        unibtf.open(root)
    assert bad.name in str(e.value) and "tl000_pl000_tv000_pv000.png" in str(e.value)


def test_nan_in_exr_names_the_image(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root, "flat", "exr")
    px = np.ones((H, W, 3), np.float32)
    px[2, 1, 0] = np.inf
    exr_write(root / "tl030_pl120_tv045_pv090.exr", px)
    with unibtf.open(root) as b:
        with pytest.raises(BtfFormatError, match=r"tl030_pl120_tv045_pv090.exr: 1 non-finite"):
            b.texels([0], [0])


def test_view_folder_contradicting_name(tmp_path):
    root = tmp_path / "m"
    make_utia_folder(root, "per-view")
    (root / "tv000_pv000" / "tl000_pl000_tv045_pv090.png").write_bytes(
        png_bytes(np.zeros((H, W, 3), np.uint8)))
    with pytest.raises(
        BtfFormatError, match="says view tv045 pv090 but it lies in folder tv000_pv000"
    ):
        unibtf.open(root)


def test_large_sets_decode_into_a_temporary_memmap(tmp_path):
    root = tmp_path / "m"
    truth = make_utia_folder(root, "flat", "exr")
    b = unibtf.formats.utia.UtiaBtf(root, cache_bytes=1)
    arr = b.decode_all()
    assert isinstance(arr, np.memmap)
    tl, pl, tv, pv = [np.round(a).astype(int) % 360 for a in b.sampling.degrees()]
    np.testing.assert_array_equal(b.abrdf(3, 2)[4], truth[(tl[4], pl[4], tv[4], pv[4])][3, 2])
    tmp = b._tmpdir.name
    b.close()
    import os

    assert not os.path.exists(tmp)
    assert isinstance(b, ImageSetBtf)
