"""The one plugin mechanism: classes registered under an entry-point group, checked against the group's base.

Sources (``datasets4d.sources``), annotators (``datasets4d.annotators``), exporters
(``datasets4d.exporters``) and storage codecs (``datasets4d.codecs``) are found this way; an installed
package adds its own by declaring entry points in those groups. A plugin that cannot be loaded does not
break the others: `d4d plugins` lists it with the reason, and using it raises one :class:`PluginError` line.
"""

from __future__ import annotations

import logging
from importlib.metadata import entry_points
from typing import Mapping

from datasets4d.errors import D4DError

log = logging.getLogger(__name__)

#: The entry-point groups of the extension points.
SOURCES, ANNOTATORS, EXPORTERS = "datasets4d.sources", "datasets4d.annotators", "datasets4d.exporters"
CODECS = "datasets4d.codecs"


class PluginError(D4DError):
    """An installed plugin that cannot be used: it fails to load, or is not a subclass of its group's base."""


class Plugins(dict):
    """The classes of one entry-point group by name; `failed` maps each plugin that could not be loaded to why."""

    def __init__(self, group: str, classes: dict[str, type], failed: dict[str, str]) -> None:
        super().__init__(classes)
        self.group = group
        self.failed = failed


def names(group: str) -> list[str]:
    """The plugin names of an entry-point group, sorted, without loading them (cheap: for CLI choices)."""
    return sorted({ep.name for ep in entry_points(group=group)})


def load(group: str, base: type | tuple[type, ...], name_attr: str | None = None) -> Plugins:
    """The plugins of an entry-point group, each checked to be a subclass of `base` (or of one of several).

    Each class is keyed by its entry-point name, or by its class attribute `name_attr` (e.g. a source's
    ``kind``) when that is set. Plugins that fail to import, or are not `base` subclasses, go to ``failed``.
    """
    classes: dict[str, type] = {}
    failed: dict[str, str] = {}
    for ep in entry_points(group=group):
        try:
            obj = ep.load()
        except Exception as e:  # a broken third-party plugin must not break the others
            log.debug("plugin %s (%s) failed to load", ep.name, group, exc_info=True)
            failed[ep.name] = f"{type(e).__name__}: {e}"
            continue
        if not (isinstance(obj, type) and issubclass(obj, base)):
            bases = " or ".join(
                f"{b.__module__}.{b.__qualname__}" for b in (base if isinstance(base, tuple) else (base,))
            )
            failed[ep.name] = f"{ep.value} is not a subclass of {bases}"
            continue
        classes[(getattr(obj, name_attr, "") if name_attr else "") or ep.name] = obj
    return Plugins(group, classes, failed)


def check_loaded(found: Mapping[str, type], name: str) -> None:
    """Raise PluginError when `name` is an installed plugin of `found` (what `load` returned) that failed to load."""
    failed = found.failed if isinstance(found, Plugins) else {}
    if name in failed:
        raise PluginError(f"plugin {name!r} ({found.group}) cannot be used: {failed[name]}")


def describe(cls: type) -> str:
    """A plugin's one-line description: its `description`, else the first line of its docstring."""
    return getattr(cls, "description", "") or (cls.__doc__ or "").strip().split("\n")[0]


def installed_plugins(groups: Mapping[str, tuple[str, type]]) -> dict[str, dict[str, str]]:
    """Per title (e.g. ``sources``: its entry-point group and base), each plugin's name and one-line description.

    A plugin that failed to load is listed as ``(failed to load: REASON)``.
    """
    out: dict[str, dict[str, str]] = {}
    for title, (group, base) in groups.items():
        found = load(group, base)
        items = {name: describe(cls) for name, cls in found.items()}
        items.update({name: f"(failed to load: {reason})" for name, reason in found.failed.items()})
        out[title] = dict(sorted(items.items()))
    return out
