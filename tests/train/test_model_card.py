from unibtf import UniversalCodec
from unibtf.model import model_preset
from unibtf.train.model_card import write_model_card


def test_model_card_lists_every_model_and_material(tmp_path):
    paths = []
    for k, mse in ((8, {"fabric12": 1234.5, "wood12": 99.0}), (16, {"fabric12": 800.0})):
        codec = UniversalCodec(model_preset("cpu", latent_size=k))
        codec.save(tmp_path / f"cpu_k{k}.safetensors", extra={
            "steps": 10 * k, "epochs": 1.5, "train_seconds": 120.0,
            "validation_mse_x1e4": mse, "final_validation_mse_x1e4": sum(mse.values()) / len(mse),
            "command": f"unibtf train db --latent-size {k}"})
        paths.append(tmp_path / f"cpu_k{k}.safetensors")
    card = write_model_card(paths, tmp_path / "MODEL_CARD.md").read_text()
    rows = [l for l in card.splitlines() if l.startswith("| cpu_k")]
    assert len(rows) == 2
    assert "| cpu_k8 | 8 | 80 | 1.5 | 2.0 | 1234 | 99 | 667 |" in rows[0]
    assert "| cpu_k16 | 16 | 160 |" in rows[1] and "| 800 |" in rows[1]
    assert "unibtf train db --latent-size 16" in card


def test_a_large_validation_set_is_summarised_per_source_and_sampling(tmp_path):
    from unibtf.train.model_card import material_group

    assert material_group("fabric12") == "synth rings81"
    assert material_group("fabric12-sparse300") == "synth sparse300"
    assert material_group("metal24-mitsuba") == "mitsuba rings81"
    assert material_group("metal24-mitsuba-sparse300") == "mitsuba sparse300"
    assert material_group("My Scan") == "other"
    mse = {f"c{i}12": 100.0 + i for i in range(8)}
    mse.update({f"c{i}12-mitsuba-sparse300": 500.0 + i for i in range(4)})
    codec = UniversalCodec(model_preset("cpu", latent_size=8))
    codec.save(tmp_path / "m.safetensors", extra={
        "steps": 5, "epochs": 1.0, "train_seconds": 60.0, "validation_mse_x1e4": mse,
        "final_validation_mse_x1e4": 250.0})
    card = write_model_card([tmp_path / "m.safetensors"], tmp_path / "CARD.md").read_text()
    assert "| model | k | steps | epochs | train min | mitsuba sparse300 | synth rings81 | mean |" \
        in card
    assert "| m | 8 | 5 | 1.0 | 1.0 | 502 (4) | 104 (8) | 250 |" in card  # group means
    assert "| c312-mitsuba-sparse300 | 503 |" in card and "| c012 | 100 |" in card


def test_the_parent_line_says_what_made_a_start_that_is_no_trainer_run():
    from unibtf.train.model_card import _parent_line

    made = _parent_line({"model": "init_k8.safetensors", "steps": None,
                         "made_by": "universal PCA (unibtf.train.pca_init)"})
    assert made == ("- parent model (--init): init_k8.safetensors "
                    "(universal PCA (unibtf.train.pca_init))")
    assert "see the preamble" in _parent_line({"model": "x.safetensors", "steps": None})
    run = _parent_line({"model": "m", "steps": 40, "database": "db",
                        "final_validation_mse_x1e4": 12.5})
    assert run == "- parent model (--init): m (40 steps on `db`, validation MSE x 1e4 12.5)"
