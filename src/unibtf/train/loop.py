"""The training step's parts: its inputs, the objective, the optimiser, the schedule and
the validation metric (the run around them is `unibtf.train.trainer.Trainer`).

One step (docs/method.md, Training): the step's global batch comes from `TrainingSet.batch` (a pure
function of seed and step); the angular MLP runs *once* over the step's encoder pairs
(all n pairs for ``paper``, a shared random pool for ``cpu``) and its weights are
shared by every ABRDF of the batch; each ABRDF's random 20..100 % subset is a mask in
`pool_features`; the decoder runs on the loss pairs of every ABRDF (all n for
``paper``, a gathered random subset for ``cpu``); the recipe's loss (L1 or squared) on
preprocessed values, after one random RGB permutation per ABRDF applied to input and
target alike. `step_inputs` gathers a batch's tensors, `TrainingObjective` is the module
DDP wraps, `make_optimizer` and `LearningRateSchedule` are the recipe's optimiser and
rate, and `validate` is the validation metric (L1 and the docs/conventions.md metric MSE x 1e4 on
preprocessed values at measured pairs).

Quantisation-aware training (the recipe's ``latent_noise``): `quantisation_noise` draws
noise with a latent storage format's error, which the objective adds to the encoder's
latents before the decoder's loss, detached (straight-through: the encoder's gradients
are those of the noisy latents, as if the storage were the identity). A package
scales each channel to the material's own range (`unibtf.export.latent_formats`: the
0.1 / 99.9 percentiles over its texels), but a training batch holds about one texel per
material, so the noise is scaled to the same percentiles over the batch with measured
factors (docs/compression.md, Quantisation-aware decoder); the 0.2 % of a material's
values that a package clamps are not modelled. uint8 / uint4: uniform noise of +- half a
step of `MATERIAL_RANGE_FRACTION` of the batch's range (a material's range); bc7:
Laplace noise (BC7's error is heavy-tailed: measured kurtosis 6-10) whose RMS is
`BC7_NOISE_RMS` of the batch's range for the channel's component in its RGBA layer
(channel c is component c % 4: etcpak's BC7 encoder spends its bits unevenly on them).
The noise is per texel, independent: a batch holds random texels, not the 4 x 4 blocks
of a map, so the real block round trip cannot run on it.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..errors import UnibtfError
from ..model.codec import UniversalCodec
from ..model.decoder_training import decoder_l1_loss
from .data import Batch, MaterialSet, SamplingGroup
from .recipes import TrainRecipe

__all__ = ["TrainingObjective", "step_inputs", "make_optimizer", "validate",
           "LearningRateSchedule", "quantisation_noise", "BC7_NOISE_RMS",
           "MATERIAL_RANGE_FRACTION"]

BC7_NOISE_RMS = (0.054, 0.031, 0.075, 0.061)
"""RMS error of the bc7 latent format (each material's map stored with its own ranges)
per unit of the range of a training batch of 64 texels across the materials, for a
channel that is the R, G, B or A component of its layer: measured with the shipped
k = 32 weights on data/db's 77 train materials (docs/compression.md, Quantisation-aware
decoder; all components together 0.058, or 0.092 of the material's own range). The RMS
of the Laplace noise ``latent_noise="bc7"`` trains with."""
MATERIAL_RANGE_FRACTION = 0.50
"""A material's own per-channel latent range (the one a package's quantised formats use)
over the same percentiles of a training batch of 64 texels across the materials: mean
over channels, measured with the shipped k = 8 and 32 weights on data/db's 77 train
materials (docs/compression.md, Quantisation-aware decoder)."""
_NOISE_STEPS = {"uint8": 255, "uint4": 15}


def quantisation_noise(latents: torch.Tensor, fmt: str) -> torch.Tensor:
    """The storage error of latent format ``fmt`` ("uint8", "uint4" or "bc7") for latents
    [B, k], drawn from torch's global RNG: a detached [B, k] tensor to add to them
    (see the module docstring)."""
    from ..export.latent_formats import RANGE_PERCENTILES

    z = latents.detach()
    q = torch.tensor([p / 100.0 for p in RANGE_PERCENTILES], dtype=z.dtype, device=z.device)
    lo, hi = torch.quantile(z, q, dim=0)  # [k] each, over the batch
    span = (hi - lo).clamp_min(0.0)
    if fmt in _NOISE_STEPS:  # a step of a material's range
        step = span * MATERIAL_RANGE_FRACTION / _NOISE_STEPS[fmt]
        noise = (torch.rand(z.shape, dtype=z.dtype, device=z.device) - 0.5) * step
    elif fmt == "bc7":  # Laplace of RMS r: scale r / sqrt(2), by its inverse CDF
        k = z.shape[1]
        rms = torch.tensor(BC7_NOISE_RMS, dtype=z.dtype, device=z.device).repeat(
            (k + 3) // 4)[:k]
        u = torch.rand(z.shape, dtype=z.dtype, device=z.device) - 0.5
        unit = -torch.sign(u) * torch.log1p(-2 * u.abs()) / math.sqrt(2.0)  # RMS 1
        noise = unit * (rms * span)
    else:
        raise UnibtfError(f"latent noise: unknown latent format {fmt!r:.40}; use uint8, "
                          "uint4 or bc7")
    return noise


class LearningRateSchedule:
    """Multiplier of the peak lr at a step: constant, or linear warm-up + cosine decay.

    A callable object (not a lambda) so that `LambdaLR.state_dict` saves ``total``."""

    def __init__(self, kind: str, warmup: int, total: int, floor: float):
        self.kind, self.warmup, self.total, self.floor = kind, int(warmup), int(total), floor

    def __call__(self, step: int) -> float:
        """The multiplier at ``step``."""
        if self.kind == "constant":
            return 1.0
        if step < self.warmup:
            return (step + 1) / self.warmup
        p = min(1.0, (step - self.warmup) / max(1, self.total - self.warmup))
        return self.floor + (1.0 - self.floor) * 0.5 * (1.0 + math.cos(math.pi * p))


class TrainingObjective(nn.Module):
    """The codec plus the step's loss, as one module (what DDP wraps)."""

    def __init__(self, codec: UniversalCodec, loss: str = "l1",
                 latent_noise: str | None = None):
        super().__init__()
        self.codec = codec
        self.loss = loss  # the recipe's: "l1" or "l2"
        self.latent_noise = latent_noise  # the recipe's: None or a quantised latent format

    def forward(self, encoder_inputs: torch.Tensor, encoder_values: torch.Tensor,
                mask: torch.Tensor, light_s: torch.Tensor, view_s: torch.Tensor,
                targets: torch.Tensor, normaliser: float) -> torch.Tensor:
        """encoder_inputs [P, 4]; encoder_values [B, P, 3]; mask [B, P];
        light_s, view_s [B, L, 2]; targets [B, L, 3] -> sum |pred - target| / normaliser."""
        weights = self.codec.angular_weights(encoder_inputs)  # [P, 3, m], once per step
        latents = self.codec.encode_preprocessed(encoder_values, weights, mask)  # [B, k]
        if self.latent_noise is not None:  # straight-through: the noise is detached
            latents = latents + quantisation_noise(latents, self.latent_noise)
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
