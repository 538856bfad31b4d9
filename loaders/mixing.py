"""Weighted mixing of groups (by embodiment, source, ...) and the epoch order built on it.

An epoch is a sequence of M positions. Group g gets exactly round(w_g * M) of them
(largest-remainder rounding), so the requested ratios hold over every epoch; its clips
are drawn without replacement from a fresh permutation, cycling through further
permutations when the group is oversampled. Positions are scattered over the epoch
by one more keyed permutation, so every part of the epoch has about the same mix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from loaders.errors import LoaderError
from loaders.sampling import ClipIndex
from loaders.shuffle import derive_key, permute


def allocate(weights: Sequence[float], epoch_size: int) -> np.ndarray:
    """Integer counts summing to epoch_size, proportional to weights (largest remainder)."""
    w = np.asarray(weights, np.float64)
    exact = w / w.sum() * epoch_size
    counts = np.floor(exact).astype(np.int64)
    short = epoch_size - int(counts.sum())
    counts[np.argsort(-(exact - counts), kind="stable")[:short]] += 1
    return counts


def group_segments(
    index: ClipIndex, episode_groups: Mapping[int, str], weights: Mapping[str, float]
) -> list[tuple[str, np.ndarray]]:
    """Segments of the index per weighted group (episodes of groups without a weight are left out)."""
    bad = {g: w for g, w in weights.items() if not (w >= 0)}
    if bad or not any(w > 0 for w in weights.values()):
        raise LoaderError(f"mixing weights must be >= 0 and not all 0, got {dict(weights)}")
    labels = np.array([episode_groups.get(int(e), "") for e in index.episode], dtype=object)
    out = []
    for name, w in weights.items():
        segs = np.flatnonzero((labels == name) & (index.count > 0))
        if w > 0 and len(segs) == 0:
            present = sorted(set(episode_groups.values()))
            raise LoaderError(f"mixing group {name!r} has no clips (groups present: {', '.join(present)})")
        if w > 0:
            out.append((name, segs))
    return out


@dataclass
class EpochOrder:
    """Position in an epoch -> (segment, anchor) of a clip, for every epoch, deterministically."""

    index: ClipIndex
    groups: list[tuple[str, np.ndarray]]  # group name, global segment numbers
    weights: list[float]
    seed: int
    shuffle: bool
    epoch_size: int | None = None

    def __post_init__(self) -> None:
        self._sub = [self.index.select(segs) for _, segs in self.groups]
        self.sizes = np.array([len(s) for s in self._sub], np.int64)
        self.length = int(self.epoch_size if self.epoch_size is not None else self.sizes.sum())
        self.counts = allocate(self.weights, self.length) if len(self.groups) > 1 else np.array([self.length])
        self._cum = np.concatenate([[0], np.cumsum(self.counts)])

    @property
    def group_names(self) -> list[str]:
        """The mixing groups' names, in order."""
        return [g for g, _ in self.groups]

    def __len__(self) -> int:
        return self.length

    def locate(self, positions: np.ndarray, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(group, global segment, anchor) of each position of `epoch`."""
        pos = np.asarray(positions, np.int64)
        q = permute(pos, self.length, derive_key(self.seed, epoch, 1)) if self.shuffle else pos
        group = np.searchsorted(self._cum, q, side="right") - 1
        seg = np.empty_like(q)
        anchor = np.empty_like(q)
        for g in np.unique(group):
            sel = group == g
            j = q[sel] - self._cum[g]
            size = int(self.sizes[g])
            cycle, local = np.divmod(j, size)
            if self.shuffle:
                for c in np.unique(cycle):
                    m = cycle == c
                    local[m] = permute(local[m], size, derive_key(self.seed, epoch, 2, int(g), int(c)))
            s, a = self._sub[g].locate(local)
            seg[sel] = self.groups[g][1][s]
            anchor[sel] = a
        return group, seg, anchor
