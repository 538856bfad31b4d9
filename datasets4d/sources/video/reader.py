"""Decoding a video file's first stream in presentation order, with seeking: :class:`VideoReader`.

Decoding runs threaded in FFmpeg plus one background thread, so it overlaps the writer's
encoding; rotation metadata (the display matrix) is applied to the pixels. The video and
LeRobot sources read their camera videos with it.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Iterable, Iterator

import av
import cv2
import numpy as np

from datasets4d.errors import SourceError
from datasets4d.sources.video.prefetch import Inline, Prefetcher, prefetched
from datasets4d.sources.video.probe import VideoInfo, open_video, probe_video

#: A forward jump longer than this seeks (to the keyframe before) instead of decoding through.
SEEK_AHEAD_S = 4.0
_ROTATE = {90: cv2.ROTATE_90_COUNTERCLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_CLOCKWISE}


@dataclass
class DecodedFrame:
    """One decoded frame: its time, its RGB pixels and where in the file it came from."""

    time: float  # seconds on the stream clock (pts * time_base)
    rgb: np.ndarray  # HxWx3 uint8, rotation applied
    index: int  # frames decoded since the last (re)start
    pos: int  # byte offset of the last packet sent to the decoder (-1 unknown)


class VideoReader:
    """Sequential reader of a file's first video stream, in presentation order, with seeking.

    `read_range` yields the frames of a time span and `read_nearest` the frame nearest each
    of a list of times; consecutive calls continue decoding where the last one stopped and
    seek (to the keyframe before) only when asked to go back or far ahead.
    """

    def __init__(
        self, path: str | os.PathLike, info: VideoInfo | None = None, threads: bool = True, prefetch: int = 8
    ) -> None:
        self.path = str(path)
        self.info = info or probe_video(self.path)
        self._container = open_video(self.path)
        self._stream = self._container.streams.video[0]
        if threads:
            self._stream.thread_type = "AUTO"
        self._tb = self._stream.time_base
        self._prefetch = prefetch
        self._feed: Prefetcher | Inline | None = None
        self._peeked: DecodedFrame | None = None
        self._last_time = -math.inf  # time of the last frame handed out
        self.exhausted = False
        self.broken = False
        self.seeked = False
        self.decoded = 0  # frames decoded since the last (re)start
        self._started = False

    # ----- low level ---------------------------------------------------------------------

    def _decode(self, after_seek: bool) -> Iterator[DecodedFrame]:
        rotate = _ROTATE.get(self.info.rotation)
        c, s = self._container, self._stream
        n, pos = 0, -1
        where = "after a seek" if after_seek else "from the start"
        try:
            for packet in c.demux(s):
                if packet.pos is not None and packet.pos >= 0:
                    pos = packet.pos
                for frame in packet.decode():
                    if frame.is_corrupt:
                        if after_seek and n == 0:
                            continue  # leading pictures of an open GOP after a seek: before the target anyway
                        raise SourceError(f"{self.path}: frame {n} ({where}) decoded corrupt (byte offset ~{pos})")
                    yield DecodedFrame(self._time(frame, n), self._rgb(frame, n, rotate), n, pos)
                    n += 1
        except av.FFmpegError as e:
            size = self.info.file_bytes
            raise SourceError(
                f"{self.path}: decoding failed at frame {n} ({where}), byte offset {pos} of {size}: "
                f"{getattr(e, 'strerror', None) or e}"
            ) from None

    def _rgb(self, frame: av.VideoFrame, n: int, rotate: int | None) -> np.ndarray:
        try:
            rgb = frame.to_ndarray(format="rgb24")
        except (ValueError, av.FFmpegError) as e:
            raise SourceError(f"{self.path}: frame {n}: unsupported pixel format {frame.format.name}: {e}") from None
        return cv2.rotate(rgb, rotate) if rotate is not None else rgb

    def _time(self, frame: av.VideoFrame, n: int) -> float:
        if frame.pts is not None:
            return float(frame.pts * self._tb)
        return self.info.start_s + n / (self.info.fps or 30.0)

    def _restart(self, seek_to: float | None) -> None:
        self._close_feed()
        self._peeked = None
        self.exhausted = self.broken = False
        self.decoded = 0
        if seek_to is None and self._started:
            seek_to = self.info.start_s  # the container has been read: back to its start
        self._started = True
        if seek_to is not None:
            self._container.seek(max(0, int(seek_to / self._tb)), stream=self._stream, backward=True, any_frame=False)
            self.seeked = True
        self._feed = prefetched(self._decode(seek_to is not None), self._prefetch)

    def _next(self) -> DecodedFrame | None:
        if self._peeked is not None:
            f, self._peeked = self._peeked, None
            return f
        if self._feed is None or self.exhausted:
            return None
        try:
            f = self._feed.get()
        except BaseException:
            self._close_feed()  # the decode thread has ended; a later read seeks past the damage
            self.broken = True
            raise
        if f is None:
            self.exhausted = True
        else:
            self.decoded += 1
        return f

    def _unread(self, f: DecodedFrame) -> None:
        self._peeked = f

    def _position(self, t: float, eps: float) -> None:
        """Make the next frames start at or before time t (decoding on, or seeking)."""
        if self._feed is None:
            near_start = t <= self.info.start_s + SEEK_AHEAD_S and not self.broken
            self._restart(None if near_start else t)
            return
        nxt = self._next()
        if nxt is None:
            if t > self._last_time + eps:
                return  # at the end already
            self._restart(t)
            return
        self._unread(nxt)
        if nxt.time > t + eps or t - nxt.time > SEEK_AHEAD_S:
            self._restart(t)

    # ----- reading -----------------------------------------------------------------------

    def frames(self) -> Iterator[DecodedFrame]:
        """Every frame from the start of the stream, in order."""
        self._restart(None)
        while (f := self._next()) is not None:
            self._last_time = f.time
            yield f

    def read_range(self, t0: float, t1: float, eps: float = 1e-6) -> Iterator[DecodedFrame]:
        """Frames with t0 <= time < t1 (stream clock), in order; the first frame after stays unread."""
        self._position(t0, eps)
        while (f := self._next()) is not None:
            if f.time < t0 - eps:
                continue
            if f.time >= t1 - eps:
                self._unread(f)
                return
            self._last_time = f.time
            yield f

    def read_nearest(self, times: Iterable[float], tolerance: float) -> Iterator[DecodedFrame]:
        """For each time (non-decreasing), the decoded frame nearest to it; SourceError beyond `tolerance`."""
        times = list(times)
        if not times:
            return
        self._position(times[0] - tolerance, tolerance)
        cur = self._next()
        for i, t in enumerate(times):
            while cur is not None:
                nxt = self._next()
                if nxt is None or abs(nxt.time - t) > abs(cur.time - t):
                    if nxt is not None:
                        self._unread(nxt)
                    break
                cur = nxt
            if cur is None or abs(cur.time - t) > tolerance:
                got = "the stream ends" if cur is None else f"nearest frame at {cur.time:.4f} s"
                raise SourceError(f"{self.path}: no frame within {tolerance:g} s of t={t:.4f} s (request {i}; {got})")
            self._last_time = cur.time
            yield cur

    def _close_feed(self) -> None:
        if self._feed is not None:
            self._feed.close()
            self._feed = None

    def close(self) -> None:
        """Stop decoding and close the file."""
        self._close_feed()
        self._container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
