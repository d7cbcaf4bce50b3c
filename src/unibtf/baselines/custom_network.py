"""The custom network of Rainer et al. 2019 (a baseline: docs/method.md): one autoencoder
per material.

Encoder: the texel's ABRDF in the material's *fixed* pair order, as a 1-D signal with
3 channels (RGB, preprocessed), through 1-D convolutions with ReLU and max-pooling,
then an adaptive max-pool to a fixed length and two linear layers -> latent (k = 8).
It only works at the sampling it was trained on, which is the point of the comparison.
Decoder: the same design as the universal model's (`unibtf.model.decoder.Decoder`,
latent + s(light) + s(view) -> 4 x 106 ReLU -> RGB), so the decoding budget is equal.

Training: on that material alone, L2 loss on preprocessed values (as Rainer et al.),
Adam; per step a batch of texels is encoded from all its pairs and the loss is taken on
a fresh random subset of pairs (``loss_pairs``). By default until converged (the rate
drops on each plateau of the loss; a fair baseline, not a fixed budget; a run whose
plateau is no better than each pair's mean has collapsed and starts again), with a fixed
``steps`` a cosine decay over them instead (500 steps: about a minute on 2 cores).
The record states the steps taken, why it stopped and its seconds
(`CustomNetworkConfig`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from ..btf import Btf
from ..errors import UnibtfError
from ..model.decoder import Decoder
from ..sampling import stereographic

__all__ = ["CustomNetworkConfig", "CustomNetwork", "train_custom_network",
           "material_training_values"]


@dataclass(frozen=True)
class CustomNetworkConfig:
    """Architecture and CPU training budget of the per-material baseline."""

    latent_size: int = 8
    """k, as in Rainer et al. 2019."""
    conv_channels: tuple[int, ...] = (16, 32, 32)
    """Output channels of the 1-D convolutions (kernel `kernel`, each + ReLU + max-pool)."""
    kernel: int = 9
    """Convolution kernel length (pairs)."""
    first_stride: int = 2
    """Stride of the first convolution (halves the cost of the widest layer)."""
    pool: int = 4
    """Max-pool window and stride after each convolution."""
    pooled_length: int = 16
    """Length of the final adaptive max-pool (fixes the linear layer's size)."""
    encoder_hidden: int = 128
    """Hidden width of the linear layers after the convolutions."""
    decoder_hidden: int = 106
    """Decoder hidden width (the universal model's)."""
    decoder_layers: int = 4
    """Decoder hidden layers (the universal model's)."""
    steps: int | None = None
    """Training steps with a cosine schedule (500: about a minute on 2 cores at rings81);
    None: train until converged (the fair baseline): constant rate, multiplied by
    ``lr_decay`` whenever the mean loss of the last ``check_every`` steps has not
    improved on the best by ``plateau_tolerance`` (relative) for ``patience`` checks,
    stopping after ``lr_drops`` such drops or at ``max_steps``."""
    max_steps: int = 10000
    """Cap of a run until convergence."""
    check_every: int = 250
    """Steps per convergence check (the loss is averaged over them)."""
    plateau_tolerance: float = 0.01
    """Smallest relative improvement of the averaged loss that counts as progress."""
    patience: int = 2
    """Checks without progress before the rate drops."""
    lr_decay: float = 0.3
    """Factor of each rate drop."""
    lr_drops: int = 3
    """Rate drops after which a run until convergence stops (converged)."""
    restarts: int = 2
    """A run until convergence whose plateau is no lower than the per-pair mean
    predictor's training loss has collapsed (dead ReLUs from the start: seen on stone12
    of the path-traced set, which stopped at step 2,500 with loss 0.41): it starts again
    from a new seed at ``lr_decay`` times the rate, at most this many times, within the
    same ``max_steps``; the record counts them and says ``collapsed`` if the last one
    collapsed too."""
    batch: int = 32
    """Texels per step."""
    loss_pairs: int = 128
    """Random pairs per step on which the loss is taken (all pairs feed the encoder)."""
    lr: float = 5e-3
    """Adam learning rate at step 0 (cosine decay to 5% of it)."""
    max_texels: int = 4096
    """Training texels: all of a small material, a seeded random subset of a large one."""
    train_threads: int | None = 1
    """torch CPU threads while training (None: leave torch's setting). Its ops are small:
    on a shared 2-core machine 1 thread measured 5x faster per step than 2."""
    seed: int = 0

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict."""
        d = asdict(self)
        d["conv_channels"] = list(self.conv_channels)
        return d


class CustomNetwork(nn.Module):
    """1-D conv + max-pool encoder over the fixed-order ABRDF, and the shared decoder design."""

    def __init__(self, n_pairs: int, config: CustomNetworkConfig | None = None):
        super().__init__()
        self.config = c = config or CustomNetworkConfig()
        self.n_pairs = int(n_pairs)
        mods: list[nn.Module] = []
        cin = 3
        length = self.n_pairs
        for i, cout in enumerate(c.conv_channels):
            stride = c.first_stride if i == 0 else 1
            mods += [nn.Conv1d(cin, cout, c.kernel, stride=stride, padding=c.kernel // 2),
                     nn.ReLU()]
            length = (length + stride - 1) // stride
            if length // c.pool >= c.pooled_length:
                mods.append(nn.MaxPool1d(c.pool))
                length //= c.pool
            cin = cout
        mods.append(nn.AdaptiveMaxPool1d(c.pooled_length))
        self.features = nn.Sequential(*mods)
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(cin * c.pooled_length, c.encoder_hidden),
                                  nn.ReLU(), nn.Linear(c.encoder_hidden, c.latent_size))
        self.decoder = Decoder(c.latent_size, c.decoder_hidden, c.decoder_layers)

    @property
    def latent_size(self) -> int:
        """k, the latent size of the config."""
        return self.config.latent_size

    def encode_preprocessed(self, y: torch.Tensor) -> torch.Tensor:
        """y [B, n, 3] preprocessed, in the training sampling's order -> latents [B, k]."""
        if y.ndim != 3 or y.shape[1] != self.n_pairs or y.shape[2] != 3:
            raise UnibtfError(f"the custom network was trained on {self.n_pairs} pairs and "
                              f"takes (B, {self.n_pairs}, 3), got {tuple(y.shape)}")
        return self.head(self.features(y.transpose(1, 2)))

    def decode_preprocessed(self, latents, light_s, view_s) -> torch.Tensor:
        """latents [N, k], light_s/view_s [N, 2] -> preprocessed RGB [N, 3]."""
        return self.decoder(latents, light_s, view_s)


def material_training_values(btf: Btf, preprocessing, max_texels: int | None = None,
                             seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Preprocessed ABRDFs of a material's texels (all, or a seeded random subset of
    ``max_texels``): (flat indices (T,), values (T, n, 3) float32)."""
    total = btf.height * btf.width
    if max_texels is None or total <= max_texels:
        flat = np.arange(total)
    else:
        flat = np.sort(np.random.default_rng(seed).choice(total, max_texels, replace=False))
    values = np.asarray(btf.read_flat(flat), dtype=np.float32)
    return flat, preprocessing.forward(np.clip(values, 0.0, None)).astype(np.float32)


def train_custom_network(btf: Btf, preprocessing, config: CustomNetworkConfig | None = None,
                         progress: bool = False, values: np.ndarray | None = None
                         ) -> tuple[CustomNetwork, dict]:
    """Train the baseline on ``btf`` alone -> (network in eval mode, training record).

    ``values``: the material's preprocessed ABRDFs ``(T, n, 3)`` if already loaded.
    """
    c = config or CustomNetworkConfig()
    torch.manual_seed(c.seed)
    gen = torch.Generator().manual_seed(c.seed)
    if values is None:
        _, values = material_training_values(btf, preprocessing, c.max_texels, c.seed)
    y_all = torch.from_numpy(np.ascontiguousarray(values))  # [T, n, 3]
    t_count, n = y_all.shape[0], y_all.shape[1]
    dirs_l = torch.as_tensor(stereographic(btf.sampling.light), dtype=torch.float32)  # [n, 2]
    dirs_v = torch.as_tensor(stereographic(btf.sampling.view), dtype=torch.float32)
    converge = c.steps is None
    total = c.max_steps if c.steps is None else int(c.steps)
    loss_pairs = min(c.loss_pairs, n)
    t0 = time.perf_counter()
    losses: list[float] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, desc=f"custom network {btf.name or ''}".strip(), unit="step")
    threads_before = torch.get_num_threads()
    if c.train_threads:
        torch.set_num_threads(int(c.train_threads))
    mean_loss = per_pair_mean_loss(y_all) if converge else None
    stopped_by = "steps"
    restarts = run_start = 0
    lr = c.lr

    def fresh_run(lr: float) -> tuple[CustomNetwork, torch.optim.Adam]:
        net = CustomNetwork(n, c)
        net.train()
        return net, torch.optim.Adam(net.parameters(), lr=lr)

    net, opt = fresh_run(lr)
    sched = None if converge else torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=max(1, total), eta_min=0.05 * c.lr)
    plateau = _Plateau(c) if converge else None
    try:
        while len(losses) < total:
            chunk = min(c.check_every if converge else total, total - len(losses))
            _train_steps(net, opt, sched, range(chunk), y_all, dirs_l, dirs_v, c, gen,
                         loss_pairs, losses)
            if bar is not None:
                bar.update(chunk)
            if plateau is None or not plateau.check(float(np.mean(losses[-chunk:])), opt):
                continue
            assert mean_loss is not None
            if plateau.best < mean_loss:
                stopped_by = "converged"
                break
            stopped_by = "collapsed"  # no better than each pair's mean: start again
            if restarts >= c.restarts:
                break
            restarts += 1
            lr *= c.lr_decay
            torch.manual_seed(c.seed + restarts)
            net, opt = fresh_run(lr)
            plateau = _Plateau(c)
            stopped_by = "steps"
            run_start = len(losses)
    finally:
        torch.set_num_threads(threads_before)
        if bar is not None:
            bar.close()
    net.eval()
    last = losses[run_start:]  # the last run's (after any restart)
    record = {
        "config": c.to_dict(),
        "material": btf.name,
        "texels": int(t_count),
        "pairs": int(n),
        "steps": len(losses),
        "stopped_by": stopped_by,
        "restarts": restarts,
        "per_pair_mean_loss_mse": mean_loss,
        "seconds": round(time.perf_counter() - t0, 2),
        "final_loss_mse": float(np.mean(last[-max(1, len(last) // 10):])) if last else None,
    }
    return net, record


def per_pair_mean_loss(y_all: torch.Tensor, chunk: int = 256) -> float:
    """The training loss (mean squared error, preprocessed) of predicting every pair by
    its mean over the texels: what a collapsed network reaches. Summed ``chunk`` texels
    at a time (bounded memory at 22,801 pairs)."""
    t = y_all.shape[0]
    mean = torch.zeros(y_all.shape[1:], dtype=torch.float64)
    for a in range(0, t, chunk):
        mean += y_all[a:a + chunk].double().sum(dim=0)
    mean /= max(1, t)
    total = 0.0
    for a in range(0, t, chunk):
        total += float(((y_all[a:a + chunk].double() - mean) ** 2).sum())
    return total / max(1, y_all.numel())


class _Plateau:
    """The until-convergence rule of `CustomNetworkConfig` (rate drops on plateaus)."""

    def __init__(self, c: CustomNetworkConfig):
        self.c = c
        self.best = math.inf
        self.stale = 0
        self.drops = 0

    def check(self, loss: float, opt) -> bool:
        """Record one check's mean loss; True when converged."""
        if loss < self.best * (1.0 - self.c.plateau_tolerance):
            self.best, self.stale = loss, 0
            return False
        self.best = min(self.best, loss)
        self.stale += 1
        if self.stale < self.c.patience:
            return False
        self.stale = 0
        self.drops += 1
        if self.drops >= self.c.lr_drops:
            return True
        for group in opt.param_groups:
            group["lr"] *= self.c.lr_decay
        return False


def _train_steps(net, opt, sched, steps, y_all, dirs_l, dirs_v, c, gen, loss_pairs, losses):
    """The optimisation loop: encoder on all pairs, loss on ``loss_pairs`` random pairs."""
    t_count, n = y_all.shape[0], y_all.shape[1]
    for _ in steps:
        tex = torch.randint(0, t_count, (c.batch,), generator=gen)
        y = y_all[tex]  # [B, n, 3]
        z = net.encode_preprocessed(y)  # [B, k]
        pairs = torch.randint(0, n, (c.batch, loss_pairs), generator=gen)  # [B, P]
        target = torch.gather(y, 1, pairs[:, :, None].expand(-1, -1, 3))  # [B, P, 3]
        zz = z[:, None, :].expand(-1, loss_pairs, -1).reshape(-1, c.latent_size)
        pred = net.decode_preprocessed(zz, dirs_l[pairs].reshape(-1, 2),
                                       dirs_v[pairs].reshape(-1, 2))
        loss = torch.mean((pred - target.reshape(-1, 3)) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if sched is not None:
            sched.step()
        losses.append(float(loss.detach()))
