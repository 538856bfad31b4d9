"""`d4d plugins [--json]`: the installed sources, annotators, exporters and codecs (and any that failed to load)."""

from __future__ import annotations

import argparse

from datasets4d.cli.common import print_json


def register(subparsers) -> None:
    """Add the `plugins` subcommand."""
    s = subparsers.add_parser("plugins", help="installed sources, annotators, exporters and codecs")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_plugins)


def cmd_plugins(args: argparse.Namespace) -> int:
    """List each extension point's plugins with their one-line descriptions."""
    from annotators.base import Annotator
    from datasets4d.codecs import CODECS, installed_codecs
    from datasets4d.export.base import Exporter
    from datasets4d.sources.base import Source
    from datasets4d.util.plugins import ANNOTATORS, EXPORTERS, SOURCES, describe, installed_plugins

    plugins = installed_plugins(
        {"sources": (SOURCES, Source), "annotators": (ANNOTATORS, Annotator), "exporters": (EXPORTERS, Exporter)}
    )
    codecs = installed_codecs()
    plugins["codecs"] = {name: describe(cls) for name, cls in {**codecs, **CODECS}.items()}
    plugins["codecs"].update({name: f"(failed to load: {reason})" for name, reason in codecs.failed.items()})
    plugins["codecs"] = dict(sorted(plugins["codecs"].items()))
    if args.json:
        print_json(plugins)
        return 0
    for group, items in plugins.items():
        print(f"{group}:")
        for name, desc in items.items():
            print(f"  {name:<20} {desc}")
    return 0
