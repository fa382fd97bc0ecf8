"""Running the trainer under ``torchrun``: gloo on CPU, nccl on GPU.

The trainer stays the same in one process and in many: every rank draws the same global batch
from the same seeded generator and keeps its own contiguous slice, DistributedDataParallel
averages the gradients, and batch-norm statistics span all ranks (models/batchnorm.py). The
losses are means of per-window terms, so the average over ranks of each rank's mean is the mean
over the global batch, and the run follows the single-process trajectory up to float rounding.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Context:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, global_batch: int) -> slice:
        """This rank's contiguous share of a global batch."""
        if global_batch % self.world:
            raise ValueError(f"batch ({global_batch}) must be divisible by the number of processes ({self.world})")
        per = global_batch // self.world
        return slice(self.rank * per, (self.rank + 1) * per)

    def mean(self, value: torch.Tensor) -> torch.Tensor:
        """The mean of a (detached) value over the ranks: what one process would have logged."""
        if self.world == 1:
            return value
        value = value.detach().clone()
        dist.all_reduce(value)
        return value / self.world

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


def setup() -> Context:
    """Joins the process group that torchrun describes in the environment (WORLD_SIZE > 1);
    otherwise a single-process context."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Context()
    use_cuda = torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    rank = dist.get_rank()
    device = torch.device("cpu")
    if use_cuda:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    return Context(rank, dist.get_world_size(), device)


def teardown(ctx: Context) -> None:
    if ctx.world > 1 and dist.is_initialized():
        dist.destroy_process_group()
