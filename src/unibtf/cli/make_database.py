"""``unibtf make-database OUT_DIR``: build the procedural 7 x 12 BTF database."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("make-database")
class MakeDatabase:
    r"""Render a procedural BTF database into OUT_DIR: every --classes x --count draws x
    --source x --sampling material, one file per material, database.json, optional
    contact sheets (one per material and one per class). Resumes: finished materials
    are skipped, so a killed or extended build only renders what is missing.

    The default is the 7 Bonn classes x 12 draws at rings81 from our renderer (index 12
    of each class is the validation split; in general every index divisible by 12 is).
    --classes all adds conductors, plastics, paints, tiles, rubber, foliage, paper,
    velvet and mixtures (--list-classes prints them). --source mitsuba path traces the
    same draws with Mitsuba 3 (stored as UTIA image folders at rings81, UBO2014 DFMF
    files at ubo2014, containers at sparse); --sampling takes several of ubo2014 (Bonn
    Dome 1, 22,801 pairs), rings81 (6,561 pairs) and sparse / sparseN (N jittered
    pairs, a different scan per material) into one database.

    With --from PATH..., add your own BTF files instead (UBO2014 .btf, UBO2003/ATRIUM
    zips, UTIA folders, containers; a folder adds every BTF in it): each material's
    class comes from --labels CSV (name,class[,split]) or its file name's leading
    letters (carpet01.btf -> carpet); the validation split is --validation NAME... or
    the 12th material of each class. Files are referenced where they are (training
    reads a fixed random --max-texels of them, never a whole large file) or, with
    --copy, converted into containers in OUT_DIR. Run both forms on one OUT_DIR to mix
    procedural and measured materials.

    Example: unibtf make-database data/db --texels 32 --sampling rings81 --preview
    Example: unibtf make-database data/big --classes all --count 24 --source all \
             --sampling rings81 sparse ubo2014
    Example: unibtf make-database --list-classes
    Example: unibtf make-database data/bonn --from ~/bonn/*.btf --labels bonn.csv
    """

    out_dir: Path | None = arg(None, help="output folder", positional=True)
    texels: int = arg(32, help="texel grid side")
    sampling: list[str] = arg(["rings81"], help="direction samplings: ubo2014, rings81, "
                                                "sparse (300 pairs) or sparseN")
    source: str = arg("synth", help="renderer: synth (ours), mitsuba (Mitsuba 3 path "
                                    "tracer) or all", choices=["synth", "mitsuba", "all"])
    preview: bool = arg(False, help="also write previews/{name}.png and "
                                    "previews/class-{class}.png contact sheets")
    classes: list[str] = arg(["bonn"], help="material classes to build; 'bonn' = the 7 Bonn "
                                            "classes, 'all' = every class")
    count: int = arg(12, help="draws per class (indices 1..COUNT)")
    indices: list[int] = arg([], help="these material indices (>= 1) instead of 1..COUNT")
    spp: int = arg(16, help="with --source mitsuba/all: path-tracing samples per texel "
                            "and pair (its Monte Carlo noise)")
    list_classes: bool = arg(False, help="print every class with the sources that can make "
                                         "it, and exit")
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
        """Run the command with these flags; returns the exit status."""
        from ..errors import UnibtfError
        from ..output_paths import check_outputs

        self._check_arguments()
        if self.list_classes:
            if self.out_dir is not None or self.from_paths:
                raise UnibtfError("--list-classes prints the classes and exits: give it no "
                                  "OUT_DIR or --from")
            return self._list_classes()
        if self.out_dir is None:
            raise UnibtfError("give OUT_DIR (or --list-classes)")
        if not self.from_paths and (self.labels or self.validation or self.copy):
            raise UnibtfError("--labels, --validation and --copy apply to --from PATH...; "
                              "the procedural database has its own classes and split")
        if self.labels is not None and not self.labels.is_file():
            raise UnibtfError(f"{self.labels}: no such labels CSV")
        check_outputs([self.out_dir], [*self.from_paths, self.labels])
        out = self.out_dir
        if out.is_dir() and not (out / "database.json").is_file():
            # a build killed before its index holds only our outputs and previews
            from ..synth.database import is_database_file

            foreign = [p.name for p in out.iterdir()
                       if not p.name.startswith(".") and not is_database_file(p.name)]
            if foreign:
                raise UnibtfError(f"{out}: a folder with files but no database.json (e.g. "
                                  f"{sorted(foreign)[0]}), not a unibtf database; choose a "
                                  f"new or empty folder")
        if out.exists() and not out.is_dir():
            raise UnibtfError(f"{out}: exists and is not a folder")
        if self.from_paths:
            return self._from_files()
        from ..synth import build_database

        paths = build_database(out, texels=self.texels, samplings=self.sampling,
                               classes=self._classes(), sources=self._sources(),
                               indices=self._indices(),
                               preview=self.preview, progress=self.progress,
                               workers=self.workers or None, dtype=self.dtype, spp=self.spp)
        print(f"wrote {len(paths)} materials and {out / 'database.json'}")
        if self.preview:
            print(f"contact sheets in {out / 'previews'}")
        return 0

    def _check_arguments(self) -> None:
        """Every value checked before any work (also with --list-classes)."""
        from ..errors import UnibtfError
        from ..synth.classes import ALL_CLASSES
        from ..synth.database import check_build_arguments

        for name, value, lo, hi in (("texels", self.texels, 4, 4096),
                                    ("workers", self.workers, 0, 256),
                                    ("count", self.count, 1, 100000),
                                    ("spp", self.spp, 1, 1 << 16),
                                    ("max-texels", self.max_texels, 1, None)):
            if value < lo or (hi is not None and value > hi):
                bound = f"{lo} .. {hi}" if hi is not None else f">= {lo}"
                raise UnibtfError(f"--{name} must be {bound}, got {value}")
        unknown = [c for c in self.classes if c not in ("bonn", "all") + ALL_CLASSES]
        if unknown:
            raise UnibtfError(f"unknown material class {unknown[0]!r}; choose from bonn, all, "
                              f"{', '.join(ALL_CLASSES)} (--list-classes describes them)")
        check_build_arguments(self.texels, self._classes(), self._indices(), self._sources(),
                              self.sampling, self.spp, self.dtype)

    def _indices(self) -> list[int]:
        return list(self.indices or range(1, self.count + 1))

    def _sources(self) -> list[str]:
        return ["synth", "mitsuba"] if self.source == "all" else [self.source]

    def _classes(self) -> list[str]:
        from ..synth.classes import ALL_CLASSES, CLASSES

        out: list[str] = []
        for c in self.classes:
            for name in {"bonn": CLASSES, "all": ALL_CLASSES}.get(c, (c,)):
                if name not in out:
                    out.append(name)
        return out

    @staticmethod
    def _list_classes() -> int:
        from ..synth.classes import ALL_CLASSES, CLASS_DESCRIPTIONS, CLASSES
        from ..synth.mitsuba_source import MITSUBA_CLASSES

        width = max(len(c) for c in ALL_CLASSES)
        for c in ALL_CLASSES:
            sources = "synth" + (",mitsuba" if c in MITSUBA_CLASSES else "")
            bonn = " (Bonn)" if c in CLASSES else ""
            print(f"{c:<{width}}  {sources:<13}  {CLASS_DESCRIPTIONS.get(c, '')}{bonn}")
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
