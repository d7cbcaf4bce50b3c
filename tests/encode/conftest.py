"""Fixtures for the encode tests: a random-init codec with realistic preprocessing and a
smooth positive material (values well above 0, so log-domain factors are faithful)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.model import model_preset
from unibtf.preprocess import LogStandardize


@pytest.fixture
def codec():
    torch.manual_seed(0)
    return unibtf.UniversalCodec(model_preset("cpu", 16), LogStandardize(1e-3, -2.0, 1.3)).eval()


@pytest.fixture
def smooth_btf(small_sampling) -> unibtf.ArrayBtf:
    """9 x 7 texels on the 169-pair sampling: albedo x a cosine lobe x mild texture."""
    rng = np.random.default_rng(1)
    s = small_sampling
    albedo = rng.uniform(0.05, 0.6, size=(9, 7, 1, 3))
    lobe = (0.3 + s.light[:, 2] * s.view[:, 2] + 0.5 * np.clip(s.light @ [0, 0, 1], 0, 1) ** 8)
    tex = 1.0 + 0.2 * rng.random((9, 7, len(s), 3))
    values = (albedo * lobe[None, None, :, None] * tex + 0.01).astype(np.float32)
    return unibtf.ArrayBtf(values, s, unibtf.BtfMetadata(name="smooth"))
