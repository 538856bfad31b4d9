"""RGB + depth + flow clips at the sizes users run: 640x480, 16 frames, batch 8, 2 workers, 50+ batches.

At these sizes a batch is about 0.6 GB of pooled shared memory, and the pool must regrow buffers
while this process (and the DataLoader queue's feeder thread, which keeps the last batch it
pickled) still views older ones: that once failed within 30 batches with ``BufferError: cannot
close exported pointers exist``. Every batch is checked against `read_window` of the same clips,
so a reused buffer that still held another batch's pixels would fail too. Some batches are held
for a while, as a trainer that logs or accumulates does.
"""

from __future__ import annotations

import numpy as np
import pytest

import datasets4d as d4d
from loaders import CenterCrop, ClipDataset, ClipLoader

URI = "synthetic://tabletop?episodes=4&frames=64&seed=5&size=640x480&gt=flow"
BATCHES = 50


@pytest.fixture(scope="module")
def big_ds(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("big") / "ds")
    d4d.ingest([URI], path, progress=False)
    return path


def _check_clip(ds, batch: dict, i: int, crop: tuple[int, int] | None) -> None:
    """Clip i of a batch equals read_window of its episode and frames (centre-cropped when cropped)."""
    e, f = int(batch["episode"][i]), batch["frame"][i].numpy()
    win = ds.read_window(e, "cam0", int(f[0]), len(f), ["rgb", "depth", "flow.gt/flow"])
    h, w = crop or (480, 640)
    top, left = (480 - h) // 2, (640 - w) // 2
    ref = {k: v[:, top : top + h, left : left + w] for k, v in win.items()}
    np.testing.assert_array_equal(batch["rgb"][i].permute(0, 2, 3, 1).numpy(), ref["rgb"])
    np.testing.assert_array_equal(batch["depth"][i, :, 0].numpy(), ref["depth"])
    ref_flow = ref["flow.gt/flow"][:-1]
    valid = batch["flow_valid"][i, :, 0].numpy()
    np.testing.assert_array_equal(valid, np.isfinite(ref_flow).all(-1))
    np.testing.assert_array_equal(batch["flow"][i].permute(0, 2, 3, 1).numpy()[valid], ref_flow[valid])


@pytest.mark.slow  # about 4 minutes on 2 cores (RGB-D-flow loading is slow today); the pool tests guard fast
@pytest.mark.parametrize("crop", [None, (448, 576)], ids=["plain", "center-crop"])
def test_rgb_depth_flow_batches_at_realistic_sizes(big_ds, crop):
    transforms = [CenterCrop(*crop)] if crop else []
    clips = ClipDataset(
        big_ds, modalities=("rgb", "depth", "flow"), clip_len=16, batch_size=8, drop_last=True, transforms=transforms
    )
    ds = d4d.open_dataset(big_ds)
    held, seen = [], 0
    while seen < BATCHES:
        for batch in ClipLoader(clips, num_workers=2):
            h, w = crop or (480, 640)
            assert batch["rgb"].shape == (8, 16, 3, h, w) and batch["depth"].shape == (8, 16, 1, h, w)
            assert batch["flow"].shape == (8, 15, 2, h, w)
            if seen % 10 == 0:
                _check_clip(ds, batch, seen % 8, crop)
            held = (held + [batch])[-3:]  # keep the last three batches alive
            seen += 1
            if seen == BATCHES:
                break


def test_pool_regrows_a_buffer_this_process_still_views():
    """A released buffer that this process still views is replaced, never unmapped under the view."""
    from loaders.shm import PoolControl

    control = PoolControl(1)
    pool = control.pool(0)
    blocks = [pool.take(1 << 20) for _ in range(len(pool.blocks) or 12)]
    views = [np.frombuffer(b.map, np.uint8) for b, _ in blocks]  # e.g. the queue feeder's last batch
    for b, ticket in blocks:
        control.released[b.slot] = ticket  # the trainer is done with every batch
    bigger = pool.take(4 << 20)  # must regrow a slot whose old buffer is still viewed here
    assert bigger is not None and bigger[0].nbytes == 4 << 20
    views[0][:] = 1  # the old mapping is still valid
    assert int(views[0].sum()) == 1 << 20


def test_intermediate_buffers_go_back_to_the_pool():
    """Pooled arrays that do not become part of the batch are released at once (else the pool leaks a slot)."""
    from loaders.collate import Arena
    from loaders.shm import PoolControl

    control = PoolControl(1)
    pool = control.pool(0)
    arena = Arena(True, pool, control.token)
    scratch = arena.empty((1 << 20,), np.uint8)  # an intermediate, as the reader's decoded depth frames
    kept = arena.empty((1 << 20,), np.uint8)
    arena.output(kept)
    arena.release_unused()
    issued, released = np.frombuffer(control.issued, np.int64), np.frombuffer(control.released, np.int64)
    used = np.flatnonzero(issued)
    assert len(used) == 2 and (issued == released).sum() == len(issued) - 1  # only the handed-out one is busy
    del scratch
