"""The whole evaluation job: Table 1, Fig. 7 and the comparison sheet on held-out materials.

`evaluate_materials(materials, codecs, out_dir, config)` runs, per material:

1. the evaluated texels (all of a material with <= `max_eval_texels`, else a seeded
   random subset of that many, >= 4096 by default) and pairs (all measured pairs, or a
   stated seeded random subset with ``eval_pairs``);
2. every method (`evaluate.methods`): the universal codec at each latent size, the
   custom network (trained on the material alone), PCA at both budgets and every latent
   size; each encodes the whole material once, then is scored chunk by chunk against
   the ground truth in one reference preprocessing (the codec of `fig7_latent_size`'s,
   else the first codec's);
3. Fig. 7 for the codec of `fig7_latent_size` on `fig7_texels` random texels;
4. the comparison-sheet tiles at one (light, view) pair.

Outputs in ``out_dir``: ``table1.md``, ``table1.csv``, ``fig7.png``, ``fig7.csv``,
``comparison.png``, ``latents/{material}_k{k}.exr`` (universal, k = `fig7_latent_size`)
and ``evaluation.json`` (configuration, timings, training records, every number);
``custom_cache/`` keeps each material file's trained custom network (keyed by the file's
size and mtime and every setting of the fit), so a rerun into the same folder, e.g.
with new universal weights, trains it only for what changed.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from ..atomic import atomic_write_text
from ..baselines.custom_network import CustomNetworkConfig
from ..baselines.pca import BUDGETS
from ..btf import Btf
from ..encode import decode_at_pairs
from ..errors import ParameterError, UnibtfError
from ..latent_io import write_latents
from ..preprocess import LogStandardize
from ..sampling import directions_from_degrees, stereographic
from .figures import write_comparison_sheet, write_fig7
from .methods import (
    AdaptedMethod,
    CustomNetworkMethod,
    MaterialPca,
    MeanAbrdfMethod,
    PcaMethod,
    UniversalMethod,
    same_preprocessing,
)
from .metrics import ErrorAccumulator, per_texel_mse_x1e4, psnr_db, psnr_peak
from .tables import write_tables

__all__ = ["EvaluationConfig", "EvaluationResult", "evaluate_materials", "quick_config",
           "held_out_materials", "open_material", "run_evaluation_command",
           "TABLE1_PREPROCESSING"]


@dataclass
class EvaluationConfig:
    """What `evaluate_materials` measures and how much work it does."""

    max_eval_texels: int = 4096
    """Texels scored per material: all when the material has at most this many, else a
    seeded random subset of this many."""
    eval_pairs: int | None = 1024
    """Pairs scored per texel: a seeded random subset of this many measured pairs, the same
    for every row (1024 of rings81's 6561: 3 million scored values per material; decoding
    every pair of 1024 texels costs 17-60 s per row on 2 shared cores); None or 0 = every
    measured pair."""
    pca_budgets: tuple[str, ...] = BUDGETS
    """PCA rows: ``per_texel`` and/or ``total`` storage."""
    include_custom: bool = True
    """Train and score the custom network (the slowest part: one training per material)."""
    custom: CustomNetworkConfig = field(default_factory=CustomNetworkConfig)
    """Custom-network architecture and training budget."""
    pca_fit_texels: int = 4096
    """PCA basis fitted on at most this many texels of a material."""
    fig7_percents: tuple[float, ...] = (1, 5, 10, 20, 50, 100)
    """Percentages of the pairs given to the encoder in Fig. 7 (empty: no Fig. 7)."""
    fig7_texels: int = 256
    """Random texels per material for Fig. 7 (the paper: 'a random selection of ABRDFs')."""
    fig7_latent_size: int = 32
    """Universal codec of Fig. 7, of the latent maps written and of the reference
    preprocessing (the nearest available size when absent)."""
    sheet_light_deg: tuple[float, float] = (60.0, 90.0)
    """(theta, phi) of the comparison sheet's light: the paper's Fig. 4 'light azimuth
    90, elevation 30', i.e. theta = 60 degrees (the nearest measured pair is shown)."""
    sheet_view_deg: tuple[float, float] = (45.0, 0.0)
    """(theta, phi) of its view: azimuth 0, elevation 45."""
    write_latent_maps: bool = True
    metric: str = "model"
    """The preprocessing the table's MSE is measured in: ``"model"`` (the codec of
    `fig7_latent_size`'s own) or ``"table1"`` (`TABLE1_PREPROCESSING`, fixed: the first
    shipped model's, so that tables of different weights measure in the same space)."""
    adapt_sizes: tuple[int, ...] = ()
    """A row per size q: the largest universal codec with a linear basis (M > q functions)
    adapted to each material at q floats per texel (`unibtf.adapt`, ``encode --adapt``)."""
    adapt_from: tuple[int, ...] = ()
    """The latent sizes of the evaluated codecs the adapted rows start from (empty: the
    largest adaptable one)."""
    adapt_layers: tuple[int, ...] = (1,)
    """The hidden layers the adapted output layer reads (``encode --adapt-layers``): a row
    per (source, size, N)."""
    refine_steps: int = 0
    """With > 0: a row per latent size for the encoder's latents refined this many steps
    against each material, decoder frozen (`unibtf.refine`, default pairs and rate)."""
    seed: int = 0

    def to_dict(self) -> dict:
        """The config as a JSON-ready dict."""
        d = asdict(self)
        d["custom"] = self.custom.to_dict()
        return d


def custom_training_summary(trainings: dict[str, dict]) -> str:
    """One sentence: how long the custom network trained on each material, and why it
    stopped (converged, collapsed even after its restarts, or its step budget), with the
    restarts after a collapse."""
    def why(t: dict) -> str:
        restarts = int(t.get("restarts") or 0)
        again = f", {restarts} restart{'s' if restarts > 1 else ''}" if restarts else ""
        stopped = t.get("stopped_by")
        if stopped == "converged":
            return f" (converged{again})" if again else ""
        if stopped == "collapsed":
            return f" (collapsed: no better than the per-pair mean{again})"
        return f" (budget, not converged{again})"

    parts = [f"{name} {t.get('steps', '?')} steps / {t.get('seconds', 0):.0f} s{why(t)}"
             for name, t in trainings.items()]
    return "Custom network trained on each material: " + ", ".join(parts) + "."


def quick_config() -> EvaluationConfig:
    """A small, fast configuration for tests and smoke runs (numbers are indicative only)."""
    return EvaluationConfig(max_eval_texels=64, eval_pairs=512,
                            custom=replace(CustomNetworkConfig(), steps=30),
                            pca_fit_texels=256, fig7_texels=16)


@dataclass
class EvaluationResult:
    """An evaluation's records, Fig. 7 data, material names and output paths."""

    records: list[dict]
    fig7: list[dict]
    materials: list[str]
    paths: dict[str, Path]
    seconds: float


def held_out_materials(db_dir: str | os.PathLike) -> list[str]:
    """Files of the ``validation`` split of a database folder (`unibtf.synth.load_database`)."""
    from ..synth import load_database

    rows = [e for e in load_database(db_dir) if e.get("split") == "validation"]
    if not rows:
        raise UnibtfError(f"{db_dir}: the database lists no validation materials")
    return [e["path"] for e in rows]


def open_material(spec) -> Btf:
    """A `Btf`, or a path opened with `unibtf.open` (small containers loaded to memory)."""
    if isinstance(spec, Btf):
        return spec
    from ..formats import open as open_btf

    btf = open_btf(spec)
    load = getattr(btf, "load", None)
    if callable(load) and btf.nbytes <= (512 << 20):
        return load()
    return btf


def _pick_codec(codecs: dict, k: int):
    if k in codecs:
        return codecs[k]
    best = min(codecs, key=lambda c: (abs(c - k), c))
    return codecs[best]


def _adaptable_codecs(codecs: dict, sizes, sources=()) -> list:
    """The codecs the adapted rows start from: those of latent sizes ``sources`` (default:
    the largest one with a linear basis decoder and the projection encoder), each larger
    than some size asked (none when no size is asked)."""
    from ..adapt import is_adaptable

    if not sizes:
        return []
    linear = {k: c for k, c in codecs.items() if is_adaptable(c.config)}
    if not linear:
        raise UnibtfError("adapted rows need a universal codec with a linear basis decoder and "
                          "the projection encoder (the shipped weights'); none is evaluated")
    missing = [k for k in sources if int(k) not in linear]
    if missing:
        raise ParameterError("adapt_from", f"{ParameterError.NAME} names latent sizes that are "
                             f"not evaluated adaptable codecs: {missing} (evaluated: "
                             f"{sorted(linear)})")
    chosen = [linear[int(k)] for k in sources] or [linear[max(linear)]]
    top = max(c.latent_size for c in chosen)
    bad = [q for q in sizes if not 1 <= int(q) < top]
    if bad:
        raise ParameterError("adapt_sizes", f"{ParameterError.NAME} must be in 1 .. {top - 1} "
                             f"(below the largest evaluated codec's k = {top}), got {bad}")
    return chosen


def _eval_subset(btf: Btf, config: EvaluationConfig, salt: int):
    rng = np.random.default_rng([config.seed, salt])
    total = btf.height * btf.width
    flat = np.arange(total) if total <= config.max_eval_texels else np.sort(
        rng.choice(total, config.max_eval_texels, replace=False))
    n = len(btf.sampling)
    pairs = None if not config.eval_pairs or config.eval_pairs >= n else np.sort(
        rng.choice(n, config.eval_pairs, replace=False))
    return flat, pairs


def _ground_truth(btf: Btf, flat, pairs, reference):
    v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)  # [B, n, 3]
    if pairs is not None:
        v = v[:, pairs]
    return v, reference.forward(v).astype(np.float32)


def _fig7(codec, btf: Btf, reference, config: EvaluationConfig, salt: int, eval_flat,
          eval_pairs) -> list[dict]:
    rng = np.random.default_rng([config.seed, salt, 7])
    flat = np.sort(rng.choice(eval_flat, min(config.fig7_texels, len(eval_flat)), replace=False))
    v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)  # [T, n, 3]
    s = btf.sampling
    score_pairs = np.arange(len(s)) if eval_pairs is None else eval_pairs
    y_true = reference.forward(v[:, score_pairs])
    ls = torch.as_tensor(stereographic(s.light[score_pairs]), dtype=torch.float32)
    vs = torch.as_tensor(stereographic(s.view[score_pairs]), dtype=torch.float32)
    y_own = codec.preprocess(torch.from_numpy(v))  # [T, n, 3]
    out = []
    with torch.inference_mode():
        for pct in config.fig7_percents:
            idx = s.random_subset_indices(
                fraction=pct / 100.0, rng=[config.seed, salt, int(pct * 10)]
            )
            w = codec.angular_weights(codec.direction_inputs(s.light[idx], s.view[idx]))
            z = codec.encode_preprocessed(y_own[:, idx], w)
            y = decode_at_pairs(codec.decoder, z, ls, vs).numpy()
            if not same_preprocessing(codec.preprocessing, reference):
                y = reference.forward(np.clip(codec.postprocess(y), 0.0, None))
            e = per_texel_mse_x1e4(y, y_true)
            out.append({"material": btf.name, "percent": pct, "pairs": int(len(idx)),
                        "mse_x1e4_mean": float(e.mean()), "mse_x1e4_std": float(e.std()),
                        "texels": int(len(flat)), "latent_size": codec.latent_size})
    return out


def _sheet_pair(sampling, config: EvaluationConfig) -> int:
    light = directions_from_degrees(*config.sheet_light_deg)
    view = directions_from_degrees(*config.sheet_view_deg)
    return sampling.nearest_pair(light, view)


# materials x methods x budgets in one pass; not split this round (evaluate/ is being edited)
def evaluate_materials(materials: Sequence, codecs, out_dir: str | os.PathLike,  # noqa: C901
                       config: EvaluationConfig | None = None, progress: bool = False,
                       log: Callable[[str], None] = print) -> EvaluationResult:
    """Run the evaluation (module docstring) -> records, Fig. 7 data and output paths.

    ``materials``: `Btf` objects or paths; ``codecs``: universal codecs (a list, or a dict
    latent size -> codec); ``out_dir``: where the outputs go.
    """
    config = config or EvaluationConfig()
    if isinstance(codecs, dict):
        codecs = dict(sorted(codecs.items()))
    else:
        codecs = {c.latent_size: c for c in sorted(codecs, key=lambda c: c.latent_size)}
    if not codecs:
        raise UnibtfError("evaluation needs at least one universal codec")
    if not materials:
        raise UnibtfError("evaluation needs at least one material")
    for c in codecs.values():
        c.eval()
    main_codec = _pick_codec(codecs, config.fig7_latent_size)
    if config.metric not in METRICS:
        raise ParameterError("metric", f"{ParameterError.NAME} must be one of "
                             f"{', '.join(METRICS)}, got {config.metric!r}")
    reference = TABLE1_PREPROCESSING if config.metric == "table1" else main_codec.preprocessing
    adapt_sources = _adaptable_codecs(codecs, config.adapt_sizes, config.adapt_from)
    bad = [n for n in config.adapt_layers
           if not all(1 <= int(n) <= c.config.decoder_layers for c in adapt_sources)]
    if bad:
        raise ParameterError("adapt_layers", f"{ParameterError.NAME} must be in 1 .. "
                             f"{min(c.config.decoder_layers for c in adapt_sources)} (the "
                             f"hidden layers of the adapted codecs), got {bad}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    records: list[dict] = []
    fig7: list[dict] = []
    sheet_rows: list[dict] = []
    names: list[str] = []
    trainings: dict[str, dict] = {}
    latent_paths: dict[str, str] = {}
    sheet_pair_dirs = None
    for mi, spec in enumerate(materials):
        btf = open_material(spec)
        name = btf.name or (Path(spec).stem if not isinstance(spec, Btf) else f"material{mi}")
        if name in names:
            name = f"{name}_{mi}"
        names.append(name)
        t_mat = time.perf_counter()
        flat_eval, pairs_eval = _eval_subset(btf, config, mi)
        n_pairs = len(btf.sampling) if pairs_eval is None else len(pairs_eval)
        methods: list = []
        if config.include_custom:
            methods.append(CustomNetworkMethod(reference, config.custom, progress=progress))
        methods += [UniversalMethod(c, reference) for c in codecs.values()]
        if config.refine_steps > 0:
            from ..refine import RefineConfig

            refine = RefineConfig(steps=int(config.refine_steps), seed=config.seed)
            methods += [UniversalMethod(c, reference, refine) for c in codecs.values()]
        methods += [AdaptedMethod(src, q, reference, n) for src in adapt_sources
                    for n in config.adapt_layers for q in config.adapt_sizes
                    if q < src.latent_size]
        pca_rows = [PcaMethod(b, k) for b in config.pca_budgets for k in codecs]
        if pca_rows:
            pca_rows.insert(0, MeanAbrdfMethod())
        methods += pca_rows
        pca = None
        if pca_rows:
            dims = len(btf.sampling) * 3
            qs = [p.components_needed(btf.height * btf.width, dims) for p in pca_rows]
            q_max = max([q for q in qs if q is not None] + [0])
            pca = MaterialPca(btf, reference, q_max, config.pca_fit_texels, config.seed)
        for m in methods:
            m.prepare(btf, pca=pca, cache_dir=out / "custom_cache",
                      source_path=None if isinstance(spec, Btf) else spec)
        if isinstance(methods[0], CustomNetworkMethod):
            trainings[name] = methods[0].record
        # score every method chunk by chunk against the ground truth
        gt_sample = []
        accs = [ErrorAccumulator() for _ in methods]
        eval_s = [0.0] * len(methods)
        step = max(1, (1 << 18) // n_pairs)
        for s0 in range(0, len(flat_eval), step):
            flat = flat_eval[s0:s0 + step]
            v_true, y_true = _ground_truth(btf, flat, pairs_eval, reference)
            gt_sample.append(v_true.reshape(-1)[:: max(1, v_true.size // 65536)])
            for j, m in enumerate(methods):
                if isinstance(m, PcaMethod) and not m.available:
                    continue
                t0 = time.perf_counter()
                y = m.reconstruct(flat, pairs_eval)
                accs[j].add(y, y_true, reference.inverse(y), v_true)
                eval_s[j] += time.perf_counter() - t0
        peak = psnr_peak(np.concatenate(gt_sample))
        for j, m in enumerate(methods):
            ok = not (isinstance(m, PcaMethod) and not m.available)
            records.append({
                "method": m.label, "family": m.family, "latent_size": m.latent_size,
                "components": getattr(m, "components", None),
                "floats_per_texel": m.floats_per_texel, "material": name,
                "mse_x1e4": accs[j].mse_x1e4 if ok else None,
                "psnr_db": accs[j].psnr_db(peak) if ok else None,
                "psnr_peak": peak, "eval_texels": int(len(flat_eval)), "eval_pairs": int(n_pairs),
                "seconds": round(sum(m.seconds.values()) + eval_s[j], 2),
            })
        # Fig. 7
        if config.fig7_percents:
            fig7 += _fig7(main_codec, btf, reference, config, mi, flat_eval, pairs_eval)
        # comparison sheet tiles at one pair
        p = _sheet_pair(btf.sampling, config)
        sheet_pair_dirs = btf.sampling.degrees()
        sheet_pair_dirs = [float(a[p]) for a in sheet_pair_dirs]
        all_flat = np.arange(btf.height * btf.width)
        gt_img = np.clip(btf.image(p), 0.0, None)  # [H, W, 3]
        gt_y = reference.forward(gt_img)
        tiles = [{"title": "ground truth", "rgb": gt_img, "error": ""}]
        chosen = [m for m in methods if isinstance(m, UniversalMethod) and m.refine is None
                  and m.latent_size in (min(codecs), main_codec.latent_size)]
        chosen += [m for m in methods if isinstance(m, CustomNetworkMethod)]
        chosen += [m for m in methods if isinstance(m, PcaMethod) and m.budget == "per_texel"
                   and m.latent_size == min(codecs)]
        for m in chosen:
            y = m.reconstruct(all_flat, np.array([p]))[:, 0].reshape(btf.height, btf.width, 3)
            rgb = reference.inverse(y)
            mse = 1e4 * float(np.mean((y.astype(np.float64) - gt_y) ** 2))
            lin = float(np.mean((rgb.astype(np.float64) - gt_img) ** 2))
            mse_text = f"{mse:.0f}" if mse >= 100 else f"{mse:.3g}"
            tiles.append({"title": m.label, "rgb": rgb,
                          "error": f"MSE x1e4 {mse_text}, PSNR {psnr_db(lin, peak):.1f} dB"})
        sheet_rows.append({"material": name, "tiles": tiles})
        # latent maps of the main codec
        if config.write_latent_maps:
            um = next(m for m in methods if isinstance(m, UniversalMethod)
                      and m.codec is main_codec and m.refine is None)
            lp = out / "latents" / f"{name}_k{main_codec.latent_size}.exr"
            write_latents(lp, um.latents.reshape(btf.height, btf.width, -1),
                          {"material": name, "latent_size": main_codec.latent_size,
                           "sampling": btf.sampling.name, "encode_path": "full"})
            latent_paths[name] = str(lp)
        log(f"[{mi + 1}/{len(materials)}] {name}: {btf.height} x {btf.width} texels, "
            f"{n_pairs} pairs scored, {len(methods)} methods, "
            f"{time.perf_counter() - t_mat:.0f} s")
    caption = (f"Held-out materials: {', '.join(names)}. Scored on "
               f"{records[0]['eval_texels']} texels x {records[0]['eval_pairs']} pairs per "
               f"material (first material). Reference preprocessing: "
               f"eps={reference.eps:g}, mu={reference.mu:.4f}, sigma={reference.sigma:.4f}.")
    if trainings:
        caption += " " + custom_training_summary(trainings)
    md, csv_path = write_tables(out, records, names, caption)
    paths = {"table_md": md, "table_csv": csv_path}
    if fig7:
        paths["fig7_png"], paths["fig7_csv"] = write_fig7(out, fig7)
    pair_txt = (
        ""
        if sheet_pair_dirs is None
        else (
            "light (theta, phi) = ({:.0f}, {:.0f}) deg, view = ({:.0f}, {:.0f}) deg".format(
                *sheet_pair_dirs
            )
        )
    )
    sheet = write_comparison_sheet(out / "comparison.png", sheet_rows,
                                   caption=f"Reconstructions at the measured pair nearest "
                                           f"to the paper's Fig. 4 directions: {pair_txt}")
    seconds = time.perf_counter() - t_start
    paths["comparison_png"] = sheet
    summary = {
        "config": config.to_dict(),
        "materials": names,
        "seconds": round(seconds, 1),
        "codecs": {k: str(getattr(c, "source_path", "in-memory")) for k, c in codecs.items()},
        "reference_preprocessing": reference.to_dict(),
        "records": records,
        "fig7": fig7,
        "custom_network_training": trainings,
        "latent_maps": latent_paths,
        "threads": torch.get_num_threads(),
    }
    paths["json"] = out / "evaluation.json"
    atomic_write_text(paths["json"], json.dumps(summary, indent=1, default=str) + "\n")
    return EvaluationResult(records, fig7, names, paths, seconds)


TABLE1_PREPROCESSING = LogStandardize(eps=1e-3, mu=-3.7926282604030375, sigma=1.149902452712819)
"""README Table 1's metric space (``--metric table1``): log(x + 1e-3) standardised with the
statistics of the first shipped weights' training set (data/db), kept fixed so that a
table of new weights is measured in the space of the old one."""
METRICS = ("model", "table1")

HELD_OUT_CLASSES = ("wood", "wallpaper", "stone", "leather", "felt", "carpet", "fabric")


# one branch per CLI option that it maps onto EvaluationConfig; not split this round
def run_evaluation_command(btfs=(), db=None, synth: bool = False,  # noqa: C901
                           synth_texels: int = 32,
                           models=(), latent_sizes=(8, 16, 32, 64, 128, 256),
                           out_dir="eval_out",
                           quick: bool = False, custom: bool = True, custom_steps=None,
                           eval_pairs=None, max_texels=None, fig7_texels=None, threads=None,
                           progress: bool = False, log: Callable[[str], None] = print,
                           refine_steps=None, metric: str | None = None,
                           adapt_sizes=(), adapt_from=(), adapt_layers=()) -> EvaluationResult:
    """``unibtf evaluate``: resolve materials and codecs from the flags, then
    `evaluate_materials`."""
    from ..model.codec import UniversalCodec, load_default_codecs

    limits = {"threads": (threads, 1, 1024), "synth_texels": (synth_texels, 1, 4096),
              "custom_steps": (custom_steps, 0, 10 ** 7), "eval_pairs": (eval_pairs, 1, None),
              "max_texels": (max_texels, 1, None), "fig7_texels": (fig7_texels, 1, None),
              "refine_steps": (refine_steps, 0, 10 ** 5)}
    for name, (value, lo, hi) in limits.items():
        if value is not None and not (lo <= int(value) and (hi is None or int(value) <= hi)):
            bound = f"{lo} .. {hi}" if hi is not None else f">= {lo}"
            raise ParameterError(name, f"{ParameterError.NAME} must be {bound}, got {value}")
    bad_k = [k for k in latent_sizes if int(k) < 1]
    if bad_k:
        raise ParameterError("latent_sizes", f"{ParameterError.NAME} must be positive, got {bad_k}")
    if threads:
        torch.set_num_threads(int(threads))
    sources = sum(bool(x) for x in (list(btfs), db, synth))
    if sources != 1:
        raise ParameterError("db", f"name the materials one way: BTF files, {ParameterError.NAME} "
                             "DIR (its validation split) or "
                             f"{ParameterError.name_of('synth')} (the 7 held-out procedural "
                             "materials)")
    if models:
        codecs = [UniversalCodec.load(m) for m in models]
    else:
        codecs = load_default_codecs(latent_sizes, log)
    if not codecs:
        raise ParameterError("models", "no universal codec to evaluate: the shipped weights of "
                             f"k = {', '.join(map(str, latent_sizes))} are missing; pass "
                             f"{ParameterError.NAME} FILE")
    if btfs:
        materials = list(btfs)
    elif db:
        materials = held_out_materials(db)
    else:
        from .. import synth as synth_mod
        from ..sampling import Sampling

        log(
            f"generating the 7 held-out procedural materials at {synth_texels} x {synth_texels} ..."
        )
        materials = [
            synth_mod.make_material(c, 12, texels=synth_texels, sampling=Sampling.rings81())
            for c in HELD_OUT_CLASSES
        ]
    config = quick_config() if quick else EvaluationConfig()
    if not custom:
        config = replace(config, include_custom=False)
    if custom_steps is not None:
        config = replace(config, custom=replace(config.custom, steps=int(custom_steps)))
    if eval_pairs is not None:
        config = replace(config, eval_pairs=int(eval_pairs))
    if max_texels is not None:
        config = replace(config, max_eval_texels=int(max_texels))
    if fig7_texels is not None:
        config = replace(config, fig7_texels=int(fig7_texels))
    if refine_steps:
        config = replace(config, refine_steps=int(refine_steps))
    if metric is not None:
        config = replace(config, metric=str(metric))
    if adapt_sizes:
        config = replace(config, adapt_sizes=tuple(int(q) for q in adapt_sizes),
                         adapt_from=tuple(int(k) for k in adapt_from))
    if adapt_layers:
        config = replace(config, adapt_layers=tuple(int(n) for n in adapt_layers))
    return evaluate_materials(materials, codecs, out_dir, config, progress=progress, log=log)
