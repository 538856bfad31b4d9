"""What the subcommands share: exit codes, JSON output, and the RGB-codec and engine options."""

from __future__ import annotations

import argparse
import json
from typing import Any

from datasets4d.codecs import RGB_CODECS, from_spec
from datasets4d.engine import ENGINES

EXIT_ERROR = 1
EXIT_INVALID = 3
EXIT_INTERRUPTED = 130


def print_json(obj: Any) -> None:
    """Print `obj` as indented JSON (values JSON cannot hold as their str)."""
    print(json.dumps(obj, indent=1, default=str))


def add_rgb_options(s: argparse.ArgumentParser, codec_help: str) -> None:
    """``--rgb-codec`` (one of the codecs that store RGB frames) and ``--quality``."""
    s.add_argument("--rgb-codec", choices=RGB_CODECS, help=codec_help)
    s.add_argument("--quality", type=int, help="JPEG quality or video CRF")


def rgb_columns(args: argparse.Namespace) -> dict[str, dict] | None:
    """The ``columns`` of a new dataset from ``--rgb-codec``/``--quality``; None when no codec is given."""
    if not args.rgb_codec:
        return None
    spec: dict[str, Any] = {"codec": args.rgb_codec}
    if args.quality is not None:
        spec["quality" if args.rgb_codec == "jpeg" else "crf"] = args.quality
    return {"rgb": from_spec(spec).spec()}


def add_engine_options(s: argparse.ArgumentParser) -> None:
    """``--engine`` (local or ray) and ``--address`` (a running Ray cluster)."""
    s.add_argument("--engine", choices=ENGINES, default="local", help="where to run (default local)")
    s.add_argument(
        "--address", metavar="ADDR", help="ray: a running cluster (host:port or auto); default: start a local one"
    )
