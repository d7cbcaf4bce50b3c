r"""Fine-tune saved codecs (e.g. `benchmarks/basis_init.py`'s) on one database, one after
another from one loaded training set (issue 18).

Each INIT becomes a run folder OUT_ROOT/<init stem> with the trainer's model, checkpoint
and training record (its parent: the init's record), as ``unibtf train DB --init INIT``
would write it; the database is read once for all of them. The recipe is ``cpu`` with
the loss on every measured pair (the basis decoder's one-GEMM form), no channel
permutation (the universal PCA the inits start from is of unpermuted colours) and the
given peak rate.

Example:
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/fine_tune_inits.py \
        out/basis_init/init_k8.safetensors out/basis_init/init_k16.safetensors \
        --db data/db --out-root runs/basis_ft --minutes 4 --lr 3e-4
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv=None) -> int:
    """Load the database once, fine-tune every init for the budget."""
    import torch

    from unibtf.model import UniversalCodec
    from unibtf.train import train
    from unibtf.train.data import TrainingSet
    from unibtf.train.recipes import recipe

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inits", nargs="+", type=Path, help="saved codecs (.safetensors)")
    ap.add_argument("--db", type=Path, default=Path("data/db"))
    ap.add_argument("--out-root", type=Path, required=True)
    ap.add_argument("--minutes", type=float, default=None, help="training minutes per init")
    ap.add_argument("--steps", type=int, default=None, help="or steps per init")
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    overrides = {"lr": args.lr, "loss_pairs": 1 << 20, "permute_channels": False,
                 "validation_interval": 500}
    codecs = [UniversalCodec.load(p) for p in args.inits]
    rec = recipe("cpu", **overrides)
    tset = TrainingSet.from_database(args.db, rec, args.seed, progress=True,
                                     preprocessing=codecs[0].preprocessing)
    for path, codec in zip(args.inits, codecs):
        if codec.preprocessing.to_dict() != tset.preprocessing.to_dict():
            raise SystemExit(f"{path}: its preprocessing differs from the first init's")
        run = args.out_root / path.stem
        tuned = train(tset, run, recipe="cpu", init=path, minutes=args.minutes,
                      steps=args.steps, seed=args.seed, progress=True, **overrides)
        print(path.stem, tuned.training_record["steps"],
              tuned.training_record["final_validation_mse_x1e4"], flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
