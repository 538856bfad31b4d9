"""Summaries of vector streams (robot state, action): mergeable moments and per-dimension quantile sketches."""

from __future__ import annotations

from typing import Any

import numpy as np

from datasets4d.summaries.sketch import VectorSketch


class VectorMoments:
    """Mergeable count / sum / sum of squares / min / max of a vector stream."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | None = None
        self.sumsq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, v: np.ndarray) -> None:
        """Fold in one vector."""
        v = np.asarray(v, np.float64).ravel()
        if self.sum is None or self.sum.shape != v.shape:
            self.n, self.sum, self.sumsq, self.min, self.max = 0, np.zeros_like(v), np.zeros_like(v), v.copy(), v.copy()
        self.n += 1
        self.sum += v
        self.sumsq += v * v
        np.minimum(self.min, v, out=self.min)
        np.maximum(self.max, v, out=self.max)

    def to_dict(self) -> dict[str, Any] | None:
        """JSON-able moments (count, sums, sums of squares, min, max); None before any vector."""
        if not self.n:
            return None
        return {
            "n": self.n,
            "sum": self.sum.tolist(),
            "sumsq": self.sumsq.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
        }


class VectorSummary:
    """Moments plus per-dimension quantile sketches of a state or action stream."""

    def __init__(self) -> None:
        self.moments = VectorMoments()
        self.sketch = VectorSketch()

    def add(self, v) -> None:
        """Fold in one vector."""
        self.moments.add(v)
        self.sketch.add(v)

    def to_dict(self) -> dict[str, Any] | None:
        """JSON-able moments plus the packed per-dimension sketch; None before any vector."""
        out = self.moments.to_dict()
        if out is not None:
            out["sketch"] = self.sketch.to_list()
        return out
