"""Property-based fuzz of every ``unibtf`` subcommand's arguments.

The fuzz itself runs in a child process (`cli_fuzz_child.py`) so that its peak RSS is
its own: hypothesis draws command lines from each subcommand's dataclass fields (real
inputs, missing files, folders, junk; NaN, Inf, negative and huge numbers; bad
choices) and the child checks every one exits 0 or 2 with no traceback and changes no
file outside the command's named output. Here we assert its record.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

CHILD = Path(__file__).with_name("cli_fuzz_child.py")
EXAMPLES = int(os.environ.get("UNIBTF_FUZZ_EXAMPLES", "150"))
# torch + the shipped model + a 256 x 256 render sit near 0.6 GiB; a command that
# allocates before validating (a 100,000 x 100,000 image is 120 GB) blows far past it.
PEAK_RSS_CAP_MIB = 1536


@pytest.mark.slow
def test_every_subcommand_exits_cleanly_and_touches_only_its_output(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "UNIBTF_CACHE_DIR":
           os.environ.get("UNIBTF_CACHE_DIR", str(Path.home() / ".cache" / "unibtf"))}
    r = subprocess.run([sys.executable, str(CHILD), str(tmp_path / "sandbox"), str(EXAMPLES),
                        "20261217"], capture_output=True, text=True, env=env, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    record = json.loads(r.stdout.strip().splitlines()[-1])
    failures = record["failures"]
    assert not failures, json.dumps(failures[:8], indent=1)
    # every subcommand got its share (hypothesis stops early only where it has drawn
    # every distinct command line), and some runs succeeded: not all refusals
    from unibtf.cli import build_parser
    from unibtf.cli.command import COMMANDS

    build_parser()
    assert set(record["per_command"]) == set(COMMANDS)
    assert record["examples"] >= EXAMPLES // 2
    assert record["codes"].get("0", 0) >= 5
    assert record["peak_rss_mib"] < PEAK_RSS_CAP_MIB, record
