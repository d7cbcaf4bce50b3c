"""``unibtf make-database OUT_DIR``: build the procedural 7 x 12 BTF database."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("make-database")
class MakeDatabase:
    """Render the procedural database (7 classes x 12 materials, index 12 = validation)
    into OUT_DIR: one container per material, database.json, optional contact sheets.
    Resumes: finished materials are skipped.

    With --from PATH..., add your own BTF files instead (UBO2014 .btf, UBO2003/ATRIUM
    zips, UTIA folders, containers; a folder adds every BTF in it): each material's
    class comes from --labels CSV (name,class[,split]) or its file name's leading
    letters (carpet01.btf -> carpet); the validation split is --validation NAME... or
    the 12th material of each class. Files are referenced where they are (training
    reads a fixed random --max-texels of them, never a whole large file) or, with
    --copy, converted into containers in OUT_DIR. Run both forms on one OUT_DIR to mix
    procedural and measured materials.

    Example: unibtf make-database data/db --texels 32 --sampling rings81 --preview
    Example: unibtf make-database data/bonn --from ~/bonn/*.btf --labels bonn.csv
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
    from_paths: list[Path] = arg([], help="add these BTF files/folders instead of rendering",
                                 short="--from", metavar="PATH")
    labels: Path | None = arg(None, help="with --from: CSV of name,class[,split] per material")
    validation: list[str] = arg([], help="with --from: names of the validation materials "
                                         "(default: the 12th of each class)", metavar="NAME")
    copy: bool = arg(False, help="with --from: convert into float16 containers in OUT_DIR "
                                 "instead of referencing the files")
    max_texels: int = arg(4096, help="with --from: texels a referenced material gives to "
                                     "training (a fixed random subset)")

    def main(self) -> int:
        from ..errors import UnibtfError
        from ..output_paths import check_outputs

        for name, value, lo, hi in (("texels", self.texels, 1, 4096),
                                    ("workers", self.workers, 0, 256),
                                    ("max-texels", self.max_texels, 1, None)):
            if value < lo or (hi is not None and value > hi):
                bound = f"{lo} .. {hi}" if hi is not None else f">= {lo}"
                raise UnibtfError(f"--{name} must be {bound}, got {value}")
        if not self.from_paths and (self.labels or self.validation or self.copy):
            raise UnibtfError("--labels, --validation and --copy apply to --from PATH...; "
                              "the procedural database has its own classes and split")
        if self.labels is not None and not self.labels.is_file():
            raise UnibtfError(f"{self.labels}: no such labels CSV")
        check_outputs([self.out_dir], [*self.from_paths, self.labels])
        out = self.out_dir
        if out.is_dir() and not (out / "database.json").is_file():
            # a build killed before its index holds only our containers and previews
            from ..synth import CLASSES, material_name

            ours = {"previews"} | {f"{material_name(c, i)}.h5" for c in CLASSES
                                   for i in range(1, 13)}
            foreign = [p.name for p in out.iterdir()
                       if not p.name.startswith(".") and p.name not in ours]
            if foreign:
                raise UnibtfError(f"{out}: a folder with files but no database.json (e.g. "
                                  f"{sorted(foreign)[0]}), not a unibtf database; choose a "
                                  f"new or empty folder")
        if out.exists() and not out.is_dir():
            raise UnibtfError(f"{out}: exists and is not a folder")
        if self.from_paths:
            return self._from_files()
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

    def _from_files(self) -> int:
        from ..train.file_database import build_file_database

        entries = build_file_database(self.out_dir, self.from_paths, labels=self.labels,
                                      validation=self.validation or None, copy=self.copy,
                                      max_texels=self.max_texels, progress=self.progress)
        for e in entries:
            how = "copied" if not e["referenced"] else f"referenced, {e['max_texels']} texels"
            print(f"{e['name']}: class {e['class']}, {e['split']}, {e['height']} x "
                  f"{e['width']} x {e['pairs']} pairs ({e['format']}, {how})")
        print(f"added {len(entries)} materials to {self.out_dir / 'database.json'}")
        return 0
