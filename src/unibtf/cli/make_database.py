"""``unibtf make-database OUT_DIR``: build the procedural 7 x 12 BTF database."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("make-database")
class MakeDatabase:
    """Render the procedural database (7 classes x 12 materials, index 12 = validation)
    into OUT_DIR: one container per material, database.json, optional contact sheets.
    Resumes: finished materials are skipped.

    Example: unibtf make-database data/db --texels 32 --sampling rings81 --preview
    """

    out_dir: Path = arg(help="output folder", positional=True)
    texels: int = arg(32, help="texel grid side")
    sampling: str = arg("rings81", help="direction sampling", choices=["rings81", "ubo2014"])
    preview: bool = arg(False, help="also write previews/{name}.png contact sheets")
    classes: list[str] = arg(["wood", "wallpaper", "stone", "leather", "felt", "carpet",
                              "fabric"], help="material classes to build")
    indices: list[int] = arg(list(range(1, 13)), help="material indices (1..12) to build")
    workers: int = arg(0, help="parallel processes (0: one per CPU core)")
    dtype: str = arg("float16", help="stored value type", choices=["float16", "float32"])
    progress: bool = arg(True, help="show a progress bar")

    def main(self) -> int:
        from ..sampling import Sampling
        from ..synth import build_database

        paths = build_database(self.out_dir, texels=self.texels,
                               sampling=Sampling.by_name(self.sampling), classes=self.classes,
                               indices=self.indices, preview=self.preview,
                               progress=self.progress, workers=self.workers or None,
                               dtype=self.dtype)
        print(f"wrote {len(paths)} materials and {self.out_dir / 'database.json'}")
        if self.preview:
            print(f"contact sheets in {self.out_dir / 'previews'}")
        return 0
