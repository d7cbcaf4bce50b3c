import numpy as np
import pytest
import torch

from unibtf import LogStandardize, UnibtfError
from unibtf.preprocess import check_values


def test_inverse_holds_to_1e5_relative():
    rng = np.random.default_rng(0)
    x = rng.lognormal(-1.0, 2.0, size=(1000, 3)).astype(np.float64)
    pre = LogStandardize.fit([x[:500], x[500:]])
    y = pre.forward(x)
    assert abs(float(y.mean())) < 1e-6 and abs(float(y.std()) - 1.0) < 1e-6
    np.testing.assert_allclose(pre.inverse(y), x, rtol=1e-5, atol=0)
    xt = torch.tensor(x, dtype=torch.float64)
    torch.testing.assert_close(pre.inverse(pre.forward(xt)), xt, rtol=1e-5, atol=0)


def test_record_round_trip_and_unknown_keys():
    pre = LogStandardize(eps=1e-3, mu=-1.5, sigma=2.0)
    assert LogStandardize.from_dict(pre.to_dict()) == pre
    with pytest.raises(UnibtfError):
        LogStandardize.from_dict({**pre.to_dict(), "colour": 1})


def test_nan_is_an_error_negative_clamped_with_warning():
    with pytest.raises(UnibtfError, match="NaN"):
        check_values(np.array([1.0, np.nan]))
    with pytest.raises(UnibtfError, match="negative"):
        check_values(np.array([1.0, -0.5]))
    with pytest.warns(UserWarning, match="clamped 1"):
        out = check_values(np.array([1.0, -0.5]), clamp_negative=True)
    assert out.min() == 0.0
