r"""Accuracy diagnosis of the shipped k = 32 model on the 7 held-out materials (issue 18).

Where does the gap to per-material PCA come from? For every held-out material (the
validation split of a database: the 12th material of each class), scored exactly as
README Table 1 / ``unibtf evaluate`` scores it (MSE x 1e4 on preprocessed values, all
texels x the same seeded 1,024 measured pairs, `unibtf.evaluate.report`):

  (a) encoder share: the shipped encoder's latents vs. latents optimised with the
      decoder frozen (`unibtf.evaluate.diagnosis.fit_material`, train_decoder=False),
      until converged or --minutes-refine;
  (b) decoder floor: decoder + latents fitted to the material alone for
      --minutes-fit, twice: initialised from the shipped weights and encoder latents,
      and from scratch (the codec's own initialisation, random N(0, 1) latents), with
      the convergence curve and its log-log slope at the end; beside them PCA fitted to
      the material at 28 and 32 components (28 = the equal-total-storage PCA of k = 32
      on a 400 x 400 rings81 material, computed by the PCA baseline's own rule);
  (c) where the encoder-only error sits: by light and view polar angle, by the
      ground truth's linear value (deep shadow < 0.01 <= diffuse < 0.5 <= highlight,
      `diagnosis.VALUE_LEVELS`), by class; figure accuracy_breakdown.png;
  (d) learning curves: validation MSE x 1e4 vs steps and vs training minutes, log-log,
      from the shipped weights' recorded validation history and from a fresh training
      run's TensorBoard scalars (--train-run); figure accuracy_learning_curve.png.

  (e) the per-material decoder floor of other trained models (--floor-models NAME=PATH,
      e.g. the direction-encoding ablations of benchmarks/accuracy_ablation.py): (b)'s
      fit "from shipped" started from each model's own decoder and encoder latents, for
      --floor-steps steps (equal steps; the process CPU seconds are recorded), so that
      models whose decoders take other inputs are compared on one material alone;
      table OUT/floors.md.

Parts (a)-(c) share one pass over the materials (--parts a b c); (d) reads finished
runs only (--parts d); (e) is a pass of its own (--parts e). Results merge into
OUT/diagnosis.json (materials already there are replaced, others kept), tables go to
OUT/tables.md, figures to --figures.

Examples:
    # (a)-(c) on all 7 held-out materials, 1 thread, ~40 minutes
    .venv/bin/python benchmarks/accuracy_diagnosis.py --db data/db --out out/accuracy
    # a quick look at one material with short budgets
    .venv/bin/python benchmarks/accuracy_diagnosis.py --db data/db --out out/acc_quick \
        --materials fabric12 --minutes-refine 0.3 --minutes-fit 0.3 --minutes-scratch 0.3
    # (d), after `unibtf train data/db --run-dir RUN ... --validation-interval 200`
    .venv/bin/python benchmarks/accuracy_diagnosis.py --parts d --train-run RUN --out out/accuracy
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

RING_THETAS = (0.0, 15.0, 30.0, 45.0, 60.0, 75.0)
"""Polar angles of rings81's rings (degrees); the breakdown has one bin per ring."""
THETA_EDGES = (0.0, 7.5, 22.5, 37.5, 52.5, 67.5, 90.0)

STORAGE_TEXELS = 400 * 400
"""Texels of the 'real material' size at which PCA's equal total storage is computed."""


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _machine(threads: int) -> dict:
    return {"cpu": _cpu_name(), "cores": os.cpu_count(), "threads": threads,
            "torch": torch.__version__, "load_average": os.getloadavg()}


def _load(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _save(path: Path, data: dict) -> None:
    from unibtf.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(data, indent=1, default=float) + "\n")


def _fit_record(res, scored: float, cfg, cpu_s: float) -> dict:
    return {"mse_x1e4": scored, "steps": res.steps, "seconds": round(res.seconds, 1),
            "cpu_seconds": round(cpu_s, 1), "converged": res.converged,
            "stopped_by": res.stopped_by, "end_slope": res.end_slope(),
            "history": res.history, "config": cfg.to_dict()}


def run_materials(args) -> None:
    """Parts (a), (b), (c): one pass over the held-out materials."""
    from unibtf import encode_btf, load_default_codec
    from unibtf.baselines.pca import components_for_budget
    from unibtf.encode import decode_at_pairs
    from unibtf.evaluate.diagnosis import FitConfig, error_breakdown, fit_material, score_latents
    from unibtf.evaluate.methods import MaterialPca, PcaMethod
    from unibtf.evaluate.metrics import mse_x1e4
    from unibtf.evaluate.report import (
        EvaluationConfig,
        _eval_subset,
        held_out_materials,
        open_material,
    )
    from unibtf.model.codec import UniversalCodec
    from unibtf.synth import load_database

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result_path = out / "diagnosis.json"
    data = _load(result_path)
    data.setdefault("materials", {})
    codec = load_default_codec(32).eval()
    k = codec.latent_size
    reference = codec.preprocessing
    classes = {e["name"]: e.get("class") for e in load_database(args.db)}
    paths = held_out_materials(args.db)
    eval_config = EvaluationConfig()
    for mi, path in enumerate(paths):  # mi: the material's salt in `unibtf evaluate`
        btf = open_material(path)
        name = btf.name or Path(path).stem
        if args.materials and name not in args.materials:
            continue
        t_mat = time.perf_counter()
        flat, pairs = _eval_subset(btf, eval_config, mi)  # Table 1's texels and pairs
        total = btf.height * btf.width
        if len(flat) != total:
            raise SystemExit(f"{path}: {total} texels; this diagnosis scores every texel "
                             f"and expects at most {eval_config.max_eval_texels}")
        v_all = np.clip(np.asarray(btf.read_flat(np.arange(total)), np.float32), 0.0, None)
        y_all = torch.from_numpy(reference.forward(v_all).astype(np.float32))  # [T, n, 3]
        inputs = torch.from_numpy(btf.sampling.network_inputs())  # [n, 4]
        p_idx = np.arange(len(btf.sampling)) if pairs is None else pairs
        ls, vs = inputs[p_idx, :2], inputs[p_idx, 2:]
        y_true = y_all[:, p_idx]  # [T, p, 3]
        dims = len(btf.sampling) * 3
        rec = {"class": classes.get(name), "texels": total, "pairs_scored": int(len(p_idx)),
               "pairs": len(btf.sampling)}

        z_enc = torch.from_numpy(encode_btf(codec, btf).reshape(-1, k))
        rec["encoder"] = score_latents(codec.decoder, z_enc, ls, vs, y_true)

        # PCA fitted to the material, scored the Table 1 way
        q_total = components_for_budget("total", k, STORAGE_TEXELS, dims)
        rec["pca_total_storage_components_400x400"] = q_total
        pca = MaterialPca(btf, reference, max(32, q_total), eval_config.pca_fit_texels,
                          eval_config.seed)
        rec["pca"] = {}
        for q in sorted({8, q_total, 32}):
            m = PcaMethod("per_texel", q)
            m.prepare(btf, pca=pca)
            rec["pca"][str(q)] = mse_x1e4(m.reconstruct(flat, pairs), y_true.numpy())
        print(f"{name}: encoder {rec['encoder']:.1f}, PCA " +
              ", ".join(f"{q}: {v:.1f}" for q, v in rec["pca"].items()), flush=True)

        fits = {}
        if "a" in args.parts:
            cfg = FitConfig(train_decoder=False, minutes=args.minutes_refine,
                            pairs_per_step=128, lr_latents=2e-3, check_every=10,
                            patience=3, tolerance=0.005, seed=args.seed)
            c0 = time.process_time()
            res = fit_material(codec.decoder, z_enc, y_all, inputs, pairs, cfg)
            cpu = time.process_time() - c0
            rec["refined"] = _fit_record(res, score_latents(res.decoder, res.latents, ls, vs,
                                                            y_true), cfg, cpu)
            fits["refined"] = res
            print(f"  (a) refined latents: {rec['refined']['mse_x1e4']:.1f} after {res.steps} "
                  f"steps, {res.seconds:.0f} s, {res.stopped_by}", flush=True)
        if "b" in args.parts:
            cfg = FitConfig(train_decoder=True, minutes=args.minutes_fit, texels_per_step=256,
                            pairs_per_step=128, lr_latents=1e-3, lr_decoder=5e-4,
                            check_every=50, patience=4, tolerance=0.002, seed=args.seed)
            c0 = time.process_time()
            res = fit_material(codec.decoder, z_enc, y_all, inputs, pairs, cfg)
            cpu = time.process_time() - c0
            rec["fit_from_shipped"] = _fit_record(
                res, score_latents(res.decoder, res.latents, ls, vs, y_true), cfg, cpu)
            fits["fit_from_shipped"] = res
            print(f"  (b) decoder + latents from the shipped model: "
                  f"{rec['fit_from_shipped']['mse_x1e4']:.1f} after {res.steps} steps, "
                  f"{res.seconds:.0f} s, slope {res.end_slope()}", flush=True)
            torch.manual_seed(args.seed)
            scratch = UniversalCodec(codec.config, reference)  # the codec's own init
            z0 = torch.randn((total, k), generator=torch.Generator().manual_seed(args.seed))
            cfg = FitConfig(train_decoder=True, minutes=args.minutes_scratch,
                            texels_per_step=256, pairs_per_step=128, lr_latents=1e-2,
                            lr_decoder=2e-3, check_every=50, patience=4, tolerance=0.002,
                            seed=args.seed)
            c0 = time.process_time()
            res = fit_material(scratch.decoder, z0, y_all, inputs, pairs, cfg)
            cpu = time.process_time() - c0
            rec["fit_from_scratch"] = _fit_record(
                res, score_latents(res.decoder, res.latents, ls, vs, y_true), cfg, cpu)
            print(f"  (b) decoder + latents from scratch: "
                  f"{rec['fit_from_scratch']['mse_x1e4']:.1f} after {res.steps} steps, "
                  f"{res.seconds:.0f} s, slope {res.end_slope()}", flush=True)
        if "c" in args.parts:
            tl, _, tv, _ = btf.sampling.degrees()
            v_true = v_all[:, p_idx]
            rec["breakdown"] = {}
            for label, dec, z in [("encoder", codec.decoder, z_enc)] + [
                    (key, r.decoder, r.latents) for key, r in fits.items()]:
                y = decode_at_pairs(dec, z, ls, vs).numpy()
                b = error_breakdown(y, y_true.numpy(), v_true, tl[p_idx], tv[p_idx],
                                    theta_edges=THETA_EDGES)
                for part in ("light_theta", "view_theta"):  # name each bin by its ring
                    for r, ring in zip(b[part], RING_THETAS):
                        r["bin"] = f"{ring:g}"
                rec["breakdown"][label] = b
            lv = rec["breakdown"]["encoder"]["value_level"]
            print("  (c) encoder error by value level: " + ", ".join(
                f"{r['bin']}: {r['mse_x1e4'] or 0:.0f} ({100 * r['share']:.0f} %)"
                for r in lv), flush=True)
        rec["seconds"] = round(time.perf_counter() - t_mat, 1)
        data["materials"][name] = rec
        data["machine"] = _machine(torch.get_num_threads())
        data["command"] = "python benchmarks/accuracy_diagnosis.py " + " ".join(args.argv)
        data["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        _save(result_path, data)
        print(f"  {name} done in {rec['seconds']:.0f} s", flush=True)


def run_floors(args) -> None:
    """Part (e): per model of --floor-models and material, encoder-only and fitted MSE."""
    from unibtf import encode_btf
    from unibtf.evaluate.diagnosis import FitConfig, fit_material, score_latents
    from unibtf.evaluate.report import (
        EvaluationConfig,
        _eval_subset,
        held_out_materials,
        open_material,
    )
    from unibtf.model.codec import UniversalCodec

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result_path = out / "floors.json"
    data = _load(result_path)
    data.setdefault("models", {})
    models = dict(m.split("=", 1) for m in args.floor_models)
    paths = held_out_materials(args.db)
    for label, model_path in models.items():
        codec = UniversalCodec.load(model_path).eval()
        pre = codec.preprocessing
        k = codec.latent_size
        rec_m = data["models"].setdefault(label, {})
        rec_m.update({"path": str(model_path), "config": codec.config.to_dict(),
                      "preprocessing": pre.to_dict()})
        for mi, path in enumerate(paths):
            btf = open_material(path)
            name = btf.name or Path(path).stem
            if args.materials and name not in args.materials:
                continue
            flat, pairs = _eval_subset(btf, EvaluationConfig(), mi)
            total = btf.height * btf.width
            v_all = np.clip(np.asarray(btf.read_flat(np.arange(total)), np.float32), 0.0, None)
            y_all = torch.from_numpy(pre.forward(v_all).astype(np.float32))  # [T, n, 3]
            inputs = torch.from_numpy(btf.sampling.network_inputs())  # [n, 4]
            p_idx = np.arange(len(btf.sampling)) if pairs is None else pairs
            ls, vs = inputs[p_idx, :2], inputs[p_idx, 2:]
            y_true = y_all[:, p_idx]
            z_enc = torch.from_numpy(encode_btf(codec, btf).reshape(-1, k))
            cfg = FitConfig(train_decoder=True, minutes=None, max_steps=args.floor_steps,
                            texels_per_step=256, pairs_per_step=128, lr_latents=1e-3,
                            lr_decoder=5e-4, check_every=50, patience=4, tolerance=0.002,
                            seed=args.seed)
            c0 = time.process_time()
            res = fit_material(codec.decoder, z_enc, y_all, inputs, pairs, cfg)
            cpu = time.process_time() - c0
            rec_m[name] = {"encoder": score_latents(codec.decoder, z_enc, ls, vs, y_true),
                           "fit": _fit_record(res, score_latents(res.decoder, res.latents,
                                                                 ls, vs, y_true), cfg, cpu)}
            print(f"{label} {name}: encoder {rec_m[name]['encoder']:.1f}, fitted "
                  f"{rec_m[name]['fit']['mse_x1e4']:.1f} after {res.steps} steps, "
                  f"{cpu:.0f} CPU s ({res.stopped_by})", flush=True)
            data["machine"] = _machine(torch.get_num_threads())
            data["command"] = "python benchmarks/accuracy_diagnosis.py " + " ".join(args.argv)
            _save(result_path, data)
    (out / "floors.md").write_text(floor_table(data) + "\n")


def floor_table(data: dict) -> str:
    """Part (e)'s table: per model and material, encoder-only -> fitted (steps, CPU s)."""
    models = data.get("models", {})
    names = sorted({n for m in models.values() for n in m
                    if isinstance(m[n], dict) and "fit" in m[n]})
    lines = ["| model | " + " | ".join(f"{n} encoder | {n} fitted (steps, CPU s)"
                                        for n in names) + " |",
             "|---|" + "---:|---:|" * len(names)]
    for label, m in models.items():
        cells = []
        for n in names:
            r = m.get(n)
            cells += ["-", "-"] if r is None else [
                f"{r['encoder']:.0f}", f"{r['fit']['mse_x1e4']:.0f} ({r['fit']['steps']}, "
                f"{r['fit']['cpu_seconds']:.0f})"]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------ learning curves
def _shipped_curve() -> dict:
    from unibtf.model.codec import default_weights_dir, read_codec_record

    t = read_codec_record(default_weights_dir() / "cpu_k32.json")["training"]
    per_step = t["train_seconds"] / t["steps"]
    pts = [{"step": h["step"], "minutes": h["step"] * per_step / 60.0, "mse_x1e4": h["mse_x1e4"]}
           for h in t["validation_history"]]
    return {"label": f"shipped cpu_k32 ({t['train_seconds'] / 60:.0f} min budget)",
            "minutes_from": "steps x the run's mean seconds per step (no timestamps recorded)",
            "steps": t["steps"], "train_minutes": t["train_seconds"] / 60.0,
            "final_mse_x1e4": t["final_validation_mse_x1e4"], "points": pts,
            "hardware": t.get("hardware"), "command": t.get("command")}


def _run_curve(run_dir: Path) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from unibtf.model.codec import read_codec_record

    acc = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    loss = acc.Scalars("train/loss")
    val = acc.Scalars("val/mse_x1e4")
    # time 0: one step before the first logged step (its wall time includes that step)
    first = loss[0]
    second = loss[1] if len(loss) > 1 else loss[0]
    t0 = first.wall_time - max(0.0, second.wall_time - first.wall_time)
    pts = [{"step": e.step, "minutes": (e.wall_time - t0) / 60.0, "mse_x1e4": e.value}
           for e in val]
    out = {"label": f"fresh run {run_dir.name}", "points": pts,
           "minutes_from": "TensorBoard wall times of the validation scalars (validation "
                           "time included)"}
    try:
        t = read_codec_record(run_dir)["training"]
        out.update(steps=t["steps"], train_minutes=t["train_seconds"] / 60.0,
                   final_mse_x1e4=t["final_validation_mse_x1e4"], hardware=t.get("hardware"),
                   command=t.get("command"),
                   label=f"fresh run ({t['train_seconds'] / 60:.0f} min budget)")
    except Exception as e:  # a run still going has no model record yet
        out["note"] = f"no final record: {e}"
    return out


def _slope(points, key: str, lo: float, hi: float | None = None) -> float | None:
    sel = [p for p in points if p[key] >= lo and (hi is None or p[key] <= hi)]
    if len(sel) < 3:
        return None
    return float(np.polyfit(np.log([p[key] for p in sel]),
                            np.log([p["mse_x1e4"] for p in sel]), 1)[0])


def run_curves(args) -> None:
    """Part (d): the validation curves of the shipped run and the ``--train-run`` runs."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = _load(out / "diagnosis.json")
    curves = [_shipped_curve()]
    for run in args.train_run or []:
        curves.append(_run_curve(Path(run)))
    for c in curves:
        pts = c["points"]
        half = pts[len(pts) // 2]["minutes"] if pts else 0
        c["slope_vs_minutes_second_half"] = _slope(pts, "minutes", half)
        c["slope_vs_minutes_first_half"] = _slope(pts, "minutes", 0.0, half)
    data["learning_curves"] = curves
    _save(out / "diagnosis.json", data)
    for c in curves:
        print(f"{c['label']}: {len(c['points'])} points, slope vs minutes (first / second "
              f"half) {c['slope_vs_minutes_first_half']} / {c['slope_vs_minutes_second_half']}")


# ------------------------------------------------------------------ tables, figures
def _fmt(v) -> str:
    if v is None:
        return "-"
    v = float(v)
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.3g}"


# one optional table section after another; each if is "is this part in the data?"
def write_tables(data: dict, path: Path) -> None:  # noqa: C901
    """Write the Markdown tables of the parts present in ``data`` to ``path``."""
    mats = data.get("materials", {})
    names = list(mats)
    lines = []
    if names:
        q_tot = mats[names[0]]["pca_total_storage_components_400x400"]
        mean = lambda xs: sum(xs) / len(xs)  # noqa: E731
        lines += ["### (a), (b): MSE x 1e4, all texels x Table 1's 1,024 pairs", "",
                  "| row | " + " | ".join(names) + " | mean |",
                  "|---|" + "---:|" * (len(names) + 1)]

        def row(label, get):
            vals = [get(mats[n]) for n in names]
            ok = [v for v in vals if v is not None]
            lines.append(f"| {label} | " + " | ".join(_fmt(v) for v in vals) + " | "
                         + (_fmt(mean(ok)) if len(ok) == len(vals) else "-") + " |")

        row("shipped encoder latents (Table 1 'Universal (32)')", lambda r: r["encoder"])
        row("(a) latents optimised, decoder frozen", lambda r: r.get("refined", {}).get("mse_x1e4"))
        row(
            "(b) decoder + latents fitted, from shipped",
            lambda r: r.get("fit_from_shipped", {}).get("mse_x1e4"),
        )
        row(
            "(b) decoder + latents fitted, from scratch",
            lambda r: r.get("fit_from_scratch", {}).get("mse_x1e4"),
        )
        for q in sorted({int(x) for r in mats.values() for x in r["pca"]}):
            tag = " (= total storage of k = 32 at 400 x 400)" if q == q_tot else ""
            row(f"PCA per material, {q} components{tag}", lambda r, q=q: r["pca"].get(str(q)))
        lines += ["", "Fraction of the encoder-to-PCA-32 gap closed (1 = reaches PCA-32):", "",
                  "| row | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
        for key, label in (("refined", "(a) decoder frozen"),
                           ("fit_from_shipped", "(b) from shipped"),
                           ("fit_from_scratch", "(b) from scratch")):
            if all(key in mats[n] for n in names):
                vals = [(mats[n]["encoder"] - mats[n][key]["mse_x1e4"])
                        / (mats[n]["encoder"] - mats[n]["pca"]["32"]) for n in names]
                lines.append(f"| {label} | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
        lines += ["", "How each fit stopped (steps, optimisation seconds, converged?, "
                  "log-log slope d log MSE / d log t over the last half of its checks):", "",
                  "| fit | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
        for key in ("refined", "fit_from_shipped", "fit_from_scratch"):
            if all(key in mats[n] for n in names):
                cells = []
                for n in names:
                    f = mats[n][key]
                    s = f["end_slope"]
                    cells.append(f"{f['steps']} st, {f['seconds']:.0f} s, "
                                 f"{'yes' if f['converged'] else 'no'}, "
                                 f"{'-' if s is None else f'{s:.2f}'}")
                lines.append(f"| {key} | " + " | ".join(cells) + " |")
        if all("breakdown" in mats[n] for n in names):
            lines += ["", "### (c) shipped encoder-only error by bin: MSE x 1e4 (share of the "
                      "material's squared error)", ""]
            enc = {n: mats[n]["breakdown"]["encoder"] for n in names}
            for part, title in (("light_theta", "light polar angle theta_l (deg)"),
                                ("view_theta", "view polar angle theta_v (deg)"),
                                ("value_level", "ground-truth linear value")):
                bins = [b["bin"] for b in mats[names[0]]["breakdown"]["encoder"][part]]
                lines += [f"By {title}:", "", "| material | " + " | ".join(bins) + " |",
                          "|---|" + "---:|" * len(bins)]
                for n in names:
                    bs = mats[n]["breakdown"]["encoder"][part]
                    lines.append(f"| {n} | " + " | ".join(
                        f"{_fmt(b['mse_x1e4'])} ({100 * b['share']:.0f} %)" for b in bs) + " |")
                if part == "value_level":
                    shares = [np.mean([enc[n][part][i]["count"] / enc[n]["total"]["count"]
                                       for n in names]) for i in range(len(bins))]
                    lines.append("| share of scored values | "
                                 + " | ".join(f"{100 * sh:.0f} %" for sh in shares) + " |")
                lines.append("")
            if all(len(mats[n]["breakdown"]) > 1 for n in names):
                lines += ["Value-level MSE x 1e4 after each probe (deep shadow / diffuse / "
                          "highlight):", "", "| material | " + " | ".join(
                              mats[names[0]]["breakdown"]) + " |",
                          "|---|" + "---|" * len(mats[names[0]]["breakdown"])]
                for n in names:
                    lines.append(f"| {n} | " + " | ".join(
                        " / ".join(_fmt(b["mse_x1e4"]) for b in v["value_level"])
                        for v in mats[n]["breakdown"].values()) + " |")
                lines.append("")
    for c in data.get("learning_curves", []):
        if c is data["learning_curves"][0]:
            if lines and lines[-1] != "":
                lines.append("")
            lines += ["### (d) learning curves: validation MSE x 1e4 (trainer's periodic "
                      "validation: 64 texels x 1,024 pairs per held-out material, mean)", "",
                      "| run | steps | minutes | first point | last point | final (128 texels, "
                      "all pairs) | slope vs minutes, first half | second half |",
                      "|---|---:|---:|---|---|---:|---:|---:|"]
        p0, p1 = c["points"][0], c["points"][-1]
        lines.append(f"| {c['label']} | {c.get('steps', p1['step'])} | "
                     f"{c.get('train_minutes', p1['minutes']):.1f} | "
                     f"{_fmt(p0['mse_x1e4'])} at step {p0['step']} | "
                     f"{_fmt(p1['mse_x1e4'])} at step {p1['step']} | "
                     f"{_fmt(c.get('final_mse_x1e4'))} | "
                     f"{_fmt(c['slope_vs_minutes_first_half'])} | "
                     f"{_fmt(c['slope_vs_minutes_second_half'])} |")
    path.write_text("\n".join(lines) + "\n")


def write_figures(data: dict, fig_dir: Path) -> list[Path]:
    """Write the diagnosis figures into ``fig_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    mats = data.get("materials", {})
    names = [n for n in mats if "breakdown" in mats[n]]
    if names:
        fig, axes = plt.subplots(1, 4, figsize=(19, 4.4))
        for ax, part, title in ((axes[0], "light_theta", "by light polar angle"),
                                (axes[1], "view_theta", "by view polar angle")):
            for n in names:
                bs = mats[n]["breakdown"]["encoder"][part]
                ax.plot(range(len(bs)), [b["mse_x1e4"] for b in bs], marker="o", label=n)
            ax.set_xticks(range(len(bs)), [b["bin"] for b in bs])
            ax.set_xlabel("ring theta (deg, 0 = normal; elevation = 90 - theta)")
            ax.set_yscale("log")
            ax.set_ylabel("MSE x 1e4 (encoder latents)")
            ax.set_title(title)
        axes[0].legend(fontsize=7)
        ax = axes[2]
        lv = [
            b["bin"].split(" [")[0] for b in mats[names[0]]["breakdown"]["encoder"]["value_level"]
        ]
        w = 0.8 / len(names)
        for i, n in enumerate(names):
            bs = mats[n]["breakdown"]["encoder"]["value_level"]
            ax.bar(np.arange(len(bs)) + i * w, [b["mse_x1e4"] or 0 for b in bs], w, label=n)
        ax.set_xticks(np.arange(len(lv)) + 0.4 - w / 2,
                      [b["bin"].replace(" [", "\n[") for b in
                       mats[names[0]]["breakdown"]["encoder"]["value_level"]], fontsize=8)
        ax.set_yscale("log")
        ax.set_title("by ground-truth linear value")
        ax = axes[3]
        rows = [("encoder", lambda r: r["encoder"]),
                ("(a) decoder frozen", lambda r: r.get("refined", {}).get("mse_x1e4")),
                ("(b) fit from shipped", lambda r: r.get("fit_from_shipped", {}).get("mse_x1e4")),
                ("(b) fit from scratch", lambda r: r.get("fit_from_scratch", {}).get("mse_x1e4")),
                ("PCA 28", lambda r: r["pca"].get("28")), ("PCA 32", lambda r: r["pca"].get("32"))]
        w = 0.8 / len(rows)
        for i, (label, get) in enumerate(rows):
            vals = [get(mats[n]) for n in names]
            if any(v is None for v in vals):
                continue
            ax.bar(np.arange(len(names)) + i * w, vals, w, label=label)
        ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, [n.rstrip("0123456789") for n in names],
                      rotation=30, fontsize=8)
        ax.set_yscale("log")
        ax.set_title("by class: every probe and PCA")
        ax.legend(fontsize=7)
        fig.suptitle("Shipped k = 32 model on the 7 held-out materials: MSE x 1e4 on "
                     "preprocessed values (Table 1 metric), 1,024 texels x 1,024 pairs")
        fig.tight_layout()
        p = fig_dir / "accuracy_breakdown.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    fit_names = [n for n in mats if "fit_from_shipped" in mats[n]]
    if fit_names:
        fig, axes = plt.subplots(1, 3, figsize=(16, 4.4), sharey=True)
        for ax, key, title in (
            (axes[0], "refined", "(a) latents, decoder frozen"),
            (axes[1], "fit_from_shipped", "(b) decoder + latents, from shipped"),
            (axes[2], "fit_from_scratch", "(b) decoder + latents, from scratch"),
        ):
            for n in fit_names:
                h = [x for x in mats[n].get(key, {}).get("history", []) if x["seconds"] > 0]
                if h:
                    line, = ax.plot([x["seconds"] / 60 for x in h], [x["mse_x1e4"] for x in h],
                                    label=n)
                    pca = mats[n]["pca"].get("32")
                    ax.axhline(pca, color=line.get_color(), ls=":", lw=0.8)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("optimisation CPU-minutes (1 thread)")
            ax.set_title(title)
        axes[0].set_ylabel("MSE x 1e4 (256 check texels x 1,024 pairs)")
        axes[0].legend(fontsize=7)
        fig.suptitle("Per-material fits: convergence curves (dotted: PCA, 32 components, per "
                     "material)")
        fig.tight_layout()
        p = fig_dir / "accuracy_fit_curves.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    curves = data.get("learning_curves")
    if curves:
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=True)
        for c in curves:
            pts = c["points"]
            axes[0].plot([p["step"] for p in pts], [p["mse_x1e4"] for p in pts], marker=".",
                         label=c["label"])
            axes[1].plot([p["minutes"] for p in pts], [p["mse_x1e4"] for p in pts], marker=".",
                         label=c["label"])
        for ax, xl in ((axes[0], "training steps"), (axes[1], "training minutes (1 thread)")):
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel(xl)
            ax.grid(True, which="both", alpha=0.3)
        axes[0].set_ylabel("validation MSE x 1e4 (mean of 7 held-out)")
        axes[0].legend(fontsize=8)
        fig.suptitle("Learning curves of the cpu recipe, k = 32 (cosine schedule to each run's "
                     "budget)")
        fig.tight_layout()
        p = fig_dir / "accuracy_learning_curve.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written


def main() -> None:
    """Command line entry: run the parts asked for (module docstring)."""
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--db", default="data/db",
                    help="database folder (its validation split is scored) (default: data/db)")
    ap.add_argument("--out", default="out/accuracy",
                    help="folder for diagnosis.json and tables.md (default: out/accuracy)")
    ap.add_argument("--figures", default="docs/img",
                    help="folder for the accuracy_*.png figures (default: docs/img)")
    ap.add_argument("--parts", nargs="+", default=["a", "b", "c"],
                    choices=["a", "b", "c", "d", "e"],
                    help="which parts to run (default: a b c; d reads training runs)")
    ap.add_argument("--materials", nargs="+", default=None,
                    help="only these held-out materials, e.g. fabric12 (default: all 7)")
    ap.add_argument("--minutes-refine", type=float, default=1.5,
                    help="(a) budget per material for the latent refinement (default: 1.5)")
    ap.add_argument("--minutes-fit", type=float, default=2.0,
                    help="(b) budget per material, fit from the shipped weights (default: 2)")
    ap.add_argument("--minutes-scratch", type=float, default=1.5,
                    help="(b) budget per material, fit from scratch (default: 1.5)")
    ap.add_argument("--train-run", nargs="*", default=None,
                    help="(d) run folders of `unibtf train` (their tb/ and model.json)")
    ap.add_argument("--floor-models", nargs="*", default=[],
                    help="(e) NAME=PATH of trained models (.safetensors, .json or a run folder)")
    ap.add_argument("--floor-steps", type=int, default=600,
                    help="(e) steps of each per-material fit (default: 600)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of every random draw (default: 0)")
    import sys

    args = ap.parse_args()
    args.argv = sys.argv[1:]
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if set(args.parts) & {"a", "b", "c"}:
        run_materials(args)
    if "d" in args.parts:
        run_curves(args)
    if "e" in args.parts:
        run_floors(args)
        if set(args.parts) == {"e"}:
            print(f"wrote {Path(args.out) / 'floors.json'} and {Path(args.out) / 'floors.md'}")
            return
    data = _load(Path(args.out) / "diagnosis.json")
    write_tables(data, Path(args.out) / "tables.md")
    for p in write_figures(data, Path(args.figures)):
        print(f"wrote {p}")
    print(f"wrote {Path(args.out) / 'diagnosis.json'} and {Path(args.out) / 'tables.md'}")


if __name__ == "__main__":
    main()
