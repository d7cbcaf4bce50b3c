"""``unibtf encode BTF -o latents.exr``: a whole material to latent maps."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("encode")
class Encode:
    """Encode a whole BTF (any supported file or folder, any sampling) to H x W x k latent
    maps with a universal model: multi-channel OpenEXR (latent.000 ...), .npy or
    .safetensors, chosen by the output suffix.

    The angular MLP runs once per material and texels stream in bounded memory. A
    factorised UBO2014 file whose factors are log(x + eps) with the model's eps is
    encoded in the compressed domain (exact, O(ncomp x m) per texel); other factorised
    files take the paper's fast path (a random 10% of the pairs); everything else is
    encoded from all measured pairs. --mode forces a path.

    --refine STEPS then optimises each texel's latent against the material's own values
    with the decoder frozen (STEPS Adam steps per chunk of texels on --refine-pairs
    random pairs per step): lower error, same decoder, at a cost of minutes per 1,000
    texels (docs/accuracy.md has the measured trade-off).

    --adapt K adapts the universal model to the material at K floats per texel (beyond
    the paper, no training): each texel refitted in the decoder's feature span, the
    material's principal subspace folded into the decoder's output layer, written beside
    the maps as NAME.model.safetensors (decode, render, mipmap, synthesize and export find
    it there). It starts from the shipped k = 256 unless --latent-size or --model says
    otherwise: adapted to 32 it scores 156 on README Table 1's materials (k = 128: 187,
    with 3.4x fewer multiply-adds per evaluation) where the universal k = 32 scores 360
    (docs/accuracy.md). --adapt-layers 2 lets the adapted output layer read the last 2
    hidden layers: 150 instead of 156, for 1.36x the multiply-adds per evaluation (the
    decoder stays a plain ReLU MLP: every consumer runs it).

    Example: unibtf encode data/db/fabric12.h5 -o fabric12.exr
    Example: unibtf encode data/db/fabric12.h5 -o fabric12.exr --adapt 32
    Example: unibtf encode data/db/fabric12.h5 -o fabric12.exr --adapt 32 --adapt-layers 2
    Example: unibtf encode data/db/fabric12.h5 -o fabric12.exr --refine 50
    """

    btf: Path = arg(help="BTF file or folder to encode", positional=True)
    output: Path = arg(help="latent-map file to write (.exr, .npy or .safetensors)", short="-o")
    model: Path | None = arg(None, help="universal model (.safetensors/.json); default: the "
                                        "shipped weights of --latent-size")
    latent_size: int | None = arg(None, help="latent size k of the shipped weights (without "
                                             "--model; default 32, with --adapt 256)")
    mode: str = arg("auto", help="encode path", choices=["auto", "full", "subset", "compressed"])
    subset_fraction: float = arg(0.1, help="fraction of pairs the subset path gives the encoder")
    seed: int = arg(0, help="seed of the subset path's random pairs")
    chunk_texels: int | None = arg(
        None, help="texels per streamed chunk (default: ~64 MiB of values)"
    )
    adapt: int = arg(0, help="adapt the model to this material at this many floats per texel "
                             "(below the model's k; 0: the universal latents)", metavar="K")
    adapt_layers: int = arg(1, help="with --adapt: the hidden layers the adapted output layer "
                                    "reads (1: the last, as the universal model; 2: the last "
                                    "two, lower error for 1.36x the multiply-adds)",
                            metavar="N")
    refine: int = arg(0, help="refine the latents for this many Adam steps per chunk, "
                              "decoder frozen (0: the encoder's latents as they are)",
                      metavar="STEPS")
    refine_pairs: int = arg(256, help="with --refine: random measured pairs per step")
    refine_lr: float = arg(0.01, help="with --refine: Adam learning rate on the latents")
    progress: bool = arg(True, help="show a progress bar")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..encode import encode_file
        from ..errors import UnibtfError
        from ..output_paths import check_outputs

        meta = (self.output.with_name(self.output.name + ".json")  # latent_io: beside a .npy
                if self.output.suffix.lower() == ".npy" else None)
        from ..encode import adapted_model_path
        from ..model.codec import model_paths
        from ..refine import RefineConfig

        adapted = list(model_paths(adapted_model_path(self.output))) if self.adapt else []
        check_outputs([self.output, meta, *adapted], [self.btf, self.model])
        if self.adapt < 0:
            raise UnibtfError(f"--adapt must be a latent size >= 1 (0: off), got {self.adapt}")
        latent_size = self.latent_size or (256 if self.adapt else 32)
        if self.adapt and self.model is None and self.adapt >= latent_size:
            raise UnibtfError(f"--adapt {self.adapt} needs a larger universal model than "
                              f"k = {latent_size}: pass --latent-size 128 or 256 (or --model)")
        if self.adapt_layers != 1 and not self.adapt:
            raise UnibtfError("--adapt-layers needs --adapt K")
        if not 0 <= self.refine <= 100000:
            raise UnibtfError(f"--refine must be 0 .. 100000 steps, got {self.refine}")
        refine = RefineConfig(steps=self.refine, pairs_per_step=self.refine_pairs,
                              lr=self.refine_lr, seed=self.seed) if self.refine else None
        out, report = encode_file(self.btf, self.output, model=self.model,
                                  latent_size=latent_size, mode=self.mode,
                                  subset_fraction=self.subset_fraction, seed=self.seed,
                                  chunk_texels=self.chunk_texels, progress=self.progress,
                                  refine=refine, adapt=self.adapt or None,
                                  adapt_layers=self.adapt_layers)
        print(f"encoded {self.btf} ({report.path} path: {report.pairs_used} of "
              f"{report.pairs_total} pairs, {report.reason}) in {report.seconds:.1f} s")
        if report.adapt is not None:
            a = report.adapt
            reads = (f", its output layer reading the last {a['reads_layers']} hidden layers"
                     if a["reads_layers"] > 1 else "")
            print(f"adapted the k = {a['universal_latent_size']} model to the material at "
                  f"k = {a['latent_size']}{reads} ({100 * a['explained']:.2f} % of its texels' "
                  f"variance kept) in {a['seconds']:.1f} s; its model: "
                  f"{adapted_model_path(self.output)}")
        if report.refine is not None:
            r = report.refine
            print(f"refined {r['texels']} texels x {r['steps']} steps in {r['seconds']:.1f} s "
                  f"({r['seconds_per_1000_texels']:.1f} s per 1,000 texels): loss MSE x 1e4 "
                  f"{r['mse_x1e4_before']:.1f} -> {r['mse_x1e4_after']:.1f}")
        print(f"latent maps written to {out}")
        return 0
