"""Reading exported MP4 files back in tests: RGB frames, and the Y plane of 8-bit depth videos."""

from __future__ import annotations

import numpy as np


def read_mp4(path: str) -> np.ndarray:
    """All frames of a video as [T, H, W, 3] uint8 (for tests and checks)."""
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def read_mp4_luma(path: str) -> np.ndarray:
    """The Y plane of every frame as [T, H, W] uint8 (how 8-bit depth videos are read)."""
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="yuv420p")[: f.height] for f in c.decode(video=0)])
