"""Streaming loaders: clip sampling, shuffling, partitioning, resumption, decoding and collation into torch batches.

from loaders import ClipDataset, ClipLoader
ds = ClipDataset("/data/ds", modalities=("rgb", "depth", "flow"), clip_len=8, batch_size=8, seed=0)
loader = ClipLoader(ds, num_workers=2)
for batch in loader: ...            # batch["rgb"]: uint8 [B,T,3,H,W]; loader.state_dict() at any step
"""

from loaders.dataset import ClipDataset, ClipLoader, ClipMapDataset
from loaders.errors import ClipLengthError, LoaderError, ModalityError, ResumeError, StorageError
from loaders.transforms import CenterCrop, Crop, RandomCrop, Resize, derive_sceneflow, to_float

__all__ = [
    "CenterCrop",
    "ClipDataset",
    "ClipLengthError",
    "ClipLoader",
    "ClipMapDataset",
    "Crop",
    "LoaderError",
    "ModalityError",
    "RandomCrop",
    "Resize",
    "ResumeError",
    "StorageError",
    "derive_sceneflow",
    "to_float",
]
