"""The t-SNE latent-space map on separable synthetic latents."""

from __future__ import annotations

import json

import numpy as np
import pytest

from unibtf.errors import UnibtfError
from unibtf.latent.embedding import embed_latents, nearest_neighbour_agreement, write_latent_map


def _maps():
    rng = np.random.default_rng(0)
    centres = {"wood01": 0.0, "wood02": 0.5, "felt01": 6.0}
    return ({n: (c + 0.1 * rng.normal(size=(8, 8, 5))).astype(np.float32)
             for n, c in centres.items()},
            {"wood01": "wood", "wood02": "wood", "felt01": "felt"})


def test_nearest_neighbour_agreement():
    x = np.array([[0.0], [0.1], [5.0], [5.2]])
    assert nearest_neighbour_agreement(x, np.array([0, 0, 1, 1])) == 1.0
    assert nearest_neighbour_agreement(x, np.array([0, 1, 0, 1])) == 0.0


def test_tsne_map_separates_clusters_and_writes_png(tmp_path):
    maps, classes = _maps()
    emb = write_latent_map(tmp_path / "tsne.png", maps, classes, per_material=40, seed=0)
    assert emb.points.shape == (120, 2) and np.isfinite(emb.points).all()
    s = json.loads((tmp_path / "tsne.json").read_text())
    assert s["texels"] == 120 and s["nn_same_material_latent"] == 1.0
    assert s["nn_same_class_tsne"] > 0.95
    assert emb.class_names == ["wood", "felt"] and emb.material_class.tolist().count(1) == 40
    assert (tmp_path / "tsne.png").stat().st_size > 5000
    with pytest.raises(UnibtfError, match="no class"):
        embed_latents(maps, {"wood01": "wood"})
