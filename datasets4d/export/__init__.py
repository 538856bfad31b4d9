"""Exports of a dataset into other training layouts: LeRobot v3, WebDataset shards, RynnWorld-4D.

An exporter is a class with `name`, `description` and
``export(ds, out: Path, episodes: list[dict], **options) -> dict``; the built-in ones are
also registered under the entry-point group ``datasets4d.exporters``, where a user's
package can add its own. :func:`export` writes into a hidden sibling folder and renames it
into place when the export succeeded, so OUT never holds half an export.
"""

from __future__ import annotations

import os
import shutil
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError

ENTRY_POINT_GROUP = "datasets4d.exporters"
BUILTIN = {
    "lerobot": "datasets4d.export.lerobot:LeRobotExporter",
    "webdataset": "datasets4d.export.webdataset:WebDatasetExporter",
    "rynnworld4d": "datasets4d.export.rynnworld4d:RynnWorld4DExporter",
}


class ExportError(D4DError):
    """An export that cannot be done as asked (names the reason)."""


def exporter_names() -> list[str]:
    """Installed export formats (entry points and the built-in ones)."""
    return sorted({ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)} | set(BUILTIN))


def exporter_class(fmt: str) -> type:
    """The exporter class of a format: an entry point of that name, else the built-in one."""
    import importlib

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == fmt:
            return ep.load()
    if fmt not in BUILTIN:
        raise ExportError(f"unknown export format {fmt!r} (installed: {', '.join(exporter_names())})")
    module, attr = BUILTIN[fmt].split(":")
    return getattr(importlib.import_module(module), attr)


def select_episodes(ds: Dataset, episodes: list[int] | None) -> list[dict[str, Any]]:
    """Episode rows to export, in episode order (all by default)."""
    rows = ds.episodes()
    if episodes is None:
        return rows
    by_id = {r["episode"]: r for r in rows}
    missing = [e for e in episodes if e not in by_id]
    if missing:
        raise ExportError(f"{ds.uri}: no episode(s) {missing} (dataset has {len(rows)} episodes)")
    return [by_id[e] for e in sorted(set(episodes))]


def _check_out(ds: Dataset, out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ExportError(f"{out} is not empty; choose an empty folder or pass --overwrite to replace its contents")
        ds_path = Path(ds.uri).resolve() if "://" not in ds.uri else None
        if (out / "dataset.json").exists() or (ds_path and (ds_path == out or out in ds_path.parents)):
            raise ExportError(f"{out} holds a datasets4d dataset; refusing to overwrite it")


def export(
    ds: Dataset, fmt: str, out: str, overwrite: bool = False, episodes: list[int] | None = None, **options: Any
) -> dict:
    """Export `ds` (or some episodes) to folder `out` in format `fmt`; returns the exporter's report."""
    cls = exporter_class(fmt)
    out_path = Path(out).expanduser().resolve()
    _check_out(ds, out_path, overwrite)
    rows = select_episodes(ds, episodes)
    if not rows:
        raise ExportError(f"{ds.uri}: the dataset is empty; nothing to export")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.parent / f".{out_path.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        report = cls().export(ds, tmp, rows, **options)
        if out_path.exists():
            shutil.rmtree(out_path)
        os.replace(tmp, out_path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"format": fmt, "out": str(out_path), "episodes": len(rows), **report}
