"""Table 1 of the paper on our data: markdown (two tables: MSE x 1e4 and PSNR) and CSV.

Input: a list of result records, one per (method row, material), as `evaluate.report`
produces them: ``method``, ``family``, ``latent_size``, ``components``, ``material``,
``mse_x1e4``, ``psnr_db`` (None where a PCA budget cannot hold even the mean), ...
Rows keep the order in which methods first appear; columns are the materials in the
given order, then the mean over materials.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

from ..atomic import atomic_write_text

__all__ = ["CSV_COLUMNS", "table_markdown", "table_csv", "write_tables", "row_labels"]

CSV_COLUMNS = ["method", "family", "latent_size", "components", "floats_per_texel", "material",
               "mse_x1e4", "psnr_db", "psnr_peak", "eval_texels", "eval_pairs", "seconds"]

_METRICS = {"mse_x1e4": "MSE x 10^4 (preprocessed, at the measured pairs; lower is better)",
            "psnr_db": "linear-RGB PSNR in dB (peak = the material's 99.9th percentile; higher "
                       "is better)"}


def row_labels(results: list[dict]) -> list[str]:
    """The methods of ``results`` in first-seen order (the table's rows)."""
    seen: dict[str, None] = {}
    for r in results:
        seen.setdefault(r["method"], None)
    return list(seen)


def _fmt(v, metric: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if metric == "psnr_db":
        return "inf" if math.isinf(v) else f"{v:.2f}"
    if v >= 100:
        return f"{v:.0f}"
    if v >= 10:
        return f"{v:.1f}"
    return f"{v:.2f}"


def table_markdown(results: list[dict], materials: list[str], metric: str = "mse_x1e4") -> str:
    """One markdown table: a row per method, a column per material, then the mean."""
    by = {(r["method"], r["material"]): r for r in results}
    lines = ["| Method | floats / texel | " + " | ".join(materials) + " | mean |",
             "|---|---:|" + "---:|" * (len(materials) + 1)]
    for label in row_labels(results):
        cells, vals = [], []
        fpt = ""
        for m in materials:
            r = by.get((label, m))
            v = None if r is None else r.get(metric)
            if r is not None:
                fpt = f"{r['floats_per_texel']:g}"
            cells.append(_fmt(v, metric))
            vals.append(v)
        ok = [v for v in vals if v is not None]
        mean = sum(ok) / len(ok) if ok and len(ok) == len(vals) else None
        lines.append(f"| {label} | {fpt} | " + " | ".join(cells) + f" | {_fmt(mean, metric)} |")
    return "\n".join(lines) + "\n"


def table_csv(results: list[dict]) -> str:
    """``results`` as CSV text with the `CSV_COLUMNS`."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in results:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_COLUMNS})
    return buf.getvalue()


def write_tables(out_dir: str | os.PathLike, results: list[dict], materials: list[str],
                 caption: str = "") -> tuple[Path, Path]:
    """Write ``table1.md`` (both metrics) and ``table1.csv`` into ``out_dir``; atomic."""
    out = Path(out_dir)
    parts = []
    if caption:
        parts.append(caption.strip() + "\n")
    for metric, title in _METRICS.items():
        parts.append(f"**{title}**\n\n" + table_markdown(results, materials, metric))
    if any(r.get("mse_x1e4") is None for r in results):
        parts.append("n/a: PCA at total storage cannot hold even the mean ABRDF of the "
                     "material within H x W x k floats.\n")
    md = out / "table1.md"
    csv_path = out / "table1.csv"
    atomic_write_text(md, "\n".join(parts))
    atomic_write_text(csv_path, table_csv(results))
    return md, csv_path
