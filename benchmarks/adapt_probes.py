r"""Five probes of the material-adapted codec (`unibtf.adapt`, ``encode --adapt``; issue 18).

``adapted``: the adapted codec's error per held-out material at each ``--adapt`` q, fitted
at every measured pair: how a span-trained candidate (``--model RUN/model.safetensors``)
is compared with the shipped one before it ships (docs/accuracy.md, "Session 16").

``pairs``: the adapted codec encoded from a random fraction of the pairs (the metric, the
fit and the latents all from that subset, `unibtf.adapt.adapt_material` with ``pairs``),
scored at Table 1's pairs: the paper's Fig. 7 question for the adapted codec.

``features``: the bound of the adapted codec's feature-span fit, without its ridge and
without the universal encoder's start: each texel's ABRDF fitted by least squares in the
last hidden layer's span per channel (hidden + 1 functions), the material's principal
subspace there (metric: the decoded values at every measured pair), the rank-q
reconstruction scored. It measured the gain that made `unibtf.adapt` fit in the feature
span rather than in the span of the M universal coefficients (session 10: 220 vs 236 at
q = 32 from the shipped k = 128). ``--span-layers L``: the same bound in the span of the last L
hidden layers concatenated (the span an output layer reading them all would have; session
12), beside per-material PCA at 28 and 32 components.

``directions``: where the adapted codec's error sits among a material's directions: 256
seeded texels of each held-out material decoded at every measured pair, the error by light
and by view elevation and by the angle of a pair to the nearest light and view of
``--reference`` (default rings81, the sampling the span was once trained at only;
docs/accuracy.md, "Session 15").

``formats``: the adapted latents stored in every latent format of the material package
(`unibtf.export.latent_formats`: float32, float16, uint8, uint4, bc7) and decoded back.

Scored as README Table 1 (`unibtf evaluate --metric table1`): every texel of each
held-out material of ``--db`` at its seeded 1,024 pairs.

Examples (1 thread of a 2-core AVX2 machine, 2-4 minutes each):
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py adapted --db data/pt \
        --model runs/span_k256_ptmix/model.safetensors --adapt 32
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py pairs --latent-size 128 --adapt 32
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py pairs --latent-size 256 \
        --adapt 32 --adapt-layers 2 --out out/adapt_probes/layers2
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py features --latent-size 128 \
        --adapt 16 32
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py features --latent-size 256 \
        --adapt 32 64 2307 --span-layers 1 2 3
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py formats --latent-size 256 \
        --adapt 32
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/adapt_probes.py directions --db data/dome \
        --latent-size 256 --adapt 32
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

FRACTIONS = (0.01, 0.05, 0.1, 0.2, 1.0)
"""Fractions of the pairs the ``pairs`` probe encodes from."""


def materials(db: Path):
    """(Btf, Table 1's texels, its pairs, their values in Table 1's space) per held-out
    material of ``db``, as `unibtf evaluate` picks them."""
    from unibtf.evaluate.report import TABLE1_PREPROCESSING, _ground_truth
    from universal_basis import held_out_subsets

    for _, btf, flat, pairs in held_out_subsets(db):
        yield btf, flat, pairs, _ground_truth(btf, flat, pairs, TABLE1_PREPROCESSING)[1]


def _adapted_error(codec, btf, q: int, flat, ls, vs, y_true, pairs=None,
                   reads_layers: int = 1) -> float:
    """MSE x 1e4 at Table 1's texels ``flat`` and pairs (``ls``, ``vs``; ``y_true``) of
    ``codec`` adapted to ``btf`` at q (its output layer reading the last ``reads_layers``
    hidden layers), fitted at ``pairs`` (default every measured pair)."""
    from unibtf.adapt import adapt_material
    from unibtf.encode import decode_at_pairs

    adapted, latents, _ = adapt_material(codec, btf, q, pairs=pairs, reads_layers=reads_layers)
    z = torch.from_numpy(latents.reshape(-1, q)[flat])
    y = decode_at_pairs(adapted.decoder, z, ls, vs).numpy().astype(np.float64)
    return float(np.mean((y - y_true) ** 2) * 1e4)


def probe_adapted(codec, db: Path, qs: list[int], reads_layers: int = 1) -> dict:
    """The adapted codec's error per material at each q of ``qs`` (every measured pair
    fitted): how a span-trained candidate is compared before it ships."""
    from unibtf.evaluate.methods import stereo_pairs

    rows: dict[str, dict[str, float]] = {}
    for btf, flat, pairs, y_true in materials(db):
        ls, vs = stereo_pairs(btf.sampling, pairs)
        for q in qs:
            rows.setdefault(f"adapted to {q}", {})[btf.name] = _adapted_error(
                codec, btf, q, flat, ls, vs, y_true, reads_layers=reads_layers)
        print(btf.name, {k: round(v[btf.name], 2) for k, v in rows.items()}, flush=True)
    return rows


def probe_pairs(codec, db: Path, q: int, reads_layers: int = 1) -> dict:
    """The adapted codec's error per material and fraction of pairs encoded from."""
    from unibtf.evaluate.methods import stereo_pairs

    rows: dict[str, dict[str, float]] = {}
    for btf, flat, pairs, y_true in materials(db):
        ls, vs = stereo_pairs(btf.sampling, pairs)
        for frac in FRACTIONS:
            idx = None if frac == 1.0 else btf.sampling.random_subset_indices(fraction=frac, rng=0)
            rows.setdefault(f"{100 * frac:g} % of the pairs", {})[btf.name] = _adapted_error(
                codec, btf, q, flat, ls, vs, y_true, idx, reads_layers)
        print(btf.name, {k: round(v[btf.name], 1) for k, v in rows.items()}, flush=True)
    return rows


def probe_formats(codec, db: Path, q: int) -> dict:
    """The adapted codec's error per material and latent storage format."""
    from unibtf.adapt import adapt_material
    from unibtf.encode import decode_at_pairs
    from unibtf.evaluate.methods import stereo_pairs
    from unibtf.export.latent_formats import LATENT_FORMATS, decode_latents, encode_latents

    rows: dict[str, dict[str, float]] = {}
    for btf, flat, pairs, y_true in materials(db):
        ls, vs = stereo_pairs(btf.sampling, pairs)
        adapted, latents, _ = adapt_material(codec, btf, q)
        for name in LATENT_FORMATS:
            data, meta = encode_latents(latents, name)
            back = decode_latents(data, meta).reshape(-1, q)[flat].astype(np.float32)
            y = decode_at_pairs(adapted.decoder, torch.from_numpy(back), ls, vs).numpy()
            rows.setdefault(name, {})[btf.name] = \
                float(np.mean((y.astype(np.float64) - y_true) ** 2) * 1e4)
        print(btf.name, {k: round(v[btf.name], 1) for k, v in rows.items()}, flush=True)
    return rows


def span_features(dec, ls: torch.Tensor, vs: torch.Tensor, layers: int) -> np.ndarray:
    """[n, layers x H + 1] float64: the basis MLP's last ``layers`` hidden layers (after
    their ReLU) at the pairs, concatenated, and 1 (``layers`` = 1: the adapted codec's
    span, `unibtf.adapt`)."""
    from dense_span_training import LastLayers
    from unibtf.model.decoder import direction_features

    with torch.no_grad():
        feats = direction_features(ls, vs, dec.direction_encoding, dec.direction_frequencies)
        phi = LastLayers(dec.net, layers)(feats).double()
    return torch.cat([phi, torch.ones(len(ls), 1, dtype=torch.float64)], 1).numpy()


def probe_features(codec, db: Path, qs: list[int], span_layers: tuple[int, ...] = (1,)) -> dict:
    """The rank-q bound in the span of the decoder's last hidden layer(s), per material,
    q and span (``span_layers``: how many of the last hidden layers span it), beside
    per-material PCA at 28 and 32 components fitted in the codec's space."""
    from unibtf.baselines.pca import fit_pca
    from unibtf.evaluate.methods import stereo_pairs
    from unibtf.evaluate.report import TABLE1_PREPROCESSING as ref

    dec = codec.decoder
    rows: dict[str, dict[str, float]] = {}

    def score(btf, flat, pairs, y_true, yh, key):
        yt = ref.forward(np.clip(codec.postprocess(yh[flat][:, pairs]), 0.0, None))
        rows.setdefault(key, {})[btf.name] = float(np.mean((yt - y_true) ** 2) * 1e4)

    for btf, flat, pairs, y_true in materials(db):
        ls, vs = stereo_pairs(btf.sampling, None)
        texels = btf.height * btf.width
        v = np.clip(np.asarray(btf.read_flat(np.arange(texels)), np.float32), 0.0, None)
        y = codec.preprocess(v.astype(np.float64))  # [T, n, 3], the codec's space
        flat_y = y.reshape(texels, -1)
        for q in (28, 32):
            pca = fit_pca(flat_y, q, gram_dtype=np.float64)
            yh = pca.reconstruct(pca.project(flat_y)).reshape(y.shape)
            score(btf, flat, pairs, y_true, yh, f"per-material PCA, {q}")
        for layers in span_layers:
            phi = span_features(dec, ls, vs, layers)  # [n, F]
            gram = phi.T @ phi / len(phi)
            gram += 1e-7 * np.trace(gram) / len(gram) * np.eye(len(gram))  # dead units
            chol = np.linalg.cholesky(gram)
            coef = np.stack([np.linalg.solve(gram, phi.T @ y[:, :, c].T / len(phi)).T
                             for c in range(3)], 1)  # [T, 3, F]
            u = np.einsum("tch,hk->tck", coef, chol).reshape(texels, -1)  # metric coords
            mean = u.mean(0)
            vt = np.linalg.svd(u - mean, full_matrices=False)[2]
            span = "feature span" if layers == 1 else f"last {layers} hidden layers' span"
            for q in qs:
                q = min(q, u.shape[1])
                uh = (mean + (u - mean) @ vt[:q].T @ vt[:q]).reshape(texels, 3, -1)
                ch = np.linalg.solve(chol.T, uh.transpose(2, 0, 1).reshape(len(gram), -1))
                yh = np.einsum("htc,nh->tnc", ch.reshape(len(gram), texels, 3), phi)
                score(btf, flat, pairs, y_true, yh, f"{span}, rank {q}")
        print(btf.name, {k: round(r[btf.name], 1) for k, r in rows.items()}, flush=True)
    return rows


ELEVATION_BINS = (0, 15, 30, 45, 60, 70, 90)
"""Degrees from the normal, the ``directions`` probe's elevation bins."""
NEAREST_BINS = (0, 0.5, 3, 6, 10, 90)
"""Degrees to the nearest reference light / view (the larger of the two)."""


def probe_directions(codec, db: Path, q: int, reference: str = "rings81") -> dict:
    """The adapted codec's error (Table 1's space) per held-out material by light and view
    elevation and by a pair's angle to the nearest pair of the ``reference`` sampling."""
    from unibtf.adapt import adapt_material
    from unibtf.encode import decode_at_pairs
    from unibtf.evaluate.methods import stereo_pairs
    from unibtf.evaluate.report import TABLE1_PREPROCESSING as ref
    from unibtf.sampling import Sampling
    from universal_basis import held_out_subsets

    other = Sampling.by_name(reference)
    rows: dict[str, dict[str, float]] = {}

    def nearest(dirs, ref_dirs):
        cos = np.clip(dirs @ np.unique(ref_dirs, axis=0).T, -1.0, 1.0)
        return np.degrees(np.arccos(cos.max(1)))

    for _, btf, _, _ in held_out_subsets(db):
        adapted, latents, _ = adapt_material(codec, btf, q)
        texels = btf.height * btf.width
        flat = np.sort(np.random.default_rng(0).choice(texels, min(256, texels), replace=False))
        ls, vs = stereo_pairs(btf.sampling, None)
        z = torch.from_numpy(latents.reshape(-1, q)[flat])
        y = decode_at_pairs(adapted.decoder, z, ls, vs).numpy().astype(np.float64)
        yh = ref.forward(np.clip(codec.postprocess(y), 0.0, None))
        yt = ref.forward(np.clip(np.asarray(btf.read_flat(flat), np.float64), 0.0, None))
        err = ((yh - yt) ** 2).mean((0, 2)) * 1e4  # per pair
        s = btf.sampling
        groups = {"light": np.degrees(np.arccos(np.clip(s.light[:, 2], -1, 1))),
                  "view": np.degrees(np.arccos(np.clip(s.view[:, 2], -1, 1)))}
        near = np.maximum(nearest(s.light, other.light), nearest(s.view, other.view))
        rows.setdefault("all pairs", {})[btf.name] = float(err.mean())
        for label, theta in groups.items():
            for a, b in zip(ELEVATION_BINS, ELEVATION_BINS[1:]):
                m = (theta >= a) & (theta < b)
                if m.any():
                    rows.setdefault(f"{label} elevation {a}-{b} deg", {})[btf.name] = \
                        float(err[m].mean())
        for a, b in zip(NEAREST_BINS, NEAREST_BINS[1:]):
            m = (near >= a) & (near < b)
            if m.any():
                rows.setdefault(f"{a}-{b} deg from a {reference} pair", {})[btf.name] = \
                    float(err[m].mean())
        print(btf.name, round(rows["all pairs"][btf.name], 2), flush=True)
    return rows


def write_probe(out: Path, probe: str, rows: dict, record: dict) -> None:
    """Print a probe's table and write it to ``out``/PROBE.md and .json (with ``record``)."""
    from universal_basis import markdown_table

    table = markdown_table(probe, rows, list(next(iter(rows.values()))))
    print(table)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{probe}.md").write_text(table + "\n")
    (out / f"{probe}.json").write_text(json.dumps({"rows": rows, **record}, indent=1) + "\n")


def main(argv=None) -> int:
    """Run one probe, print and write its table."""
    from unibtf.model.codec import load_codec

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("probe", choices=["adapted", "pairs", "features", "formats", "directions"])
    ap.add_argument("--db", type=Path, default=Path("data/db"), help="database folder")
    ap.add_argument("--model", default=None, help="universal codec (default: the shipped one "
                                                  "of --latent-size)")
    ap.add_argument("--latent-size", type=int, default=128)
    ap.add_argument("--adapt", type=int, nargs="+", default=[32], metavar="Q")
    ap.add_argument("--span-layers", type=int, nargs="+", default=[1], metavar="L",
                    help="features: spans of the last L hidden layers, concatenated (1: the "
                         "adapted codec's own span)")
    ap.add_argument("--adapt-layers", type=int, default=1, metavar="N",
                    help="adapted, pairs: the hidden layers the adapted output layer reads "
                         "(encode --adapt-layers)")
    ap.add_argument("--reference", default="rings81",
                    help="directions: the sampling whose nearest pair each pair is binned by")
    ap.add_argument("--out", type=Path, default=Path("out/adapt_probes"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    codec = load_codec(args.model, args.latent_size)
    if args.probe == "adapted":
        rows = probe_adapted(codec, args.db, args.adapt, args.adapt_layers)
    elif args.probe == "pairs":
        rows = probe_pairs(codec, args.db, args.adapt[0], args.adapt_layers)
    elif args.probe == "directions":
        rows = probe_directions(codec, args.db, args.adapt[0], args.reference)
    elif args.probe == "formats":
        rows = probe_formats(codec, args.db, args.adapt[0])
    else:
        rows = probe_features(codec, args.db, args.adapt, tuple(args.span_layers))
    write_probe(args.out, args.probe, rows, {
        "model": str(getattr(codec, "source_path", args.model)), "adapt": args.adapt,
        "adapt_layers": args.adapt_layers})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
