"""The trainer: `train(database, run_dir, ...)` runs a recipe end to end.

One step (SPEC 3): the step's global batch comes from `TrainingSet.batch` (a pure
function of seed and step); the angular MLP runs *once* over the step's encoder pairs
(all n pairs for ``paper``, a shared random pool for ``cpu``) and its weights are
shared by every ABRDF of the batch; each ABRDF's random 20..100 % subset is a mask in
`pool_features`; the decoder runs on the loss pairs of every ABRDF (all n for
``paper``, a gathered random subset for ``cpu``); L1 on preprocessed values, after one
random RGB permutation per ABRDF applied to input and target alike.

Around it: a tqdm bar (loss, ABRDFs/s), TensorBoard scalars in ``run_dir/tb``,
validation on the held-out materials every ``validation_interval`` steps (L1 and the
SPEC 2 metric MSE x 1e4 on preprocessed values at measured pairs, on a fixed random
subset of texels), an atomic ``run_dir/checkpoint.pt`` every ``checkpoint_minutes`` and
at the end, exact resume, a time budget, DDP under torchrun (see `distributed`), and
the final model saved with `UniversalCodec.save` plus its training record.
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
from torch import nn

from ..errors import UnibtfError
from ..model.codec import CodecConfig, UniversalCodec
from ..model.decoder_training import decoder_l1_loss
from ..model.presets import model_preset
from .checkpoint import CHECKPOINT_NAME, load_checkpoint, restore_rng_states, save_checkpoint
from .data import Batch, MaterialSet, SamplingGroup, TrainingSet
from .distributed import DistributedContext
from .recipes import TrainRecipe, recipe as make_recipe

__all__ = ["train", "TrainingObjective", "step_inputs", "make_optimizer", "validate",
           "LearningRateSchedule"]

_PROBE_STEPS = 30
"""Steps timed before fixing the cosine horizon of a time-budgeted run."""


class LearningRateSchedule:
    """Multiplier of the peak lr at a step: constant, or linear warm-up + cosine decay.

    A callable object (not a lambda) so that `LambdaLR.state_dict` saves ``total``."""

    def __init__(self, kind: str, warmup: int, total: int, floor: float):
        self.kind, self.warmup, self.total, self.floor = kind, int(warmup), int(total), floor

    def __call__(self, step: int) -> float:
        if self.kind == "constant":
            return 1.0
        if step < self.warmup:
            return (step + 1) / self.warmup
        p = min(1.0, (step - self.warmup) / max(1, self.total - self.warmup))
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * p))


class TrainingObjective(nn.Module):
    """The codec plus the step's loss, as one module (what DDP wraps)."""

    def __init__(self, codec: UniversalCodec, loss: str = "l1"):
        super().__init__()
        self.codec = codec
        self.loss = loss  # the recipe's: "l1" or "l2"

    def forward(self, encoder_inputs: torch.Tensor, encoder_values: torch.Tensor,
                mask: torch.Tensor, light_s: torch.Tensor, view_s: torch.Tensor,
                targets: torch.Tensor, normaliser: float) -> torch.Tensor:
        """encoder_inputs [P, 4]; encoder_values [B, P, 3]; mask [B, P];
        light_s, view_s [B, L, 2]; targets [B, L, 3] -> sum |pred - target| / normaliser."""
        weights = self.codec.angular_weights(encoder_inputs)  # [P, 3, m], once per step
        latents = self.codec.encode_preprocessed(encoder_values, weights, mask)  # [B, k]
        return self.decoder_loss(latents, light_s, view_s, targets, normaliser)

    def decoder_loss(self, latents: torch.Tensor, light_s: torch.Tensor, view_s: torch.Tensor,
                     targets: torch.Tensor, normaliser: float) -> torch.Tensor:
        """The L1 loss of the decoder on the loss pairs; its forward + backward run fused,
        chunk by chunk (float32 CPU; `decoder_l1_loss`)."""
        return decoder_l1_loss(self.codec.decoder, latents, light_s, view_s, targets,
                               normaliser, loss=self.loss)


def make_optimizer(params, rec: TrainRecipe) -> torch.optim.Optimizer:
    """The recipe's optimiser over ``params``: SGD, or Adam with its fused kernel (one
    pass over all parameters; measured 0.5 ms vs 1.3-1.6 ms per ``cpu`` step)."""
    params = list(params)
    if rec.optimizer == "sgd":
        return torch.optim.SGD(params, lr=rec.lr)
    fused = all(p.dtype.is_floating_point and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, lr=rec.lr, fused=fused or None)


def step_inputs(group: SamplingGroup, batch: Batch, device: torch.device):
    """Gather a batch's tensors on ``device``: (encoder_inputs [P, 4], encoder_values
    [B, P, 3], mask [B, P], light_s [B, L, 2], view_s [B, L, 2], targets [B, L, 3]).

    Every value carries its ABRDF's channel permutation. Subsets of pairs (the ``cpu``
    recipe's pool and loss pairs) are gathered in one pass each, straight from the flat
    value tensor with the permutation folded into the indices (measured 2-3x faster than
    2-D advanced indexing followed by a permuting gather)."""
    rows = batch.rows.to(device)
    pool = batch.encoder_pairs.to(device)
    ch = batch.channels.to(device)  # [B, 3]
    values = group.values  # [T, n, 3]
    n = group.n
    b = rows.shape[0]

    def permuted(v):  # [B, X, 3] -> channels reordered per ABRDF
        return v.gather(2, ch[:, None, :].expand(b, v.shape[1], 3))

    def gathered(pairs):  # pairs [B, X] or [1, X] -> [B, X, 3] float32, permuted
        # from the flat view of the (contiguous, see SamplingGroup) values
        index = ((rows[:, None] * n + pairs) * 3)[:, :, None] + ch[:, None, :]  # [B, X, 3]
        flat = values.view(-1).index_select(0, index.view(-1))
        return flat.view(index.shape).float()

    full_pool = pool.shape[0] == n
    if batch.loss_pairs is None:
        targets = permuted(values[rows].float())  # [B, n, 3]
        light_s = group.inputs[None, :, :2].expand(b, n, 2)
        view_s = group.inputs[None, :, 2:].expand(b, n, 2)
        enc = targets if full_pool else targets[:, pool]
    else:
        lp = batch.loss_pairs.to(device)  # [B, L]
        targets = gathered(lp)  # [B, L, 3]
        enc = permuted(values[rows].float()) if full_pool else gathered(pool[None, :])
        pair_inputs = group.inputs[lp]  # [B, L, 4]
        light_s, view_s = pair_inputs[..., :2], pair_inputs[..., 2:]
    return group.inputs[pool], enc, batch.mask.to(device), light_s, view_s, targets


@torch.no_grad()
def validate(codec: UniversalCodec, materials: MaterialSet, subsets, device,
             decode_chunk: int = 65536) -> dict[str, dict[str, float]]:
    """Per material {"l1", "mse_x1e4"} on preprocessed values at measured pairs.

    ``subsets``: per material (group, rows [t], pairs [p] or None for all); the encoder
    sees all pairs of each texel, the errors are taken at ``pairs``."""
    codec.eval()
    weights_of: dict[int, torch.Tensor] = {}
    out = {}
    for i, (gi, rows, pairs) in enumerate(subsets):
        group = materials.groups[gi]
        if gi not in weights_of:
            weights_of[gi] = codec.angular_weights(group.inputs.to(device))  # [n, 3, m]
        weights = weights_of[gi]
        inputs = group.inputs.to(device)
        if pairs is not None:
            pairs = pairs.to(device)
            inputs = inputs[pairs]
        npairs = inputs.shape[0]
        per_chunk = max(1, decode_chunk // npairs)
        abs_sum = sq_sum = 0.0
        count = 0
        for s in range(0, rows.shape[0], per_chunk):
            y = group.values[rows[s:s + per_chunk].to(group.values.device)].to(
                device=device, dtype=torch.float32)  # [t, n, 3]
            z = codec.encode_preprocessed(y, weights)  # [t, k]
            target = y if pairs is None else y[:, pairs]  # [t, p, 3]
            t = y.shape[0]
            pred = codec.decode_preprocessed(
                z[:, None, :].expand(t, npairs, z.shape[1]).reshape(-1, z.shape[1]),
                inputs[None, :, :2].expand(t, npairs, 2).reshape(-1, 2),
                inputs[None, :, 2:].expand(t, npairs, 2).reshape(-1, 2)).view(t, npairs, 3)
            d = pred - target
            abs_sum += float(d.abs().sum())
            sq_sum += float((d * d).sum())
            count += d.numel()
        out[materials.names[i]] = {"l1": abs_sum / count, "mse_x1e4": 1e4 * sq_sum / count}
    return out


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
        selection = {"sources": sources, "classes": classes, "samplings": samplings}
        return _train(ctx, database, Path(run_dir), recipe, model, latent_size, minutes,
                      epochs, steps, resume, device, seed, progress, out, overrides, init,
                      {k: None if v is None else [str(x) for x in v]
                       for k, v in selection.items()})
    finally:
        ctx.close()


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
    """The codec ``--init`` names and what the training record keeps of it."""
    from ..model.codec import load_codec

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
    return parent, summary


def _train(ctx, database, run_dir, recipe, model, latent_size, minutes, epochs, steps, resume,
           device, seed, progress, out, overrides, init=None, selection=None
           ) -> UniversalCodec:
    _check_budget(minutes, epochs, steps, seed)
    _check_device(device)
    rec = make_recipe(recipe, **overrides)
    recipe_name = recipe if isinstance(recipe, str) else "custom"
    if recipe_name != "custom" and overrides:
        recipe_name = f"{recipe_name}+overrides"
    parent, parent_record = (None, None) if init is None else _parent_codec(init, latent_size)
    if parent is not None:
        model_name, config = f"init:{parent_record['model']}", parent.config
    else:
        model_name, config = _resolve_config(model, latent_size)
    dev = ctx.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UnibtfError("device 'cuda' requested but torch sees no CUDA device")
    main = ctx.is_main
    run_dir = Path(run_dir)
    ckpt_path = run_dir / CHECKPOINT_NAME

    ckpt = None
    if resume:
        ckpt = load_checkpoint(ckpt_path)
        mismatch = []
        if _recipe_key(ckpt["recipe"]) != _recipe_key(rec.to_dict()):
            mismatch.append("recipe")
        if (ckpt.get("selection") or {}) != {k: v for k, v in (selection or {}).items()
                                             if v is not None}:
            mismatch.append("selection of sources, classes or samplings")
        if ckpt["config"] != config.to_dict():
            mismatch.append("model config")
        if ckpt["seed"] != int(seed):
            mismatch.append("seed")
        if mismatch:
            raise UnibtfError(
                f"{ckpt_path}: the checkpoint was made with a different "
                f"{', '.join(mismatch)} (recipe {ckpt['recipe_name']!r}, model "
                f"{ckpt['model_name']!r}, k = {ckpt['config'].get('latent_size')}, seed "
                f"{ckpt['seed']}); resume with the same settings")

    # ---- data
    if isinstance(database, TrainingSet):
        if any(v is not None for v in (selection or {}).values()):
            raise UnibtfError("sources / classes / samplings select from a database folder, "
                              "not from a prepared TrainingSet")
        tset = database
        if tset.recipe != rec:
            tset = TrainingSet(tset.train, tset.preprocessing, rec, seed, tset.validation,
                               tset.database, tset.selection, tset.stream)
        db_label = tset.database or "<in-memory>"
    else:
        from ..preprocess import LogStandardize

        pre = LogStandardize.from_dict(ckpt["preprocessing"], str(ckpt_path)) if ckpt else (
            parent.preprocessing if parent is not None else None)
        tset = TrainingSet.from_database(database, rec, seed, progress=progress and main,
                                         preprocessing=pre, cache_dir=run_dir,
                                         **(selection or {}))
        db_label = str(Path(database).resolve())
    tset.seed = int(seed)
    tset = tset.to(dev)
    spe = tset.steps_per_epoch()

    # ---- model, optimiser, schedule
    torch.manual_seed(seed)
    codec = UniversalCodec(config, tset.preprocessing)
    if parent is not None:  # the parent's weights, exactly (a checkpoint overrides them)
        codec.load_state_dict(parent.state_dict())
    objective = TrainingObjective(codec, rec.loss).to(dev)
    wrapped = ctx.wrap(objective, dev)
    params = list(objective.parameters())
    opt = make_optimizer(params, rec)
    if steps is not None:
        max_steps = int(steps)
    elif epochs is not None:
        max_steps = int(epochs) * spe
    else:
        max_steps = rec.epochs * spe
    budget_horizon = minutes is not None and steps is None and epochs is None
    horizon_pending = budget_horizon and rec.schedule == "cosine"
    schedule = LearningRateSchedule(rec.schedule, rec.warmup_steps, max_steps, rec.lr_floor)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, schedule)

    step, train_seconds, history, loss_ema = 0, 0.0, [], None
    first_loss = None
    if ckpt is not None:
        try:  # a damaged or hand-edited checkpoint: one line naming the file
            objective.codec.load_state_dict(ckpt["model"])
            opt.load_state_dict(ckpt["optimizer"])
            sched.load_state_dict(ckpt["scheduler"])
            step, train_seconds = int(ckpt["step"]), float(ckpt["train_seconds"])
            history, loss_ema = list(ckpt["history"]), ckpt["loss_ema"]
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            first = (str(e).strip().splitlines() or [""])[0]
            raise UnibtfError(f"{ckpt_path}: the checkpoint's model, optimiser or scheduler "
                              f"state does not fit this run ({type(e).__name__}: {first})") \
                from None
        horizon_pending = horizon_pending and not ckpt["horizon_fixed"]
        if not budget_horizon:  # the horizon is this call's step target, not the old one
            schedule.total = max_steps
            for group, base in zip(opt.param_groups, sched.base_lrs):
                group["lr"] = base * schedule(sched.last_epoch)
        try:
            restore_rng_states(ckpt["rng"])
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as e:
            raise UnibtfError(f"{ckpt_path}: the checkpoint's RNG states are damaged "
                              f"({type(e).__name__}: {(str(e).splitlines() or [''])[0]})") \
                from None
    if parent_record is None and ckpt is not None:
        parent_record = ckpt.get("parent")  # a resumed fine-tuning keeps its parent
    budget_s = None if minutes is None else float(minutes) * 60.0

    val_subsets = tset.validation_rows(rec.validation_texels, rec.validation_pairs)
    writer = None
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"), purge_step=step if step else None)

    def state(horizon_fixed: bool) -> dict:
        return {"model": objective.codec.state_dict(), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "step": step, "epoch": step // spe,
                "batch_in_epoch": step % spe, "steps_per_epoch": spe,
                "train_seconds": train_seconds, "history": history, "loss_ema": loss_ema,
                "horizon_fixed": horizon_fixed, "planned_steps": schedule.total,
                "recipe": rec.to_dict(), "recipe_name": recipe_name,
                "config": config.to_dict(), "model_name": model_name,
                "preprocessing": tset.preprocessing.to_dict(), "seed": int(seed),
                "database": db_label, "parent": parent_record,
                "selection": {k: v for k, v in (selection or {}).items() if v is not None}}

    def run_validation():
        if not main or tset.validation is None:
            return None
        per = validate(objective.codec, tset.validation, val_subsets, dev)
        objective.train()
        mean = _mean_metrics(per)
        history.append({"step": step, "epoch": step / spe, **mean})
        if writer is not None:
            writer.add_scalar("val/l1", mean["l1"], step)
            writer.add_scalar("val/mse_x1e4", mean["mse_x1e4"], step)
        return mean

    bar = None
    if main and progress:
        from tqdm import tqdm

        bar = tqdm(total=max_steps, initial=step, desc=f"train {recipe_name}", unit="step",
                   dynamic_ncols=True, file=sys.stderr)
    objective.train()
    t_loop = time.monotonic()
    seconds_at_loop = train_seconds
    last_ckpt = time.monotonic()
    probe_start, rate_ema, last_val = None, None, None
    stopped_by_time = False
    while step < max_steps:
        if budget_s is not None and ctx.any(train_seconds >= budget_s, dev):
            stopped_by_time = True
            break
        t0 = time.monotonic()
        epoch, index = divmod(step, spe)
        full = tset.batch(step, epoch, index)
        group, local = tset.batch_values(step, full)  # streaming: just the batch's rows
        batch = local.share(ctx.rank, ctx.world_size)
        inputs = step_inputs(group, batch, dev)
        l_pairs = group.n if full.loss_pairs is None else full.loss_pairs.shape[1]
        normaliser = len(full) * l_pairs * 3 / ctx.world_size
        loss = wrapped(*inputs, normaliser)
        if ctx.any(not bool(torch.isfinite(loss.detach())), dev):
            # never train on (and save) NaN weights: stop, keeping the last checkpoint
            raise UnibtfError(
                f"step {step + 1}: the training loss is {float(loss.detach())} (non-finite); "
                f"the database holds non-finite values or the learning rate is too high "
                f"(--lr); {ckpt_path.name} keeps the last good state")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if rec.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, rec.grad_clip)
        opt.step()
        sched.step()
        step += 1
        loss_value = float(loss.detach()) * (len(full) / max(1, len(batch))) / ctx.world_size \
            if len(batch) else 0.0
        loss_ema = loss_value if loss_ema is None else 0.98 * loss_ema + 0.02 * loss_value
        if step == 1:
            first_loss = loss_value
        dt = time.monotonic() - t0
        rate = len(full) / max(dt, 1e-9)
        rate_ema = rate if rate_ema is None else 0.95 * rate_ema + 0.05 * rate
        train_seconds = seconds_at_loop + (time.monotonic() - t_loop)

        if horizon_pending and step == min(_PROBE_STEPS, max_steps):
            if probe_start is not None:
                per_step = (train_seconds - probe_start) / max(1, step - 1)
                left = budget_s - train_seconds
                horizon = min(max_steps, step + int(0.95 * left / max(per_step, 1e-6)))
            else:
                horizon = max_steps
            schedule.total = int(ctx.broadcast_object(horizon))
            horizon_pending = False
            if bar is not None:
                bar.total = schedule.total
        if step == 1:
            probe_start = train_seconds

        if writer is not None:
            writer.add_scalar("train/loss", loss_value, step)
            writer.add_scalar("train/lr", opt.param_groups[0]["lr"], step)
            writer.add_scalar("train/abrdfs_per_s", rate, step)
        if step % rec.validation_interval == 0:
            last_val = run_validation()
        if bar is not None:
            post = {"loss": f"{loss_ema:.4f}", "ABRDF/s": f"{rate_ema:.0f}",
                    "epoch": f"{step / spe:.1f}"}
            if last_val:
                post["val_mse1e4"] = f"{last_val['mse_x1e4']:.1f}"
            bar.set_postfix(post, refresh=False)
            bar.update(1)
        if main and time.monotonic() - last_ckpt >= rec.checkpoint_minutes * 60.0:
            save_checkpoint(ckpt_path, state(not horizon_pending))
            last_ckpt = time.monotonic()
    if bar is not None:
        bar.close()
    tset.close()  # the stream's loader, if any

    codec = objective.codec
    if main:
        if step % rec.validation_interval != 0 or last_val is None:
            run_validation()
        save_checkpoint(ckpt_path, state(not horizon_pending))
        final = {}
        if tset.validation is not None:
            subsets = tset.validation_rows(rec.final_validation_texels, None, stream=4)
            final = validate(codec, tset.validation, subsets, dev)
        mean = _mean_metrics(final)
        codec.training_record = {
            "recipe": recipe_name, "recipe_fields": rec.to_dict(), "model": model_name,
            "database": db_label, "seed": int(seed), "steps": step, "epochs": step / spe,
            "steps_per_epoch": spe, "train_seconds": round(train_seconds, 1),
            "stopped_by_time_budget": stopped_by_time,
            "loss": rec.loss,  # what the two train losses below are: "l1" or "l2"
            "final_train_loss": loss_ema,
            "first_step_loss": first_loss,
            "parent": parent_record,
            "selection": tset.selection,
            "stream": tset.stream_stats(),
            "final_validation_l1": mean.get("l1"),
            "final_validation_mse_x1e4": mean.get("mse_x1e4"),
            "validation_mse_x1e4": {k: v["mse_x1e4"] for k, v in final.items()},
            "validation_texels_per_material": rec.final_validation_texels,
            "validation_history": history,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "hardware": _hardware(dev, ctx.world_size),
            "command": " ".join(sys.argv),
        }
        codec.save(run_dir / "model.safetensors")
        if out is not None:
            codec.save(out)
        if writer is not None:
            if mean:
                writer.add_scalar("val/final_mse_x1e4", mean["mse_x1e4"], step)
            writer.close()
        if progress:
            msg = f"trained {step} steps ({step / spe:.1f} epochs) in {train_seconds:.0f} s"
            if mean:
                msg += f"; validation MSE x1e4 {mean['mse_x1e4']:.2f}, L1 {mean['l1']:.4f}"
            print(msg, file=sys.stderr)
    ctx.barrier()
    del wrapped
    return codec.eval()

