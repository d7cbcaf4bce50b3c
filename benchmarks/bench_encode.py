"""Encode throughput (texels/s) and peak memory on 22,801-sample (UBO2014) materials.

Three measurements, each in its own subprocess (peak RSS = the child's own high-water
mark, `unibtf.process_memory.peak_rss_mib`, beside its RSS before encoding):

- ``direct``: `unibtf.encode_btf` on an in-memory `ArrayBtf` (a procedural material,
  `unibtf.synth.make_material`, 16 x 16 texels tiled to 32 x 32; every texel's 22,801
  values go through pooling);
- ``compressed``: the same material written as a log-domain DFMF
  (`write_dfmf(..., log_domain_eps=codec eps)`), opened with `unibtf.open` and encoded
  with `unibtf.encode.encode_material` (mode ``auto`` picks the compressed-domain
  path for log-domain factors with the model's eps);
- ``target``: a 400 x 400 x 22,801 log-domain DFMF of random rank-32 half-float
  factors written directly with `write_dfmf_factors` (35 MiB; no 44 GB BTF needed),
  opened and encoded the same way, end to end (open + angular MLP + all texels). Target:
  under 30 s.

The codec is the ``cpu`` preset (random weights: the cost does not depend on them).

    .venv/bin/python benchmarks/bench_encode.py [--quick] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from timing import common_arguments, fmt_rate, machine, stats, write_json

TARGET_SIDE = 400
TARGET_SECONDS = 30.0


def _rss_mib() -> float:
    from unibtf.process_memory import peak_rss_mib  # this process's own, not inherited

    return peak_rss_mib()


def _codec():
    import torch

    from unibtf.model import UniversalCodec, model_preset
    from unibtf.preprocess import LogStandardize

    torch.manual_seed(0)
    pre = LogStandardize(1e-3, -2.0, 1.5)
    return UniversalCodec(model_preset("cpu", 32), pre).eval()


def child(kind: str, threads: int, repeats: int, side: int, workdir: str) -> dict:
    """Runs in the subprocess: time ``repeats`` encodes of one kind."""
    import torch

    import unibtf
    from unibtf.encode import encode_material
    from unibtf.formats.dfmf_writer import write_dfmf, write_dfmf_factors

    torch.set_num_threads(threads)
    codec = _codec()
    s = unibtf.Sampling.ubo2014()
    work = Path(workdir)
    if kind in ("direct", "compressed"):
        from unibtf.synth import make_material

        base = make_material("leather", 1, texels=16, sampling=s).to_array()  # [16,16,n,3]
        reps = max(1, side // 16)
        arr = np.tile(base, (reps, reps, 1, 1))
        btf = unibtf.ArrayBtf(arr, s)
        if kind == "compressed":
            path = work / "material.btf"
            if not path.exists():
                write_dfmf(path, btf, ncomp=32, scalar=2, log_domain_eps=codec.preprocessing.eps)
            del arr, btf
    else:
        path = work / "target.btf"
        if not path.exists():
            n, hw, k = len(s), side * side, 32
            rng = np.random.default_rng(0)
            factors = []
            for _ in range(3):  # log(x + eps) ~ -2 +- small texture: a plausible material
                u = rng.standard_normal((n, k)).astype(np.float32) * 0.05
                u[:, 0] = 1.0
                sxv = rng.standard_normal((hw, k)).astype(np.float32) * 0.3
                sxv[:, 0] = -2.0
                factors.append((u, np.ones(k, np.float32), sxv))
            write_dfmf_factors(path, s, side, side, factors, scalar=2,
                               log_domain_eps=codec.preprocessing.eps)
    rss0 = _rss_mib()
    times, paths = [], set()
    texels = side * side
    for _ in range(repeats):
        t0 = time.perf_counter()
        if kind == "direct":
            lat = unibtf.encode_btf(codec, btf)
            paths.add("full")
        else:
            with unibtf.open(path) as b:
                lat, report = encode_material(codec, b)
            paths.add(report.path)
        times.append(time.perf_counter() - t0)
        assert lat.shape == (side, side, 32) and np.isfinite(lat).all()
    return {"kind": kind, "texels": texels, "samples": len(s), "seconds": stats(times),
            "texels_per_s": stats([texels / t for t in times]), "paths": sorted(paths),
            "rss_before_mib": rss0, "peak_rss_mib": _rss_mib(), "machine": machine(threads)}


def run_child(kind: str, threads: int, repeats: int, side: int, workdir: str) -> dict:
    """Run one timing of ``kind`` in a fresh process and return its JSON record."""
    cmd = [sys.executable, __file__, "--child", kind, "--threads", str(threads),
           "--repeats", str(repeats), "--side", str(side), "--workdir", workdir]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"bench_encode {kind} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    """Command line entry: time the encode paths (each in its own process)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=5)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--side", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--workdir", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.threads[0], args.repeats, args.side,
                               args.workdir)))
        return
    repeats = args.repeats or (2 if args.quick else 5)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_encode_") as d:
        for t in args.threads:
            for kind, side in (("direct", 32), ("compressed", 32), ("target", TARGET_SIDE)):
                reps = max(1, repeats - 2) if kind == "target" else repeats
                runs.append(run_child(kind, t, reps, side, d))
    for r in runs:
        m = r["machine"]
        extra = ""
        if r["kind"] == "target":
            ok = r["seconds"]["median"] < TARGET_SECONDS
            extra = f"  target < {TARGET_SECONDS:.0f} s: {'met' if ok else 'NOT met'}"
        print(f"{r['kind']:10s} {m['threads']} threads, {r['texels']} texels x {r['samples']}: "
              f"{fmt_rate(r['texels_per_s'], 'texels/s')}, {fmt_rate(r['seconds'], 's', digits=2)}"
              f", peak RSS {r['peak_rss_mib']:.0f} MiB (before encoding "
              f"{r['rss_before_mib']:.0f}), path {r['paths']}{extra}  "
              f"[load {m['load_average_1_5_15']}]")
    write_json(args.json, {"runs": runs, "target_seconds": TARGET_SECONDS,
                           "target_side": TARGET_SIDE})


if __name__ == "__main__":
    main()
