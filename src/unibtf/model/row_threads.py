"""Running independent row ranges of one batched job in Python threads.

The one place that splits rows over Python threads. Two uses:

- `run_parts_in_pool`: kernels that release the GIL and start no threads of their own
  (the native decoder operator called with one thread per part, where a caller sets
  `NativeKernels.openmp` False; the operators split their own rows otherwise): the
  first range in the calling thread, the others on a persistent pool.
- `run_row_parts`: single-threaded torch kernels (torch releases the GIL inside
  kernels), as an alternative to torch's OpenMP intra-op threads: the decoder's torch
  inference path and its fused training loss take it with ``workers`` > 1. It is not
  their default: with oneDNN's fused linear + ReLU on 4,096-row chunks, the intra-op
  threads measured faster on this 2-core machine (`benchmarks/README.md`), while on older
  addmm-only kernels, heavily loaded, the row split had been the faster one.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, TypeVar

import torch

__all__ = ["split_bounds", "run_row_parts", "run_parts_in_pool"]

T = TypeVar("T")

_pool: ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()


def split_bounds(n: int, parts: int, align: int = 1) -> list[int]:
    """``parts + 1`` boundaries splitting ``range(n)`` into near-equal contiguous ranges
    whose inner boundaries are multiples of ``align``."""
    units = -(-n // align)
    cuts = [min(n, (units * i // parts) * align) for i in range(parts + 1)]
    cuts[-1] = n
    return cuts


def run_row_parts(part: Callable[[int, int], T], bounds: list[int]) -> list[T]:
    """``part(a, b)`` for every consecutive pair of ``bounds``, each in its own thread with
    torch's intra-op threads set to 1 (restored after); results in order. The caller's
    grad mode (no_grad / inference_mode / enabled) is carried into the threads."""
    ranges = list(zip(bounds[:-1], bounds[1:]))
    if len(ranges) == 1:
        return [part(*ranges[0])]
    inference = torch.is_inference_mode_enabled()
    grad = torch.is_grad_enabled()

    def run(a: int, b: int) -> T:
        if inference:
            with torch.inference_mode():
                return part(a, b)
        with torch.set_grad_enabled(grad):
            return part(a, b)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with ThreadPoolExecutor(len(ranges)) as pool:
            futures = [pool.submit(run, a, b) for a, b in ranges]
            return [f.result() for f in futures]
    finally:
        torch.set_num_threads(threads)


def _shared_pool() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max(1, (os.cpu_count() or 2) - 1),
                                       thread_name_prefix="unibtf-rows")
        return _pool


def run_parts_in_pool(part: Callable[[int, int], T], bounds: list[int]) -> list[T]:
    """``part(a, b)`` for every consecutive pair of ``bounds``: the first in the calling
    thread, the rest on a persistent thread pool (threads outlive the call: no start-up
    cost per batch); results in order. For parts that release the GIL and start no
    threads (torch's intra-op thread count is left alone)."""
    ranges = list(zip(bounds[:-1], bounds[1:]))
    if len(ranges) == 1:
        return [part(*ranges[0])]
    futures = [_shared_pool().submit(part, a, b) for a, b in ranges[1:]]
    try:
        first = part(*ranges[0])
    finally:
        rest = [f.result() for f in futures]
    return [first] + rest
