"""Read speed of the UBO2014 reader from a factorised (DFMF) file.

Writes a 400 x 400 texel DFMF file with the Dome-1 sampling (151 x 151 = 22,801 pairs),
ncomp = 32 per channel, half floats (random factors: the speed does not depend on the
values), then times random texel batches (texels / s) and single images. Warm-up
reads come first; each figure is the median of the repeats.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/ubo2014_read.py [--size 400] [--ncomp 32]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import unibtf
from unibtf.formats.dfmf_writer import write_dfmf_factors


def main():
    """Command line entry: time reading a synthetic UBO2014 file."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=400)
    ap.add_argument("--ncomp", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    s = unibtf.Sampling.ubo2014()
    n, hw, k = len(s), args.size * args.size, args.ncomp
    rng = np.random.default_rng(0)
    factors = [(rng.standard_normal((n, k)).astype(np.float32) / np.sqrt(n),
                np.ones(k, np.float32),
                rng.standard_normal((hw, k)).astype(np.float32)) for _ in range(3)]
    with tempfile.TemporaryDirectory() as d:
        path = write_dfmf_factors(Path(d) / "bench.btf", s, args.size, args.size, factors, scalar=2)
        print(f"file: {path.stat().st_size / 2**20:.1f} MiB, {args.size} x {args.size} texels, "
              f"n = {n}, ncomp = {k}, half")
        t0 = time.perf_counter()
        b = unibtf.open(path)
        print(f"open: {1e3 * (time.perf_counter() - t0):.1f} ms")
        b.texels([0], [0])  # warm-up (caches U as float32)
        for batch in (1, 64, 512):
            times = []
            for _ in range(args.repeats):
                ys = rng.integers(0, args.size, batch)
                xs = rng.integers(0, args.size, batch)
                t0 = time.perf_counter()
                out = b.texels(ys, xs)
                times.append(time.perf_counter() - t0)
            t = float(np.median(times))
            print(f"texels batch {batch:4d}: {t * 1e3:8.1f} ms  ->  {batch / t:9.0f} texels/s "
                  f"({out.nbytes / t / 2**30:.2f} GiB/s of float32 ABRDFs)")
        b.image(0)
        times = []
        for _ in range(args.repeats):
            i = int(rng.integers(0, n))
            t0 = time.perf_counter()
            b.image(i)
            times.append(time.perf_counter() - t0)
        print(f"one image ({args.size} x {args.size}): {1e3 * float(np.median(times)):.1f} ms")
        b.close()


if __name__ == "__main__":
    main()
