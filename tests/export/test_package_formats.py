"""Material packages in every latent format: byte counts equal to the files on disk, the
same image from the Python, torch and ONNX decoders within each format's bound, damaged
layers named, older packages still read, and the CLI (export --latents, info, decode and
render of a package folder)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from test_latent_formats import fixed_map

from unibtf.cli import main
from unibtf.encode import decode_latents as decode_maps
from unibtf.errors import UnibtfError
from unibtf.export.latent_formats import LATENT_FORMATS, decode_latents, encode_latents
from unibtf.export.package import describe_package, export_material, load_material_package
from unibtf.formats.container import write_container
from unibtf.latent_io import write_latents
from unibtf.sampling import directions_from_degrees

IMAGE_RMSE_BOUND = {"float32": 0.0, "float16": 1e-3, "uint8": 5e-3, "uint4": 0.05, "bc7": 0.15}
"""Relative RMSE of an image decoded from each format against the float32 latents' image
(codec8 of conftest, `fixed_map` 6 x 5 x 8; measured 0, 7.7e-5, 2.8e-3, 0.029, 0.105 on
12 x 12, bounds above those)."""


def _rel_rmse(a, b):
    return float(np.sqrt(((a - b) ** 2).mean()) / np.sqrt((b ** 2).mean()))


@pytest.mark.parametrize("name", list(LATENT_FORMATS))
def test_package_in_each_format(tmp_path, codec8, random_btf, name):
    import onnxruntime as ort

    x = fixed_map(random_btf.height, random_btf.width, 8)  # 6 x 5 texels
    out = export_material(codec8, x, tmp_path / "pkg", reference_btf=random_btf,
                          latent_format=name)
    m = json.loads((out / "package.json").read_text())
    rec = m["latent_format"]
    assert rec["name"] == name and rec["file"] == LATENT_FORMATS[name].file
    on_disk = {p.relative_to(out).as_posix(): p.stat().st_size
               for p in out.rglob("*") if p.is_file() and p.name != "package.json"}
    assert {f: r["bytes"] for f, r in m["files"].items()} == on_disk  # every file's bytes
    assert rec["bytes"] == on_disk[rec["file"]] == sum(r["bytes"] for r in rec["layers"])
    assert rec["bytes_per_texel"] == rec["bytes"] / (6 * 5)
    assert [f for f in on_disk if f.startswith("latents_")] == [rec["file"]]
    assert m["source_btf"]["raw_float16_bytes"] == 6 * 5 * len(random_btf.sampling) * 3 * 2

    pkg = load_material_package(out)
    assert pkg.latent_format == name
    np.testing.assert_array_equal(pkg.latents, decode_latents(*encode_latents(x, name)))
    # one image three ways: numpy (package), torch (codec and build_codec), ONNX
    light, view = directions_from_degrees(30, 45), directions_from_degrees(20, 200)
    z = pkg.latents.reshape(-1, 8)
    li, vi = np.tile(light, (len(z), 1)), np.tile(view, (len(z), 1))
    want = codec8.decode(z, li, vi)
    np.testing.assert_allclose(pkg.decode(z, li, vi), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pkg.build_codec().decode(z, li, vi), want, rtol=1e-5, atol=1e-6)
    sess = ort.InferenceSession(str(out / "decoder.onnx"), providers=["CPUExecutionProvider"])
    rgb = sess.run(None, {"latents": z, "light": li.astype(np.float32),
                          "view": vi.astype(np.float32)})[0]
    np.testing.assert_allclose(rgb, want, rtol=1e-4, atol=1e-5)
    # ... within the format's bound of the float32 latents' image
    ref = decode_maps(codec8, x, light, view).reshape(-1, 3)
    err = _rel_rmse(want, ref)
    assert err <= IMAGE_RMSE_BOUND[name]
    assert (err > 0) == (name != "float32")


def test_damaged_layer_in_a_package_is_named(tmp_path, codec8):
    out = export_material(codec8, fixed_map(8, 8, 8), tmp_path / "pkg", onnx=False,
                          latent_format="bc7")
    f = out / "latents_bc7.bin"
    data = bytearray(f.read_bytes())
    data[len(data) // 2 + 1] ^= 0x0F  # layer 1 of 2
    f.write_bytes(bytes(data))
    with pytest.raises(UnibtfError, match=r"latents_bc7\.bin: checksum mismatch \(corrupted\)$"):
        load_material_package(out)
    mpath = out / "package.json"
    m = json.loads(mpath.read_text())  # a manifest that vouches for the damaged file ...
    m["files"]["latents_bc7.bin"]["sha256"] = hashlib.sha256(data).hexdigest()
    mpath.write_text(json.dumps(m))
    with pytest.raises(UnibtfError, match=r"latents_bc7\.bin: layer 1 of 2 \(bc7\): checksum "
                                          r"mismatch \(corrupted\)$"):  # ... the layer's does not
        load_material_package(out)
    f.write_bytes(bytes(data[:-16]))
    with pytest.raises(UnibtfError, match=r"latents_bc7\.bin: 112 bytes, expected 128 "
                                          r"\(truncated or corrupted\)"):
        load_material_package(out)


def test_package_written_before_latent_formats_still_reads(tmp_path, codec8, latents8):
    out = export_material(codec8, latents8, tmp_path / "pkg", onnx=False)
    m = json.loads((out / "package.json").read_text())
    del m["latent_format"]  # the old layout: float32 and a half copy, no record
    half = np.fromfile(out / "latents_f32.bin", "<f4").astype("<f2").tobytes()
    (out / "latents_f16.bin").write_bytes(half)
    m["files"]["latents_f16.bin"] = {"bytes": len(half), "sha256": hashlib.sha256(half).hexdigest()}
    (out / "package.json").write_text(json.dumps(m))
    pkg = load_material_package(out)
    assert pkg.latent_format == "float32"
    np.testing.assert_array_equal(pkg.latents, latents8)
    assert describe_package(out)["latent_bytes"] == 6 * 7 * 8 * 6  # f32 + f16 files


def test_cli_export_info_decode_render(tmp_path, random_btf, codec8, capsys):
    model = codec8.save(tmp_path / "model.safetensors") or tmp_path / "model.safetensors"
    btf_path = write_container(tmp_path / "m.h5", random_btf)
    pkg = tmp_path / "pkg"
    assert main(["export", str(btf_path), "--model", str(model), "-o", str(pkg), "--no-progress",
                 "--no-onnx", "--latents", "uint8"]) == 0
    capsys.readouterr()
    assert main(["info", str(pkg)]) == 0
    text = capsys.readouterr().out
    raw = 6 * 5 * len(random_btf.sampling) * 6
    decoder = (pkg / "decoder.bin").stat().st_size
    assert "latent_format: uint8" in text and "latent_bytes_per_texel: 8.0" in text
    assert f"latent_bytes: {6 * 5 * 8}\n" in text
    total = sum(p.stat().st_size for p in pkg.rglob("*")
                if p.is_file() and p.name != "package.json")
    assert f"total_bytes: {total}\n" in text
    assert f"compression_ratio: {raw / (240 + decoder):.1f} : 1" in text
    assert f"{raw / 240:.1f} : 1 latents alone" in text
    # decode: the package's latents with its own decoder (no --model)
    loaded = load_material_package(pkg)
    assert main(["decode", str(pkg), "--light", "45", "0", "--view", "30", "90",
                 "-o", str(tmp_path / "img.npy")]) == 0
    want = decode_maps(codec8, loaded.latents, directions_from_degrees(45, 0),
                       directions_from_degrees(30, 90))
    np.testing.assert_allclose(np.load(tmp_path / "img.npy"), want, rtol=1e-5, atol=1e-6)
    assert main(["decode", str(pkg), "--texel", "2", "3", "--sampling", str(btf_path),
                 "-o", str(tmp_path / "t.npy")]) == 0
    assert np.load(tmp_path / "t.npy").shape == (len(random_btf.sampling), 3)
    # render: the package renders as its latents written to a file with the same model
    lat_file = write_latents(tmp_path / "lat.npy", loaded.latents)
    args = ["--width", "24", "--height", "16", "--no-progress", "--no-mip"]
    assert main(["render", str(pkg), "-o", str(tmp_path / "a.png")] + args) == 0
    assert main(["render", str(lat_file), "--model", str(model), "-o", str(tmp_path / "b.png")]
                + args) == 0
    from PIL import Image

    a, b = (np.asarray(Image.open(tmp_path / f"{n}.png"), np.int16) for n in "ab")
    assert a.shape[:2] == (16, 24) and a.std() > 0
    assert np.abs(a - b).max() <= 1
    capsys.readouterr()
    assert main(["render", str(pkg), "--compare", "-o", str(tmp_path / "c.png")] + args) == 2
    assert "a material package holds no BTF to compare with" in capsys.readouterr().err


def test_cli_format_choices_are_the_library_formats():
    from unibtf.cli.export import Export

    assert Export.__dataclass_fields__["latents"].metadata["choices"] == list(LATENT_FORMATS)
