"""Who reads what: ranks from torchrun's environment, DataLoader workers, and their share of an epoch.

The epoch is one global sequence of positions. Global step g covers positions
[start + g*W*B, start + (g+1)*W*B); rank r takes the r-th slice of B of it, and
within a rank, DataLoader worker w produces the rank's batches k with k % num_workers == w.
DataLoader hands out an IterableDataset's batches round-robin over workers, so each
rank's batch sequence is the same whatever the number of workers; the union over ranks
and workers is every position exactly once (or all full global steps with drop_last).
"""

from __future__ import annotations

import os
from typing import Iterator


def dist_env() -> tuple[int, int]:
    """(rank, world size): torch.distributed when initialised, else RANK/WORLD_SIZE (torchrun), else (0, 1)."""
    try:
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            return dist.get_rank(), dist.get_world_size()
    except ImportError:
        pass
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    if not 0 <= rank < world:
        raise ValueError(f"RANK={rank} outside WORLD_SIZE={world}")
    return rank, world


def worker_env() -> tuple[int, int]:
    """(worker id, number of workers) of the DataLoader worker running this code; (0, 1) in the main process."""
    from torch.utils.data import get_worker_info

    info = get_worker_info()
    return (0, 1) if info is None else (info.id, info.num_workers)


def rank_batches(
    total: int, start: int, rank: int, world: int, batch_size: int, drop_last: bool
) -> Iterator[tuple[int, int]]:
    """Position ranges [lo, hi) of rank `rank`'s batches from global position `start` to `total`."""
    step = world * batch_size
    base = start
    while base < total and not (drop_last and base + step > total):
        lo = base + rank * batch_size
        hi = min(lo + batch_size, total)
        if lo < hi:
            yield lo, hi
        base += step


def worker_batches(
    total: int, start: int, rank: int, world: int, worker: int, num_workers: int, batch_size: int, drop_last: bool
) -> Iterator[tuple[int, int]]:
    """This worker's share of the rank's batches: every num_workers-th, from its own offset."""
    for k, rng in enumerate(rank_batches(total, start, rank, world, batch_size, drop_last)):
        if k % num_workers == worker:
            yield rng


def num_rank_batches(total: int, start: int, rank: int, world: int, batch_size: int, drop_last: bool) -> int:
    """How many batches rank `rank` gets from `start` (arithmetic, no iteration)."""
    remaining = max(0, total - start)
    step = world * batch_size
    full, tail = divmod(remaining, step)
    if drop_last or tail <= rank * batch_size:
        return full
    return full + 1
