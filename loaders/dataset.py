"""Torch datasets of clips: ClipDataset (iterable, batched, resumable) and ClipMapDataset (map-style).

Everything that can be wrong is checked at construction (modalities, clip length, storage,
resume state), so a worker never fails on them. The facts come from a short-lived probe
process (loaders/probe.py), so this process starts no Lance threads before DataLoader
forks; workers open the dataset themselves on first read (Lance is not fork-safe).
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from torch.utils.data import DataLoader, Dataset, IterableDataset

from loaders.collate import Arena, collate, stack_samples
from loaders.errors import ClipLengthError, LoaderError, ModalityError
from loaders.mixing import EpochOrder, group_segments
from loaders.partition import dist_env, num_rank_batches, worker_batches, worker_env
from loaders.probe import EPISODE_COLUMNS, probe
from loaders.reader import PLAIN, ClipReader, ReadPlan
from loaders.sampling import build_index, clip_offsets
from loaders.shm import SLOTS_PER_WORKER, PoolControl
from loaders.state import LoaderState, fingerprint
from loaders.transforms import derive_sceneflow

# Workers reopen the dataset after the fork (reader.LazyDataset), so Lance's generic
# "not fork-safe" warning, printed at every fork once lance is imported, does not apply here.
warnings.filterwarnings("ignore", message="lance is not fork-safe")

KNOWN = ("rgb", "depth", "flow", "sceneflow", "intrinsics", "pose", "state", "action", "timestamp", "caption")


def _few(items: Sequence[Any], n: int = 5) -> str:
    return ", ".join(map(str, items[:n])) + (f" (+{len(items) - n} more)" if len(items) > n else "")


class _Clips:
    """What both dataset flavours share: validation, the clip index, the epoch order and batch reading."""

    def __init__(
        self,
        uri: str,
        modalities: Sequence[str] = ("rgb", "depth", "flow"),
        clip_len: int = 8,
        frame_step: int = 1,
        cameras: Sequence[str] | None = None,
        episodes: Sequence[int] | None = None,
        seed: int = 0,
        shuffle: bool = True,
        mix: Mapping[str, float] | None = None,
        mix_by: str = "embodiment",
        epoch_size: int | None = None,
        delta_timestamps: Mapping[str, Sequence[float]] | None = None,
        chunk: int = 0,
        flow: str = "auto",
        caption: str = "task",
        transforms: Sequence[Any] = (),
    ) -> None:
        if clip_len < 1 or frame_step < 1 or chunk < 0:
            raise LoaderError(
                f"need clip_len >= 1, frame_step >= 1 and chunk >= 0 (got {clip_len}, {frame_step}, {chunk})"
            )
        self.clip_len, self.frame_step, self.seed, self.shuffle = clip_len, frame_step, seed, shuffle
        self.transforms = list(transforms)
        self.epoch = 0
        wanted_anns = [m.split("/", 1)[0] for m in [*modalities, *(delta_timestamps or {})] if "/" in m]
        if "caption" in modalities and caption != "task":
            wanted_anns.append(caption)
        asks_flow = "flow" in modalities or "sceneflow" in modalities
        facts = probe(str(uri), wanted_anns, flow if asks_flow else None, "sceneflow" in modalities)
        self.uri, self.commit = facts["uri"], facts["commit"]
        eps = facts["episodes"]
        if episodes is not None:
            wanted = set(int(e) for e in episodes)
            missing = sorted(wanted - {e["episode"] for e in eps})
            if missing:
                raise LoaderError(f"{self.uri}: no episode(s) {_few(missing)}")
            eps = [e for e in eps if e["episode"] in wanted]
        if not eps:
            raise LoaderError(f"{self.uri}: the dataset has no episodes")
        if cameras is not None:
            present = {c for e in eps for c in e["cameras"]}
            absent = [c for c in cameras if c not in present]
            if absent:
                raise ModalityError(f"{self.uri}: no camera {_few(absent)} (cameras: {_few(sorted(present))})")

        deltas = self._frame_deltas(eps, delta_timestamps or {}, chunk)
        mods = list(
            dict.fromkeys([*modalities, *(k for k in deltas if k != "action_chunk"), *(("action",) if chunk else ())])
        )
        self.modalities = tuple(mods)
        self.offsets = clip_offsets(clip_len, frame_step)
        span = (clip_len - 1) * frame_step + 1
        self.index = build_index(eps, cameras, span)
        if len(self.index) == 0:
            longest = max(e["num_frames"] for e in eps)
            raise ClipLengthError(
                f"{self.uri}: a clip of {clip_len} frames every {frame_step} spans {span} frames, longer than every "
                f"episode (longest: {longest} frames)"
            )
        used = [e for e in eps if e["episode"] in set(self.index.episode[self.index.count > 0].tolist())]
        flow_ann = self._check_modalities(facts, used, mods, flow, caption)

        read = set(mods) | {"intrinsics", "pose"}
        if "sceneflow" in mods:
            read |= {"depth", "flow", "intrinsics"}
        self.plan = ReadPlan(
            uri=self.uri,
            index=self.index,
            modalities=tuple(sorted(read)),
            offsets=self.offsets,
            deltas=deltas,
            flow=flow_ann,
            caption=caption if "caption" in mods else None,
            tasks={e["episode"]: e["task"] or "" for e in eps} if caption == "task" and "caption" in mods else {},
        )
        self.reader = ClipReader(self.plan)

        if mix:
            labels = {e["episode"]: str(e.get(mix_by)) for e in eps}
            if mix_by not in EPISODE_COLUMNS:
                raise LoaderError(f"mix_by must be an episodes column such as embodiment or source, got {mix_by!r}")
            groups = group_segments(self.index, labels, mix)
            weights = [float(mix[g]) for g, _ in groups]
        else:
            groups, weights = [("all", np.flatnonzero(self.index.count > 0))], [1.0]
        self.order = EpochOrder(self.index, groups, weights, seed, shuffle, epoch_size)
        self.sampler_params = {
            "clip_len": clip_len,
            "frame_step": frame_step,
            "cameras": list(cameras) if cameras else None,
            "episodes": sorted(int(e) for e in episodes) if episodes is not None else None,
            "seed": seed,
            "shuffle": shuffle,
            "mix": dict(mix) if mix else None,
            "mix_by": mix_by if mix else None,
            "epoch_size": epoch_size,
            "deltas": {k: v.tolist() for k, v in deltas.items()},
        }
        self.fingerprint = fingerprint(self.uri, self.commit, self.sampler_params)

    # ----- validation ----------------------------------------------------------------------------

    @staticmethod
    def _frame_deltas(
        eps: list[dict], delta_timestamps: Mapping[str, Sequence[float]], chunk: int
    ) -> dict[str, np.ndarray]:
        """LeRobot-style delta_timestamps (seconds from the anchor frame) -> frame offsets per key."""
        out: dict[str, np.ndarray] = {}
        if delta_timestamps:
            rates = sorted({float(e["fps"]) for e in eps})
            if len(rates) != 1:
                raise LoaderError(
                    f"delta_timestamps need one frame rate, the selected episodes have {rates}; select episodes"
                )
            fps = rates[0]
            for key, dts in delta_timestamps.items():
                if key not in KNOWN and "/" not in key or key in ("flow", "sceneflow", "caption"):
                    raise LoaderError(
                        f"delta_timestamps key {key!r} is not a per-frame modality ({', '.join(PLAIN)}, rgb, ann/col)"
                    )
                frames = np.asarray(dts, np.float64) * fps
                off = np.rint(frames).astype(np.int64)
                bad = np.abs(frames - off) > 1e-4 * fps
                if bad.any() or len(off) == 0:
                    raise LoaderError(
                        f"delta_timestamps[{key!r}]: {np.asarray(dts)[bad].tolist() or dts} are not multiples of 1/{fps:g} s"
                    )
                out[key] = off
        if chunk:
            out["action_chunk"] = np.arange(chunk, dtype=np.int64)
        return out

    def _check_modalities(self, facts: dict, eps: list[dict], mods: list[str], flow: str, caption: str):
        """Raise ModalityError for anything asked that the selected episodes lack; returns the flow (ann, col)."""
        unknown = [m for m in mods if m not in KNOWN and "/" not in m]
        if unknown:
            raise ModalityError(
                f"unknown modality {_few(unknown)} (known: {', '.join(KNOWN)}, or an annotation column as NAME/COLUMN)"
            )
        anns = facts["annotations"]
        names = _few(sorted(anns)) or "none"

        def need(flag: str, what: str) -> None:
            lacking = [e["episode"] for e in eps if not e[flag]]
            if lacking:
                raise ModalityError(
                    f"{self.uri}: {what} asked for, but episode(s) {_few(lacking)} have none (select episodes or drop it)"
                )

        if "depth" in mods or "sceneflow" in mods:
            need("has_depth", "depth")
        if "pose" in mods:
            need("has_pose", "pose")
        for vec in ("state", "action"):
            if vec in mods:
                need(f"{vec}_dim", vec)
                dims = sorted({e[f"{vec}_dim"] for e in eps})
                if len(dims) > 1:
                    raise ModalityError(f"{self.uri}: {vec} has different lengths {dims} across the selected episodes")
        flow_ann = None
        if "flow" in mods or "sceneflow" in mods:
            if self.frame_step != 1 or self.clip_len < 2:
                raise LoaderError(
                    "flow / sceneflow need frame_step == 1 and clip_len >= 2 (stored flow is frame t -> t+1)"
                )
            name = facts["flow"]
            if name is None:
                what = "no flow annotation" if flow == "auto" else f"no flow annotation {flow!r}"
                raise ModalityError(f"{self.uri}: flow asked for, but the dataset has {what} (annotations: {names})")
            cols = list(anns[name]["columns"])
            flow_ann = (name, "flow" if "flow" in cols else cols[0])
            self._check_coverage(facts, name, eps)
        if "sceneflow" in mods and facts["no_intrinsics"]:
            raise ModalityError(
                f"{self.uri}: sceneflow needs intrinsics, episode(s) {_few(facts['no_intrinsics'])} have none"
            )
        for m in mods:
            if "/" in m:
                ann, col = m.split("/", 1)
                if ann not in anns or col not in anns[ann]["columns"]:
                    raise ModalityError(f"{self.uri}: no annotation column {m!r} (annotations: {names})")
                self._check_coverage(facts, ann, eps)
        if "caption" in mods and caption != "task":
            if caption not in anns:
                raise ModalityError(
                    f"{self.uri}: caption annotation {caption!r} not found (use caption='task' or one of {names})"
                )
            self._check_coverage(facts, caption, eps)
        return flow_ann

    def _check_coverage(self, facts: dict, ann: str, eps: list[dict]) -> None:
        where = {(int(e), c): int(n) for e, c, n in facts["coverage"].get(ann, [])}
        cams = set(self.index.camera_names)
        pairs = [(e, c) for e in eps for c in e["cameras"] if c in cams]
        bad = [f"{e['episode']}/{c}" for e, c in pairs if where.get((e["episode"], c), 0) < e["num_frames"]]
        if bad:
            raise ModalityError(f"{self.uri}: annotation {ann!r} does not cover episode/camera {_few(bad)}")

    # ----- reading -------------------------------------------------------------------------------

    def describe(self) -> str:
        return f"{self.uri} at commit {self.commit}"

    def read_positions(
        self, positions: np.ndarray, epoch: int, shared: bool, pool=None, token: str = ""
    ) -> dict[str, Any]:
        """The collated batch of these epoch positions (the unit every flavour reads)."""
        arena = Arena(shared, pool, token)
        group, seg, anchor = self.order.locate(positions, epoch)
        raw = self.reader.read(seg, anchor, np.empty if self.transforms else arena.empty)
        if "sceneflow" in self.modalities:
            raw["sceneflow"] = derive_sceneflow(
                raw["depth"][:, :-1],
                raw["depth"][:, 1:],
                raw["flow"],
                raw["intrinsics"][:, :-1],
                raw["intrinsics"][:, 1:],
            )
        for k in ("depth", "flow"):
            if k in raw and k not in self.modalities:
                del raw[k]
        if self.transforms:
            samples = []
            for i, p in enumerate(positions):
                s = {k: (v[i] if not isinstance(v, list) else v[i]) for k, v in raw.items()}
                rng = np.random.default_rng([self.seed, epoch, int(p)])
                for t in self.transforms:
                    s = t(s, rng)
                samples.append(s)
            raw = stack_samples(samples, arena)
        raw["position"] = np.asarray(positions, np.int64)
        if len(self.order.groups) > 1:
            raw["group"] = [self.order.group_names[g] for g in group]
        return collate(raw, arena)


def _in_worker() -> bool:
    from torch.utils.data import get_worker_info

    return get_worker_info() is not None


def _fork_unsafe() -> bool:
    """Whether this process already runs Lance's background threads (it opened a dataset itself)."""
    try:
        return any(open(f"/proc/self/task/{t}/comm").read().startswith("lance") for t in os.listdir("/proc/self/task"))
    except OSError:
        return False


def _quiet_worker() -> None:
    """One decode thread per worker: workers already use every core."""
    import cv2

    cv2.setNumThreads(1)


class ClipDataset(IterableDataset, _Clips):
    """Clips of a datasets4d dataset as a torch IterableDataset of batches (or single clips).

    Yields dicts of tensors (see the README's loaders section for keys and shapes). With
    `batch_size` set the dataset batches itself, so each rank's batch sequence is the same
    for any number of DataLoader workers; wrap it in :class:`ClipLoader` (or a DataLoader
    with batch_size=None). Ranks come from torchrun's RANK / WORLD_SIZE. Resume with
    `state_dict` / `load_state_dict` (or pass state_dict= to the constructor).
    """

    def __init__(
        self,
        uri: str,
        modalities: Sequence[str] = ("rgb", "depth", "flow"),
        clip_len: int = 8,
        frame_step: int = 1,
        cameras: Sequence[str] | None = None,
        seed: int = 0,
        *,
        batch_size: int | None = 8,
        drop_last: bool = False,
        state_dict: Mapping[str, Any] | None = None,
        **options: Any,
    ) -> None:
        _Clips.__init__(self, uri, modalities, clip_len, frame_step, cameras, seed=seed, **options)
        if batch_size is not None and batch_size < 1:
            raise LoaderError(f"batch_size must be >= 1 or None, got {batch_size}")
        self.batch_size = batch_size
        self.drop_last = drop_last
        self.start = 0
        self.pool_control: PoolControl | None = None  # set per iteration by ClipLoader
        if state_dict is not None:
            self.load_state_dict(state_dict)

    def set_epoch(self, epoch: int) -> None:
        """Start `epoch` from its beginning (the order depends on seed and epoch only)."""
        self.epoch, self.start = int(epoch), 0

    @property
    def epoch_length(self) -> int:
        """Clips in one epoch, over all ranks."""
        return len(self.order)

    def _unit(self) -> int:
        return self.batch_size or 1

    def __len__(self) -> int:
        rank, world = dist_env()
        return num_rank_batches(len(self.order), self.start, rank, world, self._unit(), self.drop_last)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        rank, world = dist_env()
        worker, num_workers = worker_env()
        shared = _in_worker()
        if shared:
            _quiet_worker()
        control = self.pool_control if shared else None
        pool = (
            control.pool(worker)
            if control is not None and len(control.issued) >= num_workers * SLOTS_PER_WORKER
            else None
        )
        for lo, hi in worker_batches(
            len(self.order), self.start, rank, world, worker, num_workers, self._unit(), self.drop_last
        ):
            batch = self.read_positions(np.arange(lo, hi), self.epoch, shared, pool, control.token if pool else "")
            yield batch if self.batch_size else _unbatch(batch)

    # ----- resumption ------------------------------------------------------------------------------

    def state_dict(self, batches: int = 0) -> dict[str, Any]:
        """The state after this rank consumed `batches` batches since the current start (all ranks in step)."""
        _, world = dist_env()
        consumed = min(len(self.order), self.start + batches * world * self._unit())
        epoch = self.epoch
        return LoaderState(epoch, consumed, self.fingerprint, self.describe()).to_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Continue from a state: its epoch, from the global position it had reached."""
        st = LoaderState.from_dict(state, self.fingerprint, self.describe(), len(self.order))
        self.epoch, self.start = st.epoch, st.consumed


def _unbatch(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: v[0] for k, v in batch.items()}


def _identity(x: Any) -> Any:
    return x


class ClipLoader(DataLoader):
    """A DataLoader over a batched ClipDataset that counts what it yields: state_dict() at any step.

    Iterating again after a partial pass continues where it stopped; a full pass moves to
    the next epoch. With reuse_buffers, workers recycle the shared memory of batches the
    trainer has dropped (loaders/shm.py) instead of zero-filling fresh memory per batch.
    The default multiprocessing context (fork on Linux) is used unless this process already
    runs Lance threads (it read a dataset itself): then forkserver.
    """

    def __init__(self, dataset: ClipDataset, num_workers: int = 2, reuse_buffers: bool = True, **kwargs: Any) -> None:
        if not isinstance(dataset, ClipDataset) or dataset.batch_size is None:
            raise LoaderError("ClipLoader needs a ClipDataset with batch_size set")
        self.reuse_buffers = reuse_buffers
        if num_workers and kwargs.get("multiprocessing_context") is None and _fork_unsafe():
            kwargs["multiprocessing_context"] = "forkserver"  # this process already runs Lance threads
        kwargs.setdefault("prefetch_factor", 2 if num_workers else None)
        super().__init__(dataset, batch_size=None, num_workers=num_workers, collate_fn=_identity, **kwargs)
        self.epoch, self.consumed = dataset.epoch, dataset.start

    def __iter__(self):
        ds: ClipDataset = self.dataset
        ds.epoch, ds.start = self.epoch, self.consumed
        if self.num_workers:
            _quiet_worker()  # no OpenCV thread pool may exist when workers fork (it does not survive a fork)
        # fresh buffer-pool control for the workers this iteration forks (see loaders/shm.py)
        ds.pool_control = PoolControl(self.num_workers) if self.num_workers and self.reuse_buffers else None
        _, world = dist_env()
        total, start, step = len(ds.order), self.consumed, world * ds.batch_size
        k = 0
        for batch in super().__iter__():
            k += 1
            self.consumed = min(total, start + k * step)
            yield batch
        self.epoch, self.consumed = self.epoch + 1, 0
        ds.epoch, ds.start = self.epoch, 0

    def state_dict(self) -> dict[str, Any]:
        """Epoch and global position reached by the batches yielded so far."""
        ds: ClipDataset = self.dataset
        return LoaderState(self.epoch, self.consumed, ds.fingerprint, ds.describe()).to_dict()

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        ds: ClipDataset = self.dataset
        ds.load_state_dict(state)
        self.epoch, self.consumed = ds.epoch, ds.start


class ClipMapDataset(Dataset, _Clips):
    """Map-style clips: item i is position i of the current epoch's order (unshuffled by default).

    Use with any sampler; items are single clips (tensors without the batch axis), so the
    DataLoader's default collate stacks them (RGB becomes contiguous NCHW there).
    """

    def __init__(
        self,
        uri: str,
        modalities: Sequence[str] = ("rgb", "depth", "flow"),
        clip_len: int = 8,
        frame_step: int = 1,
        cameras: Sequence[str] | None = None,
        seed: int = 0,
        *,
        shuffle: bool = False,
        **options: Any,
    ) -> None:
        _Clips.__init__(self, uri, modalities, clip_len, frame_step, cameras, seed=seed, shuffle=shuffle, **options)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.order)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"clip {i} outside 0..{len(self) - 1}")
        return _unbatch(self.read_positions(np.array([i % len(self)]), self.epoch, False))
