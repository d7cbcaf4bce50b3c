"""Training the universal codec (docs/method.md): recipes, the training set, the trainer,
checkpoints and DDP scale-out.

``unibtf.train.train(database, run_dir, recipe="cpu", model="cpu", ...)`` is the entry
point (`Trainer` is the same run as an object); ``unibtf train`` is its command line.

The names below load on first use, so that ``unibtf.train.recipes`` (which the command
line reads to build its flags) can be imported without torch.
"""

from __future__ import annotations

import importlib

_NAMES = {
    "train": "trainer", "Trainer": "trainer",
    "TrainRecipe": "recipes", "RECIPES": "recipes", "recipe": "recipes",
    "TrainingSet": "data", "MaterialSet": "data", "read_database": "data",
    "TrainingObjective": "loop", "step_inputs": "loop", "validate": "loop",
    "save_checkpoint": "checkpoint", "load_checkpoint": "checkpoint",
    "DistributedContext": "distributed",
}

__all__ = ["train", "Trainer", "TrainRecipe", "RECIPES", "recipe", "TrainingSet",
           "MaterialSet", "read_database", "TrainingObjective", "step_inputs", "validate",
           "save_checkpoint", "load_checkpoint", "DistributedContext"]


def __getattr__(name):
    if name in _NAMES:
        value = getattr(importlib.import_module(f"{__name__}.{_NAMES[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *__all__])
