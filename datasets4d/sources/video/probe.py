"""Opening a video file and reading what its first video stream says about itself (:class:`VideoInfo`)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import av

from datasets4d.errors import SourceError


@dataclass(frozen=True)
class VideoInfo:
    """What a video stream says about itself (display size: after rotation)."""

    path: str
    container: str
    codec: str
    pix_fmt: str
    width: int
    height: int
    rotation: int  # degrees counter-clockwise applied to decoded frames (display matrix)
    fps: float  # nominal (average) frame rate; 0 when unknown
    time_base: str
    frames: int  # frame count from the container index; 0 when unknown
    start_s: float  # time of the first frame on the stream clock
    duration_s: float  # 0 when unknown
    file_bytes: int

    def to_meta(self) -> dict[str, Any]:
        """The fields for an episode's provenance (all but the path)."""
        return {k: v for k, v in self.__dict__.items() if k != "path"}


def open_video(path: str) -> av.container.InputContainer:
    """The container of a video file; SourceError naming the file (and its size) if it cannot be opened."""
    size = os.path.getsize(path) if os.path.exists(path) else -1
    try:
        return av.open(path, metadata_errors="ignore")
    except FileNotFoundError:
        raise SourceError(f"{path}: no such file") from None
    except (av.FFmpegError, OSError, ValueError) as e:
        why = getattr(e, "strerror", None) or str(e)
        raise SourceError(
            f"{path}: cannot read the container ({size} bytes; truncated or not a video?): {why}"
        ) from None


def _rotation(frame: av.VideoFrame) -> int:
    """The display rotation of a frame, snapped to a multiple of 90 degrees (counter-clockwise)."""
    try:
        deg = float(frame.rotation or 0)
    except (AttributeError, ValueError):
        return 0
    return int(round(deg / 90.0)) * 90 % 360


def probe_video(path: str | os.PathLike) -> VideoInfo:
    """Read a video's stream parameters and decode its first frame (for rotation); SourceError if unreadable."""
    path = str(path)
    with open_video(path) as c:
        if not c.streams.video:
            raise SourceError(f"{path}: no video stream ({len(c.streams)} stream(s) of other kinds)")
        s = c.streams.video[0]
        ctx = s.codec_context
        try:
            first = next(c.decode(s))
        except StopIteration:
            raise SourceError(f"{path}: the video stream holds no decodable frame") from None
        except av.FFmpegError as e:
            raise SourceError(f"{path}: cannot decode the first frame ({ctx.name}): {e}") from None
        rot = _rotation(first)
        w, h = (first.height, first.width) if rot in (90, 270) else (first.width, first.height)
        fps = float(s.average_rate or s.guessed_rate or 0)
        duration = float(s.duration * s.time_base) if s.duration else (c.duration / 1e6 if c.duration else 0.0)
        return VideoInfo(
            path=path,
            container=c.format.name,
            codec=ctx.name,
            pix_fmt=first.format.name,
            width=w,
            height=h,
            rotation=rot,
            fps=fps,
            time_base=str(s.time_base),
            frames=int(s.frames or 0),
            start_s=float(first.time or 0.0),
            duration_s=duration,
            file_bytes=os.path.getsize(path),
        )
