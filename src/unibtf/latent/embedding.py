"""A map of the shared latent space: t-SNE of texels' latent vectors across materials
(paper, Fig. 1), coloured by material and by class, as a PNG.

`embed_latents` subsamples ``per_material`` random texels of every material (t-SNE on
all 7 x 1024 texels takes minutes on 2 cores), runs openTSNE (PCA initialisation,
perplexity 30, one thread by default, fixed seed) and reports how well materials and
classes separate: the fraction of points whose nearest neighbour in the latent space
(k-D, Euclidean) and in the 2-D embedding belongs to the same material / class.
`write_embedding_figure` draws two panels (by material, by class).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import UnibtfError

__all__ = ["LatentEmbedding", "embed_latents", "write_embedding_figure",
           "nearest_neighbour_agreement", "write_latent_map"]


@dataclass
class LatentEmbedding:
    """2-D t-SNE coordinates of sampled texels with their labels."""

    points: np.ndarray
    """(N, 2) embedding."""
    material: np.ndarray
    """(N,) int: index into ``materials``."""
    materials: list[str]
    classes: list[str]
    """Class of each material (same order as ``materials``)."""
    scores: dict = field(default_factory=dict)
    """Nearest-neighbour agreement (see module docstring)."""

    @property
    def class_names(self) -> list[str]:
        """Distinct classes in order of first appearance (so that with one material per
        class both panels share colours)."""
        return list(dict.fromkeys(self.classes))

    @property
    def material_class(self) -> np.ndarray:
        """(N,) int: index into ``class_names``."""
        names = self.class_names
        return np.array([names.index(self.classes[m]) for m in self.material])


def nearest_neighbour_agreement(x: np.ndarray, labels: np.ndarray) -> float:
    """Fraction of rows of ``x`` (N, d) whose nearest other row has the same label."""
    import torch

    t = torch.as_tensor(np.asarray(x, dtype=np.float32))
    d = torch.cdist(t, t)
    d.fill_diagonal_(float("inf"))
    nn = d.argmin(dim=1).numpy()
    return float(np.mean(labels[nn] == labels))


def embed_latents(latent_maps: dict[str, np.ndarray], classes: dict[str, str],
                  per_material: int = 250, perplexity: float = 30.0, seed: int = 0,
                  n_jobs: int = 1, n_iter: int = 500) -> LatentEmbedding:
    """t-SNE of ``per_material`` random texels of each (H, W, k) map in ``latent_maps``.

    ``classes`` maps each material name to its class.
    """
    from openTSNE import TSNE

    if len(latent_maps) < 2:
        raise UnibtfError("a latent-space map needs at least two materials")
    names = list(latent_maps)
    ks = {np.asarray(v).shape[-1] for v in latent_maps.values()}
    if len(ks) != 1:
        raise UnibtfError(f"all latent maps must have the same latent size, got {sorted(ks)}")
    missing = [n for n in names if n not in classes]
    if missing:
        raise UnibtfError(f"no class given for materials {missing}")
    rng = np.random.default_rng(seed)
    xs, labels = [], []
    for i, name in enumerate(names):
        flat = np.asarray(latent_maps[name], dtype=np.float32)
        flat = flat.reshape(-1, flat.shape[-1])  # (H*W, k)
        take = rng.choice(flat.shape[0], size=min(per_material, flat.shape[0]), replace=False)
        xs.append(flat[take])
        labels.append(np.full(take.size, i))
    x = np.concatenate(xs).astype(np.float64)  # (N, k)
    material = np.concatenate(labels)
    tsne = TSNE(perplexity=min(perplexity, (x.shape[0] - 1) / 3), n_jobs=n_jobs,
                random_state=seed, initialization="pca", n_iter=n_iter, verbose=False)
    points = np.asarray(tsne.fit(x), dtype=np.float64)
    emb = LatentEmbedding(points, material, names, [classes[n] for n in names])
    cls = emb.material_class
    emb.scores = {
        "texels": int(x.shape[0]),
        "per_material": int(per_material),
        "nn_same_material_latent": nearest_neighbour_agreement(x, material),
        "nn_same_class_latent": nearest_neighbour_agreement(x, cls),
        "nn_same_material_tsne": nearest_neighbour_agreement(points, material),
        "nn_same_class_tsne": nearest_neighbour_agreement(points, cls),
    }
    return emb


def write_embedding_figure(path, emb: LatentEmbedding, title: str = "") -> None:
    """Two scatter panels, by material and by class; PNG, atomic."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_output

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.3))
    cmap_m = plt.get_cmap("tab20" if len(emb.materials) > 10 else "tab10")
    for i, name in enumerate(emb.materials):
        sel = emb.material == i
        axes[0].scatter(emb.points[sel, 0], emb.points[sel, 1], s=3, color=cmap_m(i % cmap_m.N),
                        label=name, linewidths=0)
    class_names = emb.class_names
    cls = emb.material_class
    cmap_c = plt.get_cmap("tab10")
    for i, name in enumerate(class_names):
        sel = cls == i
        axes[1].scatter(emb.points[sel, 0], emb.points[sel, 1], s=3, color=cmap_c(i % 10),
                        label=name, linewidths=0)
    s = emb.scores
    axes[0].set_title(f"by material (NN agreement {s.get('nn_same_material_latent', 0):.2f})",
                      fontsize=9)
    axes[1].set_title(f"by class (NN agreement {s.get('nn_same_class_latent', 0):.2f})",
                      fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(fontsize=6, markerscale=3, loc="best", frameon=False,
                  ncol=2 if len(ax.get_legend_handles_labels()[0]) > 8 else 1)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=80, format="png")
    plt.close(fig)


def write_latent_map(out_png, latent_maps: dict, classes: dict, per_material: int = 250,
                     seed: int = 0, title: str = "") -> LatentEmbedding:
    """`embed_latents` + `write_embedding_figure` + the scores as ``OUT.json``."""
    import json
    from pathlib import Path

    from ..atomic import atomic_write_text

    emb = embed_latents(latent_maps, classes, per_material=per_material, seed=seed)
    write_embedding_figure(out_png, emb, title)
    atomic_write_text(Path(out_png).with_suffix(".json"),
                      json.dumps({"materials": emb.materials, "classes": emb.classes,
                                  **emb.scores}, indent=2) + "\n")
    return emb
