"""Ship trained runs as the package's weights: copy each run's model.safetensors + .json to
src/unibtf/weights/cpu_k{k}.* and regenerate MODEL_CARD.md from their training records.

    python benchmarks/ship_weights.py runs/s7_k8 runs/s7_k16 runs/s7_k32 runs/s7_k64 \
        runs/s7_k128 --preamble docs/img/model_card_preamble.md

Refuses a run whose latent size is not one of the shipped sizes or appears twice. The
card's preamble (data, budgets, how to read it) is a Markdown file kept beside the figures.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from unibtf.model.codec import model_paths, read_codec_record  # noqa: E402
from unibtf.train.model_card import write_model_card  # noqa: E402

SIZES = (8, 16, 32, 64, 128, 256)


def main(argv=None) -> int:
    """Copy the runs' models into the package and write the model card."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders (or saved models)")
    ap.add_argument("--preamble", type=Path, required=True, help="Markdown preamble file")
    ap.add_argument("--weights", type=Path, default=ROOT / "src" / "unibtf" / "weights")
    a = ap.parse_args(argv)
    by_k: dict[int, Path] = {}
    for run in a.runs:
        weights, _ = model_paths(run)
        k = int(read_codec_record(weights)["config"]["latent_size"])
        if k not in SIZES or k in by_k:
            ap.error(f"{run}: latent size {k} is not a shipped size or is given twice")
        by_k[k] = weights
    shipped = []
    for k, weights in sorted(by_k.items()):
        src_w, src_j = model_paths(weights)
        dst = a.weights / f"cpu_k{k}.safetensors"
        if src_w.resolve() != dst.resolve():  # a size kept as shipped is not copied
            shutil.copyfile(src_w, dst)
            shutil.copyfile(src_j, dst.with_suffix(".json"))
        shipped.append(dst)
    card = write_model_card(shipped, a.weights / "MODEL_CARD.md",
                            preamble=a.preamble.read_text())
    print(f"shipped k = {', '.join(map(str, sorted(by_k)))}; card: {card.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
