"""The machine's fp32 GEMM rate (the roofline of every ratio) and GEMM at the decoder's shapes.

Roofline: two 2048 x 2048 fp32 matrices through the fastest of torch's GEMM backends
(`timing.Roofline`: MKL's ``torch.mm`` and oneDNN's matmul, both timed here). Beside it,
the cores' register-only FMA rate (the native kernels' FMA loop, one intra-op thread per
core), a cross-check that the roofline runs at the FMA rate.
Decoder shapes: the cpu preset decoder's layers (36 -> 106, 106 -> 106, 106 -> 3) on
65,536 rows and on one torch fast-path chunk of `unibtf.model.decoder.FAST_CHUNK` rows,
at the stored widths and padded to 112 (what the torch path runs), and the native
GEMM on one `NATIVE_CHUNK`-row chunk per thread (what the native path runs in each).
Shapes are timed interleaved with the roofline. Prints a table; ``--json`` writes the
figures.

    .venv/bin/python benchmarks/bench_gemm.py [--quick] [--threads 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import time

import torch

from timing import (
    Roofline,
    common_arguments,
    fmt_rate,
    gemm_backends,
    interleaved,
    machine,
    rate_stats,
    stats,
    write_json,
)
from unibtf.model.decoder import FAST_CHUNK, NATIVE_CHUNK
from unibtf.model.native import native_kernels, native_unavailable_reason


def shape_kernels(rows: int) -> dict[str, tuple]:
    """name -> (callable, flops) for [rows, K] @ [K, N] + bias at the decoder's shapes."""
    out = {}
    g = torch.Generator().manual_seed(1)
    for k, n in ((36, 106), (106, 106), (106, 3), (36, 112), (112, 112), (112, 3)):
        x = torch.randn(rows, k, generator=g)
        w = torch.randn(k, n, generator=g)
        b = torch.randn(n, generator=g)
        o = torch.empty(rows, n)
        reps = max(1, 65536 // rows)

        def call(x=x, w=w, b=b, o=o, reps=reps):
            for _ in range(reps):
                torch.addmm(b, x, w, out=o)
        out[f"addmm [{rows}, {k}] @ [{k}, {n}]"] = (call, 2.0 * rows * k * n * reps)
    return out


def native_shape_kernels(rows: int, threads: int) -> dict[str, tuple]:
    """name -> (callable, flops) for the native GEMM at the decoder's shapes (real input
    widths, outputs padded to 112 / 16): ``rows`` rows per thread, split over ``threads``
    intra-op threads (as the native decoder runs its row parts)."""
    kernels = native_kernels()
    if kernels is None:
        return {}
    out = {}
    g = torch.Generator().manual_seed(2)
    n_rows = rows * (threads if kernels.openmp else 1)
    for k, n, real in ((36, 112, 106), (106, 112, 106), (106, 16, 3)):
        x = torch.randn(n_rows, 112, generator=g)
        wt = torch.randn(112, n, generator=g)
        b = torch.randn(n, generator=g)
        o = torch.empty(n_rows, n)
        reps = max(1, 65536 // n_rows)

        def call(x=x, wt=wt, b=b, o=o, k=k, reps=reps):
            for _ in range(reps):
                kernels.gemm(x[:, :k], wt[:k], o, bias=b, relu=True, threads=threads)
        out[f"native [{n_rows}, {k}] @ [{k}, {real}] (as {n}), {rows} rows per thread"] = (
            call, 2.0 * n_rows * k * real * reps)
    return out


def fma_peak(threads: int, repeats: int) -> dict | None:
    """The cores' register-only fp32 FMA rate: the native FMA loop (operator
    ``unibtf::fma_peak``, the running variant's vector width) in ``threads`` of torch's
    intra-op threads at once (no second pool competes with its spinning workers),
    min/median/max over repeats."""
    kernels = native_kernels()
    if kernels is None:
        return None
    iters = 4_000_000
    threads = threads if kernels.openmp else 1
    work = threads * iters * kernels.fma_peak_flops_per_iteration()

    def once():
        t = time.perf_counter()
        kernels.fma_peak(iters, threads)
        return time.perf_counter() - t
    once()
    return rate_stats([once() for _ in range(repeats)], work)


def measure(threads: int, repeats: int, quick: bool) -> dict:
    """Time the GEMM backends and the decoder-shaped kernels on ``threads`` threads."""
    torch.set_num_threads(threads)
    roof = Roofline()
    kernels = {f"{name} {roof.size}^2": (fn, roof.flops)
               for name, fn in gemm_backends(roof.a, roof.b, roof.out).items()}
    for rows in ((FAST_CHUNK,) if quick else (FAST_CHUNK, 65536)):
        kernels.update(shape_kernels(rows))
    kernels.update(native_shape_kernels(NATIVE_CHUNK, threads))
    times = interleaved({k: v[0] for k, v in kernels.items()}, repeats, roof)
    res = {"machine": machine(threads), "roofline": roof.describe(),
           "roofline_flops": stats(times.all_roofline()),
           "fma_peak_flops": fma_peak(threads, repeats),
           "native_isa": None if native_kernels() is None else native_kernels().isa,
           "native": native_unavailable_reason() or "loaded",
           "shapes": {name: rate_stats(t, kernels[name][1]) for name, t in times.seconds.items()}}
    for name, s in res["shapes"].items():
        s["ratio_to_roofline"] = times.ratio(name, kernels[name][1])
    return res


def main():
    """Command line entry: time the GEMMs and print / write the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=9)
    args = ap.parse_args()
    repeats = args.repeats or (3 if args.quick else 9)
    results = {"runs": [measure(t, repeats, args.quick) for t in args.threads]}
    for r in results["runs"]:
        m = r["machine"]
        print(f"# {m['date']} {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
              f"{m['threads']} threads, load {m['load_average_1_5_15']}")
        print(f"roofline ({r['roofline']['backend']} 2048^2 fp32): "
              f"{fmt_rate(r['roofline_flops'], 'GFLOP/s', 1e9, 1)}")
        if r["fma_peak_flops"]:
            print(f"register-only FMA loop ({r['native_isa']}), {m['threads']} thread(s): "
                  f"{fmt_rate(r['fma_peak_flops'], 'GFLOP/s', 1e9, 1)}")
        for name, s in r["shapes"].items():
            print(f"  {name:32s} {fmt_rate(s, 'GFLOP/s', 1e9, 1)}  "
                  f"ratio {s['ratio_to_roofline']:.2f}")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
