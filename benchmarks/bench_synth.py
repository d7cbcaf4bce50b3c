"""Benchmark of unibtf.synth: database build time and one 64 x 64 UBO2014 material.

Prints min / median / max wall time over --repeats runs, with the date, CPU count and
load average (the machine may be shared: say so beside any figure you quote).

    .venv/bin/python benchmarks/bench_synth.py                 # short default run
    .venv/bin/python benchmarks/bench_synth.py --full --repeats 3   # the README figures

Default run: 7 materials (index 1 of each class) at 32 x 32 x rings81 and one 64 x 64
UBO2014 material, once each. --full builds all 84 materials at 32 x 32 x rings81.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path


def _stats(times: list[float]) -> str:
    return (f"min {min(times):.1f} s, median {statistics.median(times):.1f} s, "
            f"max {max(times):.1f} s over {len(times)} run(s)")


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished children."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    """Command line entry: time the procedural database build."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="all 84 materials (default: 7)")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--workers", type=int, default=0, help="0: one per CPU core")
    ap.add_argument("--material", default="fabric", help="class for the UBO2014 timing")
    args = ap.parse_args()

    import unibtf
    from unibtf.synth import build_database, make_material

    cores = len(os.sched_getaffinity(0))
    print(f"date {datetime.datetime.now().isoformat(timespec='seconds')}, "
          f"{platform.processor() or platform.machine()}, {cores} cores, "
          f"load average {os.getloadavg()[0]:.1f} at start")
    indices = range(1, 13) if args.full else [1]
    n_mat = 7 * len(indices)
    times, cpu = [], []
    for _ in range(args.repeats):
        tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
        try:
            c0 = _cpu_seconds()
            t0 = time.perf_counter()
            build_database(tmp, texels=32, sampling=unibtf.Sampling.rings81(), indices=indices,
                           progress=False, workers=args.workers or None)
            times.append(time.perf_counter() - t0)
            cpu.append(_cpu_seconds() - c0)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"database {n_mat} materials, 32 x 32 texels x rings81 (6,561 pairs), float16, "
          f"{args.workers or cores} workers: wall {_stats(times)}; "
          f"CPU time (user + sys, all processes) median {statistics.median(cpu):.0f} s, "
          f"{statistics.median(cpu) / n_mat:.2f} CPU s per material")

    s = unibtf.Sampling.ubo2014()
    make_material(args.material, 1, texels=8, sampling=unibtf.Sampling.rings81())  # warm-up
    times, cpu = [], []
    for _ in range(args.repeats):
        c0 = _cpu_seconds()
        t0 = time.perf_counter()
        m = make_material(args.material, 1, texels=64, sampling=s)
        times.append(time.perf_counter() - t0)
        cpu.append(_cpu_seconds() - c0)
        del m
    print(f"one material ({args.material}01), 64 x 64 texels x ubo2014 (22,801 pairs), "
          f"one process, 1 torch thread: wall {_stats(times)}; "
          f"CPU time median {statistics.median(cpu):.1f} s")
    print(f"load average {os.getloadavg()[0]:.1f} at end")


if __name__ == "__main__":
    main()
