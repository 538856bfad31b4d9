"""`d4d view DS --episode ID --out FILE.rrd`: one episode as a Rerun recording, written offline.

Entities (timelines ``frame`` and ``time``):

* ``world/<cam>``: camera-to-world Transform3D; ``world/<cam>/image``: Pinhole (frustum)
  with ``rgb`` (Image) and ``depth`` (DepthImage, metres) beneath it;
* ``world/<cam>/sceneflow/points`` and ``.../motion``: scene flow as a point cloud
  (camera-t frame, RGB-coloured) with motion arrows (Arrows3D); taken from a sceneflow annotation, else derived from depth + flow;
* ``flow/<cam>``: colour-coded optical flow; ``world/trajectory/<cam>``: the camera path;
* ``state`` and ``action``: Scalars; ``captions``: TextLog whenever the caption changes;
  ``task``: TextDocument.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.summaries.summary import annotation_kind, caption_text
from datasets4d.util.colorize import flow_to_rgb

CHUNK = 16


def derive_sceneflow(depth_t: np.ndarray, depth_t1: np.ndarray, flow: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Scene flow (m, camera-t axes) from depth at t and t+1, forward flow and intrinsics (FORMAT.md).

    Depth at t+1 is sampled at the nearest pixel to u + Δu (a viewer needs no sub-pixel
    accuracy); invalid where the flow or either depth is invalid.
    """
    h, w = depth_t.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    kinv = np.linalg.inv(np.asarray(k, np.float64))
    u1, v1 = u + flow[..., 0], v + flow[..., 1]
    inside = np.isfinite(u1) & np.isfinite(v1) & (u1 >= -0.5) & (u1 < w - 0.5) & (v1 >= -0.5) & (v1 < h - 0.5)
    ui = np.clip(np.nan_to_num(np.round(u1)), 0, w - 1).astype(int)
    vi = np.clip(np.nan_to_num(np.round(v1)), 0, h - 1).astype(int)
    d1 = depth_t1[vi, ui]

    def unproject(d, uu, vv):
        rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ kinv.T
        return rays * d[..., None]

    f = unproject(d1, u1, v1) - unproject(depth_t, u, v)
    valid = inside & (depth_t > 0) & (d1 > 0)
    f[~valid] = np.nan
    return f.astype(np.float32)


def _annotation(ds: Dataset, episode: int, camera: str, kind: str) -> tuple[str, str] | None:
    """(name, column) of the first annotation of a kind covering (episode, camera)."""
    for name, entry in ds.annotations().items():
        if (entry.get("kind") or annotation_kind(name)) == kind and (episode, camera) in ds.annotation_index(name):
            cols = list(entry["columns"])
            return name, kind if kind in cols else cols[0]
    return None


def write_recording(
    ds: Dataset, episode: int, out: str, max_points: int = 5000, progress: bool = True
) -> dict[str, Any]:
    """Write the episode's recording to `out` (.rrd); returns what it logged (entity paths, frames)."""
    import rerun as rr

    info = ds.episode_info(episode)
    row = next(r for r in ds.episodes() if r["episode"] == episode)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("datasets4d", recording_id=f"{ds.uri}#episode={episode}")
    rec.save(out)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if row["task"]:
        rec.log("task", rr.TextDocument(row["task"]), static=True)
    entities: set[str] = {"world"} | ({"task"} if row["task"] else set())
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=info.num_frames * len(info.cameras), desc=f"view episode {episode}", unit="frame", leave=False)
    for cam in info.cameras:
        entities |= _log_camera(
            rec, ds, episode, cam, info.num_frames, bool(row["has_depth"]), max_points, bar, cam == info.cameras[0]
        )
    if bar is not None:
        bar.close()
    rec.flush()
    rec.disconnect()
    return {
        "out": str(out),
        "episode": episode,
        "frames": info.num_frames,
        "cameras": list(info.cameras),
        "entities": sorted(entities),
    }


def _log_camera(
    rec, ds: Dataset, episode: int, cam: str, n: int, has_depth: bool, max_points: int, bar, first: bool
) -> set[str]:
    import rerun as rr

    flow_ann = _annotation(ds, episode, cam, "flow")
    sf_ann = _annotation(ds, episode, cam, "sceneflow")
    depth_ann = None if has_depth else _annotation(ds, episode, cam, "depth")
    cap_ann = _annotation(ds, episode, cam, "caption")
    base = f"world/{cam}"
    logged: set[str] = set()
    last_caption = None
    path: list[np.ndarray] = []
    for start in range(0, n, CHUNK):
        length = min(CHUNK, n - start)
        # one extra frame of depth for deriving scene flow at the chunk's last frame
        ext = min(length + 1, n - start)
        cols = ["rgb", "intrinsics", "pose", "state", "action", "timestamp"]
        win = ds.read_window(episode, cam, start, length, cols)
        depth = None
        if has_depth:
            depth = ds.read_window(episode, cam, start, ext, ["depth"])["depth"]
        elif depth_ann:
            key = f"{depth_ann[0]}/{depth_ann[1]}"
            depth = ds.read_window(episode, cam, start, ext, [key])[key]
        flow = sceneflow = None
        if flow_ann:
            key = f"{flow_ann[0]}/{flow_ann[1]}"
            flow = ds.read_window(episode, cam, start, length, [key])[key]
        if sf_ann:
            key = f"{sf_ann[0]}/{sf_ann[1]}"
            sceneflow = ds.read_window(episode, cam, start, length, [key])[key]
        captions = None
        if cap_ann:
            try:
                key = f"{cap_ann[0]}/{cap_ann[1]}"
                captions = ds.read_window(episode, cam, start, length, [key])[key]
            except D4DError:
                captions = None
        for i in range(length):
            t = start + i
            rec.set_time("frame", sequence=t)
            rec.set_time("time", duration=float(win["timestamp"][i]))
            rgb = win["rgb"][i]
            h, w = rgb.shape[:2]
            pose, k = win["pose"][i], win["intrinsics"][i]
            if np.all(np.isfinite(pose)):
                rec.log(base, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
                path.append(pose[:3, 3].copy())
                rec.log(f"world/trajectory/{cam}", rr.LineStrips3D([np.array(path)]))
                logged |= {base, f"world/trajectory/{cam}"}
            if np.all(np.isfinite(k)):
                rec.log(
                    f"{base}/image",
                    rr.Pinhole(image_from_camera=k, width=w, height=h, camera_xyz=rr.ViewCoordinates.RDF),
                )
                logged.add(f"{base}/image")
            rec.log(f"{base}/image/rgb", rr.Image(rgb))
            logged.add(f"{base}/image/rgb")
            if depth is not None:
                rec.log(f"{base}/image/depth", rr.DepthImage(depth[i], meter=1.0))
                logged.add(f"{base}/image/depth")
            if flow is not None:
                rec.log(f"flow/{cam}", rr.Image(flow_to_rgb(flow[i])))
                logged.add(f"flow/{cam}")
            sf = sceneflow[i] if sceneflow is not None else None
            if sf is None and flow is not None and depth is not None and i + 1 < len(depth) and np.all(np.isfinite(k)):
                sf = derive_sceneflow(depth[i], depth[i + 1], flow[i], k)
            if sf is not None and depth is not None and np.all(np.isfinite(k)):
                _log_sceneflow(rec, f"{base}/sceneflow", depth[i], sf, k, rgb, max_points)
                logged |= {f"{base}/sceneflow/points", f"{base}/sceneflow/motion"}
            if first:
                for key in ("state", "action"):
                    v = win[key][i]
                    if v.size and np.all(np.isfinite(v)):
                        rec.log(key, rr.Scalars(v.astype(np.float64)))
                        logged.add(key)
            if captions is not None:
                text = caption_text(captions[i])
                if text and text != last_caption:
                    rec.log("captions", rr.TextLog(text))
                    logged.add("captions")
                    last_caption = text
            if bar is not None:
                bar.update(1)
    return logged


def _log_sceneflow(
    rec, entity: str, depth: np.ndarray, sf: np.ndarray, k: np.ndarray, rgb: np.ndarray, max_points: int
) -> None:
    """Points P_t (camera-t frame) coloured by RGB, with arrows of their motion to t+1."""
    import rerun as rr

    h, w = depth.shape
    step = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    v, u = np.mgrid[0:h:step, 0:w:step]
    d = depth[v, u]
    f = sf[v, u]
    ok = (d > 0) & np.all(np.isfinite(f), axis=-1)
    rays = np.stack([u[ok], v[ok], np.ones(ok.sum())], -1).astype(np.float64) @ np.linalg.inv(k).T
    pts = rays * d[ok][:, None]
    colours = rgb[v, u][ok]
    rec.log(f"{entity}/points", rr.Points3D(pts, colors=colours, radii=0.002))
    rec.log(f"{entity}/motion", rr.Arrows3D(origins=pts, vectors=f[ok], colors=colours))
