"""A basis codec started from the universal PCA of a database (issue 18).

A universal *linear* basis of k functions fitted to the training materials (PCA of their
pooled ABRDFs) scores 343 on README Table 1's held-out set where the shipped k = 32
model scores 514 (`benchmarks/universal_basis.py`), but trained from scratch the basis
decoder (`unibtf.model.basis_decoder`) needs many CPU-hours to find such a basis. This
module writes that basis into a codec, so that training starts from it:

1. `fit_universal_pca`: PCA of a seeded ``texels_per_material`` of every training
   material that has one sampling (the database's most common one unless named), in
   the given preprocessing: the mean ABRDF, the k leading directions and each
   component's standard deviation over the fitted texels;
2. the basis decoder's MLP is fitted (full-batch Adam, squared error) to output, at
   every pair of that sampling, the mean and the k basis functions, each scaled by its
   component's standard deviation (and by sqrt(k), which the decoder divides out), so a
   texel's latent is its *whitened* PCA coefficient vector: unit variance per channel,
   what the 8-bit and block latent formats quantise best;
3. the encoder: by default the projection encoder (`unibtf.model.projection_encoder`),
   the least-squares fit through the decoder's own basis, which needs no training; or
   (``encoder="pooling"``) the angular MLP, pooling and head distilled to output the
   whitened coefficients from random subsets of a texel's pairs (the recipe's encoder
   fractions), supervised squared error. Measured on README Table 1's set, the distilled
   pooling encoder reached a whitened MSE of 0.20 in 3,000 steps and the codec 579,
   far from the PCA's 343: the projection is the one to use.

With ``basis_size`` M > k (a non-linear code of k floats over M universal functions:
the decoder's coefficient MLP c(z), the projection's coefficient encoder), step 2 fits M
functions and a step 4 trains the two MLPs as an autoencoder of the training texels'
whitened PCA coefficients (`_fit_code`): the squared error of each coefficient weighted
by its component's variance, which is the ABRDF's squared error (the basis is
orthonormal), so it trains on M-vectors alone, with no decoder evaluation per pair
(`benchmarks/basis_autoencoder.py` measures that code with the exact PCA basis).

`pca_initialised_codec` does all of it and returns the codec with a training record of
how it was made; `unibtf train --init` (or `Trainer(init=...)`) then fine-tunes it end
to end. The PCA needs one common pair set, so only materials of the chosen sampling
enter steps 1-3; the decoder's MLP carries the basis to other directions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..baselines.pca import fit_pca
from ..errors import UnibtfError
from ..model import UniversalCodec, model_preset
from ..model.basis_decoder import BasisDecoder
from ..model.codec import CodecConfig
from ..preprocess import LogStandardize
from ..sampling import Sampling, stereographic

__all__ = ["UniversalPca", "fit_universal_pca", "pca_initialised_codec"]


@dataclass
class UniversalPca:
    """The universal PCA of a database at one sampling (module docstring, step 1)."""

    mean: np.ndarray
    """[3 n] the mean preprocessed ABRDF (pair-major, RGB inner)."""
    basis: np.ndarray
    """[k, 3 n] orthonormal principal directions."""
    scale: np.ndarray
    """[k] each component's standard deviation over the fitted texels."""
    sampling: Sampling
    """The pairs the ABRDFs were measured at."""
    sampling_name: str
    """The database entries' sampling label the fit took."""
    paths: list[str]
    """The training materials fitted (files)."""
    texels: int
    """Texels fitted."""


def fit_universal_pca(database, preprocessing: LogStandardize, components: int,
                      texels_per_material: int = 128, sampling: str | None = None,
                      seed: int = 0) -> UniversalPca:
    """Step 1 of the module docstring; ``sampling`` names the database entries' sampling
    to fit (default: the most common one)."""
    from .texel_sample import sample_texels

    sample = sample_texels(database, "train", texels_per_material, seed, sampling)
    y = preprocessing.forward(sample.values).reshape(len(sample.values), -1).astype(np.float32)
    pca = fit_pca(y, components)
    if pca.components < components:
        raise UnibtfError(f"{database}: {y.shape[0]} fitted texels give only "
                          f"{pca.components} components, fewer than the {components} "
                          f"asked for")
    scale = pca.project(y).std(axis=0)
    return UniversalPca(pca.mean, pca.basis, np.maximum(scale, 1e-6), sample.sampling,
                        str(sample.sampling_name), sample.paths, int(y.shape[0]))


def _decoder_targets(pca: UniversalPca, k: int) -> torch.Tensor:
    """[n, k + 1, 3]: the mean, then each basis function x its scale x sqrt(k)."""
    n = len(pca.sampling)
    mean = pca.mean.reshape(n, 3)
    basis = (pca.basis * (pca.scale * math.sqrt(k))[:, None]).reshape(k, n, 3)
    return torch.from_numpy(np.concatenate([mean[:, None], basis.transpose(1, 0, 2)],
                                           axis=1).astype(np.float32))


def _fit_decoder(codec: UniversalCodec, pca: UniversalPca, steps: int, lr: float,
                 progress) -> float:
    """Step 2: returns the final mean squared error of the basis values."""
    dec = codec.decoder
    assert isinstance(dec, BasisDecoder)
    s = pca.sampling
    ls = torch.as_tensor(stereographic(s.light), dtype=torch.float32)
    vs = torch.as_tensor(stereographic(s.view), dtype=torch.float32)
    m = dec.basis_size
    target = _decoder_targets(pca, m)
    unscale = torch.ones(m + 1, 1)
    unscale[1:] = math.sqrt(m)
    x = torch.cat([ls, vs], dim=-1)

    def loss_of_step(_):  # undo the 1 / sqrt(k) to compare with the targets
        return ((dec._basis_at(x) * unscale - target) ** 2).mean()

    return _adam_cosine(list(dec.net.parameters()), loss_of_step, steps, lr, "decoder",
                        progress)


def _adam_cosine(params, loss_of_step, steps: int, lr: float, stage: str, progress) -> float:
    """``steps`` Adam steps on ``loss_of_step(i)`` with a cosine decay of ``lr`` to 2 %;
    returns the last loss."""
    opt = torch.optim.Adam(params, lr=lr)
    loss = torch.zeros(())
    for i in range(steps):
        for group in opt.param_groups:
            group["lr"] = lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * i / steps)))
        loss = loss_of_step(i)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if progress is not None:
            progress(stage, i + 1, steps, float(loss.detach()))
    return float(loss.detach())


def _fitted_texels(pca: UniversalPca, preprocessing, texels_per_material: int, seed: int,
                   salt: int):
    """Per fitted material, the preprocessed values [t, n, 3] float32 of a seeded random
    ``texels_per_material`` of its texels (``salt`` tells the draws of two steps apart)."""
    from ..formats import open as open_btf

    for i, path in enumerate(pca.paths):
        btf = open_btf(path)
        total = btf.height * btf.width
        rng = np.random.default_rng([seed, i, salt])
        flat = np.sort(rng.choice(total, min(texels_per_material, total), replace=False))
        v = np.clip(np.asarray(btf.read_flat(flat), np.float32), 0.0, None)
        yield preprocessing.forward(v).astype(np.float32)


def _whitened(pca: UniversalPca, y: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """Preprocessed values [T, n, 3] -> their whitened PCA coefficients [T, M] float32,
    ``chunk`` texels at a time (bounded memory)."""
    mean = pca.mean.astype(np.float32)
    basis_t = (pca.basis / pca.scale[:, None]).T.astype(np.float32)  # [3 n, M]
    flat = y.reshape(len(y), -1)
    return np.concatenate([(flat[s:s + chunk] - mean) @ basis_t
                           for s in range(0, len(flat), chunk)])


def _whitened_coefficients(pca: UniversalPca, preprocessing, texels_per_material: int,
                           seed: int) -> torch.Tensor:
    """[T, M] whitened PCA coefficients of a seeded ``texels_per_material`` of every
    fitted material (one material at a time: bounded memory)."""
    return torch.from_numpy(np.concatenate([
        _whitened(pca, y) for y in _fitted_texels(pca, preprocessing, texels_per_material,
                                                  seed, 4)]))


def _fit_code(codec: UniversalCodec, pca: UniversalPca, preprocessing, steps: int,
              batch: int, lr: float, texels_per_material: int, seed: int,
              progress) -> float:
    """Step 4 (module docstring): the coefficient encoder and the decoder's coefficient
    MLP as an autoencoder of whitened coefficient vectors; returns the last batch's
    variance-weighted squared error per ABRDF value (preprocessed units)."""
    dec = codec.decoder
    assert isinstance(dec, BasisDecoder) and dec.coefficients is not None
    assert codec.coefficient_encoder is not None
    coeff = _whitened_coefficients(pca, preprocessing, texels_per_material, seed)
    weight = torch.from_numpy((pca.scale ** 2).astype(np.float32))
    per_value = 1.0 / pca.mean.size  # the weighted sum over M is the ABRDF's squared error
    params = [*codec.coefficient_encoder.parameters(), *dec.coefficients.parameters()]
    g = torch.Generator().manual_seed(seed)

    def loss_of_step(_):
        c = coeff[torch.randint(0, len(coeff), (batch,), generator=g)]
        err = dec.coefficients_of(codec.coefficient_encoder(c)) - c
        return (err.square() * weight).sum(dim=1).mean() * per_value

    return _adam_cosine(params, loss_of_step, steps, lr, "code", progress)


def _distil_encoder(codec: UniversalCodec, pca: UniversalPca, preprocessing,
                    steps: int, batch: int, lr: float, fractions: tuple[float, float],
                    texels_per_material: int, seed: int, progress) -> float:
    """Step 3: returns the final mean squared error of the whitened coefficients."""
    n = len(pca.sampling)
    y_np = np.concatenate(list(_fitted_texels(pca, preprocessing, texels_per_material, seed,
                                              3)))  # [T, n, 3]
    coeff = torch.from_numpy(_whitened(pca, y_np))  # [T, k]
    y = torch.from_numpy(y_np)
    inputs = torch.cat([torch.as_tensor(stereographic(pca.sampling.light), dtype=torch.float32),
                        torch.as_tensor(stereographic(pca.sampling.view), dtype=torch.float32)],
                       dim=-1)
    params = [p for net in codec.pooling_networks() for p in net.parameters()]
    g = torch.Generator().manual_seed(seed)
    lo, hi = fractions

    def loss_of_step(_):  # a random batch of texels, each seen through a random pool
        rows = torch.randint(0, len(y), (batch,), generator=g)
        frac = lo + (hi - lo) * float(torch.rand((), generator=g))
        pool = torch.randperm(n, generator=g)[:max(1, int(round(frac * n)))]
        z = codec.encode_preprocessed(y[rows][:, pool], codec.angular_weights(inputs[pool]))
        return ((z - coeff[rows]) ** 2).mean()

    return _adam_cosine(params, loss_of_step, steps, lr, "encoder", progress)


def pca_initialised_codec(database, preprocessing: LogStandardize, latent_size: int = 32,
                          model: str | CodecConfig = "cpu", encoder: str = "projection",
                          texels_per_material: int = 128,
                          sampling: str | None = None, decoder_steps: int = 3000,
                          encoder_steps: int = 3000, encoder_batch: int = 32,
                          encoder_fractions: tuple[float, float] = (0.2, 1.0),
                          lr: float = 2e-3, seed: int = 0, progress=None,
                          pca: UniversalPca | None = None, basis_size: int = 0,
                          code_steps: int = 20000, code_batch: int = 512,
                          code_lr: float = 1e-3,
                          code_texels_per_material: int = 1024) -> UniversalCodec:
    """The basis codec of the module docstring. ``model``: a preset name or config (made
    a ``basis`` decoder of ``basis_size`` functions, 0: M = k); ``encoder``:
    ``"projection"`` (the least-squares encoder of the decoder's basis: exact, no step 3)
    or ``"pooling"`` (the angular MLP + head, distilled in step 3; only with M = k);
    ``progress(stage, step, steps, loss)`` is called after every optimisation step when
    given. ``pca``: a `fit_universal_pca` of at least M components to take the leading
    ones of (one fit serves every latent size) instead of fitting one here. ``code_*``:
    step 4's Adam steps, batch, learning rate and texels per material (M > k only)."""
    config = model_preset(model, latent_size) if isinstance(model, str) else model
    if basis_size and encoder != "projection":
        raise UnibtfError("the PCA start distils a pooling encoder only for M = k "
                          "(basis_size 0); a basis_size takes encoder='projection', "
                          f"not {encoder!r}")
    config = replace(config, latent_size=int(latent_size), decoder_kind="basis",
                     basis_size=int(basis_size), encoder_kind=encoder)
    torch.manual_seed(seed)
    codec = UniversalCodec(config, preprocessing)
    t0 = time.process_time()
    shared = pca is not None  # fitted by the caller: its cost is the caller's to report
    m = config.basis_size or config.latent_size
    if pca is None:
        pca = fit_universal_pca(database, preprocessing, m, texels_per_material, sampling,
                                seed)
    elif pca.basis.shape[0] < m:
        raise UnibtfError(f"the given universal PCA has {pca.basis.shape[0]} components, "
                          f"fewer than M = {m}")
    pca = replace(pca, basis=pca.basis[:m], scale=pca.scale[:m])
    t_pca = time.process_time() - t0
    dec_err = _fit_decoder(codec, pca, decoder_steps, lr, progress)
    enc_err = None if encoder == "projection" else _distil_encoder(
        codec, pca, preprocessing, encoder_steps, encoder_batch, lr, encoder_fractions,
        texels_per_material, seed, progress)
    code_err = None if not config.basis_size else _fit_code(
        codec, pca, preprocessing, code_steps, code_batch, code_lr, code_texels_per_material,
        seed, progress)
    codec.training_record = {
        "init": "universal PCA (unibtf.train.pca_init)",
        "pca_materials": len(pca.paths), "pca_texels": pca.texels,
        "pca_sampling": pca.sampling_name,
        "pca_cpu_seconds": None if shared else round(t_pca, 1),
        "decoder_fit_steps": decoder_steps, "decoder_fit_mse": dec_err,
        "encoder": encoder,
        "encoder_distil_steps": 0 if enc_err is None else encoder_steps,
        "encoder_distil_mse": enc_err,
        "basis_size": m,
        "code_fit_steps": code_steps if config.basis_size else 0,
        "code_fit_mse": code_err,
        "cpu_seconds": round(time.process_time() - t0, 1), "seed": seed}
    return codec.eval()
