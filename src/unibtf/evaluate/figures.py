"""Figures of the evaluation: the Fig. 7 curve (PNG + CSV) and a Fig. 4-style sheet (PNG).

- Fig. 7: reconstruction error (MSE x 1e4, preprocessed, at all measured pairs) against
  the percentage of angular samples the encoder sees; mean and standard deviation over
  texels, one curve per held-out material.
- Comparison sheet: one row per material, ground truth beside each method at one
  (light, view) pair, each tile titled with its error at that pair. Images are linear
  RGB shown with one exposure per row (the ground truth's 99th percentile maps to 0.9)
  and the sRGB transfer curve.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import numpy as np

from ..atomic import atomic_output, atomic_write_text

__all__ = ["FIG7_COLUMNS", "write_fig7", "write_comparison_sheet", "display_rgb",
           "row_exposure"]

FIG7_COLUMNS = ["material", "percent", "pairs", "mse_x1e4_mean", "mse_x1e4_std", "texels",
                "latent_size"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def row_exposure(reference_rgb: np.ndarray) -> float:
    """Exposure that maps the reference image's 99th percentile to 0.9."""
    p = float(np.percentile(np.asarray(reference_rgb, np.float32), 99.0))
    return 0.9 / p if p > 0 else 1.0


def display_rgb(rgb: np.ndarray, exposure: float) -> np.ndarray:
    """Linear RGB ``(H, W, 3)`` -> display sRGB in [0, 1]."""
    x = np.clip(np.asarray(rgb, np.float64) * exposure, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def write_fig7(out_dir: str | os.PathLike, records: list[dict]) -> tuple[Path, Path]:
    """Write ``fig7.csv`` and ``fig7.png`` into ``out_dir`` from Fig. 7 records."""
    out = Path(out_dir)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIG7_COLUMNS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow(r)
    csv_path = out / "fig7.csv"
    atomic_write_text(csv_path, buf.getvalue())

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    materials = list(dict.fromkeys(r["material"] for r in records))
    for m in materials:
        rs = sorted((r for r in records if r["material"] == m), key=lambda r: r["percent"])
        x = np.array([r["percent"] for r in rs])
        mu = np.array([r["mse_x1e4_mean"] for r in rs])
        sd = np.array([r["mse_x1e4_std"] for r in rs])
        line, = ax.plot(x, mu, marker="o", ms=3, label=m)
        ax.fill_between(x, np.maximum(mu - sd, 1e-3), mu + sd, color=line.get_color(), alpha=0.12)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([1, 5, 10, 20, 50, 100])
    ax.set_xticklabels(["1", "5", "10", "20", "50", "100"])
    ax.set_xlabel("angular samples given to the encoder (%)")
    ax.set_ylabel("MSE x 1e4 (preprocessed), mean ± std over texels")
    k = records[0].get("latent_size") if records else "?"
    ax.set_title(f"Reconstruction error vs. angular samples (universal, k = {k})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    png = out / "fig7.png"
    with atomic_output(png) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return png, csv_path


def write_comparison_sheet(path: str | os.PathLike, rows: list[dict], caption: str = "") -> Path:
    """Fig. 4-style sheet. ``rows``: one per material, each
    ``{"material": str, "tiles": [{"title": str, "rgb": (H, W, 3), "error": str}, ...]}``,
    the first tile being the ground truth (it sets the row's exposure)."""
    plt = _pyplot()
    ncols = max(len(r["tiles"]) for r in rows)
    fig, axes = plt.subplots(len(rows), ncols, figsize=(2.1 * ncols, 2.3 * len(rows) + 0.5),
                             dpi=110, squeeze=False)
    for i, row in enumerate(rows):
        exposure = row_exposure(row["tiles"][0]["rgb"])
        for j in range(ncols):
            ax = axes[i, j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(row["tiles"]):
                ax.axis("off")
                continue
            t = row["tiles"][j]
            ax.imshow(display_rgb(t["rgb"], exposure), interpolation="nearest")
            title = t["title"] if i == 0 else ""
            ax.set_title(title, fontsize=7)
            ax.set_xlabel(t.get("error", ""), fontsize=6)
            if j == 0:
                ax.set_ylabel(row["material"], fontsize=8)
    if caption:
        fig.suptitle(caption, fontsize=7)
    fig.tight_layout()
    path = Path(path)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
