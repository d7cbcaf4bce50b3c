r"""How far a *universal linear* basis gets on materials it never saw (issue 18, diagnosis).

The universal codec shares one decoder across materials; per-material PCA fits a basis
to each material. Between the two sits a universal linear codec: one PCA basis of M
angular functions fitted on the training materials' ABRDFs (all of them pooled), a
held-out texel stored as its M projection coefficients. This script measures it, so that
two questions get numbers:

1. Is the shipped non-linear model (k = 32: README Table 1's 514) better than a
   universal *linear* code of the same size (M = 32)?
2. How many universal basis functions M does a held-out material need before the
   projection error falls to per-material PCA at equal storage (28 components at k = 32
   for a 400 x 400 rings81 scan)? That M bounds from below the width of any decoder that
   is linear in a universal angular basis (out = g(z) . h(l, v)), whatever its g and
   encoder: the error of the best M-term universal basis is the floor of such a decoder.

3. How close does a *material-adapted* linear code get (`unibtf.adapt`, ``encode --adapt``)?
   With ``--adapt Q``: the held-out material's own PCA of its M universal coefficients,
   the first Q kept (``universal M adapted to Q``), the bound of an adapted codec whose
   universal basis is exact.

Scored exactly as README Table 1 (`unibtf evaluate --metric table1`): MSE x 1e4 in the
fixed Table 1 preprocessing, every texel of each held-out material x its seeded 1,024
pairs (`unibtf.evaluate.report._eval_subset`); the coefficients are projections of the
texel's whole ABRDF (all measured pairs), the least-squares optimum for a basis. Beside
them: per-material PCA at 28 and 32 components, fitted by the PCA baseline's own code,
as the reference rows.

Example (about 4 minutes on 1 thread of a 2-core AVX2 machine):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/universal_basis.py --db data/db \
        --out out/universal_basis --fit-texels 128
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

COMPONENTS = (8, 16, 28, 32, 64, 128, 256, 512, 1024, 2048)
"""Universal basis sizes M scored (those above the fit's rank are skipped)."""


def training_matrix(db: Path, fit_texels: int, seed: int, reference) -> tuple[np.ndarray, int]:
    """Preprocessed ABRDF rows ``(T, 3 n)`` of ``fit_texels`` seeded random texels of
    every training material of ``db`` (one sampling), and the count of materials."""
    from unibtf.formats import open as open_btf
    from unibtf.synth import load_database

    rows, count = [], 0
    for e in load_database(db):
        if e.get("split") != "train":
            continue
        btf = open_btf(e["path"])
        total = btf.height * btf.width
        rng = np.random.default_rng([seed, count])
        flat = np.sort(rng.choice(total, min(fit_texels, total), replace=False))
        v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
        rows.append(reference.forward(v).reshape(len(flat), -1).astype(np.float32))
        count += 1
    return np.concatenate(rows), count


def held_out_subsets(db: Path):
    """Per held-out material of ``db``: (its name, its Btf, Table 1's texels, the scored
    pairs), exactly as `unibtf evaluate` picks them (`unibtf.evaluate.report._eval_subset`)."""
    from unibtf.evaluate.report import (
        EvaluationConfig,
        _eval_subset,
        held_out_materials,
        open_material,
    )

    config = EvaluationConfig()
    for mi, path in enumerate(held_out_materials(db)):
        btf = open_material(path)
        yield (btf.name or Path(path).stem, btf, *_eval_subset(btf, config, mi))


def held_out_texels(db: Path, reference):
    """Per held-out material of ``db``: (name, its Table 1 texels' preprocessed ABRDFs
    ``(T, n, 3)`` float64, the scored pairs) (`held_out_subsets`)."""
    for name, btf, flat, pairs in held_out_subsets(db):
        v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
        yield name, reference.forward(v).astype(np.float64), pairs


def markdown_table(first: str, rows: dict[str, dict[str, float]], names: list[str]) -> str:
    """A Markdown table: one row per label of ``rows`` (material -> MSE), one column per
    material of ``names`` and their mean; ``first`` heads the label column."""
    lines = [f"| {first} | " + " | ".join(names) + " | **mean** |",
             "|---|" + "---:|" * (len(names) + 1)]
    for label, per in rows.items():
        vals = [per[n] for n in names]
        lines.append(f"| {label} | " + " | ".join(f"{x:.4g}" for x in vals) +
                     f" | **{np.mean(vals):.4g}** |")
    return "\n".join(lines)


def score(y_true: np.ndarray, y_hat: np.ndarray, pairs) -> float:
    """MSE x 1e4 over the scored pairs of ``(T, n, 3)`` arrays."""
    d = (y_hat - y_true) if pairs is None else (y_hat[:, pairs] - y_true[:, pairs])
    return float(np.mean(d.astype(np.float64) ** 2) * 1e4)


def main(argv=None) -> int:
    """Fit the universal basis, score the held-out materials, write the table."""
    from unibtf.baselines.pca import fit_pca
    from unibtf.evaluate.report import TABLE1_PREPROCESSING

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"), help="database folder")
    ap.add_argument("--out", type=Path, default=Path("out/universal_basis"))
    ap.add_argument("--fit-texels", type=int, default=128,
                    help="texels per training material in the universal fit (default 128)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--adapt", type=int, nargs="*", default=[], metavar="Q",
                    help="also rows of each M adapted to the material at Q coefficients")
    args = ap.parse_args(argv)
    ref = TABLE1_PREPROCESSING
    t0 = time.process_time()
    y_fit, n_materials = training_matrix(args.db, args.fit_texels, args.seed, ref)
    universal = fit_pca(y_fit, max(COMPONENTS))
    fit_s = time.process_time() - t0
    print(f"universal basis: {universal.components} components from {y_fit.shape[0]} texels "
          f"of {n_materials} materials, {fit_s:.0f} CPU s", flush=True)
    rows: dict[str, dict[str, float]] = {}
    names = []
    for name, y3, pairs in held_out_texels(args.db, ref):
        names.append(name)
        shape = y3.shape
        y = y3.reshape(len(y3), -1)
        coeffs = universal.project(y)
        for m in COMPONENTS:
            if m > universal.components:
                continue
            y_hat = universal.mean + coeffs[:, :m] @ universal.basis[:m]
            rows.setdefault(f"universal PCA, M = {m}", {})[name] = score(
                y.reshape(shape), y_hat.reshape(shape), pairs)
            for q in (q for q in args.adapt if q < m):
                # the material's own principal subspace of its M coefficients (the basis
                # is orthonormal: the decoded values' metric is the coefficients' own)
                c = coeffs[:, :m]
                mean = c.mean(0)
                vt = np.linalg.svd(c - mean, full_matrices=False)[2][:q]
                y_hat = universal.mean + (mean + (c - mean) @ vt.T @ vt) @ universal.basis[:m]
                rows.setdefault(f"universal PCA, M = {m}, adapted to {q}", {})[name] = score(
                    y.reshape(shape), y_hat.reshape(shape), pairs)
        own = fit_pca(y, 32)
        own_coeffs = own.project(y)
        for q in (28, 32):
            y_hat = own.mean + own_coeffs[:, :q] @ own.basis[:q]
            rows.setdefault(f"per-material PCA, q = {q}", {})[name] = score(
                y.reshape(shape), y_hat.reshape(shape), pairs)
        print(name, {k: round(v[name], 1) for k, v in rows.items()}, flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    table = markdown_table("basis", rows, names)
    print(table)
    (args.out / "universal_basis.md").write_text(table + "\n")
    (args.out / "universal_basis.json").write_text(json.dumps({
        "rows": rows, "materials": names, "fit_texels_per_material": args.fit_texels,
        "training_materials": n_materials, "fit_rows": int(y_fit.shape[0]),
        "fit_cpu_seconds": fit_s, "cpu_seconds": time.process_time() - t0,
        "machine": platform.processor() or platform.machine()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
