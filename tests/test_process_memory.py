"""`unibtf.process_memory`: peak RSS that is this process's own."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib


def test_peak_follows_an_allocation_and_reset_lowers_it():
    if not reset_peak_rss():
        pytest.skip("this system cannot reset the peak RSS mark")
    before = rss_mib()
    block = np.ones(64 << 20, np.uint8)  # 64 MiB, touched
    assert peak_rss_mib() - before > 60
    del block
    assert reset_peak_rss()
    assert peak_rss_mib() - rss_mib() < 8


def test_a_child_of_a_large_parent_reports_its_own_peak():
    block = np.ones(400 << 20, np.uint8)  # the parent holds 400 MiB while the child runs
    child = "from unibtf.process_memory import peak_rss_mib; print(peak_rss_mib())"
    out = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True,
                         check=True, close_fds=True, preexec_fn=lambda: None)
    assert float(out.stdout) < 200  # an interpreter with numpy: ~30-60 MiB
    del block
