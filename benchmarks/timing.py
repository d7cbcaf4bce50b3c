"""Shared measurement code of the benchmark scripts: the machine's description, the
fp32 GEMM roofline, interleaved timing, min/median/max statistics and JSON results.

Every ratio in RESULTS.md divides a kernel's FLOP rate by the GEMM rate measured *in
the same run, interleaved with it* (roofline, kernel, roofline, kernel, ...), so that
the load of a shared machine depresses both alike.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import torch

from unibtf.atomic import atomic_write_text

ROOFLINE_SIZE = 2048
"""Side of the square fp32 matrices of the roofline GEMM (torch.mm)."""


def cpu_model() -> str:
    """`lscpu`'s model name (falls back to platform.processor())."""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def machine(threads: int) -> dict:
    """Date, CPU, cores, torch version, threads and load average, for every result."""
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "cores": len(os.sched_getaffinity(0)),
        "torch": torch.__version__,
        "threads": int(threads),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "command": " ".join([Path(sys.executable).name] + sys.argv),
    }


def stats(values: list[float]) -> dict:
    """min / median / max (and the count) of a list of measurements."""
    return {"min": min(values), "median": statistics.median(values), "max": max(values),
            "n": len(values)}


def timed(fn: Callable[[], object]) -> float:
    """Wall seconds of one call."""
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


class Roofline:
    """fp32 GEMM of two ``size x size`` matrices: one call = one roofline sample."""

    def __init__(self, size: int = ROOFLINE_SIZE, device: str = "cpu"):
        g = torch.Generator().manual_seed(0)
        self.a = torch.randn(size, size, generator=g).to(device)
        self.b = torch.randn(size, size, generator=g).to(device)
        self.out = torch.empty(size, size, device=device)
        self.flops = 2.0 * size ** 3
        self.device = device

    def sample(self) -> float:
        """One timed GEMM -> FLOP/s."""
        sync = torch.cuda.synchronize if self.device.startswith("cuda") else (lambda: None)
        sync()
        t = time.perf_counter()
        torch.mm(self.a, self.b, out=self.out)
        sync()
        return self.flops / (time.perf_counter() - t)


def interleaved(kernels: dict[str, Callable[[], object]], repeats: int,
                roofline: Roofline | None = None, warmup: int = 1) -> dict[str, list[float]]:
    """Seconds per call of every kernel, ``repeats`` rounds in turn; with ``roofline``,
    a GEMM sample before each kernel call (key ``"roofline_flops"``: FLOP/s)."""
    for fn in kernels.values():
        for _ in range(warmup):
            fn()
    if roofline is not None:
        roofline.sample()
    out: dict[str, list[float]] = {name: [] for name in kernels}
    if roofline is not None:
        out["roofline_flops"] = []
    for _ in range(repeats):
        for name, fn in kernels.items():
            if roofline is not None:
                out["roofline_flops"].append(roofline.sample())
            out[name].append(timed(fn))
    return out


def rate_stats(seconds: list[float], work: float) -> dict:
    """min / median / max of ``work / seconds`` (min rate from the max time)."""
    return stats([work / s for s in seconds])


def ratio(kernel_flops: dict, roofline_flops: dict) -> float:
    """Median kernel FLOP/s over median roofline FLOP/s of the same run."""
    return kernel_flops["median"] / roofline_flops["median"]


def write_json(path: str | None, result: dict) -> None:
    """Write ``result`` as JSON to ``path`` (atomic)."""
    if path is not None:
        atomic_write_text(path, json.dumps(result, indent=2, default=float) + "\n")


def common_arguments(ap, repeats: int) -> None:
    """--quick, --repeats, --threads, --json: shared by every benchmark script."""
    ap.add_argument("--quick", action="store_true", help="short run (fewer repeats, smaller sizes)")
    ap.add_argument("--repeats", type=int, default=None, help=f"timed repeats (default {repeats})")
    ap.add_argument("--threads", type=int, nargs="+", default=[2],
                    help="torch intra-op thread counts to measure (default: 2)")
    ap.add_argument("--json", default=None, help="write the results here as JSON")


def fmt_rate(s: dict, unit: str = "", scale: float = 1.0, digits: int = 0) -> str:
    """'median (min .. max) unit'."""
    f = f"{{:,.{digits}f}}"
    return (f"{f.format(s['median'] / scale)} ({f.format(s['min'] / scale)} .. "
            f"{f.format(s['max'] / scale)}){(' ' + unit) if unit else ''}")
