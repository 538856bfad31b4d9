"""`d4d stats`: dataset statistics from per-episode summaries only (no frame or annotation blobs).

Reads the `episodes` table (its `summary` JSON, written at ingest) and the `summaries`
table (annotation summaries, written at annotate time), merges them — moments by sums,
quantiles through the mergeable sketches of :mod:`datasets4d.sketch`, never by averaging —
and reports counts, coverage, depth, flow/motion, captions and state/action statistics,
plus a LeRobot-compatible ``stats.json`` (:func:`lerobot_stats`).
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from typing import Any, Iterable

import numpy as np

from datasets4d.core.dataset import Dataset
from datasets4d.summaries.sketch import QuantileSketch, VectorSketch, _decode_counts
from datasets4d.summaries.summary import WORD, annotation_kind, read_summaries

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QKEYS = tuple(f"q{int(round(q * 100)):02d}" for q in QUANTILES)
GROUP_KEYS = {"source": "source", "embodiment": "embodiment", "robot": "robot_type", "episode": "episode"}
#: An episode whose motion score (percent of the image diagonal per frame) is below this is "static".
STATIC_MOTION = 0.1
EPISODE_COLUMNS = [
    "episode",
    "name",
    "source",
    "embodiment",
    "robot_type",
    "cameras",
    "widths",
    "heights",
    "fps",
    "num_frames",
    "duration_s",
    "has_depth",
    "has_pose",
    "state_dim",
    "action_dim",
    "task",
    "meta",
    "summary",
]


# ----- loading -----------------------------------------------------------------------------


def load_episodes(ds: Dataset) -> list[dict[str, Any]]:
    """Episode rows with `summary` parsed and annotation summaries attached (`annotations`).

    Annotation summaries come from the `summaries` table, else from the ingest-time summary
    (annotations that a source delivered with its frames).
    """
    cols = ds.episodes_table().select(EPISODE_COLUMNS).to_pydict()
    rows = [dict(zip(EPISODE_COLUMNS, values)) for values in zip(*cols.values())]
    table = read_summaries(ds)
    known = ds.annotations()
    for r in rows:
        r["summary"] = _loads(r["summary"])
        r["meta"] = _loads(r["meta"])
        ingest_time = r["summary"].get("annotations") or {}
        anns: dict[str, list[dict]] = {}
        for name in known:
            if (r["episode"], name) in table:
                anns[name] = table[(r["episode"], name)]
            elif name in ingest_time:
                anns[name] = [ingest_time[name]]
        r["annotations"] = anns
    return rows


def _loads(text: str | None) -> dict:
    try:
        return json.loads(text) if text else {}
    except ValueError:
        return {}


# ----- merging -----------------------------------------------------------------------------


def _quantiles(sketch: QuantileSketch) -> dict[str, float | None]:
    if not sketch.n:
        return {k: None for k in QKEYS}
    return dict(zip(QKEYS, (float(v) for v in sketch.quantile(QUANTILES))))


def _histogram(sketch: QuantileSketch, bins: int = 40) -> dict[str, list]:
    counts, edges = sketch.histogram(bins)
    return {"counts": counts.tolist(), "edges": edges.tolist()}


def merge_vectors(parts: Iterable[dict | None], names: list[str] | None = None) -> dict[str, Any] | None:
    """State/action statistics of many episodes: exact moments, sketch-merged quantiles.

    Only episodes whose vector length is the most common one are merged (a mixed dataset
    states how many were left out); std is the population std, as LeRobot computes it.
    """
    parts = [p for p in parts if p and p.get("n")]
    if not parts:
        return None
    dims = Counter(len(p["sum"]) for p in parts)
    dim = dims.most_common(1)[0][0]
    kept = [p for p in parts if len(p["sum"]) == dim]
    n = sum(p["n"] for p in kept)
    total = np.sum([p["sum"] for p in kept], axis=0)
    sumsq = np.sum([p["sumsq"] for p in kept], axis=0)
    mean = total / n
    std = np.sqrt(np.maximum(sumsq / n - mean**2, 0.0))
    out: dict[str, Any] = {
        "dim": dim,
        "count": n,
        "names": names,
        "mean": mean.tolist(),
        "std": std.tolist(),
        "min": np.min([p["min"] for p in kept], axis=0).tolist(),
        "max": np.max([p["max"] for p in kept], axis=0).tolist(),
    }
    sketched = [VectorSketch.from_list(p["sketch"]) for p in kept if p.get("sketch")]
    if len(sketched) == len(kept):
        per_dim = [QuantileSketch.merged(v.dims[d] for v in sketched) for d in range(dim)]
        q = np.stack([s.quantile(QUANTILES) for s in per_dim], axis=1)
        for key, row in zip(QKEYS, q):
            out[key] = row.tolist()
        out["quantile_error_bound"] = [s.bin_width for s in per_dim]
    if len(kept) < len(parts):
        out["excluded_episodes"] = len(parts) - len(kept)
        out["other_dims"] = sorted(d for d in dims if d != dim)
    return out


def merge_pixels(parts: list[dict], value_key: str, unit: str) -> dict[str, Any] | None:
    """Validity, range, mean and quantiles of a pixel quantity (depth m, flow px, scene flow m)."""
    parts = [p for p in parts if p]
    if not parts:
        return None
    pixels = sum(p.get("pixels", 0) for p in parts)
    valid = sum(p.get("valid_pixels", 0) for p in parts)
    sketches = [QuantileSketch.from_dict(p["sketch"]) for p in parts if p.get("sketch")]
    merged = QuantileSketch.merged(sketches)
    if pixels:
        valid_fraction = valid / pixels
    else:  # summaries written before pixel counts were kept: frame-weighted
        frames = sum(p.get("frames", 0) for p in parts) or 1
        valid_fraction = sum(p.get("valid_fraction", 0) * p.get("frames", 0) for p in parts) / frames
    mean_key = f"mean_{unit}"
    means = [(p.get(mean_key), p.get("valid_pixels", 0)) for p in parts if p.get(mean_key) is not None]
    weight = sum(w for _, w in means)
    out: dict[str, Any] = {
        "valid_fraction": valid_fraction,
        f"min_{unit}": merged.min if merged.n else _min_of(parts, f"min_{unit}"),
        f"max_{unit}": merged.max if merged.n else _max_of(parts, f"max_{unit}"),
        mean_key: (sum(m * w for m, w in means) / weight)
        if weight
        else (float(np.mean([m for m, _ in means])) if means else None),
        **{k: v for k, v in _quantiles(merged).items()},
    }
    if merged.n:
        out["quantile_error_bound"] = merged.bin_width
        out["histogram"] = _histogram(merged)
    return out


def _min_of(parts, key):
    vals = [p[key] for p in parts if p.get(key) is not None]
    return min(vals) if vals else None


def _max_of(parts, key):
    vals = [p[key] for p in parts if p.get(key) is not None]
    return max(vals) if vals else None


def diagonal(row: dict) -> float:
    """Mean image diagonal (pixels) of an episode's cameras."""
    return float(np.mean([np.hypot(w, h) for w, h in zip(row["widths"], row["heights"])])) if row["widths"] else 0.0


def episode_motion(parts: list[dict], diag: float | None = None) -> float | None:
    """Motion score of an episode from its flow summaries: 100 · mean |flow| / image diagonal.

    The diagonal is the episode's own (from the episodes table) when given: summaries may
    be computed on spatially thinned frames (flow magnitudes stay in full-size pixels).
    """
    valid = sum(p.get("valid_pixels", 0) for p in parts)
    if valid and all("sum_px" in p for p in parts):
        mean = sum(p["sum_px"] for p in parts) / valid
    else:
        means = [p["mean_px"] for p in parts if p.get("mean_px") is not None]
        if not means:
            return None
        mean = float(np.mean(means))
    diag = diag or max((p.get("diagonal_px") or 0 for p in parts), default=0)
    return 100.0 * mean / diag if diag else None


def merge_captions(parts: list[dict], top: int = 20) -> dict[str, Any] | None:
    """Caption count, length in words (exact quantiles from the length counts) and vocabulary."""
    parts = [p for p in parts if p]
    if not parts:
        return None
    lengths: Counter = Counter()
    words: Counter = Counter()
    for p in parts:
        lengths.update({int(k): v for k, v in (p.get("lengths") or {}).items()})
        words.update(p.get("words") or {})
    return _text_stats(lengths, words, sum(p.get("captions", 0) for p in parts), top)


def _text_stats(lengths: Counter, words: Counter, count: int, top: int = 20) -> dict[str, Any]:
    out: dict[str, Any] = {"count": count, "vocabulary_size": len(words), "top_words": words.most_common(top)}
    if lengths:
        values = np.repeat(np.array(sorted(lengths)), [lengths[k] for k in sorted(lengths)])
        out["length_words"] = {
            "mean": float(values.mean()),
            "min": int(values.min()),
            "max": int(values.max()),
            **dict(zip(QKEYS, (float(v) for v in np.quantile(values, QUANTILES)))),
        }
        out["length_histogram"] = {str(k): lengths[k] for k in sorted(lengths)}
    return out


def task_stats(tasks: Iterable[str | None]) -> dict[str, Any]:
    """Length and vocabulary of the distinct task / instruction texts."""
    distinct = sorted({t for t in tasks if t})
    toks = [WORD.findall(t.lower()) for t in distinct]
    out = _text_stats(Counter(len(t) for t in toks), Counter(w for t in toks for w in t), len(distinct))
    out["samples"] = distinct[:5]
    return out


def merge_rgb(parts: list[dict]) -> dict[str, Any] | None:
    """Per-channel statistics of 8-bit RGB values scaled to [0, 1] (exact on the sampled pixels)."""
    parts = [p for p in parts if p and p.get("counts")]
    if not parts:
        return None
    counts = np.zeros((3, 256), np.int64)
    for p in parts:
        for c in range(3):
            counts[c] += _decode_counts(p["counts"][c])
    return channel_stats(counts, sum(p.get("frames", 0) for p in parts))


def channel_stats(counts: np.ndarray, frames: int) -> dict[str, Any]:
    """min/max/mean/std/quantiles per channel of exact 256-bin histograms (values / 255)."""
    v = np.arange(256, dtype=np.float64)
    n = counts.sum(axis=1)
    out: dict[str, Any] = {"count": frames, "pixels": int(n[0])}
    if not n[0]:
        return out
    mean = (counts * v).sum(axis=1) / n
    var = (counts * v**2).sum(axis=1) / n - mean**2
    cum = np.cumsum(counts, axis=1)
    out.update(
        min=[float(np.flatnonzero(c)[0]) / 255 for c in counts],
        max=[float(np.flatnonzero(c)[-1]) / 255 for c in counts],
        mean=(mean / 255).tolist(),
        std=(np.sqrt(np.maximum(var, 0)) / 255).tolist(),
    )
    for key, q in zip(QKEYS, QUANTILES):
        vals = []
        for c in range(3):
            r = q * (n[c] - 1)
            lo = np.searchsorted(cum[c], np.floor(r), side="right")
            hi = np.searchsorted(cum[c], np.ceil(r), side="right")
            vals.append(float((lo + (r - np.floor(r)) * (hi - lo)) / 255))
        out[key] = vals
    return out


# ----- the statistics ------------------------------------------------------------------------


def compute_stats(ds: Dataset, by: str | None = None, episodes: list[dict] | None = None) -> dict[str, Any]:
    """Statistics of the dataset (and of each group when `by` is source/embodiment/robot/episode)."""
    rows = load_episodes(ds) if episodes is None else episodes
    out: dict[str, Any] = {"dataset": ds.uri, "commit": ds.version, "empty": not rows}
    out.update(_block(rows, ds.annotations(), full=True))
    out["annotations"] = _annotation_versions(ds, rows)
    if by:
        if by not in GROUP_KEYS:
            from datasets4d.errors import D4DError

            raise D4DError(f"--by must be one of {', '.join(GROUP_KEYS)} (got {by!r})")
        key = GROUP_KEYS[by]
        groups: dict[str, list] = defaultdict(list)
        for r in rows:
            groups[str(r[key] if r[key] not in (None, "") else "-")].append(r)
        out["by"] = by
        out["groups"] = {
            g: _block(rs, ds.annotations(), full=by != "episode") for g, rs in sorted(groups.items(), key=_group_order)
        }
    return out


def _group_order(item):
    g = item[0]
    return (0, int(g), "") if g.lstrip("-").isdigit() else (1, 0, g)


def _block(rows: list[dict], annotations: dict[str, dict], full: bool = True) -> dict[str, Any]:
    """Every statistic of a set of episodes."""
    frames = sum(r["num_frames"] for r in rows)
    cam_frames = sum(r["num_frames"] * len(r["cameras"]) for r in rows)
    out: dict[str, Any] = {
        "episodes": len(rows),
        "frames": frames,
        "camera_frames": cam_frames,
        "hours": sum(r["duration_s"] for r in rows) / 3600,
    }
    if full:
        out["sources"] = _count_by(rows, "source")
        out["embodiments"] = _count_by(rows, "embodiment")
        out["robots"] = _count_by(rows, "robot_type")
        res: Counter = Counter()
        for r in rows:
            for w, h in zip(r["widths"], r["heights"]):
                res[f"{w}x{h}"] += r["num_frames"]
        out["resolutions"] = dict(res.most_common())
        out["fps"] = {f"{k:g}": v for k, v in Counter(r["fps"] for r in rows).most_common()}
    out["coverage"] = _coverage(rows, annotations, frames, cam_frames)
    depth = {
        "sensor": merge_pixels([r["summary"].get("depth") for r in rows if r["summary"].get("depth")], "depth", "m")
    }
    flow, sceneflow, captions, masks = {}, {}, {}, {}
    motion = []
    for name, entry in annotations.items():
        kind = entry.get("kind") or annotation_kind(name)
        parts = [p for r in rows for p in r["annotations"].get(name, [])]
        if not parts:
            continue
        if kind == "depth":
            depth[name] = merge_pixels(parts, "depth", "m")
        elif kind == "flow":
            flow[name] = merge_pixels(parts, "flow", "px") or {}
            flow[name]["still_frames"] = sum(p.get("still_frames", 0) for p in parts)
            scores = [
                (r["episode"], episode_motion(r["annotations"][name], diagonal(r)))
                for r in rows
                if r["annotations"].get(name)
            ]
            scores = [(e, s) for e, s in scores if s is not None]
            motion += scores
            if scores:
                s = np.array([v for _, v in scores])
                flow[name]["motion_score"] = {
                    "mean": float(s.mean()),
                    "min": float(s.min()),
                    "max": float(s.max()),
                    "q50": float(np.median(s)),
                    "static_episodes": int((s < STATIC_MOTION).sum()),
                }
        elif kind == "sceneflow":
            sceneflow[name] = merge_pixels(parts, "sceneflow", "m")
        elif kind == "caption":
            captions[name] = merge_captions(parts)
        elif kind == "mask":
            pix = sum(p.get("pixels", 0) for p in parts)
            masks[name] = {"dynamic_fraction": sum(p.get("dynamic_pixels", 0) for p in parts) / pix if pix else None}
    out["depth"] = {k: v for k, v in depth.items() if v}
    out["flow"] = flow
    out["sceneflow"] = sceneflow
    out["masks"] = masks
    out["captions"] = captions
    out["tasks"] = task_stats(r["task"] for r in rows)
    if motion:
        by_ep: dict[int, list[float]] = defaultdict(list)
        for e, s in motion:
            by_ep[e].append(s)
        per_ep = sorted(((e, float(np.mean(v))) for e, v in by_ep.items()), key=lambda x: x[1])
        out["motion"] = {
            "episodes": len(per_ep),
            "static": [e for e, s in per_ep if s < STATIC_MOTION],
            "least": [{"episode": e, "motion_score": s} for e, s in per_ep[:5]],
            "scores": {str(e): s for e, s in per_ep} if len(per_ep) <= 1000 or not full else None,
        }
        if out["motion"]["scores"] is None:
            del out["motion"]["scores"]
    out["state"] = merge_vectors((r["summary"].get("state") for r in rows), _names(rows, "state_names"))
    out["action"] = merge_vectors((r["summary"].get("action") for r in rows), _names(rows, "action_names"))
    return out


def _count_by(rows: list[dict], key: str) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for r in rows:
        g = out.setdefault(str(r[key] or "-"), {"episodes": 0, "frames": 0, "hours": 0.0})
        g["episodes"] += 1
        g["frames"] += r["num_frames"]
        g["hours"] += r["duration_s"] / 3600
    return dict(sorted(out.items(), key=lambda kv: -kv[1]["frames"]))


def _names(rows: list[dict], key: str) -> list[str] | None:
    names = [tuple(r["meta"].get(key) or ()) for r in rows if r["meta"].get(key)]
    return list(Counter(names).most_common(1)[0][0]) if names else None


def _coverage(rows: list[dict], annotations: dict[str, dict], frames: int, cam_frames: int) -> dict[str, Any]:
    """Which frames have depth, pose, state, action, flow, captions, ... (fraction of camera frames)."""

    def frac(n, total):
        return {"frames": n, "fraction": n / total if total else 0.0}

    cov: dict[str, Any] = {
        "depth_sensor": frac(sum(r["num_frames"] * len(r["cameras"]) for r in rows if r["has_depth"]), cam_frames),
        "pose": frac(sum(r["num_frames"] * len(r["cameras"]) for r in rows if r["has_pose"]), cam_frames),
        "state": frac(sum(r["num_frames"] for r in rows if r["state_dim"]), frames),
        "action": frac(sum(r["num_frames"] for r in rows if r["action_dim"]), frames),
        "task": frac(sum(r["num_frames"] for r in rows if r["task"]), frames),
    }
    by_kind: dict[str, set] = defaultdict(set)
    per_ann = {}
    for name, entry in annotations.items():
        kind = entry.get("kind") or annotation_kind(name)
        covered = [r for r in rows if r["annotations"].get(name)]
        n = sum(
            min(sum(p.get("frames", 0) for p in r["annotations"][name]), r["num_frames"] * len(r["cameras"]))
            for r in covered
        )
        per_ann[name] = {"kind": kind, "episodes": len(covered), **frac(n, cam_frames)}
        for r in covered:
            by_kind[kind].add(r["episode"])
    for kind in ("depth", "flow", "sceneflow", "pose", "caption", "mask"):
        eps = by_kind.get(kind, set())
        if kind == "depth":
            eps = eps | {r["episode"] for r in rows if r["has_depth"]}
        if kind == "pose":
            eps = eps | {r["episode"] for r in rows if r["has_pose"]}
        cov[kind] = frac(sum(r["num_frames"] * len(r["cameras"]) for r in rows if r["episode"] in eps), cam_frames)
    cov["annotations"] = per_ann
    return cov


def _annotation_versions(ds: Dataset, rows: list[dict]) -> dict[str, Any]:
    """Each annotation version: kind, plugin and version, table version, failures, summary state."""
    out = {}
    for name, entry in ds.annotations().items():
        prov = entry.get("provenance") or {}
        out[name] = {
            "kind": entry.get("kind"),
            "plugin": prov.get("plugin"),
            "plugin_version": prov.get("version"),
            "model_id": prov.get("model_id"),
            "table_version": entry.get("version"),
            "failed_episodes": len(entry.get("failed") or {}),
            "summarized_episodes": sum(1 for r in rows if r["annotations"].get(name)),
            "time": prov.get("time"),
        }
    return out


# ----- LeRobot-compatible stats.json -----------------------------------------------------------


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


# ----- text output -------------------------------------------------------------------------------


def _fmt(v, digits: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def _vec(v) -> str:
    return "[" + ", ".join(f"{x:.4g}" for x in v) + "]" if v is not None else "-"


def format_stats(st: dict[str, Any]) -> str:
    """Human-readable report of compute_stats' output."""
    lines = [f"{st['dataset']}  (commit {st['commit']})"]
    if st["empty"]:
        lines.append("  the dataset is empty: no episodes")
        return "\n".join(lines)
    lines.append(
        f"  {st['episodes']} episodes, {st['frames']} frames ({st['camera_frames']} camera frames), {st['hours']:.4g} hours"
    )
    for title, key in (("source", "sources"), ("embodiment", "embodiments"), ("robot", "robots")):
        for name, g in st[key].items():
            lines.append(
                f"  {title:<10} {name:<20} {g['episodes']:>7} episodes {g['frames']:>10} frames {g['hours']:>9.4f} h"
            )
    lines.append("  resolutions " + ", ".join(f"{k} ({v} frames)" for k, v in st["resolutions"].items()))
    lines.append("  fps         " + ", ".join(f"{k} ({v} episodes)" for k, v in st["fps"].items()))
    cov = st["coverage"]
    lines.append("  coverage    " + ", ".join(f"{k} {v['fraction']:.0%}" for k, v in cov.items() if k != "annotations"))
    for name, a in st["annotations"].items():
        c = cov["annotations"].get(name, {})
        lines.append(
            f"  annotation  {name:<22} {a['kind'] or '-':<10} {c.get('fraction', 0):>5.0%} of frames, "
            f"{c.get('episodes', 0)} episodes, plugin {a['plugin'] or '-'} {a['plugin_version'] or ''}"
            + (f", {a['failed_episodes']} failed" if a["failed_episodes"] else "")
        )
    for name, d in st["depth"].items():
        lines.append(
            f"  depth       {name:<22} valid {d['valid_fraction']:.1%}, range [{_fmt(d['min_m'])}, {_fmt(d['max_m'])}] m, "
            f"mean {_fmt(d['mean_m'])} m, q01..q99 {_fmt(d['q01'])}/{_fmt(d['q50'])}/{_fmt(d['q99'])} m"
        )
    for name, f in st["flow"].items():
        m = f.get("motion_score") or {}
        lines.append(
            f"  flow        {name:<22} valid {f.get('valid_fraction', 0):.1%}, |flow| mean {_fmt(f.get('mean_px'))} px, "
            f"q50 {_fmt(f.get('q50'))} q90 {_fmt(f.get('q90'))} q99 {_fmt(f.get('q99'))} px; motion score "
            f"mean {_fmt(m.get('mean'))} [{_fmt(m.get('min'))}, {_fmt(m.get('max'))}], {m.get('static_episodes', 0)} static"
        )
    for name, f in st["sceneflow"].items():
        lines.append(
            f"  sceneflow   {name:<22} valid {f['valid_fraction']:.1%}, |f| mean {_fmt(f['mean_m'])} m, q99 {_fmt(f['q99'])} m"
        )
    for name, m in st["masks"].items():
        lines.append(f"  mask        {name:<22} dynamic {_fmt(m['dynamic_fraction'])}")
    if st.get("motion", {}).get("static"):
        lines.append(f"  static episodes (motion < {STATIC_MOTION}): {st['motion']['static'][:20]}")
    for name, c in list(st["captions"].items()) + [("tasks", st["tasks"])]:
        if not c or not c.get("count"):
            continue
        lw = c.get("length_words", {})
        lines.append(
            f"  text        {name:<22} {c['count']} distinct, {_fmt(lw.get('mean'))} words on average "
            f"[{lw.get('min', '-')}, {lw.get('max', '-')}], vocabulary {c['vocabulary_size']}: "
            + " ".join(w for w, _ in c["top_words"][:10])
        )
    for key in ("state", "action"):
        v = st.get(key)
        if not v:
            continue
        lines.append(
            f"  {key:<6} dim {v['dim']}, {v['count']} frames"
            + (f" ({', '.join(v['names'])})" if v.get("names") else "")
        )
        for stat in ("mean", "std", "min", "max", *QKEYS):
            if stat in v:
                lines.append(f"     {stat:<5} {_vec(v[stat])}")
    if st.get("groups"):
        lines.append(f"\n  by {st['by']}:")
        lines.append(
            f"  {'group':<24} {'episodes':>8} {'frames':>10} {'hours':>9} {'depth':>6} {'flow':>6} {'motion':>7}"
        )
        for g, b in st["groups"].items():
            motion = [f["motion_score"]["mean"] for f in b["flow"].values() if f.get("motion_score")]
            lines.append(
                f"  {g[:24]:<24} {b['episodes']:>8} {b['frames']:>10} {b['hours']:>9.4f} "
                f"{b['coverage']['depth']['fraction']:>6.0%} {b['coverage']['flow']['fraction']:>6.0%} "
                f"{_fmt(float(np.mean(motion))) if motion else '-':>7}"
            )
    return "\n".join(lines)


def write_lerobot_stats(ds: Dataset, path: str, episodes: list[dict] | None = None) -> dict:
    """Write the LeRobot-compatible stats.json to `path`; returns it."""
    from pathlib import Path

    stats = lerobot_stats(ds, episodes)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(stats, indent=1))
    return stats


__all__ = [
    "QUANTILES",
    "compute_stats",
    "format_stats",
    "lerobot_stats",
    "load_episodes",
    "merge_vectors",
    "write_lerobot_stats",
]
