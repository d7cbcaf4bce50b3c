"""DDP: the `unibtf train` command under torchrun with 2 CPU processes (gloo) takes the
same steps as one process on the same data (the paper recipe: plain SGD, batch 16 split
8 + 8, loss on all pairs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from unibtf.model import UniversalCodec
from unibtf.train import train


def _unibtf_script() -> str:
    script = Path(sys.executable).parent / "unibtf"
    if not script.is_file():
        pytest.skip("the unibtf console script is not installed beside this python")
    return str(script)


@pytest.mark.slow
def test_two_process_ddp_steps_equal_single_process_steps(tiny_database, tmp_path):
    args = ["--recipe", "paper", "--model", "cpu", "--latent-size", "8", "--steps", "2",
            "--batch-size", "16", "--seed", "3", "--threads", "1", "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env.pop("RANK", None), env.pop("WORLD_SIZE", None)
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
         "--master_port", "0", "--rdzv_backend", "c10d", "--rdzv_endpoint", "localhost:0",
         _unibtf_script(), "train", str(tiny_database), "--run-dir", str(tmp_path / "ddp"),
         *args], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ddp = UniversalCodec.load(tmp_path / "ddp")
    assert "2 DDP processes" in ddp.training_record["hardware"]
    assert proc.stdout.count("model:") == 1  # only rank 0 reports and writes

    torch.set_num_threads(1)
    single = train(tiny_database, tmp_path / "single", recipe="paper", model="cpu",
                   latent_size=8, steps=2, batch_size=16, seed=3, progress=False)
    torch.manual_seed(3)
    init = UniversalCodec(single.config)  # the initialisation both runs started from
    moved = 0.0
    for k, v in single.state_dict().items():
        torch.testing.assert_close(ddp.state_dict()[k], v, rtol=1e-5, atol=1e-6)
        moved = max(moved, float((v - init.state_dict()[k]).abs().max()))
    assert moved > 1e-3  # the steps really changed the parameters
