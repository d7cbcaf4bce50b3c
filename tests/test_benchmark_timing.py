"""benchmarks/timing.py: each timed call is warm and paired with the GEMM sample before
it, and the ratio follows that pairing (the figures of RESULTS.md rest on it)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import timing  # noqa: E402


class FakeRoofline:
    """Returns scripted FLOP/s and logs its samples in a shared call log."""

    def __init__(self, rates, log):
        self.rates, self.log = list(rates), log

    def sample(self):
        self.log.append("gemm")
        return self.rates.pop(0)


def test_every_timed_call_follows_a_gemm_sample_and_a_rewarm_call():
    log = []
    kernels = {"a": lambda: log.append("a"), "b": lambda: log.append("b")}
    roof = FakeRoofline([1.0] * 5, log)
    out = timing.interleaved(kernels, repeats=2, roofline=roof, warmup=1, rewarm=1)
    # warm-up of each, one GEMM to settle, then per round and kernel: GEMM, rewarm, timed
    assert log == ["a", "b", "gemm"] + ["gemm", "a", "a", "gemm", "b", "b"] * 2
    assert {k: len(v) for k, v in out.seconds.items()} == {"a": 2, "b": 2}
    assert out.roofline == {"a": [1.0, 1.0], "b": [1.0, 1.0]}
    assert len(out.all_roofline()) == 4


def test_ratio_pairs_each_call_with_its_own_gemm_sample():
    out = timing.Interleaved(seconds={"k": [1.0, 4.0, 2.0]},
                             roofline={"k": [10.0, 2.5, 2.5]})
    # paired: 1 / 10, 0.25 / 2.5, 0.5 / 2.5 -> median 0.1 (median over median: 0.2)
    assert out.ratio("k", 1.0) == pytest.approx(0.1)
    assert out.ratios("k", 1.0) == pytest.approx([0.1, 0.1, 0.2])
    assert out.ratio_upper_quartile("k", 1.0) == pytest.approx(0.15)  # between 0.1 and 0.2


def test_without_a_roofline_only_seconds_are_recorded():
    out = timing.interleaved({"k": lambda: None}, repeats=3, rewarm=1)
    assert len(out.seconds["k"]) == 3 and out.roofline == {}


def test_the_roofline_samples_the_fastest_gemm_backend():
    roof = timing.Roofline(size=256)
    backends = timing.gemm_backends(roof.a, roof.b, roof.out)
    assert set(roof.backend_rates) == set(backends) and "torch.mm" in backends
    assert roof.backend == max(roof.backend_rates, key=roof.backend_rates.get)
    for fn in backends.values():  # every backend computes the same product
        got = fn()
        got = roof.out if got is None else got
        torch.testing.assert_close(got, roof.a @ roof.b, rtol=1e-4, atol=1e-3)
    assert roof.sample() > 0 and roof.describe()["backend"] == roof.backend
