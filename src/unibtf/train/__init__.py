"""Training the universal codec (SPEC 3): recipes, the training set, the loop,
checkpoints and DDP scale-out.

``unibtf.train.train(database, run_dir, recipe="cpu", model="cpu", ...)`` is the entry
point; ``unibtf train`` is its command line.
"""

from .checkpoint import load_checkpoint, save_checkpoint
from .data import MaterialSet, TrainingSet, read_database
from .distributed import DistributedContext
from .loop import TrainingObjective, step_inputs, train, validate
from .recipes import RECIPES, TrainRecipe, recipe

__all__ = ["train", "TrainRecipe", "RECIPES", "recipe", "TrainingSet", "MaterialSet",
           "read_database", "TrainingObjective", "step_inputs", "validate",
           "save_checkpoint", "load_checkpoint", "DistributedContext"]
