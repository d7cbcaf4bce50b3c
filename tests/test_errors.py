import json

import pytest

from unibtf import UniversalCodec, UnibtfError
from unibtf.model import model_preset
from unibtf.train.recipes import TrainRecipe, recipe


def test_unknown_keys_are_errors_naming_the_file(tmp_path):
    path = UniversalCodec(model_preset("cpu", latent_size=8)).save(tmp_path / "m.safetensors")
    record = json.loads(path.read_text())
    record["config"]["latent_sise"] = 8
    path.write_text(json.dumps(record))
    with pytest.raises(UnibtfError, match=r"m\.json: unknown codec config keys \['latent_sise'\]"):
        UniversalCodec.load(path)
    record["config"].pop("latent_sise")
    record["colour"] = 1
    path.write_text(json.dumps(record))
    with pytest.raises(UnibtfError, match=r"m\.json: unknown keys \['colour'\]"):
        UniversalCodec.load(path)
    with pytest.raises(UnibtfError, match=r"r\.json: unknown recipe keys \['lrr'\]"):
        TrainRecipe.from_dict({"lrr": 1.0}, source="r.json")
    with pytest.raises(UnibtfError, match=r"^unknown recipe overrides \['batch'\]"):
        recipe("cpu", batch=3)
