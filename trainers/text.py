"""Caption embedding that needs no downloads: hashed words and character trigrams into a learned bag.

Each caption becomes a bag of integer ids: every lower-cased word and every character
trigram of it (with boundary marks, so "cube" and "cubes" share most ids), hashed with
CRC32 (stable across processes, unlike Python's salted `hash`) into `buckets` rows of an
EmbeddingBag. An empty caption maps to id 0, which no token uses.
"""

from __future__ import annotations

import re
import zlib

import torch
from torch import nn

_WORD = re.compile(r"[a-z0-9]+")


def caption_ids(text: str, buckets: int) -> list[int]:
    """Hashed token ids (1..buckets-1) of a caption; [0] when it has no words."""
    ids = []
    for word in _WORD.findall(text.lower()):
        ids.append(1 + zlib.crc32(b"w:" + word.encode()) % (buckets - 1))
        marked = f"<{word}>"
        for i in range(len(marked) - 2):
            ids.append(1 + zlib.crc32(b"c:" + marked[i : i + 3].encode()) % (buckets - 1))
    return ids or [0]


class HashedTextEmbedding(nn.Module):
    """list[str] -> [B, dim]: mean of the learned vectors of the caption's hashed tokens, then a projection."""

    def __init__(self, dim: int, buckets: int = 4096) -> None:
        super().__init__()
        if buckets < 2:
            raise ValueError("text buckets must be >= 2")
        self.buckets = buckets
        self.bag = nn.EmbeddingBag(buckets, dim, mode="mean")
        nn.init.normal_(self.bag.weight, std=0.02)
        self.proj = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim))

    def forward(self, captions: list[str]) -> torch.Tensor:
        """Embeddings [B, D] of the captions."""
        device = self.bag.weight.device
        ids = [caption_ids(c or "", self.buckets) for c in captions]
        flat = torch.tensor([i for row in ids for i in row], dtype=torch.long, device=device)
        offsets = torch.tensor([0] + [len(r) for r in ids[:-1]], dtype=torch.long, device=device).cumsum(0)
        return self.proj(self.bag(flat, offsets))
