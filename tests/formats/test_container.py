import json
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

import unibtf
from unibtf import BtfFormatError
from unibtf.formats.container import ContainerBtf, write_container


@pytest.mark.parametrize("dtype", [np.float32, np.float16])
def test_container_round_trips_bit_exactly(tmp_path, random_btf, dtype):
    path = write_container(tmp_path / "m.h5", random_btf, dtype=dtype)
    with unibtf.open(path) as b:
        assert isinstance(b, ContainerBtf)
        assert (b.height, b.width) == (random_btf.height, random_btf.width)
        assert b.sampling == random_btf.sampling and b.sampling.n_lights == 13
        assert b.metadata.name == "random" and b.metadata.material_class == "test"
        expected = random_btf.values.astype(dtype).astype(np.float32)
        assert np.array_equal(b.to_array(), expected)
        # random (unsorted, repeated) texel access
        ys, xs = np.array([5, 0, 5, 2]), np.array([4, 1, 4, 0])
        assert np.array_equal(b.texels(ys, xs), expected[ys, xs])
        assert np.array_equal(b.image(11), expected[:, :, 11])
        assert np.array_equal(b.load().values, expected)


def test_writer_is_atomic_on_failure(tmp_path, random_btf):
    class Exploding(type(random_btf)):
        def _read_flat(self, flat):
            raise RuntimeError("boom")

    bad = Exploding(random_btf.values, random_btf.sampling)
    with pytest.raises(RuntimeError):
        write_container(tmp_path / "x.h5", bad)
    assert list(tmp_path.iterdir()) == []


def test_foreign_hdf5_and_shape_mismatch_are_format_errors(tmp_path, random_btf):
    p = tmp_path / "other.h5"
    with h5py.File(p, "w") as f:
        f["x"] = np.zeros(3)
    with pytest.raises(BtfFormatError, match="not a unibtf container"):
        unibtf.open(p)
    good = write_container(tmp_path / "g.h5", random_btf)
    with h5py.File(good, "a") as f:
        f.attrs["height"] = 99
    with pytest.raises(BtfFormatError, match="expected"):
        unibtf.open(good)


def test_missing_and_unknown_files_name_the_file(tmp_path):
    with pytest.raises(BtfFormatError, match="no such file"):
        unibtf.open(tmp_path / "nope.h5")
    p = tmp_path / "notes.txt"
    p.write_text("hello")
    with pytest.raises(BtfFormatError, match="notes.txt"):
        unibtf.open(p)


def test_describe_reports_variant_and_range(tmp_path, random_btf):
    path = write_container(tmp_path / "m.h5", random_btf)
    info = unibtf.describe(path)
    assert info["format"] == "container" and info["texels"] == "6 x 5"
    lo, hi = info["value_range_sampled"]
    assert 0 <= lo < hi <= random_btf.values.max()


_RSS_SCRIPT = textwrap.dedent("""
    import sys, json
    import numpy as np
    import unibtf
    from unibtf.btf import Btf
    from unibtf.formats.container import write_container
    path, mode = sys.argv[1], sys.argv[2]
    from unibtf.process_memory import peak_rss_mib as rss_mb  # not ru_maxrss: inherited
    class Procedural(Btf):
        # a BTF computed on demand: the test never holds it whole
        def _read_flat(self, flat):
            n = len(self.sampling)
            base = (flat[:, None, None] % 97) / 97.0
            return np.broadcast_to(base + np.arange(n)[None, :, None] * 1e-4,
                                   (len(flat), n, 3)).astype(np.float32)
    s = unibtf.Sampling.rings81()
    if mode == "write":
        write_container(path, Procedural(64, 64, s))
        print(json.dumps({"ok": True}))
    else:
        b = unibtf.open(path)
        before = rss_mb()
        total = 0.0
        for c in b.iter_chunks(256):
            total += float(c.values[:, 0, 0].sum())
        img = b.image(100)
        xs = np.random.default_rng(0).integers(0, 64, 100)
        t = b.texels(xs, xs[::-1])
        print(json.dumps({"before": before, "after": rss_mb(), "bytes": b.nbytes,
                          "check": total, "img": float(img.sum()), "t": t.shape[0]}))
""")


@pytest.mark.slow
def test_lazy_access_stays_inside_memory_budget(tmp_path):
    """Reading a 322 MB container in chunks must not grow RSS by more than 96 MB."""
    path = tmp_path / "big.h5"
    script = tmp_path / "rss.py"
    script.write_text(_RSS_SCRIPT)
    subprocess.run([sys.executable, str(script), str(path), "write"], check=True,
                   capture_output=True)
    out = subprocess.run([sys.executable, str(script), str(path), "read"], check=True,
                         capture_output=True, text=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    budget_mb = 96
    assert r["bytes"] > 3 * budget_mb * 2**20  # the file is much larger than the budget
    assert r["after"] - r["before"] < budget_mb, r
    assert r["t"] == 100
