"""The PCA-initialised basis codec (`unibtf.train.pca_init`): the universal PCA of a tiny
database, the basis decoder fitted to it (decoding whitened PCA coefficients gives the
PCA reconstruction), the encoder distilled to those coefficients, the record; bad
selections are refused with one line; the codec fine-tunes through the trainer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf.errors import UnibtfError
from unibtf.model import UniversalCodec
from unibtf.model.codec import CodecConfig
from unibtf.preprocess import LogStandardize
from unibtf.sampling import stereographic
from unibtf.train.pca_init import fit_universal_pca, pca_initialised_codec

PRE = LogStandardize(eps=1e-3, mu=-3.0, sigma=1.2)
SMALL = CodecConfig(latent_size=4, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=48, decoder_layers=3)


def _training_values(pca):
    from unibtf.formats import open as open_btf

    ys = [PRE.forward(np.clip(np.asarray(open_btf(p).read_flat(np.arange(36)), np.float32),
                              0, None)) for p in pca.paths]
    return np.concatenate(ys)  # [T, n, 3]


def test_universal_pca_is_orthonormal_and_whitened(tiny_database):
    pca = fit_universal_pca(tiny_database, PRE, 4, texels_per_material=36)
    assert len(pca.paths) == 4 and pca.texels == 4 * 36 and len(pca.sampling) == 49
    np.testing.assert_allclose(pca.basis @ pca.basis.T, np.eye(4), atol=1e-8)
    y = _training_values(pca).reshape(144, -1)
    c = (y - pca.mean) @ pca.basis.T
    np.testing.assert_allclose(c.std(axis=0), pca.scale, rtol=1e-4)
    assert np.all(np.diff(pca.scale) <= 1e-9)  # leading components first


def test_the_initialised_codec_reproduces_the_pca(tiny_database):
    torch.set_num_threads(1)
    codec = pca_initialised_codec(tiny_database, PRE, 4, model=SMALL, texels_per_material=36,
                                  decoder_steps=600, encoder_steps=600, lr=3e-3)
    assert codec.config.decoder_kind == "basis" and codec.latent_size == 4
    rec = codec.training_record
    assert rec["pca_materials"] == 4 and rec["decoder_fit_steps"] == 600
    pca = fit_universal_pca(tiny_database, PRE, 4, texels_per_material=36)
    y = _training_values(pca)
    flat = y.reshape(len(y), -1)
    z = ((flat - pca.mean) @ pca.basis.T / pca.scale).astype(np.float32)
    y_pca = pca.mean + (z * pca.scale) @ pca.basis
    s = pca.sampling
    ls = torch.as_tensor(stereographic(s.light), dtype=torch.float32)
    vs = torch.as_tensor(stereographic(s.view), dtype=torch.float32)
    from unibtf.encode import decode_at_pairs

    with torch.no_grad():
        y_dec = decode_at_pairs(codec.decoder, torch.from_numpy(z), ls, vs).numpy()
    signal = np.mean((y_pca - pca.mean) ** 2)
    assert np.mean((y_dec.reshape(len(y), -1) - y_pca) ** 2) < 0.05 * signal
    values = np.clip(PRE.inverse(y), 0, None)
    z_enc = codec.encode(values, s.light, s.view)
    assert np.mean((z_enc - z) ** 2) < 0.2 * np.mean(z ** 2)  # whitened: mean z^2 = 1


def test_bad_selections_are_refused(tiny_database):
    with pytest.raises(UnibtfError, match="no training material has sampling 'rings81'"):
        fit_universal_pca(tiny_database, PRE, 4, sampling="rings81")
    with pytest.raises(UnibtfError, match="only .* components, fewer than the 500 asked for"):
        fit_universal_pca(tiny_database, PRE, 500, texels_per_material=36)


def test_the_trainer_fine_tunes_it(tiny_database, tmp_path):
    from unibtf.train import train

    codec = pca_initialised_codec(tiny_database, PRE, 4, model=SMALL, texels_per_material=8,
                                  decoder_steps=20, encoder_steps=20)
    codec.save(tmp_path / "init.safetensors")
    tuned = train(tiny_database, tmp_path / "run", init=tmp_path / "init.safetensors",
                  steps=10, progress=False, batch_size=8, encoder_pairs=24, loss_pairs=1 << 20,
                  validation_interval=10, validation_texels=8, final_validation_texels=8)
    assert tuned.config.decoder_kind == "basis"
    assert tuned.training_record["parent"]["preprocessing"] == PRE.to_dict()
    assert isinstance(UniversalCodec.load(tmp_path / "run" / "model.safetensors").decoder,
                      type(codec.decoder))


def test_the_pooling_encoder_can_be_distilled_instead(tiny_database):
    torch.set_num_threads(1)
    codec = pca_initialised_codec(tiny_database, PRE, 4, model=SMALL, encoder="pooling",
                                  texels_per_material=36, decoder_steps=50,
                                  encoder_steps=400, lr=3e-3)
    rec = codec.training_record
    assert codec.config.encoder_kind == "pooling" and rec["encoder_distil_steps"] == 400
    assert rec["encoder_distil_mse"] < 0.5  # whitened targets: predicting 0 scores 1


def test_a_non_linear_code_over_more_functions_than_floats(tiny_database, tmp_path):
    """k = 2 floats over M = 6 functions: the code's autoencoder trains on the whitened
    coefficients, and the codec encodes (projection, then the coefficient encoder) and
    decodes well below the mean ABRDF's error, saved and loaded alike."""
    torch.set_num_threads(1)
    codec = pca_initialised_codec(tiny_database, PRE, 2, model=SMALL, texels_per_material=36,
                                  decoder_steps=600, lr=3e-3, basis_size=6, code_steps=800,
                                  code_batch=64, code_lr=3e-3, code_texels_per_material=36)
    rec = codec.training_record
    assert codec.config.basis_size == 6 and rec["basis_size"] == 6
    assert rec["code_fit_steps"] == 800 and codec.coefficient_encoder is not None
    pca = fit_universal_pca(tiny_database, PRE, 6, texels_per_material=36)
    y = _training_values(pca)  # [T, n, 3]
    signal = float(np.mean((y.reshape(len(y), -1) - pca.mean) ** 2))  # the mean's error
    assert rec["code_fit_mse"] < 0.5 * signal
    s = pca.sampling
    values = np.clip(PRE.inverse(y), 0, None)
    z = codec.encode(values, s.light, s.view)
    assert z.shape == (len(y), 2)
    ls, vs = np.repeat(s.light[None], len(y), 0), np.repeat(s.view[None], len(y), 0)
    rgb = codec.decode(np.repeat(z, len(s), 0), ls.reshape(-1, 3), vs.reshape(-1, 3))
    err = float(np.mean((PRE.forward(np.clip(rgb, 0, None)).reshape(y.shape) - y) ** 2))
    assert err < 0.5 * signal
    codec.save(tmp_path / "nl.safetensors")
    back = UniversalCodec.load(tmp_path / "nl.safetensors")
    np.testing.assert_allclose(back.encode(values, s.light, s.view), z, rtol=1e-5, atol=1e-5)
    with pytest.raises(UnibtfError, match="a basis_size takes encoder=.projection."):
        pca_initialised_codec(tiny_database, PRE, 2, model=SMALL, encoder="pooling",
                              basis_size=6)
