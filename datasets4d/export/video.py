"""Writing frames to an MP4 (H.264 through PyAV) with exact frame timestamps (pts = index / fps)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np


class Mp4Writer:
    """H.264 yuv420p MP4 writer; frames of odd size are padded by edge replication."""

    def __init__(self, path: str, width: int, height: int, fps: float, crf: int = 18, gop: int = 16) -> None:
        import av

        self.width, self.height = width + width % 2, height + height % 2
        self.container = av.open(str(path), mode="w")
        rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream("libx264", rate=rate)
        self.stream.width, self.stream.height = self.width, self.height
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = 1 / rate
        self.stream.options = {"crf": str(crf), "g": str(gop), "bf": "0", "preset": "veryfast"}
        self.count = 0

    def add(self, rgb: np.ndarray) -> None:
        """Write an RGB frame (HxWx3 uint8; padded to even size)."""
        import av

        img = np.ascontiguousarray(rgb[..., :3], dtype=np.uint8)
        h, w = img.shape[:2]
        if (w, h) != (self.width, self.height):
            img = np.pad(img, ((0, self.height - h), (0, self.width - w), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(img, format="rgb24")
        frame.pts = self.count
        self.count += 1
        for pkt in self.stream.encode(frame):
            self.container.mux(pkt)

    def add_luma(self, y: np.ndarray) -> None:
        """Write a single-channel uint8 image as the luma plane (chroma neutral), full range.

        Readers recover the values from the decoded Y plane (or from any RGB conversion that
        honours the full-range flag: R = G = B = Y).
        """
        import av

        img = np.asarray(y, np.uint8)
        h, w = img.shape
        if (w, h) != (self.width, self.height):
            img = np.pad(img, ((0, self.height - h), (0, self.width - w)), mode="edge")
        chroma = np.full((self.height // 2, self.width), 128, np.uint8)  # U then V, each (h/2) x (w/2)
        frame = av.VideoFrame.from_ndarray(np.concatenate([img, chroma]), format="yuv420p")
        frame.color_range = 2  # AVCOL_RANGE_JPEG: full 0-255 luma
        frame.pts = self.count
        self.count += 1
        for pkt in self.stream.encode(frame):
            self.container.mux(pkt)

    def close(self) -> None:
        """Flush the encoder and close the file."""
        for pkt in self.stream.encode():
            self.container.mux(pkt)
        self.container.close()

    def __enter__(self) -> "Mp4Writer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
