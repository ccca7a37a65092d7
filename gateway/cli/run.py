"""``reclaimer-gateway run --config F``: the daemon (what the systemd unit starts)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from types import FrameType

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    load_checked_or_report,
    say_writing,
)

HELP = "run the gateway: control the reclaimer over CAN until SIGTERM/SIGINT"

log = logging.getLogger("gateway.run")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: config, bus overrides, a run duration and recording switch."""
    add_config_argument(parser)
    add_bus_arguments(parser)
    add_duration_argument(parser, help="stop this many seconds after the first tick")
    parser.add_argument("--no-record", action="store_true", help="do not record to MCAP")
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )


def run(args: argparse.Namespace) -> int:
    """Run until stopped; exit 0 on a clean stop, 2 on bad config or a missing bus."""
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    cfg = load_checked_or_report(
        args.config, interface=args.interface, channel=args.channel, record=not args.no_record
    )
    if cfg is None:
        return EXIT_BAD_INPUT
    import can

    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from gateway.daemon import Gateway, TickReport
    from gateway.errors import DriverError, GatewayError
    from gateway.realtime import options_from_config, realtime
    from gateway.systemd import Notifier, WatchdogPolicy, watchdog_interval_ns

    try:
        codecs = build_codecs(cfg)
    except DriverError as e:
        print(f"dbc.path: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT

    notifier = Notifier()
    recorder = None
    bus = None
    try:
        if cfg.recording.enabled and not args.no_record:
            from gateway.recording.sink import open_recorder

            say_writing("run", cfg.recording_dir)
            try:
                recorder = open_recorder(cfg)
            except OSError as e:
                print(f"recording.directory: {cfg.recording_dir}: {e.strerror}", file=sys.stderr)
                return EXIT_BAD_INPUT
        # The bus opens after the recorder: its writer process takes seconds to start (minutes
        # in a slow guest), and every frame queued on an open socket meanwhile would be
        # start-up backlog, read late and never acted on.
        try:
            bus = open_bus(
                cfg.bus,
                interface=args.interface,
                channel=args.channel,
                can_filters=codecs.filters(plc_auth=cfg.plc.authentication == "secoc"),
            )
        except GatewayError as e:
            print(f"bus: {' '.join(str(e).split())}", file=sys.stderr)
            if recorder is not None:  # nothing was recorded: leave no empty file behind
                recorder.close()
                if recorder.path is not None:
                    recorder.path.unlink(missing_ok=True)
                recorder = None
            return EXIT_BAD_INPUT
        from drivers.bus import in_process_note

        note = in_process_note(args.interface or cfg.bus.interface)
        if note is not None:
            log.warning("%s", note)
        stop = threading.Event()
        interval = watchdog_interval_ns()
        period_ns = round(1e9 / cfg.loop.rate_hz)
        policy = None if interval is None else WatchdogPolicy(interval, period_ns)
        state = {"ready": False, "next_status": 0.0}
        end: float | None = None  # --duration-s counts from the first tick (READY)

        gateway: Gateway

        def on_tick(report: TickReport) -> None:
            now_ns = gateway.clock.now_ns()
            nonlocal end
            if not state["ready"]:
                notifier.ready(status=f"state {report.state.name}")
                state["ready"] = True
                if args.duration_s is not None:
                    end = time.monotonic() + args.duration_s
            if policy is not None and policy.due(now_ns, gateway.loop.last):
                notifier.watchdog()
            if report.time_s >= state["next_status"]:
                state["next_status"] = report.time_s + 1.0
                notifier.status(
                    f"{report.state.name} trip={report.trip_code} sp={report.setpoint_t_h:.0f} "
                    f"q={report.measured_t_h:.0f} t/h i={report.command_ma:.2f} mA"
                )
            if end is not None and time.monotonic() >= end:
                stop.set()

        def reopen() -> can.BusABC:  # after a link fault (gateway.buslink), with backoff
            return open_bus(
                cfg.bus,
                interface=args.interface,
                channel=args.channel,
                can_filters=codecs.filters(plc_auth=cfg.plc.authentication == "secoc"),
            )

        gateway = Gateway(
            cfg,
            bus,
            codecs=codecs,
            recorder=recorder,
            on_tick=on_tick,
            stop_event=stop,
            reopen=reopen,
        )

        def on_signal(signum: int, frame: FrameType | None) -> None:
            log.info("signal %d: stopping", signum)
            stop.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        options = options_from_config(cfg.loop.realtime, cfg.loop.switch_interval_s)
        with realtime(options) as report:
            for line in report.failed:
                log.warning("realtime option not applied: %s", line)
            gateway.run()
        notifier.stopping(status="stopped, valve safe")
        log.info(
            "stopped after %d ticks: %d trips, %d send failures",
            gateway.counters.ticks,
            gateway.counters.trips,
            gateway.counters.send_failures,
        )
    except GatewayError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    finally:
        if recorder is not None:
            recorder.close()
        notifier.close()
        if bus is not None:
            bus.shutdown()
    return 0
