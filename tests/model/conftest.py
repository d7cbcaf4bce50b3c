"""Fixtures of the model tests: a tiny training database (the train tests' writer)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


@pytest.fixture
def tiny_train_database(tmp_path) -> Path:
    """A tiny two-material database in ``tmp_path / "db"`` (tests/train/train_fixtures.py)."""
    spec = importlib.util.spec_from_file_location(
        "train_fixtures_for_model_tests", Path(__file__).parents[1] / "train" / "train_fixtures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.write_tiny_database(tmp_path / "db")
