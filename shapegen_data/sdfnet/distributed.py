"""Training on several processes (``torchrun --nproc-per-node N .venv/bin/shapegen train ...``).

torchrun (or ``srun`` with torchrun, see the README) sets ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK``; :func:`context` joins the process group (NCCL on CUDA, gloo on the CPU). Each
rank trains on its consecutive ``batch / world`` keys of every global batch
(:class:`~shapegen_data.sdfnet.data.ViewStream`), the model is wrapped in
DistributedDataParallel, and batch norm is synchronized across ranks, so N processes compute
what one process computes on the whole global batch (up to float summation order): the same
losses, the same weights, an exact resume. Rank 0 writes the log and the checkpoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class DistContext:
    """This process's place: ``world`` processes, this one ``rank`` (``local_rank`` on its
    node)."""

    world: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def context(device_type: str) -> DistContext:
    """The context from torchrun's environment, joining the process group when world > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext()
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device_type == "cuda" else "gloo")
    return DistContext(world, rank, local)


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks; the gradient of each rank's input is the sum of the ranks'
    output gradients (every rank's loss depends on every rank's input through the sum)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        g = grad.clone()
        dist.all_reduce(g)
        return g


class DistributedBatchNorm(nn.modules.batchnorm._BatchNorm):
    """Batch norm whose training-mode statistics are those of the global batch: per-channel
    sums and sums of squares all-reduced over the ranks (differentiably, so the gradient is
    the global batch's too). Works with gloo on the CPU, where torch's SyncBatchNorm does
    not; eval mode uses the running statistics as plain batch norm."""

    def _check_input_dim(self, x: torch.Tensor) -> None:
        if x.dim() < 2:
            raise ValueError(f"expected at least 2D input, got {x.dim()}D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        c = x.shape[1]
        dims = [0] + list(range(2, x.dim()))
        xf = x.float()
        count = torch.full((1,), float(x.numel() // c), dtype=torch.float32, device=x.device)
        stats = _AllReduceSum.apply(torch.cat([xf.sum(dims), (xf * xf).sum(dims), count]))
        n = stats[-1]
        mean = stats[:c] / n
        var = (stats[c:2 * c] / n - mean * mean).clamp_min(0.0)
        with torch.no_grad():
            m = self.momentum if self.momentum is not None else 0.1
            self.running_mean.mul_(1 - m).add_(m * mean.detach())
            self.running_var.mul_(1 - m).add_(m * var.detach() * n / (n - 1).clamp_min(1.0))
            self.num_batches_tracked.add_(1)
        shape = [1, c] + [1] * (x.dim() - 2)
        y = (xf - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        return y.to(x.dtype)


def sync_batch_norm(module: nn.Module, device_type: str) -> nn.Module:
    """Every batch-norm layer of ``module`` synchronized across ranks: torch's SyncBatchNorm
    on CUDA, :class:`DistributedBatchNorm` (same parameters and buffers) on the CPU."""
    if device_type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module)
    out = module
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(
            module, DistributedBatchNorm):
        out = DistributedBatchNorm(module.num_features, module.eps, module.momentum,
                                   module.affine, module.track_running_stats)
        if module.affine:
            with torch.no_grad():
                out.weight.copy_(module.weight)
                out.bias.copy_(module.bias)
        out.running_mean = module.running_mean
        out.running_var = module.running_var
        out.num_batches_tracked = module.num_batches_tracked
    for name, child in module.named_children():
        out.add_module(name, sync_batch_norm(child, device_type))
    return out


def mean_over_ranks(value: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """The mean of a scalar tensor over the ranks (itself when alone)."""
    if not ctx.active:
        return value
    v = value.detach().clone()
    dist.all_reduce(v)
    return v / ctx.world


def barrier(ctx: DistContext) -> None:
    if ctx.active:
        dist.barrier()


__all__ = ["DistContext", "context", "DistributedBatchNorm", "sync_batch_norm",
           "mean_over_ranks", "barrier"]
