"""Training loop: bit-identical resume, crash-safe checkpoints, and clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import NO_FLOW_URI, ingested

from trainers.checkpoint import load_checkpoint
from trainers.config import load_config, tiny_config
from trainers.errors import CheckpointError, ConfigError, MissingModality, TrainingDiverged
from trainers.loop import train

ROOT = Path(__file__).resolve().parents[1]


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _states_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, dict):
            if not _states_equal(x, y):
                return False
        elif isinstance(x, torch.Tensor):
            if not torch.equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _records(run: Path) -> list[dict]:
    recs = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("time", "samples_per_s")} for r in recs]


def test_world_model_resume_is_bit_identical(train_ds, tmp_path):
    # 40 steps cross two phase boundaries (15, 25) and an epoch boundary (33 batches per epoch)
    phases = [
        {"name": "branch_adaptation", "steps": 15, "train": "branches"},
        {"name": "joint_attention", "steps": 10, "train": "joint"},
        {"name": "full", "steps": None, "train": "all"},
    ]

    def cfg(steps):
        return tiny_config("world-model", steps=steps, ckpt_every=7, model__blocks=2, model__phases=phases)

    straight = train(cfg(40), train_ds, tmp_path / "straight", progress=False)
    first = train(cfg(20), train_ds, tmp_path / "split", progress=False)
    second = train(cfg(40), train_ds, tmp_path / "split", resume=True, progress=False)
    assert straight.losses == first.losses + second.losses  # exact float equality, step by step
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")
    for part in ("model", "optimizer", "scheduler", "loader"):
        assert _states_equal(a[part], b[part]), part
    assert a["loader"]["epoch"] == 1  # the run went through an epoch boundary
    assert _records(tmp_path / "straight") == _records(tmp_path / "split")


@pytest.mark.filterwarnings("ignore:lance is not fork-safe")  # the loaders reopen the dataset in each worker
def test_policy_resume_is_bit_identical_with_loader_workers(train_ds, tmp_path):
    def cfg(steps, workers):
        return tiny_config("policy", steps=steps, ckpt_every=5, data__num_workers=workers)

    straight = train(cfg(24, 0), train_ds, tmp_path / "straight", progress=False)
    first = train(cfg(12, 0), train_ds, tmp_path / "split", progress=False)
    second = train(
        cfg(24, 2), train_ds, tmp_path / "split", resume=True, progress=False
    )  # workers do not change batches
    assert straight.losses == first.losses + second.losses
    a = load_checkpoint(tmp_path / "straight" / "checkpoints" / "last.pt")["model"]
    b = load_checkpoint(tmp_path / "split" / "checkpoints" / "last.pt")["model"]
    assert _states_equal(a, b)


KILL_SCRIPT = r"""
import os, signal, sys
import torch
torch.set_num_threads(1)
import trainers.checkpoint as ck
from trainers.config import tiny_config
from trainers.loop import train

real, saves = ck._write_all, []
def dying(f, data):
    if data[:2] == b"PK":  # a torch checkpoint (zip), not config.json
        saves.append(len(data))
        if len(saves) == 2:  # the second checkpoint: half of it reaches the disk, then the process is killed
            f.write(data[: len(data) // 2]); f.flush(); os.fsync(f.fileno())
            os.kill(os.getpid(), signal.SIGKILL)
    real(f, data)
ck._write_all = dying
train(tiny_config("policy", steps=30, ckpt_every=10), sys.argv[1], sys.argv[2], progress=False)
"""


def test_kill_during_checkpoint_write_keeps_the_last_good_one(train_ds, tmp_path):
    run = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, train_ds, str(run)], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == -9, proc.stderr
    ckdir = run / "checkpoints"
    assert list(ckdir.glob(".last.pt.tmp.*")), "the killed write should have left its temporary file"
    assert load_checkpoint(ckdir / "last.pt")["step"] == 10  # the previous complete checkpoint
    res = train(tiny_config("policy", steps=30, ckpt_every=10), train_ds, run, resume=True, progress=False)
    assert len(res.losses) == 20 and load_checkpoint(ckdir / "last.pt")["step"] == 30
    assert not list(ckdir.glob(".last.pt.tmp.*"))  # the stale temporary file is cleaned up


def test_truncated_checkpoint_is_a_clear_error(train_ds, tmp_path):
    train(tiny_config("policy", steps=2), train_ds, tmp_path / "run", progress=False)
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    last.write_bytes(last.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        train(tiny_config("policy", steps=4), train_ds, tmp_path / "run", resume=True, progress=False)


def test_nan_loss_stops_with_a_clear_message(train_ds, tmp_path):
    cfg = tiny_config("world-model", steps=20, model__blocks=2, optim__lr=1e30, optim__warmup_steps=1)
    with pytest.raises(TrainingDiverged, match=r"step \d+: loss is (nan|inf).*diverged.*lower optim.lr"):
        train(cfg, train_ds, tmp_path / "run", progress=False)


def test_checkpoint_from_another_config_is_refused(train_ds, tmp_path):
    train(tiny_config("world-model", steps=2, model__blocks=2), train_ds, tmp_path / "run", progress=False)
    with pytest.raises(CheckpointError, match=r"another config \(model.blocks: 2 -> 3"):
        train(
            tiny_config("world-model", steps=4, model__blocks=3),
            train_ds,
            tmp_path / "run",
            resume=True,
            progress=False,
        )
    with pytest.raises(CheckpointError, match="world-model checkpoint, cannot resume policy"):
        train(tiny_config("policy", steps=4), train_ds, tmp_path / "run", resume=True, progress=False)
    with pytest.raises(CheckpointError, match="already holds a run"):
        train(tiny_config("world-model", steps=4, model__blocks=2), train_ds, tmp_path / "run", progress=False)
    # more steps and other logging intervals are the same run: resuming is fine
    res = train(
        tiny_config("world-model", steps=3, model__blocks=2, log_every=5),
        train_ds,
        tmp_path / "run",
        resume=True,
        progress=False,
    )
    assert res.step == 3 and len(res.losses) == 1


def test_dataset_lacking_a_modality_is_named(tmp_path_factory, tmp_path):
    no_flow = ingested(tmp_path_factory, "noflow", NO_FLOW_URI)
    with pytest.raises(
        MissingModality, match=r"world-model config \(model.branches=\['rgb', 'depth', 'flow'\]\).*flow"
    ):
        train(tiny_config("world-model", steps=2), no_flow, tmp_path / "wm", progress=False)
    with pytest.raises(MissingModality, match=r"model.inputs=\['rgb', 'flow'\].*flow"):
        train(tiny_config("policy", steps=2, model__inputs=["rgb", "flow"]), no_flow, tmp_path / "p", progress=False)
    res = train(
        tiny_config("policy", steps=2, data__batch_size=2, model__inputs=["rgb", "depth"]),
        no_flow,
        tmp_path / "ok",
        progress=False,
    )
    assert res.step == 2


def test_config_files_json_and_yaml(tmp_path):
    (tmp_path / "wm.yaml").write_text(
        "kind: world-model\nsteps: 7\nmodel:\n  dim: 32\n  heads: 2\ndata:\n  batch_size: 3\n"
    )
    cfg = load_config(tmp_path / "wm.yaml")
    assert (cfg.steps, cfg.model.dim, cfg.data.batch_size, cfg.model.joint_every) == (7, 32, 3, 2)
    assert [p.train for p in cfg.model.phases] == ["branches", "joint", "all"]  # the three-phase default
    (tmp_path / "bad.json").write_text(json.dumps({"model": {"dimm": 32}}))
    with pytest.raises(ConfigError, match=r"bad.json.model: unknown key\(s\) dimm"):
        load_config(tmp_path / "bad.json", kind="world-model")
    (tmp_path / "p.json").write_text(json.dumps({"kind": "policy"}))
    with pytest.raises(ConfigError, match="a policy config, but world-model training was asked for"):
        load_config(tmp_path / "p.json", kind="world-model")
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ConfigError, match="broken.json: not valid JSON"):
        load_config(tmp_path / "broken.json")
