"""``unibtf decode LATENTS``: latent maps to an image at one (light, view), or one
texel's ABRDF at every measured pair."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("decode")
class Decode:
    """Decode latent maps with the universal model's decoder, or a material package
    (unibtf export, any --latents format) with the package's own decoder.

    Image: --light THETA PHI and --view THETA PHI in degrees -> an H x W image (.exr
    linear float, .png sRGB after --exposure, or .npy). ABRDF: --texel Y X -> that
    texel's ABRDF at every pair of --sampling (a name, rings81 / ubo2014, or a BTF file
    whose sampling to use; default: the sampling recorded in the latent file), written
    as .npy (n x 3) or .csv (theta/phi of light and view, then R, G, B).

    Examples: unibtf decode fabric12.exr --light 45 0 --view 30 90 -o render.png
              unibtf decode out/fabric12_bc7/ --light 45 0 --view 30 90 -o bc7.png
              unibtf decode fabric12.exr --texel 3 5 -o abrdf.csv
    """

    parameter_flags = {"light_deg": "--light", "view_deg": "--view"}
    """decode_file's parameters named otherwise here (its errors name them)."""

    latents: Path = arg(help="latent-map file (.exr, .npy, .safetensors) or a material "
                             "package folder", positional=True)
    output: Path = arg(help="image or ABRDF file to write", short="-o")
    model: Path | None = arg(None, help="universal model; default: the package's decoder, the "
                                        "model recorded in the latent file, else the shipped "
                                        "weights of its k")
    light: list[float] = arg([45.0, 0.0], help="light direction: theta phi in degrees",
                             metavar="DEG")
    view: list[float] = arg([0.0, 0.0], help="view direction: theta phi in degrees",
                            metavar="DEG")
    texel: list[int] | None = arg(None, help="decode the ABRDF of texel Y X instead of an image",
                                  metavar="N")
    sampling: str | None = arg(None, help="sampling of the ABRDF: rings81, ubo2014 or a BTF file")
    exposure: float = arg(1.0, help="PNG exposure (linear scale before sRGB)")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..encode import decode_file
        from ..output_paths import check_outputs

        check_outputs([self.output], [self.latents, self.model, self.sampling])
        import math

        from ..errors import UnibtfError

        for name, values in (("light", self.light), ("view", self.view)):
            if not all(math.isfinite(v) for v in values):
                raise UnibtfError(f"--{name} takes finite angles in degrees, got {values}")
        if not (math.isfinite(self.exposure) and self.exposure > 0):
            raise UnibtfError(f"--exposure must be a finite number > 0, got {self.exposure}")
        out, what = decode_file(self.latents, self.output, model=self.model, light_deg=self.light,
                                view_deg=self.view, texel=self.texel, sampling=self.sampling,
                                exposure=self.exposure)
        print(f"decoded {what}; written to {out}")
        return 0
