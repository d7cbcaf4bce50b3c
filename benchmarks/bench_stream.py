"""Training from disk vs. from memory: steps/s and peak RSS of the same recipe on the same
data, with the preprocessed values held in memory or streamed from the on-disk cache
(`unibtf.train.stream`) under a RAM cap.

Data: procedural materials (`unibtf.synth.make_material`, classes in turn, ``--texels``
square) at rings81 (6,561 pairs) or UBO2014 (22,801), written as containers with a
database.json into ``--db`` (built once, reused). Model preset ``cpu`` (k = 32) and
recipe ``cpu`` (batch 64, 1,024-pair pool, 256 loss pairs, Adam, clipping); one step =
`TrainingSet.batch` + `batch_values` + `step_inputs` + forward + backward + clip + Adam,
exactly as `unibtf.train.loop`.

Modes, each in its own process (so that peak RSS is the mode's own; `unibtf.process_memory`
after imports and a warm-up, reset before the set is loaded):

- ``memory``: ``memory_limit_gb=None``: the whole set in memory, as before;
- ``disk``: ``memory_limit_gb=--cap``: the set written once to RUN_DIR/stream_cache.h5
  (the build is timed apart) and every batch read by the background loader; the file's
  pages sit in the OS page cache after the build (warm);
- ``disk-cold``: as ``disk``, with the cache file's pages dropped from the page cache
  (``posix_fadvise(DONTNEED)``) before every step, so that each batch's rows are read
  from the device: a set far larger than RAM.

- ``ab``: ``memory`` and ``disk`` in one process, blocks of 10 steps in turn (the order
  alternating), so that a shared machine's drift divides out: the ratio of their
  steps/s per pair of blocks (no RSS figure: both sets are held).

Modes run in turn (``--repeats`` rounds, the order rotated per round); steps/s is the
median of the rounds, the loader's wait (seconds the step waited on the queue after the
first batch) is summed. ``--json PATH`` writes everything with the machine's
description and ISA (`timing.machine`, `timing.isa`, `unibtf.model.native.describe`).

    .venv/bin/python benchmarks/bench_stream.py [--quick] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from timing import common_arguments, isa, machine, stats, write_json

HERE = Path(__file__).resolve().parent
CLASSES = ("fabric", "leather", "wood", "carpet", "felt", "stone", "wallpaper")

_CHILD = r"""
import json, os, sys, time
import numpy as np, torch
args = json.loads(sys.argv[1])
torch.set_num_threads(args["threads"])
from unibtf.btf import ArrayBtf
from unibtf.model import UniversalCodec, model_preset
from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib
from unibtf.sampling import Sampling
from unibtf.train import recipe
from unibtf.train.data import MaterialSet, TrainingSet
from unibtf.train.loop import TrainingObjective, make_optimizer, step_inputs

mode = args["mode"]
rec = recipe("cpu", memory_limit_gb=None if mode == "memory" else args["cap_gb"])
rec_memory = recipe(rec, memory_limit_gb=None)
config = model_preset("cpu", 32)

def stepper(tset):
    torch.manual_seed(0)
    objective = TrainingObjective(UniversalCodec(config, tset.preprocessing))
    params = list(objective.parameters())
    opt = make_optimizer(params, rec)
    spe = tset.steps_per_epoch()
    def step(s):
        full = tset.batch(s, *divmod(s, spe))
        group, batch = tset.batch_values(s, full)
        loss = objective(*step_inputs(group, batch, torch.device("cpu")), 1.0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, rec.grad_clip)
        opt.step()
    return step

s = Sampling.rings81()  # warm-up (allocator, kernels, Adam) on a small in-memory set
warm, pre = MaterialSet.from_btfs([ArrayBtf(np.random.default_rng(0).uniform(
    0.01, 1, (4, 4, len(s), 3)).astype(np.float32), s)], None)
w = stepper(TrainingSet(warm, pre, rec))
for i in range(3):
    w(i)
import h5py  # noqa: F401
base = rss_mib()
reset_peak_rss()
t0 = time.perf_counter()
tset = TrainingSet.from_database(args["db"], rec, cache_dir=args["run_dir"])
load_s = time.perf_counter() - t0
if mode == "ab":  # memory and disk in one process, blocks of steps in turn
    other = TrainingSet.from_database(args["db"], rec_memory)
    runs = {"disk": stepper(tset), "memory": stepper(other)}
    for name, st in runs.items():
        for i in range(args["warmup"]):
            st(i)
    times = {"disk": [], "memory": []}
    block = 10
    for b in range(args["steps"] // block):
        for name in (("disk", "memory") if b % 2 == 0 else ("memory", "disk")):
            t = time.perf_counter()
            for i in range(block):
                runs[name](args["warmup"] + b * block + i)
            times[name].append((time.perf_counter() - t) / block)
    stats = tset.stream_stats()
    tset.close()
    print(json.dumps({"mode": mode, "load_s": load_s, "ab_step_s": times, "stream": stats,
                      "peak_growth_mib": peak_rss_mib() - base, "base_rss_mib": base}))
    sys.exit(0)
step = stepper(tset)
if mode != "memory" and tset.stream is None:
    raise SystemExit(f"the set fits the cap of {args['cap_gb']} GB: nothing streams; "
                     f"lower --cap or add --materials")
cache_fd = os.open(tset.stream["cache"], os.O_RDONLY) if tset.stream else None
for i in range(args["warmup"]):
    step(i)
times = []
for i in range(args["warmup"], args["warmup"] + args["steps"]):
    if mode == "disk-cold":
        os.posix_fadvise(cache_fd, 0, 0, os.POSIX_FADV_DONTNEED)
    t = time.perf_counter()
    step(i)
    times.append(time.perf_counter() - t)
stats = tset.stream_stats()
tset.close()
print(json.dumps({"mode": mode, "load_s": load_s, "step_s": times,
                  "peak_growth_mib": peak_rss_mib() - base, "base_rss_mib": base,
                  "stream": stats}))
"""


def isa_line() -> str:
    """The CPU's widest vector ISA (`timing.isa`) and what the native kernels built."""
    from unibtf.model.native import describe

    return f"{isa()}; {describe()}"


def build_database(folder: Path, count: int, texels: int, sampling_name: str) -> Path:
    """``count`` procedural materials (train; the last one validation) at ``texels``."""
    from unibtf.formats.container import write_container
    from unibtf.sampling import Sampling
    from unibtf.synth import make_material

    index_path = folder / "database.json"
    want = {"count": count, "texels": texels, "sampling": sampling_name}
    marker = folder / "bench_stream.json"
    if index_path.is_file() and marker.is_file() and json.loads(marker.read_text()) == want:
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    sampling = Sampling.by_name(sampling_name)
    entries = []
    for i in range(count):
        cls = CLASSES[i % len(CLASSES)]
        index = i // len(CLASSES) + 1
        name = f"{cls}{index:02d}"
        m = make_material(cls, index, texels=texels, sampling=sampling)
        write_container(folder / f"{name}.h5", m)
        entries.append({"name": name, "class": cls, "index": index, "file": f"{name}.h5",
                        "split": "validation" if i == count - 1 else "train",
                        "source": "synth", "sampling": sampling.name})
    index_path.write_text(json.dumps(entries, indent=1))
    marker.write_text(json.dumps(want))
    return folder


def run_mode(mode: str, db: Path, run_dir: Path, args) -> dict:
    """Run one training timing in ``mode`` in a child process; its JSON record."""
    child = {"mode": mode, "db": str(db), "run_dir": str(run_dir), "cap_gb": args.cap,
             "threads": args.threads[0], "steps": args.steps, "warmup": args.warmup}
    out = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(child)], capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": str(HERE)})
    if out.returncode != 0:
        raise SystemExit(f"bench_stream: the {mode} run failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    """Command line entry: compare the in-memory and streamed training sets."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=3)
    ap.add_argument("--db", type=Path, default=HERE.parent / "out" / "bench_stream_db",
                    help="database folder (built once with the given size, then reused)")
    ap.add_argument("--materials", type=int, default=None, help="materials (default 16)")
    ap.add_argument("--texels", type=int, default=16, help="texels a side")
    ap.add_argument("--sampling", default="rings81", choices=["rings81", "ubo2014"])
    ap.add_argument("--cap", type=float, default=0.12,
                    help="RAM cap of the disk modes, GB (it must hold one material's load, "
                         "about 5x its float32 values, to be kept)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps a round (default 60)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    ap.add_argument("--modes", nargs="+", default=["memory", "disk", "disk-cold", "ab"],
                    choices=["memory", "disk", "disk-cold", "ab"],
                    help="ab: memory and disk in one process, blocks of 10 steps in turn "
                         "(the machine's drift divided out; no RSS figure)")
    args = ap.parse_args()
    args.repeats = args.repeats or (1 if args.quick else 3)
    args.steps = args.steps or (20 if args.quick else 60)
    count = args.materials or (6 if args.quick else 16)
    texels = args.texels
    t = time.perf_counter()
    db = build_database(args.db, count, texels, args.sampling)
    print(f"# database {db}: {count} materials, {texels} x {texels}, {args.sampling} "
          f"({time.perf_counter() - t:.0f} s to build or check)", file=sys.stderr)
    rounds: dict[str, list[dict]] = {m: [] for m in args.modes}
    with tempfile.TemporaryDirectory(prefix="bench_stream_") as tmp:
        for r in range(args.repeats):
            order = args.modes[r % len(args.modes):] + args.modes[:r % len(args.modes)]
            for mode in order:
                rounds[mode].append(run_mode(mode, db, Path(tmp) / "run", args))
    res = {"machine": machine(args.threads[0]), "isa": isa_line(), "database": str(db),
           "materials": count, "texels": texels, "sampling": args.sampling,
           "cap_gb": args.cap, "steps_per_round": args.steps, "rounds": args.repeats,
           "modes": {}}
    for mode, runs in rounds.items():
        if mode == "ab":  # per block pair: memory's step time / disk's
            ratios = [m / d for x in runs for m, d in zip(x["ab_step_s"]["memory"],
                                                          x["ab_step_s"]["disk"])]
            res["modes"][mode] = {
                "disk_over_memory_steps_per_s": stats(ratios),
                "memory_steps_per_s": stats([1 / t for x in runs
                                             for t in x["ab_step_s"]["memory"]]),
                "disk_steps_per_s": stats([1 / t for x in runs for t in x["ab_step_s"]["disk"]]),
                "stream": [x["stream"] for x in runs]}
            continue
        rates = [len(x["step_s"]) / sum(x["step_s"]) for x in runs]
        res["modes"][mode] = {
            "steps_per_s": stats(rates),
            "step_ms_median": stats([1e3 * sorted(x["step_s"])[len(x["step_s"]) // 2]
                                     for x in runs]),
            "peak_rss_growth_mib": stats([x["peak_growth_mib"] for x in runs]),
            "base_rss_mib": stats([x["base_rss_mib"] for x in runs]),
            "load_s": [round(x["load_s"], 2) for x in runs],
            "stream": [x["stream"] for x in runs]}
    m = res["machine"]
    print(f"# {m['date']} {m['cpu']} ({res['isa']}), {m['cores']} cores, torch {m['torch']}, "
          f"{m['threads']} threads, load {m['load_average_1_5_15']}")
    values_mib = None
    for mode, r in res["modes"].items():
        if mode == "ab":
            q = r["disk_over_memory_steps_per_s"]
            print(f"ab        disk / memory steps/s in one process: {q['median']:.3f} "
                  f"({q['min']:.3f} .. {q['max']:.3f}) over {len(rounds['ab'])} x "
                  f"{args.steps // 10} block pairs; memory "
                  f"{r['memory_steps_per_s']['median']:.2f}, disk "
                  f"{r['disk_steps_per_s']['median']:.2f} steps/s")
            continue
        s = r["steps_per_s"]
        waits = [x["steady_wait_s"] for x in r["stream"] if x] or [0.0]
        line = (f"{mode:9s} {s['median']:6.2f} steps/s ({s['min']:.2f} .. {s['max']:.2f}), "
                f"peak RSS +{r['peak_rss_growth_mib']['median']:.0f} MiB over "
                f"{r['base_rss_mib']['median']:.0f}, load {min(r['load_s']):.1f} s")
        if r["stream"][0]:
            values_mib = r["stream"][0]["bytes"] / 2**20
            line += (f", loader waits {max(waits):.3f} s in {args.steps} steps "
                     f"(cache reused: {r['stream'][-1]['reused']})")
        print(line)
    if values_mib:
        print(f"values {values_mib:.0f} MiB, cap {args.cap} GB")
    write_json(args.json, res)


if __name__ == "__main__":
    main()
