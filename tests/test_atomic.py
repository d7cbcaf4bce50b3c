"""Atomic outputs: in place whole or not at all, with the usual file modes (not the
private modes of the temporary files they are made as)."""

import os
import stat

import pytest

from unibtf.atomic import atomic_output_dir, atomic_write_text


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def _mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_file_and_folder_outputs_get_the_umask_modes(tmp_path, umask_022):
    atomic_write_text(tmp_path / "a.txt", "x")
    assert _mode(tmp_path / "a.txt") == 0o644
    with atomic_output_dir(tmp_path / "pkg") as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "f.bin").write_bytes(b"1")
        atomic_write_text(tmp / "m.json", "{}")
    assert _mode(tmp_path / "pkg") == 0o755
    assert _mode(tmp_path / "pkg" / "sub") == 0o755
    assert _mode(tmp_path / "pkg" / "sub" / "f.bin") == 0o644
    assert _mode(tmp_path / "pkg" / "m.json") == 0o644


def test_a_failed_folder_leaves_the_old_one_and_no_temporary(tmp_path):
    with atomic_output_dir(tmp_path / "pkg") as tmp:
        (tmp / "v1").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_output_dir(tmp_path / "pkg") as tmp:
            (tmp / "v2").write_text("2")
            raise RuntimeError("interrupted")
    assert sorted(p.name for p in (tmp_path / "pkg").iterdir()) == ["v1"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pkg"]
