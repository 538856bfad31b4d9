"""`d4d record zenoh/KEYEXPR --into DS`: record a live robot over zenoh into a dataset.

Stops after --duration seconds or on Ctrl-C (SIGINT) and commits what arrived: one episode
per recording, or one per --episode-seconds (each committed as soon as it ends). A second
Ctrl-C aborts the episode in progress; the dataset stays at its last commit.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from datasets4d.errors import D4DError, SourceError


def register(subparsers) -> None:
    s = subparsers.add_parser("record", help="record a live source (zenoh/KEYEXPR) into a dataset")
    s.add_argument("source", metavar="zenoh/KEYEXPR", help="key expression prefix: records KEYEXPR/** (see FORMAT.md)")
    s.add_argument("--into", required=True, metavar="DS")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    s.add_argument("--episode-seconds", type=float, metavar="S", help="cut the recording into episodes of S seconds")
    s.add_argument(
        "--connect", action="append", metavar="ENDPOINT", help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447"
    )
    s.add_argument("--listen", action="append", metavar="ENDPOINT", help="zenoh endpoint to listen on")
    s.add_argument("--multicast-scouting", action="store_true", help="discover peers by multicast (off by default)")
    s.add_argument(
        "--buffer", type=int, default=64, metavar="N", help="samples buffered per key; when full the oldest is dropped"
    )
    s.add_argument(
        "--sync-tolerance", type=float, metavar="S", help="nearest-timestamp tolerance (default half the frame period)"
    )
    s.add_argument("--latency", type=float, default=1.0, metavar="S", help="how long a frame waits for its partners")
    s.add_argument("--intrinsics", metavar="FX,FY,CX,CY", help="intrinsics for cameras without camera_info")
    s.add_argument("--rgb-codec", choices=["jpeg", "png", "h264", "av1"], help="RGB codec of a new dataset")
    s.add_argument("--quality", type=int, help="JPEG quality or video CRF")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=cmd_record)


def cmd_record(args: argparse.Namespace) -> int:
    from datasets4d.cli.main import _rgb_spec
    from datasets4d.core.dataset import Dataset
    from datasets4d.errors import DatasetNotFound
    from datasets4d.sources.ros.rosbag import parse_intrinsics
    from datasets4d.sources.zenoh.recorder import ZenohRecorder, format_report, zenoh_config

    scheme, _, key = args.source.partition("/")
    if scheme != "zenoh" or not key.strip("/"):
        raise D4DError(f"{args.source}: expected zenoh/KEYEXPR (e.g. zenoh/robot1)")
    columns = {"rgb": _rgb_spec(args.rgb_codec, args.quality)} if args.rgb_codec else None
    try:
        ds = Dataset.open(args.into)
        if columns:
            Dataset.create(args.into, columns=columns, exist_ok=True)
    except DatasetNotFound:
        ds = Dataset.create(args.into, columns=columns)

    rec = ZenohRecorder(
        key,
        zenoh_config(args.connect, args.listen, args.multicast_scouting),
        buffer=args.buffer,
        tolerance_s=args.sync_tolerance,
        latency_s=args.latency,
        intrinsics=parse_intrinsics(args.intrinsics),
        episode_seconds=args.episode_seconds,
    )
    interrupts = {"n": 0}

    def on_sigint(signum, frame):
        interrupts["n"] += 1
        if interrupts["n"] > 1:
            raise KeyboardInterrupt
        print("d4d record: stopping; committing what arrived (Ctrl-C again to abort)", file=sys.stderr, flush=True)
        rec.stop()

    old = signal.signal(signal.SIGINT, on_sigint)
    timer = threading.Timer(args.duration, rec.stop) if args.duration else None
    committed: list[tuple[int, int]] = []
    try:
        rec.start()
        if timer:
            timer.daemon = True
            timer.start()
        print(
            f"recording {key}/** into {args.into}"
            + (f" for {args.duration:g} s" if args.duration else " (Ctrl-C to stop)"),
            file=sys.stderr,
            flush=True,
        )
        with ds.writer(purpose=f"record zenoh/{key}") as w:
            for ep in rec.episodes():
                try:
                    eid = w.add(ep)
                except SourceError as e:
                    print(f"d4d record: episode skipped: {e}", file=sys.stderr)
                    continue
                w.commit()
                n = w.ds.episode_info(eid).num_frames
                committed.append((eid, n))
                print(f"committed episode {eid}: {n} frames", file=sys.stderr, flush=True)
    finally:
        if timer:
            timer.cancel()
        rec.close()
        signal.signal(signal.SIGINT, old)
    report = rec.report()
    report["episodes"] = [{"episode": e, "frames": n} for e, n in committed]
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"recorded {len(committed)} episode(s) into {args.into}: {format_report(report)}")
    if not committed:
        heard = sum(v.received for v in rec.stats.values())
        raise D4DError(
            f"zenoh/{key}: nothing recorded: "
            + (
                "no message arrived on " + key + "/** (check --connect/--listen)"
                if not heard
                else f"{heard} samples arrived but no frame could be assembled"
            )
        )
    return 0
