import math

import numpy as np
import pytest

from unibtf.evaluate.metrics import (
    ErrorAccumulator,
    mse_x1e4,
    per_texel_mse_x1e4,
    psnr_db,
    psnr_peak,
)


def test_mse_and_psnr_closed_forms():
    a = np.zeros((4, 5, 3))
    b = np.full((4, 5, 3), 0.01)
    assert mse_x1e4(a, b) == pytest.approx(1.0)  # 1e4 * 1e-4
    assert psnr_db(1e-4, 1.0) == pytest.approx(40.0)
    assert psnr_db(0.0, 1.0) == math.inf
    np.testing.assert_allclose(per_texel_mse_x1e4(a, b), np.ones(4))


def test_accumulator_equals_the_one_shot_metric_over_chunks():
    rng = np.random.default_rng(0)
    y, t = rng.normal(size=(10, 7, 3)), rng.normal(size=(10, 7, 3))
    acc = ErrorAccumulator()
    for s in range(0, 10, 3):
        acc.add(y[s:s + 3], t[s:s + 3], y[s:s + 3] * 2, t[s:s + 3] * 2)
    assert acc.mse_x1e4 == pytest.approx(mse_x1e4(y, t))
    assert acc.mse_linear == pytest.approx(4 * mse_x1e4(y, t) / 1e4)


def test_psnr_peak_is_the_999th_percentile():
    v = np.arange(100001, dtype=np.float32) / 100000.0
    assert psnr_peak(v) == pytest.approx(0.999, abs=1e-4)
