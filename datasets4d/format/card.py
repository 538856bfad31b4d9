"""What the dataset card names and records: where each table lives, an annotation table's schema, the stamps.

The card (``dataset.json``, FORMAT.md) names tables (``frames``, ``episodes``, ``summaries``
and one per annotation), describes each annotation by an entry, and stamps every commit
with a time and the code version that wrote it.
"""

from __future__ import annotations

import time
from typing import Any

import pyarrow as pa

from datasets4d.format import storage
from datasets4d.format.schema import ANNOTATIONS_DIR, EPISODES_TABLE, FRAMES_TABLE, SUMMARIES_TABLE, annotation_schema


def code_version() -> str:
    """This library's version, recorded in provenance."""
    from importlib.metadata import PackageNotFoundError, version  # only when stamping: keeps imports cheap

    try:
        return f"datasets4d {version('datasets4d')}"
    except PackageNotFoundError:
        return "datasets4d (source tree)"


def now_iso() -> str:
    """UTC time as ISO 8601, for cards and provenance."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def table_uri(dataset_uri: str, name: str) -> str:
    """URI of a table by its card name (``frames``, ``episodes``, ``summaries`` or an annotation)."""
    if name == "frames":
        return storage.join(dataset_uri, FRAMES_TABLE)
    if name == "episodes":
        return storage.join(dataset_uri, EPISODES_TABLE)
    if name == SUMMARIES_TABLE:
        return storage.join(dataset_uri, f"{SUMMARIES_TABLE}.lance")
    return storage.join(dataset_uri, ANNOTATIONS_DIR, f"{name}.lance")


def annotation_table_schema(entry: dict[str, Any]) -> pa.Schema:
    """Arrow schema of an annotation table from its card entry: key columns + binary blobs."""
    return annotation_schema({c: pa.binary() for c in entry["columns"]})
