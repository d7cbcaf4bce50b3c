"""``unibtf synthesize LATENTS_OR_BTF``: enlarge a material by image quilting of its latents."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("synthesize")
class Synthesize:
    """Texture synthesis in latent space: image quilting (Efros & Freeman 2001) of the
    latent maps, enlarging the material by --factor (paper Fig. 10). Writes quilt.exr (the
    new latent maps) and fig10.png (the source tiled | the quilt, rendered).

    Example: unibtf synthesize synth:stone:12 --factor 5 -o out/quilt
    """

    input: str = arg(help="latent maps, a BTF, or synth:CLASS:INDEX[:TEXELS]", positional=True,
                     metavar="LATENTS_OR_BTF")
    output: Path = arg(Path("synthesis"), help="output folder", short="-o")
    model: str = arg("default", help="model .safetensors, or 'default' for the shipped one")
    latent_size: int = arg(32, help="latent size of the shipped model to load")
    factor: float = arg(5.0, help="enlargement factor per side")
    patch: int = arg(0, help="patch side in texels (0: a third of the source)")
    overlap: int = arg(-1, help="patch overlap in texels (-1: a quarter of the patch)")
    seed: int = arg(0, help="random seed")
    pixels: int = arg(320, help="side of each rendered panel in fig10.png")
    render: bool = arg(True, help="write fig10.png")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..errors import UnibtfError
        from ..latent.quilting import write_synthesis
        from ..latent.source import codec_for_input, is_latent_file, load_material
        from ..output_paths import check_outputs

        if not 1 <= self.pixels <= 4096:
            raise UnibtfError(f"--pixels must be 1 .. 4096, got {self.pixels}")
        if self.patch < 0 or self.overlap < -1:
            raise UnibtfError(f"--patch must be >= 0 and --overlap >= -1 (0 and -1: "
                              f"automatic), got {self.patch} and {self.overlap}")
        check_outputs([self.output], [self.input, self.model])
        need_codec = self.render or not is_latent_file(self.input)
        codec = codec_for_input(self.input, self.model, self.latent_size) if need_codec else None
        src = load_material(self.input, codec)
        paths, res = write_synthesis(self.output, src.latents, codec if self.render else None,
                                     self.factor, self.patch or None,
                                     None if self.overlap < 0 else self.overlap, self.seed,
                                     self.pixels, src.name, progress=True)
        print(f"quilted {src.latents.shape[0]}x{src.latents.shape[1]} -> "
              f"{res.latents.shape[0]}x{res.latents.shape[1]} from {len(res.placements)} "
              f"patches of {res.patch} (overlap {res.overlap})")
        for p in paths:
            print(f"wrote {p}")
        return 0
