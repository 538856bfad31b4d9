"""The exporter interface: what a plugin of the entry-point group ``datasets4d.exporters`` implements."""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Any, ClassVar

from datasets4d.core.dataset import Dataset
from datasets4d.errors import D4DError
from datasets4d.summaries.annotation import annotation_kind
from datasets4d.util.plugins import EXPORTERS, Plugins, load

ENTRY_POINT_GROUP = EXPORTERS


class ExportError(D4DError):
    """An export that cannot be done as asked (names the reason)."""


class Exporter(abc.ABC):
    """Base class of exporters: one target layout, written into a fresh folder.

    A plugin sets `name` and `description`, implements `export` and registers itself under the
    entry-point group ``datasets4d.exporters``; `d4d export --format NAME` then offers it.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""

    @abc.abstractmethod
    def export(self, ds: Dataset, out: Path, episodes: list[dict], **options: Any) -> dict:
        """Write `episodes` (rows of the episodes table) of `ds` into the empty folder `out`; returns a report.

        `options` are the ``d4d export`` options (``progress``, and those given such as ``shard_size``,
        ``flow``, ``depth``, ``crf``); an exporter ignores the ones it does not use.
        """


def load_exporters() -> Plugins:
    """Installed exporters by format name, from the ``datasets4d.exporters`` entry points."""
    return load(ENTRY_POINT_GROUP, Exporter)


def find_annotation(ds: Dataset, kind: str, name: str | None) -> str | None:
    """The annotation to export for a kind: `name` (checked to be one of that kind), else the first; None if none."""
    names = [n for n, e in ds.annotations().items() if (e.get("kind") or annotation_kind(n)) == kind]
    if name is not None:
        if name not in names:
            raise ExportError(f"{ds.uri}: no {kind} annotation {name!r} (has: {', '.join(names) or 'none'})")
        return name
    return names[0] if names else None


def progress_bar(progress: bool, episodes: list[dict], fmt: str) -> Any:
    """A tqdm bar over the camera frames of `episodes` (``export FMT``), or None without progress."""
    if not progress:
        return None
    from tqdm import tqdm

    total = sum(r["num_frames"] * len(r["cameras"]) for r in episodes)
    return tqdm(total=total, desc=f"export {fmt}", unit="frame", leave=False)
