"""Training checkpoints: everything a killed run needs to continue bit-identically.

``run_dir/checkpoint.pt`` (written atomically: a temp file renamed over the old one, so
a kill mid-write leaves the previous checkpoint intact) holds the model weights, the
optimiser and scheduler states, the torch / numpy / python RNG states, the data
position (global step, epoch, batch within the epoch; batches themselves are a pure
function of the seed and these counters, see `unibtf.train.data`), the planned number
of steps (the schedule's horizon), the training time so far, the validation history,
and the recipe, model config, preprocessing and database they belong to, so that a
resume with different settings is refused with a clear message.
"""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_output
from ..errors import UnibtfError

__all__ = ["CHECKPOINT_NAME", "CHECKPOINT_VERSION", "save_checkpoint", "load_checkpoint",
           "rng_states", "restore_rng_states"]

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_VERSION = 1


def rng_states() -> dict:
    """The global torch (CPU and CUDA), numpy and python RNG states."""
    states = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
              "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def restore_rng_states(states: dict) -> None:
    torch.set_rng_state(states["torch"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` (plus format tag and RNG states) to ``path`` atomically."""
    path = Path(path)
    payload = {"format": "unibtf-train-checkpoint", "version": CHECKPOINT_VERSION,
               "rng": rng_states(), **state}
    with atomic_output(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by `save_checkpoint` (errors name the file)."""
    path = Path(path)
    if not path.is_file():
        raise UnibtfError(f"{path}: no checkpoint to resume from (start without --resume)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # truncated or foreign file
        raise UnibtfError(f"{path}: cannot read checkpoint ({e})") from None
    if not isinstance(state, dict) or state.get("format") != "unibtf-train-checkpoint":
        raise UnibtfError(f"{path}: not a unibtf training checkpoint")
    if state.get("version") != CHECKPOINT_VERSION:
        raise UnibtfError(f"{path}: checkpoint version {state.get('version')}; this unibtf "
                          f"reads version {CHECKPOINT_VERSION}")
    return state
