r"""What span training buys when the feature span is the last L hidden layers, not one.

The adapted codec (`unibtf.adapt`) fits each material in the span of the basis MLP's
last hidden layer and cuts it to rank q. `benchmarks/adapt_probes.py features
--span-layers 1 2 3` measured (session 12) that the span of the last 2 or 3 hidden layers
concatenated, which an output layer reading them all would see, holds the held-out
materials far better (the whole span 126 -> 102 -> 87, rank 32 178 -> 169 -> 162 on
Table 1's metric). This experiment trains the hidden layers for that wider span
(`unibtf.train.span.span_loss` with the concatenated layers as features, the same recipe
as `unibtf train-span`: 2,048 random pairs x 512 texels per step, Adam, cosine rate from
1e-3) and scores the validation split's rank-q span error for L = 1 and L at once, so
one run says whether the architecture change (an output layer reading L hidden layers,
which every consumer would have to follow) is worth it after training, not only at the
start. The L = 1 column is the shipped architecture's bound on the same hidden layers.

Example (1 thread of a 2-core AVX2 machine; 6,000 steps about 45 minutes):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/dense_span_training.py \
        --model src/unibtf/weights/cpu_k256.safetensors --layers 3 --steps 3000 \
        --out out/dense_span
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from unibtf.model.codec import load_codec  # noqa: E402
from unibtf.train.span import SpanRecipe, _batch_rows, _cosine, _direction_inputs, span_loss  # noqa: E402
from unibtf.train.texel_sample import sample_texels  # noqa: E402


class LastLayers(torch.nn.Module):
    """The basis MLP without its output layer, returning its last ``layers`` hidden
    layers (after their ReLU) concatenated: [P, layers x H]."""

    def __init__(self, net: torch.nn.Sequential, layers: int):
        super().__init__()
        self.body = net[:-1]
        relus = [i for i, m in enumerate(self.body) if isinstance(m, torch.nn.ReLU)]
        if not 1 <= layers <= len(relus):
            raise SystemExit(f"the span of the last {layers} hidden layers: this basis MLP "
                             f"has {len(relus)}")
        self.keep = set(relus[-layers:])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [P, F] direction features -> [P, layers x H]."""
        acts = []
        for i, module in enumerate(self.body):
            x = module(x)
            if i in self.keep:
                acts.append(x)
        return torch.cat(acts, 1)


@torch.no_grad()
def validation(codec, hiddens: dict[int, LastLayers], held, rank: int) -> dict[int, float]:
    """Per span (L): the validation split's rank-``rank`` span error, MSE x 1e4 in the
    codec's space, mean over its materials (`unibtf.train.span.span_validation`'s
    metric, in float64)."""
    x = _direction_inputs(codec.decoder, held.sampling)
    out = {}
    for layers, hidden in hiddens.items():
        per = []
        phi = hidden(x).double()  # float64: the concatenated layers are nearly collinear

        def features(_, phi=phi):
            return phi
        for s, e in held.slices():
            y = codec.preprocess(torch.from_numpy(held.values[s:e])).double()
            per.append(float(span_loss(features, x, y, 1e-7, min(rank, e - s - 1))) * 1e4)
        out[layers] = float(np.mean(per))
    return out


def main(argv=None) -> int:
    """Train for the wider span; print and write the validation curve."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"), help="database folder")
    ap.add_argument("--model", required=True, help="basis codec whose hidden layers start")
    ap.add_argument("--layers", type=int, default=3, help="hidden layers the span reads")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--every", type=int, default=500, help="validation interval (steps)")
    ap.add_argument("--rank", type=int, default=32, help="the validation's cut")
    ap.add_argument("--out", type=Path, default=Path("out/dense_span"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    codec = load_codec(a.model, None).cpu()
    recipe = SpanRecipe(steps=a.steps, lr=a.lr)  # the rest as `unibtf train-span`'s
    data = sample_texels(a.db, "train", recipe.texels_per_material, 0)
    held = sample_texels(a.db, "validation", recipe.validation_texels, 1, data.sampling_name)
    hiddens = {1: LastLayers(codec.decoder.net, 1), a.layers: LastLayers(codec.decoder.net,
                                                                          a.layers)}
    hidden = hiddens[a.layers]
    params = list(hidden.parameters())
    for p in codec.parameters():
        p.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam(params, lr=a.lr)
    g = torch.Generator().manual_seed(0)
    x = _direction_inputs(codec.decoder, data.sampling)
    y = codec.preprocess(torch.from_numpy(data.values)).float()
    history = []
    t0 = time.perf_counter()

    def record(step: int) -> None:
        val = validation(codec, hiddens, held, a.rank)
        history.append({"step": step, "seconds": round(time.perf_counter() - t0, 1),
                        **{f"rank{a.rank}_L{k}": v for k, v in val.items()}})
        print(json.dumps(history[-1]), flush=True)

    record(0)
    for step in range(a.steps):
        for group in opt.param_groups:
            group["lr"] = _cosine(recipe, step)
        pairs = torch.randperm(x.shape[0], generator=g)[:recipe.pairs]
        rows, _ = _batch_rows(data, recipe, g)
        loss = span_loss(hidden, x[pairs], y[rows][:, pairs], recipe.ridge)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, recipe.grad_clip)
        opt.step()
        if (step + 1) % a.every == 0 or step + 1 == a.steps:
            record(step + 1)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "history.json").write_text(json.dumps(
        {"model": str(a.model), "layers": a.layers, "steps": a.steps, "lr": a.lr,
         "history": history}, indent=1) + "\n")
    torch.save(hidden.body.state_dict(), a.out / "hidden.pt")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
