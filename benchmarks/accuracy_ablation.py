r"""Ablations at equal CPU time (issue 18): one change to the shipped model or recipe a run.

Each variant is the shipped ``cpu`` model (m = 128, angular 4 x 128, encoder 128,
decoder 4 x 106, k = 32) with some fields changed, trained with the ``cpu`` recipe for
the same minutes on one thread from the same seed on the same database. Reported per
variant: steps reached, the trainer's final validation (MSE x 1e4 on preprocessed
values at all pairs, 128 fixed texels of each of the 7 held-out materials: the model
card's metric), and the decoder's speed (evaluations per second, batch 65,536, on this
machine's default decoder path), because a renderer pays for every neuron.

    python benchmarks/accuracy_ablation.py --db data/db --out out/ablation \
        --variant baseline --minutes 12
    python benchmarks/accuracy_ablation.py --out out/ablation --report   # the table

Equal *CPU* time (``--cpu-minutes``, the second round's protocol): ``--minutes`` is the
trainer's wall-clock budget, which a machine shared with other jobs turns into fewer
steps. With ``--cpu-minutes B`` each variant first calibrates its process CPU seconds
per step (after a throwaway run that pays the process's one-time costs, a run of
`CALIBRATION_WARMUP` steps and one of `CALIBRATION_WARMUP` + `CALIBRATION_STEPS`, all
without validation, 1 thread: their difference over `CALIBRATION_STEPS`), then trains
``steps = B * 60 / (CPU s per step)`` steps with
``train(..., steps=N)`` (the cosine schedule then spans exactly those steps):

    OMP_NUM_THREADS=1 python benchmarks/accuracy_ablation.py --db data/db \
        --out out/ablation_cpu --variant fourier4 --cpu-minutes 8

Variants (``--list`` prints them): `VARIANTS` change the architecture, `RECIPE_VARIANTS`
the recipe.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

VARIANTS: dict[str, tuple[str, dict]] = {
    "baseline": ("the shipped cpu model", {}),
    "wide": ("decoder 4 x 212 (2x wider: ~4x the decoder FLOPs)", {"decoder_hidden": 212}),
    "deep": ("decoder 8 x 106 (2x deeper)", {"decoder_layers": 8}),
    "m800": ("angular width m = 800 (the paper's encoder) with the cpu decoder",
             {"angular_width": 800}),
    "narrow": ("decoder 4 x 64", {"decoder_hidden": 64}),
    "fourier4": ("directions as s(l), s(v) + sin/cos at 4 octaves (36 inputs)",
                 {"direction_encoding": "fourier", "direction_frequencies": 4}),
    "fourier8": ("directions as s(l), s(v) + sin/cos at 8 octaves (68 inputs)",
                 {"direction_encoding": "fourier", "direction_frequencies": 8}),
    "half4": ("fourier4 of s(l), s(v), s(half), s(difference) (72 inputs)",
              {"direction_encoding": "half", "direction_frequencies": 4}),
    "basis": ("basis decoder: MLP(s(l), s(v)) 4 x 106 -> 3 (k + 1) basis values, RGB "
              "linear in z", {"decoder_kind": "basis"}),
    "basis64": ("basis decoder, MLP 3 x 64", {"decoder_kind": "basis", "decoder_hidden": 64,
                                              "decoder_layers": 3}),
    "basis256": ("basis decoder, M = 256 basis functions, coefficients MLP z -> 106 -> 256",
                 {"decoder_kind": "basis", "basis_size": 256}),
    "basis_half4": ("basis decoder on half4's direction features",
                    {"decoder_kind": "basis", "direction_encoding": "half",
                     "direction_frequencies": 4}),
}
"""Architecture variants: `CodecConfig` fields changed from the ``cpu`` preset."""

COMBINED_VARIANTS: dict[str, tuple[str, dict, dict]] = {
    "basis_allpairs": ("basis decoder (M = k), the loss on every measured pair (one GEMM)",
                       {"decoder_kind": "basis"}, {"loss_pairs": 1 << 20}),
    "basis256_allpairs": ("basis decoder, M = 256, the loss on every measured pair",
                          {"decoder_kind": "basis", "basis_size": 256},
                          {"loss_pairs": 1 << 20}),
}
"""Variants changing both: (description, `CodecConfig` fields, `TrainRecipe` fields)."""


def variant_fields(name: str) -> tuple[str, dict, dict]:
    """(description, architecture fields, recipe overrides) of any variant."""
    if name in COMBINED_VARIANTS:
        return COMBINED_VARIANTS[name]
    if name in VARIANTS:
        return VARIANTS[name][0], VARIANTS[name][1], {}
    return RECIPE_VARIANTS[name][0], {}, RECIPE_VARIANTS[name][1]

RECIPE_VARIANTS: dict[str, tuple[str, dict]] = {
    "loss1024": ("loss on 1,024 pairs per ABRDF (4x the recipe's 256)", {"loss_pairs": 1024}),
    "lr5e-3": ("peak learning rate 5e-3 (the recipe's 2e-3)", {"lr": 5e-3}),
    "l2": ("squared-error loss (the metric's; the recipe's is L1)", {"loss": "l2"}),
}
"""Recipe variants: `TrainRecipe` fields changed from the ``cpu`` recipe, shipped model."""


def decoder_evals_per_second(codec, batch: int = 65536, rounds: int = 5) -> float:
    """Median decoder evaluations per second at ``batch`` rows (latent + 2 directions)."""
    import statistics

    import torch

    g = torch.Generator().manual_seed(0)
    z = torch.randn(batch, codec.latent_size, generator=g) * 0.05
    d = torch.nn.functional.normalize(torch.rand(batch, 3, generator=g) + 0.1, dim=1)
    codec.decode(z[:1024], d[:1024], d[:1024])  # warm-up
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        codec.decode(z, d, d)
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


CALIBRATION_WARMUP = 10
"""Steps of the first calibration run (paid by both runs, so cancelled)."""
CALIBRATION_STEPS = 40
"""Extra steps of the second calibration run: the steps timed."""


def torch_decoder_evals_per_second(codec, batch: int = 65536, rounds: int = 5) -> float:
    """Median decoder evaluations per second at ``batch`` rows on the torch fast path
    (preprocessed values: the decoder alone, every encoding; `Decoder._forward_fast` with
    ``native=False``)."""
    import statistics

    import torch

    g = torch.Generator().manual_seed(0)
    z = torch.randn(batch, codec.latent_size, generator=g) * 0.05
    s = torch.rand(batch, 4, generator=g) * 1.2 - 0.6
    dec = codec.decoder
    if dec.kind == "basis":  # torch only: its forward is the torch path
        def run(zz, ss):
            return dec(zz, ss[:, :2], ss[:, 2:])
    else:
        def run(zz, ss):
            return dec._forward_fast(zz, ss[:, :2], ss[:, 2:], native=False)
    with torch.inference_mode():
        run(z[:1024], s[:1024])  # warm-up
        times = []
        for _ in range(rounds):
            t0 = time.perf_counter()
            run(z, s)
            times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def decoder_speeds(names, batch: int = 65536, rounds: int = 7) -> dict[str, dict]:
    """Per variant: decoder evaluations per *CPU* second (1 thread, process time, so that
    other jobs on a shared machine do not count) at ``batch`` rows, torch fast path and,
    for the stereographic encoding, the native kernels; median over ``rounds`` rounds,
    the variants interleaved round by round. Random weights (the cost does not depend on
    them)."""
    import statistics

    import torch

    from unibtf.model.codec import UniversalCodec

    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    z = torch.randn(batch, 32, generator=g) * 0.05
    s = torch.rand(batch, 4, generator=g) * 1.2 - 0.6
    decoders = {n: UniversalCodec(_variant_setup(n)[0]).eval().decoder for n in names}
    paths = [(n, False) for n in names] + [(n, None) for n in names
                                             if decoders[n].direction_encoding == "stereographic"]
    times: dict = {key: [] for key in paths}
    with torch.inference_mode():
        for n, native in paths:  # warm-up
            decoders[n]._forward_fast(z[:4096], s[:4096, :2], s[:4096, 2:], native=native)
        for _ in range(rounds):
            for n, native in paths:
                t0 = time.process_time()
                decoders[n]._forward_fast(z, s[:, :2], s[:, 2:], native=native)
                times[(n, native)].append(time.process_time() - t0)
    out: dict[str, dict] = {}
    for (n, native), t in times.items():
        key = "torch" if native is False else "default"
        out.setdefault(n, {"macs_per_eval": decoders[n].macs_per_eval()})[key] = \
            batch / statistics.median(t)
    return out


def _variant_setup(name: str):
    """(CodecConfig, recipe overrides, description) of a variant."""
    from unibtf.model import model_preset
    from unibtf.model.codec import CodecConfig

    base = model_preset("cpu", 32)
    description, arch, overrides = variant_fields(name)
    config = CodecConfig(**{**base.to_dict(), **arch})
    return config, overrides, description


def calibrate_cpu_per_step(tset, config, overrides: dict, seed: int, scratch: Path) -> float:
    """Process CPU seconds per training step of this variant (module docstring)."""
    from unibtf.train import train

    quiet = {"validation_interval": 10 ** 9, "final_validation_texels": 1,
             "checkpoint_minutes": 1e6}
    cpu = []
    # the first run pays one-time costs (kernel loading, allocator and oneDNN warm-up:
    # measured 7 CPU s, which made a first 10-step run cost more than 40 steps more)
    for steps in (CALIBRATION_WARMUP, CALIBRATION_WARMUP,
                  CALIBRATION_WARMUP + CALIBRATION_STEPS):
        t0 = time.process_time()
        train(tset, scratch / f"calibrate{steps}", recipe="cpu", model=config, steps=steps,
              seed=seed, progress=False, **{**overrides, **quiet})
        cpu.append(time.process_time() - t0)
    return (cpu[2] - cpu[1]) / CALIBRATION_STEPS


def relative_step_costs(db: Path, names: list[str], seed: int = 0, rounds: int = 3,
                        steps: int = 30) -> dict[str, float]:
    """Process CPU seconds per training step of each variant, measured *interleaved* in one
    process (a warm-up run each, then ``rounds`` rounds of a 10-step and a 10 + ``steps``
    step run of every variant in turn; per variant the median of the differences), so
    that the variants share the machine's conditions: a calibration taken at another
    moment on a shared machine was measured 0.7-1.3x off (module docstring)."""
    import statistics

    import torch

    from unibtf.train import train
    from unibtf.train.data import TrainingSet
    from unibtf.train.recipes import recipe

    torch.set_num_threads(1)
    quiet = {"validation_interval": 10 ** 9, "final_validation_texels": 1,
             "checkpoint_minutes": 1e6}
    tset = TrainingSet.from_database(db, recipe("cpu"), seed)
    setups = {n: _variant_setup(n) for n in names}
    scratch = Path("out") / "ablation_relative_cost"

    def run(n, k):
        config, overrides, _ = setups[n]
        t0 = time.process_time()
        train(tset, scratch / n, recipe="cpu", model=config, steps=k, seed=seed,
              progress=False, **{**overrides, **quiet})
        return time.process_time() - t0

    for n in names:
        run(n, 10)
    diffs: dict[str, list[float]] = {n: [] for n in names}
    for _ in range(rounds):
        for n in names:
            diffs[n].append((run(n, 10 + steps) - run(n, 10)) / steps)
    return {n: statistics.median(d) for n, d in diffs.items()}


def run_variant_cpu(db: Path, out: Path, name: str, cpu_minutes: float, seed: int,
                    steps: int | None = None) -> dict:
    """Train ``name`` for ``cpu_minutes`` of calibrated process CPU time (1 thread), or for
    ``steps`` steps where given (set from `relative_step_costs`)."""
    import shutil

    import torch

    from unibtf.train import train
    from unibtf.train.data import TrainingSet
    from unibtf.train.recipes import recipe

    torch.set_num_threads(1)
    config, overrides, description = _variant_setup(name)
    rec = recipe("cpu", **overrides)
    tset = TrainingSet.from_database(db, rec, seed)
    if steps is None:
        scratch = out / f"{name}_calibration"
        per_step = calibrate_cpu_per_step(tset, config, overrides, seed, scratch)
        shutil.rmtree(scratch, ignore_errors=True)
        steps = int(cpu_minutes * 60.0 / per_step)
    else:
        per_step = cpu_minutes * 60.0 / steps
    t0, w0 = time.process_time(), time.monotonic()
    codec = train(tset, out / name, recipe="cpu", model=config, steps=steps, seed=seed,
                  progress=False, **overrides)
    cpu_seconds, wall = time.process_time() - t0, time.monotonic() - w0
    rec_ = codec.training_record
    native = config.direction_encoding == "stereographic" and config.decoder_kind == "mlp"
    result = {"variant": name, "description": description, "config": config.to_dict(),
              "recipe_overrides": overrides, "parameters": config.parameter_count(),
              "protocol": "cpu", "cpu_minutes": cpu_minutes,
              "cpu_seconds_per_step": round(per_step, 5), "steps": rec_["steps"],
              "epochs": round(rec_["epochs"], 2),
              "process_cpu_seconds": round(cpu_seconds, 1),
              "budget_cpu_seconds": round(steps * per_step, 1), "wall_seconds": round(wall, 1),
              "training_path": "native" if native else "torch",
              "validation_mse_x1e4": rec_["final_validation_mse_x1e4"],
              "per_material": rec_["validation_mse_x1e4"],
              "decoder_evals_per_s": round(decoder_evals_per_second(codec)),
              "torch_decoder_evals_per_s": round(torch_decoder_evals_per_second(codec)),
              "decoder_macs_per_eval": codec.decoder.macs_per_eval(),
              "cpu": platform.processor() or platform.machine(), "threads": 1}
    (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def run_variant(db: Path, out: Path, name: str, minutes: float, seed: int) -> dict:
    """Train variant ``name`` for ``minutes`` on ``db`` and return its result record."""
    import torch

    from unibtf.model import model_preset
    from unibtf.model.codec import CodecConfig
    from unibtf.train import train

    torch.set_num_threads(1)
    base = model_preset("cpu", 32)
    description, arch, overrides = variant_fields(name)
    config = CodecConfig(**{**base.to_dict(), **arch})
    t0 = time.process_time()
    codec = train(db, out / name, recipe="cpu", model=config, minutes=minutes, seed=seed,
                  progress=False, **overrides)
    cpu_seconds = time.process_time() - t0
    rec = codec.training_record
    result = {"variant": name, "description": description, "config": config.to_dict(),
              "recipe_overrides": overrides,
              "parameters": config.parameter_count(), "minutes": minutes,
              "steps": rec["steps"], "epochs": round(rec["epochs"], 2),
              "train_seconds": rec["train_seconds"], "process_cpu_seconds": round(cpu_seconds, 1),
              "validation_mse_x1e4": rec["final_validation_mse_x1e4"],
              "per_material": rec["validation_mse_x1e4"],
              "decoder_evals_per_s": round(decoder_evals_per_second(codec)),
              "cpu": platform.processor() or platform.machine(), "threads": 1}
    (out / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    return result


def report(out: Path) -> str:
    """The Markdown table of the finished variants' records under ``out``."""
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("*.json"))
            if p.name not in ("decoder_speed.json", "step_costs.json")]
    if rows and all(r.get("protocol") == "cpu" for r in rows):
        speed, costs = out / "decoder_speed.json", out / "step_costs.json"
        return report_cpu(rows, json.loads(speed.read_text()) if speed.is_file() else None,
                          json.loads(costs.read_text()) if costs.is_file() else None)
    order = list(VARIANTS) + list(RECIPE_VARIANTS) + list(COMBINED_VARIANTS)
    rows.sort(key=lambda r: order.index(r["variant"]) if r["variant"] in order else 99)
    base = next((r for r in rows if r["variant"] == "baseline"), None)
    lines = ["| variant | what | steps | validation MSE x 1e4 | vs baseline | decoder M evals/s |",
             "|---|---|---:|---:|---:|---:|"]
    for r in rows:
        rel = (
            "" if base is None else f"{r['validation_mse_x1e4'] / base['validation_mse_x1e4']:.2f}x"
        )
        lines.append(f"| {r['variant']} | {r['description']} | {r['steps']:,} | "
                     f"{r['validation_mse_x1e4']:.0f} | {rel} | "
                     f"{r['decoder_evals_per_s'] / 1e6:.2f} |")
    return "\n".join(lines)


def report_cpu(rows: list[dict], speeds: dict | None = None,
               costs: dict | None = None) -> str:
    """The ``--cpu-minutes`` table: steps, CPU, per-material validation, decoder speed
    (from ``speeds``, `decoder_speeds`' evals per CPU second, where given; else the
    wall-clock evals/s each run measured after training) and CPU s per step (from
    ``costs``, `relative_step_costs`, where given; else each run's own)."""
    order = list(VARIANTS) + list(RECIPE_VARIANTS) + list(COMBINED_VARIANTS)
    rows.sort(key=lambda r: order.index(r["variant"]) if r["variant"] in order else 99)
    base = next((r for r in rows if r["variant"] == "baseline"), None)
    names = list(rows[0]["per_material"])
    lines = ["| variant | what | CPU s / step | steps | steps x CPU s / step | "
             + " | ".join(names) + " | **mean** | vs baseline | geometric mean of the "
             "per-material ratios (better on) | decoder MACs | "
             "torch-path M evals/s | default-path M evals/s |",
             "|---|---|---:|---:|---:|" + "---:|" * len(names) + "---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        rel = (
            "" if base is None else f"{r['validation_mse_x1e4'] / base['validation_mse_x1e4']:.2f}x"
        )
        per = " | ".join(f"{r['per_material'][n]:.0f}" for n in names)
        geo = ""
        if base is not None:
            ratios = [r["per_material"][n] / base["per_material"][n] for n in names]
            g = math.exp(sum(math.log(x) for x in ratios) / len(ratios))
            geo = f"{g:.2f}x ({sum(x < 1 for x in ratios)} of {len(ratios)})"
        if (costs or {}).get(r["variant"]) is not None:
            r = {**r, "cpu_seconds_per_step": costs[r["variant"]]}
        sp = (speeds or {}).get(r["variant"])
        if sp is not None:
            r = {**r, "torch_decoder_evals_per_s": sp["torch"],
                 "decoder_evals_per_s": sp.get("default", sp["torch"])}
        lines.append(f"| {r['variant']} | {r['description']} | {r['cpu_seconds_per_step']:.3f} | "
                     f"{r['steps']:,} | {r['steps'] * r['cpu_seconds_per_step']:.0f} | {per} | "
                     f"**{r['validation_mse_x1e4']:.0f}** | {rel} | {geo} | "
                     f"{r['decoder_macs_per_eval']:,} | "
                     f"{r['torch_decoder_evals_per_s'] / 1e6:.2f} | "
                     f"{r['decoder_evals_per_s'] / 1e6:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Command line entry: run or report the ablations (module docstring)."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 2)[2])
    p.add_argument("--db", type=Path, default=Path("data/db"), help="training database")
    p.add_argument("--out", type=Path, default=Path("out/ablation"), help="results folder")
    p.add_argument("--variant",
                   choices=sorted(VARIANTS) + sorted(RECIPE_VARIANTS) + sorted(COMBINED_VARIANTS),
                   help="the variant to train")
    p.add_argument("--minutes", type=float, default=12.0, help="training minutes (1 thread)")
    p.add_argument("--cpu-minutes", type=float, default=None,
                   help="train for this many calibrated process CPU minutes instead of "
                        "--minutes of wall clock (module docstring)")
    p.add_argument("--seed", type=int, default=0, help="seed of every run")
    p.add_argument("--report", action="store_true", help="print the table of finished runs")
    p.add_argument("--steps", type=int, default=None,
                   help="with --cpu-minutes: train exactly this many steps (the budget's "
                        "steps from --relative-cost) instead of calibrating")
    p.add_argument("--relative-cost", nargs="*", metavar="VARIANT",
                   help="CPU s per step of these variants, interleaved in one process; "
                        "written to OUT/step_costs.json")
    p.add_argument("--speed", nargs="*", metavar="VARIANT",
                   help="decoder evals per CPU second of these variants (1 thread, torch and "
                        "native paths), written to OUT/decoder_speed.json")
    p.add_argument("--list", action="store_true", help="list the variants")
    a = p.parse_args(argv)
    if a.list:
        for k in [*VARIANTS, *RECIPE_VARIANTS, *COMBINED_VARIANTS]:
            d, arch, rec = variant_fields(k)
            print(f"{k}: {d} {arch} {rec}")
        return 0
    a.out.mkdir(parents=True, exist_ok=True)
    if a.relative_cost:
        costs = relative_step_costs(a.db, a.relative_cost, a.seed)
        (a.out / "step_costs.json").write_text(json.dumps(costs, indent=1) + "\n")
        print(json.dumps(costs))
        return 0
    if a.speed:
        speeds = decoder_speeds(a.speed)
        (a.out / "decoder_speed.json").write_text(json.dumps(speeds, indent=1) + "\n")
        for n, r in speeds.items():
            print(f"{n}: {r['macs_per_eval']:,} MACs, torch {r['torch'] / 1e6:.3f} M evals/CPU s"
                  + (f", default {r['default'] / 1e6:.3f}" if "default" in r else ""))
        return 0
    if a.variant:
        r = run_variant(a.db, a.out, a.variant, a.minutes, a.seed) if a.cpu_minutes is None \
            else run_variant_cpu(a.db, a.out, a.variant, a.cpu_minutes, a.seed, a.steps)
        print(json.dumps({k: r[k] for k in ("variant", "steps", "validation_mse_x1e4",
                                            "decoder_evals_per_s")}))
    if a.report or not a.variant:
        print(report(a.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
