"""Shared measurement code of the benchmark scripts: the machine's description, the
fp32 GEMM roofline, interleaved timing, min/median/max statistics and JSON results.

Every ratio in RESULTS.md divides a kernel's FLOP rate by the GEMM rate measured *in
the same run, interleaved with it* (roofline, kernel, roofline, kernel, ...), each call
paired with the GEMM sample just before it, so that the load of a shared machine
depresses both alike; the kernel's timed call follows an untimed one, so that it runs
with warm caches, as it does in use.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from unibtf.atomic import atomic_write_text
from unibtf.record_paths import portable_command

ROOFLINE_SIZE = 2048
"""Side of the square fp32 matrices of the roofline GEMM."""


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


def isa() -> str:
    """The CPU's widest x86/ARM vector ISA from /proc/cpuinfo (``avx512f``, ``avx2``, ...)."""
    flags: set[str] = set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = set(line.split(":", 1)[1].split())
                break
    except OSError:
        pass
    return next((f for f in ("avx512f", "avx2", "avx", "sse4_2", "asimd", "neon") if f in flags),
                "unknown")


def machine(threads: int) -> dict:
    """Date, CPU, cores, torch version, threads and load average, for every result."""
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "cpu": cpu_model(),
        "isa": isa(),
        "cores": len(os.sched_getaffinity(0)),
        "torch": torch.__version__,
        "threads": int(threads),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "command": portable_command([Path(sys.executable).name] + sys.argv,
                                    base=Path(__file__).resolve().parents[1]),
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


def gemm_backends(a: torch.Tensor, b: torch.Tensor, out: torch.Tensor) -> dict[str, Callable]:
    """The fp32 GEMMs torch offers for ``out = a @ b``: MKL's sgemm (``torch.mm``) and, on
    the CPU, oneDNN's matmul (``mkldnn._linear_pointwise`` on b^T). On AMD CPUs MKL runs
    its AVX2 code while oneDNN runs AVX-512: measured 15-20 % apart here."""
    out_ = {"torch.mm": lambda: torch.mm(a, b, out=out)}
    linear = getattr(torch.ops.mkldnn, "_linear_pointwise", None)
    if a.device.type == "cpu" and torch.backends.mkldnn.is_available() and linear is not None:
        bt = b.T.contiguous()
        out_["oneDNN matmul"] = lambda: linear(a, bt, None, "none", [], "")
    return out_


class Roofline:
    """The machine's fp32 GEMM rate: ``size x size`` matrices through the fastest of
    torch's GEMM backends (`gemm_backends`), chosen once at construction (best of 3 timed
    calls each, after a warm-up); one `sample` = one timed call of that backend."""

    def __init__(self, size: int = ROOFLINE_SIZE, device: str = "cpu"):
        g = torch.Generator().manual_seed(0)
        self.a = torch.randn(size, size, generator=g).to(device)
        self.b = torch.randn(size, size, generator=g).to(device)
        self.out = torch.empty(size, size, device=device)
        self.flops = 2.0 * size ** 3
        self.device = device
        self.size = size
        self._sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
        backends = gemm_backends(self.a, self.b, self.out)
        self.backend_rates = {}
        for name, fn in backends.items():
            fn()
            self.backend_rates[name] = max(self._rate(fn) for _ in range(3))
        self.backend = max(self.backend_rates, key=self.backend_rates.get)
        self._gemm = backends[self.backend]

    def _rate(self, fn: Callable[[], object]) -> float:
        self._sync()
        t = time.perf_counter()
        fn()
        self._sync()
        return self.flops / (time.perf_counter() - t)

    def sample(self) -> float:
        """One timed GEMM -> FLOP/s."""
        return self._rate(self._gemm)

    def describe(self) -> dict:
        """Which backend the samples use, and every backend's rate at construction."""
        return {"size": self.size, "backend": self.backend,
                "backend_flops_at_start": dict(self.backend_rates)}


@dataclass
class Interleaved:
    """What `interleaved` measured: per kernel its seconds per timed call and, paired with
    each, the roofline FLOP/s sampled just before it."""

    seconds: dict[str, list[float]]
    roofline: dict[str, list[float]] = field(default_factory=dict)

    def all_roofline(self) -> list[float]:
        """Every roofline sample of the run."""
        return [r for samples in self.roofline.values() for r in samples]

    def ratios(self, name: str, flops_per_call: float) -> list[float]:
        """Per round: kernel FLOP/s / the GEMM rate sampled just before it (pairing each
        call with its own GEMM sample follows the machine's drift)."""
        return [flops_per_call / s / r for s, r in zip(self.seconds[name], self.roofline[name])]

    def ratio(self, name: str, flops_per_call: float) -> float:
        """Median of `ratios`: the figure every target is judged on."""
        return statistics.median(self.ratios(name, flops_per_call))

    def ratio_upper_quartile(self, name: str, flops_per_call: float) -> float:
        """Upper quartile of `ratios` (a quarter of the rounds reached at least this): the
        kernel when the shared machine's neighbours are quiet (benchmarks/README.md)."""
        r = self.ratios(name, flops_per_call)
        return statistics.quantiles(r, n=4, method="inclusive")[2] if len(r) > 1 else r[0]


def interleaved(kernels: dict[str, Callable[[], object]], repeats: int,
                roofline: Roofline | None = None, warmup: int = 1,
                rewarm: int = 1) -> Interleaved:
    """Seconds per call of every kernel, ``repeats`` rounds in turn; with ``roofline``,
    a GEMM sample before each kernel call (paired with that call).

    The GEMM's working set (3 x 16 MiB) evicts the caches, while a kernel in use runs
    back to back (training steps, decode chunks): so after each GEMM sample every kernel
    first runs ``rewarm`` untimed calls, and the timed call is a warm one."""
    for fn in kernels.values():
        for _ in range(warmup):
            fn()
    if roofline is not None:
        roofline.sample()
    out = Interleaved({name: [] for name in kernels},
                      {name: [] for name in kernels} if roofline is not None else {})
    for _ in range(repeats):
        for name, fn in kernels.items():
            if roofline is not None:
                out.roofline[name].append(roofline.sample())
                for _ in range(rewarm):
                    fn()
            out.seconds[name].append(timed(fn))
    return out


def rate_stats(seconds: list[float], work: float) -> dict:
    """min / median / max of ``work / seconds`` (min rate from the max time)."""
    return stats([work / s for s in seconds])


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
