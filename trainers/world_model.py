"""The reference tri-branch (RGB, depth, flow) diffusion transformer, trained with flow matching.

One branch per modality, each with its own patch embedding, transformer blocks and output
head; after every k-th block a joint cross-modal attention lets each branch's queries read
the other branches (trainers.blocks). Flow matching (rectified flow): for data x1 and one
Gaussian noise sample x0 drawn for the whole tri-modal clip, x_s = s x1 + (1 - s) x0 and
the target velocity is v = x1 - x0. By default the network outputs the clean clip and
v_hat = (x1_hat - x_s) / (1 - s) (JiT-style x-prediction, see WorldModelConfig.prediction).
Frame 0 of every branch stays clean (the condition), the loss covers frames 1..T-1, and
the caption conditions every block through adaLN. Generation integrates v_hat with Euler
steps from s = 0 (noise) to s = 1.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn

from trainers.blocks import BranchBlock, FinalLayer, JointAttention, PatchEmbed, RoPE3D, TimestepEmbedder, unpatchify
from trainers.data import CHANNELS
from trainers.geometry import GeometryHead
from trainers.schema import PhaseConfig, WorldModelConfig
from trainers.text import HashedTextEmbedding


class TriBranchWorldModel(nn.Module):
    """Velocity network over per-branch token streams on one shared (t, h, w) grid."""

    def __init__(self, cfg: WorldModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.branches = list(cfg.branches)
        D, p = cfg.dim, cfg.patch
        self.embed = nn.ModuleDict({b: PatchEmbed(CHANNELS[b], D, p) for b in self.branches})
        self.frame_type = nn.Parameter(torch.zeros(2, D))  # [condition frame, generated frame]
        self.time = TimestepEmbedder(D)
        self.text = HashedTextEmbedding(D, cfg.text_buckets)
        self.rope = RoPE3D(D // cfg.heads, cfg.rope_theta)
        self.blocks = nn.ModuleList(
            nn.ModuleDict({b: BranchBlock(D, cfg.heads, cfg.mlp_ratio) for b in self.branches})
            for _ in range(cfg.blocks)
        )
        joint_at = [i for i in range(cfg.blocks) if (i + 1) % cfg.joint_every == 0] if len(self.branches) > 1 else []
        self.joint = nn.ModuleDict({str(i): JointAttention(self.branches, D, cfg.heads) for i in joint_at})
        self.final = nn.ModuleDict({b: FinalLayer(D, p, CHANNELS[b]) for b in self.branches})
        g = cfg.geometry
        self.geometry: GeometryHead | None = GeometryHead(D, p, g.targets) if g.enabled else None

    # ----- the network --------------------------------------------------------------------------

    def forward(
        self,
        x: dict[str, torch.Tensor],
        s: torch.Tensor,
        captions: list[str],
        keep: dict[str, torch.Tensor] | None = None,
        features_at: int | None = None,
        features_only: bool = False,
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor] | None]:
        """Velocities per branch ([B,T,C,H,W]) for clips x_s at times s; tokens after block `features_at`.

        features_only: stop after block `features_at` and return ({}, tokens) (policy features).
        """
        B, T, _, H, W = x["rgb"].shape
        p = self.cfg.patch
        h, w = H // p, W // p
        cond = self.time(s) + self.text(captions)
        rope = self.rope.tables(T, h, w, x["rgb"].device)
        ftype = torch.ones(T * h * w, dtype=torch.long, device=cond.device)
        ftype[: h * w] = 0
        hs = {b: self.embed[b](x[b]) + self.frame_type[ftype] for b in self.branches}
        if keep is None:
            keep = {b: torch.ones(B, dtype=torch.bool, device=cond.device) for b in self.branches}
        feats = None
        for i, blk in enumerate(self.blocks):
            hs = {b: blk[b](hs[b], cond, rope) for b in self.branches}
            if str(i) in self.joint:
                hs = self.joint[str(i)](hs, cond, rope, keep)
            if i == features_at:
                feats = dict(hs)
                if features_only:
                    return {}, feats
        out = {b: unpatchify(self.final[b](hs[b], cond), T, h, w, p, CHANNELS[b]) for b in self.branches}
        return out, feats

    def velocity(
        self, xs: dict[str, torch.Tensor], s: torch.Tensor, out: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """The network's outputs as velocities (x-prediction: (x1_hat - x_s) / max(1 - s, t_eps))."""
        if self.cfg.prediction == "v":
            return out
        denom = (1 - s).clamp_min(self.cfg.t_eps)[:, None, None, None, None]
        return {b: (out[b] - xs[b]) / denom for b in out}

    def sample_times(self, n: int, gen: torch.Generator, device: torch.device) -> torch.Tensor:
        """Training times s in (0, 1), logit-normal."""
        z = torch.randn(n, generator=gen, device=device) * self.cfg.time_std + self.cfg.time_mean
        return torch.sigmoid(z)

    # ----- training -------------------------------------------------------------------------------

    def flow_matching_loss(self, prep: dict[str, Any], gen: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        """Loss on frames 1..T-1 of every branch (masked by validity and branch dropout) + geometry loss."""
        x1 = {b: prep["x"][b] for b in self.branches}
        B, T, _, H, W = x1["rgb"].shape
        dev = x1["rgb"].device
        chans = [CHANNELS[b] for b in self.branches]
        noise = torch.randn(B, T, sum(chans), H, W, generator=gen, device=dev).split(chans, dim=2)
        x0 = dict(zip(self.branches, noise))
        s = self.sample_times(B, gen, dev)
        keep = {b: torch.ones(B, dtype=torch.bool, device=dev) for b in self.branches}
        drop = torch.rand(B, len(self.branches), generator=gen, device=dev)
        if self.training and self.cfg.branch_dropout > 0:
            for j, b in enumerate(self.branches[1:], start=1):  # RGB is never dropped
                keep[b] = drop[:, j] >= self.cfg.branch_dropout
        sb = s[:, None, None, None, None]
        xs = {}
        for b in self.branches:
            xb = sb * x1[b] + (1 - sb) * x0[b]
            xb[:, 0] = x1[b][:, 0]
            xs[b] = xb
        geo_block = self.cfg.geometry.block if self.geometry is not None else None
        out, feats = self(xs, s, prep["caption"], keep, features_at=geo_block)
        pred = self.velocity(xs, s, out)
        total = torch.zeros((), device=dev)
        logs: dict[str, float] = {}
        for b in self.branches:
            err = (pred[b] - (x1[b] - x0[b]))[:, 1:].pow(2)
            m = (prep["mask"][b][:, 1:] & keep[b][:, None, None, None, None]).expand_as(err).float()
            lb = (err * m).sum() / m.sum().clamp_min(1.0)
            total = total + self.cfg.loss_weights.get(b, 1.0) * lb
            logs[f"loss/{b}"] = float(lb.detach())
        if self.geometry is not None and feats is not None:
            p = self.cfg.patch
            gpred = self.geometry(feats["rgb"], T, H // p, W // p)
            gl, glogs = self.geometry.loss(gpred, prep)
            total = total + self.cfg.geometry.weight * gl
            logs.update(glogs)
        return total, logs

    def set_phase(self, phase: PhaseConfig) -> list[str]:
        """Freeze / unfreeze parameters for a schedule phase; returns the names that train."""
        frozen = set(phase.frozen_branches)
        trainable = []
        for name, prm in self.named_parameters():
            part = name.split(".")
            branch = next((b for b in self.branches if b in part), None)
            if phase.train == "joint":
                on = part[0] == "joint"
            elif phase.train == "branches":
                on = part[0] != "joint" and branch not in frozen
            else:
                on = branch not in frozen or part[0] == "joint"
            prm.requires_grad_(on)
            if on:
                trainable.append(name)
        return trainable

    # ----- inference -------------------------------------------------------------------------------

    @torch.no_grad()
    def generate(
        self, first: dict[str, torch.Tensor], captions: list[str], T: int, steps: int, gen: torch.Generator
    ) -> dict[str, torch.Tensor]:
        """Clips [B,T,C,H,W] (model space) whose frame 0 is `first` (branch -> [B,C,H,W]), by Euler integration."""
        B, _, H, W = first["rgb"].shape
        dev = first["rgb"].device
        chans = [CHANNELS[b] for b in self.branches]
        noise = torch.randn(B, T, sum(chans), H, W, generator=gen, device=dev).split(chans, dim=2)
        x = {b: n.clone() for b, n in zip(self.branches, noise)}
        for i in range(steps):
            for b in self.branches:
                x[b][:, 0] = first[b]
            s = torch.full((B,), i / steps, device=dev)
            out, _ = self(x, s, captions)
            v = self.velocity(x, s, out)
            x = {b: x[b] + v[b] / steps for b in self.branches}
        for b in self.branches:
            x[b][:, 0] = first[b]
        return x

    def inference_copy(self) -> "TriBranchWorldModel":
        """A copy without the training-only geometry head (GEM-4D drops it at inference)."""
        m = copy.deepcopy(self)
        m.geometry = None
        m.cfg = copy.deepcopy(self.cfg)
        m.cfg.geometry.enabled = False
        return m.eval()
