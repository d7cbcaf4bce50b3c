"""Latent mipmaps: a pyramid built by filtering in latent space, and the Fig. 9 check.

Because all materials share one latent space and the decoder is smooth, a filtered
latent map decodes to (approximately) the filtered appearance, so a latent material
mipmaps like a colour texture (paper, Sec. 6 and Fig. 9).

- `build_pyramid`, `filter_matrix`, `mip_level`, `lookup_trilinear` (the pyramid and
  its lookup; re-exported here) live in `unibtf.render.texture` beside the bilinear
  lookup, because the renderers sample them: this module builds on them, never the
  other way round.
- `compare_filtering(codec, latents, light, view)`: per level, decode(filter(latent))
  against filter(decode(latent)), with errors (`MipLevelError`), and
  `write_mip_figure` draws it (rows = levels).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..render.texture import FILTERS, build_pyramid, filter_matrix, lookup_trilinear, mip_level

__all__ = ["FILTERS", "build_pyramid", "filter_matrix", "mip_level", "lookup_trilinear",
           "MipLevelError", "compare_filtering", "write_mip_figure", "default_mip_pairs",
           "write_mip_report"]


@dataclass
class MipLevelError:
    """decode(filter(latent)) vs filter(decode(latent)) at one pyramid level."""

    level: int
    size: tuple[int, int]
    mse_preprocessed_e4: float
    """MSE x 1e4 in the model's preprocessed space (docs/conventions.md, Reported errors)."""
    rel_rmse: float
    """Linear-RGB RMSE divided by the mean of filter(decode(latent))."""
    psnr_db: float
    """Linear-RGB PSNR with the peak = max of filter(decode(latent))."""
    rel_rmse_unfiltered: float
    """The same error for the naive pyramid (every 2^l-th texel, no filter): what
    filtering in latent space is supposed to beat."""

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict."""
        return asdict(self)


def default_mip_pairs() -> tuple[np.ndarray, np.ndarray]:
    """A few fixed (light, view) pairs for the Fig. 9 comparison: (P, 3) each."""
    from ..sampling import directions_from_degrees

    light = directions_from_degrees([30, 45, 60, 15], [0, 120, 240, 300])
    view = directions_from_degrees([0, 30, 45, 60], [0, 200, 60, 90])
    return light, view


def _decode_map(codec, lat: np.ndarray, light, view) -> np.ndarray:
    from ..encode import decode_latents

    return decode_latents(codec, lat, light, view)


def compare_filtering(codec, latents, light=None, view=None, filter: str = "box",
                      levels: int | None = None):
    """The Fig. 9 comparison for ``latents`` (H, W, k).

    For each (light, view) pair ((P, 3) each; `default_mip_pairs` if None) and level:
    A = decode(level of the latent pyramid), B = level of the pyramid of the decoded
    full-resolution image, with the same filter. Errors are averaged over the pairs.
    Returns ``(errors [MipLevelError per level], images)`` with ``images[l] =
    (A, B)`` at the first pair, (H_l, W_l, 3) each.
    """
    if light is None or view is None:
        light, view = default_mip_pairs()
    light = np.atleast_2d(np.asarray(light, dtype=np.float64))
    view = np.atleast_2d(np.asarray(view, dtype=np.float64))
    pyr = build_pyramid(latents, filter=filter, levels=levels)
    lat0 = np.asarray(latents, dtype=np.float32)
    naive = [lat0[::2 ** lv, ::2 ** lv][:p.shape[0], :p.shape[1]] for lv, p in enumerate(pyr)]
    stats = np.zeros((len(pyr), 4))  # per level: mse_pre, rel_rmse, psnr, rel_rmse_naive
    images = []
    for pi in range(light.shape[0]):
        full = _decode_map(codec, pyr[0], light[pi], view[pi])  # (H, W, 3)
        ref = build_pyramid(full, filter=filter, levels=len(pyr))
        for lv, z in enumerate(pyr):
            a = _decode_map(codec, z, light[pi], view[pi])  # decode(filter(latent))
            b = ref[lv]  # filter(decode(latent))
            c = _decode_map(codec, naive[lv], light[pi], view[pi])  # no filter
            ya = np.asarray(codec.preprocess(np.maximum(a, 0)))
            yb = np.asarray(codec.preprocess(np.maximum(b, 0)))
            mean_b = max(float(b.mean()), 1e-12)
            mse = float(np.mean((a - b) ** 2))
            stats[lv] += [float(np.mean((ya - yb) ** 2)),
                          np.sqrt(mse) / mean_b,
                          10 * np.log10(max(float(b.max()) ** 2, 1e-30) / max(mse, 1e-30)),
                          float(np.sqrt(np.mean((c - b) ** 2))) / mean_b]
            if pi == 0:
                images.append((a, b))
    stats /= light.shape[0]
    errors = [MipLevelError(level=lv, size=(int(p.shape[0]), int(p.shape[1])),
                            mse_preprocessed_e4=float(stats[lv, 0] * 1e4),
                            rel_rmse=float(stats[lv, 1]), psnr_db=float(stats[lv, 2]),
                            rel_rmse_unfiltered=float(stats[lv, 3]))
              for lv, p in enumerate(pyr)]
    return errors, images


def write_mip_figure(path, errors: list[MipLevelError], images,
                     exposure: float | None = None) -> None:
    """PNG (atomic): one column per level; rows decode(filter(z)), filter(decode(z)),
    |difference| x 4, nearest-neighbour magnified, titled with the level's error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..atomic import atomic_output
    from ..render.tonemap import auto_exposure, tonemap

    if exposure is None:
        exposure = auto_exposure(images[0][1])
    cols = len(images)
    fig, axes = plt.subplots(3, cols, figsize=(cols * 1.05 + 0.5, 3 * 1.05 + 0.3), squeeze=False)
    titles = ("decode(filter(z))", "filter(decode(z))", "|diff| x4")
    for lv, (a, b) in enumerate(images):
        for row, img in enumerate((a, b, np.abs(a - b) * 4)):
            ax = axes[row, lv]
            ax.imshow(tonemap(img, exposure), interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if lv == 0:
                ax.set_ylabel(titles[row], fontsize=5.5)
        e = errors[lv]
        axes[0, lv].set_title(f"L{lv} {e.size[0]}x{e.size[1]}\nrel {e.rel_rmse:.3f}", fontsize=5.5)
    fig.tight_layout(pad=0.3)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def write_mip_report(out_dir, codec, latents, filter: str = "box", name: str = "",
                     write_levels: bool = False) -> list:
    """Run `compare_filtering` and write ``fig9.png``, ``mip_errors.json`` (and with
    ``write_levels`` the pyramid as ``level_{l}.exr``) into ``out_dir``. Returns the
    paths and the errors."""
    import json
    from pathlib import Path

    from ..atomic import atomic_write_text

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    errors, images = compare_filtering(codec, latents, filter=filter)
    light, view = default_mip_pairs()
    paths = [out_dir / "fig9.png", out_dir / "mip_errors.json"]
    write_mip_figure(paths[0], errors, images)
    record = {"material": name, "filter": filter, "latent_size": int(np.shape(latents)[2]),
              "pairs": {"light": light.round(6).tolist(), "view": view.round(6).tolist()},
              "levels": [e.to_dict() for e in errors]}
    atomic_write_text(paths[1], json.dumps(record, indent=2) + "\n")
    if write_levels:
        from .source import write_latent_file

        for lv, z in enumerate(build_pyramid(latents, filter=filter)):
            paths.append(write_latent_file(out_dir / f"level_{lv}.exr", z,
                                           {"name": name, "mip_level": lv, "filter": filter}))
    return paths, errors
