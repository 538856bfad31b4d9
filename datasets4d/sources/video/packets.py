"""The compressed packets of a video stream, demuxed without decoding: their times and span checksums."""

from __future__ import annotations

import hashlib
from bisect import bisect_right

import av

from datasets4d.errors import SourceError
from datasets4d.sources.video.probe import open_video


def packet_times(path: str) -> list[float]:
    """Presentation times of every packet of the first video stream, sorted (demux only, no decode)."""
    with open_video(path) as c:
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
    with open_video(path) as c:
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
