"""Atomic file output: every file unibtf writes appears whole or not at all.

`atomic_output(path)` yields a temporary path in the same folder; on success it is
renamed over ``path`` (``os.replace`` is atomic on POSIX), on any exception it is
removed, so a failed job never leaves a half-written output behind.
`atomic_output_dir(path)` does the same for a folder. Replacing an existing folder
swaps the two in one step (Linux ``renameat2(RENAME_EXCHANGE)``); where the system
cannot, the old folder is first moved aside to ``.NAME.TAG.old`` and then the new one
moved in, and a writer killed between the two moves is repaired by the next write
(below).

Leftovers. A killed process (SIGKILL, a power cut) cannot remove its temporaries, so
they carry their owner in their names: ``.NAME.TAG.part`` (the output being written)
and ``.NAME.TAG.old`` (the previous folder, during a replacement), with TAG =
``HOST-PID-RANDOM``: HOST the first 8 hex digits of the SHA-1 of this machine's host
name, PID the writing process. Every write of ``NAME`` first sweeps the entries beside
it that are stale, meaning named in this pattern for ``NAME``, with this machine's
HOST, and a PID that is no longer a live process (not running, or a zombie):

- a stale ``.part`` is deleted (it never was the output);
- a stale ``.old`` is moved back to ``NAME`` when ``NAME`` is missing (its writer died
  between the two moves, so the old version is the last complete one), else deleted.

Entries of a live process (a concurrent writer), of another machine (a shared file
system) and names outside the pattern are never touched. A reused PID only makes a
stale entry look live and so delays its sweep; it never gets a live one deleted.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import secrets
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_output", "atomic_write_bytes", "atomic_write_text", "atomic_output_dir",
           "owner_tag", "owner_is_gone", "sweep_stale_temporaries"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ----------------------------------------------------------------------------- owners
_HOST: str | None = None


def _host() -> str:
    global _HOST
    if _HOST is None:
        _HOST = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
    return _HOST


def owner_tag() -> str:
    """``HOST-PID``: who owns a temporary made now (see the module docstring)."""
    return f"{_host()}-{os.getpid()}"


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    try:  # a killed child its parent has not reaped yet is dead for our purpose
        with open(f"/proc/{pid}/stat", "rb") as fh:
            state = fh.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def owner_is_gone(host: str, pid: int) -> bool:
    """True when the temporary's owner ``host``-``pid`` is known to be dead: it is
    this machine and no live process has that pid."""
    return host == _host() and not _pid_alive(pid)


def _stale_pattern(name: str) -> re.Pattern:
    return re.compile(rf"\.{re.escape(name)}\.([0-9a-f]{{8}})-(\d+)-[A-Za-z0-9_]+\.(part|old)")


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def sweep_stale_temporaries(path: str | os.PathLike) -> list[Path]:
    """Remove (or restore, see the module docstring) the stale temporaries of ``path``
    beside it; returns the entries handled. Errors are ignored: sweeping is a courtesy,
    never a reason for a write to fail."""
    path = Path(path)
    pattern = _stale_pattern(path.name)
    stale: list[tuple[float, Path, str]] = []
    try:
        with os.scandir(path.parent) as it:
            for entry in it:
                m = pattern.fullmatch(entry.name)
                if m and owner_is_gone(m[1], int(m[2])):
                    with contextlib.suppress(OSError):
                        stale.append((entry.stat(follow_symlinks=False).st_mtime,
                                      Path(entry.path), m[3]))
    except OSError:
        return []
    handled = []
    for _, p, kind in sorted(stale, key=lambda s: -s[0]):  # newest .old first
        with contextlib.suppress(OSError):
            if kind == "old" and not os.path.lexists(path):
                os.rename(p, path)
            else:
                _remove(p)
            handled.append(p)
    return handled


# ----------------------------------------------------------------------------- exchange
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2
_renameat2 = None


def _exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` in one step (Linux renameat2); False where unsupported."""
    global _renameat2
    if not sys.platform.startswith("linux"):
        return False
    if _renameat2 is None:
        import ctypes

        try:
            fn = ctypes.CDLL(None, use_errno=True).renameat2
        except (OSError, AttributeError):
            fn = False
        else:
            fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                           ctypes.c_uint]
            fn.restype = ctypes.c_int
        _renameat2 = fn
    if _renameat2 is False:
        return False
    import ctypes

    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EPERM):
        return False
    raise OSError(err, os.strerror(err), os.fspath(b))


def _temp_prefix(path: Path) -> str:
    return f".{path.name}.{owner_tag()}-"


# ----------------------------------------------------------------------------- outputs
@contextlib.contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary file path beside ``path``; move it into place on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=_temp_prefix(path), suffix=".part", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def _replace_dir(tmp: Path, path: Path) -> None:
    """Put the finished folder ``tmp`` at ``path``, an existing entry, and delete the
    previous one."""
    if _exchange(tmp, path):
        _remove(tmp)  # now the previous version
        return
    old = path.with_name(f"{_temp_prefix(path)}{secrets.token_hex(4)}.old")
    os.replace(path, old)
    try:
        os.replace(tmp, path)
    except BaseException:
        os.replace(old, path)
        raise
    _remove(old)


@contextlib.contextmanager
def atomic_output_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale_temporaries(path)
    tmp = Path(tempfile.mkdtemp(prefix=_temp_prefix(path), suffix=".part", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; outputs get the usual mode
        if os.path.lexists(path):
            _replace_dir(tmp, path)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (`atomic_output`)."""
    with atomic_output(path) as tmp:
        tmp.write_text(text)
