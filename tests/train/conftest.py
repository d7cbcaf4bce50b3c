"""A tiny database of simple analytic materials, written the way unibtf.synth writes
one (one container per material + database.json), for trainer tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from train_fixtures import tiny_sampling, write_tiny_database


@pytest.fixture(scope="session")
def tiny_database(tmp_path_factory) -> Path:
    """2 classes x 3 materials (2 train + 1 validation each), 6 x 6 texels, 49 pairs."""
    return write_tiny_database(tmp_path_factory.mktemp("db") / "db")


@pytest.fixture
def make_database():
    """The database writer itself, for tests that need other sizes or samplings."""
    return write_tiny_database


@pytest.fixture(scope="session")
def synth_database(tmp_path_factory) -> Path:
    """The real database writer (unibtf.synth.build_database) at toy size: wood and felt,
    materials 1, 2 (train) and 12 (validation), 6 x 6 texels, 49 pairs."""
    from unibtf.synth import build_database

    out = tmp_path_factory.mktemp("synthdb") / "db"
    build_database(out, texels=6, sampling=tiny_sampling(), classes=("wood", "felt"),
                   indices=(1, 2, 12), progress=False, workers=1)
    return out
