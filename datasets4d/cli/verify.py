"""`d4d verify DS [--full] [--json]`: check a dataset's integrity; exit 0 only when it is valid."""

from __future__ import annotations

import argparse
import sys

from datasets4d.cli.common import EXIT_INVALID, print_json


def register(subparsers) -> None:
    """Add the `verify` subcommand."""
    s = subparsers.add_parser("verify", help="check a dataset's integrity (exit 0 only when valid)")
    s.add_argument("dataset", metavar="DS")
    s.add_argument("--full", action="store_true", help="decode every frame, not a sample")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_verify)


def cmd_verify(args: argparse.Namespace) -> int:
    """Verify the dataset and print what was checked, or each problem."""
    from datasets4d.core.verify import verify

    rep = verify(args.dataset, full=args.full)
    if args.json:
        print_json(rep.to_dict())
    elif rep.ok:
        print(
            f"ok: {rep.uri} commit {rep.commit}: {rep.checked.get('episodes', 0)} episodes, "
            f"{rep.checked.get('frames_rows', 0)} rows, {rep.checked.get('decoded_frames', 0)} frames decoded"
        )
    else:
        print(f"invalid: {rep.uri}", file=sys.stderr)
        for p in rep.problems:
            print(f"  - {p}", file=sys.stderr)
    return 0 if rep.ok else EXIT_INVALID
