r"""Write a randomly initialised basis codec shaped like a shipped one, for `unibtf train-span`.

The shipped codec of ``--latent-size`` gives the shape and the preprocessing (its
`CodecConfig`, e.g. k = 256: a 256-wide basis MLP of 4 hidden layers and the projection
encoder); ``--decoder-hidden`` / ``--decoder-layers`` change the basis MLP's width and
depth, ``--direction-encoding`` / ``--direction-frequencies`` change how directions
enter it (`unibtf.model.decoder.DIRECTION_ENCODINGS`); the weights are torch's default
initialisation under ``--seed``. Session 12's encoding ablation inside the span
(docs/accuracy.md) started from these:

    .venv/bin/python benchmarks/random_basis_codec.py --latent-size 256 \
        --direction-encoding half --direction-frequencies 2 --out out/random_half.safetensors
    unibtf train-span data/db --init out/random_half.safetensors --steps 3000 \
        --run-dir runs/span_random_half --threads 1
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))


def main(argv=None) -> int:
    """Build and save the codec; print its size and cost."""
    import torch

    from unibtf.model.codec import UniversalCodec, load_default_codec
    from unibtf.model.decoder import DIRECTION_ENCODINGS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--latent-size", type=int, default=256,
                    help="the shipped codec whose shape and preprocessing to take")
    ap.add_argument("--direction-encoding", choices=sorted(DIRECTION_ENCODINGS),
                    default="stereographic")
    ap.add_argument("--direction-frequencies", type=int, default=4,
                    help="octaves L of the fourier / half encodings")
    ap.add_argument("--decoder-hidden", type=int, default=None,
                    help="width of the basis MLP's hidden layers (default: the shipped codec's)")
    ap.add_argument("--decoder-layers", type=int, default=None,
                    help="hidden layers of the basis MLP (default: the shipped codec's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="model file to write (.safetensors)")
    a = ap.parse_args(argv)
    if a.out.exists():
        ap.error(f"{a.out} exists: choose another file (nothing is overwritten)")
    shipped = load_default_codec(a.latent_size)
    config = dataclasses.replace(shipped.config, direction_encoding=a.direction_encoding,
                                 direction_frequencies=a.direction_frequencies)
    for field, value in (("decoder_hidden", a.decoder_hidden),
                         ("decoder_layers", a.decoder_layers)):
        if value is not None:
            if value < 1:
                ap.error(f"--{field.replace('_', '-')} must be at least 1, got {value}")
            config = dataclasses.replace(config, **{field: value})
    torch.manual_seed(a.seed)
    codec = UniversalCodec(config, shipped.preprocessing)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    codec.save(a.out)
    print(f"{a.out}: k = {config.latent_size}, {a.direction_encoding} directions, "
          f"{sum(p.numel() for p in codec.decoder.parameters()):,} decoder weights, "
          f"{codec.decoder.macs_per_eval():,} multiply-adds per evaluation")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
