"""Flow-matching action head: action chunks (default K = 10) from observation features, by Euler sampling.

Observations are the current frame's modalities (RGB, depth, the flow into the frame) and
optionally the robot state. Features come either from a small CNN (the baseline) or from a
frozen world model: the current frame as its clean condition frame (with no flow, as in
its training: the motion is what its features predict), the future frames as noisy copies
of it at flow-matching time `feature_timestep`, and the tokens after block `feature_block`
(as policies on video-diffusion features do). The head learns the velocity
v = a - a0 of normalised action chunks; `predict` integrates it from noise in a few (default 4) steps.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from trainers.blocks import TimestepEmbedder
from trainers.data import CHANNELS
from trainers.schema import DataConfig, PolicyConfig
from trainers.world_model import TriBranchWorldModel


class Standardizer(nn.Module):
    """Per-dimension mean/std buffers fitted once from the first batch (saved with the model)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def fit(self, values: torch.Tensor) -> None:
        """Values [N, dim]; a dimension that barely varies keeps a std floor so it cannot explode."""
        v = values.reshape(-1, values.shape[-1]).double()
        std = v.std(dim=0, unbiased=False) if len(v) > 1 else torch.ones(v.shape[-1], dtype=torch.float64)
        floor = torch.clamp(1e-2 * std.max(), min=1e-6)
        self.mean.copy_(v.mean(dim=0))
        self.std.copy_(torch.maximum(std, floor))
        self.fitted.fill_(True)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Standardise values."""
        return (x - self.mean) / self.std

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Undo encode."""
        return z * self.std + self.mean


class SpatialSoftmax(nn.Module):
    """[B, C, H, W] -> [B, 3C]: per channel the expected (x, y) under a softmax over pixels, and the channel mean.

    Keypoint pooling as in robot-learning CNNs (Levine et al. 2016): where things are, with few weights.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Keypoints and means [B, 3C] of feature maps."""
        B, C, H, W = x.shape
        ys = torch.linspace(-1, 1, H, device=x.device)
        xs = torch.linspace(-1, 1, W, device=x.device)
        p = torch.softmax(x.flatten(2), dim=-1).reshape(B, C, H, W)
        ex = (p.sum(2) * xs).sum(-1)
        ey = (p.sum(3) * ys).sum(-1)
        return torch.cat([ex, ey, x.mean(dim=(2, 3))], dim=1)


class CNNEncoder(nn.Module):
    """Current-frame channels (RGB 3 + depth 1 + flow 2, as configured) -> feature vector."""

    def __init__(
        self, inputs: list[str], channels: list[int], size: tuple[int, int], out_dim: int, pool: str = "spatial_softmax"
    ) -> None:
        super().__init__()
        self.inputs = list(inputs)
        layers: list[nn.Module] = []
        c_in = sum(CHANNELS[i] for i in inputs)
        for i, c in enumerate(channels):
            layers += [
                nn.Conv2d(c_in, c, 3, stride=2 if i < len(channels) - 1 else 1, padding=1),
                nn.GroupNorm(min(8, c), c),
                nn.SiLU(),
            ]
            c_in = c
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            fmap = self.conv(torch.zeros(1, sum(CHANNELS[i] for i in inputs), *size))
        if pool == "spatial_softmax":
            self.pool: nn.Module = SpatialSoftmax()
            n = 3 * fmap.shape[1]
        else:  # flatten: keeps every position, many weights
            self.pool = nn.Flatten()
            n = fmap.numel()
        self.proj = nn.Sequential(nn.Linear(n, out_dim), nn.SiLU())

    def forward(self, obs: dict[str, torch.Tensor], captions: list[str], gen: torch.Generator | None) -> torch.Tensor:
        """Feature vector [B, out_dim] of the current frame's observations."""
        return self.proj(self.pool(self.conv(torch.cat([obs[i] for i in self.inputs], dim=1))))


class WorldModelEncoder(nn.Module):
    """Features of a frozen world model at one block and flow-matching time, projected to a vector."""

    def __init__(
        self,
        world_model: TriBranchWorldModel,
        clip_len: int,
        block: int,
        timestep: float,
        size: tuple[int, int],
        out_dim: int,
    ) -> None:
        super().__init__()
        self.wm = world_model.inference_copy()
        self.wm.requires_grad_(False)
        self.clip_len, self.block, self.timestep = clip_len, block, timestep
        D, p = world_model.cfg.dim, world_model.cfg.patch
        tokens = clip_len * (size[0] // p) * (size[1] // p) * len(self.wm.branches)
        self.reduce = nn.Sequential(nn.LayerNorm(D), nn.Linear(D, 8))
        self.proj = nn.Sequential(nn.Flatten(), nn.Linear(tokens * 8, out_dim), nn.SiLU())

    def train(self, mode: bool = True) -> "WorldModelEncoder":
        """Train mode for the projection; the frozen world model stays in eval mode."""
        super().train(mode)
        self.wm.eval()  # frozen: never in training mode (no branch dropout)
        return self

    def forward(self, obs: dict[str, torch.Tensor], captions: list[str], gen: torch.Generator | None) -> torch.Tensor:
        """Feature vector [B, out_dim] from the world model's tokens at the chosen block and time."""
        first = obs["rgb"]
        B, _, H, W = first.shape
        s = self.timestep
        x = {}
        with torch.no_grad():
            for b in self.wm.branches:
                # the world model's condition frame carries no flow (slot 0 is empty in training): the
                # motion is what its features predict
                ob = torch.zeros_like(obs[b]) if b == "flow" else obs[b]
                cur = ob[:, None].expand(B, self.clip_len, *ob.shape[1:])
                noise = torch.randn(cur.shape, generator=gen, device=first.device)
                xb = s * cur + (1 - s) * noise
                xb[:, 0] = ob
                x[b] = xb
            _, feats = self.wm(
                x, torch.full((B,), s, device=first.device), captions, features_at=self.block, features_only=True
            )
            tokens = torch.cat([feats[b] for b in self.wm.branches], dim=1)
        return self.proj(self.reduce(tokens))


class FlowMatchingActionHead(nn.Module):
    """Velocity of a noisy action chunk [B,K,A] given time s and the observation features."""

    def __init__(self, action_dim: int, chunk: int, cond_dim: int, hidden: int, depth: int = 3) -> None:
        super().__init__()
        self.chunk, self.action_dim = chunk, action_dim
        self.inp = nn.Linear(chunk * action_dim, hidden)
        self.time = TimestepEmbedder(hidden)
        self.cond = nn.Linear(cond_dim, hidden)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
            for _ in range(depth)
        )
        self.film = nn.ModuleList(nn.Linear(hidden, 2 * hidden) for _ in range(depth))
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, chunk * action_dim))
        nn.init.zeros_(self.out[1].weight)
        nn.init.zeros_(self.out[1].bias)

    def forward(self, a: torch.Tensor, s: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """The velocity of noisy chunks `a` at times `s`, conditioned on the features."""
        c = nn.functional.silu(self.time(s) + self.cond(cond))
        h = self.inp(a.flatten(1))
        for blk, film in zip(self.blocks, self.film):
            scale, shift = film(c).chunk(2, dim=-1)
            h = h + blk(h * (1 + scale) + shift)
        return self.out(h).reshape(-1, self.chunk, self.action_dim)


class Policy(nn.Module):
    """Observation encoder (CNN or world model) + state + flow-matching action head."""

    def __init__(
        self,
        cfg: PolicyConfig,
        data: DataConfig,
        action_dim: int,
        state_dim: int,
        world_model: TriBranchWorldModel | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_dim, self.state_dim = action_dim, state_dim
        size = (int(data.size[0]), int(data.size[1])) if data.size else (48, 64)
        feat = cfg.hidden
        if cfg.backbone == "world_model":
            if world_model is None:
                raise ValueError("backbone world_model needs the world model")
            self.encoder: nn.Module = WorldModelEncoder(
                world_model, world_model_clip_len(world_model), cfg.feature_block, cfg.feature_timestep, size, feat
            )
        else:
            self.encoder = CNNEncoder(cfg.inputs, cfg.cnn_channels, size, feat, cfg.cnn_pool)
        self.action_norm = Standardizer(action_dim)
        cond = feat
        if cfg.use_state:
            self.state_norm = Standardizer(state_dim)
            self.state_proj = nn.Sequential(nn.Linear(state_dim, feat), nn.SiLU())
            cond += feat
        self.head = FlowMatchingActionHead(action_dim, cfg.chunk, cond, cfg.hidden)

    def fit_normalizers(self, actions: torch.Tensor, states: torch.Tensor | None) -> None:
        """Action [N, A] (and state [N, S]) statistics: fitted once, before the first step."""
        self.action_norm.fit(actions)
        if self.cfg.use_state and states is not None:
            self.state_norm.fit(torch.nan_to_num(states))

    def features(self, prep: dict[str, Any], gen: torch.Generator | None) -> torch.Tensor:
        """The conditioning features: the encoder's, with the projected state when the policy uses it."""
        f = self.encoder(prep["obs"], prep["caption"], gen)
        if self.cfg.use_state:
            f = torch.cat([f, self.state_proj(self.state_norm.encode(prep["state"]))], dim=-1)
        return f

    def flow_matching_loss(self, prep: dict[str, Any], gen: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        """MSE of the predicted velocity on the normalised chunk, padded steps left out."""
        a1 = self.action_norm.encode(prep["actions"])
        a0 = torch.randn(a1.shape, generator=gen, device=a1.device)
        s = torch.rand(a1.shape[0], generator=gen, device=a1.device)
        a_s = s[:, None, None] * a1 + (1 - s[:, None, None]) * a0
        v = self.head(a_s, s, self.features(prep, gen))
        m = (~prep["is_pad"])[..., None].expand_as(v).float()
        loss = ((v - (a1 - a0)).pow(2) * m).sum() / m.sum().clamp_min(1.0)
        return loss, {"loss/action": float(loss.detach())}

    @torch.no_grad()
    def predict(self, prep: dict[str, Any], gen: torch.Generator, steps: int | None = None) -> torch.Tensor:
        """Action chunks [B,K,A] in the dataset's units: Euler integration from noise (cfg.euler_steps)."""
        steps = steps or self.cfg.euler_steps
        cond = self.features(prep, gen)
        B = cond.shape[0]
        a = torch.randn(B, self.cfg.chunk, self.action_dim, generator=gen, device=cond.device)
        for i in range(steps):
            s = torch.full((B,), i / steps, device=cond.device)
            a = a + self.head(a, s, cond) / steps
        return self.action_norm.decode(a)

    def set_phase(self, phase) -> list[str]:
        """Everything but a frozen world-model backbone trains."""
        names = []
        for name, prm in self.named_parameters():
            on = not name.startswith("encoder.wm.")
            prm.requires_grad_(on)
            if on:
                names.append(name)
        return names


def world_model_clip_len(world_model: TriBranchWorldModel) -> int:
    """Frames the world model was trained on (stored beside its config when loaded from a run)."""
    return int(getattr(world_model, "clip_len", 2))
