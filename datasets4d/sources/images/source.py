"""Image sequences: frame folders, the TUM RGB-D layout and `color/ depth/ pose.txt` folders.

Layouts (detected from the folder, one episode per sequence):

* ``frames``: image files in one folder, in natural order (Epic-Kitchens ``frame_%010d.jpg``,
  ``00000.jpg``, ...); ``NAME_depth.png`` beside ``NAME.png`` is that frame's depth.
  Timestamps are ``index / fps`` (fps option, 30 by default).
* ``tum``: ``rgb.txt`` (+ ``depth.txt``, ``groundtruth.txt``) as in the TUM RGB-D benchmark:
  each colour frame is associated with the depth image and the ground-truth pose nearest in
  time within ``tolerance`` (0.02 s); frames lacking a match are dropped and counted. Depth
  units per metre default to 5000.
* ``rgbd``: ``color/`` (or ``rgb/``) + ``depth/`` + ``pose.txt`` (one pose per frame, in order:
  ``tx ty tz qx qy qz qw`` camera-to-world, optionally led by a timestamp; 12 or 16 numbers
  for a 3x4 / 4x4 matrix) or ``pose/`` (one 4x4 text file per frame); depth in mm by default.
* ``sequences``: a folder of such folders: one episode per sub-folder.

Intrinsics: the ``intrinsics`` option (``fx,fy,cx,cy``, 9 numbers or a 3x3), a ``calibration``
file (JSON / YAML / OpenCV YAML / text holding K), or such a file found in the folder.
An unreadable frame is dropped with a warning naming the file and frame (the run fails
with ``strict``); its neighbours keep their true timestamps, so the gap stays visible.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Sequence

import cv2
import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.base import Source
from datasets4d.sources.video.source import CAMERA, failed_episode, file_sha256

log = logging.getLogger("datasets4d.sources.images")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
COLOR_DIRS = ("color", "rgb", "image", "images")
CALIBRATION_NAMES = (
    "calibration.json",
    "calibration.yaml",
    "calibration.yml",
    "intrinsics.json",
    "intrinsics.yaml",
    "intrinsics.yml",
    "camera.json",
    "camera.yaml",
    "camera.yml",
    "camera_info.yaml",
    "intrinsics.txt",
    "K.txt",
)
READER_VERSION = "images/1"
DEFAULT_FPS = 30.0
#: TUM's associate.py default: colour, depth and pose samples further apart than this do not match.
DEFAULT_TOLERANCE_S = 0.02
_DEPTH_SUFFIX = "_depth"


# ----- small parsers ----------------------------------------------------------------------


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically (frame_2 before frame_10)."""
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.split(r"[\s,;\[\]]+", text.strip()) if x]


def quat_pose(t: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """4x4 camera-to-world from a translation and a unit quaternion (x, y, z, w)."""
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = t
    return T


def intrinsics_matrix(value: Any, where: str = "intrinsics") -> np.ndarray:
    """3x3 K from 'fx,fy,cx,cy', 4 or 9 numbers, a 3x3 (or 4x4 homogeneous) nested list."""
    if isinstance(value, str):
        nums = _numbers(value)
    else:
        try:
            nums = np.asarray(value, np.float64).ravel().tolist()
        except (TypeError, ValueError):
            raise SourceError(f"{where}: expected fx,fy,cx,cy or a 3x3 matrix, got {value!r}") from None
    if len(nums) == 4:
        fx, fy, cx, cy = nums
        return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
    if len(nums) == 9:
        return np.asarray(nums, np.float64).reshape(3, 3)
    if len(nums) == 16:  # ScanNet's intrinsic_color.txt: K in a 4x4
        return np.asarray(nums, np.float64).reshape(4, 4)[:3, :3]
    raise SourceError(f"{where}: expected 4 (fx,fy,cx,cy), 9 or 16 numbers, got {len(nums)}")


_K_KEYS = ("k", "camera_matrix", "cameramatrix", "intrinsics", "intrinsic", "intrinsic_matrix")


def _find_k(obj: Any, where: str, depth: int = 0) -> np.ndarray | None:
    """K inside a parsed calibration document: a K-like key, or fx/fy/cx/cy keys, searched two levels deep."""
    if not isinstance(obj, dict) or depth > 2:
        return None
    low = {str(k).lower(): v for k, v in obj.items()}
    for key in _K_KEYS:
        if key in low:
            v = low[key]
            if isinstance(v, dict) and "data" in v:  # ROS camera_info / OpenCV matrix as a map
                v = v["data"]
            return intrinsics_matrix(v, where)
    flat = {k.rsplit(".", 1)[-1]: v for k, v in low.items()}  # "Camera.fx" (ORB-SLAM) -> "fx"
    if all(k in flat for k in ("fx", "fy", "cx", "cy")):
        return intrinsics_matrix([flat["fx"], flat["fy"], flat["cx"], flat["cy"]], where)
    for v in obj.values():
        k = _find_k(v, where, depth + 1)
        if k is not None:
            return k
    return None


def load_calibration(path: str | os.PathLike) -> np.ndarray:
    """K from a calibration file: JSON, YAML (also OpenCV's %YAML:1.0 with !!opencv-matrix) or plain text."""
    path = str(path)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise SourceError(f"{path}: cannot read calibration: {e.strerror or e}") from None
    low = path.lower()
    doc: Any = None
    if low.endswith(".json"):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise SourceError(f"{path}: not valid JSON: {e}") from None
    elif low.endswith((".yaml", ".yml")):
        if text.lstrip().startswith("%YAML"):
            return _opencv_yaml_k(path)
        import yaml

        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise SourceError(f"{path}: not valid YAML: {str(e).splitlines()[0]}") from None
    else:
        return intrinsics_matrix(text, path)
    k = _find_k(doc, path)
    if k is None:
        raise SourceError(f"{path}: no camera matrix found (expected a K / camera_matrix entry or fx, fy, cx, cy)")
    return k


def _opencv_yaml_k(path: str) -> np.ndarray:
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
    try:
        for key in ("K", "camera_matrix", "cameraMatrix", "Camera_Matrix", "intrinsics"):
            node = fs.getNode(key)
            if not node.empty():
                m = node.mat()
                return intrinsics_matrix(m if m is not None else node.real(), path)
        vals = {}
        for key in ("fx", "fy", "cx", "cy"):
            for name in (key, f"Camera.{key}", f"Camera1.{key}"):
                node = fs.getNode(name)
                if not node.empty():
                    vals[key] = node.real()
        if len(vals) == 4:
            return intrinsics_matrix([vals["fx"], vals["fy"], vals["cx"], vals["cy"]], path)
    finally:
        fs.release()
    raise SourceError(f"{path}: no camera matrix found in this OpenCV YAML file")


def read_list(path: Path, min_cols: int) -> list[list[str]]:
    """Rows of a whitespace-separated text list (TUM rgb.txt, groundtruth.txt), comments skipped."""
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) < min_cols:
            raise SourceError(f"{path}: line {i}: expected {min_cols} columns, got {len(parts)}")
        rows.append(parts)
    return rows


def associate(a: np.ndarray, b: np.ndarray, tolerance: float, unique: bool) -> np.ndarray:
    """For each time in `a`, the index of the nearest time in `b` within `tolerance`, or -1.

    With `unique`, each `b` sample is used at most once, greedily by smallest time
    difference (as TUM's associate.py does); otherwise the nearest is taken (high-rate
    ground truth, where neighbours may share a sample).
    """
    out = np.full(len(a), -1, np.int64)
    if len(a) == 0 or len(b) == 0:
        return out
    order = np.argsort(b, kind="stable")
    bs = b[order]
    pos = np.searchsorted(bs, a)
    cands = []
    for i, p in enumerate(pos):
        for j in (p - 1, p):
            if 0 <= j < len(bs):
                d = abs(a[i] - bs[j])
                if d <= tolerance:
                    cands.append((d, i, j))
    if not unique:
        cands.sort()
        for d, i, j in cands:
            if out[i] < 0:
                out[i] = order[j]
        return out
    used = set()
    for d, i, j in sorted(cands):
        if out[i] < 0 and j not in used:
            out[i] = order[j]
            used.add(j)
    return out


# ----- reading images ---------------------------------------------------------------------


def read_rgb(path: str) -> np.ndarray:
    """uint8 HxWx3 RGB from an image file (grey, alpha and 16-bit converted); SourceError if unreadable."""
    if path.lower().endswith((".jpg", ".jpeg")):
        data = _read_bytes(path)
        # libjpeg decodes a cut file without error (grey below the cut): require the end-of-image marker
        if data[:2].tobytes() != b"\xff\xd8" or b"\xff\xd9" not in data[-1024:].tobytes():
            raise SourceError(f"{path}: truncated or not a JPEG (no start/end-of-image marker; {len(data)} bytes)")
        img = cv2.imdecode(data, cv2.IMREAD_COLOR_RGB)
        if img is None:
            raise SourceError(f"{path}: cannot decode image ({len(data)} bytes; corrupt JPEG?)")
        return img
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"{path}: cannot decode image ({_size(path)} bytes; truncated or not an image?)")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise SourceError(
            f"{path}: unsupported pixel format {img.dtype} with {1 if img.ndim == 2 else img.shape[2]} channel(s) (need 8/16-bit grey, RGB or RGBA)"
        )
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    if img.shape[2] == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    raise SourceError(f"{path}: unsupported pixel format: {img.shape[2]} channels")


def read_depth(path: str, units_per_metre: float) -> np.ndarray:
    """float32 HxW metres from a 16-bit depth image (value / units_per_metre) or a float image in metres."""
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SourceError(f"{path}: cannot decode depth image ({_size(path)} bytes)")
    if img.ndim != 2:
        raise SourceError(f"{path}: depth must be single-channel, got {img.shape[2]} channels")
    if img.dtype == np.uint16:
        return img.astype(np.float32) / np.float32(units_per_metre)
    if img.dtype == np.float32:
        return np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    raise SourceError(f"{path}: unsupported depth pixel format {img.dtype} (need uint16 or float32)")


def _read_bytes(path: str) -> np.ndarray:
    try:
        return np.fromfile(path, np.uint8)
    except OSError as e:
        raise SourceError(f"{path}: cannot read: {e.strerror or e}") from None


def _size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return -1


# ----- sequences --------------------------------------------------------------------------


@dataclass
class FrameSpec:
    rgb: str
    timestamp: float
    depth: str | None = None
    pose: np.ndarray | None = None


@dataclass
class SequenceSpec:
    """One episode's worth of frames, as a layout parser found them."""

    name: str
    folder: Path
    layout: str
    frames: list[FrameSpec]
    depth_scale: float
    files: list[Path] = field(default_factory=list)  # every file the episode depends on (checksum)
    meta: dict[str, Any] = field(default_factory=dict)


def _images_in(folder: Path) -> list[Path]:
    try:
        files = [Path(e.path) for e in os.scandir(folder) if e.is_file() and e.name.lower().endswith(IMAGE_SUFFIXES)]
    except OSError:
        return []
    return sorted((f for f in files if not f.name.startswith(".")), key=lambda p: natural_key(p.name))


def _color_dir(folder: Path) -> Path | None:
    for name in COLOR_DIRS:
        if (folder / name).is_dir() and _images_in(folder / name):
            return folder / name
    return None


def _holds_videos(folder: Path) -> bool:
    from datasets4d.sources.video.source import VIDEO_SUFFIXES

    return any(e.is_file() and e.name.lower().endswith(VIDEO_SUFFIXES) for e in os.scandir(folder))


def detect_layout(folder: str | os.PathLike, nested: bool = True) -> str | None:
    """The image layout of a folder (tum, rgbd, frames, or with `nested` sequences of those), or None."""
    folder = Path(folder)
    if not folder.is_dir() or (folder / "meta" / "info.json").exists():
        return None
    if (folder / "rgb.txt").is_file():
        return "tum"
    if _color_dir(folder) is not None and (
        (folder / "depth").is_dir() or (folder / "pose.txt").is_file() or (folder / "pose").is_dir()
    ):
        return "rgbd"
    if _images_in(folder):
        return "frames"
    if not nested:
        return None
    try:
        subs = sorted(d for d in folder.iterdir() if d.is_dir() and not d.name.startswith("."))
    except OSError:
        return None
    if any(detect_layout(d, nested=False) for d in subs[:50]) and not _holds_videos(folder):
        return "sequences"  # (a folder holding video files beside frame folders is the video source's)
    return None


def _parse_frames(folder: Path, fps: float, depth_scale: float | None) -> SequenceSpec:
    images = _images_in(folder)
    depth_of = {p.stem[: -len(_DEPTH_SUFFIX)]: p for p in images if p.stem.endswith(_DEPTH_SUFFIX)}
    colour = [p for p in images if not p.stem.endswith(_DEPTH_SUFFIX)]
    frames = [
        FrameSpec(str(p), i / fps, str(depth_of[p.stem]) if p.stem in depth_of else None) for i, p in enumerate(colour)
    ]
    files = colour + [depth_of[p.stem] for p in colour if p.stem in depth_of]
    return SequenceSpec(folder.name, folder, "frames", frames, depth_scale or 1000.0, files, {"fps_assumed": True})


def _parse_poses(path: Path, count: int) -> tuple[list[np.ndarray], list[float] | None]:
    """Poses of pose.txt (7/8/12/16 numbers a row) and their timestamps when a row has 8."""
    rows = [
        _numbers(line) for line in path.read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")
    ]
    if len(rows) != count:
        raise SourceError(f"{path}: {len(rows)} poses for {count} colour frames")
    poses, times = [], []
    for i, r in enumerate(rows, 1):
        if len(r) == 7:
            poses.append(quat_pose(r[:3], r[3:]))
        elif len(r) == 8:
            times.append(r[0])
            poses.append(quat_pose(r[1:4], r[4:]))
        elif len(r) in (12, 16):
            T = np.eye(4)
            T[: len(r) // 4] = np.asarray(r).reshape(-1, 4)
            poses.append(T)
        else:
            raise SourceError(
                f"{path}: line {i}: expected tx ty tz qx qy qz qw (7 numbers, or 8 with a timestamp, or 12/16), got {len(r)}"
            )
    return poses, (times if len(times) == count else None)


def _parse_rgbd(folder: Path, fps: float, depth_scale: float | None) -> SequenceSpec:
    cdir = _color_dir(folder)
    colour = _images_in(cdir)
    files: list[Path] = list(colour)
    depth: list[Path | None] = [None] * len(colour)
    if (folder / "depth").is_dir():
        dimgs = _images_in(folder / "depth")
        by_stem = {p.stem: p for p in dimgs}
        if all(p.stem in by_stem for p in colour):
            depth = [by_stem[p.stem] for p in colour]
        elif len(dimgs) == len(colour):
            depth = list(dimgs)  # different names, same count: pair in order
        else:
            raise SourceError(f"{folder}: {len(colour)} colour and {len(dimgs)} depth images that do not pair by name")
        files += [d for d in depth if d is not None]
    poses: list[np.ndarray | None] = [None] * len(colour)
    times = None
    if (folder / "pose.txt").is_file():
        poses, times = _parse_poses(folder / "pose.txt", len(colour))
        files.append(folder / "pose.txt")
    elif (folder / "pose").is_dir():
        pfiles = sorted(
            (p for p in (folder / "pose").iterdir() if p.suffix == ".txt"), key=lambda p: natural_key(p.name)
        )
        if len(pfiles) != len(colour):
            raise SourceError(f"{folder / 'pose'}: {len(pfiles)} pose files for {len(colour)} colour frames")
        poses = []
        for p in pfiles:
            nums = _numbers(p.read_text())
            if len(nums) != 16:
                raise SourceError(f"{p}: expected a 4x4 matrix (16 numbers), got {len(nums)}")
            poses.append(np.asarray(nums).reshape(4, 4))
        files += pfiles
    if times is not None:
        ts = [t - times[0] for t in times]
    else:
        ts = [i / fps for i in range(len(colour))]
    frames = [FrameSpec(str(c), t, str(d) if d else None, p) for c, t, d, p in zip(colour, ts, depth, poses)]
    meta = {"fps_assumed": times is None, "color_dir": cdir.name}
    return SequenceSpec(folder.name, folder, "rgbd", frames, depth_scale or 1000.0, files, meta)


def _parse_tum(folder: Path, tolerance: float, depth_scale: float | None) -> SequenceSpec:
    rgb_rows = read_list(folder / "rgb.txt", 2)
    files = [folder / "rgb.txt"]
    rgb_t = np.array([float(r[0]) for r in rgb_rows])
    keep = np.ones(len(rgb_rows), bool)
    assoc: dict[str, Any] = {"rgb_frames": len(rgb_rows), "tolerance_s": tolerance}
    depth_idx = pose_idx = None
    if (folder / "depth.txt").is_file():
        depth_rows = read_list(folder / "depth.txt", 2)
        files.append(folder / "depth.txt")
        depth_t = np.array([float(r[0]) for r in depth_rows])
        depth_idx = associate(rgb_t, depth_t, tolerance, unique=True)
        assoc["without_depth"] = int((depth_idx < 0).sum())
        keep &= depth_idx >= 0
        if keep.any():
            assoc["max_dt_depth_s"] = float(np.abs(rgb_t[keep] - depth_t[depth_idx[keep]]).max())
    if (folder / "groundtruth.txt").is_file():
        gt_rows = read_list(folder / "groundtruth.txt", 8)
        files.append(folder / "groundtruth.txt")
        gt = np.array([[float(x) for x in r[:8]] for r in gt_rows])
        pose_idx = associate(rgb_t, gt[:, 0], tolerance, unique=False)
        assoc["without_pose"] = int((pose_idx < 0).sum())
        with_pose = keep & (pose_idx >= 0)
        if with_pose.any():
            assoc["max_dt_pose_s"] = float(np.abs(rgb_t[with_pose] - gt[pose_idx[with_pose], 0]).max())
        keep &= pose_idx >= 0
    assoc["kept"] = int(keep.sum())
    dropped = len(rgb_rows) - assoc["kept"]
    if dropped:
        log.warning(
            "%s: %d of %d colour frames have no depth/pose within %g s and are dropped",
            folder,
            dropped,
            len(rgb_rows),
            tolerance,
        )
    frames = []
    t0 = rgb_t[keep][0] if keep.any() else 0.0
    for i in np.flatnonzero(keep):
        rgb_path = folder / rgb_rows[i][1]
        d = str(folder / depth_rows[depth_idx[i]][1]) if depth_idx is not None else None
        pose = quat_pose(gt[pose_idx[i], 1:4], gt[pose_idx[i], 4:8]) if pose_idx is not None else None
        frames.append(FrameSpec(str(rgb_path), float(rgb_t[i] - t0), d, pose))
        files.append(rgb_path)
        if d:
            files.append(Path(d))
    return SequenceSpec(
        folder.name,
        folder,
        "tum",
        frames,
        depth_scale or 5000.0,
        files,
        {"association": assoc, "time_origin_s": float(t0)},
    )


def checksum_files(root: Path, files: list[Path]) -> str:
    """sha256 over (relative path, sha256 of the bytes) of every file an episode reads."""
    h = hashlib.sha256()
    for f in sorted(set(files)):
        h.update(os.path.relpath(f, root).encode() + b"\0" + file_sha256(f).encode() + b"\n")
    return h.hexdigest()


class ImagesSource(Source):
    """Image and RGB-D sequences from folders: frames, TUM RGB-D, color/depth/pose.txt.

    Options: fps (30; frame folders), depth_scale (depth units per metre: 5000 for TUM,
    1000 otherwise), intrinsics ('fx,fy,cx,cy' or 3x3), calibration (a file with K),
    tolerance (TUM association, 0.02 s), embodiment (human), strict, workers (2).
    """

    kind = "images"
    description = (
        "image folders (frame_%010d.jpg), TUM RGB-D (rgb.txt/depth.txt/groundtruth.txt), color/ depth/ pose.txt"
    )

    def __init__(
        self,
        uri: str,
        fps: float | None = None,
        depth_scale: float | None = None,
        intrinsics: Any = None,
        calibration: str | None = None,
        tolerance: float | None = None,
        embodiment: str = "human",
        strict: bool = False,
        workers: int = 2,
        **options: Any,
    ) -> None:
        super().__init__(uri, **options)
        self.folder = Path(uri)
        if not self.folder.is_dir():
            raise SourceError(f"{uri}: not a folder" if self.folder.exists() else f"{uri}: no such folder")
        self.fps = float(fps) if fps else DEFAULT_FPS
        self.depth_scale = float(depth_scale) if depth_scale else None
        self.tolerance = float(tolerance) if tolerance else DEFAULT_TOLERANCE_S
        self.embodiment = embodiment
        self.strict = strict
        self.workers = max(1, int(workers))
        self.K = intrinsics_matrix(intrinsics, "--intrinsics") if intrinsics is not None else None
        self.K_from = "--intrinsics" if intrinsics is not None else None
        if calibration is not None and self.K is None:
            self.K, self.K_from = load_calibration(calibration), str(calibration)

    @classmethod
    def can_read(cls, uri: str) -> bool:
        return "://" not in uri and detect_layout(uri) is not None

    def episodes(self) -> Iterator[EpisodeData]:
        layout = detect_layout(self.folder)
        if layout is None:
            raise SourceError(f"{self.folder}: no frames found (no images, rgb.txt or color/ folder)")
        folders = (
            [self.folder]
            if layout != "sequences"
            else sorted(
                (d for d in self.folder.iterdir() if d.is_dir() and not d.name.startswith(".")),
                key=lambda p: natural_key(p.name),
            )
        )
        for folder in folders:
            uri = str(folder.resolve())
            try:
                seq = self._parse(folder)
                if not seq.frames:
                    raise SourceError(f"{folder}: no frames found ({seq.layout} layout)")
                checksum = checksum_files(folder, seq.files)
                K, K_from = self._intrinsics(folder)
            except SourceError as e:
                yield failed_episode(folder.name, uri, "", self.kind, e)
                continue
            except OSError as e:
                yield failed_episode(
                    folder.name, uri, "", self.kind, SourceError(f"{folder}: {e.strerror or e}: {e.filename}")
                )
                continue
            meta = {
                "reader": READER_VERSION,
                "layout": seq.layout,
                "cameras": {
                    CAMERA: {"tum": "rgb.txt", "rgbd": seq.meta.get("color_dir", "color")}.get(seq.layout, folder.name)
                },
                "depth_units_per_metre": seq.depth_scale if any(f.depth for f in seq.frames) else None,
                "intrinsics_from": K_from,
                "dropped_frames": 0,
                **seq.meta,
            }
            fps = self.fps
            if not seq.meta.get("fps_assumed") and len(seq.frames) > 1:  # timestamps known: their median rate
                dt = float(np.median(np.diff([f.timestamp for f in seq.frames])))
                fps = 1.0 / dt if dt > 0 else fps
            yield EpisodeData(
                name=seq.name,
                cameras=[CAMERA],
                frames=self._frames(seq, K, meta),
                fps=fps,
                source=self.kind,
                source_uri=uri,
                source_checksum=checksum,
                embodiment=self.embodiment,
                meta=meta,
            )

    def _parse(self, folder: Path) -> SequenceSpec:
        layout = detect_layout(folder)
        if layout == "tum":
            return _parse_tum(folder, self.tolerance, self.depth_scale)
        if layout == "rgbd":
            return _parse_rgbd(folder, self.fps, self.depth_scale)
        if layout == "frames":
            return _parse_frames(folder, self.fps, self.depth_scale)
        raise SourceError(f"{folder}: no frames found (no images, rgb.txt or color/ folder)")

    def _intrinsics(self, folder: Path) -> tuple[np.ndarray | None, str | None]:
        if self.K is not None:
            return self.K, self.K_from
        for base in (folder, folder.parent) if folder != self.folder else (folder,):
            for name in CALIBRATION_NAMES:
                if (base / name).is_file():
                    return load_calibration(base / name), str(base / name)
        return None, None

    def _load(self, spec: FrameSpec, scale: float) -> tuple[np.ndarray, np.ndarray | None]:
        rgb = read_rgb(spec.rgb)
        depth = read_depth(spec.depth, scale) if spec.depth else None
        if depth is not None and depth.shape != rgb.shape[:2]:
            raise SourceError(
                f"{spec.depth}: depth {depth.shape[1]}x{depth.shape[0]} differs from colour {rgb.shape[1]}x{rgb.shape[0]}"
            )
        return rgb, depth

    def _frames(self, seq: SequenceSpec, K: np.ndarray | None, meta: dict) -> Iterator[FrameData]:
        """Decode frames in order on a small thread pool (OpenCV releases the GIL), dropping bad ones.

        `meta` is the episode's own dict: the writer serialises it after the last frame, so
        the count of dropped frames found while reading lands in the episode's provenance.
        """
        size = None
        dropped: list[str] = []
        with ThreadPoolExecutor(self.workers, thread_name_prefix="d4d-images") as pool:
            pending: deque = deque()
            specs = iter(enumerate(seq.frames))
            for _ in range(self.workers * 4):
                self._submit(pool, pending, specs, seq.depth_scale)
            while pending:
                i, spec, fut = pending.popleft()
                self._submit(pool, pending, specs, seq.depth_scale)
                try:
                    rgb, depth = fut.result()
                    if size is None:
                        size = rgb.shape
                    elif rgb.shape != size:
                        raise SourceError(
                            f"{spec.rgb}: frame {i} is {rgb.shape[1]}x{rgb.shape[0]}, the sequence is {size[1]}x{size[0]}"
                        )
                except SourceError as e:
                    if self.strict:
                        raise SourceError(f"{e} (frame {i} of {seq.folder})") from None
                    log.warning("dropped frame %d of %s: %s", i, seq.folder, e)
                    dropped.append(f"{i}: {e}")
                    meta["dropped_frames"] = len(dropped)
                    meta["dropped"] = dropped[:20]
                    continue
                yield FrameData(
                    timestamp=spec.timestamp,
                    rgb={CAMERA: rgb},
                    depth={CAMERA: depth} if depth is not None else None,
                    intrinsics={CAMERA: K} if K is not None else None,
                    pose={CAMERA: spec.pose} if spec.pose is not None else None,
                )
        if size is None:
            raise SourceError(
                f"{seq.folder}: none of its {len(seq.frames)} frames could be read (first: {dropped[0] if dropped else '-'})"
            )

    def _submit(self, pool: ThreadPoolExecutor, pending: deque, specs: Iterator, scale: float) -> None:
        nxt = next(specs, None)
        if nxt is not None:
            i, spec = nxt
            pending.append((i, spec, pool.submit(self._load, spec, scale)))
