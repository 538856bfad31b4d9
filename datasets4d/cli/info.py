"""`d4d info DS [--json]`: what a dataset holds (format, counts, cameras, columns, sources, annotations)."""

from __future__ import annotations

import argparse

from datasets4d.cli.common import print_json


def register(subparsers) -> None:
    """Add the `info` subcommand."""
    s = subparsers.add_parser("info", help="what a dataset holds")
    s.add_argument("dataset", metavar="DS")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_info)


def cmd_info(args: argparse.Namespace) -> int:
    """Print the dataset's summary (from the card and the episodes table)."""
    from datasets4d.analysis.info import dataset_info
    from datasets4d.core.dataset import Dataset

    info = dataset_info(Dataset.open(args.dataset))
    if args.json:
        print_json(info)
        return 0
    print(f"{info['uri']}  (format {info['format_version']}, commit {info['commit']})")
    print(
        f"  episodes {info['episodes']}, frames {info['frames']}, hours {info['hours']}, "
        f"cameras {', '.join(info['cameras']) or '-'}"
    )
    print("  columns  " + ", ".join(f"{k}={v['codec']}" for k, v in info["columns"].items()))
    for s, v in info["sources"].items():
        print(f"  source   {s}: {v['episodes']} episodes, {v['frames']} frames")
    for a, v in info["annotations"].items():
        print(f"  annotation {a} ({v['kind']}): {', '.join(v['columns'])}")
    return 0
