"""Shared pytest fixtures: small samplings and materials built in the test itself."""

from __future__ import annotations

import numpy as np
import pytest

from unibtf import ArrayBtf, BtfMetadata, Sampling
from unibtf.sampling import directions_from_degrees


@pytest.fixture
def small_sampling() -> Sampling:
    """A 13 x 13 product sampling (169 pairs) over two rings and the pole."""
    theta = [0] + [30] * 6 + [60] * 6
    phi = [0] + [60 * k for k in range(6)] + [30 + 60 * k for k in range(6)]
    d = directions_from_degrees(theta, phi)
    return Sampling.product(d, d, name="small13")


@pytest.fixture
def random_btf(small_sampling) -> ArrayBtf:
    rng = np.random.default_rng(0)
    values = rng.gamma(2.0, 0.2, size=(6, 5, len(small_sampling), 3)).astype(np.float32)
    return ArrayBtf(values, small_sampling, BtfMetadata(name="random", material_class="test"))


@pytest.fixture
def native_kernels():
    """The native CPU kernels. They must load wherever a C compiler exists (a failed
    build fails the test); without one the test is skipped."""
    import shutil

    from unibtf.model.native import native_kernels as load
    from unibtf.model.native import native_unavailable_reason

    k = load()
    if k is None:
        if shutil.which("cc") or shutil.which("gcc"):
            pytest.fail(f"native kernels did not load: {native_unavailable_reason()}")
        pytest.skip(f"no native kernels: {native_unavailable_reason()}")
    return k
