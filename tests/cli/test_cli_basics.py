import subprocess
import sys

import pytest

from unibtf.cli import main
from unibtf.formats.container import write_container


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "info" in out and "COMMAND" in out


def test_info_prints_container_facts(tmp_path, random_btf, capsys):
    path = write_container(tmp_path / "m.h5", random_btf)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "container" in out and "6 x 5" in out and "small13" in out


@pytest.mark.parametrize("make", ["missing", "text"])
def test_bad_input_is_one_line_naming_the_file(tmp_path, make):
    path = tmp_path / ("absent.btf" if make == "missing" else "notes.txt")
    if make == "text":
        path.write_text("not a btf")
    r = subprocess.run([sys.executable, "-m", "unibtf.cli", "info", str(path)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and path.name in lines[0] and "Traceback" not in r.stderr


def test_info_describes_codecs_and_latent_maps(tmp_path, capsys):
    import numpy as np

    from unibtf import UniversalCodec
    from unibtf.latent_io import write_latents
    from unibtf.model import model_preset

    UniversalCodec(model_preset("cpu", latent_size=8)).save(tmp_path / "m.safetensors")
    assert main(["info", str(tmp_path / "m.safetensors")]) == 0
    out = capsys.readouterr().out
    assert "unibtf codec" in out and "latent_size: 8" in out
    write_latents(tmp_path / "lat.npy", np.full((3, 4, 8), 0.25, np.float32))
    assert main(["info", str(tmp_path / "lat.npy")]) == 0
    out = capsys.readouterr().out
    assert "3 x 4 texels x k = 8" in out and "[0.25, 0.25]" in out
