"""describe_file: what any file unibtf reads holds, for ``unibtf info``.

BTF files and folders go to the format readers (`unibtf.formats.describe`); saved
universal codecs (NAME.safetensors + NAME.json) and latent maps (.exr, .npy,
.safetensors written by `unibtf.latent_io`) are described here.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .errors import BtfFormatError, UnibtfError

__all__ = ["describe_file"]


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
