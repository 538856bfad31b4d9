"""The format leaf: version, table schemas, records, row layout, storage URIs, atomic card writes, locks.

Imports nothing else of the project but `datasets4d.errors` (see ARCHITECTURE.md).
"""

from datasets4d.format.records import AnnotationSpec, EpisodeData, FrameData
from datasets4d.format.schema import (
    ANNOTATION_KEYS,
    ANNOTATIONS_DIR,
    BLOB_COLUMNS,
    CARD_NAME,
    EMBODIMENTS,
    EPISODES_SCHEMA,
    EPISODES_TABLE,
    FORMAT_MAJOR,
    FORMAT_VERSION,
    FRAMES_SCHEMA,
    FRAMES_TABLE,
    SUMMARIES_TABLE,
    annotation_schema,
    check_major,
)

__all__ = [
    "ANNOTATIONS_DIR",
    "ANNOTATION_KEYS",
    "AnnotationSpec",
    "BLOB_COLUMNS",
    "CARD_NAME",
    "EMBODIMENTS",
    "EPISODES_SCHEMA",
    "EPISODES_TABLE",
    "EpisodeData",
    "FORMAT_MAJOR",
    "FORMAT_VERSION",
    "FRAMES_SCHEMA",
    "FRAMES_TABLE",
    "FrameData",
    "SUMMARIES_TABLE",
    "annotation_schema",
    "check_major",
]
