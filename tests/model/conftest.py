"""Fixtures of the model tests: a tiny training database (the train tests' writer), and
each compiled native-kernel variant in turn."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import unibtf.model.native as native_module


@pytest.fixture
def tiny_train_database(tmp_path) -> Path:
    """A tiny two-material database in ``tmp_path / "db"`` (tests/train/train_fixtures.py)."""
    spec = importlib.util.spec_from_file_location(
        "train_fixtures_for_model_tests", Path(__file__).parents[1] / "train" / "train_fixtures.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.write_tiny_database(tmp_path / "db")


@pytest.fixture(params=["generic", "avx2", "avx512"])
def variant(request, native_kernels):
    """Each compiled variant in turn (skipped where this CPU cannot run it), restored
    after the test."""
    variants = native_kernels.variants()
    if request.param not in variants:
        pytest.skip(f"{request.param} is not compiled on this machine type")
    if not variants[request.param]:
        pytest.skip(f"this CPU cannot run the {request.param} variant")
    before = native_module.select_isa(request.param)
    yield request.param
    native_module.select_isa(before)
