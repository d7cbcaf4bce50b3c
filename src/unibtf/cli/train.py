"""``unibtf train DATABASE``: train the universal codec on a database folder.

Besides the run's own flags, every field of `unibtf.train.recipes.TrainRecipe` is a
flag (``--field-name``), derived from the dataclass: its type gives the flag's type, its
docstring the help, and its default is the chosen ``--recipe``'s value (`RECIPE_FLAGS`).
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

from ..train.recipes import RECIPES, TrainRecipe
from .command import _unwrap_optional, arg, command, field_docs, flag

__all__ = ["Train", "RECIPE_FLAGS", "RecipesOwn"]


class RecipesOwn:
    """The default of a recipe flag: the chosen recipe's value (``values`` lists them)."""

    def __init__(self, values: str = ""):
        self.values = values

    def __repr__(self) -> str:
        return f"the recipe's: {self.values}" if self.values else "the recipe's"

    __str__ = __repr__


_SET_BY_RUN_FLAGS = frozenset({"epochs"})
"""Recipe fields that a flag of the run itself sets: ``--epochs`` is the run's epoch
target (default: the recipe's ``epochs``), not a change of the recipe."""

_ALIASES = {"memory_limit_gb": ("--memory-limit",), "max_texels_per_material": ("--max-texels",)}
"""Older spellings of recipe flags, kept working."""

_METAVARS = {"sampling_mix": "KIND=WEIGHT", "memory_limit_gb": "GB", "latent_noise": "FORMAT"}

RECIPE_GROUP = ("recipe fields (default: the chosen --recipe's value; 'none' unsets an "
                "optional one)")


def _number_or_none(kind):
    def parse(text: str):
        return None if text.strip().lower() == "none" else kind(text)

    parse.__name__ = f"{kind.__name__} or none"  # argparse's "invalid ... value" names it
    return parse


def _shown(value) -> str:
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return " ".join(f"{k}={w:g}" for k, w in value)
    return str(value)


def _help_text(doc: str) -> str:
    """A field docstring as one help paragraph: reST quoting dropped, ``%`` escaped."""
    text = " ".join(doc.split())
    text = text.replace("``", "").replace("`", "")
    return text.replace("%", "%%")


def _per_recipe(name: str) -> str:
    values = {r: _shown(getattr(rec, name)) for r, (_, rec) in RECIPES.items()}
    if len(set(values.values())) == 1:
        return f"{next(iter(values.values()))} in all"
    return ", ".join(f"{r} {v}" for r, v in values.items())


def _recipe_field_flags() -> dict[str, tuple[object, dataclasses.Field]]:
    """Per recipe field with a flag of its own: (the flag's annotation, its `arg`)."""
    hints = typing.get_type_hints(TrainRecipe)
    docs = field_docs(TrainRecipe)
    out = {}
    for f in dataclasses.fields(TrainRecipe):
        if f.name in _SET_BY_RUN_FLAGS:
            continue
        tp, optional = _unwrap_optional(hints[f.name])
        parse = None
        if typing.get_origin(tp) is tuple:  # (KIND, WEIGHT) pairs: KIND=WEIGHT words
            annotation = list[str]
        elif tp is bool:
            annotation = bool
        else:
            annotation = tp
            parse = _number_or_none(tp) if optional else None
        out[f.name] = (annotation, arg(RecipesOwn(_per_recipe(f.name)),
                                       help=_help_text(docs.get(f.name, f.name)),
                                       group=RECIPE_GROUP,
                                       aliases=_ALIASES.get(f.name, ()), parse=parse,
                                       metavar=_METAVARS.get(f.name)))
    return out


def _with_recipe_flags(cls):
    """Add a field (flag) per `TrainRecipe` field to the command class ``cls``."""
    for name, (annotation, field) in _recipe_field_flags().items():
        if name in cls.__dict__.get("__annotations__", {}):
            raise TypeError(f"unibtf train: the recipe field {name!r} collides with a flag "
                            f"of the run")
        cls.__annotations__[name] = annotation
        setattr(cls, name, field)
    return cls


@command("train")
@_with_recipe_flags
class Train:
    """Train the universal codec on a database folder (database.json + one .h5 per
    material): the train split trains, the validation split is validated every
    --validation-interval steps. Writes RUN_DIR/checkpoint.pt (atomically, every few
    minutes and at the end), RUN_DIR/tb (TensorBoard) and RUN_DIR/model.safetensors
    (+ .json with the training record). Recipes: paper (the paper's, docs/method.md: SGD 0.2, batch
    10, loss on all pairs) and cpu (economies for 2 CPU cores). Under
    'torchrun --nproc_per_node N' it trains with DistributedDataParallel.

    Every field of the recipe is a flag of its own (the recipe fields below, e.g.
    --batch-size, --lr, --loss-pairs): it replaces the chosen recipe's value.

    --init default|PATH starts from trained weights (the shipped model of --latent-size,
    or a saved model) with their configuration and preprocessing instead of a random
    initialisation; with --recipe finetune (a tenth of cpu's rate, 30 epochs) that adapts
    the model to your own materials (see 'unibtf make-database --from') in minutes.

    --sources / --classes / --samplings train on part of a mixed database (entries'
    "source", "class" and "sampling"; a sampling by name or kind); --sampling-mix
    KIND=WEIGHT ... shares each epoch's batches among sampling kinds. A set whose
    preprocessed values exceed --memory-limit GB is cached once in RUN_DIR/stream_cache.h5
    and streamed from disk with prefetch: the same batches as in memory.

    Example: unibtf train data/db --run-dir runs/cpu_k32 --recipe cpu --model cpu
    --latent-size 32 --minutes 30
    Example: unibtf train data/big --run-dir runs/mix --sources synth mitsuba --samplings
    rings81 sparse --sampling-mix rings81=1 sparse=1 --memory-limit 8
    Example: unibtf train data/mine --run-dir runs/adapt --init default --recipe finetune
    """

    database: Path = arg(help="database folder holding database.json", positional=True)
    run_dir: Path = arg(Path("runs/train"),
                        help="folder for checkpoint.pt, tb/ and model.safetensors")
    recipe: str = arg("cpu", help="training recipe: "
                                  + "; ".join(f"{name}: {desc}" for name, (desc, _) in
                                              RECIPES.items()).replace("%", "%%"),
                      choices=list(RECIPES))
    model: str = arg("cpu", help="model configuration (ignored with --init)",
                     choices=["paper", "cpu"])
    init: str | None = arg(None, help="start from these weights: 'default' (the shipped "
                                      "model of --latent-size) or a saved model's path")
    latent_size: int = arg(32, help="latent size k (8, 16, 32, 64, 128)")
    minutes: float | None = arg(None, help="stop cleanly after this many minutes of training")
    epochs: int | None = arg(None, help=f"epochs to train (default: "
                                        f"{RecipesOwn(_per_recipe('epochs'))})")
    steps: int | None = arg(None, help="steps to train (overrides --epochs)")
    resume: bool = arg(False, help="continue exactly from RUN_DIR/checkpoint.pt")
    device: str = arg("cpu", help="torch device: cpu or cuda")
    seed: int = arg(0, help="random seed (initialisation and data)")
    out: Path | None = arg(None, help="also save the final model here (.safetensors + .json)")
    threads: int | None = arg(None, help="torch CPU threads (default: torch's choice)")
    sources: list[str] | None = arg(None, help="train on these sources only: synth, "
                                               "mitsuba, file (default: all)")
    classes: list[str] | None = arg(None, help="train on these material classes only "
                                               "(default: all)")
    samplings: list[str] | None = arg(None, help="train on these samplings only, by name or "
                                                 "kind: rings81, ubo2014, sparse, sparse300 "
                                                 "(default: all)")
    progress: bool = arg(True, help="show a progress bar")

    def recipe_overrides(self) -> dict:
        """The recipe fields given as flags, as `unibtf.train.recipe` takes them."""
        out = {}
        for name in RECIPE_FLAGS:
            value = getattr(self, name)
            if isinstance(value, RecipesOwn):
                continue
            if name == "sampling_mix":
                value = None if [v.lower() for v in value] == ["none"] else _parse_mix(value)
            out[name] = value
        return out

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        import torch

        from ..errors import UnibtfError
        from ..output_paths import check_outputs
        from ..train import train

        init_path = None if self.init in (None, "default") else self.init
        check_outputs([self.run_dir, self.out], [self.database, init_path])

        if self.threads is not None:
            if not 1 <= self.threads <= 1024:
                raise UnibtfError(f"--threads must be 1 .. 1024, got {self.threads}")
            torch.set_num_threads(self.threads)
        # a ParameterError (e.g. lr, resume) is worded with our flag by unibtf.cli.main
        codec = train(self.database, self.run_dir, recipe=self.recipe, model=self.model,
                      latent_size=self.latent_size, minutes=self.minutes, epochs=self.epochs,
                      steps=self.steps, resume=self.resume, device=self.device, seed=self.seed,
                      progress=self.progress, out=self.out, init=self.init,
                      sources=self.sources, classes=self.classes, samplings=self.samplings,
                      **self.recipe_overrides())
        import os

        if int(os.environ.get("RANK", "0")) == 0:
            rec = codec.training_record
            print(f"model: {self.run_dir / 'model.safetensors'} (+ .json)")
            if self.out:
                print(f"model: {self.out}")
            print(f"checkpoint: {self.run_dir / 'checkpoint.pt'}")
            print(f"tensorboard: {self.run_dir / 'tb'}")
            if rec.get("final_validation_mse_x1e4") is not None:
                print(f"validation MSE x1e4: {rec['final_validation_mse_x1e4']:.3f} "
                      f"({rec['steps']} steps, {rec['train_seconds']:.0f} s)")
        return 0


RECIPE_FLAGS: dict[str, str] = {
    f.name: flag(f.name) for f in dataclasses.fields(TrainRecipe)
    if f.name not in _SET_BY_RUN_FLAGS}
"""Recipe field -> its flag (``--epochs`` aside: the run's own flag sets the epochs)."""


def _parse_mix(items: list[str]) -> tuple[tuple[str, float], ...]:
    """``["rings81=3", "sparse=1"]`` -> (("rings81", 3.0), ("sparse", 1.0))."""
    from ..errors import UnibtfError

    out = []
    for item in items:
        kind, sep, weight = item.partition("=")
        try:
            out.append((kind, float(weight)))
        except ValueError:
            sep = ""
        if not sep or not kind:
            raise UnibtfError(f"--sampling-mix: expected KIND=WEIGHT (e.g. rings81=3), "
                              f"got {item!r}")
    return tuple(out)
