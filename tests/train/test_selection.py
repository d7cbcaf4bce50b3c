"""Training on part of a mixed database and the sampling mix: entries select by source,
class and sampling (old entries default), an empty selection is one line, the selection
is recorded and checked on resume; a mixed-sampling database (rings81 + sparse + a small
product) trains; the mix shares an epoch's batches as asked and None is the old plan."""

from __future__ import annotations

import json

import pytest
import torch
from mixed_fixtures import small_product, tiny_sampling, write_mixed_database

from unibtf.cli import main as cli_main
from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig
from unibtf.sampling import Sampling, sampling_kind
from unibtf.train import read_database, recipe, train
from unibtf.train.data import TrainingSet, select_entries, step_generator

SMALL = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
FAST = dict(encoder_pairs=12, loss_pairs=10, batch_size=8, warmup_steps=2,
            validation_interval=4, validation_texels=8, final_validation_texels=16)


@pytest.fixture
def mixed(tmp_path):
    """wood: synth and mitsuba at tiny49; felt: synth at sparse40 (3 materials each)."""
    return write_mixed_database(tmp_path / "db", [
        ("wood", "synth", tiny_sampling(), 3), ("wood", "mitsuba", tiny_sampling(), 3),
        ("felt", "synth", Sampling.sparse(40, seed=1), 3)], size=4)


def test_entries_select_by_source_class_and_sampling(mixed):
    entries = read_database(mixed)
    names = {e.name for e in select_entries(entries, sources=["mitsuba"])}
    assert names == {"wood01-mitsuba", "wood02-mitsuba", "wood03-mitsuba"}
    assert {e.name for e in select_entries(entries, classes=["felt"])} == \
        {"felt01-sparse40", "felt02-sparse40", "felt03-sparse40"}
    by_kind = select_entries(entries, samplings=["sparse"])  # a kind ...
    assert by_kind == select_entries(entries, samplings=["sparse40"])  # ... or a name
    assert len(by_kind) == 3
    both = select_entries(entries, sources=["synth"], classes=["wood"])
    assert [e.name for e in both] == ["wood01", "wood02", "wood03"]
    tset = TrainingSet.from_database(mixed, recipe("cpu", **FAST), sources=["synth"],
                                     samplings=["tiny49", "sparse"])
    assert sorted(tset.train.names) == ["felt01-sparse40", "felt02-sparse40", "wood01", "wood02"]
    assert sorted(tset.validation.names) == ["felt03-sparse40", "wood03"]
    sel = tset.selection
    assert sel["sources"] == ["synth"] and sel["classes"] is None
    assert sel["samplings"] == ["tiny49", "sparse"] and sel["train_materials"] == 4
    assert sel["samplings_held"] == {"sparse40": 2, "tiny49": 2}
    assert sel["classes_held"] == {"felt": 2, "wood": 2} and sel["validation_materials"] == 2


def test_old_entries_default_their_source_and_read_their_sampling(tmp_path):
    db = write_mixed_database(tmp_path / "db", [("wood", "synth", tiny_sampling(), 2),
                                                ("felt", "synth", small_product(), 2)],
                              size=3, old_style=True)
    raw = json.loads((db / "database.json").read_text())
    raw[0].update(format="UBO2014 DFMF", referenced=True)  # what make-database --from writes
    (db / "database.json").write_text(json.dumps(raw))
    entries = read_database(db)
    assert [e.source for e in entries] == ["file", "synth", "synth", "synth"]
    assert all(e.sampling is None for e in entries)
    assert [e.name for e in select_entries(entries, samplings=["small16"])] == \
        ["felt01-small16", "felt02-small16"]
    assert entries[2].sampling == "small16"  # read from the file on the way


def test_an_empty_selection_is_one_line(mixed, tmp_path, capsys):
    with pytest.raises(UnibtfError, match=r"database.json: the selection \(classes metal\) "
                                          r"leaves no 'train' material; the database holds "
                                          r"sources mitsuba, synth, classes felt, wood"):
        TrainingSet.from_database(mixed, recipe("cpu"), classes=["metal"])
    with pytest.raises(UnibtfError, match="unknown source"):
        select_entries(read_database(mixed), sources=["blender"])
    assert cli_main(["train", str(mixed), "--run-dir", str(tmp_path / "r"), "--sources",
                     "file"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "leaves no 'train' material" in err[0]
    assert not (tmp_path / "r").exists()


def test_a_run_records_its_selection_and_resumes_only_with_it(mixed, tmp_path):
    kw = dict(recipe="cpu", model=SMALL, progress=False, **FAST)
    codec = train(mixed, tmp_path / "r", steps=3, classes=["wood"], sources=["mitsuba"], **kw)
    sel = codec.training_record["selection"]
    assert sel["classes"] == ["wood"] and sel["sources"] == ["mitsuba"]
    assert sel["train_materials"] == 2 and sel["sources_held"] == {"mitsuba": 2}
    assert set(codec.training_record["validation_mse_x1e4"]) == {"wood03-mitsuba"}
    saved = json.loads((tmp_path / "r" / "model.json").read_text())["training"]["selection"]
    assert saved == sel
    from unibtf.train.model_card import write_model_card

    card = write_model_card([tmp_path / "r" / "model.safetensors"], tmp_path / "CARD.md")
    assert "- trained on: sources mitsuba; classes wood (2 train materials: mitsuba 2, " \
           "tiny49 2)" in card.read_text()
    with pytest.raises(UnibtfError, match="selection of sources, classes or samplings"):
        train(mixed, tmp_path / "r", steps=4, resume=True, classes=["wood"], **kw)
    again = train(mixed, tmp_path / "r", steps=4, resume=True, classes=["wood"],
                  sources=["mitsuba"], **kw)
    assert again.training_record["steps"] == 4


def test_a_mixed_sampling_database_trains_two_steps(tmp_path):
    db = write_mixed_database(tmp_path / "db", [
        ("wood", "synth", Sampling.rings81(), 2), ("felt", "synth", Sampling.sparse(60, 3), 2),
        ("wool", "mitsuba", small_product(), 2)], size=3)
    codec = train(db, tmp_path / "r", recipe="cpu", model=SMALL, steps=2, progress=False,
                  sampling_mix=(("rings81", 1), ("sparse", 1), ("custom", 1)), **FAST)
    rec = codec.training_record
    assert rec["steps"] == 2 and [list(p) for p in rec["recipe_fields"]["sampling_mix"]] == [
        ["rings81", 1.0], ["sparse", 1.0], ["custom", 1.0]]
    assert rec["selection"]["samplings_held"] == {"rings81": 1, "small16": 1, "sparse60": 1}
    assert set(rec["validation_mse_x1e4"]) == {"wood02", "felt02-sparse60",
                                               "wool02-mitsuba-small16"}
    tset = TrainingSet.from_database(db, recipe("cpu", **FAST))
    assert sorted(g.n for g in tset.train.groups) == [16, 60, 6561]


def _old_plan(tset, epoch):
    """The epoch plan as written before the sampling mix existed (reference)."""
    g = step_generator(tset.seed, epoch, stream=1)
    r = tset.recipe
    per_group = {}
    for i in range(len(tset.train)):
        gi, first, count = tset.train.material_rows(i)
        if count >= r.texels_per_material:
            pick = torch.randperm(count, generator=g)[: r.texels_per_material]
        else:
            pick = torch.randint(count, (r.texels_per_material,), generator=g)
        per_group.setdefault(gi, []).append(pick + first)
    batches = []
    for gi in sorted(per_group):
        rows = torch.cat(per_group[gi])
        rows = rows[torch.randperm(rows.shape[0], generator=g)]
        batches += [(gi, rows[s:s + r.batch_size]) for s in range(0, rows.shape[0], r.batch_size)]
    order = torch.randperm(len(batches), generator=g).tolist()
    return [batches[j] for j in order]


def _kinds(tset, plan):
    out = {}
    for gi, rows in plan:
        k = sampling_kind(tset.train.groups[gi].sampling.name)
        out[k] = out.get(k, 0) + 1
    return out


def test_no_mix_is_the_old_plan_and_a_mix_shares_the_batches(mixed):
    base = recipe("cpu", texels_per_material=10, batch_size=4)
    plain = TrainingSet.from_database(mixed, base, seed=7)  # 4 wood (custom) + 2 felt (sparse)
    for epoch in range(3):
        plan, ref = plain.epoch_plan(epoch), _old_plan(plain, epoch)
        assert [gi for gi, _ in plan] == [gi for gi, _ in ref]
        assert all(torch.equal(a, b) for (_, a), (_, b) in zip(plan, ref))
    total = plain.steps_per_epoch()
    assert total == 10 + 5 and _kinds(plain, plain.epoch_plan(0)) == {"custom": 10, "sparse": 5}
    for weights, expect in (((("custom", 1), ("sparse", 1)), {"custom": 8, "sparse": 7}),
                            ((("custom", 1), ("sparse", 4)), {"custom": 3, "sparse": 12}),
                            ((("custom", 0), ("sparse", 1)), {"sparse": 15})):
        mixed_set = TrainingSet.from_database(mixed, recipe(base, sampling_mix=weights), seed=7)
        assert mixed_set.steps_per_epoch() == total
        for epoch in range(2):
            plan = mixed_set.epoch_plan(epoch)
            assert _kinds(mixed_set, plan) == expect
            assert all(0 < len(rows) <= 4 for _, rows in plan)
            for gi, rows in plan:  # each batch's rows are its group's texels
                assert int(rows.max()) < mixed_set.train.groups[gi].values.shape[0]
        if expect.get("sparse") == 12:  # 2 materials x 10 texels = 5 batches a round:
            rows = torch.cat([r for gi, r in mixed_set.epoch_plan(0)  # 3 rounds, cut to 12
                              if sampling_kind(mixed_set.train.groups[gi].sampling.name)
                              == "sparse"])
            assert rows.shape[0] == 48
            for i, name in enumerate(mixed_set.train.names):
                if name.startswith("felt"):
                    _, first, count = mixed_set.train.material_rows(i)
                    assert ((rows >= first) & (rows < first + count)).sum() > 10


@pytest.mark.parametrize("mix,message", [
    ((("sparse", -1.0), ("custom", 1.0)), "must be a finite number >= 0"),
    ((("sparse", float("nan")),), "must be a finite number >= 0"),
    ((("dome2", 1.0),), "unknown sampling kind 'dome2'"),
    ((("sparse", 0.0), ("custom", 0.0)), "at least one kind with a weight > 0"),
    ((("sparse", 1.0), ("sparse", 2.0)), "names a kind twice"),
])
def test_bad_mix_weights_are_refused(mix, message):
    with pytest.raises(UnibtfError, match=message):
        recipe("cpu", sampling_mix=mix)


def test_a_mix_must_weigh_exactly_the_kinds_present(mixed, tmp_path, capsys):
    with pytest.raises(UnibtfError, match="names ubo2014, which no selected train material"):
        TrainingSet.from_database(mixed, recipe("cpu", sampling_mix=(
            ("ubo2014", 1), ("custom", 1), ("sparse", 1))))
    with pytest.raises(UnibtfError, match="include sampling kind.* sparse that sampling_mix"):
        TrainingSet.from_database(mixed, recipe("cpu", sampling_mix=(("custom", 1),)))
    # selecting the samplings away makes the same mix fit
    tset = TrainingSet.from_database(mixed, recipe("cpu", sampling_mix=(("custom", 1),)),
                                     samplings=["custom"])
    assert len(tset.train) == 4
    assert cli_main(["train", str(mixed), "--run-dir", str(tmp_path / "r"), "--sampling-mix",
                     "custom"]) == 2
    assert "expected KIND=WEIGHT" in capsys.readouterr().err


def test_the_recipe_caps_the_texels_each_material_loads(mixed):
    """max_texels_per_material loads a fixed subset of each material (size 4: 16 texels),
    the same rows in two loads; entries with their own max_texels keep theirs."""
    full = TrainingSet.from_database(mixed, recipe("cpu", **FAST), sources=["synth"])
    capped = TrainingSet.from_database(mixed, recipe("cpu", max_texels_per_material=5,
                                                     **FAST), sources=["synth"])
    again = TrainingSet.from_database(mixed, recipe("cpu", max_texels_per_material=5,
                                                    **FAST), sources=["synth"])
    assert [full.train.material_rows(i)[2] for i in range(len(full.train))] == [16] * 4
    assert [capped.train.material_rows(i)[2] for i in range(len(capped.train))] == [5] * 4
    assert [capped.validation.material_rows(i)[2]
            for i in range(len(capped.validation))] == [5] * 2
    for a, b in zip(capped.train.groups, again.train.groups):
        assert torch.equal(a.values, b.values)
    assert recipe("cpu", max_texels_per_material=5).to_dict()["max_texels_per_material"] == 5
    assert "max_texels_per_material" not in recipe("cpu").to_dict()
    with pytest.raises(UnibtfError, match="max_texels_per_material must be an integer >= 1"):
        recipe("cpu", max_texels_per_material=0)
