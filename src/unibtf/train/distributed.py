"""Scale-out: DistributedDataParallel under ``torchrun`` (gloo on CPU, nccl on GPU).

`DistributedContext.from_environment()` reads torchrun's ``RANK`` / ``WORLD_SIZE`` /
``LOCAL_RANK``; without them it is a single process (rank 0 of 1) and nothing is
initialised. Every rank builds the same global batch (batches are a pure function of
seed and step) and takes its contiguous share; the loss is normalised by the global
element count so that DDP's gradient average equals the single-process gradient of
the whole batch. Only rank 0 writes checkpoints, logs and the model.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistributedContext"]


@dataclass
class DistributedContext:
    """This process's place among the training processes."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def is_main(self) -> bool:
        """True on rank 0, the process that writes outputs."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        """True when there is more than one process."""
        return self.world_size > 1

    @classmethod
    def from_environment(cls, device: str = "cpu") -> "DistributedContext":
        """Join the process group torchrun set up (no-op for a single process)."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        rank = int(os.environ["RANK"])
        local = int(os.environ.get("LOCAL_RANK", rank))
        here = False
        if not dist.is_initialized():
            backend = "nccl" if str(device).startswith("cuda") else "gloo"
            if backend == "nccl":
                torch.cuda.set_device(local)
            dist.init_process_group(backend, timeout=datetime.timedelta(minutes=60))
            here = True
        return cls(rank, world, local, here)

    def device(self, device: str) -> torch.device:
        """The device of this rank (``cuda`` becomes ``cuda:LOCAL_RANK`` under DDP)."""
        if self.active and str(device) == "cuda":
            return torch.device("cuda", self.local_rank)
        return torch.device(device)

    def wrap(self, module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
        """DDP around ``module`` when distributed; the module itself otherwise."""
        if not self.active:
            return module
        from torch.nn.parallel import DistributedDataParallel

        ids = [device.index] if device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=ids)

    def any(self, flag: bool, device: torch.device) -> bool:
        """True on every rank if ``flag`` is true on any rank (e.g. stop on a time budget)."""
        if not self.active:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def broadcast_object(self, obj):
        """Rank 0's ``obj`` on every rank."""
        if not self.active:
            return obj
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        """Wait for all processes (nothing when alone)."""
        if self.active:
            dist.barrier()

    def close(self) -> None:
        """Tear down the process group if this context started it."""
        if self.initialised_here and dist.is_initialized():
            dist.destroy_process_group()
