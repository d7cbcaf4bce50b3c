"""``unibtf demo`` (what ``make demo`` runs): the main job on the embedded default."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("demo")
class Demo:
    """Encode a held-out material with the shipped universal model, print its error
    beside per-material PCA at equal storage, and write the comparison sheet, the table
    and the latent maps to an output folder.

    The embedded default is the procedural material fabric12 (never seen in training),
    generated on the fly at 32 x 32 texels on the rings81 sampling; name any BTF file to
    use it instead. Takes about a couple of minutes on 2 CPU cores.

    Example: unibtf demo -o demo_out
    """

    btf: Path | None = arg(None, help="BTF file or folder (default: the embedded fabric12)",
                           positional=True)
    output: Path = arg(Path("demo_out"), help="output folder", short="-o")
    texels: int = arg(32, help="texel grid side of the generated default material")
    custom: bool = arg(False, help="also train and score the custom network (~1 min more)")
    eval_pairs: int = arg(1024, help="score a seeded random subset of this many measured pairs "
                                     "per texel (0 = all pairs)")
    progress: bool = arg(True, help="show progress bars")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..demo import run_demo
        from ..output_paths import check_outputs

        check_outputs([self.output], [self.btf])
        r = run_demo(self.btf, self.output, texels=self.texels, with_custom=self.custom,
                     eval_pairs=self.eval_pairs, progress=self.progress)
        print()
        print(r.table_text)
        print(f"demo finished in {r.seconds:.0f} s; outputs in {r.out_dir}:")
        print(f"  comparison sheet: {r.comparison_png}")
        print(f"  error table:      {r.table_md}")
        for p in r.latent_maps:
            print(f"  latent maps:      {p}")
        return 0
