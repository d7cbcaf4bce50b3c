"""Fuzzing the UBO2014 parser: mutated, truncated and resized copies of a valid file.

Only BtfFormatError may escape open() + abrdf() + image(); every case must finish
quickly (hypothesis deadline of 2 s, generous for loaded CI machines; typical cases take
~5 ms) and the process must not grow by the sizes the mutated headers claim (peak RSS
checked around the whole run).
"""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from format_fixtures import build_raw_dfmf
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from unibtf import BtfFormatError
from unibtf.formats.ubo2014 import Ubo2014Btf, parse_header


def _valid_file() -> bytes:
    rng = np.random.default_rng(0)
    views = np.array([[0.0, 0.0], [0.5, 1.0]])
    lights = np.array([[[0.0, 0.0], [0.3, 0.5], [0.7, 2.0]]] * 2)
    factors = [(rng.random((6, 2)), rng.random((12, 2))) for _ in range(3)]
    return build_raw_dfmf(views, lights, 4, 3, factors, colour_model=11, scalar=2,
                          rotations=[np.eye(3)], xml=b"<x/>")


VALID = _valid_file()


def _size_field_offsets(data: bytes) -> list[int]:
    """Offsets of the u32 counts and sizes of the valid file (the interesting targets)."""
    offs = [10, 14]  # meta size, version
    meta_end = 10 + struct.unpack_from("<I", data, 10)[0]
    offs += [meta_end - 19 - 8, meta_end - 19]  # XML length, channel count (3 x (4 + 1) names)
    offs.append(meta_end)  # nV
    pos = meta_end + 4
    for _ in range(2):
        offs.append(pos + 8)  # nL
        pos += 12 + 3 * 8
    offs += [pos, pos + 4, pos + 8]  # W, H, nRot
    pos += 12 + 36  # rotations
    offs += [pos, pos + 4]  # ncomp, colour model
    pos += 8 + 12 + 36
    for _ in range(3):
        offs += [pos + 1, pos + 5, pos + 9]  # nc, rows, cols
        pos += 13 + 2 * 2 * (1 + 6 + 12)
    assert pos == len(data)
    return offs


SIZE_OFFSETS = _size_field_offsets(VALID)


def _exercise(path) -> None:
    try:
        b = Ubo2014Btf(path)
    except BtfFormatError:
        return
    try:
        b.abrdf(0, 0)
        b.abrdf(b.height - 1, b.width - 1)
        b.texels(np.arange(b.height) % b.height, np.arange(b.height) % b.width)
        b.image(0)
        b.image(len(b.sampling) - 1)
    except BtfFormatError:
        pass
    finally:
        b.close()


mutation = st.one_of(
    st.tuples(st.just("byte"), st.integers(0, len(VALID) - 1), st.integers(0, 255)),
    st.tuples(st.just("truncate"), st.integers(0, len(VALID) - 1), st.just(0)),
    st.tuples(st.just("size"), st.sampled_from(SIZE_OFFSETS),
              st.one_of(st.integers(0, 64), st.sampled_from([2**31, 2**32 - 1, 2**16, 255]),
                        st.integers(0, 2**32 - 1))),
    st.tuples(st.just("append"), st.integers(1, 64), st.just(0)),
)


@settings(max_examples=1000, deadline=2000, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(mutation, min_size=1, max_size=4))
def test_mutated_files_raise_only_btf_format_error(tmp_path, mutations):
    data = bytearray(VALID)
    for kind, at, value in mutations:
        if kind == "byte" and at < len(data):
            data[at] = value
        elif kind == "truncate":
            del data[at:]
        elif kind == "size" and at + 4 <= len(data):
            struct.pack_into("<I", data, at, value)
        elif kind == "append":
            data += bytes(at)
    path = tmp_path / "fuzz.btf"
    path.write_bytes(bytes(data))
    _exercise(path)


def test_fuzzing_keeps_memory_bounded(tmp_path):
    """A few hundred files claiming up to 2^32-sized arrays: peak RSS grows < 100 MB."""
    rng = np.random.default_rng(0)
    from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib

    reset_peak_rss()  # this long-lived pytest process: measure this loop's own growth
    before = rss_mib()
    path = tmp_path / "m.btf"
    for _ in range(300):
        data = bytearray(VALID)
        struct.pack_into("<I", data, int(rng.choice(SIZE_OFFSETS)),
                         int(rng.choice([2**32 - 1, 2**31, 2**24, rng.integers(0, 2**32)])))
        path.write_bytes(bytes(data))
        _exercise(path)
    grown_mb = peak_rss_mib() - before
    assert grown_mb < 100, grown_mb


def test_header_claiming_2_pow_32_texels_is_refused_before_allocation(tmp_path):
    """W x H = 65535 x 65537 = 2^32 - 1 with a matching column count: refused, fast."""
    data = bytearray(VALID)
    h = parse_header(tmp_path / "x.btf", np.frombuffer(VALID, np.uint8))
    struct.pack_into("<II", data, SIZE_OFFSETS[7], 65535, 65537)  # W, H
    for c in range(3):
        struct.pack_into("<I", data, SIZE_OFFSETS[12 + 3 * c + 2], 2**32 - 1)  # cols
    path = tmp_path / "huge.btf"
    path.write_bytes(bytes(data))
    t0 = time.perf_counter()
    with pytest.raises(BtfFormatError, match="needs .* bytes") as e:
        Ubo2014Btf(path)
    assert time.perf_counter() - t0 < 0.2
    assert e.value.offset == h.channels[0].U_offset - 2 * 2  # where channel 0's S would start
