"""Conversion into the container (and DFMF) and back is lossless; the CLI front end."""

from __future__ import annotations

import numpy as np
import pytest
from format_fixtures import make_utia_folder

import unibtf
from unibtf import Sampling, UnibtfError
from unibtf.cli import main
from unibtf.formats.convert import convert_btf
from unibtf.formats.dfmf_writer import write_dfmf
from unibtf.sampling import directions_from_degrees


@pytest.fixture
def sampling():
    d = directions_from_degrees([0, 30, 60, 60], [0, 90, 10, 250])
    return Sampling.product(d, d)


def test_ubo2014_to_container_is_lossless(tmp_path, sampling):
    truth = np.random.default_rng(0).uniform(0.1, 3, (4, 6, len(sampling), 3))
    src = write_dfmf(tmp_path / "m.btf", truth, ncomp=8, scalar=2, colour_model=11,
                     sampling=sampling)
    dst = convert_btf(src, tmp_path / "m.h5")
    with unibtf.open(src) as a, unibtf.open(dst) as b:
        assert type(b).__name__ == "ContainerBtf"
        np.testing.assert_array_equal(b.to_array(), a.to_array())
        assert b.sampling == a.sampling
        assert (b.sampling.n_lights, b.sampling.n_views) == (4, 4)
        assert b.metadata.extra["colour_model"] == 11  # header facts travel along


def test_utia_folder_to_container_and_cli(tmp_path, capsys):
    root = tmp_path / "mat"
    make_utia_folder(root, "per-view", "exr")
    assert main(["convert", str(root), str(tmp_path / "mat.h5"), "--no-progress"]) == 0
    assert "mat.h5" in capsys.readouterr().out
    with unibtf.open(root) as a, unibtf.open(tmp_path / "mat.h5") as b:
        np.testing.assert_array_equal(b.to_array(), a.to_array())
        assert b.sampling == a.sampling


def test_convert_to_dfmf_with_log_domain(tmp_path, sampling):
    rng = np.random.default_rng(1)
    logv = (rng.uniform(-0.5, 0.5, (20, 2)) @ rng.uniform(-0.5, 0.5, (2, 3 * len(sampling))))
    truth = np.exp(logv.reshape(4, 5, len(sampling), 3)) - 1e-3
    src = unibtf.write_container(
        tmp_path / "m.h5", unibtf.ArrayBtf(truth.astype(np.float32), sampling)
    )
    assert main(["convert", str(src), str(tmp_path / "m.btf"), "--ncomp", "6", "--scalar", "4",
                 "--log-domain-eps", "1e-3", "--no-progress"]) == 0
    with unibtf.open(tmp_path / "m.btf") as b:
        assert b.factors().factor_log_domain and b.log_domain_eps == 1e-3
        np.testing.assert_allclose(b.to_array(), truth, rtol=1e-4, atol=1e-5)


def test_convert_refuses_same_path_and_bad_dtype(tmp_path, sampling):
    truth = np.ones((2, 2, len(sampling), 3), np.float32)
    src = unibtf.write_container(tmp_path / "m.h5", unibtf.ArrayBtf(truth, sampling))
    with pytest.raises(UnibtfError, match="same file"):
        convert_btf(src, src)
    with pytest.raises(UnibtfError, match="float32 or float16"):
        convert_btf(src, tmp_path / "o.h5", dtype="int8")
    assert not (tmp_path / "o.h5").exists()
