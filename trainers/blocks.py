"""Transformer parts of the world model: patch embeddings, 3D RoPE, per-branch blocks, joint cross-modal attention.

Every branch (RGB, depth, flow) tokenises its frames on the same (t, h, w) grid, and one
:class:`RoPE3D` table rotates the queries and keys of all branches, so a depth token and
the RGB token of the same pixel patch and frame sit at relative position zero in the
joint attention. Blocks are conditioned by adaLN (shift, scale, gate) on the flow-matching
time and the caption; gates start at zero, so a new block is the identity at first.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """adaLN: per-sample affine of normalised tokens ([B, L, D] by [B, D])."""
    return x * (1 + scale[:, None]) + shift[:, None]


def timestep_embedding(s: torch.Tensor, dim: int, max_period: float = 1000.0) -> torch.Tensor:
    """Sinusoidal features of flow-matching times s in [0, 1] ([B] -> [B, dim])."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=s.device, dtype=torch.float32) / half)
    args = (s.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TimestepEmbedder(nn.Module):
    """s -> conditioning vector (sinusoid, then an MLP)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.dim = dim

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        """Embeddings [B, D] of flow-matching times s [B]."""
        return self.mlp(timestep_embedding(s, self.dim))


class PatchEmbed(nn.Module):
    """Frames [B, T, C, H, W] -> tokens [B, T*h*w, D] (non-overlapping p x p patches, frame-major)."""

    def __init__(self, channels: int, dim: int, patch: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(channels, dim, patch, stride=patch)
        self.patch = patch

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Patch tokens of the frames."""
        B, T = x.shape[:2]
        y = self.proj(x.flatten(0, 1))  # [B*T, D, h, w]
        return y.flatten(2).transpose(1, 2).reshape(B, -1, y.shape[1])


def unpatchify(tokens: torch.Tensor, T: int, h: int, w: int, patch: int, channels: int) -> torch.Tensor:
    """Tokens [B, T*h*w, p*p*C] -> frames [B, T, C, h*p, w*p] (inverse of PatchEmbed's layout)."""
    B = tokens.shape[0]
    x = tokens.reshape(B, T, h, w, patch, patch, channels)
    return x.permute(0, 1, 6, 2, 4, 3, 5).reshape(B, T, channels, h * patch, w * patch)


class RoPE3D(nn.Module):
    """Rotary position embedding over (t, h, w): the head dimension is split in three rotated parts.

    One instance serves every branch: the rotation depends only on the token's grid
    position, which is what keeps the modalities pixel-aligned in joint attention.
    """

    def __init__(self, head_dim: int, theta: float = 100.0) -> None:
        super().__init__()
        third = 2 * (head_dim // 6)
        self.split = (third, third, head_dim - 2 * third)  # each even
        self.theta = theta
        self._cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _axis(self, n: int, d: int, device: torch.device) -> torch.Tensor:
        inv = 1.0 / (self.theta ** (torch.arange(0, d, 2, device=device, dtype=torch.float32) / d))
        return torch.arange(n, device=device, dtype=torch.float32)[:, None] * inv[None]  # [n, d/2]

    def tables(self, T: int, h: int, w: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """(cos, sin), each [T*h*w, head_dim/2], frame-major like the tokens."""
        key = (T, h, w, str(device))
        if key not in self._cache:
            dt, dh, dw = self.split
            at, ah, aw = self._axis(T, dt, device), self._axis(h, dh, device), self._axis(w, dw, device)
            ang = torch.cat(
                [
                    at[:, None, None].expand(T, h, w, -1),
                    ah[None, :, None].expand(T, h, w, -1),
                    aw[None, None, :].expand(T, h, w, -1),
                ],
                dim=-1,
            ).reshape(T * h * w, -1)
            self._cache[key] = (ang.cos(), ang.sin())
        return self._cache[key]


def apply_rope(x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotate pairs of channels of x [B, heads, L, hd] by the angles of each token position."""
    cos, sin = rope
    x2 = x.float().reshape(*x.shape[:-1], -1, 2)
    a, b = x2[..., 0], x2[..., 1]
    out = torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1)
    return out.flatten(-2).type_as(x)


class Attention(nn.Module):
    """Multi-head self-attention with RoPE on queries and keys."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        """Self-attention over the tokens, with 3D RoPE on queries and keys."""
        B, L, D = x.shape
        q, k, v = self.qkv(x).reshape(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(apply_rope(q, rope), apply_rope(k, rope), v)
        return self.out(y.transpose(1, 2).reshape(B, L, D))


class Mlp(nn.Sequential):
    """Two-layer GELU MLP with `ratio` times wider hidden units."""

    def __init__(self, dim: int, ratio: float) -> None:
        hidden = int(dim * ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))


class BranchBlock(nn.Module):
    """One branch's transformer block: adaLN self-attention + MLP, gated residuals (zero at init)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(dim, mlp_ratio)
        self.ada = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor, rope) -> torch.Tensor:
        """One adaLN-modulated attention + MLP block on a branch's tokens."""
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(F.silu(cond)).chunk(6, dim=-1)
        x = x + g1[:, None] * self.attn(modulate(self.norm1(x), sh1, sc1), rope)
        return x + g2[:, None] * self.mlp(modulate(self.norm2(x), sh2, sc2))


class JointAttention(nn.Module):
    """Cross-modal attention: each branch's queries attend to the keys/values of the *other* branches.

    Per branch: its own query, key/value and output projections and an adaLN gate that
    starts at zero (so adding the layer to adapted branches changes nothing until it
    trains). `keep[b]` ([B] bool) removes a dropped branch's tokens from the others' keys.
    """

    def __init__(self, branches: list[str], dim: int, heads: int) -> None:
        super().__init__()
        self.branches = list(branches)
        self.heads = heads
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.q = nn.ModuleDict({b: nn.Linear(dim, dim) for b in branches})
        self.kv = nn.ModuleDict({b: nn.Linear(dim, 2 * dim) for b in branches})
        self.out = nn.ModuleDict({b: nn.Linear(dim, dim) for b in branches})
        self.ada = nn.ModuleDict({b: nn.Linear(dim, 3 * dim) for b in branches})
        for lin in self.ada.values():
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _split(self, t: torch.Tensor) -> torch.Tensor:
        B, L, D = t.shape
        return t.reshape(B, L, self.heads, D // self.heads).transpose(1, 2)

    def forward(
        self, hs: dict[str, torch.Tensor], cond: torch.Tensor, rope, keep: dict[str, torch.Tensor]
    ) -> dict[str, torch.Tensor]:
        """Each branch's tokens after attending to the other branches' keys and values (dropped branches masked out)."""
        mods = {b: self.ada[b](F.silu(cond)).chunk(3, dim=-1) for b in self.branches}
        normed = {b: modulate(self.norm(hs[b]), mods[b][0], mods[b][1]) for b in self.branches}
        keys, values = {}, {}
        for b in self.branches:
            k, v = self.kv[b](normed[b]).chunk(2, dim=-1)
            keys[b], values[b] = apply_rope(self._split(k), rope), self._split(v)
        out = {}
        for b in self.branches:
            others = [o for o in self.branches if o != b]
            k = torch.cat([keys[o] for o in others], dim=2)
            v = torch.cat([values[o] for o in others], dim=2)
            L = hs[b].shape[1]  # every branch has the same token grid
            valid = torch.cat([keep[o][:, None].expand(-1, L) for o in others], dim=1)  # [B, Lk]
            anyv = valid.any(dim=1)
            # a sample whose other branches are all dropped attends to everything, then its output is zeroed
            mask = (valid | ~anyv[:, None])[:, None, None, :]
            q = apply_rope(self._split(self.q[b](normed[b])), rope)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
            y = self.out[b](y.transpose(1, 2).flatten(2)) * anyv[:, None, None].to(hs[b].dtype)
            out[b] = hs[b] + mods[b][2][:, None] * y
        return out


class FinalLayer(nn.Module):
    """adaLN + linear projection of tokens to pixel patches (zero at init: predicts v = 0)."""

    def __init__(self, dim: int, patch: int, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, patch * patch * channels)
        for lin in (self.ada, self.proj):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Pixel patches [B, L, p*p*C] of the tokens."""
        shift, scale = self.ada(F.silu(cond)).chunk(2, dim=-1)
        return self.proj(modulate(self.norm(x), shift, scale))
