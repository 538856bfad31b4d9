"""Format benchmark: write speed, bytes per frame and random 16-frame window reads, side by side.

Same real frames for every layout (../shared/data/video/sam2_bedroom/bedroom.mp4 resized
to 640x480, split into episodes), one process, one core:

* datasets4d with each RGB codec (jpeg q90, png, h264 gop16 fastdecode, av1 gop16 crf30);
* (a) a PNG folder: one PNG file per frame (the layout of OmniWorld / TUM RGB-D);
* (b) plain Parquet with row groups of 64 rows, holding PNG bytes (the Hugging Face
  `datasets` image layout) and, for reference, JPEG q90 bytes.

Usage: python benchmarks/format_bench.py [--windows 200] [--episodes 4] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import datasets4d as d4d
from datasets4d.format.records import EpisodeData, FrameData

VIDEO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "video" / "sam2_bedroom" / "bedroom.mp4"
WINDOW = 16
CODECS = {
    "jpeg": {"codec": "jpeg", "quality": 90},
    "png": {"codec": "png", "level": 1},
    "h264": {"codec": "h264", "gop": 16, "crf": 23, "preset": "veryfast", "tune": "fastdecode"},
    "av1": {"codec": "av1", "gop": 16, "crf": 30, "preset": 10},
}


def load_frames(path: Path, size=(640, 480)) -> list[np.ndarray]:
    """Decode the sample video once and resize every frame (same pixels for all layouts)."""
    with av.open(str(path)) as c:
        return [cv2.resize(f.to_ndarray(format="rgb24"), size, interpolation=cv2.INTER_AREA) for f in c.decode(video=0)]


def split(frames: list[np.ndarray], episodes: int) -> list[list[np.ndarray]]:
    """The frames cut into `episodes` episodes of equal length (the remainder is dropped)."""
    n = len(frames) // episodes
    return [frames[i * n : (i + 1) * n] for i in range(episodes)]


def dir_bytes(path: Path) -> int:
    """Total size in bytes of the files under `path`."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def random_windows(eps: list[list[np.ndarray]], count: int, seed: int = 0) -> list[tuple[int, int]]:
    """`count` random (episode, first frame) windows of WINDOW frames, the same for every layout."""
    rng = random.Random(seed)
    out = []
    for _ in range(count):
        e = rng.randrange(len(eps))
        out.append((e, rng.randrange(0, len(eps[e]) - WINDOW + 1)))
    return out


def bench_d4d(root: Path, eps, windows, spec: dict) -> dict:
    """Write the episodes as a datasets4d dataset with RGB codec `spec`; write time, bytes and window read time."""
    path = root / f"d4d_{spec['codec']}"
    ds = d4d.create_dataset(str(path), columns={"rgb": spec})
    t0 = time.perf_counter()
    with ds.writer() as w:
        for i, frames in enumerate(eps):
            w.add(
                EpisodeData(
                    name=f"ep{i}",
                    cameras=["cam0"],
                    fps=30.0,
                    source="bench",
                    source_uri=str(VIDEO),
                    frames=(FrameData(timestamp=t / 30, rgb={"cam0": f}) for t, f in enumerate(frames)),
                )
            )
    write_s = time.perf_counter() - t0
    ds = d4d.open_dataset(str(path))
    ds.read_window(0, "cam0", 0, WINDOW, ["rgb"])  # warm up: open tables
    t0 = time.perf_counter()
    for e, s in windows:
        ds.read_window(e, "cam0", s, WINDOW, ["rgb"])
    read_s = time.perf_counter() - t0
    return {"write_s": write_s, "bytes": dir_bytes(path), "read_s": read_s}


def bench_png_folder(root: Path, eps, windows) -> dict:
    """Write the episodes as one PNG file per frame; write time, bytes and window read time."""
    path = root / "png_folder"
    t0 = time.perf_counter()
    for i, frames in enumerate(eps):
        (path / f"ep{i}" / "rgb").mkdir(parents=True)
        for t, f in enumerate(frames):
            cv2.imwrite(str(path / f"ep{i}" / "rgb" / f"{t:06d}.png"), f[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for e, s in windows:
        np.stack([cv2.imread(str(path / f"ep{e}" / "rgb" / f"{t:06d}.png"))[..., ::-1] for t in range(s, s + WINDOW)])
    return {"write_s": write_s, "bytes": dir_bytes(path), "read_s": time.perf_counter() - t0}


def bench_parquet(root: Path, eps, windows, ext: str, params: list[int]) -> dict:
    """Write the episodes as Parquet (row groups of 64) of `ext`-encoded frames; write time, bytes, read time."""
    path = root / f"parquet_{ext}.parquet"
    t0 = time.perf_counter()
    rows = {"episode": [], "frame": [], "rgb": []}
    for i, frames in enumerate(eps):
        for t, f in enumerate(frames):
            rows["episode"].append(i)
            rows["frame"].append(t)
            rows["rgb"].append(cv2.imencode(ext, f[..., ::-1], params)[1].tobytes())
    pq.write_table(pa.table(rows), path, row_group_size=64)
    write_s = time.perf_counter() - t0
    pf = pq.ParquetFile(path)
    starts = np.cumsum([0] + [len(e) for e in eps])
    t0 = time.perf_counter()
    for e, s in windows:
        first = starts[e] + s
        groups = sorted({(first + k) // 64 for k in range(WINDOW)})
        tbl = pf.read_row_groups(groups, columns=["rgb"])
        off = first - groups[0] * 64
        blobs = tbl["rgb"].to_pylist()[off : off + WINDOW]
        np.stack([cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)[..., ::-1] for b in blobs])
    return {"write_s": write_s, "bytes": path.stat().st_size, "read_s": time.perf_counter() - t0}


def main() -> int:
    """Time every layout on the same frames and windows and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=200)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--out", help="write results JSON here")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if not VIDEO.exists():
        print(f"missing sample video {VIDEO}", file=sys.stderr)
        return 2
    frames = load_frames(VIDEO)
    eps = split(frames, args.episodes)
    windows = random_windows(eps, args.windows)
    nframes = sum(len(e) for e in eps)
    root = Path(tempfile.mkdtemp(prefix="d4d-format-bench-"))
    results = {}
    try:
        for name, spec in CODECS.items():
            results[f"d4d {name}"] = bench_d4d(root, eps, windows, spec)
        results["png folder"] = bench_png_folder(root, eps, windows)
        results["parquet png"] = bench_parquet(root, eps, windows, ".png", [cv2.IMWRITE_PNG_COMPRESSION, 1])
        results["parquet jpeg q90"] = bench_parquet(root, eps, windows, ".jpg", [cv2.IMWRITE_JPEG_QUALITY, 90])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(
        f"{nframes} real frames 640x480 in {len(eps)} episodes, {len(windows)} random {WINDOW}-frame windows, 1 core\n"
    )
    print(
        f"{'layout':<18}{'write f/s':>10}{'KB/frame':>10}{'ms/window':>11}{'vs png folder':>15}{'vs parquet png':>16}"
    )
    png_ms = results["png folder"]["read_s"] / len(windows) * 1e3
    pq_ms = results["parquet png"]["read_s"] / len(windows) * 1e3
    for name, r in results.items():
        ms = r["read_s"] / len(windows) * 1e3
        r.update(
            {
                "write_fps": nframes / r["write_s"],
                "kb_per_frame": r["bytes"] / nframes / 1e3,
                "ms_per_window": ms,
                "speedup_vs_png_folder": png_ms / ms,
                "speedup_vs_parquet_png": pq_ms / ms,
            }
        )
        print(
            f"{name:<18}{r['write_fps']:>10.0f}{r['kb_per_frame']:>10.1f}{ms:>11.2f}"
            f"{png_ms / ms:>14.1f}x{pq_ms / ms:>15.1f}x"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
