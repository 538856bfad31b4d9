"""The ``summaries`` table: one row of annotation statistics per (episode, annotation), written by the annotate engine.

The table is ``DS/summaries.lance`` pinned by ``card.tables.summaries`` (it holds only
metadata); each row's summary is the JSON of
:func:`datasets4d.summaries.annotation.summarize_annotation`.
"""

from __future__ import annotations

import json
from typing import Any

import lance
import pyarrow as pa

from datasets4d.core.dataset import Dataset
from datasets4d.core.fragments import rows_to_fragments
from datasets4d.format import storage
from datasets4d.format.card import table_uri
from datasets4d.format.schema import SUMMARIES_TABLE


def summaries_schema() -> pa.Schema:
    """Arrow schema of the ``summaries`` table: one row per (episode, annotation), as the annotate engine writes it.

    A reader also accepts an optional ``camera`` column (one row per episode, annotation and camera).
    """
    return pa.schema(
        [
            pa.field("episode", pa.int64(), nullable=False),
            pa.field("annotation", pa.string(), nullable=False),
            pa.field("summary", pa.string()),  # JSON from summarize_annotation
        ]
    )


def summary_fragments(uri: str, rows: list[dict]) -> list:
    """Uncommitted fragments of ``summaries`` rows (episode, annotation, summary JSON) of the dataset at `uri`."""
    return rows_to_fragments(rows, table_uri(uri, SUMMARIES_TABLE), summaries_schema())


def read_summaries(ds: Dataset) -> dict[tuple[int, str], list[dict[str, Any]]]:
    """Annotation summaries of a dataset by (episode, annotation name), from its ``summaries`` table.

    Rows of annotations no longer in the card are ignored; a repeated (episode, annotation,
    camera) keeps its last row (a re-run after a failure).
    """
    version = ds.card.get("tables", {}).get(SUMMARIES_TABLE)
    if version is None:
        return {}
    uri = ds.table_uri(SUMMARIES_TABLE)
    try:
        tbl = lance.dataset(uri, version=version, storage_options=storage.storage_options()).to_table()
    except (OSError, ValueError):
        return {}
    cols = tbl.to_pydict()
    cams = cols.get("camera") or [None] * tbl.num_rows
    known = ds.annotations()
    latest: dict[tuple[int, str, Any], str] = {}
    for e, a, c, s in zip(cols["episode"], cols["annotation"], cams, cols["summary"]):
        if a in known and s:
            latest[(e, a, c)] = s
    out: dict[tuple[int, str], list[dict[str, Any]]] = {}
    for (e, a, c), s in latest.items():
        try:
            out.setdefault((e, a), []).append({**json.loads(s), "camera": c})
        except ValueError:
            continue  # an unreadable row only loses that row's statistics
    return out
