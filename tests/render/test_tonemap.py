"""Tone mapping values and the PNG / EXR writers."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from unibtf.errors import UnibtfError
from unibtf.render.tonemap import (
    auto_exposure,
    read_exr,
    tonemap,
    write_exr,
    write_image,
    write_png,
)


def test_tonemap_known_values():
    img = np.array([[[0.0, 1.0, 0.5], [2.0, -1.0, 0.0031308]]], dtype=np.float32)
    out = tonemap(img, 1.0)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out[0, 0], [0, 255, 188])  # sRGB(0.5) = 0.7354
    np.testing.assert_array_equal(out[0, 1], [255, 0, 10])  # clipped, negative -> 0
    assert tonemap(np.full((1, 1, 3), 1.0), 1.0, "reinhard")[0, 0, 0] == 188  # 1 / (1 + 1)
    with pytest.raises(UnibtfError, match="tone mapping"):
        tonemap(img, 1.0, "filmic")


def test_auto_exposure_maps_the_percentile():
    img = np.linspace(0, 4, 1000, dtype=np.float32)[None, :, None].repeat(3, 2)
    e = auto_exposure(img, percentile=100.0, target=0.9)
    assert e == pytest.approx(0.9 / 4.0)
    assert auto_exposure(np.zeros((2, 2, 3))) == 1.0


def test_png_and_exr_round_trip(tmp_path):
    img = np.random.default_rng(0).uniform(0, 3, size=(5, 7, 3)).astype(np.float32)
    used = write_png(tmp_path / "a.png", img, exposure=0.25)
    assert used == 0.25
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), tonemap(img, 0.25))
    write_exr(tmp_path / "a.exr", img)
    np.testing.assert_array_equal(read_exr(tmp_path / "a.exr"), img)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.exr", "a.png"]  # no temp files
    with pytest.raises(UnibtfError, match="unknown image kind"):
        write_image(tmp_path / "a.tiff", img)
