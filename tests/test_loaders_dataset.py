"""ClipDataset / ClipMapDataset / ClipLoader on real datasets written by the real writer, against read_window."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

import datasets4d as d4d
from datasets4d.format.records import EpisodeData, FrameData
from loaders import (
    CenterCrop,
    ClipDataset,
    ClipLengthError,
    ClipLoader,
    ClipMapDataset,
    LoaderError,
    ModalityError,
    Resize,
    ResumeError,
)

GT_URI = "synthetic://tabletop?episodes=3&frames=20&seed=2&size=64x48&gt=flow,sceneflow"


@pytest.fixture(scope="module")
def gt_ds(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("ld") / "gt")
    d4d.ingest([GT_URI], path, progress=False)
    return path


def write_plain(path: str, groups: dict[str, list[int]], size=(16, 12), codec="jpeg") -> str:
    """Episodes of given embodiments and lengths: rgb encodes (episode, frame), state/action ramps, no depth."""
    ds = d4d.create_dataset(path, columns={"rgb": {"codec": codec}})
    w, h = size
    with ds.writer() as wr:
        e = 0
        for emb, lengths in groups.items():
            for n in lengths:
                frames = (
                    FrameData(
                        timestamp=t / 10,
                        rgb={"cam0": np.full((h, w, 3), (e * 16 + t) % 256, np.uint8)},
                        state=np.array([e, t], np.float32),
                        action=np.array([e, t, 1], np.float32),
                    )
                    for t in range(n)
                )
                wr.add(
                    EpisodeData(
                        name=f"e{e}",
                        cameras=["cam0"],
                        frames=frames,
                        fps=10,
                        source=emb,
                        source_uri=f"mem://{e}",
                        embodiment=emb,
                        task=f"task {e}",
                    )
                )
                e += 1
    return path


@pytest.fixture(scope="module")
def plain_ds(tmp_path_factory) -> str:
    return write_plain(str(tmp_path_factory.mktemp("ld") / "plain"), {"robot": [12, 9, 15, 6], "human": [10, 7]})


def positions(ds_iter) -> list[int]:
    return [int(p) for b in ds_iter for p in b["position"]]


def test_batches_match_read_window(gt_ds):
    ds = ClipDataset(
        gt_ds, modalities=("rgb", "depth", "flow", "state", "action", "caption"), clip_len=4, batch_size=5, seed=3
    )
    ref = d4d.open_dataset(gt_ds)
    b = next(iter(ds))
    assert b["rgb"].shape == (5, 4, 3, 48, 64) and b["rgb"].dtype == torch.uint8
    assert b["depth"].shape == (5, 4, 1, 48, 64) and b["flow"].shape == (5, 3, 2, 48, 64)
    assert b["intrinsics"].shape == (5, 4, 3, 3) and b["pose"].shape == (5, 4, 4, 4) and b["state"].shape == (5, 4, 5)
    tasks = {e["episode"]: e["task"] for e in ref.episodes()}
    for i in range(5):
        e, f = int(b["episode"][i]), b["frame"][i].numpy()
        assert np.array_equal(f, np.arange(f[0], f[0] + 4))
        w = ref.read_window(e, "cam0", int(f[0]), 4, ["rgb", "depth", "intrinsics", "pose", "state", "flow.gt/flow"])
        assert np.array_equal(b["rgb"][i].permute(0, 2, 3, 1).numpy(), w["rgb"])
        assert np.array_equal(b["depth"][i, :, 0].numpy(), w["depth"])
        flow = w["flow.gt/flow"][:3]
        assert np.array_equal(b["flow_valid"][i, :, 0].numpy(), np.isfinite(flow).all(-1))
        assert np.allclose(b["flow"][i].permute(0, 2, 3, 1).numpy(), np.nan_to_num(flow))
        assert np.allclose(b["intrinsics"][i].numpy(), w["intrinsics"]) and np.allclose(
            b["state"][i].numpy(), w["state"]
        )
        assert b["caption"][i] == tasks[e]


def test_sceneflow_derived_on_read_matches_ground_truth(gt_ds):
    ds = ClipDataset(gt_ds, modalities=("sceneflow",), clip_len=3, batch_size=4, seed=0)
    ref = d4d.open_dataset(gt_ds)
    b = next(iter(ds))
    assert "depth" not in b and "flow" not in b  # read to derive it, not returned
    errs = []
    for i in range(4):
        e, f = int(b["episode"][i]), int(b["frame"][i, 0])
        gt = ref.read_window(e, "cam0", f, 2, ["sceneflow.gt/sceneflow"])["sceneflow.gt/sceneflow"]
        got = b["sceneflow"][i].permute(0, 2, 3, 1).numpy()
        ok = b["sceneflow_valid"][i, :, 0].numpy() & np.isfinite(gt).all(-1)
        assert ok.mean() > 0.8
        errs.append(np.linalg.norm(got - gt, axis=-1)[ok])
    err = np.concatenate(errs)
    assert np.median(err) < 2e-3 and np.percentile(err, 90) < 1e-2  # metres; depth16 + flow16 quantisation


def test_same_order_for_any_worker_count_and_epoch(plain_ds):
    ds = ClipDataset(plain_ds, modalities=("rgb",), clip_len=3, batch_size=4, seed=5)
    a = positions(ds)
    assert sorted(a) == list(range(ds.epoch_length))
    frames0 = [b["frame"].tolist() for b in ds]
    ds.set_epoch(1)
    assert [b["frame"].tolist() for b in ds] != frames0
    ds.set_epoch(0)
    assert [b["frame"].tolist() for b in ds] == frames0


def test_every_rank_and_worker_together_read_the_epoch_once(plain_ds, monkeypatch):
    """Ranks from torchrun's environment; workers simulated via get_worker_info (real workers: see the fork test)."""
    import loaders.dataset as mod

    seen = []
    for rank in range(3):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "3")
        ds = ClipDataset(plain_ds, modalities=("rgb",), clip_len=2, batch_size=2, seed=1)
        for worker in range(2):
            monkeypatch.setattr(mod, "worker_env", lambda w=worker: (w, 2))
            for b in ds:
                seen += [(int(e), int(f)) for e, f in zip(b["episode"], b["frame"][:, -1])]
    everything = {(e["episode"], a) for e in d4d.open_dataset(plain_ds).episodes() for a in range(1, e["num_frames"])}
    assert len(seen) == len(set(seen)) == len(everything) and set(seen) == everything


def test_exact_resumption_and_elastic_world_size(plain_ds, monkeypatch):
    def global_batches(world, batch, state=None, stop=None):
        """Global batches (ranks concatenated) from `state`; optionally stop after `stop` per rank."""
        per_rank = []
        for r in range(world):
            monkeypatch.setenv("RANK", str(r))
            monkeypatch.setenv("WORLD_SIZE", str(world))
            ds = ClipDataset(plain_ds, modalities=("state",), clip_len=2, batch_size=batch, seed=9, state_dict=state)
            loader = ClipLoader(ds, num_workers=0)
            got = []
            for b in loader:
                got.append(b["position"].tolist())
                if stop is not None and len(got) == stop:
                    break
            per_rank.append((got, loader.state_dict()))
        steps = max(len(g) for g, _ in per_rank)
        return [sum((g[k] for g, _ in per_rank if k < len(g)), []) for k in range(steps)], per_rank[0][1]

    full, _ = global_batches(2, 4)
    head, state = global_batches(2, 4, stop=3)
    assert head == full[:3] and state["consumed"] == 24
    tail, _ = global_batches(2, 4, state)
    assert tail == full[3:]
    elastic, _ = global_batches(4, 2, state)  # same global batch of 8 on 4 ranks
    assert elastic == full[3:]
    other, _ = global_batches(3, 2, state)  # another global batch: the same remaining clips, once each
    assert sorted(sum(other, [])) == sorted(sum(full[3:], []))


def test_state_dict_of_another_dataset_or_sampler_is_refused(plain_ds, gt_ds):
    ds = ClipDataset(plain_ds, modalities=("rgb",), clip_len=2, batch_size=2)
    state = ds.state_dict(batches=1)
    with pytest.raises(ResumeError, match="another dataset"):
        ClipDataset(gt_ds, modalities=("rgb",), clip_len=2, batch_size=2, state_dict=state)
    with pytest.raises(ResumeError):
        ClipDataset(plain_ds, modalities=("rgb",), clip_len=3, batch_size=2, state_dict=state)
    ClipDataset(
        plain_ds, modalities=("rgb", "state"), clip_len=2, batch_size=5, state_dict=state
    )  # modalities/batch may change


def test_mixing_meets_the_ratios_over_an_epoch(plain_ds):
    ds = ClipDataset(
        plain_ds,
        modalities=("state",),
        clip_len=2,
        batch_size=7,
        seed=2,
        mix={"robot": 0.7, "human": 0.3},
        epoch_size=200,
    )
    groups = [g for b in ds for g in b["group"]]
    assert len(groups) == 200 and groups.count("robot") == 140 and groups.count("human") == 60
    first = groups[:100]
    assert 20 <= first.count("human") <= 40  # spread through the epoch, not in blocks


def test_action_chunks_and_delta_timestamps_pad_at_episode_edges(plain_ds):
    ds = ClipMapDataset(
        plain_ds,
        modalities=("state",),
        clip_len=1,
        chunk=4,
        delta_timestamps={"state": [-0.2, -0.1, 0.0]},
        episodes=[3],
    )  # 6 frames
    assert len(ds) == 6
    first, last = ds[0], ds[5]
    assert first["state_is_pad"].tolist() == [True, True, False]
    assert first["state"][:, 1].tolist() == [0, 0, 0]  # clamped to the first frame
    assert last["action_chunk"].shape == (4, 3) and last["action_chunk_is_pad"].tolist() == [False, True, True, True]
    assert last["action_chunk"][:, 1].tolist() == [5, 5, 5, 5]
    mid = ds[1]
    assert mid["action_chunk"][:, 1].tolist() == [1, 2, 3, 4] and not mid["action_chunk_is_pad"].any()


def test_resize_and_crop_keep_intrinsics_consistent(gt_ds):
    """A 3D point projects to the same place in the transformed image as the transformed pixel of its projection."""
    plain = ClipMapDataset(gt_ds, modalities=("rgb", "depth"), clip_len=2)
    tr = ClipMapDataset(
        gt_ds, modalities=("rgb", "depth"), clip_len=2, transforms=[Resize(96, 128), CenterCrop(80, 100)]
    )
    a, b = plain[3], tr[3]
    assert b["rgb"].shape == (2, 3, 80, 100) and b["depth"].shape == (2, 1, 80, 100)
    K0, K1 = a["intrinsics"][0].double().numpy(), b["intrinsics"][0].double().numpy()
    P = np.array([0.05, -0.02, 1.3])
    p0, p1 = K0 @ P, K1 @ P
    u0, v0 = p0[:2] / p0[2]
    u1, v1 = p1[:2] / p1[2]
    assert np.allclose([u1, v1], [(u0 + 0.5) * 2 - 0.5 - 14, (v0 + 0.5) * 2 - 0.5 - 8])
    # depth resampled without mixing: its values are a subset of the original ones
    assert set(np.unique(b["depth"].numpy())) <= set(np.unique(a["depth"].numpy()))


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"modalities": ("rgb", "depth")}, ModalityError, "depth asked for"),
        ({"modalities": ("rgb", "flow")}, ModalityError, "no flow annotation"),
        ({"modalities": ("rgb", "lidar")}, ModalityError, "unknown modality"),
        ({"modalities": ("rgb", "mask.gt/dynamic")}, ModalityError, "no annotation column"),
        ({"clip_len": 40}, ClipLengthError, "longer than every episode"),
        ({"cameras": ["wrist"]}, ModalityError, "no camera"),
        ({"mix": {"robot": 1, "alien": 1}}, LoaderError, "no clips"),
    ],
)
def test_bad_requests_fail_at_construction(plain_ds, kwargs, error, match):
    kwargs = {"modalities": ("rgb",), **kwargs}
    with pytest.raises(error, match=match):
        ClipDataset(plain_ds, **kwargs)


def test_missing_dataset_fails_at_construction(tmp_path):
    with pytest.raises(d4d.D4DError, match="does not exist"):
        ClipDataset(str(tmp_path / "nothing"), modalities=("rgb",))


WORKER_SCRIPT = textwrap.dedent("""
    import json, sys
    from loaders import ClipDataset, ClipLoader
    uri = sys.argv[1]
    out = {}
    for workers in (2, 0):  # workers first: forked before this process opens Lance itself
        ds = ClipDataset(uri, modalities=("rgb", "depth", "flow"), clip_len=4, batch_size=3, seed=4)
        loader = ClipLoader(ds, num_workers=workers)  # default multiprocessing context: fork
        out[workers] = [[b["position"].tolist(), b["frame"].tolist(), int(b["rgb"].float().sum())] for b in loader]
        again = [b["frame"].tolist() for b in loader]  # second epoch through fresh workers
        out[f"{workers}_epoch1"] = again
    print(json.dumps(out))
""")


def test_two_workers_under_fork_give_the_same_batches(gt_ds):
    """Real DataLoader workers forked from a process that has not opened Lance: same batches as no workers."""
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}
    out = subprocess.run(
        [sys.executable, "-c", WORKER_SCRIPT, gt_ds], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["0"] == res["2"] and len(res["0"]) == 17  # 3 x 17 clips, last batch of 2
    assert res["0_epoch1"] == res["2_epoch1"] != [f for _, f, _ in res["0"]]
