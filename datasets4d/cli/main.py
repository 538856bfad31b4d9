"""The `d4d` command line: ingest, info, verify, plugins, demo (later stages register more).

Errors the user can fix are printed as one line (`d4d: error: ...`) with a non-zero exit,
never as a traceback. Torch is never imported here, so `d4d info`/`stats` start fast.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import logging
import sys

from datasets4d.errors import D4DError

EXIT_ERROR = 1
EXIT_INVALID = 3
EXIT_INTERRUPTED = 130


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=1, default=str))


def cmd_ingest(args: argparse.Namespace) -> int:
    from datasets4d.engine.ingest import ingest

    columns = {"rgb": _rgb_spec(args.rgb_codec, args.quality)} if args.rgb_codec else None
    if not args.verbose:  # each skipped input is printed once below, not also as a log warning
        logging.getLogger("datasets4d.engine.ingest").setLevel(logging.ERROR)
    if args.engine == "ray":  # same episodes and ids, encoded by Ray workers (datasets4d/engines/ray_ingest.py)
        from datasets4d.engine.ray_ingest import ingest_ray as ingest

        if not args.verbose:
            logging.getLogger("datasets4d.engine.ray_ingest").setLevel(logging.ERROR)
    res = ingest(
        args.uris,
        args.into,
        kind=args.kind,
        force=args.force,
        strict=args.strict,
        columns=columns,
        wait_s=args.wait,
        **({"address": args.address} if args.engine == "ray" else {}),
        **_source_options(args),
    )
    if args.json:
        _print_json(res.to_dict())
    else:
        print(
            f"ingested {len(res.added)} episode(s), {res.frames} frames into {args.into}"
            + (
                f"; {res.skipped_duplicates} already present (use --force to re-ingest)"
                if res.skipped_duplicates
                else ""
            )
        )
        for f in res.failures:
            print(f"skipped: {f}", file=sys.stderr)
    return EXIT_ERROR if res.failures and not res.added else 0


#: `d4d ingest` flags handed to the source constructor (only when given), as keyword options.
SOURCE_FLAGS = ("clip_seconds", "intrinsics", "calibration", "depth_scale", "fps", "tolerance", "topics", "fixed_frame")


def _source_options(args: argparse.Namespace) -> dict:
    """Source options from the named flags and the repeatable `--option KEY=VALUE` (numbers parsed)."""
    opts = {k: getattr(args, k) for k in SOURCE_FLAGS if getattr(args, k, None) is not None}
    for item in getattr(args, "option", None) or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise D4DError(f"--option {item!r}: expected KEY=VALUE")
        try:
            opts[key.replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            opts[key.replace("-", "_")] = value
    return opts


def _rgb_spec(codec: str, quality: int | None) -> dict:
    from datasets4d.codecs import from_spec

    spec = {"codec": codec}
    if quality is not None:
        spec["quality" if codec == "jpeg" else "crf"] = quality
    return from_spec(spec).spec()


def cmd_info(args: argparse.Namespace) -> int:
    from datasets4d.analysis.info import dataset_info
    from datasets4d.core.dataset import Dataset

    info = dataset_info(Dataset.open(args.dataset))
    if args.json:
        _print_json(info)
        return 0
    print(f"{info['uri']}  (format {info['format_version']}, commit {info['commit']})")
    print(
        f"  episodes {info['episodes']}, frames {info['frames']}, hours {info['hours']}, cameras {', '.join(info['cameras']) or '-'}"
    )
    print("  columns  " + ", ".join(f"{k}={v['codec']}" for k, v in info["columns"].items()))
    for s, v in info["sources"].items():
        print(f"  source   {s}: {v['episodes']} episodes, {v['frames']} frames")
    for a, v in info["annotations"].items():
        print(f"  annotation {a} ({v['kind']}): {', '.join(v['columns'])}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from datasets4d.core.verify import verify

    rep = verify(args.dataset, full=args.full)
    if args.json:
        _print_json(rep.to_dict())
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


def cmd_plugins(args: argparse.Namespace) -> int:
    from datasets4d.util.plugins import installed_plugins

    plugins = installed_plugins()
    if args.json:
        _print_json(plugins)
        return 0
    for group, items in plugins.items():
        print(f"{group}:")
        for name, desc in items.items():
            print(f"  {name:<20} {desc}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from datasets4d.cli.demo import run_demo

    run_demo(args.out)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="d4d", description="datasets4d: one sharded 4D format for manipulation video")
    p.add_argument("-v", "--verbose", action="store_true", help="log details (and show tracebacks)")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("ingest", help="ingest sources into a dataset")
    s.add_argument("uris", nargs="+", metavar="URI")
    s.add_argument("--into", required=True, metavar="DS")
    s.add_argument("--kind", default="auto", help="source kind (auto-detected by default)")
    s.add_argument("--force", action="store_true", help="re-ingest inputs already present (by checksum)")
    s.add_argument("--strict", action="store_true", help="fail on the first bad input instead of skipping it")
    s.add_argument(
        "--rgb-codec", choices=["jpeg", "png", "h264", "av1"], help="RGB codec of a new dataset (default h264)"
    )
    s.add_argument("--quality", type=int, help="JPEG quality or video CRF")
    s.add_argument(
        "--wait", type=float, default=0.0, metavar="SECONDS", help="wait for another writer instead of failing"
    )
    s.add_argument("--clip-seconds", type=float, metavar="S", help="video: split each file into clips of S seconds")
    s.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="images: camera intrinsics")
    s.add_argument("--calibration", metavar="FILE", help="images: calibration file holding K (JSON/YAML/text)")
    s.add_argument(
        "--depth-scale", type=float, metavar="UNITS", help="images: depth units per metre (TUM 5000, else 1000)"
    )
    s.add_argument("--fps", type=float, help="images: frame rate of frame folders (default 30)")
    s.add_argument(
        "--tolerance",
        type=float,
        metavar="S",
        help="timestamp matching tolerance in seconds (images: TUM association; lerobot: row to video frame; rosbag/mcap: sync)",
    )
    s.add_argument("--topics", metavar="T1,T2", help="rosbag/mcap: topics to use (default: auto-detected by type)")
    s.add_argument(
        "--fixed-frame",
        metavar="FRAME",
        help="rosbag/mcap: tf frame camera poses are expressed in (default: the tf root)",
    )
    s.add_argument("--option", action="append", metavar="KEY=VALUE", help="any source option (repeatable)")
    s.add_argument("--engine", choices=["local", "ray"], default="local", help="where to run (default local)")
    s.add_argument(
        "--address", metavar="ADDR", help="ray: a running cluster (host:port or auto); default: start a local one"
    )
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_ingest)

    s = sub.add_parser("info", help="what a dataset holds")
    s.add_argument("dataset", metavar="DS")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("verify", help="check a dataset's integrity (exit 0 only when valid)")
    s.add_argument("dataset", metavar="DS")
    s.add_argument("--full", action="store_true", help="decode every frame, not a sample")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("plugins", help="installed sources and annotators")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_plugins)

    s = sub.add_parser("demo", help="ingest embedded synthetic scenes and run every stage")
    s.add_argument("--out", default="demo-out", metavar="DIR")
    s.set_defaults(func=cmd_demo)

    for name in COMMAND_MODULES:
        if importlib.util.find_spec(f"datasets4d.cli.{name}") is not None:
            importlib.import_module(f"datasets4d.cli.{name}").register(sub)
    return p


#: Modules under datasets4d/commands/ that add subcommands; each has `register(subparsers)`
#: and must import heavy libraries (torch, ray, ...) inside its command function only.
COMMAND_MODULES = ("record", "annotate", "stats", "query", "view", "export", "train")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    try:
        return args.func(args)
    except D4DError as e:
        if args.verbose:
            raise
        print(f"d4d: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("d4d: interrupted; the dataset stays at its last commit", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
