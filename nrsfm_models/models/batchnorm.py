"""Batch normalisation whose training statistics span every process of a distributed run.

``torch.nn.SyncBatchNorm`` refuses CPU tensors, and training under ``torchrun`` with gloo on CPU
must give the same loss trajectory as one process holding the whole global batch. With plain
BatchNorm each rank would normalise by its own half-batch statistics, so the two runs would
differ in every step. Here the mean and variance come from all ranks (two differentiable
all-reduces: the sum (with the row count), then the sum of squared deviations, which is better conditioned in
float32 than E[x^2] - E[x]^2). The backward of an all-reduce sums the incoming gradients over the
ranks, so each rank's gradient holds every rank's loss's dependence on the shared statistics.
Outside a distributed run (or in eval mode) it is exactly ``nn.BatchNorm1d``; the state dict
is the same, so checkpoints move freely between the two.
"""
from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn


def _distributed_world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _differentiable_sum(x: torch.Tensor) -> torch.Tensor:
    """All-reduce (sum) whose backward sums the gradients over the ranks. The functional
    collectives have it from torch 2.10 on; older versions keep the (now deprecated)
    torch.distributed.nn form."""
    from torch.distributed import _functional_collectives as fc

    if hasattr(fc, "all_reduce_backward"):
        return fc.all_reduce(x, "sum", dist.group.WORLD)
    from torch.distributed.nn.functional import all_reduce

    return all_reduce(x)


class GlobalBatchNorm1d(nn.BatchNorm1d):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or _distributed_world() == 1:
            return super().forward(x)
        # the row count rides along with the sum: one collective for both
        totals = _differentiable_sum(torch.cat([x.sum(0), x.new_full((1,), float(x.shape[0]))]))
        count = totals[-1:]
        mean = totals[:-1] / count
        var = _differentiable_sum((x - mean).square().sum(0)) / count
        if self.track_running_stats:
            with torch.no_grad():
                unbiased = var * count / (count - 1).clamp(min=1)
                self.num_batches_tracked += 1
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(unbiased, self.momentum)
        y = (x - mean) / torch.sqrt(var + self.eps)
        return y * self.weight + self.bias if self.affine else y
