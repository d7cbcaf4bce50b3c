"""SIGKILL at random points never leaves a broken output (issue 16: "the target is either
the old file or the complete new one"), for ``encode``, ``export`` and ``convert``.

Each command runs 10 times over an existing output and is killed with SIGKILL after a
random delay within its measured running time (most near its end, where it writes);
afterwards the target must hold exactly its old bytes or the complete new output (loaded
and compared with an uninterrupted run). A final uninterrupted run must succeed and leave
no hidden temporaries: the killed runs' leftovers are swept (`unibtf.atomic`). So that the
delays fall on the command's work and not on importing torch, every run is a process
forked from one interpreter that has imported unibtf already; each is a separate process
running ``unibtf.cli.main`` and is killed like any other.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

import unibtf
from unibtf.export.package import load_material_package, package_foreign_reason
from unibtf.formats.container import write_container
from unibtf.latent_io import read_latents, write_latents
from unibtf.model import model_preset
from unibtf.sampling import directions_from_degrees

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")]

KILLS = 10

_FORK_SERVER = textwrap.dedent("""
    import json, os, sys
    from unibtf.cli import build_parser, main
    build_parser()  # imports every command module
    import unibtf.encode, unibtf.export.package, unibtf.formats.convert  # noqa: F401
    print("ready", flush=True)
    for line in sys.stdin:
        argv = json.loads(line)
        pid = os.fork()
        if pid == 0:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, 1)
            os.dup2(null, 2)
            try:
                rc = main(argv)
            except BaseException:
                rc = 99
            os._exit(int(rc or 0))
        print(f"started {pid}", flush=True)
        _, status = os.waitpid(pid, 0)
        print(f"ended {status}", flush=True)
""")


class ForkServer:
    """Runs ``unibtf`` command lines in processes forked from a warm interpreter."""

    def __init__(self):
        env = dict(os.environ, OMP_NUM_THREADS="1")
        self.proc = subprocess.Popen([sys.executable, "-c", _FORK_SERVER], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)
        assert self.proc.stdout.readline().strip() == "ready"

    def run(self, argv, kill_after: float | None = None) -> tuple[str, float]:
        """-> ("exit N" or "killed", seconds from start to end)."""
        self.proc.stdin.write(json.dumps([str(a) for a in argv]) + "\n")
        self.proc.stdin.flush()
        pid = int(self.proc.stdout.readline().split()[1])
        t0 = time.perf_counter()
        if kill_after is not None:
            time.sleep(kill_after)
            try:
                os.kill(pid, 9)
            except ProcessLookupError:  # it had finished
                pass
        status = int(self.proc.stdout.readline().split()[1])
        seconds = time.perf_counter() - t0
        if os.WIFSIGNALED(status):
            assert os.WTERMSIG(status) == 9
            return "killed", seconds
        return f"exit {os.WEXITSTATUS(status)}", seconds

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def fork_server():
    server = ForkServer()
    yield server
    server.close()


def _snapshot(path) -> dict:
    """relative path -> sha256 of every file under ``path`` (or of the file itself)."""
    if path.is_file():
        return {".": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {p.relative_to(path).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _restore(pristine, target):
    if target.is_dir():
        shutil.rmtree(target)
    elif target.exists():
        target.unlink()
    (shutil.copytree if pristine.is_dir() else shutil.copy2)(pristine, target)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A random-weight k = 8 codec, a 16 x 16 texel container on 169 pairs, 16 x 16 latents."""
    root = tmp_path_factory.mktemp("kill_inputs")
    torch.manual_seed(0)
    unibtf.UniversalCodec(model_preset("cpu", latent_size=8)).eval().save(root / "m.safetensors")
    theta = [0] + [30] * 6 + [60] * 6
    phi = [0] + [60 * k for k in range(6)] + [30 + 60 * k for k in range(6)]
    d = directions_from_degrees(theta, phi)
    s = unibtf.Sampling.product(d, d, name="small13")
    rng = np.random.default_rng(0)
    for name in ("m", "other"):
        v = rng.gamma(2.0, 0.2, size=(16, 16, len(s), 3)).astype(np.float32)
        write_container(root / f"{name}.h5", unibtf.ArrayBtf(v, s, unibtf.BtfMetadata(name=name)))
    write_latents(root / "lat.npy", rng.normal(0, 1, (16, 16, 8)).astype(np.float32))
    write_latents(root / "other.npy", rng.normal(0, 1, (16, 16, 8)).astype(np.float32))
    return root


def _case(name, root):
    """(argv for output OUT, output file name, make the old output at OUT, is OUT the
    complete new output given the reference run's output REF)."""
    model = root / "m.safetensors"
    if name == "encode":
        def make_old(out):
            write_latents(out, np.zeros((16, 16, 8), np.float32), {"old": True})

        def is_new(out, ref):
            np.testing.assert_array_equal(read_latents(out)[0], read_latents(ref)[0])

        return (lambda out: ["encode", root / "m.h5", "--model", model, "-o", out,
                             "--no-progress"]), "lat.exr", make_old, is_new
    if name == "export":
        def make_old(out):
            from unibtf.cli import main

            assert main(["export", str(root / "other.npy"), "--model", str(model), "-o",
                         str(out), "--no-onnx"]) == 0

        def is_new(out, ref):
            pkg = load_material_package(out)  # sizes and checksums verified
            assert package_foreign_reason(out) is None
            np.testing.assert_array_equal(pkg.latents, read_latents(root / "lat.npy")[0])
            assert _snapshot(out).keys() == _snapshot(ref).keys()

        return (lambda out: ["export", root / "lat.npy", "--model", model, "-o", out,
                             "--no-onnx", "--force"]), "pkg", make_old, is_new

    def make_old(out):
        from unibtf.formats.convert import convert_btf

        convert_btf(root / "other.h5", out, ncomp=2)

    def is_new(out, ref):
        assert out.read_bytes() == ref.read_bytes()  # the DFMF writer is deterministic

    return (lambda out: ["convert", root / "m.h5", out, "--ncomp", "4", "--no-progress"]), \
        "m.btf", make_old, is_new


@pytest.mark.parametrize("command", ["encode", "export", "convert"])
def test_sigkill_leaves_the_old_or_the_complete_new_output(command, inputs, fork_server,
                                                           tmp_path):
    argv, name, make_old, is_new = _case(command, inputs)
    ref = tmp_path / "ref" / name
    outcome, seconds = fork_server.run(argv(ref))
    assert outcome == "exit 0", f"uninterrupted {command} failed: {outcome}"
    pristine = tmp_path / "pristine" / name
    pristine.parent.mkdir()
    make_old(pristine)
    old = _snapshot(pristine)

    folder = tmp_path / "out"
    folder.mkdir()
    target = folder / name
    _restore(pristine, target)
    rng = random.Random(f"kill {command}")
    seen = {"old": 0, "new": 0, "killed": 0, "leftovers": 0}
    for i in range(4 * KILLS):  # until KILLS kills landed inside a run (bounded)
        if seen["killed"] >= KILLS:
            break
        # a few anywhere in the run, most near its end, where the output is written
        delay = seconds * (rng.uniform(0.0, 1.0) if i < 3 else rng.uniform(0.6, 1.15))
        outcome, took = fork_server.run(argv(target), kill_after=delay)
        assert outcome in ("killed", "exit 0"), f"kill {i} at {delay:.3f} s: {outcome}"
        seen["killed"] += outcome == "killed"
        if outcome == "exit 0":  # runs got faster (warm caches): aim at the new length
            seconds = took
        seen["leftovers"] += any(p.name.startswith(".") for p in folder.iterdir())
        if target.exists() and _snapshot(target) == old:
            seen["old"] += 1
            continue
        assert target.exists(), f"kill {i} at {delay:.3f} s of {seconds:.3f} s: no output at all"
        is_new(target, ref)  # raises unless complete and equal to the reference
        seen["new"] += 1
        _restore(pristine, target)  # so that the next kill replaces the old output again
    assert seen["killed"] >= KILLS // 2, seen  # the delays did fall inside the runs

    outcome, _ = fork_server.run(argv(target))
    assert outcome == "exit 0"
    is_new(target, ref)
    assert sorted(p.name for p in folder.iterdir()) == [name], seen  # no hidden leftovers
