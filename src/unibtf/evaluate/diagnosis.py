"""Accuracy diagnosis of a universal codec on one material (issue 18).

Two probes that separate the encoder from the decoder, and one breakdown of where the
error sits, all scored with the Table 1 metric (`metrics.mse_x1e4`: MSE x 1e4 on
preprocessed values at measured pairs):

- `fit_material`: optimise a material's per-texel latents, alone (decoder frozen: what
  a perfect encoder could reach with this decoder) or together with the decoder (what
  this decoder architecture can reach on this material alone), by Adam on the
  training's own objective (`decoder_l1_loss`: L1 on preprocessed values, its fused
  forward + backward), a random subset of texels and of pairs per step, the learning
  rates decaying linearly to `FitConfig.final_lr_fraction` over the budget. Every
  `FitConfig.check_every` steps the metric is taken on fixed check texels x pairs; the
  fit stops when the budget (minutes or steps) is spent or when it has converged: the
  best check improved by less than `FitConfig.tolerance` (relative) over the last
  `FitConfig.patience` checks. The returned `FitResult` holds that curve, the
  optimisation seconds (checks excluded) and whether it converged.
- `score_latents`: the metric of latents decoded at given pairs.
- `error_breakdown`: squared errors summed per bin of the light's and the view's polar
  angle and of the ground truth's linear value (deep shadow / diffuse / highlight),
  with each bin's MSE x 1e4 and its share of the total squared error.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..encode import decode_at_pairs
from ..errors import UnibtfError
from ..model.decoder import Decoder
from ..model.decoder_training import decoder_l1_loss

__all__ = ["FitConfig", "FitResult", "fit_material", "score_latents", "error_breakdown",
           "VALUE_LEVELS"]

VALUE_LEVELS = (("deep shadow", 0.0, 0.01), ("diffuse", 0.01, 0.5), ("highlight", 0.5, np.inf))
"""(name, low, high) bins of a ground-truth *linear* value (radiance for unit irradiance,
per RGB channel): below 0.01, 0.01 up to 0.5, 0.5 and above."""


@dataclass(frozen=True)
class FitConfig:
    """Budget and optimiser of one `fit_material` run."""

    train_decoder: bool = False
    """False: latents only, the decoder frozen; True: decoder and latents together."""
    minutes: float = 1.0
    """Optimisation time budget (checks excluded)."""
    max_steps: int | None = None
    """Step budget (None: only the time budget); the learning-rate decay follows
    whichever budget is given (steps when both)."""
    texels_per_step: int | None = None
    """Texels per step, drawn at random (None: every texel every step)."""
    pairs_per_step: int = 128
    """Random pairs per texel per step (independent per texel) on which the L1 is taken."""
    lr_latents: float = 1e-2
    """Adam learning rate of the latents at the start."""
    lr_decoder: float = 1e-3
    """Adam learning rate of the decoder at the start (``train_decoder`` only)."""
    final_lr_fraction: float = 0.1
    """The rates decay linearly to this fraction of their start at the end of the budget."""
    check_every: int = 25
    """Steps between two checks of the metric."""
    check_texels: int = 256
    """Texels of each check (a fixed seeded subset; all when the material has fewer)."""
    patience: int = 4
    """Checks over which the best check must improve by `tolerance` to go on."""
    tolerance: float = 0.005
    """Relative improvement of the best check over `patience` checks below which the fit
    counts as converged and stops."""
    seed: int = 0

    def to_dict(self) -> dict:
        """The config as a JSON-ready dict."""
        return asdict(self)


@dataclass
class FitResult:
    """What `fit_material` returns: the fitted latents [T, k] and decoder, the check curve
    (``step``, ``seconds`` of optimisation so far, ``mse_x1e4`` on the check subset) and
    how it stopped."""

    latents: torch.Tensor
    decoder: Decoder
    history: list[dict] = field(default_factory=list)
    steps: int = 0
    seconds: float = 0.0
    converged: bool = False
    stopped_by: str = ""

    def end_slope(self, fraction: float = 0.5) -> float | None:
        """d log(MSE) / d log(seconds) fitted over the last ``fraction`` of the checks
        (> 0 seconds); None with fewer than three such checks. Near 0: flat; -1: the
        error halves when the time doubles."""
        pts = [(h["seconds"], h["mse_x1e4"]) for h in self.history if h["seconds"] > 0]
        pts = pts[int(len(pts) * (1.0 - fraction)):]
        if len(pts) < 3:
            return None
        x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
        return float(np.polyfit(x, y, 1)[0])


def _check_decoder(decoder: Decoder, latents: torch.Tensor) -> None:
    if latents.ndim != 2 or latents.shape[1] != decoder.latent_size:
        raise UnibtfError(f"latents must have shape (T, {decoder.latent_size}) for this "
                          f"decoder, got {tuple(latents.shape)}")


@torch.no_grad()
def score_latents(decoder: Decoder, latents: torch.Tensor, light_s: torch.Tensor,
                  view_s: torch.Tensor, targets: torch.Tensor) -> float:
    """MSE x 1e4 of latents [T, k] decoded at pairs light_s, view_s [p, 2] against the
    preprocessed targets [T, p, 3]."""
    _check_decoder(decoder, latents)
    y = decode_at_pairs(decoder, latents.detach(), light_s, view_s)  # [T, p, 3]
    return float(1e4 * torch.mean((y.double() - targets.double()) ** 2))


def fit_material(decoder: Decoder, latents: torch.Tensor, values: torch.Tensor,
                 inputs: torch.Tensor, check_pairs: np.ndarray | None = None,
                 config: FitConfig | None = None) -> FitResult:
    """Fit latents (and the decoder, `FitConfig.train_decoder`) to one material.

    decoder: the starting decoder (copied, never modified); latents [T, k]: the starting
    latents (copied); values [T, n, 3]: the material's preprocessed values at its n
    pairs; inputs [n, 4]: their stereographic (s(light), s(view)); check_pairs: the pair
    indices of the checks (None: every pair). Returns a `FitResult` (module docstring).
    """
    import copy

    c = config or FitConfig()
    _check_decoder(decoder, latents)
    t_count, n = values.shape[:2]
    if latents.shape[0] != t_count or inputs.shape != (n, 4) or values.shape[2] != 3:
        raise UnibtfError(f"fit_material needs latents [T, k], values [T, n, 3] and inputs "
                          f"[n, 4] of the same T and n, got {tuple(latents.shape)}, "
                          f"{tuple(values.shape)} and {tuple(inputs.shape)}")
    if c.max_steps is None and c.minutes is None:
        raise UnibtfError("fit_material needs a budget: minutes or max_steps")
    gen = torch.Generator().manual_seed(c.seed)
    dec = copy.deepcopy(decoder).train()
    for p in dec.parameters():
        p.requires_grad_(c.train_decoder)
    z = latents.detach().clone().float().requires_grad_(True)
    groups = [{"params": [z], "lr": c.lr_latents}]
    if c.train_decoder:
        groups.append({"params": list(dec.parameters()), "lr": c.lr_decoder})
    opt = torch.optim.Adam(groups)
    base_lrs = [g["lr"] for g in groups]
    rng = np.random.default_rng([c.seed, 1])
    check_rows = torch.from_numpy(np.sort(rng.choice(t_count, c.check_texels, replace=False))
                                  if t_count > c.check_texels else np.arange(t_count))
    cp = torch.arange(n) if check_pairs is None else torch.as_tensor(check_pairs)
    check_l, check_v = inputs[cp, :2], inputs[cp, 2:]
    check_y = values[check_rows][:, cp]  # [C, p, 3]
    batch = t_count if c.texels_per_step is None else min(c.texels_per_step, t_count)
    pairs = min(c.pairs_per_step, n)
    budget_s = None if c.minutes is None else 60.0 * c.minutes
    result = FitResult(z, dec)

    def check(step: int, seconds: float) -> None:
        dec.eval()
        mse = score_latents(dec, z[check_rows], check_l, check_v, check_y)
        dec.train()
        result.history.append({"step": step, "seconds": round(seconds, 3), "mse_x1e4": mse})

    check(0, 0.0)
    step, seconds = 0, 0.0
    best_at: list[float] = [result.history[0]["mse_x1e4"]]
    while True:
        if c.max_steps is not None and step >= c.max_steps:
            result.stopped_by = "steps"
            break
        if budget_s is not None and seconds >= budget_s:
            result.stopped_by = "minutes"
            break
        t0 = time.perf_counter()
        progress = step / c.max_steps if c.max_steps is not None else seconds / budget_s
        scale = 1.0 - (1.0 - c.final_lr_fraction) * min(1.0, progress)
        for g, lr in zip(opt.param_groups, base_lrs):
            g["lr"] = lr * scale
        rows = torch.arange(t_count) if batch == t_count else \
            torch.randperm(t_count, generator=gen)[:batch]
        pidx = torch.randint(0, n, (len(rows), pairs), generator=gen)  # [B, P]
        targets = values[rows[:, None], pidx]  # [B, P, 3]
        dirs = inputs[pidx]  # [B, P, 4]
        zb = z[rows]
        loss = decoder_l1_loss(dec, zb, dirs[..., :2].contiguous(), dirs[..., 2:].contiguous(),
                               targets.contiguous(), float(targets.numel()))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        seconds += time.perf_counter() - t0
        if step % c.check_every == 0:
            check(step, seconds)
            best_at.append(min(best_at[-1], result.history[-1]["mse_x1e4"]))
            if len(best_at) > c.patience:
                old, new = best_at[-1 - c.patience], best_at[-1]
                if old - new < c.tolerance * old:
                    result.converged = True
                    result.stopped_by = "converged"
                    break
    if result.history[-1]["step"] != step:
        check(step, seconds)
    dec.eval()
    for p in dec.parameters():
        p.requires_grad_(False)
    result.latents = z.detach()
    result.steps, result.seconds = step, seconds
    return result


def error_breakdown(y_pred: np.ndarray, y_true: np.ndarray, v_true: np.ndarray,
                    theta_light_deg: np.ndarray, theta_view_deg: np.ndarray,
                    theta_edges=(0.0, 30.0, 45.0, 60.0, 75.0, 90.0),
                    value_levels=VALUE_LEVELS) -> dict:
    """Where the squared error of a reconstruction sits.

    y_pred, y_true [B, p, 3]: preprocessed prediction and truth; v_true [B, p, 3]: the
    truth's linear values (which value level each scored value is in); theta_light_deg,
    theta_view_deg [p]: the pairs' polar angles (0 = the normal). Returns
    ``{"total": {...}, "light_theta": [...], "view_theta": [...], "value_level": [...]}``,
    each bin ``{"bin", "count", "sse", "mse_x1e4", "share"}`` (share: of the total
    squared error); bins are [low, high), the last theta bin closed.
    """
    y_pred, y_true, v_true = (np.asarray(a, np.float64) for a in (y_pred, y_true, v_true))
    if not (y_pred.shape == y_true.shape == v_true.shape and y_pred.ndim == 3
            and y_pred.shape[2] == 3 and len(theta_light_deg) == y_pred.shape[1]
            and len(theta_view_deg) == y_pred.shape[1]):
        raise UnibtfError(f"error_breakdown needs predictions, truths and linear truths of "
                          f"one shape [B, p, 3] and p polar angles each, got {y_pred.shape}, "
                          f"{y_true.shape}, {v_true.shape}, {len(theta_light_deg)}, "
                          f"{len(theta_view_deg)}")
    sq = (y_pred - y_true) ** 2  # [B, p, 3]
    total = float(sq.sum())

    def row(name: str, mask: np.ndarray) -> dict:
        cnt = int(mask.sum())
        s = float(sq[mask].sum())
        return {"bin": name, "count": cnt, "sse": s,
                "mse_x1e4": 1e4 * s / cnt if cnt else None,
                "share": s / total if total > 0 else 0.0}

    def by_theta(theta: np.ndarray) -> list[dict]:
        theta = np.asarray(theta, np.float64)
        out = []
        for i, (lo, hi) in enumerate(zip(theta_edges[:-1], theta_edges[1:])):
            last = i == len(theta_edges) - 2
            pm = (theta >= lo) & ((theta <= hi) if last else (theta < hi))  # [p]
            out.append(row(f"{lo:g}-{hi:g}", np.broadcast_to(pm[None, :, None], sq.shape)))
        return out

    levels = [row(f"{name} [{lo:g}, {hi:g})", (v_true >= lo) & (v_true < hi))
              for name, lo, hi in value_levels]
    return {"total": row("all", np.ones(sq.shape, bool)),
            "light_theta": by_theta(theta_light_deg), "view_theta": by_theta(theta_view_deg),
            "value_level": levels}
