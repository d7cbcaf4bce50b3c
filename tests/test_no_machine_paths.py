"""Nothing of the machine a file was written on: no absolute paths in tracked files, records
that keep paths relative (`unibtf.record_paths`, the model card) and tools found on PATH."""

from __future__ import annotations

import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from unibtf import UniversalCodec
from unibtf.errors import UnibtfError
from unibtf.export.screenshot import find_chromium
from unibtf.model import model_preset
from unibtf.record_paths import portable_command, portable_path
from unibtf.train.model_card import model_card_markdown

REPO = Path(__file__).resolve().parents[1]

# Folders where a machine keeps its checkouts, users, temporary files and tools: a path that
# starts with one of them names that machine. (Tests may invent paths elsewhere, as under
# /srv or /opt, to exercise path handling.) Spelled in parts so this file does not match itself.
_ROOTS = ("work", "home", "root", "tmp", "mnt", "Users", "usr" + "/bin", "usr" + "/local")
MACHINE_PATH = re.compile(r"(?<![\w.~$/-])/(?:" + "|".join(_ROOTS) + r")/")

ALLOWED = (
    re.compile(r"^#!" + "/usr" + r"/bin/env \w+$"),  # a script's shebang line
)
"""Lines that may hold such a path: each pattern matches a whole line."""


def machine_paths(text: str) -> list[tuple[int, str]]:
    """(line number, line) of every line of ``text`` naming an absolute machine path."""
    return [(i, line) for i, line in enumerate(text.splitlines(), 1)
            if MACHINE_PATH.search(line) and not any(a.match(line) for a in ALLOWED)]


def _tracked_text_files() -> list[Path]:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True)
    files = []
    for name in out.stdout.decode().split("\0"):
        p = REPO / name
        if name and p.is_file() and not stat.S_ISLNK(os.lstat(p).st_mode):
            head = p.read_bytes()[:8192]
            if b"\0" not in head:
                files.append(p)
    return files


def test_the_scan_finds_machine_paths_and_spares_relative_ones():
    home = "/" + "home/ana/data/db"
    assert [n for n, _ in machine_paths(f"ok data/db\nunibtf train {home}\n")] == [2]
    shebang = "#!" + "/usr" + "/bin/env bash"
    assert machine_paths(f"{shebang}\n~/.cache/unibtf and runs/k32/tmp/x\n") == []
    assert machine_paths("python " + "/usr/bin" + "/python3 x.py") != []
    assert machine_paths("see /proc/cpuinfo, docs/img/x.png, http://h/tmp/x") == []


def test_no_tracked_file_names_an_absolute_machine_path():
    found = [f"{p.relative_to(REPO)}:{n}: {line.strip()[:120]}"
             for p in _tracked_text_files()
             for n, line in machine_paths(p.read_text(errors="replace"))]
    assert found == [], "absolute machine paths (record them relative, or as names):\n" + \
        "\n".join(found)


def test_portable_path_is_relative_to_the_base_else_a_short_name(tmp_path):
    base = tmp_path / "checkout"
    assert portable_path(base / "runs" / "k32", base) == "runs/k32"
    assert portable_path(base, base) == "."
    assert portable_path("data/db", base) == "data/db"
    outside = Path("/") / "srv" / "team" / "data" / "db"
    assert portable_path(outside, base) == "data/db"
    assert portable_path(tmp_path / "scratch" / "gemm.json", Path("/") / "elsewhere") \
        == "gemm.json"


def test_portable_command_reduces_programs_and_path_words(tmp_path):
    base = tmp_path / "checkout"
    venv_unibtf = str(base / ".venv" / "bin" / "unibtf")
    cmd = [venv_unibtf, "train", str(Path("/") / "srv" / "data" / "db"),
           f"--run-dir={base / 'runs' / 'k32'}", "--run-dir", str(base / "runs" / "b"),
           "--minutes", "60"]
    assert portable_command(cmd, base) == \
        "unibtf train data/db --run-dir=runs/k32 --run-dir runs/b --minutes 60"
    line = f"{Path('/') / 'usr' / 'bin' / 'python3.11'} {base / 'benchmarks' / 'bench_gemm.py'} -q"
    assert portable_command(line, base) == "python3.11 benchmarks/bench_gemm.py -q"
    assert portable_command(".venv/bin/unibtf demo", base) == "unibtf demo"


def test_a_model_card_never_prints_the_records_absolute_paths(tmp_path):
    codec = UniversalCodec(model_preset("cpu", latent_size=8))
    db = Path("/") / "srv" / "team" / "data" / "db"
    codec.save(tmp_path / "cpu_k8.safetensors", extra={
        "steps": 5, "database": str(db), "validation_mse_x1e4": {"felt12": 10.0},
        "command": f"{tmp_path / '.venv' / 'bin' / 'unibtf'} train {db} "
                   f"--run-dir {Path('/') / 'srv' / 'team' / 'runs' / 'k8'}"})
    card = model_card_markdown([tmp_path / "cpu_k8.safetensors"])
    assert "- data: `data/db`" in card
    assert "- command: `unibtf train data/db --run-dir runs/k8`" in card
    assert str(tmp_path) not in card and str(Path("/") / "srv") not in card


def test_chromium_is_found_on_path_or_named_in_the_error(tmp_path, monkeypatch):
    exe = tmp_path / "bin" / "chromium"
    exe.parent.mkdir()
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    monkeypatch.delenv("UNIBTF_CHROMIUM", raising=False)
    monkeypatch.setenv("PATH", str(exe.parent))
    assert find_chromium() == str(exe)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(UnibtfError, match=r"^chromium / chromium-browser: chromium is not on PATH"):
        find_chromium()
    monkeypatch.setenv("UNIBTF_CHROMIUM", "my-chrome")
    with pytest.raises(UnibtfError, match=r"^my-chrome: chromium is not on PATH"):
        find_chromium()


def test_benchmark_records_name_their_script_relative_to_the_checkout(monkeypatch, tmp_path):
    import sys

    monkeypatch.syspath_prepend(str(REPO / "benchmarks"))
    import timing

    out = tmp_path / "scratch" / "gemm.json"
    monkeypatch.setattr(sys, "argv", [str(REPO / "benchmarks" / "bench_gemm.py"),
                                      "--json", str(out)])
    assert timing.machine(1)["command"].endswith(" benchmarks/bench_gemm.py --json gemm.json")
