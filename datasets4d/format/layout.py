"""Row layout of the `frames` table (FORMAT.md): episodes in order, frames in order, cameras interleaved.

The one formula for a frame's row, used by the dataset's reads and by the loaders' clip index.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

Index = TypeVar("Index", int, np.ndarray)


def frame_row(row_offset: Index, frame: Index, num_cameras: Index, camera_pos: Index) -> Index:
    """Row of (episode, camera, frame): ``row_offset + frame * num_cameras + camera_pos`` (ints or arrays)."""
    return row_offset + frame * num_cameras + camera_pos
