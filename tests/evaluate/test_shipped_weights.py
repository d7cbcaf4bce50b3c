"""The shipped universal weights against per-material PCA at equal storage, on the
held-out set (the 7 procedural validation materials, 32 x 32 texels, rings81 sampling:
the Table 1 setting). Skips, saying why, until the weights are in the package."""

from dataclasses import replace

import numpy as np
import pytest

from unibtf.evaluate.report import HELD_OUT_CLASSES, EvaluationConfig, evaluate_materials
from unibtf.model.codec import default_weights_dir, load_default_codec

SHIPPED = [k for k in (8, 16, 32, 64, 128, 256)
           if (default_weights_dir() / f"cpu_k{k}.safetensors").is_file()]

CLAIMED = (32, 64, 128, 256)
"""Latent sizes for which the claim holds with the shipped weights (README Table 1: at
k = 32, the default, 360 vs 1,808 mean MSE x 1e4; at k = 64, 262 vs 844; at k = 128, 180
vs 401; at k = 256, 119 vs 254: the universal-basis generation of issue 18, k = 128 and 256
span-trained on half-vector features (k = 256 on a 512 x 2 basis MLP); the previous
one, 611 at k = 128, did not beat 5-component PCA there)."""

pytestmark = pytest.mark.skipif(
    not SHIPPED, reason=f"no shipped weights yet: {default_weights_dir()}/cpu_k*.safetensors "
                        "are written by the training run (see weights/MODEL_CARD.md)")


@pytest.fixture(scope="module")
def held_out():
    from unibtf import Sampling, synth

    return [synth.make_material(c, 12, texels=32, sampling=Sampling.rings81())
            for c in HELD_OUT_CLASSES]


@pytest.mark.slow
def test_shipped_weights_beat_pca_at_equal_storage_on_the_held_out_set(tmp_path, held_out):
    codecs = [load_default_codec(k) for k in SHIPPED]
    cfg = replace(EvaluationConfig(), max_eval_texels=128, eval_pairs=768, include_custom=False,
                  pca_budgets=("total",), fig7_percents=(), write_latent_maps=False)
    r = evaluate_materials(held_out, codecs, tmp_path, cfg, log=lambda s: None)
    by = {(x["method"], x["material"]): x for x in r.records}
    names = [m.name for m in held_out]
    assert names == [f"{c}12" for c in HELD_OUT_CLASSES]
    for k in SHIPPED:
        uni = np.array([by[(f"Universal ({k})", m)]["mse_x1e4"] for m in names])
        pca = [by[(f"PCA total storage ({k})", m)] for m in names]
        assert np.isfinite(uni).all() and (uni > 0).all()
        # 32 x 32 texels x k floats hold PCA's basis of 6561 x 3 floats per component only
        # from k = 64 on (k = 8, 16: not even the mean; k = 32: the mean ABRDF alone)
        assert pca[0]["components"] == {8: None, 16: None, 32: 0, 64: 2, 128: 5, 256: 11}[k]
        fits = [(m, u, p["mse_x1e4"]) for m, u, p in zip(names, uni, pca)
                if p["mse_x1e4"] is not None]
        if not fits:
            continue  # k = 8, 16: PCA cannot store even its mean; nothing to beat
        if k not in CLAIMED:
            continue
        detail = {m: (round(u, 1), round(q, 1)) for m, u, q in fits}
        # over the held-out set: lower mean error than PCA at the same storage ...
        assert np.mean([u for _, u, _ in fits]) < np.mean([q for _, _, q in fits]), (k, detail)
        # ... and lower on most materials (a near-constant material such as wood can be
        # served well by its mean ABRDF alone)
        wins = sum(u < q for _, u, q in fits)
        assert wins > len(fits) / 2, (k, wins, detail)
