"""Checkpoints that a kill can never corrupt, and the check that one belongs to the current config.

A checkpoint is serialised to memory, written to a temporary file beside its target,
fsynced, then renamed over the target (and the folder fsynced): at every instant the
target is either the previous complete checkpoint or the new complete one. Everything is
stored as tensors and plain Python values, so loading uses torch's `weights_only` mode.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any, Mapping

import torch

from trainers.errors import CheckpointError

FORMAT = "datasets4d-trainer-checkpoint"
VERSION = 1
CHUNK = 1 << 20
CHECKPOINT = "checkpoints/last.pt"  # in a run folder: the training state a run resumes from
MODEL = "model.pt"  # in a run folder: the inference model (config and weights)


def _write_all(f, data: bytes) -> None:
    """Write in 1 MiB chunks (a kill can land between any two)."""
    for i in range(0, len(data), CHUNK):
        f.write(data[i : i + CHUNK])


def write_atomic(path: str | Path, data: bytes) -> None:
    """Replace `path` with `data` atomically: tmp + fsync + rename + fsync of the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.tmp.*"):  # left by a writer that was killed
        stale.unlink(missing_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            _write_all(f, data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> None:
    """Serialise `state` (tensors and plain values) and write it atomically."""
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **state}, buf)
    write_atomic(path, buf.getvalue())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint; CheckpointError if it is absent, truncated or not ours."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint to resume from (run once without --resume)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated / foreign files
        raise CheckpointError(
            f"{path}: not a readable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a datasets4d trainer checkpoint")
    if state.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint version {state.get('version')}, this trainer reads version {VERSION}"
        )
    return state


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_differences(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """Dotted keys whose values differ between two config dicts, as 'key: saved -> current'."""
    a, b = _flatten(saved), _flatten(current)
    return [
        f"{k}: {a.get(k, '(absent)')!r} -> {b.get(k, '(absent)')!r}"
        for k in sorted(set(a) | set(b))
        if a.get(k) != b.get(k)
    ]


def check_compatible(path: str | Path, state: Mapping[str, Any], kind: str, fingerprint: Mapping[str, Any]) -> None:
    """CheckpointError naming the differing keys when a checkpoint was written by another config."""
    if state.get("kind") != kind:
        raise CheckpointError(f"{path}: a {state.get('kind')} checkpoint, cannot resume {kind} training from it")
    diff = config_differences(state.get("fingerprint_config", {}), fingerprint)
    if diff:
        more = f" (+{len(diff) - 3} more)" if len(diff) > 3 else ""
        raise CheckpointError(
            f"{path}: written by another config ({'; '.join(diff[:3])}{more}); "
            "resume with the checkpoint's config or train into a new --out folder"
        )
