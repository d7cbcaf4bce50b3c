"""Fixtures: two small structured materials and random-init codecs (fast, CPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.model import model_preset
from unibtf.preprocess import LogStandardize


@pytest.fixture
def two_materials(small_sampling):
    s = small_sampling
    out = []
    for i, name in enumerate(["alpha12", "beta12"]):
        rng = np.random.default_rng(i)
        albedo = rng.uniform(0.05, 0.8, size=(12, 10, 1, 3))
        lobe = 0.2 + s.light[:, 2] * s.view[:, 2] + (i + 1) * np.clip(s.light[:, 2], 0, 1) ** 6
        v = (albedo * lobe[None, None, :, None] * (1 + 0.1 * rng.random((12, 10, len(s), 3))))
        out.append(unibtf.ArrayBtf(v.astype(np.float32), s,
                                   unibtf.BtfMetadata(name=name, split="validation")))
    return out


@pytest.fixture
def random_codecs(two_materials):
    pre = LogStandardize.fit([m.values for m in two_materials])
    torch.manual_seed(0)
    return [unibtf.UniversalCodec(model_preset("cpu", k), pre).eval() for k in (8, 32)]
