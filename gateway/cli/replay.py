"""``reclaimer-gateway replay FILE --config F``: play a recording's CAN frames onto a bus."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    load_or_report,
)

HELP = (
    "replay the /can/frames of a recording onto a bus (rx frames by default) with the "
    "original timing, faster (--speed 10) or flat out (--speed 0)"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: FILE, --config, --speed, --interface/--channel, --direction, --max-gap-s."""
    parser.add_argument("file", help="the .mcap recording")
    add_config_argument(parser)
    parser.add_argument(
        "--speed", type=float, default=1.0, help="time scale: 1 real time, 10 ten times faster, "
        "0 as fast as possible (default 1)",
    )  # fmt: skip
    add_bus_arguments(parser)
    parser.add_argument(
        "--direction", choices=["rx", "tx", "all"], default="rx",
        help="which recorded frames to send: rx (what the gateway received, default), tx, all",
    )  # fmt: skip
    parser.add_argument(
        "--max-gap-s", type=float, default=None, help="shorten recorded gaps to this, s"
    )
    parser.add_argument(
        "--error-frames", action="store_true", help="also send recorded error frames"
    )


def run(args: argparse.Namespace) -> int:
    """0 when every frame was sent, 1 if some sends failed, 2 for bad config/file/bus."""
    from drivers.bus import open_bus
    from gateway.errors import BusError, RecordingError
    from gateway.recording.canframe import Direction
    from gateway.recording.reader import RecordingReader
    from gateway.recording.replay import replay

    if args.speed < 0:
        print("--speed: must be >= 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    path = Path(args.file)
    if not path.is_file():
        print(f"{path}: no such file", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    dirs = {"rx": [Direction.RX], "tx": [Direction.TX], "all": None}[args.direction]
    reader = RecordingReader(path, strict=False)
    try:
        bus = open_bus(cfg.bus, interface=args.interface, channel=args.channel)
    except BusError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        frames = (m for m in reader.frames(dirs) if args.error_frames or not m.is_error_frame)
        print(
            f"replaying {args.direction} frames of {path} onto "
            f"{args.interface or cfg.bus.interface}:{args.channel or cfg.bus.channel} "
            f"at speed {args.speed:g}",
            file=sys.stderr,
        )
        report = replay(frames, bus, speed=args.speed, max_gap_s=args.max_gap_s)
    except RecordingError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        bus.shutdown()
    problem = reader.scanner.problem if reader.scanner is not None else None
    if problem:
        print(f"warning: {problem}", file=sys.stderr)
    print(
        f"sent {report.sent} frames ({report.send_errors} send errors) in "
        f"{report.duration_s:.3f} s; recorded span {report.recorded_span_s:.3f} s; "
        f"worst lateness {report.max_late_s * 1e3:.3f} ms"
    )
    return 1 if report.send_errors else 0
