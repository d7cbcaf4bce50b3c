"""Resident memory of this process, measured so that it is this process's own.

Memory figures in tests and benchmarks (peak RSS of an encode, of a reader on a hostile
file, of a training run from a referenced file) must not inherit anything. The usual
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` does: Linux carries the mark across fork
and exec, so a child started by a large parent (a pytest run that has grown to 2 GB)
reports the parent's size, and a measured growth that stays below it reads as zero.

- `rss_mib()`: the current resident set (``VmRSS``);
- `peak_rss_mib()`: the high-water mark of this address space (``VmHWM``), which a new
  program starts afresh;
- `reset_peak_rss()`: lowers that mark to the current RSS (Linux ``clear_refs``), so
  that ``peak_rss_mib()`` after a step minus ``rss_mib()`` before it is the step's own
  growth, even inside a long-lived process.

Off Linux (no ``/proc/self/status``) the peak falls back to ``ru_maxrss`` and the reset
reports that it could not reset.
"""

from __future__ import annotations

import resource
import sys

__all__ = ["rss_mib", "peak_rss_mib", "reset_peak_rss"]

_STATUS = "/proc/self/status"


def _status_kib(key: str) -> float | None:
    try:
        with open(_STATUS) as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        return None
    return None


def _maxrss_mib() -> float:
    kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kib / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)  # macOS: bytes


def rss_mib() -> float:
    """Current resident set size of this process, MiB."""
    kib = _status_kib("VmRSS")
    return kib / 1024.0 if kib is not None else _maxrss_mib()


def peak_rss_mib() -> float:
    """Peak resident set size of this process's own address space, MiB."""
    kib = _status_kib("VmHWM")
    return kib / 1024.0 if kib is not None else _maxrss_mib()


def reset_peak_rss() -> bool:
    """Lower the peak mark to the current RSS; False where the system cannot."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False
