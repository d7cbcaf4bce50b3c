"""Latent storage formats: round trips within each format's bound, sizes, the BC7 layout,
and a truncated or corrupted layer as a one-line error naming the file and the layer."""

from __future__ import annotations

import numpy as np
import pytest

from unibtf.errors import UnibtfError
from unibtf.export.latent_formats import (
    LATENT_FORMATS,
    channel_ranges,
    decode_latents,
    encode_latents,
    latent_format,
)

BC7_RMSE_BOUND = 0.07
"""BC7 (etcpak) on `fixed_map`: RMSE 0.0585 of each channel's range, measured; bound 0.07."""
BC7_MAX_BOUND = 0.33
"""... and the largest error 0.284 of the range, measured; bound 0.33."""


def fixed_map(h: int = 32, w: int = 32, k: int = 8, seed: int = 5) -> np.ndarray:
    """A fixed latent map: smooth waves per channel plus texel noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / 8.0
    ch = [np.sin(x * rng.uniform(0.5, 2) + rng.uniform(0, 6)) * np.cos(y * rng.uniform(0.5, 2))
          + 0.2 * rng.normal(size=(h, w)) for _ in range(k)]
    return np.stack(ch, -1).astype(np.float32)


def test_float_formats_round_trip():
    x = fixed_map(9, 13, 6)  # odd sizes, k not a multiple of 4
    data, meta = encode_latents(x, "float32")
    np.testing.assert_array_equal(decode_latents(data, meta), x)
    data, meta = encode_latents(x, "float16")
    got = decode_latents(data, meta)
    np.testing.assert_array_equal(got, x.astype(np.float16).astype(np.float32))
    assert np.abs(got - x).max() > 0


@pytest.mark.parametrize("name,steps", [("uint8", 255), ("uint4", 15)])
def test_affine_formats_within_half_a_step(name, steps):
    x = fixed_map(9, 13, 6)
    x[0, 0, 2] = 40.0  # an outlier beyond the 99.9th percentile: clamped
    x[..., 5] = 0.25   # a constant channel: exact
    data, meta = encode_latents(x, name)
    got = decode_latents(data, meta)
    lo, hi = channel_ranges(x)
    step = (hi - lo) / steps
    clamped = np.clip(x, lo, hi)
    err = np.abs(got - clamped)
    assert (err <= step / 2 * (1 + 1e-4) + 1e-7).all()
    assert err.max() > step.max() / 10  # really quantised
    np.testing.assert_array_equal(got[..., 5], 0.25)
    # the outlier: clamped
    assert got[0, 0, 2] == pytest.approx(float(hi[2]), abs=float(step[2]) / 2)
    # the ranges stored are those of the data's percentiles, layer by layer
    rec = meta["layers"][0]
    np.testing.assert_allclose(rec["lo"], lo[:4], rtol=1e-6)
    np.testing.assert_allclose(rec["scale"], step[:4], rtol=1e-6)
    assert meta["layers"][1]["scale"][2:] == [0.0, 0.0]  # zero padding of k = 6


def test_bc7_within_its_measured_error():
    x = fixed_map()
    data, meta = encode_latents(x, "bc7")
    got = decode_latents(data, meta)
    lo, hi = channel_ranges(x)
    e = (got - np.clip(x, lo, hi)) / (hi - lo)
    rmse, worst = float(np.sqrt((e ** 2).mean())), float(np.abs(e).max())
    assert rmse <= BC7_RMSE_BOUND and worst <= BC7_MAX_BOUND
    assert rmse > 0.01  # lossy, as BC7 at 2 bits a channel is
    # BC7 compresses the 8-bit layer: its error is far above the 8-bit half step
    assert worst > 50 / 510


def test_bc7_odd_grid_pads_to_blocks():
    x = fixed_map(9, 13, 4)
    data, meta = encode_latents(x, "bc7")
    assert len(data) == 3 * 4 * 16  # ceil(9/4) x ceil(13/4) blocks of 16 bytes, one layer
    got = decode_latents(data, meta)
    assert got.shape == (9, 13, 4)
    lo, hi = channel_ranges(x)
    assert np.sqrt((((got - np.clip(x, lo, hi)) / (hi - lo)) ** 2).mean()) < BC7_RMSE_BOUND


def test_sizes_and_bytes_per_texel():
    x = fixed_map(32, 32, 8)  # two layers
    want = {"float32": 32, "float16": 16, "uint8": 8, "uint4": 4, "bc7": 2}
    assert set(want) == set(LATENT_FORMATS)
    for name, bpt in want.items():
        data, meta = encode_latents(x, name)
        assert len(data) == meta["bytes"] == 32 * 32 * bpt
        assert meta["bytes_per_texel"] == bpt
        assert latent_format(name).bytes_per_texel(32, 32, 8) == bpt
        assert [r["offset"] for r in meta["layers"]] == [0, len(data) // 2]


@pytest.mark.parametrize("name", ["uint8", "bc7", "float16"])
def test_truncated_or_corrupted_layer_is_named(name):
    data, meta = encode_latents(fixed_map(8, 8, 8), name)
    with pytest.raises(UnibtfError, match=r"^pkg/latents\S*: \d+ bytes, expected \d+ .*truncated"):
        decode_latents(data[:-5], meta, f"pkg/{meta['file']}")
    bad = bytearray(data)
    bad[len(data) // 2 + 3] ^= 0x55  # a byte of layer 1
    with pytest.raises(UnibtfError, match=rf"latents\S*: layer 1 of 2 \({name}\): checksum "
                                          r"mismatch \(corrupted\)$"):
        decode_latents(bytes(bad), meta, f"pkg/{meta['file']}")


def test_damaged_metadata_and_unknown_format():
    data, meta = encode_latents(fixed_map(8, 8, 4), "uint8")
    bad = dict(meta, layers=[dict(meta["layers"][0], scale=[1, 2, float("nan"), 3])])
    with pytest.raises(UnibtfError, match=r"f\.bin: layer 0 of 1 \(uint8\): 'lo' and 'scale'"):
        decode_latents(data, bad, "f.bin")
    with pytest.raises(UnibtfError, match=r"unknown latent format 'bc9': use one of float32, "
                                          r"float16, uint8, uint4, bc7"):
        encode_latents(fixed_map(4, 4, 4), "bc9")
    with pytest.raises(UnibtfError, match="NaN or Inf"):
        encode_latents(np.full((4, 4, 4), np.nan, np.float32), "uint8")
