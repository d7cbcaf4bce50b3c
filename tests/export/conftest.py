"""Small codecs and latent maps for the export tests (random weights, built here)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import unibtf
from unibtf.model import model_preset


def make_codec(k: int, seed: int = 0):
    """A cpu-preset codec with random (He-initialised) weights and non-trivial
    preprocessing statistics."""
    torch.manual_seed(seed)
    codec = unibtf.UniversalCodec(model_preset("cpu", latent_size=k)).eval()
    codec.preprocessing = unibtf.LogStandardize(eps=1e-3, mu=-1.2, sigma=1.1)
    return codec


@pytest.fixture
def codec_factory():
    """make_codec(k, seed) as a fixture (tests import no conftest)."""
    return make_codec


@pytest.fixture
def codec8():
    return make_codec(8)


@pytest.fixture
def latents8():
    return np.random.default_rng(1).normal(0, 1, (6, 7, 8)).astype(np.float32)
