"""RynnWorld-4D training layout: 640×480 RGB, 8-bit depth and colour-coded flow videos + captions.

```
OUT/videos/CLIP.mp4     RGB, H.264
OUT/depth/CLIP.mp4      depth as 8-bit video: luma = round(depth / 5 m · 255), clipped to [0, 5] m,
                        0 = invalid; full-range luma, read the Y plane (as datasets4d.testing.mp4.read_mp4_luma does)
OUT/flow/CLIP.mp4       optical flow, colour-coded (Middlebury wheel: hue = direction,
                        saturation = |flow| / flow_max_px, black = invalid)
OUT/captions.json       per clip: caption segments (text, first and last frame) and task
OUT/metadata.json       layout, depth range, per-clip crop transform, intrinsics, flow scale
```

CLIP = ``e{episode:06d}-{camera}``. Every frame becomes 640×480 by resize-then-centre-crop:
scale by s = max(640/W, 480/H) so the image covers 640×480 (INTER_AREA when shrinking,
INTER_LINEAR when enlarging; depth and flow with INTER_NEAREST so no value is blended
across an edge or with an invalid pixel), then cut the centred 640×480 window. Flow
vectors are multiplied by the scale; intrinsics become fx·sx, fy·sy, (cx+½)·sx−½−x0,
(cy+½)·sy−½−y0 (pixel centres at integer coordinates).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.analysis.stats import compute_stats, load_episodes
from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.export.base import Exporter, find_annotation, progress_bar
from datasets4d.export.video import Mp4Writer
from datasets4d.summaries.annotation import annotation_kind, caption_text
from datasets4d.util.colorize import DEPTH_MAX_M, depth_to_u8, flow_to_rgb

WIDTH, HEIGHT = 640, 480
READ = 32


def crop_transform(w: int, h: int, out_w: int = WIDTH, out_h: int = HEIGHT) -> dict[str, Any]:
    """Resize-then-centre-crop parameters taking a w×h image to out_w×out_h."""
    s = max(out_w / w, out_h / h)
    rw, rh = max(out_w, int(round(w * s))), max(out_h, int(round(h * s)))
    return {
        "resized": [rw, rh],
        "scale": [rw / w, rh / h],
        "offset": [(rw - out_w) // 2, (rh - out_h) // 2],
        "size": [out_w, out_h],
    }


def apply_crop(img: np.ndarray, t: dict[str, Any], nearest: bool = False) -> np.ndarray:
    """Resize and crop an image (or a depth / flow map) by a crop_transform."""
    import cv2

    rw, rh = t["resized"]
    shrinking = rw < img.shape[1]
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
    resized = cv2.resize(img, (rw, rh), interpolation=interp)
    x0, y0 = t["offset"]
    w, h = t["size"]
    return resized[y0 : y0 + h, x0 : x0 + w]


def crop_intrinsics(k: np.ndarray, t: dict[str, Any]) -> np.ndarray:
    """K of the cropped image (pixel centres at integer coordinates)."""
    sx, sy = t["scale"]
    x0, y0 = t["offset"]
    out = np.array(k, np.float64).copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5 - x0
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5 - y0
    return out


def crop_flow(flow: np.ndarray, t: dict[str, Any]) -> np.ndarray:
    """Flow of the cropped image: resampled (nearest) and its vectors scaled."""
    f = apply_crop(flow, t, nearest=True).astype(np.float32)
    return f * np.array(t["scale"], np.float32)


def clip_name(episode: int, camera: str) -> str:
    """The name of an (episode, camera) clip: its video files' stem."""
    return f"e{episode:06d}-{re.sub(r'[^A-Za-z0-9_-]', '_', camera)}"


class RynnWorld4DExporter(Exporter):
    """RynnWorld-4D: per (episode, camera) clip, 640x480 RGB, depth and flow videos; captions and metadata."""

    name = "rynnworld4d"
    description = "RynnWorld-4D layout: 640x480 RGB, 8-bit depth [0,5] m and colour-coded flow videos, captions.json"

    def export(
        self,
        ds: Dataset,
        out: Path,
        episodes: list[dict],
        flow: str | None = None,
        depth: str | None = None,
        crf: int = 18,
        flow_max: float | None = None,
        progress: bool = True,
        **_: Any,
    ) -> dict:
        """Write one clip per (episode, camera), captions.json and metadata.json; returns clip counts."""
        names = {
            "flow": find_annotation(ds, "flow", flow),
            "depth": find_annotation(ds, "depth", depth),
            "caption": find_annotation(ds, "caption", None),
        }
        if flow_max is None and names["flow"]:
            flow_max = _flow_q99(ds, episodes, names["flow"])
        for sub in ("videos", "depth", "flow"):
            (out / sub).mkdir()
        bar = progress_bar(progress, episodes, "rynnworld4d")
        clips, captions = [], []
        try:
            for r in episodes:
                for cam in r["cameras"]:
                    clip, cap = _Clip(ds, r, cam, names, flow_max).write(out, crf, bar)
                    clips.append(clip)
                    captions.append(cap)
        finally:
            if bar is not None:
                bar.close()
        (out / "captions.json").write_text(json.dumps(captions, indent=1))
        (out / "metadata.json").write_text(json.dumps(_metadata(ds, names["flow"], flow_max, clips), indent=1))
        return {
            "clips": len(clips),
            "with_depth": sum(c["depth"] is not None for c in clips),
            "with_flow": sum(c["flow"] is not None for c in clips),
        }


def _flow_q99(ds: Dataset, episodes: list[dict], flow_name: str) -> float | None:
    """The 99th-percentile flow magnitude of the exported episodes (the colour scale), from the summaries."""
    wanted = {r["episode"] for r in episodes}
    rows = [r for r in load_episodes(ds) if r["episode"] in wanted]
    q99 = (compute_stats(ds, episodes=rows)["flow"].get(flow_name) or {}).get("q99")
    return float(q99) if q99 else None


def _metadata(ds: Dataset, flow_name: str | None, flow_max: float | None, clips: list[dict]) -> dict[str, Any]:
    """metadata.json: layout, depth range, flow scale and every clip's record."""
    return {
        "format": "rynnworld4d",
        "dataset": ds.uri,
        "commit": ds.version,
        "resolution": [WIDTH, HEIGHT],
        "depth": {"encoding": "8-bit luma, linear", "range_m": [0.0, DEPTH_MAX_M], "invalid": 0, "source": None},
        "flow": {
            "encoding": "Middlebury colour wheel",
            "annotation": flow_name,
            "max_px_at_original_size": flow_max,
        },
        "crop": "resize by max(640/W, 480/H) then centre-crop 640x480; depth/flow nearest, flow vectors scaled",
        "clips": clips,
    }


class _Clip:
    """One (episode, camera) clip: where its layers come from, its crop, and its caption segments."""

    def __init__(self, ds: Dataset, r: dict, cam: str, names: dict[str, str | None], flow_max: float | None) -> None:
        self.ds, self.r, self.cam = ds, r, cam
        e = r["episode"]
        self.i = r["cameras"].index(cam)
        self.t = crop_transform(r["widths"][self.i], r["heights"][self.i])
        self.name = clip_name(e, cam)
        self.depth_col = "depth" if r["has_depth"] else _column(ds, names["depth"], e, cam)
        self.flow_col = _column(ds, names["flow"], e, cam)
        self.cap_col = _column(ds, names["caption"], e, cam)
        self.scaled_max = flow_max * max(self.t["scale"]) if flow_max else None
        self.segments: list[dict] = []
        self.k0: list | None = None

    def write(self, out: Path, crf: int, bar) -> tuple[dict, dict]:
        """Write the clip's videos; returns its metadata.json and captions.json records."""
        fps, name = self.r["fps"], self.name
        writers = {"videos": Mp4Writer(str(out / "videos" / f"{name}.mp4"), WIDTH, HEIGHT, fps, crf=crf)}
        if self.depth_col:
            writers["depth"] = Mp4Writer(str(out / "depth" / f"{name}.mp4"), WIDTH, HEIGHT, fps, crf=min(crf, 10))
        if self.flow_col:
            writers["flow"] = Mp4Writer(str(out / "flow" / f"{name}.mp4"), WIDTH, HEIGHT, fps, crf=crf)
        try:
            n = self.r["num_frames"]
            for start in range(0, n, READ):
                length = min(READ, n - start)
                self._write_window(writers, start, length)
                if bar is not None:
                    bar.update(length)
        finally:
            for w in writers.values():
                w.close()
        return self._records()

    def _write_window(self, writers: dict[str, Mp4Writer], start: int, length: int) -> None:
        """Crop and write frames start .. start + length; extend the caption segments."""
        e, t = self.r["episode"], self.t
        cols = ["rgb", "intrinsics"] + [c for c in (self.depth_col, self.flow_col) if c]
        win = self.ds.read_window(e, self.cam, start, length, cols)
        texts = _captions(self.ds, e, self.cam, start, length, self.cap_col)
        if self.k0 is None and np.all(np.isfinite(win["intrinsics"][0])):
            self.k0 = crop_intrinsics(win["intrinsics"][0], t).tolist()
        for j in range(length):
            writers["videos"].add(apply_crop(win["rgb"][j], t))
            if self.depth_col:
                writers["depth"].add_luma(depth_to_u8(apply_crop(win[self.depth_col][j], t, nearest=True)))
            if self.flow_col:
                writers["flow"].add(flow_to_rgb(crop_flow(win[self.flow_col][j], t), self.scaled_max))
            text = texts[j] if texts else None
            if text and (not self.segments or self.segments[-1]["text"] != text):
                self.segments.append({"text": text, "start": start + j, "end": start + j})
            elif text:
                self.segments[-1]["end"] = start + j

    def _records(self) -> tuple[dict, dict]:
        r, name, i = self.r, self.name, self.i
        clip = {
            "clip": name,
            "episode": r["episode"],
            "camera": self.cam,
            "frames": r["num_frames"],
            "fps": r["fps"],
            "source_size": [r["widths"][i], r["heights"][i]],
            "crop": self.t,
            "intrinsics": self.k0,
            "depth": self.depth_col,
            "flow": self.flow_col,
            "flow_max_px": self.scaled_max,
        }
        cap = {
            "clip": name,
            "video": f"videos/{name}.mp4",
            "depth": f"depth/{name}.mp4" if self.depth_col else None,
            "flow": f"flow/{name}.mp4" if self.flow_col else None,
            "episode": r["episode"],
            "camera": self.cam,
            "frames": r["num_frames"],
            "fps": r["fps"],
            "caption": self.segments[0]["text"] if self.segments else (r["task"] or ""),
            "segments": self.segments,
            "task": r["task"],
            "source": r["source"],
        }
        return clip, cap


def _column(ds: Dataset, name: str | None, episode: int, camera: str) -> str | None:
    if not name or (episode, camera) not in ds.annotation_index(name):
        return None
    cols = list(ds.annotations()[name]["columns"])
    kind = ds.annotations()[name].get("kind") or annotation_kind(name)
    return f"{name}/{kind if kind in cols else cols[0]}"


def _captions(ds: Dataset, e: int, cam: str, start: int, length: int, col: str | None) -> list[str | None] | None:
    if not col:
        return None
    try:
        values = ds.read_window(e, cam, start, length, [col])[col]
    except D4DError:
        return None
    return [caption_text(v) for v in values]
