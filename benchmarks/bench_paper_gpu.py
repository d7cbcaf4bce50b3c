"""The ``paper`` configuration on a CUDA GPU: training ABRDFs/s at 22,801 samples,
encode texels/s and decode evaluations/s, beside the GPU's fp32 GEMM roofline.

Skips cleanly (exit 0, ``{"skipped": reason}`` in the JSON) when torch sees no CUDA
device. Model preset ``paper`` (m = 800) + recipe ``paper`` (SGD lr 0.2, batch 10, the
encoder on a random 20..100 % of all n = 22,801 pairs, L1 on all pairs): the step is
`unibtf.train.loop.TrainingObjective` forward + backward + SGD step, on random
preprocessed values (the cost does not depend on them). Encode: pooling + head over
texels of 22,801 values with the angular weights computed once; decode: batch 2^20.

    .venv/bin/python benchmarks/bench_paper_gpu.py [--quick] [--json out.json]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from timing import Roofline, common_arguments, fmt_rate, machine, stats, write_json

N_PAIRS = 22801


def _timed_cuda(fn, repeats: int) -> list[float]:
    fn()
    torch.cuda.synchronize()
    out = []
    for _ in range(repeats):
        torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        torch.cuda.synchronize()
        out.append(time.perf_counter() - t)
    return out


def measure(repeats: int) -> dict:
    """Time the ``paper`` configuration's training step on the GPU."""
    from unibtf.model import UniversalCodec, model_preset
    from unibtf.train.loop import TrainingObjective, make_optimizer
    from unibtf.train.recipes import recipe

    dev = torch.device("cuda")
    torch.manual_seed(0)
    rec = recipe("paper")
    codec = UniversalCodec(model_preset("paper", 32)).to(dev)
    objective = TrainingObjective(codec).train()
    opt = make_optimizer(objective.parameters(), rec)  # as the trainer builds it
    b, n = rec.batch_size, N_PAIRS
    inputs = torch.rand(n, 4, device=dev) * 2 - 1
    values = torch.randn(b, n, 3, device=dev)
    mask = (torch.rand(b, n, device=dev) < 0.6).float()
    light_s, view_s = inputs[None, :, :2].expand(b, n, 2), inputs[None, :, 2:].expand(b, n, 2)

    def step():
        loss = objective(inputs, values, mask, light_s, view_s, values, b * n * 3)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    roof = Roofline(4096, device="cuda")
    roofs = [roof.sample() for _ in range(repeats + 1)][1:]
    train_t = _timed_cuda(step, repeats)
    codec.eval()
    chunk = 512
    y = torch.randn(chunk, n, 3, device=dev)
    with torch.inference_mode():
        weights = codec.angular_weights(inputs)
        enc_t = _timed_cuda(lambda: codec.encode_preprocessed(y, weights), repeats)
        nd = 1 << 20
        z = torch.randn(nd, 32, device=dev)
        d = torch.rand(nd, 4, device=dev) * 2 - 1
        dec_t = _timed_cuda(lambda: codec.decode_preprocessed(z, d[:, :2], d[:, 2:]), repeats)
    dec_flops = 2.0 * codec.decoder.macs_per_eval()
    return {"machine": machine(torch.get_num_threads()), "device": torch.cuda.get_device_name(dev),
            "roofline_flops": stats(roofs),
            "train_abrdfs_per_s": stats([b / t for t in train_t]),
            "encode_texels_per_s": stats([chunk / t for t in enc_t]),
            "decode_evals_per_s": stats([nd / t for t in dec_t]),
            "decode_ratio_to_roofline": (nd / statistics.median(dec_t)) * dec_flops
            / stats(roofs)["median"]}


def main():
    """Command line entry: time on the GPU, or say why nothing was measured."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=10)
    args = ap.parse_args()
    if not torch.cuda.is_available():
        reason = "no CUDA device visible to torch (this machine has none); nothing measured"
        print(f"bench_paper_gpu: skipped: {reason}")
        write_json(args.json, {"skipped": reason, "machine": machine(torch.get_num_threads())})
        return
    r = measure(args.repeats or (3 if args.quick else 10))
    print(f"# {r['machine']['date']} {r['device']}")
    print(f"roofline fp32 GEMM 4096^2: {fmt_rate(r['roofline_flops'], 'TFLOP/s', 1e12, 1)}")
    print(
        f"paper training, n = {N_PAIRS}: {fmt_rate(r['train_abrdfs_per_s'], 'ABRDFs/s', digits=1)}"
    )
    print(f"encode: {fmt_rate(r['encode_texels_per_s'], 'texels/s')}")
    print(f"decode: {fmt_rate(r['decode_evals_per_s'], 'M evals/s', 1e6, 1)}, ratio "
          f"{r['decode_ratio_to_roofline']:.2f}")
    write_json(args.json, r)


if __name__ == "__main__":
    main()
