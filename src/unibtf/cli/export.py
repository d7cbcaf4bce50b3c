"""``unibtf export MATERIAL -o DIR``: a material package for real-time engines and the viewer."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("export")
class Export:
    """Write a material package: latent maps (k/4 RGBA layers in one --latents format),
    decoder weights (decoder.bin + package.json), the decoder as ONNX and as GLSL, a
    preview PNG and, for a BTF input, reference images for the viewer's A/B split.

    MATERIAL is a latent-map file (.npy, .exr, .safetensors) or a BTF (any format
    `unibtf info` reads), which is encoded with the model first. The package folder must
    not be, contain or lie inside the input; an existing package is replaced only with
    --force, and nothing that is not a package of ours ever is.

    --latents picks the storage: float32 (16 bytes a texel per 4 channels), float16 (8),
    uint8 (4: 8 bits a channel, per-channel affine range from the 0.1 / 99.9 percentiles,
    stored), uint4 (2) or bc7 (1: BC7 blocks of the 8-bit layers, sampled natively by GPUs
    with BPTC). `unibtf info PKG` prints the sizes and the compression ratio.

    Example: unibtf export data/db/fabric12.h5 -o out/fabric12_pkg
    Example: unibtf export data/db/fabric12.h5 -o out/fabric12_bc7 --latents bc7
    Example: unibtf export fabric12_latents.exr --model runs/cpu/model.safetensors -o pkg/
    """

    parameter_flags = {"replace": "--force"}
    """export_material_from's parameters named otherwise here (its errors name them)."""

    material: Path = arg(help="latent-map file (.npy/.exr/.safetensors) or BTF file/folder",
                         positional=True)
    output: Path = arg(help="package folder to write: new, empty, or (with --force) a package "
                            "written by unibtf export", short="-o")
    model: str = arg("default", help="codec .safetensors/.json, or 'default' for the shipped one")
    latent_size: int | None = arg(None, help="latent size of the shipped model (default: the "
                                             "latent file's k, else 32)")
    name: str | None = arg(None, help="material name in the package (default: from the input)")
    latents: str = arg("float32", help="latent storage format",
                       choices=["float32", "float16", "uint8", "uint4", "bc7"])
    onnx: bool = arg(True, help="also write decoder.onnx (checked with onnxruntime)")
    progress: bool = arg(True, help="show a progress bar while encoding")
    force: bool = arg(False, help="replace an existing package folder written by unibtf export "
                                  "(atomically; any other folder or file is never replaced)")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..export.package import export_material_from
        from ..output_paths import check_outputs

        check_outputs([self.output], [self.material, self.model])  # then: the package rule
        out = export_material_from(self.material, self.output, model=self.model,
                                   latent_size=self.latent_size, name=self.name,
                                   onnx=self.onnx, progress=self.progress, replace=self.force,
                                   latent_format=self.latents)
        print(f"wrote material package {out}")
        return 0
