"""Policy trainer: flow-matching action head on a CNN or on a frozen world model, fed by the real loaders."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainers.config import tiny_config
from trainers.evaluate import evaluate_policy
from trainers.loop import load_policy, load_world_model, train
from trainers.schema import PolicyConfig

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_defaults_are_four_euler_steps_and_chunks_of_ten():
    p = PolicyConfig()
    assert p.euler_steps == 4 and p.chunk == 10


def test_cnn_policy_loss_falls_and_predicts_chunks(train_ds, held_out_ds, tmp_path):
    cfg = tiny_config("policy", model__inputs=["rgb", "depth", "flow"])
    res = train(cfg, train_ds, tmp_path / "run", eval_data=held_out_ds, progress=False)
    losses = res.losses
    assert len(losses) == 200
    first, last = np.mean(losses[:20]), np.mean(losses[-20:])
    assert last <= 0.7 * first, f"loss {first:.3f} -> {last:.3f}: fell by less than 30 %"
    ev = res.evaluation
    assert math.isfinite(ev["action_mse"]) and ev["euler_steps"] == 4
    policy, loaded_cfg = load_policy(tmp_path / "run")
    assert loaded_cfg.model.inputs == ["rgb", "depth", "flow"]
    again = evaluate_policy(policy, loaded_cfg, held_out_ds)
    assert again == pytest.approx(ev)  # the saved model is the trained one; evaluation is seeded

    from trainers.data import make_loader, prepare_policy

    batch = next(iter(make_loader(held_out_ds, loaded_cfg, shuffle=False)))
    chunk = policy.predict(prepare_policy(batch, loaded_cfg, torch.device("cpu")), torch.Generator().manual_seed(0))
    assert chunk.shape == (8, 10, 5) and torch.isfinite(chunk).all()


def test_policy_on_frozen_world_model_features(train_ds, tmp_path):
    wm_cfg = tiny_config("world-model", steps=6, model__phases=[{"name": "full", "steps": None, "train": "all"}])
    train(wm_cfg, train_ds, tmp_path / "wm", progress=False)
    frozen = {k: v.clone() for k, v in load_world_model(tmp_path / "wm").state_dict().items()}
    cfg = tiny_config(
        "policy",
        steps=40,
        data__clip_len=2,
        data__flow_scale=4.0,
        model__inputs=["rgb", "depth", "flow"],
        model__backbone="world_model",
        model__world_model=str(tmp_path / "wm"),
        model__feature_block=1,
    )
    res = train(cfg, train_ds, tmp_path / "policy", progress=False)
    assert all(math.isfinite(x) for x in res.losses)
    assert np.mean(res.losses[-10:]) < np.mean(res.losses[:10])
    after = res.model.encoder.wm.state_dict()
    assert set(after) == set(frozen) and all(torch.equal(after[k], frozen[k]) for k in frozen)  # backbone stayed frozen
    assert not any(p.requires_grad for p in res.model.encoder.wm.parameters())
