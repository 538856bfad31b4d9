"""Importing the real lerobot library beside torch 2.13 CPU (used by interop tests, exports, benchmarks).

lerobot imports torchvision.transforms; PyPI's torchvision wheels fail to import beside the
torch 2.13 CPU wheel because two operator schemas are missing. Defining them first is enough
for the transforms lerobot uses (no detection ops are called).
"""

from __future__ import annotations

import os


def import_lerobot_dataset():
    """Return lerobot's LeRobotDataset class, offline (HF_HUB_OFFLINE=1)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    try:
        lib = torch.library.Library("torchvision", "DEF")
        lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        import_lerobot_dataset._lib = lib  # keep the registration alive
    except RuntimeError:
        pass  # already defined (a second call, or a torchvision that registers them itself)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset
