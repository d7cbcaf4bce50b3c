"""``unibtf render LATENTS_OR_BTF``: render a plane or a cylinder with a neural material."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("render")
class Render:
    """Render latent maps, a material package folder (unibtf export, any latent format,
    decoded by its own decoder) or a BTF (encoded on the fly) on a plane or a cylinder, lit by a
    point or directional light, with the builtin renderer or Mitsuba 3. PNG output is
    tone-mapped sRGB, EXR linear. --compare puts the same scene rendered from the original
    BTF (nearest measured pairs, blended) on the right; --animate N moves the light on a
    circle and writes N frames plus a GIF.

    Example: unibtf render synth:fabric:12 --shape cylinder --tiling 2 --compare -o fabric.png
    Example: unibtf render out/fabric12_bc7/ --shape cylinder -o bc7.png
    """

    parameter_flags = {"reference_only": "--reference"}
    """render_material_files' parameters named otherwise here (its errors name them)."""

    input: str = arg(help="latent maps (.exr/.npy/.safetensors), a material package folder, a "
                          "BTF file or folder, or synth:CLASS:INDEX[:TEXELS]", positional=True,
                     metavar="LATENTS_OR_BTF")
    output: Path = arg(Path("render.png"), help="output .png / .exr (.gif with --animate)",
                       short="-o")
    model: str = arg("default", help="model .safetensors, or 'default' for the shipped one")
    latent_size: int = arg(32, help="latent size of the shipped model to load")
    shape: str = arg("plane", help="object", choices=["plane", "cylinder"])
    light: str = arg("point", help="light kind", choices=["point", "directional"])
    camera: str = arg("perspective", help="projection", choices=["perspective", "orthographic"])
    tiling: list[float] = arg([1.0], help="uv scale: one value, or u and v")
    width: int = arg(256, help="image width")
    height: int = arg(256, help="image height")
    light_position: list[float] = arg([], help="point light position x y z (world, z up)")
    light_direction: list[float] = arg([], help="directional light: direction towards it")
    intensity: float = arg(-1.0, help="point intensity / directional irradiance "
                                      "(negative: 10 for point, 1 for directional)")
    engine: str = arg("builtin", help="renderer", choices=["builtin", "mitsuba"])
    spp: int = arg(16, help="samples per pixel (mitsuba)")
    mip: bool = arg(True, help="latent mipmapping (level from the pixel footprint)")
    compare: bool = arg(False, help="neural | original BTF side by side (needs a BTF input)")
    reference: bool = arg(False, help="render the original BTF only")
    animate: int = arg(0, help="frames of a light moving on a circle (0: a still image)")
    exposure: float = arg(float("nan"), help="exposure in stops for PNG/GIF (nan: automatic)")
    progress: bool = arg(True, help="progress bars")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        import math

        from ..latent.source import load_codec, load_material
        from ..output_paths import check_outputs
        from ..render.job import default_scene, render_material_files

        frames = (self.output.with_suffix("") if self.output.suffix.lower() != ".gif"
                  else self.output.with_name(self.output.stem + "_frames"))  # as render/job.py
        check_outputs([self.output, frames if self.animate else None], [self.input, self.model])
        scene = default_scene(self.shape, self.light, self.camera, self.width, self.height,
                              self.tiling, self.light_position or None,
                              self.light_direction or None,
                              None if self.intensity < 0 else self.intensity)
        codec = None
        package = None
        if (Path(self.input) / "package.json").is_file():  # a material package
            from ..errors import UnibtfError
            from ..package_io import load_material_package

            if self.reference or self.compare:
                raise UnibtfError(f"{self.input}: a material package holds no BTF to compare "
                                  "with (--compare / --reference need a BTF input)")
            package = load_material_package(self.input)
            codec = (package.build_codec() if self.model == "default"
                     else load_codec(self.model, package.latent_size))
        elif not self.reference:
            from ..latent.source import codec_for_input

            codec = codec_for_input(self.input, self.model, self.latent_size)
        if package is not None:
            latents, btf = package.latents, None
        else:
            src = load_material(self.input, codec, encode=not self.reference,
                                progress=self.progress)
            latents, btf = src.latents, src.btf
        res = render_material_files(self.output, scene, codec, latents, btf,
                                    engine=self.engine, mip=self.mip, compare=self.compare,
                                    reference_only=self.reference, animate=self.animate,
                                    exposure_stops=None if math.isnan(self.exposure)
                                    else self.exposure, spp=self.spp, progress=self.progress)
        for p in res.paths[-3:] if self.animate else res.paths:
            print(f"wrote {p}")
        if self.animate:
            print(f"({len(res.paths) - 1} frames)")
        for note in res.notes:
            print(note)
        return 0
