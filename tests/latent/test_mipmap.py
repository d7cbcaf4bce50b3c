"""Latent pyramids: sizes, mean preservation, trilinear lookup, and the Fig. 9 bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.errors import UnibtfError
from unibtf.latent.mipmap import (
    build_pyramid,
    compare_filtering,
    filter_matrix,
    lookup_trilinear,
    mip_level,
    write_mip_figure,
)
from unibtf.render.texture import lookup_bilinear

FIG9_MATERIAL = ("fabric", 12)
FIG9_BOUND = 0.15
"""Largest relative linear-RGB RMSE of decode(filter(z)) against filter(decode(z)) at any
level of a held-out material with the shipped k = 32 codec (measured 0.129 at the 8 x 8
level on fabric12, against 0.46 without filtering: docs/applications.md)."""


@pytest.mark.parametrize("shape,sizes", [((32, 32), [32, 16, 8, 4, 2, 1]),
                                         ((12, 40), [(12, 40), (6, 20), (3, 10), (1, 5),
                                                     (1, 2), (1, 1)])])
def test_pyramid_sizes(shape, sizes):
    lat = np.random.default_rng(0).normal(size=(*shape, 5))
    pyr = build_pyramid(lat)
    got = [p.shape[:2] for p in pyr]
    want = [s if isinstance(s, tuple) else (s, s) for s in sizes]
    assert got == want
    assert all(p.shape[2] == 5 and p.dtype == np.float32 for p in pyr)
    assert len(build_pyramid(lat, levels=3)) == 3


@pytest.mark.parametrize("filter", ["box", "gaussian"])
@pytest.mark.parametrize("shape", [(16, 16), (12, 20), (7, 5)])
def test_filters_preserve_the_mean(filter, shape):
    lat = np.random.default_rng(1).gamma(2.0, size=(*shape, 4))
    for p in build_pyramid(lat, filter=filter):
        np.testing.assert_allclose(p.mean(axis=(0, 1)), lat.mean(axis=(0, 1)), rtol=1e-5)
    m = filter_matrix(shape[0], filter)
    np.testing.assert_allclose(m.sum(axis=1), 1.0)
    np.testing.assert_allclose(m.sum(axis=0), m.shape[0] / shape[0])


def test_box_level_is_the_two_by_two_average_and_gaussian_smooths():
    lat = np.random.default_rng(2).normal(size=(8, 6, 3))
    lvl = build_pyramid(lat, "box", levels=2)[1]
    manual = lat.reshape(4, 2, 3, 2, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(lvl, manual, rtol=1e-6, atol=1e-6)
    g = build_pyramid(lat, "gaussian", levels=2)[1]
    assert g.std() < lvl.std()  # wider support: smoother
    with pytest.raises(UnibtfError, match="mip filter"):
        build_pyramid(lat, "lanczos")


def test_level_selection_and_trilinear_lookup():
    np.testing.assert_allclose(mip_level([0.3, 1.0, 2.0, 4.0, 6.0, 1e9], 4),
                               [0, 0, 1, 2, np.log2(6), 3])
    pyr = build_pyramid(np.random.default_rng(3).normal(size=(16, 16, 4)))
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0, 3, 50), rng.uniform(-1, 1, 50)
    np.testing.assert_allclose(lookup_trilinear(pyr, u, v, np.full(50, 2.0)),
                               lookup_bilinear(pyr[2], u, v), atol=1e-6)
    half = lookup_trilinear(pyr, u, v, np.full(50, 1.25))
    np.testing.assert_allclose(half, 0.75 * lookup_bilinear(pyr[1], u, v)
                               + 0.25 * lookup_bilinear(pyr[2], u, v), atol=1e-6)


def test_compare_filtering_figure_and_numbers(tmp_path):
    torch.manual_seed(0)
    codec = unibtf.UniversalCodec(unibtf.model.model_preset("cpu", latent_size=8)).eval()
    lat = np.random.default_rng(5).normal(size=(8, 8, 8)).astype(np.float32)
    errors, images = compare_filtering(codec, lat)
    assert [e.size for e in errors] == [(8, 8), (4, 4), (2, 2), (1, 1)]
    assert errors[0].rel_rmse < 1e-5 and errors[0].mse_preprocessed_e4 < 1e-4  # level 0: same
    assert all(np.isfinite([e.rel_rmse, e.psnr_db, e.rel_rmse_unfiltered]).all() for e in errors)
    assert images[1][0].shape == (4, 4, 3)
    write_mip_figure(tmp_path / "fig9.png", errors, images)
    assert (tmp_path / "fig9.png").stat().st_size > 1000


@pytest.mark.slow
def test_fig9_error_on_a_held_out_material_stays_below_the_bound():
    try:
        codec = unibtf.load_default_codec(32)
    except UnibtfError as e:
        pytest.skip(f"needs the shipped k = 32 weights (src/unibtf/weights/cpu_k32.*): {e}")
    btf = unibtf.synth.make_material(*FIG9_MATERIAL[:1], index=FIG9_MATERIAL[1], texels=32,
                                     sampling=unibtf.Sampling.rings81())
    assert btf.metadata.split == "validation"  # never seen in training
    lat = unibtf.encode_btf(codec, btf)
    errors, _ = compare_filtering(codec, lat)
    worst = max(e.rel_rmse for e in errors)
    assert worst < FIG9_BOUND, [round(e.rel_rmse, 4) for e in errors]
    # filtering in latent space beats not filtering at all at the coarse levels
    assert all(e.rel_rmse < e.rel_rmse_unfiltered for e in errors[1:-1])
