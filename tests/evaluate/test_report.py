import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from unibtf.cli import main
from unibtf.evaluate.report import custom_training_summary, evaluate_materials, quick_config
from unibtf.evaluate.tables import table_markdown
from unibtf.formats.container import write_container
from unibtf.latent_io import read_latents


def _config():
    c = quick_config()
    return replace(c, max_eval_texels=50, eval_pairs=None, fig7_texels=8,
                   custom=replace(c.custom, steps=5))


@pytest.mark.slow
def test_evaluation_table_has_every_row_and_column(tmp_path, two_materials, random_codecs):
    r = evaluate_materials(two_materials, random_codecs, tmp_path, _config(), log=lambda s: None)
    expected_rows = [
        "Custom network [RJGW19] (8)",
        "Universal (8)",
        "Universal (32)",
        "Per-pair mean (the material's mean ABRDF)",
        "PCA per-texel storage (8)",
        "PCA per-texel storage (32)",
        "PCA total storage (8)",
        "PCA total storage (32)",
        "PCA total storage at 400 x 400 (8)",
        "PCA total storage at 400 x 400 (32)",
    ]
    assert list(dict.fromkeys(x["method"] for x in r.records)) == expected_rows
    assert r.materials == ["alpha12", "beta12"]
    md = r.paths["table_md"].read_text()
    for label in expected_rows:
        assert md.count(f"| {label} |") == 2  # one line in the MSE and one in the PSNR table
    header = "| Method | floats / texel | alpha12 | beta12 | mean |"
    assert md.count(header) == 2
    rows = list(csv.DictReader(r.paths["table_csv"].open()))
    assert len(rows) == len(expected_rows) * 2
    for row in rows:  # every cell holds a number
        assert float(row["mse_x1e4"]) >= 0 and float(row["psnr_db"]) > 0
        assert row["eval_texels"] == "50" and row["eval_pairs"] == "169"
    by = {(x["method"], x["material"]): x for x in r.records}
    # total storage at k = 8: 120 x 8 floats hold the mean ABRDF (507) but no component
    assert by[("PCA total storage (8)", "alpha12")]["components"] == 0
    # total storage at k = 32: q = (120*32 - 507) // (120 + 507) = 5 components
    assert by[("PCA total storage (32)", "alpha12")]["components"] == 5
    # at 400 x 400 texels of this sampling (169 pairs): floor(k 160000 / (160000 + 507))
    assert by[("PCA total storage at 400 x 400 (32)", "alpha12")]["components"] == 31
    assert by[("PCA total storage at 400 x 400 (8)", "alpha12")]["components"] == 7
    # the caption states the custom network's training (here a 5-step budget)
    assert "alpha12 5 steps" in md and "(budget, not converged)" in md
    # the per-pair mean is PCA without a component: no PCA row is worse than it
    mean = by[("Per-pair mean (the material's mean ABRDF)", "alpha12")]
    assert mean["components"] == 0 and mean["floats_per_texel"] == 0
    assert all(x["mse_x1e4"] <= mean["mse_x1e4"] + 1e-9 for x in r.records
               if x["family"].startswith("pca") and x["mse_x1e4"] is not None)
    # per-texel PCA keeps more components than total storage, so it is at least as good
    assert by[("PCA per-texel storage (32)", "alpha12")]["mse_x1e4"] <= \
        by[("PCA total storage (32)", "alpha12")]["mse_x1e4"] + 1e-9
    fig7 = list(csv.DictReader(r.paths["fig7_csv"].open()))
    assert [float(x["percent"]) for x in fig7] == [1, 5, 10, 20, 50, 100] * 2
    assert all(float(x["mse_x1e4_std"]) >= 0 for x in fig7)
    assert int(fig7[0]["pairs"]) == 2 and int(fig7[5]["pairs"]) == 169
    for key in ("fig7_png", "comparison_png"):
        assert r.paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lat, meta = read_latents(tmp_path / "latents" / "alpha12_k32.exr")
    assert lat.shape == (12, 10, 32) and meta["material"] == "alpha12"
    summary = json.loads(r.paths["json"].read_text())
    assert set(summary["custom_network_training"]) == {"alpha12", "beta12"}


def test_universal_row_equals_a_direct_computation(tmp_path, two_materials, random_codecs):
    """The Universal (8) number is 1e4 x mean squared error of encode -> decode at all pairs."""
    from unibtf.encode import encode_btf

    cfg = replace(_config(), include_custom=False, pca_budgets=(), fig7_percents=(),
                  max_eval_texels=10_000)
    r = evaluate_materials(two_materials[:1], random_codecs[:1], tmp_path, cfg, log=lambda s: None)
    codec, m = random_codecs[0], two_materials[0]
    lat = encode_btf(codec, m).reshape(-1, 8)
    s = m.sampling
    pred = np.stack([codec.decode(np.repeat(z[None], len(s), 0), s.light, s.view) for z in lat])
    y_pred = codec.preprocess(np.clip(pred, 0, None))
    # decode() returns linear RGB; the table compares in the preprocessed space
    y_true = codec.preprocess(m.values.reshape(-1, len(s), 3))
    ref = 1e4 * np.mean((y_pred.astype(np.float64) - y_true) ** 2)
    assert r.records[0]["mse_x1e4"] == pytest.approx(ref, rel=1e-3)
    assert r.records[0]["eval_texels"] == 120


def test_evaluate_command_on_files(tmp_path, two_materials, random_codecs, capsys):
    files = [str(write_container(tmp_path / f"{m.name}.h5", m)) for m in two_materials]
    models = []
    for c in random_codecs:
        models += ["--model", str(c.save(tmp_path / f"k{c.latent_size}.safetensors"))]
    out = tmp_path / "eval"
    assert main(["evaluate", *files, *models, "-o", str(out), "--quick", "--no-custom",
                 "--fig7-texels", "4"]) == 0
    text = capsys.readouterr().out
    assert "| Universal (32) |" in text and "table_md" in text
    assert (out / "table1.md").is_file() and (out / "comparison.png").is_file()
    assert main(["evaluate", "-o", str(out)]) == 2
    assert "name the materials" in capsys.readouterr().err


def test_custom_summary_says_why_each_fit_stopped():
    s = custom_training_summary({
        "a": {"steps": 5000, "seconds": 400, "stopped_by": "converged", "restarts": 0},
        "b": {"steps": 7250, "seconds": 600, "stopped_by": "converged", "restarts": 1},
        "c": {"steps": 2500, "seconds": 90, "stopped_by": "collapsed", "restarts": 2},
        "d": {"steps": 500, "seconds": 60, "stopped_by": "steps"}})
    assert "a 5000 steps / 400 s," in s
    assert "b 7250 steps / 600 s (converged, 1 restart)" in s
    assert "c 2500 steps / 90 s (collapsed: no better than the per-pair mean, 2 restarts)" in s
    assert "d 500 steps / 60 s (budget, not converged)" in s


def test_markdown_marks_missing_cells():
    recs = [{"method": "A", "material": "m1", "mse_x1e4": 1.234, "floats_per_texel": 8},
            {"method": "A", "material": "m2", "mse_x1e4": None, "floats_per_texel": 8}]
    md = table_markdown(recs, ["m1", "m2"])
    assert "| A | 8 | 1.23 | n/a | n/a |" in md


def test_refined_rows_score_below_the_encoder_rows(tmp_path, two_materials, random_codecs):
    """--refine adds a row per k whose latents were refined against the material."""
    cfg = replace(_config(), include_custom=False, pca_budgets=(), fig7_percents=(),
                  refine_steps=15, write_latent_maps=False)
    r = evaluate_materials(two_materials[:1], random_codecs[:1], tmp_path, cfg, log=lambda s: None)
    by = {x["method"]: x for x in r.records}
    assert set(by) == {"Universal (8)", "Universal (8) + refine 15"}
    assert by["Universal (8) + refine 15"]["family"] == "universal_refined"
    assert by["Universal (8) + refine 15"]["mse_x1e4"] < by["Universal (8)"]["mse_x1e4"]
    assert by["Universal (8) + refine 15"]["seconds"] > by["Universal (8)"]["seconds"]


def test_a_rerun_reuses_the_custom_networks_fit_until_the_file_changes(
        tmp_path, two_materials, random_codecs):
    paths = [write_container(tmp_path / f"{m.name}.h5", m) for m in two_materials[:1]]
    cfg = replace(_config(), pca_budgets=(), fig7_percents=(), write_latent_maps=False)
    first = evaluate_materials(paths, random_codecs, tmp_path / "ev", cfg, log=lambda s: None)
    cached = sorted(p.name for p in (tmp_path / "ev" / "custom_cache").iterdir())
    assert cached == ["alpha12.h5.custom.json", "alpha12.h5.custom.safetensors"]
    again = evaluate_materials(paths, random_codecs, tmp_path / "ev", cfg, log=lambda s: None)
    row = [x for x in first.records if x["family"] == "custom"][0]
    row2 = [x for x in again.records if x["family"] == "custom"][0]
    assert row2["mse_x1e4"] == row["mse_x1e4"]  # the same net and latents, not a refit
    summary = json.loads(again.paths["json"].read_text())
    assert summary["custom_network_training"]["alpha12"]["cached"] is True
    # another budget is another fit; so is a changed file
    cfg6 = replace(cfg, custom=replace(cfg.custom, steps=6))
    third = evaluate_materials(paths, random_codecs, tmp_path / "ev", cfg6, log=lambda s: None)
    rec = json.loads(third.paths["json"].read_text())["custom_network_training"]["alpha12"]
    assert "cached" not in rec and rec["steps"] == 6
    import os

    st = os.stat(paths[0])
    os.utime(paths[0], ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))
    fourth = evaluate_materials(paths, random_codecs, tmp_path / "ev", cfg6, log=lambda s: None)
    assert "cached" not in json.loads(fourth.paths["json"].read_text())[
        "custom_network_training"]["alpha12"]


def test_the_table1_metric_is_fixed_whatever_the_weights(tmp_path, two_materials, random_codecs):
    from unibtf.evaluate.report import TABLE1_PREPROCESSING

    cfg = replace(_config(), include_custom=False, pca_budgets=("per_texel",), fig7_percents=(),
                  write_latent_maps=False, metric="table1")
    r = evaluate_materials(two_materials[:1], random_codecs, tmp_path / "a", cfg,
                           log=lambda s: None)
    saved = json.loads(r.paths["json"].read_text())["reference_preprocessing"]
    assert saved == TABLE1_PREPROCESSING.to_dict()
    assert random_codecs[1].preprocessing.to_dict() != saved
    own = evaluate_materials(two_materials[:1], random_codecs, tmp_path / "b",
                             replace(cfg, metric="model"), log=lambda s: None)
    a = {x["method"]: x["mse_x1e4"] for x in r.records}
    b = {x["method"]: x["mse_x1e4"] for x in own.records}
    assert a.keys() == b.keys() and all(abs(a[m] - b[m]) > 1e-6 * b[m] for m in a)
    with pytest.raises(Exception, match="metric must be one of model, table1"):
        evaluate_materials(two_materials[:1], random_codecs, tmp_path / "c",
                           replace(cfg, metric="psnr"), log=lambda s: None)
