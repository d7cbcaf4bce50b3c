"""No hidden leftovers (issue 16, item 9): temporaries of a killed writer are swept by
the next write of the same target (a half-replaced folder is put back), never those
of a live process or another machine; ``unibtf view`` removes its temporary package on
SIGTERM and SIGINT, and the temporary packages of killed runs on its next start."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import unibtf
from unibtf.atomic import (
    atomic_output_dir,
    atomic_write_text,
    owner_is_gone,
    owner_tag,
    sweep_stale_temporaries,
)
from unibtf.latent_io import write_latents
from unibtf.model import model_preset


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _hidden(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _child(code: str, *args) -> int:
    """Run ``code`` in a fresh interpreter; returns its exit status (-9: SIGKILL)."""
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
                          timeout=120).returncode


def test_only_stale_temporaries_of_this_machine_are_swept(tmp_path):
    target = tmp_path / "out.h5"
    target.write_text("old")
    host = owner_tag().split("-")[0]
    other_host = "0" * 8 if host != "0" * 8 else "1" * 8
    dead = _dead_pid()
    names = {
        "stale_file": f".out.h5.{host}-{dead}-ab12cd.part",
        "stale_dir": f".out.h5.{host}-{dead}-zz9_x.part",
        "live": f".out.h5.{host}-{os.getpid()}-ab12cd.part",
        "other_machine": f".out.h5.{other_host}-{dead}-ab12cd.part",
        "other_target": f".out.h5x.{host}-{dead}-ab12cd.part",
        "not_ours": ".out.h5.part",
    }
    for key, name in names.items():
        if key == "stale_dir":
            (tmp_path / name).mkdir()
            (tmp_path / name / "half.bin").write_bytes(b"1")
        else:
            (tmp_path / name).write_text("x")
    atomic_write_text(target, "new")
    assert target.read_text() == "new"
    kept = {k for k, n in names.items() if (tmp_path / n).exists()}
    assert kept == {"live", "other_machine", "other_target", "not_ours"}


def test_a_zombie_owner_counts_as_gone():
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    host = owner_tag().split("-")[0]
    try:
        assert not owner_is_gone(host, p.pid)
        p.kill()
        for _ in range(200):  # killed but not yet reaped: a zombie
            if owner_is_gone(host, p.pid):
                break
            import time

            time.sleep(0.01)
        assert owner_is_gone(host, p.pid)
        assert not owner_is_gone("0" * 8 if host != "0" * 8 else "1" * 8, os.getpid())
    finally:
        p.wait()


_KILL_BETWEEN_MOVES = """
    import os, signal, sys
    from pathlib import Path
    from unibtf import atomic
    atomic._exchange = lambda a, b: False  # the two-move replacement of other systems
    real_replace = os.replace
    def replace(src, dst):
        if str(src).endswith(".part") and Path(dst).name == "pkg":  # the second move
            os.kill(os.getpid(), signal.SIGKILL)
        return real_replace(src, dst)
    os.replace = replace
    with atomic.atomic_output_dir(sys.argv[1]) as tmp:
        (tmp / "v").write_text("new")
"""

_KILL_AFTER_EXCHANGE = """
    import os, signal, sys
    from unibtf import atomic
    atomic._remove = lambda p: os.kill(os.getpid(), signal.SIGKILL)  # deleting the old one
    with atomic.atomic_output_dir(sys.argv[1]) as tmp:
        (tmp / "v").write_text("new")
"""

_KILL_WHILE_WRITING = """
    import os, signal, sys
    from unibtf import atomic
    with atomic.atomic_output(sys.argv[1]) as tmp:
        tmp.write_text("half")
        os.kill(os.getpid(), signal.SIGKILL)
"""


def _old_package(tmp_path):
    with atomic_output_dir(tmp_path / "pkg") as tmp:
        (tmp / "v").write_text("old")
    return tmp_path / "pkg"


def test_a_writer_killed_between_the_two_moves_gets_the_old_folder_back(tmp_path):
    pkg = _old_package(tmp_path)
    assert _child(_KILL_BETWEEN_MOVES, pkg) == -signal.SIGKILL
    assert not pkg.exists()  # moved aside, the new one not yet in
    assert sorted(n.rsplit(".", 1)[1] for n in _hidden(tmp_path)) == ["old", "part"]
    handled = sweep_stale_temporaries(pkg)
    assert len(handled) == 2 and (pkg / "v").read_text() == "old" and _hidden(tmp_path) == []
    with atomic_output_dir(pkg) as tmp:
        (tmp / "v").write_text("newer")
    assert (pkg / "v").read_text() == "newer" and _hidden(tmp_path) == []


def test_a_writer_killed_after_the_swap_leaves_the_new_folder(tmp_path):
    pkg = _old_package(tmp_path)
    assert _child(_KILL_AFTER_EXCHANGE, pkg) == -signal.SIGKILL
    assert (pkg / "v").read_text() == "new"  # one atomic exchange: never a missing target
    assert len(_hidden(tmp_path)) == 1  # the previous version, not yet deleted
    with atomic_output_dir(pkg) as tmp:  # the next write sweeps it
        (tmp / "v").write_text("newer")
    assert (pkg / "v").read_text() == "newer" and _hidden(tmp_path) == []


def test_a_file_writer_killed_midway_leaves_the_old_bytes_then_no_trace(tmp_path):
    target = tmp_path / "lat.exr"
    target.write_bytes(b"old bytes")
    assert _child(_KILL_WHILE_WRITING, target) == -signal.SIGKILL
    assert target.read_bytes() == b"old bytes" and len(_hidden(tmp_path)) == 1
    atomic_write_text(target, "new")
    assert target.read_text() == "new" and _hidden(tmp_path) == []


# ----------------------------------------------------------------------------- view
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_view_removes_its_temporary_package_on_a_signal(tmp_path, sig):
    torch.manual_seed(0)
    unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval().save(
        tmp_path / "m.safetensors"
    )
    lat = write_latents(tmp_path / "lat.npy", np.random.default_rng(0).normal(0, 1, (4, 4, 8)))
    tmpdir = tmp_path / "tmp"
    tmpdir.mkdir()
    host = owner_tag().split("-")[0]
    killed_run = tmpdir / f"unibtf-view-{host}-{_dead_pid()}-k1ll3d_x"  # a SIGKILLed view's
    (killed_run / "package").mkdir(parents=True)
    live_run = tmpdir / f"unibtf-view-{host}-{os.getpid()}-l1ve_xyz"  # a running view's
    live_run.mkdir()
    env = dict(os.environ, TMPDIR=str(tmpdir), OMP_NUM_THREADS="1")
    # SIGINT at its default in the child even where the suite itself runs with it ignored
    # (a shell's background job): Python keeps an inherited SIG_IGN, as it should
    proc = subprocess.Popen([sys.executable, "-m", "unibtf.cli", "view", str(lat), "--model",
                             str(tmp_path / "m.safetensors"), "--port", str(_free_port())],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving ") and "http://127.0.0.1:" in line, proc.stderr.read()
        ours = [p for p in tmpdir.iterdir() if p not in (killed_run, live_run)]
        assert len(ours) == 1 and (ours[0] / "package" / "package.json").is_file()
        assert not killed_run.exists() and live_run.is_dir()
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == (128 + signal.SIGTERM if sig == signal.SIGTERM else 0)
    assert "Traceback" not in proc.stderr.read()
    assert sorted(tmpdir.iterdir()) == [live_run]
