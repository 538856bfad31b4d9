"""A montage PNG of one rendered tabletop frame, for looking at the synthetic scenes.

``python -m datasets4d.testing.preview [seed] [out.png]`` renders frame 18 of a 20-frame
episode of the seed (0) and writes rgb | depth | flow | object id to out.png
(/tmp/tabletop_preview.png).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from datasets4d.sources.synthetic.render import TabletopFrame, render_episode
from datasets4d.util.colorize import flow_to_rgb


def save_preview(frame: TabletopFrame, path: str) -> None:
    """Write an rgb | depth | flow | object-id montage PNG of one frame."""
    d = frame.depth
    d8 = (255 * (d.max() - d) / max(float(d.max() - d.min()), 1e-6)).astype(np.uint8)
    depth_rgb = cv2.cvtColor(cv2.applyColorMap(d8, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    ids = (frame.object_id.astype(np.int32) * 47 % 256).astype(np.uint8)
    id_rgb = cv2.cvtColor(cv2.applyColorMap(ids, cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    id_rgb[frame.dynamic] = id_rgb[frame.dynamic] // 2 + 127
    montage = np.concatenate([frame.rgb, depth_rgb, flow_to_rgb(frame.flow), id_rgb], axis=1)
    cv2.imwrite(path, cv2.cvtColor(montage, cv2.COLOR_RGB2BGR))


def main(argv: list[str]) -> None:
    """Render the episode of the seed in argv[0] and write the preview of its frame 18 to argv[1]."""
    episode = render_episode(int(argv[0]) if argv else 0, num_frames=20)
    print(episode.task)
    for frame in episode.frames:
        if frame.index == 18:
            save_preview(frame, argv[1] if len(argv) > 1 else "/tmp/tabletop_preview.png")


if __name__ == "__main__":
    main(sys.argv[1:])
