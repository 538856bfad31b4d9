"""Nearest-timestamp synchronisation of several streams against a reference stream."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

import numpy as np


def nearest_indices(reference: np.ndarray, times: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """For each reference time, the index of the nearest time in `times` (sorted) and |dt|.

    The index is -1 where nothing lies within `tolerance`.
    """
    reference = np.asarray(reference, np.float64)
    times = np.asarray(times, np.float64)
    if times.size == 0:
        return np.full(reference.shape, -1, np.int64), np.full(reference.shape, np.inf)
    right = np.clip(np.searchsorted(times, reference), 0, times.size - 1)
    left = np.clip(right - 1, 0, times.size - 1)
    pick = np.where(np.abs(times[left] - reference) <= np.abs(times[right] - reference), left, right)
    dt = np.abs(times[pick] - reference)
    return np.where(dt <= tolerance, pick, -1), dt


@dataclass
class SyncPlan:
    """Which message of each stream goes with each kept reference frame, and what was lost."""

    reference: str
    tolerance_s: float
    keep: np.ndarray  # indices of kept reference messages
    match: dict[str, np.ndarray]  # stream -> message index per kept frame
    report: dict[str, Any]


def synchronise(
    reference: str, streams: dict[str, np.ndarray], tolerance_s: float, extra_drops: dict[str, np.ndarray] | None = None
) -> SyncPlan:
    """Nearest-timestamp sync of every stream against `reference` (times in seconds, sorted).

    A reference frame is kept only when every stream has a message within the tolerance
    (and no `extra_drops` mask drops it); the report counts the frames dropped per stream
    and the messages of each stream that no kept frame used.
    """
    ref_t = np.asarray(streams[reference], np.float64)
    ok = np.ones(ref_t.size, bool)
    picks: dict[str, np.ndarray] = {}
    dropped_by: dict[str, int] = {}
    max_offset: dict[str, float] = {}
    for name, times in streams.items():
        if name == reference:
            continue
        idx, dt = nearest_indices(ref_t, times, tolerance_s)
        picks[name] = idx
        dropped_by[name] = int((idx < 0).sum())
        ok &= idx >= 0
        good = dt[idx >= 0]
        max_offset[name] = round(float(good.max()), 6) if good.size else None
    for name, mask in (extra_drops or {}).items():
        dropped_by[name] = int((~mask).sum())
        ok &= mask
    keep = np.flatnonzero(ok)
    match = {name: idx[keep] for name, idx in picks.items()}
    unused = {name: int(len(streams[name]) - np.unique(m).size) for name, m in match.items()}
    report = {
        "reference": reference,
        "tolerance_s": tolerance_s,
        "messages": {name: int(len(t)) for name, t in streams.items()},
        "frames": int(keep.size),
        "dropped_frames": int(ref_t.size - keep.size),
        "unmatched_by_stream": dropped_by,
        "unused_messages": unused,
        "max_offset_s": max_offset,
    }
    return SyncPlan(reference, tolerance_s, keep, match, report)


def default_tolerance(reference_times_s: Iterable[float]) -> float:
    """Half the median period of the reference stream: every frame has at most one nearest partner."""
    t = np.asarray(list(reference_times_s), np.float64)
    if t.size < 2:
        return 0.05
    return float(np.median(np.diff(t))) / 2


def format_sync_report(report: dict[str, Any]) -> str:
    """One line: frames kept, dropped per stream, unused messages."""
    dropped = ", ".join(f"{k} {v}" for k, v in report["unmatched_by_stream"].items() if v) or "none"
    unused = ", ".join(f"{k} {v}" for k, v in report["unused_messages"].items() if v) or "none"
    return (
        f"sync on {report['reference']} (tolerance {report['tolerance_s'] * 1000:.1f} ms): "
        f"{report['frames']} frames kept, "
        f"{report['dropped_frames']} dropped (unmatched: {dropped}); unused messages: {unused}"
    )
