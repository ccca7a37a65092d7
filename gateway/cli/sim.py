"""``reclaimer-gateway sim --config F``: the simulated reclaimer as CAN devices, in real time.

With ``--stdin`` it reads commands while it runs, one per line, and acknowledges each applied
one on stdout as ``sim: <command> at <simulated time> s``:

- ``density FACTOR``: the material density is multiplied by FACTOR from now on (a new
  material; the same as ``--density-step NOW:FACTOR``).

With ``--panel-stop-s S`` the simulated PLC panel requests STOP for the first S s of
simulated time and then its configured mode (``sim.panel.mode``): the gateway takes AUTO or
MANUAL only after a STOP, so a gateway started within those S s goes to AUTO on its own
(``config/udp_multicast.yaml``: ``sim``, ``run`` and ``face`` in three terminals).
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
from types import FrameType

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    bus_arguments_problem,
    load_or_report,
)

HELP = "run the simulated reclaimer (encoder, load cell, valve amplifier, PLC panel) on a bus"

#: Exit code after SIGTERM/SIGINT: a requested stop is a clean stop.
EXIT_STOPPED = 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: --config, --duration-s, --interface, --channel, --seed, --no-panel."""
    add_config_argument(parser)
    parser.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this many seconds (default: until Ctrl-C)",
    )
    add_bus_arguments(parser)
    parser.add_argument("--seed", type=int, default=None, help="override sim.seed")
    parser.add_argument(
        "--no-panel", action="store_true", help="do not simulate the PLC / operator panel"
    )
    parser.add_argument(
        "--density-step",
        action="append",
        default=[],
        metavar="AT_S:FACTOR",
        help="multiply the material density by FACTOR at AT_S s of simulated time (repeatable)",
    )
    parser.add_argument(
        "--panel-stop-s",
        type=float,
        default=0.0,
        metavar="S",
        help="the simulated panel requests STOP for the first S s, then sim.panel.mode (the "
        "gateway needs a STOP before AUTO); default 0: the configured mode from the start",
    )
    parser.add_argument(
        "--stdin",
        action="store_true",
        help="read commands from stdin while running, one per line: density FACTOR",
    )


def parse_command(line: str) -> float:
    """``"density 1.15"`` -> the density factor. Raises ValueError with the reason."""
    words = line.split()
    if len(words) != 2 or words[0].lower() != "density":
        raise ValueError(f"unknown command {line.strip()!r} (density FACTOR)")
    factor = float(words[1])
    if not 0.0 < factor <= 10.0:
        raise ValueError(f"density factor {factor:g} outside (0, 10]")
    return factor


def _reader(lines: queue.Queue[str]) -> None:
    for line in sys.stdin:
        if line.strip():
            lines.put(line)


def run(args: argparse.Namespace) -> int:
    """Run until the duration elapses or SIGTERM/SIGINT (a clean stop with the summary, exit
    0); 2 bad input, 1 bus failure."""
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    if args.duration_s is not None and not args.duration_s > 0.0:
        print(f"--duration-s: must be > 0 (got {args.duration_s})", file=sys.stderr)
        return EXIT_BAD_INPUT
    if not 0.0 <= args.panel_stop_s <= 3600.0:
        print(f"--panel-stop-s: must be in 0..3600 s (got {args.panel_stop_s})", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.seed is not None and args.seed < 0:
        print(f"--seed: must be >= 0 (got {args.seed})", file=sys.stderr)
        return EXIT_BAD_INPUT

    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from drivers.plc import PlcMode
    from gateway.errors import BusError, DriverError
    from gateway.sim.devices import SimDevices
    from gateway.sim.faults import DensityStep, FaultSchedule

    faults = FaultSchedule()
    for spec in args.density_step:
        try:
            at_s, factor = (float(v) for v in spec.split(":"))
            faults.add(DensityStep(at_s=at_s, factor=factor))
        except ValueError as e:
            print(f"--density-step {spec!r}: {e} (expected AT_S:FACTOR)", file=sys.stderr)
            return EXIT_BAD_INPUT
    from gateway.plc_auth import load_plc_key
    from gateway.sim.plant import SimulatedReclaimer
    from gateway.sim.realtime import run_realtime

    sim_cfg = cfg.sim if args.seed is None else cfg.sim.model_copy(update={"seed": args.seed})
    panel = sim_cfg.panel.model_copy(update={"enabled": False}) if args.no_panel else None
    try:
        codecs = build_codecs(cfg)
    except DriverError as e:
        print(f"dbc.path: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    problem = bus_arguments_problem(cfg, args.interface, args.channel)
    if problem is not None:
        print(problem, file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        bus = open_bus(cfg.bus, interface=args.interface, channel=args.channel)
    except BusError as e:
        print(str(e), file=sys.stderr)
        return 1
    from drivers.bus import in_process_note

    note = in_process_note(args.interface or cfg.bus.interface)
    if note is not None:
        print(f"sim: note: {note}", file=sys.stderr, flush=True)
    stop = threading.Event()
    stopped_by: list[str] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stopped_by.append(signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    lines: queue.Queue[str] = queue.Queue()
    if args.stdin:
        threading.Thread(target=_reader, args=(lines,), name="sim-stdin", daemon=True).start()

    armed: list[tuple[float, PlcMode]] = []  # (until s, the mode after it)

    def on_tick(t_s: float) -> None:
        """Apply the commands read since the last tick at simulated time ``t_s`` (s), and
        the panel's mode once ``--panel-stop-s`` is over."""
        if armed and t_s >= armed[0][0] and devices.panel is not None:
            mode = armed.pop()[1]
            devices.panel.set_mode(mode)
            print(f"sim: panel requests {mode.name} at {t_s:.3f} s", flush=True)
        while True:
            try:
                line = lines.get_nowait()
            except queue.Empty:
                return
            try:
                factor = parse_command(line)
            except ValueError as e:
                print(f"sim: {e}", file=sys.stderr, flush=True)
                continue
            faults.add(DensityStep(at_s=t_s, factor=factor))
            print(f"sim: density {factor:g} at {t_s:.3f} s", flush=True)

    try:
        plant = SimulatedReclaimer(sim_cfg, faults)
        devices = SimDevices(plant, codecs, panel=panel, plc_key=load_plc_key(cfg))
        if args.panel_stop_s > 0.0 and devices.panel is not None:
            armed.append((args.panel_stop_s, devices.panel.mode))
            devices.panel.set_mode(PlcMode.STOP)
        print(f"sim: running on {bus.channel_info}", flush=True)
        summary = run_realtime(
            devices,
            bus,
            tick_s=sim_cfg.realtime_tick_s,
            duration_s=args.duration_s,
            stop=stop,
            on_tick=on_tick if args.stdin or armed else None,
        )
    finally:
        bus.shutdown()
    print(
        f"sim: {summary.duration_s:.3f} s, {summary.frames_sent} frames sent, "
        f"{summary.frames_skipped} skipped (late), "
        f"{summary.ticks} ticks, {summary.overruns} overruns, "
        f"max lateness {summary.max_lateness_s * 1e3:.2f} ms, "
        f"{devices.counters.commands} valve commands received"
        + (f", stopped by {stopped_by[0]}" if stopped_by else ""),
        flush=True,
    )
    return EXIT_STOPPED
