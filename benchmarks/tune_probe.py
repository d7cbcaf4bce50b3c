r"""Probe: tune the whole adapted decoder to one material (not adopted; docs/accuracy.md,
"Session 14").

The adapted codec (`unibtf.adapt`) keeps the universal basis MLP's hidden layers and fits
only the output layer to the material, in closed form. This probe asks what training the
hidden layers on the material as well would buy (the material's own decoder: about
1.5 floats per texel of a 400 x 400 material at session 13's 256 x 4 k = 256, 2.1 at
the 512 x 2 shipped since session 14). Each Adam
step draws ``--pairs`` measured pairs, solves the step's latents for every texel in
closed form at those pairs (variable projection: the loss is then a function of the
decoder alone, and its gradient the partial one at the solved latents), and steps the
basis MLP's weights; the learning rate warms up over ``--warmup`` steps (without it, or
above about 1e-5, the first steps raise the loss: the fitted output layer sits in a
narrow valley). Reports the loss at every pair (the codec's space, latents solved
there) every ``--every`` steps, and Table 1's error (`unibtf evaluate --metric table1`'s
texels and pairs) before and after.

    git show 5cef026:src/unibtf/weights/cpu_k256.safetensors > out/cpu_k256_s13.safetensors
    git show 5cef026:src/unibtf/weights/cpu_k256.json > out/cpu_k256_s13.json
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/tune_probe.py --materials stone12 \
        --steps 500 --lr 1e-5 --model out/cpu_k256_s13.safetensors

(session 14's measurement, with session 13's k = 256; the default --model is the shipped one)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def solve_latents(h0: torch.Tensor, w: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Least-squares latents [B, q] of values ``y`` [B, P, 3] under the basis ``h0`` [P, 3],
    ``w`` [q, 3 P] (float64)."""
    r = (y - h0[None]).reshape(y.shape[0], -1)
    return torch.linalg.solve(w @ w.T, w @ r.T).T


def fit_everywhere(dec, y: torch.Tensor, ls: torch.Tensor, vs: torch.Tensor):
    """Each texel's latents solved at every pair, and the MSE x 1e4 there (the codec's
    space): (latents [T, q] float32, MSE)."""
    with torch.no_grad():
        h0, w = (t.double() for t in dec.pair_weights(ls, vs))
        z = solve_latents(h0, w, y.double())
        mse = 1e4 * float((h0[None] + (z @ w).view(len(y), -1, 3) - y).square().mean())
    return z.float(), mse


def main(argv=None) -> int:
    """Adapt, tune, score; print one line per check and per material."""
    from unibtf.adapt import adapt_material
    from unibtf.encode import decode_at_pairs
    from unibtf.evaluate.methods import stereo_pairs
    from unibtf.evaluate.report import TABLE1_PREPROCESSING, _ground_truth
    from unibtf.model.codec import UniversalCodec
    from universal_basis import held_out_subsets

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=ROOT / "src/unibtf/weights/cpu_k256.safetensors")
    ap.add_argument("--db", type=Path, default=Path("data/db"))
    ap.add_argument("--materials", nargs="+", default=None, help="default: all held out")
    ap.add_argument("--adapt", type=int, default=32, help="q (default 32)")
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--lr", type=float, default=1e-5)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--pairs", type=int, default=2048, help="pairs per step")
    ap.add_argument("--every", type=int, default=100)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    universal = UniversalCodec.load(a.model)
    for name, btf, flat, pairs in held_out_subsets(a.db):
        if a.materials and name not in a.materials:
            continue
        y_true = _ground_truth(btf, flat, pairs, TABLE1_PREPROCESSING)[1]
        adapted, latents, _ = adapt_material(universal, btf, a.adapt)
        ls_t, vs_t = stereo_pairs(btf.sampling, pairs)

        def table1(z) -> float:
            with torch.no_grad():
                y = decode_at_pairs(adapted.decoder, torch.as_tensor(z[flat]), ls_t, vs_t)
            return float(np.mean((y.numpy().astype(np.float64) - y_true) ** 2) * 1e4)

        before = table1(latents.reshape(-1, a.adapt))
        ls, vs = stereo_pairs(btf.sampling, None)
        everything = np.arange(btf.height * btf.width)
        y = adapted.preprocess(torch.from_numpy(
            np.clip(np.asarray(btf.read_flat(everything), np.float32), 0.0, None)))
        dec = adapted.decoder.train()
        params = list(dec.net.parameters())
        opt = torch.optim.Adam(params, lr=a.lr)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / a.warmup))
        gen = torch.Generator().manual_seed(0)
        print(f"{name}: step 0, loss at every pair {fit_everywhere(dec, y, ls, vs)[1]:.2f}",
              flush=True)
        t0 = time.perf_counter()
        for step in range(1, a.steps + 1):
            p = torch.randperm(len(ls), generator=gen)[:a.pairs]
            h0, w = dec.pair_weights(ls[p], vs[p])
            with torch.no_grad():
                z = solve_latents(h0.double(), w.double(), y[:, p].double()).float()
            loss = (h0[None] + (z @ w).view(len(y), -1, 3) - y[:, p]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            if step % a.every == 0 or step == a.steps:
                print(f"{name}: step {step}, loss at every pair "
                      f"{fit_everywhere(dec, y, ls, vs)[1]:.2f} ({time.perf_counter() - t0:.0f} s)",
                      flush=True)
        dec.eval()
        z = fit_everywhere(dec, y, ls, vs)[0].numpy()
        print(f"{name}: Table 1 adapted to {a.adapt} {before:.2f} -> tuned {table1(z):.2f} "
              f"({a.steps} steps, {time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
