"""``unibtf evaluate --rate-distortion --metric table1``: the errors are measured in Table
1's fixed preprocessing, whatever the codecs' own, and the run records the metric."""

from __future__ import annotations

import copy
import json

import pytest

from unibtf.errors import UnibtfError
from unibtf.evaluate.rate_distortion import RateDistortionConfig, rate_distortion
from unibtf.preprocess import LogStandardize


def _config(metric):
    return RateDistortionConfig(latent_sizes=(8, 32), formats=("float32",),
                                pca_components=(4,), pca_formats=("float16",),
                                dfmf_components=(), eval_pairs=0, metric=metric)


def _mse(result):
    return {(r["method"], r["format"], r["size"]): r["mse_x1e4"] for r in result["means"]}


def test_table1_metric_does_not_follow_the_codecs_preprocessing(tmp_path, two_materials,
                                                                random_codecs):
    k8, k32 = random_codecs
    other = copy.deepcopy(k32)  # the reference codec (median k) with other statistics
    other.preprocessing = LogStandardize(eps=k32.preprocessing.eps,
                                         mu=k32.preprocessing.mu + 0.7,
                                         sigma=2.0 * k32.preprocessing.sigma)
    quiet = dict(log=lambda _: None)
    runs = {}
    for metric in ("model", "table1"):
        for name, ref in (("a", k32), ("b", other)):
            runs[metric, name] = _mse(rate_distortion(two_materials[:1], {8: k8, 32: ref},
                                                      tmp_path / f"{metric}_{name}",
                                                      _config(metric), **quiet))
    key = ("universal", "float32", 8)  # k = 8's own errors, in the reference's space
    assert runs["model", "a"][key] != pytest.approx(runs["model", "b"][key], rel=0.05)
    assert runs["table1", "a"][key] == pytest.approx(runs["table1", "b"][key], rel=1e-6)
    assert runs["table1", "a"][("pca", "float16", 4)] == pytest.approx(
        runs["table1", "b"][("pca", "float16", 4)], rel=1e-6)
    assert runs["table1", "a"][key] != pytest.approx(runs["model", "a"][key], rel=0.05)
    record = json.loads((tmp_path / "table1_a" / "rate_distortion.json").read_text())
    assert record["config"]["metric"] == "table1"


def test_an_unknown_metric_is_refused(tmp_path, two_materials, random_codecs):
    codecs = {c.latent_size: c for c in random_codecs}
    with pytest.raises(UnibtfError, match="metric must be one of model, table1, got 'psnr'"):
        rate_distortion(two_materials, codecs, tmp_path / "rd", _config("psnr"))


def test_no_baselines_gives_the_universal_rows_only(tmp_path, two_materials, random_codecs):
    from unibtf.cli import main
    from unibtf.formats.container import write_container

    paths = []
    for m in two_materials:
        write_container(tmp_path / f"{m.name}.h5", m)
        paths.append(str(tmp_path / f"{m.name}.h5"))
    random_codecs[0].save(tmp_path / "k8.safetensors")
    out = tmp_path / "rd"
    assert main(["evaluate", *paths, "--rate-distortion", "--no-baselines", "--metric",
                 "table1", "--model", str(tmp_path / "k8.safetensors"), "-o", str(out)]) == 0
    rows = (out / "rate_distortion.csv").read_text().splitlines()[1:]
    assert {r.split(",")[0] for r in rows} == {"universal"}
    assert len(rows) == 5 * 3  # 5 formats x (2 materials + their mean)
    config = json.loads((out / "rate_distortion.json").read_text())["config"]
    assert config["pca_components"] == [] and config["metric"] == "table1"
