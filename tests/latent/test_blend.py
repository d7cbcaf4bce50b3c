"""Latent blends: endpoints, linearity, masks, and rendering the blend."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import unibtf
from unibtf.errors import UnibtfError
from unibtf.latent.blend import blend_latents, load_mask, tile_to, write_blend


def _maps():
    rng = np.random.default_rng(0)
    return rng.normal(size=(6, 8, 4)).astype(np.float32), rng.normal(size=(3, 4, 4)).astype(
        np.float32)


def test_scalar_blend_endpoints_and_linearity():
    a, b = _maps()
    bt = tile_to(b, 6, 8)
    np.testing.assert_array_equal(bt[3:, 4:], b)  # repeat-tiled
    np.testing.assert_array_equal(blend_latents(a, b, 0.0), a)
    np.testing.assert_allclose(blend_latents(a, b, 1.0), bt, atol=1e-7)
    np.testing.assert_allclose(blend_latents(a, b, 0.25), 0.75 * a + 0.25 * bt, atol=1e-6)
    with pytest.raises(UnibtfError, match=r"\[0, 1\]"):
        blend_latents(a, b, 1.5)
    with pytest.raises(UnibtfError, match="same k"):
        blend_latents(a, b[..., :3], 0.5)


def test_mask_blend_from_an_image(tmp_path):
    a, b = _maps()
    img = np.zeros((6, 8), dtype=np.uint8)
    img[:, 4:] = 255  # right half = B
    Image.fromarray(img).save(tmp_path / "mask.png")
    m = load_mask(tmp_path / "mask.png", 6, 8)
    np.testing.assert_array_equal(m, img / 255.0)
    out = blend_latents(a, b, m)
    np.testing.assert_array_equal(out[:, :4], a[:, :4])
    np.testing.assert_allclose(out[:, 4:], tile_to(b, 6, 8)[:, 4:], atol=1e-7)
    with pytest.raises(UnibtfError, match="cannot read the mask"):
        load_mask(tmp_path / "nope.png", 6, 8)


def test_rendered_blend(tmp_path):
    torch.manual_seed(0)
    codec = unibtf.UniversalCodec(unibtf.model.model_preset("cpu", latent_size=4)).eval()
    a, b = _maps()
    from unibtf.render.job import default_scene

    scene = default_scene("plane", width=24, height=24)
    paths = write_blend(tmp_path / "b.png", codec, a, b, strip=3, scene=scene,
                        latents_out=tmp_path / "b.npy")
    assert Image.open(paths[0]).size == (72, 24)
    np.testing.assert_allclose(np.load(paths[1]), blend_latents(a, b, 0.5), atol=1e-7)
