"""The CLI fuzz, run in a child process so that its peak RSS can be measured alone.

``python cli_fuzz_child.py SANDBOX EXAMPLES SEED`` builds small inputs in SANDBOX, then
lets hypothesis draw command lines for every ``unibtf`` subcommand from the subcommand's
own dataclass fields (paths among real inputs, missing files, folders and text files;
numbers among NaN, Inf, negative, zero, small and huge; choices and garbage) and runs
each through `unibtf.cli.main` in this process. For each it checks:

- the command exits 0 or 2 (argparse's usage errors are SystemExit(2)) and raises
  nothing else: no traceback;
- no file in the sandbox other than the command's named output changed or appeared;
- commands that would run for minutes with valid arguments (train, evaluate,
  make-database, demo, view) always get at least one invalid value and must refuse it
  with exit 2 before doing any work.

It prints one JSON line: examples run, exit codes, failures (with the command line and
what went wrong), and this process's own peak RSS in MiB (`unibtf.process_memory`:
``ru_maxrss`` would report the parent pytest's size) with the command line that set it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import signal
import sys
import time
import traceback
import typing
from pathlib import Path

import numpy as np
from reliability_fixtures import tree_snapshot

# Commands whose valid arguments mean minutes of work or a server that runs until
# stopped: every drawn command line carries at least one value that must be refused.
MUST_REFUSE = {"train", "evaluate", "make-database", "demo", "view"}
# Fields that name where a command writes (relative to the sandbox); anything else that
# changes is a failure.
OUTPUT_FIELDS = {"output", "dst", "out_dir", "run_dir", "out", "latents_out"}
EXAMPLE_SECONDS = 60  # one example longer than this is a hang


class Hang(Exception):
    """Raised by the alarm when one example runs past EXAMPLE_SECONDS."""


def build_inputs(root: Path) -> dict[str, Path]:
    """Small real inputs: a container, latent maps in each format, junk files."""
    from unibtf import synth
    from unibtf.formats.container import write_container
    from unibtf.latent_io import write_latents

    root.mkdir(parents=True, exist_ok=True)
    m = synth.make_material("felt", index=3, texels=4, sampling=unibtf_rings())
    paths = {"btf": write_container(root / "felt3.h5", m)}
    rng = np.random.default_rng(0)
    lat = rng.normal(0, 0.5, (4, 4, 32)).astype(np.float32)
    paths["npy"] = write_latents(root / "lat.npy", lat)
    paths["exr"] = write_latents(root / "lat.exr", lat)
    paths["nan_npy"] = root / "nan.npy"
    bad = lat.copy()
    bad[1, 2, 3] = np.nan
    np.save(paths["nan_npy"], bad)
    paths["str_npy"] = root / "strings.npy"
    np.save(paths["str_npy"], np.array([["a", "b"], ["c", "d"]]))
    paths["text"] = root / "notes.txt"
    paths["text"].write_text("not a btf\n")
    paths["folder"] = root / "empty_folder"
    paths["folder"].mkdir(exist_ok=True)
    paths["mask"] = root / "mask.png"
    from PIL import Image

    Image.fromarray((rng.random((4, 4)) * 255).astype(np.uint8)).save(paths["mask"])
    return paths


def unibtf_rings():
    from unibtf import Sampling

    return Sampling.rings81()


INTS = [-(2 ** 40), -1, 0, 1, 2, 3, 8, 2 ** 31]
FLOATS = ["nan", "inf", "-inf", "-1", "0", "0.5", "1", "1e30", "-1e30"]
# surely invalid wherever they appear (a huge count may legitimately mean "all")
BAD_FLOATS = ["nan", "inf", "-inf", "-1"]
BAD_INTS = ["-1", str(-(2 ** 40))]


@dataclasses.dataclass
class FieldSpec:
    """How to draw one field of a command: its flag (None: positional), a strategy of
    argument lists, a strategy of surely-invalid argument lists (None: nothing is
    surely invalid), whether it must appear, and whether ``values`` already holds the
    flag (booleans)."""

    name: str
    flag: str | None
    values: object
    bad: object
    required: bool
    complete: bool = False


def field_strategies(cls, inputs: dict[str, Path], out_root: Path) -> list[FieldSpec]:
    """One `FieldSpec` per field of a command dataclass."""
    from hypothesis import strategies as st

    from unibtf.cli.command import _unwrap_optional

    hints = typing.get_type_hints(cls)
    input_paths = [str(inputs[k]) for k in ("btf", "npy", "exr", "nan_npy", "str_npy",
                                             "text", "folder", "mask")]
    missing = [str(inputs["btf"].parent / "absent.h5"), str(inputs["btf"].parent / "absent")]
    out_names = ["o.png", "o.exr", "o.npy", "o.safetensors", "o.h5", "o.btf", "o.csv",
                 "o.gif", "odir", "o.txt"]
    specs = []
    for f in dataclasses.fields(cls):
        tp, optional = _unwrap_optional(hints[f.name])
        md = f.metadata
        positional = md.get("positional", False)
        flag = None if positional else f"--{f.name.replace('_', '-')}"
        is_list = typing.get_origin(tp) in (list, tuple)
        inner = typing.get_args(tp)[0] if is_list else tp
        bad = None
        if inner is bool:
            # a boolean is a complete argument list on its own: --x, --no-x or nothing
            values = st.sampled_from([[flag], [f"--no-{f.name.replace('_', '-')}"], []])
            specs.append(FieldSpec(f.name, None, values, None, required=False, complete=True))
            continue
        if f.name in OUTPUT_FIELDS:
            # a fresh output, an input itself (must be refused), an existing folder
            base = st.sampled_from([str(out_root / n) for n in out_names])
            values = st.one_of(base, st.sampled_from(input_paths))
            bad = st.sampled_from([str(inputs["npy"]), str(inputs["btf"]),
                                   str(inputs["btf"].parent)])
        elif md.get("choices"):
            values = st.sampled_from([str(c) for c in md["choices"]] + ["bogus"])
            bad = st.just("bogus")
        elif inner in (Path, str):
            pool = input_paths + missing
            if inner is str:
                pool = pool + ["default", "synth:felt:3:4", "synth:nope:1", ""]
            values = st.sampled_from(pool)
            bad = st.sampled_from(missing + [str(inputs["text"])])
        elif inner is int:
            values = st.sampled_from([str(i) for i in INTS])
            bad = st.sampled_from(BAD_INTS)
        elif inner is float:
            values = st.sampled_from(FLOATS)
            bad = st.sampled_from(BAD_FLOATS)
        else:  # pragma: no cover - a new field type: fuzz it as text
            values = st.text(max_size=8)
        if is_list:
            values = st.lists(values, min_size=0 if not positional else 1, max_size=4)
            bad = None if bad is None else bad.map(lambda v: [v])
        else:
            values = values.map(lambda v: [v])
            bad = None if bad is None else bad.map(lambda v: [v])
        required = f.default is dataclasses.MISSING and \
            f.default_factory is dataclasses.MISSING
        specs.append(FieldSpec(f.name, flag, values, bad, required=required or positional))
    return specs


def argv_strategy(name, cls, inputs, out_root):
    """Command lines for subcommand ``name``: (argv, the field forced invalid or None)."""
    from hypothesis import strategies as st

    specs = field_strategies(cls, inputs, out_root)
    refusable = [s.name for s in specs if s.bad is not None]

    @st.composite
    def draw(d):
        argv = [name]
        forced = d(st.sampled_from(refusable)) if name in MUST_REFUSE else None
        for s in specs:
            if s.name == forced:
                vals = d(s.bad)
            elif s.complete:
                argv += d(s.values)
                continue
            elif s.required or d(st.booleans()):
                vals = d(s.values)
            else:
                continue
            if s.flag is None:
                argv += vals
            elif vals:
                argv += [s.flag, *vals]
        return argv, forced

    return draw()


def output_paths(argv: list[str], cls, cwd: Path) -> list[Path]:
    """Where this command line may write: its output fields, or their defaults."""
    outs = []
    names = {f"--{f.replace('_', '-')}" for f in OUTPUT_FIELDS}
    for i, a in enumerate(argv[:-1]):
        if a in names or a == "-o":
            outs.append(Path(argv[i + 1]))
    positional = [f for f in dataclasses.fields(cls) if f.metadata.get("positional")]
    for f in dataclasses.fields(cls):
        if f.name in OUTPUT_FIELDS and f.default not in (dataclasses.MISSING, None):
            outs.append(cwd / Path(f.default))
        if f.name in OUTPUT_FIELDS and f in positional:
            # drawn positionals come first, one value each before an output field
            j = 1 + positional.index(f)
            if j < len(argv):
                outs.append(Path(argv[j]))
    return [p if p.is_absolute() else cwd / p for p in outs]


def changed_outside(before, after, allowed: list[Path], root: Path) -> list[str]:
    allowed_rel = [os.path.relpath(p, root) for p in allowed]

    def ok(rel):
        return any(rel == a or rel.startswith(a + os.sep) or
                   os.path.basename(rel).startswith("." + os.path.basename(a))
                   for a in allowed_rel)

    bad = [k for k in set(before) | set(after)
           if before.get(k) != after.get(k) and not ok(k)]
    return sorted(bad)


# the hypothesis body and its signal handlers are closures over one record
def run(root: Path, examples: int, seed: int) -> dict:  # noqa: C901
    from hypothesis import HealthCheck, given, settings
    from hypothesis import seed as hseed

    from unibtf.cli import build_parser, main
    from unibtf.cli.command import COMMANDS
    from unibtf.process_memory import peak_rss_mib

    build_parser()  # discovers the subcommands
    inputs = build_inputs(root / "in")
    out_root = root / "out"
    out_root.mkdir(exist_ok=True)
    os.chdir(root)
    names = sorted(COMMANDS)
    strategies = {n: argv_strategy(n, COMMANDS[n], inputs, out_root) for n in names}
    record = {"examples": 0, "codes": {}, "failures": [], "per_command": {},
              "peak_rss_mib": 0.0, "peak_argv": None}

    def on_alarm(signum, frame):
        raise Hang()

    signal.signal(signal.SIGALRM, on_alarm)

    def one(name, drawn):
        argv, forced = drawn
        before = tree_snapshot(root)
        err, out = io.StringIO(), io.StringIO()
        code, problem = None, None
        t0 = time.perf_counter()
        signal.alarm(EXAMPLE_SECONDS)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                code = main(argv)
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else 2
        except Hang:
            problem = f"ran longer than {EXAMPLE_SECONDS} s"
        except BaseException:  # the thing we hunt: a traceback
            problem = "traceback: " + traceback.format_exc(limit=-3)
        finally:
            signal.alarm(0)
        seconds = time.perf_counter() - t0
        peak = peak_rss_mib()
        if peak > record["peak_rss_mib"]:  # which command line raised the peak
            record["peak_rss_mib"] = round(peak, 1)
            record["peak_argv"] = argv
        after = tree_snapshot(root)
        record["examples"] += 1
        record["codes"][str(code)] = record["codes"].get(str(code), 0) + 1
        pc = record["per_command"].setdefault(name, {"n": 0, "seconds": 0.0})
        pc["n"] += 1
        pc["seconds"] = round(pc["seconds"] + seconds, 2)
        if problem is None and code not in (0, 2):
            problem = f"exit status {code}"
        if problem is None and forced is not None and code != 2:
            problem = f"accepted the invalid --{forced} (exit {code})"
        if problem is None and "Traceback" in err.getvalue():
            problem = "traceback printed: " + err.getvalue()[-400:]
        if problem is None and code == 2:
            lines = [ln for ln in err.getvalue().strip().splitlines() if ln.strip()]
            if not lines:
                problem = "exit 2 without a message"
        if problem is None:
            changed = changed_outside(before, after, output_paths(argv, COMMANDS[name], root),
                                      root)
            if changed:
                problem = f"changed files outside its output: {changed[:5]}"
        if problem is not None:
            record["failures"].append({"argv": argv, "problem": problem[-1500:],
                                       "stderr": err.getvalue()[-600:]})
        # a run that wrote an output leaves it; clear outputs so later examples start clean
        for p in out_root.iterdir():
            if p.is_dir() and not p.is_symlink():
                import shutil

                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)

    per_command = max(1, examples // len(names))
    def for_command(name):
        def run_one(drawn):
            one(name, drawn)
        return run_one

    for name in names:  # every subcommand gets its share of the examples
        test = given(strategies[name])(for_command(name))
        test = settings(max_examples=per_command, deadline=None, database=None,
                        suppress_health_check=list(HealthCheck))(test)
        hseed(seed)(test)()
    return record


if __name__ == "__main__":
    root, examples, seed = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    rec = run(root, examples, seed)
    print(json.dumps(rec))
