"""The models, optimizer and learning-rate schedule a config describes, and the trained models a run folder holds.

One AdamW serves every phase of a run (phases switch requires_grad; parameters without a
gradient are skipped). A run folder's model.pt holds the inference model: its config and
weights, without the world model's training-only geometry head.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

from trainers.checkpoint import CHECKPOINT, MODEL, load_checkpoint, save_checkpoint
from trainers.config import config_from_dict
from trainers.errors import CheckpointError, TrainerError
from trainers.policy import Policy
from trainers.schema import TrainConfig
from trainers.world_model import TriBranchWorldModel


def lr_factor(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up, then constant or cosine decay to min_lr_ratio."""
    o = cfg.optim
    warm = min(1.0, (step + 1) / max(1, o.warmup_steps))
    if o.schedule == "constant":
        return warm
    t = min(1.0, max(0.0, (step - o.warmup_steps) / max(1, o.decay_steps)))
    return warm * (o.min_lr_ratio + (1 - o.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t)))


def make_optimizer(
    model: nn.Module, cfg: TrainConfig
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW (weight decay on matrices only) over every parameter, and its schedule.

    Phases switch requires_grad, and parameters without a gradient are skipped by AdamW,
    so one optimizer serves every phase.
    """
    o = cfg.optim
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2]
    other = [p for n, p in model.named_parameters() if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": o.weight_decay}, {"params": other, "weight_decay": 0.0}],
        lr=o.lr,
        betas=tuple(o.betas),
    )
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(cfg, s))
    return opt, sched


def build_model(cfg: TrainConfig, dims: dict[str, int]) -> nn.Module:
    """The model a config describes; `dims` holds the action/state sizes a policy reads from the data."""
    if cfg.kind == "world-model":
        return TriBranchWorldModel(cfg.model)  # type: ignore[arg-type]
    wm = None
    if cfg.model.backbone == "world_model":  # type: ignore[union-attr]
        wm = load_world_model(cfg.model.world_model)  # type: ignore[union-attr]
        if list(wm.cfg.branches) != list(cfg.model.inputs):  # type: ignore[union-attr]
            raise TrainerError(
                f"policy inputs {cfg.model.inputs} must equal the world model's branches {wm.cfg.branches}"
            )
        for key in ("size", "depth_max", "flow_scale"):  # the features only mean something in the world model's units
            mine, theirs = getattr(cfg.data, key), getattr(wm.data_cfg, key)  # type: ignore[attr-defined]
            if mine != theirs:
                raise TrainerError(
                    f"policy data.{key} {mine} differs from the world model's {theirs} ({cfg.model.world_model})"
                )  # type: ignore[union-attr]
    return Policy(cfg.model, cfg.data, dims["action"], dims.get("state", 0), wm)  # type: ignore[arg-type]


def load_world_model(path: str | Path) -> TriBranchWorldModel:
    """A trained world model from a run folder (its model.pt) or a model.pt / checkpoint file."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL if (p / MODEL).exists() else p / CHECKPOINT
    state = load_checkpoint(p)
    if state.get("kind") != "world-model":
        raise CheckpointError(f"{p}: holds a {state.get('kind')} model, not a world model")
    cfg = config_from_dict(state["config"], str(p))
    cfg.model.geometry.enabled = False  # the inference model never has the geometry head
    model = TriBranchWorldModel(cfg.model)
    weights = {k: v for k, v in state["model"].items() if not k.startswith("geometry.")}
    model.load_state_dict(weights)
    model.clip_len = cfg.data.clip_len  # type: ignore[attr-defined]
    model.data_cfg = cfg.data  # type: ignore[attr-defined]  # its normalisation, for policies on its features
    return model.eval()


def load_policy(path: str | Path) -> tuple[Policy, TrainConfig]:
    """A trained policy (and its config) from a run folder or model.pt."""
    p = Path(path)
    if p.is_dir():
        p = p / MODEL
    state = load_checkpoint(p)
    if state.get("kind") != "policy":
        raise CheckpointError(f"{p}: holds a {state.get('kind')} model, not a policy")
    cfg = config_from_dict(state["config"], str(p))
    model = build_model(cfg, state["dims"])
    model.load_state_dict(state["model"])
    return model.eval(), cfg  # type: ignore[return-value]


def save_inference_model(path: Path, cfg: TrainConfig, model: nn.Module, dims: dict[str, int]) -> None:
    """model.pt: config + weights for inference (a world model without its training-only geometry head)."""
    if isinstance(model, TriBranchWorldModel):
        model = model.inference_copy()
    save_checkpoint(
        path, {"kind": cfg.kind, "config": cfg.to_dict(), "model": model.state_dict(), "dims": dims, "inference": True}
    )
