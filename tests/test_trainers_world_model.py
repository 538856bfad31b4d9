"""World-model trainer: loss falls on real synthetic datasets through the real loaders.

The model's parts behave as specified (3D RoPE, joint attention, branch dropout, phases), and
geometry distillation trains its head.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from trainers.blocks import JointAttention, RoPE3D, apply_rope
from trainers.checkpoint import load_checkpoint
from trainers.config import tiny_config
from trainers.data import flow_slots
from trainers.loop import load_world_model, train
from trainers.schema import PhaseConfig
from trainers.text import HashedTextEmbedding, caption_ids
from trainers.world_model import TriBranchWorldModel

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def test_loss_falls_through_three_phases_and_evaluates(train_ds, held_out_ds, tmp_path):
    cfg = tiny_config("world-model")  # 200 steps: branch adaptation 60, joint attention 40, full fine-tune
    changed: dict[str, set[str]] = {}
    before: dict[str, torch.Tensor] = {}

    def watch(step, info):  # which parameters move in each phase
        params = dict(info["model"].named_parameters())
        if before:
            moved = {n for n, p in params.items() if not torch.equal(p.detach(), before[n])}
            changed.setdefault(info["phase"], set()).update(moved)
        before.clear()
        before.update({n: p.detach().clone() for n, p in params.items()})

    res = train(cfg, train_ds, tmp_path / "run", eval_data=held_out_ds, progress=False, on_step=watch)
    losses = res.losses
    assert len(losses) == 200 and all(math.isfinite(x) for x in losses)
    first, last = np.mean(losses[:20]), np.mean(losses[-20:])
    assert last <= 0.7 * first, f"loss {first:.3f} -> {last:.3f}: fell by less than 30 %"

    assert changed["joint_attention"] and all(n.startswith("joint.") for n in changed["joint_attention"])
    assert not any(n.startswith("joint.") for n in changed["branch_adaptation"])
    assert any(n.startswith("joint.") for n in changed["full_finetune"]) and any(
        n.startswith("blocks.") for n in changed["full_finetune"]
    )

    records = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == list(range(1, 201))
    assert [r["phase"] for r in records[59:61]] == ["branch_adaptation", "joint_attention"]
    assert {"loss", "lr", "loss/rgb", "loss/depth", "loss/flow", "samples_per_s"} <= set(records[-1])

    ev = res.evaluation
    for key in ("rgb_psnr", "rgb_ssim", "depth_absrel", "depth_delta1", "flow_aepe", "copy_rgb_psnr"):
        assert math.isfinite(ev[key]), key
    assert 0 <= ev["depth_delta1"] <= 1 and -1 <= ev["rgb_ssim"] <= 1 and ev["flow_aepe"] >= 0
    assert json.loads((tmp_path / "run" / "eval.json").read_text()) == ev
    wm = load_world_model(tmp_path / "run")
    assert wm.branches == ["rgb", "depth", "flow"] and wm.clip_len == 3


def test_geometry_distillation_trains_and_head_is_dropped(train_ds, tmp_path):
    cfg = tiny_config(
        "world-model",
        steps=80,
        model__branches=["rgb"],
        model__geometry={"enabled": True, "block": 1, "targets": ["depth", "flow", "pose"]},
        model__phases=[{"name": "full", "steps": None, "train": "all"}],
    )
    assert cfg.modalities() == ["rgb", "depth", "flow", "pose", "caption"]
    train(cfg, train_ds, tmp_path / "gem", progress=False)
    records = [json.loads(line) for line in (tmp_path / "gem" / "metrics.jsonl").read_text().splitlines()]
    geo = [r["geometry/depth"] for r in records]
    assert np.mean(geo[-10:]) < 0.7 * np.mean(geo[:10]), "the geometry head does not learn"
    assert {"geometry/flow", "geometry/pose"} <= set(records[-1]) and "loss/depth" not in records[-1]

    training = load_checkpoint(tmp_path / "gem" / "checkpoints" / "last.pt")["model"]
    inference = load_checkpoint(tmp_path / "gem" / "model.pt")["model"]
    head = {k for k in training if k.startswith("geometry.")}
    assert head and not any(k.startswith("geometry.") for k in inference)
    assert set(inference) == set(training) - head

    wm = load_world_model(tmp_path / "gem")
    assert wm.geometry is None and not any("geometry" in n for n, _ in wm.named_parameters())
    first = {"rgb": torch.zeros(2, 3, 32, 48)}
    out = wm.generate(first, ["push the red cube", ""], T=3, steps=2, gen=torch.Generator().manual_seed(0))
    assert out["rgb"].shape == (2, 3, 3, 32, 48) and torch.isfinite(out["rgb"]).all()


def test_rope_is_relative_in_t_h_w():
    rope = RoPE3D(12)
    cos, sin = rope.tables(3, 4, 5, torch.device("cpu"))
    q = torch.randn(12).expand(1, 1, 60, 12)
    k = torch.randn(12).expand(1, 1, 60, 12)
    scores = (apply_rope(q, (cos, sin)) @ apply_rope(k, (cos, sin)).transpose(-1, -2))[0, 0]

    def idx(t, h, w):
        return (t * 4 + h) * 5 + w  # frame-major token order

    # equal (t, h, w) offsets give equal scores wherever they start; a different offset does not
    assert torch.allclose(scores[idx(0, 0, 0), idx(1, 2, 3)], scores[idx(1, 1, 1), idx(2, 3, 4)], atol=1e-5)
    assert torch.allclose(scores[idx(0, 1, 0), idx(0, 1, 0)], scores[idx(2, 3, 4), idx(2, 3, 4)], atol=1e-5)
    assert not torch.allclose(scores[idx(0, 0, 0), idx(1, 0, 0)], scores[idx(0, 0, 0), idx(0, 1, 0)], atol=1e-3)


def test_joint_attention_starts_as_identity_and_respects_branch_dropout():
    torch.manual_seed(0)
    ja = JointAttention(["rgb", "depth", "flow"], 24, 2)
    rope = RoPE3D(12).tables(2, 2, 3, torch.device("cpu"))
    hs = {b: torch.randn(2, 12, 24) for b in ja.branches}
    cond = torch.randn(2, 24)
    keep = {b: torch.ones(2, dtype=torch.bool) for b in ja.branches}
    out = ja(hs, cond, rope, keep)
    assert all(torch.equal(out[b], hs[b]) for b in ja.branches)  # zero gates: adding the layer changes nothing
    for lin in ja.ada.values():
        torch.nn.init.normal_(lin.weight, std=0.5)
    keep["depth"] = torch.tensor([False, True])
    base = ja(hs, cond, rope, keep)
    poked = dict(hs, depth=hs["depth"] + torch.randn_like(hs["depth"]))
    moved = ja(poked, cond, rope, keep)
    assert torch.allclose(base["rgb"][0], moved["rgb"][0])  # sample 0 dropped depth: rgb cannot see it
    assert not torch.allclose(base["rgb"][1], moved["rgb"][1])  # sample 1 kept it


def test_phases_freeze_the_right_parameters():
    model = TriBranchWorldModel(tiny_config("world-model").model)
    joint = model.set_phase(PhaseConfig("j", 1, "joint"))
    assert joint and all(n.startswith("joint.") for n in joint)
    branches = model.set_phase(PhaseConfig("b", 1, "branches", frozen_branches=["rgb"]))
    assert not any(n.startswith("joint.") or ".rgb." in n for n in branches)
    assert any(".depth." in n for n in branches) and any(n.startswith("text.") for n in branches)
    assert len(model.set_phase(PhaseConfig("a", None, "all"))) == len(list(model.parameters()))


def test_flow_slots_align_flow_with_frames():
    flow = torch.arange(4, dtype=torch.float32).reshape(1, 2, 2, 1, 1) + 1  # [B, T-1, 2, H, W]
    valid = torch.ones(1, 2, 1, 1, 1, dtype=torch.bool)
    slots, mask = flow_slots(flow, valid, T=3)
    assert torch.equal(slots[0, 0], torch.zeros(2, 1, 1)) and not mask[0, 0].any()
    assert torch.equal(slots[0, 1:], flow[0]) and mask[0, 1:].all()  # slot t = flow t-1 -> t


def test_caption_embedding_is_stable_and_discriminative():
    assert caption_ids("Push the red cube", 512) == caption_ids("push the red cube!", 512)
    assert caption_ids("", 512) == [0]
    emb = HashedTextEmbedding(16, 512)
    e = emb(["push the red cube", "push the blue block", ""])
    assert e.shape == (3, 16) and not torch.allclose(e[0], e[1])
