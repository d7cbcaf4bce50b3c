"""Training-step throughput in the ``cpu`` configuration, its ratio to the GEMM roofline,
and the speed-up over a naive step that runs the angular MLP once per texel.

Data: two procedural materials (`unibtf.synth.make_material`, 16 x 16 texels) at
rings81 (6,561 pairs) or UBO2014 (22,801 pairs), in an in-memory `MaterialSet`; model
preset ``cpu`` + recipe ``cpu`` (batch 64, a 1024-pair encoder pool, 256 loss pairs
per ABRDF, the recipe's loss (squared), Adam, gradient clipping). One step =
`TrainingSet.batch` + `step_inputs` + `TrainingObjective` forward + backward + clip +
Adam step, exactly as `unibtf.train.loop`. The native kernels' variant
(``UNIBTF_NATIVE_ISA`` forces one) is printed and recorded.

FLOPs of a step: 3 x (forward FLOPs) for forward + backward, forward = 2 x MACs of the
angular MLP on the P pool pairs, the pooling GEMMs (B x P x 3 x m), the encoder head
(B x (3m x hidden + hidden x k)) and the decoder on B x L evaluations, whose first
layer's latent part (k x hidden) is counted once per ABRDF, not per evaluation: the step
computes it so (`unibtf.model.decoder_training`). That is what the step computes, at
the unpadded widths; `--json` also records the nominal count (the decoder's full
`macs_per_eval` on every evaluation) as ``nominal_flops_per_step``.

Naive step (written here, for the speed-up factor): per ABRDF its own angular pass over
the pool, its own pooling and head, then the same decoder and loss. Autograd step: the
shipped step with the decoder's loss through plain autograd
(`reference_decoder_l1_loss`) instead of the fused chunked pass (the fused pass's
speed-up). Torch fused pass: the shipped step with the fused pass in torch ops
(``native=False``) instead of the native kernels (their speed-up). ``--sweep`` also times
both fused passes' chunk sizes (rows per chunk).

    .venv/bin/python benchmarks/bench_train_step.py [--quick] [--threads 1 2] [--sweep]
"""

from __future__ import annotations

import argparse

import torch

import unibtf
from timing import (
    Roofline,
    common_arguments,
    fmt_rate,
    interleaved,
    machine,
    rate_stats,
    stats,
    write_json,
)
from unibtf.model import UniversalCodec, model_preset
from unibtf.model.decoder_training import (
    NATIVE_TRAIN_CHUNK,
    TRAIN_CHUNK,
    decoder_l1_loss,
    reference_decoder_l1_loss,
)
from unibtf.model.native import native_kernels, native_unavailable_reason
from unibtf.synth import make_material
from unibtf.train.data import MaterialSet, TrainingSet
from unibtf.train.loop import TrainingObjective, make_optimizer, step_inputs
from unibtf.train.recipes import recipe

SAMPLINGS = {6561: unibtf.Sampling.rings81, 22801: unibtf.Sampling.ubo2014}


def training_set(n: int, rec) -> TrainingSet:
    """Two 16 x 16 materials at ``n`` pairs as a training set for recipe ``rec``."""
    s = SAMPLINGS[n]()
    btfs = [make_material(c, 1, texels=16, sampling=s) for c in ("fabric", "leather")]
    materials, pre = MaterialSet.from_btfs(btfs, None)  # returns (set, fitted statistics)
    return TrainingSet(materials, pre, rec, seed=0)


def native_isa() -> str | None:
    """The native kernels' instruction-set variant (None without them)."""
    k = native_kernels()
    return None if k is None else k.isa


def step_flops(codec: UniversalCodec, b: int, p: int, l: int, nominal: bool = False) -> float:
    """FLOPs of one step as computed (``nominal``: with the decoder's latent inputs
    multiplied on every one of the B x L rows)."""
    c = codec.config
    ang = sum(m.in_features * m.out_features for m in codec.angular.net
              if isinstance(m, torch.nn.Linear))
    head = 3 * c.angular_width * c.encoder_hidden + c.encoder_hidden * c.latent_size
    dec = codec.decoder.macs_per_eval()
    latent_part = c.latent_size * codec.decoder.linear_layers()[0].out_features
    decoder = b * l * dec if nominal else b * l * (dec - latent_part) + b * latent_part
    macs = p * ang + b * p * 3 * c.angular_width + b * head + decoder
    return 3 * 2.0 * macs


class NaiveObjective(TrainingObjective):
    """The same loss, with the angular MLP run once per ABRDF (per texel)."""

    def forward(self, encoder_inputs, encoder_values, mask, light_s, view_s, targets, normaliser):
        """The training loss, encoding texel by texel (the naive reference)."""
        latents = []
        for i in range(encoder_values.shape[0]):  # the naive way: a loop over texels
            w = self.codec.angular_weights(encoder_inputs)  # [P, 3, m] for this texel alone
            latents.append(self.codec.encode_preprocessed(encoder_values[i:i + 1], w,
                                                          mask[i:i + 1]))
        z = torch.cat(latents)  # [B, k]
        return self.decoder_loss(z, light_s, view_s, targets, normaliser)


class AutogradDecoderObjective(TrainingObjective):
    """The shipped objective with the decoder's loss through plain autograd."""

    def decoder_loss(self, latents, light_s, view_s, targets, normaliser):
        """The decoder's loss through the reference ``nn.Sequential`` decoder."""
        return reference_decoder_l1_loss(self.codec.decoder, latents, light_s, view_s, targets,
                                         normaliser, self.loss)


class ChunkedObjective(TrainingObjective):
    """The shipped objective with another chunk size or implementation (``native``) of the
    fused decoder pass."""

    def __init__(self, codec, chunk, native=None, loss="l1"):
        super().__init__(codec, loss)
        self.chunk = chunk
        self.native = native

    def decoder_loss(self, latents, light_s, view_s, targets, normaliser):
        """The decoder's loss through the fused path at ``chunk`` rows."""
        return decoder_l1_loss(self.codec.decoder, latents, light_s, view_s, targets, normaliser,
                               chunk=self.chunk, native=self.native, loss=self.loss)


def make_step(objective, tset, rec, counter):
    """A closure that runs one optimiser step of ``objective`` on the next batch."""
    params = list(objective.parameters())
    opt = make_optimizer(params, rec)
    spe = tset.steps_per_epoch()

    def step():
        s = counter[0]
        counter[0] += 1
        epoch, index = divmod(s, spe)
        batch = tset.batch(s, epoch, index)
        group = tset.train.groups[batch.group]
        inputs = step_inputs(group, batch, torch.device("cpu"))
        lp = group.n if batch.loss_pairs is None else batch.loss_pairs.shape[1]
        loss = objective(*inputs, len(batch) * lp * 3)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, rec.grad_clip)
        opt.step()
    return step


def measure(threads: int, n: int, repeats: int, naive_repeats: int, sweep: bool) -> dict:
    """Time the training step on ``threads`` threads at ``n`` pairs; one run's record."""
    torch.set_num_threads(threads)
    rec = recipe("cpu", texels_per_material=128)  # 2 x 128 texels = 4 full batches of 64
    tset = training_set(n, rec)
    torch.manual_seed(0)
    state = UniversalCodec(model_preset("cpu", 32), tset.preprocessing).state_dict()

    def codec():
        c = UniversalCodec(model_preset("cpu", 32), tset.preprocessing).train()
        c.load_state_dict(state)
        return c

    native = native_unavailable_reason() is None
    loss = rec.loss  # the recipe's (cpu: the squared loss)
    steps = {"step": make_step(TrainingObjective(codec(), loss), tset, rec, [0]),
             "autograd": make_step(AutogradDecoderObjective(codec(), loss), tset, rec, [0])}
    if native:
        steps["torch fused pass"] = make_step(ChunkedObjective(codec(), None, False, loss),
                                              tset, rec, [0])
    if sweep:
        if native:
            for chunk in (256, 512, 1024, 2048):
                steps[f"native chunk {chunk}"] = make_step(
                    ChunkedObjective(codec(), chunk, True, loss), tset, rec, [0])
        for chunk in (1024, 2048, 4096, 8192):
            steps[f"torch chunk {chunk}"] = make_step(
                ChunkedObjective(codec(), chunk, False, loss), tset, rec, [0])
    naive = make_step(NaiveObjective(codec(), loss), tset, rec, [0])
    b, p, l = rec.batch_size, rec.encoder_pairs, rec.loss_pairs
    shape = codec()
    flops = step_flops(shape, b, p, l)
    roof = Roofline()
    times = interleaved(steps, repeats, roof, warmup=2)
    # ~0.6 s a step: the cold start after a GEMM sample is ~1 %, not worth a re-warm call
    naive_times = interleaved({"naive": naive}, naive_repeats, roof, warmup=0, rewarm=0)
    roof_all = stats(times.all_roofline() + naive_times.all_roofline())
    res = {"machine": machine(threads), "samples": n, "batch": b, "pool_pairs": p,
           "loss_pairs": l, "flops_per_step": flops,
           "nominal_flops_per_step": step_flops(shape, b, p, l, nominal=True),
           "roofline": roof.describe(), "roofline_flops": roof_all,
           "native": native_unavailable_reason() or "loaded", "native_isa": native_isa(),
           "loss": loss,
           "train_chunk": NATIVE_TRAIN_CHUNK if native else TRAIN_CHUNK,
           "torch_train_chunk": TRAIN_CHUNK}
    for run in (times, naive_times):
        for name, t in run.seconds.items():
            res[name] = {"seconds": stats(t), "abrdfs_per_s": rate_stats(t, b),
                         "samples_per_s": rate_stats(t, b * (p + l)),
                         "flops": rate_stats(t, flops),
                         "ratio_to_roofline": run.ratio(name, flops),
                         "ratio_upper_quartile": run.ratio_upper_quartile(name, flops)}
    step_s = res["step"]["seconds"]["median"]
    res["speedup_over_naive"] = res["naive"]["seconds"]["median"] / step_s
    res["speedup_over_autograd_decoder"] = res["autograd"]["seconds"]["median"] / step_s
    if native:
        res["speedup_over_torch_fused_pass"] = \
            res["torch fused pass"]["seconds"]["median"] / step_s
    return res


def main():
    """Command line entry: time the training step and print / write the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=15)
    ap.add_argument("--samples", type=int, nargs="+", default=[6561, 22801],
                    choices=sorted(SAMPLINGS))
    ap.add_argument("--sweep", action="store_true",
                    help="also time the fused decoder pass at other chunk sizes")
    args = ap.parse_args()
    repeats = args.repeats or (4 if args.quick else 15)
    naive_repeats = 1 if args.quick else 2
    runs = [measure(t, n, repeats, naive_repeats, args.sweep)
            for t in args.threads for n in args.samples]
    for r in runs:
        m = r["machine"]
        print(f"# {m['date']} {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
              f"{m['threads']} threads, load {m['load_average_1_5_15']}")
        print(f"n = {r['samples']}: roofline {fmt_rate(r['roofline_flops'], 'GFLOP/s', 1e9, 1)}; "
              f"{r['flops_per_step'] / 1e9:.2f} GFLOP/step; loss {r['loss']}; native "
              f"{r['native_isa'] or r['native']}")
        for name in [k for k in r if k in ("step", "autograd", "torch fused pass")
                     or "chunk " in k]:
            s = r[name]
            print(
                f"  {name:18s} {fmt_rate(s['abrdfs_per_s'], 'ABRDFs/s')}  "
                f"{fmt_rate(s['samples_per_s'], 'samples/s')}  ratio {s['ratio_to_roofline']:.2f} "
                f"(upper quartile {s['ratio_upper_quartile']:.2f})"
            )
        print(f"  naive {fmt_rate(r['naive']['abrdfs_per_s'], 'ABRDFs/s', digits=1)}  "
              f"speed-up {r['speedup_over_naive']:.1f}x; fused decoder pass speed-up "
              f"{r['speedup_over_autograd_decoder']:.2f}x")
    write_json(args.json, {"runs": runs})


if __name__ == "__main__":
    main()
