r"""Training the universal basis MLP for the span the adapted codec uses (issue 18).

The material-adapted codec (`unibtf.adapt`) stores a texel as q coordinates in its
material's principal subspace of the basis MLP's *last hidden feature span*
phi(l, v) = [h_1 .. h_H, 1]: its error is bounded from below by how well that span holds
the material's ABRDFs (``benchmarks/adapt_probes.py features``: at q = 32 from the
shipped k = 256 the span bound is 8 on wood12, where PCA-28 reaches 0.8). Ordinary
training fits the universal code (the M coefficients' family), not that span. This
script trains the hidden layers for the span itself:

    loss = mean over texels, pairs, RGB of (y - phi C)^2,
    C = (Phi^T Phi / P + ridge I)^-1 Phi^T Y / P      (the texels' least-squares weights)

over batches of training texels (all materials mixed) at a random subset of P measured
pairs, differentiated through the solve. Then the output layer is refitted in closed form
to the *pooled* training texels: `unibtf.adapt.adapt_material` run on them as one BTF
at q = M gives the best rank-M whitened code in the new span, an ordinary universal
codec of k = M with the projection encoder. Scored every ``--eval-every`` steps by the
adapted codec's span bound at q = 32 on Table 1's held-out set (the ``features`` probe).

The product's form of this loop is ``unibtf train-span`` (`unibtf.train.span`, which this
script takes its loss, data and refit from); this script adds the held-out score during
training, for the session-11 exploration (docs/accuracy.md, "Session 11").

Example (1 thread of a 2-core AVX2 machine; about 0.3 s per step):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/span_training.py --db data/db \
        --latent-size 256 --steps 3000 --out out/span_training
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch


def main(argv=None) -> int:
    """Train, score every --eval-every steps, save the hidden layers and the refit."""
    from unibtf.model.codec import load_codec
    from unibtf.model.decoder import direction_features
    from unibtf.sampling import stereographic
    from unibtf.train.span import refit_universal_head, span_loss
    from unibtf.train.texel_sample import sample_texels

    sys_path_fix()
    from adapt_probes import probe_features

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"))
    ap.add_argument("--model", default=None, help="start (default: the shipped codec of "
                                                  "--latent-size)")
    ap.add_argument("--latent-size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--pairs", type=int, default=2048, help="pairs per step (P)")
    ap.add_argument("--batch", type=int, default=512, help="texels per step")
    ap.add_argument("--texels-per-material", type=int, default=256)
    ap.add_argument("--ridge", type=float, default=1e-3,
                    help="relative to the Gram matrix' mean eigenvalue")
    ap.add_argument("--rank", type=int, default=0,
                    help="cut each material's fits to this rank (0: the whole span)")
    ap.add_argument("--materials-per-step", type=int, default=4,
                    help="with --rank: materials per batch (--batch / this texels each)")
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--minutes", type=float, default=None, help="stop after this wall time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/span_training"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    codec = load_codec(args.model, args.latent_size)
    dec = codec.decoder
    data = sample_texels(args.db, "train", args.texels_per_material, args.seed)
    raw, owner, sampling = data.values, data.owner, data.sampling
    starts = data.starts
    counts = np.diff(np.r_[starts, len(owner)])
    y_all = codec.preprocess(torch.from_numpy(raw)).float()  # [T, n, 3]
    print(f"training texels {tuple(y_all.shape)}", flush=True)
    ls = torch.as_tensor(stereographic(sampling.light), dtype=torch.float32)
    vs = torch.as_tensor(stereographic(sampling.view), dtype=torch.float32)
    x_all = direction_features(ls, vs, dec.direction_encoding, dec.direction_frequencies)
    hidden = dec.net[:-1]
    params = list(hidden.parameters())
    opt = torch.optim.Adam(params, lr=args.lr)
    g = torch.Generator().manual_seed(args.seed)
    n, t_count = x_all.shape[0], y_all.shape[0]
    log: list[dict] = []
    t0 = time.perf_counter()
    cpu0 = time.process_time()

    def evaluate(step: int, loss: float):
        codec.training_record = dict(codec.training_record)
        rows = probe_features(codec, args.db, [32])["feature span, rank 32"]
        mean = float(np.mean(list(rows.values())))
        entry = {"step": step, "train_span_loss": loss, "held_out_rank32": mean,
                 "per_material": rows, "wall_s": time.perf_counter() - t0,
                 "cpu_s": time.process_time() - cpu0}
        log.append(entry)
        print(json.dumps({k: v for k, v in entry.items() if k != "per_material"}), flush=True)
        (args.out / "log.json").write_text(json.dumps(log, indent=1) + "\n")

    evaluate(0, float("nan"))
    ema = None
    step = 0
    for step in range(1, args.steps + 1):
        for group in opt.param_groups:
            f = 0.5 * (1 + math.cos(math.pi * step / args.steps))
            group["lr"] = args.lr * (0.05 + 0.95 * f)
        pairs = torch.randperm(n, generator=g)[:args.pairs]
        if args.rank:
            groups = args.materials_per_step
            picked = torch.randperm(len(starts), generator=g)[:groups].numpy()
            each = args.batch // groups
            rows = torch.from_numpy(np.concatenate([
                starts[m] + torch.randperm(int(counts[m]), generator=g)[:each].numpy()
                for m in picked]))
        else:
            groups = 1
            rows = torch.randint(0, t_count, (args.batch,), generator=g)
        loss = span_loss(hidden, x_all[pairs], y_all[rows][:, pairs], args.ridge,
                         args.rank, groups)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        loss = loss.detach()
        ema = float(loss) if ema is None else 0.98 * ema + 0.02 * float(loss)
        if step % 50 == 0:
            print(f"step {step} loss {ema:.5f} {time.perf_counter() - t0:.0f}s", flush=True)
        if step % args.eval_every == 0 or step == args.steps:
            evaluate(step, ema)
        if args.minutes and time.perf_counter() - t0 > 60 * args.minutes:
            evaluate(step, ema)
            break
    codec.training_record = {**dict(codec.training_record), "span_training": {
        "steps": step, "lr": args.lr, "pairs": args.pairs, "batch": args.batch,
        "ridge": args.ridge, "rank": args.rank, "texels": int(t_count),
        "cpu_seconds": round(time.process_time() - cpu0, 1)}}
    codec.save(args.out / "span_hidden.safetensors")
    refit, _ = refit_universal_head(codec, data)
    refit.save(args.out / f"span_k{args.latent_size}.safetensors")
    print("saved", args.out, flush=True)
    return 0


def sys_path_fix():
    """Let the sibling benchmark modules import (run as a script from the repo root)."""
    import sys

    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)


if __name__ == "__main__":
    raise SystemExit(main())
