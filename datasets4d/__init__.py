"""datasets4d: one sharded 4D format (Lance) for manipulation video, with ingest, annotation and loaders.

Core API::

    import datasets4d as d4d
    ds = d4d.create_dataset("/data/ds")                 # or d4d.open_dataset("s3://bucket/ds")
    d4d.ingest(["synthetic://tabletop?episodes=2"], "/data/ds")
    win = ds.read_window(episode=0, camera="cam0", start=0, length=16, columns=["rgb", "depth"])
    d4d.verify("/data/ds").ok
"""

import importlib as _importlib
import os as _os

_os.environ.setdefault("LANCE_LOG", "error")  # Lance logs benign warnings (e.g. creating a table) to stderr

__version__ = "0.1.0"

#: The facade: each public name and the module that defines it, imported on first use so that
#: `import datasets4d` (and every `d4d` command) stays cheap and lower layers never load higher ones.
_EXPORTS = {
    "AnnotationSpec": "datasets4d.format.records",
    "D4DError": "datasets4d.errors",
    "Dataset": "datasets4d.core.dataset",
    "EpisodeData": "datasets4d.format.records",
    "FORMAT_VERSION": "datasets4d.format.schema",
    "FrameData": "datasets4d.format.records",
    "Source": "datasets4d.sources.base",
    "create_dataset": "datasets4d.core.dataset",
    "ingest": "datasets4d.engine.ingest",
    "open_dataset": "datasets4d.core.dataset",
    "verify": "datasets4d.core.verify",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    """Import a facade name from its module on first access."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'datasets4d' has no attribute {name!r}")
    value = getattr(_importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The facade's names, for tab completion."""
    return sorted(list(globals()) + __all__)
