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

Entries carry the ``source`` that made them (``"synth"``, ``"mitsuba"`` or ``"file"``;
an old entry without it is ``"synth"``, or ``"file"`` when it has ``referenced`` /
``format`` keys) and their ``sampling`` name; `select_entries` keeps those of given
sources, classes and samplings (a sampling name or its kind, `unibtf.sampling.sampling_kind`).

A set whose preprocessed values would exceed the recipe's RAM cap
(``memory_limit_gb``) is written once to an on-disk cache and streamed instead
(`unibtf.train.stream`): `TrainingSet.batch_values` returns the same values either way.
The recipe's ``sampling_mix`` sets the share of an epoch's batches drawn from each
sampling kind (None: proportional to the materials, as it always was).

Randomness is a pure function of ``(seed, epoch)`` for the epoch's texels and of
``(seed, step)`` for the per-step pair pool, masks, loss pairs and RGB permutations:
a resumed run (or every DDP rank) reproduces exactly the same batches from the step
counter alone. Everything here is torch; no numpy in the step path.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..errors import UnibtfError
from ..preprocess import DEFAULT_EPS, LogStandardize, check_values
from ..sampling import Sampling, sampling_kind
from ..synth.database import entry_source
from .recipes import TrainRecipe

__all__ = ["DatabaseEntry", "read_database", "select_entries", "MaterialSet", "SamplingGroup",
           "Batch", "TrainingSet", "step_generator", "MEMORY_FLOAT32_LIMIT", "SOURCES"]

SOURCES = ("synth", "mitsuba", "file")
"""The sources a database entry may name (``source`` in database.json)."""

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
    source: str = "synth"
    """What made the material: ``"synth"``, ``"mitsuba"`` or ``"file"``."""
    sampling: str | None = None
    """The entry's sampling name (``"rings81"``, ``"ubo2014"``, ``"sparse300"``, ...);
    None when database.json does not say (read from the file when needed)."""

    def sampling_name(self) -> str:
        """``sampling``, or the file's own sampling name when the entry lacks it."""
        if self.sampling is None:
            from ..formats import open as open_btf

            if not self.path.exists():
                raise UnibtfError(f"{self.path}: material {self.name!r} listed in "
                                  f"database.json is missing")
            with open_btf(self.path) as b:  # a standard set under a reader's name: its kind
                kind = sampling_kind(b.sampling)
                self.sampling = b.sampling.name if kind in ("custom", "sparse") else kind
        return self.sampling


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
            source = entry_source(it)
            sampling = it.get("sampling")
            entries.append(DatabaseEntry(
                name=str(it["name"]), material_class=str(it.get("class", "")),
                index=int(it.get("index", i)), split=str(it["split"]),
                path=folder / str(it["file"]),
                max_texels=None if limit is None else int(limit), source=str(source),
                sampling=None if sampling is None else str(sampling)))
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


def select_entries(entries: list[DatabaseEntry], sources=None, classes=None, samplings=None,
                   where: str = "database.json") -> list[DatabaseEntry]:
    """The entries of the given ``sources``, ``classes`` and ``samplings`` (each None:
    all). A sampling matches by name (``sparse300``) or kind (``sparse``, see
    `unibtf.sampling.sampling_kind`). Unknown sources are an error; a selection that
    leaves no ``train`` material is an error naming what the database holds."""
    sources = None if sources is None else [str(x) for x in sources]
    classes = None if classes is None else [str(x) for x in classes]
    samplings = None if samplings is None else [str(x) for x in samplings]
    for name, values in (("sources", sources), ("classes", classes), ("samplings", samplings)):
        if values is not None and not values:
            raise UnibtfError(f"{where}: an empty {name} selection selects nothing; "
                              f"leave it out to take all")
    if sources is not None:
        bad = sorted(set(sources) - set(SOURCES))
        if bad:
            raise UnibtfError(f"{where}: unknown source(s) {', '.join(bad)}; choose from "
                              f"{', '.join(SOURCES)}")
    out = []
    for e in entries:
        if sources is not None and e.source not in sources:
            continue
        if classes is not None and e.material_class not in classes:
            continue
        if samplings is not None:
            name = e.sampling_name()
            if name not in samplings and sampling_kind(name) not in samplings:
                continue
        out.append(e)
    if not any(e.split == "train" for e in out):
        def held(attr):
            return ", ".join(sorted({str(getattr(e, attr)) for e in entries})) or "none"

        asked = "; ".join(f"{n} {' '.join(v)}" for n, v in (
            ("sources", sources), ("classes", classes), ("samplings", samplings))
            if v is not None) or "everything"
        samp = ", ".join(sorted({e.sampling_name() for e in entries})) if samplings else None
        raise UnibtfError(f"{where}: the selection ({asked}) leaves no 'train' material; the "
                          f"database holds sources {held('source')}, classes "
                          f"{held('material_class')}" + (f", samplings {samp}" if samp else ""))
    return out


def selection_summary(entries: list[DatabaseEntry]) -> dict:
    """Counts of the selected train materials per source, class and sampling."""
    train = [e for e in entries if e.split == "train"]

    def counts(values):
        out: dict[str, int] = {}
        for v in values:
            out[v] = out.get(v, 0) + 1
        return dict(sorted(out.items()))

    return {"train_materials": len(train),
            "validation_materials": sum(e.split == "validation" for e in entries),
            "sources_held": counts(e.source for e in train),
            "classes_held": counts(e.material_class for e in train),
            "samplings_held": counts(e.sampling or "unrecorded" for e in train)}


class _MemoryStore:
    """Where `MaterialSet.from_btfs` puts the groups' values by default: torch tensors."""

    def __init__(self):
        self.tensors: list[torch.Tensor] = []

    def allocate(self, shape, dtype) -> int:
        self.tensors.append(torch.empty(tuple(shape), dtype=dtype))
        return len(self.tensors) - 1

    def write(self, g: int, first: int, values: torch.Tensor) -> None:
        self.tensors[g][first:first + values.shape[0]] = values

    def read(self, g: int, start: int, stop: int) -> torch.Tensor:
        return self.tensors[g][start:stop]

    def chunk_texels(self, n: int) -> int:
        return max(1, (16 << 20) // (n * 3))  # about 64 MB of float32 a chunk


def values_bytes(btfs, max_texels=None) -> int:
    """Bytes the preprocessed values of ``btfs`` take in memory (and in a stream cache):
    float32, or float16 above `MEMORY_FLOAT32_LIMIT` of float32 values."""
    limits = [None] * len(btfs) if max_texels is None else list(max_texels)
    total = sum(min(b.height * b.width, lim if lim is not None else b.height * b.width)
                * len(b.sampling) * 3 * 4 for b, lim in zip(btfs, limits))
    return total // 2 if total > MEMORY_FLOAT32_LIMIT else total


@dataclass
class SamplingGroup:
    """Materials that share one sampling: their texels stacked in one tensor.

    ``values`` is kept contiguous (a non-contiguous tensor is copied once, here): the
    training step gathers from its flat view (`unibtf.train.loop.step_inputs`)."""

    sampling: Sampling
    values: torch.Tensor  # [T, n, 3] preprocessed (float32 or float16), contiguous; or
    # a `unibtf.train.stream.DiskValues` where the set streams from disk
    inputs: torch.Tensor  # [n, 4] stereographic (s(light), s(view)), float32
    offsets: list[int] = field(default_factory=list)  # first row of each material
    counts: list[int] = field(default_factory=list)  # texels of each material

    def __post_init__(self):
        self.values = self.values.contiguous()

    @property
    def n(self) -> int:
        """n, the group's number of pairs."""
        return self.values.shape[1]

    def to(self, device) -> "SamplingGroup":
        """This group with its tensors on ``device``."""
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
        """This set with its groups on ``device``."""
        return MaterialSet(self.names, self.classes, self.group_of, self.row_of,
                           [g.to(device) for g in self.groups])

    @classmethod
    def from_btfs(cls, btfs, preprocessing: LogStandardize | None, names=None, classes=None,
                  progress: str | None = None, max_texels=None, store=None,
                  fill: bool = True) -> tuple["MaterialSet", LogStandardize]:
        """Stack BTFs (lazy ones are read once, one at a time) into sampling groups of
        preprocessed values; memory holds the result plus one material.

        ``max_texels`` (one int or None per BTF, or None for all) caps the texels read
        from a BTF: a fixed random subset (seeded by the material's name, so every run
        reads the same texels), read through `Btf.texels` in small chunks, so a large
        referenced file is never decoded whole.

        With ``preprocessing=None`` the `LogStandardize` statistics are fitted on the
        way (the same sums as `LogStandardize.fit`, per material in float32) and the stored values
        are transformed in place afterwards. Returns (set, preprocessing).

        ``store`` receives the values (default: torch tensors in memory; a stream
        cache's store writes them to disk by the same code, so both hold the same
        numbers; its groups' ``values`` are then set by the caller). ``fill=False`` lays
        out the groups only (a reused stream cache; ``preprocessing`` required)."""
        btfs = list(btfs)
        names = list(names or [b.name for b in btfs])
        limits = [None] * len(btfs) if max_texels is None else list(max_texels)
        subsets = [_texel_subset(b, lim, name) for b, lim, name in zip(btfs, limits, names)]
        sizes = [b.height * b.width if sub is None else len(sub)
                 for b, sub in zip(btfs, subsets)]
        total = sum(t * len(b.sampling) * 3 * 4 for b, t in zip(btfs, sizes))
        dtype = torch.float16 if total > MEMORY_FLOAT32_LIMIT else torch.float32
        groups, group_of, row_of = _group_layout(btfs, sizes)  # then one allocation each
        memory = store is None
        store = _MemoryStore() if memory else store
        if not fill:
            if preprocessing is None:
                raise UnibtfError("a material set laid out without values needs its "
                                  "preprocessing statistics")
            classes = list(classes or [b.material_class for b in btfs])
            return cls(names, classes, group_of, row_of, groups), preprocessing
        for g in groups:
            store.allocate((sum(g.counts), len(g.sampling), 3), dtype)
        it = range(len(btfs))
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc=progress, unit="material", leave=False)
        eps = DEFAULT_EPS
        count, s1, s2 = 0, 0.0, 0.0
        for i in it:
            b = btfs[i]
            g = groups[group_of[i]]
            first = g.offsets[row_of[i]]
            where = f"material {names[i]!r} ({_where(b)})"
            clamped = 0
            # block by block (`_value_blocks`: ~4 MB of float32 each), so that loading
            # holds a few blocks beyond the stored values, however large the material
            for start, block in _value_blocks(b, subsets[i]):
                x = torch.from_numpy(np.ascontiguousarray(block)).float()  # -> float32
                # NaN / Inf refused naming the material; a factorised file's reconstruction
                # can dip below 0 (log(x + eps) would be NaN): clamped, as the encoder does
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    y = check_values(x, where, clamp_negative=True)
                if caught:
                    clamped += int((x < 0).sum())
                if preprocessing is None:  # log(x + eps) now, statistics on the way
                    lx = torch.log(y + eps)
                    count += lx.numel()
                    s1 += float(lx.sum())  # torch's cascade sum: ~1e-7 relative in float32
                    s2 += float(lx.square().sum())
                    store.write(group_of[i], first + start, lx.to(dtype))
                else:
                    store.write(group_of[i], first + start, preprocessing.forward(y).to(dtype))
            if clamped:
                warnings.warn(f"{where}: clamped {clamped} negative measurements to 0",
                              stacklevel=2)
        if preprocessing is None:
            if count == 0:
                raise UnibtfError("cannot fit preprocessing statistics on no values")
            mu = s1 / count
            preprocessing = LogStandardize(eps=eps, mu=mu,
                                           sigma=math.sqrt(max(s2 / count - mu * mu, 1e-12)))
            _standardise_in_place(store, groups, mu, preprocessing.sigma, dtype)
        if memory:
            for gi, g in enumerate(groups):
                g.values = store.tensors[gi]
        classes = list(classes or [b.material_class for b in btfs])
        return cls(names, classes, group_of, row_of, groups), preprocessing


def _group_layout(btfs: list, sizes: list[int]) -> tuple[list[SamplingGroup], list[int],
                                                         list[int]]:
    """Group the BTFs by sampling: the groups (their offsets and counts set, no values
    yet), each BTF's group and its row in it."""
    by_fp: dict[str, int] = {}
    groups: list[SamplingGroup] = []
    group_of, row_of = [], []
    for b, size in zip(btfs, sizes):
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
    return groups, group_of, row_of


def _standardise_in_place(store, groups: list[SamplingGroup], mu: float, sigma: float,
                          dtype: torch.dtype) -> None:
    """Turn the stored log values of every group into ``(log - mu) / sigma``, in chunks."""
    for gi, g in enumerate(groups):
        rows = sum(g.counts)
        step = store.chunk_texels(len(g.sampling))
        for s in range(0, rows, step):
            chunk = store.read(gi, s, s + step)
            store.write(gi, s, ((chunk.float() - mu) / sigma).to(dtype))


class _MaterialFile:
    """A material file's layout (size, name, class, sampling), read once and closed; its
    values are read by opening it again (`_stored_values`). A database of thousands of
    materials thus holds no open file (each costs ~1-3 MB of HDF5 caches once read) and
    one `Sampling` per distinct sampling (``samplings``: fingerprint -> shared object)."""

    def __init__(self, path: Path, samplings: dict):
        from ..formats import open as open_btf

        self.path = path
        with open_btf(path) as b:  # any reader's format
            self.height, self.width = b.height, b.width
            self.name, self.material_class = b.name, b.material_class
            self.sampling = samplings.setdefault(b.sampling.fingerprint(), b.sampling)

    def close(self) -> None:
        pass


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


_BLOCK_BYTES = 4 << 20
"""Float32 bytes of one block of a material's values as `MaterialSet.from_btfs` loads it."""


def _value_blocks(btf, flat: np.ndarray | None = None):
    """Yield (first texel, values [t, n, 3]) of ``btf`` in blocks of about 4 MB of float32
    (`_BLOCK_BYTES`), in texel order: all texels, or those at flat indices ``flat``.

    A container is read block by block in its own dtype (torch converts float16 faster
    than numpy); the texel subset of a referenced file through `Btf.texels` in reads of
    about 16 MB; any other file whole (its reader's `to_array`, as before). A layout-only
    `_MaterialFile` is opened for the reading and closed after it."""
    from ..formats.container import ContainerBtf

    if isinstance(btf, _MaterialFile):
        from ..formats import open as open_btf

        with open_btf(btf.path) as b:
            yield from _value_blocks(b, flat)
        return
    n = len(btf.sampling)
    block = max(1, _BLOCK_BYTES // (n * 3 * 4))
    if flat is not None:
        read = block * max(1, (16 << 20) // (n * 3 * 4) // block)
        for s in range(0, len(flat), read):
            f = flat[s:s + read]
            values = btf.texels(f // btf.width, f % btf.width)
            for b0 in range(0, len(f), block):
                yield s + b0, values[b0:b0 + block]
        return
    total = btf.height * btf.width
    if isinstance(btf, ContainerBtf):
        ds = btf._values
        for s in range(0, total, block):
            try:
                values = ds[s:min(total, s + block)]
            except (OSError, RuntimeError, ValueError, KeyError) as e:
                from ..errors import BtfFormatError

                raise BtfFormatError(btf.path, f"cannot read /values ({type(e).__name__}: "
                                               f"{e})") from None
            yield s, values
        return
    values = btf.to_array(max_bytes=1 << 40).reshape(-1, n, 3)
    for s in range(0, total, block):
        yield s, values[s:s + block]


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


def check_sampling_mix(mix, kinds_present: set[str], where: str) -> None:
    """Refuse a ``sampling_mix`` that names a kind the training set lacks, or leaves out a
    kind it holds (give it weight 0 to skip it)."""
    named = [k for k, _ in mix]
    missing = sorted(set(named) - set(kinds_present))
    if missing:
        raise UnibtfError(f"{where}: sampling_mix names {', '.join(missing)}, which no "
                          f"selected train material has (they have "
                          f"{', '.join(sorted(kinds_present))})")
    unnamed = sorted(set(kinds_present) - set(named))
    if unnamed:
        raise UnibtfError(f"{where}: the train materials include sampling kind(s) "
                          f"{', '.join(unnamed)} that sampling_mix does not weigh; give "
                          f"them a weight (0 leaves them out) or select samplings")
    if not any(w > 0 for k, w in mix if k in kinds_present):
        raise UnibtfError(f"{where}: sampling_mix gives every present kind weight 0")


def mix_counts(weights: dict[str, float], total: int) -> dict[str, int]:
    """``total`` batches shared by ``weights`` (largest remainders; ties by name)."""
    wsum = sum(weights.values())
    exact = {k: total * w / wsum for k, w in weights.items()}
    counts = {k: int(math.floor(v)) for k, v in exact.items()}
    left = total - sum(counts.values())
    for k in sorted(exact, key=lambda k: (-(exact[k] - counts[k]), k))[:left]:
        counts[k] += 1
    return counts


def _memory_sets(train_e, val_e, train_btfs, val_btfs, preprocessing, progress):
    """(train, validation or None, preprocessing) held in memory."""
    train, preprocessing = MaterialSet.from_btfs(
        train_btfs, preprocessing, [e.name for e in train_e],
        [e.material_class for e in train_e], progress="load train" if progress else None,
        max_texels=[e.max_texels for e in train_e])
    validation = None
    if val_e:
        validation, _ = MaterialSet.from_btfs(
            val_btfs, preprocessing, [e.name for e in val_e],
            [e.material_class for e in val_e],
            progress="load validation" if progress else None,
            max_texels=[e.max_texels for e in val_e])
    return train, validation, preprocessing


def _streamed_sets(train_e, val_e, train_btfs, val_btfs, preprocessing, cache_dir: Path,
                   recipe: TrainRecipe, progress):
    """(train, validation, preprocessing, stream info) with values in a stream cache under
    ``cache_dir``: reused when it holds these files (and ``preprocessing``, if given),
    written otherwise by the in-memory path's own code."""
    from .stream import CACHE_NAME, StreamCache, file_identity

    world = int(os.environ.get("WORLD_SIZE", "1"))
    name = CACHE_NAME if world <= 1 else \
        CACHE_NAME.replace(".h5", f".rank{int(os.environ.get('RANK', '0'))}.h5")

    def ident(es):
        return [[e.name, file_identity(e.path), e.max_texels] for e in es]

    cache = StreamCache(cache_dir / name, {"train": ident(train_e), "validation": ident(val_e)},
                        chunk_bytes=_chunk_budget(recipe))
    args = dict(names=[e.name for e in train_e], classes=[e.material_class for e in train_e],
                max_texels=[e.max_texels for e in train_e])
    vargs = dict(names=[e.name for e in val_e], classes=[e.material_class for e in val_e],
                 max_texels=[e.max_texels for e in val_e])
    stored = cache.existing()
    if stored is not None and preprocessing is not None \
            and stored["preprocessing"] != preprocessing.to_dict():
        stored = None  # other statistics (another parent model): rebuilt
    if stored is not None:
        pre = LogStandardize.from_dict(stored["preprocessing"], str(cache.path))
        train, _ = MaterialSet.from_btfs(train_btfs, pre, fill=False, **args)
        validation = MaterialSet.from_btfs(val_btfs, pre, fill=False, **vargs)[0] \
            if val_e else None
    else:
        try:
            train, pre = MaterialSet.from_btfs(
                train_btfs, preprocessing, progress="cache train" if progress else None,
                store=cache.store("train"), **args)
            validation = None
            if val_e:
                validation, _ = MaterialSet.from_btfs(
                    val_btfs, pre, progress="cache validation" if progress else None,
                    store=cache.store("validation"), **vargs)
            cache.commit({"preprocessing": pre.to_dict()})
        except BaseException:
            cache.abort()
            raise
    for split, mset in (("train", train), ("validation", validation)):
        if mset is None:
            continue
        disk = cache.values(split)
        if len(disk) != len(mset.groups) or any(
                d.shape != (sum(g.counts), len(g.sampling), 3) for d, g in zip(disk, mset.groups)):
            raise UnibtfError(f"{cache.path}: the stream cache's {split} values do not match "
                              f"the database's layout; delete it to rebuild")
        for d, g in zip(disk, mset.groups):
            g.values = d
    info = {"cache": str(cache.path), "reused": stored is not None,
            "chunk_bytes": cache.chunk_bytes}
    return train, validation, pre, info


def _add_loader_counts(done: dict, loader) -> dict:
    """``done`` plus a `BatchPrefetcher`'s steps read and waits."""
    return {"steps_read": done["steps_read"] + loader.steps,
            "first_wait_s": done["first_wait_s"] + loader.first_wait_seconds,
            "steady_wait_s": done["steady_wait_s"] + loader.wait_seconds,
            "steady_waits": done["steady_waits"] + loader.waits}


def _chunk_budget(recipe: TrainRecipe) -> int:
    """Bytes the cache build's standardisation chunks may use: a quarter of the cap."""
    limit = recipe.memory_limit_gb
    return int(64 << 20 if limit is None else max(1 << 20, min(64 << 20, limit * 1e9 / 4)))


class TrainingSet:
    """The training materials plus the recipe's deterministic sampling of batches."""

    def __init__(self, train: MaterialSet, preprocessing: LogStandardize, recipe: TrainRecipe,
                 seed: int = 0, validation: MaterialSet | None = None,
                 database: str | None = None, selection: dict | None = None,
                 stream: dict | None = None):
        if len(train) == 0:
            raise UnibtfError("no training materials")
        self.train = train
        self.validation = validation
        self.preprocessing = preprocessing
        self.recipe = recipe
        self.seed = int(seed)
        self.database = database
        self.selection = selection
        """What the set was selected on and what it holds (`selection_summary`)."""
        self.stream = stream
        """Where the set streams from ({"cache", "bytes", "reused", ...}); None: in memory."""
        self._plans: dict[int, list[tuple[int, torch.Tensor]]] = {}
        self._prefetcher = None
        self._stream_done = {"steps_read": 0, "first_wait_s": 0.0, "steady_wait_s": 0.0,
                             "steady_waits": 0}
        self._tempdir = None  # a temporary stream cache folder (removed with the last set)
        if recipe.sampling_mix is not None:
            check_sampling_mix(recipe.sampling_mix,
                               {sampling_kind(g.sampling) for g in train.groups},
                               "the training set")

    # ------------------------------------------------------------ construction
    @classmethod
    def from_database(cls, folder: str | os.PathLike, recipe: TrainRecipe, seed: int = 0,
                      progress: bool = False, preprocessing: LogStandardize | None = None,
                      sources=None, classes=None, samplings=None,
                      cache_dir: str | os.PathLike | None = None) -> "TrainingSet":
        """Load ``folder``'s train (and validation) materials; fit the statistics on train
        (unless ``preprocessing`` is given, e.g. from a checkpoint). Each file is read once.

        ``sources`` / ``classes`` / ``samplings`` select entries (`select_entries`; the
        validation split is selected alike). When the preprocessed values exceed the
        recipe's ``memory_limit_gb`` they are written to ``cache_dir/stream_cache.h5``
        (a temporary folder when None; reused when it already holds the same files)
        and every batch is read from there (`unibtf.train.stream`)."""
        where = str(Path(folder) / "database.json")
        entries = read_database(folder)
        if not any(e.split == "train" for e in entries):
            raise UnibtfError(f"{where}: no 'train' materials")
        entries = select_entries(entries, sources, classes, samplings, where)
        cap = recipe.max_texels_per_material
        if cap is not None:  # the recipe's cap where an entry sets none of its own
            entries = [replace(e, max_texels=int(cap)) if e.max_texels is None else e
                       for e in entries]
        train_e = [e for e in entries if e.split == "train"]
        val_e = [e for e in entries if e.split == "validation"]
        if recipe.sampling_mix is not None:  # before any value is read
            check_sampling_mix(recipe.sampling_mix,
                               {sampling_kind(e.sampling_name()) for e in train_e}, where)
        selection = {"sources": None if sources is None else list(sources),
                     "classes": None if classes is None else list(classes),
                     "samplings": None if samplings is None else list(samplings),
                     **selection_summary(entries)}

        samplings_seen: dict[str, Sampling] = {}

        def open_all(es):
            out = []
            for e in es:
                if not e.path.exists():
                    raise UnibtfError(f"{e.path}: material {e.name!r} listed in "
                                      f"database.json is missing")
                out.append(_MaterialFile(e.path, samplings_seen))  # layout only, closed
            return out

        train_btfs = open_all(train_e)
        val_btfs = open_all(val_e)
        tempdir = None
        try:
            total = values_bytes(train_btfs, [e.max_texels for e in train_e]) + \
                values_bytes(val_btfs, [e.max_texels for e in val_e])
            limit = recipe.memory_limit_gb
            if limit is not None and total > limit * 1e9:
                if cache_dir is None:  # removed when the last set using it is gone
                    import tempfile

                    tempdir = tempfile.TemporaryDirectory(prefix="unibtf-stream-")
                    cache_dir = tempdir.name
                train, validation, preprocessing, stream = _streamed_sets(
                    train_e, val_e, train_btfs, val_btfs, preprocessing, Path(cache_dir),
                    recipe, progress)
                stream["bytes"] = total
            else:
                train, validation, preprocessing, stream = *_memory_sets(
                    train_e, val_e, train_btfs, val_btfs, preprocessing, progress), None
        finally:
            for b in train_btfs + val_btfs:
                b.close()
        out = cls(train, preprocessing, recipe, seed, validation, str(Path(folder)),
                  selection, stream)
        out._tempdir = tempdir
        return out

    def to(self, device) -> "TrainingSet":
        """This training set with its tensors on ``device``."""
        out = TrainingSet(self.train.to(device), self.preprocessing, self.recipe, self.seed,
                          None if self.validation is None else self.validation.to(device),
                          self.database, self.selection, self.stream)
        out._tempdir = self._tempdir  # a temporary cache lives while either set does
        return out

    # ------------------------------------------------------------------ epochs
    def epoch_plan(self, epoch: int) -> list[tuple[int, torch.Tensor]]:
        """The batches of ``epoch``: a list of (group, rows [B]) from ``texels_per_material``
        fresh texels of every training material, shuffled within each sampling group,
        batches of all groups interleaved at random. Depends only on (seed, epoch).

        With the recipe's ``sampling_mix`` the epoch has as many batches as without it,
        shared among sampling kinds by their weights (`_mixed_plan`)."""
        if epoch in self._plans:
            return self._plans[epoch]
        plan = self.compute_plan(epoch)
        self._plans = {epoch: plan}  # keep only the current epoch
        return plan

    def compute_plan(self, epoch: int) -> list[tuple[int, torch.Tensor]]:
        """`epoch_plan` computed afresh (no cache: the stream's loader thread calls it)."""
        g = step_generator(self.seed, epoch, stream=1)
        if self.recipe.sampling_mix is not None:
            return self._mixed_plan(g)
        return self._draw_batches(list(range(len(self.train))), g)

    def _draw_batches(self, materials: list[int], g: torch.Generator
                      ) -> list[tuple[int, torch.Tensor]]:
        """One round of ``texels_per_material`` fresh texels of each of ``materials``,
        shuffled within each group and cut into batches, in random order."""
        r = self.recipe
        per_group: dict[int, list[torch.Tensor]] = {}
        for i in materials:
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
        return [batches[j] for j in torch.randperm(len(batches), generator=g).tolist()]

    def _mixed_plan(self, g: torch.Generator) -> list[tuple[int, torch.Tensor]]:
        """The epoch's batches shared among sampling kinds by ``sampling_mix``: as many
        batches in all as the unmixed epoch has; kind k gets round(w_k / sum w x that)
        (largest remainders), drawn as rounds of fresh texels from the kind's materials
        (as many rounds as it needs, the last one cut short), all interleaved at random."""
        r = self.recipe
        kind_of_group = [sampling_kind(grp.sampling) for grp in self.train.groups]
        by_kind: dict[str, list[int]] = {}
        for i in range(len(self.train)):
            by_kind.setdefault(kind_of_group[self.train.group_of[i]], []).append(i)
        per_group_rows: dict[int, int] = {}
        for i in range(len(self.train)):
            gi = self.train.group_of[i]
            per_group_rows[gi] = per_group_rows.get(gi, 0) + r.texels_per_material
        total = sum(-(-rows // r.batch_size) for rows in per_group_rows.values())
        counts = mix_counts(dict(r.sampling_mix), total)
        batches: list[tuple[int, torch.Tensor]] = []
        for kind in sorted(counts):
            want = counts[kind]
            mine: list[tuple[int, torch.Tensor]] = []
            while len(mine) < want:
                mine += self._draw_batches(by_kind[kind], g)
            batches += mine[:want]
        order = torch.randperm(len(batches), generator=g).tolist()
        return [batches[j] for j in order]

    def steps_per_epoch(self) -> int:
        """The number of batches in an epoch."""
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

    # ---------------------------------------------------------------- streaming
    def batch_values(self, step: int, batch: Batch) -> tuple[SamplingGroup, Batch]:
        """The group and batch `unibtf.train.loop.step_inputs` gathers from for ``step``:
        in memory, the batch's own group and the batch unchanged; streaming, a group of
        just the batch's rows (read ahead by the background loader) and the batch with
        its rows renumbered 0..B-1 -- the same values either way."""
        group = self.train.groups[batch.group]
        from .stream import DiskValues

        if not isinstance(group.values, DiskValues):
            return group, batch
        if self._prefetcher is None or self._prefetcher.next_step != step:
            self.close()
            self._prefetcher = self._start_prefetch(step)
        rows, values = self._prefetcher.get(step)
        if not torch.equal(rows, batch.rows):
            raise RuntimeError(f"step {step}: the loader read other rows than the batch's")
        local = SamplingGroup(group.sampling, values.to(group.inputs.device), group.inputs)
        return local, Batch(batch.group, torch.arange(len(batch)), batch.encoder_pairs,
                            batch.mask, batch.loss_pairs, batch.channels)

    def prefetch_depth(self) -> int:
        """Batches the loader holds ready: a quarter of the RAM cap over the largest
        batch's bytes (the queue and the batch in flight count against the cap), 2..8."""
        biggest = max(self.recipe.batch_size * g.n * 3 * g.values.dtype.itemsize
                      for g in self.train.groups)
        limit = self.recipe.memory_limit_gb
        if limit is None:
            return 4
        return int(max(2, min(8, limit * 1e9 / 4 // biggest - 2)))

    def _start_prefetch(self, step: int):
        from .stream import BatchPrefetcher

        return BatchPrefetcher(self.compute_plan, [g.values for g in self.train.groups],
                               self.steps_per_epoch(), step, self.prefetch_depth())

    def stream_stats(self) -> dict | None:
        """The stream's figures so far (cache, bytes, queue depth, waits); None in memory."""
        if self.stream is None:
            return None
        done = dict(self._stream_done)
        p = self._prefetcher
        if p is not None:
            done = _add_loader_counts(done, p)
        return {**self.stream, "queue_depth": self.prefetch_depth(),
                **{k: round(v, 4) if isinstance(v, float) else v for k, v in done.items()}}

    def close(self) -> None:
        """Stop the background loader (a later `batch_values` starts a new one); its
        counts stay in `stream_stats`."""
        if self._prefetcher is not None:
            self._prefetcher.close()
            self._stream_done = _add_loader_counts(self._stream_done, self._prefetcher)
            self._prefetcher = None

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

