"""Image quilting on latent maps: output size, provenance of every texel, the boundary
cut and the vectorised candidate search."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.latent.quilting import (
    _candidate_errors,
    minimum_error_cut,
    quilt_latents,
    write_synthesis,
)


def _source(h=24, w=20, k=6, seed=0):
    return np.random.default_rng(seed).normal(size=(h, w, k)).astype(np.float32)


@pytest.mark.parametrize("factor,expect", [(5, (120, 100)), (2.5, (60, 50))])
def test_quilt_has_the_requested_size(factor, expect):
    res = quilt_latents(_source(), factor=factor, seed=1)
    assert res.latents.shape == (*expect, 6) and res.source_yx.shape == (*expect, 2)
    assert quilt_latents(_source(), out_size=(33, 17)).latents.shape == (33, 17, 6)


def test_every_texel_and_patch_comes_from_the_source():
    src = _source()
    res = quilt_latents(src, factor=3, patch=8, overlap=3, seed=2)
    ys, xs = res.source_yx[..., 0], res.source_yx[..., 1]
    np.testing.assert_array_equal(res.latents, src[ys, xs])  # hard cut: exact copies
    h, w = res.latents.shape[:2]
    for oy, ox, sy, sx in res.placements:
        # the part of each patch no other patch overlaps (step 5 = patch 8 - overlap 3)
        # keeps exactly the patch's own source texels
        inner = (slice(oy + 3, min(oy + 5, h)), slice(ox + 3, min(ox + 5, w)))
        dy, dx = np.mgrid[inner]
        np.testing.assert_array_equal(ys[inner], sy + dy - oy)
        np.testing.assert_array_equal(xs[inner], sx + dx - ox)
    # neighbouring output texels mostly keep their source neighbours (patches, not noise)
    same = (ys[:, 1:] == ys[:, :-1]) & (xs[:, 1:] == xs[:, :-1] + 1)
    assert same.mean() > 0.7
    a = quilt_latents(src, factor=3, patch=8, overlap=3, seed=2)
    np.testing.assert_array_equal(a.latents, res.latents)  # deterministic per seed


def test_minimum_error_cut_follows_the_cheap_path():
    err = np.ones((6, 4))
    path = [1, 2, 2, 3, 2, 1]
    err[np.arange(6), path] = 0.0
    np.testing.assert_array_equal(minimum_error_cut(err), path)
    err2 = np.ones((5, 3))
    err2[:, 0] = 0  # a straight column
    np.testing.assert_array_equal(minimum_error_cut(err2), 0)


def test_candidate_errors_match_brute_force():
    src = _source(10, 9, 3, seed=4).astype(np.float64)
    rng = np.random.default_rng(5)
    template = rng.normal(size=(4, 4, 3))
    mask = np.zeros((4, 4))
    mask[:, :2] = 1
    mask[:1] = 1
    s = torch.from_numpy(src).permute(2, 0, 1)[None]
    fast = _candidate_errors(s, (s ** 2).sum(1, keepdim=True),
                             torch.from_numpy(template).permute(2, 0, 1),
                             torch.from_numpy(mask)).numpy()
    brute = np.array([[(mask[..., None] * (src[y:y + 4, x:x + 4] - template) ** 2).sum()
                       for x in range(6)] for y in range(7)])
    np.testing.assert_allclose(fast, brute, rtol=1e-9, atol=1e-9)


def test_a_periodic_source_quilts_seamlessly():
    # a source that is a crop of a periodic pattern: the best candidates continue the
    # pattern exactly, so with tolerance 0 the quilt is the pattern itself (shifted)
    period = np.random.default_rng(6).normal(size=(6, 6, 2))
    src = np.tile(period, (4, 4, 1))[:20, :20].astype(np.float32)
    res = quilt_latents(src, out_size=(40, 40), patch=9, overlap=3, tolerance=0.0, seed=0)
    q = res.latents
    np.testing.assert_allclose(q[6:], q[:-6], atol=1e-6)
    np.testing.assert_allclose(q[:, 6:], q[:, :-6], atol=1e-6)


def test_bad_parameters_are_errors():
    with pytest.raises(UnibtfError, match="patch size"):
        quilt_latents(_source(), patch=50)
    with pytest.raises(UnibtfError, match="overlap"):
        quilt_latents(_source(), patch=6, overlap=6)


def test_write_synthesis_latents(tmp_path):
    paths, res = write_synthesis(tmp_path, _source(12, 12), codec=None, factor=2)
    from unibtf.latent.source import read_latent_file

    lat, meta = read_latent_file(paths[0])
    np.testing.assert_array_equal(lat, res.latents)
    assert lat.shape == (24, 24, 6) and meta["factor"] == 2
