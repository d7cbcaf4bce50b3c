"""``unibtf evaluate --rate-distortion`` on a tiny database built here: every row of the
CSV, its bits per texel, the mean rows, the plot, and errors that behave (more bits, less
error) where they must."""

from __future__ import annotations

import csv
import json

import pytest

from unibtf.cli import main
from unibtf.formats.container import write_container


@pytest.fixture
def tiny_db(tmp_path, two_materials):
    db = tmp_path / "db"
    db.mkdir()
    entries = []
    for i, m in enumerate(two_materials):  # 12 x 10 texels, 169 pairs
        write_container(db / f"{m.name}.h5", m)
        entries.append({"name": m.name, "class": "test", "index": 12, "split": "validation",
                        "file": f"{m.name}.h5", "texels": 12, "sampling": "small13"})
    (db / "database.json").write_text(json.dumps(entries))
    return db


def test_rate_distortion_csv(tmp_path, tiny_db, random_codecs, capsys):
    models = ["--model"]
    for c in random_codecs:  # k = 8 and 32
        c.save(tmp_path / f"k{c.latent_size}.safetensors")
        models.append(str(tmp_path / f"k{c.latent_size}.safetensors"))
    out = tmp_path / "rd"
    assert main(["evaluate", "--db", str(tiny_db), "--rate-distortion", "--eval-pairs", "0",
                 "-o", str(out)] + models) == 0
    assert "| universal | bc7 | 8 |" in capsys.readouterr().out
    rows = list(csv.DictReader((out / "rate_distortion.csv").open()))
    assert (out / "rate_distortion.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    keys = {(r["method"], r["format"], int(r["size"])) for r in rows}
    want = ({("universal", f, k) for f in ("float32", "float16", "uint8", "uint4", "bc7")
             for k in (8, 32)}
            | {("pca", f, q) for f in ("float16", "uint8") for q in (4, 8, 16, 32, 64)}
            | {("dfmf", "half", n) for n in (4, 8, 16, 32, 64)})
    assert keys == want
    assert len(rows) == 3 * len(want)  # alpha12, beta12 and their mean
    by = {(r["method"], r["format"], int(r["size"]), r["material"]): r for r in rows}

    def bits(*key):
        return float(by[key]["bits_per_texel"])

    assert bits("universal", "float32", 32, "alpha12") == 32 * 32
    assert bits("universal", "uint8", 8, "alpha12") == 64
    assert bits("universal", "uint4", 8, "alpha12") == 32
    assert bits("universal", "bc7", 8, "alpha12") == pytest.approx(8 * 2 * 9 * 16 / 120)  # blocks
    assert bits("pca", "float16", 16, "beta12") == 256 and bits("pca", "uint8", 16, "beta12") == 128
    assert bits("dfmf", "half", 32, "beta12") == 3 * 32 * 16
    for r in rows:
        side, total = float(r["side_bits_per_texel_400"]), float(r["total_bits_per_texel_400"])
        assert side > 0 and total == pytest.approx(float(r["bits_per_texel"]) + side, rel=1e-5)
        assert float(r["mse_x1e4"]) >= 0 and float(r["psnr_db"]) > 0
    # PCA's per-material storage: float16 basis and mean of 169 pairs x 3, per 400 x 400
    assert float(by[("pca", "uint8", 4, "alpha12")]["side_bits_per_texel_400"]) == \
        pytest.approx(16 * (4 * 507 + 507) / 160000, rel=1e-5)
    mse = {key: float(r["mse_x1e4"]) for key, r in by.items()}
    for m in ("alpha12", "beta12"):
        dfmf = [mse[("dfmf", "half", n, m)] for n in (4, 8, 16, 32, 64)]
        assert dfmf == sorted(dfmf, reverse=True) and dfmf[0] > 2 * dfmf[-1]
        pca = [mse[("pca", "float16", q, m)] for q in (4, 8, 16, 32, 64)]
        assert pca == sorted(pca, reverse=True)
        for k in (8, 32):  # 8-bit latents cost little; float16 next to nothing
            f32 = mse[("universal", "float32", k, m)]
            assert mse[("universal", "float16", k, m)] == pytest.approx(f32, rel=1e-3)
            assert mse[("universal", "uint8", k, m)] == pytest.approx(f32, rel=0.05)
    for key in want:  # the mean rows average the two materials
        assert mse[key + ("mean",)] == pytest.approx(
            (mse[key + ("alpha12",)] + mse[key + ("beta12",)]) / 2, rel=1e-5)
    record = json.loads((out / "rate_distortion.json").read_text())
    assert record["materials"] == ["alpha12", "beta12"] and record["config"]["eval_pairs"] == 0
