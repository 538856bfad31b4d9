"""RynnWorld-4D training layout: 640×480 RGB, 8-bit depth and colour-coded flow videos + captions.

```
OUT/videos/CLIP.mp4     RGB, H.264
OUT/depth/CLIP.mp4      depth as 8-bit video: luma = round(depth / 5 m · 255), clipped to [0, 5] m,
                        0 = invalid; full-range luma, read the Y plane (datasets4d.export.video.read_mp4_luma)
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

from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.export import ExportError
from datasets4d.export.video import Mp4Writer
from datasets4d.summaries.stats import compute_stats, load_episodes
from datasets4d.summaries.summary import annotation_kind, caption_text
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


def _find(ds: Dataset, kind: str, name: str | None) -> str | None:
    names = [n for n, e in ds.annotations().items() if (e.get("kind") or annotation_kind(n)) == kind]
    if name is not None:
        if name not in names:
            raise ExportError(f"{ds.uri}: no {kind} annotation {name!r} (has: {', '.join(names) or 'none'})")
        return name
    return names[0] if names else None


def clip_name(episode: int, camera: str) -> str:
    return f"e{episode:06d}-{re.sub(r'[^A-Za-z0-9_-]', '_', camera)}"


class RynnWorld4DExporter:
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
        flow_name = _find(ds, "flow", flow)
        depth_name = _find(ds, "depth", depth)
        caption_name = _find(ds, "caption", None)
        if flow_max is None and flow_name:
            wanted = {r["episode"] for r in episodes}
            rows = [r for r in load_episodes(ds) if r["episode"] in wanted]
            q99 = (compute_stats(ds, episodes=rows)["flow"].get(flow_name) or {}).get("q99")
            flow_max = float(q99) if q99 else None
        for sub in ("videos", "depth", "flow"):
            (out / sub).mkdir()
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=sum(r["num_frames"] * len(r["cameras"]) for r in episodes),
                desc="export rynnworld4d",
                unit="frame",
                leave=False,
            )
        clips, captions = [], []
        try:
            for r in episodes:
                for cam in r["cameras"]:
                    clip, cap = self._clip(ds, r, cam, out, flow_name, depth_name, caption_name, crf, flow_max, bar)
                    clips.append(clip)
                    captions.append(cap)
        finally:
            if bar is not None:
                bar.close()
        (out / "captions.json").write_text(json.dumps(captions, indent=1))
        meta = {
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
        (out / "metadata.json").write_text(json.dumps(meta, indent=1))
        return {
            "clips": len(clips),
            "with_depth": sum(c["depth"] is not None for c in clips),
            "with_flow": sum(c["flow"] is not None for c in clips),
        }

    def _clip(self, ds: Dataset, r: dict, cam: str, out: Path, flow_name, depth_name, caption_name, crf, flow_max, bar):
        e, n = r["episode"], r["num_frames"]
        i = r["cameras"].index(cam)
        t = crop_transform(r["widths"][i], r["heights"][i])
        name = clip_name(e, cam)
        depth_col = "depth" if r["has_depth"] else _column(ds, depth_name, e, cam)
        flow_col = _column(ds, flow_name, e, cam)
        cap_col = _column(ds, caption_name, e, cam)
        writers = {"videos": Mp4Writer(str(out / "videos" / f"{name}.mp4"), WIDTH, HEIGHT, r["fps"], crf=crf)}
        if depth_col:
            writers["depth"] = Mp4Writer(str(out / "depth" / f"{name}.mp4"), WIDTH, HEIGHT, r["fps"], crf=min(crf, 10))
        if flow_col:
            writers["flow"] = Mp4Writer(str(out / "flow" / f"{name}.mp4"), WIDTH, HEIGHT, r["fps"], crf=crf)
        scaled_max = flow_max * max(t["scale"]) if flow_max else None
        segments: list[dict] = []
        k0 = None
        try:
            for start in range(0, n, READ):
                length = min(READ, n - start)
                cols = ["rgb", "intrinsics"] + [c for c in (depth_col, flow_col) if c]
                win = ds.read_window(e, cam, start, length, cols)
                texts = _captions(ds, e, cam, start, length, cap_col)
                if k0 is None and np.all(np.isfinite(win["intrinsics"][0])):
                    k0 = crop_intrinsics(win["intrinsics"][0], t).tolist()
                for j in range(length):
                    writers["videos"].add(apply_crop(win["rgb"][j], t))
                    if depth_col:
                        writers["depth"].add_luma(depth_to_u8(apply_crop(win[depth_col][j], t, nearest=True)))
                    if flow_col:
                        writers["flow"].add(flow_to_rgb(crop_flow(win[flow_col][j], t), scaled_max))
                    text = texts[j] if texts else None
                    if text and (not segments or segments[-1]["text"] != text):
                        segments.append({"text": text, "start": start + j, "end": start + j})
                    elif text:
                        segments[-1]["end"] = start + j
                if bar is not None:
                    bar.update(length)
        finally:
            for w in writers.values():
                w.close()
        clip = {
            "clip": name,
            "episode": e,
            "camera": cam,
            "frames": n,
            "fps": r["fps"],
            "source_size": [r["widths"][i], r["heights"][i]],
            "crop": t,
            "intrinsics": k0,
            "depth": depth_col,
            "flow": flow_col,
            "flow_max_px": scaled_max,
        }
        cap = {
            "clip": name,
            "video": f"videos/{name}.mp4",
            "depth": f"depth/{name}.mp4" if depth_col else None,
            "flow": f"flow/{name}.mp4" if flow_col else None,
            "episode": e,
            "camera": cam,
            "frames": n,
            "fps": r["fps"],
            "caption": segments[0]["text"] if segments else (r["task"] or ""),
            "segments": segments,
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
