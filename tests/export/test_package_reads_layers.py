"""Packages of a basis decoder whose output layer reads its last N hidden layers
(``CodecConfig.decoder_reads_layers``, a material-adapted codec's: wider later hidden
layers, `unibtf.model.basis_decoder.hidden_widths`): the shipped k = 256 adapted to 32 at
N = 1 and 2 is written, read back (`build_decoder`, `build_codec`) and decodes as the
codec; N comes from the manifest's codec config, or from the widths in a package without
one; widths that fit no N keep the reader's error; and a model that ``unibtf encode
--adapt`` wrote at N = 2 is found by ``decode``, ``export`` and ``render``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_basis_exports import edit_manifest

import unibtf
from basis_codecs import hemisphere, shipped_k256_adapted, small_basis_codec
from unibtf.errors import UnibtfError
from unibtf.export.package import export_material, load_material_package

SHIPPED_WIDTHS = {1: [(40, 512), (512, 512), (512, 99)],
                  2: [(40, 512), (512, 710), (710, 99)]}
"""(in, out) of the shipped k = 256 adapted to 32 reading N = 1 or 2 hidden layers."""


def _rows(n: int, k: int, seed: int):
    """Whitened latents (n, k) and upper-hemisphere light and view (n, 3), float32."""
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 1, (n, k)).astype(np.float32), hemisphere(rng, n, 0.05),
            hemisphere(rng, n, 0.05))


def _package(tmp_path, codec, name="pkg"):
    maps = np.random.default_rng(3).normal(0, 1, (8, 8, codec.latent_size)).astype(np.float32)
    return export_material(codec, maps, tmp_path / name, onnx=False)


@pytest.mark.parametrize("reads", [1, 2])
def test_package_of_the_adapted_shipped_k256_loads_back_and_decodes_identically(tmp_path,
                                                                                reads):
    codec = shipped_k256_adapted(reads)
    out = _package(tmp_path, codec)
    pkg = load_material_package(out)
    assert [(r["in"], r["out"]) for r in pkg.manifest["layers"]] == SHIPPED_WIDTHS[reads]
    assert pkg.manifest["codec"]["config"]["decoder_reads_layers"] == reads
    assert pkg.decoder_reads_layers == reads
    z, light, view = _rows(300, 32, seed=reads)
    want = codec.decode(z, light, view)
    assert want.std() > 1e-2
    np.testing.assert_allclose(pkg.decode(z, light, view), want, rtol=1e-5, atol=1e-6)
    dec = pkg.build_decoder()
    assert dec.reads_layers == reads
    for a, b in zip(dec.state_dict().values(), codec.decoder.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    rebuilt = pkg.build_codec()
    assert rebuilt.config == codec.config
    np.testing.assert_array_equal(rebuilt.decode(z, light, view), want)


def test_a_package_without_a_config_takes_n_from_the_widths(tmp_path):
    codec = shipped_k256_adapted(2)
    out = _package(tmp_path, codec)
    edit_manifest(out, lambda m: m.pop("codec"))
    pkg = load_material_package(out)
    assert pkg.decoder_reads_layers == 2
    rebuilt = pkg.build_codec()
    assert rebuilt.config.decoder_reads_layers == 2
    z, light, view = _rows(200, 32, seed=5)
    np.testing.assert_array_equal(rebuilt.decode(z, light, view), codec.decode(z, light, view))


def test_a_config_that_does_not_describe_the_widths_is_an_error_naming_the_package(tmp_path):
    out = _package(tmp_path, shipped_k256_adapted(2))

    def reads(n):
        def edit(m):
            m["codec"]["config"]["decoder_reads_layers"] = n
        return edit

    edit_manifest(out, reads(1))
    with pytest.raises(UnibtfError, match=r"are not a unibtf decoder \(equal hidden widths\)"):
        load_material_package(out).build_codec()
    edit_manifest(out, reads(3))
    with pytest.raises(UnibtfError, match="can read 1 to 2 hidden layers, got 3") as e:
        load_material_package(out).build_decoder()
    assert str(out / "package.json") in str(e.value) and "\n" not in str(e.value)
    edit_manifest(out, reads("2"))
    with pytest.raises(UnibtfError, match="codec.config.decoder_reads_layers must be an "
                                          "integer"):
        load_material_package(out).build_decoder()


def test_widths_that_fit_no_n_keep_the_readers_error(tmp_path):
    """A basis MLP 4 -> 24 -> 31 -> 33 (31: neither 24 nor 24 + carried_width) in a
    package without a codec config: inferred N = 1, and the widths named."""
    codec = small_basis_codec(0, 10, 3, mu=-1.2, sigma=1.1)
    codec.decoder.net = torch.nn.Sequential(
        torch.nn.Linear(4, 24), torch.nn.ReLU(), torch.nn.Linear(24, 31), torch.nn.ReLU(),
        torch.nn.Linear(31, 33))
    out = _package(tmp_path, codec)
    edit_manifest(out, lambda m: m.pop("codec"))
    pkg = load_material_package(out)
    assert pkg.decoder_reads_layers == 1
    with pytest.raises(UnibtfError, match=r"\(31, 24\).* are not a unibtf decoder \(equal "
                                          r"hidden widths\)"):
        pkg.build_codec()


def test_decode_export_and_render_find_a_reads2_model_written_by_encode_adapt(tmp_path, capsys):
    """``unibtf encode --adapt 2 --adapt-layers 2`` of a small universal codec (2 x 24,
    k = 12: the earlier layer carried as a projection, 24 + 18 units): the model beside the
    latents loads as written, and ``decode``, ``export`` and ``render`` (of the latents and
    of the package) take it without --model."""
    from unibtf import Sampling, synth
    from unibtf.cli import main
    from unibtf.encode import adapted_model_path
    from unibtf.formats.container import write_container
    from unibtf.latent_io import read_latents
    from unibtf.render.tonemap import read_exr
    from unibtf.sampling import directions_from_degrees

    universal = small_basis_codec(0, 12, 7, mu=-1.2, sigma=1.1, encoder_kind="projection")
    universal.save(tmp_path / "universal.safetensors")
    material = synth.make_material("fabric", 12, texels=8, sampling=Sampling.rings81())
    src = write_container(tmp_path / "m.h5", material)
    lat_path = tmp_path / "lat.npy"
    assert main(["encode", str(src), "--model", str(tmp_path / "universal.safetensors"),
                 "--adapt", "2", "--adapt-layers", "2", "-o", str(lat_path),
                 "--no-progress"]) == 0
    assert "its output layer reading the last 2 hidden layers" in capsys.readouterr().out
    adapted = unibtf.UniversalCodec.load(adapted_model_path(lat_path))
    assert adapted.config.decoder_reads_layers == 2
    assert [tuple(l.weight.shape) for l in adapted.decoder.linear_layers()] == [
        (24, 4), (42, 24), (9, 42)]
    lat, _ = read_latents(lat_path)

    assert main(["decode", str(lat_path), "--light", "45", "0", "--view", "30", "90",
                 "-o", str(tmp_path / "img.npy")]) == 0
    light = np.broadcast_to(directions_from_degrees(45.0, 0.0), (64, 3)).astype(np.float32)
    view = np.broadcast_to(directions_from_degrees(30.0, 90.0), (64, 3)).astype(np.float32)
    want = adapted.decode(lat.reshape(64, 2), light, view)
    np.testing.assert_allclose(np.load(tmp_path / "img.npy").reshape(64, 3), want,
                               rtol=1e-5, atol=1e-6)

    assert main(["export", str(lat_path), "-o", str(tmp_path / "pkg"), "--no-onnx"]) == 0
    pkg = load_material_package(tmp_path / "pkg")
    assert pkg.build_codec().config == adapted.config
    np.testing.assert_allclose(pkg.decode(pkg.latents.reshape(64, 2), light, view),
                               adapted.decode(pkg.latents.reshape(64, 2), light, view),
                               rtol=1e-5, atol=1e-6)

    size = ["--width", "24", "--height", "16", "--no-progress", "--no-mip"]
    renders = {}
    for name, args in [("found", [str(lat_path)]),
                       ("given", [str(lat_path), "--model", str(adapted_model_path(lat_path))]),
                       ("package", [str(tmp_path / "pkg")])]:
        assert main(["render", *args, "-o", str(tmp_path / f"{name}.exr"), *size]) == 0
        renders[name] = read_exr(tmp_path / f"{name}.exr")
    assert renders["found"].std() > 0
    np.testing.assert_array_equal(renders["found"], renders["given"])
    np.testing.assert_allclose(renders["package"], renders["given"], rtol=1e-5, atol=1e-6)
