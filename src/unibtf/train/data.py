"""The training set: a database's materials in memory, preprocessed once, and the
deterministic draw of texels, pair pools and masks for every step.

A database folder holds ``database.json`` (a list of entries ``{name, class, index,
split, file, ...}``, or ``{"materials": [...]}``) and one container ``.h5`` per
material (see `unibtf.formats.container`), or entries that reference BTF files of any
format elsewhere, with a texel cap (see `unibtf.train.file_database`: a referenced file
contributes a fixed random subset of ``max_texels`` texels, read through its reader,
never decoded whole). `TrainingSet.from_database` loads every
``train`` material into memory, fits the `LogStandardize` statistics once over all of
their values (never per material), and stores the *preprocessed* values, grouped by
sampling (materials with the same `Sampling.fingerprint` share one tensor, so that a
batch computes the angular weights for its pairs once). Validation materials are loaded
the same way, with the training statistics.

Randomness is a pure function of ``(seed, epoch)`` for the epoch's texels and of
``(seed, step)`` for the per-step pair pool, masks, loss pairs and RGB permutations:
a resumed run (or every DDP rank) reproduces exactly the same batches from the step
counter alone. Everything here is torch; no numpy in the step path.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..errors import UnibtfError
from ..preprocess import DEFAULT_EPS, LogStandardize, check_values
from ..sampling import Sampling
from .recipes import TrainRecipe

__all__ = ["DatabaseEntry", "read_database", "MaterialSet", "SamplingGroup", "Batch",
           "TrainingSet", "step_generator", "MEMORY_FLOAT32_LIMIT"]

MEMORY_FLOAT32_LIMIT = 4 << 30
"""Above this many bytes of float32 values a set is held as float16 in memory."""

_SEED_STRIDE = 1_000_003


def step_generator(seed: int, counter: int, stream: int) -> torch.Generator:
    """A CPU generator that depends only on (seed, counter, stream)."""
    g = torch.Generator()
    g.manual_seed((int(seed) * _SEED_STRIDE + int(counter)) * 7 + int(stream))
    return g


@dataclass
class DatabaseEntry:
    """One material of ``database.json``."""

    name: str
    material_class: str
    index: int
    split: str
    path: Path
    max_texels: int | None = None
    """At most this many texels (a fixed random subset) are read for training; None:
    all. Set for referenced files (`unibtf.train.file_database`)."""


def read_database(folder: str | os.PathLike) -> list[DatabaseEntry]:
    """Entries of ``folder/database.json`` (errors name the file)."""
    folder = Path(folder)
    index_path = folder / "database.json"
    if not index_path.is_file():
        raise UnibtfError(f"{index_path}: no database index (build one with "
                          f"'unibtf synth' / unibtf.synth.build_database)")
    try:
        raw = json.loads(index_path.read_text())
    except json.JSONDecodeError as e:
        raise UnibtfError(f"{index_path}: not valid JSON ({e})") from None
    items = raw.get("materials") if isinstance(raw, dict) else raw
    if not isinstance(items, list):
        raise UnibtfError(f"{index_path}: expected a list of materials (or "
                          f"{{'materials': [...]}})")
    entries = []
    for i, it in enumerate(items):
        try:
            limit = it.get("max_texels")
            entries.append(DatabaseEntry(
                name=str(it["name"]), material_class=str(it.get("class", "")),
                index=int(it.get("index", i)), split=str(it["split"]),
                path=folder / str(it["file"]),
                max_texels=None if limit is None else int(limit)))
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise UnibtfError(f"{index_path}: material entry {i} lacks {e} "
                              f"(needs name, split, file)") from None
        if entries[-1].max_texels is not None and entries[-1].max_texels < 1:
            raise UnibtfError(f"{index_path}: material {entries[-1].name!r} has max_texels "
                              f"{entries[-1].max_texels}; expected >= 1 or null")
        if entries[-1].split not in ("train", "validation"):
            raise UnibtfError(f"{index_path}: material {entries[-1].name!r} has split "
                              f"{entries[-1].split!r}; expected 'train' or 'validation'")
    return entries


@dataclass
class SamplingGroup:
    """Materials that share one sampling: their texels stacked in one tensor.

    ``values`` is kept contiguous (a non-contiguous tensor is copied once, here): the
    training step gathers from its flat view (`unibtf.train.loop.step_inputs`)."""

    sampling: Sampling
    values: torch.Tensor  # [T, n, 3] preprocessed (float32 or float16), contiguous
    inputs: torch.Tensor  # [n, 4] stereographic (s(light), s(view)), float32
    offsets: list[int] = field(default_factory=list)  # first row of each material
    counts: list[int] = field(default_factory=list)  # texels of each material

    def __post_init__(self):
        self.values = self.values.contiguous()

    @property
    def n(self) -> int:
        return self.values.shape[1]

    def to(self, device) -> "SamplingGroup":
        return SamplingGroup(self.sampling, self.values.to(device), self.inputs.to(device),
                             list(self.offsets), list(self.counts))


@dataclass
class MaterialSet:
    """Preprocessed materials in memory, grouped by sampling."""

    names: list[str]
    classes: list[str]
    group_of: list[int]  # material -> group index
    row_of: list[int]  # material -> index within its group's offsets
    groups: list[SamplingGroup]

    def __len__(self) -> int:
        return len(self.names)

    def material_rows(self, i: int) -> tuple[int, int, int]:
        """(group, first row, texel count) of material ``i``."""
        g = self.groups[self.group_of[i]]
        j = self.row_of[i]
        return self.group_of[i], g.offsets[j], g.counts[j]

    def to(self, device) -> "MaterialSet":
        return MaterialSet(self.names, self.classes, self.group_of, self.row_of,
                           [g.to(device) for g in self.groups])

    @classmethod
    def from_btfs(cls, btfs, preprocessing: LogStandardize | None, names=None, classes=None,
                  progress: str | None = None, max_texels=None
                  ) -> tuple["MaterialSet", LogStandardize]:
        """Stack BTFs (lazy ones are read once, one at a time) into sampling groups of
        preprocessed values; memory holds the result plus one material.

        ``max_texels`` (one int or None per BTF, or None for all) caps the texels read
        from a BTF: a fixed random subset (seeded by the material's name, so every run
        reads the same texels), read through `Btf.texels` in small chunks, so a large
        referenced file is never decoded whole.

        With ``preprocessing=None`` the `LogStandardize` statistics are fitted on the
        way (the same sums as `LogStandardize.fit`, per material in float32) and the stored values
        are transformed in place afterwards. Returns (set, preprocessing)."""
        btfs = list(btfs)
        names = list(names or [b.name for b in btfs])
        limits = [None] * len(btfs) if max_texels is None else list(max_texels)
        subsets = [_texel_subset(b, lim, name) for b, lim, name in zip(btfs, limits, names)]
        sizes = [b.height * b.width if sub is None else len(sub)
                 for b, sub in zip(btfs, subsets)]
        total = sum(t * len(b.sampling) * 3 * 4 for b, t in zip(btfs, sizes))
        dtype = torch.float16 if total > MEMORY_FLOAT32_LIMIT else torch.float32
        by_fp: dict[str, int] = {}
        groups: list[SamplingGroup] = []
        group_of, row_of = [], []
        for b, size in zip(btfs, sizes):  # layout first, then one allocation per group
            fp = b.sampling.fingerprint()
            if fp not in by_fp:
                by_fp[fp] = len(groups)
                inputs = torch.from_numpy(b.sampling.network_inputs())  # [n, 4]
                groups.append(SamplingGroup(b.sampling, torch.empty(0), inputs))
            g = groups[by_fp[fp]]
            g.offsets.append(sum(g.counts))
            g.counts.append(size)
            group_of.append(by_fp[fp])
            row_of.append(len(g.counts) - 1)
        for g in groups:
            g.values = torch.empty((sum(g.counts), len(g.sampling), 3), dtype=dtype)
        it = range(len(btfs))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=progress, unit="material", leave=False)
        eps = DEFAULT_EPS
        count, s1, s2 = 0, 0.0, 0.0
        for i in it:
            b = btfs[i]
            g = groups[group_of[i]]
            first, texels = g.offsets[row_of[i]], g.counts[row_of[i]]
            x = torch.from_numpy(np.ascontiguousarray(_stored_values(b, subsets[i]))).reshape(
                texels, len(b.sampling), 3).float()  # stored dtype -> float32 in torch
            # NaN / Inf refused naming the material; a factorised file's reconstruction
            # can dip below 0 (log(x + eps) would be NaN): clamped, as the encoder does
            x = check_values(x, f"material {names[i]!r} ({_where(b)})", clamp_negative=True)
            if preprocessing is None:  # log(x + eps) now, statistics on the way
                lx = torch.log(x + eps)
                count += lx.numel()
                s1 += float(lx.sum())  # torch's cascade sum: ~1e-7 relative in float32
                s2 += float(lx.square().sum())
                g.values[first:first + texels] = lx.to(dtype)
            else:
                g.values[first:first + texels] = preprocessing.forward(x).to(dtype)
        if preprocessing is None:
            if count == 0:
                raise UnibtfError("cannot fit preprocessing statistics on no values")
            mu = s1 / count
            preprocessing = LogStandardize(eps=eps, mu=mu,
                                           sigma=math.sqrt(max(s2 / count - mu * mu, 1e-12)))
            for g in groups:  # standardise in place, in chunks of about 64 MB
                step = max(1, (16 << 20) // (g.n * 3))
                for s in range(0, g.values.shape[0], step):
                    chunk = g.values[s:s + step]
                    chunk.copy_(((chunk.float() - mu) / preprocessing.sigma).to(dtype))
        classes = list(classes or [b.material_class for b in btfs])
        return cls(names, classes, group_of, row_of, groups), preprocessing


def _where(btf) -> str:
    path = getattr(btf, "path", None)
    return str(path) if path is not None else type(btf).__name__


def _texel_subset(btf, limit: int | None, name: str) -> np.ndarray | None:
    """Sorted flat indices of at most ``limit`` texels of ``btf`` (None: all of them),
    a pure function of the material's name and size."""
    total = btf.height * btf.width
    if limit is None or int(limit) >= total:
        return None
    import zlib

    rng = np.random.default_rng(zlib.crc32(str(name).encode()))
    return np.sort(rng.choice(total, size=int(limit), replace=False))


def _stored_values(btf, flat: np.ndarray | None = None) -> np.ndarray:
    """The values of ``btf`` as (T, n, 3): all texels in the file's own dtype (a
    container's float16 stays float16: torch converts it faster than numpy), or the
    texels at flat indices ``flat``, read in chunks of about 16 MB."""
    from ..formats.container import ContainerBtf

    n = len(btf.sampling)
    if flat is not None:
        out = np.empty((len(flat), n, 3), np.float32)
        step = max(1, (16 << 20) // (n * 3 * 4))
        for s in range(0, len(flat), step):
            f = flat[s:s + step]
            out[s:s + len(f)] = btf.texels(f // btf.width, f % btf.width)
        return out
    if isinstance(btf, ContainerBtf):
        return btf.load().values.reshape(-1, len(btf.sampling), 3)
    return btf.to_array(max_bytes=1 << 40).reshape(-1, len(btf.sampling), 3)


@dataclass
class Batch:
    """One step's global batch (every DDP rank builds the same one and takes its share).

    ``group``: sampling group; ``rows``: [B] texel rows of the group's values;
    ``encoder_pairs``: [P] pair indices the encoder sees (P = n when the recipe uses all
    pairs); ``mask``: [B, P] 0/1 subset per ABRDF; ``loss_pairs``: [B, L] pair indices of
    the loss per ABRDF, or None for all n pairs; ``channels``: [B, 3] RGB permutation.
    """

    group: int
    rows: torch.Tensor
    encoder_pairs: torch.Tensor
    mask: torch.Tensor
    loss_pairs: torch.Tensor | None
    channels: torch.Tensor

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def share(self, rank: int, world: int) -> "Batch":
        """The contiguous slice of ABRDFs of ``rank`` among ``world`` ranks."""
        b = len(self)
        lo, hi = b * rank // world, b * (rank + 1) // world
        return Batch(self.group, self.rows[lo:hi], self.encoder_pairs, self.mask[lo:hi],
                     None if self.loss_pairs is None else self.loss_pairs[lo:hi],
                     self.channels[lo:hi])


def _subset_mask(batch: int, pool: int, fmin: float, fmax: float,
                 g: torch.Generator) -> torch.Tensor:
    """[B, P] 0/1 masks keeping exactly round(f_b * P) (>= 1) random entries, f_b ~ U(fmin, fmax).

    Each row keeps the pool entries whose rank in one random permutation falls in a
    cyclic window of its size at its own random offset: a uniformly random subset per
    row, at the cost of one permutation per step instead of a sort per row (measured
    0.4 ms vs 2.5 ms for 64 x 1,024)."""
    frac = fmin + (fmax - fmin) * torch.rand(batch, generator=g)
    keep = (frac * pool).round().clamp(min=1, max=pool)  # [B]
    rank = torch.randperm(pool, generator=g)  # [P]
    offset = torch.randint(pool, (batch, 1), generator=g)  # [B, 1]
    return (((rank[None, :] - offset) % pool) < keep[:, None]).to(torch.float32)


def _window_pairs(batch: int, n: int, count: int, g: torch.Generator) -> torch.Tensor:
    """[B, count] distinct random pair indices per row (count <= n): a cyclic window of
    one random permutation of the n pairs at a random offset per row; each row is a
    uniformly random count-subset (in random order), at one permutation per step instead
    of a top-k over B x n random numbers (measured 0.2 ms vs 4.3 ms, 64 x 6,561)."""
    perm = torch.randperm(n, generator=g)  # [n]
    offset = torch.randint(n, (batch, 1), generator=g)  # [B, 1]
    return perm[(offset + torch.arange(count)) % n]


class TrainingSet:
    """The training materials plus the recipe's deterministic sampling of batches."""

    def __init__(self, train: MaterialSet, preprocessing: LogStandardize, recipe: TrainRecipe,
                 seed: int = 0, validation: MaterialSet | None = None,
                 database: str | None = None):
        if len(train) == 0:
            raise UnibtfError("no training materials")
        self.train = train
        self.validation = validation
        self.preprocessing = preprocessing
        self.recipe = recipe
        self.seed = int(seed)
        self.database = database
        self._plans: dict[int, list[tuple[int, torch.Tensor]]] = {}

    # ------------------------------------------------------------ construction
    @classmethod
    def from_database(cls, folder: str | os.PathLike, recipe: TrainRecipe, seed: int = 0,
                      progress: bool = False, preprocessing: LogStandardize | None = None
                      ) -> "TrainingSet":
        """Load ``folder``'s train (and validation) materials; fit the statistics on train
        (unless ``preprocessing`` is given, e.g. from a checkpoint). Each file is read once."""
        entries = read_database(folder)
        train_e = [e for e in entries if e.split == "train"]
        val_e = [e for e in entries if e.split == "validation"]
        if not train_e:
            raise UnibtfError(f"{Path(folder) / 'database.json'}: no 'train' materials")

        def open_all(es):
            from ..formats import open as open_btf

            out = []
            for e in es:
                if not e.path.exists():
                    raise UnibtfError(f"{e.path}: material {e.name!r} listed in "
                                      f"database.json is missing")
                out.append(open_btf(e.path))  # lazy: nothing read yet; any reader's format
            return out

        train_btfs = open_all(train_e)
        val_btfs = open_all(val_e)
        try:
            train, preprocessing = MaterialSet.from_btfs(
                train_btfs, preprocessing, [e.name for e in train_e],
                [e.material_class for e in train_e],
                progress="load train" if progress else None,
                max_texels=[e.max_texels for e in train_e])
            validation = None
            if val_e:
                validation, _ = MaterialSet.from_btfs(
                    val_btfs, preprocessing, [e.name for e in val_e],
                    [e.material_class for e in val_e],
                    progress="load validation" if progress else None,
                    max_texels=[e.max_texels for e in val_e])
        finally:
            for b in train_btfs + val_btfs:
                b.close()
        return cls(train, preprocessing, recipe, seed, validation, str(Path(folder)))

    def to(self, device) -> "TrainingSet":
        out = TrainingSet(self.train.to(device), self.preprocessing, self.recipe, self.seed,
                          None if self.validation is None else self.validation.to(device),
                          self.database)
        return out

    # ------------------------------------------------------------------ epochs
    def epoch_plan(self, epoch: int) -> list[tuple[int, torch.Tensor]]:
        """The batches of ``epoch``: a list of (group, rows [B]) from ``texels_per_material``
        fresh texels of every training material, shuffled within each sampling group,
        batches of all groups interleaved at random. Depends only on (seed, epoch)."""
        if epoch in self._plans:
            return self._plans[epoch]
        g = step_generator(self.seed, epoch, stream=1)
        r = self.recipe
        per_group: dict[int, list[torch.Tensor]] = {}
        for i in range(len(self.train)):
            gi, first, count = self.train.material_rows(i)
            if count >= r.texels_per_material:
                pick = torch.randperm(count, generator=g)[: r.texels_per_material]
            else:
                pick = torch.randint(count, (r.texels_per_material,), generator=g)
            per_group.setdefault(gi, []).append(pick + first)
        batches: list[tuple[int, torch.Tensor]] = []
        for gi in sorted(per_group):
            rows = torch.cat(per_group[gi])
            rows = rows[torch.randperm(rows.shape[0], generator=g)]
            batches += [(gi, rows[s:s + r.batch_size])
                        for s in range(0, rows.shape[0], r.batch_size)]
        order = torch.randperm(len(batches), generator=g).tolist()
        plan = [batches[j] for j in order]
        self._plans = {epoch: plan}  # keep only the current epoch
        return plan

    def steps_per_epoch(self) -> int:
        return len(self.epoch_plan(0))

    def batch(self, step: int, epoch: int, index: int) -> Batch:
        """Batch ``index`` of ``epoch`` with the per-step randomness of global ``step``."""
        gi, rows = self.epoch_plan(epoch)[index]
        r = self.recipe
        n = self.train.groups[gi].n
        g = step_generator(self.seed, step, stream=2)
        b = rows.shape[0]
        if r.encoder_pairs is None or r.encoder_pairs >= n:
            pool = torch.arange(n)
        else:
            pool = torch.randperm(n, generator=g)[: r.encoder_pairs].sort().values
        mask = _subset_mask(b, pool.shape[0], r.encoder_fraction_min, r.encoder_fraction_max, g)
        if r.loss_pairs is None or r.loss_pairs >= n:
            loss_pairs = None
        else:
            loss_pairs = _window_pairs(b, n, r.loss_pairs, g)
        if r.permute_channels:
            channels = torch.rand(b, 3, generator=g).argsort(dim=1)
        else:
            channels = torch.arange(3).expand(b, 3).contiguous()
        return Batch(gi, rows, pool, mask, loss_pairs, channels)

    # -------------------------------------------------------------- validation
    def validation_rows(self, texels: int, pairs: int | None, stream: int = 3
                        ) -> list[tuple[int, torch.Tensor, torch.Tensor | None]]:
        """Per validation material a fixed random subset: (group, rows [t], pairs [p] or None)."""
        if self.validation is None:
            return []
        g = step_generator(self.seed, 0, stream=stream)
        out = []
        for i in range(len(self.validation)):
            gi, first, count = self.validation.material_rows(i)
            t = min(texels, count)
            rows = torch.randperm(count, generator=g)[:t].sort().values + first
            n = self.validation.groups[gi].n
            p = None if pairs is None or pairs >= n else \
                torch.randperm(n, generator=g)[:pairs].sort().values
            out.append((gi, rows, p))
        return out

