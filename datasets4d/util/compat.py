"""Import shims for torchvision beside torch 2.13 CPU: what lerobot and transformers need to import.

PyPI's torchvision wheels fail to import beside the torch 2.13 CPU wheel because two operator
schemas are missing (see ENVIRONMENT.md). Defining them first is enough for what is used
here (transforms, RAFT; no detection ops are called). lerobot imports torchvision.transforms;
transformers imports torchvision when it is present.
"""

from __future__ import annotations

import os
from typing import Any

_TORCHVISION_OPS: Any = None  # the torch.library.Library that defines them (kept alive), or False


def register_torchvision_ops() -> None:
    """Define torchvision's nms and qnms operator schemas once per process (nothing if they exist)."""
    global _TORCHVISION_OPS
    if _TORCHVISION_OPS is not None:
        return
    import torch

    try:
        lib = torch.library.Library("torchvision", "DEF")
        lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
        _TORCHVISION_OPS = lib  # the registration lives as long as this object
    except RuntimeError:
        _TORCHVISION_OPS = False  # already defined (a torchvision that registers them itself)


def import_lerobot_dataset():
    """Return lerobot's LeRobotDataset class, offline (HF_HUB_OFFLINE=1)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    register_torchvision_ops()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset
