"""Training from disk above the RAM cap: the streamed batches are the in-memory ones
(rows and values, every step of several epochs, two samplings of different n, float32
and float16), a run from disk ends with the same weights, the cache is reused until a
file changes, and peak memory stays under the cap (a subprocess, a set ~6x the cap)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from mixed_fixtures import small_product, tiny_sampling, write_mixed_database

from unibtf.errors import UnibtfError
from unibtf.model import CodecConfig
from unibtf.sampling import Sampling, directions_from_degrees
from unibtf.train import data as train_data
from unibtf.train import recipe, train
from unibtf.train.data import TrainingSet
from unibtf.train.loop import step_inputs
from unibtf.train.stream import CACHE_NAME, DiskValues

SMALL = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                    encoder_hidden=32, decoder_hidden=24, decoder_layers=2)
FAST = dict(encoder_pairs=12, loss_pairs=10, batch_size=8, warmup_steps=2,
            validation_interval=4, validation_texels=8, final_validation_texels=16)
STREAM = 1e-9  # GB: any set streams
CPU = torch.device("cpu")


@pytest.fixture
def two_samplings(tmp_path) -> Path:
    """wood at 49 pairs and felt at 16 (3 train + 1 validation each), 5 x 5 texels."""
    return write_mixed_database(tmp_path / "db", [("wood", "synth", tiny_sampling(), 4),
                                                  ("felt", "synth", small_product(), 4)],
                                size=5)


@pytest.mark.parametrize("half", [False, True])
def test_streamed_batches_equal_the_in_memory_ones(two_samplings, tmp_path, monkeypatch, half):
    if half:  # the dtype rule of large sets: float16 on disk and in memory alike
        monkeypatch.setattr(train_data, "MEMORY_FLOAT32_LIMIT", 0)
    r = recipe("cpu", texels_per_material=9, memory_limit_gb=None, **FAST)
    mem = TrainingSet.from_database(two_samplings, r, seed=5)
    disk = TrainingSet.from_database(two_samplings, recipe(r, memory_limit_gb=STREAM), seed=5,
                                     cache_dir=tmp_path / "run")
    assert mem.stream is None and disk.stream["cache"] == str(tmp_path / "run" / CACHE_NAME)
    assert sorted(g.n for g in disk.train.groups) == [16, 49]
    assert all(isinstance(g.values, DiskValues) for g in disk.train.groups)
    dtype = torch.float16 if half else torch.float32
    assert {g.values.dtype for g in mem.train.groups + disk.train.groups} == {dtype}
    assert disk.preprocessing == mem.preprocessing
    spe = mem.steps_per_epoch()
    assert spe == disk.steps_per_epoch() == 2 * -(-27 // 8)
    groups_seen = set()
    for step in range(3 * spe):  # three epochs, every step
        epoch, index = divmod(step, spe)
        a, b = mem.batch(step, epoch, index), disk.batch(step, epoch, index)
        assert torch.equal(a.rows, b.rows)
        ga, la = mem.batch_values(step, a)
        gb, lb = disk.batch_values(step, b)
        assert ga is mem.train.groups[a.group] and la is a  # in memory: unchanged
        torch.testing.assert_close(gb.values, ga.values[a.rows], rtol=0, atol=0)
        for x, y in zip(step_inputs(ga, la, CPU), step_inputs(gb, lb, CPU)):
            assert torch.equal(x, y)
        groups_seen.add(a.group)
    assert groups_seen == {0, 1}
    stats = disk.stream_stats()
    assert stats["steps_read"] == 3 * spe and stats["queue_depth"] == 2
    disk.close()
    for (gi, rows, _), (gj, rows_b, _) in zip(mem.validation_rows(4, None),
                                              disk.validation_rows(4, None)):
        assert gi == gj and torch.equal(rows, rows_b)
        assert torch.equal(mem.validation.groups[gi].values[rows],
                           disk.validation.groups[gi].values[rows])


def test_disk_values_read_any_rows(tmp_path):
    import h5py

    values = np.arange(7 * 5 * 3, dtype=np.float32).reshape(7, 5, 3)
    with h5py.File(tmp_path / "v.h5", "w") as f:
        ds = f.create_dataset("v", data=values)
        offset = ds.id.get_offset()
    d = DiskValues(tmp_path / "v.h5", offset, values.shape, torch.float32)
    rows = torch.tensor([6, 2, 3, 3, 0, 4])  # unsorted, a duplicate, a run of consecutive rows
    assert torch.equal(d[rows], torch.from_numpy(values[rows.numpy()]))
    assert torch.equal(d[2:5], torch.from_numpy(values[2:5]))
    with pytest.raises(IndexError):
        d[torch.tensor([7])]
    with pytest.raises(UnibtfError, match="shorter than its values"):
        DiskValues(tmp_path / "v.h5", offset, (8, 5, 3), torch.float32)


def test_a_run_from_disk_ends_with_the_weights_of_a_run_in_memory(two_samplings, tmp_path):
    kw = dict(recipe="cpu", model=SMALL, steps=10, progress=False, seed=2, **FAST)
    a = train(two_samplings, tmp_path / "mem", memory_limit_gb=None, **kw)
    b = train(two_samplings, tmp_path / "disk", memory_limit_gb=STREAM, **kw)
    assert (tmp_path / "disk" / CACHE_NAME).is_file()
    assert not (tmp_path / "mem" / CACHE_NAME).exists()
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    ra, rb = a.training_record, b.training_record
    assert ra["stream"] is None and rb["stream"]["steps_read"] == 10
    assert rb["validation_mse_x1e4"] == ra["validation_mse_x1e4"]
    # resuming with another RAM cap is the same run (the cap changes where rows come from)
    c = train(two_samplings, tmp_path / "disk", memory_limit_gb=None, resume=True,
              **{**kw, "steps": 12})
    assert c.training_record["steps"] == 12
    d = train(two_samplings, tmp_path / "disk", memory_limit_gb=STREAM, resume=True,
              **{**kw, "steps": 14})  # streaming again: the run's cache is reused
    assert d.training_record["steps"] == 14 and d.training_record["stream"]["reused"]


def test_the_cache_is_reused_until_a_material_changes(two_samplings, tmp_path):
    r = recipe("cpu", memory_limit_gb=STREAM, **FAST)
    run = tmp_path / "run"
    first = TrainingSet.from_database(two_samplings, r, cache_dir=run)
    again = TrainingSet.from_database(two_samplings, r, cache_dir=run)
    assert not first.stream["reused"] and again.stream["reused"]
    assert again.preprocessing == first.preprocessing
    path = two_samplings / "felt01-small16.h5"
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
    third = TrainingSet.from_database(two_samplings, r, cache_dir=run)
    assert not third.stream["reused"]
    assert [p.name for p in run.iterdir()] == [CACHE_NAME]  # no temporary left behind


def _sampling196() -> Sampling:
    theta = [0] + [30] * 6 + [60] * 7
    phi = [0] + [60 * i for i in range(6)] + [360 / 7 * i for i in range(7)]
    d = directions_from_degrees(theta, phi)
    return Sampling.product(d, d, name="grid196")


_MEMORY_SCRIPT = r"""
import json, sys
import numpy as np, torch
torch.set_num_threads(1)
from unibtf.btf import ArrayBtf
from unibtf.model import CodecConfig, UniversalCodec
from unibtf.process_memory import peak_rss_mib, reset_peak_rss, rss_mib
from unibtf.sampling import Sampling, directions_from_degrees
from unibtf.train import recipe
from unibtf.train.data import MaterialSet, TrainingSet
from unibtf.train.loop import TrainingObjective, make_optimizer, step_inputs

db, cache, cap = sys.argv[1], sys.argv[2], float(sys.argv[3])
config = CodecConfig(latent_size=8, angular_width=16, angular_hidden=32, angular_layers=2,
                     encoder_hidden=32, decoder_hidden=24, decoder_layers=2)

def steps(tset, rec, count):
    codec = UniversalCodec(config, tset.preprocessing)
    objective = TrainingObjective(codec)
    opt = make_optimizer(objective.parameters(), rec)
    spe = tset.steps_per_epoch()
    for step in range(count):
        full = tset.batch(step, *divmod(step, spe))
        group, batch = tset.batch_values(step, full)
        loss = objective(*step_inputs(group, batch, torch.device("cpu")), 1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()

def recipe_of(limit):
    return recipe("cpu", encoder_pairs=64, loss_pairs=32, batch_size=32,
                  texels_per_material=20, memory_limit_gb=limit)

# warm-up on a small in-memory set: allocator, kernels, optimiser
d = directions_from_degrees([0, 30, 30, 60, 60, 60, 60, 60], [0, 0, 180, 0, 90, 180, 270, 45])
warm, pre = MaterialSet.from_btfs([ArrayBtf(np.random.default_rng(0).uniform(
    0.01, 1, (8, 8, 64, 3)).astype(np.float32), Sampling.product(d, d))], None)
steps(TrainingSet(warm, pre, recipe_of(None)), recipe_of(None), 3)
import h5py  # noqa: F401  (the cache's reader: code, not the data's memory)
out = {}
for mode, limit in (("stream", cap), ("memory", None)):  # the streamed run first
    base = rss_mib()
    reset_peak_rss()
    tset = TrainingSet.from_database(db, recipe_of(limit), cache_dir=cache)
    steps(tset, recipe_of(limit), 30)
    tset.close()
    out[mode] = {"growth_mib": peak_rss_mib() - base, "stream": tset.stream is not None,
                 "bytes": tset.stream["bytes"] if tset.stream else None}
    del tset
print(json.dumps(out))
"""


def test_peak_memory_stays_under_the_cap(tmp_path):
    """155 MB of values (120 materials), a 30 MB cap: the streamed run (cache build and
    30 steps) grows by less than the cap; the same run in memory grows by the whole set
    (the measurement can fail). What the cap has to hold besides the queue: one
    material's load (~5x its float32 values) and the allocator's slack (~6-10 MB)."""
    s = _sampling196()
    db = write_mixed_database(tmp_path / "db", [("wood", "synth", s, 60),
                                                ("felt", "synth", s, 60)], size=24)
    cap_gb = 0.03
    out = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(db), str(tmp_path / "run"),
                          str(cap_gb)], capture_output=True, text=True,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    results = json.loads(out.stdout.strip().splitlines()[-1])
    stream, memory = results["stream"], results["memory"]
    assert stream["stream"] and not memory["stream"]
    data_mib = 120 * 24 * 24 * 196 * 3 * 4 / 2**20
    assert stream["bytes"] / 2**20 == pytest.approx(data_mib)
    assert data_mib > 5 * cap_gb * 1e9 / 2**20
    assert stream["growth_mib"] < cap_gb * 1e9 / 2**20, results
    assert memory["growth_mib"] > 0.9 * data_mib, results


@pytest.mark.parametrize("flags,expect", [
    (["--memory-limit", "0"], "memory_limit_gb must be a finite number > 0"),
    (["--memory-limit", "nan"], "memory_limit_gb must be a finite number > 0"),
    (["--sampling-mix", "custom=-1"], "must be a finite number >= 0"),
])
def test_train_refuses_a_bad_cap_or_mix_in_one_line(tiny_database, tmp_path, capsys, flags,
                                                    expect):
    from unibtf.cli import main

    assert main(["train", str(tiny_database), "--run-dir", str(tmp_path / "r"), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]
    assert not (tmp_path / "r").exists()


def test_the_cli_streams_under_its_memory_limit(two_samplings, tmp_path, capsys):
    from unibtf.cli import main

    run = tmp_path / "r"
    assert main(["train", str(two_samplings), "--run-dir", str(run), "--memory-limit", "1e-9",
                 "--steps", "2", "--batch-size", "8", "--no-progress"]) == 0
    rec = json.loads((run / "model.json").read_text())["training"]
    assert rec["stream"]["steps_read"] == 2 and rec["recipe_fields"]["memory_limit_gb"] == 1e-9
    assert (run / CACHE_NAME).is_file()
