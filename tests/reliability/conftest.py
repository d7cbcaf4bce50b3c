"""Fixtures of the reliability tests: a toy database written by `unibtf.synth`."""

from __future__ import annotations

from pathlib import Path

import pytest
from reliability_fixtures import tiny_sampling


@pytest.fixture(scope="session")
def synth_db(tmp_path_factory) -> Path:
    """`unibtf.synth.build_database` at toy size: wood and felt 1, 2 (train) and 12
    (validation), 6 x 6 texels, 49 pairs."""
    from unibtf.synth import build_database

    out = tmp_path_factory.mktemp("reliability_db") / "db"
    build_database(out, texels=6, sampling=tiny_sampling(), classes=("wood", "felt"),
                   indices=(1, 2, 12), progress=False, workers=1)
    return out
