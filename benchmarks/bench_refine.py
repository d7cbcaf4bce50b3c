"""Encode-time refinement (`unibtf encode --refine`): its gain per held-out material and
its cost at Bonn Dome 1's 22,801 pairs.

For each held-out material of a database (default: the 12th draw of each Bonn class at
rings81), the first ``--texels`` texels (a square crop) are encoded with the shipped
codec, refined for ``--steps`` steps, and scored at every measured pair (MSE x 1e4 in the
codec's preprocessed space, Table 1's metric) before and after. The cost is then
measured on one procedural material rendered at ubo2014 (22,801 pairs), as seconds per
1,000 texels. One thread; the machine line states the CPU and its ISA.

    OMP_NUM_THREADS=1 python benchmarks/bench_refine.py --db data/db --out out/bench_refine.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine  # noqa: E402

HELD_OUT = ("wood12", "wallpaper12", "stone12", "leather12", "felt12", "carpet12", "fabric12")


def mse_x1e4(codec, btf, latents) -> float:
    """MSE x 1e4 of ``latents`` decoded at all of ``btf``'s pairs (preprocessed values)."""
    from unibtf.encode import decode_at_pairs

    n = len(btf.sampling)
    ls = torch.as_tensor(btf.sampling.light_stereo, dtype=torch.float32)
    vs = torch.as_tensor(btf.sampling.view_stereo, dtype=torch.float32)
    z = torch.from_numpy(latents.reshape(-1, latents.shape[-1]))
    total, count = 0.0, 0
    for s in range(0, z.shape[0], 64):
        flat = np.arange(s, min(z.shape[0], s + 64))
        v = np.clip(btf.texels(flat // btf.width, flat % btf.width), 0.0, None)
        y = codec.preprocess(torch.from_numpy(v))
        pred = decode_at_pairs(codec.decoder, z[flat], ls, vs)
        total += float(torch.sum((pred - y) ** 2))
        count += len(flat) * n * 3
    return 1e4 * total / count


def main() -> int:
    """Command line entry: time and score refinement on the held-out materials."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--db", type=Path, default=Path("data/db"))
    p.add_argument("--materials", nargs="+", default=list(HELD_OUT))
    p.add_argument("--latent-size", type=int, default=32)
    p.add_argument("--texels", type=int, default=256, help="texels per material (a square crop)")
    p.add_argument("--steps", type=int, nargs="+", default=[50])
    p.add_argument("--pairs", type=int, default=256, help="pairs per refinement step")
    p.add_argument("--cost-texels", type=int, default=256,
                   help="texels of the ubo2014 material timed for the cost")
    p.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    a = p.parse_args()
    torch.set_num_threads(1)
    import unibtf
    from unibtf.encode import encode_btf, load_codec
    from unibtf.refine import RefineConfig, refine_latents
    from unibtf.synth import make_material

    codec = load_codec(None, a.latent_size)
    side = max(1, int(math.isqrt(a.texels)))
    rows = []
    for name in a.materials:
        with unibtf.open(a.db / f"{name}.h5") as full:
            btf = full.crop(0, 0, min(side, full.height), min(side, full.width))
            z0 = encode_btf(codec, btf)
            row = {"material": name, "texels": btf.height * btf.width,
                   "pairs": len(btf.sampling), "encoder": mse_x1e4(codec, btf, z0)}
            for steps in a.steps:
                z, rep = refine_latents(codec, btf, z0, RefineConfig(steps=steps,
                                                                     pairs_per_step=a.pairs))
                row[f"refine{steps}"] = mse_x1e4(codec, btf, z)
                row[f"refine{steps}_s_per_1000"] = rep.seconds_per_1000_texels
            rows.append(row)
            print(json.dumps(row), flush=True)
    side = max(1, int(math.isqrt(a.cost_texels)))
    dome = make_material("fabric", 12, texels=side, sampling="ubo2014")
    z0 = encode_btf(codec, dome)
    cost = {}
    for steps in a.steps:
        t0 = time.process_time()
        _, rep = refine_latents(codec, dome, z0, RefineConfig(steps=steps, pairs_per_step=a.pairs))
        cost[steps] = {"wall_s_per_1000_texels": rep.seconds_per_1000_texels,
                       "cpu_s_per_1000_texels": 1000 * (time.process_time() - t0) / (side * side)}
    res = {"machine": machine(1), "latent_size": a.latent_size, "pairs_per_step": a.pairs,
           "rows": rows, "cost_ubo2014": {"material": "fabric12 (ubo2014, 22,801 pairs)",
                                          "texels": side * side, "by_steps": cost}}
    m = res["machine"]
    print(f"\n# {m['date']} {m['cpu']} ({m['isa']}), 1 thread, load {m['load_average_1_5_15']}")
    head = "| material | texels | encoder | " + " | ".join(f"refine {s}" for s in a.steps) + " |"
    print(head + "\n|---|---:|---:|" + "---:|" * len(a.steps))
    for r in rows:
        cells = " | ".join(f"{r[f'refine{s}']:.0f} ({r[f'refine{s}'] / r['encoder'] - 1:+.0%})"
                           for s in a.steps)
        print(f"| {r['material']} | {r['texels']} | {r['encoder']:.0f} | {cells} |")
    mean = {
        k: float(np.mean([r[k] for r in rows]))
        for k in ["encoder"] + [f"refine{s}" for s in a.steps]
    }
    print("| **mean** | | " + " | ".join(f"{mean[k]:.0f}" for k in mean) + " |")
    for s, c in cost.items():
        print(
            f"cost at 22,801 pairs, {s} steps x {a.pairs} pairs: "
            f"{c['wall_s_per_1000_texels']:.0f} s wall, "
            f"{c['cpu_s_per_1000_texels']:.0f} CPU s per 1,000 texels"
        )
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
