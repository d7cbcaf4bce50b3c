"""describe_file: what any file unibtf reads holds, for ``unibtf info``.

BTF files and folders go to the format readers (`unibtf.formats.describe`); saved
universal codecs (NAME.safetensors + NAME.json), latent maps (.exr, .npy,
.safetensors written by `unibtf.latent_io`) and training databases (a folder with a
database.json: materials by class, source and sampling, texels, bytes) are described
here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import BtfFormatError, UnibtfError

__all__ = ["describe_file", "describe_database"]

def _bytes_on_disk(path: Path) -> int:
    if path.is_dir():
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size if path.is_file() else 0


def _pairs(entry: dict) -> int | None:
    """Pairs per texel of a database entry: recorded, or implied by its sampling's name."""
    from .sampling import named_pairs

    return int(entry["pairs"]) if "pairs" in entry else named_pairs(entry.get("sampling", ""))


def describe_database(folder: str | os.PathLike) -> dict:
    """A summary of a training database folder: materials by class (train /
    validation), by source and by sampling, texel grids, stored values and bytes on disk
    (a referenced file counts at its own size)."""
    from collections import Counter

    from .synth.database import entry_source

    folder = Path(folder)
    index = folder / "database.json"
    try:
        rows = json.loads(index.read_text())
        rows = rows.get("materials", rows) if isinstance(rows, dict) else rows
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise ValueError("expected a list of materials")
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UnibtfError(f"{index}: not a database index ({e})") from None
    by_class: dict[str, Counter] = {}
    sources: Counter = Counter()
    samplings: Counter = Counter()
    grids: Counter = Counter()
    total_bytes, values, missing = 0, 0, []
    for r in rows:
        c = str(r.get("class", "?"))
        by_class.setdefault(c, Counter())[str(r.get("split", "?"))] += 1
        sources[entry_source(r)] += 1
        samplings[str(r.get("sampling", f"{r.get('pairs', '?')} pairs"))] += 1
        h = r.get("height", r.get("texels"))
        w = r.get("width", r.get("texels"))
        grids[f"{h} x {w}"] += 1
        path = Path(str(r.get("file", "")))
        path = path if path.is_absolute() else folder / path
        if not path.exists():
            missing.append(str(r.get("name")))
        total_bytes += _bytes_on_disk(path)
        n = _pairs(r)
        if n is not None and isinstance(h, int) and isinstance(w, int):
            values += h * w * n * 3
    classes = {c: f"{sum(k.values())} ({k.get('train', 0)} train, "
                  f"{k.get('validation', 0)} validation)" for c, k in sorted(by_class.items())}
    info = {"path": os.fspath(folder), "format": "unibtf training database",
            "materials": len(rows), "classes": classes,
            "sources": dict(sorted(sources.items())),
            "samplings": dict(sorted(samplings.items())),
            "texel grids": dict(sorted(grids.items())),
            "values": f"{values:,} RGB values ({values * 2 / 2**30:.2f} GiB as float16)",
            "bytes on disk": f"{total_bytes:,} ({total_bytes / 2**30:.2f} GiB)"}
    if missing:
        info["missing"] = f"{len(missing)} listed material(s) missing, e.g. {missing[0]}"
    return info


def _codec_record(path: Path) -> dict | None:
    js = path if path.suffix == ".json" else path.with_suffix(".json")
    if path.suffix not in (".json", ".safetensors") or not js.is_file():
        return None
    try:
        record = json.loads(js.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return record if record.get("format") == "unibtf-codec" else None


def describe_file(path: str | os.PathLike) -> dict:
    """Facts about a BTF, a saved codec or a latent-map file; an error naming the file
    when it is none of these."""
    from .formats import describe

    p = Path(path)
    if p.is_dir() and (p / "database.json").is_file():
        return describe_database(p)
    record = _codec_record(p)
    if record is not None:
        t = record.get("training", {})
        return {"path": os.fspath(p), "format": "unibtf codec (safetensors + json)",
                "config": record.get("config", {}),
                "preprocessing": record.get("preprocessing", {}),
                "training": {k: t[k] for k in ("recipe", "steps", "epochs", "train_seconds",
                                               "final_validation_mse_x1e4", "date")
                             if k in t}}
    try:
        return describe(p)
    except BtfFormatError as btf_error:
        if p.suffix.lower() not in (".exr", ".npy", ".safetensors"):
            raise
        from .latent_io import LATENT_LIMIT, read_latents

        try:
            lat, meta = read_latents(p, check=False)  # report bad values, do not refuse
        except UnibtfError:
            raise btf_error from None
        bad = int(lat.size - np.count_nonzero(np.abs(lat) <= LATENT_LIMIT))
        return {"path": os.fspath(p), "format": f"latent maps ({p.suffix.lower()[1:]})",
                "shape": f"{lat.shape[0]} x {lat.shape[1]} texels x k = {lat.shape[2]}",
                "value_range": [float(np.min(lat)), float(np.max(lat))],
                **({"bad_values": f"{bad} NaN, Inf or |z| > {LATENT_LIMIT:g}"} if bad else {}),
                "metadata": meta}
