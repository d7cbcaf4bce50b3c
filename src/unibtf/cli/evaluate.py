"""``unibtf evaluate``: the paper's Table 1, Fig. 7 and a Fig. 4-style sheet on our data."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("evaluate")
class Evaluate:
    """Score the universal model on held-out materials beside two baselines at equal
    storage: the per-material custom network of [RJGW19] (Rainer et al. 2019, an
    autoencoder with latent 8) and per-material PCA (per-texel and total budgets). Writes
    table1.md / table1.csv
    (MSE x 1e4 on preprocessed values at the measured pairs, and linear-RGB PSNR with
    peak = the material's 99.9th percentile), fig7.png / fig7.csv (error vs. the
    percentage of angular samples), comparison.png, latent maps and evaluation.json.

    Materials: BTF files, or --db DIR (its validation split), or --synth (the 7 held-out
    procedural materials generated on the fly).

    --rate-distortion measures instead error against bits per texel (rate_distortion.csv
    and .png): the universal model at each k in every latent storage format (float32,
    float16, uint8, uint4, bc7) beside per-material PCA (float16 and 8-bit coefficients)
    and DFMF files of our UBO2014 writer; it honours --model / --latent-sizes,
    --eval-pairs (default 128), --max-texels (default 1024), --metric and --threads;
    --no-baselines leaves PCA and DFMF out.

    --adapt 32 adds a row for the largest evaluated universal codec (k = 256 by default;
    --adapt-from 128 256: each of those) adapted to each material at 32 floats per texel:
    each texel refitted in the decoder's feature span and the material's principal
    subspace folded into the decoder's output layer (encode --adapt; no training).
    --adapt-layers 1 2 adds each of those rows again with an output layer that reads the
    last 2 hidden layers (encode --adapt-layers 2).

    Example: unibtf evaluate --db data/db -o eval_out
    Example: unibtf evaluate --db data/db --metric table1 --no-custom --adapt 16 32 -o eval_out
    Example: unibtf evaluate --db data/db --rate-distortion --threads 1 -o rd_out
    """

    parameter_flags = {"adapt_sizes": "--adapt", "adapt_from": "--adapt-from",
                       "adapt_layers": "--adapt-layers",
                       "refine_steps": "--refine", "models": "--model", "out_dir": "--output"}
    """run_evaluation_command's parameters named otherwise here (its errors name them)."""

    btfs: list[Path] = arg([], help="BTF files to evaluate (instead of --db/--synth)",
                           positional=True)
    db: Path | None = arg(None, help="database folder: evaluate its validation split")
    synth: bool = arg(False, help="generate the 7 held-out procedural materials on the fly")
    synth_texels: int = arg(32, help="texel grid side of --synth materials")
    model: list[Path] = arg([], help="universal model file(s); default: the shipped weights "
                                     "of --latent-sizes")
    latent_sizes: list[int] = arg([8, 16, 32, 64, 128, 256],
                                  help="shipped latent sizes to score")
    output: Path = arg(Path("eval_out"), help="output folder", short="-o")
    quick: bool = arg(False, help="small, fast run (64 texels x 512 pairs, 30 custom steps)")
    custom: bool = arg(True, help="train and score the custom network")
    custom_steps: int | None = arg(None, help="custom-network training steps, cosine schedule "
                                                "(default: until converged, at most 10,000)")
    eval_pairs: int | None = arg(None, help="score a seeded random subset of this many measured "
                                            "pairs per texel (default 1024; 0 = all pairs)")
    max_texels: int | None = arg(None, help="score at most this many texels per material "
                                            "(default 4096; all of a smaller material)")
    fig7_texels: int | None = arg(None, help="texels per material for Fig. 7 (default 256)")
    refine: int = arg(0, help="also score the encoder's latents refined this many steps "
                              "against each material (encode --refine), a row per k",
                      metavar="STEPS")
    adapt: list[int] = arg([], help="also score the largest evaluated codec adapted to each "
                                    "material at these latent sizes (encode --adapt), a row "
                                    "per size", metavar="K")
    adapt_from: list[int] = arg([], help="with --adapt: start from the evaluated codecs of these "
                                         "latent sizes (default: the largest)", metavar="K")
    adapt_layers: list[int] = arg([1], help="with --adapt: a row for each of these counts of "
                                            "hidden layers the adapted output layer reads "
                                            "(encode --adapt-layers)", metavar="N")
    metric: str = arg("model", help="the preprocessing the MSE is measured in: 'model' (the "
                                    "k = 32 codec's own) or 'table1' (README Table 1's fixed "
                                    "space, comparable across weights)",
                      choices=["model", "table1"])
    threads: int | None = arg(None, help="torch CPU threads (default: torch's choice)")
    progress: bool = arg(False, help="show per-training progress bars")
    rate_distortion: bool = arg(False, help="measure error against bits per texel of every "
                                            "latent format, PCA and DFMF instead of Table 1")
    baselines: bool = arg(True, help="with --rate-distortion: also the PCA and DFMF rows "
                                     "(--no-baselines: the universal model's rows only)")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        from ..evaluate.report import run_evaluation_command
        from ..output_paths import check_outputs

        check_outputs([self.output], [*self.btfs, self.db, *self.model])
        if self.rate_distortion:
            return self._rate_distortion()
        result = run_evaluation_command(
            btfs=self.btfs, db=self.db, synth=self.synth, synth_texels=self.synth_texels,
            models=self.model, latent_sizes=self.latent_sizes, out_dir=self.output,
            quick=self.quick, custom=self.custom, custom_steps=self.custom_steps,
            eval_pairs=self.eval_pairs, max_texels=self.max_texels,
            fig7_texels=self.fig7_texels, threads=self.threads, progress=self.progress,
            refine_steps=self.refine, metric=self.metric, adapt_sizes=self.adapt,
            adapt_from=self.adapt_from, adapt_layers=self.adapt_layers)
        print(Path(result.paths["table_md"]).read_text())
        print(f"evaluated {len(result.materials)} material(s) in {result.seconds:.0f} s")
        for key, path in result.paths.items():
            print(f"  {key}: {path}")
        return 0

    def _rate_distortion(self) -> int:
        from ..evaluate.rate_distortion import run_rate_distortion_command, summary_table

        result = run_rate_distortion_command(
            btfs=self.btfs, db=self.db, synth=self.synth, synth_texels=self.synth_texels,
            models=self.model, latent_sizes=self.latent_sizes, out_dir=self.output,
            eval_pairs=self.eval_pairs, max_texels=self.max_texels, threads=self.threads,
            metric=self.metric, baselines=self.baselines)
        print(summary_table(result["means"]))
        print(f"rate-distortion in {result['seconds']:.0f} s")
        for key, path in result["paths"].items():
            print(f"  {key}: {path}")
        return 0
