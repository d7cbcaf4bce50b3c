"""SIGKILL a small ``unibtf train`` at 10 random points: the run folder always holds
either no checkpoint or a complete, loadable one, and resuming to the end gives the
same weights as an uninterrupted run."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import pytest
import torch

from unibtf.model import UniversalCodec
from unibtf.train import load_checkpoint

STEPS = 80
_SCRIPT = """
import sys, torch
torch.set_num_threads(1)
from unibtf.model import CodecConfig
from unibtf.train import train
cfg = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                  encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
train(sys.argv[1], sys.argv[2], recipe="cpu", model=cfg, steps=int(sys.argv[3]),
      resume=sys.argv[4] == "1", progress=False, checkpoint_minutes=0.0, encoder_pairs=24,
      loss_pairs=16, batch_size=16, warmup_steps=5, validation_interval=25,
      validation_texels=4, final_validation_texels=4)
"""


def _checkpoint_step(path) -> int | None:
    """The step of a complete checkpoint, None when there is none; a partial or
    unreadable checkpoint.pt fails the test."""
    if not path.exists():
        return None
    return int(load_checkpoint(path)["step"])


@pytest.mark.slow
def test_sigkill_at_random_points_then_resume_equals_uninterrupted(synth_db, tmp_path):
    script = tmp_path / "train_small.py"
    script.write_text(_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def start(run_dir, resume: bool):
        return subprocess.Popen([sys.executable, str(script), str(synth_db), str(run_dir),
                                 str(STEPS), "1" if resume else "0"], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    t0 = time.monotonic()
    full = start(tmp_path / "full", False)
    _, err = full.communicate(timeout=300)
    assert full.returncode == 0, err.decode()[-2000:]
    wall = time.monotonic() - t0

    rng = random.Random(16)
    run = tmp_path / "killed"
    ckpt = run / "checkpoint.pt"
    seen = []
    for i in range(10):
        before = _checkpoint_step(ckpt)
        proc = start(run, before is not None)
        if i % 2 == 0:  # a random moment: start-up, a step or a checkpoint write
            # before the last steps but on the last try, however fast this run goes
            # against the timed one (a loaded machine makes the timing a poor guide)
            deadline = time.monotonic() + rng.uniform(0.0, 0.75 * wall)
            cap = STEPS if i == 8 else STEPS - 10
            while time.monotonic() < deadline and proc.poll() is None \
                    and (_checkpoint_step(ckpt) or 0) < cap:
                time.sleep(0.01)
        else:  # a random step a few past the last checkpoint: wait until it is saved
            target = min(STEPS, (before or 0) + rng.randint(1, 8))
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and proc.poll() is None:
                if (_checkpoint_step(ckpt) or 0) >= target:  # a partial file would raise
                    break
                time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        step = _checkpoint_step(ckpt)  # loads completely or fails the test
        assert step is None or 0 < step <= STEPS, step
        if (run / "model.safetensors").exists():
            assert step == STEPS  # the model is saved only after the final checkpoint
        seen.append(step)
    assert any(s is not None and s < STEPS for s in seen), seen  # some kills hit training

    last = start(run, _checkpoint_step(ckpt) is not None)
    _, err = last.communicate(timeout=300)
    assert last.returncode == 0, err.decode()[-2000:]
    a = UniversalCodec.load(tmp_path / "full")
    b = UniversalCodec.load(run)
    assert b.training_record["steps"] == STEPS
    for k, v in a.state_dict().items():
        assert torch.equal(b.state_dict()[k], v), k
