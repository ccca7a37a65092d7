"""``reclaimer-gateway decode``: a candump-like live view of our devices' decoded signals."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from enum import Enum
from typing import TYPE_CHECKING, TextIO

from drivers.contracts import Device
from gateway.cli.common import (
    EXIT_BAD_INPUT,
    add_bus_arguments,
    add_config_argument,
    add_duration_argument,
    load_or_report,
)

if TYPE_CHECKING:
    import can

    from drivers.codecs import Codecs

HELP = "show decoded signals of the reclaimer's devices on a bus, one line per frame or a table"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments: config, bus overrides, output style and stop conditions."""
    add_config_argument(parser)
    add_bus_arguments(parser)
    parser.add_argument(
        "--table", action="store_true", help="refreshing table of the latest value per frame"
    )
    parser.add_argument(
        "--all", action="store_true", help="also show frames with ids we do not know"
    )
    parser.add_argument("--count", type=int, default=None, help="stop after N frames")
    add_duration_argument(parser, help="stop after this many seconds")


def format_value(value: object) -> str:
    """One signal value for display: floats to 4 decimals, enums by name."""
    if isinstance(value, Enum):
        return value.name
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:.4f}".rstrip("0").rstrip(".") if value == value else "nan"
    return str(value)


def format_frame(msg: can.Message, name: str, reading: object) -> str:
    """One line: timestamp, id, device and its decoded signals (or the invalid reason)."""
    from drivers.common import Invalid

    head = f"{msg.timestamp:17.6f}  {msg.arbitration_id:03X}  [{msg.dlc}]  {name:<16}"
    if isinstance(reading, Invalid):
        return f"{head}INVALID: {reading.reason}  data={bytes(msg.data).hex(' ')}"
    assert dataclasses.is_dataclass(reading)
    fields = [
        f"{f.name}={format_value(getattr(reading, f.name))}"
        for f in dataclasses.fields(reading)
        if f.name != "timestamp_s"
    ]
    return head + " ".join(fields)


def view(
    bus: can.BusABC,
    codecs: Codecs,
    out: TextIO,
    *,
    table: bool = False,
    show_unknown: bool = False,
    count: int | None = None,
    duration_s: float | None = None,
) -> int:
    """Decode frames from ``bus`` and print them until ``count`` frames or ``duration_s``.

    Returns the number of frames shown. Never raises on a frame.
    """
    shown = 0
    latest: dict[int, str] = {}
    end = None if duration_s is None else time.monotonic() + duration_s
    last_draw = 0.0
    while count is None or shown < count:
        timeout = 0.5 if end is None else max(0.0, min(0.5, end - time.monotonic()))
        msg = bus.recv(timeout=timeout)
        if msg is None:
            if end is not None and time.monotonic() >= end:
                break
            continue
        name, reading = codecs.decode(msg)
        if name == Device.UNKNOWN and not show_unknown:
            continue
        line = format_frame(msg, name, reading)
        shown += 1
        if table:
            latest[msg.arbitration_id] = line
            now = time.monotonic()
            if now - last_draw > 0.2 or (count is not None and shown >= count):
                out.write("\x1b[H\x1b[2J" + "\n".join(latest[k] for k in sorted(latest)) + "\n")
                out.flush()
                last_draw = now
        else:
            out.write(line + "\n")
            out.flush()
    return shown


def run(args: argparse.Namespace) -> int:
    """Open the bus, decode and print until stopped (Ctrl-C), --count or --duration-s."""
    cfg = load_or_report(args.config)
    if cfg is None:
        return EXIT_BAD_INPUT
    from drivers.bus import open_bus
    from drivers.codecs import build_codecs
    from gateway.errors import GatewayError

    try:
        codecs = build_codecs(cfg)
        bus = open_bus(
            cfg.bus,
            interface=args.interface,
            channel=args.channel,
            can_filters=None if args.all else codecs.filters(),
        )
    except GatewayError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from drivers.bus import in_process_note

    note = in_process_note(args.interface or cfg.bus.interface)
    if note is not None:
        print(f"decode: note: {note}", file=sys.stderr, flush=True)
    try:
        view(
            bus,
            codecs,
            sys.stdout,
            table=args.table,
            show_unknown=args.all,
            count=args.count,
            duration_s=args.duration_s,
        )
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()
    return 0
