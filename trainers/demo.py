"""A few steps of each reference trainer on a dataset, for `d4d demo` (CPU-sized models, seconds)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any


def run_trainers_demo(dataset: str, out: str | Path, steps: int = 20, label: str = "[3]") -> dict[str, Any]:
    """Train the tiny world model and the tiny policy for `steps` steps each; print one line per trainer.

    Re-running continues the runs (resume) up to `steps`, so the demo stays idempotent.
    """
    import torch

    from trainers.checkpoint import CHECKPOINT
    from trainers.config import tiny_config
    from trainers.loop import train

    out = Path(out)
    summary: dict[str, Any] = {}
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny models: one thread is fastest
    try:
        for kind, inputs in (("world-model", None), ("policy", ["rgb", "depth", "flow"])):
            t0 = time.time()
            over = {"model__inputs": inputs} if inputs else {}
            cfg = tiny_config(kind, steps=steps, log_every=max(1, steps // 4), ckpt_every=steps, **over)
            run = out / kind
            res = train(cfg, dataset, run, resume=(run / CHECKPOINT).exists(), progress=False)
            losses = res.losses
            trend = f"loss {losses[0]:.3f} -> {losses[-1]:.3f}" if losses else "already trained"
            print(f"{label} train {kind:<11} {steps} steps ({trend}), {time.time() - t0:.1f} s -> {run}")
            summary[kind] = {
                "run": str(run),
                "steps": res.step,
                "first_loss": losses[0] if losses else None,
                "last_loss": losses[-1] if losses else None,
            }
    finally:
        torch.set_num_threads(threads)
    return summary
