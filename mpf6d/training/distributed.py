"""Process-group set-up for DDP and the few collectives training needs.

``torchrun --nproc_per_node=K`` sets RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT; without
them training runs as one process and every collective here is a no-op. NCCL on CUDA, gloo on CPU.
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import nn


@dataclass
class DistContext:
    """Where this process stands: ``rank`` of ``world_size``, its device, and whether we own the group."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def resolve_device(spec: str, local_rank: int) -> torch.device:
    """``'auto'`` → ``cuda:<local_rank>`` when CUDA is available, else CPU; otherwise ``torch.device(spec)``."""
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if spec == "cuda" and torch.cuda.is_available():
        return torch.device(f"cuda:{local_rank}")
    return torch.device(spec)


def setup_distributed(device_spec: str = "auto") -> DistContext:
    """Join the process group described by the torchrun environment variables (if any)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    device = resolve_device(device_spec, local)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    if world <= 1:
        return DistContext(device=device)
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=world)
        owns = True
    return DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(), local_rank=local, device=device,
                       owns_group=owns)


def teardown_distributed(ctx: DistContext) -> None:
    if ctx.owns_group and dist.is_initialized():
        dist.destroy_process_group()


def all_reduce_sum(t: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """Sum of ``t`` over ranks (in place; returns it)."""
    if ctx.distributed:
        dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return t


def broadcast_buffers(module: nn.Module, ctx: DistContext) -> None:
    """Rank 0's buffers (BatchNorm running statistics) on every rank, in place.

    DDP broadcasts them at the start of each forward it wraps, but the forward's own update, the steps it
    does not wrap (the extra segmentation steps) and each rank's weights' average leave every rank with
    its own statistics; validation must score one network on all its shards (rank 0's, the one its
    checkpoints keep)."""
    if ctx.distributed:
        for b in module.buffers():
            dist.broadcast(b, src=0)


def gather_to_main(obj: object, ctx: DistContext) -> list | None:
    """Every rank's picklable ``obj``, in rank order, on rank 0; None on the other ranks; ``[obj]``
    without DDP. A collective: every rank calls it at the same point."""
    if not ctx.distributed:
        return [obj]
    out = [None] * ctx.world_size if ctx.rank == 0 else None
    dist.gather_object(obj, out, dst=0)
    return out


def _reduced(value, dtype: torch.dtype, op, ctx: DistContext):
    t = torch.tensor([value], dtype=dtype, device=ctx.device)
    dist.all_reduce(t, op=op)
    return t.item()


def all_min(value: int, ctx: DistContext) -> int:
    """The smallest of ``value`` over ranks (so that all ranks take the same number of steps)."""
    return int(_reduced(value, torch.int64, dist.ReduceOp.MIN, ctx)) if ctx.distributed else value


def all_max(value: float, ctx: DistContext) -> float:
    """The largest of ``value`` over ranks (one clock for all: the slowest rank's elapsed seconds)."""
    return float(_reduced(value, torch.float64, dist.ReduceOp.MAX, ctx)) if ctx.distributed else value


def all_true(flag: bool, ctx: DistContext) -> bool:
    """True when ``flag`` is True on every rank (so that all ranks take the same branch)."""
    if not ctx.distributed:
        return flag
    t = torch.tensor([0 if flag else 1], dtype=torch.int64, device=ctx.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return int(t.item()) == 0


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()
