r"""Where the feature span misses a held-out material: its residual by direction.

Each texel of a held-out material of ``--db`` fitted by least squares in the span of the
basis MLP's last L hidden layers (L = 1: the span `unibtf.adapt` fits in; the features of
`adapt_probes.span_features`), at every measured pair, beside the material's own PCA at
``--pca`` components; the squared residual (the codec's preprocessed space, MSE x 1e4)
binned by light elevation, view elevation and the half vector's azimuth (modulo 180
degrees, for half vectors more than 15 degrees off the normal: where an anisotropic
material's lobes turn with the texel's tangent). Session 12 (docs/accuracy.md) used it to
ask whether fabric12, whose leading principal directions the span misses most, misses
them at grazing angles, in the highlight, or along one azimuth.

Example (1 thread of a 2-core AVX2 machine, about 2 minutes per material):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/span_residual_by_angle.py \
        --model src/unibtf/weights/cpu_k256.safetensors --materials fabric12 stone12
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from adapt_probes import span_features
from universal_basis import held_out_subsets


def residual_bins(codec, btf, layers: tuple[int, ...], pca: int) -> dict:
    """{bin label: {span or PCA label: MSE x 1e4}} for one material (module docstring)."""
    from unibtf.baselines.pca import fit_pca
    from unibtf.evaluate.methods import stereo_pairs

    ls, vs = stereo_pairs(btf.sampling, None)
    texels = btf.height * btf.width
    v = np.clip(np.asarray(btf.read_flat(np.arange(texels)), np.float32), 0.0, None)
    y = codec.preprocess(v.astype(np.float64))  # [T, n, 3]
    per_pair: dict[str, np.ndarray] = {}
    for n_layers in layers:
        phi = span_features(codec.decoder, ls, vs, n_layers)
        coef = np.linalg.lstsq(phi, y.transpose(1, 0, 2).reshape(len(phi), -1), rcond=None)[0]
        fit = (phi @ coef).reshape(len(phi), texels, 3).transpose(1, 0, 2)
        per_pair[f"span of {n_layers} layer(s)"] = ((fit - y) ** 2).mean((0, 2))
    flat = y.reshape(texels, -1)
    model = fit_pca(flat, pca, gram_dtype=np.float64)
    rec = model.reconstruct(model.project(flat)).reshape(y.shape)
    per_pair[f"PCA-{pca}"] = ((rec - y) ** 2).mean((0, 2))
    light, view = btf.sampling.light, btf.sampling.view
    half = light + view
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    theta_l = np.round(np.degrees(np.arccos(np.clip(light[:, 2], -1.0, 1.0))))
    theta_v = np.round(np.degrees(np.arccos(np.clip(view[:, 2], -1.0, 1.0))))
    theta_h = np.degrees(np.arccos(np.clip(half[:, 2], -1.0, 1.0)))
    azimuth_h = np.degrees(np.arctan2(half[:, 1], half[:, 0])) % 180.0
    masks = {"all pairs": np.ones(len(light), bool)}
    for t in np.unique(theta_l):
        masks[f"light at {t:.0f} deg"] = theta_l == t
    for t in np.unique(theta_v):
        masks[f"view at {t:.0f} deg"] = theta_v == t
    for a in range(0, 180, 30):
        masks[f"half-vector azimuth {a}-{a + 30} deg"] = \
            (azimuth_h >= a) & (azimuth_h < a + 30) & (theta_h > 15.0)
    return {label: {name: float(err[mask].mean()) * 1e4 for name, err in per_pair.items()}
            for label, mask in masks.items() if mask.any()}


def main(argv=None) -> int:
    """Bin each chosen material's span residual; print and write the tables."""
    from unibtf.model.codec import load_codec

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", type=Path, default=Path("data/db"), help="database folder")
    ap.add_argument("--model", default=None, help="basis codec (default: the shipped k = 256)")
    ap.add_argument("--materials", nargs="+", default=None,
                    help="held-out material names (default: all)")
    ap.add_argument("--span-layers", type=int, nargs="+", default=[1, 3], metavar="L")
    ap.add_argument("--pca", type=int, default=32, help="components of the per-material PCA")
    ap.add_argument("--out", type=Path, default=Path("out/span_residual_by_angle"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    codec = load_codec(a.model, 256)
    result = {}
    for _, btf, _, _ in held_out_subsets(a.db):  # the Btf alone: every texel and pair
        if a.materials and btf.name not in a.materials:
            continue
        bins = residual_bins(codec, btf, tuple(a.span_layers), a.pca)
        names = list(next(iter(bins.values())))
        lines = [f"{btf.name}", "| pairs | " + " | ".join(names) + " |",
                 "|---|" + "---:|" * len(names)]
        lines += [f"| {label} | " + " | ".join(f"{row[n]:.1f}" for n in names) + " |"
                  for label, row in bins.items()]
        print("\n".join(lines) + "\n", flush=True)
        result[btf.name] = bins
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "bins.json").write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
