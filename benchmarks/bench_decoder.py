"""Decoder throughput: evaluations/s at batch 65,536 and the ratio to the GEMM roofline.

The cpu preset decoder (k = 32: 36 -> 106 x 4 -> 3) through
``codec.decode_preprocessed`` under ``torch.inference_mode`` (the fast path of
`unibtf.model.decoder`: the native kernels where they load), beside the fast path's
torch implementation (``native=False``) and the plain reference
(``Decoder._forward_reference``, nn.Sequential on the concatenated input), interleaved
with the 2048^2 fp32 GEMM roofline. Ratio = 2 x macs_per_eval x evals/s / roofline
FLOP/s. ``--sweep`` also times both implementations at several chunk sizes (how
`NATIVE_CHUNK` and `FAST_CHUNK` were chosen); ``--compile`` times ``torch.compile`` of
the reference (compile time and steady rate). The native kernels' instruction-set
variant is printed and recorded (``UNIBTF_NATIVE_ISA=generic|avx2|avx512`` forces one).

Then the basis decoder (`unibtf.model.basis_decoder`, the shipped weights' kind): the
shipped k = 32 and k = 128 models (src/unibtf/weights/cpu_k32, cpu_k128: c = z), the
decoder ``encode --adapt 32`` makes of cpu_k128 (`unibtf.adapt`), at batch 65,536, and a
``basis_size`` 512 one (random weights: the coefficient MLP z -> 106 -> 512) at
`BASIS_512_BATCH`, each through ``decode_preprocessed`` (the native op
``unibtf::decode_basis`` where the kernels load) beside the torch definition
(``native=False``), interleaved with the same roofline; ``--sweep`` adds native chunk
sizes (how `NATIVE_BASIS_CHUNK` was chosen).

``--direction-encoding half --direction-frequencies 2`` (or ``fourier``) adds basis
decoders of the shipped k = 256 shape (src/unibtf/weights/cpu_k256: 2 x 512 since session
14, M = 256; random weights) whose directions enter as s(light), s(view) and under that encoding
(where the shipped one's is another; the native path computes the features in torch,
`FEATURE_BLOCK` rows at a time, and runs op ``unibtf::decode_basis_features``) beside the
shipped cpu_k256 (half-vector features since session 13), all at batch 65,536, native
vs torch; ``--direction-only`` times just those. ``--adapted-shapes 256x4 384x3`` times
only the decoders ``encode --adapt 32`` makes from basis MLPs of those widths x hidden
layers with the shipped cpu_k256's direction features (random weights: the cost does
not depend on them), the shape comparison of docs/accuracy.md, "Session 14".
``--adapted-layers 1 2`` times only the decoders ``encode --adapt 32 --adapt-layers N``
makes from the shipped cpu_k256 (its output layer reading the last N hidden layers:
hidden widths 512, 512 + 198 (N - 1); docs/accuracy.md, "Session 17").

    .venv/bin/python benchmarks/bench_decoder.py [--quick] [--sweep] [--compile] [--threads 1 2]
        [--direction-encoding half --direction-frequencies 2 [--direction-only]]
        [--adapted-shapes 256x4 384x3 512x2] [--adapted-layers 1 2]
"""

from __future__ import annotations

import argparse
import time

import torch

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
from unibtf.model import CodecConfig, UniversalCodec, model_preset
from unibtf.model.basis_decoder import FEATURE_BLOCK, NATIVE_BASIS_CHUNK
from unibtf.model.codec import default_weights_dir
from unibtf.model.decoder import FAST_CHUNK, NATIVE_CHUNK
from unibtf.model.native import native_kernels, native_unavailable_reason

BATCH = 65536
SWEEP = (1024, 2048, 4096, 8192, 16384)
NATIVE_SWEEP = (192, 256, 384, 512, 768, 1024, 2048)
BASIS_512_BATCH = 16384
"""Rows per call of the basis_size 512 model (about 6x the MACs per evaluation)."""
BASIS_SWEEP = (64, 128, 256, 512, 1024)


def encoded_k256_models(encoding: str, frequencies: int) -> dict[str, tuple[UniversalCodec, int]]:
    """The shipped cpu_k256 (since session 13 on the half-vector features), and codecs of
    its configuration with random weights (seed 0) whose directions enter as s(light),
    s(view) and under ``encoding`` (where that is not the shipped one's): name ->
    (codec, rows). Each name says its encoding and input count."""
    shipped = UniversalCodec.load(default_weights_dir() / "cpu_k256.safetensors").eval()

    def words(codec: UniversalCodec) -> str:
        dec = codec.decoder
        enc = dec.direction_encoding
        return (f"{enc}{'' if enc == 'stereographic' else f' L = {dec.direction_frequencies}'}"
                f": {dec.direction_width} inputs")

    dec = shipped.decoder
    shape = f"{dec.net[0].out_features} wide x {len(dec.linear_layers()) - 1}"
    out = {f"shipped cpu_k256 ({shape}, M = 256, {words(shipped)})": (shipped, BATCH)}
    ours = (shipped.decoder.direction_encoding, shipped.decoder.direction_frequencies)
    for enc, freq in (("stereographic", 0), (encoding, frequencies)):
        if (enc, freq) == ours or (enc == "stereographic" and ours[0] == enc):
            continue
        cfg = CodecConfig(**{**shipped.config.to_dict(), "direction_encoding": enc,
                             "direction_frequencies": freq or 4})
        torch.manual_seed(0)
        codec = UniversalCodec(cfg).eval()
        out[f"cpu_k256 shape, {words(codec)}; random weights"] = (codec, BATCH)
    return out


def adapted_layer_models(reads: list[int]) -> dict[str, tuple[UniversalCodec, int]]:
    """The decoders ``encode --adapt 32 --adapt-layers N`` makes from the shipped cpu_k256
    for each N of ``reads`` (on a small held-out procedural material: the cost does not
    depend on it): name -> (codec, rows)."""
    from unibtf.adapt import adapt_material
    from unibtf.synth import make_material

    k256 = UniversalCodec.load(default_weights_dir() / "cpu_k256.safetensors").eval()
    material = make_material("fabric", 12, texels=16)
    out = {}
    for n in reads:
        codec = adapt_material(k256, material, 32, reads_layers=n)[0]
        widths = ", ".join(str(l.out_features) for l in codec.decoder.linear_layers()[:-1])
        out[f"cpu_k256 adapted to 32, output reads {n} layer(s) (hidden {widths})"] = \
            (codec, BATCH)
    return out


def basis_models(encoding: str | None = None, frequencies: int = 2,
                 only_encoded: bool = False) -> dict[str, tuple[UniversalCodec, int]]:
    """The basis decoders timed: name -> (codec, rows per call); with ``encoding`` also
    `encoded_k256_models` (``only_encoded``: only those)."""
    encoded = encoded_k256_models(encoding, frequencies) if encoding else {}
    if only_encoded:
        return encoded
    shipped = UniversalCodec.load(default_weights_dir() / "cpu_k32.safetensors").eval()
    torch.manual_seed(0)
    wide = UniversalCodec(CodecConfig(**{**model_preset("cpu", 32).to_dict(),
                                         "decoder_kind": "basis", "basis_size": 512})).eval()
    k128 = UniversalCodec.load(default_weights_dir() / "cpu_k128.safetensors").eval()
    # the decoder `unibtf encode --adapt 32` makes from cpu_k128 (its cost does not depend
    # on the material)
    from unibtf.adapt import adapt_material
    from unibtf.synth import make_material

    material = make_material("fabric", 12, texels=16)  # a small held-out procedural one
    adapted, _, _ = adapt_material(k128, material, 32)
    return {"shipped cpu_k32 (c = z, M = 32)": (shipped, BATCH),
            "shipped cpu_k128 (160 wide, M = 128)": (k128, BATCH),
            "cpu_k128 adapted to 32 (160 wide, M = 32)": (adapted, BATCH),
            "basis_size 512 (random weights)": (wide, BASIS_512_BATCH), **encoded}


def measure_basis(repeats: int, sweep: bool, roofline: Roofline,
                  models: dict[str, tuple[UniversalCodec, int]]) -> dict:
    """Time the basis decoders' native and torch paths (the caller set the threads)."""
    out = {}
    native_ok = native_unavailable_reason() is None
    for name, (codec, batch) in models.items():
        dec = codec.decoder
        g = torch.Generator().manual_seed(1)
        z = torch.randn(batch, codec.latent_size, generator=g) * 0.3
        ls = torch.rand(batch, 2, generator=g) * 2 - 1
        vs = torch.rand(batch, 2, generator=g) * 2 - 1
        flops = batch * 2.0 * dec.macs_per_eval()
        with torch.inference_mode():
            kernels = {"native (decode_preprocessed)": lambda c=codec, z=z, ls=ls, vs=vs:
                       c.decode_preprocessed(z, ls, vs),
                       "torch (native=False)": lambda d=dec, z=z, ls=ls, vs=vs:
                       d._forward_fast(z, ls, vs, native=False)}
            if sweep and native_ok:
                for c in BASIS_SWEEP:
                    kernels[f"native, chunk {c}"] = lambda c=c, d=dec, z=z, ls=ls, vs=vs: \
                        d._forward_fast(z, ls, vs, chunk=c, native=True)
            times = interleaved(kernels, repeats, roofline)
            err = float((codec.decode_preprocessed(z, ls, vs)
                         - dec._forward_reference(z, ls, vs)).abs().max())
        rec = {"batch": batch, "basis_size": dec.basis_size,
               "direction_encoding": dec.direction_encoding,
               "direction_frequencies": dec.direction_frequencies,
               "direction_inputs": dec.direction_width, "feature_block": FEATURE_BLOCK,
               "macs_per_eval": dec.macs_per_eval(), "native_chunk": NATIVE_BASIS_CHUNK,
               "max_abs_diff_default_vs_reference": err, "kernels": {}}
        for kname, t in times.seconds.items():
            rec["kernels"][kname] = {
                "evals_per_s": rate_stats(t, batch), "flops": rate_stats(t, flops),
                "ratio_to_roofline": times.ratio(kname, flops),
                "ratio_upper_quartile": times.ratio_upper_quartile(kname, flops)}
        out[name] = rec
    return out


def adapted_shape_models(shapes: list[str]) -> dict[str, tuple[UniversalCodec, int]]:
    """``--adapted-shapes``: per "WxL", a k = 32 basis codec (the form `unibtf.adapt` makes,
    c = z) whose basis MLP has L hidden layers of W units and the shipped cpu_k256's
    direction features; random weights (seed 0)."""
    shipped = UniversalCodec.load(default_weights_dir() / "cpu_k256.safetensors").config
    out = {}
    for shape in shapes:
        width, _, layers = shape.partition("x")
        if not (width.isdigit() and layers.isdigit() and int(width) > 0 and int(layers) > 0):
            raise SystemExit(f"--adapted-shapes: {shape!r} is not WIDTHxLAYERS (e.g. 384x3)")
        cfg = CodecConfig(**{**shipped.to_dict(), "latent_size": 32,
                             "decoder_hidden": int(width), "decoder_layers": int(layers)})
        torch.manual_seed(0)
        out[f"adapted to 32, {width} wide x {layers} hidden layers, "
            f"{shipped.direction_encoding} L = {shipped.direction_frequencies}"] = \
            (UniversalCodec(cfg).eval(), BATCH)
    return out


def measure_only(threads: int, repeats: int, sweep: bool,
                 models: dict[str, tuple[UniversalCodec, int]]) -> dict:
    """``--direction-only`` / ``--adapted-shapes``: only ``models`` on ``threads`` threads."""
    torch.set_num_threads(threads)
    roofline = Roofline()
    with torch.inference_mode():
        basis = measure_basis(repeats, sweep, roofline, models)
    return {"machine": machine(threads), "native": native_unavailable_reason() or "loaded",
            "native_isa": None if native_kernels() is None else native_kernels().isa,
            "roofline": roofline.describe(), "basis": basis}


def measure(threads: int, repeats: int, sweep: bool, compile_: bool,
            encoding: str | None = None, frequencies: int = 2) -> dict:
    """Time the decoder paths on ``threads`` threads; one run's record."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    codec = UniversalCodec(model_preset("cpu", 32)).eval()
    dec = codec.decoder
    g = torch.Generator().manual_seed(0)
    z = torch.randn(BATCH, 32, generator=g)
    ls = torch.rand(BATCH, 2, generator=g) * 2 - 1
    vs = torch.rand(BATCH, 2, generator=g) * 2 - 1
    flops_per_eval = 2.0 * dec.macs_per_eval()
    with torch.inference_mode():
        kernels = {"fast (decode_preprocessed)": lambda: codec.decode_preprocessed(z, ls, vs),
                   "torch path (native=False)":
                       lambda: dec._forward_fast(z, ls, vs, native=False),
                   "reference (nn.Sequential)": lambda: dec._forward_reference(z, ls, vs)}
        if sweep:
            if native_unavailable_reason() is None:
                for c in NATIVE_SWEEP:
                    kernels[f"native, chunk {c}"] = \
                        lambda c=c: dec._forward_fast(z, ls, vs, chunk=c, native=True)
            for c in SWEEP:
                kernels[f"torch path, chunk {c}"] = \
                    lambda c=c: dec._forward_fast(z, ls, vs, chunk=c, native=False)
        compiled = None
        if compile_:
            t0 = time.perf_counter()
            try:
                compiled = torch.compile(dec._forward_reference, dynamic=False)
                compiled(z, ls, vs)
                compile_s = time.perf_counter() - t0
                kernels["torch.compile (reference)"] = lambda: compiled(z, ls, vs)
            except Exception as e:  # the compiler needs a C++ toolchain; report why not
                compile_s = f"failed: {type(e).__name__}: {str(e).splitlines()[0][:200]}"
        roofline = Roofline()
        times = interleaved(kernels, repeats, roofline)
        err = float((codec.decode_preprocessed(z, ls, vs)
                     - dec._forward_reference(z, ls, vs)).abs().max())
        basis = measure_basis(repeats, sweep, roofline, basis_models(encoding, frequencies))
    roof = stats(times.all_roofline())
    res = {
        "machine": machine(threads),
        "batch": BATCH,
        "macs_per_eval": dec.macs_per_eval(),
        "fast_chunk": FAST_CHUNK,
        "native_chunk": NATIVE_CHUNK,
        "native": native_unavailable_reason() or "loaded",
        "native_isa": None if native_kernels() is None else native_kernels().isa,
        "roofline": roofline.describe(),
        "roofline_flops": roof,
        "max_abs_diff_fast_vs_reference": err,
        "kernels": {},
        "basis": basis,
    }
    for name, t in times.seconds.items():
        evals = rate_stats(t, BATCH)
        fl = rate_stats(t, BATCH * flops_per_eval)
        res["kernels"][name] = {"evals_per_s": evals, "flops": fl,
                                "ratio_to_roofline": times.ratio(name, BATCH * flops_per_eval),
                                "ratio_upper_quartile": times.ratio_upper_quartile(
                                    name, BATCH * flops_per_eval)}
    if compile_:
        res["compile_seconds"] = compile_s
    return res


def main():
    """Command line entry: time the decoder and print / write the results."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    common_arguments(ap, repeats=11)
    ap.add_argument("--sweep", action="store_true", help="also time several chunk sizes")
    ap.add_argument("--compile", action="store_true", help="also time torch.compile")
    ap.add_argument("--direction-encoding", choices=["half", "fourier"], default=None,
                    help="also time basis decoders of the shipped k = 256 shape with the "
                         "stereographic inputs and this direction encoding beside the "
                         "shipped cpu_k256 (half-vector features)")
    ap.add_argument("--direction-frequencies", type=int, default=2,
                    help="L of --direction-encoding (default 2)")
    ap.add_argument("--direction-only", action="store_true",
                    help="time only the k = 256 decoders of --direction-encoding")
    ap.add_argument("--adapted-shapes", nargs="+", metavar="WxL", default=None,
                    help="time only adapted-to-32 decoders of these basis-MLP shapes "
                         "(width x hidden layers, e.g. 256x4 384x3), with the shipped "
                         "cpu_k256's direction features")
    ap.add_argument("--adapted-layers", nargs="+", type=int, metavar="N", default=None,
                    help="time only the decoders encode --adapt 32 --adapt-layers N makes "
                         "from the shipped cpu_k256")
    args = ap.parse_args()
    if args.direction_only and not args.direction_encoding:
        ap.error("--direction-only needs --direction-encoding")
    repeats = args.repeats or (3 if args.quick else 11)
    models = None  # the basis decoders alone, where a flag names them
    if args.adapted_layers:
        models = adapted_layer_models(args.adapted_layers)
    elif args.adapted_shapes:
        models = adapted_shape_models(args.adapted_shapes)
    elif args.direction_only:
        models = basis_models(args.direction_encoding, args.direction_frequencies,
                              only_encoded=True)
    if models is not None:
        runs = [measure_only(t, repeats, args.sweep, models) for t in args.threads]
    else:
        runs = [measure(t, repeats, args.sweep, args.compile, args.direction_encoding,
                        args.direction_frequencies) for t in args.threads]
    for r in runs:
        m = r["machine"]
        print(f"# {m['date']} {m['cpu']}, {m['cores']} cores, torch {m['torch']}, "
              f"{m['threads']} threads, load {m['load_average_1_5_15']}")
        if "kernels" not in r:  # --direction-only, --adapted-shapes, --adapted-layers
            print(f"native kernels: {r['native_isa'] or r['native']}")
        else:
            print_concatenating(r)
        isa = r["native_isa"] or "no native kernels"
        for name, b in r["basis"].items():
            print(f"basis decoder, {name}: batch {b['batch']}, {b['macs_per_eval']} MACs/eval; "
                  f"default vs reference max |diff| {b['max_abs_diff_default_vs_reference']:.2e}")
            for kname, k in b["kernels"].items():
                where = f"[{isa}]" if kname.startswith("native") else "[torch]"
                print(f"  {kname:28s} {fmt_rate(k['evals_per_s'], 'M evals/s', 1e6, 3)}  "
                      f"{where} {m['threads']} threads  ratio {k['ratio_to_roofline']:.2f} "
                      f"(upper quartile {k['ratio_upper_quartile']:.2f})")
    write_json(args.json, {"runs": runs})


def print_concatenating(r: dict) -> None:
    """Print one run's concatenating-decoder figures."""
    print(f"native kernels: {r['native_isa'] or r['native']}; roofline "
          f"{fmt_rate(r['roofline_flops'], 'GFLOP/s', 1e9, 1)}; batch {BATCH}, "
          f"{r['macs_per_eval']} MACs/eval; fast vs reference max |diff| "
          f"{r['max_abs_diff_fast_vs_reference']:.2e}")
    for name, k in r["kernels"].items():
        print(f"  {name:28s} {fmt_rate(k['evals_per_s'], 'M evals/s', 1e6, 2)}  "
              f"{k['flops']['median'] / 1e9:6.1f} GFLOP/s  ratio {k['ratio_to_roofline']:.2f} "
              f"(upper quartile {k['ratio_upper_quartile']:.2f})")
    if "compile_seconds" in r:
        print(f"  torch.compile: {r['compile_seconds']}")


if __name__ == "__main__":
    main()
