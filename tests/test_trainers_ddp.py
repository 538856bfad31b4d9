"""Two CPU processes under torchrun (gloo): DDP keeps the replicas identical and the loaders split every batch."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TRAIN_URI = "synthetic://tabletop?episodes=6&frames=24&seed=0&size=64x48&gt=flow"

WORKER = r"""
import hashlib, json, os, sys
import torch
torch.set_num_threads(1)
from trainers.config import tiny_config
from trainers.loop import train

data, out, report = sys.argv[1], sys.argv[2], sys.argv[3]
seen = []
phases = [{"name": "branches", "steps": 3, "train": "branches"}, {"name": "full", "steps": None, "train": "all"}]
cfg = tiny_config("world-model", steps=6, ckpt_every=3, model__blocks=2, model__phases=phases)
res = train(cfg, data, out, progress=False, on_step=lambda step, info: seen.append(info["batch"]["position"].tolist()))
params = b"".join(p.detach().numpy().tobytes() for p in res.model.parameters())
rank = int(os.environ["RANK"])
with open(f"{report}.{rank}.json", "w") as f:
    json.dump({"rank": rank, "world": torch.distributed.get_world_size(), "backend": torch.distributed.get_backend(),
               "positions": seen, "params": hashlib.sha256(params).hexdigest(), "losses": res.losses}, f)
torch.distributed.destroy_process_group()
"""


def _ingested(tmp_path_factory) -> str:
    from datasets4d.engine.ingest import ingest

    path = tmp_path_factory.getbasetemp() / "trainers-train"
    if not (path / "dataset.json").exists():
        ingest([TRAIN_URI], str(path), progress=False)
    return str(path)


def test_two_process_gloo_ddp_with_rank_partitioning(tmp_path_factory, tmp_path):
    data = _ingested(tmp_path_factory)
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        str(script),
        data,
        str(tmp_path / "run"),
        str(tmp_path / "report"),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    r0, r1 = (json.loads((tmp_path / f"report.{r}.json").read_text()) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2 and r0["backend"] == "gloo"
    B = 4
    for step, (p0, p1) in enumerate(zip(r0["positions"], r1["positions"])):
        # global step g covers epoch positions [g*2B, (g+1)*2B): rank 0 the first B, rank 1 the next B
        assert p0 == list(range(2 * B * step, 2 * B * step + B))
        assert p1 == list(range(2 * B * step + B, 2 * B * (step + 1)))
    assert len(r0["positions"]) == len(r1["positions"]) == 6
    assert r0["losses"] != r1["losses"]  # different data on each rank ...
    assert r0["params"] == r1["params"]  # ... and the same model after every all-reduced step
    ckpt = tmp_path / "run" / "checkpoints" / "last.pt"
    from trainers.checkpoint import load_checkpoint

    state = load_checkpoint(ckpt)
    assert state["world_size"] == 2 and len(state["rng"]) == 2 and state["step"] == 6
    assert state["loader"]["consumed"] == 6 * 2 * B  # global position: resumable at any world size
