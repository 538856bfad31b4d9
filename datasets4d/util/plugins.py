"""Discovery of installed plugins (sources, annotators, exporters) through entry points."""

from __future__ import annotations

from importlib.metadata import entry_points

GROUPS = ("datasets4d.sources", "datasets4d.annotators", "datasets4d.exporters")


def installed_plugins() -> dict[str, dict[str, str]]:
    """Plugin names and one-line descriptions per entry-point group."""
    out: dict[str, dict[str, str]] = {}
    for group in GROUPS:
        items = {}
        for ep in sorted(entry_points(group=group), key=lambda e: e.name):
            try:
                obj = ep.load()
                items[ep.name] = getattr(obj, "description", "") or (obj.__doc__ or "").strip().split("\n")[0]
            except Exception as e:  # a broken third-party plugin must not break the listing
                items[ep.name] = f"(failed to load: {type(e).__name__}: {e})"
        out[group.split(".", 1)[1]] = items
    return out
