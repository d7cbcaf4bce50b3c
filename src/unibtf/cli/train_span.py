"""``unibtf train-span DATABASE``: train a universal codec's feature span for ``encode --adapt``."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("train-span")
class TrainSpan:
    """Train a universal codec's hidden layers so that the span of its last hidden layer
    holds materials well, for the material-adapted codec (encode --adapt, evaluate
    --adapt), then refit its output layer in closed form to the training texels (the
    best universal code in the new span). Loss: every texel's least-squares fit in the
    span at random measured pairs, cut with --rank Q to each material's own rank-Q
    subspace (the adapted codec's step). Every sampling of the database trains the span
    in turn (step i: sampling i mod S; --samplings picks them, the first also the head
    refit's pair set; default all, the most common first): a span trained on rings81
    alone fits Dome 1's directions worse (wood12 27 against 1.8). Where several sources
    render one sampling (our renderer and Mitsuba's path tracer), each source is a turn
    of its own (--no-by-source pools them, so a source's share is its material count).
    Validation: the validation split's rank-32 span error per material, at every trained
    sampling and source.
    Writes RUN_DIR/span_checkpoint.pt (every 5 minutes and at the end; --resume
    continues it exactly) and RUN_DIR/model.safetensors (+ .json).
    Starts from a linear basis codec with the projection encoder: the shipped weights, a
    universal-PCA start of benchmarks/basis_init.py (better than a fine-tuned model), or
    a random one of benchmarks/random_basis_codec.py (how the shipped k = 128 and 256
    were made, with the half-vector direction features; k = 256 on a basis MLP of 2
    hidden layers of 512, then 2,000 steps on rings81 and Dome 1 in turn: Table 1
    universal k = 256 119, adapted to 32 156; Dome 1 adapted to 32 141). Method and
    measurements: docs/method.md and docs/accuracy.md.

    Example: python benchmarks/random_basis_codec.py --latent-size 256
    --direction-encoding half --direction-frequencies 2 --decoder-hidden 512
    --decoder-layers 2 --out out/rand_half_k256.safetensors
    && unibtf train-span data/db --init out/rand_half_k256.safetensors --run-dir
    runs/span_k256
    Example: unibtf train-span data/db --init out/binit/init_k256_h256.safetensors
    --run-dir runs/span_k256
    Example: unibtf train-span data/db --init default --latent-size 256 --run-dir
    runs/span_k256 --minutes 30
    Example: unibtf train-span data/db --run-dir runs/span_k256 --resume
    Example: unibtf make-database data/mixed --sampling rings81 ubo2014 && unibtf
    train-span data/mixed --init default --steps 2000 --run-dir runs/span_mixed
    """

    # the recipe flags' defaults are unibtf.train.span.SpanRecipe's (a test checks it);
    # written out here so that --help needs no torch

    database: Path = arg(help="database folder holding database.json", positional=True)
    run_dir: Path = arg(Path("runs/span"), help="folder for span_checkpoint.pt and "
                                                "model.safetensors")
    init: str = arg("default", help="start: 'default' (the shipped model of --latent-size) "
                                    "or a saved model's path")
    latent_size: int = arg(256, help="latent size of the shipped model to start from")
    steps: int = arg(6000, help="Adam steps (the cosine schedule's horizon)")
    minutes: float | None = arg(None, help="stop cleanly after this many minutes")
    resume: bool = arg(False, help="continue exactly from RUN_DIR/span_checkpoint.pt")
    lr: float = arg(1e-3, help="peak learning rate (cosine decay to 5 %%)")
    pairs: int = arg(2048, help="random measured pairs per step")
    batch: int = arg(512, help="texels per step")
    rank: int = arg(0, help="cut each material's fits to this rank (0: the whole span)")
    materials_per_step: int = arg(4, help="with --rank: materials per step")
    texels_per_material: int = arg(256, help="seeded texels of each training material "
                                             "held in memory")
    ridge: float = arg(1e-3, help="least-squares ridge, relative to the Gram matrix' mean "
                                  "eigenvalue")
    validation_interval: int = arg(500, help="steps between validations")
    samplings: list[str] = arg([], help="sampling labels to train on, the first the head "
                                        "refit's (default: every one of the training split, "
                                        "the most common first)")
    by_source: bool = arg(True, help="give each source of a sampling its own turn (default); "
                                     "--no-by-source pools a sampling's sources")
    seed: int = arg(0, help="random seed (texels, pairs, batches)")
    out: Path | None = arg(None, help="also save the final model here (.safetensors + .json)")
    threads: int | None = arg(None, help="torch CPU threads (default: torch's choice)")
    progress: bool = arg(True, help="show a progress bar")

    def main(self) -> int:
        """Run the command with these flags; returns the exit status."""
        import torch

        from ..errors import UnibtfError
        from ..output_paths import check_outputs
        from ..train.span import SpanRecipe, train_span

        init_path = None if self.init == "default" else self.init
        check_outputs([self.run_dir, self.out], [self.database, init_path])
        if self.threads is not None:
            if not 1 <= self.threads <= 1024:
                raise UnibtfError(f"--threads must be 1 .. 1024, got {self.threads}")
            torch.set_num_threads(self.threads)
        recipe = SpanRecipe(steps=self.steps, lr=self.lr, pairs=self.pairs, batch=self.batch,
                            rank=self.rank, materials_per_step=self.materials_per_step,
                            texels_per_material=self.texels_per_material, ridge=self.ridge,
                            validation_interval=self.validation_interval)
        codec = train_span(self.database, self.run_dir, init=self.init,
                           latent_size=self.latent_size, recipe=recipe, minutes=self.minutes,
                           resume=self.resume, seed=self.seed, progress=self.progress,
                           out=self.out, log=lambda line: print(line, flush=True),
                           samplings=self.samplings or None, by_source=self.by_source)
        rec = codec.training_record
        print(f"model: {self.run_dir / 'model.safetensors'} (+ .json)")
        if self.out:
            print(f"model: {self.out}")
        first = rec["span_validation_history"][0]["validation_mse_x1e4"]
        print(f"validation rank-{rec['span_validation_rank']} span MSE x1e4: {first:.3f} -> "
              f"{rec['final_span_validation_mse_x1e4']:.3f} ({rec['steps']} steps, "
              f"{rec['train_seconds']:.0f} s); universal code: "
              f"{rec['final_validation_mse_x1e4']:.3f}")
        return 0
