"""Loader arithmetic without storage: permutations, clip index, rank/worker partition, mixing counts."""

from __future__ import annotations

import numpy as np
import pytest

from loaders.mixing import EpochOrder, allocate
from loaders.partition import num_rank_batches, rank_batches, worker_batches
from loaders.sampling import build_index, clip_offsets
from loaders.shuffle import derive_key, permute


@pytest.mark.parametrize("n", [1, 2, 3, 7, 64, 1000, 4097])
def test_permutation_is_a_bijection(n):
    p = permute(np.arange(n), n, derive_key(3, 1))
    assert sorted(p.tolist()) == list(range(n))


def test_permutation_depends_on_key_only():
    n = 5000
    a = permute(np.arange(n), n, derive_key(0, 0))
    assert np.array_equal(a, permute(np.arange(n), n, derive_key(0, 0)))
    assert np.array_equal(a[100:200], permute(np.arange(100, 200), n, derive_key(0, 0)))  # pointwise
    b = permute(np.arange(n), n, derive_key(0, 1))
    assert (a != b).mean() > 0.99
    assert abs(np.corrcoef(np.arange(n), a)[0, 1]) < 0.05  # shuffled, not a shifted identity


def _episodes(lengths, cams=("cam0",)):
    out, row = [], 0
    for e, n in enumerate(lengths):
        out.append(
            {
                "episode": e,
                "cameras": list(cams),
                "num_frames": n,
                "row_offset": row,
                "widths": [8] * len(cams),
                "heights": [6] * len(cams),
            }
        )
        row += n * len(cams)
    return out


def test_clip_index_matches_brute_force():
    lengths = [5, 1, 12, 8, 3]
    clip_len, step = 3, 2
    span = (clip_len - 1) * step + 1
    idx = build_index(_episodes(lengths, ("a", "b")), None, span)
    brute = [(e, c, a) for e, n in enumerate(lengths) for c in (0, 1) for a in range(span - 1, n)]
    seg, anchor = idx.locate(np.arange(len(idx)))
    got = list(zip(idx.episode[seg].tolist(), idx.camera[seg].tolist(), anchor.tolist()))
    assert got == brute
    frames = anchor[:, None] + clip_offsets(clip_len, step)[None]
    assert frames.min() >= 0 and (frames.max(1) == anchor).all()
    rows = idx.rows(seg, frames)  # frame-major rows, cameras interleaved
    e, c = idx.episode[seg], idx.camera_pos[seg]
    starts = np.cumsum([0] + [n * 2 for n in lengths])[e]
    assert np.array_equal(rows, starts[:, None] + frames * 2 + c[:, None])


@pytest.mark.parametrize("drop_last", [False, True])
def test_ranks_times_workers_cover_the_epoch_exactly_once(drop_last):
    total, batch = 103, 4
    for world in (1, 2, 3):
        for workers in (1, 2, 3):
            seen = [
                p
                for r in range(world)
                for w in range(workers)
                for lo, hi in worker_batches(total, 0, r, world, w, workers, batch, drop_last)
                for p in range(lo, hi)
            ]
            expected = (total // (world * batch)) * world * batch if drop_last else total
            assert sorted(seen) == list(range(expected))
            for r in range(world):
                assert num_rank_batches(total, 0, r, world, batch, drop_last) == len(
                    list(rank_batches(total, 0, r, world, batch, drop_last))
                )


def test_worker_split_keeps_the_rank_order():
    total, batch = 50, 3
    ranked = list(rank_batches(total, 7, 1, 2, batch, False))
    for workers in (1, 2, 4):
        per = [list(worker_batches(total, 7, 1, 2, w, workers, batch, False)) for w in range(workers)]
        # DataLoader takes batches round-robin from the workers
        merged = [per[k % workers][k // workers] for k in range(len(ranked))]
        assert merged == ranked


def test_allocate_is_exact():
    c = allocate([0.7, 0.3], 101)
    assert c.sum() == 101 and c.tolist() == [71, 30]
    assert allocate([1, 1, 1], 10).sum() == 10


def test_mixed_epoch_meets_ratios_and_cycles_small_groups():
    idx = build_index(_episodes([10] * 6), None, 3)  # 8 clips per episode
    groups = [("robot", np.array([0, 1, 2, 3, 4])), ("human", np.array([5]))]
    order = EpochOrder(idx, groups, [0.7, 0.3], seed=1, shuffle=True, epoch_size=100)
    g, seg, anchor = order.locate(np.arange(100), epoch=0)
    assert (g == 0).sum() == 70 and (g == 1).sum() == 30
    human = list(zip(seg[g == 1].tolist(), anchor[g == 1].tolist()))
    assert len(set(human)) == 8  # its 8 clips, each used before any repeats (30 = 3 x 8 + 6)
    from collections import Counter

    assert sorted(Counter(human).values()) == [3, 3, 4, 4, 4, 4, 4, 4]
    g2, _, _ = order.locate(np.arange(100), epoch=1)
    assert not np.array_equal(g, g2)
