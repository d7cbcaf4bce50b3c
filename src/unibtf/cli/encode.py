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

    Example: unibtf encode data/db/fabric12.h5 -o fabric12.exr
    """

    btf: Path = arg(help="BTF file or folder to encode", positional=True)
    output: Path = arg(help="latent-map file to write (.exr, .npy or .safetensors)", short="-o")
    model: Path | None = arg(None, help="universal model (.safetensors/.json); default: the "
                                        "shipped weights of --latent-size")
    latent_size: int = arg(32, help="latent size k of the shipped weights (without --model)")
    mode: str = arg("auto", help="encode path", choices=["auto", "full", "subset", "compressed"])
    subset_fraction: float = arg(0.1, help="fraction of pairs the subset path gives the encoder")
    seed: int = arg(0, help="seed of the subset path's random pairs")
    chunk_texels: int | None = arg(None, help="texels per streamed chunk (default: ~64 MiB of values)")
    progress: bool = arg(True, help="show a progress bar")

    def main(self) -> int:
        from ..encode import encode_file
        from ..output_paths import check_outputs

        meta = (self.output.with_name(self.output.name + ".json")  # latent_io: beside a .npy
                if self.output.suffix.lower() == ".npy" else None)
        check_outputs([self.output, meta], [self.btf, self.model])
        out, report = encode_file(self.btf, self.output, model=self.model,
                                  latent_size=self.latent_size, mode=self.mode,
                                  subset_fraction=self.subset_fraction, seed=self.seed,
                                  chunk_texels=self.chunk_texels, progress=self.progress)
        print(f"encoded {self.btf} ({report.path} path: {report.pairs_used} of "
              f"{report.pairs_total} pairs, {report.reason}) in {report.seconds:.1f} s")
        print(f"latent maps written to {out}")
        return 0
