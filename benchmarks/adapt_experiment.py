"""Adapting the shipped model to one source of materials: error before and after.

What a lab with its own captures would do (docs/training.md, "adapting the shipped model
to your materials"), end to end through the public API:

1. the source: procedural materials rendered at Bonn's Dome 1 sampling (151 x 151 =
   22,801 pairs; the shipped model only ever saw rings81) and stored as Bonn-style DFMF
   files (`write_dfmf`, 32 components per channel), ``--train-indices`` of every class
   to adapt on and ``--test-index`` of every class held out;
2. ``make-database --from`` over those files (referenced, not copied), the held-out
   ones as the validation split;
3. ``train --init default --recipe finetune`` (the shipped k = 32 weights);
4. MSE x 1e4 (preprocessed values, the metric of Table 1) per held-out material of the
   source, and on the 7 procedural held-out materials at rings81 (32 x 32, as
   ``unibtf evaluate --synth``), before and after: gain on the new source, and what
   was forgotten on the old one.

Writes OUT/adapt.md and OUT/adapt.json, prints the table.

    python benchmarks/adapt_experiment.py --out out/adapt --threads 1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def score(codec, btf, pairs: int, seed: int = 0) -> float:
    """MSE x 1e4 of the codec's encode-decode of ``btf`` (all texels; a seeded random
    ``pairs`` of its pairs, in the codec's preprocessing)."""
    from unibtf.evaluate.methods import UniversalMethod
    from unibtf.evaluate.metrics import mse_x1e4

    n = len(btf.sampling)
    rng = np.random.default_rng(seed)
    sel = np.sort(rng.choice(n, size=min(pairs, n), replace=False))
    method = UniversalMethod(codec, codec.preprocessing)
    method.prepare(btf)
    flat = np.arange(btf.height * btf.width)
    ys, xs = flat // btf.width, flat % btf.width
    # a DFMF reconstruction can dip below 0: clamped, as the encoder and trainer do
    truth = codec.preprocessing.forward(np.clip(btf.texels(ys, xs)[:, sel], 0.0, None))
    return mse_x1e4(method.reconstruct(flat, sel), truth)


def main(argv=None) -> int:
    """Command line entry: run the adaptation experiment (module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="Example: python benchmarks/adapt_experiment.py "
                                       "--out out/adapt --threads 1")
    p.add_argument("--out", type=Path, default=Path("out/adapt"), help="work folder")
    p.add_argument("--texels", type=int, default=16, help="texel grid side of the source")
    p.add_argument("--train-indices", type=int, nargs="+", default=[1, 2, 3],
                   help="material indices of every class to adapt on")
    p.add_argument("--test-index", type=int, default=12, help="held-out index of every class")
    p.add_argument("--minutes", type=float, default=None,
                   help="fine-tuning time budget (default: the finetune recipe's epochs)")
    p.add_argument("--pairs", type=int, default=4096, help="pairs scored per material")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--rehearse", type=Path, default=None,
                   help="also fine-tune on this database's train split (e.g. data/db, the "
                        "shipped model's own data), against forgetting")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)

    from unibtf import Sampling
    from unibtf.formats import open as open_btf
    from unibtf.formats.dfmf_writer import write_dfmf
    from unibtf.model.codec import load_default_codec
    from unibtf.synth import CLASSES, make_material, material_name
    from unibtf.train import train
    from unibtf.train.file_database import build_file_database

    t_start = time.perf_counter()
    scans = a.out / "scans"
    scans.mkdir(parents=True, exist_ok=True)
    dome = Sampling.ubo2014()
    names = {"train": [], "test": []}
    for cls in CLASSES:
        for idx, split in [(i, "train") for i in a.train_indices] + [(a.test_index, "test")]:
            name = f"{material_name(cls, idx)}_dome1"  # class from the name: cls
            path = scans / f"{name}.btf"
            if not path.is_file():
                write_dfmf(path, make_material(cls, index=idx, texels=a.texels, sampling=dome),
                           ncomp=32)
            names[split].append(name)
    t_source = time.perf_counter() - t_start
    db = a.out / ("db_rehearse" if a.rehearse else "db")
    sources = sorted(scans.glob("*.btf"))
    if a.rehearse:  # the old source's train split beside the new one, referenced
        from unibtf.train.data import read_database

        sources += [e.path for e in read_database(a.rehearse) if e.split == "train"]
    build_file_database(db, sources, validation=names["test"])

    parent = load_default_codec(32)
    procedural = [make_material(c, index=12, texels=32, sampling=Sampling.rings81())
                  for c in CLASSES]

    def evaluate(codec) -> dict:
        out = {}
        for n in names["test"]:
            with open_btf(scans / f"{n}.btf") as b:
                out[f"dome1:{n.removesuffix('_dome1')}"] = score(codec, b, a.pairs)
        for m in procedural:
            out[f"rings81:{m.name}"] = score(codec, m, a.pairs)
        return out

    before = evaluate(parent)
    t0 = time.perf_counter()
    tuned = train(
        db,
        a.out / ("run_rehearse" if a.rehearse else "run"),
        recipe="finetune",
        init="default",
        latent_size=32,
        minutes=a.minutes,
        progress=True,
    )
    t_tune = time.perf_counter() - t0
    after = evaluate(tuned)
    rec = tuned.training_record

    rows = ["| material | shipped | adapted | ratio |", "|---|---:|---:|---:|"]
    for key in before:
        rows.append(f"| {key} | {before[key]:.1f} | {after[key]:.1f} | "
                    f"{after[key] / before[key]:.2f} |")
    for prefix, label in (("dome1:", "mean, held-out Dome 1 DFMF source"),
                          ("rings81:", "mean, procedural validation (rings81)")):
        b = np.mean([v for k, v in before.items() if k.startswith(prefix)])
        f = np.mean([v for k, v in after.items() if k.startswith(prefix)])
        rows.append(f"| **{label}** | **{b:.1f}** | **{f:.1f}** | **{f / b:.2f}** |")
    summary = {"before": before, "after": after, "fine_tune_seconds": round(t_tune, 1),
               "source_seconds": round(t_source, 1), "steps": rec["steps"],
               "epochs": rec["epochs"], "threads": a.threads,
               "train_materials": names["train"], "test_materials": names["test"],
               "texels": a.texels, "pairs_scored": a.pairs,
               "cpu": __import__("platform").processor() or __import__("platform").machine()}
    text = "\n".join([
        f"Fine-tuning: {rec['steps']} steps ({rec['epochs']:.0f} epochs) in "
        f"{t_tune / 60:.1f} min at {a.threads} thread(s) on {len(names['train'])} materials "
        f"({a.texels} x {a.texels} texels, Dome 1, DFMF)"
        f"{' plus the train split of ' + str(a.rehearse) if a.rehearse else ''}; source built in "
        f"{t_source / 60:.1f} min. MSE x 1e4 at {a.pairs} seeded random pairs, all texels.",
        "", *rows, ""])
    stem = "adapt_rehearse" if a.rehearse else "adapt"
    summary["rehearse"] = None if a.rehearse is None else str(a.rehearse)
    (a.out / f"{stem}.md").write_text(text)
    (a.out / f"{stem}.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(text)
    print(f"wrote {a.out / stem}.md and .json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
