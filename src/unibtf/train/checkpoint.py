"""Training checkpoints: everything a killed run needs to continue bit-identically.

``run_dir/checkpoint.pt`` (written atomically: a temp file renamed over the old one, so
a kill mid-write leaves the previous checkpoint intact) holds the model weights, the
optimiser and scheduler states, the torch / numpy / python RNG states, the data
position (global step, epoch, batch within the epoch; batches themselves are a pure
function of the seed and these counters, see `unibtf.train.data`), the planned number
of steps (the schedule's horizon), the training time so far, the validation history,
and the recipe, model config, preprocessing and database they belong to, so that a
resume with different settings is refused with a clear message.

Everything in it is a tensor or a plain value (dict, list, tuple, str, int, float, bool,
None), so it is read with ``torch.load(..., weights_only=True)``: a crafted file in a
run folder cannot run code on a resume. The numpy and python RNG states are stored
as int64 tensors plus plain numbers (`rng_states`). Version 1 checkpoints (older
unibtf) pickled the numpy state as an ``ndarray``; they are read with exactly the
numpy array-rebuilding globals allowed (`_LEGACY_NUMPY_GLOBALS`, which build arrays
and dtypes and call nothing else), and anything else a pickle asks for is refused.
"""

from __future__ import annotations

import os
import pickle
import random
from pathlib import Path

import numpy as np
import torch

from ..atomic import atomic_output
from ..errors import ParameterError, UnibtfError

__all__ = ["CHECKPOINT_NAME", "CHECKPOINT_VERSION", "REQUIRED_KEYS", "save_checkpoint",
           "load_checkpoint", "rng_states", "restore_rng_states"]

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_VERSION = 2
"""2: RNG states as tensors and plain values; 1 (still read): numpy state pickled."""

REQUIRED_KEYS = ("model", "optimizer", "scheduler", "step", "train_seconds", "history",
                 "loss_ema", "horizon_fixed", "recipe", "recipe_name", "config", "model_name",
                 "preprocessing", "seed", "rng")
"""The keys the trainer reads back on resume; a checkpoint missing one is refused."""

_LEGACY_NUMPY_NAMES = {"numpy.ndarray", "numpy.dtype", "numpy._core.multiarray._reconstruct",
                       "numpy.core.multiarray._reconstruct"}


def _legacy_numpy_globals() -> list:
    """What a version-1 checkpoint's numpy RNG state (a uint32 ndarray) needs to unpickle."""
    try:
        from numpy._core.multiarray import _reconstruct
    except ImportError:  # numpy < 2
        from numpy.core.multiarray import _reconstruct
    return [_reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def rng_states() -> dict:
    """The global torch (CPU and CUDA), numpy and python RNG states, as tensors and
    plain values only (what ``weights_only`` loading accepts without allow-listing)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    states = {"torch": torch.get_rng_state(),
              "numpy": {"kind": str(kind), "keys": torch.from_numpy(keys.astype(np.int64)),
                        "pos": int(pos), "has_gauss": int(has_gauss),
                        "cached_gaussian": float(cached)},
              "python": {"version": int(version),
                         "internal": torch.tensor(internal, dtype=torch.int64),
                         "gauss_next": gauss_next}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def restore_rng_states(states: dict) -> None:
    """Set the global RNGs to ``states`` (from `rng_states`, or a version-1 checkpoint's
    tuples)."""
    torch.set_rng_state(states["torch"])
    npst = states["numpy"]
    if isinstance(npst, dict):
        npst = (npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                npst["has_gauss"], npst["cached_gaussian"])
    np.random.set_state(npst)
    pyst = states["python"]
    if isinstance(pyst, dict):
        pyst = (pyst["version"], tuple(int(v) for v in pyst["internal"].tolist()),
                pyst["gauss_next"])
    random.setstate(pyst)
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


def _first_line(e: Exception) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return f"{type(e).__name__}: {lines[0] if lines else ''}"


def _unsafe_globals(path: Path) -> list[str]:
    try:
        return sorted(torch.serialization.get_unsafe_globals_in_checkpoint(str(path)))
    except Exception:  # noqa: BLE001 - not even a readable torch zip
        return []


def _safe_load(path: Path):
    """``torch.load`` that never runs code: weights_only, plus the legacy numpy globals."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        unsafe = _unsafe_globals(path)
        if not set(unsafe) <= _LEGACY_NUMPY_NAMES:
            bad = [g for g in unsafe if g not in _LEGACY_NUMPY_NAMES]
            raise ParameterError(
                "resume", f"{path}: refusing to load: its pickle asks for {', '.join(bad)}, "
                f"which could run code (a unibtf checkpoint holds only tensors and plain "
                f"values); delete it and start without {ParameterError.NAME}") from None
    except Exception as e:  # noqa: BLE001 - truncated or foreign file
        raise UnibtfError(f"{path}: cannot read checkpoint ({_first_line(e)})") from None
    try:
        with torch.serialization.safe_globals(_legacy_numpy_globals()):
            return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise UnibtfError(f"{path}: cannot read checkpoint safely ({_first_line(e)})") from None


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Read a checkpoint written by `save_checkpoint` without running any pickled code
    (errors name the file)."""
    path = Path(path)
    if not path.is_file():
        raise ParameterError("resume", f"{path}: no checkpoint to resume from (start without "
                                       f"{ParameterError.NAME})")
    state = _safe_load(path)
    if not isinstance(state, dict) or state.get("format") != "unibtf-train-checkpoint":
        raise UnibtfError(f"{path}: not a unibtf training checkpoint")
    if state.get("version") not in (1, CHECKPOINT_VERSION):
        raise UnibtfError(f"{path}: checkpoint version {state.get('version')}; this unibtf "
                          f"reads versions 1 and {CHECKPOINT_VERSION}")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise UnibtfError(f"{path}: incomplete checkpoint, missing {', '.join(missing)}")
    for key, kinds in (("model", dict), ("optimizer", dict), ("scheduler", dict), ("rng", dict),
                       ("recipe", dict), ("config", dict), ("preprocessing", dict),
                       ("history", list), ("step", int), ("seed", int)):
        if not isinstance(state[key], kinds) or isinstance(state[key], bool):
            raise UnibtfError(f"{path}: checkpoint field {key!r} is a "
                              f"{type(state[key]).__name__}, expected {kinds.__name__}")
    lost = [k for k in ("torch", "numpy", "python") if k not in state["rng"]]
    if lost:
        raise UnibtfError(f"{path}: incomplete checkpoint, RNG states missing {', '.join(lost)}")
    if state["step"] < 0:
        raise UnibtfError(f"{path}: checkpoint step {state['step']} is negative")
    return state
