"""The tf tree: transforms between frames over time, from tf, tf_static and pose topics.

A camera pose is world <- camera through the chain of transforms.
"""

from __future__ import annotations

import bisect

import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.ros.records import TransformRecord
from datasets4d.util.geometry import matrix_to_quat, quat_to_matrix


def interpolate_transform(Ta: np.ndarray, Tb: np.ndarray, alpha: float) -> np.ndarray:
    """Linear interpolation of translation and slerp of rotation, as tf2 does between samples."""
    if alpha <= 0:
        return Ta
    if alpha >= 1:
        return Tb
    qa, qb = matrix_to_quat(Ta[:3, :3]), matrix_to_quat(Tb[:3, :3])
    dot = float(np.dot(qa, qb))
    if dot < 0:
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + alpha * (qb - qa)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - alpha) * theta) * qa + np.sin(alpha * theta) * qb) / np.sin(theta)
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(*q)
    T[:3, 3] = (1 - alpha) * Ta[:3, 3] + alpha * Tb[:3, 3]
    return T


class TfTree:
    """Transforms between frames over time, from tf, tf_static and pose topics.

    Each frame has one parent; a dynamic edge keeps its time-sorted samples and is
    interpolated between them (held at its ends for up to `max_extrapolation_ns`),
    a static edge holds for all time.
    """

    def __init__(self, max_extrapolation_ns: int = 0) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}
        self.samples: dict[str, tuple[list[int], list[np.ndarray]]] = {}
        self.sources: dict[str, str] = {}
        self.max_extrapolation_ns = max_extrapolation_ns

    def add(self, rec: TransformRecord, static: bool = False, source: str = "/tf") -> None:
        """Add one parent <- child sample; a frame given two different parents is an error."""
        old = self.parent.get(rec.child)
        if old is not None and old != rec.parent:
            raise SourceError(
                f"tf: frame {rec.child!r} has two parents: {old!r} (from {self.sources[rec.child]}) "
                f"and {rec.parent!r} (from {source})"
            )
        self.parent[rec.child] = rec.parent
        self.sources.setdefault(rec.child, source)
        if static:
            self.static[rec.child] = rec.T
            return
        times, mats = self.samples.setdefault(rec.child, ([], []))
        if times and rec.stamp_ns < times[-1]:
            i = bisect.bisect_right(times, rec.stamp_ns)
            times.insert(i, rec.stamp_ns)
            mats.insert(i, rec.T)
        else:
            times.append(rec.stamp_ns)
            mats.append(rec.T)

    @property
    def frames(self) -> set[str]:
        """Every frame named in the tree, as a child or a parent."""
        return set(self.parent) | set(self.parent.values())

    def chain(self, frame: str) -> list[str]:
        """The frame and its ancestors up to the root."""
        out = [frame]
        while out[-1] in self.parent:
            out.append(self.parent[out[-1]])
            if len(out) > 1000:
                raise SourceError(f"tf: cycle through frame {frame!r}")
        return out

    def root(self, frame: str) -> str:
        """The root of a frame's tree."""
        return self.chain(frame)[-1]

    def edge(self, child: str, t_ns: int) -> np.ndarray | None:
        """Parent <- child at time t, or None when t is outside the samples (beyond the extrapolation)."""
        if child in self.static:
            return self.static[child]
        times, mats = self.samples[child]
        i = bisect.bisect_left(times, t_ns)
        if i < len(times) and times[i] == t_ns:
            return mats[i]
        if i == 0:
            return mats[0] if times[0] - t_ns <= self.max_extrapolation_ns else None
        if i == len(times):
            return mats[-1] if t_ns - times[-1] <= self.max_extrapolation_ns else None
        alpha = (t_ns - times[i - 1]) / (times[i] - times[i - 1])
        return interpolate_transform(mats[i - 1], mats[i], alpha)

    def to_ancestor(self, frame: str, ancestor: str, t_ns: int) -> np.ndarray | None:
        """Ancestor <- frame at time t, or None when an edge of the chain has no sample near t."""
        T = np.eye(4)
        for child in self.chain(frame):
            if child == ancestor:
                return T
            E = self.edge(child, t_ns)
            if E is None:
                return None
            T = E @ T
        return None

    def lookup(self, target: str, source: str, t_ns: int) -> np.ndarray | None:
        """Target <- source at t (maps points in `source` coordinates into `target`), or None."""
        a, b = self.chain(source), self.chain(target)
        common = next((f for f in a if f in set(b)), None)
        if common is None:
            return None
        T_common_source = self.to_ancestor(source, common, t_ns)
        T_common_target = self.to_ancestor(target, common, t_ns)
        if T_common_source is None or T_common_target is None:
            return None
        return np.linalg.inv(T_common_target) @ T_common_source

    def connected(self, a: str, b: str) -> bool:
        """Whether two frames share a root."""
        return self.root(a) == self.root(b)

    def sample_times(self, target: str, source: str) -> list[int]:
        """The times of the dynamic samples along the chain between two frames (merged)."""
        out: set[int] = set()
        for f in set(self.chain(source)) ^ set(self.chain(target)):
            if f in self.samples:
                out.update(self.samples[f][0])
        return sorted(out)
