"""Distributed set-up: the process group under torchrun, DDP wrapping, and the two collectives the loop uses.

Under torchrun (WORLD_SIZE > 1) a run joins the process group (gloo on CPU, nccl on GPUs)
and wraps the model in DDP; the loaders split each global batch by RANK / WORLD_SIZE, and
rank 0 writes checkpoints and metrics. With one process every function here is a no-op.
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn


def _dist():
    import torch.distributed as dist

    return dist


def setup_distributed() -> tuple[int, int, torch.device]:
    """(rank, world size, device); joins the process group when torchrun started several processes."""
    dist = _dist()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist.is_initialized() else (0, 1)
    if torch.cuda.is_available():
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)) % torch.cuda.device_count())
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    return rank, world, device


def wrap_ddp(module: nn.Module, world: int, device: torch.device) -> nn.Module:
    """`module` in DistributedDataParallel when several processes train (it hooks the trainable parameters)."""
    if world == 1:
        return module
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(module, device_ids=[device] if device.type == "cuda" else None)


def all_mean(x: float, world: int, device: torch.device) -> float:
    """The mean of `x` over all processes."""
    if world == 1:
        return x
    t = torch.tensor([x], dtype=torch.float64, device=device)
    _dist().all_reduce(t)
    return float(t.item()) / world


def gather(obj: Any, world: int) -> list[Any]:
    """Every process's `obj`, in rank order (every process must call it)."""
    if world == 1:
        return [obj]
    out: list[Any] = [None] * world
    _dist().all_gather_object(out, obj)
    return out
