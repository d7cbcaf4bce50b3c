"""The trainer: `Trainer`, one training run of the universal codec, and `train`, its
one-call form.

A run has phases, each a method of `Trainer`: `Trainer.setup` (the recipe, the model
configuration, a matching checkpoint when resuming, the training set, the codec, its
optimiser and learning-rate schedule, the logs), `Trainer.step` (one optimisation step:
the step's batch, loss, backward pass, optimiser and schedule step, scalars),
`Trainer.validate` (the periodic validation on the held-out materials), `Trainer.save`
(the atomic ``run_dir/checkpoint.pt``), `Trainer.resume` (a checkpoint's state back into
the run, exactly) and `Trainer.finish` (the final validation, the training record, the
saved model); `Trainer.run` loops them until the step target or the time budget.

The step itself (its inputs, the objective DDP wraps, the optimiser, the schedule and
the validation metric) is `unibtf.train.loop`'s; checkpoints are `unibtf.train.checkpoint`'s;
the processes under torchrun are `unibtf.train.distributed`'s.
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import sys
import time
from pathlib import Path

import torch

from ..errors import ParameterError, UnibtfError
from ..model.codec import CodecConfig, UniversalCodec, load_codec
from ..model.presets import model_preset
from ..preprocess import LogStandardize
from ..record_paths import portable_command, portable_path
from .checkpoint import CHECKPOINT_NAME, load_checkpoint, restore_rng_states, save_checkpoint
from .data import TrainingSet
from .distributed import DistributedContext
from .loop import LearningRateSchedule, TrainingObjective, make_optimizer, step_inputs
from .loop import validate as validate_codec
from .recipes import TrainRecipe
from .recipes import recipe as make_recipe

__all__ = ["Trainer", "train"]

PROBE_STEPS = 30
"""Steps timed before the first estimate of a time-budgeted run's cosine horizon."""
HORIZON_REFRESH_SECONDS = 60.0
"""About how often (training seconds, at the probe's pace) a time-budgeted run re-estimates
its cosine horizon from the pace of the steps since the last estimate, so that a machine
that slows down or speeds up during the run still ends the schedule at the budget."""


def train(database: str | os.PathLike | TrainingSet, run_dir: str | os.PathLike,
          recipe: str | TrainRecipe = "cpu", model: str | CodecConfig = "cpu",
          latent_size: int | None = 32, minutes: float | None = None,
          epochs: int | None = None, steps: int | None = None, resume: bool = False,
          device: str = "cpu", seed: int = 0, progress: bool = True,
          out: str | os.PathLike | None = None,
          init: str | os.PathLike | UniversalCodec | None = None,
          sources=None, classes=None, samplings=None, **overrides) -> UniversalCodec:
    """Train a universal codec on a database folder; returns the trained codec.

    database: a folder with ``database.json`` (train split trains, validation split
    validates), or a prepared `TrainingSet`. run_dir: gets ``checkpoint.pt``, ``tb/``
    and ``model.safetensors`` (+ ``.json``); ``out`` saves the model there too.
    recipe / model: names in `RECIPES` / `MODEL_PRESETS` (or objects); overrides: recipe
    fields (e.g. ``batch_size=32``). Stops after ``steps`` steps, else ``epochs`` epochs,
    else the recipe's epochs, or earlier when ``minutes`` of training have passed
    (counted across resumes). resume: continue from ``run_dir/checkpoint.pt`` exactly.
    init: start from a trained codec instead of a random initialisation -- ``"default"``
    (the shipped weights of ``latent_size``), a saved model's path, or a codec: its
    weights, its configuration (``model`` is then ignored) and its preprocessing (the
    statistics are not refitted), recorded as the parent in the training record. A
    resumed run takes everything from its checkpoint.
    sources / classes / samplings: train (and validate) on the database entries of these
    sources (``synth``, ``mitsuba``, ``file``), classes and samplings (names or kinds:
    ``rings81``, ``ubo2014``, ``sparse``, ``sparse300``) only; None: all. Recorded in the
    training record (``selection``), with what the selection holds.
    """
    ctx = DistributedContext.from_environment(device)
    try:
        return Trainer(database, run_dir, recipe=recipe, model=model, latent_size=latent_size,
                       minutes=minutes, epochs=epochs, steps=steps, resume=resume,
                       device=device, seed=seed, progress=progress, out=out, init=init,
                       sources=sources, classes=classes, samplings=samplings, ctx=ctx,
                       **overrides).run()
    finally:
        ctx.close()


class Trainer:
    """One training run; ``Trainer(...).run()`` is `train` (same arguments, plus ``ctx``:
    this process's `DistributedContext`, a single process when None).

    The constructor only checks the arguments (before any data is read); `setup` builds
    the run, `step` / `validate` / `save` advance and record it, `finish` ends it. After
    `setup`, the run's state is in plain attributes: ``global_step``, ``train_seconds``,
    ``history`` (the periodic validations), ``loss_ema``, ``codec``, ``optimizer``,
    ``scheduler``, ``schedule`` (its ``total`` is the planned last step) and ``tset``."""

    def __init__(self, database: str | os.PathLike | TrainingSet, run_dir: str | os.PathLike,
                 recipe: str | TrainRecipe = "cpu", model: str | CodecConfig = "cpu",
                 latent_size: int | None = 32, minutes: float | None = None,
                 epochs: int | None = None, steps: int | None = None, resume: bool = False,
                 device: str = "cpu", seed: int = 0, progress: bool = True,
                 out: str | os.PathLike | None = None,
                 init: str | os.PathLike | UniversalCodec | None = None,
                 sources=None, classes=None, samplings=None,
                 ctx: DistributedContext | None = None, **overrides):
        _check_budget(minutes, epochs, steps, seed)
        _check_device(device)
        self.ctx = ctx if ctx is not None else DistributedContext()
        self.database, self.run_dir = database, Path(run_dir)
        self.model, self.latent_size, self.init = model, latent_size, init
        self.minutes, self.epochs, self.steps = minutes, epochs, steps
        self.resuming, self.device_name, self.seed = resume, device, int(seed)
        self.progress, self.out = progress, out
        self.selection = {k: None if v is None else [str(x) for x in v] for k, v in
                          (("sources", sources), ("classes", classes),
                           ("samplings", samplings))}
        self.recipe = make_recipe(recipe, **overrides)
        self.recipe_name = recipe if isinstance(recipe, str) else "custom"
        if self.recipe_name != "custom" and overrides:
            self.recipe_name = f"{self.recipe_name}+overrides"
        self.checkpoint_path = self.run_dir / CHECKPOINT_NAME
        self.stopped_by_time = False

    # ------------------------------------------------------------------ setup
    def setup(self) -> None:
        """Build the run: model configuration (or the ``init`` parent), device, the
        checkpoint when resuming (refused unless it is this run's), training set, codec,
        optimiser, schedule, the checkpoint's state, TensorBoard and the progress bar.
        The training clock starts at its end."""
        self._resolve_model()
        checkpoint = self._read_checkpoint() if self.resuming else None
        self._load_data(checkpoint)
        self._build_model()
        if checkpoint is not None:
            self.resume(checkpoint)
        self.budget_s = None if self.minutes is None else float(self.minutes) * 60.0
        self.val_subsets = self.tset.validation_rows(self.recipe.validation_texels,
                                                     self.recipe.validation_pairs)
        self._open_logs()
        self.objective.train()
        self._start_clock()

    def _resolve_model(self) -> None:
        """The codec configuration and its name: the ``init`` parent's, else ``model``'s."""
        self.parent, self.parent_record = (None, None) if self.init is None else \
            _parent_codec(self.init, self.latent_size)
        if self.parent is not None:
            self.model_name = f"init:{self.parent_record['model']}"
            self.config = self.parent.config
        else:
            self.model_name, self.config = _resolve_config(self.model, self.latent_size)
        self.dev = self.ctx.device(self.device_name)
        if self.dev.type == "cuda" and not torch.cuda.is_available():
            raise UnibtfError("device 'cuda' requested but torch sees no CUDA device")

    def _given_selection(self) -> dict:
        return {k: v for k, v in self.selection.items() if v is not None}

    def _read_checkpoint(self) -> dict:
        """``run_dir/checkpoint.pt``, refused unless its recipe, selection, model config
        and seed are this run's."""
        path = self.checkpoint_path
        ckpt = load_checkpoint(path)
        mismatch = []
        if _recipe_key(ckpt["recipe"]) != _recipe_key(self.recipe.to_dict()):
            mismatch.append("recipe")
        if (ckpt.get("selection") or {}) != self._given_selection():
            mismatch.append("selection of sources, classes or samplings")
        if ckpt["config"] != self.config.to_dict():
            mismatch.append("model config")
        if ckpt["seed"] != self.seed:
            mismatch.append("seed")
        if mismatch:
            raise UnibtfError(
                f"{path}: the checkpoint was made with a different "
                f"{', '.join(mismatch)} (recipe {ckpt['recipe_name']!r}, model "
                f"{ckpt['model_name']!r}, k = {ckpt['config'].get('latent_size')}, seed "
                f"{ckpt['seed']}); resume with the same settings")
        return ckpt

    def _load_data(self, checkpoint: dict | None) -> None:
        """The training set on the run's device: a prepared one (re-planned for this
        recipe), or the database folder's with the checkpoint's (or the parent's)
        preprocessing."""
        rec, database = self.recipe, self.database
        if isinstance(database, TrainingSet):
            if self._given_selection():
                raise UnibtfError("sources / classes / samplings select from a database "
                                  "folder, not from a prepared TrainingSet")
            tset = database
            if tset.recipe != rec:
                tset = TrainingSet(tset.train, tset.preprocessing, rec, self.seed,
                                   tset.validation, tset.database, tset.selection, tset.stream)
            self.database_label = tset.database or "<in-memory>"
        else:
            pre = LogStandardize.from_dict(checkpoint["preprocessing"],
                                           str(self.checkpoint_path)) if checkpoint else (
                self.parent.preprocessing if self.parent is not None else None)
            tset = TrainingSet.from_database(database, rec, self.seed,
                                             progress=self.progress and self.ctx.is_main,
                                             preprocessing=pre, cache_dir=self.run_dir,
                                             **self.selection)
            self.database_label = str(Path(database).resolve())
        tset.seed = self.seed
        self.tset = tset.to(self.dev)
        self.steps_per_epoch = self.tset.steps_per_epoch()

    def _build_model(self) -> None:
        """The seeded codec (with the parent's weights), its objective (wrapped for DDP),
        optimiser, step target and learning-rate schedule; the counters at step 0."""
        rec, spe = self.recipe, self.steps_per_epoch
        torch.manual_seed(self.seed)
        codec = UniversalCodec(self.config, self.tset.preprocessing)
        if self.parent is not None:  # the parent's weights, exactly (a checkpoint overrides them)
            codec.load_state_dict(self.parent.state_dict())
        self.objective = TrainingObjective(codec, rec.loss, rec.latent_noise).to(self.dev)
        self.wrapped = self.ctx.wrap(self.objective, self.dev)
        self.params = list(self.objective.parameters())
        self.optimizer = make_optimizer(self.params, rec)
        if self.steps is not None:
            self.max_steps = int(self.steps)
        elif self.epochs is not None:
            self.max_steps = int(self.epochs) * spe
        else:
            self.max_steps = rec.epochs * spe
        self.budget_horizon = self.minutes is not None and self.steps is None and \
            self.epochs is None
        self.horizon_follows_budget = self.budget_horizon and rec.schedule == "cosine"
        self.horizon_refresh_steps: int | None = None  # set by the first estimate
        self.schedule = LearningRateSchedule(rec.schedule, rec.warmup_steps, self.max_steps,
                                             rec.lr_floor)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self.schedule)
        self.global_step, self.train_seconds, self.history, self.loss_ema = 0, 0.0, [], None
        self.first_loss = None

    @property
    def codec(self) -> UniversalCodec:
        """The codec being trained."""
        return self.objective.codec

    def _open_logs(self) -> None:
        """TensorBoard in ``run_dir/tb`` and the progress bar (rank 0 only)."""
        self.writer = self.bar = None
        if not self.ctx.is_main:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.run_dir / "tb"),
                                    purge_step=self.global_step if self.global_step else None)
        if self.progress:
            from tqdm import tqdm

            self.bar = tqdm(total=self.max_steps, initial=self.global_step,
                            desc=f"train {self.recipe_name}", unit="step", dynamic_ncols=True,
                            file=sys.stderr)

    def _start_clock(self) -> None:
        self._t_loop = time.monotonic()
        self._seconds_at_loop = self.train_seconds
        self._last_checkpoint = time.monotonic()
        self._rate_ema = self.last_validation = None
        self._local_steps, self._pace_mark = 0, None  # this call's steps; (step, seconds)

    # ----------------------------------------------------------------- resume
    def resume(self, ckpt: dict) -> None:
        """Continue from ``ckpt`` (a checkpoint of this run, see `setup`): weights,
        optimiser, scheduler, step, training time, validation history, loss average, the
        horizon (a budgeted one stays fixed; else this call's step target) and the RNG
        states, so that the rest of the run is the uninterrupted run's."""
        path = self.checkpoint_path
        try:  # a damaged or hand-edited checkpoint: one line naming the file
            self.codec.load_state_dict(ckpt["model"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
            self.global_step, self.train_seconds = int(ckpt["step"]), float(ckpt["train_seconds"])
            self.history, self.loss_ema = list(ckpt["history"]), ckpt["loss_ema"]
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            first = (str(e).strip().splitlines() or [""])[0]
            raise UnibtfError(f"{path}: the checkpoint's model, optimiser or scheduler "
                              f"state does not fit this run ({type(e).__name__}: {first})") \
                from None
        # a budgeted horizon keeps the checkpoint's value until this call has probed the
        # pace again (this machine, now), then follows the budget left
        if not self.budget_horizon:  # the horizon is this call's step target, not the old one
            self.schedule.total = self.max_steps
            for group, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
                group["lr"] = base * self.schedule(self.scheduler.last_epoch)
        try:
            restore_rng_states(ckpt["rng"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise UnibtfError(f"{path}: the checkpoint's RNG states are damaged "
                              f"({type(e).__name__}: {(str(e).splitlines() or [''])[0]})") \
                from None
        if self.parent_record is None:
            self.parent_record = ckpt.get("parent")  # a resumed fine-tuning keeps its parent

    # ------------------------------------------------------------------- step
    def step(self) -> float:
        """One optimisation step on the global batch of step ``global_step`` (this rank's
        share under DDP); returns the batch's loss. Refuses a non-finite loss before it
        reaches the weights. Estimates the cosine horizon of a time-budgeted run after
        `PROBE_STEPS` timed steps and again about every `HORIZON_REFRESH_SECONDS`, and
        writes the step's scalars."""
        t0 = time.monotonic()
        loss, global_size, local_size = self._batch_loss()
        if self.ctx.any(not bool(torch.isfinite(loss.detach())), self.dev):
            # never train on (and save) NaN weights: stop, keeping the last checkpoint
            raise ParameterError("lr", (
                f"step {self.global_step + 1}: the training loss is {float(loss.detach())} "
                f"(non-finite); the database holds non-finite values or the learning rate "
                f"({ParameterError.NAME}) is too high; {self.checkpoint_path.name} keeps the "
                f"last good state"))
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.recipe.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.params, self.recipe.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.global_step += 1
        loss_value = float(loss.detach()) * (global_size / max(1, local_size)) / \
            self.ctx.world_size if local_size else 0.0
        self._account(loss_value, global_size / max(time.monotonic() - t0, 1e-9))
        return loss_value

    def _batch_loss(self) -> tuple[torch.Tensor, int, int]:
        """The loss of this rank's share of the step's global batch, normalised by the
        global element count (so that DDP's average is the whole batch's gradient);
        with the global and the local batch size."""
        tset, ctx = self.tset, self.ctx
        epoch, index = divmod(self.global_step, self.steps_per_epoch)
        full = tset.batch(self.global_step, epoch, index)
        group, local = tset.batch_values(self.global_step, full)  # streaming: the batch's rows
        batch = local.share(ctx.rank, ctx.world_size)
        inputs = step_inputs(group, batch, self.dev)
        l_pairs = group.n if full.loss_pairs is None else full.loss_pairs.shape[1]
        normaliser = len(full) * l_pairs * 3 / ctx.world_size
        return self.wrapped(*inputs, normaliser), len(full), len(batch)

    def _account(self, loss_value: float, rate: float) -> None:
        """After a step: the loss average, the first loss, the pace (ABRDFs/s), the
        training time, the budgeted horizon's estimates, and the step's scalars."""
        step = self.global_step
        self.loss_ema = loss_value if self.loss_ema is None else \
            0.98 * self.loss_ema + 0.02 * loss_value
        if step == 1:
            self.first_loss = loss_value
        self._rate_ema = rate if self._rate_ema is None else 0.95 * self._rate_ema + 0.05 * rate
        self.train_seconds = self._seconds_at_loop + (time.monotonic() - self._t_loop)
        self._local_steps += 1
        if self.horizon_follows_budget:
            local, every = self._local_steps, self.horizon_refresh_steps
            if local == 1:  # the first step of a call pays warm-up costs: time from its end
                self._pace_mark = (step, self.train_seconds)
            elif local == PROBE_STEPS or (every is not None and local > PROBE_STEPS and
                                          (local - PROBE_STEPS) % every == 0):
                self._estimate_horizon()
        if self.writer is not None:
            self.writer.add_scalar("train/loss", loss_value, step)
            self.writer.add_scalar("train/lr", self.optimizer.param_groups[0]["lr"], step)
            self.writer.add_scalar("train/abrdfs_per_s", rate, step)

    def _estimate_horizon(self) -> None:
        """The cosine schedule's last step for a time budget: the steps the remaining
        time allows at the pace since the last estimate (95 %), at most the step target.
        The first estimate also fixes how many steps apart the next ones come (about
        `HORIZON_REFRESH_SECONDS` at that pace); every rank takes rank 0's values, at the
        same steps, so DDP ranks never disagree on the schedule."""
        step, seconds = self.global_step, self.train_seconds
        mark_step, mark_s = self._pace_mark if self._pace_mark is not None else (0, 0.0)
        per_step = max((seconds - mark_s) / max(1, step - mark_step), 1e-6)
        left = max(0.0, self.budget_s - seconds)
        horizon = min(self.max_steps, step + int(0.95 * left / per_step))
        every = self.horizon_refresh_steps
        if every is None:
            every = max(PROBE_STEPS, int(HORIZON_REFRESH_SECONDS / per_step))
        horizon, every = self.ctx.broadcast_object((horizon, every))
        self.schedule.total, self.horizon_refresh_steps = int(horizon), int(every)
        self._pace_mark = (step, seconds)
        if self.bar is not None:
            self.bar.total = self.schedule.total

    # --------------------------------------------------------------- validate
    def validate(self) -> dict[str, float] | None:
        """The periodic validation (rank 0, when there are validation materials): the
        mean L1 and MSE x 1e4 over the materials' fixed texel and pair subsets, appended
        to ``history`` and written to TensorBoard; None elsewhere."""
        if not self.ctx.is_main or self.tset.validation is None:
            return None
        per = validate_codec(self.codec, self.tset.validation, self.val_subsets, self.dev)
        self.objective.train()
        mean = _mean_metrics(per)
        step = self.global_step
        self.history.append({"step": step, "epoch": step / self.steps_per_epoch, **mean})
        if self.writer is not None:
            self.writer.add_scalar("val/l1", mean["l1"], step)
            self.writer.add_scalar("val/mse_x1e4", mean["mse_x1e4"], step)
        return mean

    # ------------------------------------------------------------------- save
    def checkpoint_state(self) -> dict:
        """What ``checkpoint.pt`` holds besides its format tag and the RNG states (see
        `unibtf.train.checkpoint`; the keys are read back by `resume`)."""
        step, spe = self.global_step, self.steps_per_epoch
        return {"model": self.codec.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "step": step, "epoch": step // spe,
                "batch_in_epoch": step % spe, "steps_per_epoch": spe,
                "train_seconds": self.train_seconds, "history": self.history,
                "loss_ema": self.loss_ema,
                "horizon_fixed": self.horizon_refresh_steps is not None or not self.budget_horizon,
                "planned_steps": self.schedule.total, "recipe": self.recipe.to_dict(),
                "recipe_name": self.recipe_name, "config": self.config.to_dict(),
                "model_name": self.model_name,
                "preprocessing": self.tset.preprocessing.to_dict(), "seed": self.seed,
                "database": self.database_label, "parent": self.parent_record,
                "selection": self._given_selection()}

    def save(self) -> Path | None:
        """Write ``run_dir/checkpoint.pt`` atomically (rank 0; None elsewhere)."""
        if not self.ctx.is_main:
            return None
        path = save_checkpoint(self.checkpoint_path, self.checkpoint_state())
        self._last_checkpoint = time.monotonic()
        return path

    def _checkpoint_due(self) -> bool:
        return self.ctx.is_main and time.monotonic() - self._last_checkpoint >= \
            self.recipe.checkpoint_minutes * 60.0

    # -------------------------------------------------------------------- run
    def run(self) -> UniversalCodec:
        """`setup`, then `step` until the step target or the time budget, validating
        every ``validation_interval`` steps and checkpointing every
        ``checkpoint_minutes``; then `finish`. Returns the trained codec."""
        self.setup()
        while self.global_step < self.max_steps:
            if self.budget_s is not None and \
                    self.ctx.any(self.train_seconds >= self.budget_s, self.dev):
                self.stopped_by_time = True
                break
            self.step()
            if self.global_step % self.recipe.validation_interval == 0:
                self.last_validation = self.validate()
            self._show_progress()
            if self._checkpoint_due():
                self.save()
        return self.finish()

    def _show_progress(self) -> None:
        if self.bar is None:
            return
        post = {"loss": f"{self.loss_ema:.4f}", "ABRDF/s": f"{self._rate_ema:.0f}",
                "epoch": f"{self.global_step / self.steps_per_epoch:.1f}"}
        if self.last_validation:
            post["val_mse1e4"] = f"{self.last_validation['mse_x1e4']:.1f}"
        self.bar.set_postfix(post, refresh=False)
        self.bar.update(1)

    # ----------------------------------------------------------------- finish
    def finish(self) -> UniversalCodec:
        """End the run: a last validation unless the last step had one, the final
        checkpoint, the recorded final validation, the training record and the model
        files (rank 0); every rank waits for rank 0. Returns the codec in eval mode."""
        if self.bar is not None:
            self.bar.close()
        self.tset.close()  # the stream's loader, if any
        codec = self.codec
        if self.ctx.is_main:
            if self.global_step % self.recipe.validation_interval != 0 or \
                    self.last_validation is None:
                self.validate()
            self.save()
            final = {}
            if self.tset.validation is not None:
                subsets = self.tset.validation_rows(self.recipe.final_validation_texels, None,
                                                    stream=4)
                final = validate_codec(codec, self.tset.validation, subsets, self.dev)
            codec.training_record = self.training_record(final)
            codec.save(self.run_dir / "model.safetensors")
            if self.out is not None:
                codec.save(self.out)
            self._report(_mean_metrics(final))
        self.ctx.barrier()
        self.wrapped = None  # let go of DDP before the process group closes
        return codec.eval()

    def training_record(self, final: dict[str, dict[str, float]]) -> dict:
        """The record saved with the model: recipe, model, data, the run's counts and
        losses, the validation history and the final per-material validation ``final``,
        when and where it ran, and the command (paths as `unibtf.record_paths` writes
        them: relative to the working directory, else by name)."""
        mean = _mean_metrics(final)
        step, spe = self.global_step, self.steps_per_epoch
        stream = self.tset.stream_stats()
        if stream is not None and stream.get("cache"):
            stream = {**stream, "cache": portable_path(stream["cache"])}
        return {
            "recipe": self.recipe_name, "recipe_fields": self.recipe.to_dict(),
            "model": self.model_name, "database": portable_path(self.database_label),
            "seed": self.seed, "steps": step, "epochs": step / spe, "steps_per_epoch": spe,
            "train_seconds": round(self.train_seconds, 1),
            "stopped_by_time_budget": self.stopped_by_time,
            "loss": self.recipe.loss,  # what the two train losses below are: "l1" or "l2"
            "final_train_loss": self.loss_ema,
            "first_step_loss": self.first_loss,
            "parent": self.parent_record,
            "selection": self.tset.selection,
            "stream": stream,
            "final_validation_l1": mean.get("l1"),
            "final_validation_mse_x1e4": mean.get("mse_x1e4"),
            "validation_mse_x1e4": {k: v["mse_x1e4"] for k, v in final.items()},
            "validation_texels_per_material": self.recipe.final_validation_texels,
            "validation_history": self.history,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "hardware": _hardware(self.dev, self.ctx.world_size),
            "command": recorded_command(sys.argv, _main_package()),
        }

    def _report(self, mean: dict[str, float]) -> None:
        """The final TensorBoard scalar, the writer closed, and one line on stderr."""
        if self.writer is not None:
            if mean:
                self.writer.add_scalar("val/final_mse_x1e4", mean["mse_x1e4"], self.global_step)
            self.writer.close()
        if self.progress:
            step = self.global_step
            msg = f"trained {step} steps ({step / self.steps_per_epoch:.1f} epochs) in " \
                  f"{self.train_seconds:.0f} s"
            if mean:
                msg += f"; validation MSE x1e4 {mean['mse_x1e4']:.2f}, L1 {mean['l1']:.4f}"
            print(msg, file=sys.stderr)


def recorded_command(argv: list[str], module: str | None = None) -> str:
    """The command line as a training record keeps it (`portable_command`: the program by
    its name, path arguments without this machine's folders); a package run with
    ``python -m`` (``argv[0]`` is its ``__main__.py``; ``module`` names the package) as
    ``python -m MODULE``."""
    words = list(argv)
    if words and os.path.basename(words[0]) == "__main__.py" and module:
        words[:1] = ["python", "-m", module]
    return portable_command(words)


def _main_package() -> str | None:
    """The package this process runs as ``python -m PACKAGE`` (None otherwise)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    return getattr(spec, "parent", None) or None


def _mean_metrics(per_material: dict) -> dict[str, float]:
    if not per_material:
        return {}
    keys = next(iter(per_material.values())).keys()
    return {k: sum(m[k] for m in per_material.values()) / len(per_material) for k in keys}


def _hardware(device: torch.device, world: int) -> str:
    cpu = platform.processor() or platform.machine()
    desc = f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, " \
           f"{torch.get_num_threads()} threads"
    if device.type == "cuda":
        desc = f"{torch.cuda.get_device_name(device)}; " + desc
    return desc + (f", {world} DDP processes" if world > 1 else "")


def _resolve_config(model, latent_size) -> tuple[str, CodecConfig]:
    if isinstance(model, CodecConfig):
        return "custom", model if latent_size is None else \
            CodecConfig(**{**model.to_dict(), "latent_size": latent_size})
    return str(model), model_preset(str(model), latent_size)


def _recipe_key(fields: dict) -> dict:
    """A recipe's fields as a resume compares them: the RAM cap left out (it changes
    where the values are read from, not the batches), a None sampling mix like a
    recipe written before the field, the mix's pairs as lists."""
    d = dict(fields)
    d.pop("memory_limit_gb", None)
    if d.get("sampling_mix") is None:
        d.pop("sampling_mix", None)
    else:
        d["sampling_mix"] = [[str(k), float(w)] for k, w in d["sampling_mix"]]
    return d


def _check_budget(minutes, epochs, steps, seed) -> None:
    """Refuse a budget or seed that cannot mean anything, before any data is read."""
    if minutes is not None and not (math.isfinite(float(minutes)) and float(minutes) > 0):
        raise UnibtfError(f"minutes must be a finite number > 0, got {minutes}")
    if epochs is not None and int(epochs) < 1:
        raise UnibtfError(f"epochs must be >= 1, got {epochs}")
    if steps is not None and int(steps) < 0:
        raise UnibtfError(f"steps must be >= 0, got {steps}")
    if not 0 <= int(seed) < 2 ** 32:
        raise UnibtfError(f"seed must be in 0 .. 2^32 - 1, got {seed}")


def _check_device(device: str) -> None:
    try:
        torch.device(device)
    except (RuntimeError, TypeError):
        raise UnibtfError(f"device must be a torch device such as 'cpu', 'cuda' or "
                          f"'cuda:1', got {device!r}") from None


def _parent_codec(init, latent_size) -> tuple[UniversalCodec, dict]:
    """The codec ``init`` names and what the training record keeps of it."""
    if isinstance(init, UniversalCodec):
        parent, label = init, "<codec object>"
    else:
        parent = load_codec(init, 32 if latent_size is None else int(latent_size))
        label = (f"default (shipped cpu_k{parent.latent_size})" if str(init) == "default"
                 else Path(init).name)
    t = parent.training_record or {}
    summary = {"model": label, "config": parent.config.to_dict(),
               "preprocessing": parent.preprocessing.to_dict(),
               "steps": t.get("steps"), "database": t.get("database"),
               "final_validation_mse_x1e4": t.get("final_validation_mse_x1e4")}
    if t.get("init"):  # a start not made by the trainer (unibtf.train.pca_init): how
        summary["made_by"] = str(t["init"])
    return parent, summary
