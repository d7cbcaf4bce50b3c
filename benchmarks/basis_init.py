r"""Build the PCA-initialised basis codec of `unibtf.train.pca_init` on a database (issue 18).

Writes OUT/init_kK.safetensors (+ .json) for each --latent-size K; score one with

    unibtf evaluate --db data/db --model OUT/init_k32.safetensors --latent-sizes 32 \
        --metric table1 --no-custom --threads 1 -o OUT/eval

and fine-tune it with ``unibtf train DB --init OUT/init_k32.safetensors ...``. The
preprocessing is README Table 1's fixed one (`TABLE1_PREPROCESSING`), the one data/db's
training statistics give.

Example (about 10 CPU-minutes on 1 thread of a 2-core AVX2 machine):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/basis_init.py --db data/db \
        --out out/basis_init --latent-size 8 16 32 64 128

A non-linear code of k floats over M universal functions (``--basis-size M``: the
decoder's coefficient MLP and the projection's coefficient encoder, trained as an
autoencoder of the PCA coefficients for ``--code-steps``) writes OUT/init_kK_mM:
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/basis_init.py --db data/db \
        --out out/basis_init --latent-size 32 --basis-size 256
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path


def main(argv=None) -> int:
    """Build, report the fit errors, save."""
    import torch

    from unibtf.evaluate.report import TABLE1_PREPROCESSING
    from unibtf.model import model_preset
    from unibtf.train.pca_init import fit_universal_pca, pca_initialised_codec

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"))
    ap.add_argument("--out", type=Path, default=Path("out/basis_init"))
    ap.add_argument("--latent-size", type=int, nargs="+", default=[32],
                    help="one codec per size, from one PCA fit (OUT/init_kK.safetensors)")
    ap.add_argument("--decoder-steps", type=int, default=3000)
    ap.add_argument("--encoder-steps", type=int, default=3000)
    ap.add_argument("--texels-per-material", type=int, default=128)
    ap.add_argument("--basis-size", type=int, default=0,
                    help="M universal functions under a non-linear code (default 0: M = k)")
    ap.add_argument("--code-steps", type=int, default=20000,
                    help="autoencoder steps of the non-linear code (with --basis-size)")
    ap.add_argument("--encoder-hidden", type=int, default=512,
                    help="the coefficient encoder's width (with --basis-size)")
    ap.add_argument("--decoder-hidden", type=int, default=None,
                    help="the basis MLP's width (default: the cpu preset's, 106); OUT names "
                         "get _hH")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    last = {"t": 0.0}

    def progress(stage, step, steps, loss):
        if time.monotonic() - last["t"] > 20 or step == steps:
            last["t"] = time.monotonic()
            print(f"{stage} {step}/{steps} loss {loss:.5f}", file=sys.stderr, flush=True)

    pca = fit_universal_pca(args.db, TABLE1_PREPROCESSING,
                            max(*args.latent_size, args.basis_size),
                            args.texels_per_material, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    model = model_preset("cpu", 32)
    if args.basis_size:
        model = replace(model, encoder_hidden=args.encoder_hidden)
    if args.decoder_hidden:
        model = replace(model, decoder_hidden=args.decoder_hidden)
    suffix = (f"_m{args.basis_size}" if args.basis_size else "") + \
        (f"_h{args.decoder_hidden}" if args.decoder_hidden else "")
    for k in args.latent_size:
        codec = pca_initialised_codec(args.db, TABLE1_PREPROCESSING, k, model=model, pca=pca,
                                      texels_per_material=args.texels_per_material,
                                      decoder_steps=args.decoder_steps,
                                      encoder_steps=args.encoder_steps, seed=args.seed,
                                      progress=progress, basis_size=args.basis_size,
                                      code_steps=args.code_steps)
        codec.save(args.out / f"init_k{k}{suffix}.safetensors")
        print(k, codec.training_record, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
