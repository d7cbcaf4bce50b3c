import numpy as np

from unibtf.cli import main
from unibtf.encode import encode_btf
from unibtf.formats.container import write_container
from unibtf.latent_io import read_latents


def test_encode_and_decode_commands(tmp_path, codec, smooth_btf, capsys):
    model = tmp_path / "model.safetensors"
    codec.save(model)
    src = write_container(tmp_path / "m.h5", smooth_btf)
    out = tmp_path / "lat.exr"
    assert main(["encode", str(src), "--model", str(model), "-o", str(out), "--no-progress"]) == 0
    assert "full path" in capsys.readouterr().out
    lat, meta = read_latents(out)
    np.testing.assert_allclose(lat, encode_btf(codec, smooth_btf), rtol=1e-6, atol=1e-7)
    assert meta["encode"]["path"] == "full" and meta["height"] == 9

    assert main(["decode", str(out), "--model", str(model), "--light", "30", "0", "--view", "0",
                 "0", "-o", str(tmp_path / "img.exr")]) == 0
    assert main(["decode", str(out), "--model", str(model), "--texel", "2", "3",
                 "--sampling", str(src), "-o", str(tmp_path / "ab.npy")]) == 0
    ab = np.load(tmp_path / "ab.npy")
    s = smooth_btf.sampling
    ref = codec.decode(np.repeat(lat[2, 3][None], len(s), 0), s.light, s.view)
    np.testing.assert_allclose(ab, ref, rtol=1e-5, atol=1e-6)

    assert main(["decode", str(out), "--model", str(model), "--texel", "20", "3",
                 "-o", str(tmp_path / "x.npy")]) == 2
    assert "outside" in capsys.readouterr().err


def test_encode_command_reports_the_subset_path(tmp_path, codec, smooth_btf, capsys):
    model = tmp_path / "model.safetensors"
    codec.save(model)
    src = write_container(tmp_path / "m.h5", smooth_btf)
    assert main(["encode", str(src), "--model", str(model), "--mode", "subset", "-o",
                 str(tmp_path / "lat.npy"), "--no-progress"]) == 0
    assert "subset path: 17 of 169 pairs" in capsys.readouterr().out
