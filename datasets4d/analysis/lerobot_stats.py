"""A LeRobot-compatible ``stats.json`` (lerobot 0.4.4 conventions), computed from the summaries only."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.analysis.merge import QKEYS, QUANTILES, merge_rgb, merge_vectors
from datasets4d.analysis.stats import load_episodes
from datasets4d.core.dataset import Dataset


def lerobot_stats(
    ds: Dataset, episodes: list[dict] | None = None, camera_keys: dict[str, str] | None = None
) -> dict[str, dict[str, list]]:
    """Statistics in LeRobot's meta/stats.json layout (lerobot 0.4.4 compute_stats conventions).

    Per feature: min, max, mean, std, count and q01, q10, q50, q90, q99, each a list
    shaped like the feature (vectors: [D]; scalars: [1]; images: [3][1][1] in [0, 1]);
    count is [n]. Computed from summaries only: state/action through the sketches, image
    channels from exact histograms of the ingest-time subsample, index features from the
    episode lengths (frames numbered in episode order; timestamps as frame_index / fps).
    """
    rows = load_episodes(ds) if episodes is None else episodes
    out: dict[str, dict[str, list]] = {}
    for key, feature in (("state", "observation.state"), ("action", "action")):
        st = merge_vectors(r["summary"].get(key) for r in rows)
        if st:
            out[feature] = _lerobot_feature(st, st["count"])
    cams = sorted({c for r in rows for c in r["cameras"]})
    for cam in cams:
        rgb = merge_rgb([r["summary"].get("rgb", {}).get(cam) for r in rows])
        if rgb and "mean" in rgb:
            key = (camera_keys or {}).get(cam, f"observation.images.{cam}")
            out[key] = {k: [[[x]] for x in rgb[k]] for k in ("min", "max", "mean", "std", *QKEYS)}
            out[key]["count"] = [rgb["count"]]
    if rows:
        lengths = np.array([r["num_frames"] for r in rows])
        frame_index = np.concatenate([np.arange(n) for n in lengths])
        tasks = {t: i for i, t in enumerate(dict.fromkeys(r["task"] or "" for r in rows))}
        fps = np.repeat([r["fps"] for r in rows], lengths)
        series = {
            "timestamp": frame_index / fps,
            "frame_index": frame_index,
            "episode_index": np.repeat(np.arange(len(rows)), lengths),
            "index": np.arange(len(frame_index)),
            "task_index": np.repeat([tasks[r["task"] or ""] for r in rows], lengths),
        }
        for name, v in series.items():
            q = np.quantile(v, QUANTILES)
            out[name] = {
                "min": [v.min().item()],
                "max": [v.max().item()],
                "mean": [float(v.mean())],
                "std": [float(v.std())],
                "count": [len(v)],
                **{k: [float(x)] for k, x in zip(QKEYS, q)},
            }
    return out


def _lerobot_feature(st: dict[str, Any], count: int) -> dict[str, list]:
    feat = {k: list(st[k]) for k in ("min", "max", "mean", "std")}
    feat["count"] = [int(count)]
    for k in QKEYS:
        feat[k] = list(st[k]) if k in st else list(st["mean"])  # as LeRobot does when it has no quantiles
    return feat


def write_lerobot_stats(ds: Dataset, path: str, episodes: list[dict] | None = None) -> dict:
    """Write the LeRobot-compatible stats.json to `path`; returns it."""
    stats = lerobot_stats(ds, episodes)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(stats, indent=1))
    return stats
