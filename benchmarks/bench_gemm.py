"""The machine's fp32 GEMM rate (the roofline of every ratio) and GEMM at the decoder's shapes.

Roofline: ``torch.mm`` of two 2048 x 2048 fp32 matrices. Decoder shapes: the cpu
preset decoder's layers (36 -> 106, 106 -> 106, 106 -> 3) on 65,536 rows and on one
fast-path chunk of `unibtf.model.decoder.FAST_CHUNK` rows, at the stored widths and
padded to 112 (what the fast path runs). Shapes are timed interleaved with the
roofline. Prints a table; ``--json`` writes the figures.

    .venv/bin/python benchmarks/bench_gemm.py [--quick] [--threads 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse

import torch

from timing import Roofline, common_arguments, fmt_rate, interleaved, machine, rate_stats, \
    stats, write_json
from unibtf.model.decoder import FAST_CHUNK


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


def measure(threads: int, repeats: int, quick: bool) -> dict:
    torch.set_num_threads(threads)
    roof = Roofline()
    kernels = {}
    for rows in ((FAST_CHUNK,) if quick else (FAST_CHUNK, 65536)):
        kernels.update(shape_kernels(rows))
    times = interleaved({k: v[0] for k, v in kernels.items()}, repeats, roof)
    res = {"machine": machine(threads),
           "roofline_flops": stats(times.all_roofline()),
           "shapes": {name: rate_stats(t, kernels[name][1]) for name, t in times.seconds.items()}}
    for name, s in res["shapes"].items():
        s["ratio_to_roofline"] = times.ratio(name, kernels[name][1])
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=9)
    args = ap.parse_args()
    repeats = args.repeats or (3 if args.quick else 9)
    results = {"runs": [measure(t, repeats, args.quick) for t in args.threads]}
    for r in results["runs"]:
        m = r["machine"]
        print(f"# {m['date']} {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
              f"{m['threads']} threads, load {m['load_average_1_5_15']}")
        print(f"roofline torch.mm 2048^2 fp32: {fmt_rate(r['roofline_flops'], 'GFLOP/s', 1e9, 1)}")
        for name, s in r["shapes"].items():
            print(f"  {name:32s} {fmt_rate(s, 'GFLOP/s', 1e9, 1)}  "
                  f"ratio {s['ratio_to_roofline']:.2f}")
    write_json(args.json, results)


if __name__ == "__main__":
    main()
