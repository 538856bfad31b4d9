"""What a source yields (episodes of synchronized frames) and how sources are found (entry points)."""

from __future__ import annotations

import hashlib
import threading
from concurrent.futures import Future
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Callable, ClassVar, Iterator

from datasets4d.errors import UnknownScheme
from datasets4d.format.records import EpisodeData

ENTRY_POINT_GROUP = "datasets4d.sources"


@dataclass(frozen=True)
class Option:
    """An option a source declares: keyword name, parser of its command-line text, help.

    ``flag=True`` makes it a ``--name`` flag of ``d4d ingest`` (several sources may declare the same
    flag); every declared option is also accepted as ``--option name=value``.
    """

    name: str
    type: Callable[[str], Any] = str
    help: str = ""
    metavar: str | None = None
    flag: bool = False


class Source:
    """Base class of source plugins.

    A plugin sets `kind`, implements `can_read` (for --kind auto) and `episodes`,
    and registers itself under the entry-point group ``datasets4d.sources``.
    """

    kind: str = ""
    description: str = ""
    #: The options this source reads (see :class:`Option`); the CLI builds its flags from them.
    OPTIONS: ClassVar[tuple[Option, ...]] = ()

    def __init__(self, uri: str, **options: Any) -> None:
        self.uri = uri
        self.options = options

    @classmethod
    def can_read(cls, uri: str) -> bool:
        """Whether this source recognises the URI (scheme, suffix or folder layout)."""
        return False

    def checksum(self) -> str:
        """Content checksum of the input, used to make re-ingesting a no-op."""
        return hashlib.sha256(self.uri.encode()).hexdigest()

    def episodes(self) -> Iterator[EpisodeData]:
        """Yield the episodes of the input, each with a lazy frame iterator."""
        raise NotImplementedError


def in_background(fn: Any, *args: Any) -> Future:
    """Run ``fn(*args)`` on a thread of its own, e.g. a file's checksum while the file is scanned."""
    fut: Future = Future()

    def run() -> None:
        try:
            fut.set_result(fn(*args))
        except BaseException as e:  # handed to whoever asks for the result
            fut.set_exception(e)

    threading.Thread(target=run, name=f"d4d-{getattr(fn, '__name__', 'background')}", daemon=True).start()
    return fut


def load_sources() -> dict[str, type[Source]]:
    """Installed source plugins by kind, from the ``datasets4d.sources`` entry points."""
    found: dict[str, type[Source]] = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        cls = ep.load()
        found[getattr(cls, "kind", "") or ep.name] = cls
    return found


def resolve_source(uri: str, kind: str = "auto", **options: Any) -> Source:
    """The source object for a URI: by explicit kind, or the first plugin that recognises it."""
    sources = load_sources()
    if kind != "auto":
        if kind not in sources:
            raise UnknownScheme(f"unknown source kind {kind!r} (installed: {', '.join(sorted(sources))})")
        return sources[kind](uri, **options)
    for cls in sources.values():
        if cls.can_read(uri):
            return cls(uri, **options)
    scheme = uri.split("://", 1)[0] + "://" if "://" in uri else None
    if scheme:
        raise UnknownScheme(f"{uri}: no installed source reads {scheme} URIs (installed: {', '.join(sorted(sources))})")
    import os

    if not os.path.exists(uri):
        raise UnknownScheme(f"{uri}: no such file or directory")
    raise UnknownScheme(
        f"{uri}: no installed source recognises this input; pass --kind (installed: {', '.join(sorted(sources))})"
    )
