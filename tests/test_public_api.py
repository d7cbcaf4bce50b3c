"""docs/api.md, called exactly as written: the public names keep working, also after
every CLI module (and so every submodule) has been imported."""

import numpy as np
import torch

import unibtf
from unibtf.cli import build_parser


def test_spec8_calls_work_as_written(tmp_path):
    build_parser()  # imports every subcommand module
    assert callable(unibtf.open) and callable(unibtf.describe) and callable(unibtf.encode_btf)
    s = unibtf.Sampling.ubo2014()
    assert len(s) == 22801 and s.light.shape == (22801, 3) and (s.view[:, 2] >= 0).all()
    s = unibtf.Sampling.rings81()
    assert len(s) == 6561
    m = unibtf.synth.make_material("fabric", index=3, texels=4, sampling=s)
    assert (m.height, m.width, m.sampling) == (4, 4, s)
    assert m.abrdf(1, 2).shape == (6561, 3) and m.abrdf(1, 2).dtype == np.float32
    assert m.texels(np.array([0, 3]), np.array([1, 2])).shape == (2, 6561, 3)
    assert m.image(5).shape == (4, 4, 3)
    from unibtf.formats.container import write_container

    btf = unibtf.open(write_container(tmp_path / "m.h5", m))
    assert np.array_equal(btf.abrdf(1, 2), m.abrdf(1, 2))
    assert issubclass(unibtf.BtfFormatError, Exception)

    codec = unibtf.load_default_codec()
    assert codec.latent_size == 32 and isinstance(codec.decoder, torch.nn.Module)
    path = codec.save(tmp_path / "c.safetensors")
    codec2 = unibtf.UniversalCodec.load(path)
    values = m.texels(np.arange(4), np.arange(4))  # (4, n, 3)
    y = codec.preprocess(values)
    np.testing.assert_allclose(codec.postprocess(y), values, rtol=1e-4, atol=1e-6)
    z = codec.encode(values, s.light, s.view)
    assert z.shape == (4, 32) and isinstance(z, np.ndarray)
    np.testing.assert_array_equal(codec2.encode(values, s.light, s.view), z)
    zt = codec.encode(torch.from_numpy(values), s.light, s.view)
    assert isinstance(zt, torch.Tensor)
    rgb = codec.decode(z, s.light[:4], s.view[:4])
    assert rgb.shape == (4, 3) and np.isfinite(rgb).all()
    lat = unibtf.encode_btf(codec, m)
    assert lat.shape == (4, 4, 32)
    np.testing.assert_allclose(lat.reshape(16, 32)[[0, 5, 10, 15]], z, rtol=1e-4, atol=1e-5)
