"""The trainer end to end on a tiny database: the loss falls, checkpoints resume
exactly (also after a kill), the time budget, the training record and the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from unibtf.cli import main as cli_main
from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig, UniversalCodec
from unibtf.train import Trainer, load_checkpoint, train

SMALL = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
FAST = dict(encoder_pairs=24, loss_pairs=16, batch_size=16, warmup_steps=5,
            validation_interval=10, validation_texels=8, final_validation_texels=16)


def _params(codec) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in codec.state_dict().items()}


def test_loss_falls_within_a_fixed_number_of_steps(tiny_database, tmp_path):
    codec = train(tiny_database, tmp_path / "run", recipe="cpu", model=SMALL, steps=200,
                  progress=False, lr=1e-2, **FAST)
    hist = codec.training_record["validation_history"]
    assert [h["step"] for h in hist][:3] == [10, 20, 30] and hist[-1]["step"] == 200
    assert hist[-1]["l1"] < 0.65 * hist[0]["l1"], hist
    assert hist[-1]["mse_x1e4"] < 0.5 * hist[0]["mse_x1e4"], hist


def test_paper_recipe_runs_and_learns(tiny_database, tmp_path):
    codec = train(tiny_database, tmp_path / "run", recipe="paper", model=SMALL, steps=60,
                  progress=False, validation_interval=10, validation_texels=8,
                  final_validation_texels=8)
    hist = codec.training_record["validation_history"]
    assert hist[-1]["l1"] < hist[0]["l1"]
    assert codec.training_record["recipe"] == "paper+overrides"


def test_run_dir_holds_model_checkpoint_and_record(tiny_database, tmp_path):
    run = tmp_path / "run"
    out = tmp_path / "elsewhere" / "codec.safetensors"
    codec = train(tiny_database, run, recipe="cpu", model=SMALL, steps=12, progress=False,
                  out=out, **FAST)
    for p in (run / "model.safetensors", run / "model.json", run / "checkpoint.pt", out):
        assert p.is_file(), p
    assert list((run / "tb").glob("events.out.tfevents.*"))
    rec = json.loads((run / "model.json").read_text())["training"]
    assert rec["steps"] == 12 and rec["recipe"] == "cpu+overrides"
    assert set(rec["validation_mse_x1e4"]) == {"wood03", "felt03"}
    assert rec["database"] == tiny_database.name  # outside the working directory: its name
    for key in ("final_train_loss", "final_validation_mse_x1e4", "train_seconds", "date",
                "hardware", "epochs", "recipe_fields"):
        assert rec[key] is not None, key
    loaded = UniversalCodec.load(run / "model.safetensors")
    for k, v in codec.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)
    ck = load_checkpoint(run / "checkpoint.pt")
    assert ck["step"] == 12 and set(ck) == CHECKPOINT_KEYS  # the format resumes rely on


CHECKPOINT_KEYS = {
    "format", "version", "rng", "model", "optimizer", "scheduler", "step", "epoch",
    "batch_in_epoch", "steps_per_epoch", "train_seconds", "history", "loss_ema",
    "horizon_fixed", "planned_steps", "recipe", "recipe_name", "config", "model_name",
    "preprocessing", "seed", "database", "parent", "selection"}
"""The keys of checkpoint.pt; a run resumes from any checkpoint with them (also one
written by an older unibtf), so they change only with CHECKPOINT_VERSION."""


def test_the_trainer_object_steps_saves_and_resumes_like_train(tiny_database, tmp_path):
    """Trainer's phases by hand (setup, 4 steps, save), then a resumed Trainer.run to 10
    steps: the weights of train(steps=10) in one go."""
    kw = dict(recipe="cpu", model=SMALL, progress=False, seed=2, schedule="constant", **FAST)
    whole = train(tiny_database, tmp_path / "a", steps=10, **kw)
    t = Trainer(tiny_database, tmp_path / "b", steps=10, **kw)
    t.setup()
    losses = [t.step() for _ in range(4)]
    assert t.global_step == 4 and all(0 < v < 10 for v in losses), losses
    assert t.loss_ema != losses[-1] and t.first_loss == losses[0]
    assert t.save() == tmp_path / "b" / "checkpoint.pt"
    t.writer.close()
    ck = load_checkpoint(tmp_path / "b" / "checkpoint.pt")
    assert ck["step"] == 4 and ck["planned_steps"] == 10 and set(ck) == CHECKPOINT_KEYS
    resumed = Trainer(tiny_database, tmp_path / "b", steps=10, resume=True, **kw).run()
    a, b = _params(whole), _params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a), "resume diverged"
    assert resumed.training_record["final_train_loss"] == whole.training_record["final_train_loss"]


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_resume_equals_uninterrupted_run(tiny_database, tmp_path, name):
    """Stop at step 13 (mid-epoch 2), resume to 30: bit-identical to 30 in one go.

    The cosine horizon follows the step target, so the stopped run uses a constant rate
    here; the kill test below covers the cosine schedule with one command."""
    kw = dict(recipe=name, model=SMALL, progress=False, seed=4,
              **({"encoder_pairs": 24, "loss_pairs": 16, "schedule": "constant"}
                 if name == "cpu" else {}), validation_interval=7, validation_texels=4,
              final_validation_texels=4)
    full = train(tiny_database, tmp_path / "a", steps=30, **kw)
    train(tiny_database, tmp_path / "b", steps=13, **kw)  # crosses an epoch boundary
    resumed = train(tiny_database, tmp_path / "b", steps=30, resume=True, **kw)
    a, b = _params(full), _params(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a), "resume diverged"
    ra, rb = full.training_record, resumed.training_record
    assert ra["final_train_loss"] == rb["final_train_loss"]
    assert ra["validation_history"][-1]["l1"] == rb["validation_history"][-1]["l1"]


def test_the_record_keeps_paths_without_this_machine(tiny_database, tmp_path, monkeypatch):
    """The database relative to the working directory (inside it), the program by name."""
    monkeypatch.chdir(tiny_database.parent.parent)
    monkeypatch.setattr(sys, "argv", ["/opt/env/bin/unibtf", "train", "db0/db", "--steps", "2"])
    codec = train(tiny_database, tmp_path / "run", recipe="cpu", model=SMALL, steps=2,
                  progress=False, **FAST)
    rec = codec.training_record
    assert rec["database"] == tiny_database.relative_to(tiny_database.parent.parent).as_posix()
    assert not rec["database"].startswith("/")
    assert rec["command"] == "unibtf train db0/db --steps 2"
    saved = json.loads((tmp_path / "run" / "model.json").read_text())["training"]
    assert saved["database"] == rec["database"] and saved["command"] == rec["command"]


def test_recorded_commands_name_programs_and_packages(tmp_path, monkeypatch):
    from unibtf.train.trainer import recorded_command

    monkeypatch.chdir(tmp_path)
    assert recorded_command([str(tmp_path / ".venv" / "bin" / "unibtf"), "train",
                             str(tmp_path / "data" / "db"), "--steps", "3"]) == \
        "unibtf train data/db --steps 3"
    assert recorded_command(["/x/site-packages/unibtf/cli/__main__.py", "train", "db"],
                            "unibtf.cli") == "python -m unibtf.cli train db"
    assert recorded_command([]) == ""


def test_resume_refuses_other_settings(tiny_database, tmp_path):
    train(tiny_database, tmp_path / "r", recipe="cpu", model=SMALL, steps=3, progress=False,
          **FAST)
    with pytest.raises(UnibtfError, match="different recipe"):
        train(tiny_database, tmp_path / "r", recipe="paper", model=SMALL, steps=6,
              resume=True, progress=False)
    with pytest.raises(UnibtfError, match="no checkpoint"):
        train(tiny_database, tmp_path / "none", model=SMALL, resume=True, progress=False)


def test_time_budget_stops_cleanly_and_saves(tiny_database, tmp_path):
    t = time.monotonic()
    codec = train(tiny_database, tmp_path / "t", recipe="cpu", model=SMALL, minutes=0.05,
                  progress=False, **FAST)
    rec = codec.training_record
    assert rec["stopped_by_time_budget"] and 0 < rec["steps"] < 300 * 9
    assert 2.9 < rec["train_seconds"] < 10 and time.monotonic() - t < 30
    ck = load_checkpoint(tmp_path / "t" / "checkpoint.pt")
    assert ck["step"] == rec["steps"] and ck["horizon_fixed"]
    assert ck["planned_steps"] < 300 * ck["steps_per_epoch"]  # horizon fitted to the budget


def test_budget_horizon_follows_a_machine_that_slows_down(tiny_database, tmp_path,
                                                         monkeypatch):
    """The cosine horizon of a time-budgeted run is re-estimated as the run goes: a step
    that becomes 3x dearer after the probe still ends the schedule at the budget (the
    probe alone would have planned ~2.4x the steps and stopped at a high rate)."""
    import types

    import unibtf.train.trainer as trainer_module

    clock = {"t": 0.0}
    monkeypatch.setattr(trainer_module, "time",
                        types.SimpleNamespace(monotonic=lambda: clock["t"]))
    monkeypatch.setattr(trainer_module, "HORIZON_REFRESH_SECONDS", 0.3)
    real_batch_loss = Trainer._batch_loss

    def timed_batch_loss(self):  # fake seconds per step: 0.01, then 0.03 after step 30
        clock["t"] += 0.01 if self.global_step < trainer_module.PROBE_STEPS else 0.03
        return real_batch_loss(self)

    monkeypatch.setattr(Trainer, "_batch_loss", timed_batch_loss)
    t = Trainer(tiny_database, tmp_path / "slow", recipe="cpu", model=SMALL, minutes=0.05,
                progress=False, **FAST)
    t.run()
    steps = t.global_step  # 30 x 0.01 s + the rest of the 3 s at 0.03 s: ~120 steps
    assert t.stopped_by_time and 110 <= steps <= 125, steps
    assert t.horizon_refresh_steps == 30  # 0.3 s at the probe's 0.01 s per step
    assert abs(t.schedule.total - steps) <= 0.1 * steps, (t.schedule.total, steps)
    final_rate = t.schedule(steps)
    assert final_rate < t.schedule(trainer_module.PROBE_STEPS) / 4, final_rate
    assert load_checkpoint(tmp_path / "slow" / "checkpoint.pt")["planned_steps"] == \
        t.schedule.total


def test_cli_trains_and_reports(tiny_database, tmp_path, capsys):
    rc = cli_main(["train", str(tiny_database), "--run-dir", str(tmp_path / "c"),
                   "--model", "cpu", "--latent-size", "8", "--steps", "3",
                   "--batch-size", "8", "--validation-interval", "2", "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "model.safetensors" in out and "validation MSE x1e4" in out
    assert UniversalCodec.load(tmp_path / "c").latent_size == 8
    rc = cli_main(["train", str(tmp_path / "missing"), "--run-dir", str(tmp_path / "d"),
                   "--no-progress"])
    assert rc == 2 and "database.json" in capsys.readouterr().err


_KILL_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from unibtf.model import CodecConfig
from unibtf.train import train
cfg = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                  encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
train(sys.argv[1], sys.argv[2], recipe="cpu", model=cfg, steps=int(sys.argv[3]),
      resume=sys.argv[4] == "1", progress=False, checkpoint_minutes=0.0, encoder_pairs=24,
      loss_pairs=16, batch_size=16, warmup_steps=5, validation_interval=50,
      validation_texels=4, final_validation_texels=4)
"""


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_result(tiny_database, tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_KILL_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    steps = "120"

    def run(run_dir, resume):
        return subprocess.run([sys.executable, str(script), str(tiny_database), str(run_dir),
                               steps, resume], env=env, check=True, timeout=120)

    run(tmp_path / "full", "0")
    proc = subprocess.Popen([sys.executable, str(script), str(tiny_database),
                             str(tmp_path / "killed"), steps, "0"], env=env)
    ckpt = tmp_path / "killed" / "checkpoint.pt"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # kill once a checkpoint after step 20 is there
        if ckpt.is_file():
            try:
                if load_checkpoint(ckpt)["step"] > 20:
                    break
            except UnibtfError:
                pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed_at = load_checkpoint(ckpt)["step"]
    assert 20 < killed_at < 120, killed_at
    assert not (tmp_path / "killed" / "model.safetensors").exists()
    run(tmp_path / "killed", "1")
    a = UniversalCodec.load(tmp_path / "full")
    b = UniversalCodec.load(tmp_path / "killed")
    for k, v in a.state_dict().items():
        assert torch.equal(b.state_dict()[k], v), k


def test_trains_on_a_database_written_by_synth(synth_database, tmp_path):
    codec = train(synth_database, tmp_path / "s", recipe="cpu", model=SMALL, steps=150,
                  progress=False, lr=1e-2, **{**FAST, "validation_interval": 15})
    rec = codec.training_record
    assert set(rec["validation_mse_x1e4"]) == {"wood12", "felt12"}
    hist = rec["validation_history"]
    assert hist[-1]["mse_x1e4"] < 0.7 * hist[0]["mse_x1e4"], hist
