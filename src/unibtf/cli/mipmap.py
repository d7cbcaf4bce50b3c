"""``unibtf mipmap LATENTS_OR_BTF``: the latent pyramid and the Fig. 9 comparison."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("mipmap")
class Mipmap:
    """Build a latent mipmap pyramid by filtering in latent space and compare, level by
    level, decode(filter(latent)) against filter(decode(latent)) (paper Fig. 9): writes
    fig9.png and mip_errors.json (and the levels as EXR with --write-levels).

    Example: unibtf mipmap synth:fabric:12 -o out/mip
    """

    input: str = arg(help="latent maps, a BTF, or synth:CLASS:INDEX[:TEXELS]", positional=True,
                     metavar="LATENTS_OR_BTF")
    output: Path = arg(Path("mipmap"), help="output folder", short="-o")
    model: str = arg("default", help="model .safetensors, or 'default' for the shipped one")
    latent_size: int = arg(32, help="latent size of the shipped model to load")
    filter: str = arg("box", help="pyramid filter", choices=["box", "gaussian"])
    write_levels: bool = arg(False, help="also write each level as level_L.exr")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..latent.mipmap import write_mip_report
        from ..latent.source import codec_for_input, load_material
        from ..output_paths import check_outputs

        check_outputs([self.output], [self.input, self.model])
        codec = codec_for_input(self.input, self.model, self.latent_size)
        src = load_material(self.input, codec)
        paths, errors = write_mip_report(self.output, codec, src.latents, self.filter, src.name,
                                         self.write_levels)
        print("level  size      rel.RMSE  (no filter)  MSEx1e4(pre)")
        for e in errors:
            print(f"{e.level:5d}  {e.size[0]:3d}x{e.size[1]:<4d}  {e.rel_rmse:8.4f}  "
                  f"({e.rel_rmse_unfiltered:8.4f})  {e.mse_preprocessed_e4:10.2f}")
        for p in paths:
            print(f"wrote {p}")
        return 0
