"""Seeded texels of a database split at one common sampling, held in memory.

The closed-form starts and fits of the universal basis need every material's ABRDFs at
one pair set: the universal PCA (`unibtf.train.pca_init`) and the span training with its
head refit (`unibtf.train.span`). `sample_texels` reads them: ``texels_per_material``
seeded random texels (``numpy.random.default_rng([seed, i])`` for the i-th material, the
same draw in both) of every material of a split with one sampling label (default: the
split's most common) and, where asked, one source, refusing materials whose pairs differ.
`split_pools` lists a split's (sampling, source) pools, the unit span training takes
turns over; `concat_samples` joins samples of one pair set (the head refit pools them).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from ..errors import UnibtfError
from ..sampling import Sampling

__all__ = ["TexelSample", "concat_samples", "sample_texels", "samplings_by_count",
           "split_pools", "split_samplings"]

_SPLIT_WORDS = {"train": "training", "validation": "validation"}


@dataclass
class TexelSample:
    """Seeded texels of a database's materials at one common sampling."""

    values: np.ndarray
    """[T, n, 3] float32 linear values (clipped at 0)."""
    owner: np.ndarray
    """[T] the material (index into ``paths``) of each row; rows grouped by material."""
    sampling: Sampling
    """The pairs every row is measured at."""
    paths: list[str]
    """The materials' files."""
    sampling_name: str | None
    """The entries' sampling label (None where the database does not name one)."""
    source: str | None = None
    """The entries' source where the sample was drawn from one (None: every source)."""

    @property
    def label(self) -> str:
        """The pool's name: the sampling label, with "/source" where one source was drawn."""
        name = str(self.sampling_name)
        return name if self.source is None else f"{name}/{self.source}"

    @property
    def starts(self) -> np.ndarray:
        """First row of each material."""
        return np.flatnonzero(np.r_[True, self.owner[1:] != self.owner[:-1]])

    def slices(self) -> list[tuple[int, int]]:
        """(first row, end row) of each material, in ``paths`` order."""
        bounds = np.r_[self.starts, len(self.owner)]
        return [(int(s), int(e)) for s, e in zip(bounds[:-1], bounds[1:])]


def samplings_by_count(entries) -> list:
    """The sampling labels of database ``entries``, the most common first (ties: the first
    seen first): the first is `sample_texels`' default."""
    counts = collections.Counter(e.get("sampling") for e in entries)
    return [name for name, _ in counts.most_common()]


def split_samplings(database, split: str) -> list:
    """`samplings_by_count` of ``database``'s ``split`` materials."""
    from ..synth import load_database

    return samplings_by_count(e for e in load_database(database) if e.get("split") == split)


def split_pools(database, split: str, samplings: list | None = None,
                by_source: bool = True) -> list[tuple]:
    """(sampling, source) pools of ``database``'s ``split``: each of ``samplings``
    (default `split_samplings`, in that order) once with source None, or, with
    ``by_source``, once per source where the split holds that sampling from several
    sources (the most common first; source None where it holds one)."""
    from ..synth import load_database
    from ..synth.database import entry_source

    entries = [e for e in load_database(database) if e.get("split") == split]
    pools: list[tuple] = []
    for name in samplings if samplings is not None else samplings_by_count(entries):
        sources = collections.Counter(entry_source(e) for e in entries
                                      if e.get("sampling") == name).most_common()
        if by_source and len(sources) > 1:
            pools.extend((name, source) for source, _ in sources)
        else:
            pools.append((name, None))
    return pools


def _same_pairs(a: Sampling, b: Sampling) -> bool:
    """Whether two samplings hold the same pairs, in order, to float tolerance (renders of
    one sampling by different sources parse their directions differently)."""
    return len(a) == len(b) and np.allclose(a.light, b.light) and np.allclose(a.view, b.view)


def concat_samples(samples: list[TexelSample]) -> TexelSample:
    """``samples`` (one pair set) as one: rows in order, owners renumbered."""
    first = samples[0]
    if len(samples) == 1:
        return first
    for other in samples[1:]:
        if not _same_pairs(other.sampling, first.sampling):
            raise UnibtfError(f"{other.paths[0]}: its pairs differ from {first.paths[0]}'s; "
                              f"the pooled texels need one pair set")
    offsets = np.cumsum([0] + [len(s.paths) for s in samples[:-1]])
    return TexelSample(np.concatenate([s.values for s in samples]),
                       np.concatenate([s.owner + o for s, o in zip(samples, offsets)]),
                       first.sampling, [p for s in samples for p in s.paths],
                       first.sampling_name)


def sample_texels(database, split: str, texels_per_material: int, seed: int = 0,
                  sampling: str | None = None, source: str | None = None) -> TexelSample:
    """The module docstring's texels of ``database``'s ``split`` materials with
    ``sampling`` (default: the split's most common one) and, unless None, ``source``."""
    from ..formats import open as open_btf
    from ..synth import load_database
    from ..synth.database import entry_source

    word = _SPLIT_WORDS.get(split, split)
    entries = [e for e in load_database(database) if e.get("split") == split]
    if not entries:
        raise UnibtfError(f"{database}: the database lists no {word} materials")
    chosen = sampling or samplings_by_count(entries)[0]
    chosen_entries = [e for e in entries if e.get("sampling") == chosen
                      and (source is None or entry_source(e) == source)]
    if not chosen_entries:
        counts = collections.Counter(e.get("sampling") if source is None else
                                     f"{e.get('sampling')}/{entry_source(e)}" for e in entries)
        what = repr(chosen) if source is None else f"{chosen!r} from source {source!r}"
        raise UnibtfError(f"{database}: no {word} material has sampling {what} "
                          f"(it has {dict(counts)})")
    entries = chosen_entries
    pairs, btfs, picks = None, [], []  # first pass, headers only: pairs and texels drawn
    for i, e in enumerate(entries):
        btf = open_btf(e["path"])  # kept for the second pass: a UTIA folder opens in ~1 s
        if pairs is None:
            pairs = btf.sampling
        elif not _same_pairs(btf.sampling, pairs):
            raise UnibtfError(f"{e['path']}: its pairs differ from the other {chosen!r} "
                              f"materials'; the fit needs one pair set")
        total = btf.height * btf.width
        rng = np.random.default_rng([seed, i])
        picks.append(np.sort(rng.choice(total, min(texels_per_material, total), replace=False)))
        btfs.append(btf)
    assert pairs is not None  # entries is not empty
    counts = [len(flat) for flat in picks]
    values = np.empty((sum(counts), len(pairs), 3), np.float32)  # filled in place: one copy
    row = 0
    for i, flat in enumerate(picks):
        block = values[row:row + len(flat)]
        block[...] = btfs[i].read_flat(flat)
        btfs[i] = None  # each reader freed once read
        np.clip(block, 0.0, None, out=block)
        row += len(flat)
    owner = np.repeat(np.arange(len(entries)), counts)
    return TexelSample(values, owner, pairs,
                       [str(e["path"]) for e in entries], chosen, source)
