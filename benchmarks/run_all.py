"""Run every benchmark and write benchmarks/RESULTS.md (atomically): `make bench`.

Runs, each as a subprocess: bench_gemm.py (the fp32 GEMM roofline), bench_decoder.py,
bench_train_step.py, bench_encode.py, bench_paper_gpu.py (skips without CUDA), and the
scripts of other modules, called as they are: bench_synth.py (procedural database build
time), bench_mitsuba.py (Mitsuba plugin render time) and ubo2014_read.py (UBO2014
reader speed). Our scripts hand back JSON; the others' printed output is quoted.
RESULTS.md states every figure as median (min .. max), its ratio to the roofline of
the same run, and where it stands against the targets of issue 8; RESULTS.json beside it
keeps every raw result (commands, outputs, all figures) it was rendered from.

    .venv/bin/python benchmarks/run_all.py            # full run (~10 min on 2 cores)
    .venv/bin/python benchmarks/run_all.py --quick    # short run (~2 min)
    .venv/bin/python benchmarks/run_all.py --out out/R.md --only gemm decoder
    .venv/bin/python benchmarks/run_all.py --render-only   # RESULTS.md from RESULTS.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from timing import cpu_model, fmt_rate  # noqa: E402
from unibtf.atomic import atomic_write_text  # noqa: E402

DECODER_TARGET, TRAIN_TARGET = 0.8, 0.5

# name -> (script, full-run args, quick args, writes JSON)
PLAN = {
    "gemm": ("bench_gemm.py", ["--threads", "1", "2"], ["--quick", "--threads", "1", "2"], True),
    "decoder": (
        "bench_decoder.py",
        ["--threads", "1", "2", "--sweep", "--compile"],
        ["--quick", "--threads", "1", "2"],
        True,
    ),
    "train": (
        "bench_train_step.py",
        ["--threads", "1", "2", "--sweep"],
        ["--quick", "--threads", "2", "--samples", "6561"],
        True,
    ),
    "encode": (
        "bench_encode.py",
        ["--threads", "2"],
        ["--quick", "--repeats", "1", "--threads", "2"],
        True,
    ),
    "paper_gpu": ("bench_paper_gpu.py", [], ["--quick"], True),
    "synth": ("bench_synth.py", [], [], False),
    "mitsuba": (
        "bench_mitsuba.py",
        ["--repeats", "3"],
        ["--repeats", "1", "--size", "64", "--spp", "4"],
        False,
    ),
    "ubo2014_read": (
        "ubo2014_read.py",
        ["--repeats", "3"],
        ["--size", "100", "--repeats", "2"],
        False,
    ),
}


def run(name: str, quick: bool, tmp: Path) -> dict:
    """Run benchmark ``name`` (quick or full arguments) and return its result."""
    script, full, short, has_json = PLAN[name]
    args = list(short if quick else full)
    out_json = tmp / f"{name}.json"
    if has_json:
        args += ["--json", str(out_json)]
    cmd = [sys.executable, str(HERE / script)] + args
    shown = " ".join([".venv/bin/python", f"benchmarks/{script}"] + (short if quick else full))
    print(f"[run_all] {shown}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(HERE) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=HERE.parent)
    res = {"command": shown, "seconds": time.perf_counter() - t0, "rc": p.returncode,
           "stdout": _unrooted(p.stdout.strip(), tmp),
           "stderr": _unrooted(p.stderr.strip(), tmp)[-2000:]}
    if has_json and p.returncode == 0 and out_json.exists():
        res["data"] = json.loads(out_json.read_text())
    sys.stderr.write(p.stdout)
    return res


def _unrooted(text: str, tmp: Path) -> str:
    """A script's output as RESULTS.json keeps it: paths in the checkout relative to it, files in
    this run's temporary folder by their names (the scripts record their own commands so)."""
    return text.replace(f"{HERE.parent}{os.sep}", "").replace(f"{tmp}{os.sep}", "")


def _machine_line(m: dict) -> str:
    la = m["load_average_1_5_15"]
    return (f"{m['date']}, {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
            f"{m['threads']} thread(s), load average {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f}")


def _status(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def _failed(r: dict) -> list[str]:
    return [f"Failed (exit {r['rc']}): `{r['command']}`", "", "```", r["stderr"][-1500:], "```", ""]


def _upper(k: dict) -> str:
    """' (upper quartile x)' where the run recorded it."""
    q = k.get("ratio_upper_quartile")
    return "" if q is None else f" (upper quartile {q:.2f})"


def _head(title: str, r: dict, *intro: str) -> list[str]:
    """A section's title, the command it ran, and its intro paragraphs."""
    out = [f"## {title}", "", f"Command: `{r['command']}`", ""]
    for paragraph in intro:
        out += [paragraph, ""]
    return out


def _run_line(run: dict) -> str:
    """One measured run: its machine line and the roofline of the same run."""
    return (f"{_machine_line(run['machine'])}; roofline "
            f"{fmt_rate(run['roofline_flops'], 'GFLOP/s', 1e9, 1)}")


def section_gemm(r):
    """The report section of the GEMM roofline run."""
    out = _head("fp32 GEMM rate (the roofline)", r,
                "The roofline is the fastest of torch's fp32 GEMM backends on 2048 x 2048 "
                "matrices (MKL's `torch.mm`, oneDNN's matmul; chosen per run, both listed). "
                "The FMA loop is the cores' register-only fp32 rate (the native kernels' 24 "
                "independent FMA chains, one OpenMP thread per core): a cross-check that "
                "the roofline runs near the cores' FMA rate.")
    if "data" not in r:
        return out + _failed(r)
    for run in r["data"]["runs"]:
        backend = run.get("roofline", {}).get("backend", "torch.mm")
        out += [f"- {_machine_line(run['machine'])}",
                f"  - roofline ({backend}, 2048 x 2048 fp32): "
                f"{fmt_rate(run['roofline_flops'], 'GFLOP/s', 1e9, 1)}"]
        if run.get("fma_peak_flops"):
            peak = run["fma_peak_flops"]
            out.append(f"  - register-only FMA loop: {fmt_rate(peak, 'GFLOP/s', 1e9, 1)}; "
                       f"roofline / loop = {run['roofline_flops']['median'] / peak['median']:.2f}")
        for name, s in run["shapes"].items():
            out.append(f"  - `{name}`: {fmt_rate(s, 'GFLOP/s', 1e9, 1)} "
                       f"= {s['ratio_to_roofline']:.2f} x roofline")
    return out + [""]


def section_decoder(r):
    """The report section of the decoder throughput run."""
    out = _head("Decoder throughput (batch 65,536, cpu preset, k = 32)", r,
                "fast = `codec.decode_preprocessed` (the native kernels where they load); "
                "torch path = its torch implementation (`native=False`); native / torch path, "
                "chunk N = that implementation at N rows per chunk. "
                "Ratio = 2 x macs_per_eval (37,842) x evals/s / the roofline sampled just before "
                f"each timed call, median over rounds (upper quartile in brackets: a quarter "
                f"of the rounds reached at least that). Target >= {DECODER_TARGET}, judged on "
                "the median.")
    if "data" not in r:
        return out + _failed(r)
    for run in r["data"]["runs"]:
        out.append(f"- {_run_line(run)}; fast vs reference "
                   f"max |diff| {run['max_abs_diff_fast_vs_reference']:.1e}")
        for name, k in run["kernels"].items():
            mark = ""
            if name.startswith("fast (decode"):
                mark = f" -> target {_status(k['ratio_to_roofline'] >= DECODER_TARGET)}"
            out.append(f"  - {name}: {fmt_rate(k['evals_per_s'], 'M evals/s', 1e6, 3)}, "
                       f"ratio {k['ratio_to_roofline']:.3f}{_upper(k)}{mark}")
        if "compile_seconds" in run:
            c = run["compile_seconds"]
            out.append(f"  - torch.compile of the reference: compile time "
                       f"{c if isinstance(c, str) else f'{c:.1f} s'} (paid once per process)")
    return out + [""]


def section_train(r):
    """The report section of the training step run."""
    out = _head("Training step (`cpu` model preset + `cpu` recipe)", r,
                "Batch 64 ABRDFs, 1,024-pair encoder pool, 256 loss pairs per ABRDF, fused "
                "Adam + clipping; samples/s counts pool + loss samples per ABRDF (1,280). "
                "FLOPs = 3 x forward (angular MLP on the pool, pooling GEMMs, head, decoder on "
                "B x L with its first layer's latent part once per ABRDF, as computed; the "
                "nominal count, latent part on every row, in brackets). Step = the shipped "
                "step (decoder loss fused, `unibtf.model.decoder_training`: the native pass); "
                "autograd = the same step with the decoder loss through plain autograd; torch "
                "fused pass = the same step with the fused pass in torch ops; native / torch "
                "chunk N = that pass at N rows per chunk; "
                "naive = the angular MLP once per ABRDF. Ratios: median over rounds (upper "
                f"quartile in brackets). Target >= {TRAIN_TARGET} of the roofline, judged on "
                "the median.")
    if "data" not in r:
        return out + _failed(r)
    for run in r["data"]["runs"]:
        s = run["step"]
        nominal = run.get("nominal_flops_per_step")
        out += [f"- n = {run['samples']:,}: {_run_line(run)}; "
                f"{run['flops_per_step'] / 1e9:.2f} GFLOP per step"
                + (f" ({nominal / 1e9:.2f} nominal)" if nominal else ""),
                f"  - step ({'native' if run.get('native') == 'loaded' else 'torch'} fused decoder "
                f"pass, chunk {run.get('train_chunk', '?')}): "
                f"{fmt_rate(s['abrdfs_per_s'], 'ABRDFs/s')}, "
                f"{fmt_rate(s['samples_per_s'], 'samples/s')}, ratio "
                f"{s['ratio_to_roofline']:.2f}{_upper(s)} -> target "
                f"{_status(s['ratio_to_roofline'] >= TRAIN_TARGET)}"]
        variants = [k for k in run if k in ("autograd", "torch fused pass") or "chunk " in k]
        for name in variants:
            v = run[name]
            out.append(f"  - {name}: {fmt_rate(v['abrdfs_per_s'], 'ABRDFs/s')}, ratio "
                       f"{v['ratio_to_roofline']:.2f}")
        if "speedup_over_autograd_decoder" in run:
            out.append(f"  - speed-up of the fused decoder pass over autograd: "
                       f"{run['speedup_over_autograd_decoder']:.2f}x")
        if "speedup_over_torch_fused_pass" in run:
            out.append(f"  - speed-up of the native fused pass over the torch one: "
                       f"{run['speedup_over_torch_fused_pass']:.2f}x")
        out.append(f"  - naive (angular MLP per texel): "
                   f"{fmt_rate(run['naive']['abrdfs_per_s'], 'ABRDFs/s', digits=1)}; "
                   f"speed-up of the shared angular pass: {run['speedup_over_naive']:.1f}x")
    return out + [""]


def section_encode(r):
    """The report section of the encode throughput run."""
    out = _head("Encode throughput (22,801 samples)", r,
                "Peak memory = peak RSS of the subprocess that encodes (before encoding: the "
                "data and the interpreter).")
    if "data" not in r:
        return out + _failed(r)
    names = {"direct": "direct path (`encode_btf`, ArrayBtf 32 x 32)",
             "compressed": "compressed-domain path (log-domain DFMF, `encode_material`, 32 x 32)",
             "target": "400 x 400 x 22,801 factorised UBO2014 (DFMF, rank 32), end to end"}
    target_s = r["data"]["target_seconds"]  # bench_encode.TARGET_SECONDS
    for run in r["data"]["runs"]:
        line = (f"- {names[run['kind']]}: {fmt_rate(run['texels_per_s'], 'texels/s')}, "
                f"{fmt_rate(run['seconds'], 's', digits=2)} per material, peak RSS "
                f"{run['peak_rss_mib']:.0f} MiB (before {run['rss_before_mib']:.0f}), path "
                f"{', '.join(run['paths'])}; {_machine_line(run['machine'])}")
        if run["kind"] == "target":
            line += (f" -> target < {target_s:.0f} s "
                     f"{_status(run['seconds']['median'] < target_s)}")
        out.append(line)
    return out + [""]


def section_gpu(r):
    """The report section of the GPU run (or why it did not run)."""
    out = _head("`paper` configuration on a GPU", r)
    d = r.get("data")
    if d is None:
        return out + _failed(r)
    if "skipped" in d:
        return out + [f"Not measured: {d['skipped']}. No GPU machine was lent to this task; "
                      "the script runs the measurement wherever CUDA is available.", ""]
    return out + [f"- device {d['device']}, {d['machine']['date']}",
                  f"- roofline fp32 GEMM: {fmt_rate(d['roofline_flops'], 'TFLOP/s', 1e12, 1)}",
                  f"- training: {fmt_rate(d['train_abrdfs_per_s'], 'ABRDFs/s', digits=1)}",
                  f"- encode: {fmt_rate(d['encode_texels_per_s'], 'texels/s')}",
                  f"- decode: {fmt_rate(d['decode_evals_per_s'], 'M evals/s', 1e6, 1)} "
                  f"(ratio {d['decode_ratio_to_roofline']:.2f})", ""]


def section_quoted(title, r):
    """A report section that quotes a script's output under ``title``."""
    out = [f"## {title}", "", f"Command: `{r['command']}` ({r['seconds']:.0f} s)", ""]
    if r["rc"] != 0:
        return out + _failed(r)
    return out + ["```", r["stdout"], "```", ""]


def render(results: dict, quick: bool, started: str, load0) -> str:
    """The Markdown report of all ``results``."""
    lines = ["# unibtf benchmarks", "",
             f"Generated by `.venv/bin/python benchmarks/run_all.py{' --quick' if quick else ''}` "
             f"(`make bench`), started {started}, on {cpu_model()} with "
             f"{len(os.sched_getaffinity(0))} cores; load average at start "
             f"{load0[0]:.1f} / {load0[1]:.1f} / {load0[2]:.1f}. Figures are median (min .. max) "
             "over repeats. The machine may be shared: every ratio divides each timed call's "
             "rate by the GEMM roofline sampled just before it (interleaved; the timed call "
             "follows an untimed warm-up call), median over rounds, so that load depresses "
             "both. See benchmarks/README.md for what each script measures and for this "
             "VM's interference.", ""]
    makers = {
        "gemm": section_gemm,
        "decoder": section_decoder,
        "train": section_train,
        "encode": section_encode,
        "paper_gpu": section_gpu,
        "synth": lambda r: section_quoted("Procedural database build (bench_synth.py)", r),
        "mitsuba": lambda r: section_quoted("Mitsuba plugin render time (bench_mitsuba.py)", r),
        "ubo2014_read": lambda r: section_quoted("UBO2014 reader speed (ubo2014_read.py)", r),
    }
    for name, r in results.items():
        lines += makers[name](r)
    lines += [f"Total benchmark time: {sum(r['seconds'] for r in results.values()):.0f} s.", ""]
    return "\n".join(lines)


def main():
    """Command line entry: run the benchmarks and write RESULTS.md / RESULTS.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run of every script")
    ap.add_argument("--only", nargs="+", choices=list(PLAN), default=None)
    ap.add_argument("--out", default=str(HERE / "RESULTS.md"),
                    help="the Markdown report; the raw results go beside it as .json")
    ap.add_argument("--render-only", action="store_true",
                    help="measure nothing: rewrite the report from the .json of an earlier run")
    args = ap.parse_args()
    raw = Path(args.out).with_suffix(".json")
    if args.render_only:
        saved = json.loads(raw.read_text())
        atomic_write_text(args.out, render(saved["results"], saved["quick"], saved["started"],
                                           saved["load_average_at_start"]))
        print(f"wrote {args.out} from {raw}", file=sys.stderr)
        return
    started = datetime.datetime.now().astimezone().isoformat(timespec="seconds")
    load0 = os.getloadavg()
    results = {}
    with tempfile.TemporaryDirectory(prefix="unibtf_bench_") as d:
        for name in args.only or PLAN:
            results[name] = run(name, args.quick, Path(d))
    atomic_write_text(raw, json.dumps({"started": started, "quick": args.quick,
                                       "load_average_at_start": load0, "results": results},
                                      indent=1, default=float) + "\n")
    atomic_write_text(args.out, render(results, args.quick, started, load0))
    print(f"wrote {args.out} and {raw}", file=sys.stderr)
    failed = [n for n, r in results.items() if r["rc"] != 0]
    if failed:
        raise SystemExit(f"benchmarks failed: {', '.join(failed)} (see {args.out})")


if __name__ == "__main__":
    main()
