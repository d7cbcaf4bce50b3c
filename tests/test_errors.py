import json

import pytest

from unibtf import UnibtfError, UniversalCodec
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


def test_parameter_error_names_its_parameters_the_library_way_or_the_callers():
    from unibtf.errors import ParameterError as P

    e = P("compare", f"{P.NAME} (neural) and {P.name_of('reference_only')} (measured) "
                     "exclude each other")
    assert str(e) == "compare (neural) and reference_only (measured) exclude each other"
    assert e.parameters == ("compare", "reference_only")
    flags = {"compare": "--compare", "reference_only": "--reference"}
    assert e.naming("--compare", flags.get) == \
        "--compare (neural) and --reference (measured) exclude each other"
    e = P("replace", f"a package exists there; pass {P.NAME} to replace it", spelled="replace=True")
    assert str(e) == "a package exists there; pass replace=True to replace it"
    assert e.naming("--force") == "a package exists there; pass --force to replace it"
    assert isinstance(e, UnibtfError)


@pytest.mark.parametrize("args, line", [
    # a field of the parameter's name gives the flag; parameter_flags maps the others
    (["evaluate", "--synth", "--threads", "0"], "--threads must be 1 .. 1024, got 0"),
    (["evaluate", "--synth", "--refine", "-1"], "--refine must be 0 .. 100000, got -1"),
    (["evaluate", "BTF.h5", "--synth"], "name the materials one way: BTF files, --db DIR (its "
                                        "validation split) or --synth (the 7 held-out"),
    (["demo", "--texels", "0"], "--texels must be 1 .. 4096, got 0"),
])
def test_the_cli_names_its_flag_where_the_library_names_its_parameter(tmp_path, capsys, args,
                                                                       line):
    from unibtf.cli import main

    assert main([*args, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"unibtf {args[0]}: error: {line}") and err.count("\n") == 1, err


def test_the_library_names_its_parameter_not_a_flag():
    from unibtf.demo import run_demo
    from unibtf.errors import ParameterError
    from unibtf.evaluate.report import run_evaluation_command

    with pytest.raises(ParameterError, match=r"^refine_steps must be 0 \.\. 100000, got -1$"):
        run_evaluation_command(synth=True, refine_steps=-1)
    with pytest.raises(ParameterError, match=r"^texels must be 1 \.\. 4096, got 0$"):
        run_demo(texels=0)
