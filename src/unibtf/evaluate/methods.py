"""The rows of an evaluation: each method encodes a whole material once, then
reconstructs any texels at any of its measured pairs in the table's preprocessed space.

- `UniversalMethod`: a trained `UniversalCodec` (the material is unseen): `encode_btf`
  from all pairs, `decode_at_pairs`; with a `RefineConfig`, the latents are then refined
  against the material with the decoder frozen (`unibtf.refine`, ``encode --refine``).
- `AdaptedMethod`: a universal codec with a linear basis adapted to the material at a
  smaller latent size (`unibtf.adapt`, ``encode --adapt``): each texel refitted in the
  decoder's feature span, the material's principal subspace folded into the decoder's
  output layer, closed form.
- `CustomNetworkMethod`: the Rainer et al. 2019 baseline, trained on the material (with a
  ``cache_dir``, a trained network and its latents are kept there and reused by a rerun
  on the same file with the same settings: the slowest row is trained once).
- `MeanAbrdfMethod`: the per-pair mean (the material's mean ABRDF at every texel).
- `PcaMethod`: per-material PCA at a budget (``per_texel``, ``total`` or ``total400``,
  `unibtf.baselines.pca.BUDGETS`); the PCA rows
  of one material share one fit (`MaterialPca`: q_max components; coefficient j does not
  depend on how many are kept, so each row keeps the first q).

All of them return ``y [B, n', 3]`` in the *reference* preprocessing of the table
(`reference`), so every row is measured in the same space.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from ..baselines.custom_network import CustomNetworkConfig, train_custom_network
from ..baselines.pca import (
    REFERENCE_TEXELS,
    PcaModel,
    components_for_budget,
    fit_material_pca,
)
from ..btf import Btf
from ..encode import decode_at_pairs, default_chunk_texels, encode_btf
from ..sampling import stereographic

__all__ = ["UniversalMethod", "AdaptedMethod", "CustomNetworkMethod", "PcaMethod",
           "MeanAbrdfMethod", "MaterialPca", "same_preprocessing"]


def same_preprocessing(a, b) -> bool:
    """True when two `LogStandardize` have the same eps, mu and sigma."""
    return bool(
        np.isclose(a.eps, b.eps) and np.isclose(a.mu, b.mu) and np.isclose(a.sigma, b.sigma)
    )


def stereo_pairs(sampling, pairs=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Stereographic light and view inputs [n', 2] of ``sampling`` at ``pairs`` (None: all)."""
    light = sampling.light if pairs is None else sampling.light[pairs]
    view = sampling.view if pairs is None else sampling.view[pairs]
    return (torch.as_tensor(stereographic(light), dtype=torch.float32),
            torch.as_tensor(stereographic(view), dtype=torch.float32))


class UniversalMethod:
    """The universal codec at its latent size; the material was never seen in training."""

    family = "universal"

    def __init__(self, codec, reference, refine=None):
        self.codec = codec
        self.reference = reference
        self.refine = refine if refine is not None and refine.steps > 0 else None
        self.latent_size = codec.latent_size
        self.label = f"Universal ({self.latent_size})" if self.refine is None else \
            f"Universal ({self.latent_size}) + refine {self.refine.steps}"
        if self.refine is not None:
            self.family = "universal_refined"
        self.floats_per_texel = float(self.latent_size)
        self.latents: np.ndarray | None = None  # [H*W, k]
        self.seconds: dict = {}
        self._convert = not same_preprocessing(codec.preprocessing, reference)

    def prepare(self, btf: Btf, **_) -> None:
        """Encode ``btf`` (and refine the latents if asked); times each step."""
        t0 = time.perf_counter()
        latents = encode_btf(self.codec, btf)
        self.seconds = {"encode": time.perf_counter() - t0}
        if self.refine is not None:
            from ..refine import refine_latents

            latents, report = refine_latents(self.codec, btf, latents, self.refine)
            self.seconds["refine"] = report.seconds
        self.latents = latents.reshape(-1, self.latent_size)
        self._sampling = btf.sampling

    @torch.inference_mode()
    def reconstruct(self, flat: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
        """Decoded values of texels ``flat`` at ``pairs`` (default all), in the table's space."""
        ls, vs = stereo_pairs(self._sampling, pairs)
        z = torch.from_numpy(self.latents[flat])
        y = decode_at_pairs(self.codec.decoder, z, ls, vs).numpy()  # [B, n', 3]
        if self._convert:  # the codec's space -> the table's space
            y = self.reference.forward(np.clip(self.codec.postprocess(y), 0.0, None))
        return y


class AdaptedMethod(UniversalMethod):
    """The universal codec (linear basis, M functions) adapted to the material at latent
    size q (`unibtf.adapt.adapt_material`): q floats per texel plus the material's own
    output layer, counted amortised over a 400 x 400 material (as the ``total400`` PCA
    row counts its basis)."""

    family = "universal_adapted"

    def __init__(self, codec, latent_size: int, reference, reads_layers: int = 1):
        from ..adapt import adapted_head_floats, check_adaptable

        check_adaptable(codec)
        super().__init__(codec, reference)
        self.universal = codec
        self.latent_size = int(latent_size)
        self.reads_layers = int(reads_layers)
        self.label = f"Universal ({codec.latent_size}) adapted to {self.latent_size}" + (
            f", output reads {self.reads_layers} layers" if self.reads_layers > 1 else "")
        head = adapted_head_floats(codec, self.latent_size, self.reads_layers)
        self.floats_per_texel = round(self.latent_size + head / REFERENCE_TEXELS, 2)
        self.report = None

    def prepare(self, btf: Btf, **_) -> None:
        """Adapt the universal codec to ``btf`` (timed)."""
        from ..adapt import adapt_material

        self.codec, latents, self.report = adapt_material(self.universal, btf, self.latent_size,
                                                          reads_layers=self.reads_layers)
        self.seconds = {"adapt": self.report.seconds}
        self.latents = latents.reshape(-1, self.latent_size)
        self._sampling = btf.sampling


class CustomNetworkMethod:
    """Rainer et al. 2019's per-material autoencoder, trained on this material alone."""

    family = "custom"

    def __init__(self, reference, config: CustomNetworkConfig | None = None,
                 progress: bool = False):
        self.reference = reference
        self.config = config or CustomNetworkConfig()
        self.latent_size = self.config.latent_size
        self.label = f"Custom network [RJGW19] ({self.latent_size})"
        self.floats_per_texel = float(self.latent_size)
        self.progress = progress
        self.net = None
        self.latents: np.ndarray | None = None
        self.record: dict = {}
        self.seconds: dict = {}

    @torch.inference_mode()
    def _encode_all(self, btf: Btf) -> np.ndarray:
        total = btf.height * btf.width
        out = np.empty((total, self.latent_size), np.float32)
        step = min(1024, default_chunk_texels(len(btf.sampling)))
        for s in range(0, total, step):
            flat = np.arange(s, min(total, s + step))
            v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
            y = torch.from_numpy(self.reference.forward(v).astype(np.float32))
            out[flat] = self.net.encode_preprocessed(y).numpy()
        return out

    def _cache_key(self, btf: Btf, path) -> dict | None:
        """What a cached fit must match: the material's file or folder (`file_identity`:
        path, size and mtime of every file, as the training stream cache keys its
        reuse) and every setting that shapes the fit; None for a material without one."""
        from ..train.stream import file_identity

        if path is None or not Path(path).exists():
            return None
        return {"format": 1, "file": file_identity(Path(path)), "config": self.config.to_dict(),
                "preprocessing": self.reference.to_dict(), "pairs": len(btf.sampling),
                "texels": btf.height * btf.width}

    def _load_cached(self, base: Path, key: dict) -> bool:
        from safetensors.torch import load_file

        meta, weights = Path(f"{base}.json"), Path(f"{base}.safetensors")
        if not (meta.is_file() and weights.is_file()):
            return False
        try:
            saved = json.loads(meta.read_text())
            if saved.get("key") != key:
                return False
            tensors = load_file(str(weights))
        except (OSError, ValueError, json.JSONDecodeError):
            return False  # an unreadable cache entry is refitted, not trusted
        from ..baselines.custom_network import CustomNetwork

        net = CustomNetwork(key["pairs"], self.config)
        state = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
        try:
            net.load_state_dict(state)
        except RuntimeError:
            return False
        self.net = net.eval()
        self.latents = tensors["latents"].numpy()
        self.record = {**saved["record"], "cached": True}
        self.seconds = dict(saved["seconds"])
        return True

    def _save_cached(self, base: Path, key: dict) -> None:
        from safetensors.torch import save_file

        from ..atomic import atomic_write_text

        base.parent.mkdir(parents=True, exist_ok=True)
        tensors = {f"net.{k}": v.detach().contiguous() for k, v in self.net.state_dict().items()}
        tensors["latents"] = torch.from_numpy(np.ascontiguousarray(self.latents))
        tmp = Path(f"{base}.safetensors.tmp")
        save_file(tensors, str(tmp))
        os.replace(tmp, Path(f"{base}.safetensors"))
        atomic_write_text(Path(f"{base}.json"), json.dumps(
            {"key": key, "record": self.record, "seconds": self.seconds}, indent=1) + "\n")

    def prepare(self, btf: Btf, cache_dir=None, source_path=None, **_) -> None:
        """Train on ``btf`` and encode every texel, or reuse ``cache_dir``'s fit of it
        (only for a material read from the file ``source_path``)."""
        self._sampling = btf.sampling
        key = self._cache_key(btf, source_path) if cache_dir is not None else None
        base = None if key is None else Path(cache_dir) / f"{Path(source_path).name}.custom"
        if base is not None and self._load_cached(base, key):
            return
        t0 = time.perf_counter()
        self.net, self.record = train_custom_network(btf, self.reference, self.config,
                                                     progress=self.progress)
        t1 = time.perf_counter()
        self.latents = self._encode_all(btf)
        self.seconds = {"train": t1 - t0, "encode": time.perf_counter() - t1}
        if base is not None:
            self._save_cached(base, key)

    @torch.inference_mode()
    def reconstruct(self, flat: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
        """Decoded values of texels ``flat`` at ``pairs`` (default all)."""
        ls, vs = stereo_pairs(self._sampling, pairs)
        z = torch.from_numpy(self.latents[flat])
        return decode_at_pairs(self.net.decoder, z, ls, vs).numpy()


class MaterialPca:
    """One material's PCA fit (q_max components) and every texel's coefficients."""

    def __init__(self, btf: Btf, reference, q_max: int, fit_texels: int = 4096, seed: int = 0):
        t0 = time.perf_counter()
        self.model: PcaModel = fit_material_pca(btf, reference, q_max, fit_texels, seed)
        total = btf.height * btf.width
        self.coeffs = np.empty((total, self.model.components), np.float64)  # [H*W, q_max]
        step = min(1024, default_chunk_texels(len(btf.sampling)))
        for s in range(0, total, step):
            flat = np.arange(s, min(total, s + step))
            v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
            self.coeffs[flat] = self.model.project(reference.forward(v).reshape(len(flat), -1))
        self.seconds = time.perf_counter() - t0
        self.dims = self.model.mean.size
        self.texels = total


class PcaMethod:
    """Per-material PCA at latent size k under one storage budget (docs/method.md, Baselines)."""

    family = "pca"

    def __init__(self, budget: str, latent_size: int):
        self.budget = budget
        self.latent_size = int(latent_size)
        name = {"per_texel": "PCA per-texel storage", "total": "PCA total storage",
                "total400": "PCA total storage at 400 x 400"}[budget]
        self.label = f"{name} ({self.latent_size})"
        self.family = f"pca_{budget}"
        self.components: int | None = None
        self.floats_per_texel = float(latent_size)
        self.seconds: dict = {}

    def components_needed(self, texels: int, dims: int) -> int | None:
        """Components q this budget allows for ``texels`` x ``dims`` (None: no limit)."""
        return components_for_budget(self.budget, self.latent_size, texels, dims)

    def prepare(self, btf: Btf, pca: MaterialPca | None = None, **_) -> None:
        """Take the material's shared PCA and the components this budget allows."""
        self.pca = pca
        q = self.components_needed(pca.texels, pca.dims)
        self.components = None if q is None else min(q, pca.model.components)
        self.seconds = {"fit_shared": pca.seconds}

    @property
    def available(self) -> bool:
        """False when the budget cannot hold even the mean ABRDF (total storage)."""
        return self.components is not None

    def reconstruct(self, flat: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
        """The PCA reconstruction of texels ``flat`` at ``pairs`` (default all)."""
        m = self.pca.model
        n = m.mean.size // 3
        cols = np.arange(m.mean.size) if pairs is None else (
            np.asarray(pairs)[:, None] * 3 + np.arange(3)[None]).reshape(-1)
        q = self.components
        y = m.mean[cols] + self.pca.coeffs[flat, :q] @ m.basis[:q][:, cols]
        return y.reshape(len(flat), -1 if pairs is None else len(pairs), 3).astype(np.float32) \
            if pairs is not None else y.reshape(len(flat), n, 3).astype(np.float32)


class MeanAbrdfMethod(PcaMethod):
    """The per-pair-mean predictor: every texel gets the material's mean ABRDF (PCA with no
    component, 0 floats per texel): the floor any codec must clear by far."""

    family = "mean_abrdf"

    def __init__(self):
        self.budget, self.latent_size = "mean", 0
        self.label = "Per-pair mean (the material's mean ABRDF)"
        self.floats_per_texel = 0.0
        self.components: int | None = 0
        self.seconds: dict = {}

    def components_needed(self, texels: int, dims: int) -> int:
        """No components: the mean ABRDF alone."""
        return 0

    def prepare(self, btf: Btf, pca: MaterialPca | None = None, **_) -> None:
        """Take the material's PCA for its mean ABRDF."""
        self.pca = pca
        self.components = 0
        self.seconds = {"fit_shared": pca.seconds}
