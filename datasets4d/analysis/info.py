"""`d4d info`: what a dataset holds, from the card and the episodes table only (no blobs)."""

from __future__ import annotations

from collections import Counter
from typing import Any

from datasets4d.core.dataset import Dataset


def dataset_info(ds: Dataset) -> dict[str, Any]:
    """Summary of a dataset: format, counts, cameras, columns and codecs, sources, annotations."""
    eps = ds.episodes_table().select(["source", "embodiment", "num_frames", "duration_s", "cameras"]).to_pylist()
    sources = Counter(e["source"] for e in eps)
    frames_by_source = Counter()
    for e in eps:
        frames_by_source[e["source"]] += e["num_frames"]
    return {
        "uri": ds.uri,
        "format_version": ds.card["format_version"],
        "commit": ds.version,
        "episodes": len(eps),
        "frames": ds.num_frames,
        "rows": ds.num_rows,
        "hours": round(sum(e["duration_s"] for e in eps) / 3600, 4),
        "cameras": ds.cameras(),
        "columns": ds.card["columns"],
        "embodiments": dict(Counter(e["embodiment"] for e in eps)),
        "sources": {s: {"episodes": n, "frames": frames_by_source[s]} for s, n in sources.items()},
        "annotations": {
            name: {"kind": a["kind"], "columns": a["columns"], "provenance": a.get("provenance", {})}
            for name, a in ds.annotations().items()
        },
        "updated_at": ds.card.get("updated_at"),
    }
