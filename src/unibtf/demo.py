"""The demo job (``unibtf demo``, ``make demo``): the whole product on one held-out material.

`run_demo` takes the embedded default, a held-out procedural material generated on the
fly (``fabric12``, 32 x 32 texels, rings81 sampling: the universal model never saw it),
or any BTF file the user names; encodes it with the shipped universal weights; scores
it beside per-material PCA at equal storage (and, if asked, the custom network of
Rainer et al. 2019); prints the error table; and writes the comparison sheet, the
table and the latent maps to an output folder (`unibtf.evaluate.evaluate_materials`
does the work). Designed to finish in a couple of minutes on 2 CPU cores.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .errors import ParameterError, UnibtfError

__all__ = ["run_demo", "DemoResult", "DEFAULT_MATERIAL", "DEMO_LATENT_SIZES"]

DEFAULT_MATERIAL = ("fabric", 12)
"""The embedded default: class and index of a held-out (validation) material."""
DEMO_LATENT_SIZES = (8, 32)
"""Shipped latent sizes the demo scores (those present)."""


@dataclass
class DemoResult:
    """What the demo wrote (folder, table, comparison sheet, latent maps), its table and time."""

    out_dir: Path
    table_md: Path
    comparison_png: Path
    latent_maps: list[Path]
    table_text: str
    seconds: float


def _default_material(texels: int, progress: bool):
    from . import synth
    from .sampling import Sampling

    cls, index = DEFAULT_MATERIAL
    return synth.make_material(cls, index, texels=texels, sampling=Sampling.rings81(),
                               progress=progress)


def run_demo(material: str | os.PathLike | None = None, out_dir: str | os.PathLike = "demo_out",
             texels: int = 32, latent_sizes=DEMO_LATENT_SIZES, with_custom: bool = False,
             eval_pairs: int | None = 1024, progress: bool = True,
             log: Callable[[str], None] = print, codecs=None) -> DemoResult:
    """Run the demo (module docstring); ``material`` None = the embedded default.

    ``eval_pairs``: pairs scored per texel (a seeded random subset, as `unibtf evaluate`
    does by default; None or 0 = every measured pair).

    ``codecs``: universal codecs to use instead of the shipped weights (a list).
    """
    from .evaluate.report import EvaluationConfig, evaluate_materials, open_material
    from .model.codec import load_default_codecs

    if not 1 <= int(texels) <= 4096:
        raise ParameterError("texels", f"{ParameterError.NAME} must be 1 .. 4096, got {texels}")
    if eval_pairs is not None and int(eval_pairs) < 1:
        raise ParameterError("eval_pairs", f"{ParameterError.NAME} must be >= 1, got {eval_pairs}")
    t0 = time.perf_counter()
    if codecs is None:
        codecs = load_default_codecs(latent_sizes, log)
    codecs = {c.latent_size: c for c in codecs}
    if not codecs:
        raise UnibtfError(
            "the demo needs the shipped weights (src/unibtf/weights/cpu_k*.safetensors); "
            "none of latent sizes " + ", ".join(map(str, latent_sizes)) + " is there"
        )
    if material is None:
        cls, index = DEFAULT_MATERIAL
        log(f"generating the held-out procedural material {cls}{index:02d} "
            f"({texels} x {texels} texels, rings81 sampling) ...")
        btf = _default_material(texels, progress)
    else:
        btf = open_material(material)
    log(f"encoding {btf!r} with the shipped universal model(s): k = "
        + ", ".join(map(str, codecs)))
    main_k = 32 if 32 in codecs else max(codecs)
    config = EvaluationConfig(include_custom=with_custom, eval_pairs=eval_pairs,
                              fig7_percents=(), fig7_latent_size=main_k,
                              pca_budgets=("per_texel", "total"))
    result = evaluate_materials([btf], codecs, out_dir, config, progress=progress, log=log)
    table_text = Path(result.paths["table_md"]).read_text()
    out = Path(out_dir).resolve()
    lat = sorted((out / "latents").glob("*.exr"))
    seconds = time.perf_counter() - t0
    return DemoResult(out, Path(result.paths["table_md"]), Path(result.paths["comparison_png"]),
                      lat, table_text, seconds)
