"""Checkpoints load with ``weights_only=True``: a pickle payload in a run folder never
runs, a version-1 checkpoint (numpy RNG state pickled) still resumes exactly, and
damaged checkpoints are refused with one line naming the file."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from reliability_fixtures import FAST_RECIPE, TINY_CODEC

from unibtf.cli import main as cli_main
from unibtf.errors import UnibtfError
from unibtf.train import load_checkpoint, train

KW = dict(recipe="cpu", model=TINY_CODEC, latent_size=None, progress=False, seed=3,
          schedule="constant", **FAST_RECIPE)


class _Payload:
    """Unpickling this runs ``exec``, which creates the marker file."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').close()",)


def _write_payload_checkpoint(path, marker):
    torch.save({"format": "unibtf-train-checkpoint", "version": 2, "step": 1,
                "model": {"w": torch.zeros(2)}, "rng": _Payload(marker)}, path)


def test_pickle_payload_is_refused_and_never_runs(tmp_path, synth_db, capsys):
    run = tmp_path / "run"
    run.mkdir()
    marker = tmp_path / "pwned"
    _write_payload_checkpoint(run / "checkpoint.pt", marker)

    with pytest.raises(UnibtfError, match=r"checkpoint\.pt: refusing to load: .*exec"):
        load_checkpoint(run / "checkpoint.pt")
    rc = cli_main(["train", str(synth_db), "--run-dir", str(run), "--model", "cpu",
                   "--latent-size", "8", "--steps", "2", "--resume", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1, err
    assert err.startswith("unibtf train: error: ") and "refusing to load" in err
    assert not marker.exists()

    # the payload is live: a plain (unsafe) load in another process does run it
    other = tmp_path / "other"
    _write_payload_checkpoint(tmp_path / "copy.pt", other)
    subprocess.run([sys.executable, "-c", "import sys, torch; torch.load(sys.argv[1], "
                    "weights_only=False)", str(tmp_path / "copy.pt")], check=True)
    assert other.exists() and not marker.exists()


def test_checkpoint_holds_only_tensors_and_plain_values(tmp_path, synth_db):
    train(synth_db, tmp_path / "r", steps=3, **KW)
    path = tmp_path / "r" / "checkpoint.pt"
    assert torch.serialization.get_unsafe_globals_in_checkpoint(str(path)) == []
    state = torch.load(path, weights_only=True)  # no allow-listing at all
    assert state["version"] == 2 and state["step"] == 3
    assert state["rng"]["numpy"]["keys"].dtype == torch.int64
    assert state["rng"]["numpy"]["keys"].shape == (624,)
    assert state["rng"]["python"]["internal"].shape == (625,)


def test_version1_checkpoint_resumes_exactly(tmp_path, synth_db):
    full = train(synth_db, tmp_path / "a", steps=20, **KW)
    train(synth_db, tmp_path / "b", steps=9, **KW)
    path = tmp_path / "b" / "checkpoint.pt"
    state = torch.load(path, weights_only=True)
    npst, pyst = state["rng"]["numpy"], state["rng"]["python"]
    state["rng"]["numpy"] = (npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                             npst["has_gauss"], npst["cached_gaussian"])  # as version 1 wrote
    state["rng"]["python"] = (pyst["version"], tuple(pyst["internal"].tolist()),
                              pyst["gauss_next"])
    state["version"] = 1
    torch.save(state, path)
    assert "numpy.ndarray" in torch.serialization.get_unsafe_globals_in_checkpoint(str(path))

    resumed = train(synth_db, tmp_path / "b", steps=20, resume=True, **KW)
    a, b = full.state_dict(), resumed.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a), "resume from a version-1 checkpoint diverged"


@pytest.fixture
def damaged_run(tmp_path, synth_db):
    """A finished 2-step run whose checkpoint a test then damages."""
    run = tmp_path / "d"
    train(synth_db, run, steps=2, **KW)
    return run


@pytest.mark.parametrize("damage, message", [
    ("drop_optimizer", r"incomplete checkpoint, missing optimizer"),
    ("drop_rng_numpy", r"RNG states missing numpy"),
    ("short_rng_python", r"RNG states are damaged"),
    ("drop_weight", r"state does not fit this run \(RuntimeError"),
    ("step_string", r"field 'step' is a str, expected int"),
    ("truncate", r"cannot read checkpoint"),
    ("not_a_dict", r"not a unibtf training checkpoint"),
])
def test_damaged_checkpoint_is_one_line(damaged_run, synth_db, damage, message, capsys):
    path = damaged_run / "checkpoint.pt"
    if damage == "truncate":
        path.write_bytes(path.read_bytes()[:1000])
    else:
        state = torch.load(path, weights_only=True)
        if damage == "drop_optimizer":
            del state["optimizer"]
        elif damage == "drop_rng_numpy":
            del state["rng"]["numpy"]
        elif damage == "short_rng_python":
            state["rng"]["python"]["internal"] = state["rng"]["python"]["internal"][:10]
        elif damage == "drop_weight":
            del state["model"][next(iter(state["model"]))]
        elif damage == "step_string":
            state["step"] = "2"
        else:
            state = [1, 2]
        torch.save(state, path)
    with pytest.raises(UnibtfError, match=message):
        train(synth_db, damaged_run, steps=4, resume=True, **KW)
    rc = cli_main(["train", str(synth_db), "--run-dir", str(damaged_run), "--model", "cpu",
                   "--latent-size", "8", "--steps", "4", "--resume", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and str(path) in err, err

