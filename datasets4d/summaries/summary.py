"""Per-episode summaries computed while writing, so statistics never need to read frame blobs.

Two producers:

* :class:`EpisodeSummary`, fed every frame by the EpisodeWriter at ingest: frame count,
  state/action moments and quantile sketches, depth range/validity/sketch, RGB channel
  histograms per camera, and summaries of the annotations a source delivers with its frames
  (e.g. the synthetic ``flow.gt``). Stored as JSON in ``episodes.summary``.
* :func:`summarize_annotation`, called by the annotate engine once per (episode, camera) it
  writes; stored in the ``summaries`` table (episode, annotation, summary JSON).

Everything here is mergeable across episodes (sums, counts, min/max, sketches, word counts),
so ``d4d stats`` combines summaries and never averages per-episode quantiles.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from typing import Any

import numpy as np

from datasets4d.summaries.sketch import QuantileSketch, VectorSketch

#: Pixels are subsampled to about this many columns for pixel statistics (cheap at ingest).
PIXEL_COLUMNS = 80
#: A frame whose mean flow magnitude is below this many pixels counts as still.
STILL_FLOW_PX = 0.5
WORD = re.compile(r"[a-z0-9']+")


def _stride(width: int) -> int:
    return max(1, int(width) // PIXEL_COLUMNS)


class VectorMoments:
    """Mergeable count / sum / sum of squares / min / max of a vector stream."""

    def __init__(self) -> None:
        self.n = 0
        self.sum: np.ndarray | None = None
        self.sumsq: np.ndarray | None = None
        self.min: np.ndarray | None = None
        self.max: np.ndarray | None = None

    def add(self, v: np.ndarray) -> None:
        v = np.asarray(v, np.float64).ravel()
        if self.sum is None or self.sum.shape != v.shape:
            self.n, self.sum, self.sumsq, self.min, self.max = 0, np.zeros_like(v), np.zeros_like(v), v.copy(), v.copy()
        self.n += 1
        self.sum += v
        self.sumsq += v * v
        np.minimum(self.min, v, out=self.min)
        np.maximum(self.max, v, out=self.max)

    def to_dict(self) -> dict[str, Any] | None:
        if not self.n:
            return None
        return {
            "n": self.n,
            "sum": self.sum.tolist(),
            "sumsq": self.sumsq.tolist(),
            "min": self.min.tolist(),
            "max": self.max.tolist(),
        }


class VectorSummary:
    """Moments plus per-dimension quantile sketches of a state or action stream."""

    def __init__(self) -> None:
        self.moments = VectorMoments()
        self.sketch = VectorSketch()

    def add(self, v) -> None:
        self.moments.add(v)
        self.sketch.add(v)

    def to_dict(self) -> dict[str, Any] | None:
        out = self.moments.to_dict()
        if out is not None:
            out["sketch"] = self.sketch.to_list()
        return out


class ChannelHistogram:
    """Exact 256-bin histograms of the R, G, B values of (subsampled) uint8 images."""

    def __init__(self) -> None:
        self.counts = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        img = np.asarray(rgb)
        s = _stride(img.shape[1])
        sub = img[::s, ::s].reshape(-1, img.shape[-1])[:, :3]
        for c in range(3):
            self.counts[c] += np.bincount(sub[:, c].astype(np.uint8), minlength=256)
        self.frames += 1

    def to_dict(self) -> dict[str, Any]:
        from datasets4d.summaries.sketch import _encode_counts

        return {"frames": self.frames, "counts": [_encode_counts(c) for c in self.counts]}


class DepthSummary:
    """Validity, range, mean and a quantile sketch of depth maps (metres; 0/NaN = invalid)."""

    def __init__(self) -> None:
        self.pixels = 0
        self.valid = 0
        self.sum = 0.0
        self.frames = 0
        self.sketch = QuantileSketch()

    def add(self, depth: np.ndarray) -> None:
        d = np.asarray(depth, np.float32)
        s = _stride(d.shape[1] if d.ndim > 1 else d.size)
        d = d[::s, ::s] if d.ndim > 1 else d
        valid = d[np.isfinite(d) & (d > 0)]
        self.frames += 1
        self.pixels += d.size
        self.valid += valid.size
        if valid.size:
            self.sum += float(valid.sum(dtype=np.float64))
            self.sketch.add(valid)

    def to_dict(self) -> dict[str, Any]:
        ok = self.valid > 0
        sketch = self.sketch.to_dict()  # folds in buffered values, so min/max below are final
        return {
            "frames": self.frames,
            "valid_fraction": self.valid / self.pixels if self.pixels else 0.0,
            "min_m": self.sketch.min if ok else None,
            "max_m": self.sketch.max if ok else None,
            "mean_m": self.sum / self.valid if ok else None,
            "pixels": self.pixels,
            "valid_pixels": self.valid,
            "sketch": sketch,
        }


class FlowSummary:
    """Magnitude distribution, validity and motion of optical flow (pixels; NaN = invalid).

    motion_score = 100 · mean |flow| / image diagonal: percent of the diagonal moved per
    frame, comparable across resolutions; near 0 means a static clip. (Here the diagonal is
    that of the frames given; `d4d stats` recomputes the score with the episode's own
    resolution, since the annotate engine hands over spatially thinned frames.)
    """

    def __init__(self) -> None:
        self.frames = 0
        self.pixels = 0
        self.valid = 0
        self.sum = 0.0
        self.still_frames = 0
        self.diagonal = 0.0
        self.sketch = QuantileSketch()

    def add(self, flow: np.ndarray) -> None:
        f = np.asarray(flow, np.float32)
        h, w = f.shape[:2]
        self.diagonal = float(np.hypot(w, h))
        s = _stride(w)
        f = f[::s, ::s]
        mag = np.hypot(f[..., 0], f[..., 1])
        mag = mag[np.isfinite(mag)]
        self.frames += 1
        self.pixels += f.shape[0] * f.shape[1]
        self.valid += mag.size
        if mag.size:
            self.sum += float(mag.sum(dtype=np.float64))
            self.sketch.add(mag)
            self.still_frames += bool(mag.mean() < STILL_FLOW_PX)

    def to_dict(self) -> dict[str, Any]:
        mean = self.sum / self.valid if self.valid else None
        return {
            "frames": self.frames,
            "valid_fraction": self.valid / self.pixels if self.pixels else 0.0,
            "mean_px": mean,
            "motion_score": None if mean is None or not self.diagonal else 100.0 * mean / self.diagonal,
            "still_frames": self.still_frames,
            "diagonal_px": self.diagonal,
            "pixels": self.pixels,
            "valid_pixels": self.valid,
            "sum_px": self.sum,
            "sketch": self.sketch.to_dict(),
        }


class SceneFlowSummary:
    """Magnitude distribution (metres) and validity of scene flow."""

    def __init__(self) -> None:
        self.frames = self.pixels = self.valid = 0
        self.sum = 0.0
        self.sketch = QuantileSketch()

    def add(self, sf: np.ndarray) -> None:
        a = np.asarray(sf, np.float32)
        s = _stride(a.shape[1])
        a = a[::s, ::s]
        mag = np.linalg.norm(a, axis=-1)
        mag = mag[np.isfinite(mag)]
        self.frames += 1
        self.pixels += a.shape[0] * a.shape[1]
        self.valid += mag.size
        if mag.size:
            self.sum += float(mag.sum(dtype=np.float64))
            self.sketch.add(mag)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "valid_fraction": self.valid / self.pixels if self.pixels else 0.0,
            "mean_m": self.sum / self.valid if self.valid else None,
            "pixels": self.pixels,
            "valid_pixels": self.valid,
            "sketch": self.sketch.to_dict(),
        }


class MaskSummary:
    """Fraction of pixels marked dynamic."""

    def __init__(self) -> None:
        self.frames = self.pixels = self.dynamic = 0

    def add(self, mask: np.ndarray) -> None:
        m = np.asarray(mask)
        self.frames += 1
        self.pixels += m.size
        self.dynamic += int(np.count_nonzero(m))

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "pixels": self.pixels,
            "dynamic_pixels": self.dynamic,
            "dynamic_fraction": self.dynamic / self.pixels if self.pixels else 0.0,
        }


class CaptionSummary:
    """Caption count, length in words and word counts (consecutive repeats counted once)."""

    def __init__(self) -> None:
        self.frames = 0
        self.captions: list[str] = []

    def add(self, text: str | None) -> None:
        self.frames += 1
        if text and (not self.captions or self.captions[-1] != text):
            self.captions.append(text)

    def to_dict(self) -> dict[str, Any]:
        words = [WORD.findall(c.lower()) for c in self.captions]
        return {
            "frames": self.frames,
            "captions": len(self.captions),
            "lengths": {str(k): v for k, v in sorted(Counter(len(w) for w in words).items())},
            "words": dict(Counter(x for w in words for x in w)),
            "samples": self.captions[:3],
        }


class PoseSummary:
    """Valid poses and the camera's travelled path length (metres)."""

    def __init__(self) -> None:
        self.frames = self.valid = 0
        self.path_m = 0.0
        self._last: np.ndarray | None = None

    def add(self, pose: np.ndarray) -> None:
        p = np.asarray(pose, np.float64).reshape(-1)
        self.frames += 1
        if p.size >= 16 and np.all(np.isfinite(p[:16])):
            t = p[:16].reshape(4, 4)[:3, 3]
            self.valid += 1
            if self._last is not None:
                self.path_m += float(np.linalg.norm(t - self._last))
            self._last = t

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "valid_fraction": self.valid / self.frames if self.frames else 0.0,
            "path_m": self.path_m,
        }


def caption_text(value: Any) -> str | None:
    """Caption text from a decoded value: str, bytes, a 0-d/1-element string array or JSON."""
    if value is None:
        return None
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "US" and value.size:
            value = value.ravel()[0]
        elif value.dtype == np.uint8:
            value = value.tobytes()
        elif value.dtype == object and value.size:
            value = value.ravel()[0]
        else:
            return None
    if isinstance(value, (bytes, bytearray)):
        value = bytes(value).rstrip(b"\0").decode("utf-8", "replace")  # fixed-size buffers are NUL-padded
    if not isinstance(value, str):
        return None
    text = value.strip()
    if text.startswith("{"):  # a structured caption record: its "text" (or "caption"), else its string fields
        try:
            obj = json.loads(text)
            main = obj.get("text") or obj.get("caption")
            text = (
                main if isinstance(main, str) else " ".join(str(v) for v in obj.values() if isinstance(v, str)) or text
            )
        except ValueError:
            pass
    return text or None


class AnnotationSummary:
    """Incremental summary of one annotation kind over an episode's frames."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.frames = 0
        self._acc = {
            "flow": FlowSummary,
            "sceneflow": SceneFlowSummary,
            "depth": DepthSummary,
            "mask": MaskSummary,
            "caption": CaptionSummary,
            "pose": PoseSummary,
        }.get(kind, lambda: None)()

    def add(self, columns: dict[str, Any]) -> None:
        """Fold in one frame's decoded columns (column name -> array or text)."""
        self.frames += 1
        acc = self._acc
        if acc is None:
            return
        value = _pick(self.kind, columns)
        if isinstance(acc, CaptionSummary):
            acc.add(caption_text(value))
        elif value is not None:
            acc.add(value)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind, "frames": self.frames}
        if self._acc is not None:
            out.update(self._acc.to_dict())
            out["frames"] = self.frames
        return out


def _pick(kind: str, columns: dict[str, Any]) -> Any:
    """The column of a frame's outputs that carries the kind's main quantity."""
    preferred = {
        "flow": "flow",
        "sceneflow": "sceneflow",
        "depth": "depth",
        "mask": "dynamic",
        "caption": "caption",
        "pose": "pose",
    }
    if preferred[kind] in columns:
        return columns[preferred[kind]]
    for name, v in columns.items():
        if kind == "caption" and (isinstance(v, (str, bytes)) or (isinstance(v, np.ndarray) and v.dtype.kind in "USO")):
            return v
        if kind == "mask" and "mask" in name:
            return v
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            if (kind == "flow" and v.ndim == 3 and v.shape[-1] == 2) or (
                kind == "sceneflow" and v.ndim == 3 and v.shape[-1] == 3
            ):
                return v
            if (kind == "depth" and v.ndim == 2) or (kind == "pose" and v.size == 16):
                return v
    return None


def annotation_kind(name: str) -> str:
    """The kind (family) of an annotation name ``FAMILY.METHOD[@VARIANT]``."""
    return name.split("@", 1)[0].split(".", 1)[0]


class EpisodeSummary:
    """Accumulates an episode's frames into a small JSON-able summary (see the module docstring).

    `add(frame, depth)` receives the first camera's depth; RGB and source-delivered
    annotations are summarised for every camera the frame carries.
    """

    def __init__(self) -> None:
        self.frames = 0
        self.state = VectorSummary()
        self.action = VectorSummary()
        self.depth = DepthSummary()
        self.rgb: dict[str, ChannelHistogram] = {}
        self.annotations: dict[str, AnnotationSummary] = {}

    def add(self, frame, depth: np.ndarray | None) -> None:
        """Fold in one frame: its state/action vectors, depth map, images and annotations."""
        self.frames += 1
        if frame.state is not None:
            self.state.add(frame.state)
        if frame.action is not None:
            self.action.add(frame.action)
        if depth is not None:
            self.depth.add(depth)
        for cam, img in (frame.rgb or {}).items():
            if img is not None:
                self.rgb.setdefault(cam, ChannelHistogram()).add(img)
        for name, per_cam in (frame.annotations or {}).items():
            acc = self.annotations.setdefault(name, AnnotationSummary(annotation_kind(name)))
            for cols in per_cam.values():
                acc.add(cols)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"frames": self.frames, "state": self.state.to_dict(), "action": self.action.to_dict()}
        if self.depth.pixels:
            out["depth"] = self.depth.to_dict()
        if self.rgb:
            out["rgb"] = {cam: h.to_dict() for cam, h in self.rgb.items()}
        if self.annotations:
            out["annotations"] = {name: a.to_dict() for name, a in self.annotations.items()}
        return out


def summarize_annotation(kind: str, frames: list[dict[str, np.ndarray]]) -> dict[str, Any]:
    """Per-episode summary of one annotation's decoded outputs (e.g. flow magnitude, depth range).

    Called by the annotation engine once per (episode, camera) it writes; the result is stored
    in the `summaries` table so `d4d stats` never reads annotation blobs. `frames` holds one
    dict per frame, column name -> decoded array (captions may be str or bytes).
    """
    acc = AnnotationSummary(kind)
    for cols in frames:
        acc.add(cols)
    return acc.to_dict()


# ----- the `summaries` table (written by the annotate engine) ------------------------------


def summaries_schema():
    """Arrow schema of the ``summaries`` table: one row per (episode, annotation) (as datasets4d.annotate writes it).

    A reader also accepts an optional ``camera`` column (one row per episode, annotation and camera).
    """
    import pyarrow as pa

    return pa.schema(
        [
            pa.field("episode", pa.int64(), nullable=False),
            pa.field("annotation", pa.string(), nullable=False),
            pa.field("summary", pa.string()),  # JSON from summarize_annotation
        ]
    )


def read_summaries(ds) -> dict[tuple[int, str], list[dict[str, Any]]]:
    """Annotation summaries by (episode, annotation name), from the ``summaries`` table.

    The table is ``DS/summaries.lance`` pinned by ``card.tables.summaries`` (it holds only
    metadata). Rows of annotations no longer in the card are ignored; a repeated
    (episode, annotation, camera) keeps its last row (a re-run after a failure).
    """
    import lance

    from datasets4d.format import storage
    from datasets4d.format.schema import SUMMARIES_TABLE

    version = ds.card.get("tables", {}).get(SUMMARIES_TABLE)
    if version is None:
        return {}
    uri = ds.table_uri(SUMMARIES_TABLE)
    try:
        tbl = lance.dataset(uri, version=version, storage_options=storage.storage_options()).to_table()
    except (OSError, ValueError):
        return {}
    cols = tbl.to_pydict()
    cams = cols.get("camera") or [None] * tbl.num_rows
    known = ds.annotations()
    latest: dict[tuple[int, str, Any], str] = {}
    for e, a, c, s in zip(cols["episode"], cols["annotation"], cams, cols["summary"]):
        if a in known and s:
            latest[(e, a, c)] = s
    out: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for (e, a, c), s in latest.items():
        try:
            out.setdefault((e, a), []).append({**json.loads(s), "camera": c})
        except ValueError:
            continue  # an unreadable row only loses that row's statistics
    return out
