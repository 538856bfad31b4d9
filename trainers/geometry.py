"""GEM-4D geometry distillation: a training-only head that predicts geometry from intermediate RGB features.

The head reads the RGB branch's tokens after block `geometry.block` (computed on the same
noisy clip the denoiser sees) and regresses the teacher's geometry: here the dataset's
own depth, flow (in frame slots, see trainers.data) and camera motion relative to frame 0.
The gradient shapes the backbone towards 4D-aware features; the head itself is removed
from the inference model (`TriBranchWorldModel.inference_copy`).
"""

from __future__ import annotations

import torch
from torch import nn

from trainers.blocks import unpatchify

POSE_DIM = 9  # first two rotation columns (6) + translation (3) of T_0^-1 T_t


def relative_pose_targets(pose: torch.Tensor) -> torch.Tensor:
    """Camera-to-world poses [B,T,4,4] -> [B,T,9]: motion of frame t in the camera frame of frame 0."""
    rel = torch.linalg.inv(pose[:, :1].double()) @ pose.double()
    rot6 = rel[..., :3, :2].transpose(-1, -2).reshape(*rel.shape[:2], 6)
    return torch.cat([rot6, rel[..., :3, 3]], dim=-1).float()


class GeometryHead(nn.Module):
    """Tokens [B, T*h*w, D] -> dense depth/flow maps and per-frame relative pose."""

    def __init__(self, dim: int, patch: int, targets: list[str]) -> None:
        super().__init__()
        self.targets = list(targets)
        self.patch = patch
        self.dense_channels = (1 if "depth" in targets else 0) + (2 if "flow" in targets else 0)
        if self.dense_channels:
            self.dense = nn.Sequential(
                nn.LayerNorm(dim),
                nn.Linear(dim, dim),
                nn.GELU(approximate="tanh"),
                nn.Linear(dim, patch * patch * self.dense_channels),
            )
        if "pose" in targets:
            self.pose = nn.Sequential(
                nn.LayerNorm(dim), nn.Linear(dim, dim), nn.GELU(approximate="tanh"), nn.Linear(dim, POSE_DIM)
            )

    def forward(self, tokens: torch.Tensor, T: int, h: int, w: int) -> dict[str, torch.Tensor]:
        """The geometry predictions (dense depth/flow maps, per-frame pose) of RGB-branch tokens."""
        out: dict[str, torch.Tensor] = {}
        if self.dense_channels:
            maps = unpatchify(self.dense(tokens), T, h, w, self.patch, self.dense_channels)
            c = 0
            if "depth" in self.targets:
                out["depth"], c = maps[:, :, :1], 1
            if "flow" in self.targets:
                out["flow"] = maps[:, :, c : c + 2]
        if "pose" in self.targets:
            out["pose"] = self.pose(tokens.reshape(tokens.shape[0], T, h * w, -1).mean(dim=2))
        return out

    def loss(self, pred: dict[str, torch.Tensor], prep: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """Masked MSE per target (model-space depth and flow, raw relative pose), summed."""
        total = torch.zeros((), device=next(self.parameters()).device)
        logs: dict[str, float] = {}
        for t in self.targets:
            if t == "pose":
                err = (pred["pose"] - relative_pose_targets(prep["pose"])).pow(2).mean()
            else:
                m = prep["mask"][t].expand_as(pred[t]).float()
                err = ((pred[t] - prep["x"][t]).pow(2) * m).sum() / m.sum().clamp_min(1.0)
            total = total + err
            logs[f"geometry/{t}"] = float(err.detach())
        return total, logs
