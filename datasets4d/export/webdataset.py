"""WebDataset export: POSIX tar shards of per-frame samples, readable by `webdataset` or `tarfile`.

```
OUT/shard-000000.tar ...   samples in episode/frame order, each sample's files consecutive
OUT/shards.json            shard names, sample counts, and what each extension holds
```

A sample is one (episode, camera, frame); its key is ``e{episode:06d}-{camera}-f{frame:06d}``
(no dots: WebDataset splits a name at its first dot). Files per sample:

| extension | content |
|---|---|
| ``.rgb.jpg`` | RGB, JPEG q95 |
| ``.depth.png`` | depth, 16-bit PNG of millimetres (0 = invalid), when the frame has depth |
| ``.flow.png`` | optical flow, KITTI 16-bit PNG (u·64+2¹⁵, v·64+2¹⁵, valid), when a flow annotation covers it |
| ``.json`` | episode, camera, frame, timestamp, intrinsics, pose, state, action, task, source |
"""

from __future__ import annotations

import io
import json
import re
import tarfile
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.codecs import from_spec
from datasets4d.core.dataset import Dataset
from datasets4d.export.base import Exporter, ExportError, find_annotation, progress_bar

READ = 32


def sample_key(episode: int, camera: str, frame: int) -> str:
    """The WebDataset key of a sample (camera names sanitised: no dots or slashes)."""
    return f"e{episode:06d}-{re.sub(r'[^A-Za-z0-9_-]', '_', camera)}-f{frame:06d}"


class _ShardWriter:
    """Tar shards of at most `size` samples each."""

    def __init__(self, out: Path, size: int) -> None:
        self.out, self.size = out, size
        self.shards: list[dict[str, Any]] = []
        self.tar: tarfile.TarFile | None = None
        self.count = 0

    def add(self, key: str, files: dict[str, bytes]) -> None:
        if self.tar is None or self.count >= self.size:
            self._open()
        for ext, data in files.items():
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size = len(data)
            info.mtime = 0  # reproducible shards
            self.tar.addfile(info, io.BytesIO(data))
        self.count += 1
        self.shards[-1]["samples"] += 1

    def _open(self) -> None:
        self.close()
        name = f"shard-{len(self.shards):06d}.tar"
        self.tar = tarfile.open(self.out / name, "w", format=tarfile.USTAR_FORMAT)
        self.shards.append({"name": name, "samples": 0})
        self.count = 0

    def close(self) -> None:
        if self.tar is not None:
            self.tar.close()
            self.tar = None


class WebDatasetExporter(Exporter):
    """WebDataset: POSIX tar shards of per-frame samples, and shards.json."""

    name = "webdataset"
    description = "WebDataset tar shards: per-frame rgb.jpg, depth.png (mm), flow.png (KITTI), json metadata"

    def export(
        self,
        ds: Dataset,
        out: Path,
        episodes: list[dict],
        shard_size: int = 1000,
        flow: str | None = None,
        progress: bool = True,
        **_: Any,
    ) -> dict:
        """Write the samples of every (episode, camera, frame) into shards; returns sample and shard counts."""
        if shard_size < 1:
            raise ExportError("--shard-size must be at least 1")
        flow_name = find_annotation(ds, "flow", flow)
        writer = _ShardWriter(out, shard_size)
        bar = progress_bar(progress, episodes, "webdataset")
        samples = 0
        try:
            for r in episodes:
                for cam in r["cameras"]:
                    samples += _write_camera(ds, r, cam, flow_name, writer, bar)
        finally:
            writer.close()
            if bar is not None:
                bar.close()
        index = {
            "format": "webdataset",
            "dataset": ds.uri,
            "commit": ds.version,
            "samples": samples,
            "shards": writer.shards,
            "files": {
                "rgb.jpg": "RGB JPEG q95",
                "depth.png": "uint16 PNG, millimetres, 0 = invalid",
                "flow.png": f"KITTI flow PNG from {flow_name}" if flow_name else None,
                "json": "per-frame metadata",
            },
        }
        (out / "shards.json").write_text(json.dumps(index, indent=1))
        return {"samples": samples, "shards": len(writer.shards)}


def _write_camera(ds: Dataset, r: dict, cam: str, flow_name: str | None, writer: _ShardWriter, bar) -> int:
    """Add one sample per frame of an episode's camera; returns how many."""
    jpeg, depth16, flow16 = (
        from_spec({"codec": "jpeg", "quality": 95}),
        from_spec({"codec": "depth16"}),
        from_spec({"codec": "flow16"}),
    )
    covered = flow_name is not None and (r["episode"], cam) in ds.annotation_index(flow_name)
    flow_col = f"{flow_name}/{next(iter(ds.annotations()[flow_name]['columns']))}" if covered else None
    cols = ["rgb", "intrinsics", "pose", "state", "action", "timestamp"] + (["depth"] if r["has_depth"] else [])
    for start in range(0, r["num_frames"], READ):
        length = min(READ, r["num_frames"] - start)
        win = ds.read_window(r["episode"], cam, start, length, cols + ([flow_col] if flow_col else []))
        for i in range(length):
            t = start + i
            files = {"rgb.jpg": jpeg.encode(win["rgb"][i])}
            if r["has_depth"]:
                files["depth.png"] = depth16.encode(win["depth"][i])
            if flow_col:
                files["flow.png"] = flow16.encode(win[flow_col][i])
            files["json"] = json.dumps(_metadata(r, cam, t, win, i, flow_name if flow_col else None)).encode()
            writer.add(sample_key(r["episode"], cam, t), files)
        if bar is not None:
            bar.update(length)
    return r["num_frames"]


def _vec(a: np.ndarray) -> list | None:
    return None if a.size == 0 or not np.all(np.isfinite(a)) else np.asarray(a).astype(np.float64).ravel().tolist()


def _metadata(r: dict, cam: str, t: int, win: dict, i: int, flow_name: str | None) -> dict:
    return {
        "episode": r["episode"],
        "camera": cam,
        "frame": t,
        "timestamp": float(win["timestamp"][i]),
        "width": int(win["rgb"].shape[2]),
        "height": int(win["rgb"].shape[1]),
        "fps": r["fps"],
        "intrinsics": _vec(win["intrinsics"][i]),
        "pose": _vec(win["pose"][i]),
        "state": _vec(win["state"][i]),
        "action": _vec(win["action"][i]),
        "task": r["task"],
        "source": r["source"],
        "embodiment": r["embodiment"],
        "flow": flow_name,
    }
