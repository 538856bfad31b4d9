"""`d4d stats DS [--by ...] [--json] [--report DIR] [--lerobot-stats FILE]`: statistics from summaries."""

from __future__ import annotations

import argparse
import json


def cmd_stats(args: argparse.Namespace) -> int:
    """Print the statistics; write the HTML report and the LeRobot stats.json when asked."""
    from datasets4d.analysis.lerobot_stats import write_lerobot_stats
    from datasets4d.analysis.stats import compute_stats, load_episodes
    from datasets4d.analysis.stats_text import format_stats
    from datasets4d.core.dataset import Dataset

    ds = Dataset.open(args.dataset)
    rows = load_episodes(ds)
    st = compute_stats(ds, by=args.by, episodes=rows)
    if args.lerobot_stats:
        write_lerobot_stats(ds, args.lerobot_stats, rows)
    if args.report:
        from datasets4d.analysis.report import write_report

        index = write_report(ds, args.report, stats=st, episodes=rows)
        st["report"] = str(index)
    if args.json:
        print(json.dumps(st, indent=1, default=str))
    else:
        print(format_stats(st))
        if args.report:
            print(f"\nreport: {st['report']}")
        if args.lerobot_stats:
            print(f"LeRobot stats.json: {args.lerobot_stats}")
    return 0


def register(subparsers) -> None:
    """Add the `stats` subcommand."""
    s = subparsers.add_parser("stats", help="dataset statistics (from per-episode summaries; no frame blobs read)")
    s.add_argument("dataset", metavar="DS")
    s.add_argument(
        "--by", choices=["source", "embodiment", "robot", "episode"], help="also break the statistics down by this"
    )
    s.add_argument("--json", action="store_true")
    s.add_argument(
        "--report", metavar="DIR", help="write an HTML report with plots (index.html, PNGs, stats.json) to DIR"
    )
    s.add_argument("--lerobot-stats", metavar="FILE", help="write a LeRobot-compatible stats.json to FILE")
    s.set_defaults(func=cmd_stats)
