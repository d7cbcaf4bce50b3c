"""Fixtures for the format tests (builders live in format_fixtures.py)."""

from __future__ import annotations

import numpy as np
import pytest
from format_fixtures import build_raw_dfmf


@pytest.fixture
def raw_dfmf():
    return build_raw_dfmf


@pytest.fixture
def small_raw_file(tmp_path):
    """A valid 4 x 3 texel, 3 lights x 2 views DFMF: (path, bytes)."""
    rng = np.random.default_rng(1)
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    factors = [(rng.random((6, 2)), rng.random((12, 2))) for _ in range(3)]
    data = build_raw_dfmf(views, lights, 4, 3, factors, scalar=2)
    path = tmp_path / "small.btf"
    path.write_bytes(data)
    return path, data
