"""``unibtf convert SRC DST``: any supported BTF into a unibtf container (or DFMF .btf)."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("convert")
class Convert:
    """Convert a BTF (UBO2014 .btf, UBO2003/ATRIUM zip, UTIA folder, container) into a
    unibtf container (.h5), or into a factorised UBO2014 DFMF file when DST ends in .btf.

    Example: unibtf convert wool.btf data/wool.h5
    Example: unibtf convert utia_folder/ wool.btf --ncomp 32 --scalar 2
    """

    src: Path = arg(help="source BTF file or folder", positional=True)
    dst: Path = arg(help="output: .h5 container, or .btf for DFMF", positional=True)
    dtype: str = arg("float32", help="container value type", choices=["float32", "float16"])
    ncomp: int = arg(32, help="DFMF output: components per channel")
    scalar: int = arg(2, help="DFMF output: bytes per stored scalar (2 half, 4 float, 8 double)",
                      choices=[2, 4, 8])
    colour_model: int = arg(0, help="DFMF output: 0 RGB, 11 log-luminance YUV", choices=[0, 11])
    log_domain_eps: float | None = arg(None, help="DFMF output: factorise log(x + eps) (colour "
                                                  "model 0), marked in the XML block")
    progress: bool = arg(True, help="show progress bars")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..formats.convert import convert_btf
        from ..output_paths import check_outputs

        check_outputs([self.dst], [self.src], flag="DST")
        out = convert_btf(self.src, self.dst, dtype=self.dtype, progress=self.progress,
                          ncomp=self.ncomp, scalar=self.scalar, colour_model=self.colour_model,
                          log_domain_eps=self.log_domain_eps)
        print(f"wrote {out}")
        return 0
