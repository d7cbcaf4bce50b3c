"""``unibtf blend A B``: mix two materials in the shared latent space and render the mix."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("blend")
class Blend:
    """Blend two materials' latent maps, (1 - t) A + t B per texel, with a scalar t or a
    mask image (white = B), and render the blend on a plane; --strip N renders N blends
    with t from 0 to 1 side by side. Per-material codecs cannot do this: their latent
    spaces are unrelated.

    Example: unibtf blend synth:wood:12 synth:fabric:12 --mask mask.png -o blend.png
    """

    a: str = arg(help="first material: latent maps, a BTF, or synth:CLASS:INDEX",
                 positional=True, metavar="A")
    b: str = arg(help="second material", positional=True, metavar="B")
    output: Path = arg(Path("blend.png"), help="output .png / .exr", short="-o")
    model: str = arg("default", help="model .safetensors, or 'default' for the shipped one")
    latent_size: int = arg(32, help="latent size of the shipped model to load")
    t: float = arg(0.5, help="weight of B")
    mask: Path | None = arg(None, help="mask image (grey, white = B) instead of --t")
    strip: int = arg(0, help="render this many blends, t = 0..1, side by side")
    tiling: list[float] = arg([2.0], help="uv scale of the plane")
    width: int = arg(256, help="image width (per blend)")
    height: int = arg(256, help="image height")
    latents_out: Path | None = arg(None, help="also write the blended latent maps here")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..errors import UnibtfError
        from ..latent.blend import write_blend
        from ..latent.source import codec_for_input, load_material
        from ..output_paths import check_outputs
        from ..render.job import default_scene

        check_outputs([self.output, self.latents_out], [self.a, self.b, self.mask, self.model])
        codec = codec_for_input(self.a, self.model, self.latent_size)
        sources = {spec: load_material(spec, codec) for spec in (self.a, self.b)}
        for spec, src in sources.items():
            if src.meta.get("adapted"):
                raise UnibtfError(f"{spec}: latents adapted to one material (encode --adapt) "
                                  "live in its own space and do not blend with another's; "
                                  "encode both with the universal model")
        a, b = sources[self.a].latents, sources[self.b].latents
        scene = default_scene("plane", width=self.width, height=self.height, tiling=self.tiling)
        for p in write_blend(self.output, codec, a, b, self.t, self.mask, scene,
                             self.latents_out, self.strip):
            print(f"wrote {p}")
        return 0
