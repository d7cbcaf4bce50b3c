"""Render time per frame of the Mitsuba plugin vs Mitsuba's built-in `diffuse`.

Same scene (SceneSpec plane, point light, path integrator max_depth 3 = direct + one
bounce), 256 x 256, 16 spp, llvm_ad_rgb; the neural material is the `cpu` preset decoder
(k + 4 -> 106 x 4 -> 3) with random weights (the cost does not depend on the weights).
Each configuration: one warm-up render (JIT compilation), then ``--repeats`` timed
renders of a scene loaded once; prints min / median / max seconds per frame.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mitsuba.py [--repeats 5] [--k 32]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch

import unibtf
from unibtf.model import model_preset
from unibtf.render import SceneSpec
from unibtf.render import mitsuba as um


def time_renders(scene_dict, spp: int, repeats: int) -> list[float]:
    """Wall seconds of ``repeats`` renders of the scene after one warm-up render."""
    mi = um._mitsuba()
    loaded = mi.load_dict(scene_dict)
    um.render_loaded(loaded, spp, seed=0)  # warm-up: compiles the kernels
    times = []
    for i in range(repeats):
        t = time.perf_counter()
        um.render_loaded(loaded, spp, seed=i + 1)
        times.append(time.perf_counter() - t)
    return times


def main():
    """Command line entry: time the Mitsuba plugin's renders."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--k", type=int, default=32, help="latent size")
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--spp", type=int, default=16)
    args = ap.parse_args()
    ok, why = um.available()
    if not ok:
        raise SystemExit(f"mitsuba unavailable: {why}")
    torch.manual_seed(0)
    codec = unibtf.UniversalCodec(model_preset("cpu", latent_size=args.k)).eval()
    lat = (0.5 * np.random.default_rng(0).normal(size=(64, 64, args.k))).astype(np.float32)
    scene = SceneSpec(width=args.size, height=args.size)
    rows = {
        "diffuse (built-in)": um.build_scene_dict(None, None, scene, spp=args.spp, max_depth=3,
                                                  bsdf={"type": "diffuse"}),
        "unibtf (table+cosine)": um.build_scene_dict(codec, lat, scene, spp=args.spp, max_depth=3),
        "unibtf (cosine only)": um.build_scene_dict(codec, lat, scene, spp=args.spp, max_depth=3,
                                                    table_weight=0.0),
    }
    print(f"# {args.size} x {args.size}, {args.spp} spp, path max_depth 3, k = {args.k}, "
          f"{um.available()[1]}, {platform.processor() or platform.machine()}, "
          f"{__import__('os').cpu_count()} CPUs; {args.repeats} timed renders after 1 warm-up")
    print("| material | min s | median s | max s |")
    print("|---|---|---|---|")
    for name, d in rows.items():
        t = time_renders(d, args.spp, args.repeats)
        print(f"| {name} | {min(t):.2f} | {statistics.median(t):.2f} | {max(t):.2f} |", flush=True)


if __name__ == "__main__":
    main()
