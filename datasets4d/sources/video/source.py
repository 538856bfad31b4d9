"""Video files (mp4, mkv, avi, webm, mov) through PyAV: one episode per file, or clips of `clip_seconds`.

Timestamps come from each frame's pts (variable frame rate safe), rotation metadata (the
display matrix) is applied to the pixels, and decoding runs threaded in FFmpeg plus one
background thread, so decode overlaps the writer's encoding. Egocentric human video has
no actions: embodiment ``human``. A file that cannot be decoded to its end is skipped
whole, with a message naming the file, the frame and the byte offset.

This module also holds the small helpers the other file sources share (file checksums,
episodes that report an unreadable input) and :class:`VideoReader`, which the LeRobot
source uses to decode its camera videos.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import queue
import threading
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import av
import cv2
import numpy as np

from datasets4d.errors import SourceError
from datasets4d.format.records import EpisodeData, FrameData
from datasets4d.sources.base import Source

log = logging.getLogger("datasets4d.sources.video")

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".webm", ".avi")
CAMERA = "cam0"
READER_VERSION = "video/1"
#: A forward jump longer than this seeks (to the keyframe before) instead of decoding through.
SEEK_AHEAD_S = 4.0
_ROTATE = {90: cv2.ROTATE_90_COUNTERCLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_CLOCKWISE}


# ----- helpers shared by the file sources -----------------------------------------------------


def file_sha256(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes (streamed; ~1 GB/s here), the content checksum of provenance."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def failed_episode(name: str, uri: str, checksum: str, source: str, error: SourceError) -> EpisodeData:
    """An episode whose frames raise `error`: the ingest loop skips it with that message and goes on.

    Sources yield these for one unreadable input among many (a bad file in a folder), so
    one message reports it and the other inputs of the same call still ingest.
    """

    def frames() -> Iterator[FrameData]:
        raise error
        yield  # pragma: no cover  (makes this a generator)

    return EpisodeData(
        name=name, cameras=[CAMERA], frames=frames(), fps=1.0, source=source, source_uri=uri, source_checksum=checksum
    )


# ----- decoding ---------------------------------------------------------------------------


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
        return {k: v for k, v in self.__dict__.items() if k != "path"}


@dataclass
class DecodedFrame:
    time: float  # seconds on the stream clock (pts * time_base)
    rgb: np.ndarray  # HxWx3 uint8, rotation applied
    index: int  # frames decoded since the last (re)start
    pos: int  # byte offset of the last packet sent to the decoder (-1 unknown)


def _open(path: str) -> av.container.InputContainer:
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
    with _open(path) as c:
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


class _Prefetcher:
    """Runs an iterator in a daemon thread and hands its items over a bounded queue.

    Decoding (FFmpeg and the YUV->RGB conversion release the GIL) then overlaps the
    consumer's work (encoding, writing); the queue bounds memory to `depth` frames.
    """

    def __init__(self, items: Iterator, depth: int) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(items,), daemon=True, name="d4d-decode")
        self._thread.start()

    def _run(self, items: Iterator) -> None:
        try:
            for item in items:
                if not self._put(("item", item)):
                    return
            self._put(("end", None))
        except BaseException as e:  # handed to the consumer, raised there
            self._put(("error", e))
        finally:
            close = getattr(items, "close", None)
            if close:
                close()

    def _put(self, entry: tuple) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self):
        """The next item; None at the end; re-raises an error of the producer."""
        kind, value = self._queue.get()
        if kind == "error":
            raise value
        return value if kind == "item" else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


class _Inline:
    """The `_Prefetcher` interface without a thread (prefetch=0: decode on the consumer's thread)."""

    def __init__(self, items: Iterator) -> None:
        self._items = items

    def get(self):
        return next(self._items, None)

    def close(self) -> None:
        self._items.close()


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
        self._container = _open(self.path)
        self._stream = self._container.streams.video[0]
        if threads:
            self._stream.thread_type = "AUTO"
        self._tb = self._stream.time_base
        self._prefetch = prefetch
        self._feed: _Prefetcher | _Inline | None = None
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
                    try:
                        rgb = frame.to_ndarray(format="rgb24")
                    except (ValueError, av.FFmpegError) as e:
                        raise SourceError(
                            f"{self.path}: frame {n}: unsupported pixel format {frame.format.name}: {e}"
                        ) from None
                    if rotate is not None:
                        rgb = cv2.rotate(rgb, rotate)
                    t = (
                        float(frame.pts * self._tb)
                        if frame.pts is not None
                        else self.info.start_s + n / (self.info.fps or 30.0)
                    )
                    yield DecodedFrame(t, rgb, n, pos)
                    n += 1
        except av.FFmpegError as e:
            size = self.info.file_bytes
            raise SourceError(
                f"{self.path}: decoding failed at frame {n} ({where}), byte offset {pos} of {size}: {getattr(e, 'strerror', None) or e}"
            ) from None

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
        frames = self._decode(seek_to is not None)
        self._feed = _Prefetcher(frames, self._prefetch) if self._prefetch > 0 else _Inline(frames)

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
        self._close_feed()
        self._container.close()

    def __enter__(self) -> "VideoReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def packet_times(path: str) -> list[float]:
    """Presentation times of every packet of the first video stream, sorted (demux only, no decode)."""
    with _open(path) as c:
        s = c.streams.video[0]
        tb = s.time_base
        times = []
        try:
            for p in c.demux(s):
                if p.pts is not None and p.size:
                    times.append(float(p.pts * tb))
        except av.FFmpegError as e:
            raise SourceError(f"{path}: demuxing failed after packet {len(times)}: {e}") from None
    return sorted(times)


def packet_digests(path: str, spans: list[tuple[float, float]]) -> list[str]:
    """sha256 of the compressed packets whose pts fall in each [t0, t1) span, in one demux pass.

    The content checksum of an episode stored as a time span of a shared file (LeRobot
    v3.0 packs several episodes per mp4): it changes when that episode's packets change,
    not when other episodes are appended to the file.
    """
    hashers = [hashlib.sha256() for _ in spans]
    order = sorted(range(len(spans)), key=lambda i: spans[i][0])
    starts = [spans[i][0] - 1e-6 for i in order]
    with _open(path) as c:
        s = c.streams.video[0]
        tb = s.time_base
        try:
            for p in c.demux(s):
                if p.pts is None or not p.size:
                    continue
                t = float(p.pts * tb)
                k = bisect_right(starts, t) - 1
                if k >= 0 and t < spans[order[k]][1] - 1e-6:
                    hashers[order[k]].update(bytes(p))
        except av.FFmpegError as e:
            raise SourceError(f"{path}: demuxing failed: {e}") from None
    return [h.hexdigest() for h in hashers]


# ----- the source -------------------------------------------------------------------------


def video_files(root: str | os.PathLike) -> list[Path]:
    """Video files under a folder (recursively, hidden folders skipped), in sorted path order."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        out += [Path(dirpath) / f for f in filenames if f.lower().endswith(VIDEO_SUFFIXES) and not f.startswith(".")]
    return sorted(out)


def _holds_video(root: str) -> bool:
    """Whether a video file lies anywhere under a folder (stops at the first)."""
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        if any(f.lower().endswith(VIDEO_SUFFIXES) and not f.startswith(".") for f in filenames):
            return True
    return False


def _has_images(folder: str) -> bool:
    from datasets4d.sources.images.source import IMAGE_SUFFIXES

    try:
        return any(e.name.lower().endswith(IMAGE_SUFFIXES) for e in os.scandir(folder) if e.is_file())
    except OSError:
        return False


class VideoSource(Source):
    """Video files through PyAV: one episode per file (or per clip), embodiment human, no actions.

    URI: a video file, or a folder searched recursively for video files.
    Options: clip_seconds (float: split each file into clips of this length), embodiment
    (human), threads (FFmpeg's threaded decode, on), prefetch (frames decoded ahead on a
    background thread, 8; 0 decodes on the caller's thread).
    """

    kind = "video"
    description = "mp4/mkv/avi/webm/mov files via PyAV (H.264, HEVC, AV1, VP9): pts timestamps, rotation, clips"

    def __init__(
        self,
        uri: str,
        clip_seconds: float | None = None,
        embodiment: str = "human",
        threads: bool = True,
        prefetch: int = 8,
        **options: Any,
    ) -> None:
        super().__init__(uri, **options)
        self.clip_seconds = float(clip_seconds) if clip_seconds else None
        self.embodiment = embodiment
        self.reader_options = {"threads": bool(threads), "prefetch": int(prefetch)}
        if self.clip_seconds is not None and self.clip_seconds <= 0:
            raise SourceError(f"{uri}: clip_seconds must be > 0, got {clip_seconds}")
        path = Path(uri)
        if path.is_dir():
            self.files = video_files(path)
            self.root = path
            if not self.files:
                raise SourceError(f"{uri}: folder holds no video file ({', '.join(VIDEO_SUFFIXES)})")
        elif path.is_file():
            self.files, self.root = [path], path.parent
        else:
            raise SourceError(f"{uri}: no such file or directory")

    @classmethod
    def can_read(cls, uri: str) -> bool:
        if "://" in uri:
            return False
        if os.path.isfile(uri):
            return uri.lower().endswith(VIDEO_SUFFIXES)
        if os.path.isdir(uri) and not os.path.exists(os.path.join(uri, "meta", "info.json")) and not _has_images(uri):
            return _holds_video(uri)
        return False

    def episodes(self) -> Iterator[EpisodeData]:
        for path in self.files:
            name = str(path.relative_to(self.root).with_suffix("")) if path != self.root else path.stem
            uri = str(path.resolve())
            try:
                sha = file_sha256(path)
            except OSError as e:
                yield failed_episode(name, uri, "", self.kind, SourceError(f"{path}: cannot read: {e.strerror or e}"))
                continue
            try:
                info = probe_video(path)
            except SourceError as e:
                yield failed_episode(name, uri, sha, self.kind, e)
                continue
            if self.clip_seconds is None:
                yield self._episode(name, uri, sha, info, self._whole_file(info), clip=None)
            else:
                yield from self._clips(name, uri, sha, info)

    def _episode(
        self, name: str, uri: str, sha: str, info: VideoInfo, frames: Iterator[FrameData], clip: dict | None
    ) -> EpisodeData:
        meta = {
            "reader": f"{READER_VERSION} (PyAV {av.__version__})",
            "cameras": {CAMERA: f"{os.path.basename(info.path)} video stream 0"},
            "video": info.to_meta(),
            "file_sha256": sha,
        }
        if clip:
            meta["clip"] = clip
        return EpisodeData(
            name=name,
            cameras=[CAMERA],
            frames=frames,
            fps=info.fps or 30.0,
            source=self.kind,
            source_uri=uri if clip is None else f"{uri}#t={clip['start_s']:.6f},{clip['end_s']:.6f}",
            source_checksum=sha if clip is None else f"{sha}#clip={clip['index']}/{clip['clip_seconds']:g}s",
            embodiment=self.embodiment,
            meta=meta,
        )

    def _whole_file(self, info: VideoInfo) -> Iterator[FrameData]:
        """Every frame of the file; SourceError if decoding stops short of what the container promises."""
        with VideoReader(info.path, info, **self.reader_options) as reader:
            t0 = None
            last = None
            for f in reader.frames():
                t0 = f.time if t0 is None else t0
                last = f
                yield FrameData(timestamp=f.time - t0, rgb={CAMERA: f.rgb})
            self._check_complete(info, reader.decoded, last)

    @staticmethod
    def _check_complete(info: VideoInfo, n: int, last: DecodedFrame | None) -> None:
        """SourceError when decoding ended short of the container's frame count and duration.

        Both must fall short when both are known: an edit list may hide a few indexed
        frames, but then the last frame still lies at the stream's end.
        """
        short_count = bool(info.frames) and n < info.frames
        end = info.start_s + info.duration_s
        short_time = bool(info.duration_s) and (last is None or end - last.time > 2.0 / (info.fps or 30.0) + 0.1)
        if (short_count and (short_time or not info.duration_s)) or (not info.frames and short_time):
            of = f"frame {n} of {info.frames}" if info.frames else f"frame {n}"
            at = f"{last.time:.2f} s of {end:.2f} s" if last is not None else "the start"
            raise SourceError(
                f"{info.path}: stream ends at {of}, {at} (byte offset {last.pos if last else 0} of {info.file_bytes}; truncated?)"
            )

    def _clips(self, name: str, uri: str, sha: str, info: VideoInfo) -> Iterator[EpisodeData]:
        """One episode per clip; the clips share one reader, which decodes on from clip to clip."""
        try:
            times = packet_times(info.path)
        except SourceError as e:
            yield failed_episode(name, uri, sha, self.kind, e)
            return
        if not times:
            yield failed_episode(name, uri, sha, self.kind, SourceError(f"{info.path}: no video packets"))
            return
        span = self.clip_seconds
        t_first = times[0]
        counts: dict[int, int] = {}
        for t in times:
            k = int((t - t_first + 1e-9) // span)
            counts[k] = counts.get(k, 0) + 1
        reader: VideoReader | None = None

        def clip_frames(t0: float, t1: float, index: int) -> Iterator[FrameData]:
            nonlocal reader
            if reader is None:
                reader = VideoReader(info.path, info, **self.reader_options)
            first = None
            for f in reader.read_range(t0, t1):
                first = f.time if first is None else first
                yield FrameData(timestamp=f.time - first, rgb={CAMERA: f.rgb})
            if first is None:
                raise SourceError(f"{info.path}: clip {index} ({t0:.2f}-{t1:.2f} s): no frame decoded")

        try:
            for k in sorted(counts):
                t0, t1 = t_first + k * span, t_first + (k + 1) * span
                clip = {"index": k, "clip_seconds": span, "start_s": t0, "end_s": t1, "packets": counts[k]}
                yield self._episode(f"{name}#clip{k:04d}", uri, sha, info, clip_frames(t0, t1, k), clip)
        finally:
            if reader is not None:
                reader.close()
