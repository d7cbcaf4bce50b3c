"""Training the universal basis MLP's feature span for material-adapted codecs (issue 18).

A material-adapted codec (`unibtf.adapt`, ``unibtf encode --adapt``) keeps the universal
codec's hidden layers and refits its output layer to one material: each texel is stored
by q coordinates in the material's own principal subspace of the *feature span* of the
basis MLP's last hidden layer, phi(l, v) = [h_1 .. h_H, 1] per RGB channel. How well
that span holds a material's ABRDFs bounds the adapted codec from below, and ordinary
training (`unibtf.train.trainer`) fits only the M-dimensional universal code inside it.
This module trains the hidden layers for the span itself and then refits the universal
output layer in closed form, so that one codec serves both uses:

1. `span_loss`: a batch of training texels (``materials_per_step`` materials of
   ``batch / materials_per_step`` texels each) at ``pairs`` random measured pairs; every
   texel's least-squares weights in the span (a ridge of ``ridge`` x the Gram matrix's
   mean eigenvalue), then (``rank`` q > 0) each material's fits cut to their own rank-q
   principal subspace, the adapted codec's own step; the loss is the mean squared
   residual, differentiated through the solve. The residual of the cut splits into two
   orthogonal parts, the fit's (y - fit, orthogonal to the span) and the cut's (the
   fits' part outside their subspace); the subspace is found on detached values, and
   since it minimises the second part (it is those fits' PCA), that gives the exact
   gradient (the envelope theorem).
2. `refit_universal_head`: the pooled training texels' best whitened rank-M affine code
   in the trained span (`unibtf.adapt.adapt_material` on them as one BTF at q = M)
   becomes the output layer: an ordinary universal codec of k = M with the projection
   encoder, whose own (non-adapted) code is the training set's optimum in that span.

`train_span` runs both with validation (the validation split's rank-q span error per
material, `span_validation`), a progress bar, and a checkpoint every few minutes from
which ``resume`` continues bit-identically; ``unibtf train-span`` is its command line.
Measured (docs/accuracy.md, "Session 11"): from the fine-tuned k = 256, 6,000 steps (36
minutes on one shared AVX2 core) take Table 1's k = 256 adapted to 32 from 205 to 182, and
its universal code from 176 to 148.

Every sampling of the database trains the span (``samplings``; default all the training
split has), and with ``by_source`` (the default) every source of a sampling that several
sources render: each (sampling, source) pool's materials are held as their own
`TexelSample`, and step i draws its texels and pairs from pool i mod S (round robin, so a
resume stays exact; a source gets its turns however few its materials). The basis
MLP sees no directions but its training pairs: trained on rings81 alone, session 14's
k = 256 fitted Dome 1's wood12 at 27 where rings81's was 1.8; with Dome 1's pairs beside
rings81's the span holds both (docs/accuracy.md, "Session 15"). Validation covers every
pool's validation materials; the closed-form head refit (step 2) pools one pair set,
the primary sampling's (the first of ``samplings``; by default the most common), over all
its sources. The values are held linear and preprocessed per batch (elementwise, so equal
to preprocessing them all at once): one copy of the texels, filled in place
(`sample_texels`), not two.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import UnibtfError
from ..sampling import Sampling, stereographic
from .texel_sample import TexelSample, concat_samples, sample_texels, split_pools, split_samplings

__all__ = ["SPAN_CHECKPOINT_NAME", "SpanRecipe", "refit_universal_head", "span_loss",
           "span_validation", "train_span", "training_pools", "training_samplings",
           "universal_validation", "validation_pools"]

SPAN_CHECKPOINT_NAME = "span_checkpoint.pt"
CHECKPOINT_SECONDS = 300.0
"""Wall time between checkpoints (and one at the end)."""


@dataclass(frozen=True)
class SpanRecipe:
    """The span training's settings (module docstring); defaults: the measured recipe."""

    steps: int = 6000
    """Adam steps (the cosine schedule's horizon)."""
    lr: float = 1e-3
    """Peak learning rate (cosine decay to ``lr_floor`` x it)."""
    lr_floor: float = 0.05
    """Final learning rate as a fraction of ``lr``."""
    pairs: int = 2048
    """Measured pairs per step (a random subset, drawn every step)."""
    batch: int = 512
    """Texels per step."""
    rank: int = 0
    """Cut each material's fits to this rank before the loss (0: the whole span)."""
    materials_per_step: int = 4
    """With ``rank``: materials per batch, ``batch / materials_per_step`` texels each."""
    texels_per_material: int = 256
    """Seeded texels of each training material held in memory."""
    ridge: float = 1e-3
    """Least-squares ridge relative to the Gram matrix' mean eigenvalue."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    validation_interval: int = 500
    """Steps between validations."""
    validation_rank: int = 32
    """The rank q the validation cuts each material's fits to."""
    validation_texels: int = 256
    """Seeded texels of each validation material."""

    def __post_init__(self):
        for name in ("steps", "pairs", "batch", "materials_per_step", "texels_per_material",
                     "validation_interval", "validation_rank", "validation_texels"):
            if int(getattr(self, name)) < 1:
                raise UnibtfError(f"span recipe: {name} must be at least 1, got "
                                  f"{getattr(self, name)}")
        if self.rank < 0 or self.lr <= 0 or self.ridge < 0:
            raise UnibtfError("span recipe: rank and ridge must be >= 0 and lr > 0")
        if self.rank and self.batch // self.materials_per_step <= self.rank:
            raise UnibtfError(f"span recipe: with rank {self.rank}, each material needs more "
                              f"than {self.rank} texels per step (batch {self.batch} / "
                              f"{self.materials_per_step} materials)")


def _with_constant(phi: torch.Tensor) -> torch.Tensor:
    return torch.cat([phi, torch.ones(len(phi), 1, dtype=phi.dtype, device=phi.device)], 1)


def span_loss(hidden, x: torch.Tensor, y: torch.Tensor, ridge: float, rank: int = 0,
              groups: int = 1) -> torch.Tensor:
    """``hidden``: the basis MLP without its output layer; x [P, F] direction features;
    y [B, P, 3] preprocessed values -> the mean squared residual of every texel's
    least-squares fit in [hidden(x), 1] per channel; with ``rank`` q > 0, after cutting the
    fits of each of ``groups`` equal consecutive blocks of texels (one material each) to
    their own rank-q principal subspace (module docstring, step 1): the fit's residual
    plus the part of the fits the cut drops, which is the cut's residual where the fits
    are exact least squares (the two are orthogonal)."""
    phi = _with_constant(hidden(x))  # [P, H + 1]
    p = len(phi)
    gram = phi.T @ phi / p
    lam = ridge * torch.trace(gram).detach() / len(gram)
    rhs = phi.T @ y.permute(1, 0, 2).reshape(p, -1) / p  # [H + 1, 3 B]
    eye = torch.eye(len(gram), dtype=gram.dtype, device=gram.device)
    coef = torch.linalg.solve(gram + lam * eye, rhs)
    fit = (phi @ coef).view(p, y.shape[0], 3).permute(1, 0, 2)  # [B, P, 3]
    if rank <= 0:
        return (fit - y).square().mean()
    if y.shape[0] % groups:
        raise UnibtfError(f"span loss: {y.shape[0]} texels do not split into {groups} "
                          f"equal groups")
    flat = fit.reshape(groups, -1, p * 3)  # [groups, b, 3 P]
    mean = flat.mean(1, keepdim=True)
    centred = flat - mean
    with torch.no_grad():  # the fits' PCA, detached (module docstring)
        _, evecs = torch.linalg.eigh(centred @ centred.transpose(1, 2))  # ascending
        v = centred.transpose(1, 2) @ evecs[..., -rank:]  # [groups, 3 P, q], orthogonal
        v = v / v.norm(dim=1, keepdim=True).clamp_min(1e-12)
    dropped = centred - (centred @ v) @ v.transpose(1, 2)  # the fits' part the cut drops
    return ((fit - y).square().sum() + dropped.square().sum()) / y.numel()


def _direction_inputs(decoder, sampling: Sampling) -> torch.Tensor:
    from ..model.decoder import direction_features

    ls = torch.as_tensor(stereographic(sampling.light), dtype=torch.float32)
    vs = torch.as_tensor(stereographic(sampling.view), dtype=torch.float32)
    return direction_features(ls, vs, decoder.direction_encoding, decoder.direction_frequencies)


@torch.no_grad()
def span_validation(codec, data: TexelSample, rank: int) -> dict[str, float]:
    """Per material of ``data``: MSE x 1e4 (the codec's preprocessed space) of its texels
    fitted in the span at every pair and cut to their own rank ``rank`` (the adapted
    codec's error at q = ``rank`` on those texels, without its ridge)."""
    hidden = codec.decoder.net[:-1]
    x = _direction_inputs(codec.decoder, data.sampling)
    out: dict[str, float] = {}
    for m, (s, e) in enumerate(data.slices()):
        y = codec.preprocess(torch.from_numpy(data.values[s:e])).float()
        q = min(rank, e - s - 1)
        out[Path(data.paths[m]).stem] = float(span_loss(hidden, x, y, 1e-7, q)) * 1e4
    return out


def refit_universal_head(codec, data: TexelSample, latent_size: int | None = None):
    """The universal codec of k = ``latent_size`` (default: the codec's) whose output layer
    is ``data``'s best whitened rank-k code in ``codec``'s feature span (module docstring,
    step 2). Returns (codec, the fraction of the texels' decoded variance kept)."""
    from ..adapt import adapt_material
    from ..btf import ArrayBtf, BtfMetadata

    pooled = ArrayBtf(data.values[None], data.sampling, BtfMetadata(name="training texels"))
    k = codec.latent_size if latent_size is None else int(latent_size)
    refit, _, report = adapt_material(codec, pooled, k)
    return refit, report.explained


def _cosine(recipe: SpanRecipe, step: int) -> float:
    f = 0.5 * (1.0 + math.cos(math.pi * min(step, recipe.steps) / recipe.steps))
    return recipe.lr * (recipe.lr_floor + (1.0 - recipe.lr_floor) * f)


def _batch_rows(data: TexelSample, recipe: SpanRecipe, g: torch.Generator):
    """(row indices, groups) of one step's texels."""
    if not recipe.rank:
        return torch.randint(0, len(data.owner), (recipe.batch,), generator=g), 1
    slices = data.slices()
    groups = min(recipe.materials_per_step, len(slices))
    each = recipe.batch // recipe.materials_per_step
    fewest = min(e - s for s, e in slices)
    if fewest < each:
        raise UnibtfError(f"span training: {each} texels per material per step, but a "
                          f"material holds only {fewest} (texels_per_material)")
    picked = torch.randperm(len(slices), generator=g)[:groups].tolist()
    rows = [slices[m][0] + torch.randperm(slices[m][1] - slices[m][0], generator=g)[:each]
            for m in picked]
    return torch.cat(rows), groups


class _SpanRun:
    """One span training's state: the trained hidden layers, the optimiser, the batch
    generator, the counters and the validation history (what the checkpoint holds)."""

    def __init__(self, codec, recipe: SpanRecipe, seed: int, data: list[TexelSample],
                 held: list[TexelSample], path: Path):
        self.codec, self.recipe, self.seed, self.data, self.held = codec, recipe, seed, data, held
        self.path = path
        self.samplings = [d.label for d in data]  # the pools' names
        self.hidden = codec.decoder.net[:-1]
        self.params = list(self.hidden.parameters())
        for p in codec.parameters():
            p.requires_grad_(False)
        for p in self.params:
            p.requires_grad_(True)
        self.opt = torch.optim.Adam(self.params, lr=recipe.lr)
        self.g = torch.Generator().manual_seed(seed)
        self.x = [_direction_inputs(codec.decoder, d.sampling) for d in data]
        self.config = codec.config.to_dict()
        self.step, self.seconds = 0, 0.0
        self.ema: float | None = None
        self.history: list[dict] = []

    def restore(self) -> None:
        """Continue from the checkpoint at ``path`` (same settings, else refused)."""
        from .checkpoint import _safe_load

        if not self.path.is_file():
            raise UnibtfError(f"{self.path}: no span checkpoint to resume from (start "
                              f"without --resume)")
        state = _safe_load(self.path)
        if not isinstance(state, dict) or state.get("format") != "unibtf-span-checkpoint":
            raise UnibtfError(f"{self.path}: not a unibtf span-training checkpoint")
        if "samplings" not in state and len(self.samplings) == 1:
            state["samplings"] = self.samplings  # written before session 15: one sampling
        for key, want in (("config", self.config), ("recipe", dataclasses.asdict(self.recipe)),
                          ("seed", self.seed), ("samplings", self.samplings)):
            if state.get(key) != want:
                hint = " (--samplings and --by-source / --no-by-source set them)" \
                    if key == "samplings" else ""
                raise UnibtfError(f"{self.path}: the checkpoint's {key} differs from this "
                                  f"run's ({state.get(key)} vs {want}); resume with the same "
                                  f"settings{hint} or use another run folder")
        self.hidden.load_state_dict(state["hidden"])
        self.opt.load_state_dict(state["optimizer"])
        self.g.set_state(state["generator"])
        self.step, self.seconds = int(state["step"]), float(state["seconds"])
        self.history, self.ema = list(state["history"]), state["loss_ema"]

    def save(self) -> None:
        """Write the checkpoint atomically."""
        from .checkpoint import save_checkpoint

        save_checkpoint(self.path, {
            "format": "unibtf-span-checkpoint", "step": self.step, "seconds": self.seconds,
            "history": self.history, "loss_ema": self.ema, "hidden": self.hidden.state_dict(),
            "optimizer": self.opt.state_dict(), "generator": self.g.get_state(),
            "config": self.config, "recipe": dataclasses.asdict(self.recipe),
            "seed": self.seed, "samplings": self.samplings})

    def validate(self) -> dict:
        """Append the validation at this step to the history; returns it."""
        per: dict[str, float] = {}
        per_sampling: dict[str, float] = {}
        for held in self.held:
            one = span_validation(self.codec, held, self.recipe.validation_rank)
            per.update(one)
            per_sampling[held.label] = float(np.mean(list(one.values())))
        entry = {"step": self.step, "train_loss_ema": self.ema,
                 "validation_mse_x1e4": float(np.mean(list(per.values()))),
                 "per_material": per, "seconds": round(self.seconds, 1)}
        if len(self.held) > 1:
            entry["per_sampling"] = per_sampling
        self.history.append(entry)
        return entry

    def train_step(self) -> None:
        """One Adam step on `span_loss` of a fresh batch."""
        r = self.recipe
        for group in self.opt.param_groups:
            group["lr"] = _cosine(r, self.step)
        which = self.step % len(self.data)  # round robin over the pools
        data, x = self.data[which], self.x[which]
        pairs = torch.randperm(x.shape[0], generator=self.g)[:r.pairs]
        rows, groups = _batch_rows(data, r, self.g)
        values = data.values[rows.numpy()[:, None], pairs.numpy()[None, :]]  # [B, P, 3]
        y = self.codec.preprocess(torch.from_numpy(values)).float()  # elementwise
        loss = span_loss(self.hidden, x[pairs], y, r.ridge, r.rank, groups)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.params, r.grad_clip)
        self.opt.step()
        self.step += 1
        value = float(loss.detach())
        self.ema = value if self.ema is None else 0.98 * self.ema + 0.02 * value


@torch.no_grad()
def universal_validation(codec, data: TexelSample) -> dict[str, dict[str, float]]:
    """Per material of ``data``: the universal code's {"l1", "mse_x1e4"} (preprocessed
    values at every measured pair; the latents from the codec's projection encoder), the
    trainer's validation metric (`unibtf.train.loop.validate`). The projection encoder's
    angular weights are the decoder's basis at the pairs: one evaluation serves both."""
    basis = codec.angular_weights(codec.direction_inputs(data.sampling.light,
                                                         data.sampling.view, codec.device))
    out: dict[str, dict[str, float]] = {}  # basis: [n, k + 1, 3]
    for m, (s, e) in enumerate(data.slices()):
        y = codec.preprocess(torch.from_numpy(data.values[s:e])).float()
        z = codec.encode_preprocessed(y, basis)  # [t, k]
        err = basis[None, :, 0] + torch.einsum("tk,nkc->tnc", z, basis[:, 1:]) - y
        out[Path(data.paths[m]).stem] = {"l1": float(err.abs().mean()),
                                         "mse_x1e4": float(err.square().mean()) * 1e4}
    return out


def _refitted(run: _SpanRun, parent_summary: dict, database):
    """The trained run's codec with its output layer refitted, and its training record
    (the trainer's fields, so that the model card reads it: `unibtf.train.model_card`)."""
    import datetime
    import sys

    from ..record_paths import portable_path
    from .trainer import _hardware, _main_package, recorded_command

    codec, recipe, history = run.codec.eval(), run.recipe, run.history
    materials = sum(len(d.paths) for d in run.data)
    texels = sum(int(len(d.owner)) for d in run.data)
    primary = run.data[0].sampling_name  # the refit needs one pair set: the primary's
    run.data = [d for d in run.data if d.sampling_name == primary]  # the others' memory
    data = concat_samples(run.data)  # freed before this copy; its pools' after it
    run.data = []
    for p in codec.parameters():
        p.requires_grad_(False)
    refit, explained = refit_universal_head(codec, data)
    final: dict[str, dict[str, float]] = {}
    for held in run.held:
        final.update(universal_validation(refit, held))
    mean = {key: float(np.mean([v[key] for v in final.values()])) for key in ("l1", "mse_x1e4")}
    refit.training_record = {
        "recipe": "span (unibtf train-span)", "recipe_fields": dataclasses.asdict(recipe),
        "made_by": "span training (unibtf.train.span)",
        "database": portable_path(str(database)), "sampling": data.sampling_name,
        "samplings": run.samplings,
        "materials": materials, "texels": texels, "seed": run.seed,
        "steps": run.step, "planned_steps": recipe.steps, "epochs": 0.0,
        "train_seconds": round(run.seconds, 1),
        "stopped_by_time_budget": run.step < recipe.steps,
        "loss": "l2", "final_train_loss": run.ema,
        "head_refit_explained": explained,
        "span_validation_history": history,
        "final_span_validation_mse_x1e4": history[-1]["validation_mse_x1e4"],
        "span_validation_rank": recipe.validation_rank,
        "final_validation_l1": mean["l1"], "final_validation_mse_x1e4": mean["mse_x1e4"],
        "validation_mse_x1e4": {k: v["mse_x1e4"] for k, v in final.items()},
        "validation_texels_per_material": recipe.validation_texels,
        "parent": parent_summary,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "hardware": _hardware(torch.device("cpu"), 1),
        "command": recorded_command(sys.argv, _main_package())}
    return refit


def training_samplings(database, samplings: list[str] | None = None) -> list:
    """The sampling labels span training draws from: ``samplings`` (each must label some
    training material of ``database``; the first is the head refit's) or, by default,
    every label of the training split, the most common first."""
    have = split_samplings(database, "train")
    if not have:
        raise UnibtfError(f"{database}: the database lists no training materials")
    if not samplings:
        return have
    missing = [name for name in samplings if name not in have]
    if missing:
        raise UnibtfError(f"{database}: no training material has sampling "
                          f"{', '.join(map(repr, missing))} (it has "
                          f"{', '.join(map(repr, have))})")
    return list(dict.fromkeys(samplings))


def training_pools(database, samplings: list[str] | None = None,
                   by_source: bool = True) -> list[tuple]:
    """The (sampling, source) pools span training takes turns over: `training_samplings`,
    each split by source where ``by_source`` and several sources render it
    (`unibtf.train.texel_sample.split_pools`; source None: all of that sampling's)."""
    return split_pools(database, "train", training_samplings(database, samplings), by_source)


def validation_pools(database, trained: list[tuple]) -> list[tuple]:
    """The pools among ``trained`` that the validation split has materials of (refused if
    none): a pool with a source needs that source's validation materials."""
    from ..synth import load_database
    from ..synth.database import entry_source

    entries = [e for e in load_database(database) if e.get("split") == "validation"]
    have = {(e.get("sampling"), entry_source(e)) for e in entries}
    chosen = [(name, source) for name, source in trained
              if any(n == name and (source is None or s == source) for n, s in have)]
    if not chosen:
        names = ", ".join(name if source is None else f"{name}/{source}"
                          for name, source in trained)
        listed = ", ".join(map(repr, split_samplings(database, "validation"))) or "none"
        raise UnibtfError(f"{database}: no validation material has a sampling the run trains "
                          f"on ({names}; the validation split has {listed})")
    return chosen


def _validation_line(entry: dict) -> str:
    each = entry.get("per_sampling")
    parts = f" ({', '.join(f'{k} {v:.3f}' for k, v in each.items())})" if each else ""
    return (f"step {entry['step']}: validation rank-q span MSE x1e4 "
            f"{entry['validation_mse_x1e4']:.3f}{parts} ({entry['seconds']:.0f} s)")


def train_span(database, run_dir, init="default", latent_size: int = 256,
               recipe: SpanRecipe | None = None, minutes: float | None = None,
               resume: bool = False, seed: int = 0, progress: bool = True,
               out=None, stop_at: int | None = None, log=None,
               samplings: list[str] | None = None, by_source: bool = True):
    """Train ``init``'s hidden layers for the feature span and refit its output layer
    (module docstring) on ``database``'s train split, validating on its validation split.
    Writes ``run_dir``/span_checkpoint.pt (every few minutes and at the end) and
    ``run_dir``/model.safetensors (+ .json, with the training record), and ``out`` when
    given. ``init``: 'default' (the shipped codec of ``latent_size``), a model path or a
    `UniversalCodec` (copied, not changed). ``minutes`` / ``stop_at``: stop cleanly after
    this wall time / at this step (the schedule's horizon stays ``recipe.steps``; resume
    goes on). ``log``: takes each validation's line where there is no progress bar (the
    bar prints them otherwise); None: silent. ``samplings``: the sampling labels to train on
    (`training_samplings`; default every one the training split has, the most common
    first: the head refit's). ``by_source``: take turns over each sampling's sources too
    (`training_pools`). Returns the refitted codec."""
    from ..adapt import check_adaptable
    from .trainer import _parent_codec

    recipe = recipe or SpanRecipe()
    run_dir = Path(run_dir)
    codec, parent_summary = _parent_codec(init, latent_size)
    check_adaptable(codec)
    codec = copy.deepcopy(codec).cpu().train()
    torch.manual_seed(seed)
    pools = training_pools(database, samplings, by_source)
    data = [sample_texels(database, "train", recipe.texels_per_material, seed, name, source)
            for name, source in pools]
    held = [sample_texels(database, "validation", recipe.validation_texels, seed + 1, name,
                          source) for name, source in validation_pools(database, pools)]
    run = _SpanRun(codec, recipe, seed, data, held, run_dir / SPAN_CHECKPOINT_NAME)
    del data  # the run holds the pools (and frees them before the head refit)
    if resume:
        run.restore()
    elif run.path.exists():
        raise UnibtfError(f"{run.path} exists: pass --resume to continue it, or choose "
                          f"another run folder")
    run_dir.mkdir(parents=True, exist_ok=True)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=recipe.steps, initial=run.step, desc="span", unit="step")
    say = bar.write if bar is not None else log
    if not run.history:
        entry = run.validate()
        if say:
            say(_validation_line(entry))
    t_start = last_ckpt = time.perf_counter()
    base_seconds = run.seconds
    while run.step < recipe.steps:
        if (minutes is not None and time.perf_counter() - t_start > 60.0 * minutes) or (
                stop_at is not None and run.step >= stop_at):
            break
        run.train_step()
        run.seconds = base_seconds + time.perf_counter() - t_start
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{run.ema:.4g}",
                            val=f"{run.history[-1]['validation_mse_x1e4']:.4g}")
        if run.step % recipe.validation_interval == 0 or run.step == recipe.steps:
            entry = run.validate()
            if say:
                say(_validation_line(entry))
        if time.perf_counter() - last_ckpt > CHECKPOINT_SECONDS:
            run.save()
            last_ckpt = time.perf_counter()
    if bar is not None:
        bar.close()
    if run.history[-1]["step"] != run.step:
        run.validate()
    run.save()
    refit = _refitted(run, parent_summary, database)
    refit.save(run_dir / "model.safetensors")
    if out is not None:
        refit.save(out)
    return refit
