"""Stats benchmark: `d4d stats` on a 1 M-frame dataset from per-episode summaries, side by side.

How the 1 M-frame dataset is built cheaply (once, cached in --work): 2,000 episodes of 500
frames from three sources (robot, human, sim; 7-D state/action random walks, two of the
three sources with depth, all with a flow annotation). Instead of rendering and encoding
a million images, the benchmark writes the tables directly and commits them with the
library's own `commit_tables`:

* `frames`: 1 M rows of real metadata (ids, timestamps, size, intrinsics, state, action)
  whose rgb/depth blobs are one tiny valid 8x8 JPEG / depth PNG shared by every row;
* `annotations/flow.gt`: 1 M key rows with one tiny flow PNG;
* `episodes`: one row per episode whose `summary` is produced by the real summary
  classes (datasets4d.summaries) fed the episode's 500 state/action vectors and a few
  realistic 120x160 depth, RGB and flow maps, so summaries have the size and structure
  ingest writes (1024-bin sketches per dimension, RGB histograms, depth/flow sketches).

Measured: wall time of the real CLI `d4d stats DS --json` in a fresh process (imports
included; target <= 2 s), in-process `compute_stats` and `lerobot_stats`, and for
comparison the same state/action statistics computed from the frames table's metadata
(a full column scan) and the extrapolated cost of decoding every frame blob. It then
hides `frames.lance` and the annotation tables and runs `d4d stats` again: it still
answers, so it never reads them. Quantiles are checked against numpy on the scanned data.

Usage: python benchmarks/stats_bench.py [--episodes 2000] [--frames 500] [--work DIR] [--rebuild]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
from lance.fragment import write_fragments

import datasets4d as d4d
from datasets4d.analysis.lerobot_stats import lerobot_stats
from datasets4d.analysis.merge import QKEYS, QUANTILES
from datasets4d.analysis.stats import compute_stats
from datasets4d.codecs import from_spec
from datasets4d.core.commit import commit_tables
from datasets4d.format.card import annotation_table_schema, now_iso
from datasets4d.format.schema import EPISODES_SCHEMA, FRAMES_SCHEMA
from datasets4d.summaries.annotation import AnnotationSummary
from datasets4d.summaries.episode import EpisodeSummary
from datasets4d.summaries.kinds import ChannelHistogram

SOURCES = [
    ("rosbag", "robot", "franka", True),
    ("video", "human", "", False),
    ("synthetic", "sim", "tabletop-gripper", True),
]
DIM = 7
W, H = 160, 120


def episode_summary(rng: np.random.Generator, n: int, has_depth: bool, state: np.ndarray, action: np.ndarray) -> dict:
    """A summary as ingest writes it: all vectors, plus a few realistic pixel maps."""
    s = EpisodeSummary()
    s.frames = n
    for vec, acc in ((state, s.state), (action, s.action)):
        acc.moments.n = n
        acc.moments.sum, acc.moments.sumsq = vec.sum(0), (vec * vec).sum(0)
        acc.moments.min, acc.moments.max = vec.min(0), vec.max(0)
        acc.sketch.add_rows(vec)
    flow = AnnotationSummary("flow")
    yy, xx = np.mgrid[0:H, 0:W]
    for _ in range(6):
        if has_depth:
            depth = (0.4 + 2.5 * yy / H + rng.normal(0, 0.05, (H, W))).astype(np.float32)
            depth[rng.random((H, W)) < 0.05] = 0
            s.depth.add(depth)
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        s.rgb.setdefault("cam0", ChannelHistogram()).add(img)
        speed = rng.gamma(2.0, 1.0)
        f = np.stack([np.full((H, W), speed) + rng.normal(0, 0.3, (H, W)), rng.normal(0, 0.3, (H, W))], -1).astype(
            np.float32
        )
        flow.add({"flow": f})
    out = s.to_dict()
    out["annotations"] = {"flow.gt": {**flow.to_dict(), "frames": n}}  # the pixel maps stand for all n frames
    if has_depth:
        out["depth"]["frames"] = n
    return out


def build(path: Path, episodes: int, frames: int, seed: int = 0) -> None:
    """Write the benchmark dataset (see the module docstring) with one atomic commit."""
    t0 = time.time()
    ds = d4d.create_dataset(str(path), columns={"rgb": {"codec": "jpeg", "quality": 90}})
    rgb_blob = from_spec({"codec": "jpeg", "quality": 90}).encode(np.full((8, 8, 3), 128, np.uint8))
    depth_blob = from_spec({"codec": "depth16"}).encode(np.ones((8, 8), np.float32))
    flow_blob = from_spec({"codec": "flow16"}).encode(np.zeros((8, 8, 2), np.float32))
    rng = np.random.default_rng(seed)
    k = [100.0, 0, 79.5, 0, 100.0, 59.5, 0, 0, 1]
    flow_entry = {
        "kind": "flow",
        "scope": "frame",
        "columns": {"flow": {"codec": "flow16"}},
        "provenance": {"plugin": "bench", "version": "1", "time": now_iso()},
    }
    frag_frames, frag_flow, rows = [], [], []
    batch: dict[str, list] = {c: [] for c in FRAMES_SCHEMA.names}
    keys: dict[str, list] = {"episode": [], "camera": [], "frame": [], "flow": []}

    def flush():
        nonlocal batch, keys
        if batch["episode"]:
            frag_frames.extend(
                write_fragments(pa.table(batch, schema=FRAMES_SCHEMA), ds.table_uri("frames"), schema=FRAMES_SCHEMA)
            )
            schema = annotation_table_schema(flow_entry)
            frag_flow.extend(write_fragments(pa.table(keys, schema=schema), ds.table_uri("flow.gt"), schema=schema))
        batch = {c: [] for c in FRAMES_SCHEMA.names}
        keys = {"episode": [], "camera": [], "frame": [], "flow": []}

    for e in range(episodes):
        source, embodiment, robot, has_depth = SOURCES[e % len(SOURCES)]
        state = np.cumsum(rng.normal(0, 0.02, (frames, DIM)), 0).astype(np.float32) + rng.normal(0, 1, DIM).astype(
            np.float32
        )
        action = np.diff(np.vstack([state, state[-1:]]), axis=0).astype(np.float32)
        rows.append(
            {
                "episode": e,
                "name": f"bench-{e}",
                "source": source,
                "source_uri": f"bench://{e}",
                "source_checksum": f"bench-{seed}-{e}",
                "embodiment": embodiment,
                "robot_type": robot,
                "cameras": ["cam0"],
                "widths": [W],
                "heights": [H],
                "fps": 30.0,
                "num_frames": frames,
                "row_offset": e * frames,
                "duration_s": frames / 30.0,
                "has_depth": has_depth,
                "has_pose": False,
                "state_dim": DIM,
                "action_dim": DIM,
                "task": f"pick the {['red', 'green', 'blue', 'yellow'][e % 4]} block and place it",
                "meta": json.dumps({"state_names": [f"joint{i}" for i in range(DIM)]}),
                "summary": json.dumps(episode_summary(rng, frames, has_depth, state, action)),
                "ingested_at": now_iso(),
            }
        )
        batch["episode"] += [e] * frames
        batch["camera"] += ["cam0"] * frames
        batch["frame"] += list(range(frames))
        batch["timestamp"] += (np.arange(frames) / 30.0).tolist()
        batch["width"] += [W] * frames
        batch["height"] += [H] * frames
        batch["rgb"] += [rgb_blob] * frames
        batch["depth"] += [depth_blob if has_depth else None] * frames
        batch["intrinsics"] += [k] * frames
        batch["pose"] += [None] * frames
        batch["state"] += state.tolist()
        batch["action"] += action.tolist()
        keys["episode"] += [e] * frames
        keys["camera"] += ["cam0"] * frames
        keys["frame"] += list(range(frames))
        keys["flow"] += [flow_blob] * frames
        if len(batch["episode"]) >= 100_000:
            flush()
        if e % 200 == 0:
            print(f"  building: {e}/{episodes} episodes, {time.time() - t0:.0f} s", flush=True)
    flush()
    frag_eps = write_fragments(
        pa.Table.from_pylist(rows, schema=EPISODES_SCHEMA), ds.table_uri("episodes"), schema=EPISODES_SCHEMA
    )
    ann_schema = annotation_table_schema(flow_entry)

    def update(card, versions):
        card["tables"]["frames"], card["tables"]["episodes"] = versions["frames"], versions["episodes"]
        card["annotations"]["flow.gt"] = {**flow_entry, "version": versions["flow.gt"]}

    commit_tables(
        ds.uri,
        {
            "frames": (FRAMES_SCHEMA, frag_frames),
            "episodes": (EPISODES_SCHEMA, frag_eps),
            "flow.gt": (ann_schema, frag_flow),
        },
        update,
        "bench",
    )
    (path / "bench.json").write_text(json.dumps({"episodes": episodes, "frames": frames, "seed": seed, "layout": 2}))
    print(f"  built {episodes * frames:,} frames in {time.time() - t0:.1f} s")


def cli_stats(path: Path, runs: int = 3) -> tuple[float, float]:
    """Best wall time and the CPU time (user + sys) of that run of `d4d stats DS --json` in a fresh process.

    CPU time is what the run costs an idle machine; wall time also counts waiting for
    cores that other jobs hold (this 2-core machine is shared).
    """
    import resource

    best = (float("inf"), float("inf"))
    for _ in range(runs):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "datasets4d.cli", "stats", str(path), "--json"], capture_output=True, text=True
        )
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        if r.returncode != 0:
            raise SystemExit(f"d4d stats failed: {r.stderr}")
        best = min(best, (wall, cpu))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--work", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "d4d-stats-bench"))
    ap.add_argument("--rebuild", action="store_true")
    args = ap.parse_args()
    path = Path(args.work) / f"ds-{args.episodes}x{args.frames}"
    wanted = {"episodes": args.episodes, "frames": args.frames, "seed": 0, "layout": 2}
    if args.rebuild or not (path / "bench.json").exists() or json.loads((path / "bench.json").read_text()) != wanted:
        shutil.rmtree(path, ignore_errors=True)
        print(f"building {args.episodes * args.frames:,}-frame dataset in {path}")
        build(path, args.episodes, args.frames)
    ds = d4d.open_dataset(str(path))
    total = ds.num_frames
    summary_bytes = sum(len(s or "") for s in ds.episodes_table()["summary"].to_pylist())
    print(
        f"\ndataset: {len(ds.episode_ids()):,} episodes, {total:,} frames; summaries {summary_bytes / 1e6:.1f} MB "
        f"({summary_bytes / len(ds.episode_ids()) / 1e3:.1f} kB per episode)"
    )

    t_cli, cpu_cli = cli_stats(path)
    t = time.perf_counter()
    st = compute_stats(d4d.open_dataset(str(path)))
    t_stats = time.perf_counter() - t
    t = time.perf_counter()
    lerobot_stats(d4d.open_dataset(str(path)))
    t_lerobot = time.perf_counter() - t

    # baseline 1: the same state/action statistics from a scan of the frames table's metadata
    t = time.perf_counter()
    meta = d4d.open_dataset(str(path)).frames.to_table(columns=["state", "action"])
    state = np.asarray(meta["state"].combine_chunks().flatten()).reshape(-1, DIM).astype(np.float64)
    action = np.asarray(meta["action"].combine_chunks().flatten()).reshape(-1, DIM).astype(np.float64)
    truth = {
        k: (v.mean(0), v.std(0), np.quantile(v, QUANTILES, axis=0)) for k, v in (("state", state), ("action", action))
    }
    t_scan = time.perf_counter() - t
    # baseline 2: decoding every frame blob, extrapolated from 2,000 real 640x480 JPEG decodes
    frame = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8))[1].tobytes()
    t = time.perf_counter()
    for _ in range(2000):
        cv2.imdecode(np.frombuffer(frame, np.uint8), cv2.IMREAD_COLOR)
    t_blobs = (time.perf_counter() - t) / 2000 * total

    err = 0.0
    within = True
    for key, (mean, std, q) in truth.items():
        got = st[key]
        bound = np.array(got["quantile_error_bound"])
        for i, name in enumerate(QKEYS):
            diff = np.abs(np.array(got[name]) - q[i])
            err = max(err, float(diff.max()))
            within &= bool(np.all(diff <= bound + 1e-9))
        np.testing.assert_allclose(got["mean"], mean, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(got["std"], std, rtol=1e-4, atol=1e-9)

    # proof that stats reads no frame or annotation table: hide them and run it again
    hidden = []
    for p in [path / "frames.lance", *sorted((path / "annotations").glob("*.lance"))]:
        p.rename(p.with_name(p.name + ".hidden"))
        hidden.append(p)
    try:
        t_hidden, _ = cli_stats(path, runs=1)
    finally:
        for p in hidden:
            p.with_name(p.name + ".hidden").rename(p)

    print(f"\n{'what':<58} {'seconds':>9} {'vs d4d stats':>13}")
    rows = [
        ("d4d stats DS --json (fresh process, best of 3), wall", t_cli),
        ("  the same run's CPU time (user + sys)", cpu_cli),
        ("  compute_stats in-process (summaries + sketches)", t_stats),
        ("  lerobot_stats in-process (stats.json)", t_lerobot),
        ("  d4d stats with frames + annotation tables hidden", t_hidden),
        ("baseline: scan frames metadata, numpy stats + quantiles", t_scan),
        ("baseline: decode every frame blob (extrapolated, 640x480 JPEG)", t_blobs),
    ]
    for name, v in rows:
        print(f"{name:<58} {v:>9.3f} {v / t_cli:>12.2f}x")
    print(
        f"\nstate/action quantiles vs numpy on all {total:,} frames: max |error| {err:.2e}, within the sketch's bound: {within}"
    )
    print(f"machine load average during the run: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(
        f"target: d4d stats on {total:,} frames <= 2 s: wall {t_cli:.2f} s ({'met' if t_cli <= 2.0 else 'missed'}), "
        f"CPU {cpu_cli:.2f} s ({'met' if cpu_cli <= 2.0 else 'missed'} on an idle machine)"
    )


if __name__ == "__main__":
    main()
