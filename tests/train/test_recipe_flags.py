"""`unibtf train`'s recipe flags are derived from `TrainRecipe`: one flag per field (the
run's --epochs for ``epochs``), typed from the annotation, helped by the field's
docstring, defaulting to the chosen recipe's value; the old spellings still work; a
library error about a parameter is worded with its flag."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, replace

import pytest

from unibtf.cli import build_parser, main
from unibtf.cli.command import arg, command, field_docs
from unibtf.cli.train import RECIPE_FLAGS, RecipesOwn, Train, _with_recipe_flags
from unibtf.errors import ParameterError
from unibtf.train import RECIPES, TrainRecipe, recipe


def _train_parser():
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices["train"]


def _parsed(*flags: str) -> Train:
    ns = _train_parser().parse_args(["db", *flags])
    return Train(**{f.name: getattr(ns, f.name) for f in dataclasses.fields(Train)})


@dataclass
class _Documented:
    plain: int = 1
    """One line."""
    wrapped: float | None = None
    """Two
    lines."""
    bare: str = "x"
    after: bool = True
    """The last one."""


def test_field_docs_reads_the_docstring_under_each_field():
    assert field_docs(_Documented) == {"plain": "One line.", "wrapped": "Two\nlines.",
                                       "after": "The last one."}


def test_every_recipe_field_has_one_flag_with_its_docstring_as_help():
    fields = {f.name for f in dataclasses.fields(TrainRecipe)}
    assert set(RECIPE_FLAGS) | {"epochs"} == fields and "epochs" not in RECIPE_FLAGS
    docs = field_docs(TrainRecipe)
    assert set(docs) == fields  # every field of the recipe is documented
    actions = {a.dest: a for a in _train_parser()._actions}
    for name, flag in RECIPE_FLAGS.items():
        action = actions[name]
        assert flag in action.option_strings, name
        first_words = " ".join(docs[name].split()[:3]).replace("``", "").replace("`", "")
        assert action.help.startswith(first_words), (name, action.help)
        assert isinstance(action.default, RecipesOwn)
    assert "Peak learning rate." in actions["lr"].help
    assert "paper 0.2, cpu 0.002, finetune 0.0003" in actions["lr"].help % {}
    assert actions["epochs"].option_strings == ["--epochs"] and actions["epochs"].default is None


def test_recipe_flags_sit_under_their_own_heading_without_collisions():
    parser = _train_parser()
    groups = {g.title: {a.dest for a in g._group_actions} for g in parser._action_groups}
    recipe_group = next(t for t in groups if t and t.startswith("recipe fields"))
    assert groups[recipe_group] == set(RECIPE_FLAGS)
    assert groups["options"] & set(RECIPE_FLAGS) == set()
    strings = [s for a in parser._actions for s in a.option_strings]
    assert len(strings) == len(set(strings))
    help_text = parser.format_help()
    assert help_text.index("recipe fields") > help_text.index("--progress")

    class Clashing:
        lr: float = arg(0.1, help="a flag of the run that a recipe field also names")

    with pytest.raises(TypeError, match="'lr' collides"):
        _with_recipe_flags(Clashing)


def test_no_recipe_flag_keeps_every_field_of_the_recipe():
    t = _parsed()
    assert t.recipe_overrides() == {}
    assert recipe(t.recipe, **t.recipe_overrides()) == RECIPES["cpu"][1]


def test_recipe_flags_parse_to_the_fields_types():
    t = _parsed("--recipe", "paper", "--optimizer", "adam", "--lr", "0.5", "--warmup-steps", "7",
                "--grad-clip", "none", "--encoder-pairs", "12", "--loss-pairs", "None",
                "--no-permute-channels", "--validation-pairs", "33",
                "--sampling-mix", "rings81=3", "sparse=1", "--loss", "l2",
                "--max-texels-per-material", "9", "--memory-limit-gb", "none")
    o = t.recipe_overrides()
    assert o == {"optimizer": "adam", "lr": 0.5, "warmup_steps": 7, "grad_clip": None,
                 "encoder_pairs": 12, "loss_pairs": None, "permute_channels": False,
                 "validation_pairs": 33, "sampling_mix": (("rings81", 3.0), ("sparse", 1.0)),
                 "loss": "l2", "max_texels_per_material": 9, "memory_limit_gb": None}
    assert type(o["lr"]) is float and type(o["warmup_steps"]) is int
    r = recipe(t.recipe, **o)
    assert r == replace(RECIPES["paper"][1], **o)
    assert _parsed("--permute-channels").recipe_overrides() == {"permute_channels": True}
    assert _parsed("--sampling-mix", "none").recipe_overrides() == {"sampling_mix": None}


def test_the_old_spellings_set_the_same_fields():
    t = _parsed("--batch-size", "8", "--lr", "0.01", "--validation-interval", "3",
                "--checkpoint-minutes", "0", "--memory-limit", "2.5", "--max-texels", "7",
                "--sampling-mix", "custom=1")
    assert t.recipe_overrides() == {
        "batch_size": 8, "lr": 0.01, "validation_interval": 3, "checkpoint_minutes": 0.0,
        "memory_limit_gb": 2.5, "max_texels_per_material": 7,
        "sampling_mix": (("custom", 1.0),)}


def test_recipe_choices_come_from_the_recipes(capsys):
    action = next(a for a in _train_parser()._actions if a.dest == "recipe")
    assert action.choices == list(RECIPES) and action.default == "cpu"
    for name, (description, _) in RECIPES.items():
        assert name in action.help and description.split(":")[0] in action.help
    with pytest.raises(SystemExit) as e:
        _train_parser().parse_args(["db", "--recipe", "fast"])
    assert e.value.code == 2 and "invalid choice: 'fast'" in capsys.readouterr().err


@pytest.mark.parametrize("flags,expect", [
    (["--lr", "fast"], "invalid float value: 'fast'"),
    (["--loss-pairs", "many"], "invalid int or none value: 'many'"),
    (["--batch-size", "none"], "invalid int value: 'none'"),  # not optional: no none
])
def test_badly_typed_recipe_flags_are_refused_by_the_parser(flags, expect, capsys):
    with pytest.raises(SystemExit) as e:
        _train_parser().parse_args(["db", *flags])
    assert e.value.code == 2 and expect in capsys.readouterr().err


def test_a_missing_checkpoint_names_resume_in_the_library_and_the_flag_in_the_cli(
        tiny_database, tmp_path, capsys):
    from unibtf.train import train

    with pytest.raises(ParameterError) as e:
        train(tiny_database, tmp_path / "none", resume=True, progress=False)
    assert e.value.parameter == "resume" and "--" not in str(e.value)
    assert str(e.value).endswith("no checkpoint to resume from (start without resume)")
    assert main(["train", str(tiny_database), "--run-dir", str(tmp_path / "none2"),
                 "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("(start without --resume)")


def test_a_diverging_run_names_lr_in_the_library_and_the_flag_in_the_cli(
        tiny_database, tmp_path, capsys):
    kw = ["--recipe", "paper", "--model", "cpu", "--latent-size", "8", "--steps", "6",
          "--validation-texels", "4", "--final-validation-texels", "4", "--no-progress"]
    assert main(["train", str(tiny_database), "--run-dir", str(tmp_path / "r"),
                 "--lr", "1e30", *kw]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-finite" in err[0]
    assert "the learning rate (--lr) is too high" in err[0]
    assert not (tmp_path / "r" / "model.safetensors").exists()


def test_parameter_error_words_the_parameter_either_way():
    e = ParameterError("lr", f"lower the learning rate ({ParameterError.NAME}), now 3")
    assert str(e) == "lower the learning rate (lr), now 3" and e.parameter == "lr"
    assert e.naming("--lr") == "lower the learning rate (--lr), now 3"


def test_other_commands_keep_their_flags():
    """The machinery's additions (groups, aliases, parse) change no other command."""
    @command("_probe_only")
    class Probe:
        """Probe."""

        count: int = arg(3, help="how many")
        flag_on: bool = arg(True, help="a switch")

    from unibtf.cli import command as command_module

    try:
        import argparse

        p = argparse.ArgumentParser()
        command_module.add_to_parser(Probe, p)
        assert [g.title for g in p._action_groups] == ["positional arguments", "options"]
        ns = p.parse_args([])
        assert (ns.count, ns.flag_on) == (3, True)
        helps = {a.dest: a.help for a in p._actions}
        assert helps["count"] == "how many (default: 3)" and helps["flag_on"] == "a switch"
    finally:
        command_module.COMMANDS.pop("_probe_only")


def test_building_the_flags_imports_no_torch():
    """The recipe flags read unibtf.train.recipes; unibtf.train loads its other names on
    first use, so `unibtf --help` stays as quick as before."""
    import subprocess
    import sys

    code = ("import sys; from unibtf.cli import build_parser; build_parser(); "
            "import unibtf.train as t; assert 'torch' not in sys.modules, 'torch loaded'; "
            "t.Trainer; assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
