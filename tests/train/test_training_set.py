"""The training set: statistics fitted once on train materials, fresh texels per epoch,
deterministic per-step batches, and the step gathering vs a per-ABRDF reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unibtf import LogStandardize
from unibtf.errors import UnibtfError
from unibtf.formats.container import ContainerBtf
from unibtf.model import CodecConfig, UniversalCodec
from unibtf.train import TrainingSet, read_database, recipe
from unibtf.train.loop import TrainingObjective, step_inputs

SMALL = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)


def test_statistics_are_fitted_once_on_the_train_split(tiny_database):
    tset = TrainingSet.from_database(tiny_database, recipe("paper"))
    entries = read_database(tiny_database)
    train_vals = [ContainerBtf(e.path).load().values for e in entries if e.split == "train"]
    ref = LogStandardize.fit(train_vals)
    assert tset.preprocessing.mu == pytest.approx(ref.mu, rel=1e-6)
    assert tset.preprocessing.sigma == pytest.approx(ref.sigma, rel=1e-6)
    everything = LogStandardize.fit([ContainerBtf(e.path).load().values for e in entries])
    assert abs(everything.mu - ref.mu) > 1e-4  # validation materials are not in the stats
    assert len(tset.train) == 4 and len(tset.validation) == 2
    # stored values are the preprocessed ones
    first = ContainerBtf(entries[0].path).load().values.reshape(-1, 49, 3)
    np.testing.assert_allclose(tset.train.groups[0].values[:36].numpy(),
                               ref.forward(first), atol=1e-5)


def test_every_epoch_draws_fresh_texels_from_every_material(tiny_database):
    tset = TrainingSet.from_database(tiny_database, recipe("paper", texels_per_material=20,
                                                           batch_size=7))
    plans = [tset.epoch_plan(e) for e in (0, 1)]
    for plan in plans:
        rows = torch.cat([r for _, r in plan])
        assert rows.shape[0] == 4 * 20
        assert all(len(r) <= 7 for _, r in plan)
        for i in range(4):  # 20 distinct texels of each 36-texel material
            _, first, count = tset.train.material_rows(i)
            mine = rows[(rows >= first) & (rows < first + count)]
            assert mine.shape[0] == 20 and mine.unique().shape[0] == 20
    assert not torch.equal(torch.cat([r for _, r in plans[0]]),
                           torch.cat([r for _, r in plans[1]]))
    assert tset.steps_per_epoch() == 12  # ceil(80 / 7)


def test_batches_are_a_function_of_seed_and_step(tiny_database):
    r = recipe("cpu", encoder_pairs=20, loss_pairs=10, batch_size=8)
    a = TrainingSet.from_database(tiny_database, r, seed=3)
    b = TrainingSet.from_database(tiny_database, r, seed=3)
    x, y = a.batch(5, 0, 5 % a.steps_per_epoch()), b.batch(5, 0, 5 % b.steps_per_epoch())
    for f in ("rows", "encoder_pairs", "mask", "loss_pairs", "channels"):
        assert torch.equal(getattr(x, f), getattr(y, f))
    # masks keep 20..100 % of the shared pool; channels are permutations
    kept = x.mask.sum(dim=1)
    assert x.mask.shape == (8, 20) and kept.min() >= 4 and kept.max() <= 20
    assert torch.equal(x.channels.sort(dim=1).values, torch.arange(3).expand(8, 3))
    assert x.loss_pairs.shape == (8, 10)
    assert all(row.unique().shape[0] == 10 for row in x.loss_pairs)
    z = a.batch(6, 0, 6 % a.steps_per_epoch())
    assert not torch.equal(x.mask, z.mask[: x.mask.shape[0]]) or \
        not torch.equal(x.encoder_pairs, z.encoder_pairs)


def test_loss_pairs_and_masks_are_uniform_over_pairs_and_rows():
    """Windows of one permutation per step: every pair (every pool entry) is drawn equally
    often, each row's subset is distinct, and rows differ from one another."""
    from unibtf.train.data import _subset_mask, _window_pairs

    g = torch.Generator().manual_seed(0)
    n, count, b, steps = 49, 16, 16, 400
    hits = torch.zeros(n)
    for _ in range(steps):
        lp = _window_pairs(b, n, count, g)
        assert lp.shape == (b, count) and all(r.unique().numel() == count for r in lp)
        hits += torch.bincount(lp.flatten(), minlength=n)
    expected = steps * b * count / n
    assert (hits - expected).abs().max() < 0.1 * expected  # ~6 sigma for a binomial
    masks = torch.stack([_subset_mask(b, 20, 0.2, 1.0, g) for _ in range(steps)])  # [S, B, P]
    kept = masks.sum(dim=2)
    assert kept.min() >= 4 and kept.max() <= 20
    per_entry = masks.mean(dim=(0, 1))  # each pool entry kept equally often (~0.6)
    assert (per_entry - per_entry.mean()).abs().max() < 0.03
    assert not all(torch.equal(masks[0, 0], masks[0, i]) for i in range(1, b))


def test_paper_masks_cover_20_to_100_percent_of_all_pairs(tiny_database):
    tset = TrainingSet.from_database(tiny_database, recipe("paper"))
    fractions = torch.cat([tset.batch(s, 0, s).mask.mean(dim=1) for s in range(8)])
    assert tset.batch(0, 0, 0).encoder_pairs.shape == (49,)
    assert fractions.min() >= 0.2 - 1 / 49 and fractions.max() <= 1.0
    assert fractions.max() - fractions.min() > 0.4  # they really vary


@pytest.mark.parametrize("name,overrides", [("paper", {}),
                                            ("cpu", {"encoder_pairs": 25, "loss_pairs": 12})])
def test_step_loss_equals_per_abrdf_reference(tiny_database, name, overrides):
    """The shared-angular-pass step equals encoding each ABRDF on its own subset with its
    own angular pass (channel permutation, masks and loss gathering included)."""
    tset = TrainingSet.from_database(tiny_database, recipe(name, batch_size=6, **overrides))
    torch.manual_seed(0)
    codec = UniversalCodec(SMALL, tset.preprocessing)
    batch = tset.batch(2, 0, 2)
    group = tset.train.groups[batch.group]
    inputs = step_inputs(group, batch, torch.device("cpu"))
    b = len(batch)
    lpairs = group.n if batch.loss_pairs is None else batch.loss_pairs.shape[1]
    loss = TrainingObjective(codec)(*inputs, b * lpairs * 3)

    total = 0.0
    for i in range(b):
        y = group.values[batch.rows[i]][:, batch.channels[i]]  # [n, 3] permuted
        keep = batch.encoder_pairs[batch.mask[i].bool()]
        w = codec.angular_weights(group.inputs[keep])  # own angular pass
        z = codec.encode_preprocessed(y[keep][None], w)  # [1, k]
        pairs = torch.arange(group.n) if batch.loss_pairs is None else batch.loss_pairs[i]
        pred = codec.decode_preprocessed(z.expand(len(pairs), -1), group.inputs[pairs, :2],
                                         group.inputs[pairs, 2:])
        total = total + (pred - y[pairs]).abs().sum()
    torch.testing.assert_close(loss, total / (b * lpairs * 3), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16])
@pytest.mark.parametrize("contiguous", [True, False])
def test_step_inputs_gather_each_abrdfs_permuted_values(tiny_database, dtype, contiguous):
    """The flat one-pass gather returns each ABRDF's pool and loss-pair values with its
    own channel permutation, as float32 (non-contiguous values: the group copies them
    to a contiguous tensor once)."""
    tset = TrainingSet.from_database(tiny_database, recipe("cpu", batch_size=5,
                                                           encoder_pairs=20, loss_pairs=9))
    group = tset.train.groups[0]
    values = group.values.to(dtype)
    if not contiguous:  # same values, another memory layout
        values = values.transpose(0, 1).contiguous().transpose(0, 1)
    group = type(group)(group.sampling, values, group.inputs, group.offsets, group.counts)
    assert group.values.is_contiguous()
    batch = tset.batch(1, 0, 1)
    pool_in, enc, mask, light_s, view_s, targets = step_inputs(group, batch,
                                                               torch.device("cpu"))
    assert enc.dtype == targets.dtype == torch.float32
    assert enc.shape == (5, 20, 3) and targets.shape == (5, 9, 3)
    for i in range(5):
        y = values[batch.rows[i]].float()[:, batch.channels[i]]  # [n, 3] permuted
        torch.testing.assert_close(enc[i], y[batch.encoder_pairs], rtol=0, atol=0)
        torch.testing.assert_close(targets[i], y[batch.loss_pairs[i]], rtol=0, atol=0)
        torch.testing.assert_close(light_s[i], group.inputs[batch.loss_pairs[i], :2])
        torch.testing.assert_close(view_s[i], group.inputs[batch.loss_pairs[i], 2:])
    torch.testing.assert_close(pool_in, group.inputs[batch.encoder_pairs])
    assert not torch.equal(batch.channels, torch.arange(3).expand(5, 3))  # permutations vary


def test_angular_mlp_runs_once_per_step_on_the_pool(tiny_database):
    tset = TrainingSet.from_database(tiny_database, recipe("cpu", encoder_pairs=30,
                                                           batch_size=8))
    codec = UniversalCodec(SMALL, tset.preprocessing)
    calls = []
    codec.angular.register_forward_hook(lambda m, i, o: calls.append(tuple(i[0].shape)))
    batch = tset.batch(0, 0, 0)
    TrainingObjective(codec)(*step_inputs(tset.train.groups[0], batch, torch.device("cpu")),
                             1.0).backward()
    assert calls == [(30, 4)]  # one pass over the 30 pooled pairs for all 8 ABRDFs


def test_bad_database_errors_name_the_file(tmp_path, make_database):
    with pytest.raises(UnibtfError, match="database.json"):
        read_database(tmp_path)
    (tmp_path / "database.json").write_text('[{"name": "a", "split": "test", "file": "a.h5"}]')
    with pytest.raises(UnibtfError, match="split 'test'"):
        read_database(tmp_path)
    db = make_database(tmp_path / "db", per_class=2, size=3)
    (db / "felt01.h5").unlink()
    with pytest.raises(UnibtfError, match="felt01.h5"):
        TrainingSet.from_database(db, recipe("cpu"))
