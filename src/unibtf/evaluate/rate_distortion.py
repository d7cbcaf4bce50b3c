"""Rate-distortion of the codecs a user can store a BTF with.

``unibtf evaluate --rate-distortion`` measures error against bits per texel for

- the universal model at each latent size k in every latent storage format
  (`unibtf.export.latent_formats`: float32, float16, uint8, uint4, bc7);
- per-material PCA (`unibtf.baselines.pca`) with q components, its coefficient maps
  stored as float16 or uint8 (the same per-channel affine 8-bit format as the latents);
- a DFMF factorisation as Bonn stores it: our UBO2014 writer (`unibtf.write_dfmf`: an
  SVD per RGB channel, half floats), read back by our reader, at several component
  counts (`BONN_DFMF_COMPONENTS` marked; the randomized SVD with 2 power iterations that
  the writer uses for a full-size scan: within 1 % of the exact SVD's error on a held-out
  32 x 32 material, 5x faster).

Bits per texel: ``bits_per_texel`` is what grows with the texel count (latents, PCA
coefficients, DFMF's SxV rows); ``side_bits_per_texel_400`` is what a material stores once
(the universal decoder's float32 weights as a package ships them, PCA's float16 basis and
mean, DFMF's U, S and header), amortised over a 400 x 400 material as a real scan has;
the plot's axis is their sum, ``total_bits_per_texel_400``. Errors: MSE x 10^4 on the
universal model's preprocessed values (or Table 1's fixed ones: ``metric = "table1"``)
and linear-RGB PSNR (peak: the material's 99.9th percentile), the metrics of
`unibtf.evaluate.metrics`, on a seeded subset of texels and pairs of each material;
``material = "mean"`` rows average the materials.

Writes rate_distortion.csv, rate_distortion.png and rate_distortion.json (the run's
settings and seconds) in the output folder.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..errors import UnibtfError
from ..export.latent_formats import LATENT_FORMATS, decode_latents, encode_latents
from .metrics import mse_x1e4, psnr_db, psnr_peak

__all__ = ["RateDistortionConfig", "rate_distortion", "run_rate_distortion_command",
           "summary_table",
           "BONN_DFMF_COMPONENTS", "CSV_COLUMNS", "REFERENCE_TEXELS"]

REFERENCE_TEXELS = 400 * 400
"""Texels over which a material's one-off storage is amortised (a full measured scan)."""
BONN_DFMF_COMPONENTS = 32
"""Components per channel of a Bonn-style DFMF file (our writer's and converter's default,
docs/formats.md); marked in the plot."""
CSV_COLUMNS = ("method", "format", "size", "material", "bits_per_texel",
               "side_bits_per_texel_400", "total_bits_per_texel_400", "mse_x1e4", "psnr_db")


@dataclass
class RateDistortionConfig:
    """What to measure (every field has the default the CLI uses)."""

    latent_sizes: tuple = (8, 16, 32, 64, 128)
    formats: tuple = tuple(LATENT_FORMATS)
    pca_components: tuple = (4, 8, 16, 32, 64)
    """PCA component counts (empty: no PCA rows)."""
    pca_formats: tuple = ("float16", "uint8")
    dfmf_components: tuple = (4, 8, 16, 32, 64)
    """DFMF component counts per channel (empty: no DFMF rows)."""
    eval_pairs: int = 128
    """Seeded random pairs scored per material (0: all)."""
    max_texels: int = 1024
    """Texels scored per material at most (a seeded subset of a larger one)."""
    pca_fit_texels: int = 4096
    seed: int = 0
    metric: str = "model"
    """The preprocessing the MSE is measured in: ``"model"`` (the codec of the median k's
    own) or ``"table1"`` (`unibtf.evaluate.report.TABLE1_PREPROCESSING`, fixed, comparable
    across weights)."""
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- scoring
class _Scorer:
    """Ground truth of one material at its scored texels and pairs, and the two metrics."""

    def __init__(self, btf, reference, config: RateDistortionConfig, salt: int):
        rng = np.random.default_rng([config.seed, salt])
        total, n = btf.height * btf.width, len(btf.sampling)
        self.flat = np.arange(total) if total <= config.max_texels else np.sort(
            rng.choice(total, config.max_texels, replace=False))
        self.pairs = np.arange(n) if not config.eval_pairs or config.eval_pairs >= n else \
            np.sort(rng.choice(n, config.eval_pairs, replace=False))
        v = np.clip(np.asarray(btf.read_flat(self.flat), np.float32), 0.0, None)[:, self.pairs]
        self.reference = reference
        self.lin = v
        self.pre = reference.forward(v).astype(np.float32)
        self.peak = psnr_peak(v)

    def score(self, pre=None, lin=None) -> tuple[float, float]:
        """(MSE x 1e4 preprocessed, linear PSNR) of a prediction given in either space."""
        if pre is None:
            pre = self.reference.forward(np.clip(lin, 0.0, None))
        if lin is None:
            lin = self.reference.inverse(pre)
        d = np.asarray(lin, np.float64) - self.lin
        return mse_x1e4(pre, self.pre), psnr_db(float(np.mean(d * d)), self.peak)


def _row(method, fmt, size, material, bits, side, mse, psnr) -> dict:
    return {"method": method, "format": fmt, "size": int(size), "material": material,
            "bits_per_texel": float(bits), "side_bits_per_texel_400": float(side),
            "total_bits_per_texel_400": float(bits + side), "mse_x1e4": float(mse),
            "psnr_db": float(psnr)}


def _universal_rows(btf, name, codecs, scorer, config) -> list[dict]:
    from ..encode import decode_at_pairs, encode_btf
    from .methods import same_preprocessing, stereo_pairs

    h, w = btf.height, btf.width
    ls, vs = stereo_pairs(btf.sampling, scorer.pairs)
    rows = []
    for k in config.latent_sizes:
        codec = codecs[k]
        side = 32 * sum(p.numel() for p in codec.decoder.parameters()) / REFERENCE_TEXELS
        lat = encode_btf(codec, btf)  # (H, W, k)
        same = same_preprocessing(codec.preprocessing, scorer.reference)
        for fmt in config.formats:
            data, meta = encode_latents(lat, fmt)
            z = decode_latents(data, meta).reshape(h * w, k)[scorer.flat]
            with torch.no_grad():
                y = decode_at_pairs(codec.decoder, torch.from_numpy(z), ls, vs).numpy()
            mse, psnr = (scorer.score(pre=y) if same
                         else scorer.score(lin=codec.preprocessing.inverse(y)))
            rows.append(_row("universal", fmt, k, name, 8 * meta["bytes"] / (h * w), side,
                             mse, psnr))
    return rows


def _pca_rows(btf, name, scorer, config) -> list[dict]:
    from .methods import MaterialPca

    h, w = btf.height, btf.width
    pca = MaterialPca(btf, scorer.reference, max(config.pca_components), config.pca_fit_texels,
                      config.seed)
    m = pca.model
    cols = (scorer.pairs[:, None] * 3 + np.arange(3)[None]).reshape(-1)
    rows = []
    for q in config.pca_components:
        q = min(q, m.components)
        side = 16 * (q * m.mean.size + m.mean.size) / REFERENCE_TEXELS  # float16 basis + mean
        maps = pca.coeffs[:, :q].reshape(h, w, q).astype(np.float32)
        for fmt in config.pca_formats:
            data, meta = encode_latents(maps, fmt)
            c = decode_latents(data, meta).reshape(h * w, q)[scorer.flat].astype(np.float64)
            y = (m.mean[cols] + c @ m.basis[:q][:, cols]).reshape(len(scorer.flat), -1, 3)
            mse, psnr = scorer.score(pre=y.astype(np.float32))
            rows.append(_row("pca", fmt, q, name, 8 * meta["bytes"] / (h * w), side, mse, psnr))
    return rows


def _dfmf_rows(btf, name, scorer, config, workdir: Path) -> list[dict]:
    from ..formats import open as open_btf
    from ..formats.dfmf_writer import write_dfmf

    h, w = btf.height, btf.width
    rows = []
    for nc in config.dfmf_components:
        path = write_dfmf(workdir / f"{name}_{nc}.btf", btf, ncomp=nc, scalar=2,
                          method="randomized", seed=config.seed)
        per_texel = 3 * nc * 2  # SxV: one half float per component, channel and texel
        side = 8 * (path.stat().st_size - h * w * per_texel) / REFERENCE_TEXELS
        lin = np.asarray(open_btf(path).read_flat(scorer.flat), np.float32)[:, scorer.pairs]
        mse, psnr = scorer.score(lin=lin)
        rows.append(_row("dfmf", "half", nc, name, 8 * per_texel, side, mse, psnr))
        path.unlink()
    return rows


def _means(rows: list[dict]) -> list[dict]:
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["method"], r["format"], r["size"]), []).append(r)
    out = []
    for (method, fmt, size), rs in groups.items():
        psnrs = [r["psnr_db"] for r in rs]
        out.append(_row(method, fmt, size, "mean", np.mean([r["bits_per_texel"] for r in rs]),
                        np.mean([r["side_bits_per_texel_400"] for r in rs]),
                        np.mean([r["mse_x1e4"] for r in rs]),
                        np.mean(psnrs) if all(math.isfinite(p) for p in psnrs) else math.inf))
    return out


# ----------------------------------------------------------------------------- outputs
def _write_csv(path: Path, rows: list[dict]) -> None:
    from ..atomic import atomic_write_text

    lines = [",".join(CSV_COLUMNS)]
    for r in rows:
        lines.append(",".join(f"{r[c]:.6g}" if isinstance(r[c], float) else str(r[c])
                              for c in CSV_COLUMNS))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _write_plot(path: Path, means: list[dict], title: str) -> None:
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_output

    fig, ax = plt.subplots(figsize=(8, 5.5))
    series: dict = {}
    for r in means:
        series.setdefault((r["method"], r["format"]), []).append(r)
    styles = {"universal": "-o", "pca": "--s", "dfmf": ":^"}
    for (method, fmt), rs in sorted(series.items()):
        rs.sort(key=lambda r: r["total_bits_per_texel_400"])
        x = [r["total_bits_per_texel_400"] for r in rs]
        y = [r["mse_x1e4"] for r in rs]
        label = {"universal": f"universal, {fmt} latents (k = "
                              f"{', '.join(str(r['size']) for r in rs)})",
                 "pca": f"PCA per material, {fmt} coefficients",
                 "dfmf": "DFMF (UBO2014, half floats)"}[method]
        ax.plot(x, y, styles[method], label=label, markersize=4)
        for r in rs:
            if method == "dfmf" and r["size"] == BONN_DFMF_COMPONENTS:
                ax.annotate(f"{BONN_DFMF_COMPONENTS} comp.", (r["total_bits_per_texel_400"],
                            r["mse_x1e4"]), textcoords="offset points", xytext=(4, 4), fontsize=7)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("bits per texel (incl. per-material storage at 400 x 400 texels)")
    ax.set_ylabel("MSE x 1e4 (preprocessed), mean over materials")
    ax.set_title(textwrap.fill(title, 110), fontsize=9)  # long material lists wrap
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def rate_distortion(materials: Sequence, codecs: dict, out_dir: str | os.PathLike,
                    config: RateDistortionConfig | None = None,
                    log: Callable[[str], None] = print) -> dict:
    """Measure every row of the module docstring on ``materials`` (BTFs or paths) with
    ``codecs`` ({k: UniversalCodec}, one per ``config.latent_sizes``). Returns
    ``{"rows", "means", "paths", "seconds"}``; the reference preprocessing of the errors
    is that of the codec of the median k, or Table 1's fixed one (``config.metric``)."""
    from .report import METRICS, TABLE1_PREPROCESSING, open_material

    config = config or RateDistortionConfig()
    missing = [k for k in config.latent_sizes if k not in codecs]
    if missing:
        raise UnibtfError(f"rate-distortion: no universal codec of k = {missing}")
    if config.metric not in METRICS:
        raise UnibtfError(f"rate-distortion: metric must be one of {', '.join(METRICS)}, "
                          f"got {config.metric!r}")
    ks = sorted(config.latent_sizes)
    reference = (TABLE1_PREPROCESSING if config.metric == "table1"
                 else codecs[ks[len(ks) // 2]].preprocessing)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict] = []
    names = []
    with tempfile.TemporaryDirectory(prefix="unibtf-rd-") as tmp:
        for i, spec in enumerate(materials):
            btf = open_material(spec)
            name = getattr(btf, "name", "") or Path(str(spec)).stem
            names.append(name)
            t1 = time.perf_counter()
            scorer = _Scorer(btf, reference, config, salt=i)
            rows += _universal_rows(btf, name, codecs, scorer, config)
            if config.pca_components:
                rows += _pca_rows(btf, name, scorer, config)
            if config.dfmf_components:
                rows += _dfmf_rows(btf, name, scorer, config, Path(tmp))
            log(f"  {name}: {btf.height} x {btf.width} texels, {len(scorer.pairs)} of "
                f"{len(btf.sampling)} pairs scored, {time.perf_counter() - t1:.0f} s")
    means = _means(rows)
    paths = {"csv": out_dir / "rate_distortion.csv", "plot": out_dir / "rate_distortion.png",
             "json": out_dir / "rate_distortion.json"}
    _write_csv(paths["csv"], rows + means)
    _write_plot(paths["plot"], means, f"rate-distortion on {len(names)} material(s): "
                f"{', '.join(names)}")
    seconds = time.perf_counter() - t0
    from ..atomic import atomic_write_text

    settings = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    atomic_write_text(paths["json"], json.dumps(
        {"materials": names, "config": settings, "seconds": round(seconds, 1),
         "reference_texels": REFERENCE_TEXELS, "bonn_dfmf_components": BONN_DFMF_COMPONENTS,
         "columns": list(CSV_COLUMNS)}, indent=2) + "\n")
    return {"rows": rows, "means": means, "paths": paths, "seconds": seconds}


def summary_table(means: list[dict]) -> str:
    """The mean rows as a Markdown table (what the CLI prints)."""
    lines = ["| method | format | size | bits/texel | + per material (400^2) | MSE x 1e4 "
             "| PSNR dB |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for r in sorted(means, key=lambda r: (r["method"], r["format"], r["size"])):
        lines.append(f"| {r['method']} | {r['format']} | {r['size']} | {r['bits_per_texel']:.1f} "
                     f"| {r['side_bits_per_texel_400']:.2f} | {r['mse_x1e4']:.1f} | "
                     f"{r['psnr_db']:.2f} |")
    return "\n".join(lines)


def run_rate_distortion_command(btfs=(), db=None, synth: bool = False, synth_texels: int = 32,
                                models=(), latent_sizes=(8, 16, 32, 64, 128),
                                out_dir="eval_out", eval_pairs=None, max_texels=None,
                                threads=None, log: Callable[[str], None] = print,
                                metric: str = "model", baselines: bool = True) -> dict:
    """``unibtf evaluate --rate-distortion``: the materials named one way (BTF files, a
    database's validation split, or the 7 held-out procedural materials), codecs from
    ``models`` (their k) or the shipped weights of ``latent_sizes``, then
    `rate_distortion` (``baselines`` False: the universal rows only, no PCA or DFMF)."""
    from ..errors import ParameterError
    from ..model.codec import UniversalCodec, load_default_codecs
    from .report import HELD_OUT_CLASSES, held_out_materials

    for name, value in (("eval_pairs", eval_pairs), ("max_texels", max_texels),
                        ("threads", threads)):
        if value is not None and int(value) < (0 if name == "eval_pairs" else 1):
            raise ParameterError(name, f"{ParameterError.NAME} must be >= "
                                 f"{0 if name == 'eval_pairs' else 1}, got {value}")
    if sum(bool(x) for x in (list(btfs), db, synth)) != 1:
        raise ParameterError("db", f"name the materials one way: BTF files, {ParameterError.NAME} "
                             f"DIR or {ParameterError.name_of('synth')}")
    if threads:
        torch.set_num_threads(int(threads))
    if models:
        codecs = {c.latent_size: c for c in (UniversalCodec.load(m) for m in models)}
    else:
        codecs = {c.latent_size: c for c in load_default_codecs(latent_sizes, log)}
    if not codecs:
        raise UnibtfError("rate-distortion: no universal codec (the shipped weights of k = "
                          f"{', '.join(map(str, latent_sizes))} are missing)")
    if btfs:
        materials = list(btfs)
    elif db:
        materials = held_out_materials(db)
    else:
        from .. import synth as synth_mod
        from ..sampling import Sampling

        materials = [synth_mod.make_material(c, 12, texels=synth_texels,
                                             sampling=Sampling.rings81())
                     for c in HELD_OUT_CLASSES]
    config = RateDistortionConfig(latent_sizes=tuple(sorted(codecs)), metric=str(metric))
    if not baselines:
        config.pca_components = config.dfmf_components = ()
    if eval_pairs is not None:
        config.eval_pairs = int(eval_pairs)
    if max_texels is not None:
        config.max_texels = int(max_texels)
    log(f"rate-distortion of {len(materials)} material(s): universal k = "
        f"{', '.join(map(str, config.latent_sizes))} in {', '.join(config.formats)}"
        f"{'; PCA; DFMF' if baselines else ''}; MSE in the {config.metric} metric")
    return rate_distortion(materials, codecs, out_dir, config, log)
