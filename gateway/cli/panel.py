"""``reclaimer-gateway panel stop|auto|manual|setpoint|estop|reset``: a PLC stand-in.

It sends the PLC command frame at ``sim.panel.command_rate_hz`` and the PLC heartbeat at
``sim.devices.heartbeat_rate_hz``, encoded by the drivers' codecs (``drivers/plc.py``, via the
simulated panel's frame builder), on the configured bus, until ``--duration-s`` passes or
SIGTERM/SIGINT. With ``--stdin`` further commands are read one per line while it runs (an
operator at a terminal, or a test driving the panel of a running gateway); each applied
command is acknowledged on stdout as ``panel: <command>``.

Commands:

- ``stop``, ``auto``: request the mode (the gateway needs STOP before AUTO or MANUAL);
- ``manual [MA]``: request MANUAL, with a valve current in mA (default: the config's);
- ``setpoint T``: the rate set-point in t/h (the mode is kept);
- ``estop``: press the emergency stop (held until ``reset``);
- ``reset``: release the emergency stop, request STOP and hold the fault-reset bit for
  ``--reset-hold-s`` (the gateway acts on its rising edge).

Signing (``plc.authentication: secoc``, :mod:`drivers.secoc`): with ``--key-file KEY`` (a
16-byte key file, mode 0600), or with the config's ``plc.key_file`` when the config sets
``plc.authentication: secoc``, every command frame is followed by its PLC_AUTH frame. The
freshness starts at ``--freshness-start`` or, by default, at the wall clock counted at the
command rate since :data:`FRESHNESS_EPOCH_S` (a real PLC keeps its counter in non-volatile
memory; this stand-in, restarted, is fresher than its previous run as long as that run did
not send faster than its rate on average). The key is never printed.
"""

from __future__ import annotations

import argparse
import queue
import signal
import sys
import threading
from dataclasses import dataclass
from types import FrameType
from typing import TYPE_CHECKING, Literal

from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    bus_arguments_problem,
    load_or_report,
)

if TYPE_CHECKING:
    from drivers.secoc import SecOcKey
    from gateway.sim.composed import SimGatewayConfig
    from gateway.sim.devices import SimPanel

HELP = "PLC stand-in: send the PLC command frame (stop|auto|manual|setpoint|estop|reset)"

COMMANDS = ("stop", "auto", "manual", "setpoint", "estop", "reset")
NS_PER_S = 1_000_000_000
FRESHNESS_EPOCH_S = 1_700_000_000.0
"""Wall-clock origin of the default freshness, s since the Unix epoch (2023-11-14): at 10 Hz
the 32-bit freshness lasts until 2037."""


@dataclass(frozen=True)
class PanelCommand:
    """One parsed operator command; ``value`` in t/h (setpoint) or mA (manual), or None."""

    name: str
    value: float | None = None


def parse_command(words: list[str]) -> PanelCommand:
    """``["setpoint", "2500"]`` -> PanelCommand. Raises ValueError with the reason."""
    if not words:
        raise ValueError(f"no command (one of {', '.join(COMMANDS)})")
    name = words[0].lower()
    if name not in COMMANDS:
        raise ValueError(f"unknown command {words[0]!r} (one of {', '.join(COMMANDS)})")
    rest = words[1:]
    if name == "setpoint":
        if len(rest) != 1:
            raise ValueError("setpoint needs one value in t/h")
        value = float(rest[0])
        if not 0.0 <= value <= 12_000.0:
            raise ValueError(f"setpoint {value} t/h outside [0, 12000]")
        return PanelCommand(name, value)
    if name == "manual":
        if len(rest) > 1:
            raise ValueError("manual takes at most one value in mA")
        if rest:
            value = float(rest[0])
            if not -32.0 <= value <= 32.0:
                raise ValueError(f"manual current {value} mA outside [-32, 32]")
            return PanelCommand(name, value)
        return PanelCommand(name)
    if rest:
        raise ValueError(f"{name} takes no value")
    return PanelCommand(name)


def apply_command(panel: SimPanel, cmd: PanelCommand) -> bool:
    """Apply ``cmd`` to the panel's state; True when it starts a fault-reset hold."""
    from drivers.plc import PlcMode

    if cmd.name == "stop":
        panel.set_mode(PlcMode.STOP)
    elif cmd.name == "auto":
        panel.set_mode(PlcMode.AUTO)
    elif cmd.name == "manual":
        if cmd.value is not None:
            panel.set_manual_current(cmd.value)
        panel.set_mode(PlcMode.MANUAL)
    elif cmd.name == "setpoint":
        assert cmd.value is not None
        panel.set_setpoint(cmd.value)
    elif cmd.name == "estop":
        panel.set_emergency_stop(True)
    elif cmd.name == "reset":
        panel.set_emergency_stop(False)
        panel.set_mode(PlcMode.STOP)
        return True
    return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: the command and its value, config, bus overrides, duration, --stdin."""
    parser.add_argument("command", nargs="+", help=f"one of {', '.join(COMMANDS)} [value]")
    add_config_argument(parser)
    add_bus_arguments(parser)
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long, s")
    parser.add_argument(
        "--stdin", action="store_true", help="read further commands from stdin, one per line"
    )
    parser.add_argument(
        "--reset-hold-s", type=float, default=0.5, help="how long reset holds FaultReset, s"
    )
    parser.add_argument(
        "--key-file",
        default=None,
        help="sign every command with this 16-byte SecOC key file (mode 0600); default: "
        "plc.key_file when the config sets plc.authentication: secoc",
    )
    parser.add_argument(
        "--freshness-start",
        type=int,
        default=None,
        help="SecOC freshness of the first command (default: from the wall clock)",
    )


def default_freshness(rate_hz: float, wall_s: float) -> int:
    """The first freshness of a panel started at ``wall_s`` (s since the Unix epoch) sending
    at ``rate_hz`` (Hz): the frames it could have sent since :data:`FRESHNESS_EPOCH_S`."""
    return max(1, int((wall_s - FRESHNESS_EPOCH_S) * rate_hz)) & 0xFFFFFFFF


def _reader(lines: queue.Queue[str | None]) -> None:
    for line in sys.stdin:
        lines.put(line)
    lines.put(None)


def run(args: argparse.Namespace) -> int:
    """Send until the duration passes or SIGTERM/SIGINT; 0 on success, 2 bad input, 1 bus."""
    try:
        first = parse_command(list(args.command))
    except ValueError as e:
        print(f"panel: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.duration_s is not None and not args.duration_s > 0.0:
        print(f"--duration-s: must be > 0 (got {args.duration_s})", file=sys.stderr)
        return EXIT_BAD_INPUT
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    key = _signing_key(cfg, getattr(args, "key_file", None))
    if key is False:
        return EXIT_BAD_INPUT

    import time

    import can

    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from drivers.heartbeat import Heartbeat, NmtState
    from gateway.errors import BusError, DriverError
    from gateway.loop import MonotonicClock
    from gateway.sim.devices import SimPanel

    try:
        codecs = build_codecs(cfg)
    except DriverError as e:
        print(f"dbc.path: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    panel_cfg = cfg.sim.panel
    start_fresh = getattr(args, "freshness_start", None)
    if start_fresh is None:
        start_fresh = default_freshness(panel_cfg.command_rate_hz, time.time())
    if not 0 <= start_fresh <= 0xFFFFFFFF:
        print(f"--freshness-start: {start_fresh} outside 0..2^32-1", file=sys.stderr)
        return EXIT_BAD_INPUT
    panel = SimPanel(panel_cfg, key=key, freshness=start_fresh)
    from drivers.plc import PlcMode

    panel.set_mode(PlcMode.STOP)
    hb_codec = codecs.heartbeat["plc"]
    cmd_period_ns = round(NS_PER_S / panel_cfg.command_rate_hz)
    hb_period_ns = round(NS_PER_S / cfg.sim.devices.heartbeat_rate_hz)
    hold_ns = round(max(0.0, args.reset_hold_s) * NS_PER_S)

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    lines: queue.Queue[str | None] = queue.Queue()
    if args.stdin:
        threading.Thread(target=_reader, args=(lines,), name="panel-stdin", daemon=True).start()

    problem = bus_arguments_problem(cfg, args.interface, args.channel)
    if problem is not None:
        print(problem, file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        bus = open_bus(cfg.bus, interface=args.interface, channel=args.channel)
    except BusError as e:
        print(str(e), file=sys.stderr)
        return 1
    clock = MonotonicClock()
    sent = errors = 0
    try:
        start = clock.now_ns()
        end = None if args.duration_s is None else start + round(args.duration_s * NS_PER_S)
        reset_until = start + hold_ns if apply_command(panel, first) else None
        if panel.signs:
            print("panel: signing every command (PLC_AUTH, SecOC)", file=sys.stderr, flush=True)
        print(f"panel: {' '.join(args.command)}", flush=True)
        next_cmd = next_hb = start
        bootup = cfg.sim.devices.send_bootup
        while not stop.is_set():
            now = clock.now_ns()
            if end is not None and now >= end:
                break
            while True:
                try:
                    line = lines.get_nowait()
                except queue.Empty:
                    break
                if line is None or not line.strip():
                    continue
                try:
                    cmd = parse_command(line.split())
                except ValueError as e:
                    print(f"panel: {e}", file=sys.stderr, flush=True)
                    continue
                if apply_command(panel, cmd):
                    reset_until = now + hold_ns
                print(f"panel: {line.strip()}", flush=True)
            frames = []
            if now >= next_cmd:
                t = now / NS_PER_S
                if reset_until is not None:
                    if now <= reset_until:
                        panel.request_fault_reset()
                    else:
                        reset_until = None
                frames.extend(panel.frames(t, codecs))
                next_cmd += cmd_period_ns * max(1, (now - next_cmd) // cmd_period_ns + 1)
            if now >= next_hb:
                state = NmtState.BOOTUP if bootup else NmtState.OPERATIONAL
                bootup = False
                frames.append(hb_codec.encode(Heartbeat(now / NS_PER_S, hb_codec.node_id, state)))
                next_hb += hb_period_ns * max(1, (now - next_hb) // hb_period_ns + 1)
            for msg in frames:
                try:
                    bus.send(msg, timeout=0.0)
                    sent += 1
                except (can.CanError, OSError) as e:  # a full TX queue: counted, not fatal
                    errors += 1
                    if errors in (1, 10, 100):
                        print(f"panel: send failed ({errors}): {e}", file=sys.stderr, flush=True)
            wake = min(next_cmd, next_hb)
            clock.sleep_until_ns(wake if end is None else min(wake, end))
    finally:
        bus.shutdown()
    print(f"panel: stopped, {sent} frames sent, {errors} send failures", flush=True)
    return 0


def _signing_key(cfg: SimGatewayConfig, key_file: str | None) -> SecOcKey | Literal[False] | None:
    """The key the panel signs with: ``--key-file``, else the config's with
    ``plc.authentication: secoc``, else None; False (reported on stderr, one line) if the
    file is refused."""
    from pathlib import Path

    from drivers.secoc import SecOcKey
    from gateway.config import read_plc_key
    from gateway.errors import ConfigError
    from gateway.plc_auth import load_plc_key

    try:
        if key_file is not None:
            return SecOcKey(read_plc_key(Path(key_file).resolve()))
        return load_plc_key(cfg)
    except ConfigError as e:
        line = e.problems[0] if e.problems else str(e)
        if key_file is not None:
            line = line.replace("plc.key_file:", "--key-file:", 1)
        print(line, file=sys.stderr)
        return False
