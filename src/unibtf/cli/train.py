"""``unibtf train DATABASE``: train the universal codec on a database folder."""

from __future__ import annotations

from pathlib import Path

from .command import arg, command


@command("train")
class Train:
    """Train the universal codec on a database folder (database.json + one .h5 per
    material): the train split trains, the validation split is validated every
    --validation-interval steps. Writes RUN_DIR/checkpoint.pt (atomically, every few
    minutes and at the end), RUN_DIR/tb (TensorBoard) and RUN_DIR/model.safetensors
    (+ .json with the training record). Recipes: paper (SPEC 3 exactly: SGD 0.2, batch
    10, loss on all pairs) and cpu (economies for 2 CPU cores). Under
    'torchrun --nproc_per_node N' it trains with DistributedDataParallel.

    --init default|PATH starts from trained weights (the shipped model of --latent-size,
    or a saved model) with their configuration and preprocessing instead of a random
    initialisation; with --recipe finetune (a tenth of cpu's rate, 30 epochs) that adapts
    the model to your own materials (see 'unibtf make-database --from') in minutes.

    --sources / --classes / --samplings train on part of a mixed database (entries'
    "source", "class" and "sampling"; a sampling by name or kind); --sampling-mix
    KIND=WEIGHT ... shares each epoch's batches among sampling kinds. A set whose
    preprocessed values exceed --memory-limit GB is cached once in RUN_DIR/stream_cache.h5
    and streamed from disk with prefetch: the same batches as in memory.

    Example: unibtf train data/db --run-dir runs/cpu_k32 --recipe cpu --model cpu
    --latent-size 32 --minutes 30
    Example: unibtf train data/big --run-dir runs/mix --sources synth mitsuba --samplings
    rings81 sparse --sampling-mix rings81=1 sparse=1 --memory-limit 8
    Example: unibtf train data/mine --run-dir runs/adapt --init default --recipe finetune
    """

    database: Path = arg(help="database folder holding database.json", positional=True)
    run_dir: Path = arg(Path("runs/train"), help="folder for checkpoint.pt, tb/ and model.safetensors")
    recipe: str = arg("cpu", help="training recipe", choices=["paper", "cpu", "finetune"])
    model: str = arg("cpu", help="model configuration (ignored with --init)",
                     choices=["paper", "cpu"])
    init: str | None = arg(None, help="start from these weights: 'default' (the shipped "
                                      "model of --latent-size) or a saved model's path")
    latent_size: int = arg(32, help="latent size k (8, 16, 32, 64, 128)")
    minutes: float | None = arg(None, help="stop cleanly after this many minutes of training")
    epochs: int | None = arg(None, help="epochs to train (default: the recipe's)")
    steps: int | None = arg(None, help="steps to train (overrides --epochs)")
    resume: bool = arg(False, help="continue exactly from RUN_DIR/checkpoint.pt")
    device: str = arg("cpu", help="torch device: cpu or cuda")
    seed: int = arg(0, help="random seed (initialisation and data)")
    out: Path | None = arg(None, help="also save the final model here (.safetensors + .json)")
    batch_size: int | None = arg(None, help="override the recipe's batch size")
    lr: float | None = arg(None, help="override the recipe's learning rate")
    validation_interval: int | None = arg(None, help="override: validate every this many steps")
    checkpoint_minutes: float | None = arg(None, help="override: checkpoint every this many minutes")
    threads: int | None = arg(None, help="torch CPU threads (default: torch's choice)")
    sources: list[str] | None = arg(None, help="train on these sources only: synth, "
                                               "mitsuba, file (default: all)")
    classes: list[str] | None = arg(None, help="train on these material classes only "
                                               "(default: all)")
    samplings: list[str] | None = arg(None, help="train on these samplings only, by name or "
                                                 "kind: rings81, ubo2014, sparse, sparse300 "
                                                 "(default: all)")
    sampling_mix: list[str] | None = arg(None, help="share of each epoch's batches per "
                                                    "sampling kind, as KIND=WEIGHT (e.g. "
                                                    "rings81=3 sparse=1); default: by materials")
    memory_limit: float | None = arg(None, help="RAM cap in GB for the preprocessed values; "
                                                "above it training streams from disk "
                                                "(default: the recipe's, 16)")
    max_texels: int | None = arg(None, help="load at most this many texels of each "
                                            "material (a fixed random subset) to bound "
                                            "memory (default: the recipe's, all)")
    progress: bool = arg(True, help="show a progress bar")

    def main(self) -> int:
        import torch

        from ..errors import UnibtfError
        from ..output_paths import check_outputs
        from ..train import train

        init_path = None if self.init in (None, "default") else self.init
        check_outputs([self.run_dir, self.out], [self.database, init_path])

        if self.threads is not None:
            if not 1 <= self.threads <= 1024:
                raise UnibtfError(f"--threads must be 1 .. 1024, got {self.threads}")
            torch.set_num_threads(self.threads)
        overrides = {k: getattr(self, k) for k in
                     ("batch_size", "lr", "validation_interval", "checkpoint_minutes")
                     if getattr(self, k) is not None}
        if self.memory_limit is not None:
            overrides["memory_limit_gb"] = self.memory_limit
        if self.max_texels is not None:
            overrides["max_texels_per_material"] = self.max_texels
        if self.sampling_mix is not None:
            overrides["sampling_mix"] = _parse_mix(self.sampling_mix)
        codec = train(self.database, self.run_dir, recipe=self.recipe, model=self.model,
                      latent_size=self.latent_size, minutes=self.minutes, epochs=self.epochs,
                      steps=self.steps, resume=self.resume, device=self.device, seed=self.seed,
                      progress=self.progress, out=self.out, init=self.init,
                      sources=self.sources, classes=self.classes, samplings=self.samplings,
                      **overrides)
        import os

        if int(os.environ.get("RANK", "0")) == 0:
            rec = codec.training_record
            print(f"model: {self.run_dir / 'model.safetensors'} (+ .json)")
            if self.out:
                print(f"model: {self.out}")
            print(f"checkpoint: {self.run_dir / 'checkpoint.pt'}")
            print(f"tensorboard: {self.run_dir / 'tb'}")
            if rec.get("final_validation_mse_x1e4") is not None:
                print(f"validation MSE x1e4: {rec['final_validation_mse_x1e4']:.3f} "
                      f"({rec['steps']} steps, {rec['train_seconds']:.0f} s)")
        return 0


def _parse_mix(items: list[str]) -> tuple[tuple[str, float], ...]:
    """``["rings81=3", "sparse=1"]`` -> (("rings81", 3.0), ("sparse", 1.0))."""
    from ..errors import UnibtfError

    out = []
    for item in items:
        kind, sep, weight = item.partition("=")
        try:
            out.append((kind, float(weight)))
        except ValueError:
            sep = ""
        if not sep or not kind:
            raise UnibtfError(f"--sampling-mix: expected KIND=WEIGHT (e.g. rings81=3), "
                              f"got {item!r}")
    return tuple(out)
