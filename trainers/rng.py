"""Random state for exact resumption: the per-step noise generators and the global RNG states of a process.

Every source of randomness is either restored or re-derived. The flow-matching noise of step
g on rank r comes from a generator seeded with (seed, g, r), so it does not depend on how the
run was split; the global states (torch, CUDA, numpy, Python) of every rank are saved in the
checkpoint and restored on resume.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def step_generator(seed: int, step: int, rank: int, device: torch.device) -> torch.Generator:
    """The noise generator of one step on one rank, a pure function of (seed, step, rank)."""
    g = torch.Generator(device=device)
    g.manual_seed((seed * 1_000_003 + step) * 1009 + rank + 1)
    return g


def rng_state() -> dict[str, Any]:
    """This process's global RNG states, as tensors and plain values (weights_only-loadable)."""
    np_state = np.random.get_state()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": [
            np_state[0],
            torch.from_numpy(np_state[1].astype(np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "python": random.getstate(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore the global RNG states that rng_state() saved."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n[0], n[1].numpy().astype(np.uint32), n[2], n[3], n[4]))
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
