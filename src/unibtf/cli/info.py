"""``unibtf info FILE``: what a BTF file, folder, model or latent map holds."""

from __future__ import annotations

import json
from pathlib import Path

from .command import arg, command


@command("info")
class Info:
    """Describe a BTF file or folder (any supported format): format variant, texel grid,
    sampling, value range and metadata; also saved codecs, latent-map files and training
    databases (a folder with database.json: classes, sources, samplings, sizes, bytes) and
    material packages (unibtf export: latent format, bytes per texel, total bytes and the
    compression ratio against the raw float16 BTF).

    Example: unibtf info data/db/fabric12.h5
    Example: unibtf info data/db
    Example: unibtf info out/fabric12_pkg
    """

    path: Path = arg(help="BTF file or folder (container .h5, UBO2014 .btf, UBO2003 zip, "
                          "UTIA folder), a codec (.safetensors/.json), latent maps "
                          "(.exr/.npy/.safetensors), a database folder or a material "
                          "package folder", positional=True)
    json: bool = arg(False, help="print JSON instead of text")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..file_info import describe_file

        if self.path.is_dir() and (self.path / "package.json").is_file():
            from ..export.package import describe_package

            info = describe_package(self.path)  # a material package (unibtf export)
        else:
            info = describe_file(self.path)
        if self.json:
            print(json.dumps(info, indent=2, default=str))
        else:
            for key, value in info.items():
                if isinstance(value, dict):
                    print(f"{key}:")
                    for k, v in value.items():
                        print(f"  {k}: {v}")
                else:
                    print(f"{key}: {value}")
        return 0
