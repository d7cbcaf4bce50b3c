import numpy as np
import pytest

from unibtf.baselines.pca import (
    components_for_budget,
    fit_material_pca,
    fit_pca,
    total_storage_components,
)
from unibtf.preprocess import LogStandardize


def test_pca_is_exact_at_full_rank_and_optimal_below_it():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(40, 6)) @ rng.normal(size=(6, 300)) + 3.0  # rank 6 + mean
    m = fit_pca(y, 6)
    np.testing.assert_allclose(m.reconstruct(m.project(y)), y, atol=1e-9)
    np.testing.assert_allclose(m.basis @ m.basis.T, np.eye(6), atol=1e-9)
    # q < rank: the error equals the discarded singular values (Eckart-Young)
    sv = np.linalg.svd(y - y.mean(0), compute_uv=False)
    m3 = fit_pca(y, 3)
    err = np.sum((m3.reconstruct(m3.project(y)) - y) ** 2)
    assert err == pytest.approx(np.sum(sv[3:] ** 2), rel=1e-9)


def test_tall_and_wide_matrices_both_reach_the_optimal_error():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(50, 20))
    tall = fit_pca(y, 4)  # T > D: D x D Gram
    wide = fit_pca(y.T, 4)  # T < D: T x T Gram
    sv_t = np.linalg.svd(y - y.mean(0), compute_uv=False)
    err_t = np.sum((tall.reconstruct(tall.project(y)) - y) ** 2)
    assert err_t == pytest.approx(np.sum(sv_t[4:] ** 2), rel=1e-9)
    sv = np.linalg.svd(y.T - y.T.mean(0), compute_uv=False)
    err = np.sum((wide.reconstruct(wide.project(y.T)) - y.T) ** 2)
    assert err == pytest.approx(np.sum(sv[4:] ** 2), rel=1e-9)


def test_total_storage_budget_counts_basis_and_mean():
    # 32 x 32 texels, rings81 (D = 6561 x 3): the Table 1 setting
    t, d = 1024, 6561 * 3
    assert total_storage_components(t, d, 8) is None  # the mean alone needs 19683 floats
    assert total_storage_components(t, d, 16) is None
    assert total_storage_components(t, d, 32) == 0  # the mean fits, no component does
    assert total_storage_components(t, d, 64) == 2
    assert total_storage_components(t, d, 128) == 5
    q = total_storage_components(t, d, 128)
    assert t * q + q * d + d <= t * 128 < t * (q + 1) + (q + 1) * d + d
    # a 400 x 400 Bonn material (D = 22801 x 3)
    assert total_storage_components(160000, 22801 * 3, 8) == 5
    assert components_for_budget("per_texel", 8, t, d) == 8


def test_material_pca_works_in_the_preprocessed_space(random_btf):
    pre = LogStandardize(1e-3, -1.5, 1.2)
    m = fit_material_pca(random_btf, pre, 30)
    y = pre.forward(random_btf.values.reshape(30, -1))
    np.testing.assert_allclose(m.reconstruct(m.project(y)), y, atol=1e-4)
    sub = fit_material_pca(random_btf, pre, 3, fit_texels=10, seed=0)
    assert sub.components == 3 and sub.mean.shape == (169 * 3,)


def test_total400_budget_amortises_the_basis_over_a_full_size_material():
    from unibtf.baselines.pca import BUDGETS, components_for_budget

    assert "total400" in BUDGETS
    # the figures: k = 32 -> 28 components at rings81, 22 at Dome 1
    assert components_for_budget("total400", 32, 1024, 3 * 6561) == 28
    assert components_for_budget("total400", 32, 1024, 3 * 22801) == 22
    # independent of the evaluated material's own size, unlike "total"
    assert components_for_budget("total400", 32, 16, 3 * 6561) == 28
    assert components_for_budget("total", 32, 16, 3 * 6561) is None
    for k in (8, 16, 64, 128):
        q = components_for_budget("total400", k, 1024, 3 * 6561)
        # 400 x 400 x q + q x dims <= 400 x 400 x k < 400 x 400 x (q + 1) + (q + 1) x dims
        assert 160000 * q + q * 3 * 6561 <= 160000 * k < 160000 * (q + 1) + (q + 1) * 3 * 6561
