"""Training recipes: how the universal model is trained (optimiser, batch, sampling).

A `TrainRecipe` is independent of the model's size (that is `unibtf.model.presets`).
Three named recipes live in `RECIPES`, each with a one-line description:

- ``paper``: the paper's recipe exactly (docs/method.md, Training): plain SGD at lr 0.2, 10 ABRDFs a
  batch, 100 fresh texels from every training material each epoch, 1000 epochs, L1 on
  preprocessed values, per ABRDF a random 20..100 % subset of its samples for the
  encoder with the loss on all of them, per ABRDF one random RGB permutation. The
  angular MLP runs once per step over the sampling's pairs.
- ``cpu``: the same objective with economies for 2 CPU cores:

  1. the encoder sees a shared random *pool* of ``encoder_pairs`` pairs per step
     (the angular MLP runs on those pairs only), and each ABRDF masks a random
     20..100 % of the pool;
  2. the loss is taken on ``loss_pairs`` random pairs per ABRDF (decoder only,
     gathered), not on all n;
  3. larger batches (``batch_size`` 64) share that one angular pass;
  4. Adam with a linear warm-up and a cosine decay over the planned steps instead of
     plain SGD at a constant rate;
  5. fewer epochs, and a cheaper periodic validation (a fixed subset of texels and pairs).
- ``finetune``: for ``unibtf train --init`` (adapting trained weights to new
  materials): the ``cpu`` recipe's batch, pools and validation with a tenth of its peak
  rate after a short warm-up, and 30 epochs, so that a handful of materials adapts in
  minutes on 2 cores without forgetting what the parent learnt.

`TrainRecipe.from_dict` refuses unknown keys; `recipe(name, **overrides)` builds one.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, replace

from ..errors import UnibtfError, check_known_keys

__all__ = ["TrainRecipe", "RECIPES", "recipe", "LATENT_NOISE_FORMATS"]

LATENT_NOISE_FORMATS = ("uint8", "uint4", "bc7")
"""Latent formats whose storage noise `TrainRecipe.latent_noise` can train with."""


@dataclass(frozen=True)
class TrainRecipe:
    """Everything about training except the architecture (see `CodecConfig`)."""

    optimizer: str = "sgd"
    """``"sgd"`` (plain, no momentum) or ``"adam"``."""
    lr: float = 0.2
    """Peak learning rate."""
    schedule: str = "constant"
    """``"constant"`` or ``"cosine"`` (linear warm-up, then cosine decay to
    ``lr * lr_floor`` at the planned last step)."""
    warmup_steps: int = 0
    """Linear warm-up length of the ``cosine`` schedule, in steps."""
    lr_floor: float = 0.05
    """Final learning rate of the ``cosine`` schedule, as a fraction of ``lr``."""
    grad_clip: float | None = None
    """Clip the global gradient norm to this value; None: no clipping."""
    batch_size: int = 10
    """ABRDFs per optimisation step (the global batch; DDP ranks split it)."""
    texels_per_material: int = 100
    """Fresh random texels drawn from every training material each epoch."""
    epochs: int = 1000
    """Epochs to train when neither ``epochs``, ``steps`` nor ``minutes`` is given."""
    encoder_fraction_min: float = 0.2
    """Smallest fraction of the encoder's pairs an ABRDF keeps (its random subset)."""
    encoder_fraction_max: float = 1.0
    """Largest fraction of the encoder's pairs an ABRDF keeps."""
    encoder_pairs: int | None = None
    """None: the encoder's pairs are all n pairs of the sampling. An integer P: a shared
    random pool of P pairs per step (the angular MLP runs on P pairs only)."""
    loss_pairs: int | None = None
    """None: the loss is on all n pairs of every ABRDF. An integer L: on L random pairs
    per ABRDF (drawn independently per ABRDF, without replacement)."""
    permute_channels: bool = True
    """Per ABRDF, one random RGB permutation applied to input and target alike."""
    validation_interval: int = 770
    """Validate every this many steps (and at the end)."""
    validation_texels: int = 256
    """Fixed random texels per validation material for the periodic validation."""
    validation_pairs: int | None = None
    """None: periodic validation decodes all pairs; an integer: a fixed random subset
    of that many pairs (the encoder always sees all pairs)."""
    final_validation_texels: int = 4096
    """Texels per validation material for the final, recorded per-material MSE x 1e4
    (all pairs; capped at the material's texel count)."""
    checkpoint_minutes: float = 5.0
    """Write ``checkpoint.pt`` every this many minutes of training (0: every step)."""
    memory_limit_gb: float | None = 16.0
    """RAM cap (GB, 1e9 bytes) for the preprocessed values: a set that needs more is
    written once to ``RUN_DIR/stream_cache.h5`` and streamed from disk with prefetch
    (`unibtf.train.stream`; the same batches either way). None: always in memory.
    16 leaves a 24 GiB machine room for the model, torch and the system."""
    sampling_mix: tuple[tuple[str, float], ...] | None = None
    """(sampling kind, weight) pairs (kinds of `unibtf.sampling.sampling_kind`): the
    share of each epoch's batches drawn from each kind; every kind of the train set
    must be named (weight 0 leaves it out). None: batches in proportion to the
    materials (unchanged)."""
    loss: str = "l1"
    """The decoder's loss on preprocessed values: ``"l1"`` (the paper recipe) or
    ``"l2"`` (squared error, the metric's own: the cpu recipe since issue 18's ablations
    measured it 0.90x / 0.93x of L1 at equal steps; trains on the torch pass)."""
    max_texels_per_material: int | None = None
    """Load at most this many texels of each material (a fixed random subset, a pure
    function of the material's name), where its database entry sets no ``max_texels``
    of its own. None: every texel. Bounds the memory of a database with many materials
    when each epoch draws only ``texels_per_material`` of them anyway."""
    latent_noise: str | None = None
    """Quantisation-aware training: None (default) feeds the encoder's latents to the
    decoder as they are; a quantised latent format (``"uint8"``, ``"uint4"`` or ``"bc7"``,
    `unibtf.export.latent_formats`) adds noise with that format's storage error to them
    first, straight-through (the encoder's gradients are unchanged), so that the decoder
    learns to read stored latents (`unibtf.train.loop.quantisation_noise`; measured in
    docs/compression.md)."""

    def __post_init__(self):
        self._check_choices_and_counts()
        self._check_numbers()
        if self.sampling_mix is not None:
            object.__setattr__(self, "sampling_mix", _check_mix(self.sampling_mix))
        if self.loss not in ("l1", "l2"):
            raise UnibtfError(f"loss must be 'l1' or 'l2', got {self.loss!r}")
        m = self.max_texels_per_material
        if m is not None and (isinstance(m, bool) or int(m) != m or int(m) < 1):
            raise UnibtfError(f"max_texels_per_material must be an integer >= 1 or None, "
                              f"got {m!r}")
        if self.latent_noise is not None and self.latent_noise not in LATENT_NOISE_FORMATS:
            raise UnibtfError(f"latent_noise must be one of {', '.join(LATENT_NOISE_FORMATS)} "
                              f"or None, got {self.latent_noise!r:.40}")

    def _check_choices_and_counts(self) -> None:
        """Raise UnibtfError for an unknown optimizer or schedule, encoder fractions out of
        order, or a count below 1."""
        if self.optimizer not in ("sgd", "adam"):
            raise UnibtfError(f"optimizer must be 'sgd' or 'adam', got {self.optimizer!r}")
        if self.schedule not in ("constant", "cosine"):
            raise UnibtfError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if not 0.0 < self.encoder_fraction_min <= self.encoder_fraction_max <= 1.0:
            raise UnibtfError("need 0 < encoder_fraction_min <= encoder_fraction_max <= 1, got "
                              f"{self.encoder_fraction_min}, {self.encoder_fraction_max}")
        for name in ("batch_size", "texels_per_material", "epochs", "validation_interval",
                     "validation_texels", "final_validation_texels"):
            if int(getattr(self, name)) < 1:
                raise UnibtfError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("encoder_pairs", "loss_pairs", "validation_pairs"):
            v = getattr(self, name)
            if v is not None and int(v) < 1:
                raise UnibtfError(f"{name} must be >= 1 or None, got {v}")

    def _check_numbers(self) -> None:
        """Raise UnibtfError for a learning rate, floor, clip, checkpoint interval, warm-up
        or memory limit outside its range."""
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UnibtfError(f"lr must be a finite number > 0, got {self.lr}")
        if not 0.0 <= self.lr_floor <= 1.0:
            raise UnibtfError(f"lr_floor must be in [0, 1], got {self.lr_floor}")
        if self.grad_clip is not None and not (math.isfinite(self.grad_clip)
                                               and self.grad_clip > 0):
            raise UnibtfError(f"grad_clip must be a finite number > 0 or None, "
                              f"got {self.grad_clip}")
        if not (math.isfinite(self.checkpoint_minutes) and self.checkpoint_minutes >= 0):
            raise UnibtfError(f"checkpoint_minutes must be a finite number >= 0, "
                              f"got {self.checkpoint_minutes}")
        if int(self.warmup_steps) < 0:
            raise UnibtfError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.memory_limit_gb is not None and not (
                math.isfinite(float(self.memory_limit_gb)) and float(self.memory_limit_gb) > 0):
            raise UnibtfError(f"memory_limit_gb must be a finite number > 0 or None, "
                              f"got {self.memory_limit_gb}")

    def to_dict(self) -> dict:
        """The fields; ``loss``, ``max_texels_per_material`` and ``latent_noise`` only where
        they are not their defaults (so that checkpoints and records written before the
        fields existed are still this recipe's)."""
        d = dataclasses.asdict(self)
        if d["loss"] == "l1":
            del d["loss"]
        for name in ("max_texels_per_material", "latent_noise"):
            if d[name] is None:
                del d[name]
        return d

    @classmethod
    def from_dict(cls, d: dict, source: str = "<recipe>") -> "TrainRecipe":
        """The recipe of a dict of fields; an error naming ``source`` for unknown keys."""
        check_known_keys(d, {f.name for f in dataclasses.fields(cls)}, source, "recipe keys")
        return cls(**d)


def _check_mix(mix) -> tuple[tuple[str, float], ...]:
    """``sampling_mix`` as a tuple of (kind, weight) pairs (JSON lists accepted): known
    kinds, each once, weights finite and >= 0, not all 0."""
    from ..sampling import SAMPLING_KINDS

    kinds = (*SAMPLING_KINDS, "custom")
    try:
        pairs = tuple((str(k), float(w)) for k, w in (mix.items() if isinstance(mix, dict)
                                                       else mix))
    except (TypeError, ValueError):
        raise UnibtfError(f"sampling_mix must be (kind, weight) pairs, got {mix!r:.80}") \
            from None
    for k, w in pairs:
        if k not in kinds:
            raise UnibtfError(f"sampling_mix: unknown sampling kind {k!r}; choose from "
                              f"{', '.join(kinds)}")
        if not (math.isfinite(w) and w >= 0):
            raise UnibtfError(f"sampling_mix: the weight of {k!r} must be a finite number "
                              f">= 0, got {w}")
    names = [k for k, _ in pairs]
    if len(set(names)) != len(names):
        raise UnibtfError(f"sampling_mix names a kind twice: {names}")
    if not pairs or not any(w > 0 for _, w in pairs):
        raise UnibtfError("sampling_mix needs at least one kind with a weight > 0")
    return pairs


RECIPES: dict[str, tuple[str, TrainRecipe]] = {
    "paper": ("Rainer et al. 2020: SGD lr 0.2, batch 10, 100 texels/material/epoch, "
              "1000 epochs, encoder on 20-100 % of all pairs, L1 on all pairs",
              TrainRecipe()),
    "cpu": ("2 CPU cores: Adam 2e-3 + cosine, batch 64 sharing one angular pass over a "
            "1024-pair pool, squared loss on 256 random pairs per ABRDF, 300 epochs",
            TrainRecipe(optimizer="adam", lr=2e-3, schedule="cosine", warmup_steps=200,
                        lr_floor=0.05, grad_clip=1.0, batch_size=64, texels_per_material=100,
                        epochs=300, encoder_pairs=1024, loss_pairs=256,
                        validation_interval=500, validation_texels=64,
                        validation_pairs=1024, final_validation_texels=128,
                        checkpoint_minutes=5.0, loss="l2")),
}
RECIPES["finetune"] = (
    "adapt a trained model to new materials (unibtf train --init): the cpu recipe's batch "
    "and pools, Adam 3e-4 + short warm-up + cosine, 30 epochs",
    replace(RECIPES["cpu"][1], lr=3e-4, warmup_steps=50, lr_floor=0.1, epochs=30,
            validation_interval=200))


def recipe(name: str | TrainRecipe = "cpu", **overrides) -> TrainRecipe:
    """The named recipe (or a given one) with ``overrides`` (field names) applied."""
    if isinstance(name, TrainRecipe):
        base = name
    else:
        try:
            base = RECIPES[name][1]
        except KeyError:
            raise UnibtfError(f"unknown training recipe {name!r}; choose one of "
                              f"{sorted(RECIPES)}") from None
    check_known_keys(overrides, {f.name for f in dataclasses.fields(TrainRecipe)}, None,
                     "recipe overrides")
    return replace(base, **overrides) if overrides else base
