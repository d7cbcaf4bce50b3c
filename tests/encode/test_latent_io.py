import numpy as np
import pytest

from unibtf import UnibtfError
from unibtf.latent_io import channel_names, read_latents, write_latents, write_rgb_image


@pytest.mark.parametrize("suffix", [".exr", ".npy", ".safetensors"])
def test_latent_maps_round_trip_bit_exactly_with_metadata(tmp_path, suffix):
    lat = np.random.default_rng(0).normal(size=(7, 5, 32)).astype(np.float32)
    path = write_latents(tmp_path / f"m{suffix}", lat, {"material": "fabric12", "k": 32})
    back, meta = read_latents(path)
    assert np.array_equal(back, lat)
    assert meta["material"] == "fabric12" and meta["latent_size"] == 32


def test_exr_channel_names_sort_in_latent_order(tmp_path):
    names = channel_names(128)
    assert names[0] == "latent.000" and names[-1] == "latent.127" and sorted(names) == names
    import OpenEXR

    lat = np.arange(3 * 4 * 12, dtype=np.float32).reshape(3, 4, 12)
    path = write_latents(tmp_path / "m.exr", lat)
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        assert sorted(ch) == channel_names(12)
        assert np.array_equal(ch["latent.011"].pixels, lat[:, :, 11])


def test_bad_latents_write_nothing_and_bad_files_name_themselves(tmp_path):
    lat = np.zeros((2, 2, 4), np.float32)
    lat[1, 1, 2] = np.nan
    with pytest.raises(UnibtfError, match="NaN"):
        write_latents(tmp_path / "x.exr", lat)
    with pytest.raises(UnibtfError, match="unknown latent-map file kind"):
        write_latents(tmp_path / "x.png", np.zeros((2, 2, 4)))
    assert list(tmp_path.iterdir()) == []
    junk = tmp_path / "junk.exr"
    junk.write_bytes(b"not an exr")
    with pytest.raises(UnibtfError, match="junk.exr"):
        read_latents(junk)


def test_rgb_images_are_written_linear_or_srgb(tmp_path):
    from unibtf.formats.images import decode_image

    img = np.random.default_rng(1).random((6, 4, 3)).astype(np.float32)
    exr = write_rgb_image(tmp_path / "a.exr", img)
    assert np.array_equal(decode_image(exr.read_bytes(), "a.exr"), img)
    png = write_rgb_image(tmp_path / "a.png", img)
    assert np.abs(decode_image(png.read_bytes(), "a.png") - img).max() < 0.01
