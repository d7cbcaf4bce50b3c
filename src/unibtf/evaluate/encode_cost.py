"""What each encode path costs: time, and the error of the subset fast path against the
full encode (docs/method.md, Encoding cheaply: that cost is measured and reported).

`measure_encode_paths(codec, btf, workdir)` writes the material as three UBO2014 files
(linear-RGB DFMF colour model 0, colour model 11, and a log-domain DFMF with the
model's eps), encodes each with ``--mode auto`` (so: subset, subset, compressed) and the
first also with the full path, and scores every latent map against the ground truth
(MSE x 1e4, preprocessed, at all measured pairs of all texels).

Command used for docs/evaluation.md:
``python -c "from unibtf.evaluate.encode_cost import main; main()" MATERIAL.h5 K``
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..btf import Btf
from ..encode import decode_at_pairs, encode_btf, encode_material
from .methods import stereo_pairs

__all__ = ["measure_encode_paths", "main"]


@torch.inference_mode()
def _score(codec, latents: np.ndarray, btf: Btf) -> float:
    ls, vs = stereo_pairs(btf.sampling)
    z = torch.from_numpy(latents.reshape(-1, latents.shape[-1]))
    total, sq = 0, 0.0
    for s0 in range(0, z.shape[0], 64):
        flat = np.arange(s0, min(z.shape[0], s0 + 64))
        y_true = codec.preprocess(np.clip(btf.read_flat(flat), 0, None))
        y = decode_at_pairs(codec.decoder, z[flat], ls, vs).numpy()
        sq += float(np.sum((y.astype(np.float64) - y_true) ** 2))
        total += y.size
    return 1e4 * sq / total


def measure_encode_paths(codec, btf: Btf, workdir, ncomp: int = 32, seed: int = 0) -> dict:
    """Encode ``btf`` through each path (module docstring) -> times and errors."""
    from ..formats import open as open_btf
    from ..formats.dfmf_writer import write_dfmf

    workdir = Path(workdir)
    out: dict = {"material": btf.name, "texels": btf.height * btf.width,
                 "pairs": len(btf.sampling), "ncomp": ncomp, "latent_size": codec.latent_size}
    t0 = time.perf_counter()
    lat = encode_btf(codec, btf)
    out["in_memory_full"] = {
        "seconds": time.perf_counter() - t0,
        "mse_x1e4": _score(codec, lat, btf),
    }
    files = {"dfmf_rgb": dict(colour_model=0), "dfmf_yuv": dict(colour_model=11),
             "dfmf_log": dict(colour_model=0, log_domain_eps=codec.preprocessing.eps)}
    for key, kw in files.items():
        path = write_dfmf(workdir / f"{key}.btf", btf, ncomp=ncomp, scalar=4, **kw)
        with open_btf(path) as b:
            lat, rep = encode_material(codec, b, seed=seed)
            row = {"path": rep.path, "pairs_used": rep.pairs_used, "seconds": rep.seconds,
                   "mse_x1e4": _score(codec, lat, btf)}
            if key == "dfmf_rgb":
                t0 = time.perf_counter()
                full = encode_btf(codec, b)
                row["full_seconds"] = time.perf_counter() - t0
                row["full_mse_x1e4"] = _score(codec, full, btf)
        out[key] = row
    return out


def main(argv=None) -> None:
    """Command line entry: measure the encode cost (module docstring)."""
    from ..evaluate.report import open_material
    from ..model.codec import load_default_codec

    argv = sys.argv[1:] if argv is None else argv
    btf = open_material(argv[0])
    codec = load_default_codec(int(argv[1]) if len(argv) > 1 else 32)
    with tempfile.TemporaryDirectory() as tmp:
        print(json.dumps(measure_encode_paths(codec, btf, tmp), indent=1))
