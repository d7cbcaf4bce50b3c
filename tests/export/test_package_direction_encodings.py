"""Material packages of a basis decoder with the other direction encodings (``half``,
``fourier``): the manifest records the encoding and L, the Python reader decodes with it
(`MaterialPackage.decode`, `build_codec`, ``unibtf decode PKG``) against the torch
definition, and refuses, in one line naming package.json, a damaged encoding record, a
first layer that does not take its features, the concatenating decoder with another
encoding and a codec.config that disagrees; a package without the key (written before
it) is stereographic."""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import test_basis_exports as exports
from test_basis_exports import (
    ENCODED_CASES,
    K,
    assert_damage_is_refused,
    basis_codec,
    edit_manifest,
    export_package,
)

from basis_codecs import hemisphere, reference_decode
from unibtf.errors import UnibtfError
from unibtf.export.package import export_material, load_material_package

encoded_codec = functools.partial(exports.encoded_codec, seed=5)


@pytest.mark.parametrize("encoding,frequencies,basis_size", ENCODED_CASES)
def test_package_records_the_encoding_and_decodes_with_it(tmp_path, encoding, frequencies,
                                                          basis_size):
    codec = encoded_codec(encoding, frequencies, basis_size)
    out = export_package(tmp_path, codec)
    m = json.loads((out / "package.json").read_text())
    width = (8 if encoding == "half" else 4) * (1 + 2 * frequencies)
    assert (m["direction_encoding"], m["direction_frequencies"]) == (encoding, frequencies)
    assert "max(1 + d.z, 1e-6)" in m["direction_features"]
    assert f"the {width} direction features" in m["decoder_input"]
    assert m["layers"][0]["in"] == width == m["decoder_texture"]["layers"][0]["in_padded"]
    pkg = load_material_package(out)
    assert (pkg.direction_encoding, pkg.direction_frequencies) == (encoding, frequencies)
    rng = np.random.default_rng(7)
    lat = rng.normal(0, 1.5, (400, K)).astype(np.float32)
    light, view = hemisphere(rng, 400, 0.02), hemisphere(rng, 400, 0.02)
    light[0] = view[0] = [0, 0, 1]  # the r <= 1e-9 guard
    want = reference_decode(codec, lat, light, view)
    assert want.std() > 0.05
    np.testing.assert_allclose(pkg.decode(lat, light, view), want, rtol=1e-5, atol=1e-6)
    rebuilt = pkg.build_codec()
    assert (rebuilt.config.direction_encoding, rebuilt.config.direction_frequencies) == (
        encoding, frequencies)
    np.testing.assert_array_equal(reference_decode(rebuilt, lat, light, view), want)
    # without codec.config the reader builds the same decoder from the manifest alone
    del m["codec"]
    (out / "package.json").write_text(json.dumps(m))
    np.testing.assert_array_equal(
        reference_decode(load_material_package(out).build_codec(), lat, light, view), want)


def test_stereographic_packages_say_so_and_old_ones_still_load(tmp_path, codec8, latents8):
    basis = export_package(tmp_path, basis_codec(0, seed=5), "basis")
    mlp = export_material(codec8, latents8, tmp_path / "mlp", onnx=False)
    for out in (basis, mlp):
        mpath = out / "package.json"
        m = json.loads(mpath.read_text())
        assert m["direction_encoding"] == "stereographic"
        assert not {"direction_frequencies", "direction_features"} & set(m)
        del m["direction_encoding"]  # as written before the key existed
        mpath.write_text(json.dumps(m))
        pkg = load_material_package(out)
        assert pkg.direction_encoding == "stereographic"
        assert pkg.build_codec().config.direction_encoding == "stereographic"


@pytest.mark.parametrize("damage, message", [
    (lambda m: m.update(direction_encoding="spherical"),
     r"direction_encoding must be one of \['fourier', 'half', 'stereographic'\], got 'spherical'"),
    (lambda m: m.pop("direction_frequencies"),
     "direction_frequencies must be an integer in \\[0, 16\\] for the 'half' encoding, got None"),
    (lambda m: m.update(direction_frequencies=3),
     r"do not take 56 inputs \(the 'half' encoding's, L = 3\) to 3 \(M \+ 1\) = 33 outputs"),
    (lambda m: m.update(direction_encoding="fourier"), "do not take 20 inputs"),
    (lambda m: m.update(direction_encoding="stereographic"), "do not take 4 inputs to"),
    (lambda m: m.update(direction_frequencies=True), "direction_frequencies must be an integer"),
])
def test_damaged_encoding_record_is_an_error_naming_the_manifest(tmp_path, damage, message):
    assert_damage_is_refused(export_package(tmp_path, encoded_codec("half", 2)), damage,
                             message)


def test_concatenating_decoder_with_another_encoding_is_refused(tmp_path, codec8, latents8):
    out = export_material(codec8, latents8, tmp_path / "pkg", onnx=False)
    edit_manifest(out, lambda m: m.update(direction_encoding="half", direction_frequencies=2))
    with pytest.raises(UnibtfError, match="the concatenating 'mlp' decoder takes only the "
                                          "'stereographic' direction encoding, not 'half'"):
        load_material_package(out)


def test_codec_config_of_another_encoding_is_refused(tmp_path):
    out = export_package(tmp_path, encoded_codec("half", 2))
    edit_manifest(out, lambda m: m["codec"]["config"].update(direction_frequencies=3))
    with pytest.raises(UnibtfError, match=r"codec.config \(k = 10, half, L = 3, basis\) does "
                                          r"not describe the package's half \(L = 2\) basis"
                       ) as e:
        load_material_package(out).build_codec()
    assert "\n" not in str(e.value)


def test_cli_decodes_a_half_encoded_package(tmp_path):
    from unibtf.cli import main
    from unibtf.sampling import directions_from_degrees

    codec = encoded_codec("half", 2)
    out = export_package(tmp_path, codec)
    assert main(["decode", str(out), "--light", "45", "0", "--view", "30", "90",
                 "-o", str(tmp_path / "img.npy")]) == 0
    got = np.load(tmp_path / "img.npy").reshape(30, 3)
    light = np.broadcast_to(directions_from_degrees(45.0, 0.0), (30, 3)).astype(np.float32)
    view = np.broadcast_to(directions_from_degrees(30.0, 90.0), (30, 3)).astype(np.float32)
    want = reference_decode(codec, load_material_package(out).latents.reshape(30, K), light,
                            view)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
