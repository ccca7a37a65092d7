"""``reclaimer-gateway demo``: the simulated reclaimer and the gateway together (make demo)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from types import FrameType

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_config_argument,
    add_duration_argument,
    load_or_report,
    say_writing,
)

HELP = (
    "run the gateway against the simulated reclaimer on a virtual bus: set-point schedule, "
    "density change, slew reversals; live status line, summary table"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: config, duration, faster than real time, recording switch."""
    add_config_argument(parser)
    add_duration_argument(parser, default=240.0, help="machine time to run, s (default 240)")
    parser.add_argument(
        "--fast", action="store_true", help="run in simulated time, as fast as the machine goes"
    )
    parser.add_argument("--no-record", action="store_true", help="do not record to MCAP")


def run(args: argparse.Namespace) -> int:
    """Run the demo and print its summary."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    base = load_or_report(args.config)
    if base is None:
        return EXIT_BAD_INPUT
    if not args.duration_s > 0:
        print("--duration-s: must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    from gateway import demo

    cfg = demo.demo_config(base, args.duration_s, realtime=not args.fast)
    recorder = None
    if cfg.recording.enabled and not args.no_record:
        from gateway.recording.sink import open_recorder

        say_writing("demo", cfg.recording_dir)
        recorder = open_recorder(cfg)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    try:
        if args.fast:
            result = demo.run_fast(cfg, args.duration_s, sys.stdout, recorder)
        else:
            signal.signal(signal.SIGINT, on_signal)
            signal.signal(signal.SIGTERM, on_signal)
            from gateway.realtime import options_from_config, realtime

            options = options_from_config(cfg.loop.realtime, cfg.loop.switch_interval_s)
            with realtime(options):
                result = demo.run_realtime(cfg, args.duration_s, sys.stdout, recorder, stop)
    finally:
        if recorder is not None:
            recorder.close()
    demo.print_summary(result)
    if recorder is not None and recorder.path is not None:
        print(f"recording: {recorder.path}")
    return 0
