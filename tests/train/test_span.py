"""Span training (`unibtf.train.span`, ``unibtf train-span``): the loss is the least-squares
residual in the feature span (and its rank-q cut per material), its gradient is exact
through the detached subspace, training lowers the validation span error and resumes
bit-identically, the refitted universal head beats the parent's on its training texels,
and the command line's defaults are the recipe's."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from unibtf.adapt import is_adaptable
from unibtf.cli import main
from unibtf.errors import UnibtfError
from unibtf.model import UniversalCodec
from unibtf.model.codec import CodecConfig
from unibtf.preprocess import LogStandardize
from unibtf.train.pca_init import pca_initialised_codec
from unibtf.train.span import (
    SpanRecipe,
    refit_universal_head,
    span_loss,
    span_validation,
    train_span,
)
from unibtf.train.texel_sample import sample_texels

PRE = LogStandardize(eps=1e-3, mu=-3.0, sigma=1.2)
SMALL = CodecConfig(latent_size=4, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
TINY = SpanRecipe(steps=30, pairs=40, batch=24, rank=3, materials_per_step=2,
                  texels_per_material=36, validation_interval=10, validation_rank=3,
                  validation_texels=36, lr=3e-3)


def _hidden(seed=0, dtype=torch.float64, act=nn.ReLU):
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(4, 7), act(), nn.Linear(7, 6), act()).to(dtype)


def _numpy_residual(phi, y, rank=0, groups=1):
    phi = np.concatenate([phi, np.ones((len(phi), 1))], 1)
    fit = np.stack([phi @ np.linalg.lstsq(phi, y[:, :, c].T, rcond=None)[0]
                    for c in range(3)], -1).transpose(1, 0, 2)  # [B, P, 3]
    if rank:
        out = []
        for block in np.split(fit.reshape(len(fit), -1), groups):
            mean = block.mean(0)
            vt = np.linalg.svd(block - mean, full_matrices=False)[2][:rank]
            out.append(mean + (block - mean) @ vt.T @ vt)
        fit = np.concatenate(out).reshape(fit.shape)
    return float(np.mean((fit - y) ** 2))


@pytest.mark.parametrize("rank,groups", [(0, 1), (2, 1), (3, 2)])
def test_the_loss_is_the_least_squares_residual(rank, groups):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(30, 4, generator=g, dtype=torch.float64)
    y = torch.randn(8, 30, 3, generator=g, dtype=torch.float64)
    hidden = _hidden()
    got = float(span_loss(hidden, x, y, 1e-12, rank, groups).detach())
    with torch.no_grad():
        want = _numpy_residual(hidden(x).numpy(), y.numpy(), rank, groups)
    assert got == pytest.approx(want, rel=1e-6)
    assert got < float(y.square().mean())  # the span holds part of y


def test_the_rank_cut_gradient_is_exact():
    """The subspace is detached, yet autograd's derivative equals the finite difference of
    the loss with the subspace re-found at every point (the envelope theorem). Smooth
    units and no ridge (the ridge's scale is detached: a constant of the step)."""
    g = torch.Generator().manual_seed(2)
    x = torch.randn(40, 4, generator=g, dtype=torch.float64)
    y = torch.randn(10, 40, 3, generator=g, dtype=torch.float64)
    hidden = _hidden(3, act=nn.Tanh)
    direction = [torch.randn(p.shape, generator=g, dtype=p.dtype) for p in hidden.parameters()]
    loss = span_loss(hidden, x, y, 0.0, 3, 2)
    grads = torch.autograd.grad(loss, list(hidden.parameters()))
    analytic = sum(float((gr * d).sum()) for gr, d in zip(grads, direction))
    h = 1e-6
    values = []
    for sign in (1, -1):
        with torch.no_grad():
            for p, d in zip(hidden.parameters(), direction):
                p.add_(sign * h * d)
            values.append(float(span_loss(hidden, x, y, 0.0, 3, 2)))
            for p, d in zip(hidden.parameters(), direction):
                p.sub_(sign * h * d)
    assert analytic == pytest.approx((values[0] - values[1]) / (2 * h), rel=1e-6)


@pytest.fixture(scope="module")
def start_codec(tiny_database):
    torch.set_num_threads(1)
    return pca_initialised_codec(tiny_database, PRE, 4, model=SMALL, texels_per_material=36,
                                 decoder_steps=60, lr=3e-3)


def test_training_lowers_the_validation_error_and_resumes_exactly(tiny_database, tmp_path,
                                                                  start_codec):
    torch.set_num_threads(1)
    whole = train_span(tiny_database, tmp_path / "a", init=start_codec, recipe=TINY,
                       progress=False)
    rec = whole.training_record
    history = rec["span_validation_history"]
    assert [h["step"] for h in history] == [0, 10, 20, 30]
    assert history[-1]["validation_mse_x1e4"] < 0.9 * history[0]["validation_mse_x1e4"]
    assert rec["steps"] == 30 and rec["materials"] == 4 and rec["texels"] == 4 * 36
    assert is_adaptable(whole.config) and whole.latent_size == 4
    # the start is copied, not trained in place
    assert span_validation(start_codec, sample_texels(tiny_database, "validation", 36,
                                                          1), 3) == pytest.approx(
        history[0]["per_material"])
    train_span(tiny_database, tmp_path / "b", init=start_codec, recipe=TINY, progress=False,
               stop_at=13)
    with pytest.raises(UnibtfError, match="span_checkpoint.pt exists: pass --resume"):
        train_span(tiny_database, tmp_path / "b", init=start_codec, recipe=TINY,
                   progress=False)
    with pytest.raises(UnibtfError, match="recipe differs"):
        train_span(tiny_database, tmp_path / "b", init=start_codec,
                   recipe=dataclasses.replace(TINY, lr=1e-3), progress=False, resume=True)
    resumed = train_span(tiny_database, tmp_path / "b", init=start_codec, recipe=TINY,
                         progress=False, resume=True)
    for (name, a), (_, b) in zip(whole.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), name
    back = UniversalCodec.load(tmp_path / "b" / "model.safetensors")
    assert back.training_record["steps"] == 30
    # the universal code's own validation, in the trainer's fields: the model card reads it
    per = back.training_record["validation_mse_x1e4"]
    assert len(per) == 2 and back.training_record["final_validation_mse_x1e4"] == \
        pytest.approx(np.mean(list(per.values())))
    from unibtf.train.model_card import model_card_markdown

    card = model_card_markdown([tmp_path / "b" / "model.safetensors"])
    assert "span (unibtf train-span)" in card and "steps 30" in card


def test_the_refitted_head_is_the_training_texels_optimum(tiny_database, start_codec):
    """The universal code of the refit (the projection encoder through the new output
    layer) fits the training texels at least as well as the parent's own, at the same k."""
    from unibtf.encode import decode_at_pairs
    from unibtf.sampling import stereographic

    data = sample_texels(tiny_database, "train", 36)
    refit, explained = refit_universal_head(start_codec, data)
    assert 0.0 < explained <= 1.0 and refit.latent_size == 4

    def error(codec):
        s = data.sampling
        z = codec.encode(data.values, s.light, s.view)
        ls = torch.as_tensor(stereographic(s.light), dtype=torch.float32)
        vs = torch.as_tensor(stereographic(s.view), dtype=torch.float32)
        with torch.no_grad():
            y = decode_at_pairs(codec.decoder, torch.from_numpy(z), ls, vs).numpy()
        return float(np.mean((y - PRE.forward(data.values)) ** 2)), z

    parent, _ = error(start_codec)
    mine, _ = error(refit)
    assert mine <= parent * 1.0001


def test_the_command_line(tiny_database, tmp_path, start_codec, capsys):
    start_codec.save(tmp_path / "start.safetensors")
    argv = ["train-span", str(tiny_database), "--init", str(tmp_path / "start.safetensors"),
            "--run-dir", str(tmp_path / "run"), "--steps", "4", "--pairs", "30",
            "--batch", "12", "--texels-per-material", "36", "--no-progress"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "validation rank-32 span MSE x1e4" in out and "(4 steps" in out
    assert "universal code:" in out
    assert UniversalCodec.load(tmp_path / "run" / "model.safetensors").latent_size == 4
    assert main(argv) == 2  # the checkpoint exists: refused with one line
    assert "pass --resume" in capsys.readouterr().err


def test_the_command_line_defaults_are_the_recipe():
    from unibtf.cli.train_span import TrainSpan

    flags = {f.name: f.default for f in dataclasses.fields(TrainSpan)}
    recipe = dataclasses.asdict(SpanRecipe())
    shared = set(flags) & set(recipe)
    assert len(shared) == 9
    assert {name: flags[name] for name in shared} == {name: recipe[name] for name in shared}


def _two_sampling_database(folder):
    """wood and felt at tiny49 (3 each, the last validation), stone and leather at a
    6 x 6 ring set (3 each): one database of two samplings, labelled."""
    import json

    from train_fixtures import write_tiny_database

    from unibtf.sampling import Sampling, directions_from_degrees

    d = directions_from_degrees([10, 40, 40, 40, 70, 70], [30, 90, 210, 330, 0, 180])
    other = Sampling.product(d, d, name="ring36")
    entries = []
    for classes, sampling, label in ((("wood", "felt"), None, "tiny49"),
                                     (("stone", "leather"), other, "ring36")):
        write_tiny_database(folder, classes, sampling=sampling)
        entries += [dict(e, sampling=label) for e in
                    json.loads((folder / "database.json").read_text())]
    (folder / "database.json").write_text(json.dumps(entries))
    return folder


def _check_every_pool_learns(rec: dict, pools: list[str]) -> dict:
    """The record of a run on 8 training materials (36 texels each) names ``pools`` in
    turn order, the first's sampling the head refit's, validates each apart and lowers
    each one's error by 10 %; returns the first validation."""
    assert rec["samplings"] == pools and rec["sampling"] == pools[0].split("/")[0]
    assert rec["materials"] == 8 and rec["texels"] == 8 * 36
    first, last = rec["span_validation_history"][0], rec["span_validation_history"][-1]
    assert set(first["per_sampling"]) == set(pools)
    for name in pools:  # every pool's span learns
        assert last["per_sampling"][name] < 0.9 * first["per_sampling"][name]
    return first


def test_every_sampling_trains_the_span_in_turn(tmp_path, start_codec):
    """Each sampling's texels train the span at that sampling's pairs (round robin), are
    validated per sampling, and the run resumes exactly across the turns; --samplings
    picks them, and a label the database lacks is refused with what it has."""
    torch.set_num_threads(1)
    db = _two_sampling_database(tmp_path / "db")
    both = train_span(db, tmp_path / "a", init=start_codec, recipe=TINY, progress=False)
    rec = both.training_record
    first = _check_every_pool_learns(rec, ["tiny49", "ring36"])
    assert set(first["per_material"]) == {"wood03", "felt03", "stone03", "leather03"}
    assert set(rec["validation_mse_x1e4"]) == set(first["per_material"])
    train_span(db, tmp_path / "b", init=start_codec, recipe=TINY, progress=False, stop_at=7)
    with pytest.raises(UnibtfError, match="samplings differs"):
        train_span(db, tmp_path / "b", init=start_codec, recipe=TINY, progress=False,
                   resume=True, samplings=["ring36"])
    resumed = train_span(db, tmp_path / "b", init=start_codec, recipe=TINY, progress=False,
                         resume=True)
    for (name, a), (_, b) in zip(both.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), name
    one = train_span(db, tmp_path / "c", init=start_codec, recipe=TINY, progress=False,
                     samplings=["ring36"])
    assert one.training_record["samplings"] == ["ring36"]
    assert set(one.training_record["validation_mse_x1e4"]) == {"stone03", "leather03"}
    assert "per_sampling" not in one.training_record["span_validation_history"][0]
    # trained on ring36 alone, the span is not the round robin's
    assert not torch.equal(one.decoder.net[0].weight, both.decoder.net[0].weight)
    with pytest.raises(UnibtfError, match="no training material has sampling 'ubo2014' "
                                          r"\(it has 'tiny49', 'ring36'\)"):
        train_span(db, tmp_path / "d", init=start_codec, recipe=TINY, progress=False,
                   samplings=["ubo2014"])


def _two_source_database(folder):
    """wood and felt from source "synth" (entries without a source key, as old databases
    wrote them), stone and leather from "mitsuba" (3 each, the last validation), all at
    tiny49: one sampling rendered by two sources."""
    import json

    from train_fixtures import write_tiny_database

    write_tiny_database(folder, ("wood", "felt", "stone", "leather"))
    entries = [dict(e, sampling="tiny49") if e["class"] in ("wood", "felt") else
               dict(e, sampling="tiny49", source="mitsuba")
               for e in json.loads((folder / "database.json").read_text())]
    (folder / "database.json").write_text(json.dumps(entries))
    return folder


def test_each_source_of_a_sampling_takes_its_own_turn(tmp_path, start_codec):
    """Where two sources render one sampling, each is a pool of its own: trained in turn,
    validated apart, the head refit pooling both (its output layer is the closed-form
    refit of both pools' texels, not of one's); --no-by-source pools them in one turn."""
    from unibtf.train.span import refit_universal_head
    from unibtf.train.texel_sample import concat_samples, sample_texels, split_pools

    torch.set_num_threads(1)
    db = _two_source_database(tmp_path / "db")
    assert split_pools(db, "train") == [("tiny49", "synth"), ("tiny49", "mitsuba")]
    assert split_pools(db, "train", by_source=False) == [("tiny49", None)]
    with pytest.raises(UnibtfError, match="no training material has sampling 'tiny49' from "
                                          r"source 'file' \(it has \{'tiny49/synth': 4, "
                                          r"'tiny49/mitsuba': 4\}\)"):
        sample_texels(db, "train", 8, 0, "tiny49", "file")
    split = train_span(db, tmp_path / "a", init=start_codec, recipe=TINY, progress=False)
    rec = split.training_record
    _check_every_pool_learns(rec, ["tiny49/synth", "tiny49/mitsuba"])
    pools = [sample_texels(db, "train", TINY.texels_per_material, 0, "tiny49", source)
             for source in ("synth", "mitsuba")]
    assert [p.label for p in pools] == ["tiny49/synth", "tiny49/mitsuba"]
    # the run's head is the closed-form refit, from the start's head and the trained
    # hidden layers, of both pools' texels, not of the first pool's
    trained = copy.deepcopy(start_codec)
    trained.decoder.net[:-1].load_state_dict(split.decoder.net[:-1].state_dict())
    both, explained = refit_universal_head(trained, concat_samples(pools))
    one, _ = refit_universal_head(trained, pools[0])
    head = split.decoder.net[-1].weight
    assert rec["head_refit_explained"] == pytest.approx(explained, abs=1e-9)
    assert torch.allclose(both.decoder.net[-1].weight, head, atol=1e-6)
    assert not torch.allclose(one.decoder.net[-1].weight, head, atol=1e-3)
    pooled = train_span(db, tmp_path / "b", init=start_codec, recipe=TINY, progress=False,
                        by_source=False)
    assert pooled.training_record["samplings"] == ["tiny49"]
    assert "per_sampling" not in pooled.training_record["span_validation_history"][0]
    assert not torch.equal(pooled.decoder.net[0].weight, split.decoder.net[0].weight)
    with pytest.raises(UnibtfError, match="samplings differs"):
        train_span(db, tmp_path / "a", init=start_codec, recipe=TINY, progress=False,
                   resume=True, by_source=False)


def test_a_checkpoint_from_before_the_samplings_key_resumes(tiny_database, tmp_path,
                                                            start_codec):
    """A span checkpoint written before runs trained several samplings (no "samplings"
    key) resumes a one-sampling run; a run of several samplings refuses it."""
    from unibtf.train.checkpoint import _safe_load, save_checkpoint
    from unibtf.train.span import SPAN_CHECKPOINT_NAME

    torch.set_num_threads(1)
    recipe = dataclasses.replace(TINY, steps=12)
    whole = train_span(tiny_database, tmp_path / "a", init=start_codec, recipe=recipe,
                       progress=False)
    train_span(tiny_database, tmp_path / "b", init=start_codec, recipe=recipe,
               progress=False, stop_at=5)
    path = tmp_path / "b" / SPAN_CHECKPOINT_NAME
    state = _safe_load(path)
    del state["samplings"]
    save_checkpoint(path, state)
    resumed = train_span(tiny_database, tmp_path / "b", init=start_codec, recipe=recipe,
                         progress=False, resume=True)
    for (name, a), (_, b) in zip(whole.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), name
    db = _two_sampling_database(tmp_path / "db2")
    train_span(db, tmp_path / "c", init=start_codec, recipe=recipe, progress=False,
               stop_at=5)
    path = tmp_path / "c" / SPAN_CHECKPOINT_NAME
    state = _safe_load(path)
    del state["samplings"]
    save_checkpoint(path, state)
    with pytest.raises(UnibtfError, match="samplings differs"):
        train_span(db, tmp_path / "c", init=start_codec, recipe=recipe, progress=False,
                   resume=True)
